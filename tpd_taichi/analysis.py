"""Width-averaged temperature profiles and the 1-D effective-medium (EMA) slab fit.

The paper compares its beds with a homogeneous slab of one effective diffusivity (Vargas &
McCarthy, AIChE J. 47(5):1052, 2001, doi:10.1002/aic.690470511, Fig. 4): a slab 0 <= y <= H,
initially at T0, its bottom stepped to T_h at t = 0, its top insulated. With
theta = (T - T_h) / (T0 - T_h) and xi = 1 - y/H (Carslaw & Jaeger, *Conduction of Heat in
Solids*, 1959, sect. 3.3 and 3.10):

* fixed bottom temperature (Dirichlet):
  theta = sum_n 4 / ((2n+1) pi) sin(lambda_n y/H) exp(-lambda_n^2 alpha t / H^2),
  lambda_n = (2n+1) pi / 2; for alpha t / H^2 < 0.05 the image (erfc) series is used instead;
* finite wall conductance (Robin, lambda tan lambda = Bi):
  theta = sum_n 4 sin(lambda_n) / (2 lambda_n + sin 2 lambda_n) cos(lambda_n xi)
  exp(-lambda_n^2 alpha t / H^2).

A Dirichlet fit to a bed heated through a finite wall conductance biases alpha low (physics
notes, section 5): fit (alpha, Bi) together (``robin=True``). k_eff = alpha phi rho c with phi the
measured solid (area) fraction of the bed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def _segment_below(h, yc, r):
    """Area (m^2) of the disks (centre yc, radius r) below the line y = h."""
    d = np.clip((h - yc) / r, -1.0, 1.0)
    return r * r * (np.pi - np.arccos(d) + d * np.sqrt(1.0 - d * d))


def _cap_below(h, zc, r):
    """Volume (m^3) of the spheres (centre height zc, radius r) below the plane z = h: the cap
    of height c = r + (h - zc) clipped to [0, 2r] has pi c^2 (3 r - c) / 3 (physics notes,
    sec. 9)."""
    c = np.clip(h - zc + r, 0.0, 2.0 * r)
    return np.pi * c * c * (3.0 * r - c) / 3.0


def cross_section(box, dim: int) -> float:
    """The horizontal measure a profile averages over: the width W (m) of a 2-D box
    (W, H), the area W D (m^2) of a 3-D box (W, D, H)."""
    return float(box[0]) if dim == 2 else float(box[0]) * float(box[1])


def profile(frame: dict, bin_height: float | None = None, width: float | None = None,
            height: float | None = None) -> dict:
    """Horizontally averaged temperature against height (the vertical is the last axis: y in
    2-D, z in 3-D).

    Args:
        frame: x (N, dim) m, r (N,) m, T (N,) K (a run-file frame or
            :func:`~tpd_taichi.render.frame_of`); optionally ``box``.
        bin_height: bin size (m); default one mean particle diameter.
        width: the cross-section for the solid fraction: the box width (m) in 2-D, its area
            W D (m^2) in 3-D (:func:`cross_section`); default from the frame's box, else the
            particles' extent.
        height: top of the binned region (m); default the top of the highest particle.

    Returns: dict with ``y`` (bin centres, m), ``T`` (mean of the particle centres in each
    bin, K; NaN for empty bins), ``count``, ``phi`` (solid fraction per bin: exact disk
    segment areas in 2-D, exact sphere cap volumes in 3-D), ``edges``.
    """
    x, r, T = np.asarray(frame["x"]), np.asarray(frame["r"]), np.asarray(frame["T"])
    dim = x.shape[1]
    z = x[:, -1]
    dy = bin_height or 2.0 * float(r.mean())
    top = height if height is not None else float((z + r).max())
    W = width
    if not W:
        box = frame.get("box") or tuple(float((x[:, a] + r).max()) for a in range(dim))
        W = cross_section(box, dim)
    edges = np.arange(0.0, top + dy * 1e-9, dy)
    if edges[-1] < top - 1e-12:
        edges = np.append(edges, top)
    k = np.clip(np.digitize(z, edges) - 1, 0, len(edges) - 2)
    nb = len(edges) - 1
    cnt = np.bincount(k, minlength=nb)
    s = np.bincount(k, weights=T, minlength=nb)
    with np.errstate(invalid="ignore", divide="ignore"):
        Tm = np.where(cnt > 0, s / np.maximum(cnt, 1), np.nan)
    below = _segment_below if dim == 2 else _cap_below
    solid = below(edges[None, 1:], z[:, None], r[:, None]) - \
        below(edges[None, :-1], z[:, None], r[:, None])
    phi = solid.sum(axis=0) / (W * np.diff(edges))
    return dict(y=0.5 * (edges[1:] + edges[:-1]), T=Tm, count=cnt, phi=phi, edges=edges)


def front(frame: dict, T_front: float, columns: int | None = None,
          width: float | None = None) -> dict:
    """Lateral profile of the thermal front: in each vertical column, the height of the
    highest particle at or above T_front (heating from below). Returns x (column centres),
    height (m, NaN where no particle reached T_front), and the spread (std) of the heights."""
    x, r, T = np.asarray(frame["x"]), np.asarray(frame["r"]), np.asarray(frame["T"])
    W = width or (frame.get("box") or (float((x[:, 0] + r).max()),))[0]
    nc = columns or max(int(W / (2.0 * r.mean())), 1)
    col = np.clip((x[:, 0] / W * nc).astype(int), 0, nc - 1)
    h = np.full(nc, np.nan)
    hot = T >= T_front
    for c in range(nc):
        m = hot & (col == c)
        if m.any():
            h[c] = x[m, 1].max()
    xc = (np.arange(nc) + 0.5) * W / nc
    ok = np.isfinite(h)
    return dict(x=xc, height=h, spread=float(np.std(h[ok])) if ok.any() else math.nan,
                mean=float(np.mean(h[ok])) if ok.any() else math.nan)


def robin_eigenvalues(bi: float, n: int) -> np.ndarray:
    """First n roots of lambda tan(lambda) = Bi (one in each (k pi, k pi + pi/2))."""
    from scipy.optimize import brentq

    out = np.empty(n)
    for k in range(n):
        lo, hi = k * math.pi + 1e-12, k * math.pi + math.pi / 2 - 1e-12

        def f(lam):
            return lam * math.sin(lam) - bi * math.cos(lam)

        if f(lo) * f(hi) > 0.0:
            # Bi so large (above about 1e12, e.g. a Robin fit drifting to a fixed bottom) that
            # the root lies within 1e-12 of (k + 1/2) pi, outside the bracket: use its large-Bi
            # expansion lambda = (k + 1/2) pi Bi / (1 + Bi) (error O(Bi^-2))
            out[k] = (k + 0.5) * math.pi * bi / (1.0 + bi)
        else:
            out[k] = brentq(f, lo, hi)
    return out


def slab_theta(y, t, alpha: float, H: float, bi: float | None = None, terms: int = 200):
    """theta(y, t) of the slab (see the module docstring); y (m) and t (s) broadcast.

    bi None: fixed bottom temperature; a number: Robin bottom with lambda tan lambda = bi.
    """
    y, t = np.broadcast_arrays(np.asarray(y, float), np.asarray(t, float))
    tau = alpha * np.maximum(t, 0.0) / H ** 2
    out = np.empty(y.shape)
    if bi is None:
        short = tau < 0.05
        if short.any():  # images of the semi-infinite solution, insulated top at y = H
            from scipy.special import erfc

            s = 2.0 * np.sqrt(alpha * np.maximum(t[short], 1e-300))
            th = np.ones(s.shape)
            for k in range(4):
                sign = (-1) ** k
                th -= sign * (erfc((2 * k * H + y[short]) / s) +
                              erfc((2 * (k + 1) * H - y[short]) / s))
            out[short] = np.where(t[short] > 0, th, 1.0)
        lng = ~short
        if lng.any():
            n = np.arange(terms)
            lam = (2 * n + 1) * np.pi / 2
            c = 4.0 / ((2 * n + 1) * np.pi)
            out[lng] = (c * np.sin(np.outer(y[lng] / H, lam)) *
                        np.exp(-np.outer(tau[lng], lam ** 2))).sum(axis=1)
        return out
    lam = robin_eigenvalues(bi, terms)
    c = 4.0 * np.sin(lam) / (2 * lam + np.sin(2 * lam))
    xi = 1.0 - y / H
    return (c * np.cos(np.outer(xi.ravel(), lam)) *
            np.exp(-np.outer(tau.ravel(), lam ** 2))).sum(axis=1).reshape(y.shape)


@dataclass
class EmaFit:
    """Result of :func:`fit_ema`: alpha (m^2/s) with its standard error, Bi (Robin fits),
    k_eff = alpha phi rho c (W/(m K)) and the residuals (theta units)."""

    alpha: float
    alpha_err: float
    bi: float | None
    bi_err: float | None
    k_eff: float | None
    k_eff_err: float | None
    residual_rms: float
    residuals: np.ndarray
    H: float
    phi: float | None

    def summary(self) -> str:
        s = f"alpha = {self.alpha:.5g} +- {self.alpha_err:.2g} m^2/s"
        if self.bi is not None:
            s += f", Bi_w = {self.bi:.4g} +- {self.bi_err:.2g}"
        if self.k_eff is not None:
            s += f", k_eff = {self.k_eff:.5g} +- {self.k_eff_err:.2g} W/(m K) (phi = {self.phi:.4f})"
        return s + f", residual rms = {self.residual_rms:.3g} (theta)"


def fit_ema(y, t, theta, H: float, robin: bool = False, alpha0: float | None = None,
            bi0: float = 10.0, rho_c: float | None = None, phi: float | None = None) -> EmaFit:
    """Least-squares fit of the slab solution to theta(y_k, t_k) (flattened samples).

    Args: y (m), t (s, since the step), theta (-): equal-length arrays (NaNs are dropped).
    H: slab height (m). robin: fit (alpha, Bi) instead of alpha alone. alpha0: start value
    (default from the mean penetration). rho_c: solid rho c (J/(m^3 K)) and phi: solid fraction,
    for k_eff = alpha phi rho c.
    """
    from scipy.optimize import least_squares

    y, t, th = (np.asarray(a, float).ravel() for a in (y, t, theta))
    ok = np.isfinite(th) & (t > 0)
    y, t, th = y[ok], t[ok], th[ok]
    if len(th) < 3:
        raise ValueError("fit_ema needs at least 3 finite samples at t > 0")
    if alpha0 is None:
        alpha0 = H ** 2 / (4.0 * float(np.median(t)))
    la0 = math.log(alpha0)

    def resid(p):
        a = math.exp(p[0])
        bi = math.exp(p[1]) if robin else None
        return slab_theta(y, t, a, H, bi) - th

    p0 = [la0, math.log(bi0)] if robin else [la0]
    res = least_squares(resid, p0, x_scale="jac", xtol=1e-14, ftol=1e-14, gtol=1e-14)
    r = res.fun
    dof = max(len(r) - len(p0), 1)
    s2 = float(r @ r) / dof
    try:
        cov = np.linalg.inv(res.jac.T @ res.jac) * s2
        err = np.sqrt(np.diag(cov))
    except np.linalg.LinAlgError:
        err = np.full(len(p0), np.nan)
    alpha = math.exp(res.x[0])
    a_err = alpha * err[0]  # d alpha = alpha d ln alpha
    bi = math.exp(res.x[1]) if robin else None
    bi_err = bi * err[1] if robin else None
    k = k_err = None
    if rho_c is not None and phi is not None:
        k = alpha * phi * rho_c
        k_err = a_err * phi * rho_c
    return EmaFit(alpha, a_err, bi, bi_err, k, k_err, math.sqrt(float(r @ r) / len(r)), r, H,
                  phi)


def fit_frames(frames, width: float, T0: float, T_h: float, rho_c: float, t0: float = 0.0,
               robin: bool = False, bin_height: float | None = None):
    """Fit the EMA slab to frames (dicts with x (N, dim) m, r (N,) m, T (N,) K and heat_time
    s); width is the cross-section (:func:`cross_section`: W in m in 2-D, W D in m^2 in 3-D).

    t0 is the bottom wall's switch-on on the heat clock (frames at or before it are skipped);
    theta uses the initial temperature T0 and the wall temperature T_h (K); H is the bed height
    (top of the highest particle) and phi its solid fraction; rho_c in J/(m^3 K). Returns
    (EmaFit, data) with data holding the per-frame profiles used.
    """
    ys, ts, ths, profs = [], [], [], []
    H = phi = None
    for fr in frames:
        t = float(fr.get("heat_time", 0.0)) - t0
        if t <= 0:
            continue
        pr = profile(fr, bin_height, width=width)
        if H is None:
            H = float(pr["edges"][-1])
            r = np.asarray(fr["r"])
            solid = np.pi * np.sum(r ** 2) if np.asarray(fr["x"]).shape[1] == 2 else \
                4.0 / 3.0 * np.pi * np.sum(r ** 3)
            phi = float(solid / (width * H))
        ok = pr["count"] > 0
        ys.append(pr["y"][ok])
        ts.append(np.full(ok.sum(), t))
        ths.append((pr["T"][ok] - T_h) / (T0 - T_h))
        profs.append(dict(t=t, **pr))
    if not profs:
        raise ValueError("no heated frames to fit")
    fit = fit_ema(np.concatenate(ys), np.concatenate(ts), np.concatenate(ths), H, robin=robin,
                  rho_c=rho_c, phi=phi)
    return fit, dict(profiles=profs, T0=T0, T_h=T_h, H=H, phi=phi)


def fit_run(path, frames: str = "1:", robin: bool = False, bin_height: float | None = None):
    """Fit the EMA slab to the heat-stage frames of a run file (see :func:`fit_frames`)."""
    from .io import frame_count, read_frame, run_context
    from .render import parse_frames

    ctx = run_context(path)
    sc = ctx["scene"]
    bottom = sc.get("walls", {}).get("bottom", {})
    if bottom.get("thermal") != "fixed":
        raise ValueError(f"{path}: the bottom wall is not a fixed-temperature wall; nothing "
                         "to fit")
    mat = sc["materials"][sc["particles"]["material"]]
    sel = [read_frame(path, k) for k in parse_frames(frames, frame_count(path))]
    try:
        dim = int(sc.get("dimension", 2))
        return fit_frames([f for f in sel if f.get("stage") is not None],
                          cross_section(ctx["box"], dim),
                          float(sc["particles"].get("initial_temperature", 300.0)),
                          float(bottom["temperature"]),
                          float(mat["density"]) * float(mat["heat_capacity"]),
                          t0=float(bottom.get("on_at", 0.0)), robin=robin,
                          bin_height=bin_height)
    except ValueError as e:
        if str(e) != "no heated frames to fit":   # a failure of the fit itself: say so
            raise ValueError(f"{path}: the EMA fit failed: {e}") from e
        raise ValueError(f"{path}: no heated frames in the selection {frames!r}") from None


def record_frames(sim) -> list:
    """Collect the frames of a live Simulation as it runs (for :func:`fit_simulation`)."""
    out: list = []
    sim.on_frame(lambda s, fr: out.append({"x": fr["x"].copy(), "T": fr["T"].copy(),
                                           "r": s.bed.r, "heat_time": fr["heat_time"]}))
    return out


def fit_simulation(sim, frames: list, robin: bool = False, bin_height: float | None = None):
    """Fit the EMA slab to frames recorded from a live Simulation::

        rec = record_frames(sim); sim.run(); fit, data = fit_simulation(sim, rec)
    """
    sc = sim.scene
    bottom = sc.walls["bottom"]
    if bottom.thermal != "fixed":
        raise ValueError("the bottom wall is not a fixed-temperature wall; nothing to fit")
    mat = sc.materials[sc.particles.material]
    return fit_frames(frames, cross_section(sim.bed.extent, sim.dim),
                      sc.particles.initial_temperature,
                      bottom.temperature, mat.density * mat.heat_capacity, t0=bottom.on_at,
                      robin=robin, bin_height=bin_height)


def sci(x: float, sig: int = 3) -> str:
    """A number for a label: sig significant digits, plain between 1e-3 and 1e4, otherwise
    mantissa and a short exponent (3.05e-8, not 3.0500e-08)."""
    x = float(x)
    if x == 0 or not math.isfinite(x):
        return f"{x:g}"
    if 1e-3 <= abs(x) < 1e4:
        return f"{float(f'{x:.{sig}g}'):g}"
    m, e = f"{x:.{sig - 1}e}".split("e")
    return f"{m}e{int(e)}"


def plus_minus(x: float, err: float) -> str:
    """x +- err rounded together: err to one significant digit (two when it starts with 1),
    x to the same decimal place: ``0.37 ± 0.02``."""
    x, err = float(x), float(err)
    if not (math.isfinite(err) and err > 0):
        return sci(x)
    e = math.floor(math.log10(err))
    if round(err / 10 ** e) < 2:
        e -= 1
    dec = max(0, -e)
    if abs(x) >= 1e4 or abs(x) < 1e-3:
        p = math.floor(math.log10(abs(x))) if x else e
        return f"({x / 10 ** p:.{max(0, p - e)}f} ± {err / 10 ** p:.{max(0, p - e)}f})e{p}"
    return f"{round(x, dec):.{dec}f} ± {round(err, dec):.{dec}f}"


def fit_label(fit: EmaFit) -> str:
    """Legend text of an EMA fit: alpha (and Bi, k_eff) rounded."""
    s = f"EMA slab fit: α = {sci(fit.alpha)} m²/s"
    if fit.bi is not None:
        s += f", Bi = {sci(fit.bi, 2)}"
    if fit.k_eff is not None:
        s += f"\nk_eff = {sci(fit.k_eff)} W/(m K)"
    return s


def nice_axis(axis, nbins: int = 6) -> None:
    """Round ticks (1, 2 or 5 times a power of ten) on a linear matplotlib axis."""
    from matplotlib.ticker import MaxNLocator

    axis.set_major_locator(MaxNLocator(nbins=nbins, steps=[1, 2, 5, 10]))


def log_axis(axis) -> None:
    """Log axis with labels at 1, 2 and 5 times each power of ten, in plain numbers ("20",
    "0.5"), and unlabelled minor ticks (matplotlib labels minor ticks of a short log axis,
    and they overlap)."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    axis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    axis.set_major_formatter(FuncFormatter(lambda v, _: sci(v, 3)))
    axis.set_minor_locator(LogLocator(base=10, subs=np.arange(1, 10)))
    axis.set_minor_formatter(NullFormatter())


