"""Parameter sweeps (Figure 6: k_eff against load): cases, parallel runs, resume, slope fit.

A sweep is a scene plus dotted-key value lists (``walls.top.load_kg=1,3,10``) and a number of
seeds. Each case (one value combination and one seed) runs in its own process, writes
``<out>/<case>/run.h5`` and then ``<out>/<case>/result.json`` (the EMA fit, the stage logs and
wall times). A rerun skips cases that have a result; a failed case is recorded in
``<out>/<case>/error.txt`` and reported, and the other cases keep their results. That holds
for a case whose process dies outright too (killed by a signal: the out-of-memory killer,
``kill -9``; or a crash of the interpreter): locally every case has a process of its own, so
a death loses that case only and its ``error.txt`` names the signal or exit code. Cases run
locally by default (at most ``workers`` at a time), or on a Dask cluster (``scheduler`` = the
address of a ``dask.distributed`` scheduler) for users who outgrow one machine.

Pack once: a load sweep on one packing need not settle the bed for every case.
:func:`pack_once` runs a scene's leading pack stage(s) once and writes the settled bed
(``packed.h5``) and a scene that starts from it with the remaining stages (load, heat) and the
same ``[sweep]`` table; ``tpd sweep`` on that scene then runs only the load and heat stages.
From the shell: ``tpd pack SCENE -o DIR``.

The load exponent is the slope of log k_eff against log load, fitted by least squares with a
Student-t confidence interval (Hertz point contacts alone give 1/3; the paper found 0.37).
"""

from __future__ import annotations

import itertools
import json
import math
import os
import signal
import time
from pathlib import Path

import numpy as np


def parse_set(items: list[str]) -> dict:
    """``["walls.top.load_kg=1,3,10"]`` -> ``{"walls.top.load_kg": [1, 3, 10]}``.

    Each value is read as in ``tpd run --set`` (:func:`tpd_taichi.scene.parse_value`: TOML, or
    a plain string); a TOML array (``KEY=[1, 3, 10]``) is the list itself.
    """
    from .scene import parse_value

    out = {}
    for it in items:
        k, eq, v = it.partition("=")
        if not eq or not k.strip() or not v.strip():
            raise ValueError(f"--set {it!r}: expected KEY=V1,V2,... (a dotted scene key and "
                             "its values, e.g. walls.top.load_kg=1,3,10)")
        whole = parse_value(v.strip())
        vals = whole if isinstance(whole, list) else \
            [parse_value(s.strip()) for s in v.split(",")]
        if not vals or any(x == "" for x in vals):
            raise ValueError(f"--set {it!r}: expected KEY=V1,V2,... (an empty value)")
        out[k.strip()] = vals
    return out


def cases(sets: dict, seeds: int = 1, base_seed: int = 0) -> list[dict]:
    """Every combination of the value lists, times ``seeds`` seeds; each with a stable id.

    The seeds are base_seed, base_seed + 1, ... (``run_sweep`` passes the scene's own seed,
    so a sweep with one seed builds the same bed as ``tpd run`` on that scene). When ``seed``
    is itself a swept key, its values are the seeds (and ``seeds`` must be 1).
    """
    keys = list(sets)
    if "seed" in sets and seeds > 1:
        raise ValueError(f"seeds = {seeds} and 'seed' is also a swept key; give one of them")
    seed_list = [None] if "seed" in sets else range(base_seed, base_seed + seeds)
    out = []
    for combo in itertools.product(*(sets[k] for k in keys)):
        for seed in seed_list:
            over = dict(zip(keys, combo))
            cid = "_".join(f"{k.split('.')[-1]}={v}" for k, v in zip(keys, combo))
            if seed is not None:
                over["seed"] = seed
                cid += f"_seed={seed}"
            out.append({"id": cid, "overrides": over})
    return out


def _value_order(v):
    """Sort key of a swept value: numbers in numeric order, then anything else as text."""
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return (0, float(v), "")
    return (1, 0.0, str(v))


