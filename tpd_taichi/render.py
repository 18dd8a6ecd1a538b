"""Headless pictures: thermal maps (the paper's Figure 3), stress chains and heat flow (Figure 5),
panels and movies. No display is needed.

Particles are rasterised in NumPy (filled disks coloured through a perceptual colormap from
matplotlib); annotations (colour bar, time stamp, scale bar, chain lines, arrows) are drawn with
Pillow. Every function takes a *frame*: a dict with ``x`` (N,2) m, ``r`` (N,) m, ``T`` (N,) K,
``time`` s and optionally ``contacts`` / ``wall_contacts`` (as written by ``tpd run`` and read by
:func:`tpd_taichi.io.read_frame`) or is built from a live Simulation by :func:`frame_of`.

Overlays (Vargas & McCarthy 2001, Fig. 5):

* chains: every contact whose normal force exceeds the mean contact force, drawn as a line
  between the centres, 1 px wide at the mean and up to ``max_width`` px at the largest force;
* flux: the net conductive heat flux through each particle, J_i = 1/2 sum_c q_c u_c over its
  contacts c (u_c the unit vector along which q_c flows, walls included), as an arrow of length
  and colour growing with |J|; per particle or averaged over coarse cells. Particles whose heat
  throughput 1/2 sum_c |q_c| is below ``isolated_fraction`` of the mean are drawn as open circles
  (thermally isolated regions).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

BACKGROUND = (255, 255, 255)
INK = (20, 20, 20)
WALL = (120, 120, 120)
CHAIN = (30, 30, 30)


class RenderError(ValueError):
    """Bad render arguments (unknown colormap, empty frame range, missing file ...)."""


def colormap_lut(name: str) -> np.ndarray:
    """(256, 3) uint8 lookup table of a matplotlib colormap (e.g. inferno, viridis, magma)."""
    import matplotlib

    try:
        cmap = matplotlib.colormaps[name]
    except KeyError:
        import difflib

        near = difflib.get_close_matches(name, list(matplotlib.colormaps), n=3)
        raise RenderError(f"unknown colormap {name!r}" + (f"; did you mean {', '.join(near)}?"
                                                          if near else "")) from None
    return (cmap(np.linspace(0.0, 1.0, 256))[:, :3] * 255.0 + 0.5).astype(np.uint8)


def frame_of(sim) -> dict:
    """A frame dict from a live Simulation (positions, temperatures, contacts, walls)."""
    p = sim.particles()
    return dict(x=p["x"], r=p["r"], T=p["T"], time=sim.time, heat_time=sim.heat_time,
                stage=sim.stage_name, walls=sim.walls()["position"], contacts=sim.contacts(),
                wall_contacts=sim.wall_contacts(), box=(sim.bed.width, sim.bed.height),
                T_range=sim.T_bounds)


@dataclass
class Layout:
    """Pixel mapping of the box [0, W] x [0, H] (m) into an image of size (width, height) px."""

    width: int
    height: int
    box: tuple
    margin: int = 10
    bar: int = 90          # room on the right for the colour bar
    top: int = 28          # room above for the time stamp

    def __post_init__(self):
        W, H = self.box
        aw = self.width - 2 * self.margin - self.bar
        ah = self.height - 2 * self.margin - self.top - 22
        if aw < 10 or ah < 10:
            raise RenderError(f"image {self.width}x{self.height} px is too small")
        self.scale = min(aw / W, ah / H)  # px per m
        self.x0 = self.margin + (aw - W * self.scale) / 2
        self.y0 = self.margin + self.top + (ah - H * self.scale) / 2 + H * self.scale  # y = 0

    def px(self, x: np.ndarray) -> np.ndarray:
        """(N, 2) m -> (N, 2) pixel coordinates (float; y downwards)."""
        x = np.asarray(x, float)
        return np.stack([self.x0 + x[..., 0] * self.scale, self.y0 - x[..., 1] * self.scale],
                        axis=-1)


def pack_rgb(rgb) -> np.ndarray:
    """(..., 3) uint8 colours -> uint32 RGBA words (alpha 255) for a :func:`rasterize` canvas."""
    rgb = np.asarray(rgb, np.uint32)
    return rgb[..., 0] | (rgb[..., 1] << 8) | (rgb[..., 2] << 16) | np.uint32(255 << 24)


def rasterize(canvas: np.ndarray, centers_px: np.ndarray, radii_px: np.ndarray,
              colors: np.ndarray) -> None:
    """Fill disks into canvas (H, W) uint32 (RGBA words, see :func:`pack_rgb`) in place.

    Each disk is stamped at its nearest pixel with a mask for its radius (plus 0.35 px, so that
    touching disks leave no seams) rounded to 1/4 px
    (one mask per distinct rounded radius, so a bed costs a few flat fancy-indexed writes); a
    pixel is inside when its centre lies within the radius, and every disk keeps at least its
    centre pixel.
    """
    h, w = canvas.shape
    if len(radii_px) == 0:
        return
    flat = canvas.reshape(-1)
    cx = np.floor(centers_px[:, 0]).astype(np.int64)
    cy = np.floor(centers_px[:, 1]).astype(np.int64)
    # +0.35 px: touching disks a few pixels wide would otherwise leave background seams
    rq = np.maximum(np.round((np.asarray(radii_px) + 0.35) * 4.0) / 4.0, 0.5)
    for rad in np.unique(rq):
        sel = np.flatnonzero(rq == rad)
        R = int(math.ceil(rad))
        oy, ox = np.mgrid[-R:R + 1, -R:R + 1]
        m = ox ** 2 + oy ** 2 <= rad * rad
        ox, oy = ox[m], oy[m]
        inside = (cx[sel] - R >= 0) & (cx[sel] + R < w) & (cy[sel] - R >= 0) & (cy[sel] + R < h)
        full, part = sel[inside], sel[~inside]
        chunk = max(1, 4_000_000 // len(ox))
        off = oy * w + ox
        for a in range(0, len(full), chunk):
            s_ = full[a:a + chunk]
            flat[(cy[s_] * w + cx[s_])[:, None] + off[None, :]] = colors[s_][:, None]
        if len(part):  # disks cut by the image border
            px = cx[part, None] + ox[None, :]
            py = cy[part, None] + oy[None, :]
            k, j = np.nonzero((px >= 0) & (px < w) & (py >= 0) & (py < h))
            flat[py[k, j] * w + px[k, j]] = colors[part][k]


def chain_contacts(frame: dict) -> np.ndarray:
    """Indices of the contacts drawn as stress chains: normal force above the mean."""
    c = frame.get("contacts")
    if c is None or len(c["fn"]) == 0:
        return np.zeros(0, int)
    fn = np.asarray(c["fn"])
    return np.flatnonzero(fn > fn.mean())


def heat_flux(frame: dict, cell: float | None = None):
    """Net conductive heat flux through each particle (or coarse cell).

    Returns (positions (M,2) m, flux vectors (M,2) W, throughput (N,) W per particle).
    J_i = 1/2 sum_c q_c u_c; throughput_i = 1/2 sum_c |q_c| (c: the particle's contacts and
    wall contacts; u_c: the unit vector of the flow, from j to i for q_c > 0).
    """
    x = np.asarray(frame["x"])
    n = len(x)
    J = np.zeros((n, 2))
    thr = np.zeros(n)
    c = frame.get("contacts")
    if c is not None and len(c["i"]):
        i, j, q = np.asarray(c["i"]), np.asarray(c["j"]), np.asarray(c["q"])
        u = x[i] - x[j]
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        f = 0.5 * q[:, None] * u
        np.add.at(J, i, f)
        np.add.at(J, j, f)
        np.add.at(thr, i, 0.5 * np.abs(q))
        np.add.at(thr, j, 0.5 * np.abs(q))
    wc = frame.get("wall_contacts")
    if wc is not None and len(wc["i"]):
        normals = np.array([(1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)])
        i, q = np.asarray(wc["i"]), np.asarray(wc["q"])
        np.add.at(J, i, 0.5 * q[:, None] * normals[np.asarray(wc["wall"])])
        np.add.at(thr, i, 0.5 * np.abs(q))
    if cell is None:
        return x, J, thr
    key = np.floor(x / cell).astype(np.int64)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.ravel()
    cnt = np.bincount(inv, minlength=len(uniq)).astype(float)
    pos = np.stack([np.bincount(inv, x[:, 0]), np.bincount(inv, x[:, 1])], axis=1) / cnt[:, None]
    Jc = np.stack([np.bincount(inv, J[:, 0]), np.bincount(inv, J[:, 1])], axis=1) / cnt[:, None]
    return pos, Jc, thr


def thermal_map(frame: dict, size=(1280, 720), cmap: str = "inferno", T_range=None,
                chains: bool = False, flux: bool = False, flux_cell: float | None = None,
                isolated_fraction: float = 0.1, max_width: int = 6, label: str | None = None,
                box=None, colorbar: bool = True) -> np.ndarray:
    """Render one frame as an (H, W, 3) uint8 image.

    Args:
        frame: a frame dict (x, r, T, time; contacts / wall_contacts for the overlays, walls
            for the piston position) or a live Simulation.
        size: (width, height) px. cmap: matplotlib colormap name.
        T_range: (T_min, T_max) K of the colour bar; default: the frame's ``T_range`` (the
            scene's cold and hot temperatures) or the frame's own range.
        chains / flux: draw the stress-chain or heat-flow overlay.
        flux_cell: average the flux over square cells of this size (m); None: per particle.
        label: text above the map (default: the time stamp).
        box: (W, H) m; default from the frame (``box``, or the wall positions / extent).
    """
    from PIL import Image, ImageDraw

    if not isinstance(frame, dict):  # a live Simulation
        frame = frame_of(frame)
    lut = colormap_lut(cmap)
    x, r, T = np.asarray(frame["x"]), np.asarray(frame["r"]), np.asarray(frame["T"])
    W_box, H_box = _box_of(frame, box)
    lo, hi = _range_of(frame, T_range)
    lay = Layout(int(size[0]), int(size[1]), (W_box, H_box), bar=90 if colorbar else 0)
    canvas = np.full((lay.height, lay.width), pack_rgb(BACKGROUND), np.uint32)
    if colorbar:
        _colorbar_pixels(canvas, lay, lut)
    k = np.clip(((T - lo) / (hi - lo) * 255.0 + 0.5), 0, 255).astype(np.int64)
    cpx = lay.px(x)
    rasterize(canvas, cpx, r * lay.scale, pack_rgb(lut)[k])
    pil = Image.fromarray(canvas.view(np.uint8).reshape(lay.height, lay.width, 4), "RGBA")
    draw = ImageDraw.Draw(pil)
    walls = frame.get("walls")
    top_y = float(walls[3]) if walls is not None else H_box
    a = lay.px(np.array([0.0, 0.0]))
    b = lay.px(np.array([W_box, H_box]))
    draw.rectangle([a[0] - 1, b[1] - 1, b[0] + 1, a[1] + 1], outline=WALL)
    if top_y < H_box:
        t = lay.px(np.array([[0.0, top_y], [W_box, top_y]]))
        draw.line([tuple(t[0]), tuple(t[1])], fill=WALL, width=3)
    if chains:
        c = frame.get("contacts")
        idx = chain_contacts(frame)
        if len(idx):
            fn = np.asarray(c["fn"])
            mean, top = fn.mean(), fn.max()
            wid = 1 + np.round((max_width - 1) * (fn[idx] - mean) / max(top - mean, 1e-300))
            pi, pj = cpx[np.asarray(c["i"])[idx]], cpx[np.asarray(c["j"])[idx]]
            for p, q, w in zip(pi, pj, wid.astype(int)):
                draw.line([tuple(p), tuple(q)], fill=CHAIN, width=int(w))
    if flux:
        _draw_flux(draw, frame, lay, flux_cell, isolated_fraction, cpx, r)
    stamp = label if label is not None else _stamp(frame)
    draw.text((lay.margin, lay.margin), stamp, fill=INK)
    _scale_bar(draw, lay, W_box)
    if colorbar:
        _colorbar(draw, lay, lut, lo, hi)
    return np.asarray(pil)[..., :3]


def _box_of(frame, box):
    if box is not None:
        return float(box[0]), float(box[1])
    if frame.get("box") is not None:
        return float(frame["box"][0]), float(frame["box"][1])
    x, r = np.asarray(frame["x"]), np.asarray(frame["r"])
    walls = frame.get("walls")
    W = float(walls[1]) if walls is not None else float((x[:, 0] + r).max())
    H = float((x[:, 1] + r).max()) * 1.02 if len(r) else 1.0
    if walls is not None:
        H = max(H, float(walls[3]))
    return W, H


def _range_of(frame, T_range):
    if T_range is not None:
        lo, hi = float(T_range[0]), float(T_range[1])
    elif frame.get("T_range") is not None:
        lo, hi = map(float, frame["T_range"])
    else:
        T = np.asarray(frame["T"])
        lo, hi = (float(T.min()), float(T.max())) if len(T) else (0.0, 1.0)
    if not hi > lo:
        hi = lo + 1.0
    return lo, hi


def _stamp(frame) -> str:
    t = float(frame.get("time", 0.0))
    ht = frame.get("heat_time")
    s = f"t = {_fmt_time(t)}"
    if ht is not None and float(ht) > 0:
        s += f"   heating {_fmt_time(float(ht))}"
    st = frame.get("stage")
    return s + (f"   [{st}]" if st else "")


def _fmt_time(t: float) -> str:
    if t >= 3600:
        return f"{t / 3600:.3g} h"
    if t >= 1 or t == 0:
        return f"{t:.4g} s"
    return f"{t * 1e3:.4g} ms"


def _scale_bar(draw, lay, W_box) -> None:
    target = 0.2 * W_box
    e = 10 ** math.floor(math.log10(target))
    length = max(m * e for m in (1, 2, 5) if m * e <= target)
    y = lay.height - lay.margin - 14
    x0 = lay.margin + 4
    x1 = x0 + length * lay.scale
    draw.line([(x0, y), (x1, y)], fill=INK, width=3)
    txt = f"{length * 1e3:g} mm" if length < 1 else f"{length:g} m"
    draw.text((x1 + 6, y - 6), txt, fill=INK)


def _bar_geometry(lay):
    x0 = lay.width - lay.bar + 10
    y_top = lay.margin + lay.top + 10
    y_bot = lay.height - lay.margin - 30
    return x0, y_top, max(y_bot - y_top, 2)


def _colorbar_pixels(img, lay, lut) -> None:
    """The colour bar's gradient, written straight into the pixel array."""
    x0, y_top, h = _bar_geometry(lay)
    rows = lut[(255 * (1 - np.arange(h) / (h - 1))).astype(int)]
    if img.ndim == 2:  # uint32 canvas
        rows = pack_rgb(rows)
        img[y_top:y_top + h, x0:x0 + 16] = rows[:, None]
    else:
        img[y_top:y_top + h, x0:x0 + 16] = rows[:, None, :]


