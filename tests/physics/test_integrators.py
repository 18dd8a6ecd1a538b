"""Frozen-network heat integrators against the exact eigen-decomposition solution.

The bed is a compressed hex lattice with 1 % radius scatter, so its contact conductances
differ from pair to pair by a factor of about 3 (overlaps 0.004 r to 0.044 r), every
neighbour pair touches and every bottom particle touches the hot wall. The oracle, :func:`tpd_taichi.thermal.reference_solution`, solves C dT/dt = b - A T
exactly by A V = C V Lambda with SciPy; it shares no code with the Taichi integrators.
Errors are in units of the wall step (50 K).
"""

import math

import numpy as np
import pytest

from conftest import R0, particle_scene, rkl2_steps, simulation
from tpd_taichi.scene import SceneError
from tpd_taichi.simulation import SimulationError
from tpd_taichi.thermal import reference_solution, rkl2_stages

NX, NY = 8, 6
T0, TW = 300.0, 350.0
DUR = 500.0    # s, about the slowest mode's decay time of this bed (430 s)


def _lattice(scale):
    rng = np.random.default_rng(7)
    r = R0 * (1 + 0.01 * rng.uniform(-1, 1, NX * NY))
    s = 2 * R0 * scale
    x = np.array([[2 * R0 + (q % NX) * s + (q // NX % 2) * s / 2,
                   R0 * scale + (q // NX) * s * math.sqrt(3) / 2] for q in range(NX * NY)])
    return x, r


def _sim(tmp_path, stage, parallel=False, **over):
    x_free, r = _lattice(1.05)
    d = particle_scene(tmp_path, x_free, r, np.full(len(r), T0), width=0.03, height=0.03,
                       walls={"bottom": {"thermal": "fixed", "temperature": TW}},
                       stages=[{"kind": "heat", "mechanics": "frozen", "duration": DUR,
                                "frames": 8, **stage}], **over)
    sim = simulation(d)
    x, _ = _lattice(0.988)  # compressed: every neighbour pair and bottom particle overlaps
    sim.set_state(x=x)
    if parallel:
        sim.frozen_parallel = True
    frames = []
    sim.on_frame(lambda s, f: frames.append((s.heat_time, f["T"].copy())))
    sim.run_stage("heat")
    return sim, frames


def _error(sim, frames):
    net = sim.frozen_network
    ts = [t for t, _ in frames]
    ref = reference_solution(net, sim.heat_capacity, np.full(sim.n, T0), [0, 0, 1, 0],
                             [0, 0, TW, 0], ts)
    return max(float(np.abs(T - R).max()) for (_, T), R in zip(frames, ref)) / (TW - T0)


def _balance(sim):
    T = sim.particles()["T"]
    E = float(sim.walls()["heat_energy"].sum())
    return abs(float(np.sum(sim.heat_capacity * (T - T0))) - E) / E


# measured on this bed (see docs/speed-accuracy.md for the full table); the bounds are about
# twice the measured errors, and all are far below what a wrong scheme gives (a missing
# factor or a wrong coefficient gives errors of order 1e-1)
CASES = {"euler": 2e-3, "rkl2": 2e-3, "implicit_euler": 4e-2, "crank_nicolson": 1.2e-3,
         "exponential": 1e-8}  # exponential: exact in time; 1.2e-10 measured at tol 1e-8


@pytest.mark.parametrize("integrator", list(CASES))
def test_integrator_against_eigen_reference(tmp_path, integrator):
    sim, frames = _sim(tmp_path, {"integrator": integrator})
    assert len(frames) == 8
    net = sim.frozen_network
    assert len(net["H"]) > 2 * NX * NY and np.ptp(net["H"]) > 0.1 * net["H"].mean()
    err = _error(sim, frames)
    assert err < CASES[integrator], err
    assert _balance(sim) < 1e-8
    if integrator != "euler":  # steps grew: far fewer than the explicit step count
        assert sim.stage_log["heat"]["steps"] < 100


@pytest.mark.parametrize("integrator,order", [("euler", 1), ("implicit_euler", 1),
                                              ("crank_nicolson", 2), ("rkl2", 2)])
def test_convergence_order(tmp_path, integrator, order):
    """Constant steps h and h/2: the error ratio is 2^order."""
    errs = []  # RKL2: both steps below the explicit limit (5.8 s), so both use s = 2 stages
    for h in {"euler": (2.0, 1.0), "rkl2": (4.0, 2.0)}.get(integrator, (10.0, 5.0)):
        sim, frames = _sim(tmp_path, {"integrator": integrator, "dt_growth": 1.0},
                           **{"time.dt_heat": h})
        errs.append(_error(sim, frames))
    p = math.log2(errs[0] / errs[1])
    assert abs(p - order) < 0.3, (errs, p)


@pytest.mark.parametrize("integrator", ["euler", "rkl2", "crank_nicolson"])
def test_parallel_path_equals_serial(tmp_path, integrator):
    a, fa = _sim(tmp_path, {"integrator": integrator})
    b, fb = _sim(tmp_path, {"integrator": integrator}, parallel=True)
    assert b.frozen_parallel and not a.frozen_parallel   # the path each stage took
    for (_, Ta), (_, Tb) in zip(fa, fb):
        assert np.allclose(Ta, Tb, rtol=0, atol=1e-9)


def test_huge_steps_stay_bounded(tmp_path):
    """Steps 8700 times the explicit limit. Implicit Euler keeps the maximum principle and
    reaches the steady state in two steps (L-stable); RKL2 takes enough stages to stay
    bounded but, not being L-stable, damps the slow modes poorly at such steps."""
    for integ in ("implicit_euler", "rkl2"):
        sim, frames = _sim(tmp_path, {"integrator": integ, "dt_growth": 1.0,
                                      "duration": 1e5, "frames": 2},
                           **{"time.dt_heat": 5e4})
        T = sim.particles()["T"]
        assert sim.checks["dt_heat_over_limit"] > 5000
        assert np.all(T >= T0 - 1e-9) and np.all(T <= TW + 1e-9)
        if integ == "implicit_euler":  # 1e5 s = 230 slowest-mode times
            assert np.abs(T - TW).max() < 1e-3 * (TW - T0)
    lim = sim.checks["dt_heat_limit"]
    assert sim.checks["heat_rkl2_stages_max"] == rkl2_stages(5e4, lim)
    # the stage count is what keeps it stable: with too few stages noise blows up
    rng = np.random.default_rng(1)
    for stages, stable in ((rkl2_stages(10 * lim, lim), True), (3, False)):
        sim.set_state(T=TW + rng.normal(0.0, 1.0, sim.n))
        rkl2_steps(sim, 10 * lim, stages, 30)
        dev = np.abs(sim.particles()["T"] - TW).max()
        assert (dev < 3.0) if stable else (dev > 1e6), (stages, dev)


def test_cg_iteration_cap_is_an_error(tmp_path):
    with pytest.raises(SimulationError, match="cg_max_iterations = 2"):
        _sim(tmp_path, {"integrator": "crank_nicolson", "cg_max_iterations": 2})


def test_rkl2_stage_count():
    for ratio in (0.5, 1.0, 1.01, 7.3, 100.0, 1e4):
        s = rkl2_stages(ratio, 1.0)
        assert (s * s + s - 2) / 4 >= ratio * (1 - 1e-12)
        assert s == 2 or ((s - 1) ** 2 + (s - 1) - 2) / 4 < ratio


def test_integrator_only_for_frozen_heat(tmp_path):
    x, r = _lattice(1.05)
    d = particle_scene(tmp_path, x, r, stages=[
        {"kind": "heat", "mechanics": "coupled", "duration": 1e-6, "integrator": "rkl2"}])
    with pytest.raises(SceneError, match=r"stages\[0\]\.integrator"):
        simulation(d)


def test_wall_switched_on_mid_stage_restarts_with_small_steps(tmp_path):
    """The bottom wall switches on half-way (on_at): the steps, grown large by then, start
    small again, so Crank-Nicolson meets the new front without ringing."""
    on = 250.0
    sim, frames = _sim(tmp_path, {"integrator": "crank_nicolson", "dt_growth": 1.5},
                       **{"walls.bottom.on_at": on})
    late = [(t - on, T) for t, T in frames if t > on]
    assert len(late) >= 3 and all(np.allclose(T, T0) for t, T in frames if t <= on)
    ref = reference_solution(sim.frozen_network, sim.heat_capacity, np.full(sim.n, T0),
                             [0, 0, 1, 0], [0, 0, TW, 0], [t for t, _ in late])
    err = max(float(np.abs(T - R).max()) for (_, T), R in zip(late, ref)) / (TW - T0)
    assert err < 1e-2 and sim.checks["heat_overshoot_max"] < 1e-3, err


def test_rkl2_second_order_at_a_fixed_stage_count(tmp_path):
    """The full recurrence (s = 6 stages) converges at second order: steps of 2 and 1 times
    the explicit limit against the exact solution (larger steps are not yet asymptotic: the
    initial jump at the wall dominates)."""
    sim, _ = _sim(tmp_path, {"integrator": "rkl2", "duration": 1e-6, "frames": 0})
    lim = sim.checks["dt_heat_limit"]
    t_end = 80 * lim
    ref = reference_solution(sim.frozen_network, sim.heat_capacity, np.full(sim.n, T0),
                             [0, 0, 1, 0], [0, 0, TW, 0], [t_end])[0]
    errs = []
    for h in (2 * lim, 1 * lim):
        sim.set_state(T=np.full(sim.n, T0))
        rkl2_steps(sim, h, 6, int(round(t_end / h)))
        errs.append(float(np.abs(sim.particles()["T"] - ref).max()))
    p = math.log2(errs[0] / errs[1])
    assert 1.7 < p < 2.5, (errs, p)


# ------------------------------------------------------------------ exponential (Krylov)
@pytest.mark.parametrize("tol", [1e-4, 1e-6, 1e-8])
def test_exponential_error_follows_its_tolerance(tmp_path, tol):
    """Exact in time: the only error is the Krylov one, below the requested tolerance (the
    estimate is relative to the temperature rise, which here is about the wall step)."""
    sim, frames = _sim(tmp_path, {"integrator": "exponential", "krylov_tolerance": tol})
    err = _error(sim, frames)
    assert err < tol, err
    assert _balance(sim) < max(tol, 1e-10)
    log = sim.stage_log["heat"]
    assert log["steps"] == 8 and log["krylov_windows"] == 1   # one space for all 8 frames
    assert log["krylov_dimension_max"] < 40 and sim.checks["heat_krylov_estimate_max"] <= tol


def test_exponential_restarts_its_space_over_a_long_stage(tmp_path):
    """50 frames over 10 slowest-mode times: a space serves up to 20 times its first output
    time, so the stage takes several windows, each started from the state reached; every
    frame matches the exact solution and the bed ends at the wall temperature."""
    sim, frames = _sim(tmp_path, {"integrator": "exponential", "duration": 10 * DUR,
                                  "frames": 50})
    assert len(frames) == 50 and sim.stage_log["heat"]["krylov_windows"] >= 3
    assert _error(sim, frames) < 1e-7
    assert _balance(sim) < 1e-8
    assert np.abs(sim.particles()["T"] - TW).max() < 1e-3 * (TW - T0)


def test_exponential_dt_max_adds_output_points(tmp_path):
    sim, frames = _sim(tmp_path, {"integrator": "exponential", "dt_max": 10.0,
                                  "series_every": 1})
    # 8 frame intervals of 62.5 s, each cut into 7 equal pieces of at most 10 s
    assert sim.stage_log["heat"]["steps"] == 8 * 7
    assert _error(sim, frames) < 1e-8


def test_exponential_wall_switched_on_mid_stage(tmp_path):
    """The bottom wall switches on half-way: nothing changes before, and after it the
    solution is exact from the switch-on state (a new window, the wall now in A)."""
    on = 250.0
    sim, frames = _sim(tmp_path, {"integrator": "exponential"}, **{"walls.bottom.on_at": on})
    late = [(t - on, T) for t, T in frames if t > on]
    assert len(late) >= 3 and all(np.array_equal(T, np.full(sim.n, T0))
                                  for t, T in frames if t <= on)
    ref = reference_solution(sim.frozen_network, sim.heat_capacity, np.full(sim.n, T0),
                             [0, 0, 1, 0], [0, 0, TW, 0], [t for t, _ in late])
    err = max(float(np.abs(T - R).max()) for (_, T), R in zip(late, ref)) / (TW - T0)
    assert err < 1e-8, err
    assert _balance(sim) < 1e-8


@pytest.mark.parametrize("nx, ny", [(20, 15), (40, 30)])
def test_slowest_mode_time_against_dense_eigenvalues(nx, ny):
    """The estimate (NumPy's dense eigenvalues up to 1000 particles, 303 here; sparse
    shift-invert above, 1203) against SciPy's dense generalised eigenproblem A v = lambda C v
    on the particles connected to the wall; a floating pair and a rattler (no path to the
    wall) are left out."""
    from scipy.linalg import eigh

    from tpd_taichi.thermal import DENSE_MODES_MAX, network_matrices, slowest_mode_time

    rng = np.random.default_rng(3)
    assert (nx * ny + 3 > DENSE_MODES_MAX) == (nx > 20)  # one case on each path
    n = nx * ny + 3                        # the lattice, a floating pair, a rattler
    pairs = [(q, q + 1) for q in range(nx * ny) if q % nx < nx - 1] + \
        [(q, q + nx) for q in range(nx * (ny - 1))] + [(nx * ny, nx * ny + 1)]
    i, j = np.array(pairs).T
    h = rng.uniform(0.5, 2.0, len(i)) * 1e-2                  # W/K
    rows, cols, H = np.r_[i, j], np.r_[j, i], np.r_[h, h]
    order = np.lexsort((cols, rows))
    off = np.r_[0, np.cumsum(np.bincount(rows, minlength=n))]
    wall_H = np.zeros((n, 4))
    wall_H[:nx, 2] = rng.uniform(0.5, 2.0, nx) * 1e-2
    net = dict(offsets=off, j=cols[order], H=H[order], wall_H=wall_H)
    C = rng.uniform(0.3, 0.5, n)                              # J/K
    A, Cm, _ = network_matrices(net, C, [0, 0, 1, 0], [0, 0, 350.0, 0])
    keep = slice(0, nx * ny)
    lam = eigh(A[keep, keep], Cm[keep, keep], eigvals_only=True)[0]
    assert slowest_mode_time(net, C, [0, 0, 1, 0]) == pytest.approx(1.0 / lam, rel=1e-10)
