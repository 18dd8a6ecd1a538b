"""Particle generation in NumPy (no Taichi): hex lattice with jitter, random fill, or a file.

Every generator returns a :class:`Bed` (positions, radii, temperatures and the box) in SI units.
The initial packing is checked: overlapping particles or particles outside the box are a
:class:`~tpd_taichi.scene.SceneError` naming the particles and the scene key.

Before any array is made, the size of the run is bounded: :func:`estimate_memory` estimates
the memory the run will allocate (Taichi fields, neighbour tables, the cell grid, contact
buffers) and :func:`check_memory` refuses a scene that needs more than the machine has
(:func:`memory_limit`); :func:`estimate_disk` and :func:`check_disk` do the same for the run
file against the free space of the output folder. A random fill denser than
:data:`RSA_MAX_FRACTION` is refused at once.
"""

from __future__ import annotations

import csv
import itertools
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .conduction import pair_conductivity
from .contact import effective_modulus, effective_shear_modulus
from .deposit import drop  # noqa: F401  (builder.drop, its home before deposit.py)
from .models import NORMAL, TANGENTIAL, resolve
from .scene import NEIGHBOR_KEYS, Scene, SceneError, wall_names
from .timescales import rayleigh_time

#: Random sequential addition of equal disks in 2-D jams at an area fraction of about 0.547
#: (Feder, J. Theor. Biol. 87:237, 1980; Hinrichsen, Feder & Jossang, J. Stat. Phys. 44:793,
#: 1986) and approaches it ever more slowly: a random fill above this fraction of its region
#: is refused at once instead of searching for minutes (0.5 leaves room for the walls, next
#: to which the fill is sparser; at 0.5, 1000 disks take about 1 s).
RSA_MAX_FRACTION = 0.5

#: environment variables overriding the memory (RAM) and the disk limit, in bytes
MEMORY_ENV, DISK_ENV = "TPD_MEMORY_LIMIT", "TPD_DISK_LIMIT"

#: Taichi indexes fields with 32-bit integers: no field may hold more elements than this
TAICHI_MAX_ELEMENTS = 2 ** 31 - 1

#: contact pairs per particle assumed for the contact copies and the frame storage: 3 is the
#: hexagonal kissing number 6 with each pair stored once (a jammed 2-D packing has about 2)
PAIRS_PER_PARTICLE = 3


@dataclass
class Bed:
    """Initial particles. x: (N, dim) m; r: (N,) m; T: (N,) K; width, height: box size in m
    (x in [0, width], the vertical in [0, height]); depth: the y extent of a 3-D box (m),
    None in 2-D."""

    x: np.ndarray
    r: np.ndarray
    T: np.ndarray
    width: float
    height: float
    depth: float | None = None

    @property
    def dim(self) -> int:
        return 2 if self.depth is None else 3

    @property
    def extent(self) -> tuple:
        """Box edges (m): (width, height) in 2-D, (width, depth, height) in 3-D."""
        return (self.width, self.height) if self.depth is None else \
            (self.width, self.depth, self.height)

    @property
    def walls(self) -> tuple:
        """Wall coordinates (m), low and high along each axis: (0, W, 0, H) or
        (0, W, 0, D, 0, H), the order of :data:`tpd_taichi.scene.wall_names`."""
        out = []
        for e in self.extent:
            out += [0.0, float(e)]
        return tuple(out)


def build_bed(scene: Scene) -> Bed:
    """Generate the particles of a scene and check the packing.

    The memory the run will need is checked first (:func:`check_memory`): for a hex lattice
    and a random fill before any array is made, for a file once its size is known.

    Raises:
        SceneError: the box cannot hold the particles, the run would not fit in memory, a
            random fill is too dense, a file is malformed, or the initial packing overlaps or
            leaves the box.
    """
    p = scene.particles
    g = p.generate
    rng = np.random.default_rng(scene.seed)
    src = scene.source or "<dict>"
    keep = False
    where = f"{src}: particles"
    if g.kind == "hex":
        bed = _hex(scene, rng)
    elif g.kind in ("fcc", "hcp"):
        bed = _close_packed(scene, rng)
    elif g.kind == "random":
        bed = _random_fill(scene, rng) if scene.dimension == 2 else _random_fill_3d(scene, rng)
    else:
        bed, is_run = _from_file(scene)
        check_memory(scene, len(bed.r), bed.width, bed.height, float(bed.r.max()),
                     float(bed.r.mean()), "particles.generate.file")
        keep = g.overlaps == "keep" or (g.overlaps == "auto" and is_run)
        where = f"{src}: particles.generate.file ({g.file})"
    check_packing(bed, where, keep_up_to=scene.contact["max_overlap"] if keep else None)
    return bed


def _friction(scene: Scene) -> bool:
    """Whether the run keeps tangential spring histories (Mindlin with any friction)."""
    mu = [m.friction for m in scene.materials.values()]
    return TANGENTIAL[scene.contact["tangential"]].springs and max(mu, default=0.0) > 0


