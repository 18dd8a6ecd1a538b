"""Spheres in 3-D against closed forms: the pair law and two-sphere heat relaxation (exact
discrete solution), free fall, the Hertz bounce (restitution and contact time, exact for
spheres), a sphere sliding on the floor until it rolls at 5/7 of v0, the piston with the
bottom wall carrying load + weight, the open-bed heat balance, the 3-D Mindlin contact
output, and the stability checks that carry over from 2-D.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import tpd_taichi
from conftest import (R0, SS304, check_force_pass_against_listings, launch_parallel,
                      make_scene, particle_scene, restored_copy, simulation)
from tpd_taichi.contact import damping_coefficient
from tpd_taichi.scene import SceneError
from tpd_taichi.simulation import SimulationError

E, NU, RHO, CP, K = (SS304[k] for k in ("youngs_modulus", "poisson_ratio", "density",
                                        "heat_capacity", "conductivity"))
E_STAR = E / (2.0 * (1.0 - NU ** 2))          # identical solids (and a wall of the same steel)
G = E / (2.0 * (1.0 + NU))
G_STAR = 1.0 / (2.0 * (2.0 - NU) / G)
BOX = 0.05


def sphere_mass(r):
    return RHO * 4.0 / 3.0 * math.pi * np.asarray(r) ** 3


def _scene3(**over) -> dict:
    """A small fcc bed of steel spheres (5 x 5 x 4) with a hot bottom."""
    d = make_scene({"dimension": 3, "particles.generate": {"kind": "fcc", "nx": 5, "ny": 5,
                                                           "nz": 4, "spacing": 1.002,
                                                           "jitter": 0.5}})
    d["particles"].pop("length")
    for k, v in over.items():
        from conftest import deep_update
        deep_update(d, {k: v})
    return d


# ------------------------------------------------------------------ two spheres, heat
R2 = np.array([R0, 1.3 * R0])
DELTA = 1.5e-6
DT_HEAT, NSTEPS = 2.0, 151


def _pair_x(gap):
    x0 = np.array([0.02, 0.024, 0.026])
    d = np.array([2.0, 1.0, 2.0]) / 3.0                  # an oblique line of centres
    return np.array([x0, x0 + d * (R2.sum() + gap)])


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pair3")
    d = particle_scene(tmp, _pair_x(0.1 * R0), R2, np.array([300.0, 400.0]), width=BOX,
                       depth=BOX, height=BOX,
                       stages=[{"kind": "heat", "mechanics": "frozen",
                                "duration": DT_HEAT * NSTEPS, "frames": 0}],
                       **{"time.dt_heat": DT_HEAT})
    sim = simulation(d)
    sim.set_state(x=_pair_x(-DELTA))
    out = dict(sim=sim, c=sim.contacts(), w=sim.wall_contacts(), heat0=sim.heat_stored(),
               x=sim.particles()["x"])
    sim.run_stage("heat")
    out.update(T=sim.particles()["T"], heat1=sim.heat_stored(), dt=sim.checks["dt_heat"])
    return out


def test_sphere_mass_and_heat_capacity(pair):
    sim = pair["sim"]
    np.testing.assert_allclose(sim.particles()["m"], sphere_mass(R2), rtol=1e-14)
    np.testing.assert_allclose(sim.heat_capacity, sphere_mass(R2) * CP, rtol=1e-14)


def test_pair_contact_is_hertz_for_spheres(pair):
    c, x = pair["c"], pair["x"]
    assert len(c["i"]) == 1 and len(pair["w"]["i"]) == 0
    delta = R2.sum() - np.linalg.norm(x[1] - x[0])
    assert delta == pytest.approx(DELTA, rel=1e-6)
    r_star = R2[0] * R2[1] / R2.sum()
    assert c["fn"][0] == pytest.approx(4.0 / 3.0 * E_STAR * math.sqrt(r_star) * delta ** 1.5,
                                       rel=1e-9)
    a = math.sqrt(r_star * delta)                      # exact for spheres
    assert c["a"][0] == pytest.approx(a, rel=1e-9)
    assert c["H"][0] == pytest.approx(2.0 * K * a, rel=1e-9)
    assert c["ft"].shape == (1, 3) and np.all(c["ft"] == 0.0)


def test_two_sphere_relaxation_exact_discrete(pair):
    c = pair["c"]
    C = sphere_mass(R2) * CP
    H, dt = c["H"][0], pair["dt"]
    assert dt == pytest.approx(DT_HEAT, rel=1e-12)
    n = round(DT_HEAT * NSTEPS / dt)
    dT = 100.0 * (1.0 - H * dt * (1.0 / C[0] + 1.0 / C[1])) ** n
    total = C[0] * 300.0 + C[1] * 400.0
    T1 = (total - C[1] * dT) / C.sum()
    np.testing.assert_allclose(pair["T"], [T1, T1 + dT], rtol=1e-11)
    assert pair["heat1"] == pytest.approx(pair["heat0"], rel=1e-13)
    assert dT < 90.0  # heat did flow


# ------------------------------------------------------------------ motion
def _one(tmp, x, v=None, omega=None, gravity=0.0, material=None, **over):
    d = particle_scene(tmp, np.array([[0.02, 0.02, 0.02]]), np.array([R0]), width=0.04,
                       depth=0.04, height=0.04, gravity=gravity, material=material,
                       stages=[{"kind": "heat", "mechanics": "frozen", "duration": 1.0}],
                       **over)
    sim = simulation(d)
    sim.set_state(x=np.array([x]), v=None if v is None else np.array([v]),
                  omega=None if omega is None else np.array([omega]))
    return sim


def test_free_fall_is_exact(tmp_path):
    sim = _one(tmp_path, [0.02, 0.02, 0.03], gravity=9.81)
    n = 2000
    sim.step(n)
    t = n * sim.dt_mech
    p = sim.particles()
    assert p["x"][0, 2] == pytest.approx(0.03 - 0.5 * 9.81 * t * t, rel=1e-12)
    assert p["v"][0, 2] == pytest.approx(-9.81 * t, rel=1e-10)
    assert p["x"][0, 0] == 0.02 and p["x"][0, 1] == 0.02


def _bounce(tmp_path, restitution, v0=0.5):
    mat = dict(SS304, restitution=restitution)
    sim = _one(tmp_path, [0.02, 0.02, R0 + 2e-6], v=[0.0, 0.0, -v0], material=mat,
               **{"time.mech_fraction": 0.02})
    touching, steps = [], 0
    while steps < 20000:
        sim.step(1)
        steps += 1
        touching.append(len(sim.wall_contacts()["i"]) > 0)
        if touching[-1] is False and any(touching):
            break
    k = np.flatnonzero(touching)
    return sim, (k[-1] - k[0] + 1) * sim.dt_mech, sim.particles()["v"][0, 2] / v0


def test_hertz_bounce_contact_time_of_a_sphere(tmp_path):
    v0 = 0.5
    sim, t_c, e = _bounce(tmp_path, 1.0, v0)
    m = sphere_mass(R0)
    t_hertz = 2.8683 * (m ** 2 / (R0 * E_STAR ** 2 * v0)) ** 0.2   # m* = m, R* = r at a wall
    assert t_c == pytest.approx(t_hertz, abs=2.0 * sim.dt_mech, rel=5e-3)
    assert e == pytest.approx(1.0, abs=1e-3)


def test_bounce_restitution_of_a_sphere(tmp_path):
    _, _, e = _bounce(tmp_path, 0.5)
    assert e == pytest.approx(0.5, rel=1e-2)


def test_sliding_sphere_ends_rolling_at_five_sevenths(tmp_path):
    g, mu, v0 = 9.81, SS304["friction"], 0.05
    m = sphere_mass(R0)
    delta_eq = (m * g / (4.0 / 3.0 * E_STAR * math.sqrt(R0))) ** (2.0 / 3.0)
    sim = _one(tmp_path, [0.005, 0.02, R0 - delta_eq], v=[v0, 0.0, 0.0], gravity=g)
    t_slip = 2.0 * v0 / (7.0 * mu * g)                 # sliding ends when v = r omega
    sim.step(int(2.0 * t_slip / sim.dt_mech))
    p = sim.particles()
    v, w = p["v"][0], p["omega"][0]
    assert v[0] == pytest.approx(5.0 / 7.0 * v0, rel=1e-2)
    assert w[1] * R0 == pytest.approx(v[0], rel=1e-2)  # rolling without slip about +y
    assert abs(v[1]) < 1e-9 and abs(w[0]) < 1e-6 and abs(w[2]) < 1e-6


# ------------------------------------------------------------------ beds
def test_piston_target_and_bottom_carries_load_plus_weight():
    """The servo holds the piston force at its target and the bed is in vertical balance: the
    bottom wall carries load + weight less what friction hangs on the four side walls."""
    d = _scene3(**{"walls.top": {"mechanics": "piston", "load_N": 3.0},
                   "stages": [{"kind": "pack", "max_time": 0.02, "damping": 100.0},
                              {"kind": "load", "max_time": 0.02, "damping": 100.0,
                               "tolerance": 0.005}]})
    sim = simulation(d)
    sim.run_stage("pack")
    sim.run_stage("load")
    f = sim.walls()["force"]
    assert sim.walls()["names"] == ("left", "right", "front", "back", "bottom", "top")
    assert -f[5, 2] == pytest.approx(3.0, rel=5e-3)
    assert f[4, 2] + f[:4, 2].sum() == pytest.approx(3.0 + sim.weight, rel=1e-2)
    assert f[4, 2] > 0.9 * (3.0 + sim.weight)
    c = sim.contacts()
    assert 2 * len(c["i"]) / sim.n > 3.0          # a connected bed


def test_open_bed_heat_balance():
    d = _scene3(**{"stages": [{"kind": "pack", "max_time": 0.01, "damping": 300.0},
                              {"kind": "heat", "duration": 500.0, "frames": 2,
                               "integrator": "crank_nicolson", "cg_tolerance": 1e-12}]})
    sim = simulation(d)
    sim.run_stage("pack")
    h0, e0 = sim.heat_stored(), sim.walls()["heat_energy"].sum()
    sim.run_stage("heat")
    gained = sim.heat_stored() - h0
    wall = sim.walls()["heat_energy"].sum() - e0
    assert wall > 0
    assert gained == pytest.approx(wall, rel=1e-9)


def test_mindlin_contact_output_in_3d():
    """Every contact of a loaded frictional bed with residual velocities against the law by
    hand: the spring rotated into the tangent plane, its dashpot and the Coulomb cap."""
    d = _scene3(**{"walls.top": {"mechanics": "piston", "load_N": 3.0},
                   "stages": [{"kind": "pack", "max_time": 0.01, "damping": 300.0},
                              {"kind": "load", "max_time": 0.005, "damping": 100.0}]})
    sim = simulation(d)
    sim.run_stage("pack")
    sim.run_stage("load")
    sim.step(23)
    p, c = sim.particles(), sim.contacts()
    i, j = c["i"], c["j"]
    x, v, om, r, m = p["x"], p["v"], p["omega"], p["r"], p["m"]
    dvec = x[i] - x[j]
    dist = np.linalg.norm(dvec, axis=1)
    n = dvec / dist[:, None]
    delta = r[i] + r[j] - dist
    R = r[i] * r[j] / (r[i] + r[j])
    meff = m[i] * m[j] / (m[i] + m[j])
    a = np.sqrt(R * delta)
    fe = 4.0 / 3.0 * E_STAR * np.sqrt(R) * delta ** 1.5
    np.testing.assert_allclose(c["fn"], fe, rtol=1e-9)
    cd = damping_coefficient(0.3)
    vrel = v[i] - v[j]
    vc = vrel - np.cross(r[i, None] * om[i] + r[j, None] * om[j], n)
    vn = np.sum(vc * n, axis=1)
    total = np.maximum(fe - cd * np.sqrt(meff * 4.0 / 3.0 * E_STAR * a) * np.sum(vrel * n, 1),
                       0.0)
    np.testing.assert_allclose(c["fd"], total - fe, rtol=1e-7, atol=1e-9 * fe.max())
    vt = vc - vn[:, None] * n
    xi = c["xi"]
    xp = xi - np.sum(xi * n, axis=1)[:, None] * n
    norm_old, norm_p = np.linalg.norm(xi, axis=1), np.linalg.norm(xp, axis=1)
    scale = np.where(norm_p > 0, norm_old / np.where(norm_p > 0, norm_p, 1.0), 1.0)
    xp = xp * scale[:, None]
    kt = 8.0 * G_STAR * a
    ft = -kt[:, None] * xp - (cd * np.sqrt(meff * kt))[:, None] * vt
    f = np.linalg.norm(ft, axis=1)
    cap = SS304["friction"] * total
    ft = np.where((f > cap)[:, None], ft * (cap / np.where(f > 0, f, 1.0))[:, None], ft)
    np.testing.assert_allclose(c["ft"], ft, rtol=1e-6, atol=1e-9 * fe.max())
    assert np.abs(np.sum(c["ft"] * n, axis=1)).max() < 1e-9 * fe.max()   # tangent plane
    assert np.count_nonzero(np.linalg.norm(xi, axis=1)) > len(xi) // 2   # springs in play
    np.testing.assert_allclose(c["H"], 2.0 * K * (3 * fe * R / (4 * E_STAR)) ** (1 / 3),
                               rtol=1e-12)


@pytest.mark.parametrize("parallel", [False, True])
def test_every_contact_counts_once_with_its_reaction(parallel):
    """The 3-D force pass evaluates each touching pair once and adds the reaction to the
    other sphere (a half neighbour list swept in slabs, in parallel on the parallel path).
    Per sphere, its force, torque and heat flow equal the sums, taken here in NumPy, of the
    contact listing (each pair once: +(fn + fd) n + ft on i and the opposite on j, torque
    -r n x ft on both, q into i and -q into j) and of its wall contacts, plus gravity. The bed
    is a column 18 fcc layers high, so the sweep has several slabs per thread, of spheres of
    different radii."""
    d = _scene3(**{"particles.generate": {"kind": "fcc", "nx": 3, "ny": 3, "nz": 18,
                                          "spacing": 1.002, "jitter": 0.5},
                   "particles.radius_spread": 0.05, "contact.max_overlap": 0.3})
    sim = simulation(d)
    if parallel:
        launch_parallel(sim)
    rng = np.random.default_rng(7)
    p = sim.particles()
    x = p["x"] * 0.96                               # neighbours overlap; some touch walls
    x[:, 2] -= (x[:, 2] - p["r"]).min() + 0.005 * p["r"].min()  # the lowest press on the floor
    sim.set_state(x=x, v=rng.normal(0, 0.02, x.shape), omega=rng.normal(0, 5.0, x.shape),
                  T=rng.uniform(300.0, 360.0, sim.n))
    sim.step(10, heat=True)        # springs loaded, some contacts sliding
    c, w = check_force_pass_against_listings(sim)
    assert len(c["i"]) > sim.n and np.abs(c["ft"]).max() > 0 and len(w["i"]) > 0


def test_restored_state_steps_bit_identically():
    """A 3-D state restored into a new Simulation (as a resume does) steps on exactly like the
    original: the restored neighbour list is swept in the slab order of the positions it was
    built at, not in that of the new Simulation's own first build (here a bed shifted up by
    several cells from it)."""
    d = _scene3(**{"particles.generate": {"kind": "fcc", "nx": 3, "ny": 3, "nz": 12,
                                          "spacing": 1.002, "jitter": 0.5},
                   "box.height": 0.06})
    a = simulation(d)
    p = a.particles()
    x = p["x"] * (1.0 - 3e-3)
    x[:, 2] += 8.0 * p["r"].max()
    a.set_state(x=x, v=np.random.default_rng(2).normal(0, 0.02, x.shape),
                T=np.linspace(300.0, 360.0, a.n))
    a.step(30, heat=True)
    b = restored_copy(a)
    for sim in (a, b):
        sim.step(60, heat=True)
    pa, pb = a.particles(), b.particles()
    assert np.abs(pa["v"]).max() > 0
    for k in ("x", "v", "omega", "T"):
        np.testing.assert_array_equal(pa[k], pb[k], err_msg=k)


# ------------------------------------------------------------------ checks and bad input
def test_explicit_step_above_the_limit_is_refused_in_3d(pair, tmp_path):
    lim = 1.0 / (pair["c"]["H"][0] / (sphere_mass(R2.max()) * CP))
    d = particle_scene(tmp_path, _pair_x(-DELTA), R2, width=BOX, depth=BOX, height=BOX,
                       **{"time.dt_heat": 1.1 * lim,
                          "particles.generate.overlaps": "keep"})
    sim = simulation(d)
    with pytest.raises(SceneError, match="time.dt_heat"):
        sim.run_stage("heat")


def test_overlapping_start_names_the_pair(tmp_path):
    d = particle_scene(tmp_path, _pair_x(-DELTA), R2, width=BOX, depth=BOX, height=BOX)
    with pytest.raises(SceneError, match="particles 0 and 1 overlap"):
        simulation(d)


def test_blow_up_is_reported_with_the_particle(tmp_path):
    sim = _one(tmp_path, [0.02, 0.02, 0.02 - 0.5 * R0 + R0], v=[0.0, 0.0, 0.0])
    sim.set_state(x=np.array([[0.02, 0.02, 0.9 * R0]]))   # 10 % of r into the floor
    with pytest.raises(SimulationError, match="particle 0"):
        sim.step(10)


@pytest.mark.parametrize("change, key", [
    ({"contact.normal": "line"}, "contact.normal"),
    ({"contact.conductance": "line"}, "contact.conductance"),
    ({"particles.length": 0.006}, "particles.length"),
    ({"particles.generate.kind": "hex"}, "particles.generate.kind"),
    ({"box.width": 0.005}, "box.width"),
])
def test_bad_3d_input(change, key):
    d = _scene3(**change)
    with pytest.raises(SceneError, match=key.replace(".", r"\.")):
        simulation(d)


def test_front_wall_in_2d_and_file_without_z(tmp_path):
    d = make_scene({"walls.front": {"thermal": "fixed", "temperature": 320.0}})
    with pytest.raises(SceneError, match=r"walls\.front: .*only in a 3-D box"):
        tpd_taichi.Scene.from_dict(d)
    d = particle_scene(tmp_path, np.array([[0.01, 0.01], [0.02, 0.01]]), np.array([R0, R0]))
    d["dimension"] = 3
    d["particles"].pop("length")
    d["box"]["depth"] = BOX
    with pytest.raises(SceneError, match="lacks column 'z'"):
        simulation(d)


# ------------------------------------------------------------------ frozen integrators
NX3, NY3, NZ3 = 4, 4, 3
T0_3, TW_3, DUR_3 = 300.0, 350.0, 1500.0


def _cubic(scale):
    """A simple-cubic lattice of spheres with 1 % radius scatter, centre spacing 2 R0 scale."""
    rng = np.random.default_rng(3)
    n = NX3 * NY3 * NZ3
    r = R0 * (1 + 0.01 * rng.uniform(-1, 1, n))
    q = np.arange(n)
    s = 2 * R0 * scale
    x = np.stack([2 * R0 + (q % NX3) * s, 2 * R0 + (q // NX3 % NY3) * s,
                  R0 * scale + (q // (NX3 * NY3)) * s], axis=1)
    return x, r


def _frozen(tmp_path, stage):
    x_free, r = _cubic(1.05)
    d = particle_scene(tmp_path, x_free, r, np.full(len(r), T0_3), width=0.02, depth=0.02,
                       height=0.02, walls={"bottom": {"thermal": "fixed", "temperature": TW_3}},
                       stages=[{"kind": "heat", "mechanics": "frozen", "duration": DUR_3,
                                "frames": 6, **stage}])
    sim = simulation(d)
    x, _ = _cubic(0.99)   # compressed: every neighbour pair and the bottom layer overlap
    sim.set_state(x=x)
    frames = []
    sim.on_frame(lambda s, f: frames.append((s.heat_time, f["T"].copy())))
    sim.run_stage("heat")
    return sim, frames


@pytest.mark.parametrize("stage, bound", [
    ({"integrator": "euler"}, 2e-3),
    ({"integrator": "rkl2", "dt_growth": 1.05}, 2e-3),
    ({"integrator": "implicit_euler", "dt_growth": 1.02}, 2e-2),
    ({"integrator": "crank_nicolson", "dt_growth": 1.05}, 2e-3),
    ({"integrator": "exponential"}, 1e-8),   # exact in time: only the Krylov error
])
def test_frozen_integrators_against_the_exact_solution_in_3d(tmp_path, stage, bound):
    """Errors in units of the wall step against the eigen-decomposition oracle
    (tpd_taichi.thermal.reference_solution, SciPy; no code shared with the integrators);
    the bounds are those of the 2-D suite, which these 3-D errors stay within."""
    from tpd_taichi.thermal import reference_solution

    sim, frames = _frozen(tmp_path, stage)
    net = sim.frozen_network
    assert len(net["H"]) // 2 == 3 * NX3 * NY3 * NZ3 - NX3 * NY3 - NX3 * NZ3 - NY3 * NZ3
    on = [False] * 4 + [True, False]
    wall_T = [0.0] * 4 + [TW_3, 0.0]
    ts = [t for t, _ in frames]
    ref = reference_solution(net, sim.heat_capacity, np.full(sim.n, T0_3), on, wall_T, ts)
    err = max(float(np.abs(T - R).max()) for (_, T), R in zip(frames, ref)) / (TW_3 - T0_3)
    assert err < bound
    assert float(np.max(ref[-1] - T0_3)) > 5.0   # the heat front got in


# ------------------------------------------------------------------ k_eff ~ F^(1/3)
def test_simple_cubic_lattice_exponent_is_one_third(tmp_path):
    """A touching simple-cubic lattice compressed uniformly by (1 - eps) towards the
    left/front/bottom corner: every pair overlap is 2 r eps and every wall overlap r eps, so
    every contact has a = r sqrt(eps) and H = 2 k a ~ F^(1/3) (physics notes, sec. 9). The
    whole pipeline (network, frozen heat, profiles with sphere caps, EMA fit) must give
    alpha ~ F^(1/3) within 0.01."""
    from tpd_taichi.analysis import fit_simulation, record_frames

    nx, ny, nz = 5, 5, 8
    q = np.arange(nx * ny * nz)
    x0 = R0 * (1.0 + 2.0 * np.stack([q % nx, q // nx % ny, q // (nx * ny)], axis=1))
    r = np.full(len(q), R0)
    res = []
    for eps in (1e-5, 1e-4, 1e-3):
        dur = 6e4 * math.sqrt(1e-5 / eps)            # the same H t for every load
        d = particle_scene(tmp_path, x0 * (1 + 1e-6), r, width=2 * R0 * nx * 1.01,
                           depth=2 * R0 * ny * 1.01, height=2 * R0 * nz * 1.5,
                           walls={"bottom": {"thermal": "fixed", "temperature": 400.0}},
                           stages=[{"kind": "heat", "mechanics": "frozen", "duration": dur,
                                    "frames": 6, "integrator": "crank_nicolson",
                                    "dt_growth": 1.05}],
                           **{"contact.tangential": "none"})
        sim = simulation(d)
        sim.set_state(x=x0 * (1.0 - eps))
        fn = sim.contacts()["fn"]
        assert len(fn) == 3 * nx * ny * nz - nx * ny - nx * nz - ny * nz
        assert np.ptp(fn) <= 1e-6 * fn.mean()
        rec = record_frames(sim)
        sim.run_stage("heat")
        fit, data = fit_simulation(sim, rec, robin=True)
        assert 0.2 < data["phi"] < 0.6                  # simple cubic: pi / 6 of the bed
        res.append((fit.alpha, float(np.mean(fn))))
    alpha, F = np.array(res).T
    assert F[1] / F[0] == pytest.approx(10 ** 1.5, rel=1e-3)        # Hertz: F ~ eps^1.5
    slope = np.polyfit(np.log(F), np.log(alpha), 1)[0]
    assert slope == pytest.approx(1.0 / 3.0, abs=0.01)
