"""The model registries: one table per model family, keyed by the scene word.

The design of LAMMPS GRANULAR (``gran_sub_mod_register.cpp``: one sub-model per family, chosen
by a keyword that is the input vocabulary): a row is everything the code knows about one model,
and every other place reads the row instead of testing the word.

* :data:`NORMAL` (``contact.normal``): the elastic force and stiffness, the dashpot, the contact
  radius, and the host-side calibration of the damping coefficient from the restitution.
* :data:`TANGENTIAL` (``contact.tangential``): whether contacts carry a tangential spring.
* :data:`CONDUCTANCE` (``contact.conductance``): the conductance, the contact size it needs,
  its scene parameters, and whether the lumped Biot check applies to it.
* :data:`HEAT_INTEGRATORS` (``[[stages]] integrator``): how a frozen heat stage runs it (stage
  runner, theta of the implicit schemes), whether it is monotone (which sets how far a
  temperature may leave the maximum-principle bounds) and whether a coupled stage uses it.

From the rows come the scene's choices, the validation of a law's parameters and dimension,
and the model tables of ``docs/scene-reference.md`` (:func:`reference_markdown`). A new law is
one ``@ti.func`` with its family's signature (below) and one row.

Kernel functions and host calibrations are named ``"module:function"`` inside the package and
resolved by :func:`resolve` when an engine is built, so that this module (read by the scene
validator, imported with the package) does not import Taichi. The engine resolves a row at
compile time (``ti.static``): nothing is dispatched per pair at run time.

Signatures of the kernel functions (SI units; every row of a family takes the same arguments,
whether it uses them or not):

* normal ``elastic(delta, a_geo, e_eff, k_geo, length) -> (F_e N, k_n N/m)``: overlap delta (m),
  a_geo = sqrt(R* delta) (m), the forces' E* (Pa), K = 4 (R_i + R_j) or 4 R_i for a wall (m),
  cylinder length L (m).
* normal ``dashpot(c, m_eff, e_eff, a_geo, k_n, v_n) -> F_d (N)``: damping coefficient c (-),
  m* (kg), v_n (m/s, > 0 when separating).
* normal ``radius(a_geo, scale, fe, r_eff, e_real, length) -> a (m)``: the contact radius
  with the real modulus; scale = (E*_model / E*_real)^(1/3).
* conductance ``size(a_geo, scale, fe, r_eff, e_real, length) -> (m)``: the contact size the
  law needs when it is not the normal law's contact radius (the line law's strip half-width).
* conductance ``conductance(size, k_h, fe, r_i, r_j, r_eff, e_real, length, power_c,
  power_n) -> H (W/K)``; a wall contact passes r_j = r_eff = r_i.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field

# allowed excursion beyond the maximum-principle bounds, as a fraction of the temperature span:
# round-off for a monotone scheme, an accuracy margin for a stable but non-monotone one
BOUND_TOL_MONOTONE, BOUND_TOL_OVERSHOOT = 1e-6, 0.05


@dataclass(frozen=True)
class Model:
    """What every row knows: its scene word, a one-line description for the scene reference,
    the dimensions it supports and, for the others, why it is refused (the error names it),
    and the scene keys of its table that it alone uses (name -> dict(doc, unit, bounds):
    numbers > 0, required with this model and refused with any other)."""

    word: str
    doc: str
    dims: tuple = (2, 3)
    refused: str = ""
    params: dict = field(default_factory=dict)


@dataclass(frozen=True)
class NormalLaw(Model):
    """A normal contact law: kernel functions elastic, dashpot, radius; host damping
    calibration ``damping(e) -> c`` for the pair restitution e; host inverse ``overlap(F,
    r_eff, e_eff, k_geo, length) -> delta`` (m), the overlap at which the elastic force is F
    (the piston servo's approach speed is set from it)."""

    elastic: str = ""
    dashpot: str = ""
    radius: str = ""
    damping: str = ""
    overlap: str = ""


@dataclass(frozen=True)
class TangentialLaw(Model):
    """A tangential law: ``springs`` = contacts carry a tangential spring (history per contact,
    the Mindlin kernel of the engine's pair and wall contacts) when any friction is > 0."""

    springs: bool = False


@dataclass(frozen=True)
class ConductanceLaw(Model):
    """A conductance law: kernel function conductance; size: the kernel function of the contact
    size it needs, or "" for the normal law's contact radius; lumped: the law assumes lumped
    particles, so the Biot check (Vargas & McCarthy Eq. 6) applies to it."""

    conductance: str = ""
    size: str = ""
    lumped: bool = True


@dataclass(frozen=True)
class HeatIntegrator(Model):
    """A heat integrator of frozen stages. runner: explicit (constant steps at or below the
    stability limit, which time.dt_heat may not exceed), adaptive (steps grow by dt_growth),
    exponential (exact in time at every output); theta: the implicit weight (adaptive implicit
    schemes; None otherwise); monotone: creates no new extremes at any step it takes, so a
    temperature beyond the maximum-principle bounds by more than round-off is an instability
    (otherwise overshoots are recorded and tolerated up to BOUND_TOL_OVERSHOOT of the span);
    coupled: the scheme a coupled heat stage uses (explicit at dt_mech)."""

    runner: str = "explicit"
    theta: float | None = None
    monotone: bool = True
    coupled: bool = False

    @property
    def bound_tolerance(self) -> float:
        """Allowed excursion beyond the maximum-principle bounds (fraction of the span)."""
        return BOUND_TOL_MONOTONE if self.monotone else BOUND_TOL_OVERSHOOT


_POINT = ("the line contact is the law of parallel cylinders (a 2-D monolayer); spheres touch "
          "at a point")


def _table(*rows) -> dict:
    return {r.word: r for r in rows}


NORMAL: dict[str, NormalLaw] = _table(
    NormalLaw("hertz", "the sphere law F = 4/3 E* sqrt(R*) delta^1.5 applied to the disks (as "
              "most 2-D DEM codes do) or to the spheres",
              elastic="contact:elastic_hertz", dashpot="contact:dashpot_hertz",
              radius="contact:radius_hertz", damping="contact:damping_coefficient",
              overlap="contact:hertz_overlap"),
    NormalLaw("line", "true line contact of parallel cylinders of length L (logarithmic "
              "force-approach, Johnson 1985), a linear-spring dashpot", dims=(2,),
              refused=_POINT, elastic="contact:elastic_line", dashpot="contact:dashpot_line",
              radius="contact:radius_line", damping="contact:linear_damping",
              overlap="contact:line_overlap"),
)

TANGENTIAL: dict[str, TangentialLaw] = _table(
    TangentialLaw("mindlin", "Mindlin no-slip spring with a Coulomb cap", springs=True),
    TangentialLaw("none", "frictionless", springs=False),
)

CONDUCTANCE: dict[str, ConductanceLaw] = _table(
    ConductanceLaw("radius", "2 k a (the paper's smooth elastic point contact)",
                   conductance="conduction:h_radius"),
    ConductanceLaw("line", "pi k L / (2 ln(4R/b)) for cylinders in line contact; it contains "
                   "each cylinder's internal resistance, so no Biot check", dims=(2,),
                   refused=_POINT, conductance="conduction:h_line",
                   size="conduction:size_line", lumped=False),
    ConductanceLaw("power", "power_C F^power_N (an empirical fit)",
                   params={"power_C": dict(doc="power conductance: H = power_C F^power_N",
                                           unit="W/K/N^power_N", gt=0),
                           "power_N": dict(doc="power conductance: load exponent", unit="-",
                                           gt=0, le=3)},
                   conductance="conduction:h_power"),
)

HEAT_INTEGRATORS: dict[str, HeatIntegrator] = _table(
    HeatIntegrator("euler", "explicit (the paper's; constant step <= its stability limit)",
                   runner="explicit", monotone=True, coupled=True),
    HeatIntegrator("rkl2", "stabilised explicit super-time-stepping (second order, stages "
                   "adapt to the step)", runner="adaptive", monotone=False),
    HeatIntegrator("implicit_euler", "implicit, solved by conjugate gradients (any step; "
                   "L-stable and monotone)", runner="adaptive", theta=1.0, monotone=True),
    HeatIntegrator("crank_nicolson", "implicit, solved by conjugate gradients (any step; "
                   "second order, not L-stable)", runner="adaptive", theta=0.5,
                   monotone=False),
    HeatIntegrator("exponential", "exact in time at every output (frames, switch-ons, the end, "
                   "dt_max points): shift-and-invert Krylov for the matrix exponential on one "
                   "sparse factorisation (Moret & Novati, BIT 44:595, 2004, "
                   "doi:10.1023/B:BITN.0000046805.27551.3b)", runner="exponential",
                   monotone=False),  # monotone up to the Krylov tolerance only
)

#: the registries of the [contact] table, by scene key
CONTACT_FAMILIES = {"normal": NORMAL, "tangential": TANGENTIAL, "conductance": CONDUCTANCE}


def resolve(ref: str):
    """The function a row names as ``"module:function"`` (a module of this package)."""
    mod, _, name = ref.partition(":")
    return getattr(importlib.import_module(f"{__package__}.{mod}"), name)


def kernel_func(table: dict, word: str, part: str):
    """The function of the row ``word`` of ``table`` for ``part`` (e.g. ``NORMAL, "hertz",
    "elastic"``): the engine calls it inside ``ti.static`` at compile time."""
    return resolve(getattr(table[word], part))


def choices_doc(lead: str, table: dict) -> str:
    """A scene key's documentation from its rows: ``lead: word = doc; ...``."""
    def one(r):
        only = f" (dimension = {r.dims[0]} only)" if len(r.dims) == 1 else ""
        return f"{r.word} = {r.doc}{only}"
    return f"{lead}: " + "; ".join(one(r) for r in table.values())


def dimension_error(key: str, table: dict, word, dim: int) -> str | None:
    """The error for choosing ``word`` (a row of ``table``, the scene key ``key``) in ``dim``
    dimensions, or None when the row supports it (or is not a row)."""
    row = table.get(word) if isinstance(word, str) else None
    if row is None or dim in row.dims:
        return None
    ok = " or ".join(repr(r.word) for r in table.values() if dim in r.dims)
    return f"got {word!r}: {row.refused}: expected {ok} for dimension = {dim}"


def param_errors(key: str, table: dict, word, given) -> list[tuple[str, str]]:
    """(parameter, message) for each parameter of a row of ``table`` that is missing with its
    own row chosen (``key`` = ``word``) or given with another; ``given``: the keys present."""
    owners: dict[str, list[str]] = {}
    for r in table.values():
        for p in r.params:
            owners.setdefault(p, []).append(r.word)
    out = []
    for p, words in owners.items():
        if word in words and p not in given:
            out.append((p, f"missing; expected a number > 0 for {key} = {word!r}"))
        elif word not in words and p in given:
            out.append((p, "only used with " + " or ".join(f"{key} = {w!r}" for w in words)))
    return out


def reference_markdown() -> str:
    """The model tables of the scene reference: every row of every family."""
    def params(r):
        return ", ".join(f"`{p}`" for p in r.params) or "-"

    lines = ["## Models", "",
             "Every choice of `contact.normal`, `contact.tangential`, `contact.conductance` and "
             "`[[stages]] integrator` is a row of a registry in `tpd_taichi/models.py`; these "
             "tables are generated from the rows.", ""]
    for key, table in CONTACT_FAMILIES.items():
        lines += [f"### contact.{key}", "", "| word | dimensions | parameters | Biot check | "
                  "meaning |" if key == "conductance" else
                  "| word | dimensions | parameters | meaning |",
                  "|---|---|---|---|---|" if key == "conductance" else "|---|---|---|---|"]
        for r in table.values():
            dims = ", ".join(map(str, r.dims))
            biot = (" yes |" if r.lumped else " no |") if key == "conductance" else ""
            lines.append(f"| `{r.word}` | {dims} | {params(r)} |{biot} {r.doc}. |")
        lines.append("")
    lines += ["### [[stages]] integrator", "",
              "| word | dimensions | runs as | monotone | meaning |", "|---|---|---|---|---|"]
    for r in HEAT_INTEGRATORS.values():
        how = r.runner + (f", theta = {r.theta:g}" if r.theta is not None else "") + \
            (", also coupled stages" if r.coupled else "")
        lines.append(f"| `{r.word}` | {', '.join(map(str, r.dims))} | {how} | "
                     f"{'yes' if r.monotone else 'no'} | {r.doc}. |")
    lines.append("")
    return "\n".join(lines) + "\n"
