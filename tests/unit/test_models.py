"""The model registries (tpd_taichi.models): every row names functions that exist with its
family's signature, and the scene's choices, parameters and reference follow the rows."""

import inspect

import pytest

from conftest import make_scene
from tpd_taichi import Scene, SceneError, models
from tpd_taichi.scene import CONTACT_KEYS, STAGE_KEYS

# the family signatures documented in tpd_taichi/models.py
SIGNATURES = {
    ("normal", "elastic"): "delta, a_geo, e_eff, k_geo, length",
    ("normal", "dashpot"): "c, m_eff, e_eff, a_geo, k_n, v_n",
    ("normal", "radius"): "a_geo, scale, fe, r_eff, e_real, length",
    ("conductance", "size"): "a_geo, scale, fe, r_eff, e_real, length",
    ("conductance", "conductance"): "size, k_h, fe, r_i, r_j, r_eff, e_real, length, power_c, "
                                    "power_n",
}
KERNEL_PARTS = [(fam, part, word) for (fam, part) in SIGNATURES
                for word, row in models.CONTACT_FAMILIES[fam].items() if getattr(row, part)]


@pytest.mark.parametrize("family, part, word", KERNEL_PARTS)
def test_kernel_functions_exist_with_the_family_signature(family, part, word):
    f = models.resolve(getattr(models.CONTACT_FAMILIES[family][word], part))
    assert getattr(f, "_is_taichi_function", False), f"{word}.{part} is not a ti.func"
    assert ", ".join(inspect.signature(f).parameters) == SIGNATURES[family, part]


@pytest.mark.parametrize("word", list(models.NORMAL))
def test_damping_calibration_gives_no_damping_for_elastic_contacts(word):
    """Each normal law's host calibration c(e): 0 for e = 1, growing as e falls."""
    c = models.resolve(models.NORMAL[word].damping)
    assert c(1.0) == 0.0 and 0.0 < c(0.9) < c(0.5) < c(0.1)


def test_the_scene_choices_are_the_rows():
    for key, table in models.CONTACT_FAMILIES.items():
        assert CONTACT_KEYS[key].choices == tuple(table)
        for word, row in table.items():
            assert f"{word} = {row.doc}" in CONTACT_KEYS[key].doc
    assert STAGE_KEYS["integrator"].choices == tuple(models.HEAT_INTEGRATORS)


def test_the_integrator_rows_state_the_schemes_properties():
    """theta of the one-step theta method: backward Euler 1, Crank-Nicolson 1/2; forward and
    backward Euler are monotone (M-matrices), RKL2 and Crank-Nicolson are not; the solvers
    read their theta from the rows."""
    from tpd_taichi import thermal

    H = models.HEAT_INTEGRATORS
    assert (H["implicit_euler"].theta, H["crank_nicolson"].theta) == (1.0, 0.5)
    assert [w for w, r in H.items() if r.monotone] == ["euler", "implicit_euler"]
    assert [w for w, r in H.items() if r.runner == "explicit"] == ["euler"]
    assert thermal.THETA == {"implicit_euler": 1.0, "crank_nicolson": 0.5}


def test_a_law_parameter_is_required_with_its_row_and_refused_with_another():
    with pytest.raises(SceneError) as ex:
        Scene.from_dict(make_scene({"contact.conductance": "power", "contact.power_N": 0.5}))
    assert ex.value.problems == ["<dict>: contact.power_C: missing; expected a number > 0 for "
                                 "conductance = 'power'"]
    with pytest.raises(SceneError) as ex:
        Scene.from_dict(make_scene({"contact.power_C": 1e-3}))
    assert ex.value.problems == ["<dict>: contact.power_C: only used with conductance = "
                                 "'power'"]


def test_only_a_frozen_stage_chooses_from_the_integrator_rows():
    coupled = [w for w, r in models.HEAT_INTEGRATORS.items() if r.coupled]
    assert coupled == ["euler"]
    for word in models.HEAT_INTEGRATORS:
        d = make_scene({"stages": [{"kind": "heat", "mechanics": "coupled", "duration": 1.0,
                                    "integrator": word}]})
        if word in coupled:
            Scene.from_dict(d)
        else:
            with pytest.raises(SceneError, match=r"stages\[0\]\.integrator"):
                Scene.from_dict(d)


def test_the_reference_lists_every_row():
    doc = models.reference_markdown()
    for table in list(models.CONTACT_FAMILIES.values()) + [models.HEAT_INTEGRATORS]:
        for word, row in table.items():
            line = next(ln for ln in doc.splitlines() if ln.startswith(f"| `{word}` |")
                        and row.doc in ln)
            assert ", ".join(map(str, row.dims)) in line
