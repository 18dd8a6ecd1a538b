"""Profiles and the EMA slab fit against closed forms and synthetic data."""

import math

import numpy as np
import pytest

from tpd_taichi import analysis as A

H, ALPHA = 0.1, 1e-6


def test_series_and_image_forms_agree_and_limits():
    y = np.linspace(0, H, 21)
    t = 0.05 * H ** 2 / ALPHA
    assert A.slab_theta(y, t * (1 - 1e-12), ALPHA, H) == pytest.approx(
        A.slab_theta(y, t * (1 + 1e-12), ALPHA, H), abs=1e-8)
    th = A.slab_theta(y, 0.3 * H ** 2 / ALPHA, ALPHA, H)
    assert th[0] == pytest.approx(0.0, abs=1e-12)                  # fixed bottom
    assert th[-1] == pytest.approx(th[-2], abs=2e-2)               # flat at the insulated top
    # Robin with a huge Biot number is the Dirichlet solution
    assert A.slab_theta(y, t, ALPHA, H, bi=1e9) == pytest.approx(
        A.slab_theta(y, t, ALPHA, H), abs=1e-7)
    lam = A.robin_eigenvalues(2.0, 5)
    assert np.allclose(lam * np.tan(lam), 2.0)


@pytest.mark.parametrize("robin", [False, True])
def test_fit_recovers_a_known_diffusivity(robin):
    rng = np.random.default_rng(7)
    y = np.linspace(0, H, 41)[1:]
    ts = np.array([0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.6]) * H ** 2 / ALPHA
    Y, T = np.meshgrid(y, ts)
    bi = 5.0 if robin else None
    th = A.slab_theta(Y, T, ALPHA, H, bi) + rng.normal(0, 5e-4, Y.shape)
    fit = A.fit_ema(Y, T, th, H, robin=robin, alpha0=3 * ALPHA, rho_c=4e6, phi=0.9)
    assert abs(fit.alpha / ALPHA - 1) < 1e-3
    assert fit.alpha_err < 1e-3 * ALPHA
    assert fit.residual_rms == pytest.approx(5e-4, rel=0.15)
    assert fit.k_eff == pytest.approx(fit.alpha * 0.9 * 4e6)
    if robin:
        assert fit.bi == pytest.approx(bi, rel=1e-2)


def test_robin_eigenvalues_beyond_the_bracket_at_huge_biot_numbers():
    # A Robin fit of a bed whose bottom is practically fixed can drift to Bi ~ 1e13 (it did on
    # a 100 x 50 bed at 0.25 kg heated 4e5 s): the roots of lambda tan(lambda) = Bi are then
    # within 1e-12 of (k + 1/2) pi, outside the bracket, and brentq raised. Closed form: the
    # fixed-bottom roots (k + 1/2) pi, approached as (k + 1/2) pi Bi / (1 + Bi).
    k = np.arange(6)
    for bi in (1e11, 1e13, 1e16):      # the bracketed root, then the large-Bi expansion
        lam = A.robin_eigenvalues(bi, 6)
        assert np.allclose(lam, (k + 0.5) * np.pi * bi / (1 + bi), rtol=1e-12, atol=0)
    y = np.linspace(0, H, 11)
    t = 0.05 * H ** 2 / ALPHA
    assert A.slab_theta(y, t, ALPHA, H, bi=1e15) == pytest.approx(
        A.slab_theta(y, t, ALPHA, H), abs=1e-9)


def test_dirichlet_fit_of_a_robin_bed_is_biased_low():
    y = np.linspace(0, H, 41)[1:]
    Y, T = np.meshgrid(y, np.array([0.05, 0.1, 0.2, 0.4]) * H ** 2 / ALPHA)
    th = A.slab_theta(Y, T, ALPHA, H, bi=5.0)
    assert A.fit_ema(Y, T, th, H).alpha < 0.8 * ALPHA


def test_profile_of_a_square_lattice():
    r = 1e-3
    nx, ny = 10, 6
    x = np.array([[r + 2 * r * i, r + 2 * r * j] for j in range(ny) for i in range(nx)])
    T = 320.0 - x[:, 1] * 1e3                 # hot at the bottom: 319, 317, ... 309 K
    pr = A.profile({"x": x, "r": np.full(len(x), r), "T": T}, bin_height=2 * r,
                   width=2 * r * nx)
    assert len(pr["y"]) == ny
    assert pr["count"].tolist() == [nx] * ny
    assert pr["T"] == pytest.approx(320.0 - (r + 2 * r * np.arange(ny)) * 1e3)
    assert pr["phi"] == pytest.approx(np.full(ny, math.pi / 4))    # square packing
    fr = A.front({"x": x, "r": np.full(len(x), r), "T": T}, T_front=314.0,
                 width=2 * r * nx)
    assert np.allclose(fr["height"], 5e-3) and fr["spread"] == pytest.approx(0.0)
