"""Start-up cost: what a user waits for before the first step, and what a script or test pays
for each further Simulation in the same process.

Prints, for the 2-D and the 3-D quickstart scene:

* ``tpd run SCENE --max-steps 10`` as a fresh process (warm Taichi offline cache and warm
  damping-coefficient cache: run it twice, the first run fills them): wall and CPU seconds;
* in one process: the first Simulation (build + 10 steps of each stage) and a second one of the
  same scene, which reuses the first one's compiled engine (the engine pool): CPU seconds.

Wall times on a shared machine are upper bounds; the CPU seconds are what the run costs. Usage:

    python bench/startup.py                # both scenes, 3 repetitions each
    python bench/startup.py --repeat 5 --scenes scenes/quickstart.toml
"""

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

IN_PROCESS = r"""
import sys, time
import tpd_taichi as tp
from tpd_taichi import runtime
runtime.init("cpu")
scene = tp.load_scene(sys.argv[1])
for k in range(2):
    t = time.process_time()
    sim = tp.Simulation(scene, output=None, max_steps=10)
    sim.run()
    print(f"{time.process_time() - t:.3f}", flush=True)
    del sim
"""


def cli_once(scene: str, out: str) -> tuple[float, float]:
    """(wall s, CPU s of the child) of one `tpd run SCENE --max-steps 10`."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "tpd_taichi", "run", scene, "--max-steps", "10",
                    "-o", out, "--force", "--quiet"], check=True, cwd=ROOT,
                   stdout=subprocess.DEVNULL, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", nargs="+", default=["scenes/quickstart.toml",
                                                     "scenes/quickstart_3d.toml"])
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    print("| scene | tpd run --max-steps 10: wall s | CPU s | in process: first Simulation "
          "CPU s | second (pooled engine) CPU s |")
    print("|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for scene in a.scenes:
            cli_once(scene, tmp)  # fills the caches
            runs = [cli_once(scene, tmp) for _ in range(a.repeat)]
            pairs = []
            for _ in range(a.repeat):
                r = subprocess.run([sys.executable, "-c", IN_PROCESS, scene], check=True,
                                   cwd=ROOT, capture_output=True, text=True,
                                   env=dict(os.environ, PYTHONPATH=str(ROOT)))
                pairs.append([float(v) for v in r.stdout.split()])
            best = min(runs, key=lambda w: w[1])
            first = min(p[0] for p in pairs)
            second = min(p[1] for p in pairs)
            print(f"| {Path(scene).name} | {best[0]:.2f} | {best[1]:.2f} | {first:.2f} | "
                  f"{second:.2f} |", flush=True)
    print(f"\n(best of {a.repeat}; CPU seconds include Taichi's compiler threads)")


if __name__ == "__main__":
    main()
