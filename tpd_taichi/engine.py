"""The Taichi engine: particle and wall fields, the fused contact pass and the integrators.

Order of operations of one coupled step (velocity Verlet, dt = dt_mech):

1. ``drift``: v += dt/2 F/m, omega += dt/2 tau/I, x += dt v; the top wall moves with its servo
   speed; NaN, a particle leaving the box, or a move beyond skin/2 (rebuild) is flagged.
2. neighbour rebuild when flagged (cell list by counting sort, Verlet list).
3. ``interact``: one fused gather pass: per particle, every listed neighbour and the four walls
   give normal force (Hertz + dashpot), tangential force (Mindlin + Coulomb, only when the scene
   has friction), torque, and, only in heating stages, the heat flow Q_i = sum_j H_ij (T_j - T_i)
   with H from the elastic force. Wall forces and wall heat flows are reduced per wall.
4. ``kick``: v += dt/2 F/m, omega += dt/2 tau/I, explicit T += dt Q / C (heating stages only);
   the piston servo updates its speed from the force error.

A frozen heat stage compiles the touching pairs once into a CSR network (j, H) and then only
integrates the temperatures on it (no search, no forces): see :mod:`tpd_taichi.thermal`.

Dimension: one source for 2-D (a monolayer of cylinders: positions in the plane, omega and torque
about z, a scalar tangential spring along t = (-n_y, n_x)) and 3-D (spheres: omega, torque and
the tangential spring are 3-vectors; the spring is rotated into the current tangent plane every
step), chosen by ``dim`` at build time (``ti.static``). Vertical is the last axis.

Walls: 2 * dim planes, wall 2a at x_a = low and wall 2a + 1 at x_a = high for axis a: in 2-D
left, right, bottom, top; in 3-D left, right, front, back, bottom, top. The last one (top) can
be the piston; normals point into the bed. A wall contact uses the same laws with R* = r_i and
m* = m_i.
Fields are f64 (SI units) throughout; temperatures and heat sums are always f64.
"""


import numpy as np
import taichi as ti

from . import runtime
from .contact import tangential_mindlin, tangential_mindlin_3d, zero_tangent
from .models import CONDUCTANCE, NORMAL, kernel_func as law
from .neighbors import GI_NBLOCK, NeighborList
from .thermal import FrozenNetwork
from .transfer import bundles

# A parallel Taichi launch costs about 100 us on the 2-core CI machine (thread wake-up), more
# than a whole serial step of a 20k bed's frozen heat pass; measured in bench/throughput.py.
# Beds below these sizes run many steps per launch in one serial loop, larger ones one parallel
# launch per step (coupled) or per thermal.FROZEN_UNROLL passes (frozen).
PARALLEL_MIN = 15000          # coupled DEM: parallel wins clearly at 100k (1.5-2.1e7 vs
                              # 1.05e7); at 20k, since a launch returns its own flags (no field
                              # reads between steps), 0.9-1.9e7 (median 1.3e7, 5 runs on the
                              # shared 2-core machine) against 0.5-1.1e7 serial
# The same size holds for spheres. It was 20 000 until December 2026, which sent the 19 670-
# sphere bed of bench/vs_lammps.py (its "20k") down the serial path: 1.6e6 particle-steps/s
# there against 2.7e6 parallel (full list, 2 threads, one session). The parallel pass is
# the same arithmetic in the same order as the serial one (the half list's slab sweep).
# Taichi 1.7's smallest block of a parallel CPU loop (cpu_block_dim_adaptive): the half list's
# slab sweep spaces its blocks this far apart in its loop so that each thread gets one
SLAB_GRAIN = 512
# what Engine._interact_step does after the force pass
FORCES, KICK, KICK_DRIFT = 0, 1, 2
# Engine._steps_serial with no step: the list rebuilt and the force pass (prime), the list
# rebuilt alone (build_list)
PRIME, LIST_ONLY = -1, -2
# None: the half Verlet list on the CPU, the full one on a GPU; False: the full list on the
# CPU too (the tests restore half-list checkpoints into it, as a GPU run would)
HALF_LIST = None
# None: on the CPU the per-particle fields that the pair loop reads or writes for each
# neighbour j are interleaved per particle (see Engine.__init__); False: a field each (as
# on a GPU, where a warp reads one field of consecutive particles)
AOS_LAYOUT = None
FROZEN_PARALLEL_MIN = 200000  # frozen heat: serial passes still win at 100k on 2 cores

# Piston servo: growth per step of its in-contact travel cap while the force is below half the
# target (Engine._finish_walls); x 2.7 in 100 steps, x 2e4 in 1 000
BOOST_RATE = 1.01

# FIRE state slots (Engine.fire): step (s), mixing alpha, steps since P <= 0, stage time (s)
# summed over the steps, restarts (P <= 0), power P (W) of the last step
FIRE_DT, FIRE_ALPHA, FIRE_NPOS, FIRE_TIME, FIRE_RESTARTS, FIRE_POWER = range(6)
FIRE_SLOTS = 6

# run-time constants of a bed (Engine.k): the kernels read them, so that beds that differ only
# in these share compiled kernels (see bucket)
K_GRAVITY, K_MAX_OVERLAP, K_SKIN, K_LENGTH, K_POWER_C, K_POWER_N, K_HEIGHT = range(7)
K_SLOTS = 7
# the bundled fields with one row per particle (Bundle rows: n live rows of bucket(n))
PER_PARTICLE = frozenset(("x", "v", "f", "omega", "tau", "T", "Q", "r", "m", "inv_m", "inv_I",
                          "inv_C", "mat", "xi_w", "nl_nbr", "nl_count", "nl_x_ref", "nl_xi"))
# the bed's arguments of Engine that are run-time values (Engine.load), not compiled in
RUNTIME_ARGS = ("x", "r", "T", "mass", "inertia", "heat_cap", "mat", "pair", "wall", "width",
                "height", "depth", "gravity", "max_overlap", "skin", "length", "power_C",
                "power_N")


# Rows added to every bucket: fields of a power-of-two row count, allocated one after another,
# put element i of every field in the same cache set (their starts differ by multiples of
# 4 kB), and the coupled step reads a dozen of them at the same i. Measured on the 20k 2-D
# bed, 1 thread, the two cores in alternation: power-of-two buckets 7 % slower per
# particle-step than exact sizes, these 1-2 % (within the noise).
BUCKET_PAD = 16


