"""The scene reference in docs/ is generated from the schema and must be current."""

from conftest import ROOT

from tpd_taichi.scene import TABLES, WALL_KEYS, MATERIAL_KEYS, STAGE_KEYS, reference_markdown


def test_scene_reference_is_current():
    doc = (ROOT / "docs" / "scene-reference.md").read_text()
    assert doc == reference_markdown(), "regenerate: tpd scene-reference > docs/scene-reference.md"


def test_every_key_documented_with_its_unit():
    doc = reference_markdown()
    for keys in list(TABLES.values()) + [WALL_KEYS, MATERIAL_KEYS, STAGE_KEYS]:
        for name, spec in keys.items():
            row = next((l for l in doc.splitlines() if l.startswith(f"| `{name}` |")), None)
            assert row is not None, name
            if spec.unit:
                assert f"| {spec.unit} |" in doc