def case_order(sets: dict):
    """A sort key for case results: the swept values in numeric order (10 after 3, not
    before), key by key in the order given, then the seed."""
    keys = list(sets)

    def key(r):
        over = r.get("overrides", {})
        return tuple(_value_order(over.get(k)) for k in keys) + \
            (_value_order(over.get("seed", 0)), r.get("id", ""))
    return key


def run_case(scene_path: str, case: dict, out_dir: str, robin: bool = True,
             threads: int | None = None, arch: str = "cpu",
             max_steps: int | None = None) -> dict:
    """Run one case to its run file and EMA fit; returns (and writes) its result dict.

    The result holds the fit (alpha, k_eff with standard errors, Bi, residual rms, phi), the
    load in N, the mean contact force, and per stage its convergence, reason, steps and wall
    time (``stages``), plus the case's total wall time in s (``wall_time``) and ``max_steps``
    (the cap on each stage's steps it ran with, None for none).
    """
    import tpd_taichi as tp
    from .analysis import fit_run

    w0 = time.perf_counter()
    folder = Path(out_dir) / case["id"]
    folder.mkdir(parents=True, exist_ok=True)
    scene = tp.load_scene(scene_path).replace(**case["overrides"])
    run = folder / "run.h5"
    sim = tp.Simulation(scene, arch=arch, threads=threads, output=run, force=True,
                        max_steps=max_steps)
    sim.run()
    fit, data = fit_run(run, robin=robin)
    c = sim.contacts()
    stages = {name: dict(kind=log.get("kind"), converged=bool(log.get("converged", True)),
                         reason=str(log.get("reason", "")), steps=int(log.get("steps", 0)),
                         wall_time=float(log.get("wall_time", math.nan)))
              for name, log in sim.stage_log.items()}
    res = dict(id=case["id"], overrides=case["overrides"], alpha=fit.alpha,
               alpha_err=fit.alpha_err, k_eff=fit.k_eff, k_eff_err=fit.k_eff_err, bi=fit.bi,
               residual_rms=fit.residual_rms, phi=fit.phi,
               load_N=scene.walls["top"].load, mean_contact_force=float(np.mean(c["fn"]))
               if len(c["fn"]) else math.nan, n=sim.n, steps=sim.steps, stages=stages,
               max_steps=max_steps, wall_time=time.perf_counter() - w0)
    (folder / "result.json").write_text(json.dumps(res, indent=1))
    err = folder / "error.txt"
    if err.exists():
        err.unlink()
    return res


def _failure(out_dir, case, msg: str) -> dict:
    """Record a failed case in <out>/<case>/error.txt; returns its failure dict."""
    folder = Path(out_dir) / case["id"]
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "error.txt").write_text(msg + "\n")
    return {"id": case["id"], "overrides": case["overrides"], "error": msg}


def _safe_case(scene_path, case, out_dir, opts: dict):
    """run_case with ``opts`` (robin, threads, arch, max_steps); a failure is recorded."""
    try:
        return run_case(scene_path, case, out_dir, **opts)
    except BaseException as e:  # reported, not fatal for the sweep
        return _failure(out_dir, case, f"{type(e).__name__}: {e}")


def _case_process(scene_path, case, out_dir, opts: dict) -> None:
    """Body of a case's own worker process: the outcome goes to result.json or error.txt."""
    _safe_case(scene_path, case, out_dir, opts)


def died_message(exitcode: int | None) -> str:
    """Why a case's worker process ended without a result, from its exit code (negative:
    the signal that killed it, as multiprocessing reports it)."""
    if exitcode is not None and exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        hint = " (SIGKILL: often the out-of-memory killer)" if name == "SIGKILL" else ""
        return (f"WorkerDied: the case's worker process was killed by {name} "
                f"({-exitcode}){hint} before it wrote a result; its run.h5 is incomplete")
    return (f"WorkerDied: the case's worker process exited with code {exitcode} before it "
            "wrote a result; its run.h5 is incomplete")


