"""The run file reader (tpd_taichi.open_run / RunFile) against what the Simulation API returned
while the run went, the self-describing layout ("tpd-run 2": units, name arrays, index dtypes,
compression) read back with h5py, and the first layout ("tpd-run 1", tests/data/run_v1.h5)
still read everywhere."""

import math
import sys

import h5py
import numpy as np
import pytest

import tpd_taichi
from tpd_taichi import io
from tpd_taichi.cli import main

from conftest import ROOT, make_scene, tomllib

V1 = ROOT / "tests" / "data" / "run_v1.h5"
SI = {"m", "K", "N", "W/K", "W", "J", "kg", "J/K", "m/s", "rad/s", "s", "1"}

# pack 6000 steps (the bottom row lands and touches), 3 frames; a coupled heat stage of 40
# steps, 4 frames; + the initial frame
SCENE = make_scene({
    "time.dt_mech": 3e-7,
    "stages": [{"kind": "pack", "max_time": 6000 * 3e-7 * (1 - 1e-9), "frames": 3,
                "series_every": 2000, "ke_threshold": 1e-30, "damping": 200.0},
               {"kind": "heat", "mechanics": "coupled", "duration": 40 * 3e-7, "frames": 4,
                "series_every": 10}],
    "output.velocities": True,
})


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A run through the API; every frame the callbacks saw, and the state at the end. Every
    non-empty frame dataset is compressed here (COMPRESS_MIN_BYTES = 0), so the readers are
    held to compressed data too."""
    out = tmp_path_factory.mktemp("reader") / "run.h5"
    seen = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(io, "COMPRESS_MIN_BYTES", 0)
        sim = tpd_taichi.Simulation(tpd_taichi.Scene.from_dict(SCENE), arch="cpu",
                                    output=out)
        sim.on_frame(lambda s, fr: seen.append(
            dict(time=fr["time"], T=fr["T"].copy(), x=fr["x"].copy(), stage=fr["stage"],
                 contacts={k: v.copy() for k, v in fr["contacts"].items()})))
        sim.run()
    return dict(path=out, sim=sim, seen=seen, end=sim.particles(), contacts=sim.contacts(),
                wall_contacts=sim.wall_contacts())


def test_frames_equal_what_the_simulation_returned(run):
    end, seen = run["end"], run["seen"]
    with tpd_taichi.open_run(run["path"]) as r:
        assert r.status == "complete" and r.format == "tpd-run 2"
        assert len(r) == len(seen) == 1 + 3 + 4
        last = r.frame(-1)
        for k in ("x", "v", "omega", "T"):
            np.testing.assert_array_equal(last[k], end[k])
        np.testing.assert_array_equal(last["r"], end["r"])
        for k in range(len(r)):
            fr = r.frame(k)
            assert fr["time"] == seen[k]["time"] and fr["stage"] == seen[k]["stage"]
            np.testing.assert_array_equal(fr["T"], seen[k]["T"])
            np.testing.assert_array_equal(fr["x"], seen[k]["x"])
            assert set(fr["contacts"]) == set(seen[k]["contacts"])     # no "pairs" view
            for name, v in seen[k]["contacts"].items():
                np.testing.assert_array_equal(fr["contacts"][name], v)
        assert len(run["contacts"]["i"]) > 0                            # the bed touches
        for name, v in run["contacts"].items():
            np.testing.assert_array_equal(last["contacts"][name], v)
        for name, v in run["wall_contacts"].items():
            np.testing.assert_array_equal(last["wall_contacts"][name], v)
        np.testing.assert_array_equal(r.times, [s["time"] for s in seen])
        p = r.particles()
        np.testing.assert_array_equal(p["m"], end["m"])
        np.testing.assert_array_equal(p["id"], np.arange(len(end["r"])))


def test_frame_at_iteration_and_indexing(run):
    with tpd_taichi.open_run(run["path"]) as r:
        t = r.times
        for k in range(len(r)):
            assert r.frame_at(time=t[k])["time"] == t[k]
        mid = 0.5 * (t[-2] + t[-1])
        assert r.frame_at(time=mid + 1e-12)["time"] == t[-1]
        assert r.frame_at(time=mid - 1e-12)["time"] == t[-2]
        assert r.frame_at(time=-1.0)["time"] == t[0] and r.frame_at(time=1e9)["time"] == t[-1]
        assert [fr["time"] for fr in r] == list(t)
        np.testing.assert_array_equal(r.frame(-len(r))["T"], r.frame(0)["T"])
        with pytest.raises(IndexError, match="out of range"):
            r.frame(len(r))


def test_scene_checks_stages_and_series(run):
    sim = run["sim"]
    with tpd_taichi.open_run(run["path"]) as r:
        assert r.scene == tomllib.loads(sim.scene.to_toml())
        assert tpd_taichi.Scene.from_dict(r.scene).stages == sim.scene.stages
        written = {k: v for k, v in sim.checks.items() if v is not None}
        assert set(r.checks) == set(written)
        for k, v in written.items():
            np.testing.assert_equal(r.checks[k], v, err_msg=k)
        assert list(r.stages) == ["pack", "heat"]
        for name, log in sim.stage_log.items():
            assert r.stages[name]["steps"] == log["steps"]
            assert r.stages[name]["t_end"] == log["t_end"]
        s = r.series()
        assert r.series_stages == ["pack", "heat"]
        assert s["stage"].tolist() == [0] * 3 + [1] * 4
        C = r.particles()["C"]
        assert s["heat_stored"][-1] == pytest.approx(math.fsum(C * r.frame(-1)["T"]), rel=1e-14)
        assert s["wall_energy"].shape == (7, 4) and s["wall_force"].shape == (7, 4, 2)


def test_series_dataset_is_labelled_xarray(run):
    pytest.importorskip("xarray")
    with tpd_taichi.open_run(run["path"]) as r:
        ds = r.series_dataset()
        s = r.series()
    np.testing.assert_array_equal(ds["time"].values, s["time"])
    np.testing.assert_array_equal(ds["wall_energy"].sel(wall="bottom").values,
                                  s["wall_energy"][:, 2])
    np.testing.assert_array_equal(ds["wall_force"].sel(wall="top", axis="y").values,
                                  s["wall_force"][:, 3, 1])
    assert list(ds["stage"].values) == ["pack"] * 3 + ["heat"] * 4
    assert ds["wall_q"].attrs["units"] == "W" and ds["time"].attrs["units"] == "s"
    assert ds["heat_stored"].attrs["units"] == "J"


def test_series_dataset_without_xarray_says_how_to_install(run, monkeypatch):
    monkeypatch.setitem(sys.modules, "xarray", None)        # import xarray -> ImportError
    with tpd_taichi.open_run(run["path"]) as r:
        with pytest.raises(ImportError, match=r"tpd-taichi\[analysis\]"):
            r.series_dataset()
        assert len(r.series()["time"]) == 7                 # the NumPy form needs nothing


def test_layout_is_self_describing(run):
    """Read with h5py alone: units on every dataset, names as string arrays, one index dtype,
    compressed frame data, the pairs view equal to (i, j)."""
    with h5py.File(run["path"], "r") as f:
        assert f.attrs["format"] == "tpd-run 2"
        missing, units = [], {}

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset) and not name.startswith("checkpoint") \
                    and name != "scene":
                if "units" not in obj.attrs:
                    missing.append(name)
                else:
                    units[name] = obj.attrs["units"]
        f.visititems(visit)
        assert not missing, missing
        assert set(units.values()) <= SI, set(units.values()) - SI
        last = f"frames/{sorted(f['frames'])[-1]}"
        expect = {f"{last}/x": "m", f"{last}/T": "K", f"{last}/v": "m/s",
                  f"{last}/omega": "rad/s", f"{last}/contacts/H": "W/K",
                  f"{last}/contacts/q": "W", f"{last}/contacts/fn": "N",
                  f"{last}/wall_contacts/xi": "m", "particles/C": "J/K", "particles/m": "kg",
                  "series/wall_energy": "J", "series/time": "s", "series/step": "1"}
        assert {k: units[k] for k in expect} == expect
        assert list(f.attrs["wall_names"].astype(str)) == ["left", "right", "bottom", "top"]
        assert list(f["particles"].attrs["materials"].astype(str)) == ["steel"]
        assert list(f["series"].attrs["stages"].astype(str)) == ["pack", "heat"]
        for name in f["frames"]:
            g = f["frames"][name]
            dtypes = {g[p].dtype for p in ("contacts/i", "contacts/j", "wall_contacts/i",
                                           "wall_contacts/wall")}
            assert dtypes == {np.dtype(np.int32)}, (name, dtypes)
            for k in ("x", "T", "v", "omega"):
                assert g[k].compression == "gzip" and g[k].shuffle, (name, k)
            c = g["contacts"]
            if c["i"].shape[0]:
                assert c["pairs"].is_virtual
                np.testing.assert_array_equal(c["pairs"][()],
                                              np.stack([c["i"][()], c["j"][()]], axis=1))
        assert f["particles/material"].dtype == np.int32


def test_first_layout_still_readable_everywhere(tmp_path, capsys):
    """tests/data/run_v1.h5 was written by the first layout (space-joined names, no units,
    int64 wall indices): open_run, read_frame, run_context, info and render read it."""
    with h5py.File(V1, "r") as f:                           # what it holds, read by h5py
        assert f.attrs["format"] == "tpd-run 1" and f.attrs["wall_names"] == \
            "left right bottom top"
        T_last = f["frames/00003/T"][()]
        walls0 = f["frames/00000/walls"][()]
        wc = f["frames/00003/wall_contacts/wall"][()]
        nser = f["series/time"].shape[0]
    with tpd_taichi.open_run(V1) as r:
        assert r.format == "tpd-run 1" and r.status == "complete" and len(r) == 4
        assert r.wall_names == ["left", "right", "bottom", "top"]
        assert r.materials == ["steel"] and r.series_stages == ["pack", "heat"]
        np.testing.assert_array_equal(r.frame(-1)["T"], T_last)
        np.testing.assert_array_equal(r.frame(-1)["wall_contacts"]["wall"], wc)
        np.testing.assert_array_equal(r.particles()["id"], np.arange(12))
        assert len(r.series()["time"]) == nser
        assert r.scene["name"] == "v1"
    np.testing.assert_array_equal(io.read_frame(V1, -1)["T"], T_last)
    ctx = io.run_context(V1)
    assert ctx["box"] == (walls0[1], walls0[3])
    assert main(["info", str(V1)]) == 0
    assert "tpd-run 1" in capsys.readouterr().out
    assert main(["render", str(V1), "--frames", "-1", "-o", str(tmp_path / "png"),
                 "--quiet"]) == 0
    assert (tmp_path / "png" / "thermal_00003.png").is_file()


def test_open_run_refuses_what_is_not_a_run_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.h5"):
        tpd_taichi.open_run(tmp_path / "missing.h5")
    text = tmp_path / "notes.h5"
    text.write_text("not HDF5\n")
    with pytest.raises(OSError):
        tpd_taichi.open_run(text)
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f.attrs["format"] = "something else"
    with pytest.raises(ValueError, match=r"other\.h5: not a tpd run file .*'tpd-run 2'"):
        tpd_taichi.open_run(other)
