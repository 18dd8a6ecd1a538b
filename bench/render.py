"""Render benchmark: frames/s for a paper-sized bed (20k cylinders, 200 x 100 hex) at 1280x720
and 1920x1080, rasterising and encoding timed apart.

    python bench/render.py

Rasterise: one thermal map (disks, colour bar, labels) as a NumPy array. Encode: appending that
frame to an MP4 (libx264 through imageio's ffmpeg plugin) and, separately, writing a PNG.
The bed is synthetic (a hex lattice with a temperature gradient): rendering does not depend on
the physics.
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


if __name__ == "__main__":
    main()
