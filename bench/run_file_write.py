"""What compressing the run file's frames costs: write time and size of one frame.

A frame like one of a settled 20 000-particle hex bed (positions on a jittered hex lattice,
d = 3.175 mm, a temperature front, velocities and spins of a resting bed, ~3 contacts per
particle with forces, conductances and heat flows) is written through RunWriter.frame
``--repeat`` times, with the run file's compression (gzip level 1 + shuffle on datasets of at
least COMPRESS_MIN_BYTES) and without it (contiguous datasets). Prints the median write time
per frame and the bytes per frame. ``--run RUN.h5`` writes the last frame of a real run
file instead (its own N). Usage:

    python bench/run_file_write.py [--particles 20000] [--repeat 20] [--run RUN.h5]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from tpd_taichi import io


def synthetic_frame(n: int, seed: int = 0):
    """(attrs, data, contacts, wall_contacts) of a bed of n particles, values of the sizes and
    spreads a settled bed has (not a simulated one: the data compress as real data would)."""
    rng = np.random.default_rng(seed)
    r = 1.5875e-3
    ny = max(int(np.sqrt(n / 2.0)), 1)
    nx = n // ny
    k = np.arange(nx * ny)
    col, row = k % nx, k // nx
    x = np.stack([(2 * col + 1 + (row % 2)) * r, r + row * np.sqrt(3.0) * r], axis=1)
    x += rng.normal(0.0, 1e-6, x.shape)                       # settled: micrometre overlaps
    T = 300.0 + 50.0 * np.exp(-x[:, 1] / 0.05) + rng.normal(0.0, 1e-3, len(x))
    v = rng.normal(0.0, 1e-5, x.shape)
    omega = rng.normal(0.0, 1e-2, len(x))
    right = k[col < nx - 1]
    up = k[row < ny - 1]
    i = np.concatenate([right, up, up[(col[up] < nx - 1)]])
    j = np.concatenate([right + 1, up + nx, up[(col[up] < nx - 1)] + nx + 1])
    o = np.lexsort((j, i))
    i, j = i[o].astype(np.int32), j[o].astype(np.int32)
    m = len(i)
    fn = rng.lognormal(np.log(0.05), 1.0, m)
    contacts = dict(i=i, j=j, fn=fn, fd=rng.normal(0, 1e-4, m), ft=rng.normal(0, 1e-2, m),
                    xi=rng.normal(0, 1e-8, m), a=(3 * fn * r / 2 / (4 * 1e11)) ** (1 / 3),
                    H=rng.lognormal(np.log(1e-3), 0.3, m), q=rng.normal(0, 1e-3, m))
    bottom = k[row == 0]
    w = len(bottom)
    walls = dict(i=bottom, wall=np.full(w, 2), fn=rng.lognormal(np.log(0.05), 1.0, w),
                 fd=np.zeros(w), ft=np.zeros(w), xi=np.zeros(w), a=np.full(w, 1e-5),
                 H=np.full(w, 1e-3), q=rng.normal(0, 1e-3, w))
    data = dict(x=x, T=T, walls=np.array([0.0, 2 * nx * r + r, 0.0, 2 * ny * r]), v=v,
                omega=omega)
    return dict(time=1.0, heat_time=0.5, stage="heat", step=1000), data, contacts, walls


def real_frame(path):
    """(attrs, data, contacts, wall_contacts) of the last frame of a run file."""
    with io.open_run(path) as run:
        fr = run.frame(-1)
    attrs = {k: fr[k] for k in ("time", "heat_time", "stage", "step")}
    data = {k: fr[k] for k in ("x", "T", "walls", "v", "omega") if k in fr}
    return attrs, data, fr.get("contacts"), fr.get("wall_contacts")


def measure(n: int, repeat: int, compress: bool, run=None) -> tuple[float, float]:
    attrs, data, c, w = synthetic_frame(n) if run is None else real_frame(run)
    n = len(data["T"])
    old = io.COMPRESS_MIN_BYTES
    io.COMPRESS_MIN_BYTES = old if compress else 1 << 62
    try:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "run.h5"
            wr = io.RunWriter(path)
            wr.write_header(dict(n_particles=n), "", dict(r=np.full(n, 1.5875e-3),
                            m=np.ones(n), C=np.ones(n), material=np.zeros(n, int),
                            materials=["steel"]), ["heat"])
            size0 = wr.part.stat().st_size
            times = []
            for _ in range(repeat):
                t0 = time.perf_counter()
                wr.frame(attrs, data, c, w)
                times.append(time.perf_counter() - t0)
            size = (wr.part.stat().st_size - size0) / repeat
            wr.xdmf = False
            wr.close("complete")
    finally:
        io.COMPRESS_MIN_BYTES = old
    return statistics.median(times), size


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=20000)
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--run", help="take the last frame of this run file")
    a = ap.parse_args()
    n = a.particles if a.run is None else len(real_frame(a.run)[1]["T"])
    for compress in (False, True):
        t, size = measure(a.particles, a.repeat, compress, a.run)
        print(f"{'gzip 1 + shuffle' if compress else 'uncompressed':<17s} N = {n}: "
              f"{t * 1e3:7.2f} ms per frame, {size / 1e6:6.2f} MB per frame")


if __name__ == "__main__":
    main()
