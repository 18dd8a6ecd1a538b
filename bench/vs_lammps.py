"""tpd_taichi and LAMMPS side by side on the same bed, in one run: particle-steps per second.

The bed is a touching lattice of 304 stainless-steel particles under gravity on a hot bottom
wall (2-D: a hex monolayer of cylinders; 3-D: an fcc crystal of spheres with its (100) planes
horizontal, 12 contacts each, compressed by 2e-6 of the spacing so that every neighbour
touches). Both codes get the same positions, material, laws (Hertz, Mindlin friction,
restitution damping, heat radius: H = 2 k a), wall and time step, and run:

* coupled: full DEM with heat conduction every step (LAMMPS: pair granular + fix nve/sphere +
  fix heat/flow; tpd: ``Simulation.step(n, heat=True)``);
* heat only: LAMMPS evaluates the granular pair style and integrates only temperatures (no
  fix nve/sphere), its closest equivalent of tpd's frozen network; tpd: the frozen explicit
  Euler passes (``Engine.frozen_steps``). Same step count, so the ratio is per step.

LAMMPS comes from the package registry into its own virtual environment (``pip install
'lammps[mpi]'``: LAMMPS 22 Jul 2025 with GRANULAR and MPICH); its real binary is
``site-packages/lammps/lmp`` in that venv and needs ``LD_LIBRARY_PATH=<venv>/lib``. It runs
on 2 MPI ranks (``<venv>/bin/mpirun -np 2``); LAMMPS's own "Loop time" is used (no start-up).
tpd runs with 2 threads; its first step (JIT) is excluded. Ratios measured in one run on the
same machine are the figures that count on a noisy machine.

``--frozen``: frozen heat of the loaded paper bed (``scenes/paper_bed.toml``, 20 000 cylinders;
the pack + load of ``bench/tradeoff.py`` cached under its --out) through the decay time tau of
its slowest thermal mode, 20 frames. LAMMPS: heat only (pair granular + fix heat/flow, no
motion) with explicit Euler at 0.9 of its own stability limit min_i C_i / sum_j H_ij, H = 2 k a
with its Hertz contact radius a = sqrt(R* delta) from the same positions (walls: R* = r), for
ceil(tau / dt) steps; its "Loop time" (no start-up). tpd: the whole heat stage (start-up:
network build with its kernel compilation, the slowest-mode estimate, factorisation; then the
integration) for each setting, with its max error over the 19 interior frames and at the end
against the exponential integrator at krylov_tolerance 1e-12 (whose distance from Crank-
Nicolson at dt_growth 1.02, an independent scheme, is printed). Both codes use H = 2 k a with
the sphere-Hertz radius on the same overlaps (the limits agree), so LAMMPS's error is that of
tpd's explicit Euler at the same fraction of the limit: the same scheme on the same network
(LAMMPS's final temperature range is printed as a stability check). The second tpd wall time
is the same stage run again in the same Simulation (its Python-side set-up done; Taichi still
compiles the new network's kernels).

Usage::

    python bench/vs_lammps.py --dim 3 --sizes 20000 100000
    python bench/vs_lammps.py --dim 3 --sizes 20000 --repeat 4   # median ratio of 4 runs
    python bench/vs_lammps.py --dim 2 --sizes 20000 --steps 2000
    python bench/vs_lammps.py --frozen
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VENV = Path(os.environ.get("TPD_LAMMPS_VENV", Path(tempfile.gettempdir()) / "tpd-lammps-venv"))
SS = dict(E=193e9, nu=0.29, rho=8000.0, c=500.0, k=16.2, mu=0.3, e=0.6)
R = 1.5875e-3
L = 6.35e-3
EPS = 2e-6


def lammps() -> tuple[Path, Path, dict]:
    """(lmp binary, mpirun, environment), installing LAMMPS into VENV on first use."""
    py = VENV / "bin" / "python"
    if not py.exists():
        print(f"installing LAMMPS into {VENV} (pip install 'lammps[mpi]') ...", flush=True)
        subprocess.run([sys.executable, "-m", "venv", str(VENV)], check=True)
        subprocess.run([str(py), "-m", "pip", "install", "-q", "lammps[mpi]"], check=True)
    site = next((VENV / "lib").glob("python3*/site-packages"))
    env = dict(os.environ, LD_LIBRARY_PATH=str(VENV / "lib"), OMP_NUM_THREADS="1")
    return site / "lammps" / "lmp", VENV / "bin" / "mpirun", env


def scene(n: int, dim: int) -> dict:
    if dim == 2:
        ny = max(int(round(math.sqrt(n / 2.0))), 1)
        gen = {"kind": "hex", "nx": max(n // ny, 1), "ny": ny, "spacing": 1.0, "jitter": 0.0}
        part = {"length": L}
    else:
        side = max(int(round((n / 2.0) ** (1.0 / 3.0) * 1.26)), 2)   # about twice as wide as deep
        per2 = side * side + (side - 1) ** 2
        nz = max(int(round(2 * n / per2)), 2)
        gen = {"kind": "fcc", "layers": "square", "nx": side, "ny": side, "nz": nz,
               "spacing": 1.0, "jitter": 0.0}
        part = {}
    return {"name": f"vs{dim}d{n}", "dimension": dim, "seed": 0,
            "materials": {"steel": {"preset": "ss304", "restitution": SS["e"]}},
            "particles": {"material": "steel", "radius": R, **part, "generate": gen},
            "walls": {"bottom": {"thermal": "fixed", "temperature": 350.0}},
            "neighbors": {"capacity": 24},
            "stages": [{"kind": "heat", "mechanics": "coupled", "duration": 1.0}]}


def touching_bed(n: int, dim: int, threads: int):
    """(Simulation, x): this benchmark's bed in tpd on ``threads`` CPU threads, compressed
    so that every neighbour pair overlaps, the bottom wall heating; x (m) its positions.
    bench/ab.py and bench/profile_jit.py step the same bed."""
    import tpd_taichi as tp
    from tpd_taichi import runtime

    runtime.init("cpu", threads=threads)
    sim = tp.Simulation(tp.Scene.from_dict(scene(n, dim)), threads=threads)
    x = sim.particles()["x"] * (1.0 - EPS)             # every neighbour pair overlaps
    sim.set_state(x=x)
    sim.engine.set_wall_heating([w == "bottom" for w in sim.wall_names])
    return sim, x


def tpd_worker(n: int, dim: int, steps: int, threads: int, out: str) -> dict:
    import numpy as np

    sim, x = touching_bed(n, dim, threads)
    np.savez(out, x=x, r=sim.bed.r, box=np.array(sim.bed.extent), dt=sim.dt_mech)
    sim.step(1, heat=True)                              # JIT
    sim.step(20, heat=True)
    t0 = time.perf_counter()
    sim.step(steps, heat=True)
    coupled = time.perf_counter() - t0
    c = sim.contacts()
    e = sim.engine
    e.freeze()
    e.set_wall_heating([w == "bottom" for w in sim.wall_names])
    e.frozen_steps(1e-3, 16)
    t0 = time.perf_counter()
    e.frozen_steps(1e-3, steps)
    frozen = time.perf_counter() - t0
    return dict(n=sim.n, coupled=sim.n * steps / coupled, frozen=sim.n * steps / frozen,
                contacts_per_particle=2 * len(c["i"]) / sim.n, dt=sim.dt_mech,
                parallel=bool(e.parallel), rebuilds=e.nl.builds)


FROZEN = [  # (label, stage keys, time keys) of the --frozen comparison
    ("euler f=0.9", {"integrator": "euler"}, {"heat_fraction": 0.9}),
    ("crank_nicolson g=1.05", {"integrator": "crank_nicolson", "dt_growth": 1.05}, {}),
    ("exponential tol=1e-4", {"integrator": "exponential", "krylov_tolerance": 1e-4}, {}),
    ("exponential tol=1e-6", {"integrator": "exponential", "krylov_tolerance": 1e-6}, {}),
    ("exponential tol=1e-8 (default)", {"integrator": "exponential"}, {}),
]
FROZEN_REFERENCE = {"integrator": "exponential", "krylov_tolerance": 1e-12}
FROZEN_CHECK = ("crank_nicolson g=1.02 tol=1e-12",
                {"integrator": "crank_nicolson", "dt_growth": 1.02, "cg_tolerance": 1e-12}, {})


def frozen_worker(threads: int, out: str, cache: str) -> dict:
    """tpd's side of --frozen: every FROZEN setting on the paper bed through tau; writes the
    bed (positions, radii, box, tau) to ``out`` for LAMMPS."""
    import numpy as np

    sys.path.insert(0, str(ROOT / "bench"))
    import tradeoff
    import tpd_taichi as tp
    from tpd_taichi import runtime, thermal

    runtime.init("cpu", threads=threads)
    scene = tp.load_scene(tradeoff.SCENES["paper"])
    state = tradeoff.loaded_state(scene, Path(cache), "paper")
    dT = abs(scene.walls["bottom"].temperature - scene.particles.initial_temperature)
    probe, _, _, _ = tradeoff.run_heat(tradeoff.heat_scene(scene, state, 1.0, {"frames": 0}, {}))
    tau = probe.checks["slowest_mode_time"]
    x = probe.particles()["x"]
    np.savez(out, x=x, r=probe.bed.r, box=np.array(probe.bed.extent), tau=tau,
             limit=probe.checks["dt_heat_limit"])

    def run(stage, tkeys, again=False):
        """(frames, stage log, start-up timings, wall time of a second, warm run or None)"""
        timed = {}
        real_smt = thermal.slowest_mode_time

        def smt(*a, **k):  # the slowest-mode estimate, part of the stage's start-up
            t0 = time.perf_counter()
            try:
                return real_smt(*a, **k)
            finally:
                timed["slowest_mode"] = time.perf_counter() - t0
        thermal.slowest_mode_time = smt
        sim = tp.Simulation(tradeoff.heat_scene(scene, state, tau, stage, tkeys), threads=threads)
        real_freeze = sim.engine.freeze

        def freeze():
            t0 = time.perf_counter()
            try:
                return real_freeze()
            finally:
                timed["freeze"] = time.perf_counter() - t0
        sim.engine.freeze = freeze
        frames = []
        sim.on_frame(lambda s, f: frames.append((s.heat_time, f["T"].copy())))
        T0 = sim.particles()["T"]
        info = sim.run_stage(sim.scene.stages[0].name)
        warm, timed = None, dict(timed)   # the start-up timings of the first (cold) run
        if again:  # the same stage again in this Simulation: its kernels are compiled now
            sim.set_state(T=T0)
            frames.clear()
            warm = sim.run_stage(sim.scene.stages[0].name)["wall_time"]
        thermal.slowest_mode_time = real_smt
        return frames, info, timed, warm

    ref, rinfo, _, _ = run(FROZEN_REFERENCE, {})
    rows = []
    for label, st, tk in [FROZEN_CHECK] + FROZEN:
        again = label != FROZEN_CHECK[0]
        frames, info, timed, warm = run(st, tk, again)
        err = np.array([np.abs(T - R).max() for (_, T), (_, R) in zip(frames, ref)]) / dT
        rows.append(dict(setting=label, wall=info["wall_time"], warm=warm, steps=info["steps"],
                         max_err=float(err[:-1].max()), final_err=float(err[-1]),
                         freeze=timed.get("freeze", 0.0), slowest_mode=timed.get("slowest_mode",
                                                                               0.0),
                         factor=info.get("factor_time", 0.0),
                         solves=info.get("krylov_solves", info.get("cg_iterations", 0))))
    return dict(n=probe.n, tau=tau, limit=probe.checks["dt_heat_limit"],
                reference_wall=rinfo["wall_time"], rows=rows)


def lammps_limit(x, r, dim: int) -> float:
    """LAMMPS's explicit heat limit min_i C_i / sum_j H_ij on these positions: H = 2 k a with
    its Hertz contact radius a = sqrt(R* delta) (the bottom wall: R* = r, delta = r - y)."""
    import numpy as np
    from scipy.spatial import cKDTree

    n = len(r)
    pairs = cKDTree(x[:, :dim]).query_pairs(2.2 * float(r.max()), output_type="ndarray")
    i, j = pairs[:, 0], pairs[:, 1]
    delta = r[i] + r[j] - np.linalg.norm(x[i, :dim] - x[j, :dim], axis=1)
    on = delta > 0
    i, j, delta = i[on], j[on], delta[on]
    H = 2 * SS["k"] * np.sqrt(r[i] * r[j] / (r[i] + r[j]) * delta)
    s = np.bincount(i, H, n) + np.bincount(j, H, n)
    dw = r - x[:, 1]
    s += np.where(dw > 0, 2 * SS["k"] * np.sqrt(r * np.maximum(dw, 0.0)), 0.0)
    vol = math.pi * r ** 2 * L if dim == 2 else 4.0 / 3.0 * math.pi * r ** 3
    C = SS["rho"] * vol * SS["c"]
    return float(np.min(C[s > 0] / s[s > 0]))


def lammps_input(data: dict, dim: int, steps: int, move: bool, path: Path) -> None:
    x, r, box, dt = data["x"], data["r"], data["box"], float(data["dt"])
    n = len(r)
    lines = ["LAMMPS data file (tpd_taichi bench/vs_lammps.py)", "", f"{n} atoms", "1 atom types",
             f"0 {box[0]:.10g} xlo xhi"]
    if dim == 2:
        lines += [f"0 {box[1]:.10g} ylo yhi", "-0.5 0.5 zlo zhi"]
        # cylinders: mass rho pi r^2 L is matched with a per-area density rho L, set with
        # `set density/disc` below (read_data alone would give the sphere mass)
        dens = SS["rho"] * L
    else:
        lines += [f"0 {box[1]:.10g} ylo yhi", f"0 {box[2]:.10g} zlo zhi"]
        dens = SS["rho"]
    lines += ["", "Atoms # sphere", ""]
    for i in range(n):
        z = x[i, 2] if dim == 3 else 0.0
        lines.append(f"{i + 1} 1 {2 * r[i]:.10g} {dens:.10g} {x[i, 0]:.12g} {x[i, 1]:.12g} "
                     f"{z:.12g}")
    (path.parent / "bed.data").write_text("\n".join(lines) + "\n")
    vert = "z" if dim == 3 else "y"
    model = (f"hertz/material {SS['E']:g} {SS['e']:g} {SS['nu']:g} damping tsuji "
             f"tangential mindlin NULL 1.0 {SS['mu']:g} heat radius {SS['k']:g}")
    inp = [f"units si", f"dimension {dim}", "boundary f f f" if dim == 3 else "boundary f f p",
           "atom_style sphere", "atom_modify map array", "comm_modify vel yes",
           "newton off", "read_data bed.data"]
    if dim == 2:  # read_data's density is per volume (m = 4/3 pi r^3 rho) even in 2-D
        inp.append(f"set group all density/disc {dens:.10g}")   # m = pi r^2 rho L
    inp += ["fix prop all property/atom temperature heatflow",
            "set group all temperature 300.0",
            "pair_style granular", f"pair_coeff * * {model}",
            f"neighbor {0.3 * float(r.mean()):.6g} bin", "neigh_modify delay 0 every 1 check yes",
            f"timestep {dt:.10g}",
            "fix grav all gravity 9.80665 vector " + ("0 0 -1" if dim == 3 else "0 -1 0"),
            f"fix wall all wall/gran granular {model} {vert}plane 0.0 NULL temperature 350.0",
            "fix heat all heat/flow constant 500.0"]
    if dim == 2:
        inp.append("fix e2d all enforce2d")
    if move:
        inp.insert(inp.index("fix heat all heat/flow constant 500.0"), "fix nve all nve/sphere")
    inp += ["compute t all property/atom temperature", "compute tmax all reduce max c_t",
            "compute tmin all reduce min c_t", "thermo_style custom step c_tmin c_tmax",
            f"thermo {max(steps // 10, 1)}", f"run {steps}"]
    path.write_text("\n".join(inp) + "\n")


def run_lammps(data: dict, dim: int, steps: int, move: bool, ranks: int,
               bounds: bool = False):
    lmp, mpirun, env = lammps()
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "in.bed"
        lammps_input(data, dim, steps, move, p)
        out = subprocess.run([str(mpirun), "-np", str(ranks), str(lmp), "-in", "in.bed",
                              "-log", "none"], cwd=d, env=env, capture_output=True, text=True)
        if out.returncode:
            raise RuntimeError(f"LAMMPS failed:\n{out.stdout[-3000:]}\n{out.stderr[-2000:]}")
        m = re.search(r"Loop time of ([0-9.eE+-]+) on", out.stdout)
        if not m:
            raise RuntimeError(f"no loop time in the LAMMPS output:\n{out.stdout[-2000:]}")
        loop = float(m.group(1))
        if bounds:  # (loop time in s, final min and max temperature in K)
            last = [ln.split() for ln in out.stdout[:m.start()].splitlines()
                    if ln.split()[:1] == [str(steps)]]
            return loop, float(last[-1][1]), float(last[-1][2])
        return len(data["r"]) * steps / loop


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--dim", type=int, default=3, choices=(2, 3))
    p.add_argument("--sizes", type=int, nargs="+", default=[20000, 100000])
    p.add_argument("--steps", type=int, help="steps per measurement (default 4e7 / N)")
    p.add_argument("--threads", type=int, default=2, help="tpd threads and LAMMPS MPI ranks")
    p.add_argument("--frozen", action="store_true", help="frozen heat of the paper bed "
                   "through its slowest mode: LAMMPS explicit Euler at 0.9 of its limit "
                   "against tpd's integrators (see above)")
    p.add_argument("--cache", default=str(ROOT / "outputs" / "bench" / "tradeoff"),
                   help="--frozen: bench/tradeoff.py's --out (the loaded paper bed is cached "
                   "there)")
    p.add_argument("--repeat", type=int, default=1,
                   help="measure each size this many times, the two codes alternating in order "
                   "(tpd first, then LAMMPS first, ...), and print the median ratios with "
                   "their range: on a machine whose speed drifts, one pair of runs can land "
                   "in minutes that favour either code")
    p.add_argument("--worker", nargs=5, help=argparse.SUPPRESS)
    p.add_argument("--frozen-worker", nargs=3, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.frozen_worker:
        thr, out, cache = a.frozen_worker
        print(json.dumps(frozen_worker(int(thr), out, cache)))
        return
    if a.frozen:
        return frozen_main(a)
    if a.worker:
        n, dim, steps, thr, out = a.worker
        print(json.dumps(tpd_worker(int(n), int(dim), int(steps), int(thr), out)))
        return
    import numpy as np

    print(f"{'dim':>3} {'N':>7} {'Z':>5} {'steps':>6} | {'tpd coupled':>11} {'LAMMPS':>9} "
          f"{'ratio':>5} | {'tpd frozen':>10} {'LAMMPS heat':>11} {'ratio':>6}   (particle-steps/s)")
    for n in a.sizes:
        steps = a.steps or max(int(4e7 / n), 50)

        def tpd():
            with tempfile.TemporaryDirectory() as d:
                npz = str(Path(d) / "bed.npz")
                r = subprocess.run([sys.executable, __file__, "--worker", str(n), str(a.dim),
                                    str(steps), str(a.threads), npz], capture_output=True,
                                   text=True, cwd=ROOT,
                                   env=dict(os.environ, PYTHONPATH=str(ROOT)))
                if r.returncode:
                    raise RuntimeError(r.stderr[-3000:])
                return json.loads(r.stdout.strip().splitlines()[-1]), dict(np.load(npz))

        def lammps(data):
            return (run_lammps(data, a.dim, steps, True, a.threads),
                    run_lammps(data, a.dim, steps, False, a.threads))

        ratios = []
        data = None
        for k in range(max(1, a.repeat)):
            if k % 2 == 0 or data is None:  # tpd first (it writes the bed LAMMPS reads)
                t, data = tpd()
                lc, lh = lammps(data)
            else:                           # LAMMPS first, on the same bed
                lc, lh = lammps(data)
                t, _ = tpd()
            ratios.append((t["coupled"] / lc, t["frozen"] / lh))
            print(f"{a.dim:>3} {t['n']:>7} {t['contacts_per_particle']:>5.2f} {steps:>6} | "
                  f"{t['coupled']:>11.3g} {lc:>9.3g} {t['coupled'] / lc:>5.2f} | "
                  f"{t['frozen']:>10.3g} {lh:>11.3g} {t['frozen'] / lh:>6.1f}   {t['rebuilds']}",
                  flush=True)
        if len(ratios) > 1:
            c, f = (sorted(x) for x in zip(*ratios))
            med = lambda v: float(np.median(v))  # noqa: E731
            print(f"    {len(ratios)} runs: coupled ratio median {med(c):.2f} "
                  f"({c[0]:.2f}-{c[-1]:.2f}), frozen ratio median {med(f):.1f} "
                  f"({f[0]:.1f}-{f[-1]:.1f})", flush=True)


def frozen_main(a) -> None:
    import numpy as np

    with tempfile.TemporaryDirectory() as d:
        npz = str(Path(d) / "bed.npz")
        r = subprocess.run([sys.executable, __file__, "--frozen-worker", str(a.threads), npz,
                            a.cache], capture_output=True, text=True, cwd=ROOT,
                           env=dict(os.environ, PYTHONPATH=str(ROOT)))
        if r.returncode:
            raise RuntimeError(r.stderr[-3000:])
        t = json.loads(r.stdout.strip().splitlines()[-1])
        data = dict(np.load(npz))
    tau = float(data["tau"])
    lim = lammps_limit(data["x"], data["r"], 2)
    steps = int(math.ceil(tau / (0.9 * lim)))
    data["dt"] = tau / steps
    loop, tmin, tmax = run_lammps(data, 2, steps, False, a.threads, bounds=True)
    print(f"paper bed: {t['n']} particles, tau = {tau:.4g} s; tpd explicit limit "
          f"{t['limit']:.4g} s; LAMMPS limit {lim:.4g} s")
    print(f"LAMMPS ({a.threads} ranks): explicit Euler, dt = {data['dt']:.4g} s "
          f"({data['dt'] / lim:.3f} of its limit), {steps} steps: loop time {loop:.2f} s; "
          f"final T in [{tmin:.6g}, {tmax:.6g}] K")
    print(f"tpd reference: exponential krylov_tolerance 1e-12 ({t['reference_wall']:.2f} s)")
    print("| setting | steps | wall (s) | of which network build + compile, tau estimate, "
          "factorisation (s) | wall, kernels compiled (s) | max error | final error | "
          "LAMMPS / tpd (compiled) |")
    print("|---|---|---|---|---|---|---|---|")
    for row in t["rows"]:
        w2 = row["warm"]
        print(f"| {row['setting']} | {row['steps']} | {row['wall']:.2f} | {row['freeze']:.2f}, "
              f"{row['slowest_mode']:.2f}, {row['factor']:.2f} | "
              f"{'-' if w2 is None else format(w2, '.2f')} | {row['max_err']:.1e} | "
              f"{row['final_err']:.1e} | {loop / row['wall']:.1f}"
              f"{'' if w2 is None else f' ({loop / w2:.0f})'} |", flush=True)
    print(json.dumps(dict(lammps=dict(loop=loop, steps=steps, dt=data["dt"], limit=lim,
                                      tmin=tmin, tmax=tmax), tpd=t)))


if __name__ == "__main__":
    main()