def estimate_memory(scene: Scene, n: int, width: float, height: float, r_max: float,
                    r_mean: float, capacity: int | None = None,
                    depth: float | None = None) -> dict:
    """Estimate the memory (bytes) a run of the scene with n particles allocates.

    Args:
        scene: the scene (neighbors.capacity and skin, the friction law).
        n: particle count. width, height: the box (m). r_max, r_mean: largest and mean
            radius (m), which set the neighbour cell edge 2 r_max + skin. capacity:
            neighbour slots per particle (default neighbors.capacity).

    Returns: dict of bytes per part and their sum ``total``, plus ``slots`` (n * capacity
    neighbour slots) and ``n_cells`` (cells in the grid); floats, so that absurd inputs give
    ``inf`` rather than an overflow. The parts:

    * ``particles``: the engine's per-particle fields (x, v, f: 2 f64 each; omega, tau, T,
      Q, r, m, 1/m, 1/I, 1/C; the material index; the wall spring histories (N, 4) with
      friction), the neighbour list's own (cell index, slot, order, counts, reference
      positions), the frozen-network integrators' vectors (explicit buffers, RKL2 ring, CG
      vectors) and the host copies (the bed, masses, a frame): about 40 f64 per particle;
    * ``neighbors``: the Verlet tables nbr and new_nbr (N x capacity i32) and, with
      friction, the spring histories xi and new_xi (N x capacity f64);
    * ``network``: the frozen contact network (CSR, at most N x capacity i32 + f64);
    * ``contacts``: the contact listing buffers (N capacity / 2 rows of 2 i32 + 5 f64) and
      one frame's host copy of the contacts (PAIRS_PER_PARTICLE N rows of 7 values);
    * ``cells``: the cell grid (two i32 per cell of edge 2 r_max + skin over the box);
    * ``copies``: the host buffer of the engine's largest group of fields copied at once, its
      Verlet history (nbr, count, reference positions and with friction the springs, per
      particle row; f64), ``copy_values`` long (its copy kernel indexes it with 32 bits).

    Frames and the time series go to the run file as they are made (see
    :func:`estimate_disk`). Taichi's own runtime (a few hundred MB) is not included.
    """
    cap = scene.neighbors["capacity"] if capacity is None else capacity
    fric = _friction(scene)
    n = float(n)
    cell = 2.0 * r_max + scene.neighbors["skin"] * r_mean
    with np.errstate(all="ignore"):
        ncx = max(1.0, float(np.floor(np.float64(width) / cell)))
        ncy = max(1.0, float(np.floor(np.float64(height) / cell)))
        if depth is not None:  # 3-D: the cells also stack along y, and springs are vectors
            ncy *= max(1.0, float(np.floor(np.float64(depth) / cell)))
    from .engine import bucket

    dim = 2 if depth is None else 3
    rows = float(bucket(int(n))) if math.isfinite(n) else n  # the engine's rows
    comp = 1 if dim == 2 else 3  # components of a tangential spring
    hist = cap + 1 + dim + ((cap + 2 * dim) * comp if fric else 0)  # values per particle row
    copy_values = rows * hist + 2
    if depth is not None and fric:
        cap = cap * 3
    parts = {
        "particles": n * (40 * 8 + (4 * 8 if fric else 0)),
        "neighbors": n * cap * (2 * 4 + (2 * 8 if fric else 0)),
        "network": n * cap * (4 + 8),
        "contacts": n * (cap / 2.0) * (2 * 4 + 5 * 8) + n * PAIRS_PER_PARTICLE * 7 * 8,
        "cells": 2 * 4 * ncx * ncy,
        "copies": 8 * copy_values,
    }
    return dict(parts, total=sum(parts.values()), slots=n * cap, n_cells=ncx * ncy,
                copy_values=copy_values)


