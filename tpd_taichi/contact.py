"""Contact mechanics: Hertz normal force, restitution-tuned damping, Mindlin tangential spring.

Formulas are small ``@ti.func``s on scalars (testable alone); the host-side helpers mix
material pairs and calibrate the damping coefficient. Conventions for a pair (i, j): the unit
normal ``n`` points from j to i, the overlap is ``delta = r_i + r_j - |x_i - x_j| > 0``, the
tangent is ``t = (-n_y, n_x)``.

Models and assumptions:

* ``normal_hertz``: Hertz (1882) elastic contact of two spheres, F = 4/3 E* sqrt(R*) delta^(3/2),
  applied to the cross-section disks of the cylinders as most 2-D DEM codes do (Johnson,
  *Contact Mechanics*, 1985, ch. 4; doi:10.1017/CBO9781139171731). The true line contact of
  parallel cylinders is a different law (logarithmic force-approach); it is not this one.
* ``contact_radius_hertz``: a = (3 F R* / (4 E*))^(1/3) from the *elastic* force and the real
  modulus (Vargas & McCarthy, AIChE J. 47(5):1052, 2001, doi:10.1002/aic.690470511, Eq. 2).
* ``damping_restitution``: viscoelastic dashpot eta = c sqrt(m* k_n) delta^(1/4) (the
  Tsuji, Tanaka & Ishida 1992 form, doi:10.1016/0032-5910(92)88030-L). With it the restitution
  coefficient does not depend on impact speed; ``damping_coefficient(e)`` solves the
  dimensionless contact ODE so that a single bounce has exactly the requested e. The total
  normal force is clipped at zero (no adhesion), which the calibration includes.
* ``normal_line``: parallel cylinders of length L in true line contact (Johnson 1985, sec. 5.6;
  the force-approach relation is logarithmic, not a power law). With the force per length
  F' = F/L and s = F'/(pi E*), the strip half-width is b = sqrt(4 R* s) and the approach is
  delta = s (2 ln(4R/b) - 1) for two identical cylinders, Johnson's diametral-compression
  result per contact. For a pair (R_i, R_j) we use delta = s (ln(4R_i/b) + ln(4R_j/b) - 1)
  = s (ln(K/s) - 1) with K = 4 (R_i + R_j), and for a wall the particle's term twice, K = 4 R_i.
  Assumes b << R, small strains, frictionless strip; published line-contact laws differ by tens
  of percent (Pereira, Ramalho & Ambrosio, Nonlinear Dyn. 63:681, 2011,
  doi:10.1007/s11071-010-9830-3). The kernels invert delta(s) by Newton's method. Its dashpot
  is the linear-spring one, -2 zeta sqrt(m* k_n) v_n with zeta(e) of a linear oscillator (the
  law is nearly linear: restitution within a few percent of e).
* ``tangential_mindlin`` (2-D, a scalar spring along t) and ``tangential_mindlin_3d`` (a spring
  vector rotated into the current tangent plane each step): Mindlin (1949) no-slip stiffness k_t = 8 G* sqrt(R* delta) on an
  incremental tangential displacement (history per contact), a dashpot with the same
  coefficient c, and a Coulomb cap |F_t| <= mu F_n (slip resets the spring to the cap).
  Mindlin-Deresiewicz load-history effects are not modelled.
"""


import functools
import math

import numpy as np
import taichi as ti


# ---------------------------------------------------------------------------- formulas
@ti.func
def normal_hertz(delta, r_eff, e_eff):
    """Elastic Hertz normal force (N) for overlap delta (m), R* (m), E* (Pa)."""
    return 4.0 / 3.0 * e_eff * ti.sqrt(r_eff * delta) * delta


@ti.func
def hertz_from_radius(a_geo, delta, e_eff):
    """The same force from a_geo = sqrt(R* delta) (m), which the kernels compute once per pair:
    F = 4/3 E* sqrt(R*) delta^(3/2) = 4/3 E* a_geo delta."""
    return 4.0 / 3.0 * e_eff * a_geo * delta


@ti.func
def contact_radius_hertz(fn_elastic, r_eff, e_eff):
    """Contact radius a (m) = (3 F R* / (4 E*))^(1/3) from the elastic normal force (N)."""
    return ti.pow(ti.max(0.75 * fn_elastic * r_eff / e_eff, 0.0), 1.0 / 3.0)


