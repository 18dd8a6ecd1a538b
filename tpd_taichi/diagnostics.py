"""Diagnostics: checks of a run's physics on its snapshots, its frozen network and its engine.

Two kinds of function live here:

* checks that are recorded: the largest Biot number 2a/(pi r) of the contacts (Vargas &
  McCarthy 2001, Eq. 6, doi:10.1002/aic.690470502), the Eq. 7 ratio H dt / C of the largest
  conductance (quasi-steady contacts), the slowest thermal mode of a frozen network and the
  frozen network's explicit stability limit. Each writes its values into a ``checks`` dict
  (the run file's ``checks``) and returns what its caller needs; none reads ``checks`` back.
* checks that stop a run: a failure the engine flagged (NaN, an overlap beyond
  contact.max_overlap, a particle leaving the box, a full neighbour list), a frozen network
  built on a blown-up overlap, and the maximum principle (no temperature outside the bounds
  set by the initial and fixed wall temperatures). They raise :class:`SimulationError`
  naming the step, the time and the particle.

A check stopping a run needs to say where the run is: :class:`Where` carries the run's step
(its own counter), time (s) and stage name.
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import numpy as np

from .builder import pair_overlaps, wall_overlaps
from .models import HEAT_INTEGRATORS  # each scheme's allowed excursion beyond the bounds


class SimulationError(RuntimeError):
    """The run became unphysical. Attributes: step, particle (or None), reason, time."""

    def __init__(self, reason: str, step: int, particle: int | None = None, time: float = 0.0,
                 stage: str = ""):
        self.reason, self.step, self.particle, self.time, self.stage = \
            reason, step, particle, time, stage
        who = f", particle {particle}" if particle is not None else ""
        super().__init__(f"simulation failed in stage {stage!r} at step {step} (t = {time:.6g} s"
                         f"{who}): {reason}")


class Where(NamedTuple):
    """Where a run is, for an error: its step count, its time (s) and the running stage."""
    step: int
    time: float
    stage: str

    def error(self, reason: str, particle: int | None = None, steps: int = 0,
              dt: float = 0.0) -> SimulationError:
        """A SimulationError ``steps`` steps of ``dt`` (s) after this point."""
        return SimulationError(reason, self.step + steps, particle, self.time + steps * dt,
                               self.stage)


# ------------------------------------------------------------------ recorded checks
def contact_checks(checks: dict, pairs: dict, walls: dict, r) -> float | None:
    """Largest Biot number 2a/(pi r) (Eq. 6, a: contact radius, r: the smaller radius) and
    the mean normal contact force (N) of a contact listing (Engine.contact_lists); written
    to checks as biot_max and contact_force_mean. Returns the Biot number, or None (nothing
    written) when nothing touches."""
    if len(pairs["a"]) == 0 and len(walls["a"]) == 0:
        return None
    bi = max(float(np.max(2.0 * pairs["a"] / (math.pi * np.minimum(r[pairs["i"]],
                                                                  r[pairs["j"]])),
                          initial=0.0)),
             float(np.max(2.0 * walls["a"] / (math.pi * r[walls["i"]]), initial=0.0)))
    checks["biot_max"] = bi
    checks["contact_force_mean"] = float(np.mean(pairs["fn"])) if len(pairs["fn"]) else 0.0
    return bi


def explicit_limit(net: dict, owner, heat_capacity, fixed) -> float:
    """The explicit (Euler) stability limit min_i C_i / sum_j H_ij (s) of a frozen network
    (Engine.freeze; owner: the particle of each entry) whose walls ``fixed`` conduct; inf when
    nothing conducts."""
    n = len(heat_capacity)
    sumH = np.bincount(owner, weights=net["H"], minlength=n) + \
        net["wall_H"][:, fixed].sum(axis=1)
    has = sumH > 0
    return float(np.min(heat_capacity[has] / sumH[has])) if has.any() else math.inf


def frozen_checks(checks: dict, net: dict, owner, heat_capacity, fixed, integrator: str,
                  dt: float, limit: float, conductivity: float, r) -> tuple[float, float | None]:
    """Record a frozen heat stage's step and network: heat_integrator, dt_heat (s),
    dt_heat_limit (s, :func:`explicit_limit`), dt_heat_over_limit, eq7_ratio_max (Eq. 7:
    H_max dt / C_min, the walls' conductances counted), frozen_contacts, slowest_mode_time
    (s, NaN when ARPACK fails) and, for particles of conductivity k_s > 0 (W/(m K)), the
    largest Biot number H / (k_s pi r) as biot_max. Returns (the Eq. 7 ratio, that Biot
    number or None)."""
    C = heat_capacity
    wH_fixed = net["wall_H"][:, fixed]
    Hmax = max(net["H"].max() if len(net["H"]) else 0.0,
               wH_fixed.max() if wH_fixed.size else 0.0)  # walls count too (Eq. 7)
    eq7 = float(Hmax * dt / C.min()) if len(C) else 0.0
    checks.update(heat_integrator=integrator, dt_heat=dt, dt_heat_limit=limit,
                  dt_heat_over_limit=dt / limit, eq7_ratio_max=eq7,
                  frozen_contacts=len(net["H"]) // 2)
    try:
        from .thermal import slowest_mode_time

        checks["slowest_mode_time"] = slowest_mode_time(net, C, fixed)
    except Exception:  # noqa: BLE001 - a diagnostic only (ARPACK may not converge)
        checks["slowest_mode_time"] = float("nan")
    if not ((len(net["H"]) or wH_fixed.size) and conductivity > 0):
        return eq7, None
    bi = max(float(np.max(net["H"] / (conductivity * math.pi * r[owner]), initial=0.0)),
             float(np.max(wH_fixed / (conductivity * math.pi * r[:, None]), initial=0.0)))
    checks["biot_max"] = bi
    return eq7, bi


def warn_no_contacts(st, pairs: int, walls: int) -> None:
    """Warn when a heat stage starts on a bed where nothing touches (e.g. a heat stage
    before any pack): no heat can flow through contacts."""
    if pairs == 0 and walls == 0:
        what = "nothing can conduct" if st.mechanics == "frozen" else \
            "nothing conducts until particles touch"
        warnings.warn(f"stage {st.name!r}: the bed has no contacts (no particle touches "
                      f"another or a wall): {what}; add a pack or load stage before it?",
                      RuntimeWarning, stacklevel=5)


def warn_overshoot(st, overshoot: float) -> None:
    """Warn at the end of a non-monotone heat stage that overshot the bounds by more than
    1e-3 of the temperature span."""
    if overshoot > 1e-3:
        warnings.warn(f"stage {st.name!r}: {st.integrator} overshot the temperature bounds "
                      f"by {overshoot:.2g} of the span (not monotone at these steps); "
                      "lower dt_growth or use implicit_euler", RuntimeWarning, stacklevel=5)


# ------------------------------------------------------------------ checks that stop a run
def check_failure(engine, s0: int, dt: float, dt_mech: float, where: Where) -> None:
    """Raise SimulationError for a failure the engine flagged during the chunk of coupled
    steps that began at its step s0 (a full neighbour list, or a NaN, blown-up overlap or
    escaped particle); ``where`` is the run at the chunk's start, dt (s) its step."""
    from .engine import FAIL_TEXT

    flags = engine.pull("flags")  # one launch for every flag read here
    try:
        engine.nl.check_overflow((flags["nl_overflow"], flags["nl_overflow_need"]))
    except OverflowError as ex:
        raise where.error(str(ex), None, int(flags["step_no"]) - s0, dt) from None
    f = engine.read_failure(flags)
    if f is None:
        return
    code, i, step = f
    x = engine.pull("motion")["x"][i]
    raise where.error(f"{FAIL_TEXT.get(code, 'failure')} (x = {x.tolist()} m); the step "
                      f"dt_mech = {dt_mech:.3g} s may be too large or the scene unstable",
                      int(i), step - s0, dt)  # step - s0: the step within the chunk, from 1


def check_frozen_overlaps(x, r, owner, j, wall_pos, limit: float, wall_names,
                          where: Where) -> None:
    """A frozen network inherits its overlaps: refuse one beyond contact.max_overlap = limit
    (of the smaller radius; the coupled stages flag it every step) with a SimulationError
    naming the particle. x (N, dim) m, r (N,) m, owner/j: the network's pairs."""
    d = pair_overlaps(x, r, owner, j)
    bad = np.flatnonzero(d > limit * np.minimum(r[owner], r[j]))
    wd = wall_overlaps(x, r, wall_pos)
    wbad = np.argwhere(wd > limit * r[:, None])
    if len(bad) == 0 and len(wbad) == 0:
        return
    if len(bad):
        k = bad[0]
        i, what = int(owner[k]), f"particles {owner[k]} and {j[k]} overlap by {d[k]:.3g} m"
    else:
        i, w = map(int, wbad[0])
        what = f"particle {i} reaches {wd[i, w]:.3g} m into the {wall_names[w]} wall"
    raise where.error(f"{what}, beyond contact.max_overlap = {limit:g} of the radius "
                      f"({len(bad)} pairs, {len(wbad)} wall contacts): the frozen "
                      "network would conduct through a blown-up contact", i)


def allowed_bounds(bounds: tuple[float, float], tol: float) -> tuple[float, float]:
    """The maximum-principle bounds (K) widened by tol of the temperature span."""
    lo, hi = bounds
    span = max(hi - lo, 1.0)
    return lo - tol * span, hi + tol * span


def bounds_error(T: float, i: int, bounds, integrator: str, step_ratio: float,
                 where: Where) -> SimulationError:
    """The error for particle i at temperature T (K) outside the bounds; step_ratio is the
    heat step over its explicit limit (for the message)."""
    lo, hi = bounds
    return where.error(
        f"temperature {T:.6g} K outside the bounds {lo:.6g}..{hi:.6g} K set by the "
        "initial and wall temperatures (maximum principle): the heat step is unstable or "
        "not monotone "
        f"(integrator {integrator}, step / explicit limit = {step_ratio:.3g})", i)


def check_bounds(T, bounds, integrator: str, overshoot: float, step_ratio: float,
                 where: Where) -> float:
    """Maximum principle: conduction creates no new extremes. Euler (below its limit) and
    implicit Euler are monotone, so any excursion beyond round-off is an instability.
    RKL2 and Crank-Nicolson are stable but not monotone: small overshoots near a sharp
    front are an accuracy matter, recorded as the largest overshoot (fraction of the
    temperature span, warned about at the stage end above 1e-3); only an excursion beyond
    5 % of the span is treated as an instability. Which schemes are monotone, and their
    tolerances, are their rows of tpd_taichi.models.HEAT_INTEGRATORS.

    Args:
        T: temperatures (N,) K; bounds: (lo, hi) K; integrator: the running heat scheme;
        overshoot: the largest overshoot so far; step_ratio: for the error message.

    Returns:
        The largest overshoot including this T (unchanged for the monotone schemes).

    Raises:
        SimulationError: a temperature beyond the allowed bounds, or not finite.
    """
    lo, hi = bounds
    span = max(hi - lo, 1.0)
    over = max(float(np.max(T - hi, initial=0.0)), float(np.max(lo - T, initial=0.0))) / span
    row = HEAT_INTEGRATORS[integrator]  # exponential: not monotone beyond its Krylov error
    tol = row.bound_tolerance
    if not row.monotone:
        overshoot = max(overshoot, over)
    a, b = allowed_bounds(bounds, tol)
    bad = (T < a) | (T > b) | ~np.isfinite(T)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise bounds_error(float(T[i]), i, bounds, integrator, step_ratio, where)
    return overshoot


# ------------------------------------------------------------------ mechanical equilibrium
def force_scale(mass, r, gravity: float, load: float | None, width: float, depth: float,
                dim: int) -> float:
    """The force one particle carries (N): its mean weight m g (g = 9.80665 m/s^2 when the
    scene has none), plus, with a piston load (N), the load per column of particles
    (load x (2 r_mean)^(dim-1) / the box's cross-section, width (2-D) or width x depth)."""
    g = gravity if gravity > 0 else 9.80665
    f = float(mass.mean()) * g
    if load:
        d = 2.0 * float(r.mean())
        area = width if dim == 2 else width * depth
        f += load * d ** (dim - 1) / area
    return f


def residual_force(f, scale: float) -> float:
    """rms over the particles of the net force |F_i| (f: (N, dim) N) in units of scale (N)."""
    f = np.asarray(f, np.float64)
    return float(np.sqrt(np.mean(np.sum(f * f, axis=1))) / scale)