def _colorbar(draw, lay, lut, lo, hi) -> None:
    """Frame, ticks and labels of the colour bar (the gradient: _colorbar_pixels)."""
    x0, y_top, h = _bar_geometry(lay)
    draw.rectangle([x0, y_top, x0 + 16, y_top + h], outline=INK)
    for frac in (0.0, 0.25, 0.5, 0.75, 1.0):
        y = y_top + (1 - frac) * h
        draw.line([(x0 + 16, y), (x0 + 20, y)], fill=INK)
        draw.text((x0 + 23, y - 6), f"{lo + frac * (hi - lo):.4g}", fill=INK)
    draw.text((x0, y_top - 16), "T (K)", fill=INK)


def _draw_flux(draw, frame, lay, cell, isolated_fraction, cpx, r) -> None:
    pos, J, thr = heat_flux(frame, cell)
    mag = np.linalg.norm(J, axis=1)
    if len(mag) and mag.max() > 0:
        d_px = 2.0 * float(np.mean(r)) * lay.scale
        longest = 3.0 * d_px if cell is None else cell * lay.scale
        scale = longest / mag.max()
        ppx = lay.px(pos)
        ramp = colormap_lut("cool")
        for p, v, m in zip(ppx, J, mag):
            if m <= 1e-3 * mag.max():
                continue
            L = m * scale
            d = np.array([v[0], -v[1]]) / m * L
            tip = p + d / 2
            tail = p - d / 2
            col = tuple(int(c) for c in ramp[int(255 * m / mag.max())])
            draw.line([tuple(tail), tuple(tip)], fill=col, width=2)
            back = -d / max(L, 1e-9) * min(4.0, 0.4 * L)
            side = np.array([-back[1], back[0]]) * 0.6
            draw.polygon([tuple(tip), tuple(tip + back + side), tuple(tip + back - side)],
                         fill=col)
    if len(thr) and thr.mean() > 0:
        iso = np.flatnonzero(thr < isolated_fraction * thr.mean())
        for k in iso:
            c, rp = cpx[k], max(r[k] * lay.scale * 0.8, 1.5)
            draw.ellipse([c[0] - rp, c[1] - rp, c[0] + rp, c[1] + rp], outline=(255, 255, 255),
                         width=1)