@ti.func
def contact_radius_scaled(a_geo, scale):
    """contact_radius_hertz without the cube root: with F from the model modulus E*_m,
    (3 F R* / (4 E*_real))^(1/3) = sqrt(R* delta) (E*_m / E*_real)^(1/3) = a_geo * scale, where
    scale = (E*_m / E*_real)^(1/3) is a per-pair constant (1 without modulus softening)."""
    return a_geo * scale


@ti.func
def damping_restitution(c, m_eff, e_eff, a_geo, v_n):
    """Normal dashpot force (N): -c sqrt(m* k_n) delta^(1/4) v_n, k_n = 4/3 E* sqrt(R*),
    written with a_geo = sqrt(R* delta): sqrt(m* k_n) delta^(1/4) = sqrt(m* 4/3 E* a_geo).

    v_n > 0 means the pair separates; the force then pulls (it is clipped with the elastic part).
    """
    return -c * ti.sqrt(m_eff * 4.0 / 3.0 * e_eff * a_geo) * v_n


@ti.func
def normal_line(delta, k_geo, e_eff, length):
    """Line contact of parallel cylinders: elastic force F (N) and stiffness dF/d delta (N/m)
    for approach delta (m), K = 4 (R_i + R_j) (pair) or 4 R_i (wall) (m), E* (Pa), length L (m).

    Solves delta = s (ln(K/s) - 1) for s = F / (pi E* L) by Newton's method (valid for s << K,
    i.e. b << R); F = pi E* L s, k_n = pi E* L / (ln(K/s) - 2).
    """
    # start from the fixed point of s = delta / (ln(K/s) - 1), then Newton on the log form
    s = delta / ti.max(ti.log(k_geo / ti.max(delta, 1e-300)) - 1.0, 1.0)
    for _ in ti.static(range(2)):
        s = delta / ti.max(ti.log(k_geo / s) - 1.0, 1.0)
    for _ in ti.static(range(4)):
        g = ti.max(ti.log(k_geo / s) - 2.0, 1e-3)
        s -= (s * (ti.log(k_geo / s) - 1.0) - delta) / g
        s = ti.max(s, 1e-300)
    g = ti.max(ti.log(k_geo / s) - 2.0, 1e-3)
    return ti.math.pi * e_eff * length * s, ti.math.pi * e_eff * length / g


@ti.func
def line_half_width(fn, r_eff, e_eff, length):
    """Half-width b (m) of the contact strip of parallel cylinders: b = sqrt(4 F' R* / (pi E*)),
    F' = F / L (Johnson 1985, Eq. 5.41); fn (N), R* (m), E* (Pa), L (m)."""
    return ti.sqrt(4.0 * ti.max(fn, 1e-300) * r_eff / (ti.math.pi * e_eff * length))


@ti.func
def dashpot_linear(c, m_eff, k_n, v_n):
    """Linear dashpot force (N): -c sqrt(m* k_n) v_n with c = 2 zeta (see linear_damping)."""
    return -c * ti.sqrt(m_eff * k_n) * v_n


@ti.func
def tangential_mindlin(xi, v_t, dt, c, m_eff, g_eff, a_geo, mu, fn):
    """Mindlin spring + dashpot with a Coulomb cap.

    Args: xi: tangential spring displacement (m) before the step; v_t: tangential slip velocity
    (m/s); dt (s); c: damping coefficient (-); m_eff (kg); G* (Pa); a_geo = sqrt(R* delta) (m);
    mu (-); fn: total normal force (N, >= 0).

    Returns: (F_t along t in N, updated xi in m).
    """
    k_t = 8.0 * g_eff * a_geo
    xi_new = xi + v_t * dt
    ft = -k_t * xi_new - c * ti.sqrt(m_eff * k_t) * v_t
    cap = mu * fn
    if ti.abs(ft) > cap:
        ft = ti.math.sign(ft) * cap
        xi_new = -ft / k_t if k_t > 0 else 0.0
    return ft, xi_new


