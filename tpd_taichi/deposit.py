"""Geometric depositions: where a pack stage starts its bed (NumPy, no Taichi; 2-D and 3-D,
the vertical is the last axis; SI units, m).

* :func:`drop`: every particle moves straight down, lowest first, until it rests on the floor
  or touches a particle already placed.
* :func:`roll`: sequential deposition with rolling (Visscher & Bolsterli, Nature 239:504,
  1972, doi:10.1038/239504a0; the "drop and roll" of Jullien & Meakin, Europhys. Lett. 4:1385,
  1987): every particle, lowest first, falls, then rolls over the particles already placed,
  keeping the contacts it has made, until it rests stably: on the floor, or on supports
  (particles below it and the side walls) that hold its weight with compressive contact
  forces alone (d supports in d dimensions, or two at the bottom of a groove). A poured bed
  then starts close to a mechanically stable packing, so the pack stage only settles the
  elastic overlaps instead of letting a dropped bed collapse into its nests.

Assumptions of :func:`roll`: rigid particles, no friction and no inertia while rolling (a
particle stops at the first stable place on its way down), the placed particles never move,
gravity along -e_z. A particle that finds no stable place within :data:`MAX_MOVES` moves
stays where it got to (no overlap); the count is returned, and the pack stage settles it.
"""

from __future__ import annotations

import math

import numpy as np

#: the most moves (fall, roll on one or two supports) one particle makes in :func:`roll`
MAX_MOVES = 60


def drop(x: np.ndarray, r: np.ndarray, floor: float = 0.0) -> np.ndarray:
    """Geometric deposition: every particle moves straight down, lowest first, until it rests
    on the floor (centre at floor + r) or touches a particle already placed; none moves up or
    sideways. The bed then starts next to its final height (each particle touches one below)
    and a pack stage only has to roll the particles into their nests, not let the whole bed
    fall through its gaps. 2-D and 3-D (the vertical is the last axis).

    Returns the new positions (N, dim) m; no two particles overlap (to round-off)."""
    x = np.array(x, np.float64)
    n, dim = x.shape
    if n == 0:
        return x
    r = np.asarray(r, np.float64)
    cell = 2.0 * float(r.max())
    h = x[:, :-1]                         # horizontal coordinates
    key = np.floor(h / cell).astype(np.int64)
    grid: dict[tuple, list[int]] = {}
    offsets = [(a,) for a in (-1, 0, 1)] if dim == 2 else \
        [(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1)]
    for i in np.argsort(x[:, -1], kind="stable"):
        z = floor + r[i]
        k = tuple(key[i])
        near = [j for o in offsets for j in grid.get(tuple(a + b for a, b in zip(k, o)), ())]
        if near:
            near = np.array(near)
            d2 = np.sum((h[near] - h[i]) ** 2, axis=1)
            rs = r[near] + r[i]
            hit = d2 < rs * rs
            if hit.any():
                z = max(z, float(np.max(x[near[hit], -1] + np.sqrt(rs[hit] ** 2 - d2[hit]))))
        x[i, -1] = min(z, x[i, -1])
        grid.setdefault(k, []).append(int(i))
    return x


# --------------------------------------------------------------------------- drop and roll
def _first_entry(P, Q, S, lo: float, hi: float, tol: float):
    """The first angle t in [lo, hi] at which a gap g(t) = P cos t + Q sin t + S (arrays of
    candidates, m) closes while decreasing; (index, t) or (None, hi). A gap already within
    tol of zero at lo and closing counts at lo; one already open wider than tol, or
    opening, does not."""
    P, Q, S = (np.asarray(a, np.float64) for a in (P, Q, S))
    if P.size == 0:
        return None, hi
    amp = np.hypot(P, Q)
    best_t, best_i = hi, None
    with np.errstate(invalid="ignore", divide="ignore"):
        g_lo = P * math.cos(lo) + Q * math.sin(lo) + S
        d_lo = -P * math.sin(lo) + Q * math.cos(lo)
        # closing now (a gap closing only to second order, as at the place a support was
        # left, does not count)
        now = (np.abs(g_lo) <= tol) & (d_lo < -1e3 * tol)
        if now.any():
            return int(np.flatnonzero(now)[np.argmin(d_lo[now])]), lo
        c = -S / amp
        ok = (amp > 0) & (np.abs(c) <= 1.0) & (g_lo > -tol)
        psi = np.arctan2(Q, P)
        base = np.arccos(np.clip(c, -1.0, 1.0))
        for sgn in (1.0, -1.0):
            t = np.mod(psi + sgn * base - lo, 2.0 * math.pi) + lo
            closing = (-P * np.sin(t) + Q * np.cos(t)) < 0
            sel = ok & closing & (t <= hi) & (t > lo + 1e-9)
            if sel.any():
                k = np.flatnonzero(sel)[np.argmin(t[sel])]
                if t[k] < best_t:
                    best_t, best_i = float(t[k]), int(k)
    return best_i, best_t