def _outcome(out_dir, case, exitcode) -> dict:
    """The result of a finished case process: result.json, else error.txt, else a death."""
    folder = Path(out_dir) / case["id"]
    res, err = folder / "result.json", folder / "error.txt"
    if res.exists():  # absent when the case started: a complete result wins
        try:
            return json.loads(res.read_text())
        except ValueError:
            res.unlink()  # half-written by a worker killed mid-write
    if err.exists():
        return {"id": case["id"], "overrides": case["overrides"],
                "error": err.read_text().strip()}
    out = _failure(out_dir, case, died_message(exitcode))
    out["exitcode"] = exitcode
    return out


def _run_local(scene_path, todo, out_dir, workers, opts, progress) -> list[dict]:
    """Run the cases, each in a fresh spawned process, at most ``workers`` at a time.

    One process per case (rather than a pool of reused workers) makes a death exact to
    attribute and harmless to the others: a pool breaks as a whole when one worker is killed
    (BrokenProcessPool), losing every case in flight. The cost is one interpreter start and
    Taichi JIT per case, seconds against minutes of simulation.
    """
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")
    n = workers or max(1, min(len(todo), os.cpu_count() or 1))
    if opts.get("threads") is None:  # several cases at once: one thread each
        opts = dict(opts, threads=1 if n > 1 else None)
    queue, running, out = list(todo), {}, []
    try:
        while queue or running:
            while queue and len(running) < n:
                c = queue.pop(0)
                stale = Path(out_dir) / c["id"] / "error.txt"  # from an earlier failed run
                if stale.exists():
                    stale.unlink()
                p = ctx.Process(target=_case_process, name=f"tpd-case-{c['id']}",
                                args=(scene_path, c, str(out_dir), opts))
                p.start()
                running[p.sentinel] = (p, c)
            for s in wait(list(running)):
                p, c = running.pop(s)
                p.join()
                out.append(_outcome(out_dir, c, p.exitcode))
                if progress:
                    progress(out[-1])
    finally:  # interrupted (Ctrl-C) or failing: stop the cases still running
        for p, _ in running.values():
            p.terminate()
        for p, _ in running.values():
            p.join()
    return out


def _run_dask(scene_path, todo, out_dir, scheduler, opts, progress) -> list[dict]:
    from distributed import Client

    out = []
    opts = dict(opts, threads=opts.get("threads") or 1)
    with Client(scheduler) as client:
        futs = [client.submit(_safe_case, scene_path, c, str(out_dir), opts, pure=False)
                for c in todo]
        for c, fut in zip(todo, futs):
            try:
                out.append(fut.result())
            except Exception as e:  # e.g. KilledWorker: the task's workers died
                out.append(_outcome(out_dir, c, None) if (Path(out_dir) / c["id"] /
                                                          "result.json").exists()
                           else _failure(out_dir, c, f"WorkerDied: {type(e).__name__}: {e}"))
            if progress:
                progress(out[-1])
    return out


def run_sweep(scene_path, sets: dict, seeds: int = 1, out_dir=None, workers: int | None = None,
              scheduler: str | None = None, robin: bool = True, progress=None,
              arch: str = "cpu", threads: int | None = None,
              max_steps: int | None = None) -> dict:
    """Run every case not finished yet; returns {"results": [...], "failed": [...],
    "skipped": [...], "slope": ...} (slope None with fewer than two loads; results in the
    numeric order of the swept values). The seeds start at the scene's own seed
    (:func:`cases`). A case whose worker died is in "failed" (its error names the signal or
    exit code) like any other failure; a rerun runs the failed and unfinished cases again and
    skips the finished ones (finished with the same ``max_steps``)."""
    import tpd_taichi as tp

    scene_path = str(scene_path)
    scene = tp.load_scene(scene_path)
    if seeds > 1:
        if scene.particles.generate.kind == "file":
            raise ValueError(f"{scene_path}: seeds = {seeds}: the bed comes from a file "
                             "(particles.generate.kind = 'file'), which the seed does not "
                             "change, so the cases would be identical replicas; use seeds = 1 "
                             "(or pack one bed per seed)")
    out_dir = Path(out_dir or Path("outputs") / (Path(scene_path).stem + "_sweep"))
    out_dir.mkdir(parents=True, exist_ok=True)
    todo, done = [], []
    for c in cases(sets, seeds, base_seed=scene.seed):
        f = out_dir / c["id"] / "result.json"
        old = None
        if f.exists():
            try:
                old = json.loads(f.read_text())
            except ValueError:  # half-written
                old = None
        if old is not None and old.get("max_steps") == max_steps:
            done.append(old)
        else:
            todo.append(c)
    skipped = [r["id"] for r in done]
    new = []
    opts = dict(robin=robin, threads=threads, arch=arch, max_steps=max_steps)
    if todo:
        if scheduler:
            new = _run_dask(scene_path, todo, out_dir, scheduler, opts, progress)
        else:
            new = _run_local(scene_path, todo, out_dir, workers, opts, progress)
    order = case_order(sets)
    results = sorted(done + [r for r in new if "error" not in r], key=order)
    failed = sorted([r for r in new if "error" in r], key=order)
    out = {"results": results, "failed": failed,
           "skipped": skipped, "out_dir": str(out_dir), "slope": None}
    loads = [r["load_N"] for r in results if r.get("load_N")]
    if len(set(loads)) >= 2:
        out["slope"] = load_slope([r["load_N"] for r in results],
                                  [r["k_eff"] for r in results])
    (out_dir / "sweep.json").write_text(json.dumps(out, indent=1, default=str))
    return out


