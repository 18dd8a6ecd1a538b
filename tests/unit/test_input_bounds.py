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


# ------------------------------------------------------------------------ resources
def test_huge_hex_lattice_refused_at_once():
    sc = Scene.from_dict(make_scene({"particles.generate.nx": 1_000_000_000}))
    t0 = time.perf_counter()
    (msg,) = _problems(build_bed, sc)
    assert time.perf_counter() - t0 < 1.0
    assert msg.startswith("<dict>: particles.generate.nx: 3e+09 particles")    # nx * ny
    assert "estimated" in msg and "TB of memory" in msg
    assert f"at most {LIMIT / 1e9:.3g} GB" in msg and "TPD_MEMORY_LIMIT" in msg


def test_huge_random_count_refused_at_once():
    sc = Scene.from_dict(make_scene({"particles.generate": {"kind": "random",
                                                            "count": 10 ** 9},
                                     "box": {"width": 1e3, "height": 1e3}}))
    t0 = time.perf_counter()
    msg = _one(_problems(build_bed, sc), "particles.generate.count", "estimated", "memory")
    assert time.perf_counter() - t0 < 1.0
    assert "TPD_MEMORY_LIMIT" in msg


def test_huge_box_refused_for_its_cell_grid():
    sc = Scene.from_dict(make_scene({"box": {"width": 1e6, "height": 1e6}}))
    _one(_problems(build_bed, sc), "box.width", "estimated", "cells")


def test_neighbor_capacity_bounded():
    probs = _problems(Scene.from_dict, make_scene({"neighbors.capacity": 1_000_000_000}))
    _one(probs, "neighbors.capacity", "1000000000", "<= 4096")


def test_large_capacity_on_a_large_bed_names_the_capacity():
    """The default capacity would fit: the capacity is what to change."""
    sc = Scene.from_dict(make_scene({"neighbors.capacity": 4096, "particles.generate.nx": 2000,
                                     "particles.generate.ny": 1000}))
    _one(_problems(build_bed, sc), "neighbors.capacity", "2e+06 particles", "estimated")


def test_contact_history_past_the_copy_kernels_indices_is_refused(monkeypatch):
    """2e6 particles x capacity 1000 neighbour slots fit Taichi's 32-bit field indices, but
    their contact history (slots and springs, about 2 x 1000 values a particle) does not
    fit the engine's copy buffer: refused before anything is built, naming the key."""
    monkeypatch.setenv("TPD_MEMORY_LIMIT", str(10 ** 15))   # the memory is not the question
    sc = Scene.from_dict(make_scene({"neighbors.capacity": 1000, "particles.generate.nx": 2000,
                                     "particles.generate.ny": 1000}))
    _one(_problems(build_bed, sc), "particles.generate.nx", "2e+06 particles",
         "contact history", "2^31 - 1", "neighbors.capacity")


def test_frames_and_series_every_bounded():
    d = make_scene()
    d["stages"][1]["frames"] = 1_000_000_000
    d["stages"][0]["series_every"] = 10 ** 10
    probs = _problems(Scene.from_dict, d)
    _one(probs, "stages[1].frames", "1000000000", "<= 100000")
    _one(probs, "stages[0].series_every", "<= 1e+09")


def test_random_fill_beyond_the_jamming_limit_refused_at_once():
    n, W = 1000, 0.1
    fh = n * math.pi * R0 ** 2 / (0.6 * W)          # area fraction 0.6 > RSA's 0.547
    sc = Scene.from_dict(make_scene({"particles.generate": {"kind": "random", "count": n,
                                                            "fill_height": fh},
                                     "box": {"width": W, "height": 2 * fh}}))
    t0 = time.perf_counter()
    msg = _one(_problems(build_bed, sc), "particles.generate.count", "area fraction 0.6",
               "<= 0.5", "0.547")
    assert time.perf_counter() - t0 < 1.0, msg


def test_fill_region_inside_the_box():
    W = 0.1
    d = make_scene({"particles.generate": {"kind": "random", "count": 10, "fill_height": 0.5},
                    "box": {"width": W, "height": 0.1}})
    _one(_problems(Scene.from_dict, d), "particles.generate.fill_height", "<= box.height")


# --------------------------------------------------------------------- particle files
def _file_scene(tmp_path, name):
    d = make_scene({"particles.generate": {"kind": "file", "file": name},
                    "box": {"width": 0.02, "height": 0.02}})
    return load_scene(_write(tmp_path, d))


def test_csv_with_byte_order_mark(tmp_path):
    (tmp_path / "p.csv").write_bytes("\ufeffx,y,r,T\n0.005,0.005,0.001,310\n".encode())
    bed = build_bed(_file_scene(tmp_path, "p.csv"))
    assert bed.x.tolist() == [[0.005, 0.005]] and bed.T.tolist() == [310.0]


def _h5(**data):
    def write(path):
        with h5py.File(path, "w") as f:
            for k, v in data.items():
                if isinstance(v, str) and v == "group":
                    f.create_group(k)
                else:
                    f[k] = v
    return write