class _Roller:
    """The state of one :func:`roll` deposition: the placed particles in a column grid, the
    floor and the side walls (support keys: ("p", j) a particle, ("w", k) side wall k, wall
    2a the low side of horizontal axis a, 2a + 1 the high side)."""

    def __init__(self, x, r, lo, hi, floor, rng):
        self.x, self.r = x, r
        self.dim = x.shape[1]
        self.lo, self.hi, self.floor = lo, hi, floor
        self.rng = rng
        self.cell = 2.0 * float(r.max())
        self.grid: dict[tuple, list[int]] = {}
        self.ez = np.zeros(self.dim)
        self.ez[-1] = 1.0

    # ------------------------------------------------------------------ geometry
    def near(self, c, reach: float, column: bool = False) -> np.ndarray:
        """Placed particles whose centres may lie within reach (m) of the point c (column:
        at any height below or above it)."""
        k0 = np.floor(c[:-1] / self.cell).astype(np.int64)
        m = int(math.ceil(reach / self.cell))
        rng_ = range(-m, m + 1)
        offs = [(a,) for a in rng_] if self.dim == 2 else [(a, b) for a in rng_ for b in rng_]
        out: list[int] = []
        for o in offs:
            out.extend(self.grid.get(tuple(int(k0[q] + o[q]) for q in range(self.dim - 1)),
                                     ()))
        idx = np.fromiter(out, np.int64, len(out))
        if idx.size and not column:
            idx = idx[np.abs(self.x[idx, -1] - c[-1]) < reach]
        return idx

    def place(self, i: int) -> None:
        k = tuple(np.floor(self.x[i, :-1] / self.cell).astype(np.int64).tolist())
        self.grid.setdefault(k, []).append(int(i))

    def wall_plane(self, k: int, ri: float):
        """(inward normal, offset) of side wall k for a centre of radius ri: n . p = off."""
        a = k // 2
        n = np.zeros(self.dim)
        if k % 2 == 0:
            n[a] = 1.0
            return n, self.lo[a] + ri
        n[a] = -1.0
        return n, -(self.hi[a] - ri)

    def normal(self, s, p, ri):
        """Unit contact normal of support s at the centre p (pointing at the particle)."""
        if s[0] == "p":
            d = p - self.x[s[1]]
            return d / np.linalg.norm(d)
        return self.wall_plane(s[1], ri)[0]

    def forces(self, sup, p, ri, t=None) -> np.ndarray:
        """The compressive contact forces (units of the weight) of the supports sup holding
        a particle at p (least squares: with fewer supports than dimensions, the part of the
        weight along the free direction t of the motion is not held)."""
        N = np.array([self.normal(s, p, ri) for s in sup]).T
        g = self.ez.copy()
        if t is not None:
            g -= (g @ t) * t
        f, *_ = np.linalg.lstsq(N, g, rcond=None)
        return f

    # ------------------------------------------------------------------ the gaps of a path
    def gaps(self, ri, base, u, v, rad, reach, sup):
        """Gap functions P cos t + Q sin t + S (m) of a centre moving on the circle
        p(t) = base + rad (u cos t + v sin t) against every placed particle near it, the floor
        and the side walls not in sup. Returns (keys, P, Q, S)."""
        keys, P, Q, S = [], [], [], []
        js = self.near(base, reach)
        held = {s[1] for s in sup if s[0] == "p"}
        if js.size:
            js = js[~np.isin(js, list(held))] if held else js
        if js.size:
            e = base[None, :] - self.x[js]                  # |p - c|^2 - R^2 over 2 R
            R = ri + self.r[js]
            keys += [("p", int(j)) for j in js]
            P.append(2 * rad * (e @ u) / (2 * R))
            Q.append(2 * rad * (e @ v) / (2 * R))
            S.append((np.sum(e * e, axis=1) + rad * rad - R * R) / (2 * R))
        keys.append(("f", 0))                               # the floor: p_z - floor - ri
        P.append([rad * u[-1]])
        Q.append([rad * v[-1]])
        S.append([base[-1] - self.floor - ri])
        for k in range(2 * (self.dim - 1)):
            if ("w", k) in sup:
                continue
            n, off = self.wall_plane(k, ri)
            keys.append(("w", k))
            P.append([rad * (n @ u)])
            Q.append([rad * (n @ v)])
            S.append([n @ base - off])
        return keys, np.concatenate(P), np.concatenate(Q), np.concatenate(S)

    # ------------------------------------------------------------------ the moves
    def fall(self, p, ri, first: bool):
        """Fall straight down from p: (new p, the support hit or None for the floor)."""
        js = self.near(p, ri + float(self.r.max()), column=True)
        z, hit = self.floor + ri, None
        if js.size:
            dh2 = np.sum((self.x[js, :-1] - p[:-1]) ** 2, axis=1)
            R = ri + self.r[js]
            ok = dh2 < (R * (1.0 - 1e-9)) ** 2
            if ok.any():
                zc = self.x[js[ok], -1] + np.sqrt(R[ok] ** 2 - dh2[ok])
                if not first:  # only what lies below: the particle does not climb
                    below = zc <= p[-1] + 1e-9 * ri
                    zc, jj = zc[below], js[ok][below]
                else:
                    jj = js[ok]
                if zc.size and zc.max() > z:
                    k = int(np.argmax(zc))
                    z, hit = float(zc[k]), ("p", int(jj[k]))
        q = p.copy()
        q[-1] = z if first else min(z, p[-1])
        return q, hit

    def roll_one(self, p, ri, s):
        """Roll over one particle s downhill in the vertical plane through both centres until
        a new contact or the equator. Returns (p, new support or None (fell off), floor?)."""
        c = self.x[s[1]]
        R = ri + self.r[s[1]]
        d = p - c
        h = d.copy()
        h[-1] = 0.0
        hn = np.linalg.norm(h)
        t0 = math.atan2(hn, d[-1])   # the angle from the top, before any choice below
        if hn < 1e-9 * R:  # balanced on top: roll off in a random direction
            h = np.zeros(self.dim)
            h[:-1] = self.rng.normal(size=self.dim - 1)
            hn = np.linalg.norm(h)
        u = h / hn
        keys, P, Q, S = self.gaps(ri, c, self.ez, u, R, R + ri + float(self.r.max()), [s])
        k, t = _first_entry(P, Q, S, t0, 0.5 * math.pi, 1e-9 * ri)
        q = c + R * (self.ez * math.cos(t) + u * math.sin(t))
        if k is None:
            return q, None, False
        return q, keys[k], keys[k][0] == "f"

    def roll_two(self, p, ri, s1, s2):
        """Roll downhill along the circle of centres touching both supports (3-D) until a new
        contact, the lowest point, or the place where one support would have to pull.
        Returns (p, supports after the move, done?)."""
        if s1[0] == "w" and s2[0] == "w":
            return p, [], False                        # a corner holds nothing: fall
        if s1[0] == "w":
            s1, s2 = s2, s1
        c1, R1 = self.x[s1[1]], ri + self.r[s1[1]]
        if s2[0] == "p":
            c2, R2 = self.x[s2[1]], ri + self.r[s2[1]]
            L = float(np.linalg.norm(c2 - c1))
            a = (c2 - c1) / L
            ta = (R1 * R1 - R2 * R2 + L * L) / (2 * L)
        else:
            a, off = self.wall_plane(s2[1], ri)
            ta = off - a @ c1
        o = c1 + ta * a
        rad = math.sqrt(max(R1 * R1 - ta * ta, 0.0))
        e1 = p - o
        e1 -= (e1 @ a) * a
        nrm = np.linalg.norm(e1)
        if rad <= 1e-12 * ri or nrm <= 1e-12 * ri:
            return p, [s1, s2], True
        e1 /= nrm
        e2 = np.cross(a, e1)
        if e2[-1] > 0:
            e2 = -e2
        if e2[-1] > -1e-12:     # the tangent is level: at the bottom, or balanced on top
            if e1[-1] < 0:
                return p, [s1, s2], True
            if self.rng.random() < 0.5:  # on top (a saddle): roll off either way
                e2 = -e2
        t_low = math.atan2(-e2[-1], -e1[-1]) % (2 * math.pi)
        # where a support's force may pass zero: ez . (t x n_other) = 0, t the tangent; for a
        # particle support t x (p - c) = +-(s u - rad a), u the radial unit, s = (o - c) . a
        cand = [0.0]
        for s_other in (s1, s2):
            if s_other[0] == "p":
                sa = (o - self.x[s_other[1]]) @ a
                cand += _roots(sa * e1[-1], sa * e2[-1], -rad * a[-1], t_low)
            else:
                cand += _roots(e1[-1], e2[-1], 0.0, t_low)
        t_leave, f_leave = t_low, None
        for tc in sorted(cand):
            tt = min(tc + 1e-7, t_low)
            q = o + rad * (e1 * math.cos(tt) + e2 * math.sin(tt))
            tg = -e1 * math.sin(tt) + e2 * math.cos(tt)
            f = self.forces([s1, s2], q, ri, tg)
            if np.min(f) < 0:
                t_leave, f_leave = tc, f
                break
        keys, P, Q, S = self.gaps(ri, o, e1, e2, rad, rad + ri + float(self.r.max()), [s1, s2])
        k, t = _first_entry(P, Q, S, 0.0, t_leave, 1e-9 * ri)
        q = o + rad * (e1 * math.cos(t) + e2 * math.sin(t))
        if k is not None:
            if keys[k][0] == "f":
                return q, [], True
            return q, [s1, s2, keys[k]], False
        if t_leave < t_low:  # one support would pull: keep the one that pushes
            return q, [[s1, s2][int(np.argmax(f_leave))]], False
        return q, [s1, s2], True

    def settle(self, i) -> bool:
        """Deposit particle i; True when it found a stable place."""
        ri = float(self.r[i])
        p = self.x[i].copy()
        for a in range(self.dim - 1):
            p[a] = min(max(p[a], self.lo[a] + ri), self.hi[a] - ri)
        sup: list = []
        first = True
        for _ in range(MAX_MOVES):
            if not sup:
                p, hit = self.fall(p, ri, first)
                first = False
                if hit is None:
                    self.x[i] = p
                    return True
                sup = [hit]
                continue
            if len(sup) == 1:
                if sup[0][0] == "w":
                    sup = []
                    continue
                p, new, on_floor = self.roll_one(p, ri, sup[0])
                if on_floor:
                    self.x[i] = p
                    return True
                sup = [] if new is None else sup + [new]
                if len(sup) == 2 and self.dim == 3:
                    continue
            if self.dim == 3 and len(sup) == 2:
                p, sup, done = self.roll_two(p, ri, sup[0], sup[1])
                if done and not sup:
                    self.x[i] = p            # on the floor
                    return True
                if done:
                    f = self.forces(sup, p, ri)
                    if np.all(f >= -1e-9):
                        self.x[i] = p
                        return True
                    sup = [sup[int(np.argmax(f))]]
                continue
            if len(sup) >= self.dim:     # d supports: stable if they all push
                f = self.forces(sup, p, ri)
                if np.all(f >= -1e-9):
                    self.x[i] = p
                    return True
                del sup[int(np.argmin(f))]
        self.x[i] = p
        return False