def memory_limit() -> tuple[float, str]:
    """(bytes, where it comes from) of memory a run may use: the environment variable
    TPD_MEMORY_LIMIT (bytes) if set, else MemAvailable of /proc/meminfo, else the physical
    memory (os.sysconf SC_PHYS_PAGES * SC_PAGE_SIZE); inf when none can be read."""
    env = os.environ.get(MEMORY_ENV)
    if env:
        try:
            return float(env), f"{MEMORY_ENV}={env}"
        except ValueError:
            raise SceneError([f"{MEMORY_ENV}={env!r}: expected a number of bytes"]) from None
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024.0, "MemAvailable in /proc/meminfo"
    except (OSError, ValueError, IndexError):
        pass
    try:
        return (float(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")),
                "the physical memory")
    except (ValueError, OSError, AttributeError):
        return math.inf, "no limit known"


def _bytes(b: float) -> str:
    """A byte count for a message (decimal units)."""
    if not math.isfinite(b):
        return "an unbounded number of bytes"
    for unit, f in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if b >= f:
            return f"{b / f:.3g} {unit}"
    return f"{b:.0f} bytes"


def check_memory(scene: Scene, n: int, width: float, height: float, r_max: float,
                 r_mean: float, key: str, depth: float | None = None) -> dict:
    """Refuse a run that cannot be allocated: the :func:`estimate_memory` total above
    :func:`memory_limit`, or a field beyond Taichi's 32-bit indices. ``key`` names what sets
    the particle count (e.g. particles.generate.count). Returns the estimate.

    Raises:
        SceneError: naming the key (or neighbors.capacity / box.width when those dominate),
            the estimate and the limit.
    """
    src = scene.source or "<dict>"
    est = estimate_memory(scene, n, width, height, r_max, r_mean, depth=depth)
    cap = scene.neighbors["capacity"]
    limit, origin = memory_limit()
    if est["total"] > limit:
        names = ("particles", "neighbors", "network", "contacts", "cells", "copies")
        # the key to change: the box if the rest fits, the capacity if the default fits
        default_cap = NEIGHBOR_KEYS["capacity"].default
        if est["total"] - est["cells"] <= limit:
            where = "box.width"
        elif cap > default_cap and estimate_memory(scene, n, width, height, r_max, r_mean,
                                                   default_cap, depth)["total"] <= limit:
            where = "neighbors.capacity"
        else:
            where = key
        detail = ", ".join(f"{k} {_bytes(est[k])}" for k in names)
        raise SceneError([f"{src}: {where}: {n:.6g} particles with neighbors.capacity = {cap} "
                          f"in a box of {width:.4g} x {height:.4g} m need an estimated "
                          f"{_bytes(est['total'])} of memory ({detail}); expected at most "
                          f"{_bytes(limit)} ({origin}; set {MEMORY_ENV} in bytes to "
                          "override)"])
    problems = []
    if est["slots"] > TAICHI_MAX_ELEMENTS:
        problems.append(f"{src}: {key}: {n:.6g} particles x neighbors.capacity {cap} = "
                        f"{est['slots']:.3g} neighbour slots; expected at most 2^31 - 1 "
                        "(Taichi's 32-bit field indices): fewer particles or a smaller "
                        "neighbors.capacity")
    if est["slots"] <= TAICHI_MAX_ELEMENTS and est["copy_values"] > TAICHI_MAX_ELEMENTS:
        problems.append(f"{src}: {key}: {n:.6g} particles with neighbors.capacity {cap} hold "
                        f"{est['copy_values']:.3g} values of contact history, which the engine "
                        "copies in one buffer; expected at most 2^31 - 1 (its copy kernel's "
                        "32-bit indices): fewer particles or a smaller neighbors.capacity")
    if est["n_cells"] > TAICHI_MAX_ELEMENTS:
        problems.append(f"{src}: box.width: the box {width:.4g} x {height:.4g} m holds "
                        f"{est['n_cells']:.3g} neighbour cells of edge 2 r_max + skin; expected at "
                        "most 2^31 - 1 (Taichi's 32-bit field indices): a smaller box or larger "
                        "particles")
    if problems:
        raise SceneError(problems)
    return est


def estimate_disk(scene: Scene, n: int, r_min: float | None = None) -> dict:
    """Estimate the size (bytes) of the run file of a scene with n particles.

    ``frames``: the initial frame plus max(frames, 1) per stage (an upper bound for pack and
    load stages that converge early), each with x (2 f64), T (f64), the walls, v and omega
    when output.velocities, and with output.contacts PAIRS_PER_PARTICLE contact rows (2 i32 +
    5 f64) and one wall-contact row (2 i32 + 4 f64) per particle. ``series``: 23 f64 per
    sample, one every series_every steps: for pack and load up to max_time / dt_mech, for
    coupled heat duration / dt_mech, for frozen heat duration / time.dt_heat when that step
    is given. r_min (m) sets dt_mech = 'auto' (default: the scene's smallest radius).

    Returns: dict(frames, series, total, frame_bytes, n_frames, samples), floats.
    """
    out = scene.output
    per = n * 3 * 8 + 4 * 8
    if out["velocities"]:
        per += n * 3 * 8
    if out["contacts"]:
        per += n * PAIRS_PER_PARTICLE * (2 * 4 + 5 * 8) + n * (2 * 4 + 4 * 8)
    n_frames = 1 + sum(max(st.frames, 1) for st in scene.stages)
    t = scene.time
    if t["dt_mech"] == "auto":
        mat = scene.materials[scene.particles.material]
        r = r_min if r_min is not None else \
            (scene.particles.radius or 1.0) * (1.0 - scene.particles.radius_spread)
        dt_mech = t["mech_fraction"] * rayleigh_time(
            r, mat.density, mat.youngs_modulus * scene.contact["softening"], mat.poisson_ratio)
    else:
        dt_mech = float(t["dt_mech"])
    samples = 0.0
    for st in scene.stages:
        if st.kind in ("pack", "load"):
            steps = st.max_time / dt_mech
        elif st.mechanics == "coupled":
            steps = st.duration / dt_mech
        elif t["dt_heat"] != "auto":
            steps = st.duration / float(t["dt_heat"])
        else:
            steps = 0.0
        samples += steps / st.series_every
    parts = {"frames": float(n_frames) * per, "series": samples * 23 * 8}
    return dict(parts, total=sum(parts.values()), frame_bytes=float(per),
                n_frames=n_frames, samples=samples)


def disk_limit(directory) -> tuple[float, str]:
    """(bytes, where from) free for a run file under directory: TPD_DISK_LIMIT (bytes) if
    set, else shutil.disk_usage of the nearest existing parent of directory."""
    env = os.environ.get(DISK_ENV)
    if env:
        try:
            return float(env), f"{DISK_ENV}={env}"
        except ValueError:
            raise SceneError([f"{DISK_ENV}={env!r}: expected a number of bytes"]) from None
    p = Path(directory).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    try:
        return float(shutil.disk_usage(p).free), f"free on {p}"
    except OSError:
        return math.inf, "free space unknown"


def mechanical_step(scene: Scene, bed) -> tuple[float, float]:
    """(dt_mech, Rayleigh time) in s for a scene and its bed; refuses a step above the Rayleigh
    time of the smallest particle unless time.force (SceneError naming time.dt_mech)."""
    mat = scene.materials[scene.particles.material]
    r_min = float(bed.r.min()) if len(bed.r) else 1.0
    e_model = mat.youngs_modulus * scene.contact["softening"]  # the forces' modulus
    dt_r = rayleigh_time(r_min, mat.density, e_model, mat.poisson_ratio)
    t = scene.time
    dt = t["mech_fraction"] * dt_r if t["dt_mech"] == "auto" else float(t["dt_mech"])
    if dt > dt_r and not t["force"]:
        raise SceneError([f"{scene.source}: time.dt_mech: got {dt:.4g} s; expected <= the "
                          f"Rayleigh-wave time {dt_r:.4g} s (r = {r_min:.4g} m); set "
                          "time.force = true to run anyway"])
    return dt, dt_r


def contact_row(scene: Scene, tab: dict, idx, ma, mb) -> None:
    """Row idx of a pair or wall table (see :class:`~tpd_taichi.engine.Engine`) for materials
    ma, mb: E* of the forces (Pa, softened by contact.softening) and the real one (contact
    radii and conductances), (E*_model / E*_real)^(1/3), G* (Pa), the friction coefficient
    sqrt(mu_a mu_b), the normal law's damping coefficient calibrated to the restitution
    sqrt(e_a e_b) and the pair conductivity (W/(m K))."""
    soft = scene.contact["softening"]
    e = effective_modulus(ma.youngs_modulus, ma.poisson_ratio, mb.youngs_modulus,
                          mb.poisson_ratio)
    tab["E"][idx] = e * soft        # the forces' modulus
    tab["Er"][idx] = e              # the real one: contact radii and conductances
    tab["As"][idx] = soft ** (1.0 / 3.0)  # (E*_model / E*_real)^(1/3)
    tab["G"][idx] = soft * effective_shear_modulus(ma.shear_modulus, ma.poisson_ratio,
                                                   mb.shear_modulus, mb.poisson_ratio)
    tab["mu"][idx] = math.sqrt(ma.friction * mb.friction)
    e_rest = math.sqrt(ma.restitution * mb.restitution)
    tab["c"][idx] = resolve(NORMAL[scene.contact["normal"]].damping)(e_rest)
    tab["kh"][idx] = pair_conductivity(ma.conductivity, mb.conductivity)


TABLE_KEYS = ("E", "Er", "As", "G", "mu", "c", "kh")


@dataclass
class Model:
    """The static model of a scene, SI units: its bed and what the engine needs of it that a
    run does not change. Per particle: mass (kg; rho pi r^2 L for a cylinder, rho 4/3 pi r^3
    for a sphere), inertia (kg m^2; m r^2 / 2, 2 m r^2 / 5), heat capacity (J/K) and material
    index. pair: (materials, materials) and wall: (walls, materials) tables of
    :func:`contact_row`. friction: whether any contact keeps a tangential spring. dt_mech,
    dt_rayleigh (s): :func:`mechanical_step`. skin (m): the Verlet skin (neighbors.skin x mean
    radius)."""

    bed: Bed
    dim: int
    wall_names: list
    material_names: list
    mass: np.ndarray
    inertia: np.ndarray
    heat_capacity: np.ndarray
    mat: np.ndarray
    pair: dict
    wall: dict
    friction: bool
    dt_mech: float
    dt_rayleigh: float
    skin: float


def build_model(scene: Scene) -> Model:
    """The bed (:func:`build_bed`) and the static model of a validated scene (SceneError when
    the bed cannot be built or the mechanical step is above its limit)."""
    sc = scene
    bed = build_bed(sc)
    names = list(sc.materials)
    mats = [sc.materials[k] for k in names]
    n = len(bed.r)
    mat_p = sc.materials[sc.particles.material]
    dim = sc.dimension
    walls = wall_names(dim)
    if dim == 2:
        mass = mat_p.density * math.pi * bed.r ** 2 * sc.particles.length  # kg, rho pi r^2 L
        inertia = 0.5 * mass * bed.r ** 2                               # kg m^2, solid cylinder
    else:
        mass = mat_p.density * 4.0 / 3.0 * math.pi * bed.r ** 3          # kg, sphere
        inertia = 0.4 * mass * bed.r ** 2                               # kg m^2, solid sphere
    M = len(mats)
    pair = {k: np.zeros((M, M)) for k in TABLE_KEYS}
    for a, ma in enumerate(mats):
        for b, mb in enumerate(mats):
            contact_row(sc, pair, (a, b), ma, mb)
    wall = {k: np.zeros((2 * dim, M)) for k in TABLE_KEYS}
    for w, wn in enumerate(walls):
        mw = sc.materials[sc.walls[wn].material]
        for a, ma in enumerate(mats):
            contact_row(sc, wall, (w, a), ma, mw)
    friction = TANGENTIAL[sc.contact["tangential"]].springs and \
        (pair["mu"].max() > 0 or wall["mu"].max() > 0)
    dt, dt_r = mechanical_step(sc, bed)
    r_mean = float(bed.r.mean()) if n else 1.0
    return Model(bed=bed, dim=dim, wall_names=walls, material_names=names, mass=mass,
                 inertia=inertia, heat_capacity=mass * mat_p.heat_capacity,
                 mat=np.full(n, names.index(sc.particles.material), np.int32), pair=pair,
                 wall=wall, friction=bool(friction), dt_mech=dt, dt_rayleigh=dt_r,
                 skin=sc.neighbors["skin"] * r_mean)


def check_disk(scene: Scene, bed: Bed, directory=None) -> dict:
    """Refuse a run whose run file (:func:`estimate_disk`) would not fit in the free space of
    directory (default the scene's output.directory). Returns the estimate.

    Raises:
        SceneError: naming stages[k].frames (or stages[k].series_every), the estimate and
            the limit.
    """
    src = scene.source or "<dict>"
    directory = scene.output["directory"] if directory is None else directory
    n = len(bed.r)
    est = estimate_disk(scene, n, float(bed.r.min()) if n else None)
    limit, origin = disk_limit(directory)
    if est["total"] > limit:
        idx = range(len(scene.stages))
        if est["frames"] >= est["series"]:
            k = max(idx, key=lambda i: scene.stages[i].frames)
            key = f"stages[{k}].frames"
            what = (f"{est['n_frames']} frames of {_bytes(est['frame_bytes'])}, {n} particles"
                    f"{' with contacts' if scene.output['contacts'] else ''}")
        else:
            k = min(idx, key=lambda i: scene.stages[i].series_every)
            key = f"stages[{k}].series_every"
            what = (f"up to {est['samples']:.3g} time-series samples: max_time or duration / "
                    "step / series_every")
        raise SceneError([f"{src}: {key}: the run file would take an estimated "
                          f"{_bytes(est['total'])} ({what}); expected at most "
                          f"{_bytes(limit)} ({origin}; set {DISK_ENV} in bytes to override)"])
    return est


def _radii(scene: Scene, n: int, rng) -> np.ndarray:
    p = scene.particles
    if p.radius_spread == 0:
        return np.full(n, p.radius)
    return p.radius * (1.0 + p.radius_spread * rng.uniform(-1.0, 1.0, n))


def _hex(scene: Scene, rng) -> Bed:
    p, g, box = scene.particles, scene.particles.generate, scene.box
    n = g.nx * g.ny
    r_max = p.radius * (1.0 + p.radius_spread)
    s = g.spacing * 2.0 * r_max
    dy = s * math.sqrt(3.0) / 2.0
    width = box["width"] if box["width"] is not None else (g.nx + 0.5) * s
    top = s / 2 + (g.ny - 1) * dy + s / 2
    height = box["height"] if box["height"] is not None else top + 0.1 * top
    if not (math.isfinite(width) and math.isfinite(height) and math.isfinite(top)):
        raise SceneError([f"{scene.source}: particles.generate.spacing: a hex lattice of "
                          f"{g.nx} x {g.ny} at a spacing of {g.spacing:g} largest diameters "
                          f"({s:.4g} m) spans {(g.nx + 0.5) * s:.4g} x {top:.4g} m; expected a "
                          "finite box (smaller particles.radius, spacing, nx or ny)"])
    problems = []
    if width < (g.nx + 0.5) * s * (1 - 1e-12):
        problems.append(f"{scene.source}: box.width: got {width!r}; expected >= {(g.nx + 0.5) * s:.6g}"
                        f" m to hold {g.nx} hex columns at spacing {g.spacing}")
    if height < top * (1 - 1e-12):
        problems.append(f"{scene.source}: box.height: got {height!r}; expected >= {top:.6g} m to "
                        f"hold {g.ny} hex rows")
    if problems:
        raise SceneError(problems)
    check_memory(scene, n, width, height, r_max, p.radius, "particles.generate.nx")
    r = _radii(scene, n, rng)
    col = np.tile(np.arange(g.nx), g.ny)
    row = np.repeat(np.arange(g.ny), g.nx)
    x = np.stack([s / 2 + col * s + (row % 2) * s / 2, s / 2 + row * dy], axis=1)
    # Jitter stays inside the free gap, so no two particles overlap and none touches a wall.
    amp = g.jitter * max(s - 2.0 * r_max, 0.0) / 2.0
    if amp > 0:
        ang = rng.uniform(0, 2 * np.pi, n)
        rad = amp * np.sqrt(rng.uniform(0, 1, n))
        x += np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)
    T = np.full(n, p.initial_temperature)
    return Bed(x, r, T, float(width), float(height))


