"""Speed against accuracy: every knob over its range, against a fine reference run.

Two parts, each printing a Markdown table and writing JSON (and a plot) to --out:

* thermal: the frozen heat stage of a loaded bed (quickstart, 450 particles, and the paper bed,
  20 000) through the slowest thermal mode's decay time tau (checks["slowest_mode_time"]),
  with 20 frames evenly spaced in time. Each integrator setting is compared at the frame times
  with the reference: max and rms temperature error (in units of the wall step), k_eff error
  (EMA slab fit of the frames), and the stage's wall time. Reference: the exact
  eigen-decomposition solution (quickstart) or the exponential integrator at krylov_tolerance
  1e-12 (paper bed, too large for the eigen-decomposition; its distance from Crank-Nicolson
  with 2 % step growth and cg_tolerance 1e-12, an independent scheme, is printed as a check).
* mechanics (quickstart, --seeds seeds): pack + load with the time-step fraction, Young's-
  modulus softening, the neighbour skin and f32 storage, then a frozen heat stage. A packing
  is chaotic, so the comparison is statistical: coordination number, mean contact force and
  k_eff against the reference setting's seed mean (its seed-to-seed spread is the noise floor),
  plus the pack + load wall time and whether both stages converged.

The loaded states are cached under --out (delete them to recompute). Usage:

    python bench/tradeoff.py                       # quickstart thermal + mechanics (~10 min)
    python bench/tradeoff.py --paper               # also the paper bed (~20 min more)
    python bench/tradeoff.py --parts thermal --beds paper
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import tpd_taichi as tp  # noqa: E402
from tpd_taichi import analysis, runtime  # noqa: E402
from tpd_taichi.thermal import reference_solution  # noqa: E402

SCENES = {"quickstart": ROOT / "scenes" / "quickstart.toml",
          "paper": ROOT / "scenes" / "paper_bed.toml",
          "poured3d": ROOT / "scenes" / "packed_bed_3d.toml"}
#: beds made from a shipped scene by overrides: the poured 3-D bed in a 40 x 40 mm box
#: (3 200 spheres instead of 20 000: the same pour, a few minutes per route and seed), with
#: the scene's own route choices (rolled deposit, spin damping, a 0.2 m/s piston) reset to
#: the defaults, so that every route states what it changes
OVERRIDES = {"poured3d": {"particles.generate.count": 3200, "box.width": 0.04,
                          "box.depth": 0.04, "stages[0].deposit": "auto",
                          "stages[0].spin_damping": 0.0, "stages[1].spin_damping": 0.0,
                          "walls.top.max_speed": 0.05}}

THERMAL = [  # (label, stage keys, time keys)
    ("euler f=0.9", {"integrator": "euler"}, {"heat_fraction": 0.9}),
    ("euler f=0.5", {"integrator": "euler"}, {"heat_fraction": 0.5}),
    ("euler f=0.1 (default)", {"integrator": "euler"}, {"heat_fraction": 0.1}),
    ("euler f=0.02", {"integrator": "euler"}, {"heat_fraction": 0.02}),
    ("rkl2 g=1.5", {"integrator": "rkl2", "dt_growth": 1.5}, {}),
    ("rkl2 g=1.2", {"integrator": "rkl2", "dt_growth": 1.2}, {}),
    ("rkl2 g=1.05", {"integrator": "rkl2", "dt_growth": 1.05}, {}),
    ("implicit_euler g=1.2", {"integrator": "implicit_euler", "dt_growth": 1.2}, {}),
    ("implicit_euler g=1.05", {"integrator": "implicit_euler", "dt_growth": 1.05}, {}),
    ("crank_nicolson g=2", {"integrator": "crank_nicolson", "dt_growth": 2.0}, {}),
    ("crank_nicolson g=1.5", {"integrator": "crank_nicolson", "dt_growth": 1.5}, {}),
    ("crank_nicolson g=1.2", {"integrator": "crank_nicolson", "dt_growth": 1.2}, {}),
    ("crank_nicolson g=1.2 tol=1e-5", {"integrator": "crank_nicolson", "dt_growth": 1.2,
                                       "cg_tolerance": 1e-5}, {}),
    ("crank_nicolson g=1.05", {"integrator": "crank_nicolson", "dt_growth": 1.05}, {}),
    ("exponential tol=1e-4", {"integrator": "exponential", "krylov_tolerance": 1e-4}, {}),
    ("exponential tol=1e-6", {"integrator": "exponential", "krylov_tolerance": 1e-6}, {}),
    ("exponential tol=1e-8 (default)", {"integrator": "exponential"}, {}),
]
PAPER_REFERENCE = ("exponential tol=1e-12",
                   {"integrator": "exponential", "krylov_tolerance": 1e-12}, {})
PAPER_CHECK = ("check: crank_nicolson g=1.02 tol=1e-12",  # an independent scheme's distance
               {"integrator": "crank_nicolson", "dt_growth": 1.02, "cg_tolerance": 1e-12}, {})

MECHANICS = [  # (label, dotted scene overrides)
    ("reference: mech_fraction 0.1", {"time.mech_fraction": 0.1}),
    ("mech_fraction 0.2 (default)", {}),
    ("mech_fraction 0.4", {"time.mech_fraction": 0.4}),
    ("mech_fraction 0.8", {"time.mech_fraction": 0.8}),
    ("softening 0.1", {"contact.softening": 0.1}),
    ("softening 0.01", {"contact.softening": 0.01}),
    ("softening 0.001", {"contact.softening": 0.001}),
    ("skin 0.1", {"neighbors.skin": 0.1}),
    ("skin 0.8", {"neighbors.skin": 0.8}),
    ("f32 positions/forces", {"precision.mechanics": "f32"}),
]
FRAMES = 20


# ------------------------------------------------------------------------------ helpers
def loaded_state(scene: tp.Scene, out: Path, tag: str) -> dict:
    """Pack and load once (cached): the run file whose last frame is the loaded bed."""
    d = out / f"loaded_{tag}"
    meta = d / "meta.json"
    if meta.is_file():
        return json.loads(meta.read_text())
    d.mkdir(parents=True, exist_ok=True)
    mech = [{k: v for k, v in s.items() if v is not None} for s in scene.resolved["stages"]
            if s["kind"] in ("pack", "load")]
    sc = scene.replace(stages=mech)
    t0 = time.perf_counter()
    sim = tp.Simulation(sc, output=d / "run.h5", force=True, progress=True)
    sim.run()
    info = dict(file=str(d / "run.h5"), width=sim.bed.width, height=sim.bed.height,
                seconds=time.perf_counter() - t0,
                converged=all(v["converged"] for v in sim.stage_log.values()))
    meta.write_text(json.dumps(info))
    return info


def heat_scene(scene: tp.Scene, state: dict, duration: float, stage: dict, tkeys: dict):
    """The scene's frozen heat stage alone, starting from the loaded bed of `state`."""
    top = {k: v for k, v in scene.resolved["walls"]["top"].items()
           if v is not None and k not in ("load_N", "load_kg", "max_speed")}
    return scene.replace(**{
        "particles.generate": {"kind": "file", "file": state["file"]},
        "box": {"width": state["width"], "height": state["height"]},
        "walls.top": {**top, "mechanics": "fixed"},
        "stages": [{"kind": "heat", "mechanics": "frozen", "duration": duration,
                    "frames": FRAMES, "series_every": 10 ** 6, **stage}],
        "output.contacts": False, **{f"time.{k}": v for k, v in tkeys.items()}})


