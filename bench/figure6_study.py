"""The Figure 6 question: which inputs give the paper's k_eff ~ load^0.37?

Vargas & McCarthy (AIChE J. 47(5):1052, 2001, doi:10.1002/aic.690470511) pressed a monolayer
of about 200 x 100 steel cylinders with a piston and found k_eff growing as load^0.37. On the
paper bed with gravity in the plane tpd gives 0.20 against the load (README, "Load sweeps"):
the bed's own weight (79 N) is comparable to the light loads. This script runs the settings of
docs/figure6.md (gravity in the plane or not, the load range, the bed size, the conductance
law) and prints the table of load exponents with their 95 % intervals.

Each setting is a bed (nx x ny cylinders of scenes/paper_fig6_sweep.toml), the gravity of the
pack stage and of the load + heat stages, a conductance law, loads and seeds. A bed is packed
once per (size, pack gravity, seed) with :func:`tpd_taichi.sweep.pack_once` and every load of
every setting on it runs from that packing (:func:`tpd_taichi.sweep.run_sweep`, one case at a
time, one thread). Loads are given as their paper-bed equivalent in kg: on a bed of n
cylinders the piston gets load x n / 20 000, so that load / bed weight is the paper's (the
paper bed weighs 8.05 kg, 79 N). Every bed heats 1e5 s, the paper scene's 28 h, so that the
heat front crosses the same number of rows (about 16) on every bed, with the exponential
integrator (exact in time; docs/speed-accuracy.md). k_eff is the Robin EMA fit of each run
(``tpd sweep``'s), and again without the cylinders that have no contact at all
(:func:`refit_network`: without gravity 10-15 % of the bed, which never heats in vacuum).
Without gravity the load stage runs to its max_time (see :func:`setting`), and the script
records the translational and spin kinetic energy at its end to check that the bed is at rest.

The exponent is the least-squares slope of log k_eff against log load (and against log mean
contact force), all seeds' points pooled, with its 95 % Student-t interval
(:func:`tpd_taichi.sweep.load_slope`).

Usage (run it niced; every case runs in its own process, one at a time, one thread):

    nice -n 10 python bench/figure6_study.py run                # every setting (about 1 h of CPU)
    nice -n 10 python bench/figure6_study.py run g_on g_off     # some settings
    python bench/figure6_study.py table                         # the Markdown table
    python bench/figure6_study.py plot                          # docs/figure6_*.png
    python bench/figure6_study.py refit                         # recompute the per-case extras

Results go under --out (default outputs/figure6); a rerun skips packings and cases already
done. ``table`` and ``plot`` read ``<out>/<setting>.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import tpd_taichi as tp  # noqa: E402
from tpd_taichi.sweep import load_slope, pack_once, run_sweep  # noqa: E402

try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib
import tomli_w  # noqa: E402

BASE = ROOT / "scenes" / "paper_fig6_sweep.toml"
G = 9.80665
PAPER_N = 200 * 100
PAPER = [1.0, 3.0, 10.0, 30.0, 100.0]         # paper-bed kg: the paper scene's sweep
HEAVY = [10.0, 30.0, 100.0, 300.0, 1000.0]
LIGHT = [0.1, 0.3, 1.0, 3.0, 10.0]
WIDE = [0.1, 1.0, 10.0, 100.0, 1000.0]
SEEDS = [2001, 2002]
F_REF = 0.5       # N: the power law matches the radius law's H at this contact force


def setting(bed=(100, 50), pack_g=G, g=G, law="radius", N=None, loads=PAPER, seeds=SEEDS,
            heat=1.0, load_time=None, note=""):
    """load_time: the load stage's max_time (s); default the scene's 0.2 s with gravity (the
    stage ends on its criteria long before), 0.05 s (0.08 s on the paper bed) without: there
    the kinetic-energy criterion is never met (free rattlers keep their spin, see
    docs/figure6.md), so the stage runs to its max_time and the script checks instead that
    the bed is at rest (translational kinetic energy, piston force, wall balance)."""
    if load_time is None and g == 0:
        load_time = 0.08 if bed[0] * bed[1] > 10_000 else 0.05
    return dict(bed=list(bed), pack_g=pack_g, g=g, law=law, N=N, loads=list(loads),
                seeds=list(seeds), heat=heat, load_time=load_time, note=note)


# name -> setting; the order is the table's
SETTINGS = {
    "g_on": setting(note="today's default: gravity in the plane throughout"),
    "g_on_light": setting(loads=LIGHT, seeds=SEEDS[:1], note="lighter loads (0.1-10 kg)"),
    "g_on_heavy": setting(loads=HEAVY, seeds=SEEDS[:1], note="heavier loads (10-1000 kg)"),
    "g_on_long": setting(heat=4.0, seeds=SEEDS[:1], note="4x longer heating (the front "
                         "reaches twice as high)"),
    "g_off": setting(g=0.0, note="horizontal apparatus: packed under gravity, then loaded and "
                     "heated without it"),
    "g_off_long_load": setting(g=0.0, load_time=0.1, seeds=SEEDS[:1],
                               note="horizontal, the load stage twice as long (rest check)"),
    "g_off_pack0": setting(pack_g=0.0, g=0.0, seeds=SEEDS[:1],
                           note="no gravity at all: dropped geometrically, the piston packs "
                           "the bed (one scene file)"),
    "g_off_wide": setting(g=0.0, loads=WIDE, seeds=SEEDS[:1], note="horizontal, 0.1-1000 kg"),
    "g_on_N0.50": setting(law="power", N=0.5, note="power law H = C F^0.5, gravity on"),
    "g_on_N0.60": setting(law="power", N=0.6, seeds=SEEDS[:1],
                          note="power law H = C F^0.6, gravity on"),
    "g_off_N0.37": setting(g=0.0, law="power", N=0.37, seeds=SEEDS[:1],
                           note="power law H = C F^0.37, horizontal"),
    "g_off_N0.50": setting(g=0.0, law="power", N=0.5, seeds=SEEDS[:1],
                           note="power law H = C F^0.5, horizontal"),
    "small_g_on": setting(bed=(60, 30), note="smaller bed, gravity on"),
    "small_g_off": setting(bed=(60, 30), g=0.0, note="smaller bed, horizontal"),
    "paper_g_on": setting(bed=(200, 100), seeds=SEEDS[:1], note="paper bed, gravity on "
                          "(the README's sweep, rerun)"),
    "paper_g_off": setting(bed=(200, 100), g=0.0, seeds=SEEDS[:1],
                           note="paper bed, horizontal: the shipped scene"),
}


def hertz_H(F: float, scene) -> float:
    """H = 2 k a, a = (3 F R* / (4 E*))^(1/3) between two identical cylinders (W/K)."""
    m = scene.materials[scene.particles.material]
    r = scene.particles.radius
    Es = m.youngs_modulus / (2.0 * (1.0 - m.poisson_ratio ** 2))
    return 2.0 * m.conductivity * (3.0 * F * (r / 2.0) / (4.0 * Es)) ** (1.0 / 3.0)


def cpu_s() -> float:
    """CPU seconds (user + system) of this process and its finished children."""
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def base_scene(nx: int, ny: int, pack_g: float, seed: int) -> dict:
    d = tomllib.loads(BASE.read_text())
    d.pop("sweep", None)
    d["name"] = f"fig6_{nx}x{ny}"
    d["seed"] = seed
    d["gravity"] = pack_g
    d["particles"]["generate"].update(nx=nx, ny=ny)
    d["stages"][2]["integrator"] = "exponential"
    return d


def pack(out: Path, nx, ny, pack_g, seed) -> dict:
    """Pack once (cached by pack_once: a rerun reuses packed.h5); returns pack_once's dict."""
    folder = out / "packs" / f"{nx}x{ny}_g{pack_g:g}_seed{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    sc = folder / "scene.toml"
    sc.write_text(tomli_w.dumps(base_scene(nx, ny, pack_g, seed)))
    return pack_once(sc, folder, threads=1)


