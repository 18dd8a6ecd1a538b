"""The piston servo settles at light loads: no step-to-step chatter, the load stage converges
(the README's known light-load issue: the servo fed back its own dashpot force)."""

import numpy as np

from conftest import make_scene, servo_piston, simulation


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
