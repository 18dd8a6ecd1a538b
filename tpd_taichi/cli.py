"""Command line: ``tpd run``, ``tpd resume``, ``tpd validate``, ``tpd info`` and the rest.

``tpd export RUN.h5 --format xdmf|vtk|lammps-dump|csv`` writes a run file for ParaView, VisIt,
OVITO or a spreadsheet (see :mod:`tpd_taichi.export`).

Exit codes: 0 done, 2 bad input (scene, arguments, files), 3 simulation failure (or a run file
that cannot be written), 130 interrupted (Ctrl-C), 143 terminated (SIGTERM), 141 stdout closed by its reader (a pipe into ``head``; nothing is printed about it).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import signal
import sys
import time
import warnings
from pathlib import Path

from . import __version__
from .scene import SceneError, load_scene, parse_assignment

EXIT_OK, EXIT_INPUT, EXIT_SIM = 0, 2, 3
EXIT_INTERRUPT, EXIT_TERM = 130, 143  # Ctrl-C, SIGTERM (128 + signal number)


class Terminated(KeyboardInterrupt):
    """SIGTERM, turned into an interruption so a run ends as on Ctrl-C (status
    "interrupted", the run file closed and readable)."""


_TERM = {"seen": False}


def _check_term(sim, stage) -> None:
    """A tick hook: a SIGTERM whose exception Python discarded (it can arrive inside a
    finaliser or weakref callback, where exceptions are only printed) still ends the run at
    the next chunk of steps."""
    if _TERM["seen"]:
        raise Terminated()


@contextlib.contextmanager
def _sigterm_interrupts():
    """While a run is in progress, SIGTERM raises Terminated in the main thread (and is
    remembered, see :func:`_check_term`)."""
    def handler(signum, frame):
        _TERM["seen"] = True
        f = frame
        while f is not None:  # in a finaliser or weakref callback Python would only print it
            if f.f_code.co_name == "__del__" or \
                    f.f_code.co_filename.endswith(("weakref.py", "_weakrefset.py")):
                return        # _check_term raises it at the next chunk of steps
            f = f.f_back
        raise Terminated()

    _TERM["seen"] = False
    try:
        old = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread (e.g. called from a worker thread)
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


EXIT_PIPE = 128 + 13  # stdout closed under us (`tpd info RUN.h5 | head -1`), as for SIGPIPE
DEFAULT_SCENE = Path(__file__).resolve().parent / "scenes" / "quickstart.toml"


def _err(msg: str) -> None:
    print(f"tpd: error: {msg}", file=sys.stderr)


def _default_scene() -> Path:
    """The quickstart scene: ./scenes/quickstart.toml in a checkout, else the packaged copy."""
    local = Path("scenes/quickstart.toml")
    return local if local.is_file() else DEFAULT_SCENE


def _load(path, sets):
    """The scene file with the ``--set KEY=VALUE`` overrides applied and validated (a bad key
    or value is a SceneError naming it: ``scene.toml --set: key.path: ...``)."""
    scene = load_scene(path)
    if sets:
        scene = scene.with_overrides(dict(sets), source=f"{path} --set")
    return scene


def _assignment(text: str):
    """An argparse type: ``KEY=VALUE`` (the value as TOML, else a plain string)."""
    try:
        return parse_assignment(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def cmd_run(a) -> int:
    scene_path = Path(a.scene) if a.scene else _default_scene()
    if a.frames_deprecated:
        print("tpd: warning: `tpd run --frames` is deprecated (on render and analyze --frames "
              "selects frames); use --render-frames", file=sys.stderr)
    render_frames = a.render_frames or a.frames_deprecated
    try:
        scene = _load(scene_path, a.set)
    except SceneError as e:
        _err(str(e))
        return EXIT_INPUT
    out = None
    if not a.no_output:
        root = Path(a.output) if a.output else Path(scene.output["directory"]) / scene.name
        out = root / "run.h5"
        if out.exists() and not a.force:
            _err(f"{out} exists; pass --force to overwrite it (or -o DIR)")
            return EXIT_INPUT
        try:
            root.mkdir(parents=True, exist_ok=True)
            probe = root / ".tpd-write-test"
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as e:
            _err(f"output folder {root} is not writable: {e}")
            return EXIT_INPUT
    from .simulation import Simulation

    if a.view:
        from .viewer import has_display

        if not has_display():
            _err("--view: no display (DISPLAY is not set); render headless with "
                 "--render-frames, or later with `tpd render RUN.h5`")
            return EXIT_INPUT

    frames_dir = None
    if render_frames:  # checked before anything is written
        frames_dir = (root if out is not None else
                      Path(scene.output["directory"]) / scene.name) / "frames"
        old = sorted(frames_dir.glob("thermal_*.png")) if frames_dir.is_dir() else []
        if old and not a.force:
            _err(f"{frames_dir} already holds {len(old)} thermal_*.png; pass --force")
            return EXIT_INPUT

    log = (lambda *m: None) if a.quiet else (lambda *m: print(*m, file=sys.stderr))
    log(f"tpd {__version__}: scene {scene.name} ({scene_path})")
    t0 = time.perf_counter()

    def build():
        sim = Simulation(scene, arch=a.arch, threads=a.threads, output=out, force=a.force,
                         max_steps=a.max_steps, progress=not a.quiet)
        log(f"  {sim.n} particles, dt_mech = {sim.dt_mech:.3g} s "
            f"({sim.checks['dt_mech_over_rayleigh']:.2f} of the Rayleigh time), arch {sim.arch}")
        return sim

    sim, code = _simulate(a, build, out, log, frames_dir)
    if code is not None:
        return code
    _summary(sim, a, time.perf_counter() - t0)
    print(f"output: {out}" if out is not None else "output: none (--no-output)")
    if frames_dir is not None:
        print(f"frames: {frames_dir}")
    return EXIT_OK


def _simulate(a, build, out, log, frames_dir):
    """Build (``build()`` returns the Simulation) and run, turning every way a run can end
    into a message and an exit code: (sim, None) when done, else (None or sim, code)."""
    from .io import RunWriteError
    from .simulation import SimulationError

    bad_input = (FileExistsError,)
    if frames_dir is not None or getattr(a, "view", False):  # a run that draws pictures
        from .render import RenderError  # a large module: imported where it can be raised

        bad_input += (RenderError,)

    sim = None
    try:
        with _sigterm_interrupts(), warnings.catch_warnings():
            warnings.simplefilter("default")
            try:
                sim = build()
            except KeyboardInterrupt as e:
                _err(("terminated" if isinstance(e, Terminated) else "interrupted") +
                     " while building the bed; nothing was run")
                return None, EXIT_TERM if isinstance(e, Terminated) else EXIT_INTERRUPT
            sim.on_tick(_check_term)
            if getattr(a, "view", False):
                from .viewer import Viewer

                viewer = Viewer(sim, exit_at_end=True)
                sim.on_tick(viewer.tick)
            if frames_dir is not None:
                _render_while_running(sim, frames_dir)
            try:
                sim.run()
            except KeyboardInterrupt as e:
                if getattr(a, "view", False) and not isinstance(e, Terminated):
                    log("viewer closed: run interrupted")
                else:
                    what = "terminated (SIGTERM)" if isinstance(e, Terminated) else "interrupted"
                    _err(what + (f"; run file (status 'interrupted'): {out}; `tpd resume "
                                 f"{out}` continues it" if out is not None else ""))
                    return sim, EXIT_TERM if isinstance(e, Terminated) else EXIT_INTERRUPT
    except SceneError as e:
        _err(str(e))
        return sim, EXIT_INPUT
    except SimulationError as e:
        _err(str(e))
        if out is not None:
            print(f"partial run file (status 'failed'): {out}", file=sys.stderr)
        return sim, EXIT_SIM
    except RunWriteError as e:
        _err(f"{e}; the run stopped (status 'failed'); what was written before stays "
             f"readable in {out if out is not None and out.exists() else 'the .part file'}")
        return sim, EXIT_SIM
    except bad_input as e:
        _err(str(e))
        return sim, EXIT_INPUT
    return sim, None


def _summary(sim, a, wall: float) -> None:
    if a.quiet:
        return
    for name, s in sim.stage_log.items():
        rate = sim.n * s["steps"] / s["wall_time"] if s["wall_time"] > 0 else float("nan")
        print(f"  {name:<8s} {s['steps']:>9d} steps  {s['t_end'] - s['t_start']:.4g} s "
              f"simulated  {s['wall_time']:.2f} s wall  {rate:.3g} particle-steps/s  "
              f"{s['reason']}", file=sys.stderr)
    for k in ("biot_max", "dt_heat", "dt_heat_over_limit", "eq7_ratio_max",
              "slowest_mode_time", "heat_cg_iterations", "heat_rkl2_stages_max",
              "heat_dt_largest"):
        if sim.checks.get(k):
            print(f"  check {k} = {sim.checks[k]:.4g}", file=sys.stderr)
    if "heat_integrator" in sim.checks:
        print(f"  check heat_integrator = {sim.checks['heat_integrator']}", file=sys.stderr)
    print(f"done in {wall:.1f} s wall, {sim.steps} steps, "
          f"{sim.n * sim.steps / wall:.3g} particle-steps/s", file=sys.stderr)


def cmd_resume(a) -> int:
    from .simulation import Simulation

    run = Path(a.run)
    out = Path(a.output) / "run.h5" if a.output else None
    log = (lambda *m: None) if a.quiet else (lambda *m: print(*m, file=sys.stderr))
    t0 = time.perf_counter()

    def build():
        sim = Simulation.resume(run, output=out, force=a.force, arch=a.arch, threads=a.threads,
                                max_steps=a.max_steps, progress=not a.quiet)
        m = sim._resume
        where = (f"inside stage {sim.scene.stages[m['stage_index']].name!r}" if m["progress"]
                 else (f"at the start of stage {sim.scene.stages[m['stage_index']].name!r}"
                       if m["stage_index"] < len(sim.scene.stages) else "after the last stage"))
        log(f"tpd {__version__}: resuming {run} from its checkpoint {where} "
            f"(t = {sim.time:.6g} s, step {sim.steps}) into {sim.output}")
        return sim

    try:
        sim, code = _simulate(a, build, out or run, log, None)
    except (FileNotFoundError, ValueError) as e:
        _err(str(e))
        return EXIT_INPUT
    if code is not None:
        return code
    _summary(sim, a, time.perf_counter() - t0)
    print(f"output: {sim.output}")
    return EXIT_OK


def _render_while_running(sim, folder: Path) -> None:
    """Write a thermal map PNG of every frame as the run produces it."""
    from .render import thermal_map, write_png

    folder.mkdir(parents=True, exist_ok=True)
    count = [0]

    def cb(s, frame):  # the frame already holds x, T, contacts: add what a picture needs
        pic = dict(frame, r=s.bed.r, box=(s.bed.width, s.bed.height), T_range=s.T_bounds)
        write_png(thermal_map(pic), folder / f"thermal_{count[0]:05d}.png")
        count[0] += 1

    sim.on_frame(cb)


def cmd_validate(a) -> int:
    try:
        scene = _load(a.scene, a.set)
        from .builder import build_bed

        bed = build_bed(scene)
        from .builder import mechanical_step

        dt, dt_r = mechanical_step(scene, bed)
        from .builder import check_disk

        check_disk(scene, bed)  # the run file against the free space of output.directory
    except SceneError as e:
        _err(str(e))
        return EXIT_INPUT
    box = " x ".join(f"{e:.4g}" for e in bed.extent)
    print(f"{a.scene}: ok ({len(bed.r)} particles, box {box} m, "
          f"dt_mech {dt:.3g} s = {dt / dt_r:.2f} of the Rayleigh time, "
          f"stages {', '.join(s.name for s in scene.stages)})")
    return EXIT_OK


def _run_file_problem(run, e: Exception) -> str:
    """A message for a run file that cannot be read (missing, not HDF5, truncated, lacking a
    dataset)."""
    if isinstance(e, KeyError):
        what = str(e.args[0]) if e.args else str(e)
        return (f"{run}: incomplete run file: a group or dataset is missing ({what}); expected "
                "a complete tpd run file (see README, Run file layout)")
    if isinstance(e, OSError) and not Path(run).is_file():
        return f"{run}: run file not found"
    if isinstance(e, OSError):
        return (f"{run}: not a readable HDF5 run file (not HDF5, truncated or damaged: {e}); "
                "expected a run.h5 written by tpd run")
    text = str(e)
    return text if text.startswith(str(run)) else f"{run}: {text}"


def cmd_info(a) -> int:
    from .io import info

    try:
        text = info(a.run)
    except (OSError, ValueError, KeyError) as e:
        _err(_run_file_problem(a.run, e))
        return EXIT_INPUT
    print(text)
    return EXIT_OK


def cmd_export(a) -> int:
    from .export import ExportError, export_run

    try:
        res = export_run(a.run, a.format, frames=a.frames, out_dir=a.output, force=a.force)
    except ExportError as e:
        _err(str(e))
        return EXIT_INPUT
    except OSError as e:  # the output folder cannot be made or written
        where = e.filename or a.output or Path(a.run).parent / "export"
        _err(f"cannot write {where}: {e.strerror or e}")
        return EXIT_INPUT
    files = res["files"]
    print(f"exported {len(res['frames'])} frame(s) as {a.format}: " +
          (f"{files[0]}" if len(files) == 1 else
           f"{len(files)} files in {res['out_dir']} ({files[0].name} ...)"))
    return EXIT_OK


def _positive(kind, what: str, minimum=None):
    """An argparse type: a finite number of ``kind`` (int or float) > 0 (or >= minimum)."""
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            v = None
        ok = v is not None and math.isfinite(v) and (v >= minimum if minimum is not None
                                                     else v > 0)
        if not ok:
            bound = f">= {minimum}" if minimum is not None else "> 0"
            raise argparse.ArgumentTypeError(
                f"expected {'an integer' if kind is int else 'a number'} {bound} ({what}), "
                f"got {text!r}")
        return v
    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


def _size(text: str):
    try:
        w, h = (int(v) for v in text.lower().split("x"))
        if w < 64 or h < 64:
            raise ValueError
        return w, h
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT in pixels (>= 64), got "
                                         f"{text!r}") from None


def cmd_render(a) -> int:
    from .render import RenderError, render_run

    try:
        res = render_run(a.run, frames=a.frames, what=a.what, movie=a.movie, fps=a.fps,
                         size=a.size, out_dir=a.output, force=a.force, cmap=a.cmap,
                         flux_cell=a.flux_cell, progress=not a.quiet, view=a.view, at=a.at,
                         format=a.format)
    except RenderError as e:
        _err(str(e))
        return EXIT_INPUT
    except (OSError, KeyError) as e:  # an unwritable output, or a damaged frame
        if isinstance(e, OSError) and e.filename is not None:
            _err(f"cannot write {e.filename}: {e.strerror or e}")
        else:
            _err(_run_file_problem(a.run, e))
        return EXIT_INPUT
    if res["note"]:
        print(res["note"], file=sys.stderr)
    n = len(res["frames"])
    if not a.quiet:
        print(f"rendered {n} frame(s): rasterise {res['seconds_raster']:.2f} s, write/encode "
              f"{res['seconds_encode']:.2f} s", file=sys.stderr)
    first = res["files"][0]
    print(f"output: {first}" if len(res["files"]) == 1 else
          f"output: {len(res['files'])} files in {first.parent} ({first.name} ...)")
    return EXIT_OK


def cmd_view(a) -> int:
    from .simulation import SimulationError
    from .viewer import NoDisplay, view

    scene_path = Path(a.scene) if a.scene else _default_scene()
    try:
        scene = _load(scene_path, a.set)
        res = view(scene, arch=a.arch, threads=a.threads, width=a.width, save_dir=a.save_dir,
                   exit_at_end=a.exit_at_end, max_steps=a.max_steps)
    except (SceneError, NoDisplay) as e:
        _err(str(e))
        return EXIT_INPUT
    except SimulationError as e:
        _err(str(e))
        return EXIT_SIM
    print(f"viewer: {res['frames']} frames at {res['fps']:.1f} frames/s, {res['steps']} steps, "
          f"t = {res['time']:.4g} s, {res['saved']} frame(s) saved")
    return EXIT_OK


def cmd_analyze(a) -> int:
    from .analysis import fit_run, plot_profiles
    from .render import RenderError

    run = Path(a.run)
    if not run.is_file():
        _err(f"{run}: run file not found")
        return EXIT_INPUT
    try:
        fit, data = fit_run(run, frames=a.frames, robin=a.robin, bin_height=a.bin)
    except (OSError, ValueError, KeyError, RenderError) as e:
        _err(_run_file_problem(run, e))
        return EXIT_INPUT
    out_dir = Path(a.output) if a.output else run.parent
    target = out_dir / ("profiles_robin.png" if a.robin else "profiles.png")
    if target.exists() and not a.force:
        _err(f"{target} exists; pass --force to overwrite it")
        return EXIT_INPUT
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        files = plot_profiles(fit, data, target, svg=a.svg)
    except OSError as e:
        _err(f"cannot write {target}: {e}")
        return EXIT_INPUT
    bc = "Robin bottom (alpha, Bi_w fitted)" if a.robin else "fixed bottom temperature"
    print(f"EMA slab fit, {bc}, H = {fit.H * 1e3:.4g} mm, {len(data['profiles'])} frames:")
    print(f"  {fit.summary()}")
    print(f"output: {', '.join(files)}")
    return EXIT_OK


def cmd_sweep(a) -> int:
    from .sweep import cases, parse_set, plot_slope, run_sweep

    try:
        scene = load_scene(a.scene)
        sets = parse_set(a.set) if a.set else dict(scene.sweep.get("set", {}))
        seeds = a.seeds if a.seeds is not None else int(scene.sweep.get("seeds", 1))
        if not sets:
            raise ValueError("nothing to sweep: give --set KEY=V1,V2,... or a [sweep] table")
        for key, vals in sets.items():  # every case must be a valid scene before any runs
            for v in vals:
                scene.replace(**{key: v})
        cases(sets, seeds, base_seed=scene.seed)  # e.g. --seeds 3 on a swept seed
    except SceneError as e:
        _err(str(e))
        return EXIT_INPUT
    except ValueError as e:
        _err(str(e))
        return EXIT_INPUT
    out_dir = Path(a.output) if a.output else Path(scene.output["directory"]) / f"{scene.name}_sweep"

    def progress(r):
        if not a.quiet:
            tag = "FAILED " + r["error"] if "error" in r else f"k_eff = {r['k_eff']:.5g} W/(m K)"
            print(f"  {r['id']}: {tag}", file=sys.stderr, flush=True)

    try:
        res = run_sweep(a.scene, sets, seeds, out_dir, workers=a.workers,
                        scheduler=a.scheduler, robin=not a.dirichlet, progress=progress,
                        arch=a.arch, threads=a.threads, max_steps=a.max_steps)
    except ValueError as e:  # e.g. seeds > 1 on a bed from a file
        _err(str(e))
        return EXIT_INPUT
    except OSError as e:  # the output folder cannot be made or written
        _err(f"{out_dir}: {e}")
        return EXIT_INPUT
    if res["skipped"]:
        print(f"  {len(res['skipped'])} finished case(s) skipped (results kept)", file=sys.stderr)
    for r in res["results"]:
        print(f"{r['id']}: load {r['load_N']:.4g} N, k_eff = {r['k_eff']:.5g} +- "
              f"{r['k_eff_err']:.2g} W/(m K), alpha = {r['alpha']:.4g} m^2/s")
    if res["slope"]:
        sl = res["slope"]
        interval = (f"{int(sl['confidence'] * 100)} % interval [{sl['ci'][0]:.4f}, "
                    f"{sl['ci'][1]:.4f}]" if not sl.get("why") else f"no interval: {sl['why']}")
        print(f"load exponent: {sl['slope']:.4f}, {interval} ({sl['n']} cases; Hertz alone: "
              "1/3)")
        files = plot_slope(res["results"], sl, out_dir / "k_eff_vs_load.png", svg=a.svg)
        print(f"output: {', '.join(files)}")
    elif res["results"]:
        print(f"load exponent: not fitted: it needs cases at 2 or more different loads (got "
              f"{len({r['load_N'] for r in res['results']})})")
    print(f"cases in {out_dir}")
    for r in res["failed"]:
        _err(f"case {r['id']} failed: {r['error']}")
    return EXIT_SIM if res["failed"] else EXIT_OK


def cmd_pack(a) -> int:
    from .simulation import SimulationError
    from .sweep import pack_once

    try:
        res = pack_once(a.scene, a.output, threads=a.threads, force=a.force,
                        progress=not a.quiet, arch=a.arch, max_steps=a.max_steps)
    except ValueError as e:  # SceneError, no pack stage, a packed.h5 from another scene
        _err(str(e))
        return EXIT_INPUT
    except KeyboardInterrupt:
        _err("interrupted while packing")
        return EXIT_INTERRUPT
    except SimulationError as e:
        _err(str(e))
        return EXIT_SIM
    info = res["info"]
    conv = "no, stopped at --max-steps" if "--max-steps" in str(info.get("reason", "")) else \
        ("yes" if info["converged"] else "no")
    print(f"{'reused' if res['reused'] else 'packed'}: {res['packed']} ({info['n']} particles, "
          f"converged: {conv}, pack wall time {info['wall_time']:.1f} s, "
          f"largest overlap {max(info['max_overlap_pair'], info['max_overlap_wall']):.2g} of the "
          "radius)")
    print(f"scene: {res['scene']}\nnext: tpd sweep {res['scene']}")
    return EXIT_OK


def cmd_reference(a) -> int:
    from .scene import reference_markdown

    print(reference_markdown(), end="")
    return EXIT_OK


def _examples(*lines: str) -> str:
    """An epilog: 'examples:' and one command (with its comment) per line."""
    return "examples:\n" + "\n".join(f"  {ln}" for ln in lines)


def _verb(sub, name: str, help: str, description: str, examples: tuple[str, ...]):
    return sub.add_parser(name, help=help, description=description,
                          epilog=_examples(*examples),
                          formatter_class=argparse.RawDescriptionHelpFormatter)


def _arch(p) -> None:
    p.add_argument("--arch", default="cpu", choices=("cpu", "cuda", "vulkan", "gpu"),
                   help="Taichi backend (default cpu; a missing GPU falls back to the CPU with "
                   "a warning), e.g. --arch cuda")


def _threads(p, default: str = "all cores") -> None:
    p.add_argument("--threads", type=int, metavar="N",
                   help=f"CPU threads (default: {default}), e.g. --threads 2")


def _max_steps(p) -> None:
    p.add_argument("--max-steps", type=int, metavar="N",
                   help="cap the steps of each stage (a smoke test: stages stop early, marked "
                   "'stopped at --max-steps'), e.g. --max-steps 100")


def _set_one(p) -> None:
    p.add_argument("--set", action="append", type=_assignment, metavar="KEY=VALUE",
                   help="override a scene key (repeatable; dotted path, stages by index; the "
                   "value is TOML, a bare word is a string; validated like the file), e.g. "
                   "--set walls.top.load_kg=30 --set stages[2].duration=5000")


def _quiet(p, what: str = "no progress bars or summary") -> None:
    p.add_argument("--quiet", action="store_true", help=f"{what}, e.g. --quiet")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="tpd", description="Thermal Particle Dynamics in Taichi: DEM mechanics and "
        "contact conduction (Vargas & McCarthy 2001) of beds of cylinders (2-D) or "
        "spheres (3-D).",
        epilog=_examples("tpd run                                   # the quickstart scene",
                         "tpd analyze outputs/quickstart/run.h5     # its EMA fit",
                         "tpd run --help                            # options of one verb"),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"tpd {__version__}",
                   help="print the version and exit, e.g. tpd --version")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="VERB")

    r = _verb(sub, "run", "run a scene (default: the quickstart scene)",
              "Run every stage of a scene and write its run file (run.h5).",
              ("tpd run                                   # scenes/quickstart.toml",
               "tpd run scenes/paper_bed.toml --force     # the paper's bed, about 1 min",
               "tpd run scenes/quickstart.toml --set walls.top.load_kg=30 "
               "-o outputs/quickstart_30kg --force",
               "tpd run scenes/paper_bed.toml --max-steps 100 --no-output   # smoke test"))
    r.add_argument("scene", nargs="?", help="scene TOML file (default: scenes/quickstart.toml, "
                   "else the packaged copy), e.g. scenes/paper_bed.toml")
    r.add_argument("-o", "--output", metavar="DIR", help="output folder, run.h5 goes inside "
                   "(default: <output.directory>/<name>), e.g. -o outputs/trial1")
    _set_one(r)
    _arch(r)
    _threads(r)
    _max_steps(r)
    r.add_argument("--no-output", action="store_true",
                   help="write no run file, e.g. --max-steps 100 --no-output")
    r.add_argument("--force", action="store_true", help="overwrite an existing run file (and "
                   "frame images), e.g. --force")
    _quiet(r)
    r.add_argument("--view", action="store_true", help="also show the run live in a window "
                   "(needs a display), e.g. --view")
    r.add_argument("--render-frames", action="store_true", help="also render a thermal map "
                   "PNG of every saved frame into <output>/frames while running, e.g. "
                   "--render-frames")
    r.add_argument("--frames", action="store_true", dest="frames_deprecated",
                   help="deprecated alias of --render-frames (prints a warning; on render and "
                   "analyze --frames selects frames), e.g. use --render-frames")
    r.set_defaults(func=cmd_run)

    rs = _verb(sub, "resume", "continue an interrupted, failed or killed run from its last "
               "checkpoint (see output.checkpoints)",
               "Continue a stopped run from its last full-state checkpoint, bit-identically to "
               "a run that never stopped (serial CPU path).",
               ("tpd resume outputs/paper_bed/run.h5",
                "tpd resume outputs/paper_bed/run.h5 -o outputs/paper_bed_resumed --force"))
    rs.add_argument("run", help="the run file (a killed run's run.h5.part is found), e.g. "
                    "outputs/paper_bed/run.h5")
    rs.add_argument("-o", "--output", metavar="DIR", help="write the continued run to "
                    "DIR/run.h5 instead (the original is left as it is), e.g. "
                    "-o outputs/paper_bed_resumed")
    _arch(rs)
    _threads(rs)
    _max_steps(rs)
    rs.add_argument("--force", action="store_true", help="replace an existing DIR/run.h5, "
                    "e.g. --force")
    _quiet(rs)
    rs.set_defaults(func=cmd_resume)

    v = _verb(sub, "validate", "check a scene without running it",
              "Check a scene (every problem at once), build its bed, check the mechanical step "
              "and the run file's size against the free disk space.",
              ("tpd validate scenes/paper_bed.toml",
               "tpd validate scenes/quickstart.toml --set particles.generate.nx=60"))
    v.add_argument("scene", help="scene TOML file, e.g. scenes/paper_bed.toml")
    _set_one(v)
    v.set_defaults(func=cmd_validate)

    i = _verb(sub, "info", "summarise a run file",
              "Print a run file's status, stages, frames and stability checks.",
              ("tpd info outputs/quickstart/run.h5",))
    i.add_argument("run", help="run file, e.g. outputs/quickstart/run.h5")
    i.set_defaults(func=cmd_info)

    vw = _verb(sub, "view", "run a scene live in a window (needs a display)",
               "Run a scene in a Taichi GUI window. Keys: space pause, +/- speed, c chains, "
               "f flux, s save PNG, q quit.",
               ("tpd view", "tpd view scenes/paper_bed.toml --exit-at-end"))
    vw.add_argument("scene", nargs="?", help="scene TOML file (default: the quickstart scene), "
                    "e.g. scenes/paper_bed.toml")
    _set_one(vw)
    _arch(vw)
    _threads(vw)
    vw.add_argument("--width", type=_positive(int, "window width in px", 64), default=1200,
                    help="window width in px (>= 64; default 1200), e.g. --width 800")
    vw.add_argument("--save-dir", metavar="DIR", help="where s saves frames (default: "
                    "outputs/<scene name>), e.g. --save-dir outputs/shots")
    _max_steps(vw)
    vw.add_argument("--exit-at-end", action="store_true", help="close when the stages are "
                    "done, e.g. --exit-at-end")
    vw.set_defaults(func=cmd_view)

    rd = _verb(sub, "render", "render saved frames: PNGs, a panel, or a movie",
               "Render a run file's saved frames as thermal maps, force chains, heat-flow "
               "arrows, a panel of several times or a movie.",
               ("tpd render outputs/quickstart/run.h5 --force",
                "tpd render outputs/quickstart/run.h5 --what chains --frames -1 --force",
                "tpd render outputs/quickstart/run.h5 --movie outputs/quickstart/heat.mp4 "
                "--fps 15 --force"))
    rd.add_argument("run", help="run file, e.g. outputs/quickstart/run.h5")
    rd.add_argument("--frames", default=":", metavar="START:STOP:STEP",
                    help="frame selection, a Python slice or index over the saved frames "
                    "(default all), e.g. --frames -1 (the last) or --frames 2::3")
    rd.add_argument("--what", default="thermal", choices=("thermal", "chains", "flux", "panel"),
                    help="picture: thermal map (default), force chains, heat-flow arrows, or a "
                    "panel of the selected frames side by side, e.g. --what chains")
    rd.add_argument("--movie", metavar="OUT.mp4|OUT.gif", help="write one movie instead of "
                    "PNGs (GIF when ffmpeg is absent), e.g. --movie outputs/quickstart/heat.mp4")
    rd.add_argument("--fps", type=_positive(int, "frames per second"), default=10,
                    help="movie frames per second (default 10), e.g. --fps 15")
    rd.add_argument("--size", type=_size, default=(1280, 720), metavar="WxH",
                    help="image size in pixels (fonts grow with it; a panel is trimmed to its "
                    "content; default 1280x720), e.g. --size 1920x540")
    rd.add_argument("--cmap", default="inferno", help="matplotlib colormap (default inferno), "
                    "e.g. --cmap viridis")
    rd.add_argument("--flux-cell", type=_positive(float, "cell size in m"), metavar="M",
                    help="average the heat-flow arrows over square cells of this size (m), "
                    "e.g. --flux-cell 0.005")
    rd.add_argument("--format", default="png", choices=("png", "svg", "pdf"),
                    help="image format of single images and panels (svg/pdf: vector; movies "
                    "are always raster; default png), e.g. --format svg")
    rd.add_argument("-o", "--output", metavar="DIR", help="folder for PNGs (default: "
                    "frames/ next to the run file), e.g. -o outputs/pictures")
    rd.add_argument("--view", default="slice", choices=("slice", "front", "back"),
                    help="3-D runs: slice = the spheres cut by the vertical plane y = --at; "
                    "front / back = an orthographic view of that face (e.g. --view front)")
    rd.add_argument("--at", type=float, metavar="Y",
                    help="3-D runs: the slice plane y in m (default the middle of the box; "
                    "e.g. --at 0.01)")
    rd.add_argument("--force", action="store_true", help="overwrite existing images, e.g. "
                    "--force")
    _quiet(rd, "no progress bar or timing")
    rd.set_defaults(func=cmd_render)

    ex = _verb(sub, "export", "write a run file for other tools: XDMF (ParaView, VisIt), VTK, "
               "a LAMMPS dump (OVITO) or CSV",
               "Export the saved frames of a run file. xdmf: one .xdmf that reads the run "
               "file's datasets in place; vtk: a .vtu per frame (particles, contacts) and .pvd "
               "collections; lammps-dump: one LAMMPS text dump; csv: CSV tables per frame with "
               "units in the header.",
               ("tpd export outputs/quickstart/run.h5 --format vtk --force",
                "tpd export outputs/quickstart/run.h5 --format lammps-dump --frames -1 --force"))
    ex.add_argument("run", help="run file, e.g. outputs/quickstart/run.h5")
    ex.add_argument("--format", required=True, metavar="FORMAT",
                    help="xdmf, vtk, lammps-dump or csv, e.g. --format vtk")
    ex.add_argument("--frames", default=":", metavar="START:STOP:STEP",
                    help="frame selection, a Python slice over the saved frames (default all), "
                    "e.g. --frames -1")
    ex.add_argument("-o", "--output", metavar="DIR", help="output folder (default: export/ "
                    "next to the run file), e.g. -o outputs/quickstart/vtk")
    ex.add_argument("--force", action="store_true", help="overwrite existing output files, "
                    "e.g. --force")
    ex.set_defaults(func=cmd_export)

    an = _verb(sub, "analyze", "width-averaged profiles and the 1-D EMA fit (Fig. 4)",
               "Fit the 1-D effective-medium slab solution to the width-averaged temperature "
               "profiles of the heated frames; print alpha, k_eff (and Bi_w) and plot them.",
               ("tpd analyze outputs/quickstart/run.h5 --force",
                "tpd analyze outputs/quickstart/run.h5 --robin --force"))
    an.add_argument("run", help="run file, e.g. outputs/quickstart/run.h5")
    an.add_argument("--frames", default=":", metavar="START:STOP:STEP",
                    help="frames to fit, a Python slice (heated ones are used; default all), "
                    "e.g. --frames 3:")
    an.add_argument("--robin", action="store_true",
                    help="fit the wall Biot number too (finite wall conductance), e.g. --robin")
    an.add_argument("--bin", type=_positive(float, "bin height in m"), metavar="M",
                    help="bin height (m; default one diameter), e.g. --bin 0.00635")
    an.add_argument("-o", "--output", metavar="DIR", help="folder for the plot (default: next "
                    "to the run file), e.g. -o outputs/plots")
    an.add_argument("--svg", action="store_true", help="also write an SVG, e.g. --svg")
    an.add_argument("--force", action="store_true", help="overwrite an existing plot, e.g. "
                    "--force")
    an.set_defaults(func=cmd_analyze)

    sw = _verb(sub, "sweep", "run a parameter sweep and fit k_eff against load (Fig. 6)",
               "Run one case per value combination (and seed), each in its own process, fit "
               "k_eff from each and the load exponent with a 95 % interval. A rerun skips "
               "finished cases. Seeds start at the scene's own seed.",
               ("tpd sweep scenes/paper_fig6_sweep.toml   # its [sweep] table",
                "tpd sweep scenes/quickstart.toml --set walls.top.load_kg=3,10,30 "
                "-o outputs/quickstart_sweep",
                "tpd sweep scenes/quickstart.toml --set walls.top.load_kg=10 --seeds 3 "
                "-o outputs/quickstart_seeds"))
    sw.add_argument("scene", help="scene TOML file, e.g. scenes/paper_fig6_sweep.toml")
    sw.add_argument("--set", action="append", metavar="KEY=V1,V2,...",
                    help="a dotted scene key and the values to sweep (repeatable: every "
                    "combination runs; each value read as in tpd run --set); default: the "
                    "scene's [sweep] table, e.g. --set walls.top.load_kg=1,3,10")
    sw.add_argument("--seeds", type=_positive(int, "seeds per combination"), metavar="N",
                    help="seeds per combination: the scene's seed, seed + 1, ... (default: "
                    "[sweep].seeds or 1, the scene's seed alone), e.g. --seeds 3")
    sw.add_argument("--workers", type=_positive(int, "local processes"), metavar="N",
                    help="cases at a time, one process each (default: one per core), e.g. "
                    "--workers 2")
    sw.add_argument("--scheduler", metavar="ADDRESS",
                    help="run the cases on a dask.distributed scheduler instead (the cluster "
                    "extra), e.g. --scheduler tcp://10.0.0.5:8786")
    _arch(sw)
    _threads(sw, "1 per case when several run at once, else all cores")
    _max_steps(sw)
    sw.add_argument("--dirichlet", action="store_true",
                    help="fit with a fixed bottom temperature (default: Robin, alpha and "
                    "Bi_w), e.g. --dirichlet")
    sw.add_argument("-o", "--output", metavar="DIR", help="folder of the cases (default: "
                    "<output.directory>/<name>_sweep), e.g. -o outputs/fig6")
    sw.add_argument("--svg", action="store_true", help="also write the plot as SVG, e.g. --svg")
    _quiet(sw, "no per-case progress lines")
    sw.set_defaults(func=cmd_sweep)

    pk = _verb(sub, "pack", "settle a scene's bed once (packed.h5) and write a scene with its "
               "remaining stages that starts from it (for load sweeps)",
               "Run the scene's leading pack stage(s) once; write packed.h5 (the settled bed), "
               "pack_run.h5 and <name>_from_pack.toml (the later stages, starting from "
               "packed.h5). An existing packed.h5 of the same scene is reused.",
               ("tpd pack scenes/paper_fig6_sweep.toml -o outputs/paper_fig6_pack",
                "tpd sweep outputs/paper_fig6_pack/paper_fig6_from_pack.toml --workers 1"))
    pk.add_argument("scene", help="scene TOML file whose first stage packs, e.g. "
                    "scenes/paper_fig6_sweep.toml")
    pk.add_argument("-o", "--output", metavar="DIR",
                    help="folder (default <output.directory>/<name>_pack), e.g. "
                    "-o outputs/paper_fig6_pack")
    _arch(pk)
    _threads(pk)
    _max_steps(pk)
    pk.add_argument("--force", action="store_true", help="pack again over an existing "
                    "packed.h5, e.g. --force")
    _quiet(pk)
    pk.set_defaults(func=cmd_pack)

    sr = _verb(sub, "scene-reference", "print the scene file reference (Markdown)",
               "Print every scene key, its unit, default and meaning, and the material "
               "presets, as Markdown (docs/scene-reference.md is this output).",
               ("tpd scene-reference > scene-reference.md",))
    sr.set_defaults(func=cmd_reference)
    return p


def main(argv=None) -> int:
    p = build_parser()
    try:
        a = p.parse_args(argv)
    except SystemExit as e:
        return EXIT_INPUT if e.code not in (0, None) else EXIT_OK
    if getattr(a, "threads", None) is not None and a.threads < 1:
        _err(f"--threads: got {a.threads}; expected an integer >= 1")
        return EXIT_INPUT
    if getattr(a, "max_steps", None) is not None and a.max_steps < 1:
        _err(f"--max-steps: got {a.max_steps}; expected an integer >= 1")
        return EXIT_INPUT
    global _LAST
    _LAST = a.func
    try:
        rc = a.func(a)
        sys.stdout.flush()  # a closed pipe shows here, not at exit
    except BrokenPipeError:  # `tpd info RUN.h5 | head -1`: the reader is gone; end quietly
        _silence_stdout()
        return EXIT_PIPE
    return rc


_LAST = None  # the command function main() ran last
# commands after which a normal end leaves nothing open: their files are closed by the
# command itself (the run file by Simulation.close), and they start no other process
QUICK_EXIT = (cmd_run, cmd_resume, cmd_validate, cmd_info)


def entry() -> None:
    """The ``tpd`` program and ``python -m tpd_taichi``: :func:`main`, then exit. After a run,
    resume, validate or info that ended normally the process ends at once, without Python's
    interpreter teardown (freeing every object, Taichi's compiled kernels and LLVM state:
    0.08-0.2 s of a 1.6 s quickstart run on the 2-core machine): output streams flushed and
    Taichi shut down first (which writes its offline kernel cache). Any other end exits
    the usual way."""
    rc = main()
    if rc == EXIT_OK and _LAST in QUICK_EXIT:
        from . import runtime

        sys.stdout.flush()
        sys.stderr.flush()
        runtime.reset()
        os._exit(rc)
    sys.exit(rc)


def _silence_stdout() -> None:
    """Point stdout at the null device, so that the flush at exit cannot fail again (the
    recipe of the Python documentation, "Note on SIGPIPE")."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):  # stdout without a file descriptor
        sys.stdout = open(os.devnull, "w")


if __name__ == "__main__":  # pragma: no cover
    entry()
