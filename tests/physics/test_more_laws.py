"""Line-contact mechanics, line and power conductances, and modulus softening, at known
overlaps against closed forms written here (SciPy root finding on the published relations),
plus the line law's load exponent against the numbers in ../shared/physics.md sec. 4.

Scene: particle 0 rests on the bottom wall (fixed at 350 K), particles 1 and 2 (radii R0 and
1.3 R0) overlap far from the walls; gravity 0, velocities 0, so forces are purely elastic.
"""

import math

import numpy as np
import pytest

from conftest import (L0, R0, SS304, e_star, hertz_F, johnson_line_force, line_H,
                      particle_scene, simulation)
from tpd_taichi.scene import SceneError

R = np.array([R0, R0, 1.3 * R0])
DELTA, DELTA_W = 1e-6, 2e-6   # m
E_PAIR = e_star(SS304["youngs_modulus"], SS304["poisson_ratio"],
                SS304["youngs_modulus"], SS304["poisson_ratio"])
K_S = SS304["conductivity"]
R_STAR = R[1] * R[2] / (R[1] + R[2])


def _positions(touching):
    gap = -DELTA if touching else 0.1 * R0
    gw = -DELTA_W if touching else 1e-3 * R0
    x1 = np.array([0.020, 0.025])
    return np.array([[0.010, R[0] + gw], x1, x1 + [R[1] + R[2] + gap, 0.0]])


def _contacts(tmp_path, **contact):
    d = particle_scene(tmp_path, _positions(False), R, np.array([300.0, 300.0, 400.0]),
                       walls={"bottom": {"thermal": "fixed", "temperature": 350.0}},
                       **{f"contact.{k}": v for k, v in contact.items()})
    sim = simulation(d)
    sim.set_state(x=_positions(True))
    x = _positions(True)
    delta = R[1] + R[2] - math.hypot(*(x[2] - x[1]))  # the overlap after round-off
    return sim, sim.contacts(), sim.wall_contacts(), delta


def test_line_normal_law_and_line_conductance(tmp_path):
    sim, c, w, delta = _contacts(tmp_path, normal="line", conductance="line")
    F = johnson_line_force(delta, R[1], R[2], R_STAR, E_PAIR)
    assert c["fn"][0] == pytest.approx(F, rel=1e-9)
    assert c["H"][0] == pytest.approx(line_H(F, R[1], R[2], R_STAR, E_PAIR), rel=1e-9)
    b = math.sqrt(4.0 * F * R_STAR / (math.pi * E_PAIR * L0))
    assert c["a"][0] == pytest.approx(b, rel=1e-9)          # the strip half-width
    dw = R[0] - _positions(True)[0, 1]
    Fw = johnson_line_force(dw, R[0], R[0], R[0], E_PAIR)   # the wall: R_j = R_i, R* = R_i
    assert w["fn"][0] == pytest.approx(Fw, rel=1e-9)
    assert w["H"][0] == pytest.approx(line_H(Fw, R[0], R[0], R[0], E_PAIR), rel=1e-9)
    # the line law is far stiffer in conductance than the point law at the same overlap
    assert c["H"][0] > 10 * 2 * K_S * math.sqrt(R_STAR * delta)


def test_line_conductance_on_hertz_mechanics(tmp_path):
    sim, c, w, delta = _contacts(tmp_path, conductance="line")
    F = hertz_F(delta, R_STAR, E_PAIR)
    assert c["fn"][0] == pytest.approx(F, rel=1e-9)
    assert c["H"][0] == pytest.approx(line_H(F, R[1], R[2], R_STAR, E_PAIR), rel=1e-9)


def test_power_conductance(tmp_path):
    sim, c, w, delta = _contacts(tmp_path, conductance="power", power_C=3e-3, power_N=0.7)
    F = hertz_F(delta, R_STAR, E_PAIR)
    assert c["H"][0] == pytest.approx(3e-3 * F ** 0.7, rel=1e-12)
    Fw = hertz_F(R[0] - _positions(True)[0, 1], R[0], E_PAIR)
    assert w["H"][0] == pytest.approx(3e-3 * Fw ** 0.7, rel=1e-12)


def test_power_needs_its_parameters(tmp_path):
    d = particle_scene(tmp_path, _positions(False), R, **{"contact.conductance": "power"})
    with pytest.raises(SceneError) as ex:
        simulation(d)
    assert "contact.power_C" in str(ex.value) and "contact.power_N" in str(ex.value)


