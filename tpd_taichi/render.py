"""Headless pictures: thermal maps (the paper's Figure 3), stress chains and heat flow (Figure 5),
panels and movies, as PNG / MP4 (raster) or SVG / PDF (vector). No display is needed.

Every picture is a figure: each bed is drawn in axes in mm with ticks, beside a colour bar with
round ticks in K, a time stamp above each bed and, with an overlay, a legend under the colour
bar. The layout (:class:`FigureLayout`, from :func:`figure_layout`) is plain arithmetic on the
image size and the box; fonts grow with the image (:func:`font_px`).

Two back ends draw the same layout:

* raster (PNG, movies): the static decorations (axes, ticks, labels, colour bar) are drawn once
  by matplotlib (Agg) into a template image and cached; per frame only the particles are
  rasterised in NumPy (anti-aliased: each disk's pixel coverage is computed at the disk edge,
  with the centre placed to 1/4 px) into the plot boxes, overlays are drawn anti-aliased
  (Pillow on a 3x supersampled mask), and the text that changes per frame (time stamp, legend
  values) is drawn with Pillow in matplotlib's DejaVu Sans;
* vector (SVG, PDF): one matplotlib figure with the same axes, disks as circles in data units,
  chains as lines, arrows as polygons (:func:`write_figure`).

Every function takes a *frame*: a dict with ``x`` (N,2) m, ``r`` (N,) m, ``T`` (N,) K,
``time`` s and optionally ``contacts`` / ``wall_contacts`` (as written by ``tpd run`` and read by
:func:`tpd_taichi.io.read_frame`) or is built from a live Simulation by :func:`frame_of`.

Overlays (Vargas & McCarthy 2001, Fig. 5):

* chains: every contact whose normal force exceeds the mean contact force, drawn as a white line
  with a thin dark outline between the centres (visible at both ends of any colormap); the
  width grows linearly from 1 px at the low end of the force scale to ``max_width`` px at the
  high end (by default the frame's mean and largest force; ``chain_scale`` fixes it). The
  legend gives round forces in N and the width each is drawn with;
* flux: the net conductive heat flow through each particle, J_i = 1/2 sum_c q_c u_c over its
  contacts c (u_c the unit vector along which q_c flows, walls included), in W, as a cyan arrow
  of length proportional to |J| (the longest three diameters long, or one cell with
  ``flux_cell``, where the arrow is the mean J of the particles in the cell). The legend's key
  arrow says how many W its length means. Particles whose heat throughput 1/2 sum_c |q_c| is
  below ``isolated_fraction`` of the mean are drawn as open white circles (thermally isolated).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

BACKGROUND = (255, 255, 255)   # the figure
PLOT_FACE = (238, 238, 238)    # inside the axes, between the particles
INK = (20, 20, 20)             # text, ticks, axes
WALL = (110, 110, 110)         # the piston
CHAIN = (255, 255, 255)        # stress chains: white ...
OUTLINE = (0, 0, 0)            # ... with a thin dark outline (also around arrows and rings)
FLUX = (0, 229, 255)           # heat-flow arrows: cyan
ISOLATED = (255, 255, 255)     # open circles on thermally isolated particles
OUTLINE_ALPHA = 0.85
DPI = 100                      # px per inch of the matplotlib figures (vector files: page size)
FORMATS = ("png", "svg", "pdf")
_SUB = 4                       # disk centres are placed to 1/_SUB px
_SS = 3                        # supersampling of the overlay masks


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


def lut_index(T, lo: float, hi: float) -> np.ndarray:
    """Colormap entry (0..255) of each temperature, as matplotlib maps a value through a
    256-entry colormap and Normalize(lo, hi) (so the colour bar and the vector files agree)."""
    u = (np.asarray(T, float) - lo) / (hi - lo)
    return np.clip(np.floor(u * 256.0), 0, 255).astype(np.int64)


def frame_of(sim) -> dict:
    """A frame dict from a live Simulation (positions, temperatures, contacts, walls)."""
    p = sim.particles()
    return dict(x=p["x"], r=p["r"], T=p["T"], time=sim.time, heat_time=sim.heat_time,
                stage=sim.stage_name, walls=sim.walls()["position"], contacts=sim.contacts(),
                wall_contacts=sim.wall_contacts(), box=(sim.bed.width, sim.bed.height),
                T_range=sim.T_bounds)


# ---------------------------------------------------------------------------------------------
# layout

def font_px(size) -> int:
    """Font size (px, the em of DejaVu Sans) for an image of size (width, height): grows with
    the smaller side; 18 px at 1280x720, 15 px at 1920x540, 26 px at 1920x1080."""
    return int(min(48, max(10, round(0.02 * min(int(size[0]), int(size[1])) + 4))))


@functools.lru_cache(maxsize=16)
def _font(px: int):
    from matplotlib import font_manager
    from PIL import ImageFont

    return ImageFont.truetype(font_manager.findfont("DejaVu Sans"), int(px))


def _text_w(px: int, s: str) -> float:
    return float(_font(px).getlength(s))


@dataclass(frozen=True)
class Box:
    """A pixel rectangle, top-left origin: columns x0..x1-1, rows y0..y1-1."""

    x0: int
    y0: int
    x1: int
    y1: int

    @property
    def w(self) -> int:
        return self.x1 - self.x0

    @property
    def h(self) -> int:
        return self.y1 - self.y0

    def within(self, other: "Box") -> bool:
        return (self.x0 >= other.x0 and self.y0 >= other.y0 and self.x1 <= other.x1
                and self.y1 <= other.y1)

    def overlaps(self, other: "Box") -> bool:
        return (self.x0 < other.x1 and other.x0 < self.x1 and self.y0 < other.y1
                and other.y0 < self.y1)


def nice_ticks(lo: float, hi: float, nbins: int = 5) -> tuple[tuple, tuple]:
    """Round tick values within [lo, hi] (steps 1, 2 or 5 times a power of ten, at most nbins
    intervals: matplotlib's MaxNLocator) and their labels, with as few decimals as they need."""
    from matplotlib.ticker import MaxNLocator

    v = MaxNLocator(nbins=max(1, int(nbins)), steps=[1, 2, 5, 10]).tick_values(lo, hi)
    eps = 1e-9 * max(abs(hi - lo), abs(hi), 1e-300)
    v = v[(v >= lo - eps) & (v <= hi + eps)]
    if len(v) == 0:
        v = np.array([lo])
    scale = max(float(np.abs(v).max()), 1e-300)
    dec = next((d for d in range(12) if np.allclose(np.round(v, d), v, rtol=0,
                                                     atol=1e-9 * scale)), 12)
    v = np.round(v, dec) + 0.0          # + 0.0: no "-0"
    return tuple(float(x) for x in v), tuple(f"{x:.{dec}f}" for x in v)


def _round_sig(x: float, sig: int = 2) -> float:
    if x == 0 or not math.isfinite(x):
        return 0.0
    return float(f"{x:.{sig}g}")


def _fmt_value(x: float) -> str:
    return f"{x:g}" if abs(x) >= 1e-3 or x == 0 else f"{x:.1e}"


LEGEND_KINDS = ("chains", "flux")


@dataclass
class FigureLayout:
    """Where everything goes in an image of ``size`` (width, height) px: one plot box per frame
    (``plots``, row-major), the strip above each for its time stamp (``bands``), the colour
    bar and the legend (``legend``: under the colour bar, for the overlays). Tick values are
    round numbers in mm (axes) and K (colour bar), with their labels."""

    size: tuple
    box: tuple                  # (W, H) m shown in each plot
    font_px: int
    rows: int
    cols: int
    plots: list
    bands: list
    colorbar: Box | None
    legend: Box | None
    legend_kinds: tuple
    x_ticks: tuple
    x_labels: tuple
    y_ticks: tuple
    y_labels: tuple
    T_range: tuple
    cbar_ticks: tuple
    cbar_labels: tuple
    x_labelled: tuple           # per plot: tick labels and "x (mm)" under it
    y_labelled: tuple           # per plot: tick labels and "y (mm)" left of it
    metrics: dict = field(default_factory=dict)
    vertical: str = "y"         # the name of the vertical axis (z for a view of a 3-D bed)

    @property
    def scale(self) -> float:
        """px per m (the plots' mean of the x and y scales: they differ by under 1 px)."""
        b = self.plots[0]
        return 0.5 * (b.w / self.box[0] + b.h / self.box[1])

    @property
    def image(self) -> Box:
        return Box(0, 0, int(self.size[0]), int(self.size[1]))

    def px(self, x, k: int = 0) -> np.ndarray:
        """(..., 2) m -> (..., 2) image pixel coordinates in plot k (float; y downwards; pixel
        (i, j) spans [i, i+1) x [j, j+1))."""
        x = np.asarray(x, float)
        b = self.plots[k]
        return np.stack([b.x0 + x[..., 0] * (b.w / self.box[0]),
                         b.y1 - x[..., 1] * (b.h / self.box[1])], axis=-1)


def _legend_size(kinds, f: int):
    """(lines, width px) of the legend for the overlay kinds."""
    lines, width = 0, 0.0
    sample = round(2.4 * f) + round(0.4 * f)
    if "chains" in kinds:
        lines += 4
        width = max(width, _text_w(f, "contact force"), sample + _text_w(f, "0000 N"))
    if "flux" in kinds:
        lines += 3
        width = max(width, _text_w(f, "heat flow"), sample + _text_w(f, "0.005 W"),
                    sample + _text_w(f, "isolated"))
    return lines, int(math.ceil(width))


def figure_layout(box, size=(1280, 720), n: int = 1, T_range=(0.0, 1.0),
                  colorbar: bool = True, legend=(), trim: bool = False,
                  vertical: str = "y") -> FigureLayout:
    """Lay out n plots of the box (W, H) m in an image of size (width, height) px.

    The plots keep the box's aspect ratio; the grid (rows x columns) is the one that draws them
    largest. Only the left column carries y tick labels and only the plot at the bottom of each
    column x tick labels. The colour bar (for T_range) is right of the plots, the legend of the
    overlays in ``legend`` (``chains``, ``flux``) under it. trim: shrink the image to its content
    (panels: no dead bands); otherwise the content is centred in the requested size. The result
    is cached: treat it as read-only.
    """
    return _figure_layout((float(box[0]), float(box[1])), (int(size[0]), int(size[1])), int(n),
                          (float(T_range[0]), float(T_range[1])), bool(colorbar),
                          tuple(k for k in LEGEND_KINDS if k in tuple(legend)), bool(trim),
                          str(vertical))


@functools.lru_cache(maxsize=32)
def _figure_layout(box, size, n, T_range, colorbar, legend, trim,
                   vertical="y") -> FigureLayout:
    Wpx, Hpx = int(size[0]), int(size[1])
    Wm, Hm = float(box[0]), float(box[1])
    if not (Wm > 0 and Hm > 0 and math.isfinite(Wm) and math.isfinite(Hm)):
        raise RenderError(f"box {box!r}: expected a positive width and height (m)")
    lo, hi = T_range
    f = font_px((Wpx, Hpx))
    pad = max(2, round(0.45 * f))
    tick = max(2, round(0.3 * f))
    tpad = max(1, round(0.2 * f))
    line = round(1.15 * f)             # one line of text
    band = round(1.4 * f)              # the time-stamp strip above each plot
    gx = max(2, round(0.6 * f))        # between columns
    gy = tick + 1                      # between a plot and the next row's strip
    top = 1
    cgap = round(0.7 * f)
    cbw = max(6, round(0.9 * f))
    lh = round(1.35 * f)               # legend line height
    leg_lines, leg_w = _legend_size(legend, f)
    ylab_w = _text_w(f, f"{Hm * 1e3:.0f}")
    cbl_w = _text_w(f, f"{hi:.0f}")
    for _ in range(3):                 # tick labels decide the margins, the margins the ticks
        L = pad + line + pad + math.ceil(ylab_w) + tpad + tick
        B = tick + tpad + line + max(1, round(0.25 * f)) + line + max(1, round(0.2 * f))
        R = pad
        if colorbar:
            R = max(R, cgap + cbw + tick + tpad + math.ceil(cbl_w) + pad + line + pad)
        if leg_lines:
            R = max(R, cgap + leg_w + pad)
        grids = []
        for rows in range(1, n + 1):
            cols = -(-n // rows)
            if (rows - 1) * cols >= n:
                continue               # an empty row
            aw = Wpx - L - R - (cols - 1) * gx
            ah = Hpx - top - B - rows * band - (rows - 1) * gy
            s = min(aw / (cols * Wm), ah / (rows * Hm))
            grids.append((s * math.sqrt(n / (rows * cols)), s, rows, cols))   # empty slots cost
        top_q = max(g[0] for g in grids)
        # the fewest rows that draw the beds within 10 % of the largest (side by side, Fig. 3)
        _, s, rows, cols = next(g for g in grids if g[0] >= 0.9 * top_q)
        pw, ph = int(Wm * s), int(Hm * s)
        if pw < 16 or ph < 16:
            raise RenderError(f"image {Wpx}x{Hpx} px is too small for {n} plot(s) with their "
                              f"labels (font {f} px)")
        xt, xl = nice_ticks(0.0, Wm * 1e3, max(1, int(pw / (_text_w(f, f"{Wm * 1e3:.0f}") +
                                                               3.0 * f))))
        yt, yl = nice_ticks(0.0, Hm * 1e3, max(1, min(10, int(ph / (2.2 * f)))))
        span = rows * ph + (rows - 1) * (gy + band)
        leg_h = leg_lines * lh
        cb_h = span - (leg_h + round(1.0 * f) if leg_lines else 0)
        ct, cl = nice_ticks(lo, hi, max(1, min(8, int(cb_h / (2.2 * f)))))
        new_y, new_c = max(_text_w(f, t) for t in yl), max(_text_w(f, t) for t in cl)
        if math.ceil(new_y) == math.ceil(ylab_w) and math.ceil(new_c) == math.ceil(cbl_w):
            break
        ylab_w, cbl_w = new_y, new_c
    cw = L + cols * pw + (cols - 1) * gx + R
    ch = top + rows * (band + ph) + (rows - 1) * gy + B
    if trim:
        Wpx, Hpx = min(Wpx, cw), min(Hpx, ch)
    ox, oy = max(0, (Wpx - cw) // 2), max(0, (Hpx - ch) // 2)
    plots, bands, xl_on, yl_on = [], [], [], []
    for k in range(n):
        i, j = divmod(k, cols)
        x0 = ox + L + j * (pw + gx)
        y0 = oy + top + band + i * (band + ph + gy)
        plots.append(Box(x0, y0, x0 + pw, y0 + ph))
        bands.append(Box(x0, y0 - band, x0 + pw, y0))
        xl_on.append(k + cols >= n)    # nothing below it
        yl_on.append(j == 0)
    right = ox + L + cols * pw + (cols - 1) * gx + cgap
    first = plots[0]
    bottom = max(b.y1 for b in plots)
    cbar = leg = None
    if leg_lines:
        leg = Box(right, bottom - leg_lines * lh, right + leg_w, bottom)
    if colorbar:
        cbar = Box(right, first.y0, right + cbw,
                   (leg.y0 - round(1.0 * f)) if leg is not None else bottom)
        if cbar.h < 2 * f:
            raise RenderError(f"image {Wpx}x{Hpx} px is too small for the colour bar and legend")
    return FigureLayout(size=(Wpx, Hpx), box=(Wm, Hm), font_px=f, rows=rows, cols=cols,
                        plots=plots, bands=bands, colorbar=cbar, legend=leg, legend_kinds=legend,
                        x_ticks=xt, x_labels=xl, y_ticks=yt, y_labels=yl, T_range=(lo, hi),
                        cbar_ticks=ct, cbar_labels=cl, x_labelled=tuple(xl_on),
                        y_labelled=tuple(yl_on),
                        metrics=dict(pad=pad, tick=tick, tpad=tpad, line=line, lh=lh,
                                     band=band, sample=round(2.4 * f)), vertical=vertical)


# ---------------------------------------------------------------------------------------------
# matplotlib: the decorations (raster template) and whole figures (vector files)

def _rgb01(c):
    return tuple(v / 255.0 for v in c)


def _mpl_figure(lay: FigureLayout, cmap: str):
    """A matplotlib Figure of the layout's size with its axes (mm), ticks, labels and colour
    bar; returns (fig, axes list, overlay axes in image px with y downwards)."""
    import matplotlib
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    W, H = lay.size
    pt = 72.0 / DPI
    fs = lay.font_px * pt
    m = lay.metrics
    ink = _rgb01(INK)
    fig = Figure(figsize=(W / DPI, H / DPI), dpi=DPI, facecolor=_rgb01(BACKGROUND))
    ticks = dict(direction="out", length=m["tick"] * pt, width=pt, pad=m["tpad"] * pt,
                 labelsize=fs, color=ink, labelcolor=ink)
    axes = []
    for k, b in enumerate(lay.plots):
        ax = fig.add_axes((b.x0 / W, 1 - b.y1 / H, b.w / W, b.h / H))
        ax.set_facecolor(_rgb01(PLOT_FACE))
        ax.set_xlim(0.0, lay.box[0] * 1e3)
        ax.set_ylim(0.0, lay.box[1] * 1e3)
        ax.set_autoscale_on(False)
        ax.set_xticks(lay.x_ticks, lay.x_labels if lay.x_labelled[k] else [""] * len(lay.x_ticks))
        ax.set_yticks(lay.y_ticks, lay.y_labels if lay.y_labelled[k] else [""] * len(lay.y_ticks))
        ax.tick_params(**ticks)
        if lay.x_labelled[k]:
            ax.set_xlabel("x (mm)", fontsize=fs, color=ink, labelpad=0.25 * lay.font_px * pt)
        if lay.y_labelled[k]:
            ax.set_ylabel(f"{lay.vertical} (mm)", fontsize=fs, color=ink, labelpad=m["pad"] * pt)
        for s in ax.spines.values():
            s.set_linewidth(pt)
            s.set_color(ink)
        axes.append(ax)
    if lay.colorbar is not None:
        b = lay.colorbar
        cax = fig.add_axes((b.x0 / W, 1 - b.y1 / H, b.w / W, b.h / H))
        sm = ScalarMappable(Normalize(*lay.T_range), matplotlib.colormaps[cmap])
        cb = fig.colorbar(sm, cax=cax, ticks=list(lay.cbar_ticks))
        cb.set_ticklabels(list(lay.cbar_labels))
        cb.set_label("T (K)", fontsize=fs, color=ink, labelpad=m["pad"] * pt)
        cb.outline.set_linewidth(pt)
        cb.outline.set_edgecolor(ink)
        cax.tick_params(**ticks)
        cax.minorticks_off()
    ov = fig.add_axes((0, 0, 1, 1), zorder=10)
    ov.set_xlim(0, W)
    ov.set_ylim(H, 0)
    ov.axis("off")
    ov.patch.set_alpha(0.0)
    return fig, axes, ov


@functools.lru_cache(maxsize=8)
def _template_cached(key):
    lay, cmap = key[0], key[1]
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig, _, _ = _mpl_figure(lay, cmap)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    img = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    img.setflags(write=False)
    return img


def _layout_key(lay: FigureLayout):
    return (lay.size, lay.box, lay.T_range, lay.rows, lay.cols, len(lay.plots),
            lay.legend_kinds, lay.colorbar, tuple(lay.plots), lay.vertical)


class _Key(tuple):
    """Hashable key carrying the layout (compared by its geometry)."""

    def __new__(cls, lay, cmap):
        t = super().__new__(cls, (lay, cmap))
        t._h = (_layout_key(lay), cmap)
        return t

    def __hash__(self):
        return hash(self._h)

    def __eq__(self, other):
        return isinstance(other, _Key) and self._h == other._h


def template(lay: FigureLayout, cmap: str = "inferno") -> np.ndarray:
    """The figure without data (axes, ticks, labels, colour bar) as an (H, W, 3) uint8 image,
    drawn once by matplotlib (Agg) and cached; read-only."""
    return _template_cached(_Key(lay, cmap))


# ---------------------------------------------------------------------------------------------
# raster: disks, overlay strokes, text

def pack_rgb(rgb) -> np.ndarray:
    """(..., 3) uint8 colours -> uint32 words (R | G << 8 | B << 16 | 255 << 24)."""
    rgb = np.asarray(rgb, np.uint32)
    return rgb[..., 0] | (rgb[..., 1] << 8) | (rgb[..., 2] << 16) | np.uint32(255 << 24)


_MASKS: dict = {}


def _disk_mask(rad: float, q: int):
    """The pixels a disk of radius rad px reaches with its centre at sub-pixel position q
    (of _SUB x _SUB), as (dx, dy) offsets: (core (2, Kc): fully covered, rim (2, Kr): partly,
    rim coverage (Kr,) float64, reach R px)."""
    key = (rad, q)
    m = _MASKS.get(key)
    if m is None:
        R = int(math.ceil(rad + 0.5))
        oy, ox = np.mgrid[-R:R + 1, -R:R + 1]
        ox, oy = ox.ravel(), oy.ravel()
        sx, sy = ((q % _SUB) + 0.5) / _SUB, ((q // _SUB) + 0.5) / _SUB
        # coverage of a pixel by a disk edge: 1/2 + (r - d), clipped (exact for a straight edge)
        cov = np.clip(rad - np.hypot(ox + 0.5 - sx, oy + 0.5 - sy) + 0.5, 0.0, 1.0)
        core, rim = cov >= 1.0, (cov > 0) & (cov < 1.0)
        m = (np.stack([ox[core], oy[core]]), np.stack([ox[rim], oy[rim]]), cov[rim], R)
        if len(_MASKS) > 4096:
            _MASKS.clear()
        _MASKS[key] = m
    return m


_GEOMETRY: dict = {}


def _disk_geometry(h: int, w: int, c: np.ndarray, radii: np.ndarray):
    """Which disk colours each pixel and how much of the pixel the disks cover, for disks at
    c (N, 2) px with radii (N,) px in an h x w image: (owner (h*w,) int64, N where no disk,
    edge pixels (M,), their coverage as uint32 alpha 0..256 (M,), coverage (h, w) 0..1).

    Cached for the last geometry: a frozen bed (a heat stage with frozen mechanics, the
    frames of a panel) is laid out once and only recoloured per frame.
    """
    g = _GEOMETRY
    if (g.get("hw") == (h, w) and g["c"].shape == c.shape and np.array_equal(g["c"], c)
            and np.array_equal(g["r"], radii)):
        return g["geometry"]
    n = h * w
    N = len(c)
    own = np.full(n + 1, N, np.int64)
    A = np.zeros(n + 1)
    if N:
        cx = np.floor(c[:, 0]).astype(np.int64)
        cy = np.floor(c[:, 1]).astype(np.int64)
        q = (np.minimum(((c[:, 1] - cy) * _SUB).astype(np.int64), _SUB - 1) * _SUB +
             np.minimum(((c[:, 0] - cx) * _SUB).astype(np.int64), _SUB - 1))
        rq = np.maximum(np.round(radii * 8.0), 1.0)
        key = rq.astype(np.int64) * (_SUB * _SUB) + q
        order = np.argsort(key, kind="stable")
        groups = np.split(order, np.flatnonzero(np.diff(key[order])) + 1)
        masks = [_disk_mask(float(key[g_[0]] // (_SUB * _SUB)) / 8.0,
                            int(key[g_[0]] % (_SUB * _SUB))) for g_ in groups]
        n_rim = sum(len(g_) * m[1].shape[1] for g_, m in zip(groups, masks))
        n_core = sum(len(g_) * m[0].shape[1] for g_, m in zip(groups, masks))
        ri = np.empty(n_rim, np.int64)          # pixel of every (disk, rim pixel) ...
        rc = np.empty(n_rim)                    # ... and how much of it the disk covers
        ci = np.empty(n_core, np.int64)         # pixels inside the disks
        base = cy * w + cx
        at_r = at_c = 0
        cores = []
        for sel, (oc, orim, cov, R) in zip(groups, masks):
            x_, y_ = cx[sel], cy[sel]
            inside = (x_ >= R) & (x_ + R < w) & (y_ >= R) & (y_ + R < h)
            for part, cut in ((sel[inside], False), (sel[~inside], True)):
                m_ = len(part)
                if not m_:
                    continue
                views = []
                for o, buf, at in ((orim, ri, at_r), (oc, ci, at_c)):
                    idx = buf[at:at + m_ * o.shape[1]].reshape(m_, o.shape[1])
                    if cut:    # disks cut by the border: their outside pixels go to a dump slot
                        px = cx[part, None] + o[0][None, :]
                        py = cy[part, None] + o[1][None, :]
                        idx[:] = np.where((px >= 0) & (px < w) & (py >= 0) & (py < h),
                                          py * w + px, n)
                    else:
                        np.add(base[part, None], (o[1] * w + o[0])[None, :], out=idx)
                    views.append(idx)
                rc[at_r:at_r + m_ * len(cov)].reshape(m_, len(cov))[:] = cov
                own[views[0]] = part[:, None]
                cores.append((views[1], part[:, None]))
                at_r += m_ * len(cov)
                at_c += m_ * oc.shape[1]
        A = np.bincount(ri, rc, minlength=n + 1)
        for idx, who in cores:         # after every rim: interiors win over neighbours' rims
            own[idx] = who
        A[ci] = 1.0
    A = A[:n]
    e = np.flatnonzero(A < 1.0 - 1e-6)     # partly covered (and empty) pixels
    a = (A[e] * 256.0).astype(np.uint32)
    np.minimum(A, 1.0, out=A)
    geometry = (own[:n], e, a, A.reshape(h, w))
    for arr in geometry:
        arr.setflags(write=False)
    g.update(hw=(h, w), c=c.copy(), r=radii.copy(), geometry=geometry)
    return geometry


_M = np.uint32(0x00FF00FF)
_U8 = np.uint32(8)


def rasterize(height: int, width: int, centers_px, radii_px, colors,
              background=PLOT_FACE) -> tuple[np.ndarray, np.ndarray]:
    """Anti-aliased filled disks: returns ((height, width, 3) uint8 image, (height, width)
    coverage).

    centers_px (N, 2) float pixel coordinates ((0, 0) is the top-left corner of the top-left
    pixel), radii_px (N,), colors (N, 3) uint8. Each disk's coverage of the pixels at its edge
    is computed (centre placed to 1/4 px, radius to 1/8 px; one mask per radius and sub-pixel
    position, so a bed costs a few flat fancy-indexed writes and one bincount); a pixel takes
    the colour of a disk covering it (disk interiors win over neighbours' edges) blended with
    the background by the summed coverage, so touching disks leave no seam and edges against
    the background are smooth. The layout of the pixels is kept for the next call with the
    same disks (then only the colours are looked up).
    """
    h, w = int(height), int(width)
    c = np.ascontiguousarray(centers_px, float).reshape(-1, 2)
    r = np.ascontiguousarray(radii_px, float).reshape(-1)
    own, e, a, cover = _disk_geometry(h, w, c, r)
    bgp = pack_rgb(background)
    pal = np.empty(len(c) + 1, np.uint32)
    pal[:len(c)] = pack_rgb(np.asarray(colors, np.uint8).reshape(-1, 3))
    pal[len(c)] = bgp
    img = pal[own]
    if len(e):        # blend with the background: two channels at a time in 16-bit lanes
        p = img[e]
        b = np.uint32(256) - a
        rb = (((p & _M) * a + (bgp & _M) * b) >> _U8) & _M
        ga = ((((p >> _U8) & _M) * a + ((bgp >> _U8) & _M) * b) >> _U8) & _M
        img[e] = rb | (ga << _U8)
    from PIL import Image

    # RGBA words -> contiguous RGB: Pillow's converter is twice as fast as a strided NumPy copy
    rgb = np.array(Image.frombuffer("RGBA", (w, h), img, "raw", "RGBA", 0, 1).convert("RGB"))
    return rgb, cover


class _Strokes:
    """Shapes of one colour, anti-aliased: drawn by Pillow on a _SS-times supersampled
    greyscale mask, box-reduced; composited with a 1 px dark outline (the mask dilated)."""

    def __init__(self, width: int, height: int, origin=(0.0, 0.0)):
        from PIL import Image, ImageDraw

        self.size = (int(width), int(height))
        self.img = Image.new("L", (self.size[0] * _SS, self.size[1] * _SS), 0)
        self.draw = ImageDraw.Draw(self.img)
        self.origin = np.asarray(origin, float)
        self.empty = True

    def _p(self, p):
        return ((np.asarray(p, float) - self.origin) * _SS - 0.5).tolist()

    def lines(self, P, Q, widths):
        """Segments P[k] -> Q[k] (px), widths[k] px wide."""
        d = self.draw.line
        for p, q, w in zip(self._p(P), self._p(Q),
                           np.maximum(1, np.round(np.asarray(widths) * _SS)).astype(int).tolist()):
            d((p[0], p[1], q[0], q[1]), fill=255, width=w)
        self.empty = self.empty and not len(P)

    def polygons(self, polys):
        """Filled polygons (M, K, 2) px."""
        d = self.draw.polygon
        for pts in self._p(polys):
            d([tuple(v) for v in pts], fill=255)
        self.empty = self.empty and not len(polys)

    def rings(self, C, radii, widths):
        """Circles (no fill) at C (M, 2) px of radii (M,) px, widths (M,) px wide."""
        d = self.draw.ellipse
        for (x, y), R, w in zip(self._p(C), (np.asarray(radii) * _SS).tolist(),
                                np.maximum(1, np.round(np.asarray(widths) * _SS)).astype(int)
                                .tolist()):
            d([x - R, y - R, x + R, y + R], outline=255, width=w)
        self.empty = self.empty and not len(C)

    def composite(self, rgb: np.ndarray, color) -> None:
        """Paint the shapes into rgb (height, width, 3) uint8 in place, outline first."""
        if self.empty:
            return
        from PIL import ImageFilter

        m = self.img.reduce(_SS)
        mo = m.filter(ImageFilter.MaxFilter(3))
        bb = mo.getbbox()
        if bb is None:
            return
        x0, y0, x1, y1 = bb
        a = np.asarray(m, np.float32)[y0:y1, x0:x1, None] / 255.0
        ao = np.asarray(mo, np.float32)[y0:y1, x0:x1, None] * (OUTLINE_ALPHA / 255.0)
        sub = rgb[y0:y1, x0:x1].astype(np.float32)
        sub += (np.asarray(OUTLINE, np.float32) - sub) * ao
        sub += (np.asarray(color, np.float32) - sub) * a
        rgb[y0:y1, x0:x1] = (sub + 0.5).astype(np.uint8)


def _text(img: np.ndarray, items, f: int) -> None:
    """Draw text items (x, y baseline, string) in image px with Pillow, in place."""
    if not items:
        return
    from PIL import Image, ImageDraw

    font = _font(f)
    x0 = max(0, int(min(x for x, _, _ in items)) - 2)
    x1 = min(img.shape[1], int(max(x + font.getlength(s) for x, _, s in items)) + 3)
    y0 = max(0, int(min(y for _, y, _ in items) - 1.1 * f))
    y1 = min(img.shape[0], int(max(y for _, y, _ in items) + 0.4 * f) + 2)
    if x1 <= x0 or y1 <= y0:
        return
    sub = Image.fromarray(np.ascontiguousarray(img[y0:y1, x0:x1]))
    d = ImageDraw.Draw(sub)
    for x, y, s in items:
        d.text((x - x0, y - y0), s, font=font, fill=INK, anchor="ls")
    img[y0:y1, x0:x1] = np.asarray(sub)


# ---------------------------------------------------------------------------------------------
# what a frame shows: chains, flux, stamps, legends (shared by both back ends)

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
    wall contacts; u_c: the unit vector of the flow, from j to i for q_c > 0). With a cell size,
    the vectors are the mean J of the particles in each cell, at their mean position.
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


def chain_scale_of(frame: dict):
    """(low, high) N of the chain width scale of a frame: its mean and largest normal force."""
    c = frame.get("contacts")
    if c is None or len(c["fn"]) == 0:
        return None
    fn = np.asarray(c["fn"], float)
    return float(fn.mean()), float(fn.max())


def chain_widths(fn, scale, max_width: float) -> np.ndarray:
    """Line width (px) of chains of normal force fn (N): 1 px at scale[0], max_width at
    scale[1], linear between and clipped."""
    lo, hi = scale
    u = (np.asarray(fn, float) - lo) / max(hi - lo, 1e-300)
    return 1.0 + (max_width - 1.0) * np.clip(u, 0.0, 1.0)


def _arrows(tails, tips, shaft: float) -> np.ndarray:
    """Polygons (M, 7, 2) px of arrows from tails (M, 2) to tips (M, 2) with a shaft this wide
    (px); the head is 3 shafts long (at most half the arrow) and 3.2 shafts wide."""
    tails, tips = np.asarray(tails, float).reshape(-1, 2), np.asarray(tips, float).reshape(-1, 2)
    d = tips - tails
    L = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)[:, None]
    u = d / L
    nrm = np.stack([-u[:, 1], u[:, 0]], axis=1)
    hl = np.minimum(3.0 * shaft, 0.5 * L)
    hw = 1.6 * shaft
    neck = tips - u * hl
    s = 0.5 * shaft
    return np.stack([tails + nrm * s, neck + nrm * s, neck + nrm * hw, tips, neck - nrm * hw,
                     neck - nrm * s, tails - nrm * s], axis=1)


@dataclass
class _Drawing:
    """Everything a frame adds to the layout, in image px: disks, the piston, overlay shapes
    and text. Built once, drawn by either back end."""

    rects: list = field(default_factory=list)      # ((x0, y0, x1, y1), colour): swatches
    lines: list = field(default_factory=list)      # (P (L,2), Q (L,2), widths (L,), colour)
    polys: list = field(default_factory=list)      # (polygons (M,K,2), colour)
    rings: list = field(default_factory=list)      # (centres (M,2), r (M,), widths (M,), colour)
    text: list = field(default_factory=list)       # (x, y baseline, string)


@dataclass
class Picture:
    """A rendered figure: ``image`` (H, W, 3) uint8, its ``layout`` and the legend's meaning:
    ``chain_legend`` [(force N, width px)], ``flux_key`` (W, arrow length px) or None,
    ``chain_scale`` (N at 1 px, N at max_width), ``flux_scale`` (px of arrow per W)."""

    image: np.ndarray | None
    layout: FigureLayout
    chain_legend: list
    flux_key: tuple | None
    chain_scale: tuple | None
    flux_scale: float | None
    stamps: list


def _stamp(frame) -> str:
    t = float(frame.get("time", 0.0))
    ht = frame.get("heat_time")
    s = f"t = {fmt_time(t)}"
    if ht is not None and float(ht) > 0:
        s += f"   heating {fmt_time(float(ht))}"
    st = frame.get("stage")
    s += f"   [{st}]" if st else ""
    return s + (f"   {frame['view']}" if frame.get("view") else "")


def fmt_time(t: float) -> str:
    """A duration for a label, 3 significant digits: 86.5 ms, 12 s, 43.7 min, 5.56 h."""
    if t >= 3600:
        return f"{t / 3600:.3g} h"
    if t >= 60:
        return f"{t / 60:.3g} min"
    if t >= 1 or t == 0:
        return f"{t:.3g} s"
    return f"{t * 1e3:.3g} ms"


def _fit_text(s: str, width: float, f: int) -> str:
    """Drop trailing parts (separated by 3 spaces) of a stamp until it fits the width."""
    parts = s.split("   ")
    while len(parts) > 1 and _text_w(f, "   ".join(parts)) > width:
        parts.pop()
    return "   ".join(parts)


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


def _overlays(frames, lay: FigureLayout, chains, flux, flux_cell, isolated_fraction,
              max_width, chain_scale, flux_scale, labels, swatch):
    """The per-frame drawing (in image px) of every plot, and the legend's values."""
    f = lay.font_px
    m = lay.metrics
    draws = []
    d_px = [2.0 * float(np.mean(fr["r"])) * lay.scale if len(fr["r"]) else 1.0 for fr in frames]
    mw = None
    if chains:
        if chain_scale is None:
            chain_scale = next((chain_scale_of(fr) for fr in reversed(frames)
                                if chain_scale_of(fr) is not None), None)
        mw = max(1.0, min(float(max_width), 0.8 * min(d_px)))
    fluxes = []
    if flux:
        for fr in frames:
            fluxes.append(heat_flux(fr, flux_cell))
        if flux_scale is None:
            top = max((float(np.linalg.norm(J, axis=1).max()) if len(J) else 0.0)
                      for _, J, _ in fluxes)
            longest = 3.0 * min(d_px) if flux_cell is None else flux_cell * lay.scale
            flux_scale = longest / top if top > 0 else None
    shaft = None
    if flux:
        longest = 3.0 * min(d_px) if flux_cell is None else flux_cell * lay.scale
        shaft = max(1.0, min(0.05 * longest, 0.18 * f))
    stamps = []
    for k, fr in enumerate(frames):
        dr = _Drawing()
        stamp = labels[k] if labels is not None and labels[k] is not None else _stamp(fr)
        stamp = _fit_text(stamp, lay.bands[k].w, f)
        stamps.append(stamp)
        dr.text.append((lay.bands[k].x0, lay.bands[k].y1 - round(0.45 * f), stamp))
        x = np.asarray(fr["x"], float)
        r = np.asarray(fr["r"], float)
        cpx = lay.px(x, k) if len(x) else np.zeros((0, 2))
        if chains and chain_scale is not None:
            c = fr.get("contacts")
            idx = chain_contacts(fr)
            if len(idx):
                wid = chain_widths(np.asarray(c["fn"])[idx], chain_scale, mw)
                pi = cpx[np.asarray(c["i"])[idx]]
                pj = cpx[np.asarray(c["j"])[idx]]
                dr.lines.append((pi, pj, wid, CHAIN))
        if flux:
            pos, J, thr = fluxes[k]
            if flux_scale is not None and len(J):
                ppx = lay.px(pos, k)
                dv = np.stack([J[:, 0], -J[:, 1]], axis=1) * flux_scale
                ok = np.hypot(dv[:, 0], dv[:, 1]) >= 1.5          # shorter: not drawn
                if ok.any():
                    dr.polys.append((_arrows(ppx[ok] - dv[ok] / 2, ppx[ok] + dv[ok] / 2, shaft),
                                     FLUX))
            if len(thr) and thr.mean() > 0:
                iso = np.flatnonzero(thr < isolated_fraction * thr.mean())
                if len(iso):
                    rp = np.maximum(r[iso] * lay.scale * 0.75, 1.5)
                    dr.rings.append((cpx[iso], rp, np.maximum(1.0, 0.12 * rp), ISOLATED))
        draws.append(dr)
    # the legend, under the colour bar
    legend = _Drawing()
    chain_legend, flux_key = [], None
    if lay.legend is not None:
        b = lay.legend
        lh, sw = m["lh"], m["sample"]
        row = [0]

        def baseline():
            row[0] += 1
            return b.y0 + row[0] * lh - round(0.35 * f)

        tx = b.x0 + sw + round(0.4 * f)

        def sample_row(half):  # a swatch of the coldest colour behind each sample
            y = baseline() - 0.36 * f
            half = min(half + 3, 0.5 * lh - 1)
            legend.rects.append(((b.x0, y - half, b.x0 + sw, y + half), swatch))
            return y
        if "chains" in lay.legend_kinds:
            legend.text.append((b.x0, baseline(), "contact force"))
            if chain_scale is not None:
                lo, hi = chain_scale
                vals, _ = nice_ticks(lo, hi, 3) if hi > lo else ((lo,), None)
                vals = [v for v in vals if v > 0] or [_round_sig(hi)]
                if len(vals) < 2 and hi > lo:
                    vals = sorted({_round_sig(lo), _round_sig(hi)})
                vals = list(vals)
                if len(vals) > 3:
                    vals = [vals[0], vals[len(vals) // 2], vals[-1]]
                for v in vals:
                    w = float(chain_widths(v, chain_scale, mw))
                    y = sample_row(0.5 * mw)
                    legend.lines.append((np.array([[b.x0 + 3, y]]), np.array([[b.x0 + sw - 3, y]]),
                                         np.array([w]), CHAIN))
                    legend.text.append((tx, y + 0.36 * f, f"{_fmt_value(v)} N"))
                    chain_legend.append((v, w))
        if "flux" in lay.legend_kinds:
            legend.text.append((b.x0, baseline(), "heat flow"))
            y = sample_row(1.6 * shaft)
            if flux_scale is not None:
                vmax = (sw - 6) / flux_scale
                e = 10 ** math.floor(math.log10(vmax))
                v = max(mult * e for mult in (1, 2, 5) if mult * e <= vmax * (1 + 1e-9))
                L = v * flux_scale
                legend.polys.append((_arrows((b.x0 + 3, y), (b.x0 + 3 + L, y), shaft), FLUX))
                legend.text.append((tx, y + 0.36 * f, f"{_fmt_value(v)} W"))
                flux_key = (v, L)
            else:
                legend.text.append((b.x0, y + 0.36 * f, "no flow"))
            rr = min(0.35 * f, 0.5 * sw)
            y = sample_row(rr + 0.5)
            legend.rings.append((np.array([[b.x0 + sw / 2, y]]), np.array([rr]),
                                 np.array([max(1.0, 0.12 * rr)]), ISOLATED))
            legend.text.append((tx, y + 0.36 * f, "isolated"))
    return draws, legend, chain_legend, flux_key, chain_scale, flux_scale, stamps


# ---------------------------------------------------------------------------------------------
# the public drawing functions

def _prepare(frames, size, cmap, T_range, chains, flux, box, colorbar, trim):
    frames = [frame_of(f) if not isinstance(f, dict) else f for f in frames]
    if not frames:
        raise RenderError("nothing to draw: no frames")
    colormap_lut(cmap)
    Wb, Hb = _box_of(frames[-1], box)
    lo, hi = _range_of(frames[-1], T_range)
    legend = tuple(k for k, on in (("chains", chains), ("flux", flux)) if on)
    lay = figure_layout((Wb, Hb), size, n=len(frames), T_range=(lo, hi), colorbar=colorbar,
                        legend=legend, trim=trim,
                        vertical="z" if frames[-1].get("view") else "y")
    return frames, lay


def render_figure(frames, size=(1280, 720), cmap: str = "inferno", T_range=None,
                  chains: bool = False, flux: bool = False, flux_cell: float | None = None,
                  isolated_fraction: float = 0.1, max_width: float = 6.0, labels=None,
                  box=None, colorbar: bool = True, trim: bool = False, chain_scale=None,
                  flux_scale=None) -> Picture:
    """Render one or several frames (a panel) as a raster figure; returns a :class:`Picture`.

    Args:
        frames: a list of frame dicts (x, r, T, time; contacts / wall_contacts for the
            overlays, walls for the piston position) or live Simulations.
        size: (width, height) px. cmap: matplotlib colormap name.
        T_range: (T_min, T_max) K of the colour bar; default: the last frame's ``T_range`` (the
            scene's cold and hot temperatures) or its own range.
        chains / flux: draw the stress-chain or heat-flow overlay (and its legend).
        flux_cell: average the flux over square cells of this size (m); None: per particle.
        max_width: chain width (px) at the top of the force scale (at most 0.8 diameters).
        labels: text above each plot (default: the time stamps).
        box: (W, H) m; default from the last frame (``box``, or the wall positions / extent).
        trim: shrink the image to its content. chain_scale: (N at 1 px, N at max_width);
            default the mean and largest force of the last frame. flux_scale: arrow px per W;
            default: the longest arrow three diameters (or one cell) long.
    """
    frames, lay = _prepare(frames, size, cmap, T_range, chains, flux, box, colorbar, trim)
    draws, legend, cl, fk, cs, fs, stamps = _overlays(
        frames, lay, chains, flux, flux_cell, isolated_fraction, max_width, chain_scale,
        flux_scale, labels, tuple(int(v) for v in colormap_lut(cmap)[0]))
    img = template(lay, cmap).copy()
    lut = colormap_lut(cmap)
    lo, hi = lay.T_range
    f = lay.font_px
    wall_t = max(2, round(0.15 * f))
    for k, fr in enumerate(frames):
        b = lay.plots[k]
        x = np.asarray(fr["x"], float)
        cpx = lay.px(x, k) - (b.x0, b.y0) if len(x) else np.zeros((0, 2))
        rgb, _ = rasterize(b.h, b.w, cpx, np.asarray(fr["r"], float) * lay.scale,
                           lut[lut_index(fr["T"], lo, hi)])
        walls = fr.get("walls")
        if walls is not None and float(walls[3]) < lay.box[1]:
            yp = int(round(b.h - float(walls[3]) * b.h / lay.box[1]))
            rgb[max(0, yp - wall_t // 2):max(0, yp - wall_t // 2 + wall_t)] = WALL
        dr = draws[k]
        _paint(rgb, dr, (b.x0, b.y0))
        img[b.y0 + 1:b.y1, b.x0 + 1:b.x1] = rgb[1:, 1:]   # inside the spines (at x0, x1, y0, y1)
        _text(img, dr.text, f)
    if lay.legend is not None:
        b = lay.legend
        m = 2 * lay.font_px
        x0, y0 = max(0, b.x0 - m), max(0, b.y0 - m)
        x1, y1 = min(img.shape[1], b.x1 + m), min(img.shape[0], b.y1 + m)
        sub = img[y0:y1, x0:x1].copy()
        _paint(sub, legend, (x0, y0))
        img[y0:y1, x0:x1] = sub
        _text(img, legend.text, f)
    return Picture(img, lay, cl, fk, cs, fs, stamps)


def _paint(rgb: np.ndarray, dr: _Drawing, origin) -> None:
    """Overlay shapes of a drawing into rgb (whose top-left pixel is at origin), by colour."""
    h, w = rgb.shape[:2]
    for (x0, y0, x1, y1), col in dr.rects:
        x0, y0 = int(round(x0 - origin[0])), int(round(y0 - origin[1]))
        x1, y1 = int(round(x1 - origin[0])), int(round(y1 - origin[1]))
        rgb[max(0, y0):max(0, y1), max(0, x0):max(0, x1)] = col
    layers: dict = {}

    def layer(col):
        if col not in layers:
            layers[col] = _Strokes(w, h, origin)
        return layers[col]

    for P, Q, wd, col in dr.lines:
        layer(col).lines(P, Q, wd)
    for polys, col in dr.polys:
        layer(col).polygons(polys)
    for C, R, wd, col in dr.rings:
        layer(col).rings(C, R, wd)
    for col, s in layers.items():
        s.composite(rgb, col)


def thermal_map(frame: dict, size=(1280, 720), cmap: str = "inferno", T_range=None,
                chains: bool = False, flux: bool = False, flux_cell: float | None = None,
                isolated_fraction: float = 0.1, max_width: float = 6.0, label: str | None = None,
                box=None, colorbar: bool = True, chain_scale=None,
                flux_scale=None) -> np.ndarray:
    """Render one frame as an (H, W, 3) uint8 image (see :func:`render_figure` for the
    arguments; label: the text above the map, default the time stamp)."""
    return render_figure([frame], size=size, cmap=cmap, T_range=T_range, chains=chains,
                         flux=flux, flux_cell=flux_cell, isolated_fraction=isolated_fraction,
                         max_width=max_width, labels=[label], box=box, colorbar=colorbar,
                         chain_scale=chain_scale, flux_scale=flux_scale).image


def panel(frames: list, size=(1920, 540), **kw) -> np.ndarray:
    """Several frames in one figure (Figure 3 style): a grid of plots sharing their axes, one
    colour bar. size is the largest image: the grid that draws the beds largest is chosen and
    the image trimmed to its content (no dead bands). Overlays share one scale and legend."""
    if not frames:
        raise RenderError("panel needs at least one frame")
    kw.setdefault("trim", True)
    if "label" in kw:
        kw["labels"] = [kw.pop("label")] * len(frames)
    return render_figure(list(frames), size=size, **kw).image


def write_figure(frames, path, size=(1280, 720), cmap: str = "inferno", T_range=None,
                 chains: bool = False, flux: bool = False, flux_cell: float | None = None,
                 isolated_fraction: float = 0.1, max_width: float = 6.0, labels=None,
                 box=None, colorbar: bool = True, trim: bool = False, chain_scale=None,
                 flux_scale=None, format: str | None = None) -> Picture:
    """Write one or several frames as a vector figure (SVG or PDF, from the path's suffix or
    format) with matplotlib: the same layout as :func:`render_figure`, disks as circles in mm,
    chains as lines, arrows as polygons. Returns the Picture (image None)."""
    path = Path(path)
    fmt = (format or path.suffix.lstrip(".")).lower()
    if fmt not in ("svg", "pdf"):
        raise RenderError(f"{path}: vector figures are .svg or .pdf")
    fig, pic = vector_figure(frames, size=size, cmap=cmap, T_range=T_range, chains=chains,
                             flux=flux, flux_cell=flux_cell,
                             isolated_fraction=isolated_fraction, max_width=max_width,
                             labels=labels, box=box, colorbar=colorbar, trim=trim,
                             chain_scale=chain_scale, flux_scale=flux_scale)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format=fmt)
    return pic


def vector_figure(frames, size=(1280, 720), cmap: str = "inferno", T_range=None,
                  chains: bool = False, flux: bool = False, flux_cell: float | None = None,
                  isolated_fraction: float = 0.1, max_width: float = 6.0, labels=None,
                  box=None, colorbar: bool = True, trim: bool = False, chain_scale=None,
                  flux_scale=None):
    """The matplotlib Figure that :func:`write_figure` saves, and its Picture (image None)."""
    import matplotlib
    from matplotlib.collections import EllipseCollection, LineCollection, PolyCollection
    from matplotlib.colors import Normalize

    if not isinstance(frames, (list, tuple)):
        frames = [frames]
    frames, lay = _prepare(frames, size, cmap, T_range, chains, flux, box, colorbar, trim)
    draws, legend, cl, fk, cs, fs, stamps = _overlays(
        frames, lay, chains, flux, flux_cell, isolated_fraction, max_width, chain_scale,
        flux_scale, labels, tuple(int(v) for v in colormap_lut(cmap)[0]))
    fig, axes, ov = _mpl_figure(lay, cmap)
    pt = 72.0 / DPI
    norm = Normalize(*lay.T_range)
    cm = matplotlib.colormaps[cmap]
    f = lay.font_px

    def to_mm(p, k):
        b = lay.plots[k]
        p = np.asarray(p, float).reshape(-1, 2)
        return np.stack([(p[:, 0] - b.x0) / b.w * lay.box[0] * 1e3,
                         (b.y1 - p[:, 1]) / b.h * lay.box[1] * 1e3], axis=1)

    def shapes(ax, dr, conv, transform):
        out_c = _rgb01(OUTLINE)
        for (x0, y0, x1, y1), col in dr.rects:
            (a, b_), (c, d) = conv(np.array([[x0, y0], [x1, y1]]))
            ax.add_patch(matplotlib.patches.Rectangle((min(a, c), min(b_, d)), abs(c - a),
                                                      abs(d - b_), facecolor=_rgb01(col),
                                                      edgecolor="none", transform=transform))
        for P, Q, wd, col in dr.lines:
            seg = np.stack([conv(P), conv(Q)], axis=1)
            for lw, c, alpha in ((np.asarray(wd) * pt + 2 * pt, out_c, OUTLINE_ALPHA),
                                 (np.asarray(wd) * pt, _rgb01(col), 1.0)):
                ax.add_collection(LineCollection(seg, linewidths=lw, colors=[c], alpha=alpha,
                                                 capstyle="butt", transform=transform))
        for polys, col in dr.polys:
            pp = conv(polys.reshape(-1, 2)).reshape(polys.shape)
            ax.add_collection(PolyCollection(pp, facecolors=out_c, edgecolors=out_c,
                                             linewidths=2 * pt, alpha=OUTLINE_ALPHA,
                                             transform=transform))
            ax.add_collection(PolyCollection(pp, facecolors=_rgb01(col), edgecolors="none",
                                             transform=transform))
        for C, R, wd, col in dr.rings:
            cc = conv(C)
            rr = np.abs(conv(C + np.stack([R, np.zeros(len(R))], axis=1))[:, 0] - cc[:, 0])
            for lw, ec, alpha in ((np.asarray(wd) + 2, out_c, OUTLINE_ALPHA),
                                  (np.asarray(wd), _rgb01(col), 1.0)):
                ax.add_collection(EllipseCollection(2 * rr, 2 * rr, np.zeros(len(rr)),
                                                    units="xy", offsets=cc,
                                                    offset_transform=transform,
                                                    facecolors="none", edgecolors=[ec],
                                                    linewidths=lw * pt, alpha=alpha))

    for k, (fr, ax) in enumerate(zip(frames, axes)):
        x = np.asarray(fr["x"], float) * 1e3
        r = np.asarray(fr["r"], float) * 1e3
        if len(x):
            disks = EllipseCollection(2 * r, 2 * r, np.zeros(len(r)), units="xy", offsets=x,
                                      offset_transform=ax.transData, cmap=cm, norm=norm,
                                      linewidths=0)
            disks.set_array(np.asarray(fr["T"], float))
            ax.add_collection(disks)
        walls = fr.get("walls")
        if walls is not None and float(walls[3]) < lay.box[1]:
            ax.axhline(float(walls[3]) * 1e3, color=_rgb01(WALL), lw=max(2, round(0.15 * f)) * pt)
        shapes(ax, draws[k], lambda p, k=k: to_mm(p, k), ax.transData)
        for xx, yy, s in draws[k].text:
            ov.text(xx, yy, s, fontsize=f * pt, color=_rgb01(INK), va="baseline", ha="left")
    shapes(ov, legend, lambda p: np.asarray(p, float).reshape(-1, 2), ov.transData)
    for xx, yy, s in legend.text:
        ov.text(xx, yy, s, fontsize=f * pt, color=_rgb01(INK), va="baseline", ha="left")
    return fig, Picture(None, lay, cl, fk, cs, fs, stamps)


def write_png(img: np.ndarray, path) -> Path:
    """Write an image array as PNG (Pillow; zlib level 3: three times faster than the default
    level for a few per cent more bytes on these flat-coloured figures)."""
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.ascontiguousarray(img)).save(path, format="PNG", compress_level=3)
    return path


def movie_writer(path, fps: int = 10):
    """An imageio writer for MP4 (ffmpeg plugin, libx264 preset veryfast) or GIF (pillow).
    Returns (writer, path, note): an .mp4 request falls back to .gif when the ffmpeg plugin is
    absent, and says so."""
    import imageio.v2 as iio2

    path = Path(path)
    note = ""
    if path.suffix.lower() in (".mp4", ".mkv", ".mov", ".avi"):
        try:
            import imageio_ffmpeg  # noqa: F401

            return iio2.get_writer(path, fps=fps, codec="libx264", quality=7,
                                   macro_block_size=8, ffmpeg_log_level="error",
                                   output_params=["-preset", "veryfast"]), path, note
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
               flux_cell: float | None = None, progress: bool = False,
               format: str = "png", view: str = "slice", at: float | None = None) -> dict:
    """Render saved frames of a run file to numbered images (PNG, SVG or PDF: format), one
    panel image, or a movie (raster only).

    A 3-D run is drawn in the vertical x-z plane (:func:`tpd_taichi.views.planar`): ``view`` =
    "slice" (the spheres cut by the plane y = at, default the middle of the box, drawn as their
    circles of intersection, with the chains and heat flow between cut spheres), "front" or
    "back" (orthographic views of a face of the bed, nearer spheres over farther ones).

    Existing files are not overwritten unless force (checked before anything is written).

    Returns: dict with ``files`` (paths written), ``note`` (e.g. the GIF fallback) and
    ``seconds_raster`` / ``seconds_encode`` (time spent drawing and writing).
    """
    import time

    from .io import frame_count, read_frame, run_context

    path = Path(path)
    if not path.is_file():
        raise RenderError(f"{path}: run file not found")
    if what not in WHAT:
        raise RenderError(f"--what {what!r}: expected one of {', '.join(WHAT)}")
    if format not in FORMATS:
        raise RenderError(f"--format {format!r}: expected one of {', '.join(FORMATS)}")
    if movie is not None and format != "png":
        raise RenderError(f"--format {format}: movies are raster; drop --format or --movie")
    colormap_lut(cmap)  # fail early on an unknown colormap
    try:
        ctx = run_context(path)
        idx = parse_frames(frames, frame_count(path))
    except (OSError, KeyError) as e:
        raise RenderError(f"{path}: cannot read the run file: {e}") from None
    except ValueError as e:
        raise RenderError(str(e)) from None
    from .views import VIEWS, planar

    dim = len(ctx["box"])
    if view not in VIEWS:
        raise RenderError(f"--view {view!r}: expected one of {', '.join(VIEWS)}")
    if dim == 2 and (view != "slice" or at is not None):
        raise RenderError("--view and --at choose the plane of a 3-D run; this run is 2-D")
    if dim == 3:
        D = ctx["box"][1]
        if at is not None and not 0.0 <= at <= D:
            raise RenderError(f"--at {at:g}: expected a plane y within the box depth 0..{D:.4g} m")
        ctx = dict(ctx, box=(ctx["box"][0], ctx["box"][2]))
        _read = read_frame

        def read_frame(p, k):  # noqa: F811 - the planar frame of a 3-D one
            return planar(_read(p, k), view, at)
    if what == "panel" and movie is not None:
        raise RenderError("--what panel makes one image; drop --movie")
    out_dir = Path(out_dir) if out_dir else path.parent / "frames"
    kw = dict(size=size, cmap=cmap, T_range=ctx["T_range"], box=ctx["box"],
              chains=what == "chains", flux=what == "flux", flux_cell=flux_cell)
    if movie is not None:
        targets = [Path(movie)]
    elif what == "panel":
        targets = [out_dir / f"panel_{idx[0]:05d}-{idx[-1]:05d}.{format}"]
    else:
        targets = [out_dir / f"{what}_{k:05d}.{format}" for k in idx]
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
        sel = [read_frame(path, k) for k in idx]
        if format == "png":
            img = panel(sel, size=size, cmap=cmap, T_range=ctx["T_range"], box=ctx["box"])
            t1 = time.perf_counter()
            written.append(write_png(img, targets[0]))
        else:
            t1 = time.perf_counter()
            write_figure(sel, targets[0], size=size, cmap=cmap, T_range=ctx["T_range"],
                         box=ctx["box"], trim=True)
            written.append(targets[0])
        t_r, t_e = t1 - t0, time.perf_counter() - t1
        if bar:
            bar.update(len(idx))
    else:
        writer = None
        if movie is not None:
            Path(movie).parent.mkdir(parents=True, exist_ok=True)
            writer, mpath, note = movie_writer(movie, fps)
        try:
            for n, k in enumerate(idx):
                t0 = time.perf_counter()
                fr = read_frame(path, k)
                if format != "png":
                    t1 = time.perf_counter()
                    write_figure([fr], targets[n], **kw)
                    written.append(targets[n])
                else:
                    img = thermal_map(fr, **kw)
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
