"""Friction, the load stage, wall switch-on times and the heat-step limits against theory.

* Rolling: a cylinder sliding on a wall with v0 and no spin decelerates at mu g while friction
  spins it up; it rolls when v = omega r, after t* = v0 / (3 mu g), at v = 2/3 v0 (solid
  cylinder, I = m r^2 / 2).
* Load: a frictionless bed pressed by the piston to F: the bottom wall carries F + weight
  (static equilibrium; the wall forces are recomputed from the overlaps on the host).
* on_at: a fixed-temperature wall passes no heat before its switch-on time on the heat clock.
* Explicit heat step: below the limit min_i C_i / sum_j H_ij it is accepted and stays within the
  maximum principle; above it a given step is refused, and when forced the blow-up is reported
  as a SimulationError, not as NaN output.
"""

import math

import numpy as np
import pytest

import tpd_taichi
from conftest import L0, R0, SS304, make_scene, particle_scene, simulation
from tpd_taichi.simulation import SimulationError

G = 9.80665


def test_sliding_cylinder_ends_rolling_at_two_thirds(tmp_path):
    mu, v0 = 0.3, 0.05
    x = np.array([[0.01, R0 + 1e-7]])
    d = particle_scene(tmp_path, x, [R0], width=0.04, height=0.02, gravity=G,
                       material=dict(SS304, friction=mu, restitution=0.2))
    sim = simulation(d)
    sim.step(20000)                         # settle onto the bottom wall (6.8 ms)
    p = sim.particles()
    assert abs(p["v"][0, 1]) < 1e-4
    sim.set_state(v=np.array([[v0, 0.0]]), omega=np.array([0.0]))
    t_star = v0 / (3 * mu * G)
    dt = sim.dt_mech
    n_star = int(t_star / dt)
    sim.step(n_star // 2)                   # half way: still slipping, v = v0 - mu g t
    p = sim.particles()
    t = (n_star // 2) * dt
    assert p["v"][0, 0] == pytest.approx(v0 - mu * G * t, rel=2e-3)
    assert p["omega"][0] * R0 == pytest.approx(-2 * mu * G * t, rel=2e-3)  # rolls to +x
    sim.step(2 * n_star)                    # well past t*: rolling without slip
    p = sim.particles()
    assert p["v"][0, 0] == pytest.approx(2.0 / 3.0 * v0, rel=1e-2)
    assert -p["omega"][0] * R0 == pytest.approx(p["v"][0, 0], rel=1e-2)


def test_load_stage_reaches_target_and_bottom_carries_it():
    load = 20.0  # N
    d = make_scene({"contact.tangential": "none", "particles.generate.nx": 6,
                    "particles.generate.ny": 4, "particles.radius_spread": 0.02,
                    "walls.top": {"mechanics": "piston", "load_N": load, "max_speed": 0.02},
                    "stages": [{"kind": "pack", "max_time": 0.1, "damping": 300.0},
                               {"kind": "load", "max_time": 0.1, "damping": 300.0,
                                "tolerance": 1e-3}]})
    sim = simulation(d)
    sim.run_stage("pack")
    info = sim.run_stage("load")
    assert info["converged"], info["reason"]
    wc = sim.wall_contacts()
    weight = sim.mass.sum() * G
    bottom = wc["fn"][wc["wall"] == 2].sum()
    top = wc["fn"][wc["wall"] == 3].sum()
    assert top == pytest.approx(load, rel=2e-3)
    assert bottom == pytest.approx(load + weight, rel=5e-3)
    assert sim.checks["biot_max"] == pytest.approx(
        max(2 * wc["a"].max() / (math.pi * R0), sim.checks["biot_max"]), rel=0.5)


def _heated_pair(tmp_path, T=(300.0, 300.0), **over):
    x = np.array([[0.01, R0 * 1.0001], [0.01 + 2 * R0 * 1.0001, R0 * 1.0001]])
    d = particle_scene(tmp_path, x, [R0, R0], list(T), width=0.03, height=0.02,
                       walls={"bottom": {"thermal": "fixed", "temperature": 400.0}}, **over)
    sim = simulation(d)
    x[:, 1] = R0 - 2e-6        # both press into the hot bottom wall
    x[1, 0] = 0.01 + 2 * R0 - 2e-6
    sim.set_state(x=x)
    return sim


def test_wall_switches_on_at_its_time(tmp_path):
    sim = _heated_pair(tmp_path, stages=[{"kind": "heat", "mechanics": "frozen",
                                          "duration": 100.0, "frames": 4}],
                       **{"walls.bottom.on_at": 50.0, "time.dt_heat": 1.0})
    seen = []
    sim.on_frame(lambda s, f: seen.append((f["heat_time"], f["T"].copy(),
                                           s.walls()["heat_energy"][2])))
    sim.run_stage("heat")
    first = [s for s in seen if s[0] < 50.0 - 1e-9]
    assert first, seen
    for _, T, q in first:                      # nothing flowed before the switch
        assert np.all(T == 300.0) and q == 0.0
    T_end = sim.particles()["T"]
    assert np.all(T_end > 300.0)
    assert sim.heat_stored() - sim.heat_capacity.sum() * 300.0 == pytest.approx(
        sim.walls()["heat_energy"][2], rel=1e-9)


def _limit(sim):
    c, wc = sim.contacts(), sim.wall_contacts()
    sumH = np.bincount(np.r_[c["i"], c["j"], wc["i"]], np.r_[c["H"], c["H"], wc["H"]],
                       minlength=sim.n)
    return float(np.min(sim.heat_capacity / sumH))


@pytest.mark.parametrize("factor", [0.9, 1.1, 2.5])
def test_explicit_heat_step_at_and_beyond_its_limit(tmp_path, factor):
    probe = _heated_pair(tmp_path)
    limit = _limit(probe)               # independent: from the reported contacts
    over = {"time.dt_heat": factor * limit}
    if factor > 2:
        over["time.force"] = True
    # unequal start temperatures excite the antisymmetric mode, the fastest one
    sim = _heated_pair(tmp_path, T=(300.0, 350.0),
                       stages=[{"kind": "heat", "mechanics": "frozen",
                                "duration": 200 * limit, "series_every": 10}], **over)
    if factor == 1.1:
        with pytest.raises(tpd_taichi.SceneError, match="time.dt_heat"):
            sim.run_stage("heat")
    elif factor == 0.9:
        sim.run_stage("heat")
        T = sim.particles()["T"]
        assert np.all((T >= 300.0) & (T <= 400.0))
        assert sim.checks["dt_heat_limit"] == pytest.approx(limit, rel=1e-9)
        assert T.min() > 399.0               # 200 limits: at the wall temperature
    else:
        with pytest.raises(SimulationError, match="maximum principle") as ei:
            sim.run_stage("heat")
        assert ei.value.particle in (0, 1) and ei.value.step > 0


def test_biot_warning_for_a_deep_contact(tmp_path):
    soft = dict(SS304, youngs_modulus=1e6)
    x = np.array([[0.01, 0.01], [0.01 + 2.2 * R0, 0.01]])
    d = particle_scene(tmp_path, x, [R0, R0], width=0.03, height=0.02, material=soft,
                       **{"contact.max_overlap": 0.2, "time.dt_heat": 1.0})
    sim = simulation(d)
    x[1, 0] = 0.01 + 2 * R0 - 0.1 * R0      # a/r = sqrt(0.05) = 0.22: Bi = 0.14
    sim.set_state(x=x)
    with pytest.warns(RuntimeWarning, match="Biot"):
        sim.run_stage("heat")
    assert sim.checks["biot_max"] == pytest.approx(2 * math.sqrt(0.05) / math.pi, rel=1e-9)


def test_particles_from_hdf5(tmp_path):
    h5py = pytest.importorskip("h5py")
    x = np.array([[0.01, 0.01], [0.02, 0.01], [0.015, 0.02]])
    r = np.array([R0, 0.9 * R0, 1.1 * R0])
    T = np.array([300.0, 310.0, 320.0])
    f = tmp_path / "bed.h5"
    with h5py.File(f, "w") as h:
        h["x"], h["r"], h["T"] = x, r, T
    d = particle_scene(tmp_path, x, r, width=0.03, height=0.03)
    d["particles"]["generate"]["file"] = str(f)
    sim = simulation(d)
    p = sim.particles()
    assert np.array_equal(p["x"], x) and np.array_equal(p["r"], r) and np.array_equal(p["T"], T)
    assert p["m"] == pytest.approx(SS304["density"] * math.pi * r ** 2 * L0, rel=1e-14)


def test_interrupted_run_leaves_readable_file(tmp_path):
    from tpd_taichi.io import info, read_frame

    d = make_scene({"stages": [{"kind": "heat", "mechanics": "coupled", "duration": 2e-4,
                                "frames": 5, "series_every": 20}]})
    out = tmp_path / "run.h5"
    sim = simulation(d, output=out)
    count = []

    def stop(s, f):
        count.append(1)
        if len(count) == 3:
            raise KeyboardInterrupt

    sim.on_frame(stop)
    with pytest.raises(KeyboardInterrupt):
        sim.run()
    text = info(out)
    assert "interrupted" in text
    fr = read_frame(out, -1)
    assert fr["x"].shape == (12, 2) and np.isfinite(fr["T"]).all()