def run_setting(name: str, out: Path) -> dict:
    s = SETTINGS[name]
    nx, ny = s["bed"]
    n = nx * ny
    kg = [x * n / PAPER_N for x in s["loads"]]
    res = {"name": name, "setting": s, "seeds": {}, "cpu_s": 0.0}
    c0 = cpu_s()
    for seed in s["seeds"]:
        pk = pack(out, nx, ny, s["pack_g"], seed)
        d = tomllib.loads(Path(pk["scene"]).read_text())
        d["name"] = f"fig6_{name}"
        d["gravity"] = s["g"]
        if s["load_time"]:
            d["stages"][0]["max_time"] = s["load_time"]
        d.setdefault("output", {})["velocities"] = True   # for the rest check of the load
        d["stages"][1]["duration"] = 1.0e5 * s["heat"]
        if s["law"] == "power":
            sc0 = tp.load_scene(BASE)
            C = hertz_H(F_REF, sc0) / F_REF ** s["N"]
            d.setdefault("contact", {}).update(conductance="power", power_C=C, power_N=s["N"])
        scene = Path(pk["scene"]).parent / f"{name}.toml"
        scene.write_text(tomli_w.dumps(d))
        sw = run_sweep(scene, {"walls.top.load_kg": kg}, 1, out / "cases" / name / str(seed),
                       workers=1, threads=1)
        if sw["failed"]:
            print(f"{name} seed {seed}: failed cases: {sw['failed']}", file=sys.stderr)
        cases = []
        for r in sw["results"]:
            run = Path(sw["out_dir"]) / r["id"] / "run.h5"
            extra = dict(bottom_force(run), **refit_network(run))
            cases.append(dict(load_kg=r["overrides"]["walls.top.load_kg"], load_N=r["load_N"],
                              k_eff=r["k_eff"], k_eff_err=r["k_eff_err"], bi=r["bi"],
                              residual_rms=r["residual_rms"],
                              mean_contact_force=r["mean_contact_force"],
                              load_converged=r["stages"].get("load", {}).get("converged"),
                              load_reason=r["stages"].get("load", {}).get("reason"),
                              load_steps=r["stages"].get("load", {}).get("steps"),
                              case_wall_s=r["wall_time"], **extra))
        res["seeds"][str(seed)] = dict(pack=pk["info"], cases=cases)
    old = out / f"{name}.json"   # a rerun only runs what is missing: CPU adds up
    res["cpu_s"] = cpu_s() - c0 + (json.loads(old.read_text())["cpu_s"] if old.exists() else 0)
    res["weight_N"] = weight_N(nx, ny)
    res.update(fits(res))
    (out / f"{name}.json").write_text(json.dumps(res, indent=1, default=str))
    return res


