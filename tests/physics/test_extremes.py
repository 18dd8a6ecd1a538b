"""Stability at the extremes: each case gives the answer theory predicts, or stops with an error
that names its cause (a SceneError with the key, a SimulationError with the step and the
particle), never NaN output.

* Loads from 1e-3 N to 1e3 N per contact, at k = 1e-3 and 1e3 W/(m K) (ss304 otherwise): force
  and contact radius against Hertz, H = 2 k a, the two-body and particle-wall relaxations of the
  frozen explicit step (exact discrete solution, exponential to O(dt)), the heat balance, and the
  auto heat step scaling as 1/k. At 1e4 N a steel pair overlaps 11 % of its radius, beyond
  contact.max_overlap = 5 %: the next DEM step is a SimulationError naming the particle.
* A light piston load: 1 mN on one particle (no gravity) ends at the Hertz overlap of 3.2 nm on
  both sides, given a servo speed and a kinetic-energy threshold that fit such a load.
* Young's modulus 1e6 to 1e12 Pa: dt_mech is 0.2 Rayleigh times. E = 1e12: a column of three
  cylinders touching the walls and each other at zero force settles to the static Hertz forces.
  E = 1e6: one particle touching all four walls settles, carries its weight and heats through the
  floor as the discrete exp(-H t / C).
* Explicit heat step at 1.1 of its limit with time.force: reported. (0.9 given, 1.1 refused
  without force and 2.5 forced are in test_friction_load_stages.py::
  test_explicit_heat_step_at_and_beyond_its_limit.)
* A 10:1 polydisperse bed: a full neighbour list names neighbors.capacity; with room it packs,
  the contacts equal the brute-force pairs, heat balances.
* Empty beds, touching and overlapping initial positions: what the builder accepts and refuses.

The library defects these tests found (stale failure flags, the frozen stage's missing overlap
check, Biot and Eq. 7 checks without wall contacts, the light-load servo, sample-only bound
checks, packing messages) are fixed; their tests now assert the corrected behaviour.
"""

import math
import re
import warnings

import numpy as np
import pytest

import tpd_taichi
from conftest import (L0, R0, SS304, hertz_F, make_scene, particle_scene, simulation,
                      write_particles)
from tpd_taichi.builder import build_bed
from tpd_taichi.neighbors import brute_force_pairs
from tpd_taichi.simulation import SimulationError, mechanical_step

G = 9.80665
NU = SS304["poisson_ratio"]


def e_pair(E=SS304["youngs_modulus"]):
    """E* of two bodies of one material (also a particle on a wall of its own material)."""
    return E / (2.0 * (1.0 - NU ** 2))


def hertz_overlap(F, r_star, E_star):
    """delta = (3 F / (4 E* sqrt(R*)))^(2/3): the inverse of F = 4/3 E* sqrt(R*) delta^1.5."""
    return (3.0 * F / (4.0 * E_star * math.sqrt(r_star))) ** (2.0 / 3.0)


def hertz_radius(F, r_star, E_star):
    """a = (3 F R* / (4 E*))^(1/3) (Vargas & McCarthy Eq. 2)."""
    return (3.0 * F * r_star / (4.0 * E_star)) ** (1.0 / 3.0)


def capacity(r, mat=SS304):
    """C = rho pi r^2 L c (J/K)."""
    return mat["density"] * math.pi * np.asarray(r, float) ** 2 * L0 * mat["heat_capacity"]


def rayleigh(r, E, rho=SS304["density"], nu=NU):
    """pi r sqrt(rho / G) / (0.1631 nu + 0.8766), G = E / (2 (1 + nu)) (physics notes sect. 1)."""
    return math.pi * r * math.sqrt(rho * 2.0 * (1.0 + nu) / E) / (0.1631 * nu + 0.8766)


def all_finite(sim):
    p = sim.particles()
    return all(np.isfinite(p[k]).all() for k in ("x", "v", "omega", "T"))


# ============================================================ loads x conductivity (frozen heat)
LOADS = (1e-3, 1e-1, 1e1, 1e3)       # N per contact
R_A, R_B = R0, 1.3 * R0              # pair radii (unequal: C_a != C_b)
RS_PAIR = R_A * R_B / (R_A + R_B)
T_A, T_B, T_WALL = 300.0, 400.0, 400.0
F_BIG = 1e4                          # beyond max_overlap for steel
HEAT_FRACTION = 0.02


