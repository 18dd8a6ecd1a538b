"""Stage runners: one per stage kind, each ``run(sim, resume=None) -> log``.

* :class:`Pack` and :class:`Load` (the mechanical stages, :class:`Mechanical`): DEM steps in
  chunks of ``series_every`` until the bed is at rest by the stage's criteria or its
  ``max_time`` is spent; ``method`` fast or dynamic steps with the piston servo, fire
  minimises (FIRE, Bitzek et al. 2006, doi:10.1103/PhysRevLett.97.170201).
* :class:`HeatFrozen`: the contact network is compiled once and only the temperatures are
  integrated: explicit Euler on a grid of equal steps, rkl2 / implicit_euler /
  crank_nicolson with steps growing between the marks, exponential exactly in time (Krylov
  windows).
* :class:`HeatCoupled`: full DEM with explicit heat at dt_mech, on a grid of equal steps.

All of them plan their output the same way, with the time marks of :class:`Schedule`:
frames at k / frames of the stage, the switch-on of each fixed-temperature wall (on the heat
clock) and the stage end. A heat stage knows its end in advance, so its marks are exact
times (:meth:`Schedule.steps` puts them on a grid of equal steps; the adaptive integrators
cut their steps to land on them; the exponential solves at them). A pack or load stage ends
when it converges, so its frames fall where its progress towards its limit crosses k /
frames (:class:`ProgressFrames`). Between marks every runner samples the time series after
each chunk of ``series_every`` steps, calls the tick hooks, and writes a checkpoint with
each frame inside the stage (``resume``: the loop's position stored there).

The runners change the Simulation's state (its engine, its clocks, ``checks``); the files
and callbacks go through its :class:`~tpd_taichi.recorder.Recorder`; the checks that record
or stop a run are in :mod:`tpd_taichi.diagnostics`.
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np

from .deposit import MAX_MOVES, drop, roll
from .diagnostics import (Where, allowed_bounds, bounds_error, check_bounds, check_failure,
                          check_frozen_overlaps, contact_checks, explicit_limit, frozen_checks,
                          warn_no_contacts, warn_overshoot)
from .models import HEAT_INTEGRATORS, NORMAL, resolve
from .recorder import series_row
from .scene import SceneError

# FIRE parameters (Bitzek et al. 2006, their recommended values): N_min steps downhill before
# the step grows, f_inc, f_dec, alpha_start, f_alpha; dt_min as a fraction of dt_mech
FIRE_PARAMS = dict(n_delay=5, f_inc=1.1, f_dec=0.5, alpha0=0.1, f_alpha=0.99, dt_min=0.02)

# the fast route's steps (fractions of the Rayleigh time). A settling pack takes the Rayleigh
# limit. A load stage's stable step shrinks with the load (Hertz: contact stiffness ~ F^(1/3))
# and with friction (the tangential spring coupled to the spin rings about 1.6 times faster
# than the normal one), so it is LOAD_STEP_C / omega_col, at most the Rayleigh limit
# (load_step_fraction). LOAD_STEP_C is calibrated on the quickstart bed, the stiffest shipped
# load (450 cylinders, 3.2 N per column): with friction it converges at 0.6 Rayleigh times at
# 10 kg and at 0.3 at 100 kg, and fails at 0.8 and 0.6; frictionless it converges at 1.0
# (docs/speed-accuracy.md section 5)
FAST_PACK_STEP = 1.0
LOAD_STEP_C = {True: 0.10, False: 0.16}   # friction (tangential springs) or not


def load_step_fraction(sim) -> float:
    """The fast load stage's step (fraction of the Rayleigh time): LOAD_STEP_C / (omega_col
    dt_R), at most 1. omega_col = sqrt(k / m_min) (rad/s) is the frequency of the lightest
    particle on one pair contact of mean radius carrying F_col, the force of one column at
    the floor ((load + the bed's weight) x (2 r_mean)^(dim-1) / the box's cross-section), k
    the normal law's stiffness there (from its inverse, tpd_taichi.models)."""
    top = sim.scene.walls["top"]
    r = float(sim.bed.r.mean())
    area = sim.bed.width if sim.dim == 2 else sim.bed.width * sim.bed.depth
    f_col = ((top.load or 0.0) + sim.weight) * (2.0 * r) ** (sim.dim - 1) / area
    if not f_col > 0:
        return FAST_PACK_STEP
    d0, d1 = (one_contact_overlap(sim, f, wall=False) for f in (f_col, 1.01 * f_col))
    omega = math.sqrt(0.01 * f_col / (d1 - d0) / float(sim.mass.min()))
    return min(FAST_PACK_STEP, LOAD_STEP_C[bool(sim.friction)] / (omega * sim.dt_rayleigh))


def one_contact_overlap(sim, force: float, wall: bool) -> float:
    """The overlap (m) at which one contact of a particle of mean radius carries force (N),
    by the inverse of the scene's normal law (tpd_taichi.models.NORMAL): against the top wall
    (R* = r, K = 4 r, the wall's E*) or against a particle like it (R* = r / 2, K = 8 r, the
    pair E*); with several materials the stiffest modulus, which gives the least overlap."""
    r = float(sim.bed.r.mean())
    e_eff = float(np.max(sim.wall_modulus[sim.top] if wall else sim.pair_modulus))
    r_eff, k_geo = (r, 4.0 * r) if wall else (0.5 * r, 8.0 * r)
    overlap = resolve(NORMAL[sim.scene.contact["normal"]].overlap)
    return overlap(force, r_eff, e_eff, k_geo, sim.scene.particles.length or 1.0)


def stage_deposit(st) -> str:
    """A pack stage's deposition: the scene's, or for 'auto' drop unless the method is
    dynamic (today's route: the bed as generated)."""
    if st.deposit != "auto":
        return st.deposit
    return "none" if st.method == "dynamic" or st.kind != "pack" else "drop"


def stage_step_fraction(st, sim) -> float | None:
    """A pack or load stage's step as a fraction of the Rayleigh time: the scene's
    step_fraction, else fast: pack FAST_PACK_STEP, load :func:`load_step_fraction`; fire: 1
    (its largest step); dynamic: None (time.dt_mech)."""
    if st.step_fraction is not None:
        return st.step_fraction
    if st.method == "fast":
        return FAST_PACK_STEP if st.kind == "pack" else load_step_fraction(sim)
    return 1.0 if st.method == "fire" else None


# ---------------------------------------------------------------------- the time marks
class Schedule:
    """The marks of a stage whose end is known: frames, wall switch-ons and the end.

    Args:
        end: the stage's length (s).
        frames: the stage's frame count F: frames at k end / F, k = 1 .. F - 1 (the frame
            at the stage end is written by the Simulation).
        switch_on: (wall index, switch-on time in s from the stage start) of each
            fixed-temperature wall; a time already past switches the wall on at 0, one at
            or after the end never.

    Attributes:
        end, frames (set of marks), switch ({mark: [wall indices]}), in s; after
        :meth:`steps`, in steps of ``dt`` (s).
    """

    def __init__(self, end: float, frames: int, switch_on):
        self.end, self.count, self.dt = end, frames, None
        self.frames = {k * end / frames for k in range(1, frames)} if frames else set()
        self.switch: dict = {}
        for w, t_on in switch_on:
            ts = max(t_on, 0.0)
            if ts < end:
                self.switch.setdefault(ts, []).append(w)

    def marks(self) -> list:
        """Every mark in order, the end included."""
        return sorted(self.frames | set(self.switch) | {self.end})

    def due_at_start(self) -> list[int]:
        """The walls that switch on at the stage start (taken off the marks)."""
        return self.switch.pop(0.0, [])

    def steps(self, dt: float, cap: int | None) -> "Schedule":
        """The same marks on a grid of equal steps no longer than dt (s): the step count is
        a multiple of the frame count (frames fall on k end / F exactly), a wall switches on
        at the first step boundary at or after its time; cap (--max-steps) cuts the grid,
        and the frames are then spread over the steps that remain."""
        n = max(int(math.ceil(self.end / dt * (1 - 1e-12))), 1)
        if self.count > 1:
            n = -(-n // self.count) * self.count
        grid = Schedule(0.0, 0, ())
        grid.count, grid.dt = self.count, self.end / n
        if cap is not None:
            n = min(n, cap)
        grid.end = n
        grid.frames = {f for f in ({int(round(k * n / self.count))
                                    for k in range(1, self.count)} if self.count else ())
                       if 0 < f < n}
        for ts, walls in self.switch.items():
            s = max(int(math.ceil(ts / grid.dt - 1e-9)), 0)
            if s < n:
                grid.switch.setdefault(s, []).extend(walls)
        return grid

    def points(self, dt_max: float | None) -> list[float]:
        """Output times (s): the marks, and between two marks points dividing the interval
        evenly into steps of at most dt_max."""
        points, prev = [], 0.0
        for mark in self.marks():
            n = max(int(math.ceil((mark - prev) / dt_max * (1 - 1e-12))), 1) \
                if dt_max is not None else 1
            points += [prev + (mark - prev) * k / n for k in range(1, n)] + [mark]
            prev = mark
        return points

    def window(self, points: list[float], ia: int, ta: float, span: float) -> list[float]:
        """Times from ta (s) of points[ia:] that one solution from the state at ta serves:
        up to span times the first interval, and not past the next switch-on."""
        first = points[ia] - ta
        ts = []
        for p in points[ia:]:
            if ts and p - ta > span * first * (1 + 1e-12):
                break
            ts.append(p - ta)
            if p in self.switch:
                break
        return ts


class ProgressFrames:
    """The frames of a stage whose end is not known in advance (pack, load: they end on
    convergence): a frame is due when the stage's progress towards its budget crosses one of
    F equal parts. The progress is the steps over the step budget, for FIRE the larger of
    that and its own time over max_time (s). Frames are checked after each chunk of steps."""

    def __init__(self, frames: int, max_steps: int, max_time: float, fire: bool):
        self.count, self.cap, self.max_time, self.fire = frames, max_steps, max_time, fire
        self.every = max(max_steps // frames, 1) if frames else None

    def index(self, k: int, fire_time: float) -> int:
        """How many of the F parts the progress after k steps has passed."""
        if not self.count:
            return 0
        if self.fire:
            return math.floor(max(fire_time / self.max_time, k / self.cap) * self.count)
        return k // self.every


def switch_on_times(sim) -> list[tuple[int, float]]:
    """(wall index, switch-on time in s relative to the running stage's start on the heat
    clock) of each fixed-temperature wall (negative: already due)."""
    h0 = sim._base.get("heat_time0", sim.heat_time)
    return [(w, sim.scene.walls[wn].on_at - h0)
            for w, wn in enumerate(sim.wall_names) if sim.scene.walls[wn].thermal == "fixed"]


# ---------------------------------------------------------------------- runners
class Stage:
    """A runner for one stage of the scene (st: its scene.Stage)."""

    integrator = "euler"   # the heat scheme whose temperatures a sample checks

    def __init__(self, st):
        self.st = st

    def sample(self, sim, check_T: bool = False) -> dict:
        """A series row (recorder.series_row), written; with check_T the maximum principle
        is checked first (a SimulationError leaves the row unwritten)."""
        row = series_row(sim)
        if check_T and sim.n:
            sim._overshoot = check_bounds(row["T"], sim.T_bounds, self.integrator,
                                          sim._overshoot, sim._step_ratio(), sim._where())
        sim.recorder.sample(row)
        return row


def runner(st) -> Stage:
    """The runner of a scene stage."""
    if st.kind == "pack":
        return Pack(st)
    if st.kind == "load":
        return Load(st)
    return HeatFrozen(st) if st.mechanics == "frozen" else HeatCoupled(st)


class Mechanical(Stage):
    """A pack or load stage: done when the mean kinetic energy per particle is below
    ke_threshold, the walls carry the bed's weight (and the load) within tolerance and, for
    FIRE, the rms net force is below force_tolerance; subclasses add their set-up and
    criteria."""

    load = False

    def setup(self, sim, dt: float) -> None:
        """Put the walls and the piston in place at the stage start (the stage steps by dt s)."""

    def ke_threshold(self, sim) -> float:
        st = self.st
        if st.ke_threshold is not None:
            return st.ke_threshold
        g = sim.scene.gravity if sim.scene.gravity > 0 else 9.80665
        return 1e-7 * float(sim.mass.mean()) * g * 2.0 * float(sim.bed.r.mean())

    def run(self, sim, resume: dict | None = None) -> dict:
        st, e = self.st, sim.engine
        top = sim.scene.walls["top"]
        fire = st.method == "fire"
        frac = stage_step_fraction(st, sim)
        # a step the scene gives explicitly (time.dt_mech, not "auto") is used as given
        explicit = sim.scene.time["dt_mech"] != "auto" and st.step_fraction is None
        dt = sim.dt_mech if fire or frac is None or explicit else \
            frac * sim.dt_rayleigh
        if resume is None:
            self.setup(sim, dt)
            e.write(damping=st.damping)
            sim._prime()
            if fire:
                fire_start(e, sim.dt_mech)
        else:  # state, forces and servo come from the checkpoint
            sim._mode = "coupled"
            if fire:
                fire_restore(e, resume["fire"])
        e.write(spin_damping=st.spin_damping)  # a constant of the stage, resumed or not
        thr = self.ke_threshold(sim)
        max_steps = int(math.ceil(st.max_time / dt))
        if sim.max_steps is not None:
            max_steps = min(max_steps, sim.max_steps)
        frames = ProgressFrames(st.frames, max_steps, st.max_time, fire)
        bar = sim.recorder.bar(st, max_steps)
        done, k, reason = False, (resume or {}).get("k", 0), ""
        if k:
            bar.update(k)
        residual = math.nan
        last = frames.index(k, fire_state(e)["time"] if fire else 0.0)
        while k < max_steps:
            nstep = min(st.series_every, max_steps - k)
            if fire:
                self.advance_fire(sim, nstep)
                if fire_state(e)["time"] >= st.max_time:
                    max_steps = k + nstep  # the simulated-time limit, reached in fewer steps
            else:
                sim._advance_coupled(nstep, False, dt)
            k += nstep
            row = self.sample(sim)
            ke_mean = row["ke"] / sim.n
            wf = row["wall_force"]
            carried = sim.weight + (top.load or 0.0) * self.load
            balance = abs(wf[:, -1].sum() - sim.weight) / max(carried, 1e-300)
            ok = ke_mean < thr and (carried == 0 or balance < st.tolerance)
            if fire:
                residual = sim.residual_force(self.load)
                ok = ok and residual < st.force_tolerance
            if self.load:
                err = abs(row["piston_force"] - top.load) / top.load
                ok = ok and err < st.tolerance
                bar.criteria(ke_mean / thr, balance / st.tolerance if carried else None,
                             err / st.tolerance, row["piston_force"] / top.load)
            else:
                bar.criteria(ke_mean / thr, balance / st.tolerance if carried else None)
            bar.update(nstep)
            sim.recorder.tick(sim, st)
            if ok:
                done = True
                reason = (f"converged: KE/particle {ke_mean:.3g} J < {thr:.3g} J, force balance "
                          f"{balance:.2g}")
                break
            now = frames.index(k, fire_state(e)["time"] if fire else 0.0)
            due, last = now > last, now
            if due and k < max_steps:
                sim.recorder.frame(sim, progress=dict(k=k, **({"fire": fire_state(e)} if fire
                                                              else {})))
        bar.close()
        if not done:
            capped = sim.max_steps is not None and k >= sim.max_steps
            more = f", residual force {residual:.3g} of a particle's load" if fire else ""
            if self.load:
                more += f", piston force {row['piston_force'] / top.load:.4g} of the target"
            reason = ("stopped at --max-steps" if capped else
                      f"not converged after {st.max_time:g} s (KE/particle {ke_mean:.3g} J, "
                      f"threshold {thr:.3g} J, balance {balance:.3g}{more}); raise max_time")
        if fire:
            info = fire_state(e)
            sim.checks.update({f"{st.name}_fire_{k}": info[k]
                               for k in ("restarts", "dt", "time")})
            sim.checks[f"{st.name}_residual_force"] = residual
            if done:
                reason += f", residual force {residual:.2g} of a particle's load (FIRE, " \
                    f"{info['restarts']:.0f} " \
                    "restarts)"
            sim.time = sim._base["t0"] + info["time"]
            # the velocities are FIRE's, not a dynamics': the bed is at rest to the criteria
            e.push("motion", dict(v=0.0, omega=0.0))
        e.write(damping=0.0, spin_damping=0.0, **(dict(v_top=0.0) if fire else {}))
        sim._mode = None  # the forces still hold the stage's damping: recompute before stepping
        self.finish(sim)
        return dict(converged=done or (sim.max_steps is not None and k >= sim.max_steps),
                    reason=reason, dt=dt, ke_threshold=thr)

    def finish(self, sim) -> None:
        """Checks at the end of the stage."""

    def advance_fire(self, sim, n: int) -> None:
        """n FIRE steps (Engine.fire_steps); the run's clocks advance by the steps taken."""
        from .engine import FIRE_DT, FIRE_TIME

        e = sim.engine
        where = sim._where()
        s0, f = e.read("step_no", "fire")
        t0 = float(f[FIRE_TIME])
        dt_max = stage_step_fraction(self.st, sim) * sim.dt_rayleigh
        done = e.fire_steps(n, dt_max=dt_max, dt_min=FIRE_PARAMS["dt_min"] * sim.dt_mech,
                            m_piston=piston_mass(sim) if self.load else 0.0,
                            **{k: v for k, v in FIRE_PARAMS.items() if k != "dt_min"})
        f = e.read("fire")
        check_failure(e, s0, float(f[FIRE_DT]), sim.dt_mech, where)
        sim.steps += done
        sim.time += float(f[FIRE_TIME]) - t0


class Pack(Mechanical):
    """Settle under gravity (a fast or fire pack first drops the bed geometrically,
    builder.drop) with the top wall parked at the box top."""

    def setup(self, sim, dt: float) -> None:
        e = sim.engine
        how = stage_deposit(self.st)
        if how in ("drop", "roll"):
            x, floor = e.pull("motion")["x"], float(e.read("wall_pos")[2 * sim.dim - 2])
            if how == "drop":
                x = drop(x, sim.bed.r, floor)
            else:
                x = self.rolled(sim, x, floor)
            sim.set_state(x=x, v=np.zeros_like(x))
        park = sim.scene.walls["top"].mechanics == "piston"  # park it at the box top
        e.write(piston_on=0, v_top=0.0, **(dict(wall_pos={sim.top: sim.bed.height})
                                          if park else {}))


    def rolled(self, sim, x: np.ndarray, floor: float) -> np.ndarray:
        """The bed x (m) after deposit.roll in the box (the progress line, the unsettled
        count in checks and its warning; SceneError when it rises above the box top)."""
        name = self.st.name
        side = sim.engine.pull("walls")["wall_pos"][:2 * sim.dim - 2]   # the side walls
        t0 = time.perf_counter()
        # about 1 ms per particle: say so before the wait
        sim.recorder.note(self.st, f"rolling {sim.n} particles into place (deposit = roll) ...")
        x, unsettled = roll(x, sim.bed.r, side[0::2], side[1::2], floor, seed=sim.scene.seed)
        sim.recorder.note(self.st, f"rolled in {time.perf_counter() - t0:.1f} s")
        sim.checks[f"{name}_deposit_unsettled"] = unsettled
        if unsettled:
            warnings.warn(f"stage '{name}': the rolled deposit left {unsettled} particle(s) "
                          f"short of a stable place after {MAX_MOVES} moves each; the stage "
                          "settles them", RuntimeWarning, stacklevel=3)
        top = float(np.max(x[:, -1] + sim.bed.r))
        if top > sim.bed.height:  # a rolled bed is looser than some generated ones
            raise SceneError([
                f"{sim.scene.source}: stages[{sim.stage_index}].deposit: got 'roll', but the "
                f"rolled bed reaches {top:.6g} m, above the box top at {sim.bed.height:.6g} m "
                "(sequential deposition packs looser than the generated lattice); expected a "
                "taller box (box.height) or deposit = 'drop'"])
        return x


class Load(Mechanical):
    """The top wall drops onto the highest particle and servos to the target force (FIRE
    moves it as a degree of freedom instead); also done when |F_piston - target| / target <
    tolerance. Records the Biot number and the mean contact force of the loaded bed."""

    load = True

    def setup(self, sim, dt: float) -> None:
        e = sim.engine
        x, r = e.pull("motion")["x"], sim.bed.r
        e.write(wall_pos={sim.top: float(np.max(x[:, -1] + r))}, v_top=0.0)
        arm_piston(sim, dt, on=self.st.method != "fire")  # FIRE moves it as a dof

    def finish(self, sim) -> None:
        c, w = sim._contact_lists()
        bi = contact_checks(sim.checks, c, w, sim.bed.r)
        if bi is not None:
            sim._warn_biot(bi)


# ---------------------------------------------------------------------- FIRE state
def fire_start(e, dt: float) -> None:
    """A FIRE stage starts at rest at dt (s) with alpha0 (the forces are primed)."""
    from .engine import FIRE_ALPHA, FIRE_DT

    e.push("motion", dict(v=0.0, omega=0.0))
    f = np.zeros_like(e.read("fire"))
    f[FIRE_DT] = dt
    f[FIRE_ALPHA] = FIRE_PARAMS["alpha0"]
    e.write(fire=f)


FIRE_KEYS = ("dt", "alpha", "npos", "time", "restarts", "power")


def fire_state(e) -> dict:
    """The FIRE minimiser's state (stored in a checkpoint's progress)."""
    from .engine import FIRE_ALPHA, FIRE_DT, FIRE_NPOS, FIRE_POWER, FIRE_RESTARTS, FIRE_TIME

    f = e.pull("flags")["fire"]
    slots = (FIRE_DT, FIRE_ALPHA, FIRE_NPOS, FIRE_TIME, FIRE_RESTARTS, FIRE_POWER)
    return {key: float(f[slot]) for key, slot in zip(FIRE_KEYS, slots)}


def fire_restore(e, state: dict) -> None:
    from .engine import FIRE_ALPHA, FIRE_DT, FIRE_NPOS, FIRE_POWER, FIRE_RESTARTS, FIRE_TIME

    f = np.zeros_like(e.pull("flags")["fire"])
    slots = (FIRE_DT, FIRE_ALPHA, FIRE_NPOS, FIRE_TIME, FIRE_RESTARTS, FIRE_POWER)
    for slot, key in zip(slots, FIRE_KEYS):
        f[slot] = state[key]
    e.push("flags", dict(fire=f))


def piston_speed(sim, dt: float) -> float:
    """The piston servo's speed cap (m/s) at the step dt (s): the scene's max_speed, and at
    most a quarter of delta_1 per step, where delta_1 (m) is the overlap at which one contact
    of the piston with a particle of mean radius carries the whole load (the normal law's
    inverse, tpd_taichi.models). In contact the servo's travel per step is also capped at a
    quarter of the force-weighted mean top overlap, growing while the force stays below half
    the target (Engine._finish_walls); this cap covers the approach and a
    particle that lost the piston: a kinematic wall arriving at max_speed pushes its first
    contact far beyond the load in one step (a 1 mN load on one cylinder at 0.05 m/s:
    35 nm per step at 0.4 Rayleigh times against a 3.2 nm Hertz overlap) and the servo then
    chases the particle it kicked away."""
    top = sim.scene.walls["top"]
    return min(top.max_speed, 0.25 * one_contact_overlap(sim, top.load, wall=True) / dt)


def arm_piston(sim, dt: float, on: bool) -> None:
    """Set the piston servo up for a stage stepping by dt (s): the scene's load as its target
    (N), its speed cap (:func:`piston_speed`), its travel-cap growth back to 1, on or off."""
    e = sim.engine
    e.write(piston_target=sim.scene.walls["top"].load, piston_vmax=piston_speed(sim, dt),
            piston_boost=1.0, piston_on=int(on))


def piston_mass(sim) -> float:
    """FIRE's inertia of the piston (kg): the mass of one layer of particles (the bed's
    mass times a mean diameter over its height), so that the piston on the top layer
    moves on the time scale of a particle on its neighbours."""
    x = sim.engine.pull("motion")["x"][:, -1]
    h = float(np.max(x + sim.bed.r))
    return float(sim.mass.sum()) * min(2.0 * float(sim.bed.r.mean()) / h, 1.0)


# ---------------------------------------------------------------------- heat
class Heat(Stage):
    """Fixed-temperature walls switch on (at their on_at on the heat clock) and heat flows
    for ``duration``."""

    def schedule(self, sim) -> Schedule:
        return Schedule(self.st.duration, self.st.frames, switch_on_times(sim))

    @staticmethod
    def switch(sim, on, walls) -> None:
        """Switch the walls (indices) on; on: the walls' on flags (updated)."""
        on[walls] = True
        sim.engine.set_wall_heating(on)

    def run_steps(self, sim, advance, grid: Schedule, resume: dict | None = None) -> dict:
        """Equal steps of grid.dt (s) up to each mark of the grid (Schedule.steps), by
        advance(n, dt), in chunks of series_every."""
        st = self.st
        bar = sim.recorder.bar(st, grid.end)
        k = (resume or {}).get("k", 0)
        if k:
            bar.update(k)
        on = sim.engine.pull("walls")["wall_on"].astype(bool)
        for target in grid.marks():
            if resume is not None and target <= resume["k"]:
                continue  # done before the checkpoint
            while k < target:
                nstep = min(st.series_every, target - k)
                advance(nstep, grid.dt)
                sim.heat_time += nstep * grid.dt
                k += nstep
                self.sample(sim, check_T=True)
                bar.update(nstep)
                sim.recorder.tick(sim, st)
            if k in grid.switch:
                self.switch(sim, on, grid.switch[k])
            if k in grid.frames:
                sim.recorder.frame(sim, progress=dict(k=k))
        bar.close()
        capped = sim.max_steps is not None and grid.end == sim.max_steps
        return dict(converged=True, dt=grid.dt,
                    reason="stopped at --max-steps" if capped else "duration reached")


class HeatCoupled(Heat):
    """Full DEM with explicit heat at dt_mech; a piston that loaded the bed keeps the load."""

    def run(self, sim, resume: dict | None = None) -> dict:
        e, top = sim.engine, sim.scene.walls["top"]
        grid = self.schedule(sim).steps(sim.dt_mech, sim.max_steps)
        advance = lambda n, d: sim._advance_coupled(n, True, d)  # noqa: E731
        if resume is not None:  # forces and the servo come from the checkpoint
            sim._mode = "coupled"
            return self.run_steps(sim, advance, grid, resume)
        if top.mechanics == "piston" and "load" in [sim.stage_log.get(n, {}).get("kind")
                                                    for n in sim.stage_log]:
            arm_piston(sim, sim.dt_mech, on=True)  # keep the load while heating
        sim._prime(heat=True)
        warn_no_contacts(self.st, *(len(lst["i"]) for lst in sim._contact_lists()))
        return self.run_steps(sim, advance, grid)


class HeatFrozen(Heat):
    """The contact network is compiled once (Engine.freeze) and only the temperatures are
    integrated, by the stage's integrator (tpd_taichi.thermal)."""

    @property
    def integrator(self) -> str:
        return self.st.integrator

    def run(self, sim, resume: dict | None = None) -> dict:
        st, e = self.st, sim.engine
        row = HEAT_INTEGRATORS[st.integrator]  # how the scheme runs (tpd_taichi.models)
        e.write(v_top=0.0, piston_on=0)
        try:
            net = e.freeze()
        except OverflowError as ex:
            raise sim._where().error(str(ex)) from None
        sim.frozen_network = net
        owner = np.repeat(np.arange(sim.n), np.diff(net["offsets"]))  # each entry's particle
        check_frozen_overlaps(e.pull("motion")["x"].astype(np.float64), sim.bed.r, owner,
                              net["j"], e.pull("walls")["wall_pos"],
                              sim.scene.contact["max_overlap"], sim.wall_names, sim._where())
        if resume is None:
            warn_no_contacts(st, len(net["j"]), int(np.count_nonzero(net["wall_H"])))
        if resume is not None and sim._frozen_passes is not None:
            e.network.passes[None] = sim._frozen_passes
        fixed = np.array([sim.scene.walls[w].thermal == "fixed" for w in sim.wall_names])
        limit = explicit_limit(net, owner, sim.heat_capacity, fixed)
        t = sim.scene.time
        if t["dt_heat"] == "auto":
            dt = t["heat_fraction"] * limit if math.isfinite(limit) else st.duration
        else:
            dt = float(t["dt_heat"])
            if dt > limit and not t["force"] and row.runner == "explicit":
                raise SceneError([f"{sim.scene.source}: time.dt_heat: got {dt:.4g} s; expected "
                                  f"<= the explicit stability limit min_i C_i / sum_j H_ij = "
                                  f"{limit:.4g} s; set time.force = true to run anyway"])
        dt = min(dt, st.duration)
        schedule = self.schedule(sim)
        if row.runner == "explicit":
            grid = schedule.steps(dt, sim.max_steps)
            dt = grid.dt
        k_s = sim.scene.materials[sim.scene.particles.material].conductivity
        eq7, bi = frozen_checks(sim.checks, net, owner, sim.heat_capacity, fixed,
                                st.integrator, dt, limit, k_s, sim.bed.r)
        sim._heat_limit = (limit, dt / limit)
        if bi is not None:
            sim._warn_biot(bi)
        sim._mode = ("frozen",)
        if row.runner == "explicit":
            e.network.set_bounds(*allowed_bounds(sim.T_bounds, row.bound_tolerance))
            return self.run_steps(sim, lambda n, d: self.advance_euler(sim, n, d), grid,
                                  resume)
        if row.runner == "exponential":
            return self.run_exponential(sim, schedule, resume)
        return self.run_adaptive(sim, schedule, dt, limit, eq7, resume)

    def advance_euler(self, sim, n: int, dt: float) -> None:
        """n explicit Euler passes of dt (s); the bounds are checked in every pass."""
        net = sim.engine.network
        p0 = net.passes_done()
        sim.engine.frozen_steps(dt, n)
        bad = net.violation()
        if bad is not None:  # checked every explicit pass, not only at samples
            k = bad[0] - p0
            where = Where(sim.steps + k, sim.time + k * dt, sim.stage_name)
            raise bounds_error(bad[2], bad[1], sim.T_bounds, "euler", sim._step_ratio(), where)
        sim.steps += n
        sim.time += n * dt

    def _heat_step(self, sim, h: float) -> None:
        """One step of h (s) on the run's clocks."""
        sim._h_last = h
        sim.steps += 1
        sim.time += h
        sim.heat_time += h

    def _finish(self, sim, stats: dict) -> None:
        sim.checks.update({f"heat_{k}": v for k, v in stats.items()})
        sim.checks["heat_overshoot_max"] = sim._overshoot

    def run_adaptive(self, sim, schedule: Schedule, dt0: float, limit: float, eq7: float,
                     resume: dict | None = None) -> dict:
        """rkl2 or an implicit integrator: steps grow geometrically from dt0 (s) by
        st.dt_growth up to st.dt_max and are cut to land on every mark; limit: the explicit
        limit (s), eq7: the Eq. 7 ratio of dt0."""
        from .thermal import THETA, rkl2_stages

        st, e, net = self.st, sim.engine, sim.engine.network
        on = e.pull("walls")["wall_on"].astype(bool)
        now = schedule.due_at_start()
        if now:
            self.switch(sim, on, now)
        dt_max = st.dt_max if st.dt_max is not None else math.inf
        theta = THETA.get(st.integrator)
        stats = dict(steps=0, cg_iterations=0, cg_iterations_max=0, rkl2_stages_max=0,
                     dt_largest=0.0)
        bar = sim.recorder.bar(st, schedule.end, unit="s")
        t, dt, cap = 0.0, min(dt0, dt_max), sim.max_steps
        if resume is None:
            sim._overshoot = 0.0
            sim._h_last = 0.0
        else:  # overshoot and the last step were restored with the checkpoint
            t, dt, stats = resume["t"], resume["dt"], dict(resume["stats"])
            bar.update(t)
        since = 0
        for mark in schedule.marks():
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
                        raise sim._where().error(
                            f"conjugate gradients did not reach cg_tolerance = "
                            f"{st.cg_tolerance:g} in cg_max_iterations = "
                            f"{st.cg_max_iterations} (step {h:.4g} s); raise "
                            "cg_max_iterations or lower dt_max", None, 1, h)
                stats["steps"] += 1
                stats["dt_largest"] = max(stats["dt_largest"], h)
                t = mark if h == mark - t else t + h
                self._heat_step(sim, h)
                dt = min(dt * st.dt_growth, dt_max)
                since += 1
                bar.update(h)
                bar.set_postfix_str(f"step {stats['steps']} dt={h:.3g} s", refresh=False)
                if since >= st.series_every:
                    since = 0
                    self.sample(sim, check_T=True)
                    sim.recorder.tick(sim, st)
            if since:
                since = 0
                self.sample(sim, check_T=True)
                sim.recorder.tick(sim, st)
            if cap is not None and stats["steps"] >= cap:
                break  # --max-steps: no further switches or frames at the same time
            if mark in schedule.switch:
                self.switch(sim, on, schedule.switch[mark])
                dt = min(dt0, dt_max)  # a new front: small steps again (CN would ring)
            if mark in schedule.frames:
                sim.recorder.frame(sim, progress=dict(t=t, dt=dt, stats=stats))
        bar.close()
        self._finish(sim, stats)
        # Eq. 7 (quasi-steady contacts) for the largest step taken, not only the first
        sim.checks["eq7_ratio_max"] = eq7 * stats["dt_largest"] / dt0 if dt0 > 0 else eq7
        sim._h_last = 0.0
        warn_overshoot(st, sim._overshoot)
        capped = cap is not None and stats["steps"] >= cap
        return dict(converged=True, dt=dt0, integrator=st.integrator, **stats,
                    reason="stopped at --max-steps" if capped else "duration reached")

    def run_exponential(self, sim, schedule: Schedule, resume: dict | None = None) -> dict:
        """Solved exactly in time (tpd_taichi.thermal.KrylovExponential): output times are
        the marks and points at most dt_max apart in between (a finer time series); each is
        one "step". One Krylov space (a window) serves the output times from its start up to
        KRYLOV_SPAN times its first one or the next switch-on; the next window starts from
        the state reached. A checkpoint inside a window stores the window's start state, so
        that a resume rebuilds the same space (bit-identical)."""
        from .thermal import KRYLOV_SPAN, KrylovExponential

        st, e = self.st, sim.engine
        on = e.pull("walls")["wall_on"].astype(bool)
        now = schedule.due_at_start()
        if now:
            self.switch(sim, on, now)
        points = schedule.points(st.dt_max)
        solver = KrylovExponential(sim.frozen_network, sim.heat_capacity)
        wall_T = e.pull("walls")["wall_T"]
        stats = dict(steps=0, krylov_windows=0, krylov_solves=0, krylov_dimension_max=0,
                     krylov_estimate_max=0.0, dt_largest=0.0)
        bar = sim.recorder.bar(st, schedule.end, unit="s")
        cap = sim.max_steps
        t, win, ia = 0.0, None, 0   # time, window, index of its first point

        def window(Ta, ia, ta):
            """The Krylov window from the state Ta (K) at stage time ta (s); a
            SimulationError when not even the first output time converges."""
            ts = schedule.window(points, ia, ta, KRYLOV_SPAN)
            w = solver.window(Ta, on, wall_T, ts, st.krylov_tolerance)
            if not len(w.times):
                raise sim._where().error(
                    f"the Krylov exponential did not reach krylov_tolerance = "
                    f"{st.krylov_tolerance:g} within {w.dimension} dimensions (estimate "
                    f"{w.estimate:.2g}) for the interval {ts[0]:.4g} s; set a smaller dt_max",
                    None, 1, ts[0])
            return w

        if resume is None:
            sim._overshoot = 0.0
            sim._h_last = 0.0
        else:
            t, stats = resume["t"], dict(resume["stats"])
            bar.update(t)
        i = next((k for k, p in enumerate(points) if p > t * (1.0 + 1e-12)), len(points))
        arrays = sim._resume_arrays if resume is not None else None
        sim._resume_arrays = None
        if resume is not None and resume.get("window_t") is not None and arrays:
            ta, Ta, Ea = resume["window_t"], arrays["heat_window_T"], arrays["heat_window_E"]
            ia = next(k for k, p in enumerate(points) if p > ta * (1.0 + 1e-12))
            win = window(Ta, ia, ta)
        while i < len(points) and (cap is None or stats["steps"] < cap):
            if win is None or i - ia >= len(win.times):
                ta, Ta, Ea, ia = t, e.pull("heat")["T"], e.pull("walls")["wall_energy"], i
                win = window(Ta, ia, ta)
                stats["krylov_windows"] += 1
                stats["krylov_solves"] += win.dimension
                stats["krylov_dimension_max"] = max(stats["krylov_dimension_max"],
                                                    win.dimension)
                stats["krylov_estimate_max"] = max(stats["krylov_estimate_max"],
                                                   win.estimate)
            sim._heat_arrays = dict(heat_window_T=Ta, heat_window_E=Ea)
            T, E = win.state(i - ia)
            e.push("heat", dict(T=T))
            e.push("walls", dict(wall_energy=Ea + E))
            p = points[i]
            h = p - t
            t = p
            i += 1
            stats["steps"] += 1
            stats["dt_largest"] = max(stats["dt_largest"], h)
            self._heat_step(sim, h)
            bar.update(h)
            bar.set_postfix_str(f"window {stats['krylov_windows']} dim {win.dimension}",
                                refresh=False)
            self.sample(sim, check_T=True)
            sim.recorder.tick(sim, st)
            if p in schedule.switch:
                self.switch(sim, on, schedule.switch[p])
                win = None
            if p in schedule.frames:
                sim.recorder.frame(sim, progress=dict(t=t, stats=stats,
                                                      window_t=None if win is None or
                                                      i - ia >= len(win.times) else ta))
        sim._heat_arrays = None
        bar.close()
        self._finish(sim, stats)
        # eq7_ratio_max stays that of time.dt_heat: no step is taken, the lumped network is
        # solved exactly, so no step has to stay below the particles' time constant
        sim._h_last = 0.0
        capped = cap is not None and stats["steps"] >= cap
        return dict(converged=True, dt=stats["dt_largest"], integrator=st.integrator, **stats,
                    factor_time=solver.factor_time,  # this process's factorisations (s)
                    reason="stopped at --max-steps" if capped else "duration reached")
