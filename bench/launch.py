"""What a Taichi launch and a parallel loop cost on this machine (the per-step overhead of a
large bed's coupled step, which runs one launch per step).

Times, per call, averaged over many calls of kernels on one f64 field of N = 20 000 entries:

* ``empty``: a kernel with no loop that returns an i32 (the launch alone);
* ``one loop, no return`` / ``one loop``: one parallel loop (a[i] += 1), without and with a
  returned i32 (the engine's launches return their flags);
* ``five loops``: five such loops in one kernel (each top-level loop is a task of its own);
* ``five loops, serial between``: the same with a serial statement between the loops.

The difference between ``five loops`` and ``one loop``, over four, is what one more loop in a
step costs; compare it with the engine's step time (bench/throughput.py). Usage::

    python bench/launch.py              # 1 and 2 threads, each in its own process
    python bench/launch.py --threads 2
"""

# no `from __future__ import annotations`: Taichi reads the kernels' annotations as types
import argparse
import subprocess
import sys
import time

N = 20000
CALLS = 3000


def worker(threads: int) -> None:
    import taichi as ti

    from tpd_taichi import runtime

    runtime.init("cpu", threads=threads)
    a = ti.field(ti.f64, N)

    @ti.kernel
    def empty() -> ti.i32:
        return 0

    @ti.kernel
    def one_noret():
        for i in range(N):
            a[i] += 1.0

    @ti.kernel
    def one() -> ti.i32:
        for i in range(N):
            a[i] += 1.0
        return 0

    @ti.kernel
    def five() -> ti.i32:
        for _ in ti.static(range(5)):
            for i in range(N):
                a[i] += 1.0
        return 0

    @ti.kernel
    def five_serial() -> ti.i32:
        for k in ti.static(range(5)):
            for i in range(N):
                a[i] += 1.0
            if ti.static(k < 4):
                a[0] += 1.0
        return 0

    rows = [("empty", empty), ("one loop, no return", one_noret), ("one loop", one),
            ("five loops", five), ("five loops, serial between", five_serial)]
    out = {}
    for name, f in rows:
        f()
        t0 = time.perf_counter()
        for _ in range(CALLS):
            f()
        out[name] = (time.perf_counter() - t0) / CALLS
    for name, t in out.items():
        print(f"  {threads} thread(s)  {name:28s} {t * 1e6:8.1f} us/call")
    extra = (out["five loops"] - out["one loop"]) / 4
    print(f"  {threads} thread(s)  one more parallel loop       {extra * 1e6:8.1f} us")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--worker", type=int, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker is not None:
        worker(a.worker)
        return
    print(f"Taichi launch costs, N = {N}, {CALLS} calls each")
    for t in a.threads:  # Taichi's thread count is fixed at init: one process each
        subprocess.run([sys.executable, __file__, "--worker", str(t)], check=True)


if __name__ == "__main__":
    main()