def weight_N(nx: int, ny: int) -> float:
    sc = tp.load_scene(BASE)
    m = sc.materials[sc.particles.material]
    r, L = sc.particles.radius, sc.particles.length
    return nx * ny * m.density * math.pi * r * r * L * G


def bottom_force(run: Path) -> dict:
    """From the last frame of a case: the mean normal force of the pair contacts in the
    bottom quarter of the bed (where the heat front is during the fit) and in the top
    quarter (N), the number of pair contacts and of particles without any contact (isolated
    rattlers: in vacuum they never heat); from
    the load stage's last frame: the translational kinetic energy per particle and the spin
    energy per particle (J), to check that the bed is at rest."""
    from tpd_taichi.io import frame_count, read_frame, run_context

    nfr = frame_count(run)
    fr = read_frame(run, nfr - 1)
    c, x, r = fr["contacts"], fr["x"], fr["r"]
    H = float(np.max(x[:, 1] + r))
    ym = 0.5 * (x[c["i"], 1] + x[c["j"], 1])
    fn = np.asarray(c["fn"])
    low = ym < 0.25 * H
    deg = np.bincount(np.r_[c["i"], c["j"], fr["wall_contacts"]["i"]], minlength=len(r))
    out = dict(fn_bottom=float(fn[low].mean()) if low.any() else math.nan,
               fn_top=float(fn[ym > 0.75 * H].mean()), contacts=int(len(fn)),
               rattlers=int(np.sum(deg == 0)))
    for k in range(nfr - 1, -1, -1):
        ld = read_frame(run, k)
        if ld.get("stage") == "load" and "v" in ld:
            sc = run_context(run)["scene"]
            rho = sc["materials"][sc["particles"]["material"]]["density"]
            m = rho * math.pi * r * r * sc["particles"]["length"]
            out["ke_trans"] = float(np.mean(0.5 * m * np.sum(ld["v"] ** 2, axis=1)))
            out["ke_spin"] = float(np.mean(0.25 * m * r * r * ld["omega"] ** 2))
            break
    return out


