"""Contact conductance models: the heat conductance H (W/K) of one contact.

Heat flows through each contact as Q_ij = H_ij (T_j - T_i) (Vargas & McCarthy, AIChE J.
47(5):1052-1059, 2001, doi:10.1002/aic.690470511). Models are chosen by the scene keyword
``contact.conductance`` from :data:`REGISTRY`; each is a ``@ti.func`` of the contact radius a (m)
from the elastic Hertz force with the real modulus, and the pair conductivity k_h (W/(m K)).

* ``radius``: smooth elastic point contact, H = 2 k_h a (the paper's Eq. 2; Batchelor &
  O'Brien, Proc. R. Soc. A 355:313, 1977, doi:10.1098/rspa.1977.0100; LAMMPS ``heat radius``).
  Assumptions: conduction only through the solid and the contact spot (vacuum or a stagnant gas
  with k_s a / (k_f r) >> 1), lumped particles (Biot 2a/(pi r) << 1), quasi-steady contact
  (H dt / (rho c V) << 1). For dissimilar solids k_h = 2 k_1 k_2 / (k_1 + k_2).

A new model joins by adding a ``@ti.func`` ``conductance_<name>(a, k_h, fn)`` and an entry in
:data:`REGISTRY` (and the scene keyword choice).
"""


import taichi as ti


@ti.func
def conductance_radius(a, k_h, fn):
    """H = 2 k_h a (W/K) for contact radius a (m) and pair conductivity k_h (W/(m K))."""
    return 2.0 * k_h * a


REGISTRY = {"radius": conductance_radius}


def pair_conductivity(k1: float, k2: float) -> float:
    """k_h = 2 k1 k2 / (k1 + k2) (W/(m K)); 0 if either solid does not conduct."""
    return 0.0 if k1 + k2 == 0 else 2.0 * k1 * k2 / (k1 + k2)
