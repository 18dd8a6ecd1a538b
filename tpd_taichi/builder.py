"""Particle generation in NumPy (no Taichi): hex lattice with jitter, random fill, or a file.

Every generator returns a :class:`Bed` (positions, radii, temperatures and the box) in SI units.
The initial packing is checked: overlapping particles or particles outside the box are a
:class:`~tpd_taichi.scene.SceneError` naming the particles and the scene key.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass

import numpy as np

from .scene import Scene, SceneError


@dataclass
class Bed:
    """Initial particles. x: (N, 2) m; r: (N,) m; T: (N,) K; width, height: box size in m."""

    x: np.ndarray
    r: np.ndarray
    T: np.ndarray
    width: float
    height: float


def build_bed(scene: Scene) -> Bed:
    """Generate the particles of a scene and check the packing.

    Raises:
        SceneError: the box cannot hold the particles, a file is malformed, or the initial
            packing overlaps or leaves the box.
    """
    p = scene.particles
    g = p.generate
    rng = np.random.default_rng(scene.seed)
    src = scene.source or "<dict>"
    keep = False
    where = f"{src}: particles"
    if g.kind == "hex":
        bed = _hex(scene, rng)
    elif g.kind == "random":
        bed = _random_fill(scene, rng)
    else:
        bed, is_run = _from_file(scene)
        keep = g.overlaps == "keep" or (g.overlaps == "auto" and is_run)
        where = f"{src}: particles.generate.file ({g.file})"
    check_packing(bed, where, keep_up_to=scene.contact["max_overlap"] if keep else None)
    return bed


def _radii(scene: Scene, n: int, rng) -> np.ndarray:
    p = scene.particles
    if p.radius_spread == 0:
        return np.full(n, p.radius)
    return p.radius * (1.0 + p.radius_spread * rng.uniform(-1.0, 1.0, n))


def _hex(scene: Scene, rng) -> Bed:
    p, g, box = scene.particles, scene.particles.generate, scene.box
    n = g.nx * g.ny
    r = _radii(scene, n, rng)
    r_max = p.radius * (1.0 + p.radius_spread)
    s = g.spacing * 2.0 * r_max
    dy = s * math.sqrt(3.0) / 2.0
    col = np.tile(np.arange(g.nx), g.ny)
    row = np.repeat(np.arange(g.ny), g.nx)
    x = np.stack([s / 2 + col * s + (row % 2) * s / 2, s / 2 + row * dy], axis=1)
    # Jitter stays inside the free gap, so no two particles overlap and none touches a wall.
    amp = g.jitter * max(s - 2.0 * r_max, 0.0) / 2.0
    if amp > 0:
        ang = rng.uniform(0, 2 * np.pi, n)
        rad = amp * np.sqrt(rng.uniform(0, 1, n))
        x += np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)
    width = box["width"] if box["width"] is not None else (g.nx + 0.5) * s
    top = s / 2 + (g.ny - 1) * dy + s / 2
    height = box["height"] if box["height"] is not None else top + 0.1 * top
    problems = []
    if width < (g.nx + 0.5) * s * (1 - 1e-12):
        problems.append(f"{scene.source}: box.width: got {width!r}; expected >= {(g.nx + 0.5) * s:.6g}"
                        f" m to hold {g.nx} hex columns at spacing {g.spacing}")
    if height < top * (1 - 1e-12):
        problems.append(f"{scene.source}: box.height: got {height!r}; expected >= {top:.6g} m to "
                        f"hold {g.ny} hex rows")
    if problems:
        raise SceneError(problems)
    T = np.full(n, p.initial_temperature)
    return Bed(x, r, T, float(width), float(height))


def _random_fill(scene: Scene, rng) -> Bed:
    """Random sequential addition of non-overlapping disks into [0, W] x [0, fill_height]."""
    p, g, box = scene.particles, scene.particles.generate, scene.box
    W, H = box["width"], box["height"]
    fh = g.fill_height or H
    n = g.count
    r = _radii(scene, n, rng)
    r_max = float(r.max())
    cs = 2.0 * r_max
    ncx, ncy = max(int(W / cs), 1), max(int(fh / cs), 1)
    grid: dict[tuple[int, int], list[int]] = {}
    x = np.zeros((n, 2))
    placed = 0
    attempts = 0
    max_attempts = 200 * n + 1000
    while placed < n and attempts < max_attempts:
        attempts += 1
        ri = r[placed]
        c = np.array([rng.uniform(ri, W - ri), rng.uniform(ri, max(fh - ri, ri))])
        cx, cy = min(int(c[0] / cs), ncx - 1), min(int(c[1] / cs), ncy - 1)
        ok = True
        for ox in (-1, 0, 1):
            for oy in (-1, 0, 1):
                for j in grid.get((cx + ox, cy + oy), ()):
                    if np.sum((x[j] - c) ** 2) < (ri + r[j]) ** 2:
                        ok = False
                        break
                if not ok:
                    break
            if not ok:
                break
        if ok:
            x[placed] = c
            grid.setdefault((cx, cy), []).append(placed)
            placed += 1
    if placed < n:
        raise SceneError([f"{scene.source}: particles.generate.count: could only place {placed} of "
                          f"{n} particles in {W:g} x {fh:g} m; enlarge the box or fill_height"])
    return Bed(x, r, np.full(n, p.initial_temperature), float(W), float(H))


def _from_file(scene: Scene) -> Bed:
    g, box, p = scene.particles.generate, scene.box, scene.particles
    path = g.file
    key = f"{scene.source}: particles.generate.file ({path})"
    try:
        is_run = False
        if path.endswith((".h5", ".hdf5")):
            x, r, T, is_run = _read_h5(path)
        else:
            x, r, T = _read_csv(path)
    except (OSError, ValueError, KeyError) as e:
        raise SceneError([f"{key}: {e}"]) from None
    x, r = np.asarray(x, float), np.asarray(r, float).reshape(-1)
    if x.ndim != 2 or x.shape[1] != 2 or len(x) != len(r) or len(r) == 0 or \
            (T is not None and np.asarray(T).reshape(-1).shape != r.shape):
        raise SceneError([f"{key}: expected x of shape (N, 2) (or x and y of length N), r and "
                          f"optional T of length N >= 1; got x {x.shape}, r {r.shape}"
                          + ("" if T is None else f", T {np.asarray(T).shape}")])
    if T is None:
        T = np.full(len(r), p.initial_temperature)
    T = np.asarray(T, float).reshape(-1)
    bad = ~np.isfinite(x).all(axis=1) | ~np.isfinite(r) | (r <= 0) | ~np.isfinite(T) | (T <= 0)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise SceneError([f"{key}: row {i}: non-finite or non-positive value (x={x[i].tolist()}, "
                          f"r={r[i]}, T={T[i]}); expected finite x, y and r > 0, T > 0 K"])
    return Bed(x, r, T, float(box["width"]), float(box["height"])), is_run


def _read_csv(path):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        raise ValueError("empty file; expected a header x,y,r[,T] and one row per particle")
    head = [h.strip().lower() for h in rows[0]]
    for need in ("x", "y", "r"):
        if need not in head:
            raise ValueError(f"header {rows[0]} lacks column {need!r}; expected x,y,r[,T]")
    idx = {h: head.index(h) for h in head}
    data = []
    for n, row in enumerate(rows[1:], start=2):
        if not any(c.strip() for c in row):
            continue
        try:
            data.append([float(row[idx[c]]) for c in head if c in ("x", "y", "r", "t")])
        except (ValueError, IndexError):
            raise ValueError(f"line {n}: {row!r} is not a row of numbers") from None
    if not data:
        raise ValueError("no particle rows after the header")
    cols = [c for c in head if c in ("x", "y", "r", "t")]
    a = np.array(data, dtype=float)
    get = {c: a[:, k] for k, c in enumerate(cols)}
    x = np.stack([get["x"], get["y"]], axis=1)
    return x, get["r"], get.get("t")


def _read_h5(path):
    import h5py

    with h5py.File(path, "r") as f:
        if "frames" in f and "particles" in f:  # a tpd run file: its last frame
            names = sorted(f["frames"].keys())
            if not names:
                raise ValueError("run file has no frames")
            fr = f["frames"][names[-1]]
            return np.asarray(fr["x"]), np.asarray(f["particles/r"]), np.asarray(fr["T"]), True
        if "x" in f and f["x"].ndim == 2:
            x = np.asarray(f["x"])
        else:
            x = np.stack([np.asarray(f["x"]), np.asarray(f["y"])], axis=1)
        T = np.asarray(f["T"]) if "T" in f else None
        return x, np.asarray(f["r"]), T, False


def find_pairs(x: np.ndarray, r: np.ndarray, margin: float = 0.0):
    """All pairs i < j with |x_i - x_j| < r_i + r_j + margin (sweep and prune along x).

    Args:
        x: (N, 2) positions in m. r: (N,) radii in m. margin: extra gap in m.

    Returns:
        (i, j) int arrays, i < j, sorted lexicographically.
    """
    n = len(r)
    if n < 2:
        return np.zeros(0, int), np.zeros(0, int)
    order = np.argsort(x[:, 0], kind="stable")
    xs, rs = x[order], r[order]
    reach = 2.0 * rs.max() + margin
    ii, jj = [], []
    for k in range(1, n):
        dx = xs[k:, 0] - xs[:-k, 0]
        if not (dx < reach).any():
            break
        d2 = np.sum((xs[k:] - xs[:-k]) ** 2, axis=1)
        hit = d2 < (rs[k:] + rs[:-k] + margin) ** 2
        a = np.flatnonzero(hit)
        ii.append(order[a])
        jj.append(order[a + k])
    if not ii:
        return np.zeros(0, int), np.zeros(0, int)
    i, j = np.concatenate(ii), np.concatenate(jj)
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    s = np.lexsort((hi, lo))
    return lo[s], hi[s]


def wall_overlaps(x: np.ndarray, r: np.ndarray, walls) -> np.ndarray:
    """(N, 4) overlap (m) of each particle with the left, right, bottom and top wall at
    walls = (x_left, x_right, y_bottom, y_top) (m); negative values are gaps."""
    return r[:, None] - np.stack([x[:, 0] - walls[0], walls[1] - x[:, 0], x[:, 1] - walls[2],
                                  walls[3] - x[:, 1]], axis=1)


def pair_overlaps(x: np.ndarray, r: np.ndarray, i, j) -> np.ndarray:
    """Overlap r_i + r_j - |x_i - x_j| (m) of the pairs (i, j); negative values are gaps."""
    return r[i] + r[j] - np.hypot(*(x[i] - x[j]).T)


def check_packing(bed: Bed, source: str, tol: float = 1e-9,
                  keep_up_to: float | None = None) -> None:
    """Refuse overlapping particles or particles outside the box (SceneError naming them);
    source prefixes each message (file and key).

    With keep_up_to (a fraction of the radius, e.g. contact.max_overlap), the bed is a
    compressed state (a restart): overlaps with particles and walls are kept unless they exceed
    that fraction of the smaller radius.
    """
    x, r = bed.x, bed.r
    problems = []
    lim = (keep_up_to if keep_up_to is not None else 0.0) * r + tol * r
    depth = wall_overlaps(x, r, (0.0, bed.width, 0.0, bed.height))  # left, right, bottom, top
    into = depth - lim[:, None]                                  # > 0: too far into a wall
    out = (into > 0).any(axis=1)
    how = "beyond the allowed overlap" if keep_up_to is not None else "outside the box"
    for i in np.flatnonzero(out)[:5]:
        w = int(np.argmax(into[i]))
        problems.append(f"{source}: particle {i} at ({x[i, 0]:.9g}, {x[i, 1]:.9g}) m with "
                        f"r = {r[i]:.6g} m reaches {depth[i, w]:.3g} m into the "
                        f"{('left', 'right', 'bottom', 'top')[w]} wall ({how}; box 0..{bed.width:.6g}"
                        f" x 0..{bed.height:.6g} m)")
    if out.sum() > 5:
        problems.append(f"{source}: {int(out.sum()) - 5} more particles {how}")
    i, j = find_pairs(x, r, margin=-tol * float(r.min()) if len(r) else 0.0)
    if keep_up_to is not None and len(i):
        bad = pair_overlaps(x, r, i, j) > keep_up_to * np.minimum(r[i], r[j])
        i, j = i[bad], j[bad]
    expect = (f"expected at most {keep_up_to:g} of the smaller radius (contact.max_overlap)"
              if keep_up_to is not None else "expected no overlap (a compressed state such as a "
              "restart needs particles.generate.overlaps = 'keep')")
    for a, b in list(zip(i, j))[:5]:
        d = float(np.hypot(*(x[a] - x[b])))
        problems.append(f"{source}: particles {a} and {b} overlap by "
                        f"{r[a] + r[b] - d:.3g} m in the initial packing (distance {d:.6g} m, "
                        f"radii {r[a]:.6g} and {r[b]:.6g} m); {expect}")
    if len(i) > 5:
        problems.append(f"{source}: {len(i) - 5} more overlapping pairs")
    if problems:
        raise SceneError(problems)
