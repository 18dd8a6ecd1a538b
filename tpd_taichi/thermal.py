"""Heat on a frozen contact network: explicit Euler, RKL2 super-time-stepping, implicit
backward Euler / Crank-Nicolson solved by matrix-free preconditioned conjugate gradients, and
an exponential integrator exact in time (shift-and-invert Krylov on a sparse factorisation).

A static bed's contacts are compiled once (compressed rows: per particle i its neighbours j
and conductances H_ij, plus its conductance H_iw to each wall). The temperatures then obey the
linear system (SI: T in K, C in J/K, H in W/K, t in s)

    C_i dT_i/dt = Q_i(T) = sum_j H_ij (T_j - T_i) + sum_w on_w H_iw (T_w - T_i),

i.e. C dT/dt = b - A T with A the network Laplacian plus the active wall conductances on its
diagonal: symmetric, positive semi-definite (definite as soon as one wall passes heat).

Integrators (``[[stages]] integrator``), all conserving sum C_i T_i against the wall heat:

* ``euler``: T += dt Q / C (the scheme of Vargas & McCarthy, AIChE J. 47(5):1052, 2001,
  doi:10.1002/aic.690470511). Stable and monotone for dt <= min_i C_i / sum_j H_ij (Gershgorin);
  first order.
* ``rkl2``: the second-order Runge-Kutta-Legendre super-time-stepping scheme of Meyer, Balsara
  & Aslam (J. Comput. Phys. 257:594, 2014, doi:10.1016/j.jcp.2013.08.021). s explicit stages
  per step are stable for dt <= dt_E (s^2 + s - 2) / 4, dt_E the Euler limit: the cost grows as
  sqrt(dt) instead of dt. Assumes a symmetric negative semi-definite operator (true here).
  Not strictly monotone: small overshoots are possible near sharp fronts.
* ``implicit_euler``: (C/dt + A) dT = Q(T): unconditionally stable, L-stable and monotone
  (C/dt + A is an M-matrix), first order.
* ``crank_nicolson``: (C/dt + A/2) dT = Q(T): unconditionally stable, second order, but not
  L-stable: modes much faster than the step ring (factor -> -1) instead of decaying, so start
  with small steps (the stage's step growth does that).

* ``exponential``: no time step: T(t) = T0 + t phi_1(-t C^-1 A) C^-1 Q(T0) at every output time
  by shift-and-invert Krylov on one sparse factorisation of C + gamma A
  (:class:`KrylovExponential`), exact in time up to the Krylov tolerance; unconditionally
  stable and monotone up to that tolerance. Host-side (NumPy/SciPy SuperLU).

The implicit systems are solved matrix-free by conjugate gradients with a Jacobi (diagonal)
preconditioner (Hestenes & Stiefel 1952; Saad, *Iterative Methods for Sparse Linear Systems*,
2003, ch. 9) to ``||r||_{D^-1} <= tol ||Q(T)||_{D^-1}``. The stored wall heat uses the same
time weighting, so the heat balance holds to the solver tolerance.

:func:`reference_solution` is an exact NumPy/SciPy solution by generalised eigen-decomposition
(A v = lambda C v) for small networks: the oracle of the tests and of ``bench/tradeoff.py``.
"""


import math

import numpy as np
import taichi as ti

from .models import HEAT_INTEGRATORS
from .transfer import bundles

INTEGRATORS = tuple(HEAT_INTEGRATORS)  # the rows of tpd_taichi.models.HEAT_INTEGRATORS
THETA = {w: r.theta for w, r in HEAT_INTEGRATORS.items() if r.theta is not None}
FROZEN_UNROLL = 16  # explicit passes per parallel launch (even)


def rkl2_stages(dt: float, dt_euler: float) -> int:
    """Fewest RKL2 stages s (>= 2) stable for the step dt (s): (s^2 + s - 2)/4 >= dt/dt_euler."""
    ratio = dt / dt_euler
    s = max(int(math.ceil(0.5 * (math.sqrt(9.0 + 16.0 * ratio) - 1.0))), 2)
    while (s * s + s - 2) / 4.0 < ratio * (1.0 - 1e-12):
        s += 1
    return s


@ti.func
def _rkl2_b(j):
    """Meyer et al. (2014) Eq. 16: b_j = (j^2 + j - 2) / (2 j (j + 1)), b_0 = b_1 = 1/3."""
    b = 1.0 / 3.0
    if j >= 2:
        b = (j * j + j - 2.0) / (2.0 * j * (j + 1.0))
    return b


