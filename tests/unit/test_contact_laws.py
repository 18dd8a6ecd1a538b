"""Contact laws against hand values: Hertz force, contact radius, E*, k_h, damping calibration."""

import math

import numpy as np
import pytest
import taichi as ti

from tpd_taichi import contact, conduction
from tpd_taichi.contact import contact_radius_hertz, normal_hertz

E, NU, K = 193e9, 0.29, 16.2
R = 1.5875e-3


def test_effective_modulus_identical_and_mixed():
    # identical solids: E* = E / (2 (1 - nu^2))
    assert contact.effective_modulus(E, NU, E, NU) == pytest.approx(E / (2 * (1 - NU ** 2)),
                                                                    rel=1e-14)
    # steel on aluminium (E2 = 70 GPa, nu2 = 0.33), by hand: 1/E* = 0.9159/193e9 + 0.8911/70e9
    e_mix = 1.0 / (0.9159 / 193e9 + 0.8911 / 70e9)
    assert contact.effective_modulus(E, NU, 70e9, 0.33) == pytest.approx(e_mix, rel=1e-12)
    # symmetric in the two solids
    assert contact.effective_modulus(70e9, 0.33, E, NU) == pytest.approx(e_mix, rel=1e-12)


def test_effective_radius_and_pair_conductivity():
    assert contact.effective_radius(R, R) == pytest.approx(R / 2, rel=1e-15)
    assert contact.effective_radius(1e-3, 2e-3) == pytest.approx(2e-3 / 3, rel=1e-15)
    assert contact.effective_radius(R, None) == R  # flat wall: R* = r
    assert conduction.pair_conductivity(K, K) == pytest.approx(K, rel=1e-15)
    assert conduction.pair_conductivity(16.2, 237.0) == pytest.approx(
        2 * 16.2 * 237.0 / 253.2, rel=1e-14)
    assert conduction.pair_conductivity(0.0, 0.0) == 0.0
    assert conduction.pair_conductivity(0.0, 10.0) == 0.0


def test_hertz_hand_values():
    """Two 304 SS cylinders r = 1.5875 mm at delta = 1 um (hand numbers, 4 digits)."""
    e_star = E / (2 * (1 - NU ** 2))          # 1.05358e11 Pa
    r_star = R / 2                            # 7.9375e-4 m
    delta = 1e-6
    F = 4 / 3 * e_star * math.sqrt(r_star) * delta ** 1.5
    assert e_star == pytest.approx(1.05358e11, rel=1e-4)
    assert F == pytest.approx(3.9578, rel=1e-4)   # N, by hand: 1.40477e11 * 0.028174 * 1e-9
    assert contact.hertz_force(delta, r_star, e_star) == pytest.approx(F, rel=1e-14)
    a = (3 * F * r_star / (4 * e_star)) ** (1 / 3)
    assert a == pytest.approx(math.sqrt(r_star * delta), rel=1e-12)  # a = sqrt(R* delta)
    assert a == pytest.approx(2.8174e-5, rel=1e-4)
    assert contact.hertz_force(-1e-6, r_star, e_star) == 0.0


@pytest.fixture(scope="module")
def ti_funcs():
    out = ti.field(ti.f64, 3)

    @ti.kernel
    def run(delta: ti.f64, r_eff: ti.f64, e_eff: ti.f64):
        f = normal_hertz(delta, r_eff, e_eff)
        out[0] = f
        out[1] = contact_radius_hertz(f, r_eff, e_eff)
        out[2] = contact_radius_hertz(-1.0, r_eff, e_eff)

    def call(*args):
        run(*args)
        return out.to_numpy()

    return call


@pytest.mark.parametrize("delta", [1e-9, 1e-7, 1e-6, 3e-5])
@pytest.mark.parametrize("r_eff,e_eff", [(R / 2, E / (2 * (1 - NU ** 2))),
                                         (R, 1.0 / (0.9159 / 193e9 + 0.8911 / 70e9)),
                                         (0.6e-3, 5e9)])
def test_ti_funcs_match_closed_form(ti_funcs, delta, r_eff, e_eff):
    f, a, a_neg = ti_funcs(delta, r_eff, e_eff)
    assert f == pytest.approx(4 / 3 * e_eff * math.sqrt(r_eff) * delta ** 1.5, rel=1e-13)
    assert a == pytest.approx(math.sqrt(r_eff * delta), rel=1e-12)
    assert a_neg == 0.0  # a negative (tensile) force gives no contact radius