# ---------------------------------------------------------------------- pack once
PACKED = "packed.h5"


def max_overlaps(x, r, width: float, height: float) -> tuple[float, float]:
    """Largest contact overlap of a bed relative to the smaller radius: (pairs, walls)."""
    from .builder import find_pairs, pair_overlaps, wall_overlaps

    x, r = np.asarray(x, float), np.asarray(r, float)
    i, j = find_pairs(x, r)
    pair = float(np.max(pair_overlaps(x, r, i, j) / np.minimum(r[i], r[j]))) if len(i) else 0.0
    wall = float(max(np.max(wall_overlaps(x, r, (0.0, width, 0.0, height)) / r[:, None]), 0.0)) \
        if len(r) else 0.0
    return max(pair, 0.0), wall


def _toml_module():
    try:
        import tomllib
    except ImportError:  # Python 3.10
        import tomli as tomllib
    return tomllib


def _pack_fingerprint(scene, n_pack: int) -> str:
    """Hash of what the packing depends on: the resolved scene less its later stages, the
    sweep table, the output settings and the piston's load (parked during packing)."""
    import copy
    import hashlib

    d = copy.deepcopy(scene.resolved)
    d["stages"] = d.get("stages", [])[:n_pack]
    for k in ("sweep", "output", "name"):
        d.pop(k, None)
    for k in ("load_kg", "load_N", "max_speed"):
        d.get("walls", {}).get("top", {}).pop(k, None)
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()