def load_layout(loads):
    """Per load p: an isolated pair (3p, 3p+1) at y = 30 mm pressed together with F, and a
    particle 3p+2 pressed into the bottom wall with F; loads=None: all apart by 0.1 r."""
    x, r, T = [], [], []
    for p in range(len(LOADS)):
        x0 = 0.01 + 0.018 * p
        F = None if loads is None else loads[p]
        d = -0.1 * R0 if F is None else hertz_overlap(F, RS_PAIR, e_pair())
        dw = -1e-3 * R0 if F is None else hertz_overlap(F, R0, e_pair())
        x += [[x0, 0.03], [x0 + R_A + R_B - d, 0.03], [x0, R0 - dw]]
        r += [R_A, R_B, R0]
        T += [T_A, T_B, T_A]
    return np.array(x), np.array(r), np.array(T)


def load_theory(k):
    """Closed-form H of each pair and wall contact, the Euler limit and the pair rates."""
    C = capacity([R_A, R_B, R0])
    H = np.array([2 * k * hertz_radius(F, RS_PAIR, e_pair()) for F in LOADS])
    Hw = np.array([2 * k * hertz_radius(F, R0, e_pair()) for F in LOADS])
    lam = H * (1 / C[0] + 1 / C[1])
    limit = min(C[0] / H.max(), C[1] / H.max(), C[2] / Hw.max())
    return dict(C=C, H=H, Hw=Hw, lam=lam, lam_w=Hw / C[2], limit=limit)


@pytest.fixture(scope="module", params=[1e-3, 1e3], ids=lambda k: f"k{k:g}")
def loaded(request, tmp_path_factory):
    k = request.param
    th = load_theory(k)
    x, r, T = load_layout(None)
    d = particle_scene(tmp_path_factory.mktemp("loads"), x, r, T, width=0.08, height=0.05,
                       material=dict(SS304, conductivity=k),
                       walls={"bottom": {"thermal": "fixed", "temperature": T_WALL}},
                       stages=[{"kind": "heat", "mechanics": "frozen",
                                "duration": 2.0 / th["lam"].max()}],
                       **{"time.heat_fraction": HEAT_FRACTION})
    sim = simulation(d)
    sim.set_state(x=load_layout(LOADS)[0])
    out = dict(sim=sim, k=k, th=th, x=sim.particles()["x"], r=r, contacts=sim.contacts(),
               wall_contacts=sim.wall_contacts(), heat0=sim.heat_stored())
    out["info"] = sim.run_stage("heat")
    out.update(T=sim.particles()["T"], heat1=sim.heat_stored(), checks=dict(sim.checks),
               wall_energy=sim.walls()["heat_energy"].copy(), finite=all_finite(sim))
    return out


def test_loads_force_and_contact_radius_match_hertz(loaded):
    c, w, x, r, k = (loaded[n] for n in ("contacts", "wall_contacts", "x", "r", "k"))
    n = len(LOADS)
    assert c["i"].tolist() == [3 * p for p in range(n)]
    assert c["j"].tolist() == [3 * p + 1 for p in range(n)]
    assert w["i"].tolist() == [3 * p + 2 for p in range(n)] and set(w["wall"].tolist()) == {2}
    Es = e_pair()
    for p, F in enumerate(LOADS):
        i, j = 3 * p, 3 * p + 1
        delta = r[i] + r[j] - math.hypot(*(x[i] - x[j]))     # the overlap the positions hold
        assert c["fn"][p] == pytest.approx(hertz_F(delta, RS_PAIR, Es), rel=1e-12)
        assert c["fn"][p] == pytest.approx(F, rel=1e-8)       # round-off of x: 1e-10 at 1 mN
        assert c["a"][p] == pytest.approx(hertz_radius(c["fn"][p], RS_PAIR, Es), rel=1e-12)
        assert c["H"][p] == pytest.approx(2 * k * c["a"][p], rel=1e-13)
        dw = R0 - x[3 * p + 2, 1]
        assert w["fn"][p] == pytest.approx(hertz_F(dw, R0, Es), rel=1e-12)
        assert w["fn"][p] == pytest.approx(F, rel=1e-8)
        assert w["a"][p] == pytest.approx(hertz_radius(w["fn"][p], R0, Es), rel=1e-12)
        assert w["H"][p] == pytest.approx(2 * k * w["a"][p], rel=1e-13)
    # six decades of force are two decades of contact radius (a ~ F^(1/3))
    assert c["a"][-1] / c["a"][0] == pytest.approx(100.0, rel=1e-8)


def test_loads_auto_heat_step_adapts_to_conductivity(loaded):
    """The limit min C / sum H is set by the heaviest wall contact and scales as 1/k."""
    th, ch, info = loaded["th"], loaded["checks"], loaded["info"]
    assert ch["dt_heat_limit"] == pytest.approx(th["limit"], rel=1e-8)
    assert info["dt"] == pytest.approx(HEAT_FRACTION * th["limit"], rel=1e-2)  # cut to duration
    assert info["dt"] <= HEAT_FRACTION * th["limit"] * (1 + 1e-12)
    assert info["steps"] == pytest.approx(2.0 / th["lam"].max() / info["dt"], abs=1e-6)