def refit_network(run: Path) -> dict:
    """The Robin EMA fit of a case without its rattlers (particles with no pair or wall contact
    in the frozen heat stage: in vacuum they never heat, and their cold cylinders pull the
    width-averaged profile away from the slab solution). Returns k_eff (W/(m K)) and the
    residual rms; phi is the solid fraction of the particles kept."""
    from tpd_taichi.analysis import cross_section, fit_frames
    from tpd_taichi.io import frame_count, read_frame, run_context

    ctx = run_context(run)
    sc = ctx["scene"]
    n = frame_count(run)
    frames = [read_frame(run, k) for k in range(n)]
    heat = [f for f in frames if f.get("stage") == "heat"]
    c, w = heat[-1]["contacts"], heat[-1]["wall_contacts"]
    N = len(heat[-1]["r"])
    deg = np.bincount(np.r_[c["i"], c["j"], w["i"]], minlength=N)
    keep = deg > 0
    sel = [dict(x=f["x"][keep], r=f["r"][keep], T=f["T"][keep], heat_time=f["heat_time"],
                stage=f["stage"]) for f in heat]
    mat = sc["materials"][sc["particles"]["material"]]
    bottom = sc["walls"]["bottom"]
    fit, _ = fit_frames(sel, cross_section(ctx["box"], 2), sc["particles"]["initial_temperature"],
                        bottom["temperature"], mat["density"] * mat["heat_capacity"],
                        t0=float(bottom.get("on_at", 0.0)), robin=True)
    return dict(k_eff_net=fit.k_eff, rms_net=fit.residual_rms, bi_net=fit.bi)


def fits(res: dict) -> dict:
    rows = [c for sd in res["seeds"].values() for c in sd["cases"]]
    out = {}
    if len({c["load_N"] for c in rows}) < 2:
        return out
    k = [c["k_eff"] for c in rows]
    for key, x in (("vs_load", "load_N"), ("vs_force", "mean_contact_force"),
                   ("vs_bottom_force", "fn_bottom")):
        out[key] = load_slope([c[x] for c in rows], k)
    if all("k_eff_net" in c for c in rows):
        k = [c["k_eff_net"] for c in rows]
        for key, x in (("vs_load_net", "load_N"), ("vs_force_net", "mean_contact_force")):
            out[key] = load_slope([c[x] for c in rows], k)
    out["per_seed_vs_load"] = {s: load_slope([c["load_N"] for c in sd["cases"]],
                                             [c["k_eff"] for c in sd["cases"]])["slope"]
                               for s, sd in res["seeds"].items() if len(sd["cases"]) > 1}
    return out


# ---------------------------------------------------------------------- table and plots
def _ci(f: dict) -> str:
    lo, hi = f["ci"]
    return f"{f['slope']:.2f} [{lo:.2f}, {hi:.2f}]" if math.isfinite(lo) else f"{f['slope']:.2f}"


def load_results(out: Path, names=None) -> list[dict]:
    got = []
    for name in names or SETTINGS:
        p = out / f"{name}.json"
        if p.exists():
            r = json.loads(p.read_text())
            r.update(fits(r))   # refit from the stored points (the fit code may have moved)
            got.append(r)
    return got