def _lattice_box(scene: Scene, need, s: float, what: str) -> tuple[float, float, float]:
    """(width, depth, height) in m of the box of a 3-D lattice: the scene's, or else what the
    lattice spans (need: width, depth, height in m), the height with 10 % room above.
    SceneError when it is not finite, or naming every box key too small to hold it (s: the
    centre spacing in m, what: the lattice's name)."""
    g, box = scene.particles.generate, scene.box
    need_w, need_d, top = need
    width = box["width"] if box["width"] is not None else need_w
    depth = box["depth"] if box.get("depth") is not None else need_d
    height = box["height"] if box["height"] is not None else top + 0.1 * top
    if not all(math.isfinite(v) for v in (width, depth, height, top)):
        raise SceneError([f"{scene.source}: particles.generate.spacing: an {what} lattice of "
                          f"{g.nx} x {g.ny} x {g.nz} at spacing {s:.4g} m is not a finite box"])
    problems = []
    for key, got, lim, held in (("box.width", width, need_w, f"{g.nx} spheres per row"),
                                ("box.depth", depth, need_d, f"{g.ny} rows per layer"),
                                ("box.height", height, top, f"{g.nz} layers")):
        if not got >= lim * (1 - 1e-12):
            problems.append(f"{scene.source}: {key}: got {got!r}; expected >= {lim:.6g} m to "
                            f"hold {held} of the {what} lattice at spacing {g.spacing}")
    if problems:
        raise SceneError(problems)
    return width, depth, height


