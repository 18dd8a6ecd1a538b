"""Bad scene files: every problem reported at once, naming the file, the key path and the
expected value; unknown keys with the nearest valid name; missing files; overlapping packings."""

import copy
import re
from pathlib import Path

import pytest
import tomli_w

import tpd_taichi
from tpd_taichi import SceneError, load_scene
from tpd_taichi.builder import build_bed

from conftest import make_scene, tomllib, write_particles, R0


def _write(tmp_path: Path, d: dict, name="bad.toml") -> Path:
    p = tmp_path / name
    p.write_text(tomli_w.dumps(d))
    return p


def _problems(path) -> list[str]:
    with pytest.raises(SceneError) as ei:
        load_scene(path)
    return ei.value.problems


def _about(problems, key):
    return [p for p in problems if re.search(rf":\s*{re.escape(key)}:", p)]


def _one(problems, key, *words):
    """A message about ``key`` that contains every word (the first one that does)."""
    hits = _about(problems, key)
    assert hits, (key, problems)
    good = [h for h in hits if all(w in h for w in words)]
    assert good, (key, words, hits)
    return good[0]


def _keys(problems, source):
    """The key paths named by the messages."""
    return {p[len(f"{source}: "):].split(": ")[0] for p in problems}


def test_valid_base_scene_loads(tmp_path):
    sc = load_scene(_write(tmp_path, make_scene(), "ok.toml"))
    assert sc.name == "test"
    assert sc.materials["steel"].youngs_modulus == 193e9
    assert len(build_bed(sc).r) == 12


def test_all_problems_reported_at_once(tmp_path):
    d = make_scene()
    d["materials"]["steel"]["densty"] = 7900.0                 # typo -> density
    d["materials"]["steel"]["poisson_ratio"] = 0.7            # > 0.5
    d["particles"]["radius"] = -1.0                            # <= 0
    d["particles"]["generate"]["kind"] = "hexagonal"           # not a choice
    d["time"] = {"dt_mech": "fast"}                            # not a number / auto
    d["walls"]["bottom"]["temperature"] = "hot"                # not a number
    d["stages"][1]["duration"] = 0.0                           # must be > 0
    d["stages"].append({"kind": "cook"})                       # unknown stage kind
    path = _write(tmp_path, d)
    probs = _problems(path)
    for p in probs:
        assert p.startswith(f"{path}: "), p                    # every message names the file
    _one(probs, "materials.steel.densty", "unknown key", "'density'")
    _one(probs, "materials.steel.poisson_ratio", "0.7", "<= 0.5")
    _one(probs, "particles.radius", "-1.0", "> 0")
    _one(probs, "particles.generate.kind", "'hexagonal'", "'hex'")
    _one(probs, "time.dt_mech", "'fast'", "'auto'")
    _one(probs, "walls.bottom.temperature", "'hot'", "a number")
    _one(probs, "stages[1].duration", "0.0", "> 0")
    _one(probs, "stages[2].kind", "'cook'", "'pack'", "'heat'")
    assert _keys(probs, path) == {
        "materials.steel.densty", "materials.steel.poisson_ratio", "particles.radius",
        "particles.generate.kind", "time.dt_mech", "walls.bottom.temperature",
        "stages[1].duration", "stages[2].kind"}, probs


def test_invalid_value_not_also_reported_missing(tmp_path):
    d = make_scene()
    d["walls"]["bottom"]["temperature"] = "hot"
    d["particles"]["generate"]["nx"] = 0
    d["stages"][1]["duration"] = -1.0
    probs = _problems(_write(tmp_path, d))
    for key in ("walls.bottom.temperature", "particles.generate.nx", "stages[1].duration"):
        hits = _about(probs, key)
        assert len(hits) == 1 and "missing" not in hits[0], hits


@pytest.mark.parametrize("table,key,near", [
    ("materials.steel", "densty", "density"),
    ("particles", "raduis", "radius"),
    ("particles.generate", "spacng", "spacing"),
    ("walls.bottom", "temprature", "temperature"),
    ("", "gravty", "gravity"),
    ("neighbors", "skn", "skin"),
    ("time", "dt_heta", "dt_heat"),
])
def test_unknown_key_nearest_name(tmp_path, table, key, near):
    d = make_scene()
    t = d
    for part in filter(None, table.split(".")):
        t = t.setdefault(part, {})
    t[key] = 1.0
    probs = _problems(_write(tmp_path, d))
    full = f"{table}.{key}" if table else key
    _one(probs, full, "unknown key", f"did you mean {near!r}")