def run_heat(sc: tp.Scene):
    sim = tp.Simulation(sc)
    frames = []
    sim.on_frame(lambda s, f: frames.append((s.heat_time, f["T"].copy())))
    T0 = sim.engine.T.to_numpy().copy()
    info = sim.run_stage(sim.scene.stages[0].name)
    return sim, frames, T0, info


def k_eff(sim, frames) -> float:
    """EMA (Dirichlet) fit of the width-averaged profiles of (heat time, T) pairs."""
    x, r = sim.particles()["x"], sim.bed.r
    fit, _ = analysis.fit_simulation(sim, [{"x": x, "r": r, "T": T, "heat_time": t}
                                           for t, T in frames])
    return fit.k_eff


def table(rows, cols) -> str:
    out = ["| " + " | ".join(c for c, _ in cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        out.append("| " + " | ".join(f(r) for _, f in cols) + " |")
    return "\n".join(out)


# ------------------------------------------------------------------------------ thermal
def thermal(bed: str, out: Path, only=None) -> list[dict]:
    scene = tp.load_scene(SCENES[bed])
    state = loaded_state(scene, out, bed)
    T_h = scene.walls["bottom"].temperature
    dT = abs(T_h - scene.particles.initial_temperature)
    # tau of the slowest mode, from a zero-length probe of the network
    probe, _, _, _ = run_heat(heat_scene(scene, state, 1.0, {"frames": 0}, {}))
    tau = probe.checks["slowest_mode_time"]
    print(f"\n## {bed}: {probe.n} particles, slowest mode tau = {tau:.4g} s "
          f"({tau / 3600:.3g} h); explicit limit {probe.checks['dt_heat_limit']:.3g} s",
          flush=True)
    if bed == "quickstart":
        sim, _, T0, _ = run_heat(heat_scene(scene, state, tau, {}, {}))
        times = [k * tau / FRAMES for k in range(1, FRAMES)]
        ref = reference_solution(sim.frozen_network, sim.heat_capacity, T0, [0, 0, 1, 0],
                                 [0, 0, T_h, 0], times)
        ref_frames = list(zip(times, ref))
        ref_label, ref_sim = "exact (eigen-decomposition)", sim
    else:
        lab, st, tk = PAPER_REFERENCE
        ref_sim, ref_frames, T0, info = run_heat(heat_scene(scene, state, tau, st, tk))
        ref_label = f"{lab} ({info['wall_time']:.1f} s wall)"
    print(f"reference: {ref_label}; k_eff = {k_eff(ref_sim, ref_frames):.4g} W/(m K)",
          flush=True)
    rows = []
    for label, st, tk in THERMAL + ([PAPER_CHECK] if bed == "paper" else []):
        if only and not any(o in label for o in only):
            continue
        sim, frames, _, info = run_heat(heat_scene(scene, state, tau, st, tk))
        pairs = [(t, T, R) for (t, T), (tr, R) in zip(frames, ref_frames)
                 if abs(t - tr) <= 1e-9 * tau]
        err = np.array([np.abs(T - R) for _, T, R in pairs]) / dT
        k_set = k_eff(sim, [(t, T) for t, T, _ in pairs])
        k_ref = k_eff(ref_sim, [(t, R) for t, _, R in pairs])
        row = dict(bed=bed, setting=label, steps=info["steps"], wall=info["wall_time"],
                   max_err=float(err.max()), rms_err=float(np.sqrt(np.mean(err ** 2))),
                   k_eff_err=abs(k_set / k_ref - 1.0),
                   final_err=float(err[-1].max()),
                   cg=info.get("cg_iterations", 0) or info.get("krylov_solves", 0),
                   stages=info.get("rkl2_stages_max", 0),
                   overshoot=sim.checks.get("heat_overshoot_max", 0.0),
                   compared=len(pairs), tau=tau, reference=ref_label)
        rows.append(row)
        print(f"  {label:34s} steps {row['steps']:8d} wall {row['wall']:7.2f} s  max {row['max_err']:.2e}"
              f"  rms {row['rms_err']:.2e}  final {row['final_err']:.1e}  k_eff {row['k_eff_err']:.1e}",
              flush=True)
    return rows


# ------------------------------------------------------------------------------ mechanics
def mechanics(out: Path, seeds: int, only=None) -> list[dict]:
    base = tp.load_scene(SCENES["quickstart"])
    rows = []
    print("\n## mechanics (quickstart)", flush=True)
    for label, over in MECHANICS:
        if only and not any(o in label for o in only):
            continue
        for seed in range(1, seeds + 1):
            sc = base.replace(**{**over, "seed": seed})
            t0 = time.perf_counter()
            try:
                rows.append(_mech_case(label, sc, seed, t0))
            except tp.SimulationError as e:  # a knob pushed too far fails clearly: record it
                rows.append(dict(setting=label, seed=seed, error=str(e)))
                print(f"  {label:30s} seed {seed}: FAILED {e}", flush=True)
                continue
            r = rows[-1]
            print(f"  {label:30s} seed {seed}: {r['wall']:6.1f} s {r['steps']:7d} steps "
                  f"conv {r['converged']} Z {r['coordination']:.3f} <fn> {r['fn_mean']:.4g} N "
                  f"k_eff {r['k_eff']:.4g}", flush=True)
    return rows


def _mech_case(label, sc, seed, t0) -> dict:
    """Pack + load + frozen heat of one setting and seed: wall time, network, k_eff."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = tp.Simulation(sc)
        build = time.perf_counter() - t0
        for st in ("pack", "load"):
            sim.run_stage(st)
        c = sim.contacts()
        frames = []
        sim.on_frame(lambda s, f: frames.append((s.heat_time, f["T"].copy())))
        sim.run_stage("heat")
    mech = [sim.stage_log[s] for s in ("pack", "load")]
    return dict(setting=label, seed=seed, wall=sum(m["wall_time"] for m in mech), build=build,
                steps=sum(m["steps"] for m in mech), converged=all(m["converged"] for m in mech),
                coordination=2.0 * len(c["fn"]) / sim.n, fn_mean=float(c["fn"].mean()),
                k_eff=k_eff(sim, frames), dt_mech=sim.dt_mech)


# ------------------------------------------------------------------------------ static stages
STATIC = {  # label -> {stage kind: keys set on that stage}; "fast" is the default
    "dynamic": {"pack": {"method": "dynamic"}, "load": {"method": "dynamic"}},
    "fast": {"pack": {"method": "fast"}, "load": {"method": "fast"}},
    "fire": {"pack": {"method": "fire", "damping": 0.0}, "load": {"method": "fire",
                                                                   "damping": 0.0}},
    "fire-nodrop": {"pack": {"method": "fire", "damping": 0.0, "deposit": "none"},
                    "load": {"method": "fire", "damping": 0.0}},
    "drop": {"pack": {"method": "dynamic", "deposit": "drop"}, "load": {"method": "dynamic"}},
    "roll": {"pack": {"method": "fast", "deposit": "roll"}, "load": {"method": "fast"}},
    # roll with the rattlers' spin damped and the piston at 0.2 m/s ("set": scene overrides)
    "roll-spin": {"pack": {"method": "fast", "deposit": "roll", "spin_damping": 50.0},
                  "load": {"method": "fast", "spin_damping": 50.0},
                  "set": {"walls.top.max_speed": 0.2}},
    # roll-spin with the load stage's spin damping at 500 1/s (scenes/packed_bed_3d.toml; its
    # damping at 500 too rang the 3 200-sphere bed down faster, but slowed the full bed's
    # piston approach: docs/speed-accuracy.md, section 5)
    "roll-spin-500": {"pack": {"method": "fast", "deposit": "roll", "spin_damping": 50.0},
                      "load": {"method": "fast", "spin_damping": 500.0},
                      "set": {"walls.top.max_speed": 0.2}},
    # = fast, spelled out (the runs of the docs were made with it before fast was named)
    "drop+steps": {"pack": {"method": "dynamic", "deposit": "drop", "step_fraction": 1.0},
                   "load": {"method": "dynamic", "step_fraction": 0.6}},
}


def static_case(bed: str, label: str, seed: int, out: Path) -> dict:
    """Pack + load + the scene's heat stage of one static-stage route and seed (cached JSON):
    steps and wall time of each stage, coordination number Z, the vertical wall force balance
    and the piston error of the loaded bed, the contact force distribution and k_eff."""
    path = out / "static" / f"{bed}_{label}_{seed}.json"
    if path.is_file():
        return dict(json.loads(path.read_text()), _fn=str(path.with_suffix(".fn.npy")))
    path.parent.mkdir(parents=True, exist_ok=True)
    scene = tp.load_scene(SCENES[bed]).with_overrides(OVERRIDES.get(bed, {}))
    stages = []
    for s in scene.resolved["stages"]:
        s = {k: v for k, v in s.items() if v is not None}
        s.update(STATIC[label].get(s["kind"], {}))
        stages.append(s)
    sc = scene.replace(seed=seed, stages=stages).with_overrides(STATIC[label].get("set", {}))
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as warned:
        warnings.simplefilter("always")
        sim = tp.Simulation(sc)
        build = time.perf_counter() - t0
        for st in ("pack", "load"):
            sim.run_stage(st)
        c = sim.contacts()
        wf = sim.walls()["force"]
        frames = []
        sim.on_frame(lambda s, f: frames.append((s.heat_time, f["T"].copy())))
        sim.run_stage("heat")
    top = sc.walls["top"].load
    fn = c["fn"]
    mech = {s: sim.stage_log[s] for s in ("pack", "load")}
    row = dict(bed=bed, setting=label, seed=seed, n=sim.n, build=build,
               **{f"{s}_{k}": mech[s][k] for s in mech for k in ("steps", "wall_time",
                                                                  "converged")},
               steps=sum(m["steps"] for m in mech.values()),
               wall=sum(m["wall_time"] for m in mech.values()),
               converged=all(m["converged"] for m in mech.values()),
               coordination=2.0 * len(fn) / sim.n,
               balance=float((wf[:, -1].sum() - sim.weight) / (sim.weight + top)),
               piston_err=float(-wf[-1, -1] / top - 1.0),
               fn_mean=float(fn.mean()), fn_cv=float(fn.std() / fn.mean()),
               fn_q=[float(q) for q in np.quantile(fn / fn.mean(), [0.1, 0.5, 0.9, 0.99])],
               k_eff=k_eff(sim, frames), heat_wall=sim.stage_log["heat"]["wall_time"],
               warnings=[str(w.message) for w in warned])
    np.save(path.with_suffix(".fn.npy"), fn)
    path.write_text(json.dumps(row, indent=1, default=float))
    return dict(row, _fn=str(path.with_suffix(".fn.npy")))


def static(out: Path, beds, labels, seeds) -> list[dict]:
    rows = []
    for bed in beds:
        print(f"\n## static stages ({bed})", flush=True)
        for label in labels:
            for seed in seeds:
                r = static_case(bed, label, seed, out)
                rows.append(r)
                print(f"  {label:10s} seed {seed}: pack {r['pack_steps']:7d} steps "
                      f"{r['pack_wall_time']:6.1f} s, load {r['load_steps']:7d} steps "
                      f"{r['load_wall_time']:6.1f} s, conv {r['converged']} Z "
                      f"{r['coordination']:.3f} balance {r['balance']:+.1e} piston "
                      f"{r['piston_err']:+.1e} <fn> {r['fn_mean']:.4g} N cv {r['fn_cv']:.3f} "
                      f"k_eff {r['k_eff']:.4g}", flush=True)
    return rows


def summarise_static(rows) -> str:
    """Markdown table of the static routes per bed: seed means (and spreads) against the
    dynamic route's seed mean; the dynamic k_eff seed spread is the noise floor. fn quantiles
    are of fn / <fn> over all contacts of the loaded bed; KS: the largest distance between the
    pooled fn / <fn> distributions of the route and of dynamic."""
    out = []
    for bed in dict.fromkeys(r["bed"] for r in rows):
        rb = [r for r in rows if r["bed"] == bed]
        ref = [r for r in rb if r["setting"] == "dynamic"]
        if not ref:
            continue
        mean = lambda rs, k: float(np.mean([r[k] for r in rs]))  # noqa: E731
        sd = lambda rs, k: float(np.std([r[k] for r in rs], ddof=1)) if len(rs) > 1 \
            else float("nan")  # noqa: E731
        k0, z0 = mean(ref, "k_eff"), mean(ref, "coordination")
        out.append(f"\n{bed}: dynamic k_eff seed spread (noise) "
                   f"{sd(ref, 'k_eff') / k0:.1%} over {len(ref)} seeds\n")

        def pooled(rs):
            return np.sort(np.concatenate([np.load(r["_fn"]) / r["fn_mean"] for r in rs]))
        f0 = pooled(ref)
        out.append("| route | seeds | pack steps | load steps | pack + load wall (s) | Z | "
                   "wall balance max | piston error max | <fn> (N) | cv fn | fn/<fn> q10 / "
                   "q50 / q90 / q99 | KS vs dynamic | k_eff (W/(m K)) | k_eff vs dynamic |")
        out.append("|" + "---|" * 14)
        for label in dict.fromkeys(r["setting"] for r in rb):
            rs = [r for r in rb if r["setting"] == label]
            f = pooled(rs)
            grid = np.concatenate([f, f0])
            ks = float(np.max(np.abs(np.searchsorted(f, grid, "right") / len(f)
                                     - np.searchsorted(f0, grid, "right") / len(f0))))
            q = np.mean([r["fn_q"] for r in rs], axis=0)
            out.append(
                f"| {label} | {','.join(str(r['seed']) for r in rs)} | "
                f"{mean(rs, 'pack_steps'):.0f} | {mean(rs, 'load_steps'):.0f} | "
                f"{mean(rs, 'wall'):.0f} | {mean(rs, 'coordination'):.3f} "
                f"({mean(rs, 'coordination') / z0 - 1:+.1%}) | "
                f"{max(abs(r['balance']) for r in rs):.1e} | "
                f"{max(abs(r['piston_err']) for r in rs):.1e} | {mean(rs, 'fn_mean'):.4g} | "
                f"{mean(rs, 'fn_cv'):.3f} | {' / '.join(f'{v:.2f}' for v in q)} | {ks:.3f} | "
                f"{mean(rs, 'k_eff'):.4g} +- {sd(rs, 'k_eff'):.2g} | "
                f"{mean(rs, 'k_eff') / k0 - 1:+.1%} |")
    return "\n".join(out)


def summarise_mechanics(rows):
    ref = [r for r in rows if r["setting"] == MECHANICS[0][0]]
    k0, z0, f0 = (np.mean([r[k] for r in ref]) for k in ("k_eff", "coordination", "fn_mean"))
    noise = np.std([r["k_eff"] for r in ref], ddof=1) / k0 if len(ref) > 1 else float("nan")
    out = []
    for label, _ in MECHANICS:
        rs = [r for r in rows if r["setting"] == label and "error" not in r]
        bad = [r for r in rows if r["setting"] == label and "error" in r]
        if bad and not rs:
            out.append(dict(setting=label, failed=f"{len(bad)}/{len(bad)}: "
                            + bad[0]["error"].split(": ", 1)[-1][:120]))
            continue
        if not rs:
            continue
        out.append(dict(setting=label, wall=np.mean([r["wall"] for r in rs]),
                        steps=np.mean([r["steps"] for r in rs]),
                        converged=f"{sum(r['converged'] for r in rs)}/{len(rs)}",
                        dZ=np.mean([r["coordination"] for r in rs]) / z0 - 1,
                        dfn=np.mean([r["fn_mean"] for r in rs]) / f0 - 1,
                        dk=np.mean([r["k_eff"] for r in rs]) / k0 - 1, noise=noise))
    return out


def plot(rows, path: Path):
    plt = analysis.pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    marks = {"euler": ("o", "C0"), "rkl2": ("s", "C1"), "implicit_euler": ("v", "C2"),
             "crank_nicolson": ("^", "C3"), "exponential": ("D", "C4")}
    for bed, fill, ls in (("quickstart", "none", ":"), ("paper", None, "-")):
        for fam, (m, col) in marks.items():
            rs = sorted((r for r in rows if r["bed"] == bed and r["setting"].startswith(fam + " ")),
                        key=lambda r: r["wall"])
            if rs:
                ax.loglog([r["wall"] for r in rs], [r["max_err"] for r in rs], m, ls=ls,
                          color=col, mfc=fill or col, label=f"{fam} ({bed})")
    ax.axhline(1e-2, color="k", lw=0.8, ls=":")
    ax.axvline(10.0, color="k", lw=0.8, ls=":")
    ax.set_xlabel("heat stage wall time (s)")
    ax.set_ylabel("max |T - T_ref| / (T_wall - T_0)")
    ax.set_title("Frozen heat stage through the slowest mode's decay time\n(open: quickstart "
                 "450, exact reference; filled: paper bed 20k, exponential 1e-12 reference)", fontsize=9)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return analysis.save_figure(fig, path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--parts", default="thermal,mechanics")
    ap.add_argument("--beds", default=None, help="thermal beds (default quickstart; with "
                    "--paper also the paper bed)")
    ap.add_argument("--paper", action="store_true", help="include the 20k paper bed")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--only", default=None, help="comma-separated substrings: run only the "
                    "settings whose label contains one")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--routes", default="dynamic,fire", help="static part: pack/load routes "
                    f"({', '.join(STATIC)})")
    ap.add_argument("--static-seeds", default="1,2,3", help="static part: scene seeds")
    ap.add_argument("--out", default=str(ROOT / "outputs" / "bench" / "tradeoff"))
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    runtime.init("cpu", a.threads)
    beds = a.beds.split(",") if a.beds else ["quickstart"] + (["paper"] if a.paper else [])
    result = {}
    parts = a.parts.split(",")
    if "thermal" in parts:
        rows = []
        for bed in beds:
            rows += thermal(bed, out, a.only.split(",") if a.only else None)
        result["thermal"] = rows
        print("\n" + table(rows, [
            ("bed", lambda r: r["bed"]), ("setting", lambda r: r["setting"]),
            ("steps", lambda r: f"{r['steps']}"), ("wall (s)", lambda r: f"{r['wall']:.2f}"),
            ("max err", lambda r: f"{r['max_err']:.1e}"), ("rms err", lambda r: f"{r['rms_err']:.1e}"),
            ("k_eff err", lambda r: f"{r['k_eff_err']:.1e}"),
            ("final err", lambda r: f"{r['final_err']:.1e}"),
            ("CG its / RKL2 s / Krylov solves", lambda r: f"{r['cg'] or r['stages'] or '-'}")]))
        print("plot:", ", ".join(plot(rows, out / "thermal_tradeoff.png")))
    if "mechanics" in parts:
        rows = mechanics(out, a.seeds, a.only.split(",") if a.only else None)
        result["mechanics"] = rows
        summ = summarise_mechanics(rows)
        result["mechanics_summary"] = summ
        print(f"\nnoise floor (reference k_eff seed spread): {summ[0]['noise']:.1e}")
        def cell(key, fmt):
            return lambda r: "-" if key not in r else format(r[key], fmt)

        print(table(summ, [
            ("setting", lambda r: r["setting"]), ("pack+load wall (s)", cell("wall", ".1f")),
            ("steps", cell("steps", ".0f")),
            ("converged", lambda r: r.get("converged") or "failed " + r.get("failed", "")),
            ("coordination", cell("dZ", "+.1%")), ("mean force", cell("dfn", "+.1%")),
            ("k_eff", cell("dk", "+.1%"))]))
    if "static" in parts:
        seeds = [int(x) for x in a.static_seeds.split(",")]
        result["static"] = static(out, beds, a.routes.split(","), seeds)
        print(summarise_static(result["static"]))
    (out / "tradeoff.json").write_text(json.dumps(result, indent=1, default=float))
    print(f"\nresults: {out / 'tradeoff.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
