"""Shared fixtures and scene builders for the tpd_taichi test suite.

Taichi is initialised once per session on the CPU (f64). Scenes are built from dicts with
:func:`make_scene`; particles can be given explicitly with :func:`particle_scene`, which writes
a CSV (x, y, r, T) to a temporary folder (the initial packing must not overlap: overlaps for
contact tests are created afterwards with ``Simulation.set_state``).
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
from pathlib import Path

import numpy as np
import pytest

import tpd_taichi
from tpd_taichi import runtime

try:  # the TOML reader the tests use: the standard library's from Python 3.11, else tomli
    import tomllib
except ModuleNotFoundError:  # Python 3.10 (pyproject.toml installs tomli there)
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]

# The suite compiles its kernels without Taichi's control-flow-graph optimisation pass (store
# forwarding and dead-store elimination across a kernel): the suite is mostly compilation,
# and this halves it (the fast set with a cold kernel cache on the 2-core machine: 22 min 46 s
# -> 10 min 12 s; quickstart --max-steps 10: 17-20 s -> 9-10 s) at an equal run speed (20k
# cylinders, 1 thread: 1.31e7 particle-steps/s either way). It also compiles them without
# Taichi's "advanced" IR optimisations (LLVM's own -O3 still runs on every kernel): four
# physics files (test_3d, test_law_matrix, test_heat_balance, test_resume: 58 tests), one
# process, empty kernel cache, alternating: 166 and 157 s with them, 98 and 125 s without
# (24 Dec 2026); the kernels then run slower in 2-D (vs_lammps's 20k bed, 1 thread: 62 -> 78
# ns per particle-step) and alike in 3-D (182 and 181 ns), which the suite's short runs do
# not feel. The arithmetic moves in the last bits (fast-math contractions follow the IR),
# so the suite's results agree with a user's run to tolerance, not bit for bit: every
# comparison within the suite compiles both sides alike, and the README test runs its
# quickstart commands (whose figures the README quotes) without them, only the commands it
# shortens (the LAMMPS comparison, the runs on other scenes) with them (see
# tests/test_readme.py).
# A variable the user set is left alone; TPD_TEST_SET_ENV names those this file set (read
# by suite_only_env() in this process, the xdist workers and any later import of this file).
TEST_ENV = {"TI_CFG_OPTIMIZATION": "0", "TI_ADVANCED_OPTIMIZATION": "0"}
if "TPD_TEST_SET_ENV" not in os.environ:
    os.environ["TPD_TEST_SET_ENV"] = ",".join(k for k in TEST_ENV if k not in os.environ)
    for _k, _v in TEST_ENV.items():
        os.environ.setdefault(_k, _v)


def _trim_field_tracebacks() -> None:
    """Taichi keeps the Python stack of every field's declaration (for its message about a
    field never placed): the whole stack, formatted with Python 3.11's caret lines, at each
    of the suite's thousands of fields. Under pytest the stack is some 60 frames deep: 1.5 s
    of 43 s for test_heat_balance and test_law_matrix (1 608 fields, empty kernel cache).
    The suite keeps the innermost frames only (where the field was declared); programs are
    not changed."""
    import traceback

    from taichi.lang import _ndarray, impl, matrix, snode, util

    def get_traceback(stacklevel=1):
        s = traceback.extract_stack(limit=8 + stacklevel)[: -1 - stacklevel]
        return "".join(traceback.format_list(s))

    orig = util.get_traceback
    if getattr(orig, "_tpd_trimmed", False):
        return
    get_traceback._tpd_trimmed = True
    for m in (impl, matrix, _ndarray, snode, util):
        if getattr(m, "get_traceback", None) is orig:
            m.get_traceback = get_traceback


def suite_only_env() -> list[str]:
    """The environment variables set by this suite, not by the user (see TEST_ENV)."""
    return [k for k in os.environ.get("TPD_TEST_SET_ENV", "").split(",") if k]

# 304 stainless steel (the ss304 preset, written out so the tests do not depend on it)
SS304 = dict(density=8000.0, youngs_modulus=193e9, poisson_ratio=0.29, friction=0.3,
             restitution=0.6, conductivity=16.2, heat_capacity=500.0)
R0 = 1.5875e-3   # m, d = 1/8 in
L0 = 6.35e-3     # m


# The longest file first: with the files spread over workers (pytest-xdist, --dist loadfile in
# pyproject's addopts) a file that starts last sets the wall time of the whole run. xdist
# hands the files out in this order only with --no-loadscope-reorder (addopts): by default
# (since xdist 3.5) it sorts them by their number of tests, which put this file's two tests
# last: it started at 189 s of a 392 s run and the other worker idled for its last 167 s.
FIRST = ("test_readme.py",)


def pytest_collection_modifyitems(session, config, items):
    items.sort(key=lambda item: item.path.name not in FIRST)   # stable: the rest keep order


@pytest.fixture(scope="module", autouse=True)
def taichi_cpu():
    """Initialise Taichi for each test module (CPU, f64) and drop its state afterwards: a
    process holds a limited number of Taichi SNode trees, and the whole suite in one process
    builds hundreds of Simulations (compiled kernels come back from the offline cache)."""
    _trim_field_tracebacks()  # here, not at import: xdist's controller never imports Taichi
    arch = runtime.init("cpu")
    yield arch
    runtime.reset()


def deep_update(d: dict, changes: dict) -> dict:
    """Apply dotted-key overrides ``{"a.b": v}`` to a nested dict (in place); returns d."""
    for dotted, value in changes.items():
        parts = dotted.split(".")
        t = d
        for p in parts[:-1]:
            t = t.setdefault(p, {})
        t[parts[-1]] = value
    return d


BASE_SCENE = {
    "name": "test",
    "dimension": 2,
    "seed": 1,
    "materials": {"steel": {"preset": "ss304", "restitution": 0.3}},
    "particles": {"material": "steel", "radius": R0, "length": L0,
                  "initial_temperature": 300.0,
                  "generate": {"kind": "hex", "nx": 4, "ny": 3, "spacing": 1.002,
                               "jitter": 0.5}},
    "walls": {"bottom": {"thermal": "fixed", "temperature": 350.0}},
    "stages": [{"kind": "pack", "max_time": 0.01, "damping": 200.0},
               {"kind": "heat", "mechanics": "frozen", "duration": 100.0, "frames": 2}],
}


def make_scene(overrides: dict | None = None, **kw) -> dict:
    """A valid scene dict (small hex bed); ``overrides`` (and kw) are dotted keys."""
    d = copy.deepcopy(BASE_SCENE)
    deep_update(d, dict(overrides or {}, **kw))
    return d


def write_particles(path: Path, x, r, T=None) -> Path:
    """Write a particle CSV (header x,y,r[,T], or x,y,z,r[,T] for (N, 3) positions)."""
    x = np.asarray(x, float)
    r = np.asarray(r, float)
    cols = "x,y,z" if x.shape[1] == 3 else "x,y"
    with open(path, "w") as fh:
        fh.write(f"{cols},r,T\n" if T is not None else f"{cols},r\n")
        for k in range(len(r)):
            row = list(x[k]) + [r[k]] + ([T[k]] if T is not None else [])
            fh.write(",".join(repr(float(v)) for v in row) + "\n")
    return path


def particle_scene(tmp_path: Path, x, r, T=None, width=0.05, height=0.05, material=None,
                   walls=None, stages=None, gravity=0.0, depth=0.05, **overrides) -> dict:
    """A scene dict with explicit particles (CSV in tmp_path), insulated walls by default.
    Positions of shape (N, 3) make a 3-D scene of spheres (box width x depth x height)."""
    f = write_particles(Path(tmp_path) / "particles.csv", x, r, T)
    dim = np.asarray(x).shape[1]
    d = {
        "name": "explicit",
        "dimension": dim,
        "gravity": gravity,
        "materials": {"steel": dict(material or SS304)},
        "particles": {"material": "steel", **({"length": L0} if dim == 2 else {}),
                      "generate": {"kind": "file", "file": str(f)}},
        "box": {"width": width, "height": height, **({"depth": depth} if dim == 3 else {})},
        "walls": copy.deepcopy(walls or {}),
        "stages": copy.deepcopy(stages or [{"kind": "heat", "mechanics": "frozen",
                                            "duration": 1.0}]),
    }
    deep_update(d, overrides)
    return d


def simulation(d: dict, **kw):
    """Build a Simulation from a scene dict."""
    from tpd_taichi.simulation import Simulation

    return Simulation(tpd_taichi.Scene.from_dict(d), arch="cpu", **kw)


# ---------------------------------------------------------------- closed forms (host side)
def e_star(E1, nu1, E2, nu2):
    """1/E* = (1 - nu1^2)/E1 + (1 - nu2^2)/E2."""
    return 1.0 / ((1 - nu1 ** 2) / E1 + (1 - nu2 ** 2) / E2)


def hertz_F(delta, R, E):
    return 4.0 / 3.0 * E * math.sqrt(R) * delta ** 1.5


def johnson_line_force(delta, r1, r2, r_star, e_eff, length=L0):
    """Line contact of parallel cylinders (Johnson 1985, sec. 5.6): F (N) solving delta =
    s (ln(4R1/b) + ln(4R2/b) - 1), s = F/(pi E* L), b = sqrt(4 R* s); a wall: r2 = r_star = r1."""
    from scipy.optimize import brentq

    def g(s):
        b = math.sqrt(4.0 * r_star * s)
        return s * (math.log(4 * r1 / b) + math.log(4 * r2 / b) - 1.0) - delta
    s = brentq(g, 1e-30, 1e-3 * r_star, xtol=1e-30, rtol=1e-15)
    return math.pi * e_eff * length * s


def line_H(F, r1, r2, r_star, e_eff, k=SS304["conductivity"], length=L0):
    """Conductance (W/K) of a line contact carrying F (N): pi k L / (ln(4R1/b) + ln(4R2/b)),
    b = sqrt(4 F R* / (pi E* L)) (../shared/physics.md sec. 3)."""
    b = math.sqrt(4.0 * F * r_star / (math.pi * e_eff * length))
    return math.pi * k * length / (math.log(4 * r1 / b) + math.log(4 * r2 / b))


def harmonic_k(k1, k2):
    return 2.0 * k1 * k2 / (k1 + k2)


# the inward normal of each wall: 2-D left, right, bottom, top; 3-D left, right, front, back,
# bottom, top
WALL_NORMALS = {2: np.array([[1, 0], [-1, 0], [0, 1], [0, -1]], float),
                3: np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1],
                             [0, 0, -1]], float)}


def sums_of_listings(p: dict, c: dict, w: dict, gravity: float) -> dict:
    """Per particle force f (N), torque tau (N m) and heat flow Q (W) summed in NumPy from the
    listings (``particles()``, ``contacts()``, ``wall_contacts()``) and gravity: each pair
    once, +(fn + fd) n + F_t on i and the opposite on j (n from j to i; F_t = ft t with
    t = (-n_y, n_x) in 2-D, the vector ft in 3-D), torque -r F_t-lever on both (2-D: ft,
    3-D: n x ft), q into i and -q into j; each wall contact likewise with the wall's inward
    normal. Also scale: the largest pair force component (N)."""
    x, r = p["x"], p["r"]
    dim = x.shape[1]

    def tangential(n, ft):  # (the force vector, the lever of the torque)
        if dim == 2:
            return ft[:, None] * np.stack([-n[:, 1], n[:, 0]], axis=1), ft
        return ft, np.cross(n, ft)

    i, j = c["i"], c["j"]
    n = x[i] - x[j]
    n /= np.linalg.norm(n, axis=1)[:, None]
    ftv, lever = tangential(n, c["ft"])
    F = np.zeros_like(x)
    F[:, -1] = -p["m"] * gravity
    tau = np.zeros(len(r)) if dim == 2 else np.zeros((len(r), 3))
    Q = np.zeros(len(r))
    fc = (c["fn"] + c["fd"])[:, None] * n + ftv
    for idx, sign, rad in ((i, 1.0, r[i]), (j, -1.0, r[j])):
        np.add.at(F, idx, sign * fc)
        np.add.at(tau, idx, -(rad if dim == 2 else rad[:, None]) * lever)
        np.add.at(Q, idx, sign * c["q"])
    nw = WALL_NORMALS[dim][w["wall"]]
    ftw, leverw = tangential(nw, w["ft"])
    rw = r[w["i"]] if dim == 2 else r[w["i"], None]
    np.add.at(F, w["i"], (w["fn"] + w["fd"])[:, None] * nw + ftw)
    np.add.at(tau, w["i"], -rw * leverw)
    np.add.at(Q, w["i"], w["q"])
    return dict(f=F, tau=tau, Q=Q, scale=np.abs(fc).max())


# ---------------------------------------------------------------- internals (this block only)
# Tests use the public Simulation API. The few checks that need more reach the engine (or a
# private Simulation attribute) here and nowhere else, so a change inside the engine touches
# this block, not the tests.
def engine_of(sim):
    """The engine behind a Simulation (only to tell whether two Simulations share one)."""
    return sim.engine


def launch_parallel(sim) -> None:
    """Run this Simulation's coupled and FIRE steps through the engine's parallel launch path
    (one parallel kernel per step), which the engine otherwise picks only for large beds."""
    sim.engine.parallel = True


def force_pass(sim, heat: bool = True) -> dict:
    """The force pass at the current state, springs not advanced (as before a first step):
    per-particle f (N), tau (N m) and, with heat, Q (W) as the next step would use them."""
    e = sim.engine
    e.prime(0.0, heat)
    m = e.pull("motion")
    return dict(f=m["f"], tau=m["tau"], Q=e.pull("heat")["Q"])


def check_force_pass_against_listings(sim) -> tuple[dict, dict]:
    """Assert that the force pass at sim's state gives per particle the force, torque and heat
    flow of :func:`sums_of_listings` (to 1e-10 of the largest pair force, its torque and
    heat flow), and that the pair heat flows cancel. The listings are taken first: both
    evaluate the law on the springs as they are (the force pass then stores a sliding
    contact's spring reset to the Coulomb cap). Returns (contacts, wall_contacts)."""
    p, c, w = sim.particles(), sim.contacts(), sim.wall_contacts()
    got = force_pass(sim)
    want = sums_of_listings(p, c, w, sim.scene.gravity)
    scale = want["scale"]
    np.testing.assert_allclose(got["f"], want["f"], rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(got["tau"], want["tau"], rtol=0,
                               atol=1e-10 * scale * p["r"].max())
    np.testing.assert_allclose(got["Q"], want["Q"], rtol=0, atol=1e-10 * np.abs(c["q"]).max())
    assert abs(got["Q"].sum() - w["q"].sum()) < 1e-9 * np.abs(c["q"]).sum()  # pairs cancel
    return c, w


@contextlib.contextmanager
def engine_flags(**flags):
    """Engines built inside take these module switches of tpd_taichi.engine (HALF_LIST,
    AOS_LAYOUT: part of the engine pool's key); the old values come back afterwards."""
    from tpd_taichi import engine

    old = {k: getattr(engine, k) for k in flags}
    for k, v in flags.items():
        setattr(engine, k, v)
    try:
        yield
    finally:
        for k, v in old.items():
            setattr(engine, k, v)


def restored_copy(sim, full_list: bool = False):
    """A new Simulation of sim's scene holding sim's engine state and stepping mode, restored
    the way :meth:`Simulation.resume` restores a checkpoint (Engine.set_state). full_list:
    the new engine keeps the full neighbour list (both directions) and the field layout (a
    field each) of a GPU on the CPU."""
    with engine_flags(**(dict(HALF_LIST=False, AOS_LAYOUT=False) if full_list else {})):
        new = tpd_taichi.Simulation(sim.scene)
    assert new.engine.half != full_list
    new.engine.set_state(sim.engine.get_state())
    new._mode = sim._mode
    return new


def servo_piston(sim, damping: float) -> None:
    """Switch the piston servo back on, with the background damping rate (1/s), for scripted
    :meth:`Simulation.step` calls after a load stage (a stage switches both off at its end;
    the scene has no way to keep them)."""
    e = sim.engine
    e.piston_on[None], e.damping[None] = 1, float(damping)


def rkl2_steps(sim, dt: float, stages: int, n: int) -> None:
    """n RKL2 steps of dt (s) with a chosen stage count on the network of the last frozen
    stage, from the current temperatures (the scene chooses the stage count itself; a test
    of stability needs to choose it)."""
    for _ in range(n):
        sim.engine.network.rkl2(dt, stages)


def resume_point(sim) -> tuple[int, dict | None]:
    """(stage index, progress inside the stage or None) a resumed Simulation starts from."""
    meta = sim._resume
    return meta["stage_index"], meta["progress"]
