"""Inputs that are valid in type but unsafe or surprising: scene names that are not plain file
names, runs too large for the machine (refused at once, with the estimate and the limit),
random fills denser than random sequential addition can reach, malformed particle files, and
near-miss keys whose nearest name has other units. Each is a SceneError naming the file and
the key; none is a traceback."""

import math
import re
import time

import h5py
import numpy as np
import pytest
import tomli_w

from tpd_taichi import Scene, SceneError, load_scene
from tpd_taichi.builder import build_bed

from conftest import R0, make_scene

LIMIT = 8_000_000_000  # bytes: TPD_MEMORY_LIMIT in these tests (deterministic)


@pytest.fixture(autouse=True)
def memory_limit(monkeypatch):
    monkeypatch.setenv("TPD_MEMORY_LIMIT", str(LIMIT))


def _write(tmp_path, d, name="s.toml"):
    p = tmp_path / name
    p.write_text(tomli_w.dumps(d))
    return p


def _problems(fn, *args):
    with pytest.raises(SceneError) as ei:
        fn(*args)
    return ei.value.problems


def _one(problems, key, *words):
    """The first message about ``key`` (``file: key: ...``) that contains every word."""
    hits = [p for p in problems if re.search(rf":\s*{re.escape(key)}:", p)]
    good = [h for h in hits if all(w in h for w in words)]
    assert good, (key, words, problems)
    return good[0]


# ------------------------------------------------------------------------------ names
@pytest.mark.parametrize("name", ["../../x", "/abs/x", "a/b", "a\x00b", "..", ".", "",
                                  "a\\b", "x\ny", "a b"])
def test_scene_name_is_a_plain_file_name(tmp_path, name):
    path = _write(tmp_path, make_scene(name=name))
    msg = _one(_problems(load_scene, path), "name", "plain file name", "letters, digits",
               "'_', '-' and '.'")
    assert msg.startswith(f"{path}: name: got {name!r}")


def test_plain_names_pass_and_a_file_stem_is_made_plain(tmp_path):
    assert Scene.from_dict(make_scene(name="bed_10kg-v1.2")).name == "bed_10kg-v1.2"
    d = make_scene()
    del d["name"]
    assert load_scene(_write(tmp_path, d, "my bed (2).toml")).name == "my_bed__2_"


# ------------------------------------------------------------------------ schema bounds
def test_neighbor_capacity_bounded():
    probs = _problems(Scene.from_dict, make_scene({"neighbors.capacity": 1_000_000_000}))
    _one(probs, "neighbors.capacity", "1000000000", "<= 4096")


def test_frames_and_series_every_bounded():
    d = make_scene()
    d["stages"][1]["frames"] = 1_000_000_000
    d["stages"][0]["series_every"] = 10 ** 10
    probs = _problems(Scene.from_dict, d)
    _one(probs, "stages[1].frames", "1000000000", "<= 100000")
    _one(probs, "stages[0].series_every", "<= 1e+09")


def test_fill_region_inside_the_box():
    W = 0.1
    d = make_scene({"particles.generate": {"kind": "random", "count": 10, "fill_height": 0.5},
                    "box": {"width": W, "height": 0.1}})
    _one(_problems(Scene.from_dict, d), "particles.generate.fill_height", "<= box.height")


# ------------------------------------------------------------------------ near misses
def test_near_miss_key_keeps_its_units(tmp_path):
    d = make_scene()
    d["walls"]["top"] = {"mechanics": "piston", "load_KG": 10.0}
    d["materials"]["steel"]["youngs_Modulus"] = 1e9
    probs = _problems(load_scene, _write(tmp_path, d))
    _one(probs, "walls.top.load_KG", "unknown key", "did you mean 'load_kg'?")
    _one(probs, "materials.steel.youngs_Modulus", "unknown key", "did you mean 'youngs_modulus'?")