def _jitter_ball(x: np.ndarray, amp: float, rng) -> None:
    """Move each 3-D centre (in place) by a random vector uniform in a ball of radius amp (m):
    a uniform direction and a radius amp u^(1/3)."""
    if amp > 0:
        v = rng.normal(size=x.shape)
        v /= np.linalg.norm(v, axis=1)[:, None]
        x += v * (amp * np.cbrt(rng.uniform(0, 1, len(x))))[:, None]


def _close_packed(scene: Scene, rng) -> Bed:
    """A 3-D close-packed lattice of spheres: nz layers of triangular (hexagonal) layers of
    ny rows of nx spheres, stacked ABC (fcc) or ABAB (hcp); the centre spacing is s =
    spacing * the largest diameter, rows sqrt(3)/2 s apart, layers sqrt(2/3) s apart. The
    jitter moves each centre by at most jitter * (s - 2 r_max) / 2 (a uniform ball), so no two
    spheres overlap and none touches a wall."""
    p, g = scene.particles, scene.particles.generate
    if g.kind == "fcc" and g.layers == "square":
        return _fcc_square(scene, rng)
    nx, ny, nz = g.nx, g.ny, g.nz
    n = nx * ny * nz
    r_max = p.radius * (1.0 + p.radius_spread)
    s = g.spacing * 2.0 * r_max
    dy, dz = s * math.sqrt(3.0) / 2.0, s * math.sqrt(2.0 / 3.0)
    need_w = (nx + 1.0) * s                                   # row and layer offsets
    need_d = s + (ny - 1) * dy + s / math.sqrt(3.0)
    top = s + (nz - 1) * dz
    width, depth, height = _lattice_box(scene, (need_w, need_d, top), s, g.kind)
    check_memory(scene, n, width, height, r_max, p.radius, "particles.generate.nx",
                 depth=depth)
    r = _radii(scene, n, rng)
    i = np.tile(np.arange(nx), ny * nz)
    j = np.tile(np.repeat(np.arange(ny), nx), nz)
    k = np.repeat(np.arange(nz), nx * ny)
    layer = k % 3 if g.kind == "fcc" else k % 2           # A, B, C (fcc) or A, B (hcp)
    # the hollow sites of a triangular layer: B at (s/2, dy/3), C at (s, 2 dy/3) = (0, 2 dy/3)
    x = np.stack([s / 2 + i * s + (j % 2) * s / 2 + (layer == 1) * s / 2,
                  s / 2 + j * dy + layer * dy / 3.0,
                  s / 2 + k * dz], axis=1)
    _jitter_ball(x, g.jitter * max(s - 2.0 * r_max, 0.0) / 2.0, rng)
    T = np.full(n, p.initial_temperature)
    return Bed(x, r, T, float(width), float(height), float(depth))


def _fcc_square(scene: Scene, rng) -> Bed:
    """fcc with its (100) planes horizontal: square layers of nx x ny spheres at spacing s and
    (nx - 1) x (ny - 1) spheres offset by (s/2, s/2), in turn, s / sqrt(2) apart; every sphere
    of an offset layer sits in the hollow of four below, and the box of nx s x ny s fits the
    full layers exactly, so the crystal cannot slide sideways (12 neighbours at s)."""
    p, g = scene.particles, scene.particles.generate
    nx, ny, nz = g.nx, g.ny, g.nz
    r_max = p.radius * (1.0 + p.radius_spread)
    s = g.spacing * 2.0 * r_max
    dz = s / math.sqrt(2.0)
    width, depth, height = _lattice_box(scene, (nx * s, ny * s, s + (nz - 1) * dz), s,
                                        "square-layer fcc")
    full, offset = nx * ny, max(nx - 1, 0) * max(ny - 1, 0)
    n = sum(full if k % 2 == 0 else offset for k in range(nz))
    check_memory(scene, n, width, height, r_max, p.radius, "particles.generate.nx", depth=depth)
    pts = []
    for k in range(nz):
        cx, cy, off = (nx, ny, 0.0) if k % 2 == 0 else (nx - 1, ny - 1, s / 2)
        i, j = np.meshgrid(np.arange(cx), np.arange(cy), indexing="xy")
        pts.append(np.stack([s / 2 + off + i.ravel() * s, s / 2 + off + j.ravel() * s,
                             np.full(i.size, s / 2 + k * dz)], axis=1))
    x = np.concatenate(pts)
    r = _radii(scene, n, rng)
    _jitter_ball(x, g.jitter * max(s - 2.0 * r_max, 0.0) / 2.0, rng)
    return Bed(x, r, np.full(n, p.initial_temperature), float(width), float(height),
               float(depth))


RSA_MAX_FRACTION_3D = 0.35  # random sequential addition of spheres jams near 0.38