def pack_once(scene_path, out_dir=None, threads: int | None = None, force: bool = False,
              progress: bool = False, arch: str = "cpu", max_steps: int | None = None) -> dict:
    """Settle a scene's bed once and write what a load sweep on that packing starts from.

    Runs the scene's leading pack stage(s) and writes, in ``out_dir`` (default
    ``<output.directory>/<name>_pack``):

    * ``packed.h5``: datasets x (N, 2) m, r (N,) m, T (N,) K of the settled bed, its contacts
      still compressed; attrs width, height (m), max_overlap_pair and max_overlap_wall
      (largest overlap / radius), the pack stages' converged, reason, steps, sim_time (s),
      wall_time (s), fingerprint, source;
    * ``pack_run.h5``: the pack stage's run file (frames, series);
    * ``<name>_from_pack.toml``: the scene with ``particles.generate = {kind = "file", file =
      "packed.h5", overlaps = "keep"}`` (a restart: the compressed contacts are kept, so the
      normal contact forces are those of the settled bed from the first step; velocities and
      tangential springs start from zero), the box of the packed bed, the stages after the pack
      stage(s) and the same ``[sweep]`` table: ``tpd sweep`` on it runs the load and heat stages
      only.

    An existing ``packed.h5`` made from the same scene (and the same ``max_steps``, the cap on
    the pack stage's steps: attr max_steps, -1 for none) is reused (the scene file is
    rewritten); one made with another cap is packed again; one made from a scene that packs
    differently is refused unless ``force``.

    Returns: dict(packed=path, scene=path, run=path, reused=bool, info=attrs dict).
    Raises: ValueError (no leading pack stage, a stale packed.h5), SceneError, SimulationError.
    """
    import h5py
    import tomli_w

    import tpd_taichi as tp

    scene_path = Path(scene_path)
    scene = tp.load_scene(scene_path)
    n_pack = 0
    while n_pack < len(scene.stages) and scene.stages[n_pack].kind == "pack":
        n_pack += 1
    if n_pack == 0:
        raise ValueError(f"{scene_path}: stages: the first stage is not a pack stage; nothing "
                         "to pack once")
    out_dir = Path(out_dir) if out_dir else \
        Path(scene.output["directory"]) / f"{scene.name}_pack"
    out_dir.mkdir(parents=True, exist_ok=True)
    packed, run = out_dir / PACKED, out_dir / "pack_run.h5"
    fp = _pack_fingerprint(scene, n_pack)
    cap = -1 if max_steps is None else int(max_steps)
    reused = packed.exists() and not force
    if reused:
        with h5py.File(packed, "r") as f:
            info = {k: (v.item() if hasattr(v, "item") else v) for k, v in f.attrs.items()}
        if info.get("fingerprint") != fp:
            raise ValueError(f"{packed} was packed from a different scene (its pack-relevant "
                             "keys differ); "
                             "pass force=True (--force) to pack again")
        reused = int(info.get("max_steps", -1)) == cap   # another cap: pack again
    if not reused:
        sim = tp.Simulation(scene, arch=arch, threads=threads, output=run, force=True,
                            progress=progress, max_steps=max_steps)
        try:
            logs = [sim.run_stage(st.name) for st in scene.stages[:n_pack]]
        except BaseException as e:
            sim.close(f"failed: {e}" if not isinstance(e, KeyboardInterrupt) else "interrupted")
            raise
        sim.close("complete")
        p = sim.particles()
        ov_pair, ov_wall = max_overlaps(p["x"], p["r"], sim.bed.width, sim.bed.height)
        info = dict(width=sim.bed.width, height=sim.bed.height, max_overlap_pair=ov_pair,
                    max_overlap_wall=ov_wall,
                    converged=all(bool(g.get("converged", True)) for g in logs),
                    reason="; ".join(str(g.get("reason", "")) for g in logs),
                    steps=int(sum(g.get("steps", 0) for g in logs)), sim_time=sim.time,
                    wall_time=float(sum(g.get("wall_time", 0.0) for g in logs)),
                    fingerprint=fp, source=str(scene_path.resolve()), n=sim.n,
                    tpd_version=tp.__version__, max_steps=cap)
        tmp = packed.with_suffix(".h5.tmp")
        with h5py.File(tmp, "w") as f:
            f["x"], f["r"], f["T"] = p["x"], p["r"], p["T"]
            f.attrs.update(info)
        os.replace(tmp, packed)  # a half-written file is never taken for a finished pack
    raw = _toml_module().loads(scene_path.read_text())
    raw["name"] = f"{scene.name}_from_pack"
    part = raw.setdefault("particles", {})
    for k in ("radius", "radius_spread"):  # the file gives the radii
        part.pop(k, None)
    part["generate"] = {"kind": "file", "file": PACKED, "overlaps": "keep"}
    raw["box"] = {"width": float(info["width"]), "height": float(info["height"])}
    raw["stages"] = raw.get("stages", [])[n_pack:]
    if isinstance(raw.get("sweep"), dict):
        raw["sweep"].pop("seeds", None)  # one packing: the seed no longer changes the bed
    head = (f"# Written by tpd_taichi.sweep.pack_once from {scene_path.resolve()}:\n"
            f"# the bed settled once by its pack stage ({info['wall_time']:.0f} s of wall time, "
            f"converged: {bool(info['converged'])}), its contacts kept compressed (largest overlap "
            f"{max(info['max_overlap_pair'], info['max_overlap_wall']):.2g} of the radius).\n"
            "# Run the load sweep from here: tpd sweep "
            f"{out_dir / (raw['name'] + '.toml')}\n")
    scene_out = out_dir / f"{raw['name']}.toml"
    scene_out.write_text(head + tomli_w.dumps(raw))
    tp.load_scene(scene_out)  # the written scene must be valid
    return dict(packed=str(packed), scene=str(scene_out), run=str(run), reused=reused,
                info=info)


