"""Simulation: builds the model from a scene, runs its stages, exposes the Python API.

Stages (run in scene order):

* ``pack``: settle under gravity with the top wall parked at the box top; done when the mean
  kinetic energy per particle is below ``ke_threshold`` and the walls carry the bed's weight
  within ``tolerance`` (vertical force balance).
* ``load``: the top wall drops onto the highest particle and servos to the target force; done
  when |F_piston - target| / target < ``tolerance``, the force balance holds and the kinetic
  energy is below ``ke_threshold``. Later coupled stages keep the load.
* pack and load reach rest by their ``method``: ``fast`` (default: a pack first drops the bed
  geometrically, builder.drop; both then run at ``step_fraction`` Rayleigh times, FAST_STEP),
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
"""

from __future__ import annotations

import math
import sys
import time as _time
import warnings
from pathlib import Path

import numpy as np

from . import __version__, runtime
from .builder import build_bed, drop, pair_overlaps, wall_overlaps
from .contact import effective_modulus, effective_shear_modulus
from .conduction import pair_conductivity
from .models import CONDUCTANCE, HEAT_INTEGRATORS, NORMAL, TANGENTIAL, resolve
from .scene import Scene, SceneError, wall_names
from .timescales import rayleigh_time


def mechanical_step(scene: Scene, bed) -> tuple[float, float]:
    """(dt_mech, Rayleigh time) in s for a scene and its bed; refuses a step above the Rayleigh
    time of the smallest particle unless time.force (SceneError naming time.dt_mech)."""
    mat = scene.materials[scene.particles.material]
    r_min = float(bed.r.min()) if len(bed.r) else 1.0
    e_model = mat.youngs_modulus * scene.contact["softening"]  # the forces' modulus
    dt_r = rayleigh_time(r_min, mat.density, e_model, mat.poisson_ratio)
    t = scene.time
    dt = t["mech_fraction"] * dt_r if t["dt_mech"] == "auto" else float(t["dt_mech"])
    if dt > dt_r and not t["force"]:
        raise SceneError([f"{scene.source}: time.dt_mech: got {dt:.4g} s; expected <= the "
                          f"Rayleigh-wave time {dt_r:.4g} s (r = {r_min:.4g} m); set "
                          "time.force = true to run anyway"])
    return dt, dt_r


def _warn_biot(bi: float) -> None:
    if bi > 0.1:
        warnings.warn(f"largest Biot number 2a/(pi r) = {bi:.3g} > 0.1: the lumped-particle "
                      "assumption (Vargas & McCarthy Eq. 6) is doubtful", RuntimeWarning,
                      stacklevel=5)


# FIRE parameters (Bitzek et al. 2006, their recommended values): N_min steps downhill before
# the step grows, f_inc, f_dec, alpha_start, f_alpha; dt_min as a fraction of dt_mech
FIRE_PARAMS = dict(n_delay=5, f_inc=1.1, f_dec=0.5, alpha0=0.1, f_alpha=0.99, dt_min=0.02)


# the fast route's steps (fractions of the Rayleigh time): a settling pack takes the Rayleigh
# limit; the load stage's piston servo rings above about 0.6 on the paper bed and a single
# light-loaded particle between the floor and the piston (test_extremes) goes unstable from
# 0.4 on, so a load runs at 0.3 (docs/speed-accuracy.md)
FAST_STEP = {"pack": 1.0, "load": 0.3}


def stage_deposit(st) -> str:
    """A pack stage's deposition: the scene's, or for 'auto' drop unless the method is
    dynamic (today's route: the bed as generated)."""
    if st.deposit != "auto":
        return st.deposit
    return "none" if st.method == "dynamic" or st.kind != "pack" else "drop"


def stage_step_fraction(st) -> float | None:
    """A pack or load stage's step as a fraction of the Rayleigh time: the scene's
    step_fraction, else fast: FAST_STEP, fire: 1 (its largest step), dynamic: None
    (time.dt_mech)."""
    if st.step_fraction is not None:
        return st.step_fraction
    return {"fast": FAST_STEP.get(st.kind), "fire": 1.0}.get(st.method)


