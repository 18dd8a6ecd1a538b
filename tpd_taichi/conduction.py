"""Contact conductance models: the heat conductance H (W/K) of one contact.

Heat flows through each contact as Q_ij = H_ij (T_j - T_i) (Vargas & McCarthy, AIChE J.
47(5):1052-1059, 2001, doi:10.1002/aic.690470511). The model is chosen by the scene keyword
``contact.conductance`` (the rows of :data:`tpd_taichi.models.CONDUCTANCE`); each is a ``@ti.func`` of the elastic normal force and
the contact geometry. The force is the one of the mechanics, but radii and widths are computed
with the *real* modulus, so modulus softening (``contact.softening``) does not change H for a
given force. A wall contact uses the same law with R_j = R_i (the wall counted as a body like
the particle, with the mixed conductivity k_h): a finite wall conductance, i.e. a Robin-type
boundary, not a Dirichlet one on the first row.

* ``radius``: smooth elastic point contact, H = 2 k_h a, a = (3 F R* / (4 E*))^(1/3) (the
  paper's Eq. 2; Batchelor & O'Brien, Proc. R. Soc. A 355:313, 1977, doi:10.1098/rspa.1977.0100;
  LAMMPS ``heat radius``). Assumptions: conduction only through the solid and the contact spot
  (vacuum or a stagnant gas with k_s a / (k_f r) >> 1), lumped particles (Biot 2a/(pi r) << 1),
  quasi-steady contact (H dt / (rho c V) << 1). Load exponent 1/3.
* ``line``: true line contact of parallel cylinders of length L, H = pi k_h L / (ln(4R_i/b) +
  ln(4R_j/b)) with the strip half-width b = sqrt(4 F' R* / (pi E*)), F' = F/L; for identical
  cylinders H = pi k L / (2 ln(4R/b)). Derived by a conformal map: a cylinder with two opposite
  isothermal strips of half-width b << R has resistance ~ (2 / (pi k L)) ln(4R/b) (see
  ../shared/physics.md sec. 3; contact half-width: Johnson, *Contact Mechanics*, 1985, Eq. 5.41).
  It already contains each cylinder's internal resistance, so the lumped Biot check does not
  apply to it. Nearly load-independent (exponent about 0.06).
* ``power``: H = C F^N (rough or plastic contacts; C in W/K/N^N, N dimensionless; e.g.
  Yovanovich's rough-contact correlations give N near 0.95, and the paper cites exponents up to
  1.4). An empirical fit: no geometry, no modulus.

For dissimilar solids k_h = 2 k_1 k_2 / (k_1 + k_2).
"""


import taichi as ti

from .contact import line_half_width
from .models import CONDUCTANCE

MODELS = tuple(CONDUCTANCE)


@ti.func
def conductance_radius(a, k_h):
    """H = 2 k_h a (W/K) for contact radius a (m) and pair conductivity k_h (W/(m K))."""
    return 2.0 * k_h * a


@ti.func
def conductance_line(k_h, length, fn, r_i, r_j, r_eff, e_real):
    """H = pi k_h L / (ln(4 R_i / b) + ln(4 R_j / b)) (W/K), b = sqrt(4 F R* / (pi E* L)) (m);
    fn (N), radii (m), E* real (Pa). The log sum is kept >= 1 (the law needs b << R)."""
    b = line_half_width(fn, r_eff, e_real, length)
    return ti.math.pi * k_h * length / ti.max(ti.log(16.0 * r_i * r_j / (b * b)), 1.0)


@ti.func
def conductance_power(fn, c, n):
    """H = C F^N (W/K) for the elastic normal force fn (N)."""
    return c * ti.pow(ti.max(fn, 0.0), n)


# The laws' entry points, with the family signature of tpd_taichi.models.CONDUCTANCE (a wall
# contact passes r_j = r_eff = r_i).
@ti.func
def h_radius(size, k_h, fe, r_i, r_j, r_eff, e_real, length, power_c, power_n):
    """:func:`conductance_radius` (W/K) of the contact radius size (m)."""
    return conductance_radius(size, k_h)


@ti.func
def h_line(size, k_h, fe, r_i, r_j, r_eff, e_real, length, power_c, power_n):
    """:func:`conductance_line` (W/K)."""
    return conductance_line(k_h, length, fe, r_i, r_j, r_eff, e_real)


@ti.func
def h_power(size, k_h, fe, r_i, r_j, r_eff, e_real, length, power_c, power_n):
    """:func:`conductance_power` (W/K) with the scene's power_C, power_N."""
    return conductance_power(fe, power_c, power_n)


@ti.func
def size_line(a_geo, scale, fe, r_eff, e_real, length):
    """The line law's contact size: the strip half-width b (m), :func:`line_half_width`."""
    return line_half_width(fe, r_eff, e_real, length)


def pair_conductivity(k1: float, k2: float) -> float:
    """k_h = 2 k1 k2 / (k1 + k2) (W/(m K)); 0 if either solid does not conduct."""
    return 0.0 if k1 + k2 == 0 else 2.0 * k1 * k2 / (k1 + k2)