def _rsa(r, widths, fh: float, rng) -> tuple[np.ndarray, int]:
    """Random sequential addition (Widom 1966) of non-overlapping disks or spheres of radii r
    (m) into [0, widths...] x [0, fh] (the vertical last), in the order of r: candidate centres
    are drawn uniformly and the first that overlaps no placed particle is kept. Candidates are
    drawn in batches (NumPy), the batch growing while a particle finds no room, and tested one
    by one, up to the first free one, against the particles in the neighbouring cells of a
    grid of edge 2 r_max (plain Python floats: a candidate needs tens of tests, and testing
    whole batches with NumPy cost more in calls than in arithmetic: `tpd validate
    scenes/packed_bed_3d.toml`, 20 000 spheres, took 27.5 s that way and 8.8 s this way,
    placing them at the same points). At most 200 n + 1000 candidates in all. Returns (the
    placed centres (placed, dim) in m, how many were placed)."""
    n, d = len(r), len(widths) + 1
    r = np.asarray(r, np.float64)
    rl = r.tolist()
    cs = 2.0 * float(r.max())
    nc = np.array([max(int(w / cs), 1) for w in (*widths, fh)])
    ncl = nc.tolist()
    stride = np.cumprod(np.concatenate(([1], nc[:-1])))
    sl = stride.tolist()
    # the cell itself first, then those sharing a face, an edge, a corner: a rejected candidate
    # (most of them, near the end of a dense fill) is usually rejected by its own cell
    offs = sorted(itertools.product((-1, 0, 1), repeat=d), key=lambda o: sum(map(abs, o)))
    deltas = [sum(o * s for o, s in zip(off, sl)) for off in offs]  # an inner cell's neighbours

    def near_edge(ce: list) -> list:
        """The ids of the neighbour cells (itself included) of a cell on the grid's edge."""
        out = []
        for off in offs:
            w = [v + o for v, o in zip(ce, off)]
            if all(0 <= a < m for a, m in zip(w, ncl)):
                out.append(sum(a * s for a, s in zip(w, sl)))
        return out

    edge: dict[int, list] = {}            # near_edge of the edge cells met so far
    members: dict[int, list] = {}         # particle ids per occupied cell
    pos: list = []                        # the placed centres
    lo = np.zeros(d)
    placed, drawn, budget, batch = 0, 0, 200 * n + 1000, 8
    while placed < n and drawn < budget:
        ri = r[placed]
        rf = rl[placed]
        k = int(min(batch, budget - drawn))
        hi = np.array([w - ri for w in widths] + [max(fh - ri, ri)])
        lo[:] = ri
        c = lo + (hi - lo) * rng.random((k, d))                         # (k, d)
        drawn += k
        cell = np.minimum((c / cs).astype(np.int64), nc - 1)
        cl, cids = c.tolist(), (cell * stride).sum(axis=1).tolist()
        inner = np.all((cell > 0) & (cell < nc - 1), axis=1).tolist()
        q = -1
        for t in range(k):
            cid = cids[t]
            if inner[t]:
                ids = [cid + dl for dl in deltas]
            else:
                ids = edge.get(cid)
                if ids is None:
                    ids = edge[cid] = near_edge(cell[t].tolist())
            ct = cl[t]
            free = True
            for cj in ids:
                for j in members.get(cj, ()):
                    pj = pos[j]
                    rs = rf + rl[j]
                    if d == 3:
                        a0, a1, a2 = pj[0] - ct[0], pj[1] - ct[1], pj[2] - ct[2]
                        dd = a0 * a0 + a1 * a1 + a2 * a2
                    else:
                        a0, a1 = pj[0] - ct[0], pj[1] - ct[1]
                        dd = a0 * a0 + a1 * a1
                    if dd < rs * rs:
                        free = False
                        break
                if not free:
                    break
            if free:
                q = t
                break
        if q < 0:
            batch = min(2 * batch, 1024)
            continue
        drawn -= k - q - 1          # the candidates after the kept one were not needed
        pos.append(cl[q])
        members.setdefault(cids[q], []).append(placed)
        placed += 1
        batch = int(min(max(8, 2 * (q + 1)), 1024))  # about twice what this one needed
    return np.array(pos, np.float64).reshape(placed, d), placed


def _random_fill_3d(scene: Scene, rng) -> Bed:
    """Random sequential addition of non-overlapping spheres into
    [0, W] x [0, D] x [0, fill_height]."""
    p, g, box = scene.particles, scene.particles.generate, scene.box
    W, D, H = box["width"], box["depth"], box["height"]
    fh = g.fill_height or H
    n = g.count
    check_memory(scene, n, W, H, p.radius * (1.0 + p.radius_spread), p.radius,
                 "particles.generate.count", depth=D)
    r = _radii(scene, n, rng)
    with np.errstate(over="ignore"):
        phi = float(4.0 / 3.0 * np.pi * np.sum(r ** 3)) / (W * D * fh)
    if not phi <= RSA_MAX_FRACTION_3D:
        raise SceneError([f"{scene.source}: particles.generate.count: {n} spheres of radius "
                          f"{p.radius:.4g} m fill a volume fraction {phi:.3g} of the region "
                          f"{W:.4g} x {D:.4g} x {fh:.4g} m; expected <= {RSA_MAX_FRACTION_3D}: "
                          "random sequential addition jams near 0.38 in 3-D, so use fewer "
                          "particles, a larger box or fill_height, or kind = 'fcc'"])
    x, placed = _rsa(r, (W, D), fh, rng)
    if placed < n:
        raise SceneError([f"{scene.source}: particles.generate.count: could only place {placed} of "
                          f"{n} spheres in {W:g} x {D:g} x {fh:g} m; enlarge the box or fill_height"])
    return Bed(x, r, np.full(n, p.initial_temperature), float(W), float(H), float(D))


def _random_fill(scene: Scene, rng) -> Bed:
    """Random sequential addition of non-overlapping disks into [0, W] x [0, fill_height]."""
    p, g, box = scene.particles, scene.particles.generate, scene.box
    W, H = box["width"], box["height"]
    fh = g.fill_height or H
    n = g.count
    check_memory(scene, n, W, H, p.radius * (1.0 + p.radius_spread), p.radius,
                 "particles.generate.count")
    r = _radii(scene, n, rng)
    with np.errstate(over="ignore"):
        phi = float(np.pi * np.sum(r * r)) / (W * fh)
    if not phi <= RSA_MAX_FRACTION:
        raise SceneError([f"{scene.source}: particles.generate.count: {n} particles of radius "
                          f"{p.radius:.4g} m cover an area fraction {phi:.3g} of the fill region "
                          f"{W:.4g} x {fh:.4g} m (sum pi r^2 / (box.width * fill_height)); "
                          f"expected <= {RSA_MAX_FRACTION}: random sequential addition jams "
                          "near 0.547 in 2-D, so use fewer particles, a larger box.width or "
                          "fill_height, or kind = 'hex'"])
    x, placed = _rsa(r, (W,), fh, rng)
    if placed < n:
        raise SceneError([f"{scene.source}: particles.generate.count: could only place {placed} of "
                          f"{n} particles in {W:g} x {fh:g} m; enlarge the box or fill_height"])
    return Bed(x, r, np.full(n, p.initial_temperature), float(W), float(H))