def test_loads_heat_relaxes_as_two_body_exponential(loaded):
    """Pair: dT_n = dT_0 (1 - lam dt)^n, lam = H (1/C_a + 1/C_b); wall particle:
    T_w - T_n = (T_w - T_0)(1 - H_w dt / C)^n; both within O(dt) of the exponentials."""
    th, T, info = loaded["th"], loaded["T"], loaded["info"]
    assert loaded["finite"]
    dt, n = info["dt"], info["steps"]
    t = n * dt
    for p in range(len(LOADS)):
        for lam, got, start in ((th["lam"][p], T[3 * p + 1] - T[3 * p], T_B - T_A),
                                (th["lam_w"][p], T_WALL - T[3 * p + 2], T_WALL - T_A)):
            assert got == pytest.approx(start * (1 - lam * dt) ** n, rel=1e-8)
            err = got / (start * math.exp(-lam * t)) - 1
            assert -lam * dt * lam * t <= err < 0          # Euler decays a little faster
    assert th["lam"].max() * t == pytest.approx(2.0)        # the heaviest pair: e^-2
    assert np.all((T >= T_A) & (T <= T_WALL))               # maximum principle


def test_loads_heat_balance(loaded):
    th, T, E = loaded["th"], loaded["T"], loaded["wall_energy"]
    C = np.tile(th["C"], len(LOADS))
    assert np.all(E[[0, 1, 3]] == 0.0) and E[2] > 0
    assert loaded["heat1"] - loaded["heat0"] == pytest.approx(E.sum(), rel=1e-11)
    assert E[2] == pytest.approx(np.sum(C[2::3] * (T[2::3] - T_A)), rel=1e-11)
    for p in range(len(LOADS)):                            # isolated pairs conserve C T
        a, b = 3 * p, 3 * p + 1
        assert C[a] * T[a] + C[b] * T[b] == pytest.approx(C[a] * T_A + C[b] * T_B, rel=1e-14)


@pytest.mark.parametrize("loaded", [1e3], indirect=True, ids=["k1000"])
def test_load_beyond_max_overlap_is_a_simulation_error(loaded):
    """Up to 1e3 N (overlap 2.4 % of r) a DEM step runs; 1e4 N needs 11 %: SimulationError."""
    sim, r = loaded["sim"], loaded["r"]
    max_overlap = sim.scene.contact["max_overlap"]
    d3 = hertz_overlap(LOADS[-1], RS_PAIR, e_pair())
    d4 = hertz_overlap(F_BIG, RS_PAIR, e_pair())
    assert d3 / R_A < max_overlap < d4 / R_A
    x = load_layout(LOADS)[0]
    sim.set_state(x=x, v=np.zeros((sim.n, 2)))
    sim.step(1)
    assert all_finite(sim)
    x[10, 0] = x[9, 0] + R_A + R_B - d4                       # pair 3 at 1e4 N
    sim.set_state(x=x, v=np.zeros((sim.n, 2)))
    c = sim.contacts()
    assert c["fn"][-1] == pytest.approx(F_BIG, rel=1e-8)      # the law itself still holds
    steps = sim.steps
    with pytest.raises(SimulationError, match="overlap beyond contact.max_overlap") as ei:
        sim.step(1)
    assert ei.value.particle in (9, 10) and ei.value.step == steps + 1


def _crush_pair(sim):
    """Press the 1e3 N pair (particles 9, 10) to the 1e4 N overlap, 11 % of r."""
    x = load_layout(LOADS)[0]
    x[10, 0] = x[9, 0] + R_A + R_B - hertz_overlap(F_BIG, RS_PAIR, e_pair())
    sim.set_state(x=x, v=np.zeros((sim.n, 2)))


@pytest.mark.parametrize("loaded", [1e3], indirect=True, ids=["k1000"])
def test_after_a_failure_a_valid_state_steps_again(loaded):
    sim = loaded["sim"]
    _crush_pair(sim)
    with pytest.raises(SimulationError):
        sim.step(1)
    sim.set_state(x=load_layout(LOADS)[0], v=np.zeros((sim.n, 2)))   # nothing beyond 2.4 %
    sim.step(1)                  # the earlier failure was cleared with the new state
    assert all_finite(sim)


@pytest.mark.parametrize("loaded", [1e3], indirect=True, ids=["k1000"])
def test_frozen_stage_refuses_an_overlap_beyond_max_overlap(loaded):
    sim = loaded["sim"]
    _crush_pair(sim)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)       # the Biot warning
        with pytest.raises(SimulationError, match="max_overlap"):
            sim.run_stage("heat")


