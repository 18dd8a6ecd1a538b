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


@pytest.mark.parametrize("parallel", [False, True])
def test_every_2d_contact_counts_once_with_its_reaction(parallel):
    """Per cylinder, the force, torque and heat flow of a 2-D force pass equal the sums, taken
    here in NumPy, of the contact listing (each pair once: +(fn + fd) n + ft t on i and the
    opposite on j, t = (-n_y, n_x); torque -r ft on both; q into i and -q into j) and of the
    wall contacts, plus gravity; on the serial path and on the parallel one (the pass sweeps
    slabs of cells; this column of 30 rows gives each thread several). Mixed radii, springs
    loaded, some contacts sliding."""
    from conftest import check_force_pass_against_listings
    d = _scene(2, **{"particles.generate": {"kind": "hex", "nx": 4, "ny": 30, "spacing": 1.002,
                                            "jitter": 0.5},
                     "particles.radius_spread": 0.05, "contact.max_overlap": 0.3})
    sim = tp.Simulation(tp.Scene.from_dict(d))
    if parallel:
        launch_parallel(sim)
    rng = np.random.default_rng(7)
    p = sim.particles()
    x = p["x"] * 0.94                               # neighbours overlap; some touch walls
    x[:, 1] -= (x[:, 1] - p["r"]).min() + 0.005 * p["r"].min()  # the lowest press on the floor
    sim.set_state(x=x, v=rng.normal(0, 0.02, x.shape), omega=rng.normal(0, 5.0, sim.n),
                  T=rng.uniform(300.0, 360.0, sim.n))
    sim.step(10, heat=True)        # springs loaded, some contacts sliding
    c, w = check_force_pass_against_listings(sim)
    assert len(c["i"]) > sim.n and np.abs(c["ft"]).max() > 0 and len(w["i"]) > 0
    assert np.any(np.abs(c["ft"]) >= 0.999 * 0.3 * (c["fn"] + c["fd"]))   # some slide


@pytest.mark.parametrize("dim", DIMS)
def test_checkpoint_moves_between_half_and_full_lists(dim):
    """A CPU run keeps each pair once (a half list), a GPU run both directions (a full list);
    a checkpoint of either restores into the other. Restored into a full-list engine, a
    half-list state lists the same contacts with the same springs and steps on like the
    original to round-off (the sums come in another order); halved again, it steps on bit
    for bit like the original."""
    from conftest import restored_copy
    a = tp.Simulation(tp.Scene.from_dict(_scene(dim)))
    x = a.particles()["x"] * (1.0 - 3e-3)
    rng = np.random.default_rng(5)
    a.set_state(x=x, v=rng.normal(0.0, 0.05, x.shape), T=np.linspace(300.0, 360.0, a.n))
    a.step(20, heat=True)                     # springs loaded
    b = restored_copy(a, full_list=True)
    c = restored_copy(b)
    ca, cb = a.contacts(), b.contacts()
    assert len(ca["i"]) > a.n and np.abs(ca["xi"]).max() > 0
    for k in ("i", "j", "xi", "ft", "q"):
        np.testing.assert_allclose(cb[k], ca[k], rtol=1e-12, atol=1e-15 * np.abs(ca[k]).max(),
                                   err_msg=k)
    for s in (a, b, c):
        s.step(200, heat=True)
    pa, pb, pc = (s.particles() for s in (a, b, c))
    for k in ("x", "v", "omega", "T"):
        np.testing.assert_array_equal(pc[k], pa[k], err_msg=k)
        np.testing.assert_allclose(pb[k], pa[k], rtol=1e-9, atol=1e-12 * np.abs(pa[k]).max(),
                                   err_msg=k)


@pytest.mark.parametrize("dim", DIMS)
def test_interleaved_fields_step_like_a_field_each_bit_for_bit(dim):
    """On the CPU the fields the pair loop reads for each neighbour are interleaved per
    particle (engine.AOS_LAYOUT); a GPU keeps a field each. Only the memory layout differs:
    the same bed stepped with either layout ends in the same state, bit for bit."""
    from conftest import engine_flags

    sims = []
    for layout in (None, False):
        with engine_flags(AOS_LAYOUT=layout):
            sims.append(tp.Simulation(tp.Scene.from_dict(_scene(dim))))
    # x and r share a cell of one dense node when interleaved, not when a field each
    same = [s.engine.x.snode.parent()._id == s.engine.r.snode.parent()._id for s in sims]
    assert same == [True, False]
    x = sims[0].particles()["x"] * (1.0 - 3e-3)
    v = np.random.default_rng(7).normal(0.0, 0.05, x.shape)
    T0 = np.linspace(300.0, 360.0, sims[0].n)
    for sim in sims:
        sim.set_state(x=x, v=v, T=T0)
    # the pair loop has work: most particles touch at the start (the 3-D bed flies apart
    # within the 200 steps, 9 contacts of 64 spheres left at the end)
    assert len(sims[0].contacts()["i"]) > sims[0].n // 2
    for sim in sims:
        sim.step(200, heat=True)
    a, b = (s.particles() for s in sims)
    assert np.abs(a["T"] - T0).max() > 1e-9  # heat flowed (1e-6 to 1e-5 K; round-off 6e-14)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_half_list_checkpoint_too_full_for_a_full_list_engine_names_the_key():
    """A half-list checkpoint whose pairs fit neighbors.capacity in one direction but not in
    both (a GPU resuming a CPU run at a tight capacity) is refused with the key to raise: a
    hex bed compressed after its start, 3 later neighbours per cylinder against 6 in all."""
    from conftest import restored_copy
    d = _scene(2, **{"neighbors.capacity": 4,
                     "particles.generate": {"kind": "hex", "nx": 12, "ny": 8, "spacing": 1.8,
                                            "jitter": 0.0}})
    a = tp.Simulation(tp.Scene.from_dict(d))
    x = a.particles()["x"]
    a.set_state(x=x * (0.999 / 1.8))   # a lattice of overlapping cylinders: 6 neighbours each
    assert len(a.contacts()["i"]) > 2 * a.n
    with pytest.raises(ValueError, match=r"needs \d+ slots.*raise neighbors\.capacity"):
        restored_copy(a, full_list=True)
