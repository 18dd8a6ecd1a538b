"""Headless rendering: colours at particle centres, the chain overlay, movies, panels, the CLI.

Expectations come from the colormap itself (matplotlib) and from the frame's data, never from a
stored picture.
"""

import numpy as np
import pytest
import tomli_w

from conftest import R0, make_scene
from tpd_taichi import render
from tpd_taichi.cli import main


def _two(T=(300.0, 350.0)):
    x = np.array([[0.01, 0.01], [0.03, 0.012]])
    return dict(x=x, r=np.array([R0, 1.2 * R0]), T=np.array(T), time=12.0, box=(0.04, 0.02),
                T_range=(300.0, 350.0))


def test_two_particles_take_the_colormap_colours():
    fr = _two()
    img = render.thermal_map(fr, size=(800, 500), cmap="viridis")
    lut = render.colormap_lut("viridis")
    lay = render.Layout(800, 500, (0.04, 0.02))
    c = lay.px(fr["x"]).astype(int)
    assert tuple(img[c[0, 1], c[0, 0]]) == tuple(lut[0])
    assert tuple(img[c[1, 1], c[1, 0]]) == tuple(lut[255])
    far = lay.px(np.array([[0.02, 0.016]])).astype(int)[0]   # inside the box, no particle
    assert tuple(img[far[1], far[0]]) == render.BACKGROUND
    # the disk covers its radius: a pixel 0.8 r from the centre has the same colour
    off = lay.px(fr["x"][:1] + np.array([[0.8 * R0, 0.0]])).astype(int)[0]
    assert tuple(img[off[1], off[0]]) == tuple(lut[0])


def _chain_frame():
    # a row of 5 touching particles with contact forces 1, 2, 3, 10 N (mean 4: only 10 is above)
    x = np.array([[0.005 + 2 * R0 * k, 0.01] for k in range(5)])
    fn = np.array([1.0, 2.0, 3.0, 10.0])
    c = dict(i=np.arange(4), j=np.arange(1, 5), fn=fn, ft=np.zeros(4), a=np.zeros(4),
             H=np.zeros(4), q=np.zeros(4))
    return dict(x=x, r=np.full(5, R0), T=np.full(5, 300.0), time=0.0, box=(0.03, 0.02),
                T_range=(300.0, 350.0), contacts=c)


def test_chain_overlay_draws_exactly_the_above_mean_contacts():
    fr = _chain_frame()
    fn = fr["contacts"]["fn"]
    assert list(render.chain_contacts(fr)) == list(np.flatnonzero(fn > fn.mean())) == [3]
    img = render.thermal_map(fr, size=(900, 600), chains=True)
    lay = render.Layout(900, 600, fr["box"])
    mid = lay.px((fr["x"][:-1] + fr["x"][1:]) / 2).astype(int)
    drawn = [tuple(img[m[1], m[0]]) == render.CHAIN for m in mid]
    assert drawn == [False, False, False, True]


def test_heat_flux_of_a_chain_is_the_flow():
    fr = _chain_frame()
    fr["contacts"]["q"] = np.full(4, -2.0)        # 2 W from i to j: flow along +x
    _, J, thr = render.heat_flux(fr)
    assert J[1:4, 0] == pytest.approx([2.0, 2.0, 2.0]) and np.allclose(J[:, 1], 0.0)
    assert thr[1:4] == pytest.approx([2.0, 2.0, 2.0]) and thr[0] == pytest.approx(1.0)


def test_panel_layout():
    frames = [_two((300.0 + 10 * k, 350.0)) for k in range(3)]
    img = render.panel(frames, size=(1500, 400))
    assert img.shape == (400, 1500, 3)
    col = (1500 - 90) // 3
    bg = np.array(render.BACKGROUND)
    for k in range(3):
        sub = img[:, k * col:(k + 1) * col]
        assert (np.abs(sub.astype(int) - bg).sum(axis=2) > 0).sum() > 500   # particles drawn
    assert len(np.unique(img[:, -80:-64].reshape(-1, 3), axis=0)) > 50      # the colour bar


@pytest.fixture(scope="module")
def run_file(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("render")
    d = make_scene({"stages": [{"kind": "heat", "mechanics": "coupled", "duration": 3e-5,
                                "frames": 4, "series_every": 20}]})
    p = tmp / "s.toml"
    p.write_text(tomli_w.dumps(d))
    assert main(["run", str(p), "-o", str(tmp / "out"), "--quiet"]) == 0
    return tmp / "out" / "run.h5"


def test_movie_has_the_frame_count(run_file, tmp_path):
    import imageio.v3 as iio

    mp4 = tmp_path / "m.mp4"
    assert main(["render", str(run_file), "--movie", str(mp4), "--quiet", "--size", "320x240"]) == 0
    assert sum(1 for _ in iio.imiter(mp4)) == 5                      # initial + 4 frames
    gif = tmp_path / "m.gif"
    assert main(["render", str(run_file), "--movie", str(gif), "--frames", "1:4", "--quiet"]) == 0
    assert sum(1 for _ in iio.imiter(gif)) == 3


def test_pngs_and_overwrite_protection(run_file, tmp_path, capsys):
    out = tmp_path / "png"
    assert main(["render", str(run_file), "-o", str(out), "--frames", "::2", "--quiet"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["thermal_00000.png", "thermal_00002.png",
                                                     "thermal_00004.png"]
    before = (out / "thermal_00000.png").stat().st_mtime_ns
    assert main(["render", str(run_file), "-o", str(out), "--quiet"]) == 2
    assert "--force" in capsys.readouterr().err
    assert (out / "thermal_00000.png").stat().st_mtime_ns == before
    assert not (out / "thermal_00001.png").exists()                 # nothing half-written
    assert main(["render", str(run_file), "-o", str(out), "--what", "panel", "--quiet"]) == 0


@pytest.mark.parametrize("args, msg", [
    (["render", "missing.h5"], "not found"),
    (["render", "RUN", "--frames", "10:20"], "selects no frame"),
    (["render", "RUN", "--frames", "a:b"], "expected START:STOP:STEP"),
    (["render", "RUN", "--cmap", "infern"], "unknown colormap"),
    (["render", "RUN", "--size", "10x10"], "WIDTHxHEIGHT"),
])
def test_bad_render_arguments(run_file, tmp_path, capsys, args, msg):
    args = [str(run_file) if a == "RUN" else a for a in args]
    assert main(args + ["-o", str(tmp_path)]) == 2
    assert msg in capsys.readouterr().err


def test_run_frames_renders_while_running(tmp_path):
    d = make_scene({"stages": [{"kind": "heat", "mechanics": "coupled", "duration": 2e-5,
                                "frames": 2, "series_every": 20}]})
    p = tmp_path / "s.toml"
    p.write_text(tomli_w.dumps(d))
    assert main(["run", str(p), "-o", str(tmp_path / "o"), "--frames", "--quiet"]) == 0
    assert len(list((tmp_path / "o" / "frames").glob("thermal_*.png"))) == 3