def _roots(P: float, Q: float, S: float, hi: float) -> list[float]:
    """Angles t in (0, hi] where P cos t + Q sin t + S = 0."""
    amp = math.hypot(P, Q)
    if amp == 0 or abs(S) > amp:
        return []
    psi, base = math.atan2(Q, P), math.acos(-S / amp)
    out = []
    for t in (psi + base, psi - base):
        t %= 2 * math.pi
        if 0 < t <= hi:
            out.append(t)
    return out


def roll(x: np.ndarray, r: np.ndarray, lo, hi, floor: float = 0.0,
         seed: int = 0) -> tuple[np.ndarray, int]:
    """Sequential deposition with rolling (module docstring): every particle, lowest first,
    falls from its horizontal place and rolls over the particles already placed until it
    rests stably on the floor or on supports (particles, side walls) that hold its weight
    with compressive forces alone.

    Args: x (N, dim) start positions (m); r (N,) radii (m); lo, hi: the side walls along each
    horizontal axis (dim - 1 values each, m); floor: the bottom wall (m); seed: for the
    direction a particle balanced exactly on top of another rolls off.

    Returns (positions (N, dim) m, the number of particles left unsettled after
    :data:`MAX_MOVES` moves); no two particles overlap and none crosses a wall (to round-off).
    """
    x = np.array(x, np.float64)
    n = len(x)
    if n == 0:
        return x, 0
    r = np.asarray(r, np.float64)
    ro = _Roller(x, r, np.asarray(lo, np.float64), np.asarray(hi, np.float64), float(floor),
                 np.random.default_rng(seed))
    unsettled = 0
    for i in np.argsort(x[:, -1], kind="stable"):
        unsettled += not ro.settle(int(i))
        ro.place(int(i))
    return ro.x, unsettled
