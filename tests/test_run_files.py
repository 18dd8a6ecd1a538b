"""Run files are never lost: atomic replacement, one writer per file, full disk, SIGTERM,
Ctrl-C while building, and the refusal to start over an unfinished run.

The CLI is driven in-process through ``cli.main`` (Taichi compiled once per session); the
runs that must be signalled or held open run in subprocesses.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import tomli_w

from conftest import ROOT, make_scene
from tpd_taichi import cli
from tpd_taichi.io import RunWriter


def _scene_file(tmp_path: Path, name: str = "rf", **over) -> Path:
    d = make_scene(over)
    d["name"] = name
    p = tmp_path / f"{name}.toml"
    p.write_text(tomli_w.dumps(d))
    return p


def _long_scene(tmp_path: Path) -> Path:
    """A run that takes far longer than the tests wait: a coupled heat stage of 1 s."""
    return _scene_file(tmp_path, "long", **{
        "output.checkpoints": "frames",
        "stages": [{"kind": "pack", "max_time": 0.002, "damping": 200.0},
                   {"kind": "heat", "mechanics": "coupled", "duration": 1.0, "frames": 1000,
                    "series_every": 200}]})


def _status(path: Path) -> str:
    with h5py.File(path, "r") as f:
        return str(f.attrs["status"])


def _has_frame(path: Path) -> bool:
    """Whether the run file being written at path holds a frame yet (read without HDF5's
    file lock, which the writer holds; a read that catches it mid-write is retried)."""
    try:
        with h5py.File(path, "r", locking=False) as f:
            return len(f["frames"]) >= 1
    except Exception:  # noqa: BLE001 - not there yet, or caught between two writes
        return False


def _spawn(args, **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "tpd_taichi", *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _wait_for(pred, proc=None, timeout=300.0):
    """Poll pred until it holds (the run's process must still be alive). The limit is
    generous: with a cold kernel cache on a loaded 2-core machine the run compiles for
    minutes first (a 120 s limit once ran out in a CI-like run); the wait ends as soon as
    pred holds."""
    t0 = time.monotonic()
    while not pred():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"process ended early: {proc.communicate()}")
        if time.monotonic() - t0 > timeout:
            raise AssertionError("timed out")
        time.sleep(0.1)


def test_force_over_a_file_held_open_elsewhere(tmp_path, capsys):
    scene = _scene_file(tmp_path)
    out = tmp_path / "o"
    assert cli.main(["run", str(scene), "-o", str(out), "--quiet"]) == 0
    run = out / "run.h5"
    with h5py.File(run, "r") as f:
        old_created = f.attrs["created"]
        nframes = len(f["frames"])
    reader = subprocess.Popen([sys.executable, "-c", (
        "import h5py, sys, time\n"
        f"f = h5py.File({str(run)!r}, 'r')\n"
        "print('open', flush=True)\n"
        "sys.stdin.readline()\n"
        "print(len(f['frames']), f.attrs['status'], flush=True)\n")],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert reader.stdout.readline().strip() == "open"
        time.sleep(1.1)  # a different creation second
        assert cli.main(["run", str(scene), "-o", str(out), "--force", "--quiet"]) == 0
        # the reader still reads the old, whole file
        reader.stdin.write("\n")
        reader.stdin.flush()
        assert reader.stdout.readline().split() == [str(nframes), "complete"]
    finally:
        reader.kill()
        reader.wait()
    assert _status(run) == "complete"
    with h5py.File(run, "r") as f:
        assert f.attrs["created"] != old_created and len(f["frames"]) == nframes
    assert sorted(p.name for p in out.iterdir()) == ["run.h5", "run.xdmf"]  # no .part, .lock, .reserve


def test_second_run_into_the_same_file_is_refused_and_sigterm_interrupts(tmp_path, capsys):
    scene = _long_scene(tmp_path)
    out = tmp_path / "o"
    proc = _spawn(["run", str(scene), "-o", str(out), "--quiet"])
    try:
        _wait_for(lambda: (out / "run.h5.part").exists() and (out / "run.h5.lock").exists(),
                  proc)
        code = cli.main(["run", str(scene), "-o", str(out), "--force", "--quiet"])
        err = capsys.readouterr().err
        assert code == 2
        assert "another run is writing" in err and f"pid {proc.pid}" in err
        # let it write a frame (a machine compiling the kernels afresh takes a while)
        _wait_for(lambda: _has_frame(out / "run.h5.part"), proc)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, stderr
    assert "Traceback" not in stderr and "terminated" in stderr
    run = out / "run.h5"
    assert _status(run) == "interrupted"
    with h5py.File(run, "r") as f:
        assert len(f["frames"]) >= 1 and np.all(np.isfinite(f["frames/00000/T"][()]))
    assert not (out / "run.h5.lock").exists() and not (out / "run.h5.part").exists()


def test_sigterm_inside_a_finaliser_still_ends_the_run(monkeypatch):
    """A SIGTERM that lands in a finaliser (or a weakref callback) must not be printed as an
    ignored exception and lost: the handler only flags it there and the run's tick hook
    raises it at the next chunk of steps (the timing the test above hits now and then)."""
    class Dying:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGTERM)  # the handler runs inside __del__

    ignored = []  # what Python would print as "Exception ignored in ..."
    monkeypatch.setattr(sys, "unraisablehook", ignored.append)
    with cli._sigterm_interrupts():
        d = Dying()
        del d
        with pytest.raises(cli.Terminated):
            cli._check_term(None, None)
    assert not ignored


def test_unfinished_part_is_kept_until_resumed_or_forced(tmp_path, capsys):
    scene = _long_scene(tmp_path)
    out = tmp_path / "o"
    proc = _spawn(["run", str(scene), "-o", str(out), "--quiet"])
    try:
        # killed once a checkpoint inside the heat stage exists
        def heat_checkpoint():
            try:
                with h5py.File(out / "run.h5.part", "r", locking=False) as f:
                    return len(f["frames"]) >= 3
            except Exception:  # noqa: BLE001 - the writer may be mid-write
                return False
        _wait_for(heat_checkpoint, proc)
        proc.kill()
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert (out / "run.h5.part").exists() and not (out / "run.h5").exists()
    assert cli.main(["run", str(scene), "-o", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "unfinished run" in err and "tpd resume" in err
    # resume it into a new folder with a step cap; the original .part is left alone
    out2 = tmp_path / "o2"
    code = cli.main(["resume", str(out / "run.h5"), "-o", str(out2), "--max-steps", "50",
                     "--quiet"])
    assert code == 0, capsys.readouterr().err
    assert _status(out2 / "run.h5") == "complete"
    assert (out / "run.h5.part").exists()
    # --force starts over
    assert cli.main(["run", str(scene), "-o", str(out), "--force", "--max-steps", "20",
                     "--quiet"]) == 0
    assert _status(out / "run.h5") == "complete" and not (out / "run.h5.part").exists()


def _tmpfs(path: Path, size: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                       capture_output=True)
    return r.returncode == 0


def _many_frames(tmp_path: Path) -> Path:
    return _scene_file(tmp_path, "full", **{
        "particles.generate.nx": 20, "particles.generate.ny": 10,
        "stages": [{"kind": "pack", "max_time": 0.002, "damping": 200.0},
                   {"kind": "heat", "mechanics": "frozen", "duration": 1000.0,
                    "frames": 400}]})


def _check_failed_run(run: Path, err: str):
    assert "Traceback" not in err
    assert str(run) in err and "no space left" in err.lower()
    status = _status(run)
    assert status.startswith("failed:") and "no space left" in status.lower()
    with h5py.File(run, "r") as f:
        n = len(f["frames"])
        assert n >= 2
        for name in f["frames"]:  # every frame that is there is whole
            assert np.all(np.isfinite(f["frames"][name]["T"][()]))


def test_disk_full_ends_the_run_cleanly(tmp_path, capsys, monkeypatch):
    scene = _many_frames(tmp_path)
    # the up-front estimate (which `tpd run` checks first) is passed: the disk fills while the
    # run goes, as when another program fills it
    monkeypatch.setenv("TPD_DISK_LIMIT", "1e12")
    mnt = tmp_path / "small"
    mounted = _tmpfs(mnt, "3m")
    try:
        if not mounted:  # no tmpfs here: the device reports little free space instead
            import shutil as _sh

            real = _sh.disk_usage
            state = {"calls": 0}

            def fake(p):
                state["calls"] += 1
                u = real(p)
                free = u.free if state["calls"] < 40 else 100_000
                return type(u)(u.total, u.total - free, free)

            monkeypatch.setattr("tpd_taichi.io.shutil.disk_usage", fake)
        code = cli.main(["run", str(scene), "-o", str(mnt / "x"), "--quiet"])
        err = capsys.readouterr().err
        assert code == 3, err
        _check_failed_run(mnt / "x" / "run.h5", err)
        assert not (mnt / "x" / "run.h5.lock").exists()
    finally:
        if mounted:
            subprocess.run(["umount", str(mnt)], capture_output=True)


def test_a_run_file_that_cannot_fit_is_refused_before_any_work(tmp_path, capsys,
                                                                monkeypatch):
    monkeypatch.setenv("TPD_DISK_LIMIT", "100000")
    code = cli.main(["run", str(_many_frames(tmp_path)), "-o", str(tmp_path / "x"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "stages[1].frames" in err and "TPD_DISK_LIMIT" in err
    assert not (tmp_path / "x" / "run.h5").exists()
    assert not (tmp_path / "x" / "run.h5.part").exists()


def test_a_failing_hdf5_write_ends_the_run_cleanly(tmp_path, capsys, monkeypatch):
    """An I/O error that the free-space check cannot foresee (a quota, a broken device)."""
    scene = _many_frames(tmp_path)
    real = RunWriter.frame
    calls = {"n": 0}

    def failing(self, *a, **kw):
        calls["n"] += 1
        if calls["n"] == 5:
            with self._writing("frame 4"):
                raise OSError(28, "No space left on device")
        return real(self, *a, **kw)

    monkeypatch.setattr(RunWriter, "frame", failing)
    code = cli.main(["run", str(scene), "-o", str(tmp_path / "x"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 3
    _check_failed_run(tmp_path / "x" / "run.h5", err)


def test_ctrl_c_while_building_exits_130_without_traceback(tmp_path, capsys, monkeypatch):
    from tpd_taichi import simulation

    def interrupted(self, *a, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(simulation.Simulation, "_build", interrupted)
    code = cli.main(["run", str(_scene_file(tmp_path)), "-o", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 130
    assert "interrupted while building" in err and "Traceback" not in err
    assert not (tmp_path / "o" / "run.h5").exists()
