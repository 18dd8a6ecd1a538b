"""Heat balance of an open bed (bottom wall fixed hot, the others insulated): the change of
the stored heat sum C_i T_i equals the heat the wall passed, for a coupled and a frozen stage.
Also: the contact list of a moving bed equals the brute-force touching pairs.

The bed is a compressed hex lattice (every neighbour pair and every bottom particle overlaps
by about 2e-4 r), set after construction because the initial packing may not overlap.
Temperatures start at 1 K against a 1001 K wall: the equations are linear, and a low base
keeps the round-off of sum C T far below the (small) heat passed in a short coupled stage.
"""

import math

import numpy as np
import pytest

from conftest import R0, SS304, particle_scene, simulation
from tpd_taichi.neighbors import brute_force_pairs

NX, NY = 5, 3
HW0 = math.inf  # wall conductance of the compressed bed, set by the coupled-stage test
T0, TW = 1.0, 1001.0
DT_MECH, N_COUPLED = 3e-7, 400
DT_HEAT, N_FROZEN = 5.0, 300


def lattice(scale):
    r = R0 * (1 + 1e-4 * np.random.default_rng(3).uniform(-1, 1, NX * NY))
    s = 2 * R0 * scale
    dy = s * math.sqrt(3) / 2
    x = []
    for q in range(NX * NY):
        row, col = divmod(q, NX)
        x.append([2 * R0 + col * s + (row % 2) * s / 2, 0.0 + row * dy])
    x = np.array(x)
    x[:, 1] += np.where(np.arange(NX * NY) < NX, r * scale, R0 * scale)  # bottom row on the wall
    return x, r


@pytest.fixture(scope="module")
def bed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bed")
    x_free, r = lattice(1.002)
    d = particle_scene(
        tmp, x_free, r, np.full(len(r), T0), width=0.03, height=0.03,
        walls={"bottom": {"thermal": "fixed", "temperature": TW}},
        stages=[{"kind": "heat", "name": "coupled", "mechanics": "coupled",
                 "duration": DT_MECH * N_COUPLED, "series_every": 50},
                {"kind": "heat", "name": "frozen", "mechanics": "frozen",
                 "duration": DT_HEAT * N_FROZEN}],
        **{"time.dt_mech": DT_MECH, "time.dt_heat": DT_HEAT})
    sim = simulation(d)
    x, _ = lattice(1 - 2e-4)
    sim.set_state(x=x)
    return sim


def _touching(sim):
    p = sim.particles()
    return brute_force_pairs(p["x"], p["r"], 0.0)


def test_compressed_lattice_is_connected(bed):
    i, j = _touching(bed)
    # hex lattice, NY rows of NX: (NX - 1) NY in-row pairs, (2 NX - 1)(NY - 1) between rows
    assert len(i) == (NX - 1) * NY + (2 * NX - 1) * (NY - 1)
    w = bed.wall_contacts()
    assert sorted(w["i"].tolist()) == list(range(NX)) and set(w["wall"].tolist()) == {2}


def test_coupled_stage_heat_balance(bed):
    global HW0
    HW0 = bed.wall_contacts()["H"].sum()
    h0 = bed.heat_stored()
    e0 = bed.walls()["heat_energy"].copy()
    info = bed.run_stage("coupled")
    assert info["steps"] == N_COUPLED
    gained = bed.heat_stored() - h0
    wall = bed.walls()["heat_energy"] - e0
    assert np.all(wall[[0, 1, 3]] == 0.0)
    assert wall[2] > 0
    assert gained == pytest.approx(wall.sum(), rel=1e-9)
    # bounded by the initial wall conductance (the bottom row springs off the wall): H_w dT t
    assert wall[2] < HW0 * (TW - T0) * DT_MECH * N_COUPLED


def test_contacts_equal_brute_force_after_motion(bed):
    p = bed.particles()
    assert np.abs(p["x"] - lattice(1 - 2e-4)[0]).max() > 1e-8   # the bed did move
    bi, bj = _touching(bed)
    c = bed.contacts()
    assert np.array_equal(c["i"], bi) and np.array_equal(c["j"], bj)
    nb = bed.neighbors()                                        # the Verlet list covers them
    assert set(zip(bi.tolist(), bj.tolist())) <= set(zip(nb["i"].tolist(), nb["j"].tolist()))
    # and holds exactly the pairs within the skin (0.3 mean radii) where it was last built
    assert nb["skin"] == pytest.approx(0.3 * p["r"].mean(), rel=1e-12)
    si, sj = brute_force_pairs(nb["x_ref"], p["r"], nb["skin"])
    assert np.array_equal(nb["i"], si) and np.array_equal(nb["j"], sj)


