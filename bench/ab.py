"""Two source trees of tpd_taichi on the same bed, alternating: CPU time per particle-step.

For a code change whose effect is a few per cent to a few tens of per cent, on a machine whose
speed moves by up to 2x within minutes (a shared 2-core VM). Each run is its own process (one
Taichi per process); the trees run one after the other, in alternating order (A B, B A, A B,
...), so that a drift of the machine's speed falls on both. With --threads 1 each run is
pinned to one core (taskset), the other core left idle. Running the two trees at once on the
two cores is not a fair comparison here: they share the L3 cache and each core's speed moves
on its own.

The bed is ``bench/vs_lammps.py``'s (this tree's copy, so both trees run the same bed): a
touching hex monolayer (2-D) or fcc crystal (3-D) of steel, Hertz + Mindlin + restitution
damping + heat, compressed so that every neighbour touches. Each run does 21 steps (the JIT,
the first list builds), then 4 timed repetitions of --steps coupled steps; the median of the
4 is its figure (CPU ns per particle-step, all threads summed: wall time is printed too).

Usage::

    git archive REV | tar -x -C /tmp/wt_base        # the tree to compare against
    python bench/ab.py /tmp/wt_base . --n 100000 --threads 2 --rounds 6
    python bench/ab.py /tmp/wt_base . --dim 3 --n 20000 --steps 30
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def worker(tree: str, dim: int, n: int, threads: int, steps: int, mode: str) -> dict:
    import time

    sys.path.insert(0, tree)
    import tpd_taichi as tp

    if not Path(tp.__file__).resolve().is_relative_to(Path(tree).resolve()):
        raise SystemExit(f"imported {tp.__file__}, not the tree {tree}")
    sys.path.insert(0, str(HERE))
    import vs_lammps

    sim, _ = vs_lammps.touching_bed(n, dim, threads)
    if mode != "auto":
        sim.engine.parallel = mode == "parallel"
    sim.step(21, heat=True)
    cpu, wall = [], []
    for _ in range(4):
        t0, w0 = time.process_time(), time.perf_counter()
        sim.step(steps, heat=True)
        cpu.append((time.process_time() - t0) / (steps * sim.n) * 1e9)
        wall.append((time.perf_counter() - w0) / (steps * sim.n) * 1e9)
    return dict(n=sim.n, cpu_ns=statistics.median(cpu), wall_ns=statistics.median(wall),
                parallel=bool(sim.engine.parallel))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("trees", nargs="+", help="source trees (folders holding tpd_taichi/)")
    p.add_argument("--dim", type=int, default=2, choices=(2, 3))
    p.add_argument("--n", type=int, default=100000, help="particles (about)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--steps", type=int, default=50, help="coupled steps per timed repetition")
    p.add_argument("--rounds", type=int, default=6, help="runs of each tree")
    p.add_argument("--mode", default="auto", choices=("auto", "serial", "parallel"))
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.worker:
        print(json.dumps(worker(a.trees[0], a.dim, a.n, a.threads, a.steps, a.mode)))
        return
    trees = [str(Path(t).resolve()) for t in a.trees]
    runs = {t: [] for t in trees}
    pin = ["taskset", "-c", "1"] if a.threads == 1 and (os.cpu_count() or 1) > 1 else []
    for r in range(a.rounds):
        for t in (trees if r % 2 == 0 else trees[::-1]):
            cmd = pin + [sys.executable, __file__, t, "--worker", "--dim", str(a.dim),
                         "--n", str(a.n), "--threads", str(a.threads), "--steps", str(a.steps),
                         "--mode", a.mode]
            out = subprocess.run(cmd, capture_output=True, text=True, cwd=t)
            if out.returncode:
                raise SystemExit(f"{t}: worker failed\n{out.stderr[-2000:]}")
            d = json.loads(out.stdout.strip().splitlines()[-1])
            runs[t].append(d)
            print(f"round {r + 1}: {t}  {d['cpu_ns']:.1f} ns CPU  {d['wall_ns']:.1f} ns wall",
                  flush=True)
    print(f"\n{a.dim}-D, {runs[trees[0]][0]['n']} particles, {a.threads} thread(s), "
          f"{a.rounds} runs each (CPU ns per particle-step, all threads; median of runs)")
    ref = statistics.median(d["cpu_ns"] for d in runs[trees[0]])
    for t in trees:
        c = [d["cpu_ns"] for d in runs[t]]
        med = statistics.median(c)
        each = " ".join(f"{x:.0f}" for x in c)
        print(f"  {med:7.1f}  ({med / ref:4.2f} x the first)  runs {each}  {t}")


if __name__ == "__main__":
    main()
