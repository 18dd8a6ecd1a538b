"""Scene files: TOML -> validated, frozen dataclasses.

A scene says what is simulated: materials (SI units), particles, the box and its four walls
(mechanical and thermal roles), the contact and conductance models, the time steps, an ordered
list of stages and the outputs. Validation reports every problem at once, each with the file,
the key path, the bad value and what was expected; unknown keys are rejected with the nearest
valid name. The schema below is also the scene reference (``docs/scene-reference.md`` is
generated from it by :func:`reference_markdown`).

All quantities are SI: m, kg, s, K, N, Pa, W/(m K), J/(kg K).
"""

from __future__ import annotations

import copy
import difflib
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import models

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

G_STANDARD = 9.80665  # m/s^2, converts a load in kg to N

WALL_NAMES = ("left", "right", "bottom", "top")            # a 2-D box
WALL_NAMES_3D = ("left", "right", "front", "back", "bottom", "top")


def wall_names(dim: int) -> tuple:
    """The walls of a box in dim dimensions, in engine order: low and high along each axis
    (x: left, right; y in 3-D: front, back; the vertical: bottom, top)."""
    return WALL_NAMES if dim == 2 else WALL_NAMES_3D

#: Material presets at room temperature (SI). density, youngs_modulus, poisson_ratio,
#: conductivity and heat_capacity are handbook values (sources in PRESET_SOURCES, printed in
#: the scene reference); friction and restitution are TYPICAL values for dry contacts of the
#: material on itself as used in DEM work, not measured: set them from experiments when they
#: matter (restitution mostly sets how fast a bed settles; friction changes the packing).
#:
#: * ss304: AISI 304 stainless steel, annealed. ASM Handbook Vol. 1 (Properties and Selection:
#:   Irons, Steels), AK Steel 304/304L product data bulletin: rho 8000 kg/m^3, E 193 GPa,
#:   nu 0.29, k 16.2 W/(m K) (at 100 C), c 500 J/(kg K) (0-100 C). The paper's material
#:   (physics notes, section 6).
#: * ss316: AISI 316 stainless steel, annealed. Same sources (316/316L bulletin): rho 8000,
#:   E 193 GPa, nu 0.30, k 16.3 W/(m K) (at 100 C), c 500 J/(kg K).
#: * al6061_t6: aluminium alloy 6061-T6. ASM Handbook Vol. 2 (Nonferrous Alloys): rho 2700,
#:   E 68.9 GPa, nu 0.33, k 167 W/(m K), c 896 J/(kg K).
#: * copper: C11000 (electrolytic tough pitch) copper, annealed. Copper Development
#:   Association data sheet / ASM Handbook Vol. 2: rho 8890, E 117 GPa, nu 0.34,
#:   k 391 W/(m K), c 385 J/(kg K).
#: * soda_lime_glass: soda-lime (plate) glass. Incropera & DeWitt, Fundamentals of Heat and Mass
#:   Transfer, Table A.3 (300 K): rho 2500, k 1.4 W/(m K), c 750 J/(kg K); E 72 GPa, nu 0.22
#:   (ASM Engineered Materials Handbook Vol. 4, Ceramics and Glasses).
#: * alumina: dense sintered alpha-alumina (> 99.5 % Al2O3). Munro, J. Am. Ceram. Soc.
#:   80(8):1919, 1997 (evaluated values at 20 C): rho 3984, E 416 GPa, nu 0.231,
#:   k 33 W/(m K), c 755 J/(kg K).
PRESETS: dict[str, dict[str, float]] = {
    "ss304": dict(density=8000.0, youngs_modulus=193e9, poisson_ratio=0.29, friction=0.3,
                  restitution=0.6, conductivity=16.2, heat_capacity=500.0),
    "ss316": dict(density=8000.0, youngs_modulus=193e9, poisson_ratio=0.30, friction=0.3,
                  restitution=0.6, conductivity=16.3, heat_capacity=500.0),
    "al6061_t6": dict(density=2700.0, youngs_modulus=68.9e9, poisson_ratio=0.33, friction=0.4,
                      restitution=0.5, conductivity=167.0, heat_capacity=896.0),
    "copper": dict(density=8890.0, youngs_modulus=117e9, poisson_ratio=0.34, friction=0.4,
                   restitution=0.5, conductivity=391.0, heat_capacity=385.0),
    "soda_lime_glass": dict(density=2500.0, youngs_modulus=72e9, poisson_ratio=0.22,
                            friction=0.3, restitution=0.9, conductivity=1.4,
                            heat_capacity=750.0),
    "alumina": dict(density=3984.0, youngs_modulus=416e9, poisson_ratio=0.231, friction=0.3,
                    restitution=0.8, conductivity=33.0, heat_capacity=755.0),
}

#: What each preset is and where its handbook values come from (the scene reference prints it).
PRESET_SOURCES: dict[str, str] = {
    "ss304": "AISI 304 stainless steel, annealed; ASM Handbook Vol. 1, AK Steel 304/304L data "
             "bulletin (k at 100 C)",
    "ss316": "AISI 316 stainless steel, annealed; ASM Handbook Vol. 1, AK Steel 316/316L data "
             "bulletin (k at 100 C)",
    "al6061_t6": "aluminium 6061-T6; ASM Handbook Vol. 2",
    "copper": "C11000 copper, annealed; Copper Development Association data sheet, ASM "
              "Handbook Vol. 2",
    "soda_lime_glass": "soda-lime plate glass; Incropera & DeWitt Table A.3 (300 K) for rho, "
                       "k, c; ASM Engineered Materials Handbook Vol. 4 for E, nu",
    "alumina": "sintered alpha-alumina (> 99.5 %); Munro, J. Am. Ceram. Soc. 80:1919 (1997), "
               "20 C",
}


