"""Scripted experiment: k_eff of a small steel bed against the piston load, in a few lines.

    python examples/load_sweep.py        # about a minute on 2 cores; writes outputs/example/
"""
import numpy as np

import tpd_taichi as tp
from tpd_taichi.analysis import fit_run
from tpd_taichi.sweep import load_slope, plot_slope

base = tp.Scene.from_dict({
    "name": "example",
    "materials": {"steel": {"preset": "ss304", "restitution": 0.3}},
    "particles": {"material": "steel", "radius": 1.5875e-3, "length": 6.35e-3, "radius_spread": 0.02,
                  "generate": {"kind": "hex", "nx": 20, "ny": 10, "spacing": 1.002}},
    "walls": {"bottom": {"thermal": "fixed", "temperature": 350.0},
              "top": {"mechanics": "piston", "load_kg": 1.0}},
    "stages": [{"kind": "pack", "max_time": 0.2, "damping": 200.0},
               {"kind": "load", "max_time": 0.1, "damping": 200.0},
               {"kind": "heat", "duration": 1.0e4, "frames": 8}],
})
results = []
for kg in (1.0, 3.0, 10.0):
    run = f"outputs/example/load_{kg:g}kg/run.h5"
    tp.run(base.replace(**{"walls.top.load_kg": kg}), output=run, force=True)
    fit, _ = fit_run(run, robin=True)
    results.append({"load_N": kg * 9.80665, "k_eff": fit.k_eff, "k_eff_err": fit.k_eff_err})
    print(f"{kg:5g} kg: {fit.summary()}")
slope = load_slope([r["load_N"] for r in results], [r["k_eff"] for r in results])
print(f"load exponent {slope['slope']:.3f}, 95 % interval {np.round(slope['ci'], 3)}")
print("plot:", plot_slope(results, slope, "outputs/example/k_eff_vs_load.png"))
