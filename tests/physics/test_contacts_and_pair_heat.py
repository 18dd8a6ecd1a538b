"""A static scene at known overlaps: contact values against Hertz by hand, then a frozen heat
stage against the explicit-Euler and continuous solutions of the two-body problem.

Particles: 0 rests on the bottom wall (wall material 'alu', fixed at 350 K), 1 and 2 (different
radii, so C1 != C2) overlap each other far from every wall. The pair is thermally isolated:
it touches nothing else. Gravity is 0 and velocities are 0, so the normal force is the elastic
Hertz force exactly.
"""

import math

import numpy as np
import pytest

from conftest import L0, R0, SS304, e_star, harmonic_k, hertz_F, particle_scene, simulation

ALU = dict(density=2700.0, youngs_modulus=70e9, poisson_ratio=0.33, friction=0.3,
           restitution=0.6, conductivity=237.0, heat_capacity=900.0)
R = np.array([R0, R0, 1.3 * R0])
DELTA = 1e-6        # particle-particle overlap (m)
DELTA_W = 2e-6      # particle-wall overlap (m)
T0 = np.array([300.0, 300.0, 400.0])
TW = 350.0
DT_HEAT, NSTEPS = 1.0, 301      # odd: exercises the single-pass tail of the frozen loop


def positions(touching: bool):
    gap = -DELTA if touching else 0.1 * R0          # within the skin (0.3 r) when apart
    gw = -DELTA_W if touching else 1e-3 * R0
    x1 = np.array([0.020, 0.025])
    return np.array([[0.010, R[0] + gw], x1, x1 + [R[1] + R[2] + gap, 0.0]])


@pytest.fixture(scope="module")
def pair_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pair")
    d = particle_scene(
        tmp, positions(False), R, T0, width=0.05, height=0.05,
        walls={"bottom": {"thermal": "fixed", "temperature": TW, "material": "alu"}},
        stages=[{"kind": "heat", "mechanics": "frozen", "duration": DT_HEAT * NSTEPS,
                 "frames": 0}],
        **{"time.dt_heat": DT_HEAT})
    d["materials"]["alu"] = dict(ALU)
    sim = simulation(d)
    sim.set_state(x=positions(True))
    out = dict(sim=sim, contacts=sim.contacts(), wall_contacts=sim.wall_contacts(),
               heat0=sim.heat_stored())
    out["forces"] = sim.forces()                       # forces at the set positions
    out["wall_force"], out["particle_force"] = sim.walls()["force"], out["forces"]["f"]
    sim.run_stage("heat")
    out.update(T=sim.particles()["T"], heat1=sim.heat_stored(), walls=sim.walls(),
               time=sim.time)
    return out


def capacity(r, mat=SS304):
    return mat["density"] * math.pi * r ** 2 * L0 * mat["heat_capacity"]


def pair_delta():
    """The overlap the set positions really have (round-off of x ~ 1e-18 m)."""
    x = positions(True)
    return R[1] + R[2] - math.hypot(*(x[2] - x[1]))


def pair_H():
    r_star = R[1] * R[2] / (R[1] + R[2])
    return 2.0 * SS304["conductivity"] * math.sqrt(r_star * pair_delta())


def wall_E():
    return e_star(SS304["youngs_modulus"], SS304["poisson_ratio"], ALU["youngs_modulus"],
                  ALU["poisson_ratio"])


def test_heat_capacity_and_mass(pair_run):
    sim = pair_run["sim"]
    C = np.array([capacity(r) for r in R])
    assert np.allclose(sim.heat_capacity, C, rtol=1e-14, atol=0)
    assert np.allclose(sim.particles()["m"], C / SS304["heat_capacity"], rtol=1e-14, atol=0)


def test_pair_contact_values(pair_run):
    c = pair_run["contacts"]
    assert c["i"].tolist() == [1] and c["j"].tolist() == [2]
    r_star = R[1] * R[2] / (R[1] + R[2])
    E = SS304["youngs_modulus"] / (2 * (1 - SS304["poisson_ratio"] ** 2))
    assert pair_delta() == pytest.approx(DELTA, rel=1e-9)
    F = hertz_F(pair_delta(), r_star, E)
    assert c["fn"][0] == pytest.approx(F, rel=1e-12)
    assert c["a"][0] == pytest.approx(math.sqrt(r_star * pair_delta()), rel=1e-12)
    assert c["a"][0] == pytest.approx((3 * F * r_star / (4 * E)) ** (1 / 3), rel=1e-12)
    assert c["H"][0] == pytest.approx(2 * SS304["conductivity"] * c["a"][0], rel=1e-13)
    assert c["q"][0] == pytest.approx(c["H"][0] * (T0[2] - T0[1]), rel=1e-13)
    assert c["ft"][0] == 0.0


def test_pair_force_in_kernel(pair_run):
    """The force pass (not only the diagnostics) uses the same law: equal and opposite."""
    f = pair_run["particle_force"]
    F = pair_run["contacts"]["fn"][0]
    assert f[1] == pytest.approx([-F, 0.0], rel=1e-9, abs=1e-9 * F)
    assert f[2] == pytest.approx([F, 0.0], rel=1e-9, abs=1e-9 * F)
    assert np.all(pair_run["forces"]["torque"] == 0.0)      # no sliding: no tangential force
    assert np.array_equal(pair_run["forces"]["walls"], pair_run["wall_force"])