def test_biot_check_includes_wall_contacts(loaded):
    w, c, r, k = loaded["wall_contacts"], loaded["contacts"], loaded["r"], loaded["k"]
    bi_wall = np.max(w["H"] / (k * math.pi * r[w["i"]]))
    bi_pair = np.max(c["H"] / (k * math.pi * np.minimum(r[c["i"]], r[c["j"]])))
    assert bi_wall > bi_pair                                 # 0.090 against 0.074 at 1e3 N
    assert loaded["checks"]["biot_max"] == pytest.approx(bi_wall, rel=1e-9)


def test_eq7_ratio_includes_wall_contacts(loaded):
    w, th, dt = loaded["wall_contacts"], loaded["th"], loaded["info"]["dt"]
    wall_ratio = np.max(w["H"] * dt / th["C"][2])
    assert loaded["checks"]["eq7_ratio_max"] >= wall_ratio * (1 - 1e-9)


# ============================================================ a light load through the piston
F_LIGHT = 1e-3        # N on one particle between the floor and the piston, no gravity


def _pressed_particle(tmp_path, max_speed, stages):
    d = particle_scene(tmp_path, np.array([[0.01, R0]]), [R0], width=0.02, height=0.02,
                       walls={"top": {"mechanics": "piston", "load_N": F_LIGHT,
                                      "max_speed": max_speed}},
                       stages=stages)
    return simulation(d)


@pytest.fixture(scope="module")
def light_piston(tmp_path_factory):
    """max_speed 1e-4 m/s: the servo moves 35 pm per step against a 3.2 nm Hertz overlap."""
    sim = _pressed_particle(tmp_path_factory.mktemp("light"), 1e-4, [
        {"kind": "load", "name": "default_ke", "max_time": 0.005, "damping": 200.0},
        {"kind": "load", "name": "tight_ke", "max_time": 0.05, "damping": 200.0,
         "ke_threshold": 1e-20}])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        info = sim.run_stage("default_ke")
    return dict(sim=sim, info=info, wall_contacts=sim.wall_contacts())


def test_converged_light_load_is_balanced(light_piston):
    info, w = light_piston["info"], light_piston["wall_contacts"]
    assert info["converged"]
    assert w["wall"].tolist() == [2, 3]
    assert w["fn"] == pytest.approx([F_LIGHT, F_LIGHT], rel=1e-2)


def test_light_piston_load_matches_hertz(light_piston):
    sim = light_piston["sim"]
    info = sim.run_stage("tight_ke")
    assert info["converged"], info["reason"]
    w = sim.wall_contacts()
    assert w["wall"].tolist() == [2, 3]
    assert w["fn"] == pytest.approx([F_LIGHT, F_LIGHT], rel=1e-3)
    delta = hertz_overlap(F_LIGHT, R0, e_pair())               # 3.2 nm on each side
    y = sim.particles()["x"][0, 1]
    assert R0 - y == pytest.approx(delta, rel=1e-3)
    assert y + R0 - sim.walls()["position"][3] == pytest.approx(delta, rel=1e-3)
    assert w["a"] == pytest.approx(hertz_radius(F_LIGHT, R0, e_pair()), rel=1e-3)


@pytest.mark.parametrize("step_fraction", [None, 0.4, 1.0])
def test_light_piston_load_converges_with_the_default_speed(tmp_path, step_fraction):
    """At 0.05 m/s the piston would travel 35 nm per step at 0.4 Rayleigh times against the
    3.2 nm Hertz overlap of the load: its approach is capped at a quarter of that overlap per
    step, so it converges at any step up to the Rayleigh limit (before the cap: not from 0.4
    on, the particle kicked off the floor and chased by the servo)."""
    stage = {"kind": "load", "max_time": 0.002, "damping": 200.0, "ke_threshold": 1e-20}
    if step_fraction is not None:
        stage["step_fraction"] = step_fraction
    sim = _pressed_particle(tmp_path, 0.05, [stage])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        info = sim.run_stage("load")
    assert all_finite(sim)
    assert info["converged"], info["reason"]
    assert sim.wall_contacts()["fn"] == pytest.approx([F_LIGHT, F_LIGHT], rel=1e-2)