def table(out: Path, names=None) -> str:
    """The Markdown table of docs/figure6.md: one row per setting, the exponents (pooled
    seeds, 95 % interval) of the sweep's fit (every particle, as tpd sweep) and of the fit
    of the conducting particles only (isolated particles left out, refit_network)."""
    lines = ["| setting | bed | g: pack / load + heat (m/s^2) | conductance | loads (paper kg) "
             "| load / bed weight | seeds | isolated particles | exponent vs load: all "
             "particles (tpd sweep) | vs mean contact force: all | vs load: conducting only "
             "| vs mean contact force: conducting only | CPU (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in load_results(out, names):
        s = r["setting"]
        law = "Hertz 2 k a" if s["law"] == "radius" else f"power, N = {s['N']:g}"
        w_kg = r["weight_N"] / G
        n = s["bed"][0] * s["bed"][1]
        lo, hi = min(s["loads"]), max(s["loads"])
        ratio = f"{lo * n / PAPER_N / w_kg:.2g}-{hi * n / PAPER_N / w_kg:.3g}"
        heat = "" if s["heat"] == 1.0 else f" (heat x{s['heat']:g})"
        iso = [c["rattlers"] / n for sd in r["seeds"].values() for c in sd["cases"]]
        net = [_ci(r[k]) if k in r else "-" for k in ("vs_load_net", "vs_force_net")]
        lines.append(
            f"| `{r['name']}`{heat} | {s['bed'][0]} x {s['bed'][1]} | {s['pack_g']:.2f} / "
            f"{s['g']:.2f} | {law} | {lo:g}-{hi:g} | {ratio} | {len(r['seeds'])} | "
            f"{100 * min(iso):.1f}-{100 * max(iso):.1f} % | "
            f"{_ci(r['vs_load'])} | {_ci(r['vs_force'])} | {net[0]} | {net[1]} | "
            f"{r['cpu_s']:.0f} |")
    return "\n".join(lines)


def plot(out: Path, docs: Path) -> list[str]:
    from tpd_taichi.analysis import log_axis, pyplot

    plt = pyplot()
    res = {r["name"]: r for r in load_results(out)}
    written = []

    def panel(ax, names, title, x="paper_kg", norm=True):
        for i, nm in enumerate(names):
            if nm not in res:
                continue
            r = res[nm]
            n = r["setting"]["bed"][0] * r["setting"]["bed"][1]
            rows = [c for sd in r["seeds"].values() for c in sd["cases"]]
            xs = np.array([c["load_kg"] * PAPER_N / n for c in rows]) if x == "paper_kg" else \
                np.array([c["load_N"] for c in rows]) / r["weight_N"]
            net = "vs_load_net" in r   # the fit of the conducting particles (refit_network)
            k = np.array([c["k_eff_net" if net else "k_eff"] for c in rows])
            k0 = np.exp(np.mean(np.log(k))) if norm else 1.0   # its own geometric mean
            f = r["vs_load_net" if net else "vs_load"]
            lab = f"{nm}: {f['slope']:.2f}"
            if math.isfinite(f["ci"][0]):
                lab += f" [{f['ci'][0]:.2f}, {f['ci'][1]:.2f}]"
            ax.plot(xs, k / k0, "o", ms=4, color=f"C{i}", label=lab)
            xx = np.geomspace(xs.min(), xs.max(), 20)
            ax.plot(xx, np.exp(f["intercept"]) * (xx * (r["weight_N"] if x == "ratio" else
                                                         G * n / PAPER_N)) ** f["slope"] / k0,
                    "-", lw=1, color=f"C{i}")
        ax.set_xscale("log")
        ax.set_yscale("log")
        if x == "paper_kg":
            log_axis(ax.xaxis)
        log_axis(ax.yaxis)
        ax.set_xlabel("piston load, paper-bed equivalent (kg)" if x == "paper_kg" else
                      "piston load / bed weight")
        ax.set_ylabel("k_eff / its geometric mean" if norm else "k_eff (W/(m K))")
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=7, frameon=False, title="exponent vs load [95 %], conducting "
                  "particles",
                  title_fontsize=7)

    def save(fig, name):
        p = docs / name
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(str(p))

    fig, ax = plt.subplots(figsize=(5.2, 4.0))
    panel(ax, ["g_on", "g_off", "small_g_on", "small_g_off", "paper_g_on", "paper_g_off"],
          "gravity in the plane or not (Hertz point contacts)")
    _guide(ax, 0.37, "0.37 (paper)", ":", 0.5, "bottom")
    _guide(ax, 1 / 3, "1/3 (Hertz)", "--", 0.5, "top")
    save(fig, "figure6_gravity.png")

    fig, ax = plt.subplots(figsize=(5.2, 4.0))
    panel(ax, ["g_on_light", "g_on", "g_on_heavy", "g_on_long", "g_off_wide"],
          "load range relative to the bed weight (100 x 50, seed 2001)", x="ratio",
          norm=False)
    _guide(ax, 1 / 3, "1/3 (Hertz)", "--", 0.03)
    save(fig, "figure6_loads.png")

    fig, ax = plt.subplots(figsize=(5.2, 4.0))
    panel(ax, ["g_on", "g_on_N0.50", "g_on_N0.60", "g_off", "g_off_N0.37", "g_off_N0.50"],
          "conductance law H = C F^N (100 x 50)", norm=False)
    _guide(ax, 0.37, "0.37 (paper)", ":", 0.015)
    save(fig, "figure6_power.png")
    return written