@ti.func
def zero_tangent(dim: ti.template()):
    """A zero tangential spring or force: a scalar (along t) in 2-D, a 3-vector in 3-D."""
    if ti.static(dim == 2):
        return 0.0
    else:
        return ti.Vector([0.0, 0.0, 0.0])


@ti.func
def tangential_mindlin_3d(xi, n, v_t, dt, c, m_eff, g_eff, a_geo, mu, fn):
    """The 3-D Mindlin spring + dashpot with a Coulomb cap, for spheres.

    The spring vector xi (m) lives in the tangent plane of the contact; as the contact rolls
    and turns, it is first rotated into the plane of the current unit normal n by removing its
    normal component and rescaling it to its old length (the treatment of LAMMPS ``mindlin``
    and Yade ``ScGeom::rotate``), then advanced by v_t dt (v_t: the tangential slip velocity
    vector, m/s). F_t = -k_t xi - c sqrt(m* k_t) v_t with k_t = 8 G* sqrt(R* delta); if
    |F_t| > mu F_n, F_t is scaled to mu F_n and the spring reset to -F_t / k_t (slip).

    Returns: (F_t vector in N, updated xi vector in m).
    """
    xn = xi.dot(n)
    xp = xi - xn * n
    x2 = xi.dot(xi)
    inv_x2 = 1.0 / ti.max(x2, 1e-300)  # from the stored spring alone: off the path from n
    if xn != 0.0 and x2 > 0.0:
        # the length |xi| / |xp| = 1 / sqrt(1 - u), u = xn^2 / |xi|^2 (at most the square of
        # the angle n turned in one step): its series to u^2 is exact to 5 u^3 / 16 < 1e-18
        # for u < 1e-6, with no root or division that waits for n (1 / |xi|^2 and 1 / k_t
        # do not depend on it; the root and division after n were a tenth of the 3-D force
        # pass, December 2026)
        u = xn * xn * inv_x2
        if u < 1e-6:
            xp *= 1.0 + u * (0.5 + 0.375 * u)
        else:
            pn2 = xp.dot(xp)
            if pn2 > 0.0:  # |xp|^2 = |xi|^2 - xn^2: one root restores the length
                xp *= ti.sqrt((pn2 + xn * xn) / pn2)
    k_t = 8.0 * g_eff * a_geo
    inv_kt = 1.0 / ti.max(k_t, 1e-300)
    xi_new = xp + v_t * dt
    ft = -k_t * xi_new - c * ti.sqrt(m_eff * k_t) * v_t
    cap = mu * fn
    f2 = ft.dot(ft)
    if f2 > cap * cap:  # slip (a root only here)
        ft *= cap / ti.sqrt(f2)
        xi_new = ft * -inv_kt if k_t > 0 else ti.Vector([0.0, 0.0, 0.0])
    return ft, xi_new


# ---------------------------------------------------------------------------- registry rows
# The normal laws' entry points, with the family signature of tpd_taichi.models.NORMAL (the
# engine calls the scene's row without knowing which law it is).
@ti.func
def elastic_hertz(delta, a_geo, e_eff, k_geo, length):
    """Hertz: (F_e = 4/3 E* a_geo delta in N, k_n = dF_e/d delta = 2 E* a_geo in N/m)."""
    return hertz_from_radius(a_geo, delta, e_eff), 2.0 * e_eff * a_geo


@ti.func
def elastic_line(delta, a_geo, e_eff, k_geo, length):
    """Line contact: (F_e in N, k_n in N/m) of :func:`normal_line`."""
    return normal_line(delta, k_geo, e_eff, length)


@ti.func
def dashpot_hertz(c, m_eff, e_eff, a_geo, k_n, v_n):
    """The restitution-tuned Hertz dashpot (N), :func:`damping_restitution`."""
    return damping_restitution(c, m_eff, e_eff, a_geo, v_n)


@ti.func
def dashpot_line(c, m_eff, e_eff, a_geo, k_n, v_n):
    """The linear-spring dashpot (N) of the nearly linear line law, :func:`dashpot_linear`."""
    return dashpot_linear(c, m_eff, k_n, v_n)


@ti.func
def radius_hertz(a_geo, scale, fe, r_eff, e_real, length):
    """Hertz contact radius (m) with the real modulus, :func:`contact_radius_scaled`."""
    return contact_radius_scaled(a_geo, scale)