def test_frozen_stage_heat_balance(bed):
    x, _ = lattice(1 - 2e-4)          # compress again (the coupled stage let it spring apart)
    bed.set_state(x=x, v=np.zeros((bed.n, 2)), omega=np.zeros(bed.n))
    h0 = bed.heat_stored()
    e0 = bed.walls()["heat_energy"].copy()
    T_before = bed.particles()["T"]
    info = bed.run_stage("frozen")
    assert info["steps"] == N_FROZEN
    gained = bed.heat_stored() - h0
    wall = bed.walls()["heat_energy"] - e0
    assert np.all(wall[[0, 1, 3]] == 0.0)
    assert gained > 0.01 * bed.heat_capacity.sum() * (TW - T0)  # a real change
    assert gained == pytest.approx(wall.sum(), rel=1e-9)
    T = bed.particles()["T"]
    # maximum principle and monotone heating (Euler below the stability limit)
    assert np.all(T >= T_before - 1e-12) and np.all(T <= TW)
    assert T[:NX].mean() > T[-NX:].mean()          # the bottom row is the hottest


# ------------------------------------------------------- regressions (bugs found and fixed)
def test_frozen_stage_with_trailing_rattler(tmp_path):
    r = np.array([R0, R0, R0])
    x = np.array([[0.01, R0 * 1.001], [0.01 + 2.1 * R0, R0 * 1.001], [0.03, 0.02]])
    # 0 and 1 will touch (and the wall); particle 2, the last one, touches nothing
    d = particle_scene(tmp_path, x, r, [300.0] * 3, width=0.04, height=0.04,
                       walls={"bottom": {"thermal": "fixed", "temperature": 400.0}},
                       stages=[{"kind": "heat", "mechanics": "frozen", "duration": 10.0}])
    sim = simulation(d)
    x[:2, 1] = R0 - 1e-6
    x[1, 0] = 0.01 + 2 * R0 - 1e-6
    sim.set_state(x=x)
    assert len(sim.contacts()["i"]) == 1
    sim.run_stage("heat")
    T = sim.particles()["T"]
    assert T[0] > 300.0 and T[1] > 300.0 and T[2] == 300.0


def _insulated_pair(tmp_path, stage: dict, **over):
    """Two touching particles at 300 and 400 K, every wall insulated, after a 101 s frozen heat
    stage: (sim, heat stored before in J, H by hand in W/K, C by hand in J/K)."""
    r = np.array([R0, 1.3 * R0])
    x = np.array([[0.02, 0.02], [0.02 + 2.3 * R0 + 0.1 * R0, 0.02]])
    d = particle_scene(tmp_path, x, r, [300.0, 400.0], width=0.05, height=0.05,
                       stages=[{"kind": "heat", "mechanics": "frozen", "duration": 101.0,
                                **stage}], **over)
    sim = simulation(d)
    x[1, 0] = 0.02 + 2.3 * R0 - 1e-6
    sim.set_state(x=x)
    h0 = sim.heat_stored()
    sim.run_stage("heat")
    C = SS304["density"] * math.pi * r ** 2 * 6.35e-3 * SS304["heat_capacity"]
    d_real = r.sum() - abs(x[1, 0] - x[0, 0])
    H = 2 * SS304["conductivity"] * math.sqrt(r[0] * r[1] / r.sum() * d_real)
    return sim, h0, H, C


def test_adiabatic_pair_all_walls_insulated(tmp_path):
    """Two particles, every wall insulated: sum C T constant, dT decays as explicit Euler."""
    sim, h0, H, C = _insulated_pair(tmp_path, {}, **{"time.dt_heat": 1.0})
    T = sim.particles()["T"]
    assert T[1] - T[0] == pytest.approx(100.0 * (1 - H * (1 / C[0] + 1 / C[1])) ** 101, rel=1e-12)
    assert sim.heat_stored() == pytest.approx(h0, rel=1e-13)
    assert np.all(sim.walls()["heat_energy"] == 0.0)


def test_adiabatic_pair_exponential_is_exact(tmp_path):
    """The same insulated pair with the exponential integrator: the exact solution,
    T1 - T0 = 100 K exp(-H (1/C0 + 1/C1) t), sum C T constant (a zero mode: A is singular)."""
    sim, h0, H, C = _insulated_pair(tmp_path, {"integrator": "exponential",
                                               "krylov_tolerance": 1e-12})
    T = sim.particles()["T"]
    assert T[1] - T[0] == pytest.approx(100.0 * math.exp(-H * (1 / C[0] + 1 / C[1]) * 101.0),
                                        rel=1e-10)
    assert sim.heat_stored() == pytest.approx(h0, rel=1e-13)
    assert np.all(sim.walls()["heat_energy"] == 0.0)