class SimulationError(RuntimeError):
    """The run became unphysical. Attributes: step, particle (or None), reason, time."""

    def __init__(self, reason: str, step: int, particle: int | None = None, time: float = 0.0,
                 stage: str = ""):
        self.reason, self.step, self.particle, self.time, self.stage = \
            reason, step, particle, time, stage
        who = f", particle {particle}" if particle is not None else ""
        super().__init__(f"simulation failed in stage {stage!r} at step {step} (t = {time:.6g} s"
                         f"{who}): {reason}")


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
        self.callbacks: list = []
        self._tick_hooks: list = []
        self.time = 0.0        # simulated time (s)
        self.heat_time = 0.0   # time spent in heat stages (s): the clock of walls' on_at
        self.steps = 0
        self.stage_name = "initial"
        self.checks: dict = {}
        self.stage_log: dict = {}
        self._writer = None
        self._mode = None
        self._overshoot = 0.0  # largest excursion beyond the temperature bounds (fraction)
        self._h_last = 0.0     # last step of an adaptive heat stage (s)
        self._resume: dict | None = None   # checkpoint metadata a resumed run starts from
        self._base: dict = {}  # clocks at the start of the running stage (checkpoints)
        self._build(threads)
        if output is not None:
            self._open_output(Path(output), force)

    # ------------------------------------------------------------------ building
    def _build(self, threads) -> None:
        sc = self.scene
        bed = build_bed(sc)
        self.bed = bed
        names = list(sc.materials)
        self.material_names = names
        mats = [sc.materials[n] for n in names]
        pm = names.index(sc.particles.material)
        n = len(bed.r)
        mat_p = sc.materials[sc.particles.material]
        self.dim = sc.dimension
        self.wall_names = wall_names(self.dim)
        self.top = 2 * self.dim - 1     # the top wall's index (the piston)
        if self.dim == 2:
            L = sc.particles.length
            self.mass = mat_p.density * math.pi * bed.r ** 2 * L        # kg, rho pi r^2 L
            self.inertia = 0.5 * self.mass * bed.r ** 2                 # kg m^2, solid cylinder
        else:
            self.mass = mat_p.density * 4.0 / 3.0 * math.pi * bed.r ** 3  # kg, sphere
            self.inertia = 0.4 * self.mass * bed.r ** 2                 # kg m^2, solid sphere
        self.heat_capacity = self.mass * mat_p.heat_capacity            # J/K
        self.mat = np.full(n, pm, np.int32)
        M = len(mats)
        pair = {k: np.zeros((M, M)) for k in ("E", "Er", "As", "G", "mu", "c", "kh")}
        for a, ma in enumerate(mats):
            for b, mb in enumerate(mats):
                self._fill(pair, (a, b), ma, mb)
        wall = {k: np.zeros((2 * self.dim, M)) for k in ("E", "Er", "As", "G", "mu", "c", "kh")}
        for w, wn in enumerate(self.wall_names):
            mw = sc.materials[sc.walls[wn].material]
            for a, ma in enumerate(mats):
                self._fill(wall, (w, a), ma, mw)
        self.friction = TANGENTIAL[sc.contact["tangential"]].springs and \
            (pair["mu"].max() > 0 or wall["mu"].max() > 0)

        dt, dt_r = mechanical_step(sc, bed)
        self.dt_mech = dt
        self.checks.update(dt_mech=dt, dt_rayleigh=dt_r, dt_mech_over_rayleigh=dt / dt_r)
        r_mean = float(bed.r.mean()) if n else 1.0
        skin = sc.neighbors["skin"] * r_mean
        try:
            self.engine = self._engine(bed, pair, wall, skin)
        except OverflowError as ex:
            raise SceneError([f"{sc.source}: neighbors.capacity: {ex}"]) from None
        self.n = n
        self._set_bounds(bed.T if n else np.array([sc.particles.initial_temperature]))
        self.weight = float(self.mass.sum() * sc.gravity)
        wt = np.array([sc.walls[w].temperature or 0.0 for w in self.wall_names])
        self.engine.push("walls", dict(wall_T=wt))
        if threads == 1:
            self.engine.parallel = self.engine.frozen_parallel = False
        if self.arch not in ("x64", "arm64"):  # a GPU: one thread per particle, never serial
            self.engine.parallel = self.engine.frozen_parallel = True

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

    def _fill(self, tab, idx, ma, mb) -> None:
        """Row idx of a pair table (see :class:`~tpd_taichi.engine.Engine`) for materials ma,
        mb; the damping coefficient is the normal law's calibration of the restitution."""
        soft = self.scene.contact["softening"]
        e = effective_modulus(ma.youngs_modulus, ma.poisson_ratio, mb.youngs_modulus,
                              mb.poisson_ratio)
        tab["E"][idx] = e * soft        # the forces' modulus
        tab["Er"][idx] = e              # the real one: contact radii and conductances
        tab["As"][idx] = soft ** (1.0 / 3.0)  # (E*_model / E*_real)^(1/3)
        tab["G"][idx] = soft * effective_shear_modulus(ma.shear_modulus, ma.poisson_ratio,
                                                       mb.shear_modulus, mb.poisson_ratio)
        tab["mu"][idx] = math.sqrt(ma.friction * mb.friction)
        e_rest = math.sqrt(ma.restitution * mb.restitution)
        tab["c"][idx] = resolve(NORMAL[self.scene.contact["normal"]].damping)(e_rest)
        tab["kh"][idx] = pair_conductivity(ma.conductivity, mb.conductivity)

    def _open_output(self, path: Path, force: bool) -> None:
        from .builder import check_disk
        from .io import RunWriter

        check_disk(self.scene, self.bed, path.parent)  # the whole run file must fit
        w = RunWriter(path, force=force, dim=self.dim)
        try:
            self._write_header(w)
        except BaseException:
            w.close("failed: the header could not be written")
            raise
        self._writer = w
        self.output = path

    def _write_header(self, w) -> None:
        import taichi as ti

        sc = self.scene
        w.write_header(
            meta=dict(tpd_version=__version__, taichi_version=".".join(map(str, ti.__version__)),
                      arch=self.arch, scene_name=sc.name, n_particles=self.n,
                      dimension=sc.dimension, python=sys.version.split()[0]),
            scene_toml=sc.to_toml(),
            particles=dict(r=self.bed.r, m=self.mass, C=self.heat_capacity, material=self.mat,
                           materials=self.material_names),
            stage_names=[s.name for s in sc.stages])
        w.set_checks(self.checks)

    # ------------------------------------------------------------------ public API
    def on_tick(self, callback) -> None:
        """Call ``callback(sim, stage)`` after every chunk of steps inside a stage (the
        real-time viewer draws from here). ``series_every`` steps make one chunk."""
        self._tick_hooks.append(callback)

    def _tick(self, st) -> None:
        for cb in self._tick_hooks:
            cb(self, st)

    def on_frame(self, callback) -> None:
        """Call ``callback(sim, frame)`` at every output frame (frame: dict of arrays)."""
        self.callbacks.append(callback)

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
                e.nl.build(e.x, e.r)
            except OverflowError as ex:
                raise SimulationError(str(ex), self.steps, None, self.time,
                                      self.stage_name) from None
        e.clear_failure()  # a new state: an earlier failure no longer applies
        self._mode = None

    def contacts(self) -> dict:
        """Touching pairs, each once (i < j): i, j, fn (N, elastic), fd (N, dashpot), ft (N,
        tangential: along t in 2-D, a vector in 3-D), xi (m, spring), a (m), H (W/K), q (W, j into
        i); see :meth:`tpd_taichi.engine.Engine.contacts` for the definitions."""
        return self.engine.contacts()

    def wall_contacts(self) -> dict:
        """Particle-wall contacts: i, wall (index into :attr:`wall_names`), fn, fd, ft (N), xi
        (m), a (m), H (W/K), q (W, from the wall into the particle)."""
        w = self.engine.pull("walls")
        return self.engine.wall_contacts(w["wall_T"], w["wall_on"].astype(bool))

    def _contact_lists(self) -> tuple[dict, dict]:
        """(:meth:`contacts`, :meth:`wall_contacts`) from one pass of the listing kernel."""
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
        nl = self.engine.nl
        i, j = nl.pairs()
        return dict(i=i, j=j, x_ref=nl.x_ref.to_numpy(), skin=float(nl.skin))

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

    def step(self, n: int = 1, heat: bool = False) -> None:
        """Advance n coupled DEM steps of dt_mech (explicit heat too when heat=True)."""
        if self._mode != "coupled":
            self._prime()
        self._advance_coupled(n, heat)

    def _prime(self) -> None:
        self.engine.clear_failure()
        try:
            self.engine.prime(self.dt_mech, False)
        except OverflowError as ex:
            raise SimulationError(str(ex), self.steps, None, self.time, self.stage_name) from None
        self._mode = "coupled"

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
            elif self._writer is not None and self._writer.nframes == 0:
                self._frame(end=True)
                self._checkpoint(0, None)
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
        if self._writer is not None:
            w, self._writer = self._writer, None
            problem = w.close(status)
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
        elif st.kind in ("pack", "load"):
            info = self._run_mech(st, _progress)
        elif st.mechanics == "frozen":
            info = self._run_frozen(st, _progress)
        else:
            info = self._run_coupled_heat(st, _progress)
        info.update(kind=st.kind, t_start=t0, t_end=self.time, steps=self.steps - s0,
                    wall_time=_time.perf_counter() - w0)
        self.stage_log[st.name] = info
        if self._writer is not None:
            self._writer.stage(st.name, info)
            self._writer.set_checks(self.checks)
        self._frame(end=True)
        self._checkpoint(self.stage_index + 1, None)
        if not info.get("converged", True):
            warnings.warn(f"stage {st.name!r}: {info['reason']}", RuntimeWarning, stacklevel=2)
        return info

    # ------------------------------------------------------------------ checkpoints
    def _checkpoint(self, stage_index: int, progress: dict | None) -> None:
        """Write a full-state checkpoint (see :meth:`resume`) when the scene asks for one here:
        output.checkpoints = 'stages' at the start and the end of every stage, 'frames' also
        at every frame inside a stage, 'none' never."""
        mode = self.scene.output.get("checkpoints", "stages")
        if self._writer is None or mode == "none" or (progress is not None and mode != "frames"):
            return
        if progress is not None:
            progress = dict(progress, **self._base,
                            wall_time=_time.perf_counter() - self._wall0)
        meta = dict(stage_index=stage_index, progress=progress, time=self.time,
                    heat_time=self.heat_time, steps=self.steps, checks=self.checks,
                    stage_log=self.stage_log, overshoot=self._overshoot, h_last=self._h_last,
                    mode=list(self._mode) if isinstance(self._mode, tuple) else self._mode,
                    T_bounds=list(self.T_bounds),
                    frozen_passes=int(self.engine.network.passes[None])
                    if self.engine.network is not None else None)
        state = self.engine.get_state()
        if progress is not None and getattr(self, "_heat_arrays", None):
            state.update(self._heat_arrays)  # the exponential window's start (resume rebuilds it)
        self._writer.checkpoint(state, meta)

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

        from .io import RunWriter, check_format, read_checkpoint, resume_source, toml_dict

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
        sim._writer = RunWriter(target, force=force, resume_from=src, dim=scene.dimension)
        sim._writer.truncate(meta["nframes"], meta["series_length"], list(meta["stage_log"]))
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
        self._frozen_passes = meta.get("frozen_passes")
        self._resume_arrays = {k: v for k, v in state.items() if k.startswith("heat_window_")}

    # ------------------------------------------------------------------ stages
    def _ke_threshold(self, st) -> float:
        if st.ke_threshold is not None:
            return st.ke_threshold
        g = self.scene.gravity if self.scene.gravity > 0 else 9.80665
        return 1e-7 * float(self.mass.mean()) * g * 2.0 * float(self.bed.r.mean())

    def _run_mech(self, st, resume: dict | None = None) -> dict:
        e = self.engine
        top = self.scene.walls["top"]
        if resume is not None:  # state, forces and servo come from the checkpoint
            self._mode = "coupled"
        elif st.kind == "pack":
            if stage_deposit(st) == "drop":
                x = drop(e.pull("motion")["x"], self.bed.r,
                         float(e.wall_pos[2 * self.dim - 2]))
                self.set_state(x=x, v=np.zeros_like(x))
            e.piston_on[None] = 0
            e.v_top[None] = 0.0
            if top.mechanics == "piston":  # park the piston at the top of the box
                e.wall_pos[self.top] = self.bed.height
        else:
            x, r = e.pull("motion")["x"], self.bed.r
            e.wall_pos[self.top] = float(np.max(x[:, -1] + r))
            e.v_top[None] = 0.0
            e.piston_target[None] = top.load
            e.piston_vmax[None] = top.max_speed
            e.piston_on[None] = 0 if st.method == "fire" else 1  # FIRE moves it as a dof
        fire = st.method == "fire"
        frac = stage_step_fraction(st)
        # a step the scene gives explicitly (time.dt_mech, not "auto") is used as given
        explicit = self.scene.time["dt_mech"] != "auto" and st.step_fraction is None
        dt = self.dt_mech if fire or frac is None or explicit else \
            frac * self.checks["dt_rayleigh"]
        if resume is None:
            e.damping[None] = st.damping
            self._prime()
            if fire:
                self._fire_start()
        else:
            if fire:
                self._fire_restore(resume["fire"])
        thr = self._ke_threshold(st)
        max_steps = int(math.ceil(st.max_time / dt))
        if self.max_steps is not None:
            max_steps = min(max_steps, self.max_steps)
        frame_every = max(max_steps // st.frames, 1) if st.frames else None
        bar = self._bar(st, max_steps)
        done, k, reason = False, (resume or {}).get("k", 0), ""
        chunk = st.series_every
        if bar and k:
            bar.update(k)
        residual = math.nan
        cap0 = max_steps
        p_prev = max(self._fire_state()["time"] / st.max_time, k / cap0) if fire else 0.0
        while k < max_steps:
            nstep = min(chunk, max_steps - k)
            if fire:
                self._advance_fire(nstep, st)
                if self._fire_state()["time"] >= st.max_time:
                    max_steps = k + nstep  # the simulated-time limit, reached in fewer steps
            else:
                self._advance_coupled(nstep, False, dt)
            k += nstep
            row = self._sample()
            ke_mean = row["ke"] / self.n
            wf = row["wall_force"]
            carried = self.weight + (top.load or 0.0) * (st.kind == "load")
            balance = abs(wf[:, -1].sum() - self.weight) / max(carried, 1e-300)
            ok = ke_mean < thr and (carried == 0 or balance < st.tolerance)
            if fire:
                residual = self.residual_force(st.kind == "load")
                ok = ok and residual < st.force_tolerance
            if st.kind == "load":
                err = abs(row["piston_force"] - top.load) / top.load
                ok = ok and err < st.tolerance
                if bar:
                    bar.criteria(ke_mean / thr, balance / st.tolerance if carried else None,
                                 err / st.tolerance, row["piston_force"] / top.load)
            elif bar:
                bar.criteria(ke_mean / thr, balance / st.tolerance if carried else None)
            if bar:
                bar.update(nstep)
            self._tick(st)
            if ok:
                done = True
                reason = (f"converged: KE/particle {ke_mean:.3g} J < {thr:.3g} J, force balance "
                          f"{balance:.2g}")
                break
            if fire:  # frames evenly spaced in the stage's progress towards its limit: the
                # larger of FIRE's time over max_time and the steps over the step cap
                p = max(self._fire_state()["time"] / st.max_time, k / cap0)
                due = st.frames and math.floor(p * st.frames) > math.floor(p_prev * st.frames)
                p_prev = p
            else:
                due = frame_every and k % frame_every < chunk
            if due and k < max_steps:
                self._frame(progress=dict(k=k, **({"fire": self._fire_state()} if fire
                                                   else {})))
        if bar:
            bar.close()
        if not done:
            capped = self.max_steps is not None and k >= self.max_steps
            more = f", residual force {residual:.3g} of a particle's load" if fire else ""
            if st.kind == "load":
                more += f", piston force {row['piston_force'] / top.load:.4g} of the target"
            reason = ("stopped at --max-steps" if capped else
                      f"not converged after {st.max_time:g} s (KE/particle {ke_mean:.3g} J, "
                      f"threshold {thr:.3g} J, balance {balance:.3g}{more}); raise max_time")
        if fire:
            info = self._fire_state()
            self.checks.update({f"{st.name}_fire_{k}": info[k] for k in ("restarts", "dt", "time")})
            self.checks[f"{st.name}_residual_force"] = residual
            if done:
                reason += f", residual force {residual:.2g} of a particle's load (FIRE, " \
                    f"{info['restarts']:.0f} " \
                    "restarts)"
            self.time = self._base["t0"] + info["time"]
            # the velocities are FIRE's, not a dynamics': the bed is at rest to the criteria
            e.v.fill(0.0)
            e.omega.fill(0.0)
            e.v_top[None] = 0.0
        e.damping[None] = 0.0
        self._mode = None  # the forces still hold the stage's damping: recompute before stepping
        if st.kind == "load":
            self._contact_checks()
        return dict(converged=done or (self.max_steps is not None and k >= self.max_steps),
                    reason=reason, dt=dt, ke_threshold=thr)

    # ------------------------------------------------------------------ FIRE
    def _fire_start(self) -> None:
        """A FIRE stage starts at rest at dt_mech with alpha0 (the forces are primed)."""
        from .engine import FIRE_ALPHA, FIRE_DT

        e = self.engine
        e.v.fill(0.0)
        e.omega.fill(0.0)
        e.fire.fill(0.0)
        e.fire[FIRE_DT] = self.dt_mech
        e.fire[FIRE_ALPHA] = FIRE_PARAMS["alpha0"]

    def _fire_state(self) -> dict:
        """The FIRE minimiser's state (stored in a checkpoint's progress)."""
        from .engine import FIRE_ALPHA, FIRE_DT, FIRE_NPOS, FIRE_POWER, FIRE_RESTARTS, FIRE_TIME

        f = self.engine.pull("flags")["fire"]
        return dict(dt=float(f[FIRE_DT]), alpha=float(f[FIRE_ALPHA]),
                    npos=float(f[FIRE_NPOS]), time=float(f[FIRE_TIME]),
                    restarts=float(f[FIRE_RESTARTS]), power=float(f[FIRE_POWER]))

    def _fire_restore(self, state: dict) -> None:
        from .engine import FIRE_ALPHA, FIRE_DT, FIRE_NPOS, FIRE_POWER, FIRE_RESTARTS, FIRE_TIME

        f = np.zeros_like(self.engine.pull("flags")["fire"])
        for slot, key in ((FIRE_DT, "dt"), (FIRE_ALPHA, "alpha"), (FIRE_NPOS, "npos"),
                          (FIRE_TIME, "time"), (FIRE_RESTARTS, "restarts"),
                          (FIRE_POWER, "power")):
            f[slot] = state[key]
        self.engine.push("flags", dict(fire=f))

    def _advance_fire(self, n: int, st) -> None:
        """n FIRE steps (Engine.fire_steps); the run's clocks advance by the steps taken."""
        from .engine import FIRE_DT, FIRE_TIME

        e = self.engine
        s0, t0 = int(e.step_no[None]), float(e.fire[FIRE_TIME])
        dt_max = stage_step_fraction(st) * self.checks["dt_rayleigh"]
        done = e.fire_steps(n, dt_max=dt_max, dt_min=FIRE_PARAMS["dt_min"] * self.dt_mech,
                            m_piston=self._piston_mass() if st.kind == "load" else 0.0,
                            **{k: v for k, v in FIRE_PARAMS.items() if k != "dt_min"})
        self._check_failure(s0, float(e.fire[FIRE_DT]))
        self.steps += done
        self.time += float(e.fire[FIRE_TIME]) - t0

    def _piston_mass(self) -> float:
        """FIRE's inertia of the piston (kg): the mass of one layer of particles (the bed's
        mass times a mean diameter over its height), so that the piston on the top layer
        moves on the time scale of a particle on its neighbours."""
        x = self.engine.pull("motion")["x"][:, -1]
        h = float(np.max(x + self.bed.r))
        return float(self.mass.sum()) * min(2.0 * float(self.bed.r.mean()) / h, 1.0)

    def force_scale(self, load: bool = False) -> float:
        """The force one particle carries (N): its mean weight m g, plus with ``load`` the
        piston load per column of particles (load x (2 r_mean)^(dim-1) / the box's
        cross-section); the unit of :meth:`residual_force`."""
        g = self.scene.gravity if self.scene.gravity > 0 else 9.80665
        f = float(self.mass.mean()) * g
        top = self.scene.walls["top"]
        if load and top.load:
            d = 2.0 * float(self.bed.r.mean())
            area = self.bed.width if self.dim == 2 else self.bed.width * self.bed.depth
            f += top.load * d ** (self.dim - 1) / area
        return f

    def residual_force(self, load: bool = False) -> float:
        """rms over the particles of the net force |F_i| (gravity, contacts, walls and the
        background damping of the last force pass) in units of :meth:`force_scale`: 0 in
        static equilibrium."""
        if not self.n:
            return 0.0
        f = self.engine.pull("motion")["f"].astype(np.float64)
        return float(np.sqrt(np.mean(np.sum(f * f, axis=1))) / self.force_scale(load))

    def _warn_biot(self, bi: float) -> None:
        # a law that is not lumped (line) contains each particle's internal resistance
        if CONDUCTANCE[self.scene.contact["conductance"]].lumped:
            _warn_biot(bi)

    def _contact_checks(self) -> None:
        """Largest Biot number 2a/(pi r) (Eq. 6) of the loaded bed; warn above 0.1."""
        c, w = self._contact_lists()
        if len(c["a"]) == 0 and len(w["a"]) == 0:
            return
        r = self.bed.r
        bi = max(float(np.max(2.0 * c["a"] / (math.pi * np.minimum(r[c["i"]], r[c["j"]])),
                              initial=0.0)),
                 float(np.max(2.0 * w["a"] / (math.pi * r[w["i"]]), initial=0.0)))
        self.checks["biot_max"] = bi
        self.checks["contact_force_mean"] = float(np.mean(c["fn"])) if len(c["fn"]) else 0.0
        self._warn_biot(bi)

    def _warn_no_contacts(self, st, pairs: int | None = None, walls: int | None = None) -> None:
        """Warn when a heat stage starts on a bed where nothing touches (e.g. a heat stage
        before any pack): no heat can flow through contacts."""
        if pairs is None:
            pairs, walls = (len(lst["i"]) for lst in self._contact_lists())
        if pairs == 0 and walls == 0:
            what = "nothing can conduct" if st.mechanics == "frozen" else \
                "nothing conducts until particles touch"
            warnings.warn(f"stage {st.name!r}: the bed has no contacts (no particle touches "
                          f"another or a wall): {what}; add a pack or load stage before it?",
                          RuntimeWarning, stacklevel=4)

    def _switch_on_times(self) -> list[tuple[int, float]]:
        """(wall index, switch-on time in s relative to the running stage's start on the heat
        clock) of each fixed-temperature wall (negative: already due)."""
        h0 = self._base.get("heat_time0", self.heat_time)
        return [(w, self.scene.walls[wn].on_at - h0)
                for w, wn in enumerate(self.wall_names) if self.scene.walls[wn].thermal == "fixed"]

    def _heat_plan(self, st, dt):
        """(nsteps, dt, frame steps, {step: walls switching on}) for a heat stage of step dt."""
        nsteps = max(int(math.ceil(st.duration / dt * (1 - 1e-12))), 1)
        if st.frames > 1:  # a multiple of the frame count: frames fall on k * duration / frames
            nsteps = -(-nsteps // st.frames) * st.frames
        dt = st.duration / nsteps
        if self.max_steps is not None:
            nsteps = min(nsteps, self.max_steps)
        frames = {int(round(k * nsteps / st.frames)) for k in range(1, st.frames)} \
            if st.frames else set()
        switch: dict[int, list[int]] = {}
        for w, t_on in self._switch_on_times():
            s = max(int(math.ceil(t_on / dt - 1e-9)), 0)
            if s < nsteps:
                switch.setdefault(s, []).append(w)
        return nsteps, dt, {f for f in frames if 0 < f < nsteps}, switch

    def _run_heat(self, st, advance, plan, resume: dict | None = None) -> dict:
        nsteps, dt, frames, switch = plan
        e = self.engine
        bar = self._bar(st, nsteps)
        k = (resume or {}).get("k", 0)
        if bar and k:
            bar.update(k)
        on = e.pull("walls")["wall_on"].astype(bool)
        for target in sorted(set(frames) | set(switch) | {nsteps}):
            if resume is not None and target <= resume["k"]:
                continue  # done before the checkpoint
            while k < target:
                nstep = min(st.series_every, target - k)
                advance(nstep, dt)
                self.heat_time += nstep * dt
                k += nstep
                self._sample(check_T=True)
                if bar:
                    bar.update(nstep)
                self._tick(st)
            if k in switch:
                on[switch[k]] = True
                e.set_wall_heating(on)
            if k in frames:
                self._frame(progress=dict(k=k))
        if bar:
            bar.close()
        capped = self.max_steps is not None and nsteps == self.max_steps
        return dict(converged=True, dt=dt,
                    reason="stopped at --max-steps" if capped else "duration reached")

    def _run_frozen(self, st, resume: dict | None = None) -> dict:
        e = self.engine
        e.v_top[None] = 0.0
        e.piston_on[None] = 0
        try:
            net = e.freeze()
        except OverflowError as ex:
            raise SimulationError(str(ex), self.steps, None, self.time, self.stage_name) from None
        self.frozen_network = net
        off = net["offsets"]
        owner = np.repeat(np.arange(self.n), np.diff(off))  # particle of each network entry
        self._check_frozen_overlaps(owner, net["j"])
        if resume is None:
            self._warn_no_contacts(st, len(net["j"]), int(np.count_nonzero(net["wall_H"])))
        if resume is not None and getattr(self, "_frozen_passes", None) is not None:
            e.network.passes[None] = self._frozen_passes
        sumH = np.bincount(owner, weights=net["H"], minlength=self.n)
        fixed = np.array([self.scene.walls[w].thermal == "fixed" for w in self.wall_names])
        wH_fixed = net["wall_H"][:, fixed]
        sumH = sumH + wH_fixed.sum(axis=1)
        C = self.heat_capacity
        has = sumH > 0
        limit = float(np.min(C[has] / sumH[has])) if has.any() else math.inf
        t = self.scene.time
        if t["dt_heat"] == "auto":
            dt = t["heat_fraction"] * limit if math.isfinite(limit) else st.duration
        else:
            dt = float(t["dt_heat"])
            if dt > limit and not t["force"] and \
                    HEAT_INTEGRATORS[st.integrator].runner == "explicit":
                raise SceneError([f"{self.scene.source}: time.dt_heat: got {dt:.4g} s; expected "
                                  f"<= the explicit stability limit min_i C_i / sum_j H_ij = "
                                  f"{limit:.4g} s; set time.force = true to run anyway"])
        dt = min(dt, st.duration)
        explicit = HEAT_INTEGRATORS[st.integrator].runner == "explicit"
        if explicit:
            plan = self._heat_plan(st, dt)
            dt = plan[1]
        Hmax = max(net["H"].max() if len(net["H"]) else 0.0,
                   wH_fixed.max() if wH_fixed.size else 0.0)  # walls count too (Eq. 7)
        self.checks.update(heat_integrator=st.integrator, dt_heat=dt, dt_heat_limit=limit,
                           dt_heat_over_limit=dt / limit,
                           eq7_ratio_max=float(Hmax * dt / C.min()) if self.n else 0.0,
                           frozen_contacts=len(net["H"]) // 2)
        try:
            from .thermal import slowest_mode_time

            self.checks["slowest_mode_time"] = slowest_mode_time(net, C, fixed)
        except Exception:  # noqa: BLE001 - a diagnostic only (ARPACK may not converge)
            self.checks["slowest_mode_time"] = float("nan")
        k_s = self.scene.materials[self.scene.particles.material].conductivity
        if (len(net["H"]) or wH_fixed.size) and k_s > 0:
            r = self.bed.r
            bi = max(float(np.max(net["H"] / (k_s * math.pi * r[owner]), initial=0.0)),
                     float(np.max(wH_fixed / (k_s * math.pi * r[:, None]), initial=0.0)))
            self.checks["biot_max"] = bi
            self._warn_biot(bi)
        self._mode = ("frozen",)
        if explicit:
            e.network.set_bounds(*self._allowed_bounds(
                HEAT_INTEGRATORS[st.integrator].bound_tolerance))
            return self._run_heat(st, self._advance_frozen, plan, resume)
        if HEAT_INTEGRATORS[st.integrator].runner == "exponential":
            return self._run_heat_exponential(st, resume)
        return self._run_heat_adaptive(st, dt, limit, resume)

    def _check_frozen_overlaps(self, owner, j) -> None:
        """A frozen network inherits its overlaps: refuse one beyond contact.max_overlap (the
        coupled stages flag it every step) with a SimulationError naming the particle."""
        x, r = self.engine.pull("motion")["x"].astype(np.float64), self.bed.r
        lim = self.scene.contact["max_overlap"]
        d = pair_overlaps(x, r, owner, j)
        bad = np.flatnonzero(d > lim * np.minimum(r[owner], r[j]))
        wd = wall_overlaps(x, r, self.engine.pull("walls")["wall_pos"])
        wbad = np.argwhere(wd > lim * r[:, None])
        if len(bad) == 0 and len(wbad) == 0:
            return
        if len(bad):
            k = bad[0]
            i, what = int(owner[k]), f"particles {owner[k]} and {j[k]} overlap by {d[k]:.3g} m"
        else:
            i, w = map(int, wbad[0])
            what = f"particle {i} reaches {wd[i, w]:.3g} m into the {self.wall_names[w]} wall"
        raise SimulationError(f"{what}, beyond contact.max_overlap = {lim:g} of the radius "
                              f"({len(bad)} pairs, {len(wbad)} wall contacts): the frozen "
                              "network would conduct through a blown-up contact", self.steps,
                              i, self.time, self.stage_name)

    def _run_heat_adaptive(self, st, dt0: float, limit: float,
                           resume: dict | None = None) -> dict:
        """A frozen heat stage with rkl2 or an implicit integrator: steps grow geometrically
        from dt0 by st.dt_growth up to st.dt_max and are cut to land on every frame time,
        wall switch-on time and the stage end."""
        from .thermal import THETA, rkl2_stages

        e, net = self.engine, self.engine.network
        dur = st.duration
        marks = {dur}
        frames = {k * dur / st.frames for k in range(1, st.frames)} if st.frames else set()
        marks |= frames
        switch: dict[float, list[int]] = {}
        for w, t_on in self._switch_on_times():
            ts = max(t_on, 0.0)
            if ts < dur:
                switch.setdefault(ts, []).append(w)
        marks |= set(switch)
        on = e.pull("walls")["wall_on"].astype(bool)
        if 0.0 in switch:
            on[switch.pop(0.0)] = True
            e.set_wall_heating(on)
        dt_max = st.dt_max if st.dt_max is not None else math.inf
        theta = THETA.get(st.integrator)
        stats = dict(steps=0, cg_iterations=0, cg_iterations_max=0, rkl2_stages_max=0,
                     dt_largest=0.0)
        bar = self._bar(st, dur, unit="s")
        t, dt, cap = 0.0, min(dt0, dt_max), self.max_steps
        if resume is None:
            self._overshoot = 0.0
            self._h_last = 0.0
        else:  # overshoot and the last step were restored with the checkpoint
            t, dt, stats = resume["t"], resume["dt"], dict(resume["stats"])
            if bar:
                bar.update(t)
        since = 0
        for mark in sorted(marks):
            if resume is not None and mark <= resume["t"]:
                continue  # done before the checkpoint
            while t < mark * (1.0 - 1e-12) and (cap is None or stats["steps"] < cap):
                h = min(dt, mark - t)
                if mark - t - h < 1e-3 * h:  # no sliver step before a mark
                    h = mark - t
                if theta is None:
                    s = rkl2_stages(h, limit) if math.isfinite(limit) else 2
                    net.rkl2(h, s)
                    stats["rkl2_stages_max"] = max(stats["rkl2_stages_max"], s)
                else:
                    its, ok = net.theta_step(h, theta, st.cg_tolerance, st.cg_max_iterations)
                    stats["cg_iterations"] += its
                    stats["cg_iterations_max"] = max(stats["cg_iterations_max"], its)
                    if not ok:
                        raise SimulationError(
                            f"conjugate gradients did not reach cg_tolerance = "
                            f"{st.cg_tolerance:g} in cg_max_iterations = "
                            f"{st.cg_max_iterations} (step {h:.4g} s); raise "
                            "cg_max_iterations or lower dt_max", self.steps + 1, None,
                            self.time + h, self.stage_name)
                stats["steps"] += 1
                stats["dt_largest"] = max(stats["dt_largest"], h)
                self._h_last = h
                t = mark if h == mark - t else t + h
                self.steps += 1
                self.time += h
                self.heat_time += h
                dt = min(dt * st.dt_growth, dt_max)
                since += 1
                if bar:
                    bar.update(h)
                    bar.set_postfix_str(f"step {stats['steps']} dt={h:.3g} s", refresh=False)
                if since >= st.series_every:
                    since = 0
                    self._sample(check_T=True)
                    self._tick(st)
            if since:
                since = 0
                self._sample(check_T=True)
                self._tick(st)
            if cap is not None and stats["steps"] >= cap:
                break  # --max-steps: no further switches or frames at the same time
            if mark in switch:
                on[switch[mark]] = True
                e.set_wall_heating(on)
                dt = min(dt0, dt_max)  # a new front: small steps again (CN would ring)
            if mark in frames:
                self._frame(progress=dict(t=t, dt=dt, stats=stats))
        if bar:
            bar.close()
        self.checks.update({f"heat_{k}": v for k, v in stats.items()})
        self.checks["heat_overshoot_max"] = self._overshoot
        # Eq. 7 (quasi-steady contacts) for the largest step taken, not only the first
        self.checks["eq7_ratio_max"] = self.checks["eq7_ratio_max"] * \
            stats["dt_largest"] / dt0 if dt0 > 0 else self.checks["eq7_ratio_max"]
        self._h_last = 0.0
        if self._overshoot > 1e-3:
            warnings.warn(f"stage {st.name!r}: {st.integrator} overshot the temperature bounds "
                          f"by {self._overshoot:.2g} of the span (not monotone at these steps); "
                          "lower dt_growth or use implicit_euler", RuntimeWarning, stacklevel=3)
        capped = cap is not None and stats["steps"] >= cap
        return dict(converged=True, dt=dt0, integrator=st.integrator, **stats,
                    reason="stopped at --max-steps" if capped else "duration reached")

    def _run_heat_exponential(self, st, resume: dict | None = None) -> dict:
        """A frozen heat stage solved exactly in time (tpd_taichi.thermal.KrylovExponential):
        output times are the frames, the wall switch-on times and the stage end, and points at
        most dt_max apart in between (a finer time series); each is one "step". One Krylov
        space (a window) serves the output times from its start up to KRYLOV_SPAN times its
        first one or the next switch-on; the next window starts from the state reached. A
        checkpoint inside a window stores the window's start state, so that a resume rebuilds
        the same space (bit-identical)."""
        from .thermal import KRYLOV_SPAN, KrylovExponential

        e = self.engine
        dur = st.duration
        frames = {k * dur / st.frames for k in range(1, st.frames)} if st.frames else set()
        switch: dict[float, list[int]] = {}
        for w, t_on in self._switch_on_times():
            ts = max(t_on, 0.0)
            if ts < dur:
                switch.setdefault(ts, []).append(w)
        on = e.pull("walls")["wall_on"].astype(bool)
        if 0.0 in switch:
            on[switch.pop(0.0)] = True
            e.set_wall_heating(on)
        marks = sorted(frames | set(switch) | {dur})
        points, prev = [], 0.0
        for mark in marks:  # dt_max subdivides each interval between marks evenly
            n = max(int(math.ceil((mark - prev) / st.dt_max * (1 - 1e-12))), 1) \
                if st.dt_max is not None else 1
            points += [prev + (mark - prev) * k / n for k in range(1, n)] + [mark]
            prev = mark
        solver = KrylovExponential(self.frozen_network, self.heat_capacity)
        wall_T = e.pull("walls")["wall_T"]
        stats = dict(steps=0, krylov_windows=0, krylov_solves=0, krylov_dimension_max=0,
                     krylov_estimate_max=0.0, dt_largest=0.0)
        bar = self._bar(st, dur, unit="s")
        cap = self.max_steps
        t, win, ia = 0.0, None, 0   # time, window, index of its first point
        if resume is None:
            self._overshoot = 0.0
            self._h_last = 0.0
        else:
            t, stats = resume["t"], dict(resume["stats"])
            if bar:
                bar.update(t)
        i = next((k for k, p in enumerate(points) if p > t * (1.0 + 1e-12)), len(points))
        arrays = getattr(self, "_resume_arrays", None) if resume is not None else None
        self._resume_arrays = None
        if resume is not None and resume.get("window_t") is not None and arrays:
            ta, Ta, Ea = resume["window_t"], arrays["heat_window_T"], arrays["heat_window_E"]
            ia = next(k for k, p in enumerate(points) if p > ta * (1.0 + 1e-12))
            win = self._krylov_window(st, solver, Ta, on, wall_T, points, ia, ta, switch,
                                      KRYLOV_SPAN)
        while i < len(points) and (cap is None or stats["steps"] < cap):
            if win is None or i - ia >= len(win.times):
                ta, Ta, Ea, ia = t, e.pull("heat")["T"], e.pull("walls")["wall_energy"], i
                win = self._krylov_window(st, solver, Ta, on, wall_T, points, ia, ta, switch,
                                          KRYLOV_SPAN)
                stats["krylov_windows"] += 1
                stats["krylov_solves"] += win.dimension
                stats["krylov_dimension_max"] = max(stats["krylov_dimension_max"],
                                                    win.dimension)
                stats["krylov_estimate_max"] = max(stats["krylov_estimate_max"],
                                                   win.estimate)
            self._heat_arrays = dict(heat_window_T=Ta, heat_window_E=Ea)
            T, E = win.state(i - ia)
            e.push("heat", dict(T=T))
            e.push("walls", dict(wall_energy=Ea + E))
            p = points[i]
            h = p - t
            t = p
            i += 1
            stats["steps"] += 1
            stats["dt_largest"] = max(stats["dt_largest"], h)
            self._h_last = h
            self.steps += 1
            self.time += h
            self.heat_time += h
            if bar:
                bar.update(h)
                bar.set_postfix_str(f"window {stats['krylov_windows']} dim {win.dimension}",
                                    refresh=False)
            self._sample(check_T=True)
            self._tick(st)
            if p in switch:
                on[switch[p]] = True
                e.set_wall_heating(on)
                win = None
            if p in frames:
                self._frame(progress=dict(t=t, stats=stats,
                                          window_t=None if win is None or
                                          i - ia >= len(win.times) else ta))
        self._heat_arrays = None
        if bar:
            bar.close()
        self.checks.update({f"heat_{k}": v for k, v in stats.items()})
        self.checks["heat_overshoot_max"] = self._overshoot
        # eq7_ratio_max stays that of time.dt_heat: no step is taken, the lumped network is
        # solved exactly, so no step has to stay below the particles' time constant
        self._h_last = 0.0
        capped = cap is not None and stats["steps"] >= cap
        return dict(converged=True, dt=stats["dt_largest"], integrator=st.integrator, **stats,
                    factor_time=solver.factor_time,  # this process's factorisations (s)
                    reason="stopped at --max-steps" if capped else "duration reached")

    def _krylov_window(self, st, solver, Ta, on, wall_T, points, ia, ta, switch, span):
        """The Krylov window from the state Ta (K) at stage time ta (s) over points[ia:] up to
        the next switch-on and span times the first interval; a SimulationError when not even
        the first output time converges."""
        first = points[ia] - ta
        ts = []
        for p in points[ia:]:
            if ts and p - ta > span * first * (1 + 1e-12):
                break
            ts.append(p - ta)
            if p in switch:
                break
        win = solver.window(Ta, on, wall_T, ts, st.krylov_tolerance)
        if not len(win.times):
            raise SimulationError(
                f"the Krylov exponential did not reach krylov_tolerance = "
                f"{st.krylov_tolerance:g} within {win.dimension} dimensions (estimate "
                f"{win.estimate:.2g}) for the interval {first:.4g} s; set a smaller dt_max",
                self.steps + 1, None, self.time + first, self.stage_name)
        return win

    def _run_coupled_heat(self, st, resume: dict | None = None) -> dict:
        e = self.engine
        top = self.scene.walls["top"]
        dt = self.dt_mech
        plan = self._heat_plan(st, dt)
        advance = lambda n, d: self._advance_coupled(n, True, d)  # noqa: E731
        if resume is not None:  # forces and the servo come from the checkpoint
            self._mode = "coupled"
            return self._run_heat(st, advance, plan, resume)
        if top.mechanics == "piston" and "load" in [self.stage_log.get(n, {}).get("kind")
                                                    for n in self.stage_log]:
            e.piston_target[None] = top.load  # keep the load while heating
            e.piston_vmax[None] = top.max_speed
            e.piston_on[None] = 1
        self._prime()
        self._warn_no_contacts(st)
        return self._run_heat(st, advance, plan)

    # ------------------------------------------------------------------ stepping
    def _advance_coupled(self, n: int, heat: bool, dt: float | None = None) -> None:
        dt = self.dt_mech if dt is None else dt
        e = self.engine
        s0 = int(e.step_no[None])
        done = e.step(dt, n, heat)
        self._check_failure(s0, dt)
        self.steps += done
        self.time += done * dt

    def _advance_frozen(self, n: int, dt: float) -> None:
        net = self.engine.network
        p0 = int(net.passes[None])
        self.engine.frozen_steps(dt, n)
        bad = net.violation()
        if bad is not None:  # checked every explicit pass, not only at samples
            k = bad[0] - p0
            raise self._bounds_error(bad[2], bad[1], "euler", self.steps + k, self.time + k * dt)
        self.steps += n
        self.time += n * dt

    def _check_failure(self, s0: int, dt: float) -> None:
        """Raise SimulationError for a failure flagged during the chunk that began at the
        engine's coupled step s0; steps and times are reported on the run's own clock."""
        from .engine import FAIL_TEXT

        e = self.engine
        try:
            e.nl.check_overflow()
        except OverflowError as ex:
            k = int(e.step_no[None]) - s0
            raise SimulationError(str(ex), self.steps + k, None, self.time + k * dt,
                                  self.stage_name) from None
        f = e.read_failure()
        if f is None:
            return
        code, i, step = f
        k = step - s0  # step within this chunk (from 1)
        x = e.pull("motion")["x"][i]
        raise SimulationError(f"{FAIL_TEXT.get(code, 'failure')} (x = {x.tolist()} m); the "
                              f"step dt_mech = {self.dt_mech:.3g} s may be too large or the "
                              "scene unstable", self.steps + k, int(i), self.time + k * dt,
                              self.stage_name)

    def _sample(self, check_T: bool = False) -> dict:
        e = self.engine
        T = e.pull("heat")["T"]
        w = e.pull("walls")
        wf = w["wall_force"]
        row = dict(time=self.time, stage=self.stage_index, step=self.steps,
                   ke=self.kinetic_energy(), heat_stored=math.fsum(self.heat_capacity * T),
                   piston_y=float(w["wall_pos"][self.top]), piston_force=float(-wf[self.top, -1]),
                   wall_force=wf,
                   wall_q=e.frozen_wall_flow() if self._mode == ("frozen",) else w["wall_q"],
                   wall_energy=w["wall_energy"])
        if check_T and self.n:
            self._check_bounds(T)
        if self._writer is not None:
            self._writer.sample(row)
        return row

    def _h_ratio(self) -> float:
        """The current heat step over the explicit limit (the last step of an adaptive stage)."""
        lim = self.checks.get("dt_heat_limit", float("nan"))
        return self._h_last / lim if self._h_last else self.checks.get("dt_heat_over_limit",
                                                                        float("nan"))

    def _allowed_bounds(self, tol: float) -> tuple[float, float]:
        """The maximum-principle bounds (K) widened by tol of the temperature span."""
        lo, hi = self.T_bounds
        span = max(hi - lo, 1.0)
        return lo - tol * span, hi + tol * span

    def _bounds_error(self, T: float, i: int, integ: str, step: int, time: float):
        lo, hi = self.T_bounds
        return SimulationError(
            f"temperature {T:.6g} K outside the bounds {lo:.6g}..{hi:.6g} K set by the "
            "initial and wall temperatures (maximum principle): the heat step is unstable or "
            "not monotone "
            f"(integrator {integ}, step / explicit limit = {self._h_ratio():.3g})",
            step, i, time, self.stage_name)

    def _check_bounds(self, T) -> None:
        """Maximum principle: conduction creates no new extremes. Euler (below its limit) and
        implicit Euler are monotone, so any excursion beyond round-off is an instability.
        RKL2 and Crank-Nicolson are stable but not monotone: small overshoots near a sharp
        front are an accuracy matter, recorded in checks["heat_overshoot_max"] (fraction of
        the temperature span, warned about at the stage end above 1e-3); only an excursion
        beyond 5 % of the span is treated as an instability."""
        lo, hi = self.T_bounds
        span = max(hi - lo, 1.0)
        integ = self.checks.get("heat_integrator", "euler") if self._mode == ("frozen",) \
            else "euler"
        over = max(float(np.max(T - hi, initial=0.0)), float(np.max(lo - T, initial=0.0))) / span
        row = HEAT_INTEGRATORS[integ]  # exponential: not monotone beyond its Krylov error
        tol = row.bound_tolerance
        if not row.monotone:
            self._overshoot = max(self._overshoot, over)
        a, b = self._allowed_bounds(tol)
        bad = (T < a) | (T > b) | ~np.isfinite(T)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise self._bounds_error(float(T[i]), i, integ, self.steps, self.time)

    def _frame(self, progress: dict | None = None, end: bool = False) -> None:
        """Write an output frame and call the frame callbacks. Inside a stage, ``progress`` is
        the stage loop's position (a checkpoint there can resume the loop); ``end`` marks the
        frames at a stage boundary (their checkpoints are written by the caller)."""
        sc = self.scene
        e = self.engine
        p = self.particles()
        data = dict(x=p["x"], T=p["T"], walls=e.pull("walls")["wall_pos"])
        if sc.output["velocities"]:
            data.update(v=p["v"], omega=p["omega"])
        attrs = dict(time=self.time, heat_time=self.heat_time, stage=self.stage_name,
                     step=self.steps)
        contacts, wcontacts = self._contact_lists() if sc.output["contacts"] and self.n \
            else (None, None)
        if self._writer is not None:
            self._writer.frame(attrs, data, contacts, wcontacts)
            if not end and progress is not None:
                self._checkpoint(self.stage_index, progress)
        for cb in self.callbacks:
            cb(self, {**attrs, **data, "contacts": contacts, "wall_contacts": wcontacts})

    def _bar(self, st, total, unit: str = "step"):
        """A stage's progress (tpd_taichi.progress): pack and load show their convergence
        criteria (total is only the step cap), heat stages their steps or seconds; a tqdm bar
        on a terminal, plain lines every 10 s otherwise."""
        if not self.progress:
            return None
        from .progress import StageProgress

        return StageProgress(st.name, total, unit=unit, file=sys.stderr,
                             kind="converge" if st.kind in ("pack", "load") else "count")