def _from_file(scene: Scene) -> Bed:
    g, box, p = scene.particles.generate, scene.box, scene.particles
    path = g.file
    key = f"{scene.source}: particles.generate.file ({path})"
    W, H = float(box["width"]), float(box["height"])
    dim = scene.dimension
    D = float(box["depth"]) if dim == 3 else None

    def fits(n):  # before the arrays are read: the per-particle memory of n particles
        check_memory(scene, n, W, H, math.inf, math.inf, "particles.generate.file")

    try:
        is_run = False
        if path.lower().endswith((".h5", ".hdf5")):
            x, r, T, is_run = _read_h5(path, fits, dim)
        else:
            x, r, T = _read_csv(path, dim)
    except (OSError, ValueError, KeyError) as e:
        raise SceneError([f"{key}: {e}"]) from None
    x, r = np.asarray(x, float), np.asarray(r, float).reshape(-1)
    if x.ndim != 2 or x.shape[1] != dim or len(x) != len(r) or len(r) == 0 or \
            (T is not None and np.asarray(T).reshape(-1).shape != r.shape):
        raise SceneError([f"{key}: expected x of shape (N, {dim}) (or x, y"
                          f"{', z' if dim == 3 else ''} of length N) for dimension = {dim}, r and "
                          f"optional T of length N >= 1; got x {x.shape}, r {r.shape}"
                          + ("" if T is None else f", T {np.asarray(T).shape}")])
    if T is None:
        T = np.full(len(r), p.initial_temperature)
    T = np.asarray(T, float).reshape(-1)
    bad = ~np.isfinite(x).all(axis=1) | ~np.isfinite(r) | (r <= 0) | ~np.isfinite(T) | (T <= 0)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise SceneError([f"{key}: row {i}: non-finite or non-positive value (x={x[i].tolist()}, "
                          f"r={r[i]}, T={T[i]}); expected finite x, y and r > 0, T > 0 K"])
    return Bed(x, r, T, W, H, D), is_run


CSV_HEADER = "x,y,r[,T]"
CSV_HEADER_3D = "x,y,z,r[,T]"


def _read_csv(path, dim: int = 2):
    """(x (N, dim), r, T or None) of a CSV with the header x,y,r[,T] (3-D: x,y,z,r[,T]; any
    order and case; a UTF-8 byte-order mark is skipped; blank lines are ignored). ValueError
    names the line and the column of a bad value."""
    CSV_HEADER = globals()["CSV_HEADER"] if dim == 2 else CSV_HEADER_3D  # noqa: N806
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.reader(fh)
            try:
                rows = list(reader)
            except csv.Error as e:
                raise ValueError(f"line {reader.line_num}: not readable as CSV ({e}); expected a "
                                 f"header {CSV_HEADER} and one row of numbers per particle") \
                    from None
    except UnicodeDecodeError as e:
        raise ValueError(f"not a UTF-8 text file (byte {e.start}: {e.reason}); expected a CSV "
                         f"with the header {CSV_HEADER} (or an .h5 / .hdf5 file)") from None
    while rows and not any(c.strip() for c in rows[0]):
        rows.pop(0)
    if not rows:
        raise ValueError(f"empty file; expected a header {CSV_HEADER} and one row per particle")
    head = [h.strip().lower() for h in rows[0]]
    for need in ("x", "y", "r") + (("z",) if dim == 3 else ()):
        if need not in head:
            raise ValueError(f"header {rows[0]} lacks column {need!r}; expected {CSV_HEADER}"
                             + (" (dimension = 3 needs z)" if need == "z" else ""))
    cols = [c for c in ("x", "y", "z", "r", "t") if c in head and (c != "z" or dim == 3)]
    for c in cols:
        if head.count(c) > 1:
            raise ValueError(f"header {rows[0]} has column {c!r} {head.count(c)} times; "
                             f"expected each of {CSV_HEADER} once")
    idx = {c: head.index(c) for c in cols}
    need = max(idx.values()) + 1
    data = []
    for n, row in enumerate(rows[1:], start=2):
        if not any(c.strip() for c in row):
            continue
        if len(row) < need:
            raise ValueError(f"line {n}: {len(row)} field(s) {row!r}; expected {need} (header "
                             f"{','.join(rows[0])})")
        vals = []
        for c in cols:
            try:
                vals.append(float(row[idx[c]]))
            except ValueError:
                name = "T" if c == "t" else c
                raise ValueError(f"line {n}, column {name!r}: {row[idx[c]]!r} is not a number "
                                 f"(row {row!r})") from None
        data.append(vals)
    if not data:
        raise ValueError("no particle rows after the header")
    a = np.array(data, dtype=float)
    get = {c: a[:, k] for k, c in enumerate(cols)}
    x = np.stack([get["x"], get["y"]] + ([get["z"]] if dim == 3 else []), axis=1)
    return x, get["r"], get.get("t")


def _dataset(group, name: str, prefix: str = ""):
    """A numeric dataset of an HDF5 group, or ValueError naming it and what it holds."""
    import h5py

    obj = group.get(name)
    full = prefix + name
    if obj is None:
        raise ValueError(f"dataset {full!r} is missing; expected datasets x, y, r[, T] (or x "
                         "of shape (N, 2)), or a tpd run file")
    if not isinstance(obj, h5py.Dataset):
        raise ValueError(f"{full!r} is a {type(obj).__name__.lower()}, not a dataset; expected "
                         "an array of numbers")
    if obj.dtype.kind not in "iuf":
        what = "compound records" if obj.dtype.names else f"dtype {obj.dtype}"
        raise ValueError(f"dataset {full!r} holds {what}; expected numbers (integer or float)")
    return obj


