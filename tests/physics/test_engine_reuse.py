"""A Simulation built after another of the same shape reuses its compiled engine (the start-up
pool): the reused engine must behave exactly like a new one, whatever the first run left in
it (contact history, a loaded piston, heat sums, a failure)."""

import copy
import gc

import numpy as np
import pytest

from conftest import engine_of, make_scene, simulation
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
