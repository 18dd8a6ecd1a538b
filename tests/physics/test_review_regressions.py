"""Regressions for defects found in review (each test failed before its fix)."""

import numpy as np
import pytest

import tpd_taichi
from conftest import R0, SS304, make_scene, particle_scene, simulation
from tpd_taichi.cli import main
from tpd_taichi.simulation import SimulationError


def test_priming_does_not_advance_the_tangential_spring(tmp_path):
    """After set_state and one step the Mindlin spring holds exactly v_t dt (not 2 v_t dt)."""
    x = np.array([[0.01, 0.01], [0.01 + 2.01 * R0, 0.01]])
    d = particle_scene(tmp_path, x, [R0, R0], width=0.03, height=0.02,
                       material=dict(SS304, friction=10.0, restitution=1.0))
    sim = simulation(d)
    x[1, 0] = 0.01 + 2 * R0 - 1e-7                    # touching along x
    u = 1e-3
    sim.set_state(x=x, v=np.array([[0.0, u], [0.0, 0.0]]))
    sim.step(1)
    c = sim.contacts()
    assert c["i"].tolist() == [0] and c["j"].tolist() == [1]
    # n from 1 to 0 is -x, t = (-n_y, n_x) = (0, -1): v_t = -u
    assert c["xi"][0] == pytest.approx(-u * sim.dt_mech, rel=1e-9)


def test_failure_names_the_exact_step(tmp_path):
    """Two soft disks driven together: the overlap exceeds 5 % of r during step 11."""
    dt = 1e-6
    v = 0.05 * R0 / (2 * 10.5 * dt)
    x = np.array([[0.01, 0.01], [0.01 + 2 * R0 * (1 + 1e-9), 0.01]])
    d = particle_scene(tmp_path, x, [R0, R0], width=0.03, height=0.02,
                       material=dict(SS304, youngs_modulus=1e3), **{"time.dt_mech": dt})
    sim = simulation(d)
    sim.set_state(v=np.array([[v, 0.0], [-v, 0.0]]))
    with pytest.raises(SimulationError, match="overlap") as ei:
        sim.step(50)
    assert ei.value.step == 11 and ei.value.particle in (0, 1)
    assert ei.value.time == pytest.approx(11 * dt)


def test_neighbour_overflow_is_a_scene_error(tmp_path):
    d = make_scene({"neighbors.capacity": 4, "neighbors.skin": 2.0})
    with pytest.raises(tpd_taichi.SceneError, match="neighbors.capacity"):
        simulation(d)


def test_hdf5_particles_with_mismatched_shapes(tmp_path):
    h5py = pytest.importorskip("h5py")
    f = tmp_path / "bad.h5"
    with h5py.File(f, "w") as h:
        h["x"], h["r"] = np.array([[0.01, 0.01], [0.02, 0.01]]), np.array([R0])
    d = particle_scene(tmp_path, np.zeros((1, 2)) + 0.01, [R0])
    d["particles"]["generate"]["file"] = str(f)
    with pytest.raises(tpd_taichi.SceneError, match=r"particles.generate.file.*shape"):
        tpd_taichi.Scene.from_dict(d) and simulation(d)


def test_validate_refuses_a_step_above_the_rayleigh_time(tmp_path, capsys):
    import tomli_w

    d = make_scene({"time.dt_mech": 1e-3})
    p = tmp_path / "big_step.toml"
    p.write_text(tomli_w.dumps(d))
    assert main(["validate", str(p)]) == 2
    assert "time.dt_mech" in capsys.readouterr().err


def test_names_with_slashes_are_rejected():
    d = make_scene({"stages": [{"kind": "pack", "name": "a/b"}]})
    with pytest.raises(tpd_taichi.SceneError, match=r"stages\[0\].name"):
        tpd_taichi.Scene.from_dict(d)


def test_positions_that_overflow_the_neighbour_list_are_refused_by_set_state(tmp_path):
    """set_state(x=...) builds the list at once (on the serial path inside the step kernel),
    so that positions the list cannot hold are a SimulationError naming the capacity there,
    not later in whatever reads the list: 9 disks 7 r apart (none within the reach of
    2 r + a skin of 2 r), then moved 1.99 r apart: disk 0 has 5 within reach, capacity 4."""
    g = np.arange(3.0)
    grid = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    d = particle_scene(tmp_path, 0.005 + 7 * R0 * grid, [R0] * 9, width=0.03, height=0.03,
                       **{"neighbors.capacity": 4, "neighbors.skin": 2.0})
    sim = simulation(d)
    assert len(sim.neighbors()["i"]) == 0
    with pytest.raises(SimulationError, match="neighbors.capacity"):
        sim.set_state(x=0.005 + 1.99 * R0 * grid)
