"""A Simulation built after another of the same shape reuses its compiled engine (the start-up
pool): the reused engine must behave exactly like a new one, whatever the first run left in
it (contact history, a loaded piston, heat sums, a failure)."""

import copy
import gc

import numpy as np
import pytest

from conftest import engine_of, make_scene, particle_scene, simulation
from tpd_taichi.simulation import SimulationError

FRICTIONAL = {  # pack, load with the piston, coupled heat: every kind of state gets written
    "particles.generate": {"kind": "hex", "nx": 6, "ny": 5, "spacing": 1.002, "jitter": 0.5},
    "walls.top": {"mechanics": "piston", "load_kg": 2.0},
    "stages": [{"kind": "pack", "max_time": 0.01, "damping": 200.0},
               {"kind": "load", "max_time": 0.01, "damping": 200.0},
               {"kind": "heat", "mechanics": "coupled", "duration": 0.002, "frames": 2}],
}


def _result(sim):
    p, w, c = sim.particles(), sim.walls(), sim.contacts()
    return dict(x=p["x"], v=p["v"], omega=p["omega"], T=p["T"], wall_force=w["force"],
                heat=w["heat_energy"], i=c["i"], j=c["j"], fn=c["fn"], ft=c["ft"],
                xi=c["xi"], H=c["H"], steps=np.array(sim.steps))


def _scene(**over):
    return make_scene(copy.deepcopy(FRICTIONAL), **over)


def _run(d):
    sim = simulation(d)
    sim.run()
    return sim, _result(sim)


def _first(d):
    """Run d once and drop the Simulation: its engine is left idle in the pool."""
    sim, first = _run(d)
    eng = engine_of(sim)
    del sim
    gc.collect()
    return first, eng


def _same(a, b):
    return all(np.array_equal(a[k], b[k]) for k in a)


def test_a_reused_engine_gives_the_result_of_a_new_one():
    d = _scene()
    first, eng = _first(d)
    # same shape, other state: a heavier load, hotter wall, longer heat
    other = _scene(**{"walls.top.load_kg": 5.0, "walls.bottom.temperature": 400.0})
    other["stages"][2]["duration"] = 0.004
    sim2, second = _run(other)
    assert engine_of(sim2) is eng, "the second Simulation did not reuse the pooled engine"
    assert not _same(first, second)
    del sim2
    gc.collect()
    sim3, third = _run(d)
    assert engine_of(sim3) is eng
    assert _same(first, third)


def test_an_engine_reused_after_a_failure_runs_clean():
    d = _scene()
    first, eng = _first(d)
    bad = _scene()
    bad["time"] = {"dt_mech": 3e-5, "force": True}  # about 50 Rayleigh times: blows up
    sim2 = simulation(bad)
    with pytest.raises(SimulationError):
        sim2.run()
    assert engine_of(sim2) is eng
    del sim2
    gc.collect()
    sim3, third = _run(d)
    assert engine_of(sim3) is eng and _same(first, third)


def test_two_live_simulations_never_share_an_engine():
    d = _scene()
    a, b = simulation(d), simulation(d)
    assert engine_of(a) is not engine_of(b)


# ------------------------------------------------------------------ beds of other sizes
# The engine's fields are sized to a capacity bucket and its kernels read the bed's count,
# box, gravity, skin and overlap limit at run time: a bed that differs only in those reuses
# the compiled engine, and must behave as if it had its own.
def test_a_bed_of_another_size_and_box_reuses_the_engine_and_leaves_it_clean():
    d = _scene()
    first, eng = _first(d)
    # 42 particles instead of 30, a wider box, another gravity and skin: the same engine
    other = _scene(**{"particles.generate.nx": 7, "particles.generate.ny": 6,
                      "box.width": 0.03, "gravity": 3.7, "neighbors.skin": 0.3})
    sim2, second = _run(other)
    assert engine_of(sim2) is eng, "a bed of another size did not reuse the pooled engine"
    assert len(second["x"]) == 42 and len(first["x"]) == 30
    assert sim2.walls()["position"][1] == 0.03  # this bed's box
    del sim2
    gc.collect()
    sim3, third = _run(d)  # back to the first bed: its own result, bit for bit
    assert engine_of(sim3) is eng and _same(first, third)


def _falling(tmp_path, n, g, width):
    """n cylinders in a row at mid-height, falling under g (m/s^2) from rest."""
    x0 = np.column_stack([np.linspace(0.1, 0.9, n) * width, np.full(n, 0.03)])
    d = particle_scene(tmp_path, x0, [1e-3] * n, width=width, height=0.05, gravity=g,
                       **{"time.dt_mech": 1e-6})
    return simulation(d), x0


@pytest.mark.parametrize("n, g, width", [(3, 9.80665, 0.04), (11, 1.62, 0.09), (2, 24.8, 0.02)])
def test_gravity_and_the_bed_size_are_read_at_run_time(tmp_path, n, g, width):
    # velocity Verlet is exact for a constant force: y = y0 - g t^2 / 2 for every particle,
    # with this bed's g and count, whichever bed the (shared) engine ran before
    sim, x0 = _falling(tmp_path, n, g, width)
    sim.step(2000)
    t = 2000 * 1e-6
    p = sim.particles()
    assert p["x"].shape == (n, 2)
    np.testing.assert_allclose(p["x"][:, 1], x0[:, 1] - 0.5 * g * t * t, rtol=0, atol=1e-13 * 2000)
    np.testing.assert_array_equal(p["x"][:, 0], x0[:, 0])


def test_the_frozen_network_is_kept_for_the_next_bed_and_grows_when_needed():
    frozen = copy.deepcopy(FRICTIONAL)
    frozen["stages"][2] = {"kind": "heat", "mechanics": "frozen", "duration": 0.5, "frames": 2}
    d = make_scene(copy.deepcopy(frozen))
    first, eng = _first(d)
    # more particles, more contacts than the first network holds: it grows, the engine stays
    sim2, second = _run(make_scene(copy.deepcopy(frozen), **{"particles.generate.nx": 12,
                                                            "particles.generate.ny": 5}))
    assert engine_of(sim2) is eng and len(second["i"]) > len(first["i"])
    del sim2
    gc.collect()
    sim3, third = _run(d)
    assert engine_of(sim3) is eng and _same(first, third)
