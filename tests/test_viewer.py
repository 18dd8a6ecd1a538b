"""The real-time viewer, for real: a Taichi GUI window under Xvfb, driven by X key events.

.ci/run installs Debian's xvfb and xdotool when missing and sets TPD_REQUIRE_XVFB=1, so there
the test fails instead of skipping when they are absent.
"""

import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest
import tomli_w

from conftest import make_scene
from tpd_taichi.cli import main

NEED = os.environ.get("TPD_REQUIRE_XVFB") == "1"
HAVE = shutil.which("Xvfb") and shutil.which("xdotool")


def test_view_without_display_says_so(monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    assert main(["view"]) == 2
    err = capsys.readouterr().err
    assert "no display" in err and "--render-frames" in err
    assert main(["run", "--view", "--no-output"]) == 2


@pytest.fixture
def xvfb():
    if not HAVE:
        if NEED:
            pytest.fail("Xvfb/xdotool missing although .ci/run should have installed them")
        pytest.skip("Xvfb and xdotool not installed (Debian packages xvfb, xdotool)")
    disp = f":{90 + os.getpid() % 100}"
    proc = subprocess.Popen(["Xvfb", disp, "-screen", "0", "1400x900x24"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(1.0)
    yield disp
    proc.terminate()
    proc.wait(10)


def _xdo(disp, *args):
    return subprocess.run(["xdotool", *args], env={**os.environ, "DISPLAY": disp},
                          capture_output=True, text=True, timeout=20)


def test_viewer_opens_runs_saves_and_quits(xvfb, tmp_path):
    d = make_scene({"particles.generate.nx": 12, "particles.generate.ny": 6,
                    "stages": [{"kind": "pack", "max_time": 0.05, "damping": 200.0,
                                "series_every": 50}]})
    scene = tmp_path / "v.toml"
    scene.write_text(tomli_w.dumps(d))
    save = tmp_path / "shots"
    env = {**os.environ, "DISPLAY": xvfb}
    proc = subprocess.Popen([sys.executable, "-m", "tpd_taichi", "view", str(scene),
                             "--save-dir", str(save), "--width", "600"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wid = None
        for _ in range(120):                       # JIT and window creation
            r = _xdo(xvfb, "search", "--name", "tpd view")
            if r.stdout.strip():
                wid = r.stdout.split()[0]
                break
            time.sleep(0.5)
        assert wid, "the viewer window did not appear"
        time.sleep(2.0)                            # let it run some frames
        _xdo(xvfb, "key", "--window", wid, "s")
        for _ in range(40):
            if list(save.glob("view_*.png")):
                break
            time.sleep(0.25)
        _xdo(xvfb, "key", "--window", wid, "q")
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    shots = sorted(save.glob("view_*.png"))
    assert shots, out
    import imageio.v3 as iio

    img = iio.imread(shots[0])[..., :3].astype(int)
    colored = np.abs(img - 255).sum(axis=2) > 60   # not the white background
    assert colored.mean() > 0.2                     # the bed fills a good part of the window
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 5
    assert "frames at" in out


def test_viewer_shows_a_3d_bed(xvfb, tmp_path):
    """A 3-D scene in the window: the mid-depth slice, then (key v) the front view; both saved
    frames show a coloured bed."""
    d = make_scene({"dimension": 3, "particles.generate": {"kind": "fcc", "layers": "square",
                                                           "nx": 6, "ny": 5, "nz": 4},
                    "stages": [{"kind": "pack", "max_time": 0.05, "damping": 200.0,
                                "series_every": 50}]})
    d["particles"].pop("length")
    scene = tmp_path / "v3.toml"
    scene.write_text(tomli_w.dumps(d))
    save = tmp_path / "shots"
    env = {**os.environ, "DISPLAY": xvfb}
    proc = subprocess.Popen([sys.executable, "-m", "tpd_taichi", "view", str(scene),
                             "--save-dir", str(save), "--width", "600"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wid = None
        for _ in range(160):
            r = _xdo(xvfb, "search", "--name", "tpd view")
            if r.stdout.strip():
                wid = r.stdout.split()[0]
                break
            time.sleep(0.5)
        assert wid, "the viewer window did not appear"
        time.sleep(2.0)
        for key in ("s", "v", "s"):
            _xdo(xvfb, "key", "--window", wid, key)
            time.sleep(0.6)
        for _ in range(40):
            if len(list(save.glob("view_*.png"))) >= 2:
                break
            time.sleep(0.25)
        _xdo(xvfb, "key", "--window", wid, "q")
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    shots = sorted(save.glob("view_*.png"))
    assert len(shots) >= 2, out
    import imageio.v3 as iio

    fills = []
    for s in shots[:2]:
        img = iio.imread(s)[..., :3].astype(int)
        fills.append((np.abs(img - 255).sum(axis=2) > 60).mean())
    assert min(fills) > 0.1
    assert fills[1] > fills[0]     # the front view shows every sphere, the slice only the cut
