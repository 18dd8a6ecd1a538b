"""The Figure 4 (profiles and the EMA fit) and Figure 6 (k_eff against load) plots: round
ticks and legend labels, tick labels that do not overlap, the load in kg with N on top."""

import re

import numpy as np
import pytest

from tpd_taichi import analysis as A
from tpd_taichi import sweep as S
from tpd_taichi.scene import G_STANDARD


def _labels(fig, axis):
    """(text, window extent) of the tick labels matplotlib draws on an axis, majors and
    minors, inside the view."""
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    lo, hi = sorted(axis.get_view_interval())
    out = []
    for t in axis.get_majorticklabels() + axis.get_minorticklabels():
        x = t.get_position()[0 if axis.axis_name == "x" else 1]
        if t.get_visible() and t.get_text() and lo * (1 - 1e-9) <= x <= hi * (1 + 1e-9):
            out.append((t.get_text(), t.get_window_extent(r)))
    return out


def _no_overlap(items, along):
    boxes = sorted((b.x0, b.x1) if along == "x" else (b.y0, b.y1) for _, b in items)
    return all(a[1] <= b[0] + 0.5 for a, b in zip(boxes, boxes[1:]))


def _number(text):
    return float(text.replace("\u2212", "-"))


def test_number_labels_are_rounded():
    assert A.sci(3.0512e-8) == "3.05e-8" and A.sci(312.51) == "313" and A.sci(0.12345) == "0.123"
    assert A.plus_minus(0.3712, 0.0213) == "0.37 ± 0.02"
    assert A.plus_minus(0.3712, 0.013) == "0.371 ± 0.013"      # a leading 1 keeps two digits
    assert A.plus_minus(3.0512e-8, 2.1e-10) == "(3.05 ± 0.02)e-8"


@pytest.fixture(scope="module")
def fit_and_data():
    H, alpha = 0.04, 3.05e-8
    y = np.linspace(0, H, 15)[1:]
    ts = np.array([0.05, 0.1, 0.2, 0.4]) * H ** 2 / alpha
    Y, T = np.meshgrid(y, ts)
    th = A.slab_theta(Y, T, alpha, H, 5.0) + np.random.default_rng(0).normal(0, 1e-3, Y.shape)
    fit = A.fit_ema(Y, T, th, H, robin=True, rho_c=4e6, phi=0.85)
    prof = [dict(t=t, y=y, T=350.0 - 50.0 * th[k]) for k, t in enumerate(ts)]
    return fit, dict(T0=300.0, T_h=350.0, H=H, profiles=prof)


def test_profile_plot_has_round_ticks_and_legend(fit_and_data, tmp_path):
    fit, data = fit_and_data
    fig = A.profiles_figure(fit, data)
    ax = fig.axes[0]
    for axis in (ax.xaxis, ax.yaxis):
        items = _labels(fig, axis)
        vals = [_number(t) for t, _ in items]
        steps = np.diff(vals)
        assert len(vals) >= 3 and np.allclose(steps, steps[0])
        m = steps[0] / 10 ** np.floor(np.log10(steps[0]))
        assert np.isclose(m, [1, 2, 5]).any()                         # 1, 2 or 5 x 10^k
        assert _no_overlap(items, axis.axis_name)
    texts = [t.get_text() for t in ax.get_legend().get_texts()]
    fit_text = next(t for t in texts if "α" in t)
    assert re.search(r"α = \d\.\d{1,2}e-\d+ m²/s", fit_text)         # 3 significant digits
    assert f"α = {A.sci(fit.alpha)} m²/s" in fit_text and "Bi = " in fit_text
    times = [t for t in texts if t.startswith("t = ")]
    assert len(times) == len(data["profiles"])
    assert all(len(re.sub(r"\D", "", t.split()[2]).lstrip("0")) <= 3 for t in times)
    assert A.plot_profiles(fit, data, tmp_path / "p.png", svg=True) == [
        str(tmp_path / "p.png"), str(tmp_path / "p.svg")]


@pytest.mark.parametrize("kg", [[1, 2, 5, 10, 20, 40], [4, 6, 9, 14, 22]])
def test_slope_plot_in_kg_with_newtons_on_top(kg, tmp_path):
    kg = np.array(kg, float)
    F = kg * G_STANDARD
    k = 0.1 * F ** 0.37 * (1 + np.random.default_rng(1).normal(0, 0.01, len(F)))
    res = [dict(load_N=f, k_eff=kk, k_eff_err=0.01 * kk) for f, kk in zip(F, k)]
    sl = S.load_slope(F, k)
    fig = S.slope_figure(res, sl)
    ax = fig.axes[0]
    assert "(kg)" in ax.get_xlabel()
    pts = ax.lines[0].get_xdata()                      # the simulation points, in kg
    assert np.allclose(pts, kg)
    (top,) = ax.child_axes                             # the secondary axis: N
    assert "(N)" in top.get_xlabel()
    fig.canvas.draw()
    assert np.allclose(top.get_xlim(), np.array(ax.get_xlim()) * G_STANDARD)
    for axis, along in ((ax.xaxis, "x"), (ax.yaxis, "y"), (top.xaxis, "x")):
        items = _labels(fig, axis)
        assert len(items) >= 2 and _no_overlap(items, along)       # minor labels do not pile up
        assert all(float(A.sci(_number(t), 2)) == pytest.approx(_number(t)) for t, _ in items)
    texts = [t.get_text() for t in ax.get_legend().get_texts()]
    half = 0.5 * (sl["ci"][1] - sl["ci"][0])
    assert f"slope {A.plus_minus(sl['slope'], half)} (95 %)" in " ".join(texts)
    assert S.plot_slope(res, sl, tmp_path / "s.png") == [str(tmp_path / "s.png")]