def panel(frames: list, size=(1920, 540), **kw) -> np.ndarray:
    """Several frames side by side (Figure 3 style), one shared colour bar on the right.

    size is the whole image; each frame gets an equal column.
    """
    if not frames:
        raise RenderError("panel needs at least one frame")
    from PIL import Image, ImageDraw

    n = len(frames)
    W, H = int(size[0]), int(size[1])
    bar = 90
    col = (W - bar) // n
    lo, hi = _range_of(frames[-1], kw.pop("T_range", None))
    canvas = np.empty((H, W, 3), np.uint8)
    canvas[...] = BACKGROUND
    for k, f in enumerate(frames):
        sub = thermal_map(f, size=(col, H), T_range=(lo, hi), colorbar=False, **kw)
        canvas[:, k * col:(k + 1) * col] = sub
    lay = Layout(W, H, (1.0, 1.0), bar=bar)
    lut = colormap_lut(kw.get("cmap", "inferno"))
    _colorbar_pixels(canvas, lay, lut)
    pil = Image.fromarray(canvas)
    _colorbar(ImageDraw.Draw(pil), lay, lut, lo, hi)
    return np.asarray(pil)


def write_png(img: np.ndarray, path) -> Path:
    """Write an image array as PNG (imageio)."""
    import imageio.v3 as iio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, img)
    return path