def test_unknown_wall_name(tmp_path):
    d = make_scene()
    d["walls"]["botom"] = {"thermal": "insulated"}
    _one(_problems(_write(tmp_path, d)), "walls.botom", "unknown key", "'bottom'")


def test_missing_required_keys(tmp_path):
    d = make_scene()
    del d["materials"]["steel"]["preset"]      # now density, E, nu, k, c are missing
    del d["particles"]["length"]
    del d["stages"]
    probs = _problems(_write(tmp_path, d))
    for k in ("density", "youngs_modulus", "poisson_ratio", "conductivity", "heat_capacity"):
        _one(probs, f"materials.steel.{k}", "missing", "expected")
    _one(probs, "particles.length", "missing", "in m > 0")
    _one(probs, "stages", "missing")


def test_cross_key_rules(tmp_path):
    d = make_scene()
    d["walls"]["bottom"] = {"thermal": "fixed"}                        # no temperature
    d["walls"]["left"] = {"mechanics": "piston", "load_kg": 1.0}       # only top can be piston
    d["walls"]["right"] = {"temperature": 300.0}                       # insulated + temperature
    d["stages"].append({"kind": "load"})                               # top is not a piston
    d["particles"]["material"] = "copper"                              # undefined material
    probs = _problems(_write(tmp_path, d))
    _one(probs, "walls.bottom.temperature", "missing")
    _one(probs, "walls.left.mechanics", "only the top wall")
    _one(probs, "walls.right.temperature", "thermal = 'fixed'")
    _one(probs, "stages[2].kind", "piston")
    _one(probs, "particles.material", "'copper'", "steel")


def test_duplicate_stage_names(tmp_path):
    d = make_scene()
    d["stages"].append({"kind": "pack"})
    _one(_problems(_write(tmp_path, d)), "stages[2].name", "'pack'", "unique")


def test_wrong_types_and_bools(tmp_path):
    d = make_scene()
    d["seed"] = 1.5
    d["time"] = {"force": "yes"}  # noqa
    d["particles"]["generate"]["nx"] = True      # a bool is not an integer
    probs = _problems(_write(tmp_path, d))
    _one(probs, "seed", "1.5", "an integer")
    _one(probs, "time.force", "'yes'", "true or false")
    _one(probs, "particles.generate.nx", "True", "an integer")


def test_scene_file_missing_and_not_toml(tmp_path):
    probs = _problems(tmp_path / "nope.toml")
    assert len(probs) == 1 and "nope.toml" in probs[0] and "not found" in probs[0]
    p = tmp_path / "garbage.toml"
    p.write_text("name = \n[[[")
    probs = _problems(p)
    assert len(probs) == 1 and "garbage.toml" in probs[0] and "TOML" in probs[0]


def test_missing_particle_file(tmp_path):
    d = make_scene()
    d["particles"]["generate"] = {"kind": "file", "file": "absent.csv"}
    d["box"] = {"width": 0.02}
    path = _write(tmp_path, d)
    probs = _problems(path)
    msg = _one(probs, "particles.generate.file", "'absent.csv'", "not found")
    assert str(tmp_path / "absent.csv") in msg      # resolved relative to the scene file
    _one(probs, "box.height", "missing")             # reported together with the file problem


def test_particle_file_relative_to_scene(tmp_path):
    sub = tmp_path / "sub"
    sub.mkdir()
    write_particles(sub / "p.csv", [[0.005, 0.005], [0.015, 0.005]], [R0, R0], [300.0, 310.0])
    d = make_scene()
    d["particles"]["generate"] = {"kind": "file", "file": "p.csv"}
    d["box"] = {"width": 0.02, "height": 0.02}
    bed = build_bed(load_scene(_write(sub, d, "s.toml")))
    assert bed.x.tolist() == [[0.005, 0.005], [0.015, 0.005]]
    assert bed.T.tolist() == [300.0, 310.0]


def test_malformed_particle_file(tmp_path):
    (tmp_path / "p.csv").write_text("x,y,r\n0.005,0.005,0.001\n0.01,abc,0.001\n")
    d = make_scene()
    d["particles"]["generate"] = {"kind": "file", "file": "p.csv"}
    d["box"] = {"width": 0.02, "height": 0.02}
    with pytest.raises(SceneError) as ei:
        build_bed(load_scene(_write(tmp_path, d)))
    (msg,) = ei.value.problems
    assert "particles.generate.file" in msg and "line 3" in msg and "bad.toml" in msg


