"""The small analytic scenes shipped in scenes/ give their closed-form answers."""

import numpy as np
import pytest

import tpd_taichi as tp
from conftest import ROOT, tomllib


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


@pytest.mark.filterwarnings("ignore:stage 'load'.*not converged:RuntimeWarning")
def test_horizontal_fig6_scene_recipe_loads_without_gravity(tmp_path):
    """scenes/paper_fig6_horizontal.toml, as its header says to run it (on a 20 x 10 copy):
    pack under gravity, then the load stage of the packed bed with gravity 0 (0.03 s: ten rows
    settle sooner than a hundred). With no weight the floor and the side walls together carry
    exactly the piston load (with gravity they would carry the load plus the bed's weight, here
    0.79 N against a 0.98 N load), every contact force scales with the load, and the bed is at
    rest at the end of the stage although its kinetic-energy criterion (which counts the spin
    of free rattlers) is not met."""
    import tomli_w

    from tpd_taichi.scene import G_STANDARD
    from tpd_taichi.sweep import pack_once

    raw = tomllib.loads((ROOT / "scenes" / "paper_fig6_horizontal.toml").read_text())
    raw["particles"]["generate"].update(nx=20, ny=10)
    src = tmp_path / "horizontal.toml"
    src.write_text(tomli_w.dumps(raw))
    pk = pack_once(src, tmp_path / "pack")
    assert pk["info"]["converged"], pk["info"]["reason"]
    fn_mean = {}
    for kg in (0.1, 1.0):
        sc = tp.load_scene(pk["scene"]).replace(**{"gravity": 0.0, "walls.top.load_kg": kg,
                                                   "stages[0].max_time": 0.03})
        sim = tp.Simulation(sc)
        sim.run_stage("load")
        w = sim.walls()
        up = sum(f[1] for name, f in zip(w["names"], w["force"]) if name != "top")
        assert up == pytest.approx(kg * G_STANDARD, rel=1e-2)   # the load alone, no weight
        p = sim.particles()
        ke = 0.5 * p["m"] * np.sum(p["v"] ** 2, axis=1)
        d = 2.0 * float(np.mean(p["r"]))
        assert ke.mean() < 1e-7 * float(np.mean(p["m"])) * G_STANDARD * d   # at rest
        fn_mean[kg] = float(np.mean(sim.contacts()["fn"]))
    assert fn_mean[1.0] / fn_mean[0.1] == pytest.approx(10.0, rel=0.15)