def _bounce(c, h=1e-4):
    """Exit speed of s'' = -s^1.5 - c s^0.25 s' (total force >= 0), s(0)=0, s'(0)=1.

    Independent reference: scipy-free adaptive-free RK4 with a fine step, written here."""
    s, u = 0.0, 1.0

    def acc(s, u):
        sp = max(s, 0.0)
        return min(-(sp ** 1.5) - c * sp ** 0.25 * u, 0.0)

    while True:
        k1s, k1u = u, acc(s, u)
        k2s, k2u = u + 0.5 * h * k1u, acc(s + 0.5 * h * k1s, u + 0.5 * h * k1u)
        k3s, k3u = u + 0.5 * h * k2u, acc(s + 0.5 * h * k2s, u + 0.5 * h * k2u)
        k4s, k4u = u + h * k3u, acc(s + h * k3s, u + h * k3u)
        s_new = s + h / 6 * (k1s + 2 * k2s + 2 * k3s + k4s)
        u_new = u + h / 6 * (k1u + 2 * k2u + 2 * k3u + k4u)
        if s_new <= 0.0 and u_new < 0:
            return -(u + s / (s - s_new) * (u_new - u))
        if s_new <= 0.0 and u_new >= 0:  # fully damped at rest
            return 0.0
        s, u = s_new, u_new


@pytest.mark.parametrize("e", [0.3, 0.5, 0.9, 0.99])
def test_damping_coefficient_gives_restitution(e):
    c = contact.damping_coefficient(e)
    assert c > 0
    assert _bounce(c) == pytest.approx(e, abs=2e-4)


def test_damping_coefficient_limits():
    assert contact.damping_coefficient(1.0) == 0.0
    assert contact.damping_coefficient(0.9) < contact.damping_coefficient(0.5)
    for bad in (0.0, -0.1, 1.1):
        with pytest.raises(ValueError):
            contact.damping_coefficient(bad)


def test_hertz_elastic_bounce_duration_constant():
    """Closed form used by the bounce test: t_c = 2 s_max * (1/p) B(1/p, 1/2), p = 5/2,
    s_max = (5/4)^(2/5), in units (m/k)^(2/5) v0^(-1/5); check it against a direct ODE solve."""
    p = 2.5
    beta = math.gamma(1 / p) * math.gamma(0.5) / math.gamma(1 / p + 0.5)
    tc = 2 * (5 / 4) ** 0.4 * beta / p
    assert 2 * beta / p == pytest.approx(2.9432, abs=1e-4)  # t_c v0 / delta_max
    # direct integration of s'' = -s^1.5 from s = 0, s' = 1
    h, s, u, t = 1e-5, 0.0, 1.0, 0.0
    while True:
        u_half = u - 0.5 * h * max(s, 0) ** 1.5
        s += h * u_half
        u = u_half - 0.5 * h * max(s, 0) ** 1.5
        t += h
        if s <= 0:
            break
    assert t == pytest.approx(tc, rel=1e-4)
    assert tc == pytest.approx(3.2181, abs=2e-4)


def test_damping_coefficient_cache_file_gives_the_solved_value(tmp_path, monkeypatch):
    # the per-user cache returns exactly the solved float, survives a damaged file, and is
    # not used when switched off
    monkeypatch.setenv("TPD_CACHE_DIR", str(tmp_path))
    contact.damping_coefficient.cache_clear()
    c = contact.damping_coefficient(0.45)
    f = tmp_path / "damping_coefficient.json"
    assert f.exists() and c == contact._solve_damping(0.45)
    contact.damping_coefficient.cache_clear()
    assert contact.damping_coefficient(0.45) == c          # read back, bit for bit
    f.write_text('{"0.45": "not a number"')                 # damaged: solved again
    contact.damping_coefficient.cache_clear()
    assert contact.damping_coefficient(0.45) == c
    monkeypatch.setenv("TPD_CACHE_DIR", "off")
    f.unlink()
    contact.damping_coefficient.cache_clear()
    assert contact.damping_coefficient(0.45) == c and not f.exists()
    contact.damping_coefficient.cache_clear()
