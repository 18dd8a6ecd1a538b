"""Render benchmark: frames/s for a paper-sized bed (20k cylinders, 200 x 100 hex) at 1280x720
and 1920x1080, rasterising and encoding timed apart.

    python bench/render.py

Rasterise: one thermal map (disks, colour bar, labels) as a NumPy array. Encode: appending that
frame to an MP4 (libx264 through imageio's ffmpeg plugin) and, separately, writing a PNG.
The bed is synthetic (a hex lattice with a temperature gradient): rendering does not depend on
the physics. With a display (e.g. under Xvfb) it also measures the real-time viewer on a 20k
bed during a frozen heat stage.
"""

from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path

import numpy as np

from tpd_taichi import render


def paper_frame(nx=200, ny=100, r=1.5875e-3):
    s = 2 * r
    col, row = np.tile(np.arange(nx), ny), np.repeat(np.arange(ny), nx)
    x = np.stack([s / 2 + col * s + (row % 2) * s / 2, s / 2 + row * s * math.sqrt(3) / 2], 1)
    rng = np.random.default_rng(0)
    T = 300 + 50 * np.exp(-x[:, 1] / 0.05) + rng.normal(0, 0.5, len(x))
    W, H = (nx + 0.5) * s, x[:, 1].max() + r
    return dict(x=x, r=np.full(len(x), r), T=T, time=3600.0, heat_time=3600.0, stage="heat",
                walls=np.array([0.0, W, 0.0, H]), box=(W, H * 1.05), T_range=(300.0, 350.0))


def main(frames: int = 30) -> None:
    import imageio.v3 as iio

    fr = paper_frame()
    print(f"{'size':>10} {'rasterise f/s':>14} {'MP4 encode f/s':>15} {'raster+MP4 f/s':>15} "
          f"{'PNG write f/s':>14}")
    for size in ((1280, 720), (1920, 1080)):
        render.thermal_map(fr, size=size)  # warm: colormap, fonts
        t0 = time.perf_counter()
        imgs = [render.thermal_map(fr, size=size) for _ in range(frames)]
        t_r = (time.perf_counter() - t0) / frames
        with tempfile.TemporaryDirectory() as d:
            w, path, _ = render.movie_writer(Path(d) / "m.mp4", fps=30)
            t0 = time.perf_counter()
            for im in imgs:
                w.append_data(im)
            w.close()
            t_e = (time.perf_counter() - t0) / frames
            t0 = time.perf_counter()
            for k, im in enumerate(imgs[:10]):
                iio.imwrite(Path(d) / f"{k}.png", im)
            t_p = (time.perf_counter() - t0) / 10
        print(f"{size[0]}x{size[1]:<5} {1 / t_r:>14.1f} {1 / t_e:>15.1f} {1 / (t_r + t_e):>15.1f} "
              f"{1 / t_p:>14.1f}", flush=True)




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
