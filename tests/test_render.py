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
    pic = render.render_figure([fr], size=(800, 500), cmap="viridis")
    img, lay = pic.image, pic.layout
    lut = render.colormap_lut("viridis")
    c = lay.px(fr["x"]).astype(int)
    assert tuple(img[c[0, 1], c[0, 0]]) == tuple(lut[0])          # cold end: T = T_min
    assert tuple(img[c[1, 1], c[1, 0]]) == tuple(lut[255])        # hot end: T = T_max
    far = lay.px(np.array([[0.02, 0.016]])).astype(int)[0]   # inside the box, no particle
    assert tuple(img[far[1], far[0]]) == render.PLOT_FACE
    # the disk covers its radius: a pixel 0.8 r from the centre has the same colour ...
    off = lay.px(fr["x"][:1] + np.array([[0.8 * R0, 0.0]])).astype(int)[0]
    assert tuple(img[off[1], off[0]]) == tuple(lut[0])
    # ... and not more: 1.2 r from the centre is the plot face
    out = lay.px(fr["x"][:1] + np.array([[0.0, 1.2 * R0]])).astype(int)[0]
    assert tuple(img[out[1], out[0]]) == render.PLOT_FACE


def test_disk_edges_are_anti_aliased_and_keep_the_area():
    fr = _two()
    pic = render.render_figure([fr], size=(800, 500), cmap="viridis")
    img, lay = pic.image.astype(float), pic.layout
    lut = render.colormap_lut("viridis").astype(float)
    cx, cy = lay.px(fr["x"][0])
    rp = R0 * lay.scale
    win = img[int(cy - rp - 3):int(cy + rp + 4), int(cx - rp - 3):int(cx + rp + 4)]
    face = np.array(render.PLOT_FACE, float)
    # fraction of each pixel covered by the disk, from the channel with the largest contrast
    ch = int(np.argmax(np.abs(face - lut[0])))
    a = (face[ch] - win[..., ch]) / (face[ch] - lut[0][ch])
    assert a.min() > -0.02 and a.max() < 1.02
    edge = ((a > 0.05) & (a < 0.95)).sum()
    assert edge > 0.8 * 2 * np.pi * rp                  # a ring of partly covered pixels
    assert a.sum() == pytest.approx(np.pi * rp ** 2, rel=0.02)   # coverage adds up to the area


def _round_steps(values):
    """True when consecutive ticks are equally spaced by 1, 2 or 5 times a power of ten and
    every tick is a multiple of the step."""
    v = np.asarray(values, float)
    if len(v) < 2:
        return True
    step = np.diff(v)
    if not np.allclose(step, step[0]):
        return False
    m = step[0] / 10 ** np.floor(np.log10(step[0]))
    return (np.isclose(m, [1, 2, 5]).any() and
            np.allclose(v / step[0], np.round(v / step[0]), atol=1e-6))


