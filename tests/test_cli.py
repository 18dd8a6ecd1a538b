"""Command line: exit codes, files written, ``tpd info``, ``tpd validate``, every shipped scene
runs a few steps, and the run file is complete and self-consistent."""

import math
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import tomli_w

import tpd_taichi
from tpd_taichi.cli import main

from conftest import ROOT, make_scene, tomllib

SCENES = sorted((ROOT / "scenes").glob("*.toml"))
SHIPPED = SCENES + sorted((ROOT / "tpd_taichi" / "scenes").glob("*.toml"))
BIG = 5000          # scenes with more particles than this run their smoke test only with -m slow

# a small run with known frame and series counts:
#   pack: 6000 steps (the bottom row lands: gaps <= 5 um fall in < 1 ms), series_every 2000
#     -> 3 samples; frames = 3 -> 3 frames (a threshold of 1e-30 J: it cannot converge early)
#   heat (coupled, 40 steps of dt_mech), series_every 10, frames = 4 -> 4 samples, 4 frames
#   + the initial frame
N_PACK = 6000
SMALL = make_scene({
    "time.dt_mech": 3e-7,
    "stages": [{"kind": "pack", "max_time": N_PACK * 3e-7 * (1 - 1e-9), "frames": 3,
                "series_every": 2000, "ke_threshold": 1e-30, "damping": 200.0},
               {"kind": "heat", "mechanics": "coupled", "duration": 40 * 3e-7, "frames": 4,
                "series_every": 10}],
    "output.velocities": True,
})


def _write(path: Path, d: dict) -> Path:
    path.write_text(tomli_w.dumps(d))
    return path


def _count(d):
    g = d["particles"]["generate"]
    return g["nx"] * g["ny"] if g.get("kind", "hex") == "hex" else g.get("count", 0)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cli")
    scene = _write(tmp / "small.toml", SMALL)
    out = tmp / "out"
    rc = main(["run", str(scene), "-o", str(out), "--quiet"])
    return dict(rc=rc, scene=scene, out=out, h5=out / "run.h5")


def test_run_exit_zero_and_file(small_run, capsys):
    assert small_run["rc"] == 0
    assert small_run["h5"].is_file()


def test_run_file_layout_and_status(small_run):
    with h5py.File(small_run["h5"], "r") as f:
        assert f.attrs["status"] == "complete"
        assert f.attrs["format"] == "tpd-run 2"
        assert int(f.attrs["n_particles"]) == 12
        assert {"frames", "scene", "series", "particles", "stages", "checks"} <= set(f)
        # the stored scene is the resolved scene, valid and equal
        text = f["scene"][()].decode() if isinstance(f["scene"][()], bytes) else f["scene"][()]
        again = tpd_taichi.Scene.from_dict(tomllib.loads(text))
        orig = tpd_taichi.load_scene(small_run["scene"])
        assert again.stages == orig.stages and again.materials == orig.materials
        C = np.asarray(f["particles/C"])
        r = np.asarray(f["particles/r"])
        assert np.allclose(C, 8000 * math.pi * r ** 2 * 6.35e-3 * 500, rtol=1e-14, atol=0)
        st = f["stages"]
        assert set(st) == {"pack", "heat"}
        assert int(st["pack"].attrs["steps"]) == N_PACK
        assert not st["pack"].attrs["converged"]
        assert int(st["heat"].attrs["steps"]) == 40
        frames = sorted(f["frames"])
        assert frames == [f"{k:05d}" for k in range(len(frames))]
        assert len(frames) == 1 + 3 + 4
        times = [f["frames"][k].attrs["time"] for k in frames]
        assert np.all(np.diff(times) > 0)
        last = f["frames"][frames[-1]]
        assert last.attrs["stage"] == "heat"
        for k in ("x", "T", "v", "omega", "walls"):
            assert k in last
        assert last["x"].shape == (12, 2) and last["T"].shape == (12,)
        assert {"i", "j", "fn", "ft", "a", "H", "q"} <= set(last["contacts"])
        assert {"i", "wall", "fn", "a", "H", "q"} <= set(last["wall_contacts"])