def bucket(n: int) -> int:
    """Rows allocated for n particles (or pair slots): 256, then the next power of two up to
    65 536, then the next multiple of 16 384 (under 1.6 % more at 1M), each plus BUCKET_PAD.
    Taichi compiles every kernel for the shapes of the fields it touches, so an engine sized
    to its exact count compiled anew for every bed size; sized to a bucket, with the count a
    run-time value, beds of nearby sizes (a test suite's, a sweep's, a user's next try) share
    the kernels."""
    n = int(n)
    if n <= 256:
        rows = 256
    elif n <= 65536:
        rows = 1 << (n - 1).bit_length()
    else:
        rows = -(-n // 16384) * 16384
    return rows + BUCKET_PAD


GRID_ROWS_MIN = 4096  # neighbour-grid rows of the smallest bucket (a few kB of i32)


def grid_rows(r, skin: float, extent) -> int:
    """Rows allocated for the neighbour grid (cells + 1) of a box (m) for radii r (m) and a
    skin (m): a bucket, at least GRID_ROWS_MIN."""
    cells = int(np.prod(NeighborList.grid(extent, cell_size(r, skin))))
    return max(bucket(cells + 1), GRID_ROWS_MIN)


def _extent(kw: dict) -> tuple:
    """The box (m) of Engine arguments: (width, height) or (width, depth, height)."""
    if int(kw.get("dim", 2)) == 2:
        return float(kw["width"]), float(kw["height"])
    return float(kw["width"]), float(kw["depth"]), float(kw["height"])


def cell_size(r, skin: float) -> float:
    """Edge (m) of the neighbour grid's cells for radii r (m) and a Verlet skin (m): 2 r_max +
    skin (1 m for an empty bed)."""
    return 2.0 * float(np.max(r)) + skin if len(r) else 1.0


# failure codes written by kernels: code * (n + 1) + particle
FAIL_NAN, FAIL_OVERLAP, FAIL_LEFT_BOX = 1, 2, 3
FAIL_TEXT = {FAIL_NAN: "non-finite position or velocity",
             FAIL_OVERLAP: "overlap beyond contact.max_overlap of the radius",
             FAIL_LEFT_BOX: "particle left the box"}


@ti.dataclass
class Contact:
    """One evaluated contact (pair or wall), as :meth:`Engine.pair_contact` and
    :meth:`Engine.wall_contact` return it; every kernel that needs a contact reads this record.

    n: unit normal (points from j, or from the wall, into i); delta: overlap (m); fe: elastic
    normal force (N, sets the contact size and H); fn: the total normal force as applied,
    max(fe + dashpot, 0) (N); fd = fn - fe: the dashpot part (N); ft: tangential force on i along
    t = (-n_y, n_x) (N: Mindlin spring + its dashpot, capped at mu (fe + fd)); xi: the tangential
    spring after this evaluation (m); a: contact radius or line half-width (m); H: conductance
    (W/K).
    """

    n: ti.types.vector(2, ti.f64)
    delta: ti.f64
    fe: ti.f64
    fn: ti.f64
    fd: ti.f64
    ft: ti.f64
    xi: ti.f64
    a: ti.f64
    H: ti.f64


@ti.dataclass
class Contact3:
    """:class:`Contact` of spheres in 3-D: ft (N) and xi (m) are vectors in the tangent plane."""

    n: ti.types.vector(3, ti.f64)
    delta: ti.f64
    fe: ti.f64
    fn: ti.f64
    fd: ti.f64
    ft: ti.types.vector(3, ti.f64)
    xi: ti.types.vector(3, ti.f64)
    a: ti.f64
    H: ti.f64


@ti.data_oriented
class Engine:
    """Fields and kernels for one bed. Built by :class:`~tpd_taichi.simulation.Simulation`.

    Args:
        n: particle count. x, r, T: initial positions (N, dim) m, radii (N,) m, temperatures
            (N,) K. dim: 2 (cylinders in a monolayer) or 3 (spheres).
        mass, inertia, heat_cap: (N,) kg, kg m^2, J/K. mat: (N,) material index.
        pair: dict of (M, M) tables E (Pa, E* of the force law), Er (Pa, the real E*), As
            ((E*/E*_real)^(1/3), the contact-radius scale), G (Pa, G*), mu, c (damping
            coefficient of the normal law), kh (W/(m K)).
        wall: dict of (2 dim, M) tables with the same keys for wall-particle pairs.
        width, height (and depth in 3-D): box (m), x in [0, width], y in [0, depth] (3-D),
            the vertical in [0, height]. gravity (m/s^2). friction: tangential law on.
        normal: "hertz" or "line". conductance: "radius", "line" or "power" (power_C in
            W/K/N^N, power_N). length: cylinder length L (m).
        skin (m), capacity: neighbour list. max_overlap (-).
        real: Taichi type of positions, velocities, forces and torques (ti.f64 or ti.f32);
            temperatures and heat sums are always f64.

    What is compiled in and what is not: the fields hold ``bucket(n)`` particle rows (and a
    bucket of grid cells), and the kernels read the particle count, the box, gravity, the
    skin, max_overlap, length and the power law's constants from fields (RUNTIME_ARGS, set
    by :meth:`load`). The laws, friction, dimension, the material count, the list capacity
    and the precision are compiled in (``ti.static``); they make the pool key (_pool_key).
    """

    def __init__(self, *, x, r, T, mass, inertia, heat_cap, mat, pair, wall, width, height,
                 gravity, friction, conductance, skin, capacity, max_overlap, normal="hertz",
                 length=1.0, power_C=0.0, power_N=1.0, real=ti.f64, dim=2, depth=None,
                 spin_damping=False):
        n = len(r)
        self.n = n
        # fields hold cap rows (a bucket: see bucket()); the count n is a run-time value
        self.cap = cap = bucket(n)
        D = self.dim = int(dim)
        nw = self.nw = 2 * D          # walls
        self.top = nw - 1             # the top wall (the piston)
        self.Contact = Contact if D == 2 else Contact3
        self.friction = bool(friction)
        # compile the rotational background damping only for a scene that uses it
        self.spin = bool(spin_damping)
        self.normal, self.cond, self.real = normal, conductance, real
        nm = pair["E"].shape[0]
        aos = runtime.on_cpu() and AOS_LAYOUT is not False
        rows = None if aos else cap                   # aos: placed below
        self.x = ti.Vector.field(D, real, rows)       # position (m)
        self.v = ti.Vector.field(D, real, rows)       # velocity (m/s)
        self.f = ti.Vector.field(D, real, rows)       # force incl. gravity (N)
        if D == 2:
            self.omega = ti.field(real, rows)         # angular velocity about z (rad/s)
            self.tau = ti.field(real, rows)           # torque (N m)
        else:
            self.omega = ti.Vector.field(3, real, rows)
            self.tau = ti.Vector.field(3, real, rows)
        self.T = ti.field(ti.f64, rows)               # temperature (K)
        self.Q = ti.field(ti.f64, rows)               # net heat flow into the particle (W)
        self.r = ti.field(ti.f64, rows)               # radius (m)
        self.m = ti.field(ti.f64, rows)               # mass (kg)
        if aos:
            # what the pair loop reads and writes for each neighbour j, interleaved per
            # particle: the contact test (x, r), the contact (v, omega, m), the reaction (f,
            # tau, Q): three structs per neighbour instead of eight fields (mat and T stay
            # fields of their own: the frozen heat passes stream T alone). In-process A/B
            # against a field each, vs_lammps beds of 20k, median ns per particle-step:
            # 3-D 1 thread 0.957, 2 threads 0.996 and 0.923, 2-D 1 thread 0.946; frozen heat
            # unchanged; results identical bit for bit (24 Dec 2026)
            groups = ((self.x, self.r), (self.v, self.omega, self.m), (self.T,),
                      (self.f, self.tau, self.Q))
            for group in groups:
                ti.root.dense(ti.i, cap).place(*group)
        self.inv_m = ti.field(ti.f64, cap)
        self.inv_I = ti.field(ti.f64, cap)
        self.inv_C = ti.field(ti.f64, cap)            # 1 / heat capacity (K/J)
        self.mat = ti.field(ti.i32, cap)
        self.pE = ti.field(ti.f64, (nm, nm))
        self.pEr = ti.field(ti.f64, (nm, nm))      # real E* (Pa)
        self.pAs = ti.field(ti.f64, (nm, nm))      # (E*_model / E*_real)^(1/3)
        self.pG = ti.field(ti.f64, (nm, nm))
        self.pmu = ti.field(ti.f64, (nm, nm))
        self.pc = ti.field(ti.f64, (nm, nm))
        self.pkh = ti.field(ti.f64, (nm, nm))
        self.wE = ti.field(ti.f64, (nw, nm))
        self.wEr = ti.field(ti.f64, (nw, nm))
        self.wAs = ti.field(ti.f64, (nw, nm))
        self.wG = ti.field(ti.f64, (nw, nm))
        self.wmu = ti.field(ti.f64, (nw, nm))
        self.wc = ti.field(ti.f64, (nw, nm))
        self.wkh = ti.field(ti.f64, (nw, nm))
        hist = (cap, nw) if self.friction else (1, 1)    # wall spring history (m)
        self.xi_w = ti.field(ti.f64, hist) if D == 2 else ti.Vector.field(3, ti.f64, hist)
        self.wall_pos = ti.field(ti.f64, nw)        # coordinate of each wall along its axis (m)
        self.v_top = ti.field(ti.f64, ())           # piston speed along the vertical (m/s)
        self.piston_on = ti.field(ti.i32, ())       # 1: servo active
        self.piston_target = ti.field(ti.f64, ())   # target force on the bed (N)
        self.piston_vmax = ti.field(ti.f64, ())     # servo speed cap (m/s)
        self.wall_force = ti.Vector.field(D, ti.f64, nw)  # force of each wall on the bed (N)
        self.piston_fe = ti.field(ti.f64, ())       # elastic part of the top wall's force (N)
        self.piston_fdsum = ti.field(ti.f64, ())    # sum of fe x overlap at the top wall (N m)
        self.piston_boost = ti.field(ti.f64, ())    # growth of the servo's travel cap (1)
        self.wall_T = ti.field(ti.f64, nw)          # wall temperature (K)
        self.wall_on = ti.field(ti.i32, nw)         # 1: the wall passes heat
        self.wall_q = ti.field(ti.f64, nw)          # heat flow from each wall into the bed (W)
        self.wall_energy = ti.field(ti.f64, nw)     # heat passed since the start (J)
        self.fail = ti.field(ti.i32, ())
        self.fail_count = ti.field(ti.i32, ())
        self.fail_step = ti.field(ti.i64, ())
        self.step_no = ti.field(ti.i64, ())         # coupled steps done (the failure clock)
        self.damping = ti.field(ti.f64, ())         # background viscous damping rate (1/s)
        self.fire = ti.field(ti.f64, FIRE_SLOTS)    # FIRE minimiser state (see fire_steps)
        self.always_rebuild = False  # benchmark: rebuild the cell list every step (no skin reuse)
        self.nlive = ti.field(ti.i32, ())          # particles in use (rows 0 .. n-1)
        self.k = ti.field(ti.f64, K_SLOTS)          # run-time constants (K_* slots)
        extent = _extent(dict(width=width, height=height, depth=depth, dim=D))
        # on the CPU a half Verlet list, each pair evaluated once (see interact; 2-D too since
        # 20 December 2026); a GPU keeps the full list (one thread per particle, no sweep)
        self.half = runtime.on_cpu() and HALF_LIST is not False
        self.nl = NeighborList(n, capacity, extent, cell_size(r, float(skin)),
                               float(skin), self.friction, half=self.half,
                               tasks=ti.lang.impl.current_cfg().cpu_max_num_threads,
                               rows=cap, grid_rows=grid_rows(r, float(skin), extent),
                               live=self.nlive)
        # the half pass sums forces and torques into these in f64 (f32 storage: a copy)
        self.fa, self.ta = self.f, self.tau
        if self.half and real != ti.f64:
            self.fa = ti.Vector.field(D, ti.f64, cap)
            self.ta = ti.field(ti.f64, cap) if D == 2 else ti.Vector.field(3, ti.f64, cap)

        # the rotational twin of damping (1/s), allocated after the hot fields: next to
        # damping, the 2-D coupled step (20k, 1 thread, its kernels unchanged) measured 7 %
        # slower in alternating runs, here within the noise (24 Dec 2026)
        self.spin_damping = ti.field(ti.f64, ())
        # bit w: particle i touched wall w at its last evaluation, so its wall spring may be
        # nonzero (see _walls); all bits set where unknown (history pushed: a state restored,
        # a reused engine loaded), cleared with the springs (reset_history)
        self.wall_mask = ti.field(ti.i32, hist[0])
        groups = dict(
            motion=dict(x=self.x, v=self.v, f=self.f, omega=self.omega, tau=self.tau),
            heat=dict(T=self.T, Q=self.Q),  # apart: samples read T alone
            walls=dict(wall_pos=self.wall_pos, v_top=self.v_top, piston_on=self.piston_on,
                       piston_target=self.piston_target, piston_vmax=self.piston_vmax,
                       wall_force=self.wall_force, piston_fe=self.piston_fe,
                       piston_fdsum=self.piston_fdsum, piston_boost=self.piston_boost,
                       wall_T=self.wall_T, wall_on=self.wall_on, wall_q=self.wall_q,
                       wall_energy=self.wall_energy, step_no=self.step_no,
                       damping=self.damping, spin_damping=self.spin_damping),
            history=self._history_fields(),
            # the bed's constants and sizes (written by load, never read back)
            setup=dict(r=self.r, m=self.m, inv_m=self.inv_m, inv_I=self.inv_I,
                       inv_C=self.inv_C, mat=self.mat, pE=self.pE, pEr=self.pEr,
                       pAs=self.pAs, pG=self.pG, pmu=self.pmu, pc=self.pc, pkh=self.pkh,
                       wE=self.wE, wEr=self.wEr, wAs=self.wAs, wG=self.wG, wmu=self.wmu,
                       wc=self.wc, wkh=self.wkh, k=self.k, nlive=self.nlive,
                       **{"nl_" + k: f for k, f in self.nl.size_fields().items()}),
            flags=dict(fail=self.fail, fail_count=self.fail_count,
                       fail_step=self.fail_step, nl_overflow=self.nl.overflow,
                       nl_overflow_need=self.nl.overflow_need, fire=self.fire,
                       step_no=self.step_no),  # also in walls: a chunk's checks read flags
            masks=dict(wall_mask=self.wall_mask))  # see _walls
        if self.friction:  # cleared whole, with no read-back (reset_history)
            groups["springs"] = dict(nl_xi=self.nl.xi, xi_w=self.xi_w, wall_mask=self.wall_mask)
        # host copies go through these bundles, all with one kernel (both ways, instead of a
        # kernel per field: see tpd_taichi.transfer); per-particle fields have n live rows
        self.io = bundles(groups, rows=PER_PARTICLE)
        self.fdt = np.float32 if real == ti.f32 else np.float64  # x, v, f storage
        self._network = None  # the FrozenNetwork of the last freeze, reused by the next
        self._loaded = False
        self._variant = False  # the heat variant of the serial step kernel compiled last
        self._serial_list = True  # the serial path rebuilds its list in the step kernel
        self.load(x=x, r=r, T=T, mass=mass, inertia=inertia, heat_cap=heat_cap, mat=mat,
                  pair=pair, wall=wall, width=width, height=height, depth=depth,
                  gravity=gravity, max_overlap=max_overlap, skin=skin, length=length,
                  power_C=power_C, power_N=power_N)

    def load(self, *, x, r, T, mass, inertia, heat_cap, mat, pair, wall, width, height,
             gravity, max_overlap, skin, depth=None, length=1.0, power_C=0.0,
             power_N=1.0) -> None:
        """Set every field for a bed: particles (as in the constructor) at rest, walls at the
        box, no contact history, no failure, no frozen network. The bed's size (up to the
        engine's capacity), box, gravity and the other run-time constants may differ from the
        constructor's. A pooled engine (see :func:`engine_for`) is reused this way for a new
        bed of the same compile-time key, and behaves exactly like a new one."""
        n, D = len(r), self.dim
        if n > self.cap:
            raise ValueError(f"engine sized for {self.cap} particles, bed has {n}")
        self.n = n
        self.parallel = n >= PARALLEL_MIN
        self.frozen_parallel = n >= FROZEN_PARALLEL_MIN
        if self.parallel or self.frozen_parallel:  # a core per worker thread (see there)
            runtime.pin_cpu_workers()
        self.network = None  # frozen network (CSR) and its integrators, built by freeze()
        for b in self.io.values():
            b.live = n
        extent, skin = _extent(dict(width=width, height=height, depth=depth, dim=D)), float(skin)
        self.nl.configure(n, extent, cell_size(r, skin), skin, own_count=False)
        sizes = {"nl_" + k: v for k, v in self.nl.sizes.items()}
        self._list_stale = True  # built by the first prime, or by ensure_list when read first
        if n == 0:  # nothing to step: the count (a pooled engine's was another bed's) and sizes
            self.push("setup", dict(sizes, nlive=0))
            return
        k = np.zeros(K_SLOTS)
        k[K_GRAVITY], k[K_MAX_OVERLAP], k[K_SKIN] = gravity, max_overlap, skin
        k[K_LENGTH], k[K_POWER_C], k[K_POWER_N] = length, power_C, power_N
        k[K_HEIGHT] = extent[-1]
        setup = dict(r=r, m=mass, inv_m=1.0 / np.asarray(mass, np.float64),
                     inv_I=1.0 / np.asarray(inertia, np.float64),
                     inv_C=1.0 / np.asarray(heat_cap, np.float64), mat=mat, k=k, nlive=n,
                     **sizes)
        for name in ("E", "Er", "As", "G", "mu", "c", "kh"):
            setup["p" + name], setup["w" + name] = pair[name], wall[name]
        self.push("setup", setup)
        zeros = {g: {k: 0 for k in self.io[g].names} for g in ("motion", "walls")}
        self.push("motion", {**zeros["motion"], "x": np.asarray(x, self.fdt)})
        self.push("heat", dict(T=T, Q=0))
        walls = [v for e in extent for v in (0.0, e)]  # each axis: the low wall, the high one
        self.push("walls", {**zeros["walls"], "wall_pos": walls})
        if self._loaded:  # a new engine's fields start at zero; a reused one's are cleared
            for g in ("history", "flags"):
                self.push(g, {k: 0 for k in self.io[g].names})
        self._loaded = True

    # ------------------------------------------------------------------ contact geometry
    @ti.func
    def wall_gap(self, w: ti.template(), p):
        """Distance (m) from the centre p to wall w along the wall's inward normal (wall 2a:
        the low side of axis a, 2a + 1: the high side). w may be a run-time index (3-D loops
        over its walls, which keeps its kernels quicker to compile) or a static one (2-D,
        passed as a template down to here and wall_nrm, so that their code is the wall's
        own, not a generic selection folded away later: less to translate)."""
        g = 0.0
        if ti.static(isinstance(w, int)):  # a static wall (2-D): its axis and side known
            if ti.static(w % 2 == 0):
                g = p[w // 2] - self.wall_pos[w]
            else:
                g = self.wall_pos[w] - p[w // 2]
        else:
            pa = self.wall_axis_component(w, p)
            if w % 2 == 0:
                g = pa - self.wall_pos[w]
            else:
                g = self.wall_pos[w] - pa
        return g

    @ti.func
    def wall_axis_component(self, w, p):
        """p's component along wall w's axis (w // 2)."""
        a = w // 2
        pa = p[0]
        for b in ti.static(range(1, self.dim)):
            if a == b:
                pa = p[b]
        return pa

    @ti.func
    def wall_nrm(self, w: ti.template()):
        """Inward unit normal of wall w of the box: wall 2a is +e_a, wall 2a + 1 is -e_a."""
        nrm = ti.Vector([0.0] * self.dim)
        if ti.static(isinstance(w, int)):  # a static wall (2-D): a constant vector
            nrm = ti.Vector([(1.0 if w % 2 == 0 else -1.0) if b == w // 2 else 0.0
                             for b in range(self.dim)])
        else:
            sgn = 1.0 if w % 2 == 0 else -1.0
            for b in ti.static(range(self.dim)):
                if w // 2 == b:
                    nrm[b] = sgn
        return nrm

    # ------------------------------------------------------------------ contact laws
    # The scene's laws are rows of the registries in tpd_taichi.models, resolved here at
    # compile time (ti.static): one function per law, nothing dispatched per pair at run time.
    @ti.func
    def elastic(self, delta, a_geo, e_eff, k_geo):
        """(elastic normal force in N, stiffness dF/d delta in N/m) of the scene's normal law;
        a_geo = sqrt(R* delta) (m), k_geo = 4 (R_i + R_j) or 4 R_i for a wall (m)."""
        fe, kn = 0.0, 0.0
        fe, kn = ti.static(law(NORMAL, self.normal, "elastic"))(delta, a_geo, e_eff, k_geo,
                                                                 self.k[K_LENGTH])
        return fe, kn

    @ti.func
    def dashpot(self, c, m_eff, e_eff, a_geo, kn, v_n):
        """Normal dashpot force (N) calibrated to the restitution for the scene's normal law."""
        f = 0.0
        f = ti.static(law(NORMAL, self.normal, "dashpot"))(c, m_eff, e_eff, a_geo, kn, v_n)
        return f

    @ti.func
    def size(self, a_geo, scale, fe, r_eff, e_real):
        """The contact size the scene's conductance law needs (m), with the real modulus: the
        normal law's contact radius, or the law's own (the line law's strip half-width)."""
        out = 0.0
        if ti.static(CONDUCTANCE[self.cond].size != ""):
            out = ti.static(law(CONDUCTANCE, self.cond, "size"))(a_geo, scale, fe, r_eff,
                                                                 e_real, self.k[K_LENGTH])
        else:
            out = ti.static(law(NORMAL, self.normal, "radius"))(a_geo, scale, fe, r_eff,
                                                                e_real, self.k[K_LENGTH])
        return out

    @ti.func
    def conductance(self, size, kh, fe, r_i, r_j, r_eff, e_real):
        """H (W/K) of the scene's conductance law (tpd_taichi.conduction)."""
        h = 0.0
        h = ti.static(law(CONDUCTANCE, self.cond, "conductance"))(
            size, kh, fe, r_i, r_j, r_eff, e_real, self.k[K_LENGTH], self.k[K_POWER_C],
            self.k[K_POWER_N])
        return h

    @ti.func
    def pair_law(self, ri, rj, ma, mb, delta):
        """(R* m, a_geo = sqrt(R* delta) m, elastic force N, stiffness N/m) of a pair."""
        reff = ri * rj / (ri + rj)
        a_geo = ti.sqrt(reff * delta)
        fe, kn = self.elastic(delta, a_geo, self.pE[ma, mb], 4.0 * (ri + rj))
        return reff, a_geo, fe, kn

    @ti.func
    def pair_heat(self, ri, rj, ma, mb, reff, a_geo, fe):
        """(contact size m, H W/K) of a pair with elastic force fe (N)."""
        er = self.pEr[ma, mb]
        sz = self.size(a_geo, self.pAs[ma, mb], fe, reff, er)
        return sz, self.conductance(sz, self.pkh[ma, mb], fe, ri, rj, reff, er)

    @ti.func
    def wall_law(self, w, ri, ma, delta):
        """(a_geo m, elastic force N, stiffness N/m) of particle-wall contact (R* = r_i)."""
        a_geo = ti.sqrt(ri * delta)
        fe, kn = self.elastic(delta, a_geo, self.wE[w, ma], 4.0 * ri)
        return a_geo, fe, kn

    @ti.func
    def wall_heat(self, w, ri, ma, a_geo, fe):
        """(contact size m, H W/K) of a particle-wall contact: the pair law with R_j = R_i."""
        er = self.wEr[w, ma]
        sz = self.size(a_geo, self.wAs[w, ma], fe, ri, er)
        return sz, self.conductance(sz, self.wkh[w, ma], fe, ri, ri, ri, er)

    @ti.func
    def xf(self, i):
        """Position of particle i as f64 (m), whatever the storage type."""
        return ti.cast(self.x[i], ti.f64)

    @ti.func
    def spring(self, i, k):
        """Tangential spring (m) stored in neighbour slot k of particle i (0 without friction)."""
        s = zero_tangent(self.dim)
        if ti.static(self.friction):
            s = self.nl.xi[i, k]
        return s

    @ti.func
    def wall_spring(self, i, w):
        """Tangential spring (m) of particle i against wall w (0 without friction)."""
        s = zero_tangent(self.dim)
        if ti.static(self.friction):
            s = self.xi_w[i, w]
        return s

    @ti.func
    def touching(self, xi_, ri, j):
        """(d = x_i - x_j in m, |d|^2 in m^2, r_i + r_j in m): the pair touches when
        |d|^2 < (r_i + r_j)^2. Every kernel that looks for contacts uses this test."""
        d = xi_ - self.xf(j)
        rsum = ri + self.r[j]
        return d, d.dot(d), rsum

    @ti.func
    def pair_contact(self, ri, mi, ma, vi, wi, j, d, dist2, spring, dt, heat: ti.template()):
        """The pair law, evaluated once for a touching pair (i, j): the only place it is
        written. The force pass, the contact listing and the network compilation all call it.

        Args: ri (m), mi (kg), ma (material index), vi (m/s, f64), wi (rad/s) of particle i;
        j; d = x_i - x_j (m) and dist2 = |d|^2 from :meth:`touching`; spring: the tangential
        spring before this evaluation (m); dt (s): the spring advances by v_t dt (0 evaluates
        the law at the current state without advancing it); heat (static): also compute the
        contact size and the conductance.

        Returns: a :class:`Contact`.
        """
        rj = self.r[j]
        dist = ti.sqrt(dist2)
        nrm = d / dist
        delta = ri + rj - dist
        mb = self.mat[j]
        meff = mi * self.m[j] / (mi + self.m[j])
        reff, a_geo, fe, kn = self.pair_law(ri, rj, ma, mb, delta)
        vrel = vi - ti.cast(self.v[j], ti.f64)
        fn = ti.max(fe + self.dashpot(self.pc[ma, mb], meff, self.pE[ma, mb], a_geo, kn,
                                      vrel.dot(nrm)), 0.0)
        ft, xnew = zero_tangent(self.dim), zero_tangent(self.dim)
        if ti.static(self.friction):
            if ti.static(self.dim == 2):
                t = ti.Vector([-nrm[1], nrm[0]])
                vt = vrel.dot(t) - (ri * wi + rj * ti.cast(self.omega[j], ti.f64))
                ft, xnew = tangential_mindlin(spring, vt, dt, self.pc[ma, mb], meff,
                                              self.pG[ma, mb], a_geo, self.pmu[ma, mb], fn)
            else:  # the contact point moves with both spins: v_c = v_rel - (r_i w_i + r_j w_j) x n
                wsum = ri * wi + rj * ti.cast(self.omega[j], ti.f64)
                vc = vrel - wsum.cross(nrm)
                vt = vc - vc.dot(nrm) * nrm
                ft, xnew = tangential_mindlin_3d(spring, nrm, vt, dt, self.pc[ma, mb], meff,
                                                 self.pG[ma, mb], a_geo, self.pmu[ma, mb], fn)
        a, h = 0.0, 0.0
        if ti.static(heat):
            a, h = self.pair_heat(ri, rj, ma, mb, reff, a_geo, fe)
        return self.Contact(n=nrm, delta=delta, fe=fe, fn=fn, fd=fn - fe, ft=ft, xi=xnew, a=a,
                            H=h)

    @ti.func
    def wall_contact(self, w: ti.template(), ri, mi, ma, vi, wi, delta, spring, dt,
                     heat: ti.template()):
        """The wall twin of :meth:`pair_contact` for particle i touching wall w with overlap
        delta = r_i - gap > 0 (m): the same laws with R* = r_i and m* = m_i; the wall moves
        with the piston speed when it is the top wall."""
        nrm = self.wall_nrm(w)
        vw = ti.Vector([0.0] * self.dim)
        if w == self.top:
            vw = ti.Vector([0.0] * (self.dim - 1) + [self.v_top[None]])
        a_geo, fe, kn = self.wall_law(w, ri, ma, delta)
        vrel = vi - vw
        fn = ti.max(fe + self.dashpot(self.wc[w, ma], mi, self.wE[w, ma], a_geo, kn,
                                      vrel.dot(nrm)), 0.0)
        ft, xnew = zero_tangent(self.dim), zero_tangent(self.dim)
        if ti.static(self.friction):
            if ti.static(self.dim == 2):
                t = ti.Vector([-nrm[1], nrm[0]])
                vt = vrel.dot(t) - ri * wi
                ft, xnew = tangential_mindlin(spring, vt, dt, self.wc[w, ma], mi, self.wG[w, ma],
                                              a_geo, self.wmu[w, ma], fn)
            else:
                vc = vrel - (ri * wi).cross(nrm)
                vt = vc - vc.dot(nrm) * nrm
                ft, xnew = tangential_mindlin_3d(spring, nrm, vt, dt, self.wc[w, ma], mi,
                                                 self.wG[w, ma], a_geo, self.wmu[w, ma], fn)
        a, h = 0.0, 0.0
        if ti.static(heat):
            a, h = self.wall_heat(w, ri, ma, a_geo, fe)
        return self.Contact(n=nrm, delta=delta, fe=fe, fn=fn, fd=fn - fe, ft=ft, xi=xnew, a=a,
                            H=h)

    @ti.func
    def flag(self, code, i):
        if ti.atomic_add(self.fail_count[None], 1) == 0:  # only the first failure is recorded
            self.fail_step[None] = self.step_no[None]
            self.fail[None] = code * (self.nlive[None] + 1) + i

    # ------------------------------------------------------------------ coupled step
    @ti.func
    def _half_kick(self, i, dt):
        """v += dt/2 F/m, omega += dt/2 tau/I of particle i; returns the new v in f64
        (arithmetic in f64, storage in self.real: f32 rounds here)."""
        v = ti.cast(self.v[i], ti.f64) + 0.5 * dt * ti.cast(self.f[i], ti.f64) * self.inv_m[i]
        self.omega[i] = ti.cast(ti.cast(self.omega[i], ti.f64) + 0.5 * dt *
                                ti.cast(self.tau[i], ti.f64) * self.inv_I[i], self.real)
        self.v[i] = ti.cast(v, self.real)
        return v

    @ti.func
    def _start(self, i, dt):
        """First half kick and drift of particle i; flags NaN, leaving the box, rebuild."""
        p = self.xf(i) + dt * self._half_kick(i, dt)
        self.x[i] = ti.cast(p, self.real)
        if ti.static(self.dim == 2):
            if not (ti.abs(p[0]) < 1e30 and ti.abs(p[1]) < 1e30):  # also false for NaN
                self.flag(FAIL_NAN, i)
            elif p[0] < self.wall_pos[0] or p[0] > self.wall_pos[1] or p[1] < self.wall_pos[2] \
                    or p[1] > self.k[K_HEIGHT] + self.r[i]:
                self.flag(FAIL_LEFT_BOX, i)
        else:
            if not (ti.abs(p[0]) < 1e30 and ti.abs(p[1]) < 1e30 and ti.abs(p[2]) < 1e30):
                self.flag(FAIL_NAN, i)
            elif p[0] < self.wall_pos[0] or p[0] > self.wall_pos[1] or p[1] < self.wall_pos[2] \
                    or p[1] > self.wall_pos[3] or p[2] < self.wall_pos[4] \
                    or p[2] > self.k[K_HEIGHT] + self.r[i]:
                self.flag(FAIL_LEFT_BOX, i)
        d = p - self.nl.x_ref[i]
        if d.dot(d) > 0.25 * self.k[K_SKIN] * self.k[K_SKIN]:
            self.nl.rebuild[None] = 1

    @ti.func
    def _finish(self, i, dt, heat: ti.template()):
        """Second half kick of particle i and its explicit temperature update."""
        self._half_kick(i, dt)
        if ti.static(heat):
            self.T[i] += dt * self.Q[i] * self.inv_C[i]

    @ti.func
    def _finish_walls(self, dt, heat: ti.template()):
        """Serial tail of a step: wall heat integral, step counter, piston servo speed."""
        if ti.static(heat):
            for w in ti.static(range(self.nw)):
                self.wall_energy[w] += dt * self.wall_q[w]
        if self.piston_on[None]:
            # The servo reads the elastic force only: the dashpot part is proportional to the
            # piston's own speed, and feeding it back (loop gain vmax D / target, D the summed
            # dashpot coefficients) made the piston chatter between +-vmax at light loads.
            # The travel per step is also capped at a quarter of the top overlap (the mean
            # weighted by the contact forces), so the loop gain per step (K travel / target,
            # K = 1.5 F / delta for Hertz) stays near 0.4 whatever the load (explicit
            # stability needs < 2). A particle that gives way (loose, or rolling off its
            # support) keeps its overlap near zero however hard it is pushed: with only such
            # contacts the cap alone crept at nm/s. So while the force is below half the
            # target and the cap binds, the cap grows by BOOST_RATE per step (piston_boost,
            # back to 1 once the force passes half the target): a bed that answers
            # elastically reaches half the target within tens of steps (boost < 1.5), a
            # loose particle is pushed at up to vmax within a few hundred.
            target = self.piston_target[None]
            err = (target - self.piston_fe[None]) / target
            vmax = self.piston_vmax[None]
            if dt > 0.0 and self.piston_fe[None] > 0.0:  # in contact
                cap = 0.25 * self.piston_boost[None] * self.piston_fdsum[None] / \
                    self.piston_fe[None] / dt
                if err > 0.5:
                    if cap < vmax:
                        self.piston_boost[None] *= BOOST_RATE
                else:
                    self.piston_boost[None] = 1.0
                vmax = ti.min(vmax, cap)
            self.v_top[None] = -vmax * ti.min(ti.max(err, -1.0), 1.0)

    @ti.func
    def drift(self, dt):
        for i in range(self.nlive[None]):
            self._start(i, dt)
        self.wall_pos[self.top] += dt * self.v_top[None]

    @ti.func
    def kick(self, dt, heat: ti.template()):
        self.step_no[None] += 1  # before the loop: failures flagged from here belong to the next step
        for i in range(self.nlive[None]):
            self._finish(i, dt, heat)
        self._finish_walls(dt, heat)

    @ti.func
    def kick_drift(self, dt, heat: ti.template()):
        """kick of this step fused with the drift of the next (one pass over the particles)."""
        self.step_no[None] += 1
        for i in range(self.nlive[None]):
            self._finish(i, dt, heat)
            self._start(i, dt)
        self._finish_walls(dt, heat)
        self.wall_pos[self.top] += dt * self.v_top[None]

    @ti.func
    def tangent_force(self, c):
        """The tangential force of a contact as a vector (N)."""
        if ti.static(self.dim == 2):
            return c.ft * ti.Vector([-c.n[1], c.n[0]])
        else:
            return c.ft

    @ti.func
    def lever(self, c):
        """Torque per unit radius on i of a contact's tangential force: (r_i n x F_t) / r_i
        (the contact point is at -r_i n from the centre, so the torque is -r_i times this);
        in 2-D its z component, F_t along t."""
        if ti.static(self.dim == 2):
            return c.ft
        else:
            return c.n.cross(c.ft)

    @ti.func
    def _wall_term(self, i, w: ti.template(), xi_, ri, mi, ma, vi, wi, Ti, dt, F, tq, q,
                   heat: ti.template()):
        """Wall w's contribution to particle i in the force pass: returns F (N), tq (N m) and
        q (W) with it added; records the wall's force, heat, piston sums and spring."""
        delta = ri - self.wall_gap(w, xi_)
        if delta > 0.0:
            # walls are few and touched by few particles: their float atomics are cheap
            c = self.wall_contact(w, ri, mi, ma, vi, wi, delta, self.wall_spring(i, w), dt,
                                  heat)
            Fw = c.fn * c.n
            if ti.static(self.friction):
                self.xi_w[i, w] = c.xi
                Fw += self.tangent_force(c)
                tq -= ri * self.lever(c)
            F += Fw
            self.wall_force[w] += Fw
            if w == self.top:
                self.piston_fe[None] += c.fe
                self.piston_fdsum[None] += c.fe * delta
            if ti.static(heat):
                if self.wall_on[w]:
                    qw = c.H * (self.wall_T[w] - Ti)
                    q += qw
                    self.wall_q[w] += qw
            if delta > self.k[K_MAX_OVERLAP] * ri:
                self.flag(FAIL_OVERLAP, i)
        elif ti.static(self.friction):
            self.xi_w[i, w] = zero_tangent(self.dim)
        return F, tq, q, delta > 0.0

    @ti.func
    def interact(self, dt, heat: ti.template(), serial: ti.template() = False):
        """The force pass: every particle's force, torque and heat flow (f, tau, Q) from
        gravity, the background damping, its walls and its pair contacts. serial (static):
        inside a serial kernel, where the two phases of the half list's sweep are one loop
        (the same order of pairs, the pair code translated and compiled once, not twice)."""
        for w in ti.static(range(self.nw)):
            self.wall_force[w] = ti.Vector([0.0] * self.dim)
            self.wall_q[w] = 0.0
        self.piston_fe[None] = 0.0
        self.piston_fdsum[None] = 0.0
        if ti.static(not self.half):
            for i in range(self.nlive[None]):
                F, tq, q = self._pairs(i, dt, self._body_force(i), self._torque0(i), 0.0, heat)
                F, tq, q = self._walls(i, dt, F, tq, q, heat)
                self.f[i] = ti.cast(F, self.real)
                self.tau[i] = ti.cast(tq, self.real)
                if ti.static(heat):
                    self.Q[i] = q
        else:
            for i in range(self.nlive[None]):
                F, tq, q = self._walls(i, dt, self._body_force(i), self._torque0(i), 0.0, heat)
                self.fa[i] = F
                self.ta[i] = tq
                if ti.static(heat):
                    self.Q[i] = q
            # Each pair once, its reaction added to j by plain (non-atomic) writes: phase p
            # runs the sweep blocks p, p + 2, ... in parallel, each block serially, and no
            # two blocks of a phase write the same particle (NeighborList.block_range).
            # The order of the sums is fixed whatever the thread count. One block per
            # SLAB_GRAIN iterations: Taichi's CPU backend hands a parallel loop to its
            # threads in blocks of at least 512 iterations, whatever loop_config asks.
            if ti.static(serial):  # blocks 0, 2, 4, ..., then 1, 3, 5, ...
                for p in range(2):
                    blk = p
                    while blk < self.nl.gi[GI_NBLOCK]:
                        a, b = self.nl.block_range(blk)
                        for q_ in range(a, b):
                            self._scatter_pairs(self.nl.slab_list[q_], dt, heat)
                        blk += 2
            else:
                for p in ti.static(range(2)):  # a one-block sweep has no second phase
                    for t in range((self.nl.gi[GI_NBLOCK] - p + 1) // 2 * SLAB_GRAIN):
                        if t % SLAB_GRAIN == 0:
                            a, b = self.nl.block_range(p + 2 * (t // SLAB_GRAIN))
                            for q_ in range(a, b):
                                self._scatter_pairs(self.nl.slab_list[q_], dt, heat)
            if ti.static(self.real != ti.f64):
                for i in range(self.nlive[None]):
                    self.f[i] = ti.cast(self.fa[i], self.real)
                    self.tau[i] = ti.cast(self.ta[i], self.real)

    @ti.func
    def _body_force(self, i):
        """Gravity and the background damping of particle i (N)."""
        mi = self.m[i]
        return ti.Vector([0.0] * (self.dim - 1) + [-self.k[K_GRAVITY] * mi]) - \
            self.damping[None] * mi * ti.cast(self.v[i], ti.f64)

    @ti.func
    def _torque0(self, i):
        """The torque particle i's force pass starts from (N m): 0, or with a stage's
        rotational background damping (compiled only when a stage of the scene uses it,
        Engine spin_damping) -gamma_s I omega."""
        if ti.static(self.spin):
            return -self.spin_damping[None] * ti.cast(self.omega[i], ti.f64) / self.inv_I[i]
        else:
            return zero_tangent(self.dim)

    @ti.func
    def _walls(self, i, dt, F, tq, q, heat: ti.template()):
        """Add the walls' contacts of particle i to its (F N, tau N m, Q W)."""
        xi_, ri = self.xf(i), self.r[i]
        # Most particles touch no wall: for them the walls' loop changed nothing but to
        # rewrite their zero wall springs. So it runs only for a particle within reach of a
        # wall (some gap < r_i, the loop's own contact test) or with a wall spring that may
        # be nonzero (wall_mask: a bit per wall touched at its last evaluation); the results
        # are those of the loop for every particle.
        reach = False
        for w in ti.static(range(self.nw)):
            reach = reach or self.wall_gap(w, xi_) < ri
        if ti.static(self.friction):
            reach = reach or self.wall_mask[i] != 0
        if reach:
            vi, wi = ti.cast(self.v[i], ti.f64), ti.cast(self.omega[i], ti.f64)
            mi, Ti = self.m[i], self.T[i]
            ma = self.mat[i]
            mask = 0
            if ti.static(self.dim == 2):  # unrolled: the arithmetic of the shipped 2-D results
                for w in ti.static(range(self.nw)):
                    F, tq, q, on = self._wall_term(i, w, xi_, ri, mi, ma, vi, wi, Ti, dt, F,
                                                   tq, q, heat)
                    if on:
                        mask |= 1 << w
            else:  # a run-time loop over the six walls: the 3-D kernels compile 30 % faster
                for w in range(self.nw):
                    F, tq, q, on = self._wall_term(i, w, xi_, ri, mi, ma, vi, wi, Ti, dt, F,
                                                   tq, q, heat)
                    if on:
                        mask |= 1 << w
            if ti.static(self.friction):
                self.wall_mask[i] = mask
        return F, tq, q

    @ti.func
    def _pairs(self, i, dt, F, tq, q, heat: ti.template()):
        """Add the pair contacts in particle i's neighbour list to its (F N, tau N m, Q W).
        The half list also adds each contact's reaction to j (-F, the torque lever scaled by
        r_j, -Q): it holds each pair once, in the list of its lower index."""
        xi_, vi, wi = self.xf(i), ti.cast(self.v[i], ti.f64), ti.cast(self.omega[i], ti.f64)
        ri, mi, Ti = self.r[i], self.m[i], self.T[i]
        ma = self.mat[i]
        # read once per particle: the loop's stores to fields may alias it for the compiler
        max_overlap = self.k[K_MAX_OVERLAP]
        for k in range(self.nl.count[i]):
            j = self.nl.nbr[i, k]
            d, dist2, rsum = self.touching(xi_, ri, j)
            if dist2 < rsum * rsum:
                c = self.pair_contact(ri, mi, ma, vi, wi, j, d, dist2, self.spring(i, k), dt,
                                      heat)
                if ti.static(self.friction):
                    self.nl.xi[i, k] = c.xi
                if ti.static(not self.half):
                    F += c.fn * c.n
                    if ti.static(self.friction):
                        F += self.tangent_force(c)
                        tq -= ri * self.lever(c)
                    if ti.static(heat):
                        q += c.H * (self.T[j] - Ti)
                else:
                    Fc = c.fn * c.n
                    if ti.static(self.friction):
                        Fc += self.tangent_force(c)
                        lv = self.lever(c)
                        tq -= ri * lv
                        self.ta[j] = self.ta[j] - self.r[j] * lv
                    F += Fc
                    self.fa[j] = self.fa[j] - Fc
                    if ti.static(heat):
                        qc = c.H * (self.T[j] - Ti)
                        q += qc
                        self.Q[j] = self.Q[j] - qc
                if c.delta > max_overlap * ti.min(ri, self.r[j]):
                    self.flag(FAIL_OVERLAP, i)
            elif ti.static(self.friction):
                self.nl.xi[i, k] = zero_tangent(self.dim)
        return F, tq, q

    @ti.func
    def _scatter_pairs(self, i, dt, heat: ti.template()):
        """Half list: particle i's pairs (j > i) once, each added to i and to j."""
        F, tq, q = self._pairs(i, dt, ti.Vector([0.0] * self.dim), zero_tangent(self.dim),
                               0.0, heat)
        self.fa[i] = self.fa[i] + F
        self.ta[i] = self.ta[i] + tq
        if ti.static(heat):
            self.Q[i] = self.Q[i] + q

    @ti.kernel
    def _steps_serial(self, dt: ti.f64, nsteps: ti.i32, heat: ti.template()) -> ti.i32:
        # small beds: one launch runs many steps (the loops are serial inside the while);
        # nsteps < 0 runs no step: PRIME rebuilds the list and runs the force pass (prime),
        # LIST_ONLY rebuilds the list alone (build_list), so that no second kernel compiles
        # the list or the force pass (each kernel costs its translation and loading at every
        # run's start-up); they return the overflow flag
        s = 0
        todo = nsteps
        force = nsteps != LIST_ONLY
        if nsteps < 0:  # the list is rebuilt even after a failure (as a build always was)
            todo = 1
            self.nl.rebuild[None] = 1
            if self.fail[None] != 0:  # but a prime's force pass, as a step, not then
                force = False
        else:
            self.drift(dt)
        while s < todo and (nsteps < 0 or self.fail[None] == 0) and \
                self.nl.overflow[None] == 0:
            if ti.static(self.always_rebuild):
                if nsteps >= 0:
                    self.nl.rebuild[None] = 1
            if self.nl.rebuild[None]:
                self.nl.update(self.x, self.r)
            if force:
                self.interact(dt, heat, True)
            if nsteps >= 0:
                if s < nsteps - 1:
                    self.kick_drift(dt, heat)
                else:
                    self.kick(dt, heat)
            s += 1
        if nsteps < 0:
            s = self.nl.overflow[None]
        return s

    @ti.func
    def _status(self):
        """The flags the host loop of a parallel run reads after each launch, returned by the
        launch itself (a separate field read costs as much as a launch): 1 failure, 2 the
        neighbour list needs a rebuild."""
        out = 0
        if self.fail[None] != 0:
            out |= 1
        if self.nl.rebuild[None] != 0:
            out |= 2
        return out

    @ti.kernel
    def _drift_kernel(self, dt: ti.f64) -> ti.i32:
        self.drift(dt)
        return self._status()

    @ti.kernel
    def _interact_step(self, dt: ti.f64, mode: ti.i32, heat: ti.template()) -> ti.i32:
        # large beds: one parallel launch per step (the rebuild runs between launches): the
        # force pass, then with mode KICK_DRIFT the kick of this step fused with the drift of
        # the next (kick_drift), with KICK the kick alone (the last step, kick), with FORCES
        # nothing more (prime). One kernel for the three: each copy of the force pass was a
        # compilation of its own. The mode is tested inside the loop, which Taichi
        # parallelises only at the kernel's top level. The serial kernel keeps kick and
        # kick_drift: the same sequence with the mode tested in its loop moved the serial
        # results in the last bits (quickstart, December 2026), and those are the shipped ones.
        self.interact(dt, heat)
        if mode != FORCES:
            self.step_no[None] += 1
        for i in range(self.nlive[None]):
            if mode != FORCES:
                self._finish(i, dt, heat)
                if mode == KICK_DRIFT:
                    self._start(i, dt)
        if mode != FORCES:
            self._finish_walls(dt, heat)
            if mode == KICK_DRIFT:
                self.wall_pos[self.top] += dt * self.v_top[None]
        return self._status()

    def step(self, dt: float, nsteps: int, heat: bool) -> int:
        """Advance up to nsteps coupled steps of dt (s); stops early on a failure flag.

        Returns the steps done. Forces must be current (see prime()).
        """
        if nsteps <= 0:
            return 0
        if not self.parallel:
            self._variant = heat
            return int(self._steps_serial(dt, nsteps, heat))
        nl = self.nl
        status = self._drift_kernel(dt)
        for k in range(nsteps):
            if status & 1:
                return k
            if self.always_rebuild or status & 2:
                if nl._build_kernel(self.x, self.r):
                    return k
            status = self._interact_step(dt, KICK_DRIFT if k < nsteps - 1 else KICK, heat)
        return nsteps

    # ------------------------------------------------------------------ FIRE minimiser
    @ti.func
    def _fire_mix(self, dt, m_piston, dt_max, dt_min, n_delay, f_inc, f_dec, alpha0, f_alpha):
        """One FIRE update after a completed step (x, v, F synchronous): the power
        P = sum F.v + tau.omega (W) decides. P > 0: v <- (1 - a) v + a |v| F/|F| (and omega
        with tau, each over its own dofs: m/s and rad/s do not mix), and after n_delay steps
        downhill the step grows by f_inc up to dt_max while a shrinks by f_alpha. P <= 0: every
        velocity and spin is zeroed, the step shrinks by f_dec (not below dt_min) and a
        restarts at alpha0. Reductions are plain loops (serial inside a serial kernel).

        m_piston > 0 (kg): the top wall is one more degree of freedom of the minimisation (a
        load stage minimises the elastic energy plus target x piston height): it is pushed by
        the bed's force on it minus piston_target, accelerates with m_piston (a symplectic
        Euler kick here, its drift in drift()), counts in P, is mixed and stopped like the
        particles, and its speed is capped at piston_vmax."""
        P, v2, f2, w2, t2 = 0.0, 0.0, 0.0, 0.0, 0.0
        for i in range(self.nlive[None]):
            vi, fi = ti.cast(self.v[i], ti.f64), ti.cast(self.f[i], ti.f64)
            wi, ti_ = ti.cast(self.omega[i], ti.f64), ti.cast(self.tau[i], ti.f64)
            if ti.static(self.dim == 2):
                P += fi.dot(vi) + ti_ * wi
                w2 += wi * wi
                t2 += ti_ * ti_
            else:
                P += fi.dot(vi) + ti_.dot(wi)
                w2 += wi.dot(wi)
                t2 += ti_.dot(ti_)
            v2 += vi.dot(vi)
            f2 += fi.dot(fi)
        fp, vp = 0.0, 0.0
        if m_piston > 0.0:
            fp = -self.wall_force[self.top][self.dim - 1] - self.piston_target[None]
            vp = self.v_top[None] + dt * fp / m_piston
            P += fp * vp
        self.fire[FIRE_POWER] = P
        a = self.fire[FIRE_ALPHA]
        cv, cf, cw = 1.0 - a, 0.0, 0.0
        if P > 0.0:
            if f2 > 0.0:
                cf = a * ti.sqrt(v2 / f2)
            if t2 > 0.0:
                cw = a * ti.sqrt(w2 / t2)
            self.fire[FIRE_NPOS] += 1.0
            if self.fire[FIRE_NPOS] > n_delay:
                self.fire[FIRE_DT] = ti.min(self.fire[FIRE_DT] * f_inc, dt_max)
                self.fire[FIRE_ALPHA] = a * f_alpha
        else:
            cv = 0.0
            self.fire[FIRE_NPOS] = 0.0
            self.fire[FIRE_RESTARTS] += 1.0
            self.fire[FIRE_DT] = ti.max(self.fire[FIRE_DT] * f_dec, dt_min)
            self.fire[FIRE_ALPHA] = alpha0
        if m_piston > 0.0:
            mix = 0.0
            if P > 0.0:
                mix = a * ti.abs(vp) * ti.math.sign(fp)
            vp = cv * vp + mix
            vmax = self.piston_vmax[None]
            self.v_top[None] = ti.min(ti.max(vp, -vmax), vmax)
        for i in range(self.nlive[None]):
            self.v[i] = ti.cast(cv * ti.cast(self.v[i], ti.f64) +
                                cf * ti.cast(self.f[i], ti.f64), self.real)
            self.omega[i] = ti.cast(cv * ti.cast(self.omega[i], ti.f64) +
                                    cw * ti.cast(self.tau[i], ti.f64), self.real)

    @ti.kernel
    def _fire_steps_serial(self, nsteps: ti.i32, m_piston: ti.f64, dt_max: ti.f64, dt_min: ti.f64,
                           n_delay: ti.f64, f_inc: ti.f64, f_dec: ti.f64, alpha0: ti.f64,
                           f_alpha: ti.f64) -> ti.i32:
        s = 0
        while s < nsteps and self.fail[None] == 0 and self.nl.overflow[None] == 0:
            dt = self.fire[FIRE_DT]
            self.drift(dt)
            if self.nl.rebuild[None]:
                self.nl.update(self.x, self.r)
            self.interact(dt, False)
            self.kick(dt, False)
            self.fire[FIRE_TIME] += dt
            self._fire_mix(dt, m_piston, dt_max, dt_min, n_delay, f_inc, f_dec, alpha0, f_alpha)
            s += 1
        return s

    @ti.kernel
    def _fire_drift(self) -> ti.i32:
        self.drift(self.fire[FIRE_DT])
        return self._status()

    @ti.kernel
    def _fire_finish(self, m_piston: ti.f64, dt_max: ti.f64, dt_min: ti.f64, n_delay: ti.f64,
                     f_inc: ti.f64, f_dec: ti.f64, alpha0: ti.f64, f_alpha: ti.f64) -> ti.i32:
        dt = self.fire[FIRE_DT]
        self.interact(dt, False)
        self.kick(dt, False)
        self.fire[FIRE_TIME] += dt
        self._fire_mix(dt, m_piston, dt_max, dt_min, n_delay, f_inc, f_dec, alpha0, f_alpha)
        return self._status()

    def fire_steps(self, nsteps: int, dt_max: float, dt_min: float, m_piston: float = 0.0,
                   n_delay: int = 5,
                   f_inc: float = 1.1, f_dec: float = 0.5, alpha0: float = 0.1,
                   f_alpha: float = 0.99) -> int:
        """Up to nsteps velocity-Verlet steps with FIRE velocity mixing and an adaptive step
        (Bitzek, Koskinen, Gähler, Moseler & Gumbsch, Phys. Rev. Lett. 97, 170201 (2006),
        doi:10.1103/PhysRevLett.97.170201; its default parameters): a minimiser of the
        elastic energy, not a dynamics. It assumes a conservative force field and finds a
        local minimum near the start (the contact dashpots and the background damping only
        dissipate more). With friction the Mindlin springs integrate the tangential slip
        along FIRE's unphysical path, so the frictional state it ends in is one valid static
        packing, not the one the real dynamics would reach: compare statistics, not beds. The step, alpha and the counters live in
        :attr:`fire` (slots FIRE_*; the caller sets FIRE_DT and FIRE_ALPHA at the start).
        m_piston > 0: the top wall is a degree of freedom of mass m_piston (kg) under the
        load piston_target (see _fire_mix; the servo must be off). No heat. Stops early on
        a failure flag; returns the steps done. Forces must be current (see prime())."""
        if nsteps <= 0:
            return 0
        args = (float(m_piston), float(dt_max), float(dt_min), float(n_delay), float(f_inc),
                float(f_dec), float(alpha0), float(f_alpha))
        if not self.parallel:
            return int(self._fire_steps_serial(nsteps, *args))
        nl = self.nl
        status = int(self.read("fail") != 0)
        for k in range(nsteps):
            if status & 1:
                return k
            status = self._fire_drift()
            if self.always_rebuild or status & 2:
                if nl._build_kernel(self.x, self.r):
                    return k
            status = self._fire_finish(*args)
        return nsteps

    def prime(self, dt: float, heat: bool) -> None:
        """Compute forces for the current state before stepping (dt is not used: a zero step
        leaves the tangential springs as they are); the neighbour list is rebuilt first
        (OverflowError as NeighborList.build)."""
        self._list_stale = False
        if self.parallel:
            self.nl.build(self.x, self.r)
            self._interact_step(0.0, FORCES, heat)
        else:
            self._variant = heat
            if self._steps_serial(0.0, PRIME, heat):
                self.nl.check_overflow()

    def build_list(self, heat: bool | None = None, stepping: bool | None = None) -> None:
        """Rebuild the neighbour list now (OverflowError as NeighborList.build). A small bed
        (the serial path) whose run steps rebuilds it in the serial step kernel, in its heat
        variant `heat` (None: the one compiled last, else without heat): no kernel of its
        own to load. stepping (None: as set before, True at first): False for a run that
        never steps (frozen heat alone), which then builds with the list's own kernel, much
        smaller than the step kernel."""
        self._list_stale = False
        if heat is not None:
            self._variant = heat
        if stepping is not None:
            self._serial_list = stepping
        if self.parallel or not self._serial_list:
            self.nl.build(self.x, self.r)
        elif self._steps_serial(0.0, LIST_ONLY, self._variant):
            self.nl.check_overflow()

    def ensure_list(self) -> None:
        """Build the neighbour list if nothing has since the bed was loaded (a Simulation
        builds it when it is made; an Engine used alone, on its first read); what reads the
        list calls this first."""
        if self._list_stale:
            self.build_list()

    def reset_history(self):
        """Forget all tangential springs (after positions were overwritten); none of the wall
        springs is then nonzero (wall_mask clear). Through the copy kernel (no kernel of its
        own to load at start-up), one launch."""
        if self.friction:
            self.push("springs", dict(nl_xi=0, xi_w=0, wall_mask=0))

    # ------------------------------------------------------------------ frozen network
    @ti.func
    def _put_t(self, arr: ti.template(), s: ti.template(), val):
        """Entry s of a tangential column: a scalar in 2-D, 3 components in 3-D."""
        if ti.static(self.dim == 2):
            arr[s] = val
        else:
            for q in ti.static(range(3)):
                arr[s + (q,)] = val[q]

    @ti.kernel
    def _list_contacts(self, off: ti.types.ndarray(), pj: ti.types.ndarray(),
                       pfn: ti.types.ndarray(), pfd: ti.types.ndarray(),
                       pft: ti.types.ndarray(), pxi: ti.types.ndarray(),
                       pa: ti.types.ndarray(), pH: ti.types.ndarray(), pq: ti.types.ndarray(),
                       wt: ti.types.ndarray(), wfn: ti.types.ndarray(),
                       wfd: ti.types.ndarray(), wft: ti.types.ndarray(),
                       wxi: ti.types.ndarray(), wa: ti.types.ndarray(),
                       wH: ti.types.ndarray(), count: ti.i32):
        # every touching pair of the neighbour list (both directions; a half list: once),
        # particle i's rows at off[i]..off[i+1] in its list order (sorted by j); every wall
        # at (i, w), wt = 1 if touching. count = 1: only the number of touching pairs of
        # each particle, into off[i] (the other arrays untouched: placeholders will do), so
        # that counting and listing are one kernel to load
        for i in range(self.nlive[None]):
            s = 0 if count else off[i]
            xi_, vi, wi = self.xf(i), ti.cast(self.v[i], ti.f64), ti.cast(self.omega[i], ti.f64)
            ri, mi, ma = self.r[i], self.m[i], self.mat[i]
            for k in range(self.nl.count[i]):
                j = self.nl.nbr[i, k]
                d, dist2, rsum = self.touching(xi_, ri, j)
                if dist2 < rsum * rsum:
                    if not count:
                        sp = self.spring(i, k)
                        c = self.pair_contact(ri, mi, ma, vi, wi, j, d, dist2, sp, 0.0, True)
                        pj[s], pfn[s], pfd[s], pa[s], pH[s] = j, c.fe, c.fd, c.a, c.H
                        self._put_t(pft, (s,), c.ft)
                        self._put_t(pxi, (s,), sp)
                        pq[s] = c.H * (self.T[j] - self.T[i])  # heat from j into i (W)
                    s += 1
            if count:
                off[i] = s
            else:
                for w in range(self.nw):
                    self._list_wall(i, w, xi_, ri, mi, ma, vi, wi, wt, wfn, wfd, wft, wxi, wa,
                                    wH)

    @ti.func
    def _list_wall(self, i, w, xi_, ri, mi, ma, vi, wi, wt: ti.template(), wfn: ti.template(),
                   wfd: ti.template(), wft: ti.template(), wxi: ti.template(), wa: ti.template(),
                   wH: ti.template()):
        delta = ri - self.wall_gap(w, xi_)
        if delta > 0.0:
            sp = self.wall_spring(i, w)
            c = self.wall_contact(w, ri, mi, ma, vi, wi, delta, sp, 0.0, True)
            wt[i, w], wfn[i, w], wfd[i, w], wa[i, w], wH[i, w] = 1, c.fe, c.fd, c.a, c.H
            self._put_t(wft, (i, w), c.ft)
            self._put_t(wxi, (i, w), sp)

    def _listing(self) -> dict:
        """Run :meth:`_list_contacts` on the current neighbour list: NumPy columns of the
        pair rows of the list (both directions; a half list: each pair once, i < j; see
        :meth:`_both_ways`) (off: CSR offsets, owner i, j, fn, fd, ft, xi, a, H, q) and the dense
        (N, 2 dim) wall arrays (touch, fn, fd, ft, xi, a, H; zero where not touching)."""
        self.ensure_list()
        n, nw, D = self.n, self.nw, self.dim
        tshape = (lambda *s: s + (3,)) if D == 3 else (lambda *s: s)

        def columns(m, nr):  # the pair columns for m rows, the wall ones for nr particles
            return (dict(j=np.zeros(m, np.int32), fn=np.zeros(m), fd=np.zeros(m),
                         ft=np.zeros(tshape(m)), xi=np.zeros(tshape(m)), a=np.zeros(m),
                         H=np.zeros(m), q=np.zeros(m)),
                    dict(touch=np.zeros((nr, nw), np.int32), fn=np.zeros((nr, nw)),
                         fd=np.zeros((nr, nw)), ft=np.zeros(tshape(nr, nw)),
                         xi=np.zeros(tshape(nr, nw)), a=np.zeros((nr, nw)),
                         H=np.zeros((nr, nw))))

        def launch(off, p, w, count):
            self._list_contacts(off, p["j"], p["fn"], p["fd"], p["ft"], p["xi"], p["a"],
                                p["H"], p["q"], w["touch"], w["fn"], w["fd"], w["ft"],
                                w["xi"], w["a"], w["H"], count)

        cnt = np.zeros(n, np.int32)
        if n:
            launch(cnt, *columns(1, 1), 1)
        off = np.zeros(n + 1, np.int32)
        np.cumsum(cnt, out=off[1:])
        p, w = columns(max(int(off[-1]), 1), n)
        if n:
            launch(off, p, w, 0)
        k = int(off[-1])
        p = {key: v[:k] for key, v in p.items()}
        p["i"] = np.repeat(np.arange(n, dtype=np.int32), cnt)
        return dict(off=off, pairs=p, walls=w)

    def _both_ways(self, lst: dict) -> tuple[np.ndarray, dict]:
        """(CSR offsets, pair rows) of a :meth:`_listing` with every pair in both directions,
        sorted by (i, j): a half list's rows plus their (j, i) mirrors (the law is
        antisymmetric in n and q, and in the 3-D vectors ft and xi)."""
        off, p = lst["off"], lst["pairs"]
        if not self.half:
            return off, p
        # 2-D: ft and xi are scalars along t = (-n_y, n_x), which turns with n: the same
        # in j's frame; 3-D: vectors, reversed
        flip = 1.0 if self.dim == 2 else -1.0
        sign = {"ft": flip, "xi": flip, "q": -1.0}
        full = {key: np.concatenate([v, sign.get(key, 1) * v]) for key, v in p.items()
                if key not in ("i", "j")}
        full["i"] = np.concatenate([p["i"], p["j"]])
        full["j"] = np.concatenate([p["j"], p["i"]])
        order = np.lexsort((full["j"], full["i"]))
        full = {key: v[order] for key, v in full.items()}
        off = np.zeros(self.n + 1, np.int32)
        np.cumsum(np.bincount(full["i"], minlength=self.n), out=off[1:])
        return off, full

    def freeze(self) -> dict:
        """Compile the touching pairs into a fixed network of conductances (CSR).

        Returns:
            dict with numpy arrays: offsets (N+1), j, H (W/K), wall_H (N, 2 dim) (W/K).
        """
        self.build_list()
        lst = self._listing()
        off, p = self._both_ways(lst)
        j, H, wall_H = p["j"], p["H"], lst["walls"]["H"]
        # one network per engine, kept for its later freezes (its kernels compiled once);
        # a new one only when the pairs outgrow it
        net = self._network
        if net is None or net.nnz_rows < len(j):
            net = self._network = FrozenNetwork(self, bucket(max(len(j), 1)),
                                                self.frozen_parallel)
        net.load(off, j, H, wall_H, self.frozen_parallel)
        self.network = net
        self.set_wall_heating(self.pull("walls")["wall_on"])
        return dict(offsets=off, j=j, H=H, wall_H=wall_H)

    def set_wall_heating(self, active) -> None:
        """Switch walls' heat flow on (active: 4 bools); updates the frozen wall sums."""
        self.push("walls", dict(wall_on=np.asarray(active, np.int32)))
        if self.network is not None:
            self.network.set_wall_heating(active)

    def frozen_steps(self, dt: float, nsteps: int) -> None:
        """nsteps explicit Euler steps of the frozen network (see tpd_taichi.thermal)."""
        self.network.euler(dt, nsteps)

    def frozen_wall_flow(self) -> np.ndarray:
        """Instantaneous heat flow (W) from each wall into the bed for the current T."""
        if self.network is None:
            return self.pull("walls")["wall_q"]
        return self.network.wall_flow()

    # ------------------------------------------------------------------ diagnostics
    @ti.kernel
    def kinetic_energy(self) -> ti.f64:
        e = 0.0
        for i in range(self.nlive[None]):
            w2 = 0.0
            if ti.static(self.dim == 2):
                w2 = self.omega[i] ** 2
            else:
                w2 = self.omega[i].dot(self.omega[i])
            e += 0.5 * self.m[i] * self.v[i].dot(self.v[i]) + 0.5 * w2 / self.inv_I[i]
        return e

    def contacts(self) -> dict:
        """Touching particle pairs, each once (i < j), sorted by (i, j).

        Every value is the contact law evaluated at the current state (positions, velocities,
        spins and spring history) by the same function the force pass applies, without
        advancing the spring.

        Returns: dict of numpy arrays i, j; fn (N): the elastic normal force, which sets the
        contact radius and H; fd (N): the normal dashpot force (the normal force on i is
        (fn + fd) n >= 0, n from j to i); ft (N): the tangential force on i, in 2-D a scalar
        along t = (-n_y, n_x), in 3-D an (M, 3) vector in the tangent plane (Mindlin spring and
        its dashpot, capped at mu (fn + fd); 0 without friction); xi (m): the tangential
        spring (a scalar or (M, 3), like ft); a (m): contact radius (line law: strip
        half-width); H (W/K); q (W, from j into i).
        """
        return self._pairs_of(self._listing())

    def wall_contacts(self, wall_temperature: np.ndarray, wall_active: np.ndarray) -> dict:
        """Particle-wall contacts, sorted by (i, wall): i, wall (2-D: 0 left, 1 right, 2 bottom,
        3 top; 3-D: 0 left, 1 right, 2 front, 3 back, 4 bottom, 5 top), fn (N, elastic), fd (N,
        dashpot), ft (N, tangential: along t = (-n_y, n_x) of the wall's inward normal n in
        2-D, a vector in 3-D), xi (m, spring), a (m, contact radius or line half-width),
        H (W/K), q (W, from the wall into the particle; 0 where the wall is insulated); the
        same definitions as :meth:`contacts`."""
        return self._walls_of(self._listing(), wall_temperature, wall_active)

    def contact_lists(self, wall_temperature, wall_active) -> tuple[dict, dict]:
        """(:meth:`contacts`, :meth:`wall_contacts`) from one pass of the listing kernel."""
        lst = self._listing()
        return self._pairs_of(lst), self._walls_of(lst, wall_temperature, wall_active)

    @staticmethod
    def _pairs_of(lst: dict) -> dict:
        p = lst["pairs"]
        keep = p["j"] > p["i"]   # rows are sorted by (i, j) already (a half list: all kept)
        return {k: p[k][keep] for k in ("i", "j", "fn", "fd", "ft", "xi", "a", "H", "q")}

    def _walls_of(self, lst: dict, wall_temperature, wall_active) -> dict:
        w = lst["walls"]
        i, wall = np.nonzero(w["touch"])  # row-major: sorted by (i, wall)
        out = dict(i=i.astype(np.int64), wall=wall.astype(np.int64))
        out.update({k: w[k][i, wall] for k in ("fn", "fd", "ft", "xi", "a", "H")})
        T = self.pull("heat")["T"][i]
        out["q"] = np.where(np.asarray(wall_active, bool)[wall],
                            out["H"] * (np.asarray(wall_temperature, float)[wall] - T), 0.0)
        return out

    def _history_fields(self) -> dict:
        nl = self.nl
        d = dict(nl_nbr=nl.nbr, nl_count=nl.count, nl_x_ref=nl.x_ref, nl_rebuild=nl.rebuild,
                 nl_builds=nl.builds_done)
        if self.friction:
            d.update(nl_xi=nl.xi, xi_w=self.xi_w)
        return d

    STATE_GROUPS = ("motion", "heat", "walls", "history")

    def pull(self, group: str) -> dict:
        """Copies of a group of fields as NumPy arrays, by name, in one launch. Groups:
        motion (x, v, f, omega, tau), heat (T, Q), walls (wall_pos, v_top, piston_on,
        piston_target, piston_vmax, wall_force, piston_fe, piston_fdsum,
        piston_boost, wall_T, wall_on, wall_q, wall_energy, step_no, damping, spin_damping),
        history (the Verlet list: nl_nbr, nl_count, nl_x_ref, nl_rebuild, nl_builds, and with
        friction nl_xi, xi_w), setup (r, m, inv_m, inv_I, inv_C, mat and the pair / wall
        tables), flags (the failure record, the neighbour-list overflow, the FIRE minimiser's
        state), masks
        (wall_mask, see _walls) and with friction springs (nl_xi, xi_w, wall_mask: what
        :meth:`reset_history` clears)."""
        return self.io[group].pull()

    def push(self, group: str, arrays: dict) -> None:
        """Overwrite some or all fields of a group (see :meth:`pull`) from arrays by name."""
        self.io[group].push(arrays)
        if self.friction and (group == "history" or
                              (group == "springs" and "wall_mask" not in arrays)):
            self._unknown_wall_springs()  # wall springs written: any may be nonzero

    # the groups read() and write() reach, by field name (a name in both: the first)
    CONTROL_GROUPS = ("flags", "walls")

    def _control_group(self, name: str) -> str:
        for g in self.CONTROL_GROUPS:
            if name in self.io[g].names:
                return g
        raise KeyError(f"{name!r} is not a field of the groups {self.CONTROL_GROUPS}")

    def read(self, *names):
        """Values of fields of the flags and walls groups (see :meth:`pull`) by name, in one
        launch per group: a number for a 0-D field (int or float), else an array; one name
        gives its value, several a tuple. Instead of ``field[None]`` from Python, which
        loads an accessor kernel per field and direction at its first use (about 4 ms each
        with a warm cache on a 2-core CPU, some 15 of them in a short run) and then costs a
        launch per value."""
        got: dict = {}
        for g in dict.fromkeys(self._control_group(n) for n in names):
            got.update(self.pull(g))
        vals = tuple(got[n].item() if got[n].ndim == 0 else got[n] for n in names)
        return vals[0] if len(vals) == 1 else vals

    def write(self, **values) -> None:
        """Set fields of the flags and walls groups by name (see :meth:`read`): a number or
        an array for the whole field, or {index: value} for some of its entries (e.g. one
        wall's position, which reads the group first); a partial push per group (it reads
        back the fields not named)."""
        by: dict = {}
        for name, v in values.items():
            by.setdefault(self._control_group(name), {})[name] = v
        for g, vals in by.items():
            if any(isinstance(v, dict) for v in vals.values()):
                cur = self.pull(g)
                for name, v in vals.items():
                    if isinstance(v, dict):
                        for i, x in v.items():
                            cur[name][i] = x
                        vals[name] = cur[name]
            self.push(g, vals)  # (the fields not named are read back by the push)

    def _unknown_wall_springs(self):
        self.push("masks", dict(wall_mask=-1))

    def get_state(self) -> dict:
        """The time-varying fields as NumPy arrays: everything a bit-identical restart needs
        (particle state x, v, omega, T, the forces and torques of the last force pass that the
        next half kick uses, the Verlet list with its reference positions and tangential
        springs in its order, wall positions and piston servo state, wall heat sums, the step
        counter). The neighbour list's scratch arrays are rebuilt by every rebuild and are not
        state."""
        self.ensure_list()
        out = {}
        for g in self.STATE_GROUPS:
            out.update(self.pull(g))
        return out

    # state added after run files were first written, with the value a checkpoint without it
    # restores (piston_fdsum is recomputed by the force pass before the servo reads it)
    STATE_DEFAULTS = dict(piston_fdsum=0.0, piston_boost=1.0, spin_damping=0.0)

    def set_state(self, arrays: dict) -> None:
        """Restore :meth:`get_state` arrays (same bed, same capacity and laws)."""
        if "nl_nbr" in arrays:
            arrays = {**arrays, **(self._halve_list(arrays) if self.half else
                                   self._full_list(arrays))}
        for g in self.STATE_GROUPS:
            self.push(g, {k: arrays[k] if k in arrays or k not in self.STATE_DEFAULTS else
                          self.STATE_DEFAULTS[k] for k in self.io[g].names})
        self.nl.reslab()  # the half list's sweep must match the restored pairs
        self._list_stale = False  # the list restored
        self.clear_failure()

    def _halve_list(self, arrays: dict) -> dict:
        """A saved Verlet list as this engine keeps it: a full list (both directions, as
        checkpoints before December 2026 and GPU runs store it) keeps only its j > i slots,
        with their springs, in order; a half list comes back unchanged."""
        nbr = np.array(arrays["nl_nbr"])
        cnt = np.array(arrays["nl_count"])
        slots = np.arange(nbr.shape[1])[None, :]
        keep = (slots < cnt[:, None]) & (nbr > np.arange(len(nbr))[:, None])
        pos = np.cumsum(keep, axis=1) - 1        # new slot of each kept entry
        rows, cols = np.nonzero(keep)
        out = dict(nl_count=keep.sum(axis=1).astype(cnt.dtype))
        new = np.zeros_like(nbr)
        new[rows, pos[rows, cols]] = nbr[rows, cols]
        out["nl_nbr"] = new
        if "nl_xi" in arrays:
            xi = np.array(arrays["nl_xi"])
            nxi = np.zeros_like(xi)
            nxi[rows, pos[rows, cols]] = xi[rows, cols]
            out["nl_xi"] = nxi
        return out

    def _full_list(self, arrays: dict) -> dict:
        """A saved Verlet list as a full-list engine (a GPU) keeps it: a half list (each pair
        once, in the list of its lower index: CPU runs since December 2026) gets the (j, i)
        mirror of each slot, its spring the same (2-D: a scalar along the tangent, which
        turns with n) or reversed (3-D: a vector), each row sorted by j; a full list (a
        slot with j < i exists wherever any pair does) comes back unchanged."""
        nbr = np.array(arrays["nl_nbr"])
        cnt = np.array(arrays["nl_count"])
        n, cap = nbr.shape
        slots = np.arange(cap)[None, :]
        used = slots < cnt[:, None]
        if np.any(used & (nbr < np.arange(n)[:, None])):
            return {}
        rows, cols = np.nonzero(used)
        i = np.concatenate([rows, nbr[rows, cols]])
        j = np.concatenate([nbr[rows, cols], rows])
        order = np.lexsort((j, i))
        i, j = i[order], j[order]
        count = np.bincount(i, minlength=n)
        if count.size and count.max() > cap:
            raise ValueError(f"the saved neighbour list needs {int(count.max())} slots for a "
                             f"particle in both directions (a full list), this engine has "
                             f"{cap}: raise neighbors.capacity to resume here")
        start = np.concatenate([[0], np.cumsum(count)[:-1]])
        pos = np.arange(len(i)) - start[i]
        out = dict(nl_count=count.astype(cnt.dtype))
        new = np.zeros_like(nbr)
        new[i, pos] = j
        out["nl_nbr"] = new
        if "nl_xi" in arrays:
            xi = np.array(arrays["nl_xi"])
            sign = 1.0 if self.dim == 2 else -1.0
            both = np.concatenate([xi[rows, cols], sign * xi[rows, cols]])[order]
            nxi = np.zeros_like(xi)
            nxi[i, pos] = both
            out["nl_xi"] = nxi
        return out

    def clear_failure(self) -> None:
        """Forget a recorded failure (the state was replaced or forces are recomputed)."""
        self.write(fail=0, fail_count=0)

    def read_failure(self, flags: dict | None = None):
        """(code, particle, step) of the recorded failure, or None. step counts coupled steps
        from 1 (the step during which it happened). flags: a pull("flags") already made."""
        f = self.pull("flags") if flags is None else flags
        v = int(f["fail"])
        if v == 0:
            return None
        return v // (self.n + 1), v % (self.n + 1), int(f["fail_step"]) + 1


# ---------------------------------------------------------------------- engine pool
# Taichi compiles every kernel of an Engine for its own fields: some 20 kernels, about 1.5 s
# of CPU per Simulation even with the offline cache (whose keys name the fields, so a new
# engine in a process that already made others rarely hits it). An Engine whose bed has gone
# (its Simulation was garbage-collected) is kept here with its fields and compiled kernels,
# and the next Simulation of the same compile-time key (capacity buckets, laws, switches:
# _pool_key) reuses it through Engine.load, whatever its bed size, box or constants. Fields
# are never freed by Taichi before a reset, so keeping them costs no memory a new Engine
# would not take. runtime.reset() and re-initialisation empty the pool.
_POOL: dict = {}    # key -> idle engines
_BUSY: dict = {}    # key -> engines handed out and not yet released


def _pool_key(kw: dict) -> tuple:
    """Everything an Engine bakes into its fields' shapes and its kernels: the capacity
    buckets of the bed and of its neighbour grid, the material count, the laws and switches.
    The bed itself, its box, gravity and the other run-time constants (RUNTIME_ARGS) are
    not part of it."""
    r = np.asarray(kw["r"], np.float64)
    grid = grid_rows(r, float(kw["skin"]), _extent(kw))
    rest = tuple(sorted((k, str(v) if k == "real" else repr(v))
                        for k, v in kw.items() if k not in RUNTIME_ARGS))
    return (bucket(len(r)), grid, np.asarray(kw["pair"]["E"]).shape, HALF_LIST,
            AOS_LAYOUT) + rest


def engine_for(**kw) -> Engine:
    """An Engine for these arguments (those of :class:`Engine`): an idle pooled one of the
    same key, reloaded, or a new one. Hand it back with :func:`release_engine`."""
    import gc

    key = _pool_key(kw)
    idle = _POOL.get(key)
    if not idle and _BUSY.get(key):
        gc.collect()  # Simulations kept only by reference cycles release their engines
        idle = _POOL.get(key)
    if idle:
        e = idle.pop()
        try:
            e.load(**{k: kw[k] for k in RUNTIME_ARGS if k in kw})
        except BaseException:  # e.g. a bed past its capacity: the next load resets it all
            idle.append(e)
            raise
    else:
        e = Engine(**kw)
        e._pool_key = key
    _BUSY[key] = _BUSY.get(key, 0) + 1
    return e


def release_engine(e: Engine, generation: int) -> None:
    """Return an engine from :func:`engine_for` to the pool (its owner is gone). An engine
    whose compile-time switches were changed by hand (always_rebuild) is not reused."""
    from . import runtime

    key = getattr(e, "_pool_key", None)
    if key is None or generation != runtime.generation():
        return  # Taichi was reset since: the fields are gone
    _BUSY[key] = max(_BUSY.get(key, 1) - 1, 0)
    if not e.always_rebuild:
        _POOL.setdefault(key, []).append(e)


def clear_pool() -> None:
    """Forget every pooled engine (Taichi is being reset)."""
    _POOL.clear()
    _BUSY.clear()