def test_fast_load_step_shrinks_with_the_load_as_hertz_stiffness(tmp_path):
    """The default fast load step is C / omega of one contact carrying a column's load: for
    one particle in a box one diameter wide (the column is the particle) and no gravity,
    omega ~ k^(1/2) ~ F^(1/6) (Hertz k = 3/2 F / delta, delta ~ F^(2/3)), so 1000 times the
    load takes a step sqrt(10) times shorter; a light load takes the Rayleigh limit."""
    dts = {}
    for load in (1e-3, 10.0, 1e4):
        d = particle_scene(tmp_path, np.array([[R0, R0]]), [R0], width=2 * R0, height=0.02,
                           walls={"top": {"mechanics": "piston", "load_N": load}},
                           stages=[{"kind": "load", "max_time": 1e-6}])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            dt = simulation(d).run_stage("load")["dt"]
        dts[load] = dt / rayleigh(R0, SS304["youngs_modulus"])
    assert dts[1e4] / dts[10.0] == pytest.approx(1000.0 ** (-1.0 / 6.0), rel=1e-6)
    assert dts[10.0] < 0.9 and dts[1e-3] == pytest.approx(1.0, rel=1e-12)


# ============================================================ Young's modulus, one particle
def test_mechanical_step_follows_the_rayleigh_time():
    """dt_mech = 0.2 dt_R of the smallest particle for E from 1e6 to 1e12 Pa (dt ~ E^-1/2)."""
    dts = []
    for E in 10.0 ** np.arange(6, 13):
        sc = tpd_taichi.Scene.from_dict(make_scene({"materials.steel.youngs_modulus": E}))
        bed = build_bed(sc)
        dt, dt_r = mechanical_step(sc, bed)
        assert dt_r == pytest.approx(rayleigh(bed.r.min(), E), rel=1e-12)
        assert dt == pytest.approx(0.2 * dt_r, rel=1e-14)
        dts.append(dt)
    assert np.allclose(np.diff(np.log10(dts)), -0.5, rtol=1e-12)


def column(tmp_path, n, E, stages=None, walls=None):
    """n cylinders stacked in a box exactly 2r wide and 2 n r high: every particle touches its
    neighbours and the left, right (and bottom, top) walls at zero overlap at the start."""
    x = np.array([[R0, R0 * (2 * k + 1)] for k in range(n)])
    d = particle_scene(tmp_path, x, [R0] * n, width=2 * R0, height=2 * R0 * n, gravity=G,
                       material=dict(SS304, youngs_modulus=E), walls=walls,
                       stages=stages or [{"kind": "pack", "max_time": 0.2, "damping": 200.0,
                                          "ke_threshold": 1e-18, "tolerance": 1e-4}])
    return simulation(d)


def assert_static_column(sim, n, E):
    """Contact k, k+1 carries the weight of the particles above it, the floor all of it."""
    m = sim.mass[0]
    c, w = sim.contacts(), sim.wall_contacts()
    assert c["i"].tolist() == list(range(n - 1)) and c["j"].tolist() == list(range(1, n))
    F = (n - 1 - np.arange(n - 1)) * m * G
    assert c["fn"] == pytest.approx(F, rel=1e-3)
    assert c["a"] == pytest.approx(hertz_radius(F, R0 / 2, e_pair(E)), rel=5e-4)
    assert w["wall"].tolist() == [2] and w["i"].tolist() == [0]   # side walls: zero force
    assert w["fn"][0] == pytest.approx(n * m * G, rel=1e-3)
    f = sim.walls()["force"]
    assert np.all(f[[0, 1, 3]] == 0.0) and f[2, 1] == pytest.approx(n * m * G, rel=1e-3)
    assert np.all(sim.particles()["x"][:, 0] == R0)          # no lateral drift
    overlap = R0 - sim.particles()["x"][0, 1]
    assert overlap == pytest.approx(hertz_overlap(n * m * G, R0, e_pair(E)), rel=1e-3)
    assert overlap < sim.scene.contact["max_overlap"] * R0


def test_stiff_column_touching_the_walls_settles_to_static_hertz(tmp_path):
    """E = 1e12 Pa: dt_mech 0.16 us, overlaps of a few nm."""
    E = 1e12
    sim = column(tmp_path, 3, E)
    w = sim.wall_contacts()
    assert np.all(w["fn"] < 1e-12 * sim.weight)            # touching: only round-off force
    assert sim.dt_mech == pytest.approx(0.2 * rayleigh(R0, E), rel=1e-12)
    info = sim.run_stage("pack")
    assert info["converged"], info["reason"]
    assert all_finite(sim)
    assert_static_column(sim, 3, E)
    assert R0 - sim.particles()["x"][0, 1] < 1e-8