class SceneError(ValueError):
    """A scene that cannot be run. ``problems`` lists every message (file, key, value, expected)."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        super().__init__("invalid scene:\n  " + "\n  ".join(self.problems))


# --------------------------------------------------------------------------------------------
# Schema
# --------------------------------------------------------------------------------------------
_REQUIRED = object()


@dataclass(frozen=True)
class Key:
    """One scene key: its type, default, unit, allowed values and documentation."""

    kind: str  # "float", "int", "bool", "str", "float|auto", "path"
    doc: str
    default: Any = _REQUIRED
    unit: str = ""
    choices: tuple = ()
    gt: float | None = None  # value must be > gt
    ge: float | None = None  # value must be >= ge
    le: float | None = None  # value must be <= le


def _f(doc, default=_REQUIRED, unit="", **kw):
    return Key("float", doc, default, unit, **kw)


MATERIAL_KEYS = {
    "preset": Key("str", "start from a preset; the keys below override it", None,
                  choices=tuple(PRESETS)),
    "density": _f("solid density", _REQUIRED, "kg/m^3", gt=0),
    "youngs_modulus": _f("Young's modulus E", _REQUIRED, "Pa", gt=0),
    "poisson_ratio": _f("Poisson ratio nu", _REQUIRED, "-", ge=-0.99, le=0.5),
    "friction": _f("Coulomb friction coefficient mu (pair value: geometric mean)", 0.3, "-", ge=0),
    "restitution": _f("normal coefficient of restitution e (pair value: geometric mean)", 0.5,
                      "-", gt=0, le=1),
    "conductivity": _f("thermal conductivity k_s", _REQUIRED, "W/(m K)", ge=0),
    "heat_capacity": _f("specific heat capacity c", _REQUIRED, "J/(kg K)", gt=0),
}

PARTICLE_KEYS = {
    "material": Key("str", "name of a [materials] entry"),
    "length": _f("cylinder length L (dimension 2: mass rho pi r^2 L; required there); not used "
                 "in 3-D (spheres: mass rho 4/3 pi r^3)", None, "m", gt=0),
    "radius": _f("mean particle radius (ignored for generate.kind = 'file')", None, "m", gt=0),
    "radius_spread": _f("relative half-width of a uniform radius distribution: r in "
                        "radius*(1 +- spread)", 0.0, "-", ge=0, le=0.9),
    "initial_temperature": _f("initial temperature of every particle (a file's T column "
                              "overrides it)", 300.0, "K", gt=0),
}

GENERATE_KEYS = {
    "kind": Key("str", "how particles are placed: hex = a hexagonal lattice of disks (2-D); "
                "fcc / hcp = close-packed layers of spheres stacked ABC / ABAB (3-D); random = "
                "random sequential addition; file = read them", "hex",
                choices=("hex", "fcc", "hcp", "random", "file")),
    "nx": Key("int", "hex, fcc, hcp: particles per row (along x)", None, ge=1),
    "ny": Key("int", "hex: number of rows; fcc, hcp: rows per layer (along y)", None, ge=1),
    "nz": Key("int", "fcc, hcp: number of layers (along the vertical z)", None, ge=1),
    "layers": Key("str", "fcc: close = close-packed triangular layers stacked ABC (the box has "
                  "gaps at its sides, so the edges of the crystal can slide and flow); square = "
                  "the (100) planes horizontal: square layers of nx x ny and (nx-1) x (ny-1) "
                  "spheres in turn, each sphere in the hollow of four below, fitting a box of "
                  "nx x ny diameters exactly (stable from the start)", "close",
                  choices=("close", "square")),
    "spacing": _f("hex: centre spacing in units of the largest diameter", 1.01, "-", ge=1.0),
    "jitter": _f("hex: random position jitter, fraction of the free gap", 0.5, "-", ge=0, le=1),
    "count": Key("int", "random: number of particles", None, ge=1),
    "fill_height": _f("random: height of the region filled (default: the box height)", None,
                      "m", gt=0),
    "file": Key("path", "file: CSV (header x,y,r[,T]) or HDF5 (datasets x,y,r[,T] or a run "
                "file's last frame), relative to the scene file", None),
    "overlaps": Key("str", "file: initial overlaps between particles and with walls: refuse = "
                    "an error naming them; keep = the file is a compressed state (a restart, "
                    "e.g. a loaded bed) and overlaps up to contact.max_overlap of the radius "
                    "are kept; auto = keep for a tpd run file, refuse otherwise", "auto",
                    choices=("auto", "refuse", "keep")),
}

BOX_KEYS = {
    "width": _f("inner width (x from 0 to width); default: fits the lattice", None, "m", gt=0),
    "depth": _f("3-D only: inner depth (y from 0 to depth); default: fits the lattice", None, "m",
                gt=0),
    "height": _f("inner height along the vertical (y in 2-D, z in 3-D, from 0 to height); "
                 "default: fits the lattice with room above", None, "m", gt=0),
}

WALL_KEYS = {
    "mechanics": Key("str", "fixed wall, or a load-controlled piston (top wall only)", "fixed",
                     choices=("fixed", "piston")),
    "load_N": _f("piston: target force on the bed", None, "N", gt=0),
    "load_kg": _f("piston: target load as a mass (force = load_kg * 9.80665)", None, "kg", gt=0),
    "max_speed": _f("piston: largest servo speed; speed = max_speed * clip(force error / "
                    "target, -1, 1), also capped so that the piston travels at most a quarter "
                    "per step of the mean overlap of its contacts, or out of contact of the "
                    "overlap at which one contact would carry the whole load", 0.05, "m/s",
                    gt=0),
    "thermal": Key("str", "insulated (no heat flow) or a fixed temperature passing heat through "
                   "the contact conductance", "insulated", choices=("insulated", "fixed")),
    "temperature": _f("fixed: wall temperature", None, "K", gt=0),
    "on_at": _f("fixed: switch-on time, on the heat clock (time spent in heat stages); "
                "insulated before", 0.0, "s", ge=0),
    "material": Key("str", "wall material (a [materials] entry); default: the particles'", None),
}

def _law_params(table: dict) -> dict:
    """The scene keys of a registry's rows (tpd_taichi.models): numbers, required only with
    their row (checked in :func:`_check_contact`)."""
    return {k: Key("float", p["doc"], None, p.get("unit", ""), gt=p.get("gt"), ge=p.get("ge"),
                   le=p.get("le"))
            for row in table.values() for k, p in row.params.items()}


CONTACT_KEYS = {
    "normal": Key("str", models.choices_doc("normal law", models.NORMAL), "hertz",
                  choices=tuple(models.NORMAL)),
    "tangential": Key("str", models.choices_doc("tangential law", models.TANGENTIAL),
                      "mindlin", choices=tuple(models.TANGENTIAL)),
    "damping": Key("str", "normal (and tangential) dashpot tuned to the restitution "
                   "coefficient", "restitution", choices=("restitution",)),
    "conductance": Key("str", models.choices_doc("contact conductance law "
                                                 "(tpd_taichi.conduction)", models.CONDUCTANCE),
                       "radius", choices=tuple(models.CONDUCTANCE)),
    **_law_params(models.NORMAL), **_law_params(models.TANGENTIAL),
    **_law_params(models.CONDUCTANCE),
    "softening": _f("Young's modulus used by the contact forces as a fraction of the real one "
                    "(larger mechanical steps, dt ~ softening^-1/2, larger overlaps); the "
                    "conductance is still computed from the real modulus", 1.0, "-", gt=0, le=1),
    "max_overlap": _f("overlap / radius that counts as a blow-up (SimulationError)", 0.05, "-",
                      gt=0, le=1),
}

PRECISION_KEYS = {
    "mechanics": Key("str", "floating-point type of positions, velocities, forces and torques "
                     "(temperatures and heat sums are always f64); f32 rounds positions to "
                     "about 6e-8 of the box size, which is comparable to steel contact overlaps "
                     "(see docs/speed-accuracy.md)", "f64", choices=("f64", "f32")),
}

NEIGHBOR_KEYS = {
    "skin": _f("Verlet skin as a fraction of the mean radius", 0.3, "-", gt=0, le=2),
    "capacity": Key("int", "neighbour slots per particle (overflow is an error naming the "
                    "particle; on the CPU each pair takes one slot, in the list of its lower "
                    "index, a GPU's list holds both directions); at most 4096 (a disk 19 times larger than its neighbours, the "
                    "widest radius_spread, touches about 60); the run needs about "
                    "capacity x 60 bytes per particle", 16, ge=4, le=4096),
}

TIME_KEYS = {
    "dt_mech": Key("float|auto", "mechanical step, or 'auto' = mech_fraction * Rayleigh time",
                   "auto", "s", gt=0),
    "mech_fraction": _f("auto mechanical step as a fraction of the Rayleigh-wave time", 0.2,
                        "-", gt=0, le=1),
    "dt_heat": Key("float|auto", "frozen heat step, or 'auto' = heat_fraction * min_i C_i / "
                   "sum_j H_ij", "auto", "s", gt=0),
    "heat_fraction": _f("auto heat step as a fraction of the explicit stability limit "
                        "min_i C_i / sum_j H_ij", 0.1, "-", gt=0, le=1),
    "force": Key("bool", "accept steps above the stability limits (otherwise refused)", False),
}

STAGE_KEYS = {
    "name": Key("str", "stage name (default: its kind; must be unique)", None),
    "kind": Key("str", "pack: settle under gravity; load: drive the piston to its target; "
                "heat: switch wall temperatures on and conduct", _REQUIRED,
                choices=("pack", "load", "heat")),
    "ke_threshold": _f("pack/load: stop when the mean kinetic energy per particle is below "
                       "this (default 1e-7 m g d of a mean particle)", None, "J", gt=0),
    "tolerance": _f("load: stop when |piston force - target| / target is below this", 0.01,
                    "-", gt=0),
    "max_time": _f("pack/load: simulated time limit (a warning if the criterion is not met)",
                   0.5, "s", gt=0),
    "damping": _f("pack/load: background viscous damping rate gamma (force -gamma m v); it "
                  "vanishes at rest, so the static force network is unchanged", 0.0, "1/s", ge=0),
    "spin_damping": _f("pack/load: background rotational damping rate gamma_s (torque "
                       "-gamma_s I omega, the rotational twin of damping); it vanishes at rest "
                       "like damping. Frictional spheres that hold no load (rattlers in their "
                       "cages, loose spheres under the piston) otherwise keep spinning: in a "
                       "poured 3-D bed a few of them carry almost all the kinetic energy long "
                       "after the bed is loaded (docs/speed-accuracy.md, section 5). 0 = off",
                       0.0, "1/s", ge=0),
    "method": Key("str", "pack/load: how the static equilibrium is reached. fast = a pack first "
                  "drops the bed geometrically (see deposit), then both stages run the real "
                  "dynamics with the background damping at a larger step (step_fraction: a "
                  "pack 1 Rayleigh time, a load a step set by its load); dynamic = the "
                  "original route: the bed as generated, falling at time.dt_mech; both stop "
                  "when the kinetic energy "
                  "and the force balance criteria hold. fire = FIRE energy minimisation "
                  "(Bitzek et al., PRL 97, 170201, 2006): the same forces and integrator, but "
                  "velocities are steered along the force and zeroed whenever the power F.v "
                  "turns negative, the step grows from time.dt_mech up to step_fraction "
                  "(default 1) Rayleigh times, in a load stage the piston is one more degree "
                  "of freedom (pushed by the bed minus the load) instead of the servo, and it "
                  "also needs the rms net force below force_tolerance. The path to rest of "
                  "fast and fire differs from dynamic (with friction the tangential springs "
                  "follow it: another, equally valid packing); their statistics against "
                  "dynamic are in docs/speed-accuracy.md", "fast",
                  choices=("fast", "dynamic", "fire")),
    "deposit": Key("str", "pack: none = start from the generated bed; drop = first move every "
                   "particle straight down, lowest first, until it rests on the floor or on a "
                   "particle already placed (a geometric deposition: the bed starts next to its "
                   "final height, so the stage only rolls particles into their nests instead of "
                   "letting the bed fall through its gaps at the damped terminal speed); roll = "
                   "every particle, lowest first, falls onto what is already placed (above "
                   "its start if that overlaps it) and rolls over it until it rests stably on "
                   "the floor or on supports that hold it with compressive forces alone "
                   "(sequential deposition with rolling, Visscher & Bolsterli, Nature "
                   "239:504, 1972: the bed starts next to a stable packing, so the stage only "
                   "settles the elastic overlaps); auto = drop for the fast and fire methods, "
                   "none for dynamic", "auto",
                   choices=("auto", "none", "drop", "roll")),
    "step_fraction": _f("pack/load: the mechanical step as a fraction of the Rayleigh-wave "
                        "time of the smallest particle (the stability limit); fast and "
                        "dynamic: the stage's constant step (default fast: pack 1, load 0.10 "
                        "/ (omega dt_R), 0.16 / (omega dt_R) without friction, at most 1, "
                        "omega the frequency of the lightest particle on one contact carrying "
                        "a column's load at the floor; or time.dt_mech when the scene gives it "
                        "as a number; dynamic: time.dt_mech), fire: its largest step (default 1)",
                        None, "-", gt=0, le=1),
    "force_tolerance": _f("pack/load, fire: stop only when the rms net force on a particle "
                          "(gravity, contacts, walls) is below this fraction of the force a "
                          "particle carries: its mean weight m g, plus in a load stage the "
                          "load per column of particles", 1e-3, "-", gt=0),
    "duration": _f("heat: simulated duration", None, "s", gt=0),
    "mechanics": Key("str", "heat: frozen = the contact network is fixed and only T is "
                     "integrated; coupled = full DEM every step", "frozen",
                     choices=("frozen", "coupled")),
    "integrator": Key("str", models.choices_doc("heat, frozen: time integrator of the contact "
                                                "network", models.HEAT_INTEGRATORS)
                      + "; see docs/speed-accuracy.md", "euler",
                      choices=tuple(models.HEAT_INTEGRATORS)),
    "dt_growth": _f("heat, rkl2 / implicit: each step is dt_growth times the previous one, "
                    "starting from time.dt_heat, up to dt_max (diffusion from a step slows "
                    "down, so steps can grow); 1 = constant steps", 1.2, "-", ge=1, le=10),
    "dt_max": _f("heat, rkl2 / implicit: largest step (default: no cap but the frame and stage "
                 "times); exponential: output points at most this far apart between the "
                 "frames (a finer time series; no effect on accuracy)", None, "s", gt=0),
    "cg_tolerance": _f("heat, implicit: conjugate-gradient stop, relative preconditioned "
                       "residual", 1e-8, "-", gt=0, le=0.01),
    "krylov_tolerance": _f("heat, exponential: Krylov stop, relative change of T(t) - T(t0) "
                           "and of its time integral (heat-capacity-weighted 2-norm) between "
                           "successive dimensions, at every output time", 1e-8, "-", gt=0,
                           le=0.01),
    "cg_max_iterations": Key("int", "heat, implicit: iteration cap per step (reaching it is a "
                             "SimulationError)", 5000, ge=1),
    "frames": Key("int", "frames written over the stage (evenly spaced; the stage end is "
                  "always written); 0 = only the end; at most 100000 (each frame is an HDF5 "
                  "group of the run file, and `tpd validate` checks their size against the free "
                  "disk space)", 1, ge=0, le=100_000),
    "series_every": Key("int", "steps between time-series samples (at most 1e9: one engine "
                        "launch counts its steps in 32 bits)", 100, ge=1, le=1_000_000_000),
}

OUTPUT_KEYS = {
    "directory": Key("path", "output root; the run goes to <directory>/<name>/run.h5 (relative "
                     "to the working directory)", "outputs"),
    "velocities": Key("bool", "store v and omega in frames", False),
    "contacts": Key("bool", "store per-contact fields (i, j, fn, fd, ft, xi, a, H, q) in "
                    "frames", True),
    "checkpoints": Key("str", "full-state checkpoints in the run file, for `tpd resume`: "
                       "stages = at the start and the end of every stage, frames = also at "
                       "every frame inside a stage (a resume then loses at most one frame "
                       "interval), none = never", "stages", choices=("stages", "frames", "none")),
    "xdmf": Key("bool", "write the XDMF sidecar run.xdmf beside run.h5 when the run file is "
                "closed (ParaView and VisIt open it: particles as points, contacts as lines, "
                "reading the run file's own datasets; see docs/run-file.md)", True),
}

TOP_KEYS = {
    "name": Key("str", "scene name (default: the file stem)", None),
    "dimension": Key("int", "2 = a monolayer of cylinders (x, y; walls left, right, bottom, "
                     "top); 3 = spheres (x, y, z; walls left, right, front, back, bottom, top)",
                     2,
                     choices=(2, 3)),
    "seed": Key("int", "random seed for generation", 0, ge=0),
    "gravity": Key("float", "gravitational acceleration, acting down the vertical (the last "
                   "axis: -y in 2-D, -z in 3-D)", G_STANDARD,
                   "m/s^2", ge=0),
}

SWEEP_KEYS = {
    "seeds": Key("int", "tpd sweep: seeds per value combination: the scene's seed, seed + 1, ... "
                 "(1: the scene's seed alone, as tpd run)", 1, ge=1),
    "set": Key("str", "tpd sweep: table of dotted scene keys to value lists, e.g. "
               "\"walls.top.load_kg\" = [1, 3, 10]", None),
}

TABLES = {
    "": TOP_KEYS, "particles": PARTICLE_KEYS, "particles.generate": GENERATE_KEYS,
    "box": BOX_KEYS, "contact": CONTACT_KEYS, "neighbors": NEIGHBOR_KEYS, "time": TIME_KEYS,
    "precision": PRECISION_KEYS, "output": OUTPUT_KEYS,
}


# --------------------------------------------------------------------------------------------
# Resolved scene
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Material:
    """A solid material (SI)."""

    name: str
    density: float
    youngs_modulus: float
    poisson_ratio: float
    friction: float
    restitution: float
    conductivity: float
    heat_capacity: float

    @property
    def shear_modulus(self) -> float:
        return self.youngs_modulus / (2.0 * (1.0 + self.poisson_ratio))


@dataclass(frozen=True)
class Generate:
    kind: str
    nx: int | None
    ny: int | None
    nz: int | None
    layers: str
    spacing: float
    jitter: float
    count: int | None
    fill_height: float | None
    file: str | None
    overlaps: str


@dataclass(frozen=True)
class Particles:
    material: str
    length: float | None  # m; 2-D only
    radius: float | None
    radius_spread: float
    initial_temperature: float
    generate: Generate


@dataclass(frozen=True)
class Wall:
    name: str
    mechanics: str
    load: float | None  # N
    max_speed: float
    thermal: str
    temperature: float | None
    on_at: float
    material: str


@dataclass(frozen=True)
class Stage:
    name: str
    kind: str
    ke_threshold: float | None
    tolerance: float
    max_time: float
    damping: float
    spin_damping: float
    method: str
    deposit: str
    step_fraction: float | None
    force_tolerance: float
    duration: float | None
    mechanics: str
    integrator: str
    dt_growth: float
    dt_max: float | None
    cg_tolerance: float
    krylov_tolerance: float
    cg_max_iterations: int
    frames: int
    series_every: int


@dataclass(frozen=True)
class Scene:
    """A validated scene. Build with :func:`load_scene` or :meth:`Scene.from_dict`."""

    name: str
    dimension: int
    seed: int
    gravity: float
    materials: dict
    particles: Particles
    box: dict
    walls: dict
    contact: dict
    neighbors: dict
    time: dict
    precision: dict
    stages: tuple
    output: dict
    source: str | None = None
    resolved: dict = field(default_factory=dict, repr=False)
    sweep: dict = field(default_factory=dict)

    @staticmethod
    def from_dict(d: dict, source: str | None = None, base_dir: str | None = None) -> "Scene":
        """Validate a scene dictionary (the TOML file's schema) and resolve defaults.

        Args:
            d: the parsed scene.
            source: file name used in error messages (default "<dict>").
            base_dir: folder that relative particle files are resolved against.

        Raises:
            SceneError: listing every problem found.
        """
        return _validate(d, source or "<dict>", base_dir or os.getcwd())

    def to_toml(self) -> str:
        """The resolved scene (defaults filled in) as TOML text."""
        import tomli_w

        return tomli_w.dumps(_strip_none(self.resolved))

    def replace(self, **changes) -> "Scene":
        """A new validated scene with dotted-key overrides, e.g. ``{"walls.top.load_kg": 10}``
        (a list entry by index: ``{"stages[2].duration": 5000.0}``)."""
        return self.with_overrides(changes)

    def with_overrides(self, changes: dict, source: str | None = None) -> "Scene":
        """:meth:`replace` with the overrides as a dict; ``source`` names them in the messages
        (e.g. ``"scene.toml --set"``; default: the scene's file, and a key that is not a
        dotted path through tables is reported by its path alone).

        Raises:
            SceneError: a key that is not a dotted scene key, or a scene that is not valid with
                the new values (every problem, each with its key path).
        """
        label = source or self.source or "<dict>"
        d = _strip_none(copy.deepcopy(self.resolved))
        for dotted, value in changes.items():
            try:
                set_dotted(d, dotted, value)
            except SceneError as e:
                if source is None:  # the key path leads (replace's message, as before)
                    raise
                raise SceneError([f"{source}: {p}" for p in e.problems]) from None
        for w in WALL_NAMES_3D:  # a new load in one unit replaces the other
            for new, old in (("load_kg", "load_N"), ("load_N", "load_kg")):
                if f"walls.{w}.{new}" in changes and old in d.get("walls", {}).get(w, {}):
                    d["walls"][w].pop(old)
        return _validate(d, label, os.getcwd())


_INDEXED = re.compile(r"^([A-Za-z_][A-Za-z0-9_-]*)\[(\d+)\]$")


def set_dotted(d: dict, dotted: str, value) -> None:
    """Set ``d["a"]["b"] = value`` for ``dotted = "a.b"`` (creating tables); a part
    ``name[n]`` is entry n of the array ``name`` (``stages[2].duration``).

    Raises:
        SceneError: the key is not a dotted name, a part of it is not a table, or an index is
            beyond its array.
    """
    parts = dotted.split(".") if isinstance(dotted, str) else []
    if not parts or not all(parts):
        raise SceneError([f"{_show(dotted)}: expected a dotted scene key such as "
                          "'walls.top.load_kg' or 'stages[2].duration'"])
    for n, p in enumerate(parts):
        last = n == len(parts) - 1
        m = _INDEXED.match(p)
        if m:
            name, idx = m.group(1), int(m.group(2))
            arr = d.get(name)
            where = ".".join(parts[:n] + [name])
            if not isinstance(arr, list):
                raise SceneError([f"{dotted}: {where} is not an array (got {_show(arr)}), so "
                                  f"it has no entry [{idx}]"])
            if idx >= len(arr):
                raise SceneError([f"{dotted}: {where} has {len(arr)} entries (indices 0 to "
                                  f"{len(arr) - 1}); got index {idx}"])
            if last:
                arr[idx] = value
                return
            d = arr[idx]
        elif last:
            d[p] = value
            return
        else:
            d = d.setdefault(p, {})
        if not isinstance(d, dict):
            raise SceneError([f"{dotted}: {'.'.join(parts[:n + 1])} is not a table (got "
                              f"{_show(d)}), so it has no key {parts[n + 1]!r}"])


def parse_value(text: str):
    """A ``--set KEY=VALUE`` value: TOML (``3``, ``2.5e-3``, ``true``, ``"line"``,
    ``[1, 2]``, ``{kind = "hex"}``); text that is not a TOML value is taken as a string, so
    ``contact.normal=line`` needs no quotes."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except (tomllib.TOMLDecodeError, ValueError):
        return text


def parse_assignment(text: str) -> tuple[str, Any]:
    """``"walls.top.load_kg=30"`` -> ``("walls.top.load_kg", 30)`` (the value by
    :func:`parse_value`).

    Raises:
        ValueError: no ``=`` or an empty key.
    """
    key, eq, value = text.partition("=")
    if not eq or not key.strip():
        raise ValueError(f"expected KEY=VALUE (a dotted scene key and a TOML value, e.g. "
                         f"walls.top.load_kg=30), got {text!r}")
    return key.strip(), parse_value(value.strip())


def load_scene(path: str | os.PathLike) -> Scene:
    """Read and validate a TOML scene file.

    Raises:
        SceneError: the file is missing, not TOML, or has invalid keys (all listed at once).
    """
    p = Path(path)
    if not p.is_file():
        raise SceneError([f"{p}: scene file not found"])
    try:
        d = tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise SceneError([f"{p}: not valid TOML: {e}"]) from None
    return _validate(d, str(p), str(p.parent.resolve()))


def _strip_none(d):
    if isinstance(d, dict):
        return {k: _strip_none(v) for k, v in d.items() if v is not None}
    if isinstance(d, list):
        return [_strip_none(v) for v in d]
    return d


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------
class _Checker:
    def __init__(self, source: str):
        self.source = source
        self.problems: list[str] = []

    def err(self, path: str, msg: str) -> None:
        self.problems.append(f"{self.source}: {path or '<top>'}: {msg}")

    def unknown(self, path: str, key, valid) -> None:
        if not isinstance(key, str):
            self.err(_join(path, _show(key)), f"key names must be strings, got a "
                     f"{type(key).__name__}; valid keys: {', '.join(map(str, valid))}")
            return
        near = nearest_key(key, list(valid))
        hint = f"; did you mean {near!r}?" if near else f"; valid keys: {', '.join(valid)}"
        self.err(_join(path, key), f"unknown key{hint}")

    def table(self, path: str, raw, keys: dict[str, Key], subtables=()) -> dict:
        """Check one table against its keys; return the resolved values (defaults filled)."""
        if raw is None:
            raw = {}
        if not isinstance(raw, dict):
            self.err(path, f"expected a table, got {_show(raw)}")
            raw = {}
        out = {}
        for k in raw:
            if k not in keys and k not in subtables:
                self.unknown(path, k, list(keys) + list(subtables))
        for k, spec in keys.items():
            kp = _join(path, k)
            if k not in raw:
                if spec.default is _REQUIRED:
                    self.err(kp, f"missing; expected {_expect(spec)}")
                    out[k] = None
                else:
                    out[k] = spec.default
                continue
            out[k] = self.value(kp, raw[k], spec)
        return out

    def value(self, kp: str, v, spec: Key):
        bad = f"got {_show(v)}; expected {_expect(spec)}"
        kind = spec.kind
        if kind == "float|auto":
            if isinstance(v, str) and v == "auto":
                return v
            kind = "float"
        if kind == "float":
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                self.err(kp, bad)
                return None
            try:
                v = float(v)
            except OverflowError:  # an int beyond the f64 range
                self.err(kp, f"{bad} (too large for a 64-bit float)")
                return None
            if not math.isfinite(v):
                self.err(kp, bad)
                return None
        elif kind == "int":
            if isinstance(v, bool) or not isinstance(v, int):
                self.err(kp, bad)
                return None
            if not -INT64_MAX <= v <= INT64_MAX:  # TOML integers are 64-bit
                self.err(kp, f"{bad} (beyond the 64-bit integer range)")
                return None
        elif kind == "bool":
            if not isinstance(v, bool):
                self.err(kp, bad)
                return None
        elif kind in ("str", "path"):
            if not isinstance(v, str):
                self.err(kp, bad)
                return None
            if kind == "path" and (not v or "\x00" in v):
                self.err(kp, f"{bad} (not empty, no NUL character)")
                return None
        if spec.choices and v not in spec.choices:
            near = difflib.get_close_matches(str(v), [str(c) for c in spec.choices], n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            self.err(kp, f"got {_show(v)}; expected one of {', '.join(map(repr, spec.choices))}"
                     f"{hint}")
            return None
        if kind in ("float", "int"):
            if spec.gt is not None and not v > spec.gt:
                self.err(kp, bad)
                return None
            if spec.ge is not None and not v >= spec.ge:
                self.err(kp, bad)
                return None
            if spec.le is not None and not v <= spec.le:
                self.err(kp, bad)
                return None
        return v


INT64_MAX = 2 ** 63 - 1


def nearest_key(key: str, valid: list[str]) -> str | None:
    """The valid key a misspelt ``key`` most likely means, or None.

    A case-insensitive exact match wins (``load_KG`` -> ``load_kg``, not ``load_N``); then the
    close matches (difflib, case-insensitive) that keep the key's unit suffix (the part after
    the last '_', e.g. ``_kg``); then the closest match.
    """
    low = {v.lower(): v for v in reversed(valid)}
    if key.lower() in low:
        return low[key.lower()]
    near = difflib.get_close_matches(key.lower(), list(low), n=5, cutoff=0.5)
    if not near:
        return None
    if "_" in key:
        suffix = key.lower().rsplit("_", 1)[1]
        same = [n for n in near if "_" in n and n.rsplit("_", 1)[1] == suffix]
        if same:
            return low[same[0]]
    return low[near[0]]


def _show(v, limit: int = 80) -> str:
    """repr of a value for a message, shortened (a huge integer by its digit count)."""
    if isinstance(v, int) and not isinstance(v, bool) and abs(v) > 10 ** 18:
        sign = "a negative" if v < 0 else "an"
        return f"{sign} integer of about {int(v.bit_length() * 0.30103) + 1} digits"
    s = repr(v)
    return s if len(s) <= limit else s[:limit - 5] + " ...)"


def _plain_name(name) -> bool:
    """Names stored in run files (HDF5 groups, space-separated lists): no '/' or spaces."""
    return isinstance(name, str) and bool(name) and all(c.isalnum() or c in "_-" for c in name)


def _file_name_ok(name) -> bool:
    """A plain file name (the run folder <output.directory>/<name>): letters, digits, '_',
    '-' and '.', not empty, not '.' or '..' (nor any '..'), so the run lands inside the
    output folder."""
    return (isinstance(name, str) and bool(name) and ".." not in name and name != "."
            and all((c.isalnum() and c.isprintable()) or c in "_-." for c in name))


def _absent(raw, key) -> bool:
    """True when a key is not given at all (an invalid given value is reported once, as such)."""
    return not (isinstance(raw, dict) and key in raw)


def _join(path: str, key) -> str:
    return f"{path}.{key}" if path else str(key)


def _expect(spec: Key) -> str:
    kind = {"float": "a number", "int": "an integer", "bool": "true or false",
            "str": "a string", "path": "a file path (string)",
            "float|auto": "a number or 'auto'"}[spec.kind]
    if spec.choices:
        return "one of " + ", ".join(map(repr, spec.choices))
    bounds = []
    if spec.gt is not None:
        bounds.append(f"> {spec.gt:g}")
    if spec.ge is not None:
        bounds.append(f">= {spec.ge:g}")
    if spec.le is not None:
        bounds.append(f"<= {spec.le:g}")
    unit = f" in {spec.unit}" if spec.unit and spec.unit != "-" else ""
    return kind + unit + (" " + " and ".join(bounds) if bounds else "")


def _validate(d: dict, source: str, base_dir: str) -> Scene:
    """Validate a parsed scene and resolve its defaults: one checker per table, in file order,
    all sharing one list of problems, so that every problem is reported at once.

    Raises:
        SceneError: listing every problem found.
    """
    ck = _Checker(source)
    if not isinstance(d, dict):
        raise SceneError([f"{source}: expected a table at the top level"])
    d = copy.deepcopy(d)
    top = _check_top(ck, d, source)
    materials, resolved_mats, raw_mats = _check_materials(ck, d)
    dim = top["dimension"] if top["dimension"] in (2, 3) else 2
    pvals, gvals = _check_particles(ck, d, raw_mats, dim, base_dir)
    bvals = _check_box(ck, d, gvals, dim)
    walls, resolved_walls = _check_walls(ck, d, raw_mats, pvals.get("material"), dim)
    cvals = _check_contact(ck, d, dim)
    prvals = ck.table("precision", d.get("precision"), PRECISION_KEYS)
    nvals = ck.table("neighbors", d.get("neighbors"), NEIGHBOR_KEYS)
    tvals = ck.table("time", d.get("time"), TIME_KEYS)
    ovals = ck.table("output", d.get("output"), OUTPUT_KEYS)
    sweep = _check_sweep(ck, d)
    stages, resolved_stages = _check_stages(ck, d, walls)
    if ck.problems:
        raise SceneError(ck.problems)

    resolved = dict(top)
    resolved["materials"] = resolved_mats
    resolved["particles"] = {**pvals, "generate": gvals}
    resolved["box"] = bvals
    resolved["walls"] = resolved_walls
    resolved["contact"] = cvals
    resolved["neighbors"] = nvals
    resolved["time"] = tvals
    resolved["precision"] = prvals
    resolved["stages"] = resolved_stages
    resolved["output"] = ovals
    if sweep:
        resolved["sweep"] = sweep
    return Scene(name=top["name"], dimension=top["dimension"], seed=top["seed"],
                 gravity=top["gravity"], materials=materials,
                 particles=Particles(material=pvals["material"], length=pvals["length"],
                                     radius=pvals["radius"],
                                     radius_spread=pvals["radius_spread"],
                                     initial_temperature=pvals["initial_temperature"],
                                     generate=Generate(**gvals)),
                 box=bvals, walls=walls, contact=cvals, neighbors=nvals, time=tvals,
                 precision=prvals,
                 stages=tuple(stages), output=ovals, source=source, resolved=resolved,
                 sweep=sweep)


def _check_top(ck: _Checker, d: dict, source: str) -> dict:
    """The top-level keys (name, dimension, seed, gravity); the name defaults to the file
    stem, made a plain file name."""
    subtables = ("materials", "particles", "box", "walls", "contact", "neighbors", "time",
                 "precision", "stages", "output", "sweep")
    top = ck.table("", d, TOP_KEYS, subtables)
    if top["name"] is None and _absent(d, "name"):
        stem = Path(source).stem if source != "<dict>" else "scene"
        top["name"] = "".join(c if c.isalnum() or c in "_-." else "_" for c in stem).strip(".") \
            or "scene"
    elif top["name"] is not None and not _file_name_ok(top["name"]):
        ck.err("name", f"got {_show(top['name'])}; expected a plain file name (letters, digits, "
               "'_', '-' and '.'; no path separator, no '..', not empty): the run is written to "
               "<output.directory>/<name>/run.h5")
    return top


def _check_materials(ck: _Checker, d: dict) -> tuple[dict, dict, dict]:
    """[materials.NAME] tables, presets expanded: (Material by name for the complete ones,
    resolved values by name, the raw tables by name)."""
    materials: dict[str, Material] = {}
    raw_mats = d.get("materials")
    resolved_mats = {}
    if not isinstance(raw_mats, dict) or not raw_mats:
        how = "missing" if _absent(d, "materials") else f"got {_show(raw_mats)}"
        ck.err("materials", f"{how}; expected at least one [materials.NAME] table "
               f"(presets: {', '.join(PRESETS)})")
        raw_mats = {}
    for mname, mraw in raw_mats.items():
        mp = f"materials.{_show(mname) if not isinstance(mname, str) else mname}"
        if not _plain_name(mname):
            ck.err(mp, "material names use letters, digits, '_' or '-'")
        preset = mraw.get("preset") if isinstance(mraw, dict) else None
        if isinstance(preset, str) and preset in PRESETS:
            mraw = {**PRESETS[preset], **mraw}
        vals = ck.table(mp, mraw, MATERIAL_KEYS)
        vals.pop("preset", None)
        resolved_mats[mname] = vals
        if all(v is not None for v in vals.values()):
            materials[mname] = Material(name=mname, **vals)
    return materials, resolved_mats, raw_mats


def _material_list(raw_mats: dict) -> str:
    return ", ".join(map(str, raw_mats)) or "none defined"


def _check_particles(ck: _Checker, d: dict, raw_mats: dict, dim: int,
                     base_dir: str) -> tuple[dict, dict]:
    """[particles] and [particles.generate]: (particle values, generate values); a particle
    file's path is resolved against base_dir."""
    praw = d.get("particles")
    if praw is None:
        ck.err("particles", "missing; expected a [particles] table")
    pvals = ck.table("particles", praw, PARTICLE_KEYS, ("generate",))
    graw = praw.get("generate") if isinstance(praw, dict) else None
    gvals = ck.table("particles.generate", graw, GENERATE_KEYS)
    pm = pvals.get("material")
    if pm is not None and pm not in raw_mats:
        ck.err("particles.material", f"got {_show(pm)}; expected one of the [materials] names "
               f"({_material_list(raw_mats)})")
    if dim == 2 and _absent(praw, "length"):
        ck.err("particles.length", "missing; expected a number in m > 0: the cylinder length "
               "(dimension = 2 is a monolayer of cylinders)")
    if dim == 3 and not _absent(praw, "length"):
        ck.err("particles.length", "not used for dimension = 3 (spheres have no length); "
               "remove it")
    kind = gvals.get("kind")
    if kind == "hex" and dim == 3:
        ck.err("particles.generate.kind", "got 'hex', the 2-D lattice; expected 'fcc' or 'hcp' "
               "(close-packed layers of spheres), 'random' or 'file' for dimension = 3")
    if kind in ("fcc", "hcp") and dim == 2:
        ck.err("particles.generate.kind", f"got {kind!r}, a 3-D lattice of spheres; expected "
               "'hex', 'random' or 'file' for dimension = 2 (or set dimension = 3)")
    if kind in ("hex", "fcc", "hcp"):
        for k in ("nx", "ny") + (("nz",) if kind != "hex" else ()):
            if _absent(graw, k):
                ck.err(f"particles.generate.{k}", "missing; expected an integer >= 1 for "
                       f"kind = {kind!r}")
    if not _absent(graw, "nz") and kind not in ("fcc", "hcp"):
        ck.err("particles.generate.nz", "only used with kind = 'fcc' or 'hcp' (3-D layers)")
    if not _absent(graw, "layers") and kind != "fcc" and gvals.get("layers") != "close":
        ck.err("particles.generate.layers", "only used with kind = 'fcc'")
    if kind == "random" and _absent(graw, "count"):
        ck.err("particles.generate.count", "missing; expected an integer >= 1 for kind = 'random'")
    if kind in ("hex", "fcc", "hcp", "random") and _absent(praw, "radius"):
        ck.err("particles.radius", f"missing; expected a number in m > 0 for generate.kind = "
               f"{kind!r}")
    if kind == "file":
        f = gvals.get("file")
        if _absent(graw, "file"):
            ck.err("particles.generate.file", "missing; expected a CSV or HDF5 file path for "
                   "kind = 'file'")
        elif f is not None:
            fp = Path(f) if os.path.isabs(f) else Path(base_dir) / f
            if not fp.is_file():
                ck.err("particles.generate.file", f"got {_show(f)}: file not found (looked for "
                       f"{fp})")
            gvals["file"] = str(fp)
    return pvals, gvals


def _check_box(ck: _Checker, d: dict, gvals: dict, dim: int) -> dict:
    """[box]: its size is required where no lattice sets it (random fill, a file)."""
    kind = gvals.get("kind")
    bvals = ck.table("box", d.get("box"), BOX_KEYS)
    fh, bh = gvals.get("fill_height"), bvals.get("height")
    if kind == "random" and fh is not None and bh is not None and fh > bh:
        ck.err("particles.generate.fill_height", f"got {fh!r}; expected <= box.height = {bh!r} "
               "m (the fill region lies inside the box)")
    if dim == 2 and not _absent(d.get("box"), "depth"):
        ck.err("box.depth", "only used for dimension = 3 (a 2-D box is width x height)")
    if kind in ("random", "file"):
        for k in ("width", "height") + (("depth",) if dim == 3 else ()):
            if _absent(d.get("box"), k):
                ck.err(f"box.{k}", f"missing; expected a number in m > 0 (required for "
                       f"generate.kind = {kind!r})")
    return bvals


def _check_walls(ck: _Checker, d: dict, raw_mats: dict, pm, dim: int) -> tuple[dict, dict]:
    """[walls.NAME] for the 2 dim walls of the box: (Wall by name, resolved values by name);
    a wall's material defaults to the particles' (pm)."""
    names = wall_names(dim)
    wraw = d.get("walls", {})
    if not isinstance(wraw, dict):
        ck.err("walls", f"expected a table with {', '.join(names)}, got {_show(wraw)}")
        wraw = {}
    for wn in wraw:
        if dim == 2 and wn in ("front", "back"):
            ck.err(f"walls.{wn}", "the front and back walls exist only in a 3-D box "
                   "(dimension = 3); a 2-D box has left, right, bottom and top")
        elif wn not in names:
            ck.unknown("walls", wn, names)
    walls: dict[str, Wall] = {}
    resolved_walls = {}
    for wn in names:
        wp = f"walls.{wn}"
        wv = ck.table(wp, wraw.get(wn), WALL_KEYS)
        if wv["material"] is None:
            wv["material"] = pm
        elif wv["material"] not in raw_mats:
            ck.err(f"{wp}.material", f"got {_show(wv['material'])}; expected one of the "
                   f"[materials] names ({_material_list(raw_mats)})")
        load = None
        if wv["mechanics"] == "piston":
            if wn != "top":
                ck.err(f"{wp}.mechanics", "got 'piston'; only the top wall can be a piston")
            if (wv["load_N"] is None) == (wv["load_kg"] is None):
                ck.err(f"{wp}.load_N", "expected exactly one of load_N (N) or load_kg (kg) for a "
                       "piston")
            else:
                load = wv["load_N"] if wv["load_N"] is not None else wv["load_kg"] * G_STANDARD
        elif wv["load_N"] is not None or wv["load_kg"] is not None:
            ck.err(f"{wp}.load_N", "a load needs mechanics = 'piston'")
        if wv["thermal"] == "fixed" and _absent(wraw.get(wn), "temperature"):
            ck.err(f"{wp}.temperature", "missing; expected a number in K > 0 for thermal = 'fixed'")
        if wv["thermal"] == "insulated" and wv["temperature"] is not None:
            ck.err(f"{wp}.temperature", "a temperature needs thermal = 'fixed'")
        resolved_walls[wn] = {k: v for k, v in wv.items()}
        walls[wn] = Wall(name=wn, mechanics=wv["mechanics"], load=load,
                         max_speed=wv["max_speed"], thermal=wv["thermal"],
                         temperature=wv["temperature"], on_at=wv["on_at"],
                         material=wv["material"])
    return walls, resolved_walls


def _check_contact(ck: _Checker, d: dict, dim: int) -> dict:
    """[contact]: each law is a row of its registry (tpd_taichi.models), which says in which
    dimensions it applies (and why not in the others) and which parameters it alone uses."""
    craw = d.get("contact")
    cvals = ck.table("contact", craw, CONTACT_KEYS)
    for key, table in models.CONTACT_FAMILIES.items():
        msg = models.dimension_error(key, table, cvals.get(key), dim)
        if msg:
            ck.err(f"contact.{key}", msg)
    given = [k for k in CONTACT_KEYS if not _absent(craw, k)]
    for key, table in models.CONTACT_FAMILIES.items():
        for param, msg in models.param_errors(key, table, cvals.get(key), given):
            ck.err(f"contact.{param}", msg)
    return cvals


def _check_sweep(ck: _Checker, d: dict) -> dict:
    """[sweep] (used by `tpd sweep`): {"seeds": n, "set": {"dotted.key": [values]}}."""
    sweep = d.get("sweep", {})
    if not isinstance(sweep, dict):
        ck.err("sweep", f"expected a table with 'set' and 'seeds', got {_show(sweep)}")
        sweep = {}
    for k in sweep:
        if k not in SWEEP_KEYS:
            ck.unknown("sweep", k, tuple(SWEEP_KEYS))
    if "seeds" in sweep:
        ck.value("sweep.seeds", sweep["seeds"], SWEEP_KEYS["seeds"])
    sset = sweep.get("set", {})
    if not isinstance(sset, dict):
        ck.err("sweep.set", f"got {_show(sset)}; expected a table of dotted scene keys to value "
               "lists, e.g. \"walls.top.load_kg\" = [1, 3, 10]")
        sset = {}
    for k, v in sset.items():
        kp = f"sweep.set.{k}" if isinstance(k, str) else f"sweep.set.{_show(k)}"
        if not isinstance(k, str) or not k or any(not p for p in k.split(".")):
            ck.err(kp, "expected a dotted scene key (a string such as \"walls.top.load_kg\")")
        if not isinstance(v, list) or not v:
            ck.err(kp, f"got {_show(v)}; expected a non-empty list of values")
        elif not all(isinstance(x, (str, int, float, bool)) for x in v):
            ck.err(kp, f"got {_show(v)}; expected a list of numbers, strings or booleans")
    return sweep


def _check_stages(ck: _Checker, d: dict, walls: dict) -> tuple[list, list]:
    """[[stages]]: (Stage of each complete entry, resolved values of every entry). Only a
    frozen heat stage chooses its integrator: a coupled one runs the registry's coupled
    scheme (tpd_taichi.models.HEAT_INTEGRATORS)."""
    coupled = tuple(w for w, r in models.HEAT_INTEGRATORS.items() if r.coupled)
    sraw = d.get("stages")
    stages = []
    resolved_stages = []
    if not isinstance(sraw, list) or not sraw:
        ck.err("stages", "missing; expected an array of [[stages]] tables (kind = pack, load or "
               "heat)")
        sraw = []
    seen = set()
    for n, s in enumerate(sraw):
        sp = f"stages[{n}]"
        sv = ck.table(sp, s, STAGE_KEYS)
        if sv["name"] is None:
            sv["name"] = sv["kind"] or f"stage{n}"
        if isinstance(sv["name"], str) and not _plain_name(sv["name"]):
            ck.err(f"{sp}.name", f"got {_show(sv['name'])}; expected letters, digits, '_' or '-'")
        if sv["name"] in seen:
            ck.err(f"{sp}.name", f"got {_show(sv['name'])}; stage names must be unique")
        seen.add(sv["name"])
        if sv["kind"] == "heat" and _absent(s, "duration"):
            ck.err(f"{sp}.duration", "missing; expected a number in s > 0 for kind = 'heat'")
        if sv["integrator"] not in (None, *coupled) and (sv["kind"] != "heat"
                                                        or sv["mechanics"] != "frozen"):
            ck.err(f"{sp}.integrator", f"got {_show(sv['integrator'])}; only a heat stage with "
                   "mechanics = 'frozen' has a choice of integrator (coupled heat is explicit at "
                   "dt_mech)")
        if sv["kind"] != "pack" and not _absent(s, "deposit") and sv["deposit"] not in ("auto",
                                                                                "none"):
            ck.err(f"{sp}.deposit", f"got {_show(s['deposit'])}; only a pack stage deposits the "
                   "bed")
        if sv["kind"] == "heat":
            for k in ("method", "step_fraction", "force_tolerance", "deposit",
                      "spin_damping"):
                if not _absent(s, k) and sv[k] != STAGE_KEYS[k].default:  # resolved scenes
                    # (run files, bench) carry every default
                    ck.err(f"{sp}.{k}", f"got {_show(s[k])}; only pack and load stages have "
                           "a static method (a heat stage follows the real dynamics)")
        if sv["kind"] == "load" and walls.get("top") and walls["top"].mechanics != "piston":
            ck.err(f"{sp}.kind", "a load stage needs walls.top.mechanics = 'piston'")
        resolved_stages.append(sv)
        if sv["kind"] is not None:
            stages.append(Stage(**sv))
    return stages, resolved_stages


# --------------------------------------------------------------------------------------------
# Reference documentation
# --------------------------------------------------------------------------------------------
def reference_markdown() -> str:
    """The scene reference (every key, unit, default) as Markdown, generated from the schema."""
    lines = ["# Scene file reference", "",
             "Generated from the schema in `tpd_taichi/scene.py` by `tpd scene-reference > "
             "docs/scene-reference.md`; a test checks it is current.", "",
             "All quantities are SI. `required` marks keys without a default. Unknown keys are "
             "errors.", ""]
    sections = [("Top level", "", TOP_KEYS), ("[materials.NAME]", "materials.NAME", MATERIAL_KEYS),
                ("[particles]", "particles", PARTICLE_KEYS),
                ("[particles.generate]", "particles.generate", GENERATE_KEYS),
                ("[box]", "box", BOX_KEYS),
                ("[walls.left], [walls.right], [walls.bottom], [walls.top]", "walls.NAME",
                 WALL_KEYS),
                ("[contact]", "contact", CONTACT_KEYS), ("[neighbors]", "neighbors", NEIGHBOR_KEYS),
                ("[time]", "time", TIME_KEYS), ("[precision]", "precision", PRECISION_KEYS),
                ("[[stages]]", "stages[n]", STAGE_KEYS),
                ("[output]", "output", OUTPUT_KEYS), ("[sweep]", "sweep", SWEEP_KEYS)]
    for title, _, keys in sections:
        lines += [f"## {title}", "", "| key | unit | default | meaning |", "|---|---|---|---|"]
        for k, spec in keys.items():
            if spec.default is _REQUIRED:
                dflt = "required"
            elif spec.default is None:
                dflt = "-"
            else:
                dflt = f"`{spec.default!r}`".replace("'", '"')
            choices = (" One of " + ", ".join(f"`{c}`" for c in spec.choices) + ".") \
                if spec.choices else ""
            lines.append(f"| `{k}` | {spec.unit or ''} | {dflt} | {spec.doc}.{choices} |")
        lines.append("")
    lines += models.reference_markdown().splitlines()
    lines += ["## Presets", ""]
    return "\n".join(lines) + "\n" + _preset_table()


def _preset_table() -> str:
    keys = [k for k in MATERIAL_KEYS if k != "preset"]
    units = [MATERIAL_KEYS[k].unit for k in keys]
    rows = ["Room-temperature values. density, youngs_modulus, poisson_ratio, conductivity and "
            "heat_capacity are handbook values (source in the last column); **friction and "
            "restitution are typical values for dry contacts, not measured**: set them from "
            "experiments where they matter. Any key given next to `preset` overrides it.", "",
            "| preset | " + " | ".join(f"{k} ({u})" for k, u in zip(keys, units)) +
            " | source |", "|" + "---|" * (len(keys) + 2)]
    for name, vals in PRESETS.items():
        rows.append(f"| `{name}` | " + " | ".join(f"{vals[k]:g}" for k in keys) +
                    f" | {PRESET_SOURCES[name]} |")
    return "\n".join(rows) + "\n"