def profiles_figure(fit: EmaFit, data: dict):
    """The Figure 4 plot (see :func:`plot_profiles`) as a matplotlib Figure."""
    from matplotlib.lines import Line2D

    from .render import fmt_time

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.8), dpi=120)
    T0, Th, H = data["T0"], data["T_h"], data["H"]
    yy = np.linspace(0, H, 200)
    colors = plt.cm.viridis(np.linspace(0, 0.9, len(data["profiles"])))
    handles = []
    for pr, c in zip(data["profiles"], colors):
        ax.plot(pr["y"] * 1e3, pr["T"], "o", ms=3.5, color=c)
        th = slab_theta(yy, np.full_like(yy, pr["t"]), fit.alpha, H, fit.bi)
        ax.plot(yy * 1e3, Th + th * (T0 - Th), "-", color=c, lw=1)
        handles.append(Line2D([], [], color=c, marker="o", ms=3.5, lw=1,
                              label=f"t = {fmt_time(pr['t'])}"))
    handles.append(Line2D([], [], color="k", marker="o", ms=3.5, lw=0,
                          label="simulation (width average)"))
    handles.append(Line2D([], [], color="k", lw=1, label=fit_label(fit)))
    ax.set_xlim(0, H * 1e3)
    nice_axis(ax.xaxis)
    nice_axis(ax.yaxis)
    ax.set_xlabel("height above the heated wall y (mm)")
    ax.set_ylabel("width-averaged temperature (K)")
    ax.legend(handles=handles, fontsize=8, frameon=False)
    fig.tight_layout()
    return fig


def plot_profiles(fit: EmaFit, data: dict, path, svg: bool = False):
    """Figure 4 style: width-averaged T against height at several times, simulation as
    symbols, the fitted slab solution as lines (legend: the times, the fitted alpha, Bi and
    k_eff, rounded). Writes PNG (and SVG)."""
    return save_figure(profiles_figure(fit, data), path, svg)


def pyplot():
    """matplotlib.pyplot on the headless Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path, svg: bool = False) -> list[str]:
    """Write a figure as PNG (and SVG next to it on request), close it, return the paths."""
    fig.tight_layout()
    out = [str(path)]
    fig.savefig(path)
    if svg:
        out.append(str(path).rsplit(".", 1)[0] + ".svg")
        fig.savefig(out[-1])
    pyplot().close(fig)
    return out