@pytest.mark.parametrize("size", [(1280, 720), (1920, 540), (640, 360)])
def test_layout_of_a_thermal_map(size):
    fr = _two()
    pic = render.render_figure([fr], size=size)
    lay, img = pic.layout, pic.image
    assert img.shape == (size[1], size[0], 3) and lay.size == size
    plot, cb = lay.plots[0], lay.colorbar
    assert plot.within(lay.image) and cb.within(lay.image)
    assert cb.x0 > plot.x1 and (cb.y0, cb.y1) == (plot.y0, plot.y1)   # beside it, as tall
    assert not cb.overlaps(plot) and lay.legend is None                # no overlay, no legend
    assert abs(plot.w / fr["box"][0] - plot.h / fr["box"][1]) < 1.0 / fr["box"][1]  # aspect
    # ticks: round numbers in mm and K, labels that say them, the colour bar within its range
    for ticks, labels in ((lay.x_ticks, lay.x_labels), (lay.y_ticks, lay.y_labels),
                          (lay.cbar_ticks, lay.cbar_labels)):
        assert len(ticks) >= 2 and _round_steps(ticks)
        assert [float(t) for t in labels] == pytest.approx(list(ticks))
    assert lay.x_ticks[0] == 0 and lay.x_ticks[-1] <= fr["box"][0] * 1e3
    assert all(300 <= t <= 350 for t in lay.cbar_ticks) and "312.5" not in lay.cbar_labels
    # the image has the axes the layout describes: dark tick marks under the plot at the
    # x ticks, left of it at the y ticks, spines on the box edges
    dark = img.sum(axis=2) < 200
    tick = lay.metrics["tick"]
    for t in lay.x_ticks:
        x = int(plot.x0 + t / (fr["box"][0] * 1e3) * plot.w)
        assert dark[plot.y1 + 1:plot.y1 + tick, max(x - 1, 0):x + 2].any()
    for t in lay.y_ticks:
        y = int(plot.y1 - t / (fr["box"][1] * 1e3) * plot.h)
        assert dark[max(y - 1, 0):y + 2, plot.x0 - tick:plot.x0 - 1].any()
    mid = ((plot.x0 + plot.x1) // 2, (plot.y0 + plot.y1) // 2)
    assert dark[mid[1], plot.x0] and dark[mid[1], plot.x1] and dark[plot.y0, mid[0]]
    # text is readable: the font grows with the image, tick labels are drawn that tall
    f = lay.font_px
    assert f >= 14 or min(size) < 540
    rows = np.flatnonzero(dark[plot.y1 + tick + 1:plot.y1 + tick + 2 * f,
                               plot.x0:plot.x1].any(axis=1))
    assert rows.max() - rows.min() >= 0.6 * f           # digit height of the x tick labels


def test_a_recoloured_or_moved_bed_is_redrawn():
    # the pixel layout of the disks is reused while they stay put: the picture must follow T
    # and the positions all the same
    fr = _two()
    lut = render.colormap_lut("viridis")
    pic = render.render_figure([fr], size=(800, 500), cmap="viridis")
    c = pic.layout.px(fr["x"]).astype(int)
    hot = dict(fr, T=np.array([350.0, 300.0]))                     # swapped temperatures
    img = render.thermal_map(hot, size=(800, 500), cmap="viridis")
    assert tuple(img[c[0, 1], c[0, 0]]) == tuple(lut[255])
    assert tuple(img[c[1, 1], c[1, 0]]) == tuple(lut[0])
    moved = dict(fr, x=fr["x"] + np.array([[0.005, 0.0], [0.0, 0.0]]))
    img = render.thermal_map(moved, size=(800, 500), cmap="viridis")
    assert tuple(img[c[0, 1], c[0, 0]]) == render.PLOT_FACE             # gone from there
    c2 = pic.layout.px(moved["x"][0]).astype(int)
    assert tuple(img[c2[1], c2[0]]) == tuple(lut[0])                  # and drawn here
    assert np.array_equal(render.thermal_map(fr, size=(800, 500), cmap="viridis"), pic.image)


def test_font_grows_with_the_image():
    sizes = [(640, 360), (1280, 720), (1920, 1080)]
    fs = [render.font_px(s) for s in sizes]
    assert fs == sorted(fs) and fs[0] < fs[-1]
    assert render.font_px((1920, 540)) >= 14


def test_vector_and_raster_share_the_layout(tmp_path):
    frames = [_two((300.0 + 10 * k, 350.0)) for k in range(2)]
    fig, pic = render.vector_figure(frames, size=(1200, 400), trim=True)
    W, H = pic.layout.size
    assert (fig.get_figwidth() * render.DPI, fig.get_figheight() * render.DPI) == \
        pytest.approx((W, H))
    for ax, b in zip(fig.axes, pic.layout.plots):
        p = ax.get_position()
        assert (p.x0 * W, (1 - p.y1) * H, p.x1 * W, (1 - p.y0) * H) == \
            pytest.approx((b.x0, b.y0, b.x1, b.y1), abs=1e-6)
    assert render.render_figure(frames, size=(1200, 400), trim=True).image.shape == (H, W, 3)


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
    pic = render.render_figure([fr], size=(900, 600), chains=True)
    img, lay = pic.image.astype(int), pic.layout
    cold = render.colormap_lut("inferno")[0].astype(int)    # every particle at T_min
    # on the line between the centres, inside each disk (0.3 of the way from one to the other)
    on = lay.px(0.7 * fr["x"][:-1] + 0.3 * fr["x"][1:]).astype(int)
    diff = [int(np.abs(img[m[1], m[0]] - cold).sum()) for m in on]
    # the chain is visible on the cold (black) end of inferno; the other contacts show disks
    assert diff[3] > 500 and tuple(img[on[3][1], on[3][0]]) == render.CHAIN
    assert max(diff[:3]) == 0


def test_chain_legend_says_what_a_width_means():
    fr = _chain_frame()
    fr["contacts"]["fn"] = np.array([1.0, 2.0, 3.0, 30.0, 4.0])[:4]
    pic = render.render_figure([fr], size=(900, 600), chains=True)
    lay = pic.layout
    assert lay.legend is not None and lay.legend.within(lay.image)
    assert not lay.legend.overlaps(lay.colorbar) and not lay.legend.overlaps(lay.plots[0])
    assert lay.legend.y0 > lay.colorbar.y1                     # under the colour bar
    lo, hi = pic.chain_scale
    assert (lo, hi) == pytest.approx((fr["contacts"]["fn"].mean(), 30.0))
    forces = [F for F, _ in pic.chain_legend]
    widths = [w for _, w in pic.chain_legend]
    assert len(forces) >= 2 and all(float(f"{F:.2g}") == F for F in forces)   # round N
    assert all(lo <= F <= hi for F in forces) and widths == sorted(widths)
    # widths are the ones the chains are drawn with: linear from 1 px at lo to max at hi
    assert widths == pytest.approx(list(render.chain_widths(forces, (lo, hi), 6.0)))
    leg = pic.image[lay.legend.y0:lay.legend.y1, lay.legend.x0:lay.legend.x1].astype(int)
    assert (np.abs(leg - np.array(render.CHAIN)).sum(axis=2) == 0).sum() > 10   # line samples
    assert (leg.sum(axis=2) < 200).sum() > 50                                   # dark text
    assert render.render_figure([fr], size=(900, 600)).layout.legend is None


def test_heat_flux_of_a_chain_is_the_flow():
    fr = _chain_frame()
    fr["contacts"]["q"] = np.full(4, -2.0)        # 2 W from i to j: flow along +x
    _, J, thr = render.heat_flux(fr)
    assert J[1:4, 0] == pytest.approx([2.0, 2.0, 2.0]) and np.allclose(J[:, 1], 0.0)
    assert thr[1:4] == pytest.approx([2.0, 2.0, 2.0]) and thr[0] == pytest.approx(1.0)


def test_flux_arrows_and_their_key():
    fr = _chain_frame()
    fr["contacts"]["q"] = np.full(4, -2.0)
    pic = render.render_figure([fr], size=(900, 600), flux=True)
    img, lay = pic.image.astype(int), pic.layout
    value, length = pic.flux_key
    assert float(f"{value:.1g}") == value                  # a round number of W
    assert length == pytest.approx(value * pic.flux_scale) and 0 < length <= lay.metrics["sample"]
    # the longest arrow (2 W) is three diameters long
    assert pic.flux_scale * 2.0 == pytest.approx(3 * 2 * R0 * lay.scale, rel=1e-6)
    is_flux = np.abs(img - np.array(render.FLUX)).sum(axis=2) < 30
    b, lg = lay.plots[0], lay.legend
    assert is_flux[b.y0:b.y1, b.x0:b.x1].sum() > 50                    # arrows in the plot
    assert is_flux[lg.y0:lg.y1, lg.x0:lg.x1].sum() > 5                 # the key arrow
    c = lay.px(fr["x"][2]).astype(int)                                   # arrow through the
    assert is_flux[c[1], c[0]]                                           # middle particle


def _bed(nx=16, ny=10, T_top=300.0):
    """A hex lattice of touching disks whose box is its extent (nothing else to show)."""
    s = 2 * R0
    col, row = np.tile(np.arange(nx), ny), np.repeat(np.arange(ny), nx)
    x = np.stack([R0 + col * s + (row % 2) * R0, R0 + row * s * np.sqrt(3) / 2], 1)
    T = 350.0 - (350.0 - T_top) * x[:, 1] / x[:, 1].max()
    return dict(x=x, r=np.full(len(x), R0), T=T, time=100.0, box=((nx + 0.5) * s,
                x[:, 1].max() + R0), T_range=(300.0, 350.0))


def test_panel_layout():
    frames = [_bed(T_top=350.0 - 15 * k) for k in range(3)]
    size = (1920, 540)
    pic = render.render_figure(frames, size=size, trim=True)
    img, lay = pic.image, pic.layout
    assert img.shape == (lay.size[1], lay.size[0], 3)
    assert lay.size[0] <= size[0] and lay.size[1] <= size[1]
    assert size[0] - lay.size[0] <= 2 or size[1] - lay.size[1] <= 2   # one side is full
    assert (lay.rows, lay.cols) == (1, 3)                             # side by side
    for k, b in enumerate(lay.plots):
        assert b.within(lay.image)
        assert all(not b.overlaps(o) for o in lay.plots[k + 1:])
    assert lay.colorbar.x0 > lay.plots[-1].x1
    assert lay.y_labelled == (True, False, False) and all(lay.x_labelled)
    bg = np.array(render.BACKGROUND)
    assert (np.abs(img.astype(int) - bg).sum(axis=2) > 0).mean() > 0.70   # no dead space
    area = sum(b.w * b.h for b in lay.plots) / (lay.size[0] * lay.size[1])
    assert area > 0.65
    assert np.array_equal(render.panel(frames, size=size), img)
    assert len(np.unique(img[lay.colorbar.y0:lay.colorbar.y1,
                             lay.colorbar.x0 + 2:lay.colorbar.x1 - 2].reshape(-1, 3),
                         axis=0)) > 50                                # the colour bar


def test_vector_files_exist_and_parse(tmp_path):
    import xml.etree.ElementTree as ET

    fr = _chain_frame()
    fr["contacts"]["q"] = np.full(4, -2.0)
    svg = tmp_path / "map.svg"
    pic = render.write_figure([fr], svg, size=(900, 600), chains=True)
    root = ET.parse(svg).getroot()
    assert root.tag.endswith("svg")
    assert pic.chain_legend and pic.image is None
    pdf = tmp_path / "panel.pdf"
    render.write_figure([fr, fr], pdf, size=(1600, 500), flux=True, trim=True)
    assert pdf.read_bytes()[:5] == b"%PDF-" and pdf.stat().st_size > 1000
    with pytest.raises(render.RenderError):
        render.write_figure([fr], tmp_path / "x.png")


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


def test_render_vector_formats(run_file, tmp_path):
    import xml.etree.ElementTree as ET

    out = tmp_path / "vec"
    assert main(["render", str(run_file), "-o", str(out), "--frames", "-1", "--format", "svg",
                 "--what", "chains", "--quiet"]) == 0
    (svg,) = out.glob("chains_*.svg")
    assert ET.parse(svg).getroot().tag.endswith("svg")
    assert main(["render", str(run_file), "-o", str(out), "--what", "panel", "--frames", "1::2",
                 "--format", "pdf", "--quiet"]) == 0
    (pdf,) = out.glob("panel_*.pdf")
    assert pdf.read_bytes()[:5] == b"%PDF-"


@pytest.mark.parametrize("args, msg", [
    (["render", "missing.h5"], "not found"),
    (["render", "RUN", "--frames", "10:20"], "selects no frame"),
    (["render", "RUN", "--frames", "a:b"], "expected START:STOP:STEP"),
    (["render", "RUN", "--cmap", "infern"], "unknown colormap"),
    (["render", "RUN", "--size", "10x10"], "WIDTHxHEIGHT"),
    (["render", "RUN", "--movie", "m.mp4", "--format", "svg"], "movies are raster"),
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
