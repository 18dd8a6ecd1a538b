"""Parameter sweeps (Figure 6: k_eff against load): cases, parallel runs, resume, slope fit.

A sweep is a scene plus dotted-key value lists (``walls.top.load_kg=1,3,10``) and a number of
seeds. Each case (one value combination and one seed) runs in its own process, writes
``<out>/<case>/run.h5`` and then ``<out>/<case>/result.json`` (the EMA fit). A rerun skips
cases that have a result; a failed case is recorded in ``<out>/<case>/error.txt`` and reported,
and the other cases keep their results. Cases run in a local process pool by default, or on a
Dask cluster (``scheduler`` = the address of a ``dask.distributed`` scheduler) for users who
outgrow one machine.

The load exponent is the slope of log k_eff against log load, fitted by least squares with a
Student-t confidence interval (Hertz point contacts alone give 1/3; the paper found 0.37).
"""

from __future__ import annotations

import itertools
import json
import math
import os
from pathlib import Path

import numpy as np


def parse_set(items: list[str]) -> dict:
    """``["walls.top.load_kg=1,3,10"]`` -> ``{"walls.top.load_kg": [1.0, 3.0, 10.0]}``."""
    out = {}
    for it in items:
        if "=" not in it:
            raise ValueError(f"--set {it!r}: expected KEY=V1,V2,...")
        k, v = it.split("=", 1)
        vals = []
        for s in v.split(","):
            s = s.strip()
            try:
                vals.append(int(s) if s.lstrip("-").isdigit() else float(s))
            except ValueError:
                vals.append(s)
        if not vals or not k.strip():
            raise ValueError(f"--set {it!r}: expected KEY=V1,V2,...")
        out[k.strip()] = vals
    return out


def cases(sets: dict, seeds: int) -> list[dict]:
    """Every combination of the value lists, times seeds 0..seeds-1; each with a stable id."""
    keys = list(sets)
    out = []
    for combo in itertools.product(*(sets[k] for k in keys)):
        for seed in range(seeds):
            over = dict(zip(keys, combo))
            over["seed"] = seed
            cid = "_".join(f"{k.split('.')[-1]}={v}" for k, v in zip(keys, combo)) + \
                f"_seed={seed}"
            out.append({"id": cid, "overrides": over})
    return out


def run_case(scene_path: str, case: dict, out_dir: str, robin: bool = True,
             threads: int | None = None) -> dict:
    """Run one case to its run file and EMA fit; returns (and writes) its result dict."""
    import tpd_taichi as tp
    from .analysis import fit_run

    folder = Path(out_dir) / case["id"]
    folder.mkdir(parents=True, exist_ok=True)
    scene = tp.load_scene(scene_path).replace(**case["overrides"])
    run = folder / "run.h5"
    sim = tp.Simulation(scene, threads=threads, output=run, force=True)
    sim.run()
    fit, data = fit_run(run, robin=robin)
    c = sim.contacts()
    res = dict(id=case["id"], overrides=case["overrides"], alpha=fit.alpha,
               alpha_err=fit.alpha_err, k_eff=fit.k_eff, k_eff_err=fit.k_eff_err, bi=fit.bi,
               residual_rms=fit.residual_rms, phi=fit.phi,
               load_N=scene.walls["top"].load, mean_contact_force=float(np.mean(c["fn"]))
               if len(c["fn"]) else math.nan, n=sim.n, steps=sim.steps)
    (folder / "result.json").write_text(json.dumps(res, indent=1))
    err = folder / "error.txt"
    if err.exists():
        err.unlink()
    return res


def _safe_case(scene_path, case, out_dir, robin, threads):
    try:
        return run_case(scene_path, case, out_dir, robin, threads)
    except BaseException as e:  # reported, not fatal for the sweep
        folder = Path(out_dir) / case["id"]
        folder.mkdir(parents=True, exist_ok=True)
        msg = f"{type(e).__name__}: {e}"
        (folder / "error.txt").write_text(msg + "\n")
        return {"id": case["id"], "overrides": case["overrides"], "error": msg}