def movie_writer(path, fps: int = 10):
    """An imageio writer for MP4 (ffmpeg plugin) or GIF (pillow). Returns (writer, path, note):
    an .mp4 request falls back to .gif when the ffmpeg plugin is absent, and says so."""
    import imageio.v2 as iio2

    path = Path(path)
    note = ""
    if path.suffix.lower() in (".mp4", ".mkv", ".mov", ".avi"):
        try:
            import imageio_ffmpeg  # noqa: F401

            return iio2.get_writer(path, fps=fps, codec="libx264", quality=7,
                                   macro_block_size=8, ffmpeg_log_level="error"), path, note
        except ImportError:
            path = path.with_suffix(".gif")
            note = f"imageio's ffmpeg plugin is not installed: wrote a GIF instead ({path})"
    if path.suffix.lower() != ".gif":
        raise RenderError(f"movie {path}: expected a .mp4 or .gif file name")
    return iio2.get_writer(path, mode="I", duration=1000.0 / fps, loop=0), path, note


WHAT = ("thermal", "chains", "flux", "panel")


def parse_frames(spec: str, count: int) -> list[int]:
    """Frame indices from a Python-slice spec ``START:STOP:STEP`` (or one index) over count
    frames. Raises RenderError for a malformed or empty selection."""
    try:
        if ":" in spec:
            parts = [int(p) if p.strip() else None for p in spec.split(":")]
            if len(parts) > 3:
                raise ValueError
            idx = list(range(count))[slice(*parts)]
        else:
            k = int(spec)
            idx = [list(range(count))[k]]
    except (ValueError, IndexError):
        raise RenderError(f"--frames {spec!r}: expected START:STOP:STEP or an index within the "
                          f"{count} frames of the run") from None
    if not idx:
        raise RenderError(f"--frames {spec!r} selects no frame (the run has {count} frames)")
    return idx


