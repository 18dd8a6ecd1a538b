"""Recorder: what a run leaves behind while it runs, and who is told.

One :class:`Recorder` per Simulation holds

* the run file (:class:`tpd_taichi.io.RunWriter`, or none): its header, the series samples,
  the frames, the stage logs, the checks and the checkpoints;
* the callbacks: ``on_tick`` hooks after every chunk of steps inside a stage (the real-time
  viewer draws there), ``on_frame`` hooks at every output frame;
* the progress bars of the stages (:mod:`tpd_taichi.progress`), or a silent stand-in.

It reads the simulation's snapshots (:func:`series_row`, :func:`frame_record`) and never
changes the simulation; what a checkpoint holds comes from ``Simulation._checkpoint_state``.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path


def series_row(sim) -> dict:
    """One row of the run's /series (see tpd_taichi.io.SERIES_FIELDS): time (s), stage index,
    step, kinetic energy (J), stored heat sum C_i T_i (J, math.fsum), the piston's position (m)
    and force (N), the wall forces (2 dim, dim) N, wall heat flows (W) and energies (J)."""
    e = sim.engine
    T = e.pull("heat")["T"]
    w = e.pull("walls")
    wf = w["wall_force"]
    return dict(time=sim.time, stage=sim.stage_index, step=sim.steps,
                ke=sim.kinetic_energy(), heat_stored=math.fsum(sim.heat_capacity * T),
                piston_y=float(w["wall_pos"][sim.top]), piston_force=float(-wf[sim.top, -1]),
                wall_force=wf,
                wall_q=e.frozen_wall_flow() if sim._mode == ("frozen",) else w["wall_q"],
                wall_energy=w["wall_energy"], T=T)


def frame_record(sim) -> tuple[dict, dict, dict | None, dict | None]:
    """(attrs, data, contacts, wall contacts) of an output frame: attrs time (s), heat_time
    (s), stage, step; data x (N, dim) m, T (N,) K, walls (m) and, with output.velocities,
    v and omega; the contact listings with output.contacts (else None)."""
    sc = sim.scene
    p = sim.particles()
    data = dict(x=p["x"], T=p["T"], walls=sim.engine.pull("walls")["wall_pos"])
    if sc.output["velocities"]:
        data.update(v=p["v"], omega=p["omega"])
    attrs = dict(time=sim.time, heat_time=sim.heat_time, stage=sim.stage_name, step=sim.steps)
    contacts, wcontacts = sim._contact_lists() if sc.output["contacts"] and sim.n \
        else (None, None)
    return attrs, data, contacts, wcontacts


class _NoBar:
    """The progress bar of a run without progress: does nothing."""

    def update(self, n) -> None:
        pass

    def criteria(self, *a, **kw) -> None:
        pass

    def set_postfix_str(self, s, refresh=False) -> None:
        pass

    def close(self) -> None:
        pass


class Recorder:
    """The run file, the callbacks and the progress bars of one Simulation.

    Args:
        progress: show a progress bar per stage on stderr.
    """

    def __init__(self, progress: bool = False):
        self.progress = progress
        self.writer = None         # tpd_taichi.io.RunWriter, or None: no run file
        self.frame_hooks: list = []
        self.tick_hooks: list = []

    # ------------------------------------------------------------------ the run file
    def open(self, path: Path, force: bool, dim: int, header: dict, checks: dict) -> None:
        """Create the run file at path with its header (RunWriter.write_header's keywords)
        and the checks known at build time."""
        from .io import RunWriter

        w = RunWriter(path, force=force, dim=dim)
        try:
            w.write_header(**header)
            w.set_checks(checks)
        except BaseException:
            w.close("failed: the header could not be written")
            raise
        self.writer = w

    def reopen(self, path: Path, force: bool, source: Path, dim: int, meta: dict) -> None:
        """Continue the run stored in source (a checkpoint's meta) into path: frames, series
        rows and stage logs written after the checkpoint are dropped."""
        from .io import RunWriter

        self.writer = RunWriter(path, force=force, resume_from=source, dim=dim)
        self.writer.truncate(meta["nframes"], meta["series_length"], list(meta["stage_log"]))

    @property
    def nframes(self) -> int | None:
        """Frames in the run file (None without one)."""
        return None if self.writer is None else self.writer.nframes

    def sample(self, row: dict) -> None:
        """Append a series row (:func:`series_row`)."""
        if self.writer is not None:
            self.writer.sample({k: v for k, v in row.items() if k != "T"})

    def stage(self, name: str, info: dict, checks: dict) -> None:
        """Write a finished stage's log and the checks so far."""
        if self.writer is not None:
            self.writer.stage(name, info)
            self.writer.set_checks(checks)

    def checkpoint(self, sim, stage_index: int, progress: dict | None) -> None:
        """Write a full-state checkpoint (see Simulation.resume) when the scene asks for one
        here: output.checkpoints = 'stages' at the start and the end of every stage, 'frames'
        also at every frame inside a stage (progress: the stage loop's position), 'none'
        never."""
        mode = sim.scene.output.get("checkpoints", "stages")
        if self.writer is None or mode == "none" or (progress is not None and mode != "frames"):
            return
        self.writer.checkpoint(*sim._checkpoint_state(stage_index, progress))

    def frame(self, sim, progress: dict | None = None, end: bool = False) -> None:
        """Write an output frame and call the frame callbacks. Inside a stage, ``progress`` is
        the stage loop's position (a checkpoint there can resume the loop); ``end`` marks the
        frames at a stage boundary (their checkpoints are written by the caller)."""
        attrs, data, contacts, wcontacts = frame_record(sim)
        if self.writer is not None:
            self.writer.frame(attrs, data, contacts, wcontacts)
            if not end and progress is not None:
                self.checkpoint(sim, sim.stage_index, progress)
        for cb in self.frame_hooks:
            cb(sim, {**attrs, **data, "contacts": contacts, "wall_contacts": wcontacts})

    def close(self, status: str) -> str | None:
        """Close the run file (idempotent); returns the writer's problem, if any."""
        if self.writer is None:
            return None
        w, self.writer = self.writer, None
        return w.close(status)

    # ------------------------------------------------------------------ callbacks, progress
    def tick(self, sim, st) -> None:
        """Call the tick hooks (after a chunk of steps of stage st)."""
        for cb in self.tick_hooks:
            cb(sim, st)

    def note(self, st, text: str) -> None:
        """One progress line of stage st outside its bar (work before its first step, e.g. a
        rolled deposit), in the bars' form; nothing without progress."""
        if self.progress:
            print(f"{st.name:<8s}: {text}", file=sys.stderr, flush=True)

    def bar(self, st, total, unit: str = "step"):
        """A stage's progress (tpd_taichi.progress): pack and load show their convergence
        criteria (total is only the step cap), heat stages their steps or seconds; a tqdm bar
        on a terminal, plain lines every 10 s otherwise; a silent stand-in without progress."""
        if not self.progress:
            return _NoBar()
        from .progress import StageProgress

        return StageProgress(st.name, total, unit=unit, file=sys.stderr,
                             kind="converge" if st.kind in ("pack", "load") else "count")