def test_one_soft_particle_settles_and_heats_through_the_floor(tmp_path):
    """E = 1e6 Pa (dt_mech 0.16 ms, overlap 1.7 % of r); one particle in a box of its own size
    (touching all four walls at the start); then T_w - T = (T_w - T_0)(1 - H_w dt / C)^n."""
    E, T0, TW = 1e6, 300.0, 350.0
    sim = column(tmp_path, 1, E, walls={"bottom": {"thermal": "fixed", "temperature": TW}},
                 stages=[{"kind": "pack", "max_time": 0.2, "damping": 200.0,
                          "ke_threshold": 1e-18, "tolerance": 1e-4},
                         {"kind": "heat", "mechanics": "frozen", "duration": 100.0}])
    assert sim.dt_mech == pytest.approx(0.2 * rayleigh(R0, E), rel=1e-12)
    info = sim.run_stage("pack")
    assert info["converged"], info["reason"]
    assert all_finite(sim)
    assert_static_column(sim, 1, E)
    assert len(sim.contacts()["i"]) == 0
    Hw = sim.wall_contacts()["H"][0]
    C = float(capacity(R0))
    h0 = sim.heat_stored()
    info = sim.run_stage("heat")
    assert sim.checks["dt_heat_limit"] == pytest.approx(C / Hw, rel=1e-12)
    T = sim.particles()["T"][0]
    n = info["steps"]
    assert TW - T == pytest.approx((TW - T0) * (1 - Hw * info["dt"] / C) ** n, rel=1e-10)
    assert 0.5 < Hw * n * info["dt"] / C                     # a real change
    assert sim.heat_stored() - h0 == pytest.approx(sim.walls()["heat_energy"][2], rel=1e-11)
    assert all_finite(sim)


# ============================================================ explicit heat step, forced
def _forced_pair(tmp_path, factor, walls=False):
    """Two equal steel cylinders pressed 2 um together, at 300 and 350 K, dt_heat = factor x
    the limit C / sum H, forced. Isolated (walls=False), Gershgorin is exact (C / H = 2 /
    lambda_max): 1.1 of it multiplies the difference by about -1.2 per step. Both also 2 um in a
    400 K floor (walls=True): lambda_max dt = 1.56 < 2 at 1.1, stable but not monotone."""
    x = np.array([[0.01, R0 * 1.0001], [0.01 + 2 * R0 * 1.0001, R0 * 1.0001]])
    xt = x.copy()
    xt[1, 0] = 0.01 + 2 * R0 - 2e-6
    if walls:
        xt[:, 1] = R0 - 2e-6
    delta = 2 * R0 - (xt[1, 0] - xt[0, 0])
    H = 2 * SS304["conductivity"] * math.sqrt(R0 / 2 * delta)
    Hw = 2 * SS304["conductivity"] * math.sqrt(R0 * 2e-6) if walls else 0.0
    limit = float(capacity(R0)) / (H + Hw)
    d = particle_scene(tmp_path, x, [R0, R0], [300.0, 350.0], width=0.03, height=0.02,
                       walls={"bottom": {"thermal": "fixed", "temperature": 400.0}} if walls
                       else None,
                       stages=[{"kind": "heat", "mechanics": "frozen", "duration": 200 * limit}],
                       **{"time.dt_heat": factor * limit, "time.force": True})
    sim = simulation(d)
    sim.set_state(x=xt)
    return sim, limit


def test_forced_heat_step_above_the_limit_is_reported(tmp_path):
    """Unforced, 1.1 is refused (test_friction_load_stages.py); forced, the growing mode leaves
    the bounds of the maximum principle at the first pass, and every pass is checked, so step 1
    reports it."""
    sim, limit = _forced_pair(tmp_path, 1.1)
    with pytest.raises(SimulationError,
                       match=r"maximum principle.*step / explicit limit = 1.1\b") as ei:
        sim.run_stage("heat")
    assert sim.checks["dt_heat_limit"] == pytest.approx(limit, rel=1e-9)
    assert ei.value.particle in (0, 1) and ei.value.step == 1       # the first pass
    # dT_n = dT_0 (1 - 2 dt / limit)^n with dt / limit = 1.0989 (200 limits in 182 steps)
    growth = abs(1 - 2 * sim.checks["dt_heat"] / limit)
    T = float(str(ei.value).split("temperature ")[1].split(" K")[0])
    assert math.isfinite(T) and abs(T - 325.0) == pytest.approx(25.0 * growth, rel=1e-5)


def test_forced_non_monotone_heat_step_is_reported(tmp_path):
    """A forced step between the Gershgorin limit and the true 2/lambda_max limit overshoots
    the wall temperature for a few steps and then decays: every explicit pass is checked, so
    it is reported even between the samples (series_every = 100)."""
    sim, _ = _forced_pair(tmp_path, 1.1, walls=True)
    with pytest.raises(SimulationError, match="maximum principle"):
        sim.run_stage("heat")


