"""Every supported combination of contact laws, in both dimensions, builds and steps: normal law
x tangential law x conductance law, the rows of the registries in tpd_taichi.models.

Fast: one small scene per combination, particle 0 on the bottom wall (fixed at 350 K) and the
pair (1, 2) overlapping at known overlaps: the normal force and conductance of the pair and of
the wall contact match the closed forms of their laws written here (Hertz; Johnson's line
contact; H = 2 k a, the line conductance, C F^N), a spinning particle has a tangential force
within its Coulomb cap only with the Mindlin law, and a coupled heat stage stays finite, inside
the maximum-principle bounds, and conserves heat against the wall. The default set runs a few
combinations that hold every row of every registry in each dimension (each combination compiles
its own kernels), the others are slow. The combinations the scene refuses (the line laws of
parallel cylinders in 3-D) are refused with the registry row's reason, in the default set.

Slow (``pytest -m slow``): each combination through a pack stage, a coupled heat stage and one
frozen heat stage per integrator on a small packed bed.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import re

import numpy as np
import pytest

from conftest import (L0, R0, SS304, e_star, hertz_F, johnson_line_force, line_H, make_scene,
                      particle_scene, simulation)
from tpd_taichi import models
from tpd_taichi.scene import SceneError

NORMAL = tuple(models.NORMAL)
TANGENTIAL = tuple(models.TANGENTIAL)
CONDUCTANCE = tuple(models.CONDUCTANCE)
INTEGRATORS = tuple(models.HEAT_INTEGRATORS)
COMBOS = list(itertools.product((2, 3), NORMAL, TANGENTIAL, CONDUCTANCE))


def _supported(dim, *words) -> bool:
    rows = [models.NORMAL[words[0]], models.TANGENTIAL[words[1]], models.CONDUCTANCE[words[2]]]
    return all(dim in r.dims for r in rows)


SUPPORTED = [c for c in COMBOS if _supported(*c)]


def _covering(dim) -> set:
    """A few combinations that hold every row supported in dim at least once: the k-th takes
    the k-th supported row of each family (cyclically)."""
    fams = [[w for w, r in t.items() if dim in r.dims]
            for t in (models.NORMAL, models.TANGENTIAL, models.CONDUCTANCE)]
    return {(dim, *(f[k % len(f)] for f in fams)) for k in range(max(map(len, fams)))}


FAST = _covering(2) | _covering(3)
#: every combination: the covering ones and the refused ones (no compilation) in the default
#: set, the others slow (each compiles its own kernels: about 15 s of CPU without the cache)
MATRIX = [c if c in FAST or not _supported(*c) else pytest.param(*c, marks=pytest.mark.slow)
          for c in COMBOS]


# ------------------------------------------------------------------ the fast matrix
R = np.array([R0, R0, 1.3 * R0])
DELTA, DELTA_W = 1e-6, 2e-6   # m
E_PAIR = e_star(SS304["youngs_modulus"], SS304["poisson_ratio"],
                SS304["youngs_modulus"], SS304["poisson_ratio"])
K_S = SS304["conductivity"]
POWER = dict(power_C=3e-3, power_N=0.7)
SPIN = 20.0  # rad/s of particle 1: a tangential slip at the pair contact


def _positions(dim, touching):
    gap = -DELTA if touching else 0.1 * R0
    gw = -DELTA_W if touching else 1e-3 * R0
    x = np.array([[0.010, R[0] + gw], [0.020, 0.025], [0.020 + R[1] + R[2] + gap, 0.025]])
    if dim == 3:  # the same in the x-z plane, halfway through the depth
        x = np.insert(x, 1, 0.025, axis=1)
    return x


def normal_force(law, delta, r1, r2, r_star):
    """The elastic normal force (N) of a law at overlap delta (m), independent of the code."""
    if law == "hertz":
        return hertz_F(delta, r_star, E_PAIR)
    return johnson_line_force(delta, r1, r2, r_star, E_PAIR)


def conductance(law, F, r1, r2, r_star):
    """(contact size m, H W/K) of a conductance law for the elastic force F (N)."""
    if law == "line":
        b = math.sqrt(4.0 * F * r_star / (math.pi * E_PAIR * L0))
        return b, line_H(F, r1, r2, r_star, E_PAIR)
    a = (0.75 * F * r_star / E_PAIR) ** (1.0 / 3.0)  # Hertz's radius of the force
    return a, (2.0 * K_S * a if law == "radius" else POWER["power_C"] * F ** POWER["power_N"])


def test_the_closed_forms_cover_every_row():
    """A new law needs its closed form here (and so enters the matrix with a real check)."""
    assert set(NORMAL) == {"hertz", "line"} and set(CONDUCTANCE) == {"radius", "line", "power"}
    assert set(TANGENTIAL) == {"mindlin", "none"}


@pytest.mark.parametrize("dim, normal, tangential, conductance_law", MATRIX)
def test_every_law_combination_matches_its_closed_forms(tmp_path, dim, normal, tangential,
                                                        conductance_law):
    over = {"contact.normal": normal, "contact.tangential": tangential,
            "contact.conductance": conductance_law}
    if conductance_law == "power":
        over.update({f"contact.{k}": v for k, v in POWER.items()})
    stages = [{"kind": "heat", "mechanics": "coupled", "duration": 2e-5, "series_every": 10}]
    d = particle_scene(tmp_path, _positions(dim, False), R, np.array([300.0, 300.0, 400.0]),
                       walls={"bottom": {"thermal": "fixed", "temperature": 350.0}},
                       stages=stages, **over)
    if not _supported(dim, normal, tangential, conductance_law):
        key, row = ("normal", models.NORMAL[normal]) if dim not in models.NORMAL[normal].dims \
            else ("conductance", models.CONDUCTANCE[conductance_law])
        with pytest.raises(SceneError, match=re.escape(f"contact.{key}: got {row.word!r}: "
                                                       f"{row.refused}: expected")):
            simulation(d)
        return
    sim = simulation(d)
    x = _positions(dim, True)
    omega = np.zeros((3,) if dim == 2 else (3, 3))
    if dim == 2:
        omega[1] = SPIN
    else:
        omega[1, 1] = SPIN  # about y: the contact point moves along z, tangent to the normal x
    sim.set_state(x=x, omega=omega)
    c, w = sim.contacts(), sim.wall_contacts()
    assert len(c["i"]) == 1 and len(w["i"]) == 1

    r_star = R[1] * R[2] / (R[1] + R[2])
    delta = R[1] + R[2] - float(np.linalg.norm(x[2] - x[1]))
    F = normal_force(normal, delta, R[1], R[2], r_star)
    a, H = conductance(conductance_law, F, R[1], R[2], r_star)
    assert c["fn"][0] == pytest.approx(F, rel=1e-9)
    assert c["a"][0] == pytest.approx(a, rel=1e-9)
    assert c["H"][0] == pytest.approx(H, rel=1e-9)
    dw = R[0] - x[0, -1]   # the wall: R* = R_j = r_0
    Fw = normal_force(normal, dw, R[0], R[0], R[0])
    aw, Hw = conductance(conductance_law, Fw, R[0], R[0], R[0])
    assert w["fn"][0] == pytest.approx(Fw, rel=1e-9)
    assert w["H"][0] == pytest.approx(Hw, rel=1e-9)

    ft = np.linalg.norm(np.atleast_1d(c["ft"][0]))
    if tangential == "mindlin":   # the slip's dashpot, within the Coulomb cap mu F_n
        assert 0.0 < ft <= SS304["friction"] * (c["fn"][0] + c["fd"][0]) * (1 + 1e-12)
    else:
        assert ft == 0.0

    lo, hi = sim.T_bounds
    h0 = sim.heat_stored()
    sim.run_stage("heat")
    p = sim.particles()
    assert np.all(np.isfinite(p["x"])) and np.all(np.isfinite(p["v"]))
    assert np.all((p["T"] >= lo) & (p["T"] <= hi))
    e = float(sim.walls()["heat_energy"].sum())
    assert e > 0 and sim.heat_stored() - h0 == pytest.approx(e, rel=1e-9)


def test_a_refusal_is_the_registry_rows(tmp_path, monkeypatch):
    """The 3-D refusal of a law is its row's: the dimensions and the reason come from
    tpd_taichi.models (changing the row changes the verdict and the message)."""
    d = particle_scene(tmp_path, _positions(3, False), R,
                       **{"contact.normal": "line", "contact.conductance": "line"})
    with pytest.raises(SceneError) as ex:
        simulation(d)
    msg = str(ex.value)
    assert ("contact.normal: got 'line': the line contact is the law of parallel cylinders "
            "(a 2-D monolayer); spheres touch at a point: expected 'hertz' for dimension = 3"
            in msg)
    assert "contact.conductance: got 'line'" in msg and "expected 'radius' or 'power'" in msg
    monkeypatch.setitem(models.NORMAL, "line", dataclasses.replace(
        models.NORMAL["line"], refused="a reason from the row"))
    monkeypatch.setitem(models.CONDUCTANCE, "line", dataclasses.replace(
        models.CONDUCTANCE["line"], dims=(2, 3)))
    with pytest.raises(SceneError) as ex:
        simulation(d)
    assert "contact.normal: got 'line': a reason from the row: expected 'hertz'" in str(ex.value)
    assert "contact.conductance" not in str(ex.value)


# ------------------------------------------------------------------ the slow matrix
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
@pytest.mark.parametrize("dim, normal, tangential, conductance", SUPPORTED)
def test_every_law_combination_steps(dim, normal, tangential, conductance):
    d = _scene(dim, normal, tangential, conductance)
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