def test_wall_contact_uses_mixed_modulus_and_conductivity(pair_run):
    """Steel particle on an aluminium wall: 1/E* = (1-nu1^2)/E1 + (1-nu2^2)/E2, R* = r,
    k_h = 2 k1 k2 / (k1 + k2). Guards against taking both moduli from one body."""
    w = pair_run["wall_contacts"]
    assert w["i"].tolist() == [0] and w["wall"].tolist() == [2]
    Ew = wall_E()
    F = hertz_F(DELTA_W, R[0], Ew)
    # the two wrong answers differ by a factor ~1.9: rule them out explicitly
    for wrong in (SS304["youngs_modulus"] / (2 * (1 - 0.29 ** 2)),
                  ALU["youngs_modulus"] / (2 * (1 - 0.33 ** 2))):
        assert abs(hertz_F(DELTA_W, R[0], wrong) / F - 1) > 0.3
    assert w["fn"][0] == pytest.approx(F, rel=1e-9)
    assert pair_run["wall_force"][2] == pytest.approx([0.0, F], rel=1e-9, abs=1e-9 * F)
    assert np.all(pair_run["wall_force"][[0, 1, 3]] == 0.0)
    assert pair_run["particle_force"][0] == pytest.approx([0.0, F], rel=1e-9, abs=1e-9 * F)
    a = math.sqrt(R[0] * DELTA_W)
    assert a == pytest.approx((3 * F * R[0] / (4 * Ew)) ** (1 / 3), rel=1e-12)
    assert w["a"][0] == pytest.approx(a, rel=1e-9)
    kh = harmonic_k(SS304["conductivity"], ALU["conductivity"])
    assert w["H"][0] == pytest.approx(2 * kh * a, rel=1e-9)


def test_pair_temperature_difference_discrete_solution(pair_run):
    """dT_n = dT_0 (1 - H dt (1/C1 + 1/C2))^n (explicit Euler, exact to round-off)."""
    T = pair_run["T"]
    C1, C2 = capacity(R[1]), capacity(R[2])
    lam = pair_H() * (1 / C1 + 1 / C2)
    assert pair_run["time"] == pytest.approx(NSTEPS * DT_HEAT, rel=1e-14)
    dT0 = T0[2] - T0[1]
    discrete = dT0 * (1 - lam * DT_HEAT) ** NSTEPS
    assert T[2] - T[1] == pytest.approx(discrete, rel=1e-12)
    # the relative deviation from exp(-lam t) is first order in dt: n (ln(1 - lam dt) + lam dt)
    t = NSTEPS * DT_HEAT
    continuous = dT0 * math.exp(-lam * t)
    assert 0.5 < lam * t and lam * DT_HEAT < 0.05        # a meaningful decay, a small step
    err = (T[2] - T[1]) / continuous - 1
    assert abs(err) < lam * DT_HEAT * lam * t            # O(dt) bound (about twice the leading term)
    assert err < 0                                        # Euler decays faster than exp


def test_pair_heat_conserved(pair_run):
    T = pair_run["T"]
    C1, C2 = capacity(R[1]), capacity(R[2])
    before = C1 * T0[1] + C2 * T0[2]
    assert C1 * T[1] + C2 * T[2] == pytest.approx(before, rel=1e-13)
    assert T[1] > T0[1] and T[2] < T0[2]


def test_wall_particle_discrete_solution_and_energy(pair_run):
    """Particle 0 against the fixed wall: T_w - T_n = (T_w - T_0)(1 - H_w dt / C)^n; the wall's
    integrated heat equals the particle's heat gain and the total stored heat change."""
    T = pair_run["T"]
    C0 = capacity(R[0])
    kh = harmonic_k(SS304["conductivity"], ALU["conductivity"])
    Hw = 2 * kh * math.sqrt(R[0] * DELTA_W)
    expect = TW - (TW - T0[0]) * (1 - Hw * DT_HEAT / C0) ** NSTEPS
    assert T[0] == pytest.approx(expect, rel=1e-12)
    E = pair_run["walls"]["heat_energy"]
    assert E[2] == pytest.approx(C0 * (T[0] - T0[0]), rel=1e-10)
    assert np.all(E[[0, 1, 3]] == 0.0)
    assert pair_run["heat1"] - pair_run["heat0"] == pytest.approx(E.sum(), rel=1e-10)


def test_auto_heat_step_is_fraction_of_stability_limit(pair_run):
    sim = pair_run["sim"]
    C = np.array([capacity(r) for r in R])
    kh = harmonic_k(SS304["conductivity"], ALU["conductivity"])
    sumH = np.array([2 * kh * math.sqrt(R[0] * DELTA_W), pair_H(), pair_H()])
    assert sim.checks["dt_heat_limit"] == pytest.approx(np.min(C / sumH), rel=1e-9)
    assert sim.checks["dt_heat"] == DT_HEAT


def test_contacts_current_after_set_state(tmp_path):
    x = np.array([[0.01, 0.02], [0.03, 0.02]])          # 20 mm apart: far beyond the skin
    d = particle_scene(tmp_path, x, [R0, R0],
                       walls={"top": {"thermal": "fixed", "temperature": 300.0}})
    sim = simulation(d)
    sim.set_state(x=np.array([[0.01, 0.02], [0.01 + 2 * R0 - DELTA, 0.02]]))
    c = sim.contacts()
    assert c["i"].tolist() == [0] and c["j"].tolist() == [1]
    E = SS304["youngs_modulus"] / (2 * (1 - SS304["poisson_ratio"] ** 2))
    assert c["fn"][0] == pytest.approx(hertz_F(DELTA, R0 / 2, E), rel=1e-6)
