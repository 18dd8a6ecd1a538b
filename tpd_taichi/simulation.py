"""Simulation: builds the model from a scene, runs its stages, exposes the Python API.

Stages (run in scene order):

* ``pack``: settle under gravity with the top wall parked at the box top; done when the mean
  kinetic energy per particle is below ``ke_threshold`` and the walls carry the bed's weight
  within ``tolerance`` (vertical force balance).
* ``load``: the top wall drops onto the highest particle and servos to the target force; done
  when |F_piston - target| / target < ``tolerance``, the force balance holds and the kinetic
  energy is below ``ke_threshold``. Later coupled stages keep the load.
* pack and load reach rest by their ``method``: ``fast`` (default: a pack first drops the bed
  geometrically, builder.drop; both then run at a constant step, stages.stage_step_fraction),
  ``dynamic`` (the original route: the generated bed at time.dt_mech) or ``fire`` (FIRE
  minimisation, Engine.fire_steps, which also needs the rms net force below
  ``force_tolerance``; the piston is a degree of freedom instead of the servo). See
  docs/speed-accuracy.md section 5.
* ``heat``: fixed-temperature walls switch on (at their ``on_at`` on the heat clock) and heat
  flows for ``duration``. ``frozen``: the contact network is compiled once and only the
  temperatures are integrated (explicit Euler at dt_heat); ``coupled``: full DEM with explicit
  heat at dt_mech.

A pack or load stage that reaches ``max_time`` without meeting its criterion ends with a
warning (recorded as ``converged = False`` in the run file). Instability (NaN, an overlap beyond
``contact.max_overlap`` of the radius, a particle leaving the box, a temperature outside the
bounds set by the initial and wall temperatures) raises :class:`SimulationError` naming the step
and the particle.

Layout: :func:`tpd_taichi.builder.build_model` builds the static model from the scene (the
bed, masses, the pair and wall tables, the mechanical step); this module makes the engine for
it and is the orchestrator and the Python API; each stage kind has a
runner in :mod:`tpd_taichi.stages` (with the time-mark scheduler they share), the checks
that record or stop a run are in :mod:`tpd_taichi.diagnostics`, and the run file, the
callbacks and the progress bars in :mod:`tpd_taichi.recorder`.
"""

from __future__ import annotations

import math
import sys
import time as _time
import warnings
from pathlib import Path

import numpy as np

from . import __version__, runtime
from .builder import build_model, mechanical_step
from .models import CONDUCTANCE
from .diagnostics import SimulationError, Where, check_failure, force_scale, residual_force
from .recorder import Recorder
from .scene import Scene, SceneError
from .stages import runner

__all__ = ["Simulation", "SimulationError", "mechanical_step"]


def _warn_biot(bi: float) -> None:
    if bi > 0.1:
        warnings.warn(f"largest Biot number 2a/(pi r) = {bi:.3g} > 0.1: the lumped-particle "
                      "assumption (Vargas & McCarthy Eq. 6) is doubtful", RuntimeWarning,
                      stacklevel=5)



def _of_model(name: str, doc: str) -> property:
    """A read-only view of the Simulation's static model (builder.Model)."""
    return property(lambda self: getattr(self.model, name), doc=doc)