def test_run_file_series_consistent(small_run):
    with h5py.File(small_run["h5"], "r") as f:
        s = {k: np.asarray(v) for k, v in f["series"].items()}
        n = len(s["time"])
        assert n == 3 + 4
        for k, v in s.items():
            assert v.shape[0] == n, k
        assert s["wall_force"].shape == (n, 4, 2) and s["wall_energy"].shape == (n, 4)
        assert np.all(np.diff(s["time"]) > 0) and np.all(np.diff(s["step"]) > 0)
        assert s["stage"].tolist() == [0] * (n - 4) + [1] * 4
        assert s["step"][-1] == N_PACK + 40
        # heat stored in the series = sum C T of the last frame (independent recomputation)
        C = np.asarray(f["particles/C"])
        T = np.asarray(f["frames"][sorted(f["frames"])[-1]]["T"])
        assert s["heat_stored"][-1] == pytest.approx(math.fsum(C * T), rel=1e-14)
        # and its change over the heat stage = the wall energy passed in it
        k0 = n - 5
        dE = s["heat_stored"][-1] - s["heat_stored"][k0]
        assert dE > 0
        assert dE == pytest.approx(s["wall_energy"][-1].sum() - s["wall_energy"][k0].sum(),
                                   rel=1e-9)


def test_info(small_run, capsys):
    assert main(["info", str(small_run["h5"])]) == 0
    out = capsys.readouterr().out
    assert "complete" in out and "frames" in out and "pack" in out and "heat" in out


def test_info_bad_file(tmp_path, capsys):
    p = tmp_path / "x.h5"
    with h5py.File(p, "w") as f:
        f.attrs["format"] = "other"
    assert main(["info", str(p)]) == 2
    assert main(["info", str(tmp_path / "missing.h5")]) == 2


def test_existing_output_needs_force(small_run, capsys):
    before = small_run["h5"].stat().st_mtime_ns
    assert main(["run", str(small_run["scene"]), "-o", str(small_run["out"]), "--quiet",
                 "--max-steps", "5"]) == 2
    assert "--force" in capsys.readouterr().err
    assert small_run["h5"].stat().st_mtime_ns == before
    assert main(["run", str(small_run["scene"]), "-o", str(small_run["out"]), "--quiet",
                 "--max-steps", "5", "--force"]) == 0
    with h5py.File(small_run["h5"], "r") as f:
        assert f.attrs["status"] == "complete"
        assert int(f["stages/pack"].attrs["steps"]) == 5


