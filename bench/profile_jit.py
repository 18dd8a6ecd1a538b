"""Where the coupled step spends its time, instruction by instruction, in Taichi's compiled code.

Taichi's CPU kernels are JIT code without symbols, so ``perf report`` shows them as one
unknown block, and ``print_kernel_asm`` prints assembly for a generic x86-64 target, not the
code that runs (which uses the host's AVX-512 and FMA). This script steps
``bench/vs_lammps.py``'s bed, copies the process's executable anonymous mappings (the JIT
code) out of ``/proc/self/mem``, samples the instruction pointer with ``perf record -e
cpu-clock`` while it steps, disassembles the copies with ``objdump`` and prints:

* the share of samples per thread (with 2 threads: how busy each worker is);
* the hottest 256-byte regions of the JIT code (a kernel's loops show as neighbouring ones);
* the hottest instructions with their neighbours (a sample lands on the instruction after
  the one that stalled: a root or division shows up on the instruction that follows it).

Needs Linux ``perf`` (software clock events: no hardware counters, which this VM lacks) and
binutils' ``objdump``. Usage::

    python bench/profile_jit.py --dim 3 --n 20000 --threads 1
    python bench/profile_jit.py --dim 2 --n 20000 --threads 2 --top 40
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

WORKER = r"""
import json, os, sys, time
sys.path.insert(0, {bench!r})
import vs_lammps
dim, n, threads, steps, out = {dim}, {n}, {threads}, {steps}, {out!r}
sim, _ = vs_lammps.touching_bed(n, dim, threads)
sim.step(21, heat=True)                      # compiled, lists built
maps = []
with open("/proc/self/maps") as f, open("/proc/self/mem", "rb") as mem:
    for line in f:
        p = line.split()
        if "x" in p[1] and len(p) < 6:       # executable, anonymous: the JIT code
            lo, hi = (int(v, 16) for v in p[0].split("-"))
            mem.seek(lo)
            path = os.path.join(out, f"jit_{{lo:x}}.bin")
            with open(path, "wb") as g:
                g.write(mem.read(hi - lo))
            maps.append([lo, path])
json.dump(dict(pid=os.getpid(), maps=maps), open(os.path.join(out, "ready.json"), "w"))
t0 = time.perf_counter()
sim.step(steps, heat=True)
print(json.dumps(dict(n=sim.n, ns_per_particle_step=(time.perf_counter() - t0) / (steps * sim.n) * 1e9)))
"""


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--dim", type=int, default=3, choices=(2, 3))
    p.add_argument("--n", type=int, default=20000, help="particles (about)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--steps", type=int, default=1000, help="coupled steps while sampling (more than --seconds takes)")
    p.add_argument("--seconds", type=float, default=4.0, help="how long perf samples")
    p.add_argument("--hz", type=int, default=4999, help="samples per second")
    p.add_argument("--top", type=int, default=25, help="hottest instructions to print")
    a = p.parse_args()
    for tool in ("perf", "objdump"):
        if shutil.which(tool) is None:
            raise SystemExit(f"profile_jit.py needs {tool!r} on PATH")
    with tempfile.TemporaryDirectory() as d:
        script = Path(d) / "worker.py"
        script.write_text(WORKER.format(bench=str(HERE), dim=a.dim, n=a.n, threads=a.threads,
                                        steps=a.steps, out=d))
        pin = ["taskset", "-c", "1"] if a.threads == 1 and (os.cpu_count() or 1) > 1 else []
        worker = subprocess.Popen(pin + [sys.executable, str(script)], stdout=subprocess.PIPE,
                                  text=True)
        ready = Path(d) / "ready.json"
        while not ready.exists():
            if worker.poll() is not None:
                raise SystemExit("the worker ended before it was ready")
            time.sleep(0.2)
        info = json.loads(ready.read_text())
        data = Path(d) / "perf.data"
        subprocess.run(["perf", "record", "-q", "-e", "cpu-clock", "-F", str(a.hz), "-p",
                        str(info["pid"]), "-o", str(data), "--", "sleep", str(a.seconds)],
                       capture_output=True)
        out, _ = worker.communicate()
        speed = json.loads(out.strip().splitlines()[-1])
        samples = subprocess.run(["perf", "script", "-i", str(data), "-F", "tid,ip"],
                                 capture_output=True, text=True).stdout.split("\n")
        ips, per_tid = collections.Counter(), collections.Counter()
        for line in samples:
            f = line.split()
            if len(f) == 2:
                per_tid[int(f[0])] += 1
                ips[int(f[1], 16)] += 1
        rows = []
        for lo, path in info["maps"]:
            dis = subprocess.run(["objdump", "-D", "-b", "binary", "-m", "i386:x86-64",
                                  f"--adjust-vma={lo:#x}", path],
                                 capture_output=True, text=True).stdout
            for line in dis.splitlines():
                m = re.match(r"\s*([0-9a-f]+):\s+(?:[0-9a-f]{2} )+\s*(.*)", line)
                if m:
                    rows.append((int(m.group(1), 16), m.group(2).strip()))
    rows.sort()
    total = sum(ips.values())
    if total == 0:
        raise SystemExit("no samples: the steps ended before perf began; raise --steps")
    in_jit = sum(ips.get(addr, 0) for addr, _ in rows)
    print(f"{a.dim}-D, {speed['n']} particles, {a.threads} thread(s): "
          f"{speed['ns_per_particle_step']:.1f} ns wall per particle-step while sampled")
    print(f"{total} samples, {in_jit} ({100 * in_jit / max(total, 1):.0f} %) in the JIT code")
    possible = a.hz * a.seconds
    for tid, c in per_tid.most_common():
        print(f"  thread {tid}: {c} samples ({100 * c / possible:.0f} % of the sampled time)")
    regions = collections.Counter()
    for addr, _ in rows:
        regions[addr >> 8] += ips.get(addr, 0)
    print("hottest 256-byte regions of the JIT code:")
    for k, c in regions.most_common(10):
        print(f"  {k << 8:#x}  {100 * c / max(in_jit, 1):5.1f} %")
    index = {addr: k for k, (addr, _) in enumerate(rows)}
    print("hottest instructions (samples land after the one that stalled):")
    for addr, c in sorted(((addr, ips.get(addr, 0)) for addr, _ in rows),
                          key=lambda t: -t[1])[:a.top]:
        k = index[addr]
        before = rows[k - 1][1] if k else ""
        print(f"  {addr:#x} {100 * c / max(in_jit, 1):5.1f} %  {rows[k][1]:40s} "
              f"after: {before}")


if __name__ == "__main__":
    main()
