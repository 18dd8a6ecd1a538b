"""A regular lattice with the point-contact law: k_eff grows as F^(1/3) (physics notes, sect. 5).

A touching hex lattice is compressed uniformly by a factor (1 - eps): every particle pair and
every wall contact then has the same contact radius a = r sqrt(eps), so H = 2 k a scales as
F^(1/3) and the whole conductance network scales by one factor. The fitted EMA diffusivity must
therefore follow the mean contact force with an exponent of exactly 1/3 (the fit is done on the
same dimensionless times for each load).
"""

import math

import numpy as np
import pytest

from conftest import R0, make_scene, simulation
from tpd_taichi.analysis import fit_ema, profile
from tpd_taichi.builder import find_pairs

NX, NY = 16, 12


def _alpha_and_force(eps, duration):
    d = make_scene({"gravity": 0.0, "contact.tangential": "none",
                    "particles.radius_spread": 0.0, "particles.generate.nx": NX,
                    "particles.generate.ny": NY, "particles.generate.spacing": 1.0,
                    "particles.generate.jitter": 0.0,
                    "walls.bottom": {"thermal": "fixed", "temperature": 400.0},
                    "stages": [{"kind": "heat", "mechanics": "frozen", "duration": duration,
                                "frames": 6, "series_every": 50}]})
    sim = simulation(d)
    x0 = sim.particles()["x"]
    sim.set_state(x=x0 * (1.0 - eps))
    fn = sim.contacts()["fn"]
    lattice_pairs = find_pairs(x0, sim.bed.r, margin=1e-9 * R0)[0]   # the touching neighbours
    assert len(fn) == len(lattice_pairs) and np.ptp(fn) <= 1e-6 * fn.mean()
    rows = []
    sim.on_frame(lambda s, f: rows.append((s.heat_time, f["x"], f["T"])))
    sim.run_stage("heat")
    ys, ts, ths = [], [], []
    H = None
    for t, x, T in rows:
        if t <= 0:
            continue
        pr = profile({"x": x, "r": sim.bed.r, "T": T})
        H = H or float(pr["edges"][-1])
        ys.append(pr["y"])
        ts.append(np.full(len(pr["y"]), t))
        ths.append((pr["T"] - 400.0) / (300.0 - 400.0))
    fit = fit_ema(np.concatenate(ys), np.concatenate(ts), np.concatenate(ths), H, robin=True)
    return fit.alpha, float(np.mean(fn))


def test_point_contact_lattice_exponent_is_one_third():
    eps = np.array([1e-5, 1e-4, 1e-3])
    base = 3e4  # s of heating at eps = 1e-5; shorter for stiffer contacts (same H t)
    res = [_alpha_and_force(e, base * math.sqrt(1e-5 / e)) for e in eps]
    alpha, F = np.array(res).T
    slope = np.polyfit(np.log(F), np.log(alpha), 1)[0]
    assert F[1] / F[0] == pytest.approx(10 ** 1.5, rel=1e-3)     # Hertz: F ~ eps^1.5
    assert slope == pytest.approx(1.0 / 3.0, abs=0.01)
