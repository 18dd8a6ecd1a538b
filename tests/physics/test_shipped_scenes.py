"""The small analytic scenes shipped in scenes/ give their closed-form answers."""

import numpy as np
import pytest

import tpd_taichi as tp
from conftest import ROOT


def test_bounce_scene_rebounds_to_e_squared():
    sc = tp.load_scene(ROOT / "scenes" / "bounce.toml")
    e = sc.materials["steel"].restitution
    sim = tp.Simulation(sc)
    r = sim.bed.r[0]
    h0 = sim.bed.x[0, 1] - r
    g = sc.gravity
    t_fall = np.sqrt(2 * h0 / g)
    sim.step(int(1.05 * t_fall / sim.dt_mech))           # just after the impact
    ys = []
    chunk = 200
    for _ in range(int(2.2 * e * t_fall / sim.dt_mech / chunk)):
        sim.step(chunk)
        ys.append(sim.particles()["x"][0, 1])
    h1 = max(ys) - r
    assert h1 / h0 == pytest.approx(e ** 2, rel=1e-2)