class Simulation:
    """One bed, built from a :class:`~tpd_taichi.scene.Scene`.

    Args:
        scene: the validated scene.
        arch: Taichi backend: "cpu" (default), "cuda", "vulkan" or "gpu".
        threads: CPU threads (None: all cores).
        output: run file path (HDF5) or None for no file.
        force: overwrite an existing run file.
        max_steps: cap on the steps of each stage (smoke tests); None for no cap.
        progress: show a progress bar per stage (stderr).

    Raises:
        SceneError: the scene cannot be built (packing, time step above its stability limit).

    Start-up: Taichi compiles the engine's kernels for its own fields (about 1-2 s of CPU).
    When a Simulation is garbage-collected its engine (fields and compiled kernels) is kept,
    and the next Simulation in the process with the same bed size, laws, box and constants
    reuses it, reset field by field (scripted sweeps and test suites start in a fraction of
    the time). Two live Simulations never share an engine.
    """


    def __init__(self, scene: Scene, arch: str = "cpu", threads: int | None = None,
                 output: str | Path | None = None, force: bool = False,
                 max_steps: int | None = None, progress: bool = False):
        self.scene = scene
        self.arch = runtime.init(arch, threads)
        self.max_steps = max_steps
        self.progress = progress
        self.recorder = Recorder(progress)
        self.time = 0.0        # simulated time (s)
        self.heat_time = 0.0   # time spent in heat stages (s): the clock of walls' on_at
        self.steps = 0
        self.stage_name = "initial"
        self.checks: dict = {}
        self.stage_log: dict = {}
        self._mode = None      # None, "coupled" (forces primed) or ("frozen",)
        self._overshoot = 0.0  # largest excursion beyond the temperature bounds (fraction)
        self._h_last = 0.0     # last step of an adaptive heat stage (s)
        # the last frozen stage's explicit limit (s) and dt_heat over it (error messages)
        self._heat_limit = (math.nan, math.nan)
        self._resume: dict | None = None   # checkpoint metadata a resumed run starts from
        self._base: dict = {}  # clocks at the start of the running stage (checkpoints)
        self._frozen_passes = None    # a resumed frozen stage's pass counter
        self._resume_arrays = None    # a resumed exponential window's start state
        self._heat_arrays = None      # the running exponential window's start state
        self._build(threads)
        self.dt_rayleigh = self.checks["dt_rayleigh"]  # s, recorded by _build
        if output is not None:
            self._open_output(Path(output), force)

    # the static model (builder.build_model): what a run does not change
    bed = _of_model("bed", "The initial bed (builder.Bed: x, r, T, the box; SI units).")
    dim = _of_model("dim", "The dimension: 2 (cylinders) or 3 (spheres).")
    wall_names = _of_model("wall_names", "The box walls, in the engine's order.")
    material_names = _of_model("material_names", "The scene's materials, by index.")
    mass = _of_model("mass", "Particle masses (kg).")
    inertia = _of_model("inertia", "Particle moments of inertia (kg m^2).")
    heat_capacity = _of_model("heat_capacity", "Particle heat capacities rho c V (J/K).")
    mat = _of_model("mat", "Particle material indices.")
    friction = _of_model("friction", "Whether any contact keeps a tangential spring.")
    dt_mech = _of_model("dt_mech", "The mechanical step (s).")

    @property
    def top(self) -> int:
        """The top wall's index (the piston)."""
        return 2 * self.dim - 1

    @property
    def pair_modulus(self) -> np.ndarray:
        """(materials, materials) E* of the pair forces (Pa)."""
        return self.model.pair["E"]

    @property
    def wall_modulus(self) -> np.ndarray:
        """(walls, materials) E* of the wall contacts (Pa)."""
        return self.model.wall["E"]

    # ------------------------------------------------------------------ building
    def _build(self, threads) -> None:
        sc = self.scene
        m = self.model = build_model(sc)
        bed = m.bed
        self.checks.update(dt_mech=m.dt_mech, dt_rayleigh=m.dt_rayleigh,
                           dt_mech_over_rayleigh=m.dt_mech / m.dt_rayleigh)
        n = len(bed.r)
        try:
            self.engine = self._engine(bed, m.pair, m.wall, m.skin)
        except OverflowError as ex:
            raise SceneError([f"{sc.source}: neighbors.capacity: {ex}"]) from None
        self.n = n
        self._set_bounds(bed.T if n else np.array([sc.particles.initial_temperature]))
        self.weight = float(self.mass.sum() * sc.gravity)
        wt = np.array([sc.walls[w].temperature or 0.0 for w in self.wall_names])
        self.engine.push("walls", dict(wall_T=wt))
        if threads == 1:
            self.engine.parallel = self.engine.frozen_parallel = False
        if self.arch not in runtime.CPU_ARCHES:  # a GPU: one thread per particle, never serial
            self.engine.parallel = self.engine.frozen_parallel = True
        # the list now, so that a full one is a scene error before anything runs: in the
        # variant of the serial step kernel the scene's stages step with (coupled heat
        # stages alone: the heat one), so that a run compiles one; a run that never steps
        # (frozen heat alone) with the list's own, smaller kernel
        moving = any(st.kind in ("pack", "load") for st in sc.stages)
        coupled = any(st.kind == "heat" and st.mechanics == "coupled" for st in sc.stages)
        try:
            self.engine.build_list(heat=coupled and not moving, stepping=moving or coupled)
        except OverflowError as ex:
            raise SceneError([f"{sc.source}: neighbors.capacity: {ex}"]) from None

    def _engine(self, bed, pair, wall, skin):
        import weakref

        import taichi as ti

        from .engine import engine_for, release_engine

        sc, c = self.scene, self.scene.contact
        e = engine_for(x=bed.x, r=bed.r, T=bed.T, mass=self.mass, inertia=self.inertia,
                       heat_cap=self.heat_capacity, mat=self.mat, pair=pair, wall=wall,
                       width=bed.width, height=bed.height, depth=bed.depth, dim=self.dim,
                       gravity=sc.gravity, friction=self.friction, normal=c["normal"],
                       conductance=c["conductance"], length=sc.particles.length or 1.0,
                       power_C=c["power_C"] or 0.0, power_N=c["power_N"] or 1.0,
                       skin=skin, capacity=sc.neighbors["capacity"],
                       max_overlap=c["max_overlap"],
                       spin_damping=any(st.spin_damping > 0 for st in sc.stages),
                       real=ti.f32 if sc.precision["mechanics"] == "f32" else ti.f64)
        # the engine goes back to the pool (fields and compiled kernels kept) with this object
        weakref.finalize(self, release_engine, e, runtime.generation())
        return e

    def _set_bounds(self, T0) -> None:
        """Bounds of the maximum principle: no temperature may leave [min, max] of the initial
        and fixed wall temperatures (conduction creates no extremes)."""
        sc = self.scene
        fixed = [sc.walls[w].temperature for w in self.wall_names if sc.walls[w].thermal == "fixed"]
        self.T_bounds = (min([float(T0.min()), *fixed]), max([float(T0.max()), *fixed]))

    # ------------------------------------------------------------------ the run file
    def _open_output(self, path: Path, force: bool) -> None:
        from .builder import check_disk

        import taichi as ti

        check_disk(self.scene, self.bed, path.parent)  # the whole run file must fit
        sc = self.scene
        header = dict(
            meta=dict(tpd_version=__version__, taichi_version=".".join(map(str, ti.__version__)),
                      arch=self.arch, scene_name=sc.name, n_particles=self.n,
                      dimension=sc.dimension, python=sys.version.split()[0]),
            scene_toml=sc.to_toml(),
            particles=dict(r=self.bed.r, m=self.mass, C=self.heat_capacity, material=self.mat,
                           materials=self.material_names),
            stage_names=[s.name for s in sc.stages])
        self.recorder.open(path, force, self.dim, header, self.checks)
        self.output = path

    # ------------------------------------------------------------------ public API
    def on_tick(self, callback) -> None:
        """Call ``callback(sim, stage)`` after every chunk of steps inside a stage (the
        real-time viewer draws from here). ``series_every`` steps make one chunk."""
        self.recorder.tick_hooks.append(callback)

    def on_frame(self, callback) -> None:
        """Call ``callback(sim, frame)`` at every output frame (frame: dict of arrays)."""
        self.recorder.frame_hooks.append(callback)

    def particles(self) -> dict:
        """Particle state: x (N, dim) m, v (N, dim) m/s, omega (N,) rad/s in 2-D or (N, 3) in
        3-D, r (N,) m, m (N,) kg, T (N,) K. x, v and omega come in the precision they are
        stored in (float32 with ``precision.mechanics = "f32"``, else float64); T is float64."""
        p = self.engine.pull("motion")
        return dict(x=p["x"], v=p["v"], omega=p["omega"], r=self.bed.r.copy(),
                    m=self.mass.copy(), T=self.engine.pull("heat")["T"])

    def set_state(self, x=None, v=None, omega=None, T=None) -> None:
        """Overwrite particle state (scripted experiments, tests): x (N, dim) m, v (N, dim) m/s,
        omega (N,) rad/s in 2-D or (N, 3) in 3-D, T (N,) K. Forces are recomputed before the
        next step."""
        e = self.engine
        D = self.dim
        new = {}
        for name, arr, shape in (("x", x, (self.n, D)), ("v", v, (self.n, D)),
                                 ("omega", omega, (self.n,) if D == 2 else (self.n, 3)),
                                 ("T", T, (self.n,))):
            if arr is not None:
                a = np.asarray(arr, np.float64)
                if a.shape != shape:
                    raise ValueError(f"expected shape {shape}, got {a.shape}")
                new[name] = a if name == "T" else a.astype(e.fdt, copy=False)  # f32 storage
        if T is not None:
            e.push("heat", dict(T=new.pop("T")))
        if new:
            e.push("motion", new)
        if T is not None:
            self._set_bounds(np.asarray(T, np.float64))
        if x is not None:  # contacts() and frames read the list: make it current now
            e.reset_history()  # springs of the old geometry do not carry over
            try:
                e.build_list()
            except OverflowError as ex:
                raise self._where().error(str(ex)) from None
        e.clear_failure()  # a new state: an earlier failure no longer applies
        self._mode = None

    def contacts(self) -> dict:
        """Touching pairs, each once (i < j): i, j, fn (N, elastic), fd (N, dashpot), ft (N,
        tangential: along t in 2-D, a vector in 3-D), xi (m, spring), a (m), H (W/K), q (W, j into
        i); see :meth:`tpd_taichi.engine.Engine.contacts` for the definitions."""
        self._ensure_list()
        return self.engine.contacts()

    def _ensure_list(self) -> None:
        """The neighbour list current before it is read (a full one: a SimulationError)."""
        try:
            self.engine.ensure_list()
        except OverflowError as ex:
            raise self._where().error(str(ex)) from None

    def wall_contacts(self) -> dict:
        """Particle-wall contacts: i, wall (index into :attr:`wall_names`), fn, fd, ft (N), xi
        (m), a (m), H (W/K), q (W, from the wall into the particle)."""
        self._ensure_list()
        w = self.engine.pull("walls")
        return self.engine.wall_contacts(w["wall_T"], w["wall_on"].astype(bool))

    def _contact_lists(self) -> tuple[dict, dict]:
        """(:meth:`contacts`, :meth:`wall_contacts`) from one pass of the listing kernel."""
        self._ensure_list()
        w = self.engine.pull("walls")
        return self.engine.contact_lists(w["wall_T"], w["wall_on"].astype(bool))

    def walls(self) -> dict:
        """Walls: names (2-D: left, right, bottom, top; 3-D: left, right, front, back, bottom,
        top), position (m, along each wall's axis), force on the bed (2 dim, dim) N, temperature (K, NaN when insulated), active (bool), heat_flow (W into the bed),
        heat_energy (J since the start)."""
        e = self.engine
        st = e.pull("walls")
        T = st["wall_T"]
        insulated = np.array([self.scene.walls[w].thermal == "insulated" for w in self.wall_names])
        T[insulated] = np.nan
        return dict(names=self.wall_names, position=st["wall_pos"], force=st["wall_force"],
                    temperature=T, active=st["wall_on"].astype(bool),
                    heat_flow=e.frozen_wall_flow() if self._mode == ("frozen",) else st["wall_q"],
                    heat_energy=st["wall_energy"])

    def forces(self) -> dict:
        """Forces at the current state: f (N, dim) N, the net force on each particle (contacts,
        walls, gravity and the background damping of the running stage, 0 between stages);
        torque (N,) N m in 2-D, (N, 3) in 3-D; walls (2 dim, dim) N, the force each wall
        exerts on the bed (as :meth:`walls`). Between steps of :meth:`step` these are the forces of
        the last step; otherwise (after set_state, after a stage) they are computed now from
        the current positions, velocities and springs, which are left unchanged."""
        if self._mode != "coupled":
            self._prime()
        m = self.engine.pull("motion")
        return dict(f=m["f"], torque=m["tau"], walls=self.engine.pull("walls")["wall_force"])

    def neighbors(self) -> dict:
        """The Verlet neighbour list as it stands: i, j (each pair once, i < j, sorted by
        (i, j)), every pair whose gap was below the skin where the list was last built;
        x_ref (N, dim) m, the positions at that build; skin (m), neighbors.skin times the mean
        radius. The list is rebuilt before any particle moves more than skin / 2 from x_ref,
        so every touching pair (:meth:`contacts`) is in it."""
        from .neighbors import list_pairs

        self._ensure_list()
        h = self.engine.pull("history")  # the list and its reference positions, one copy
        i, j = list_pairs(h["nl_nbr"], h["nl_count"])
        return dict(i=i, j=j, x_ref=h["nl_x_ref"], skin=float(self.engine.nl.skin))

    @property
    def frozen_parallel(self) -> bool:
        """True when a frozen heat stage runs its network as one parallel launch per pass,
        False for serial loops; the default is True on a GPU and for beds of at least
        ``engine.FROZEN_PARALLEL_MIN`` particles on several CPU threads. Reading it after a
        frozen stage tells the path that stage took. Setting it applies to the network of
        the last frozen stage and to later ones; both paths give the same temperatures up to
        round-off."""
        net = self.engine.network
        return bool(net.parallel if net is not None else self.engine.frozen_parallel)

    @frozen_parallel.setter
    def frozen_parallel(self, on: bool) -> None:
        self.engine.frozen_parallel = bool(on)
        if self.engine.network is not None:
            self.engine.network.parallel = bool(on)

    def heat_stored(self) -> float:
        """Sum of C_i T_i (J), summed exactly (math.fsum) in f64."""
        return math.fsum(self.heat_capacity * self.engine.pull("heat")["T"])

    def kinetic_energy(self) -> float:
        """Translational + rotational kinetic energy (J)."""
        return float(self.engine.kinetic_energy()) if self.n else 0.0

    def force_scale(self, load: bool = False) -> float:
        """The force one particle carries (N): its mean weight m g, plus with ``load`` the
        piston load per column of particles (load x (2 r_mean)^(dim-1) / the box's
        cross-section); the unit of :meth:`residual_force`."""
        top = self.scene.walls["top"]
        return force_scale(self.mass, self.bed.r, self.scene.gravity,
                           top.load if load else None, self.bed.width, self.bed.depth, self.dim)

    def residual_force(self, load: bool = False) -> float:
        """rms over the particles of the net force |F_i| (gravity, contacts, walls and the
        background damping of the last force pass) in units of :meth:`force_scale`: 0 in
        static equilibrium."""
        if not self.n:
            return 0.0
        return residual_force(self.engine.pull("motion")["f"], self.force_scale(load))

    def step(self, n: int = 1, heat: bool = False) -> None:
        """Advance n coupled DEM steps of dt_mech (explicit heat too when heat=True)."""
        if self._mode != "coupled":
            self._prime(heat)
        self._advance_coupled(n, heat)

    # ------------------------------------------------------------------ running
    def run(self) -> None:
        """Run every stage of the scene in order (a resumed run: from its checkpoint on); write
        the run file if one was opened.

        Raises:
            SimulationError: the run became unphysical; RunWriteError: the run file could not
            be written (the file keeps what was flushed, status "failed").
        """
        try:
            start, progress = 0, None
            if self._resume is not None:
                start, progress = self._resume["stage_index"], self._resume["progress"]
                self._resume = None
            elif self.recorder.nframes == 0:
                self.recorder.frame(self, end=True)
                self.recorder.checkpoint(self, 0, None)
            for st in self.scene.stages[start:]:
                self.run_stage(st.name, _progress=progress)
                progress = None
        except BaseException as e:
            self.close(f"failed: {e}" if not isinstance(e, KeyboardInterrupt) else "interrupted")
            raise
        self.close("complete")

    def close(self, status: str = "complete") -> None:
        """Close the run file (idempotent): it is moved from ``<run>.part`` onto its path.

        Raises:
            RunWriteError: a complete run could not be finished on disk (it stays as .part).
        """
        problem = self.recorder.close(status)
        if problem is not None and status == "complete":
            from .io import RunWriteError

            raise RunWriteError(problem)
        if problem is not None:
            warnings.warn(problem, RuntimeWarning, stacklevel=2)

    def run_stage(self, name: str, _progress: dict | None = None) -> dict:
        """Run one stage by name; returns its log (steps, converged, reason, times)."""
        st = next((s for s in self.scene.stages if s.name == name), None)
        if st is None:
            raise KeyError(f"no stage {name!r}; stages are "
                           f"{', '.join(s.name for s in self.scene.stages)}")
        self.stage_name = st.name
        self.stage_index = [s.name for s in self.scene.stages].index(st.name)
        w0 = _time.perf_counter()
        if _progress is None:
            self._base = dict(t0=self.time, s0=self.steps, heat_time0=self.heat_time)
        else:  # resumed inside the stage: its clocks at the stage start come from the checkpoint
            self._base = {k: _progress[k] for k in ("t0", "s0", "heat_time0")}
            w0 -= _progress.get("wall_time", 0.0)
        t0, s0 = self._base["t0"], self._base["s0"]
        self._wall0 = w0
        if self.n == 0:
            info = dict(converged=True, reason="no particles")
        else:
            info = runner(st).run(self, _progress)
        info.update(kind=st.kind, t_start=t0, t_end=self.time, steps=self.steps - s0,
                    wall_time=_time.perf_counter() - w0)
        self.stage_log[st.name] = info
        self.recorder.stage(st.name, info, self.checks)
        self.recorder.frame(self, end=True)
        self.recorder.checkpoint(self, self.stage_index + 1, None)
        if not info.get("converged", True):
            warnings.warn(f"stage {st.name!r}: {info['reason']}", RuntimeWarning, stacklevel=2)
        return info

    # ------------------------------------------------------------------ checkpoints
    def _checkpoint_state(self, stage_index: int, progress: dict | None) -> tuple[dict, dict]:
        """(arrays, metadata) of a full-state checkpoint before stage_index, or inside it at
        the loop position progress; :meth:`_restore` puts them back."""
        if progress is not None:
            progress = dict(progress, **self._base,
                            wall_time=_time.perf_counter() - self._wall0)
        meta = dict(stage_index=stage_index, progress=progress, time=self.time,
                    heat_time=self.heat_time, steps=self.steps, checks=self.checks,
                    stage_log=self.stage_log, overshoot=self._overshoot, h_last=self._h_last,
                    mode=list(self._mode) if isinstance(self._mode, tuple) else self._mode,
                    T_bounds=list(self.T_bounds),
                    frozen_passes=self.engine.network.passes_done()
                    if self.engine.network is not None else None)
        self._ensure_list()  # (current whenever the Simulation steps: a SimulationError else)
        state = self.engine.get_state()
        if progress is not None and self._heat_arrays:
            state.update(self._heat_arrays)  # the exponential window's start (resume rebuilds it)
        return state, meta

    @classmethod
    def resume(cls, path: str | Path, output: str | Path | None = None, force: bool = False,
               arch: str = "cpu", threads: int | None = None, max_steps: int | None = None,
               progress: bool = False) -> "Simulation":
        """A Simulation that continues a stopped run (interrupted, failed, or killed) from its
        last checkpoint; call :meth:`run` to finish it.

        The scene is read from the run file, the bed is rebuilt and the checkpoint's full state
        (positions, velocities, spins, temperatures, forces of the last pass, the Verlet list
        with its tangential springs, walls, piston servo, heat sums, clocks and step counters,
        the heat integrator's step) replaces it; frames and series written after the
        checkpoint are dropped. On the serial CPU path (beds below the parallel threshold, or
        threads = 1) the resumed run is bit-identical to one that never stopped.

        Args:
            path: the run file (``run.h5``; a killed run's ``run.h5.part`` beside it is used).
            output: write the continued run there instead of into the same file (the
                original is not changed).
            force: replace an existing ``output``.

        Raises:
            FileNotFoundError: no such run; ValueError: not a run file, already complete,
            or no checkpoint; SceneError: its scene no longer validates.
        """
        import h5py

        from .io import check_format, read_checkpoint, resume_source, toml_dict

        path = Path(path)
        final = path.with_name(path.name[:-5]) if path.name.endswith(".part") else path
        src = resume_source(path)
        try:
            with h5py.File(src, "r") as f:
                check_format(f, src)
                status = str(f.attrs.get("status"))
                text = f["scene"][()]
        except OSError as e:
            raise ValueError(f"{src}: cannot be read as a run file ({e})") from None
        if status == "complete" and src == final:
            raise ValueError(f"{final}: the run is complete; nothing to resume")
        state, meta = read_checkpoint(src)
        scene = Scene.from_dict(toml_dict(text), source=str(final))
        sim = cls(scene, arch=arch, threads=threads, output=None, max_steps=max_steps,
                  progress=progress)
        sim._restore(state, meta)
        target = Path(output) if output is not None else final
        sim.recorder.reopen(target, force, src, scene.dimension, meta)
        sim.output = target
        sim._resume = meta
        return sim

    def _restore(self, state: dict, meta: dict) -> None:
        """Put a checkpoint's state and clocks into this (freshly built) Simulation."""
        self.engine.set_state(state)
        self.time, self.heat_time, self.steps = meta["time"], meta["heat_time"], meta["steps"]
        self.checks = dict(meta["checks"])
        self.stage_log = dict(meta["stage_log"])
        self._overshoot, self._h_last = meta["overshoot"], meta["h_last"]
        m = meta["mode"]
        self._mode = tuple(m) if isinstance(m, list) else m
        self.T_bounds = tuple(meta["T_bounds"])
        self._heat_limit = (self.checks.get("dt_heat_limit", math.nan),
                            self.checks.get("dt_heat_over_limit", math.nan))
        self._frozen_passes = meta.get("frozen_passes")
        self._resume_arrays = {k: v for k, v in state.items() if k.startswith("heat_window_")}

    # ------------------------------------------------------------------ stepping
    def _warn_biot(self, bi: float) -> None:
        # a law that is not lumped (line) contains each particle's internal resistance
        if CONDUCTANCE[self.scene.contact["conductance"]].lumped:
            _warn_biot(bi)

    def _where(self) -> Where:
        """The run's step, time (s) and stage, for an error."""
        return Where(self.steps, self.time, self.stage_name)

    def _step_ratio(self) -> float:
        """The current heat step over the explicit limit (the last step of an adaptive stage,
        else the last frozen stage's dt_heat), for error messages."""
        lim, ratio = self._heat_limit
        return self._h_last / lim if self._h_last else ratio

    def _prime(self, heat: bool = False) -> None:
        # heat: the variant of the step kernel the stepping after it uses (the force pass of
        # a prime with heat also sets the heat flows Q and wall_q of the current state): a
        # run that only steps with heat compiles one variant, not two
        self.engine.clear_failure()
        try:
            self.engine.prime(self.dt_mech, heat)
        except OverflowError as ex:
            raise self._where().error(str(ex)) from None
        self._mode = "coupled"

    def _advance_coupled(self, n: int, heat: bool, dt: float | None = None) -> None:
        """n coupled DEM steps of dt (s; default dt_mech) on the run's clocks; a failure the
        engine flagged raises SimulationError."""
        dt = self.dt_mech if dt is None else dt
        e = self.engine
        where = self._where()
        s0 = e.read("step_no")
        done = e.step(dt, n, heat)
        check_failure(e, s0, dt, self.dt_mech, where)
        self.steps += done
        self.time += done * dt