def test_overlapping_packing_names_the_pair(tmp_path):
    r = 1e-3
    x = [[0.005, 0.005], [0.010, 0.005], [0.0119, 0.005]]   # 1 and 2 overlap by 0.1 mm
    write_particles(tmp_path / "p.csv", x, [r, r, r])
    d = make_scene()
    d["particles"]["generate"] = {"kind": "file", "file": "p.csv"}
    d["box"] = {"width": 0.02, "height": 0.02}
    path = _write(tmp_path, d)
    with pytest.raises(SceneError) as ei:
        build_bed(load_scene(path))
    (msg,) = ei.value.problems
    assert msg.startswith(f"{path}: particles.generate.file (") and "p.csv" in msg
    assert "particles 1 and 2 overlap" in msg and "overlaps = 'keep'" in msg
    assert "0.0001" in msg or "1e-04" in msg or "0.0001" in msg.replace("1e-4", "0.0001")


def test_particle_outside_box(tmp_path):
    write_particles(tmp_path / "p.csv", [[0.0005, 0.005]], [1e-3])
    d = make_scene()
    d["particles"]["generate"] = {"kind": "file", "file": "p.csv"}
    d["box"] = {"width": 0.02, "height": 0.02}
    with pytest.raises(SceneError) as ei:
        build_bed(load_scene(_write(tmp_path, d)))
    msg = ei.value.problems[0]
    assert "particle 0" in msg and "outside the box" in msg
    assert "0.0005 m into the left wall" in msg


def test_compressed_state_is_kept_up_to_max_overlap(tmp_path):
    """overlaps = 'keep' (a restart) accepts overlaps up to contact.max_overlap of the radius,
    with particles and with walls, and names the pairs beyond it."""
    r = 1e-3
    x = [[0.005, 0.005], [0.00699, 0.005], [0.0105, 0.00099]]  # 0-1 by 1 % r, 2 into the floor
    write_particles(tmp_path / "p.csv", x, [r, r, r])
    d = make_scene()
    d["particles"]["generate"] = {"kind": "file", "file": "p.csv", "overlaps": "keep"}
    d["box"] = {"width": 0.02, "height": 0.02}
    bed = build_bed(load_scene(_write(tmp_path, d)))
    assert len(bed.r) == 3
    d["contact"] = {"max_overlap": 0.005}
    with pytest.raises(SceneError) as ei:
        build_bed(load_scene(_write(tmp_path, d)))
    msgs = "\n".join(ei.value.problems)
    assert "particles 0 and 1 overlap" in msgs and "contact.max_overlap" in msgs
    assert "particle 2" in msgs and "bottom wall" in msgs


def test_box_too_small_for_hex(tmp_path):
    d = make_scene()
    d["box"] = {"width": 0.001, "height": 0.001}
    with pytest.raises(SceneError) as ei:
        build_bed(load_scene(_write(tmp_path, d)))
    keys = " ".join(ei.value.problems)
    assert "box.width" in keys and "box.height" in keys


def test_from_dict_and_replace():
    sc = tpd_taichi.Scene.from_dict(make_scene())
    assert sc.source == "<dict>"
    s2 = sc.replace(**{"walls.bottom.temperature": 400.0, "particles.generate.nx": 5})
    assert s2.walls["bottom"].temperature == 400.0 and s2.particles.generate.nx == 5
    assert sc.walls["bottom"].temperature == 350.0            # the original is unchanged
    with pytest.raises(SceneError) as ei:
        sc.replace(**{"particles.generate.nx": 0})
    assert any("particles.generate.nx" in p for p in ei.value.problems)
    # the resolved scene round-trips through TOML
    again = tpd_taichi.Scene.from_dict(tomllib.loads(sc.to_toml()))
    assert again.resolved == sc.resolved


def test_piston_load_units():
    d = make_scene()
    d["walls"]["top"] = {"mechanics": "piston", "load_kg": 10.0}
    sc = tpd_taichi.Scene.from_dict(d)
    assert sc.walls["top"].load == pytest.approx(98.0665, rel=1e-15)
    s2 = sc.replace(**{"walls.top.load_N": 5.0})
    assert s2.walls["top"].load == 5.0
    d["walls"]["top"]["load_N"] = 3.0      # both units at once
    with pytest.raises(SceneError) as ei:
        tpd_taichi.Scene.from_dict(d)
    assert any("walls.top.load_N" in p and "exactly one" in p for p in ei.value.problems)