# ============================================================ 10:1 polydisperse bed
R_SMALL, R_BIG = 0.5e-3, 5e-3
POLY_W, POLY_H = 0.03, 0.03


def poly_bed(seed=5, n_big=4, n_small=80, fill=0.025):
    """Random sequential addition of 4 big (r = 5 mm) and 80 small (0.5 mm) disks."""
    rng = np.random.default_rng(seed)
    r = np.r_[np.full(n_big, R_BIG), np.full(n_small, R_SMALL)]
    x = np.zeros((len(r), 2))
    for k, rk in enumerate(r):
        for _ in range(100000):
            c = np.array([rng.uniform(rk, POLY_W - rk), rng.uniform(rk, fill - rk)])
            if np.all(np.hypot(*(x[:k] - c).T) > r[:k] + rk + 1e-6):
                x[k] = c
                break
        else:
            raise RuntimeError("could not place the polydisperse bed")
    return x, r


def test_polydisperse_full_neighbour_list_names_the_capacity(tmp_path):
    """A big disk ringed by 24 small ones 50 um away: 24 neighbours within the skin."""
    ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    c = np.array([0.015, 0.015])
    ring = c + (R_BIG + R_SMALL + 5e-5) * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    x = np.vstack([c, ring])
    r = np.r_[R_BIG, np.full(24, R_SMALL)]
    d = particle_scene(tmp_path, x, r, width=POLY_W, height=POLY_H)
    with pytest.raises(tpd_taichi.SceneError,
                       match=r"neighbors.capacity: .*particle 0 has 24 neighbours.*capacity "
                             r"is 16.*at least 24"):
        simulation(d)


@pytest.mark.slow
def test_polydisperse_bed_packs_and_heats(tmp_path):
    """E softened to 1e9 Pa (dt_mech 14 times the steel one): the pack takes 4e5 steps."""
    x, r = poly_bed()
    assert r.max() / r.min() == 10.0
    d = particle_scene(tmp_path, x, r, width=POLY_W, height=POLY_H, gravity=G,
                       material=dict(SS304, youngs_modulus=1e9),
                       walls={"bottom": {"thermal": "fixed", "temperature": 350.0}},
                       stages=[{"kind": "pack", "max_time": 1.0, "damping": 200.0},
                               {"kind": "heat", "mechanics": "frozen", "duration": 100.0}])
    sim = simulation(d)
    assert sim.dt_mech == pytest.approx(0.2 * rayleigh(R_SMALL, 1e9), rel=1e-12)
    info = sim.run_stage("pack")
    assert info["converged"], info["reason"]
    assert all_finite(sim)
    p = sim.particles()
    bi, bj = brute_force_pairs(p["x"], p["r"], 0.0)
    c = sim.contacts()
    assert len(bi) > len(r) and np.array_equal(c["i"], bi) and np.array_equal(c["j"], bj)
    nb = sim.neighbors()                # the Verlet list: all pairs within the skin where it
    li, lj = nb["i"], nb["j"]           # was last built, and every touching pair now
    assert nb["skin"] == pytest.approx(0.3 * r.mean(), rel=1e-12)
    si, sj = brute_force_pairs(nb["x_ref"], p["r"], nb["skin"])
    assert np.array_equal(li, si) and np.array_equal(lj, sj)
    assert set(zip(bi.tolist(), bj.tolist())) <= set(zip(li.tolist(), lj.tolist()))
    wf = sim.walls()["force"]
    assert wf[:, 1].sum() == pytest.approx(sim.weight, rel=1e-2)
    overlap = r[c["i"]] + r[c["j"]] - np.hypot(*(p["x"][c["i"]] - p["x"][c["j"]]).T)
    assert np.max(overlap / np.minimum(r[c["i"]], r[c["j"]])) < 0.05
    h0 = sim.heat_stored()
    sim.run_stage("heat")
    E = sim.walls()["heat_energy"]
    assert E[2] > 0 and sim.heat_stored() - h0 == pytest.approx(E.sum(), rel=1e-11)
    T = sim.particles()["T"]
    assert np.all((T >= 300.0) & (T <= 350.0)) and all_finite(sim)


# ============================================================ empty, touching, overlapping beds
def _bed_from_file(tmp_path, name, text=None, x=None, r=None):
    f = tmp_path / name
    if text is not None:
        f.write_text(text)
    else:
        write_particles(f, x, r)
    d = particle_scene(tmp_path, np.full((1, 2), 0.01), [R0])
    d["particles"]["generate"]["file"] = str(f)
    return build_bed(tpd_taichi.Scene.from_dict(d, source="bed.toml")), f


