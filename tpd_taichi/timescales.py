"""Time scales that bound the steps (host side, SI units).

* Rayleigh-wave time (mechanical step bound): dt_R = pi r sqrt(rho / G) / (0.1631 nu + 0.8766),
  G = E / (2 (1 + nu)) (Li, Xu & Thornton, Powder Technol. 160:219, 2005,
  doi:10.1016/j.powtec.2005.09.002). Explicit DEM uses a fraction (0.1-0.3) of it.
* Explicit heat stability: forward Euler on the contact network is stable and keeps the maximum
  principle for dt <= min_i C_i / sum_j H_ij (Gershgorin); its accuracy wants a fraction of it.
* Quasi-steady contact (Vargas & McCarthy 2001, Eq. 7): H dt / (rho c V) << 1 per contact.
* Biot number of the lumped particle (Eq. 6): Bi = H / (k_s pi r) = 2 a / (pi r) << 1.
"""

from __future__ import annotations

import math


def rayleigh_time(radius: float, density: float, youngs_modulus: float, poisson: float) -> float:
    """Rayleigh-wave time (s) of a particle of radius (m), density (kg/m^3), E (Pa), nu (-)."""
    g = youngs_modulus / (2.0 * (1.0 + poisson))
    return math.pi * radius * math.sqrt(density / g) / (0.1631 * poisson + 0.8766)
