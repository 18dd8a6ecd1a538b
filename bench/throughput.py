"""Throughput benchmark: particle-steps per second for a settled 2-D bed of steel cylinders.

For N = 5k, 20k and 100k (a hex bed about twice as wide as high, touching, under gravity, loaded
by its own weight), with 1 and 2 CPU threads, it measures:

* coupled: full DEM (Hertz + Mindlin friction + walls) with heat conduction every step;
* frozen: the frozen-network heat stage (temperatures only);
* the first-step JIT time with a cold and with a warm Taichi offline cache;
* the peak resident memory per particle (the whole process, so small beds carry Taichi's and
  Python's fixed ~0.3 GB) and the coupled cost per particle-step in ns.

Each configuration runs in its own process (Taichi's thread count is fixed at init). Usage:

    python bench/throughput.py                 # the full table (several minutes)
    python bench/throughput.py --sizes 20000 --threads 2
    python bench/throughput.py --sizes 20000 100000 1000000   # the scale study (issue 12)
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time


def bed_scene(n: int) -> dict:
    ny = max(int(round(math.sqrt(n / 2.0))), 1)
    nx = max(n // ny, 1)
    return {
        "name": f"bench{n}", "seed": 0,
        "materials": {"steel": {"preset": "ss304"}},
        "particles": {"material": "steel", "radius": 1.5875e-3, "length": 6.35e-3,
                      "generate": {"kind": "hex", "nx": nx, "ny": ny, "spacing": 1.0,
                                   "jitter": 0.0}},
        "walls": {"bottom": {"thermal": "fixed", "temperature": 350.0}},
        "stages": [{"kind": "heat", "mechanics": "coupled", "duration": 1.0}],
    }


def worker(n: int, threads: int, mode: str, steps: int, frozen_steps: int) -> dict:
    import numpy as np

    import tpd_taichi as tp
    from tpd_taichi import runtime

    runtime.init("cpu", threads=threads)
    sc = tp.Scene.from_dict(bed_scene(n))
    t0 = time.perf_counter()
    sim = tp.Simulation(sc, threads=threads)
    if mode in ("serial", "parallel"):
        sim.engine.parallel = sim.engine.frozen_parallel = mode == "parallel"
    if mode == "celllist":  # no Verlet reuse: the cell list is rebuilt every substep
        sim.engine.always_rebuild = True
    t_build = time.perf_counter() - t0
    t0 = time.perf_counter()
    sim.step(1, heat=True)
    t_jit = time.perf_counter() - t0
    sim.step(200, heat=True)  # settle the lattice a little, warm caches
    t0 = time.perf_counter()
    sim.step(steps, heat=True)
    t_coupled = time.perf_counter() - t0
    e = sim.engine
    e.freeze()
    e.set_wall_heating(np.array([False, False, True, False]))
    e.frozen_steps(1e-3, 16)
    t0 = time.perf_counter()
    e.frozen_steps(1e-3, frozen_steps)
    t_frozen = time.perf_counter() - t0
    label = ("par" if e.parallel else "ser") + "/" + ("par" if e.frozen_parallel else "ser") \
        + ("+cells" if e.always_rebuild else "")
    import resource

    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024.0  # bytes (Linux: KiB)
    return dict(n=sim.n, threads=threads, mode=label,
                build_s=t_build, first_step_s=t_jit,
                coupled=sim.n * steps / t_coupled, frozen=sim.n * frozen_steps / t_frozen,
                rebuilds=e.nl.builds, peak_rss_per_particle=rss / sim.n)


def run_worker(args, cache_dir: str | None) -> dict:
    env = dict(os.environ)
    if cache_dir is None:
        env["TI_OFFLINE_CACHE"] = "0"
    else:
        env["TI_OFFLINE_CACHE_FILE_PATH"] = cache_dir
    out = subprocess.run([sys.executable, __file__, "--worker", *args], env=env,
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[5000, 20000, 100000])
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--mode", default="auto", choices=("auto", "serial", "parallel", "celllist"),
                   help="auto: the engine's choice; serial/parallel: force one launch mode; "
                   "celllist: rebuild the cell list every step instead of reusing the Verlet list")
    p.add_argument("--worker", nargs=5, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.worker:
        n, threads, mode, steps, fsteps = a.worker
        print(json.dumps(worker(int(n), int(threads), mode, int(steps), int(fsteps))))
        return
    print(f"{'N':>7} {'thr':>3} {'mode':>15} {'coupled p-steps/s':>18} {'frozen p-steps/s':>17} "
          f"{'JIT cold s':>10} {'JIT warm s':>10} {'peak RSS B/particle':>19} "
          f"{'ns/particle-step':>16}")
    for n in a.sizes:
        steps = max(int(2e7 / n), 100)
        fsteps = max(int(2e8 / n), 160)
        for thr in a.threads:
            args = [str(n), str(thr), a.mode, str(steps), str(fsteps)]
            with tempfile.TemporaryDirectory() as cache:
                cold = run_worker(args, cache)   # empty cache: compiles everything
                warm = run_worker(args, cache)   # same cache: loads compiled kernels
            print(f"{warm['n']:>7} {thr:>3} {warm['mode']:>15} {warm['coupled']:>18.3g} "
                  f"{warm['frozen']:>17.3g} {cold['first_step_s']:>10.2f} "
                  f"{warm['first_step_s']:>10.2f} {warm['peak_rss_per_particle']:>19.0f} "
                  f"{1e9 / warm['coupled']:>16.1f}", flush=True)


if __name__ == "__main__":
    main()