def _read_h5(path, fits=None, dim: int = 2):
    """(x (N, 2), r, T or None, is_run) of an HDF5 file: datasets x, y, r[, T] (or x of shape
    (N, 2)), or a tpd run file's last frame. Shapes and types are checked before reading;
    ``fits(N)`` is called before the arrays are read (e.g. :func:`check_memory`)."""
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise ValueError(f"cannot be opened as HDF5 ({e}); expected an HDF5 file with "
                         f"datasets x, y, r[, T] or a tpd run file") from None
    with f:
        if "frames" in f and "particles" in f:  # a tpd run file: its last frame
            frames = f["frames"]
            names = sorted(frames.keys()) if isinstance(frames, h5py.Group) else []
            if not names:
                raise ValueError("run file has no frames")
            pre = f"frames/{names[-1]}/"
            fr = frames[names[-1]]
            if not isinstance(fr, h5py.Group):
                raise ValueError(f"{pre[:-1]!r} is not a group; expected a run-file frame")
            ds = {"x": _dataset(fr, "x", pre), "r": _dataset(f, "particles/r"),
                  "T": _dataset(fr, "T", pre)}
            n = ds["r"].shape[0] if ds["r"].ndim == 1 else -1
            want = {"x": (n, dim), "r": (n,), "T": (n,)}
            full = {"x": pre + "x", "r": "particles/r", "T": pre + "T"}
            is_run = True
        else:
            ds = {k: _dataset(f, k) for k in ("x", "r")}
            if ds["x"].ndim == 1:
                ds["y"] = _dataset(f, "y")
                if dim == 3:
                    ds["z"] = _dataset(f, "z")
            if "T" in f:
                ds["T"] = _dataset(f, "T")
            n = ds["r"].shape[0] if ds["r"].ndim == 1 else -1
            want = {"x": (n,) if "y" in ds else (n, dim), "y": (n,), "z": (n,), "r": (n,),
                    "T": (n,)}
            full = {k: k for k in ds}
            is_run = False
        for k, d in ds.items():
            if d.shape != want[k] or n < 1:
                shapes = ", ".join(f"{full[j]} {e.shape}" for j, e in ds.items())
                raise ValueError(f"dataset {full[k]!r} has shape {d.shape}; expected "
                                 f"{f'(N, {dim})' if want[k][1:] else '(N,)'} with N >= 1 "
                                 f"particles, the length of r (got {shapes})")
        if fits is not None:
            fits(n)
        arr = {k: np.asarray(d[()], dtype=float) for k, d in ds.items()}
    x = arr["x"] if arr["x"].ndim == 2 else \
        np.stack([arr["x"], arr["y"]] + ([arr["z"]] if dim == 3 else []), axis=1)
    return x, arr["r"], arr.get("T"), is_run


def find_pairs(x: np.ndarray, r: np.ndarray, margin: float = 0.0):
    """All pairs i < j with |x_i - x_j| < r_i + r_j + margin (sweep and prune along x).

    Args:
        x: (N, 2) positions in m. r: (N,) radii in m. margin: extra gap in m.

    Returns:
        (i, j) int arrays, i < j, sorted lexicographically.
    """
    n = len(r)
    if n < 2:
        return np.zeros(0, int), np.zeros(0, int)
    order = np.argsort(x[:, 0], kind="stable")
    xs, rs = x[order], r[order]
    reach = 2.0 * rs.max() + margin
    ii, jj = [], []
    for k in range(1, n):
        dx = xs[k:, 0] - xs[:-k, 0]
        if not (dx < reach).any():
            break
        d2 = np.sum((xs[k:] - xs[:-k]) ** 2, axis=1)
        hit = d2 < (rs[k:] + rs[:-k] + margin) ** 2
        a = np.flatnonzero(hit)
        ii.append(order[a])
        jj.append(order[a + k])
    if not ii:
        return np.zeros(0, int), np.zeros(0, int)
    i, j = np.concatenate(ii), np.concatenate(jj)
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    s = np.lexsort((hi, lo))
    return lo[s], hi[s]


def wall_overlaps(x: np.ndarray, r: np.ndarray, walls) -> np.ndarray:
    """(N, 2 dim) overlap (m) of each particle with each wall at walls = (low_0, high_0,
    low_1, high_1, ...) (m), e.g. (x_left, x_right, y_bottom, y_top) in 2-D; negative values
    are gaps."""
    cols = []
    for a in range(x.shape[1]):
        cols += [x[:, a] - walls[2 * a], walls[2 * a + 1] - x[:, a]]
    return r[:, None] - np.stack(cols, axis=1)


def pair_overlaps(x: np.ndarray, r: np.ndarray, i, j) -> np.ndarray:
    """Overlap r_i + r_j - |x_i - x_j| (m) of the pairs (i, j); negative values are gaps."""
    return r[i] + r[j] - np.linalg.norm(x[i] - x[j], axis=1)


def check_packing(bed: Bed, source: str, tol: float = 1e-9,
                  keep_up_to: float | None = None) -> None:
    """Refuse overlapping particles or particles outside the box (SceneError naming them);
    source prefixes each message (file and key).

    With keep_up_to (a fraction of the radius, e.g. contact.max_overlap), the bed is a
    compressed state (a restart): overlaps with particles and walls are kept unless they exceed
    that fraction of the smaller radius.
    """
    x, r = bed.x, bed.r
    problems = []
    lim = (keep_up_to if keep_up_to is not None else 0.0) * r + tol * r
    depth = wall_overlaps(x, r, bed.walls)                       # one column per wall
    into = depth - lim[:, None]                                  # > 0: too far into a wall
    out = (into > 0).any(axis=1)
    how = "beyond the allowed overlap" if keep_up_to is not None else "outside the box"
    for i in np.flatnonzero(out)[:5]:
        w = int(np.argmax(into[i]))
        names = wall_names(bed.dim)
        at = ", ".join(f"{v:.9g}" for v in x[i])
        box = " x ".join(f"0..{e:.6g}" for e in bed.extent)
        problems.append(f"{source}: particle {i} at ({at}) m with "
                        f"r = {r[i]:.6g} m reaches {depth[i, w]:.3g} m into the "
                        f"{names[w]} wall ({how}; box {box} m)")
    if out.sum() > 5:
        problems.append(f"{source}: {int(out.sum()) - 5} more particles {how}")
    i, j = find_pairs(x, r, margin=-tol * float(r.min()) if len(r) else 0.0)
    if keep_up_to is not None and len(i):
        bad = pair_overlaps(x, r, i, j) > keep_up_to * np.minimum(r[i], r[j])
        i, j = i[bad], j[bad]
    expect = (f"expected at most {keep_up_to:g} of the smaller radius (contact.max_overlap)"
              if keep_up_to is not None else "expected no overlap (a compressed state such as a "
              "restart needs particles.generate.overlaps = 'keep')")
    for a, b in list(zip(i, j))[:5]:
        d = float(np.linalg.norm(x[a] - x[b]))
        problems.append(f"{source}: particles {a} and {b} overlap by "
                        f"{r[a] + r[b] - d:.3g} m in the initial packing (distance {d:.6g} m, "
                        f"radii {r[a]:.6g} and {r[b]:.6g} m); {expect}")
    if len(i) > 5:
        problems.append(f"{source}: {len(i) - 5} more overlapping pairs")
    if problems:
        raise SceneError(problems)