@ti.func
def radius_line(a_geo, scale, fe, r_eff, e_real, length):
    """The point-contact radius (m) of the line law's elastic force, for the conductance laws
    that need a radius: :func:`contact_radius_hertz` (the force is not Hertz's, so the
    softening shortcut of :func:`contact_radius_scaled` does not hold)."""
    return contact_radius_hertz(fe, r_eff, e_real)


# ---------------------------------------------------------------------------- host side
def effective_modulus(e1: float, nu1: float, e2: float, nu2: float) -> float:
    """E* (Pa): 1/E* = (1 - nu1^2)/E1 + (1 - nu2^2)/E2 (Johnson 1985, Eq. 4.22)."""
    return 1.0 / ((1.0 - nu1 ** 2) / e1 + (1.0 - nu2 ** 2) / e2)


def effective_shear_modulus(g1: float, nu1: float, g2: float, nu2: float) -> float:
    """G* (Pa): 1/G* = (2 - nu1)/G1 + (2 - nu2)/G2 (Mindlin 1949)."""
    return 1.0 / ((2.0 - nu1) / g1 + (2.0 - nu2) / g2)


def effective_radius(r1: float, r2: float | None) -> float:
    """R* (m): 1/R* = 1/r1 + 1/r2; a flat wall (r2 None) gives R* = r1."""
    return r1 if r2 is None else r1 * r2 / (r1 + r2)


def linear_damping(e: float) -> float:
    """c = 2 zeta of a linear spring-dashpot with restitution e: zeta = -ln e / sqrt(pi^2 +
    ln^2 e) (e.g. Schwager & Poeschel, Granular Matter 9:465, 2007)."""
    if not 0.0 < e <= 1.0:
        raise ValueError(f"restitution must be in (0, 1], got {e}")
    le = math.log(e)
    return 2.0 * -le / math.sqrt(math.pi ** 2 + le * le)


def line_force(delta: float, k_geo: float, e_eff: float, length: float) -> float:
    """NumPy twin of :func:`normal_line` (N), by bisection on the monotone delta(s)."""
    if delta <= 0:
        return 0.0
    lo, hi = 0.0, k_geo / math.e ** 2  # delta(s) increases on (0, K/e^2)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid * (math.log(k_geo / mid) - 1.0) < delta:
            lo = mid
        else:
            hi = mid
    return math.pi * e_eff * length * 0.5 * (lo + hi)


def hertz_force(delta: float, r_eff: float, e_eff: float) -> float:
    """NumPy twin of :func:`normal_hertz` for host-side checks (N)."""
    return 4.0 / 3.0 * e_eff * math.sqrt(r_eff) * max(delta, 0.0) ** 1.5


def hertz_overlap(force: float, r_eff: float, e_eff: float, k_geo: float,
                  length: float) -> float:
    """The overlap (m) at which the Hertz elastic force is force (N): the inverse of
    :func:`hertz_force`, delta = (3 F / (4 E* sqrt(R*)))^(2/3); R* (m), E* (Pa). k_geo and
    length are the line law's arguments (unused here: every normal law takes the same)."""
    return (0.75 * max(force, 0.0) / (e_eff * math.sqrt(r_eff))) ** (2.0 / 3.0)


def line_overlap(force: float, r_eff: float, e_eff: float, k_geo: float,
                 length: float) -> float:
    """The approach (m) at which the line contact of :func:`normal_line` carries force (N):
    delta = s (ln(K/s) - 1), s = F / (pi E* L) (Johnson 1985, sec. 5.6; valid for s << K);
    E* (Pa), K = 4 (R_i + R_j) or 4 R_i (m), L (m). r_eff is unused."""
    s = max(force, 0.0) / (math.pi * e_eff * length)
    return s * (math.log(k_geo / s) - 1.0) if s > 0 else 0.0


