"""Contact output matches the forces: for every contact of a loaded, frictional bed that still
has residual velocities, ``contacts()`` and ``wall_contacts()`` give the elastic Hertz force
(which alone sets a and H), the dashpot force, and the tangential force with its dashpot and
Coulomb cap, each recomputed here by hand from the public particle state (x, v, omega) and
the reported spring xi.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import harmonic_k, make_scene, simulation
from tpd_taichi.contact import damping_coefficient

E, NU, MU, K, REST = 193e9, 0.29, 0.3, 16.2, 0.3  # ss304 with the suite's restitution
E_STAR = E / (2.0 * (1.0 - NU ** 2))
G = E / (2.0 * (1.0 + NU))
G_STAR = 1.0 / (2.0 * (2.0 - NU) / G)


def _tangential(xi, vt, m_eff, a_geo, fn_total, c):
    k_t = 8.0 * G_STAR * a_geo
    ft = -k_t * xi - c * np.sqrt(m_eff * k_t) * vt
    cap = MU * fn_total
    return np.clip(ft, -cap, cap)


@pytest.fixture(scope="module")
def loaded():
    d = make_scene({"particles.generate.nx": 10, "particles.generate.ny": 6,
                    "walls.top": {"mechanics": "piston", "load_N": 5.0},
                    "stages": [{"kind": "pack", "max_time": 0.01, "damping": 200.0},
                               {"kind": "load", "max_time": 0.003, "damping": 50.0}]})
    sim = simulation(d)
    sim.run_stage("pack")
    sim.run_stage("load")
    sim.step(37)  # undamped steps: the bed keeps residual velocities
    out = dict(p=sim.particles(), c=sim.contacts(), w=sim.wall_contacts(), walls=sim.walls())
    sim.close()
    return out


def test_pair_contacts_follow_the_law(loaded):
    p, c = loaded["p"], loaded["c"]
    assert len(c["i"]) > 50
    i, j = c["i"], c["j"]
    x, v, om, r, m = p["x"], p["v"], p["omega"], p["r"], p["m"]
    d = x[i] - x[j]
    dist = np.linalg.norm(d, axis=1)
    n = d / dist[:, None]
    t = np.stack([-n[:, 1], n[:, 0]], axis=1)
    delta = r[i] + r[j] - dist
    R = r[i] * r[j] / (r[i] + r[j])
    meff = m[i] * m[j] / (m[i] + m[j])
    a_geo = np.sqrt(R * delta)
    fe = 4.0 / 3.0 * E_STAR * np.sqrt(R) * delta ** 1.5
    np.testing.assert_allclose(c["fn"], fe, rtol=1e-9)
    cdamp = damping_coefficient(REST)
    vrel = v[i] - v[j]
    dash = -cdamp * np.sqrt(meff * 4.0 / 3.0 * E_STAR * a_geo) * np.sum(vrel * n, axis=1)
    total = np.maximum(fe + dash, 0.0)
    np.testing.assert_allclose(c["fd"], total - fe, rtol=1e-7, atol=1e-9 * fe.max())
    vt = np.sum(vrel * t, axis=1) - (r[i] * om[i] + r[j] * om[j])
    ft = _tangential(c["xi"], vt, meff, a_geo, total, cdamp)
    np.testing.assert_allclose(c["ft"], ft, rtol=1e-7, atol=1e-9 * fe.max())
    # the contact radius and H come from the elastic force alone, exactly
    a = (3.0 * c["fn"] * R / (4.0 * E_STAR)) ** (1.0 / 3.0)
    np.testing.assert_allclose(c["a"], a, rtol=1e-12)
    np.testing.assert_allclose(c["H"], 2.0 * K * a, rtol=1e-12)
    # the check is not vacuous: damping and springs are in play
    assert np.max(np.abs(c["fd"])) > 1e-6 * fe.max()
    spring_only = -8.0 * G_STAR * a_geo * c["xi"]
    assert np.max(np.abs(ft - np.clip(spring_only, -MU * total, MU * total))) > 0
    assert np.count_nonzero(c["xi"]) > len(c["xi"]) // 2


def test_wall_contacts_follow_the_law(loaded):
    p, w = loaded["p"], loaded["w"]
    pos = loaded["walls"]["position"]
    x, v, om, r, m = p["x"], p["v"], p["omega"], p["r"], p["m"]
    assert set(w["wall"]) >= {0, 1, 2, 3}
    normals = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    i, wl = w["i"], w["wall"]
    gap = np.where(wl == 0, x[i, 0] - pos[0], np.where(wl == 1, pos[1] - x[i, 0],
                   np.where(wl == 2, x[i, 1] - pos[2], pos[3] - x[i, 1])))
    delta = r[i] - gap
    fe = 4.0 / 3.0 * E_STAR * np.sqrt(r[i]) * delta ** 1.5
    np.testing.assert_allclose(w["fn"], fe, rtol=1e-9)
    np.testing.assert_allclose(w["a"], (3.0 * fe * r[i] / (4.0 * E_STAR)) ** (1 / 3),
                               rtol=1e-9)
    np.testing.assert_allclose(w["H"], 2.0 * harmonic_k(K, K) * w["a"], rtol=1e-12)
    # fixed walls: the particle's own velocity is the relative one (the piston is at rest
    # once the load stage has ended: the servo is off)
    fixed = wl != 3
    n = normals[wl]
    t = np.stack([-n[:, 1], n[:, 0]], axis=1)
    cdamp = damping_coefficient(REST)
    a_geo = np.sqrt(r[i] * delta)
    dash = -cdamp * np.sqrt(m[i] * 4.0 / 3.0 * E_STAR * a_geo) * np.sum(v[i] * n, axis=1)
    total = np.maximum(fe + dash, 0.0)
    np.testing.assert_allclose(w["fd"][fixed], (total - fe)[fixed], rtol=1e-7,
                               atol=1e-9 * fe.max())
    vt = np.sum(v[i] * t, axis=1) - r[i] * om[i]
    ft = _tangential(w["xi"], vt, m[i], a_geo, total, cdamp)
    np.testing.assert_allclose(w["ft"][fixed], ft[fixed], rtol=1e-7, atol=1e-9 * fe.max())
    assert math.isfinite(float(np.sum(w["ft"])))