def _guide(ax, slope, label, style, y0, va="bottom"):
    """A dashed line of the given slope through y0 at the middle of the x range, labelled."""
    x0, x1 = ax.get_xlim()
    xx = np.geomspace(x0 * 1.1, x1 / 1.1, 10)
    xm = math.sqrt(x0 * x1)
    ax.plot(xx, y0 * (xx / xm) ** slope, style, color="0.5", lw=1)
    ax.annotate(label, (xx[-1], y0 * (xx[-1] / xm) ** slope), fontsize=7, color="0.4",
                ha="right", va=va)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("what", choices=("run", "refit", "table", "plot", "list"))
    ap.add_argument("names", nargs="*", help="settings (default: all)")
    ap.add_argument("--out", default=str(ROOT / "outputs" / "figure6"))
    ap.add_argument("--docs", default=str(ROOT / "docs"))
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    bad = [n for n in a.names if n not in SETTINGS]
    if bad:
        ap.error(f"unknown settings {bad}; known: {list(SETTINGS)}")
    if a.what == "list":
        for k, s in SETTINGS.items():
            print(f"{k:14s} {s['note']}")
    elif a.what == "run":
        from tpd_taichi import runtime

        runtime.init("cpu", threads=1)
        for name in a.names or SETTINGS:
            t0 = time.time()
            r = run_setting(name, out)
            print(f"{name}: vs load {_ci(r['vs_load'])}, vs force {_ci(r['vs_force'])}, "
                  f"{r['cpu_s']:.0f} s CPU, {time.time() - t0:.0f} s wall", flush=True)
        print(table(out, a.names or None))
    elif a.what == "refit":  # (re)compute the per-case extras of stored results
        for name in a.names or SETTINGS:
            p = out / f"{name}.json"
            if not p.exists():
                continue
            r = json.loads(p.read_text())
            for seed, sd in r["seeds"].items():
                ids = {c["load_kg"]: c for c in sd["cases"]}
                for kg, c in ids.items():
                    run = out / "cases" / name / seed / f"load_kg={kg}_seed={seed}" / "run.h5"
                    c.update(bottom_force(run), **refit_network(run))
            r.update(fits(r))
            p.write_text(json.dumps(r, indent=1, default=str))
            print(name, _ci(r["vs_load_net"]))
    elif a.what == "table":
        print(table(out, a.names or None))
    else:
        for p in plot(out, Path(a.docs)):
            print(p)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