def _restitution_of(c: np.ndarray, h: float = 2e-3) -> np.ndarray:
    """Restitution of the dimensionless contact s'' = -s^1.5 - c s^(1/4) s' (force >= 0).

    Starts at s = 0, s' = 1; returns the exit speed. Vectorised over c, RK4 with step h.
    """
    c = np.asarray(c, dtype=float)

    def acc(s, u):
        sp = np.maximum(s, 0.0)
        f = -(sp ** 1.5) - c * sp ** 0.25 * u
        return np.minimum(f, 0.0)  # no adhesion: total force stays repulsive

    s = np.zeros_like(c)
    u = np.ones_like(c)
    out = np.full_like(c, np.nan)
    live = np.ones(c.shape, bool)
    for _ in range(int(40.0 / h)):
        k1s, k1u = u, acc(s, u)
        k2s, k2u = u + 0.5 * h * k1u, acc(s + 0.5 * h * k1s, u + 0.5 * h * k1u)
        k3s, k3u = u + 0.5 * h * k2u, acc(s + 0.5 * h * k2s, u + 0.5 * h * k2u)
        k4s, k4u = u + h * k3u, acc(s + h * k3s, u + h * k3u)
        s_new = s + h / 6.0 * (k1s + 2 * k2s + 2 * k3s + k4s)
        u_new = u + h / 6.0 * (k1u + 2 * k2u + 2 * k3u + k4u)
        ended = live & (s_new <= 0.0)
        # exit speed at s = 0 by linear interpolation within the last step
        frac = s / np.where(s - s_new > 0, s - s_new, 1.0)
        out[ended] = -(u + frac * (u_new - u))[ended]
        live &= ~ended
        s, u = s_new, u_new
        if not live.any():
            break
    out[live] = 0.0  # never left: fully damped
    return out


def _cache_file():
    """The per-user cache of solved damping coefficients (JSON: repr(e) -> c), or None.
    ``TPD_CACHE_DIR`` overrides the folder (default ``$XDG_CACHE_HOME/tpd_taichi`` or
    ``~/.cache/tpd_taichi``); ``TPD_CACHE_DIR=off`` disables it."""
    import os
    from pathlib import Path

    d = os.environ.get("TPD_CACHE_DIR")
    if d == "off":
        return None
    if not d:
        d = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "tpd_taichi"
    return Path(d) / "damping_coefficient.json"


@functools.lru_cache(maxsize=64)
def damping_coefficient(e: float) -> float:
    """Dimensionless dashpot coefficient c that gives restitution e for the Hertz contact.

    Solves the contact ODE numerically (independent of impact speed and material, see module
    docstring). e = 1 gives 0. The solve costs about 0.5 s of CPU; its results are kept in a
    per-user cache file (see :func:`_cache_file`) so that later processes read the same float
    instead of solving again.
    """
    if not 0.0 < e <= 1.0:
        raise ValueError(f"restitution must be in (0, 1], got {e}")
    if e >= 1.0:
        return 0.0
    import json
    import os

    path, key = _cache_file(), repr(float(e))
    table: dict = {}
    try:
        table = json.loads(path.read_text()) if path is not None else {}
        if isinstance(table.get(key), float):
            return table[key]
    except (OSError, ValueError, AttributeError):
        table = {}
    c = _solve_damping(e)
    if path is not None:
        try:  # written whole then renamed: concurrent processes never read half a file
            path.parent.mkdir(parents=True, exist_ok=True)
            table = table if isinstance(table, dict) else {}
            table[key] = c
            tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
            tmp.write_text(json.dumps(table))
            os.replace(tmp, path)
        except OSError:
            pass  # a read-only home: solve again next time
    return c


def _solve_damping(e: float) -> float:
    """The solve behind :func:`damping_coefficient` (0 < e < 1): bracket, then refine."""
    lo, hi = 0.0, 1.0
    while _restitution_of(np.array([hi]))[0] > e:
        lo, hi = hi, hi * 2.0
        if hi > 1e4:
            return hi
    for _ in range(4):  # vectorised bracketing: 33 points per round
        cs = np.linspace(lo, hi, 33)
        es = _restitution_of(cs)
        k = int(np.searchsorted(-es, -e))  # es decreases with c
        k = min(max(k, 1), len(cs) - 1)
        lo, hi = cs[k - 1], cs[k]
    es = _restitution_of(np.array([lo, hi]))
    return float(lo + (es[0] - e) / (es[0] - es[1]) * (hi - lo)) if es[0] != es[1] else float(lo)
