"""The parallel launch path (one parallel kernel per step, taken by large beds) against the
serial one (many steps per launch), for coupled DEM + heat, FIRE minimisation and a failure
report. Both run the same arithmetic in the same order; in 2-D the state is the same bit for bit.
In 3-D the two kernels agree to round-off only: Taichi compiles with fast-math, and LLVM
contracts the vector arithmetic of the two kernels into fused multiply-adds differently."""

import numpy as np
import pytest

import tpd_taichi as tp
from conftest import launch_parallel, make_scene


def _scene(dim: int, **kw) -> dict:
    gen = ({"kind": "hex", "nx": 12, "ny": 8, "spacing": 1.002, "jitter": 0.5} if dim == 2 else
           {"kind": "fcc", "nx": 4, "ny": 4, "nz": 4, "spacing": 1.002, "jitter": 0.3})
    d = make_scene({"dimension": dim, "particles.generate": gen,
                    "stages": [{"kind": "heat", "mechanics": "coupled", "duration": 1e-3}]}, **kw)
    if dim == 3:
        d["particles"].pop("length")
    return d


def _pair(dim: int, **kw):
    out = []
    for parallel in (False, True):
        sim = tp.Simulation(tp.Scene.from_dict(_scene(dim, **kw)))
        if parallel:
            launch_parallel(sim)
        out.append(sim)
    return out


def _same(a: dict, b: dict, dim: int = 2) -> None:
    for k in a:  # NaN (an insulated wall's temperature) equals NaN here
        if dim == 2 or not np.issubdtype(np.asarray(a[k]).dtype, np.floating):
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        else:
            np.testing.assert_allclose(a[k], b[k], rtol=1e-9, atol=1e-12 * np.abs(a[k]).max(),
                                       err_msg=k)


# the 3-D cases compile the parallel 3-D kernels (about a minute of CPU): slow
DIMS = [2, pytest.param(3, marks=pytest.mark.slow)]


@pytest.mark.parametrize("dim", DIMS)
def test_parallel_coupled_steps_equal_serial(dim):
    sims = _pair(dim)
    x = sims[0].particles()["x"] * (1.0 - 3e-4)   # every lattice neighbour overlaps a little
    v = np.random.default_rng(3).normal(0.0, 0.05, x.shape)
    for sim in sims:
        sim.set_state(x=x, v=v, T=np.linspace(300.0, 360.0, sim.n))
        sim.step(400, heat=True)       # the bed springs apart, collides and conducts
    a, b = (s.particles() for s in sims)
    assert np.ptp(a["T"]) > 0 and np.abs(a["v"]).max() > 0
    _same(a, b, dim)
    _same(sims[0].walls(), sims[1].walls(), dim)
    ca, cb = (s.contacts() for s in sims)
    assert len(ca["i"]) > 0
    _same(ca, cb, dim)


@pytest.mark.parametrize("dim", DIMS)
def test_parallel_fire_equals_serial(dim):
    d = {"stages": [{"kind": "pack", "method": "fire", "max_time": 2e-3}]}
    sims = _pair(dim, **d)
    for sim in sims:
        sim.run()
    _same(sims[0].particles(), sims[1].particles(), dim)


def test_parallel_failure_names_the_same_step_and_particle():
    sims = _pair(2)
    for sim in sims:
        v = np.zeros((sim.n, 2))
        v[5] = (0.0, -60.0)            # particle 5 is thrown into its neighbour below
        sim.set_state(v=v)
    errs = []
    for sim in sims:
        with pytest.raises(tp.SimulationError) as e:
            sim.step(2000)
        errs.append(e.value)
    assert (errs[0].step, errs[0].particle) == (errs[1].step, errs[1].particle)
    assert errs[0].step > 1
    _same(sims[0].particles(), sims[1].particles())  # both stopped after the same step
