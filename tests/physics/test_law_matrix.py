"""Every supported combination of contact laws, in both dimensions, builds and steps: normal law
x tangential law x conductance law, each through a pack stage, a coupled heat stage and one
frozen heat stage per integrator, on a small bed; the combinations the scene refuses (the line
laws of parallel cylinders in 3-D) are refused with the key named. Each run must stay finite,
inside the maximum-principle bounds and conserve heat against the walls in the frozen stages.
Slow (one Taichi compilation per combination): run with ``pytest -m slow``.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from conftest import make_scene, simulation
from tpd_taichi.scene import CONTACT_KEYS, SceneError

NORMAL = CONTACT_KEYS["normal"].choices
TANGENTIAL = CONTACT_KEYS["tangential"].choices
CONDUCTANCE = CONTACT_KEYS["conductance"].choices
INTEGRATORS = ("euler", "rkl2", "implicit_euler", "crank_nicolson", "exponential")
COMBOS = list(itertools.product((2, 3), NORMAL, TANGENTIAL, CONDUCTANCE))


def _scene(dim, normal, tangential, conductance) -> dict:
    over = {"contact.normal": normal, "contact.tangential": tangential,
            "contact.conductance": conductance,
            "stages": [{"kind": "pack", "max_time": 0.002, "damping": 200.0},
                       {"kind": "heat", "name": "coupled", "mechanics": "coupled",
                        "duration": 1e-5}]
            + [{"kind": "heat", "name": k, "integrator": k, "duration": 50.0, "frames": 1}
               for k in INTEGRATORS]}
    if conductance == "power":
        over.update({"contact.power_C": 1e-3, "contact.power_N": 0.5})
    d = make_scene(over)
    if dim == 3:
        d["dimension"] = 3
        d["particles"].pop("length")
        d["particles"]["generate"] = {"kind": "fcc", "layers": "square", "nx": 3, "ny": 3,
                                      "nz": 3}
    return d


@pytest.mark.slow
@pytest.mark.parametrize("dim, normal, tangential, conductance", COMBOS)
def test_every_law_combination_steps(dim, normal, tangential, conductance):
    d = _scene(dim, normal, tangential, conductance)
    if dim == 3 and "line" in (normal, conductance):
        key = "contact.normal" if normal == "line" else "contact.conductance"
        with pytest.raises(SceneError, match=key.replace(".", r"\.")):
            simulation(d)
        return
    sim = simulation(d, max_steps=400)
    sim.run_stage("pack")
    sim.run_stage("coupled")
    lo, hi = sim.T_bounds
    for k in INTEGRATORS:
        h0, e0 = sim.heat_stored(), sim.walls()["heat_energy"].sum()
        sim.run_stage(k)
        T = sim.particles()["T"]
        assert np.all(np.isfinite(T)) and T.min() >= lo - 1e-6 and T.max() <= hi + 0.05 * (hi - lo)
        gained, wall = sim.heat_stored() - h0, sim.walls()["heat_energy"].sum() - e0
        assert gained == pytest.approx(wall, rel=1e-6, abs=1e-9 * abs(h0))
    p = sim.particles()
    assert np.all(np.isfinite(p["x"])) and np.all(np.isfinite(p["v"]))
    c = sim.contacts()
    assert np.all(np.isfinite(c["H"])) and np.all(c["H"] >= 0)