@pytest.mark.parametrize("name, text, why", [
    ("header.csv", "x,y,r,T\n", "no particle rows after the header"),
    ("blank.csv", "x,y,r\n\n \n", "no particle rows after the header"),
    ("zero.csv", "", "empty file"),
])
def test_empty_particle_file_is_a_scene_error(tmp_path, name, text, why):
    with pytest.raises(tpd_taichi.SceneError) as ei:
        _bed_from_file(tmp_path, name, text)
    (msg,) = ei.value.problems
    assert msg.startswith("bed.toml: particles.generate.file (") and str(tmp_path / name) in msg
    assert why in msg


def test_empty_hdf5_and_zero_counts_are_scene_errors(tmp_path):
    h5py = pytest.importorskip("h5py")
    f = tmp_path / "empty.h5"
    with h5py.File(f, "w") as h:
        h["x"], h["r"] = np.zeros((0, 2)), np.zeros(0)
    d = particle_scene(tmp_path, np.full((1, 2), 0.01), [R0])
    d["particles"]["generate"]["file"] = str(f)
    with pytest.raises(tpd_taichi.SceneError, match=r"particles.generate.file.*N >= 1"):
        build_bed(tpd_taichi.Scene.from_dict(d))
    for key, over in (("nx", {"particles.generate.nx": 0}), ("ny", {"particles.generate.ny": 0}),
                      ("count", {"particles.generate": {"kind": "random", "count": 0},
                                 "box": {"width": 0.02, "height": 0.02}})):
        with pytest.raises(tpd_taichi.SceneError, match=rf"particles.generate.{key}: got 0; "
                                                        r"expected an integer >= 1"):
            tpd_taichi.Scene.from_dict(make_scene(over))


def test_touching_particles_and_walls_are_accepted(tmp_path):
    """Zero gap to each other and to the walls is not an overlap (nor is 1e-10 r of round-off);
    1e-8 r is refused. (The column tests run such beds.)"""
    x = np.array([[R0, R0], [3 * R0, R0], [0.05 - R0, 0.05 - R0], [0.05 - R0, R0]])
    bed, _ = _bed_from_file(tmp_path, "touch.csv", x=x, r=[R0] * 4)
    assert len(bed.r) == 4
    x = np.array([[R0 * (1 - 1e-10), 0.01], [0.02, 0.01], [0.02 + 2 * R0 * (1 - 1e-10), 0.01]])
    _bed_from_file(tmp_path, "tol.csv", x=x, r=[R0] * 3)
    x[2, 0] = 0.02 + 2 * R0 * (1 - 1e-8)
    with pytest.raises(tpd_taichi.SceneError, match=r"particles 1 and 2 overlap by 3\.1[78]e-11 m"):
        _bed_from_file(tmp_path, "over.csv", x=x, r=[R0] * 3)


def test_overlapping_initial_positions_name_the_particles(tmp_path):
    x = np.array([[0.01, 0.01], [0.01 + 1.9 * R0, 0.01], [0.03, 0.03], [0.03, 0.03]])
    with pytest.raises(tpd_taichi.SceneError) as ei:
        _bed_from_file(tmp_path, "overlap.csv", x=x, r=[R0] * 4)
    p = ei.value.problems
    assert len(p) == 2
    assert "particles 0 and 1 overlap by 0.000159 m" in p[0] and "expected no overlap" in p[0]
    assert "particles 2 and 3 overlap by 0.00317 m" in p[1] and "distance 0 m" in p[1]
    x = np.array([[0.005 + 1e-3 * k, 0.01] for k in range(10)])   # 24 pairs: 5 and a count
    with pytest.raises(tpd_taichi.SceneError) as ei:
        _bed_from_file(tmp_path, "many.csv", x=x, r=[R0] * 10)
    assert len(ei.value.problems) == 6 and "19 more overlapping pairs" in ei.value.problems[-1]


def test_overlap_message_names_the_particle_file(tmp_path):
    x = np.array([[0.01, 0.01], [0.01 + 1.9 * R0, 0.01]])
    with pytest.raises(tpd_taichi.SceneError) as ei:
        _bed_from_file(tmp_path, "overlap.csv", x=x, r=[R0] * 2)
    assert "particles.generate.file" in ei.value.problems[0]
    assert str(tmp_path / "overlap.csv") in ei.value.problems[0]


def test_outside_the_box_message_says_which_wall_and_by_how_much(tmp_path):
    x = np.array([[R0 * (1 - 1e-8), 0.01]])
    with pytest.raises(tpd_taichi.SceneError) as ei:
        _bed_from_file(tmp_path, "out.csv", x=x, r=[R0])
    msg = ei.value.problems[0]
    assert "left" in msg and re.search(r"1\.6e-11|1\.59e-11|1\.588e-11", msg)
