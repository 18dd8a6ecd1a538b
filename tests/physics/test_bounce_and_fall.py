"""Single bounces on walls against Hertz theory, and free fall under gravity.

One scene holds four particles, gravity 0, each a few um from a different wall and moving
towards it. The particles are frictionless with restitution 1; each wall has its own
material, so the pair restitution (geometric mean) is sqrt(1 * e_wall):
bottom 0.5 (v0 = 0.1 m/s), left 0.9 (0.1 m/s), right 1.0 (0.1 m/s), top 0.5 (0.5 m/s: the
restitution of the Tsuji dashpot does not depend on the impact speed).

Contact duration of the elastic bounce (right wall), F = k delta^1.5, k = 4/3 E* sqrt(R*):
t_c = 2 (5/4)^(2/5) B(2/5, 1/2) / (5/2) (m/k)^(2/5) v0^(-1/5) = 3.2181 (m/k)^(2/5) v0^(-1/5)
= 2.8683 (m^2 / (R* E*^2 v0))^(1/5) (= 2.9432 delta_max / v0; Johnson 1985, sect. 11.4).
"""

import math

import numpy as np
import pytest

from conftest import L0, R0, SS304, e_star, particle_scene, simulation

W = H = 0.03
GAP = 2e-6
CASES = {  # wall index: (wall name, pair restitution, impact speed, inward normal)
    2: ("bottom", 0.5, 0.1, (0.0, 1.0)),
    0: ("left", 0.9, 0.1, (1.0, 0.0)),
    1: ("right", 1.0, 0.1, (-1.0, 0.0)),
    3: ("top", 0.5, 0.5, (0.0, -1.0)),
}
ORDER = [2, 0, 1, 3]                      # particle k bounces on wall ORDER[k]
DT = 5e-8


def _setup():
    r = np.full(4, R0)
    x = np.array([[W / 2, R0 + GAP], [R0 + GAP, H / 2 + 0.004], [W - R0 - GAP, H / 2 - 0.004],
                  [W / 2 + 0.006, H - R0 - GAP]])
    v = np.array([-np.array(CASES[w][3]) * CASES[w][2] for w in ORDER])
    return x, r, v


@pytest.fixture(scope="module")
def bounces(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bounce")
    x, r, v = _setup()
    mats = {}
    walls = {}
    for w, (name, e, _, _) in CASES.items():
        mats[f"m_{name}"] = dict(SS304, restitution=e * e, friction=0.0)
        walls[name] = {"material": f"m_{name}"}
    d = particle_scene(tmp, x, r, width=W, height=H, walls=walls,
                       material=dict(SS304, restitution=1.0, friction=0.0),
                       **{"time.dt_mech": DT, "contact.tangential": "none"})
    d["materials"].update(mats)
    sim = simulation(d)
    sim.set_state(v=v)
    nsteps = int(1.25 * (GAP / 0.1 + 4.0e-5) / DT)
    gaps, vel = [], []
    pos = sim.walls()["position"]
    for k in range(nsteps):
        sim.step(1)
        p = sim.particles()
        xx = p["x"]
        g = np.array([xx[0, 1] - pos[2], xx[1, 0] - pos[0], pos[1] - xx[2, 0], pos[3] - xx[3, 1]])
        gaps.append(g - R0)
        vel.append(p["v"])
    return dict(sim=sim, gaps=np.array(gaps), v=np.array(vel), x0=x, v0=v,
                t=DT * np.arange(1, nsteps + 1))


def _crossings(t, g):
    """Times where the gap changes sign (linear interpolation)."""
    s = np.flatnonzero(np.sign(g[1:]) != np.sign(g[:-1]))
    return [t[k] - g[k] * (t[k + 1] - t[k]) / (g[k + 1] - g[k]) for k in s]


@pytest.mark.parametrize("k", range(4))
def test_restitution(bounces, k):
    w = ORDER[k]
    name, e, v0, nrm = CASES[w]
    v_end = bounces["v"][-1, k]
    assert bounces["gaps"][-1, k] > 0                        # the bounce is over
    e_meas = float(np.dot(v_end, nrm)) / v0
    assert e_meas == pytest.approx(e, abs=2e-3), name
    assert abs(v_end[0] * nrm[1] - v_end[1] * nrm[0]) < 1e-12 * v0   # no tangential kick


def test_elastic_bounce_conserves_speed(bounces):
    k = ORDER.index(1)
    assert np.linalg.norm(bounces["v"][-1, k]) == pytest.approx(0.1, rel=1e-6)


def test_elastic_contact_duration(bounces):
    k = ORDER.index(1)
    t_in, t_out = _crossings(bounces["t"], bounces["gaps"][:, k])
    assert t_in == pytest.approx(GAP / 0.1, rel=1e-3)
    m = SS304["density"] * math.pi * R0 ** 2 * L0
    E = e_star(SS304["youngs_modulus"], SS304["poisson_ratio"], SS304["youngs_modulus"],
               SS304["poisson_ratio"])
    kk = 4 / 3 * E * math.sqrt(R0)
    p = 2.5
    const = 2 * (5 / 4) ** 0.4 * math.gamma(1 / p) * math.gamma(0.5) / math.gamma(1 / p + 0.5) / p
    tc = const * (m / kk) ** 0.4 * 0.1 ** -0.2
    assert tc == pytest.approx(2.8683 * (m ** 2 / (R0 * E ** 2 * 0.1)) ** 0.2, rel=1e-4)
    assert t_out - t_in == pytest.approx(tc, rel=2e-3)
    # the deepest overlap: delta_max = (5 m v0^2 / (4 k))^(2/5)
    dmax = (5 * m * 0.1 ** 2 / (4 * kk)) ** 0.4
    assert -bounces["gaps"][:, k].min() == pytest.approx(dmax, rel=1e-3)


# ------------------------------------------------------------------------------ free fall
G = 9.80665


@pytest.fixture(scope="module")
def fall(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fall")
    x0 = np.array([[0.02, 0.04]])
    d = particle_scene(tmp, x0, [R0], width=0.04, height=0.05, gravity=G,
                       walls={"bottom": {"thermal": "fixed", "temperature": 300.0}},
                       **{"time.dt_mech": 1e-6})
    sim = simulation(d)
    v0 = np.array([[0.013, 0.02]])
    sim.set_state(v=v0)
    return sim, x0, v0


def test_free_fall_is_exact_for_velocity_verlet(fall):
    sim, x0, v0 = fall
    n = 0
    for chunk in (1, 999, 4000):
        sim.step(chunk)
        n += chunk
        t = n * 1e-6
        p = sim.particles()
        assert p["v"][0, 1] == pytest.approx(v0[0, 1] - G * t, rel=1e-12, abs=1e-15)
        assert p["v"][0, 0] == v0[0, 0]
        y = x0[0, 1] + v0[0, 1] * t - 0.5 * G * t * t
        assert abs(p["x"][0, 1] - y) < 1e-13 * n        # round-off of x ~ 0.04 m per step
        assert p["x"][0, 0] == pytest.approx(x0[0, 0] + v0[0, 0] * t, abs=1e-13 * n)
        assert sim.time == pytest.approx(t, rel=1e-12)
    assert y < x0[0, 1] - 1e-5                             # it really fell (5 ms: 0.12 mm)