# ---------------------------------------------------------------------- slope
def load_slope(load, k, confidence: float = 0.95) -> dict:
    """Least-squares slope of log k against log load with a Student-t confidence interval.

    Returns dict(slope, intercept, stderr, ci=(low, high), confidence, n, why): with two
    points the line goes through both and has no interval (ci and stderr nan); ``why`` then
    says so (None when the interval exists).
    """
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
    why = None if math.isfinite(half) else \
        f"the interval needs 3 or more (load, k_eff) points; got {n}"
    return dict(slope=slope, intercept=icpt, stderr=se, ci=(slope - half, slope + half),
                confidence=confidence, n=n, why=why)


def slope_figure(results: list[dict], slope: dict):
    """The Figure 6 plot (see :func:`plot_slope`) as a matplotlib Figure."""
    from .analysis import log_axis, plus_minus, pyplot
    from .scene import G_STANDARD

    plt = pyplot()
    kg = np.array([r["load_N"] for r in results]) / G_STANDARD
    k = np.array([r["k_eff"] for r in results])
    ke = np.array([r.get("k_eff_err") or 0.0 for r in results])
    fig, ax = plt.subplots(figsize=(5.6, 4.4), dpi=120)
    ax.errorbar(kg, k, yerr=ke, fmt="o", ms=4, color="k", label="simulation")
    mm = np.geomspace(kg.min() / 1.3, kg.max() * 1.3, 50)
    ff = mm * G_STANDARD
    half = 0.5 * (slope["ci"][1] - slope["ci"][0])
    conf = int(round(100 * slope.get("confidence", 0.95)))
    lab = (f"fit: slope {plus_minus(slope['slope'], half)} ({conf} %)" if math.isfinite(half)
           else f"fit: slope {slope['slope']:.2f}")
    ax.plot(mm, np.exp(slope["intercept"]) * ff ** slope["slope"], "-", color="C3", label=lab)
    gx, gy = np.exp(np.mean(np.log(kg))), np.exp(np.mean(np.log(k)))
    ax.plot(mm, gy * (mm / gx) ** (1 / 3), "--", color="0.5", label="Hertz: slope 1/3")
    ax.set_xscale("log")
    ax.set_yscale("log")
    log_axis(ax.xaxis)
    log_axis(ax.yaxis)
    ax.set_xlabel("load on the piston (kg)")
    ax.set_ylabel("k_eff (W/(m K))")
    top = ax.secondary_xaxis("top", functions=(lambda m: m * G_STANDARD,
                                               lambda f: f / G_STANDARD))
    log_axis(top.xaxis)
    top.set_xlabel("load (N)")
    ax.legend(fontsize=8, frameon=False)
    fig.tight_layout()
    return fig


def plot_slope(results: list[dict], slope: dict, path, svg: bool = False) -> list[str]:
    """Figure 6 style: k_eff against load on log-log axes (load in kg as in the paper, N on the
    top axis), the fitted slope with its confidence half-width and the Hertz 1/3 line through
    the data's centre. Writes PNG (and SVG)."""
    from .analysis import save_figure

    return save_figure(slope_figure(results, slope), path, svg)


def main(argv=None) -> int:
    """``python -m tpd_taichi.sweep pack SCENE [options]``: the same as ``tpd pack`` (see
    ``tpd pack --help``). Exit codes as ``tpd``: 0 done, 2 bad input, 3 simulation failure,
    130 interrupted."""
    import sys

    from .cli import main as tpd_main

    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] != "pack":
        print("usage: python -m tpd_taichi.sweep pack SCENE [options] (the same as tpd pack)",
              file=sys.stderr)
        return 2
    return tpd_main(argv)


if __name__ == "__main__":
    raise SystemExit(main())