def run_sweep(scene_path, sets: dict, seeds: int = 1, out_dir=None, workers: int | None = None,
              scheduler: str | None = None, robin: bool = True, progress=None) -> dict:
    """Run every case not finished yet; returns {"results": [...], "failed": [...],
    "skipped": [...], "slope": ...} (slope None with fewer than two loads)."""
    scene_path = str(scene_path)
    out_dir = Path(out_dir or Path("outputs") / (Path(scene_path).stem + "_sweep"))
    out_dir.mkdir(parents=True, exist_ok=True)
    todo, done = [], []
    for c in cases(sets, seeds):
        f = out_dir / c["id"] / "result.json"
        if f.exists():
            done.append(json.loads(f.read_text()))
        else:
            todo.append(c)
    skipped = [r["id"] for r in done]
    new = []
    if todo:
        if scheduler:
            from distributed import Client

            with Client(scheduler) as client:
                futs = [client.submit(_safe_case, scene_path, c, str(out_dir), robin, 1,
                                      pure=False) for c in todo]
                for fut in futs:
                    new.append(fut.result())
                    if progress:
                        progress(new[-1])
        else:
            import concurrent.futures as cf
            import multiprocessing as mp

            n = workers or max(1, min(len(todo), os.cpu_count() or 1))
            threads = 1 if n > 1 else None
            with cf.ProcessPoolExecutor(n, mp_context=mp.get_context("spawn")) as ex:
                futs = [ex.submit(_safe_case, scene_path, c, str(out_dir), robin, threads)
                        for c in todo]
                for fut in cf.as_completed(futs):
                    new.append(fut.result())
                    if progress:
                        progress(new[-1])
    results = done + [r for r in new if "error" not in r]
    failed = [r for r in new if "error" in r]
    out = {"results": sorted(results, key=lambda r: r["id"]), "failed": failed,
           "skipped": skipped, "out_dir": str(out_dir), "slope": None}
    loads = [r["load_N"] for r in results if r.get("load_N")]
    if len(set(loads)) >= 2:
        out["slope"] = load_slope([r["load_N"] for r in results],
                                  [r["k_eff"] for r in results])
    (out_dir / "sweep.json").write_text(json.dumps(out, indent=1, default=str))
    return out


def load_slope(load, k, confidence: float = 0.95) -> dict:
    """Least-squares slope of log k against log load with a Student-t confidence interval."""
    from scipy import stats

    x, y = np.log(np.asarray(load, float)), np.log(np.asarray(k, float))
    n = len(x)
    A = np.vstack([x, np.ones(n)]).T
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    slope, icpt = float(coef[0]), float(coef[1])
    if n > 2:
        resid = y - A @ coef
        s2 = float(resid @ resid) / (n - 2)
        se = math.sqrt(s2 / float(((x - x.mean()) ** 2).sum())) if np.ptp(x) > 0 else math.nan
        half = float(stats.t.ppf(0.5 + confidence / 2, n - 2)) * se
    else:
        se = half = math.nan
    return dict(slope=slope, intercept=icpt, stderr=se, ci=(slope - half, slope + half),
                confidence=confidence, n=n)


def plot_slope(results: list[dict], slope: dict, path, svg: bool = False) -> list[str]:
    """Figure 6 style: k_eff against load on log-log axes, the fitted slope with its interval
    and the Hertz 1/3 line through the data's centre."""
    from .analysis import pyplot, save_figure

    plt = pyplot()
    F = np.array([r["load_N"] for r in results])
    k = np.array([r["k_eff"] for r in results])
    ke = np.array([r.get("k_eff_err") or 0.0 for r in results])
    fig, ax = plt.subplots(figsize=(5.6, 4.4), dpi=120)
    ax.errorbar(F, k, yerr=ke, fmt="o", ms=4, color="k", label="simulation")
    ff = np.geomspace(F.min() / 1.3, F.max() * 1.3, 50)
    ax.plot(ff, np.exp(slope["intercept"]) * ff ** slope["slope"], "-", color="C3",
            label=f"fit: slope {slope['slope']:.3f} [{slope['ci'][0]:.3f}, {slope['ci'][1]:.3f}]")
    gx, gy = np.exp(np.mean(np.log(F))), np.exp(np.mean(np.log(k)))
    ax.plot(ff, gy * (ff / gx) ** (1 / 3), "--", color="0.5", label="Hertz: slope 1/3")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("load on the piston (N)")
    ax.set_ylabel("k_eff (W/(m K))")
    ax.legend(fontsize=8)
    return save_figure(fig, path, svg)