@ti.data_oriented
class FrozenNetwork:
    """The compiled network of one engine and its integrators (fields allocated here).

    One network serves an engine's successive freezes (:meth:`load`) while their pairs fit
    its fields: the fields are sized to the engine's capacity and to a bucket of pairs, the
    counts are run-time values, so a new network of the same engine reuses the compiled
    kernels.

    Args:
        engine: the :class:`~tpd_taichi.engine.Engine` (its T, inv_C, wall fields and live
            particle count are used).
        nnz_rows: pair slots (directed pairs) the network can hold.
        parallel: one parallel launch per pass (large beds, GPUs) instead of serial loops.
    """

    def __init__(self, engine, nnz_rows: int, parallel: bool):
        rows = engine.cap
        self.e = engine
        self.n = engine.n
        self.nnz_rows = int(nnz_rows)
        # CSR rows (rows + 1 offsets), neighbour index, conductance H_ij (W/K), and the (rows,
        # 2 dim) wall conductances (W/K)
        self.off = ti.field(ti.i32, rows + 1)
        self.fj = ti.field(ti.i32, self.nnz_rows)
        self.fH = ti.field(ti.f64, self.nnz_rows)
        self.wH = ti.field(ti.f64, (rows, engine.nw))
        self.parallel = parallel
        self.T2 = ti.field(ti.f64, rows)          # explicit ping-pong buffer (K)
        self.Hsum = ti.field(ti.f64, rows)        # sum_j H_ij (W/K)
        self.wall_Hsum = ti.field(ti.f64, rows)   # sum of the active walls' H_iw (W/K)
        self.nw = engine.nw                    # walls (2 dim)
        self.qw = ti.field(ti.f64, self.nw)    # scratch: wall heat flows (W)
        # RKL2: ring of three stage vectors, Euler slope of Y_0, wall energies of the stages
        self._rk = None
        # CG: increment x, residual r, preconditioned residual z (A p within an iteration),
        # direction p, C/dt, Jacobi diagonal D
        self._cg = None
        self.sc = ti.field(ti.f64, 2)          # CG scalars: r.z now, r.z at the start
        # explicit Euler's per-pass maximum-principle check (bounds in K, first violation)
        self.bounds = ti.field(ti.f64, 2)
        self.passes = ti.field(ti.i64, ())     # explicit passes done
        self.viol = ti.field(ti.i32, ())       # violations seen
        self.viol_at = ti.field(ti.i64, 2)     # (pass, particle) of the first one
        self.viol_T = ti.field(ti.f64, ())     # its temperature (K)
        io = bundles(dict(csr=dict(off=self.off, j=self.fj, H=self.fH, wall_H=self.wH),
                          counters=dict(bounds=self.bounds, passes=self.passes, viol=self.viol,
                                        viol_at=self.viol_at, viol_T=self.viol_T),
                          walls=dict(wall_Hsum=self.wall_Hsum)))
        self._csr, self._counters, self._walls = io["csr"], io["counters"], io["walls"]

    def load(self, off, j, H, wall_H, parallel: bool) -> None:
        """Take the network of the engine's current bed: CSR offsets (n + 1), neighbours j and
        conductances H (W/K) (at most nnz_rows), wall conductances (n, 2 dim) (W/K); the
        counters, bounds and wall sums start afresh."""
        n, rows = self.e.n, self.e.cap
        if len(j) > self.nnz_rows:
            raise ValueError(f"network sized for {self.nnz_rows} pairs, got {len(j)}")
        self.n = n
        self.parallel = parallel
        self.wall_H = np.asarray(wall_H, np.float64)  # host copy (n, 2 dim)
        offs = np.full(rows + 1, off[-1] if len(off) else 0, np.int32)
        offs[:len(off)] = off
        jj = np.zeros(self.nnz_rows, np.int32)
        jj[:len(j)] = j
        hh = np.zeros(self.nnz_rows)
        hh[:len(H)] = H
        wh = np.zeros((rows, self.nw))
        wh[:n] = self.wall_H
        self._csr.push(dict(off=offs, j=jj, H=hh, wall_H=wh))
        self._counters.push(dict(bounds=np.array([-np.inf, np.inf]), passes=0, viol=0,
                                 viol_at=0, viol_T=0.0))
        self._row_sums()

    @ti.kernel
    def _row_sums(self):
        for i in range(self.e.nlive[None]):
            s = 0.0
            for c in range(self.off[i], self.off[i + 1]):
                s += self.fH[c]
            self.Hsum[i] = s

    def set_bounds(self, lo: float, hi: float) -> None:
        """Temperatures (K) outside [lo, hi] after an explicit pass are flagged (read with
        :meth:`violation`): forward Euler is monotone below its limit, so leaving the bounds
        set by the initial and wall temperatures means the step is too large."""
        self._counters.push(dict(bounds=np.array([lo, hi], np.float64)))

    def passes_done(self) -> int:
        """Explicit passes done on this network since it was loaded."""
        return int(self._counters.pull()["passes"])

    def violation(self):
        """(pass number from 1, particle, T in K) of the first bound violation, or None."""
        c = self._counters.pull()
        if c["viol"] == 0:
            return None
        return int(c["viol_at"][0]), int(c["viol_at"][1]), float(c["viol_T"])

    def set_wall_heating(self, active) -> None:
        wH = self.wall_H
        sums = np.zeros(self.e.cap)
        sums[:len(wH)] = (wH * np.asarray(active, bool)[None, :]).sum(axis=1)
        self._walls.push(dict(wall_Hsum=sums))

    # -------------------------------------------------------------- shared pieces
    @ti.func
    def _clear_qw(self):
        for w in ti.static(range(self.nw)):
            self.qw[w] = 0.0

    @ti.func
    def _q(self, src: ti.template(), i):
        """Heat flow into particle i (W) for temperatures src; adds the wall flows to qw."""
        Ti = src[i]
        q = 0.0
        for c in range(self.off[i], self.off[i + 1]):
            q += self.fH[c] * (src[self.fj[c]] - Ti)
        return q + self._wall_q(i, Ti)

    @ti.func
    def _wall_q(self, i, Ti):
        """Heat flow (W) from the active walls into particle i at temperature Ti (K); adds
        each wall's part to qw."""
        q = 0.0
        if self.wall_Hsum[i] > 0.0:  # few particles touch an active wall
            for w in ti.static(range(self.nw)):
                if self.e.wall_on[w] and self.wH[i, w] > 0.0:
                    qq = self.wH[i, w] * (self.e.wall_T[w] - Ti)
                    q += qq
                    ti.atomic_add(self.qw[w], qq)
        return q

    # -------------------------------------------------------------- explicit Euler
    @ti.func
    def _euler_pass(self, src: ti.template(), dst: ti.template(), dt):
        self._clear_qw()
        self.passes[None] += 1
        for i in range(self.e.nlive[None]):
            v = src[i] + dt * self._q(src, i) * self.e.inv_C[i]
            dst[i] = v
            if not (self.bounds[0] <= v <= self.bounds[1]):  # also true for NaN
                if ti.atomic_add(self.viol[None], 1) == 0:
                    self.viol_at[0] = self.passes[None]
                    self.viol_at[1] = i
                    self.viol_T[None] = v
        for w in ti.static(range(self.nw)):
            self.e.wall_energy[w] += dt * self.qw[w]

    @ti.kernel
    def _euler_serial(self, dt: ti.f64, nsteps: ti.i32):
        # small beds: every pass in one launch, pairs ping-ponging through T2, an odd last
        # pass into T2 and copied back (as _euler_one: one kernel less to load at start-up)
        k = 0
        while k + 2 <= nsteps:
            self._euler_pass(self.e.T, self.T2, dt)
            self._euler_pass(self.T2, self.e.T, dt)
            k += 2
        if k < nsteps:
            self._euler_pass(self.e.T, self.T2, dt)
            for i in range(self.e.nlive[None]):
                self.e.T[i] = self.T2[i]

    @ti.kernel
    def _euler_parallel(self, dt: ti.f64):
        for _ in ti.static(range(FROZEN_UNROLL // 2)):  # one launch, many parallel passes
            self._euler_pass(self.e.T, self.T2, dt)
            self._euler_pass(self.T2, self.e.T, dt)

    @ti.kernel
    def _euler_pair(self, dt: ti.f64):
        self._euler_pass(self.e.T, self.T2, dt)
        self._euler_pass(self.T2, self.e.T, dt)

    @ti.kernel
    def _euler_one(self, dt: ti.f64):
        self._euler_pass(self.e.T, self.T2, dt)
        for i in range(self.e.nlive[None]):
            self.e.T[i] = self.T2[i]

    def euler(self, dt: float, nsteps: int) -> None:
        """nsteps explicit Euler steps of dt (s)."""
        if not self.parallel:
            self._euler_serial(dt, nsteps)
            return
        k = 0
        while nsteps - k >= FROZEN_UNROLL:
            self._euler_parallel(dt)
            k += FROZEN_UNROLL
        while nsteps - k >= 2:
            self._euler_pair(dt)
            k += 2
        if k < nsteps:
            self._euler_one(dt)

    # -------------------------------------------------------------- RKL2
    @ti.func
    def _rkl2_first(self, dt, s):
        """Y_0 = T (also copied to ring slot 0), F_0 = Q(Y_0)/C, Y_1 = Y_0 + mu~_1 dt F_0."""
        R0, R1, R2, F0, E = ti.static(self._rk)
        w1 = 4.0 / (s * s + s - 2.0)
        mt1 = _rkl2_b(1) * w1
        self._clear_qw()
        for i in range(self.e.nlive[None]):
            f = self._q(self.e.T, i) * self.e.inv_C[i]
            F0[i] = f
            R0[i] = self.e.T[i]
            R1[i] = self.e.T[i] + mt1 * dt * f
        for w in ti.static(range(self.nw)):
            E[4, w] = self.qw[w]          # wall flow at Y_0 (W)
            E[0, w] = 0.0                 # wall energy gained by Y_0 (J)
            E[1, w] = mt1 * dt * self.qw[w]

    @ti.func
    def _rkl2_stage(self, dst: ti.template(), y1: ti.template(), y2: ti.template(), dt, s, j):
        """Meyer et al. (2014) Eq. 17: Y_j = mu Y_{j-1} + nu Y_{j-2} + (1-mu-nu) Y_0
        + mu~ dt L(Y_{j-1}) + gamma~ dt L(Y_0); dst, y1, y2 are the ring slots of j, j-1, j-2."""
        F0, E = ti.static(self._rk[3], self._rk[4])
        w1 = 4.0 / (s * s + s - 2.0)
        bj, bj1, bj2 = _rkl2_b(j), _rkl2_b(j - 1), _rkl2_b(j - 2)
        mu = (2.0 * j - 1.0) / j * bj / bj1
        nu = -(j - 1.0) / j * bj / bj2
        mt = mu * w1
        gt = -(1.0 - bj1) * mt
        self._clear_qw()
        for i in range(self.e.nlive[None]):
            q = self._q(y1, i)
            dst[i] = mu * y1[i] + nu * y2[i] + (1.0 - mu - nu) * self.e.T[i] + \
                mt * dt * q * self.e.inv_C[i] + gt * dt * F0[i]
        a, b1, b2 = j % 3, (j - 1) % 3, (j - 2) % 3
        for w in ti.static(range(self.nw)):  # the same recurrence for the wall heat (J)
            E[a, w] = mu * E[b1, w] + nu * E[b2, w] + mt * dt * self.qw[w] + gt * dt * E[4, w]

    @ti.func
    def _rkl2_last(self, src: ti.template(), s):
        E = ti.static(self._rk[4])
        for i in range(self.e.nlive[None]):
            self.e.T[i] = src[i]
        for w in ti.static(range(self.nw)):
            self.e.wall_energy[w] += E[s % 3, w]

    @ti.kernel
    def _rkl2_serial(self, dt: ti.f64, s: ti.i32):
        R0, R1, R2 = ti.static(self._rk[0], self._rk[1], self._rk[2])
        self._rkl2_first(dt, s)
        j = 2
        while j <= s:  # ring slot of stage j is j % 3
            self._rkl2_stage(R2, R1, R0, dt, s, j)
            if j + 1 <= s:
                self._rkl2_stage(R0, R2, R1, dt, s, j + 1)
            if j + 2 <= s:
                self._rkl2_stage(R1, R0, R2, dt, s, j + 2)
            j += 3
        if s % 3 == 0:
            self._rkl2_last(R0, s)
        elif s % 3 == 1:
            self._rkl2_last(R1, s)
        else:
            self._rkl2_last(R2, s)

    @ti.kernel
    def _rkl2_first_k(self, dt: ti.f64, s: ti.i32):
        self._rkl2_first(dt, s)

    @ti.kernel
    def _rkl2_stage_k(self, dst: ti.template(), y1: ti.template(), y2: ti.template(),
                      dt: ti.f64, s: ti.i32, j: ti.i32):
        self._rkl2_stage(dst, y1, y2, dt, s, j)

    @ti.kernel
    def _rkl2_last_k(self, src: ti.template(), s: ti.i32):
        self._rkl2_last(src, s)

    def rkl2(self, dt: float, s: int) -> None:
        """One RKL2 step of dt (s) with s >= 2 stages (stable when s >= rkl2_stages(dt, limit))."""
        if self._rk is None:
            self._rk = tuple(ti.field(ti.f64, self.e.cap) for _ in range(4)) + \
                (ti.field(ti.f64, (5, self.nw)),)
        if not self.parallel:
            self._rkl2_serial(dt, s)
            return
        ring = self._rk[:3]
        self._rkl2_first_k(dt, s)
        for j in range(2, s + 1):
            self._rkl2_stage_k(ring[j % 3], ring[(j - 1) % 3], ring[(j - 2) % 3], dt, s, j)
        self._rkl2_last_k(ring[s % 3], s)

    # -------------------------------------------------------------- implicit (theta) + PCG
    @ti.func
    def _apply(self, src: ti.template(), dst: ti.template(), i, cdt, theta):
        """dst_i = (C_i/dt + theta A) src at row i (W/K * K = W)."""
        s = src[i]
        acc = (cdt[i] + theta * (self.Hsum[i] + self.wall_Hsum[i])) * s
        for c in range(self.off[i], self.off[i + 1]):
            acc -= theta * self.fH[c] * src[self.fj[c]]
        dst[i] = acc

    @ti.func
    def _cg_setup(self, dt, theta):
        """x = 0, r = Q(T), z = r/D, p = z; sc[0] = sc[1] = r.z."""
        x, r, z, p, cdt, D = ti.static(self._cg)
        rz = 0.0
        for i in range(self.e.nlive[None]):
            ci = 1.0 / (self.e.inv_C[i] * dt)
            cdt[i] = ci
            D[i] = ci + theta * (self.Hsum[i] + self.wall_Hsum[i])
            q = self._q(self.e.T, i)
            r[i] = q
            x[i] = 0.0
            zi = q / D[i]
            z[i] = zi
            p[i] = zi
            rz += q * zi
        self.sc[0] = rz
        self.sc[1] = rz

    @ti.func
    def _cg_iteration(self, theta):
        """One PCG iteration; sc[0] becomes the new r.z."""
        x, r, z, p, cdt, D = ti.static(self._cg)
        pap = 0.0
        for i in range(self.e.nlive[None]):
            self._apply(p, z, i, cdt, theta)  # z holds (C/dt + theta A) p for this pass
            pap += p[i] * z[i]
        alpha = self.sc[0] / pap if pap > 0.0 else 0.0
        rz = 0.0
        for i in range(self.e.nlive[None]):
            x[i] += alpha * p[i]
            ri = r[i] - alpha * z[i]
            r[i] = ri
            zi = ri / D[i]
            z[i] = zi
            rz += ri * zi
        beta = rz / self.sc[0] if self.sc[0] > 0.0 else 0.0
        for i in range(self.e.nlive[None]):
            p[i] = z[i] + beta * p[i]
        self.sc[0] = rz

    @ti.func
    def _cg_finish(self, dt, theta):
        """Wall heat with the scheme's time weighting, then T += x."""
        x = ti.static(self._cg[0])
        self._clear_qw()
        for i in range(self.e.nlive[None]):
            self._wall_q(i, self.e.T[i] + theta * x[i])
            self.e.T[i] += x[i]
        for w in ti.static(range(self.nw)):
            self.e.wall_energy[w] += dt * self.qw[w]

    @ti.kernel
    def _theta_serial(self, dt: ti.f64, theta: ti.f64, tol2: ti.f64, maxit: ti.i32) -> ti.i32:
        self._cg_setup(dt, theta)
        k = 0
        while k < maxit and self.sc[0] > tol2 * self.sc[1]:
            self._cg_iteration(theta)
            k += 1
        self._cg_finish(dt, theta)
        out = k  # the iterations, or -1 - k when CG stopped unconverged (a NaN residual
        if not self.sc[0] <= tol2 * self.sc[1]:  # too): one launch returns both
            out = -1 - k
        return out

    @ti.kernel
    def _cg_setup_k(self, dt: ti.f64, theta: ti.f64) -> ti.f64:
        self._cg_setup(dt, theta)
        return self.sc[0]

    @ti.kernel
    def _cg_iteration_k(self, theta: ti.f64) -> ti.f64:
        self._cg_iteration(theta)
        return self.sc[0]

    @ti.kernel
    def _cg_finish_k(self, dt: ti.f64, theta: ti.f64):
        self._cg_finish(dt, theta)

    def theta_step(self, dt: float, theta: float, tol: float, maxit: int) -> tuple[int, bool]:
        """One implicit step of dt (s): theta = 1 backward Euler, 1/2 Crank-Nicolson.

        Returns (CG iterations, converged). The step is applied even when CG hit maxit.
        """
        if self._cg is None:
            self._cg = tuple(ti.field(ti.f64, self.e.cap) for _ in range(6))
        tol2 = tol * tol
        if not self.parallel:
            k = int(self._theta_serial(dt, theta, tol2, maxit))
            return (k, True) if k >= 0 else (-1 - k, False)
        rz = rz0 = self._cg_setup_k(dt, theta)
        k = 0
        while k < maxit and rz > tol2 * rz0:
            rz = self._cg_iteration_k(theta)
            k += 1
        self._cg_finish_k(dt, theta)
        return k, rz <= tol2 * rz0

    # -------------------------------------------------------------- output helpers
    def wall_flow(self) -> np.ndarray:
        """Instantaneous heat flow (W) from each wall into the bed for the current T."""
        T = self.e.pull("heat")["T"]
        w = self.e.pull("walls")
        on = w["wall_on"].astype(bool)
        q = (self.wall_H * (w["wall_T"][None, :] - T[:, None])).sum(axis=0)
        return np.where(on, q, 0.0)


# ------------------------------------------------------------------------------ reference
def network_matrices(net: dict, heat_capacity, wall_active, wall_T):
    """Dense (A, C, b) of C dT/dt = b - A T for a frozen network dict (offsets, j, H, wall_H),
    heat capacities C (J/K), the walls' active flags and temperatures (K). Small beds only."""
    off, j, H, wH = net["offsets"], net["j"], net["H"], net["wall_H"]
    n = len(off) - 1
    rows = np.repeat(np.arange(n), np.diff(off))
    A = np.zeros((n, n))
    np.add.at(A, (rows, j), -H)
    act = np.asarray(wall_active, bool)
    A[np.diag_indices(n)] += np.bincount(rows, weights=H, minlength=n) + wH[:, act].sum(axis=1)
    b = (wH[:, act] * np.asarray(wall_T, float)[act][None, :]).sum(axis=1)
    return A, np.diag(np.asarray(heat_capacity, float)), b


def reference_solution(net: dict, heat_capacity, T0, wall_active, wall_T, times):
    """Exact temperatures (K) at each time (s) of C dT/dt = b - A T, T(0) = T0, for constant
    wall temperatures, by the generalised eigen-decomposition A V = C V Lambda (V^T C V = I):
    modal amplitudes y_k(t) = y_ss,k + (y_k(0) - y_ss,k) exp(-lambda_k t), y = V^T C T.

    Returns an array (len(times), N). O(N^3): for tests and small benches (N up to a few 1000).
    """
    from scipy.linalg import eigh

    A, C, b = network_matrices(net, heat_capacity, wall_active, wall_T)
    lam, V = eigh(A, C)
    y0 = V.T @ (C @ np.asarray(T0, float))
    g = V.T @ b
    out = []
    for t in np.atleast_1d(times):
        y = np.empty_like(y0)
        pos = lam > 1e-12 * max(lam.max(), 1e-300)
        yss = g[pos] / lam[pos]
        y[pos] = yss + (y0[pos] - yss) * np.exp(-lam[pos] * t)
        y[~pos] = y0[~pos] + g[~pos] * t  # zero modes (insulated bed): linear drift
        out.append(V @ y)
    return np.array(out)


DENSE_MODES_MAX = 1000  # slowest_mode_time: beds up to this size by dense NumPy, no SciPy


def slowest_mode_time(net: dict, heat_capacity, wall_active) -> float:
    """1/lambda_min (s) of A v = lambda C v over the particles connected to an active wall:
    the decay time of the slowest thermal mode (inf when no active wall touches the bed).
    Particles without a path to a wall (rattlers) never change temperature and are left out.

    Beds of up to DENSE_MODES_MAX particles: dense symmetric eigenvalues in NumPy (at 1000
    about 0.06 s on a 2-core machine, less than importing SciPy's sparse modules, 0.2-0.25 s,
    which a short run would otherwise pay for this diagnostic alone); larger ones: sparse
    shift-invert Lanczos (SciPy), so that it works for 20k beds."""
    off, j, H, wH = net["offsets"], net["j"], net["H"], net["wall_H"]
    n = len(off) - 1
    act = np.asarray(wall_active, bool)
    wsum = wH[:, act].sum(axis=1)
    if n == 0 or wsum.sum() <= 0:
        return math.inf
    rows = np.repeat(np.arange(n), np.diff(off))
    if n <= DENSE_MODES_MAX:
        lam = _slowest_rate_dense(n, rows, j, H, wsum, heat_capacity)
    else:
        lam = _slowest_rate_sparse(n, rows, j, H, wsum, heat_capacity)
    return 1.0 / lam if lam > 0 else math.inf


def _slowest_rate_dense(n, rows, j, H, wsum, heat_capacity) -> float:
    """lambda_min of :func:`slowest_mode_time` by NumPy alone: the particles reached from an
    active wall through stored contacts (either direction, as an undirected graph), then
    every eigenvalue of the symmetric C^-1/2 A C^-1/2 on them."""
    L = np.zeros((n, n))
    np.add.at(L, (rows, j), H)
    adj = np.zeros((n, n), bool)
    adj[rows, j] = True
    adj |= adj.T
    keep = wsum > 0
    front = keep.copy()
    while front.any():  # breadth-first: one layer of neighbours per pass
        front = adj[front].any(axis=0) & ~keep
        keep |= front
    A = np.diag(L.sum(axis=1) + wsum) - L
    A = A[np.ix_(keep, keep)]
    ci = 1.0 / np.sqrt(np.asarray(heat_capacity, float)[keep])
    return float(np.linalg.eigvalsh(ci[:, None] * A * ci[None, :]).min())


def _slowest_rate_sparse(n, rows, j, H, wsum, heat_capacity) -> float:
    """lambda_min of :func:`slowest_mode_time` for large beds: connected components and
    shift-invert Lanczos at 0 (SciPy)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components
    from scipy.sparse.linalg import LinearOperator, eigsh, splu

    L = sp.csr_matrix((H, (rows, j)), shape=(n, n))
    _, comp = connected_components(L, directed=False)
    keep = np.isin(comp, np.unique(comp[wsum > 0]))
    diag = np.asarray(L.sum(axis=1)).ravel() + wsum
    A = (sp.diags(diag) - L)[keep][:, keep]
    ci = 1.0 / np.sqrt(np.asarray(heat_capacity, float)[keep])
    # symmetric C^-1/2 A C^-1/2, definite on `keep`; shift-invert at 0 with an SPD-friendly
    # factorisation (minimum degree on A + A^T, no pivoting: half the fill of eigsh's own
    # COLAMD LU, about 0.1 s less at 20k)
    M = (sp.diags(ci) @ A @ sp.diags(ci)).tocsc()
    if M.shape[0] < 200:  # few connected to a wall: Lanczos needs more than k + 1 rows
        return float(np.linalg.eigvalsh(M.toarray()).min())
    lu = splu(M, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
              options=dict(SymmetricMode=True))
    op = LinearOperator(M.shape, matvec=lu.solve, dtype=float)
    return float(eigsh(M, k=1, sigma=0.0, which="LM", OPinv=op,
                       return_eigenvectors=False)[0])


# ------------------------------------------------------------------------------ exponential
KRYLOV_SHIFT = 0.4     # shift gamma of (C + gamma A) / the first output time of a window
KRYLOV_SPAN = 20.0     # a window serves output times up to this multiple of its first one
KRYLOV_MAX = 80        # largest Krylov dimension of one window (it is then cut short)


def phi_integrals(lam, t: float):
    """(g1, g2) for decay rates lam (1/s, >= 0) and a time t (s):

        g1 = int_0^t exp(-lam s) ds  = (1 - exp(-lam t)) / lam  = t phi_1(-lam t)   (s)
        g2 = int_0^t g1(s) ds        = (t - g1) / lam           = t^2 phi_2(-lam t) (s^2)

    with the phi functions of exponential integrators (Hochbruck & Ostermann, Acta Numer.
    19:209, 2010, doi:10.1017/S0962492910000048, Eq. 2.10). Finite at lam = 0 (g1 = t,
    g2 = t^2/2): a mode that does not decay (an insulated cluster) drifts linearly."""
    lam = np.asarray(lam, float)
    z = lam * t
    small = z < 1e-3
    safe = np.where(small, 1.0, lam)
    g1 = np.where(small, t * (1.0 - z / 2.0 + z * z / 6.0 - z ** 3 / 24.0),
                  -np.expm1(-z) / safe)
    g2 = np.where(small, t * t * (0.5 - z / 6.0 + z * z / 24.0 - z ** 3 / 120.0),
                  (t - g1) / safe)
    return g1, g2


class KrylovWindow:
    """The solution of one window of :class:`KrylovExponential` at its output times."""

    def __init__(self, T0, s, V, coef1, coef2, times, qw0, wH_act, act, dim, estimate):
        self.T0, self._s, self._V = T0, s, V
        self._c1, self._c2 = coef1, coef2
        self.times = times            # output times served, relative to the window start (s)
        self._qw0, self._wH, self._act = qw0, wH_act, act
        self.dimension = dim          # Krylov dimension used (= sparse solves)
        self.estimate = estimate      # the error estimate reached (relative)

    def state(self, k: int):
        """(T in K, wall energies in J gained since the window start) at output time k."""
        T = self.T0 + np.einsum("ij,i->j", self._V, self._c1[k]) / self._s
        E = np.zeros(len(self._act))
        iT = np.einsum("ij,i->j", self._V, self._c2[k]) / self._s   # int_0^t (T - T0) dt, K s
        E[self._act] = self.times[k] * self._qw0 - np.einsum("i,ij->j", iT, self._wH)
        return T, E


class KrylovExponential:
    """Heat on a frozen network, exact in time: shift-and-invert Lanczos for the matrix
    exponential, one sparse factorisation reused by every window.

    For constant wall temperatures C dT/dt = b - A T (SI: T in K, C in J/K, A in W/K) has the
    solution T(t) = T0 + t phi_1(-t M) C^-1 Q(T0), M = C^-1 A, Q(T0) = b - A T0 (W): no time
    step, no stability limit, exact at every output time up to the Krylov error. In the
    symmetric variables y = C^(1/2) T the operator K = C^(-1/2) A C^(-1/2) is symmetric positive
    (semi-)definite, and functions of it are approximated in the Krylov space of the shifted
    inverse Z = (I + gamma K)^-1 = C^(1/2) (C + gamma A)^-1 C^(1/2) started from
    w = C^(-1/2) Q(T0): Lanczos gives Z V_m = V_m T_m + ..., and f(K) w ~ |w| V_m f(K_m) e_1
    with K_m = (T_m^-1 - I) / gamma (the rational "RD" Krylov method of Moret & Novati, BIT
    44:595, 2004, doi:10.1023/B:BITN.0000046805.27551.3b, and van den Eshof & Hochbruck, SIAM
    J. Sci. Comput. 27:1438, 2006, doi:10.1137/040605461). Its convergence does not depend on
    the stiffness (the largest conductance over the smallest capacity): about 20-30 dimensions
    for 1e-8 on beds of 10^3 to 10^4 particles with gamma = 0.4 of the first output time.

    Each application of Z is one solve with the sparse factorisation of C + gamma A (SPD; a
    SuperLU LU with a minimum-degree ordering on A + A^T and no pivoting, computed once per
    shift and set of active walls and kept). The wall heat uses g_2 = t^2 phi_2(-t M), so that
    int_0^t T dt comes from the same space: E_w(t) = sum_i H_iw (T_w t - int_0^t T_i dt); the
    balance sum C_i (T_i(t) - T_i(0)) = sum_w E_w(t) then holds to the Krylov tolerance.

    The long vectors are combined with ``np.einsum`` (single-threaded loops, deterministic),
    not BLAS: a threaded BLAS on a shared machine made these small products 10-50x slower.

    Stopping: the change of the coefficients of T(t) - T0 and of int (T - T0) between two
    successive dimensions, relative to their size (the C-weighted 2-norm), below ``tol`` at
    every output time twice in a row (the estimate of Saad, SIAM J. Numer. Anal. 29:209, 1992,
    doi:10.1137/0729014). Full reorthogonalisation. Assumptions: a frozen network, constant wall
    temperatures and active walls over a window, C_i > 0.
    """

    def __init__(self, net: dict, heat_capacity):
        import scipy.sparse as sp

        off, j, H = net["offsets"], net["j"], net["H"]
        n = len(off) - 1
        rows = np.repeat(np.arange(n), np.diff(off))
        self.n = n
        self._rows, self._j, self._H = rows, np.asarray(j), np.asarray(H, float)
        self.L = sp.csr_matrix((np.asarray(H, float), (rows, j)), shape=(n, n))
        self.Hsum = np.bincount(rows, weights=H, minlength=n).astype(float)
        self.wH = np.asarray(net["wall_H"], float)
        self.C = np.asarray(heat_capacity, float)
        self.s = np.sqrt(self.C)
        self._lu: dict = {}
        self.factorizations = 0
        self.factor_time = 0.0     # s of wall time spent factorising
        self.solves = 0

    def _matrix(self, act):
        import scipy.sparse as sp

        return (sp.diags(self.Hsum + self.wH[:, act].sum(axis=1)) - self.L).tocsr()

    def _factor(self, A, gamma: float, act):
        """The kept factorisation of C + gamma A (a SuperLU object)."""
        import time

        import scipy.sparse as sp
        from scipy.sparse.linalg import splu

        key = (float(gamma), tuple(bool(a) for a in act))
        if key not in self._lu:
            t0 = time.perf_counter()
            P = (sp.diags(self.C) + gamma * A).tocsc()
            self._lu.clear()  # one at a time: the windows of a stage share their shift
            self._lu[key] = splu(P, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                 options=dict(SymmetricMode=True))
            self.factorizations += 1
            self.factor_time += time.perf_counter() - t0
        return self._lu[key]

    def window(self, T0, active, wall_T, times, tol: float, max_dim: int = KRYLOV_MAX,
               shift: float | None = None) -> KrylovWindow:
        """Build the Krylov space from the state T0 (K) for the walls ``active`` at ``wall_T``
        (K) and solve at ``times`` (s after T0, increasing, > 0). The returned window serves
        the longest prefix of ``times`` that converged to ``tol`` (at least the first output
        time, unless even that failed: then ``window.times`` is empty)."""
        from scipy.linalg import eigh_tridiagonal

        times = np.asarray(times, float)
        act = np.asarray(active, bool)
        T0 = np.asarray(T0, float).copy()
        A = self._matrix(act)
        wH_act = self.wH[:, act]
        Tw = np.asarray(wall_T, float)[act]
        qwi = wH_act * (Tw[None, :] - T0[:, None])       # wall flows into each particle, W
        qw0 = qwi.sum(axis=0)                            # per wall at T0, W
        q0 = np.bincount(self._rows, weights=self._H * (T0[self._j] - T0[self._rows]),
                         minlength=self.n) + qwi.sum(axis=1)    # Q(T0), W: 0 when uniform
        w = q0 / self.s
        beta0 = math.sqrt(float(np.einsum("i,i", w, w)))
        nt = len(times)
        if beta0 == 0.0 or not math.isfinite(beta0):   # at rest (or broken): nothing to build
            z = np.zeros((nt, 1))
            return KrylovWindow(T0, self.s, np.zeros((1, self.n)), z, z, times, qw0, wH_act,
                                act, 0, 0.0 if beta0 == 0.0 else math.inf)
        gamma = shift if shift is not None else KRYLOV_SHIFT * float(times[0])
        lu = self._factor(A, gamma, act)
        s = self.s
        V = np.empty((min(max_dim, 32) + 1, self.n))
        V[0] = w / beta0
        alpha, beta = [], []
        prev = None
        hits = np.zeros(nt, int)     # consecutive dimensions below tol, per output time
        est = np.full(nt, math.inf)
        c1 = c2 = np.zeros((nt, 1))
        m = 0
        while m < max_dim:
            u = s * lu.solve(s * V[m])
            self.solves += 1
            a = float(np.einsum("i,i", V[m], u))
            u -= a * V[m]
            if m:
                u -= beta[-1] * V[m - 1]
            for _ in range(2):   # full reorthogonalisation (classical Gram-Schmidt, twice)
                u -= np.einsum("ij,i->j", V[:m + 1], np.einsum("ij,j->i", V[:m + 1], u))
            b = math.sqrt(float(np.einsum("i,i", u, u)))
            alpha.append(a)
            beta.append(b)
            m += 1
            th, Q = eigh_tridiagonal(np.array(alpha), np.array(beta[:-1])) if m > 1 else \
                (np.array(alpha), np.ones((1, 1)))
            th = np.clip(th, 1e-300, 1.0)   # Z's spectrum is in (0, 1]
            lam = (1.0 / th - 1.0) / gamma  # Ritz decay rates (1/s)
            q = beta0 * Q[0]
            c1 = np.empty((nt, m))
            c2 = np.empty((nt, m))
            for k, t in enumerate(times):
                g1, g2 = phi_integrals(lam, float(t))
                c1[k] = Q @ (g1 * q)
                c2[k] = Q @ (g2 * q)
            invariant = b <= 1e-12 * max(abs(a), beta[-2] if m > 1 else 0.0, 1e-300)
            if prev is not None:
                p1, p2 = prev
                d1 = np.linalg.norm(c1[:, :m - 1] - p1, axis=1) + np.abs(c1[:, -1])
                d2 = np.linalg.norm(c2[:, :m - 1] - p2, axis=1) + np.abs(c2[:, -1])
                n1 = np.linalg.norm(c1, axis=1)
                n2 = np.linalg.norm(c2, axis=1)
                est = np.maximum(d1 / np.where(n1 > 0, n1, 1.0), d2 / np.where(n2 > 0, n2, 1.0))
                hits = np.where(est <= tol, hits + 1, 0)
            if invariant:  # the space is invariant: the projection is exact
                hits[:] = 2
                est[:] = 0.0
            if np.all(hits >= 2):
                break
            prev = (c1, c2)
            if m + 1 > V.shape[0]:
                V = np.concatenate([V, np.empty((min(V.shape[0], max_dim + 1 - V.shape[0]),
                                                 self.n))])
            V[m] = u / b
        ok = hits >= 2
        k = nt if ok.all() else int(np.argmin(ok))   # the converged prefix
        return KrylovWindow(T0, s, V[:m], c1[:k], c2[:k], times[:k], qw0, wH_act, act, m,
                            float(est[:k].max()) if k else float(est[0]))