def test_missing_and_bad_scene(tmp_path, capsys):
    assert main(["run", str(tmp_path / "nope.toml"), "--no-output", "--quiet"]) == 2
    assert "nope.toml" in capsys.readouterr().err
    bad = _write(tmp_path / "bad.toml", make_scene({"particles.raduis": 1.0}))
    assert main(["run", str(bad), "--no-output", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "particles.raduis" in err and "'radius'" in err
    assert main(["validate", str(bad)]) == 2


def test_bad_arguments():
    assert main(["run", "--max-steps", "0", "--no-output"]) == 2
    assert main(["run", "--threads", "0", "--no-output"]) == 2
    assert main(["frobnicate"]) == 2
    assert main([]) == 2


def test_simulation_failure_exit_3(tmp_path, capsys):
    d = make_scene({"time.dt_mech": 1e-2, "time.force": True})
    scene = _write(tmp_path / "blowup.toml", d)
    out = tmp_path / "o"
    assert main(["run", str(scene), "-o", str(out), "--quiet"]) == 3
    err = capsys.readouterr().err
    assert "simulation failed" in err and "pack" in err
    with h5py.File(out / "run.h5", "r") as f:
        assert f.attrs["status"].startswith("failed")


def test_step_above_rayleigh_refused(tmp_path, capsys):
    scene = _write(tmp_path / "big_dt.toml", make_scene({"time.dt_mech": 1e-2}))
    assert main(["run", str(scene), "--no-output", "--quiet"]) == 2
    assert "time.dt_mech" in capsys.readouterr().err


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: str(p.relative_to(ROOT)))
def test_validate_shipped_scene(path, capsys):
    assert main(["validate", str(path)]) == 0
    assert "ok" in capsys.readouterr().out


def test_packaged_quickstart_matches_checkout():
    assert (ROOT / "tpd_taichi/scenes/quickstart.toml").read_text() == \
        (ROOT / "scenes/quickstart.toml").read_text()


def _smoke_params():
    out = []
    for p in SCENES:    # the packaged quickstart is the same file (test above)
        n = _count(tomllib.loads(p.read_text()))
        marks = [pytest.mark.slow] if n > BIG else []
        out.append(pytest.param(p, marks=marks, id=str(p.relative_to(ROOT))))
    return out


@pytest.mark.parametrize("path", _smoke_params())
def test_shipped_scene_runs_a_few_steps(path, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)          # a scene's default output folder must not be touched
    assert main(["run", str(path), "--max-steps", "20", "--no-output", "--quiet"]) == 0
    assert "output: none" in capsys.readouterr().out
    assert not any(tmp_path.iterdir())


# ---------------------------------------------------------------- bad input, no traceback
def test_scene_name_cannot_leave_the_output_folder(tmp_path, monkeypatch, capsys):
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    scene = _write(work / "s.toml", make_scene({"name": "../../escape"}))
    assert main(["run", str(scene), "--max-steps", "1", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "s.toml: name: got '../../escape'; expected a plain file name" in err
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["a", "b", "s.toml"]


def test_validate_refuses_a_huge_bed_at_once(tmp_path, monkeypatch, capsys):
    import time

    monkeypatch.setenv("TPD_MEMORY_LIMIT", str(8 * 10 ** 9))
    scene = _write(tmp_path / "huge.toml", make_scene({"particles.generate.nx": 1_000_000_000,
                                                       "particles.generate.ny": 1}))
    t0 = time.perf_counter()
    assert main(["validate", str(scene)]) == 2
    assert time.perf_counter() - t0 < 1.0
    err = capsys.readouterr().err
    assert "huge.toml: particles.generate.nx: 1e+09 particles" in err and "8 GB" in err
    assert "Traceback" not in err


def test_validate_checks_the_run_file_against_the_free_disk(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("TPD_DISK_LIMIT", str(10 ** 6))
    d = make_scene()
    d["stages"][1]["frames"] = 100_000                 # 1e5 frames of 12 particles: 250 MB
    scene = _write(tmp_path / "frames.toml", d)
    assert main(["validate", str(scene)]) == 2
    err = capsys.readouterr().err
    assert "frames.toml: stages[1].frames: the run file would take an estimated" in err
    assert "100002 frames" in err and "at most 1 MB (TPD_DISK_LIMIT" in err
    d = make_scene()
    d["stages"][0].update(max_time=1e4, series_every=1)   # ~1e11 samples
    assert main(["validate", str(_write(tmp_path / "series.toml", d))]) == 2
    err = capsys.readouterr().err
    assert "series.toml: stages[0].series_every: the run file would take" in err
    monkeypatch.setenv("TPD_DISK_LIMIT", str(10 ** 12))
    assert main(["validate", str(scene)]) == 0


@pytest.mark.parametrize("argv", [
    ["render", "RUN", "--fps", "0", "--movie", "OUT/m.gif"],
    ["render", "RUN", "--fps", "-3", "-o", "OUT"],
    ["render", "RUN", "--what", "flux", "--flux-cell", "0", "-o", "OUT"],
    ["render", "RUN", "--what", "flux", "--flux-cell", "-0.01", "-o", "OUT"],
    ["analyze", "RUN", "--bin", "-1", "-o", "OUT"],
    ["analyze", "RUN", "--bin", "0", "-o", "OUT"],
    ["sweep", "SCENE", "--seeds", "-2", "-o", "OUT"],
    ["sweep", "SCENE", "--seeds", "0", "-o", "OUT"],
    ["sweep", "SCENE", "--workers", "0", "-o", "OUT"],
], ids=lambda a: " ".join(a[2:4]))
def test_bad_arguments_refused_before_any_work(small_run, tmp_path, argv, capsys):
    scene = _write(tmp_path / "sw.toml", make_scene({"time.dt_mech": 1e-2, "time.force": True,
                                                     "sweep.set": {"seed": [0]}}))
    out = tmp_path / "out"
    args = [{"RUN": str(small_run["h5"]), "SCENE": str(scene)}.get(a, a.replace("OUT", str(out)))
            for a in argv]
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err
    assert argv[2] in err and "expected" in err and "Traceback" not in err, err
    assert not out.exists()


def _damaged_runs(small_run, tmp):
    """A missing file, a non-HDF5 file, a run file cut to half its size, and one whose
    frames lack T."""
    import shutil

    text = tmp / "notes.h5"
    text.write_text("not a run file\n")
    half = tmp / "half.h5"
    data = small_run["h5"].read_bytes()
    half.write_bytes(data[:len(data) // 2])
    noT = tmp / "noT.h5"
    shutil.copy(small_run["h5"], noT)
    with h5py.File(noT, "a") as f:
        for k in f["frames"]:
            del f["frames"][k]["T"]
    return {"missing": (tmp / "missing.h5", "not found"), "text": (text, "not a readable HDF5"),
            "half": (half, "not a readable HDF5"), "noT": (noT, "missing")}


@pytest.mark.parametrize("verb", ["analyze", "info"])
def test_damaged_run_files_are_clear_errors(small_run, tmp_path, verb, capsys):
    for name, (path, words) in _damaged_runs(small_run, tmp_path).items():
        if verb == "info" and name == "noT":
            continue                          # info reads no frame data
        out = tmp_path / f"out_{name}"
        argv = [verb, str(path)] + (["-o", str(out)] if verb != "info" else [])
        capsys.readouterr()
        assert main(argv) == 2, (name, capsys.readouterr())
        err = capsys.readouterr().err
        assert str(path) in err and words in err and "Traceback" not in err, (name, err)
        assert not out.exists()


@pytest.mark.parametrize("verb", ["analyze", "render"])
def test_unwritable_output_folder_is_a_clear_error(small_run, tmp_path, verb, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    out = blocker / "sub"                     # cannot be made: its parent is a file
    assert main([verb, str(small_run["h5"]), "-o", str(out)] +
                (["--frames", "-1"] if verb == "render" else [])) == 2
    err = capsys.readouterr().err
    assert str(out) in err and "Traceback" not in err, err


def test_info_into_a_closed_pipe_ends_quietly(small_run):
    """`tpd info RUN.h5 | head -1`: the reader is gone before tpd writes; no traceback."""
    import os
    import subprocess
    import sys

    r, w = os.pipe()
    os.close(r)                                  # every write to w fails with EPIPE
    p = subprocess.run([sys.executable, "-m", "tpd_taichi", "info", str(small_run["h5"])],
                       stdout=w, stderr=subprocess.PIPE, cwd=ROOT, timeout=120)
    os.close(w)
    assert p.stderr.decode() == "" and p.returncode in (0, 141), p


# ---------------------------------------------------------------- conventions: --set, names, help
def test_validate_set_overrides_and_names_a_bad_key_or_value(tmp_path, capsys):
    scene = _write(tmp_path / "s.toml", make_scene())
    assert main(["validate", str(scene), "--set", "particles.generate.nx=7",
                 "--set", "contact.normal=line", "--set", "stages[1].duration=5e3"]) == 0
    assert "(21 particles" in capsys.readouterr().out          # 7 x 3, not 4 x 3
    for item, words in [
            ("particles.generate.nxx=7", "s.toml --set: particles.generate.nxx: unknown key; "
                                         "did you mean 'nx'?"),
            ("particles.radius=-1", "s.toml --set: particles.radius: got -1; expected a "
                                    "number in m > 0"),
            ("contact.normal=lne", "contact.normal: got 'lne'; expected one of 'hertz', 'line'"),
            ("stages[7].duration=1", "stages[7].duration: stages has 2 entries"),
            ("seed.x=1", "seed.x: seed is not a table"),
            ("nx", "--set: expected KEY=VALUE")]:
        assert main(["validate", str(scene), "--set", item]) == 2, item
        err = capsys.readouterr().err
        assert words in err and "Traceback" not in err, (item, err)


def test_run_set_changes_the_run_and_frames_is_a_deprecated_alias(tmp_path, capsys):
    scene = _write(tmp_path / "s.toml", make_scene())
    out = tmp_path / "o"
    assert main(["run", str(scene), "-o", str(out), "--quiet", "--max-steps", "3",
                 "--set", "walls.bottom.temperature=400", "--set", "stages[1].frames=3",
                 "--frames"]) == 0
    err = capsys.readouterr().err
    assert "--frames` is deprecated" in err and "--render-frames" in err
    with h5py.File(out / "run.h5", "r") as f:
        text = f["scene"][()]
        stored = tomllib.loads(text.decode() if isinstance(text, bytes) else text)
    assert stored["walls"]["bottom"]["temperature"] == 400.0
    assert stored["stages"][1]["frames"] == 3
    assert len(list((out / "frames").glob("thermal_*.png"))) > 0
    assert main(["run", str(scene), "-o", str(out), "--quiet", "--max-steps", "3",
                 "--render-frames", "--force"]) == 0
    assert "deprecated" not in capsys.readouterr().err
    assert main(["run", str(scene), "--no-output", "--set", "walls.bottom.temprature=400"]) == 2
    assert "walls.bottom.temprature: unknown key; did you mean 'temperature'?" in \
        capsys.readouterr().err


def _subparsers():
    import argparse

    from tpd_taichi.cli import build_parser

    p = build_parser()
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    return p, sub.choices


def test_every_option_has_help_with_an_example_and_every_verb_examples_that_parse():
    import shlex

    parser, verbs = _subparsers()
    for name, sp in verbs.items():
        for act in sp._actions:
            if act.dest == "help":
                continue
            assert act.help and "e.g." in act.help, (name, act.option_strings or act.dest)
        assert sp.epilog and sp.epilog.startswith("examples:"), name
        lines = [ln.split("#")[0].strip() for ln in sp.epilog.splitlines()[1:]]
        assert any(ln.startswith(f"tpd {name}") for ln in lines), name
        for ln in lines:
            args = shlex.split(ln)
            assert args[0] == "tpd", ln
            parser.parse_args([a for a in args[1:] if a != ">" and not a.endswith(".md")])


def test_option_names_mean_one_thing_across_verbs():
    _, verbs = _subparsers()
    simulating = ("run", "resume", "view", "sweep", "pack")
    for name in simulating:
        opts = {o for a in verbs[name]._actions for o in a.option_strings}
        assert {"--arch", "--threads", "--max-steps"} <= opts, name
    # --frames selects frames wherever it takes a value; on run it is only a deprecated flag
    for name in ("render", "analyze"):
        act = next(a for a in verbs[name]._actions if "--frames" in a.option_strings)
        assert act.metavar == "START:STOP:STEP"
    act = next(a for a in verbs["run"]._actions if "--frames" in a.option_strings)
    assert "deprecated" in act.help


def test_pack_takes_threads_arch_and_max_steps(tmp_path, capsys):
    d = make_scene({"stages": [{"kind": "pack", "max_time": 0.05, "damping": 300.0},
                               {"kind": "heat", "duration": 10.0}]})
    scene = _write(tmp_path / "p.toml", d)
    out = tmp_path / "pack"
    assert main(["pack", str(scene), "-o", str(out), "--arch", "cpu",
                 "--max-steps", "20", "--quiet"]) == 0
    with h5py.File(out / "packed.h5", "r") as f:
        assert int(f.attrs["steps"]) == 20 and int(f.attrs["max_steps"]) == 20
    capsys.readouterr()
    assert main(["pack", str(scene), "-o", str(out), "--max-steps", "20", "--quiet"]) == 0
    assert "reused" in capsys.readouterr().out      # same scene, same cap: the packing is kept
    assert main(["pack", str(scene), "-o", str(out), "--max-steps", "30", "--quiet"]) == 0
    assert "packed" in capsys.readouterr().out      # another cap: packed again
    with h5py.File(out / "packed.h5", "r") as f:
        assert int(f.attrs["steps"]) == 30


def test_progress_without_a_terminal_is_plain_lines_with_the_criteria(tmp_path, capsys):
    """Under pytest stderr is not a terminal: each stage ends with one plain line; pack and
    load report their criteria in words, not a share of the step cap."""
    d = make_scene({"walls.top": {"mechanics": "piston", "load_N": 5.0},
                    "stages": [{"kind": "pack", "max_time": 0.01, "damping": 200.0},
                               {"kind": "load", "max_time": 0.005, "damping": 200.0},
                               {"kind": "heat", "duration": 10.0}]})
    assert main(["run", str(_write(tmp_path / "s.toml", d)), "--no-output"]) == 0
    err = capsys.readouterr().err
    assert "\r" not in err
    done = [ln for ln in err.splitlines() if ": done: " in ln]
    assert [ln.split()[0] for ln in done] == ["pack", "load", "heat"]
    assert "kinetic energy" in done[0] and "force balance" in done[0] and "%" not in done[0]
    assert "piston force" in done[1] and "of the target" in done[1]
    assert "100 %" in done[2]


def test_the_tpd_program_exits_with_the_code_its_files_closed_and_the_kernel_cache_written(
        tmp_path):
    """`python -m tpd_taichi` (what the `tpd` script runs): a run that ended normally leaves
    the process without the interpreter's teardown, which must not cost the run file (closed,
    status complete), the printed output line or Taichi's offline kernel cache (written for
    an empty cache folder); a refused command exits 2 the usual way."""
    import os
    import subprocess
    import sys

    scene = _write(tmp_path / "tiny.toml", make_scene({
        "stages": [{"kind": "pack", "max_time": 1e-4, "damping": 200.0},
                   {"kind": "heat", "mechanics": "frozen", "duration": 1.0, "frames": 2}]}))
    cache = tmp_path / "kernels"
    env = dict(os.environ, TI_OFFLINE_CACHE_FILE_PATH=str(cache),
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "-m", "tpd_taichi", "run", str(scene), "-o", str(out),
                        "--max-steps", "20", "--quiet"], env=env, capture_output=True,
                       text=True, cwd=tmp_path, timeout=600)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip().endswith(f"output: {out / 'run.h5'}")
    with tpd_taichi.open_run(out / "run.h5") as run:
        assert run.status == "complete" and len(run) >= 2
    assert any(cache.rglob("*.tic")), "no compiled kernel was written to the offline cache"
    bad = subprocess.run([sys.executable, "-m", "tpd_taichi", "run", str(tmp_path / "nope.toml"),
                          "--no-output", "--quiet"], env=env, capture_output=True, text=True,
                         cwd=tmp_path, timeout=600)
    assert bad.returncode == 2 and "nope.toml" in bad.stderr
