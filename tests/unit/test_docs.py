"""The scene reference in docs/ is generated from the schema and must be current."""

from conftest import ROOT

from tpd_taichi.scene import (MATERIAL_KEYS, STAGE_KEYS, SWEEP_KEYS, TABLES, WALL_KEYS,
                              reference_markdown)


def test_scene_reference_is_current():
    doc = (ROOT / "docs" / "scene-reference.md").read_text()
    assert doc == reference_markdown(), "regenerate: tpd scene-reference > docs/scene-reference.md"


def _sections(doc: str) -> dict:
    """{section heading: {key: unit cell}} of the document's key tables."""
    out, rows = {}, None
    for line in doc.splitlines():
        if line.startswith("## "):
            rows = out.setdefault(line[3:], {})
        elif rows is not None and line.startswith("| `"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            rows[cells[0].strip("`")] = cells[1]
    return out


def test_every_key_documented_with_its_unit():
    """Each table of the schema has its own section, which lists exactly its keys, each with
    its own unit in its own row (a unit given to the wrong key, or a key left out, fails)."""
    sections = _sections(reference_markdown())
    tables = {("Top level" if t == "" else f"[{t}]"): keys for t, keys in TABLES.items()}
    tables.update({"[materials.NAME]": MATERIAL_KEYS, "[[stages]]": STAGE_KEYS,
                   "[sweep]": SWEEP_KEYS})
    walls = [h for h in sections if h.startswith("[walls.")]
    assert len(walls) == 1, walls
    tables[walls[0]] = WALL_KEYS
    for heading, keys in tables.items():
        assert heading in sections, heading
        rows = sections[heading]
        assert list(rows) == list(keys), heading
        for name, spec in keys.items():
            assert rows[name] == (spec.unit or ""), f"{heading} {name}: {rows[name]!r}"
