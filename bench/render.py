"""Render benchmark: frames/s for a paper-sized bed (20k cylinders, 200 x 100 hex) at 1280x720
and 1920x1080, drawing and encoding timed apart.

    python bench/render.py

Rasterise: one thermal-map figure (template with axes, ticks, colour bar; anti-aliased disks;
time stamp) as a NumPy array. MP4: appending frames to an MP4 (libx264 through imageio's ffmpeg
plugin); "raster+MP4" adds the two times; "movie" is the loop ``tpd render --movie`` runs
(draw, then append: ffmpeg encodes in its own process meanwhile); each the best of three
runs. "frozen": the positions stay (a heat stage with frozen mechanics: the renderer lays the
disks out once and recolours them), "moving": they change every frame. PNG: writing one with
:func:`tpd_taichi.render.write_png`; "raster+PNG" the loop of ``tpd render`` to PNGs. Then the
chain and flux overlays on the same bed (drawn, not written). The bed is synthetic (a hex
lattice with a temperature gradient, contacts between neighbours): rendering does not depend on
the physics. With a display (e.g. under Xvfb) it also measures the real-time viewer on a 20k
bed during a frozen heat stage.
"""

from __future__ import annotations

import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # this checkout's tpd_taichi

from tpd_taichi import render  # noqa: E402


def paper_frame(nx=200, ny=100, r=1.5875e-3, contacts=False):
    s = 2 * r
    col, row = np.tile(np.arange(nx), ny), np.repeat(np.arange(ny), nx)
    x = np.stack([s / 2 + col * s + (row % 2) * s / 2, s / 2 + row * s * math.sqrt(3) / 2], 1)
    rng = np.random.default_rng(0)
    T = 300 + 50 * np.exp(-x[:, 1] / 0.05) + rng.normal(0, 0.5, len(x))
    W, H = (nx + 0.5) * s, x[:, 1].max() + r
    fr = dict(x=x, r=np.full(len(x), r), T=T, time=3600.0, heat_time=3600.0, stage="heat",
              walls=np.array([0.0, W, 0.0, H]), box=(W, H * 1.05), T_range=(300.0, 350.0))
    if contacts:
        from scipy.spatial import cKDTree

        p = cKDTree(x).query_pairs(s * 1.01, output_type="ndarray")
        fr["contacts"] = dict(i=p[:, 0], j=p[:, 1], fn=rng.exponential(10.0, len(p)),
                              q=(T[p[:, 1]] - T[p[:, 0]]) * 1e-3)
    return fr


def _rate(fn, n, repeat=3):
    """Frames/s of fn(0..n-1): the best of `repeat` runs (the machine is shared: the best run
    is the one least disturbed)."""
    best = 0.0
    for _ in range(repeat):
        t0 = time.perf_counter()
        for k in range(n):
            fn(k)
        best = max(best, n / (time.perf_counter() - t0))
    return best


def _frames(fr, n, moving):
    """n frames of the bed: temperatures change every frame; with moving, positions too (a
    pack, load or coupled stage; a frozen heat stage keeps them, and the renderer reuses the
    pixel layout of the disks)."""
    rng = np.random.default_rng(1)
    out = []
    for k in range(n):
        f = dict(fr, T=fr["T"] + 0.3 * k, time=fr["time"] + k)
        if moving:
            f["x"] = fr["x"] + rng.normal(0.0, 2e-6, fr["x"].shape)
        out.append(f)
    return out


def main(frames: int = 30) -> None:
    fr = paper_frame()
    print(f"{'size':>10} {'bed':>7} {'rasterise':>10} {'MP4':>7} {'raster+MP4':>11} {'movie':>7} "
          f"{'PNG':>7} {'raster+PNG':>11}   (frames/s)")
    for size in ((1280, 720), (1920, 1080)):
        for moving in (False, True):
            seq = _frames(fr, frames, moving)
            render.thermal_map(fr, size=size)  # warm: template, colormap, fonts
            imgs = []
            f_r = _rate(lambda k: imgs.append(render.thermal_map(seq[k], size=size)), frames)
            imgs = imgs[:frames]
            with tempfile.TemporaryDirectory() as d:
                w, _, _ = render.movie_writer(Path(d) / "m.mp4", fps=30)
                w.append_data(imgs[0])                   # start ffmpeg outside the timing
                f_e = _rate(lambda k: w.append_data(imgs[k]), frames)
                w.close()
                w, _, _ = render.movie_writer(Path(d) / "m2.mp4", fps=30)
                w.append_data(imgs[0])
                f_m = _rate(lambda k: w.append_data(render.thermal_map(seq[k], size=size)),
                            frames)
                w.close()
                f_p = _rate(lambda k: render.write_png(imgs[k], Path(d) / f"{k}.png"), 10)
                f_rp = _rate(lambda k: render.write_png(render.thermal_map(seq[k], size=size),
                                                        Path(d) / f"r{k}.png"), 10)
            print(f"{size[0]}x{size[1]:<5} {'moving' if moving else 'frozen':>7} {f_r:>10.1f} "
                  f"{f_e:>7.1f} {1 / (1 / f_r + 1 / f_e):>11.1f} {f_m:>7.1f} {f_p:>7.1f} "
                  f"{f_rp:>11.1f}", flush=True)
    frc = paper_frame(contacts=True)
    n_chain = len(render.chain_contacts(frc))
    for what, kw in (("chains", dict(chains=True)), ("flux", dict(flux=True)),
                     ("flux 5 mm cells", dict(flux=True, flux_cell=0.005))):
        render.thermal_map(frc, size=(1280, 720), **kw)
        f_o = _rate(lambda k: render.thermal_map(frc, size=(1280, 720), **kw), 3)
        extra = f" ({n_chain} chain lines)" if what == "chains" else ""
        print(f"1280x720 {what}: {f_o:.1f} frames/s rasterised{extra}", flush=True)


def viewer_fps(seconds: float = 10.0) -> None:
    """Viewer frames/s on a 20k bed during a frozen heat stage (needs DISPLAY, e.g. Xvfb)."""
    import os
    import sys

    if not os.environ.get("DISPLAY"):
        print("viewer: skipped (no DISPLAY; run under Xvfb: xvfb-run python bench/render.py)")
        return
    sys.path.insert(0, str(Path(__file__).parent))
    from throughput import bed_scene

    import tpd_taichi as tp
    from tpd_taichi.viewer import Viewer

    d = bed_scene(20000)
    d["stages"] = [{"kind": "heat", "mechanics": "frozen", "duration": 1e9, "series_every": 100}]
    d["time"] = {"dt_heat": 1.0, "force": True}
    sim = tp.Simulation(tp.Scene.from_dict(d))
    x = sim.particles()["x"]
    sim.set_state(x=x * (1 - 2e-5))           # press the lattice: every neighbour touches
    v = Viewer(sim, width=1200)
    t_end = [None]

    def tick(s, st):
        if t_end[0] is None:
            t_end[0] = time.perf_counter() + seconds
            v.t0, v.frames = time.perf_counter(), 0
        v.tick(s, st)
        if time.perf_counter() > t_end[0]:
            raise KeyboardInterrupt

    sim.on_tick(tick)
    try:
        sim.run_stage("heat")
    except KeyboardInterrupt:
        pass
    fps = v.frames / (time.perf_counter() - v.t0)
    print(f"viewer: {sim.n} particles, frozen heat, window {v.res[0]}x{v.res[1]}: "
          f"{fps:.1f} frames/s ({v.frames} frames, 100 heat steps each)")
    v.gui.close()


if __name__ == "__main__":
    main()
    viewer_fps()
