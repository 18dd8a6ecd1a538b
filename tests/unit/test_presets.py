"""Material presets: every preset validates as a scene material, has physically plausible
values (and the derived diffusivity and Rayleigh-wave speed of a real solid), and is listed with
its source in the generated scene reference."""

import math

import pytest

import tpd_taichi as tp
from tpd_taichi.scene import MATERIAL_KEYS, PRESET_SOURCES, PRESETS, reference_markdown

from conftest import make_scene

#: plausible ranges for dense engineering solids at room temperature (not the schema's bounds,
#: which only reject the impossible)
PLAUSIBLE = {"density": (1000.0, 22000.0), "youngs_modulus": (1e9, 1.2e12),
             "poisson_ratio": (0.1, 0.45), "conductivity": (0.1, 430.0),
             "heat_capacity": (100.0, 2000.0), "friction": (0.05, 1.0),
             "restitution": (0.1, 0.99)}
COMMON = ("ss304", "ss316", "al6061_t6", "copper", "soda_lime_glass", "alumina")


def test_the_common_materials_have_presets():
    assert set(COMMON) <= set(PRESETS)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_preset_validates_and_is_plausible(name):
    vals = PRESETS[name]
    assert set(vals) == set(MATERIAL_KEYS) - {"preset"}, "every material key, no other"
    scene = tp.Scene.from_dict(make_scene({"materials": {"m": {"preset": name}},
                                           "particles.material": "m"}))
    mat = scene.materials["m"]
    for key, (lo, hi) in PLAUSIBLE.items():
        assert lo <= getattr(mat, key) <= hi, (name, key, getattr(mat, key))
        assert getattr(mat, key) == vals[key]
    alpha = mat.conductivity / (mat.density * mat.heat_capacity)   # m^2/s
    assert 1e-7 < alpha < 2e-4, (name, alpha)       # glass ~4e-7 ... copper ~1.1e-4
    c_shear = math.sqrt(mat.shear_modulus / mat.density)           # m/s
    assert 1000 < c_shear < 8000, (name, c_shear)   # glass ~3400, alumina ~6400


def test_a_key_next_to_a_preset_overrides_it():
    scene = tp.Scene.from_dict(make_scene({"materials": {"m": {"preset": "copper",
                                                               "restitution": 0.2}},
                                           "particles.material": "m"}))
    assert scene.materials["m"].restitution == 0.2
    assert scene.materials["m"].conductivity == PRESETS["copper"]["conductivity"]


def test_reference_lists_every_preset_with_its_source():
    doc = reference_markdown()
    assert "not measured" in doc
    for name in PRESETS:
        row = next(l for l in doc.splitlines() if l.startswith(f"| `{name}` |"))
        assert PRESET_SOURCES[name] in row
