"""The piston servo settles at light loads: no step-to-step chatter, the load stage converges
(the README's known light-load issue: the servo fed back its own dashpot force)."""

import numpy as np
import pytest

from conftest import make_scene, particle_scene, servo_piston, simulation


def test_light_load_piston_settles_without_chatter():
    # 0.6 N per column on 8 columns: the dashpot-feedback servo chattered here (loop gain ~1)
    d = make_scene({"particles.generate.nx": 8, "particles.generate.ny": 4,
                    "walls.top": {"mechanics": "piston", "load_N": 5.0, "max_speed": 0.02},
                    "stages": [{"kind": "pack", "max_time": 0.05, "damping": 300.0},
                               {"kind": "load", "max_time": 0.05, "damping": 300.0}]})
    sim = simulation(d)
    sim.run_stage("pack")
    info = sim.run_stage("load")
    assert info["converged"], info["reason"]
    servo_piston(sim, 300.0)                           # keep servoing and look step by step
    y, f = [sim.walls()["position"][3]], []
    for _ in range(8):
        sim.step(1)
        w = sim.walls()
        y.append(w["position"][3])
        f.append(-w["force"][3, 1])
    v = np.diff(y) / sim.dt_mech                       # the piston's speed in each step
    assert np.max(np.abs(v)) < 1e-3 * 0.02            # at rest, not +-vmax every step
    assert np.allclose(f, 5.0, rtol=1e-2)              # the force the bed feels is the target


def test_piston_pushes_a_loose_sphere_down_to_the_bed(tmp_path):
    """A sphere floating 3 r above a resting layer (no gravity, background damping): the piston
    meets it first. A loose sphere gives way, so its overlap stays near zero (steady state:
    the contact force equals the drag m gamma v, with v a quarter of that overlap per step),
    and a servo whose travel per step followed the top overlap alone crept behind it (here:
    the piston force 1e-3 of the target after 0.1 s; the poured packed_bed_3d's load stage
    stalled the same way). With the cap growing while the force is below half the target
    the piston pushes it down at up to max_speed, and the load stage ends at the target
    with the bottom wall carrying it."""
    r = 1.5875e-3
    layer = [[r * (2 * i + 1), r * (2 * j + 1), r] for i in range(3) for j in range(3)]
    x = np.array(layer + [[3 * r, 3 * r, 6 * r]])           # the floater: a gap of 3 r
    d = particle_scene(tmp_path, x, np.full(len(x), r), width=6 * r, depth=6 * r,
                       height=10 * r, gravity=0.0,
                       walls={"top": {"mechanics": "piston", "load_N": 10.0,
                                      "max_speed": 0.05}},
                       stages=[{"kind": "load", "max_time": 0.1, "damping": 200.0,
                                "ke_threshold": 1e-12}])
    sim = simulation(d)
    info = sim.run_stage("load")
    assert info["converged"], info["reason"]
    w = sim.walls()
    assert w["force"][-1, -1] == pytest.approx(-10.0, rel=1e-2)   # the piston presses 10 N
    assert w["force"][-2, -1] == pytest.approx(10.0, rel=1e-2)    # and the floor holds it
    z = sim.particles()["x"][:, -1]
    assert z[-1] < 3.01 * r                                       # the floater is on the layer