COMP = np.zeros(2, dtype=[("a", "f8"), ("b", "i4")])
BAD_FILES = [  # (file name, content: bytes or a writer, words the message must hold)
    ("text.csv", b"x,y,r\n0.005,0.005,0.001\n0.01,abc,0.001\n", ["line 3", "column 'y'", "'abc'"]),
    ("textT.csv", b"x,y,r,T\n0.005,0.005,0.001,hot\n", ["line 2", "column 'T'", "'hot'"]),
    ("short.csv", b"x,y,r\n0.005,0.005\n", ["line 2", "2 field(s)", "expected 3"]),
    ("empty.csv", b"", ["empty file", "x,y,r[,T]"]),
    ("nocol.csv", b"x,y\n0.005,0.005\n", ["lacks column 'r'"]),
    ("twice.csv", b"x,y,r,r\n0.005,0.005,0.001,0.001\n", ["column 'r' 2 times"]),
    ("nul.csv", b"x,y,r\n0.005,0.0\x0005,0.001\n", ["line 2", "column 'y'"]),
    ("binary.csv", b"\xff\xfe\x00\x01garbage", ["not a UTF-8 text file"]),
    ("empty.h5", b"", ["cannot be opened as HDF5"]),
    ("text.h5", _h5(x=np.array([b"a", b"b"]), y=[0.005, 0.015], r=[1e-3, 1e-3]),
     ["dataset 'x'", "dtype |S1", "expected numbers"]),
    ("compound.h5", _h5(x=COMP, y=[0.005, 0.015], r=[1e-3, 1e-3]),
     ["dataset 'x'", "compound", "expected numbers"]),
    ("textT.h5", _h5(x=[0.005], y=[0.005], r=[1e-3], T="hot"), ["dataset 'T'", "expected numbers"]),
    ("shape.h5", _h5(x=np.zeros((2, 3)), r=[1e-3, 1e-3]), ["dataset 'x'", "shape (2, 3)",
                                                          "(N, 2)"]),
    ("shape3.h5", _h5(x=np.zeros((2, 2, 2)), r=[1e-3, 1e-3]), ["dataset 'x'", "(2, 2, 2)"]),
    ("length.h5", _h5(x=[0.005, 0.015], y=[0.005], r=[1e-3, 1e-3]), ["dataset 'y'", "shape (1,)"]),
    ("group.h5", _h5(x="group", y=[0.005], r=[1e-3]), ["'x' is a group", "not a dataset"]),
    ("nor.h5", _h5(x=[0.005], y=[0.005]), ["dataset 'r' is missing"]),
    ("run.h5", _h5(frames="group", particles="group"), ["run file has no frames"]),
]


def test_malformed_particle_files(tmp_path):
    """Every malformed file: one SceneError naming the scene, the key, the file and what is
    wrong (the line and column, or the dataset); never another exception."""
    failures = []
    for name, content, words in BAD_FILES:
        p = tmp_path / name
        p.write_bytes(content) if isinstance(content, bytes) else content(p)
        sc = _file_scene(tmp_path, name)
        try:
            build_bed(sc)
            failures.append(f"{name}: no error")
            continue
        except SceneError as e:
            msgs = e.problems
        except Exception as e:  # noqa: BLE001 - the point of the test
            failures.append(f"{name}: {type(e).__name__}: {e}")
            continue
        head = f"{tmp_path / 's.toml'}: particles.generate.file ({tmp_path / name}): "
        if len(msgs) != 1 or not msgs[0].startswith(head) or not all(w in msgs[0] for w in words):
            failures.append(f"{name}: {msgs} lacks {words}")
    assert not failures, "\n".join(failures)


def test_hdf5_size_checked_before_reading(tmp_path):
    """A dataset declared huge (no storage written) is refused from its shape, unread."""
    with h5py.File(tmp_path / "big.h5", "w") as f:
        for k in ("x", "y", "r"):
            f.create_dataset(k, shape=(10 ** 9,), dtype="f8")
    t0 = time.perf_counter()
    msg = _one(_problems(build_bed, _file_scene(tmp_path, "big.h5")), "particles.generate.file",
               "1e+09 particles", "estimated")
    assert time.perf_counter() - t0 < 1.0, msg


# ------------------------------------------------------------------------ near misses
def test_near_miss_key_keeps_its_units(tmp_path):
    d = make_scene()
    d["walls"]["top"] = {"mechanics": "piston", "load_KG": 10.0}
    d["materials"]["steel"]["youngs_Modulus"] = 1e9
    probs = _problems(load_scene, _write(tmp_path, d))
    _one(probs, "walls.top.load_KG", "unknown key", "did you mean 'load_kg'?")
    _one(probs, "materials.steel.youngs_Modulus", "unknown key", "did you mean 'youngs_modulus'?")


@pytest.mark.parametrize("dim", [2, 3])
def test_random_fill_places_every_particle_without_overlap(dim):
    # random sequential addition near its limit: checked pair by pair (brute force), inside
    # the fill region, and the same bed again for the same seed
    from tpd_taichi.neighbors import brute_force_pairs

    over = {"particles.generate": {"kind": "random", "count": 70 if dim == 2 else 120,
                                   "fill_height": 0.03},
            "particles.radius_spread": 0.2, "box": {"width": 0.05, "height": 0.05}}
    if dim == 3:
        over.update({"dimension": 3, "box": {"width": 0.02, "depth": 0.02, "height": 0.05}})
    d = make_scene(over)
    if dim == 3:
        d["particles"].pop("length", None)
    sc = Scene.from_dict(d)
    bed = build_bed(sc)
    assert bed.x.shape == (len(bed.r), dim) and len(bed.r) == over["particles.generate"]["count"]
    i, j = brute_force_pairs(bed.x, bed.r, 0.0)
    assert len(i) == 0, "overlapping particles"
    assert np.all(bed.x - bed.r[:, None] >= 0.0)
    sides = [sc.box["width"]] + ([sc.box["depth"]] if dim == 3 else [])
    assert np.all(bed.x[:, :-1] + bed.r[:, None] <= np.array(sides))
    assert np.all(bed.x[:, -1] + bed.r <= 0.03 + 1e-15)
    again = build_bed(Scene.from_dict(d))
    assert np.array_equal(again.x, bed.x)