def render_run(path, frames: str = ":", what: str = "thermal", movie=None, fps: int = 10,
               size=(1280, 720), out_dir=None, force: bool = False, cmap: str = "inferno",
               flux_cell: float | None = None, progress: bool = False) -> dict:
    """Render saved frames of a run file to numbered PNGs, one panel PNG, or a movie.

    Existing files are not overwritten unless force (checked before anything is written).

    Returns: dict with ``files`` (paths written), ``note`` (e.g. the GIF fallback) and
    ``seconds_raster`` / ``seconds_encode`` (time spent rasterising and writing).
    """
    import time

    from .io import frame_count, read_frame, run_context

    path = Path(path)
    if not path.is_file():
        raise RenderError(f"{path}: run file not found")
    if what not in WHAT:
        raise RenderError(f"--what {what!r}: expected one of {', '.join(WHAT)}")
    colormap_lut(cmap)  # fail early on an unknown colormap
    try:
        ctx = run_context(path)
        idx = parse_frames(frames, frame_count(path))
    except (OSError, KeyError) as e:
        raise RenderError(f"{path}: cannot read the run file: {e}") from None
    except ValueError as e:
        raise RenderError(str(e)) from None
    if what == "panel" and movie is not None:
        raise RenderError("--what panel makes one image; drop --movie")
    out_dir = Path(out_dir) if out_dir else path.parent / "frames"
    kw = dict(size=size, cmap=cmap, T_range=ctx["T_range"], box=ctx["box"],
              chains=what == "chains", flux=what == "flux", flux_cell=flux_cell)
    if movie is not None:
        targets = [Path(movie)]
    elif what == "panel":
        targets = [out_dir / f"panel_{idx[0]:05d}-{idx[-1]:05d}.png"]
    else:
        targets = [out_dir / f"{what}_{k:05d}.png" for k in idx]
    existing = [str(t) for t in targets if t.exists()]
    if existing and not force:
        raise RenderError(f"{len(existing)} output file(s) exist (first: {existing[0]}); pass "
                          "--force to overwrite")
    t_r = t_e = 0.0
    written, note = [], ""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(idx), desc="render", unit="frame")
    if what == "panel":
        t0 = time.perf_counter()
        img = panel([read_frame(path, k) for k in idx], size=size, cmap=cmap,
                    T_range=ctx["T_range"], box=ctx["box"])
        t1 = time.perf_counter()
        written.append(write_png(img, targets[0]))
        t_r, t_e = t1 - t0, time.perf_counter() - t1
    else:
        writer = None
        if movie is not None:
            Path(movie).parent.mkdir(parents=True, exist_ok=True)
            writer, mpath, note = movie_writer(movie, fps)
        try:
            for n, k in enumerate(idx):
                t0 = time.perf_counter()
                img = thermal_map(read_frame(path, k), **kw)
                t1 = time.perf_counter()
                if writer is not None:
                    writer.append_data(img)
                else:
                    written.append(write_png(img, targets[n]))
                t_e += time.perf_counter() - t1
                t_r += t1 - t0
                if bar:
                    bar.update(1)
        finally:
            if writer is not None:
                writer.close()
        if writer is not None:
            written.append(mpath)
    if bar:
        bar.close()
    return dict(files=written, note=note, seconds_raster=t_r, seconds_encode=t_e, frames=idx)