@pytest.mark.parametrize("soft", [1.0, 1e-2])
def test_softening_keeps_the_real_contact_radius(tmp_path, soft):
    """With E_model = soft E, the force at a given overlap scales by soft, and the contact
    radius is a = (3 F R* / (4 E*_real))^(1/3) from that force, not sqrt(R* delta)."""
    sim, c, w, delta = _contacts(tmp_path, softening=soft)
    F = hertz_F(delta, R_STAR, soft * E_PAIR)
    a = (0.75 * F * R_STAR / E_PAIR) ** (1.0 / 3.0)
    assert c["fn"][0] == pytest.approx(F, rel=1e-9)
    assert c["a"][0] == pytest.approx(a, rel=1e-9)
    assert c["H"][0] == pytest.approx(2 * K_S * a, rel=1e-9)
    dt_full = sim.checks["dt_rayleigh"]
    assert dt_full == pytest.approx(
        math.pi * R0 * math.sqrt(SS304["density"] / (soft * SS304["youngs_modulus"] /
                                 (2 * (1 + SS304["poisson_ratio"]))))
        / (0.1631 * SS304["poisson_ratio"] + 0.8766), rel=1e-12)


def test_line_law_load_exponent_matches_the_physics_notes(tmp_path):
    """Identical cylinders (d = 3.175 mm, L = 6.35 mm, 304 SS) at 0.049 and 4.9 N per contact:
    the notes give H_line = 1.6e-2 and 2.1e-2 W/K (exponent about 0.06) against the point law's
    2.1e-4 and 9.8e-4 W/K."""
    rs = 0.5 * R0
    out = {}
    for F in (0.049, 4.9):
        s = F / (math.pi * E_PAIR * L0)
        delta = s * (2 * math.log(4 * R0 / math.sqrt(4 * rs * s)) - 1.0)
        x = np.array([[0.020, 0.025], [0.020 + 2 * R0 - delta, 0.025]])
        d = particle_scene(tmp_path, np.array([[0.02, 0.025], [0.03, 0.025]]), [R0, R0],
                           **{"contact.normal": "line", "contact.conductance": "line"})
        sim = simulation(d)
        sim.set_state(x=x)
        c = sim.contacts()
        assert c["fn"][0] == pytest.approx(F, rel=1e-6)
        out[F] = c["H"][0]
    assert out[0.049] == pytest.approx(1.6e-2, rel=0.1)
    assert out[4.9] == pytest.approx(2.1e-2, rel=0.1)
    n = math.log(out[4.9] / out[0.049]) / math.log(100.0)
    assert 0.04 < n < 0.08


def test_line_law_bounce_restitution(tmp_path):
    """A free particle hits the bottom wall at 0.1 m/s under the line law: it rebounds with the
    scene's restitution within 10 % (its dashpot is the linear-spring calibration)."""
    e = 0.6
    d = particle_scene(tmp_path, np.array([[0.01, R0 * 1.0005]]), [R0],
                       material=dict(SS304, restitution=e),
                       stages=[{"kind": "heat", "mechanics": "coupled", "duration": 2e-4,
                                "series_every": 10}],
                       **{"contact.normal": "line", "contact.tangential": "none"})
    sim = simulation(d)
    sim.set_state(v=np.array([[0.0, -0.1]]))
    sim.run_stage("heat")
    vy = float(sim.particles()["v"][0, 1])
    assert vy > 0 and vy / 0.1 == pytest.approx(e, rel=0.1)


def test_f32_mechanics_runs_and_keeps_the_heat_balance(tmp_path):
    """precision.mechanics = "f32": positions are stored in f32, temperatures stay f64; a short
    coupled heat stage stays finite and the stored heat equals the wall heat."""
    d = particle_scene(tmp_path, _positions(False), R, np.array([300.0, 300.0, 400.0]),
                       walls={"bottom": {"thermal": "fixed", "temperature": 350.0}},
                       stages=[{"kind": "heat", "mechanics": "coupled", "duration": 2e-5,
                                "series_every": 10}],
                       **{"precision.mechanics": "f32", "contact.tangential": "none"})
    sim = simulation(d)
    sim.set_state(x=_positions(True))
    p = sim.particles()                              # in the precision they are stored in
    assert p["x"].dtype == p["v"].dtype == np.float32 and p["T"].dtype == np.float64
    h0 = sim.heat_stored()
    sim.run_stage("heat")
    p = sim.particles()
    assert np.all(np.isfinite(p["x"])) and np.all(np.isfinite(p["T"]))
    e = float(sim.walls()["heat_energy"].sum())
    assert e > 0 and sim.heat_stored() - h0 == pytest.approx(e, rel=1e-6)
