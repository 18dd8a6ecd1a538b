"""Neighbour search: a cell list built by counting sort, feeding a Verlet list with a skin.

The Verlet list is also the store of each contact's tangential history: particle i owns up to
``capacity`` slots (j, xi_ij), sorted by j, and a rebuild carries xi over to the new list for the
pairs that survive. A full list stores both (i, j) and (j, i), so the force pass is a pure
gather (no float atomics); a half list (``half=True``, the CPU engine) stores each pair once,
in the list of its lower index, and the force pass evaluates it once and adds its reaction to j
without atomics by sweeping blocks of horizontal cell slabs in two phases (see
:meth:`NeighborList.block_range`). A rebuild is triggered when any particle has moved more
than skin / 2 since the last build (flag set by the integrator), which guarantees no contact
is missed.

Counting sort: count particles per cell (integer atomics), exclusive prefix sum, scatter. Each
particle's list is then sorted by j so that runs are deterministic whatever the thread count.
A full list is never truncated silently: ``overflow`` holds the particle and the slots it needed.

:func:`brute_force_pairs` is the O(N^2) oracle used by the tests.
"""


import itertools

import numpy as np
import taichi as ti

from .contact import zero_tangent
from .transfer import Bundle


# slots of NeighborList.gi: cells per axis (3), cells, slabs, cells per slab, sweep blocks
GI_NC, GI_NCELL, GI_NSLAB, GI_SLAB_CELLS, GI_NBLOCK = 0, 3, 4, 5, 6
GI_SLOTS = 7


@ti.data_oriented
class NeighborList:
    """Cell list + Verlet list for N particles in a box [0, L_0] x ... x [0, L_(d-1)] (m), in 2-D
    or 3-D (the cell stencil is 3^d cells).

    Args:
        n: particle count. capacity: slots per particle. extent: box edges (m), (width,
            height) in 2-D, (width, depth, height) in 3-D.
        cell_size: smallest cell edge (m), >= 2 r_max + skin. skin: Verlet skin (m).
        friction: keep a tangential history per slot (a scalar in 2-D, a 3-vector in 3-D).
        half: list each pair once, as j > i in the list of i (default: both directions).
        tasks: with half, the parallel tasks of each phase of the slab sweep (the CPU
            threads; see :meth:`block_range`).
        rows, grid_rows: particle rows and grid rows (cells + 1) to allocate (default: n and
            this box's cells + 1). The count, the grid and the skin are run-time values
            (:meth:`configure`): a list sized for more serves smaller beds and other boxes
            with the same compiled kernels.
        live: a 0-D i32 field holding the particle count (an engine's), else the list's own.
    """

    def __init__(self, n: int, capacity: int, extent, cell_size: float,
                 skin: float, friction: bool, half: bool = False, tasks: int = 1,
                 rows: int | None = None, grid_rows: int | None = None, live=None):
        self.capacity, self.friction = capacity, friction
        self.half = bool(half)
        self.dim = len(extent)
        self.max_tasks = max(1, int(tasks))
        # fields are sized once: rows particles (>= n) and grid_rows cells (>= the cells + 1);
        # the particle count, the grid and the skin are run-time values (configure), so that
        # beds of other sizes and boxes reuse the compiled kernels
        self.rows = max(int(n if rows is None else rows), 1)
        ncell0 = int(np.prod(self.grid(extent, cell_size)))
        self.grid_rows = max(int(ncell0 + 1 if grid_rows is None else grid_rows), 2)
        # run-time sizes: GI_* slots of gi (counts), inv_c (1/m) per axis, the skin (m)
        self.gi = ti.field(ti.i32, GI_SLOTS)
        self.inv_cf = ti.field(ti.f64, 3)
        self.skin_f = ti.field(ti.f64, ())
        # the live particle count: the owner's field (an engine's), or this list's own
        self.live = live if live is not None else ti.field(ti.i32, ())
        if self.half:  # the particles of each slab in index order (see block_range)
            self.slab_start = ti.field(ti.i32, self.grid_rows)
            self.slab_fill = ti.field(ti.i32, self.grid_rows)
            self.slab_list = ti.field(ti.i32, self.rows)
            self.block_slab = ti.field(ti.i32, 2 * self.max_tasks + 1)  # first slab of each block
        self.stencil = list(itertools.product(range(-1, 2), repeat=self.dim))
        rows_ = self.rows
        self.cell_count = ti.field(ti.i32, self.grid_rows)
        self.cell_start = ti.field(ti.i32, self.grid_rows)
        self.cell_of = ti.field(ti.i32, rows_)
        self.slot = ti.field(ti.i32, rows_)
        self.sorted = ti.field(ti.i32, rows_)
        # the slot tables (particle, slot) are laid out slot-major: slot k of consecutive
        # particles is contiguous (see slot_table)
        self.nbr = slot_table(ti.i32, rows_, capacity)
        self.count = ti.field(ti.i32, rows_)
        self.new_nbr = slot_table(ti.i32, rows_, capacity)
        self.new_count = ti.field(ti.i32, rows_)
        hist = (rows_, capacity) if friction else (1, 1)
        comp = None if self.dim == 2 else 3  # the spring: along t in 2-D, a 3-vector in 3-D
        self.xi = slot_table(ti.f64, *hist, comp)  # tangential spring displacement (m)
        self.new_xi = slot_table(ti.f64, *hist, comp)
        self.x_ref = ti.Vector.field(self.dim, ti.f64, rows_)  # positions at the last build (m)
        self.rebuild = ti.field(ti.i32, ())
        self.overflow = ti.field(ti.i32, ())  # particle id + 1 of an overflowing list, or 0
        self.overflow_need = ti.field(ti.i32, ())
        self.builds_done = ti.field(ti.i32, ())
        self._io = None
        self.configure(n, extent, cell_size, skin, own_count=live is None)

    @staticmethod
    def grid(extent, cell_size: float) -> tuple:
        """Cells per axis of a box (m) with cells of at least cell_size (m)."""
        return tuple(max(1, int(e // cell_size)) for e in extent)

    def configure(self, n: int, extent, cell_size: float, skin: float,
                  own_count: bool = True) -> None:
        """Set the run-time sizes: n particles (<= rows), the grid of a box (m) with cells of at
        least cell_size (m; cells + 1 <= grid_rows), the skin (m). own_count: write them and
        the live count to the fields now (else the owner writes :attr:`sizes` to
        :meth:`size_fields`, and its count, itself). The list is rebuilt by :meth:`build`."""
        nc = self.grid(extent, cell_size)
        ncell = int(np.prod(nc))
        if n > self.rows or ncell + 1 > self.grid_rows:
            raise ValueError(f"neighbour list sized for {self.rows} particles and "
                             f"{self.grid_rows - 1} cells, asked for {n} and {ncell}")
        self.n, self.skin = int(n), float(skin)
        self.nc, self.ncell = nc, ncell
        self.inv_c = tuple(c / e for c, e in zip(nc, extent))
        # a slab: the cells of one index along the last (vertical) axis (the half list's
        # sweep, see block_range)
        self.nslab, self.slab_cells = nc[-1], int(np.prod(nc[:-1]))
        # the slab sweep: 2 x tasks blocks of >= 2 slabs each (fewer tasks on a short grid)
        self.tasks = max(1, min(self.max_tasks, self.nslab // 4))
        self.nblock = 2 * self.tasks if self.nslab >= 4 else 1
        gi = np.zeros(GI_SLOTS, np.int32)
        gi[GI_NC:GI_NC + self.dim] = nc
        gi[GI_NCELL], gi[GI_NSLAB], gi[GI_SLAB_CELLS], gi[GI_NBLOCK] = \
            ncell, self.nslab, self.slab_cells, self.nblock
        inv = np.zeros(3)
        inv[:self.dim] = self.inv_c
        # the run-time sizes, by field: an engine writes them with its own fields (one copy
        # kernel for all); a list of its own writes them here
        self.sizes = dict(gi=gi, inv_c=inv, skin=self.skin)
        if own_count:
            if self._io is None:
                self._io = Bundle(dict(self.size_fields(), live=self.live))
            self._io.push(dict(self.sizes, live=self.n))

    def size_fields(self) -> dict:
        """The fields of the run-time sizes, by the names of :attr:`sizes`."""
        return dict(gi=self.gi, inv_c=self.inv_cf, skin=self.skin_f)

    @ti.func
    def cell_of_pos(self, p):
        """Integer cell coordinates of position p (m), clamped to the grid."""
        return ti.Vector([ti.min(ti.max(ti.cast(ti.floor(p[a] * self.inv_cf[a]), ti.i32), 0),
                                 self.gi[GI_NC + a] - 1) for a in ti.static(range(self.dim))])

    @ti.func
    def cell_index(self, c):
        """Linear index of cell coordinates c (x fastest)."""
        idx = c[self.dim - 1]
        for a in ti.static(list(reversed(range(self.dim - 1)))):
            idx = idx * self.gi[GI_NC + a] + c[a]
        return idx

    @ti.func
    def _bin(self, x: ti.template()):
        for c in range(self.gi[GI_NCELL]):
            if self.rebuild[None]:
                self.cell_count[c] = 0
        for i in range(self.live[None]):
            if not self.rebuild[None]:
                continue
            c = self.cell_index(self.cell_of_pos(x[i]))
            self.cell_of[i] = c
            self.slot[i] = ti.atomic_add(self.cell_count[c], 1)

    @ti.func
    def _prefix(self):
        # A scan: each cell reads the start its predecessor just wrote, so the loop must run
        # serially. Being inside the branch is not enough: in _build_kernel the flag is set
        # one statement earlier, Taichi folds the branch away and the loop became a parallel
        # top-level loop (a second thread started half-way through the cells from the start
        # left by the previous build, and the cells just below the middle lost particles).
        if self.rebuild[None]:
            ti.loop_config(serialize=True)
            for c in range(self.gi[GI_NCELL]):
                self.cell_start[c + 1] = self.cell_start[c] + self.cell_count[c]

    @ti.func
    def _scatter(self):
        for i in range(self.live[None]):
            if self.rebuild[None]:
                self.sorted[self.cell_start[self.cell_of[i]] + self.slot[i]] = i

    @ti.func
    def _gather(self, x: ti.template(), r: ti.template()):
        for i in range(self.live[None]):
            if not self.rebuild[None]:
                continue
            xi_, ri = x[i], r[i]
            c0 = self.cell_of_pos(xi_)
            cnt = 0
            # the 3^dim cells around, in a run-time loop (unrolled, the cell code was 9 or 27
            # copies to translate and compile at every start-up); the cell order does not
            # matter: the list is sorted by j below
            for o in range(ti.static(len(self.stencil))):
                cc = c0
                for a in ti.static(range(self.dim)):
                    cc[a] += (o // ti.static(3 ** (self.dim - 1 - a))) % 3 - 1
                inside = True
                for a in ti.static(range(self.dim)):
                    if cc[a] < 0 or cc[a] >= self.gi[GI_NC + a]:
                        inside = False
                if inside:
                    c = self.cell_index(cc)
                    for s in range(self.cell_start[c], self.cell_start[c + 1]):
                        j = self.sorted[s]
                        if j != i and (not ti.static(self.half) or j > i):
                            d = xi_ - x[j]
                            reach = ri + r[j] + self.skin_f[None]
                            if d.dot(d) < reach * reach:
                                if cnt < self.capacity:
                                    self.new_nbr[i, cnt] = j
                                cnt += 1
            if cnt > self.capacity:
                ti.atomic_max(self.overflow_need[None], cnt)
                self.overflow[None] = i + 1
                cnt = self.capacity
            # insertion sort by j: deterministic order of the force sums
            for a in range(1, cnt):
                key = self.new_nbr[i, a]
                b = a - 1
                while b >= 0 and self.new_nbr[i, b] > key:
                    self.new_nbr[i, b + 1] = self.new_nbr[i, b]
                    b -= 1
                self.new_nbr[i, b + 1] = key
            self.new_count[i] = cnt
            if ti.static(self.friction):
                # carry the history of surviving pairs (both lists sorted by j: one merge pass)
                o = 0
                old_n = self.count[i]
                for a in range(cnt):
                    j = self.new_nbr[i, a]
                    while o < old_n and self.nbr[i, o] < j:
                        o += 1
                    h = zero_tangent(self.dim)
                    if o < old_n and self.nbr[i, o] == j:
                        h = self.xi[i, o]
                    self.new_xi[i, a] = h

    @ti.func
    def _commit(self, x: ti.template()):
        for i in range(self.live[None]):
            if not self.rebuild[None]:
                continue
            for a in range(self.new_count[i]):
                self.nbr[i, a] = self.new_nbr[i, a]
                if ti.static(self.friction):
                    self.xi[i, a] = self.new_xi[i, a]
            self.count[i] = self.new_count[i]
            self.x_ref[i] = x[i]

    @ti.func
    def _slabs(self):
        if self.rebuild[None]:
            self._slab_sort()

    @ti.func
    def _slab_sort(self):
        # the particles of each slab in index order: a stable counting sort, serial (it runs
        # once per rebuild; index order keeps a sweep's memory access close to sequential
        # for beds generated layer by layer, and makes the order independent of the cell
        # list's, which atomics fill in thread order); then the blocks' bounds, each block
        # >= 2 slabs, cut where the particle count passes k n / nblock
        ti.loop_config(serialize=True)
        for s in range(self.gi[GI_NSLAB] + 1):
            self.slab_start[s] = 0
        ti.loop_config(serialize=True)
        for i in range(self.live[None]):
            self.slab_start[self.cell_of[i] // self.gi[GI_SLAB_CELLS] + 1] += 1
        ti.loop_config(serialize=True)
        for s in range(self.gi[GI_NSLAB]):
            self.slab_start[s + 1] += self.slab_start[s]
            self.slab_fill[s] = self.slab_start[s]
        ti.loop_config(serialize=True)
        for i in range(self.live[None]):
            s = self.cell_of[i] // self.gi[GI_SLAB_CELLS]
            self.slab_list[self.slab_fill[s]] = i
            self.slab_fill[s] += 1
        ti.loop_config(serialize=True)
        nblock, nslab = self.gi[GI_NBLOCK], self.gi[GI_NSLAB]
        for k in range(nblock + 1):
            b = nslab
            if k < nblock:
                b = 0
                if k > 0:  # after the previous bound, leaving 2 slabs per later block
                    b = self.block_slab[k - 1] + 2
                    want = k * self.live[None] // nblock
                    while b < nslab - 2 * (nblock - k) and \
                            self.slab_start[b] < want:
                        b += 1
            self.block_slab[k] = b

    @ti.kernel
    def _reslab_kernel(self):
        for i in range(self.live[None]):
            self.cell_of[i] = self.cell_index(self.cell_of_pos(self.x_ref[i]))
        self._slab_sort()

    def reslab(self) -> None:
        """Recompute the sweep's slabs and blocks for a list restored from a checkpoint: from
        the positions it was built at (x_ref), so that they match its pairs; the list itself
        is left as it is (a restart stays bit-identical)."""
        if self.half:
            self._reslab_kernel()

    @ti.func
    def block_range(self, block):
        """(first, end) positions in ``slab_list`` of the particles of sweep block ``block``:
        its slabs (the cells of one index along the last axis, binned at the last build),
        each in index order. Every neighbour of a particle in slab s was binned in slab
        s - 1, s or s + 1 (the cell stencil) and a block holds >= 2 slabs, so the pairs of
        blocks 0, 2, 4 ... (or 1, 3, 5 ...) never write the same particle: each phase of the
        sweep runs its blocks in parallel, each block serially."""
        return self.slab_start[self.block_slab[block]], \
            self.slab_start[self.block_slab[block + 1]]

    @ti.func
    def update(self, x: ti.template(), r: ti.template()):
        """Rebuild when the rebuild flag is set (each loop is gated, so a kernel may call this
        every step at the cost of a flag test per element)."""
        self._bin(x)
        self._prefix()
        self._scatter()
        self._gather(x, r)
        if ti.static(self.half):
            self._slabs()
        self._commit(x)
        if self.rebuild[None]:
            self.builds_done[None] += 1
        self.rebuild[None] = 0

    @ti.kernel
    def _build_kernel(self, x: ti.template(), r: ti.template()) -> ti.i32:
        """A rebuild now; returns the overflow flag (nonzero: a list overflowed)."""
        self.rebuild[None] = 1
        self.update(x, r)
        return self.overflow[None]

    def build(self, x, r) -> None:
        """Rebuild the cell list and the Verlet list now from positions x and radii r."""
        if self._build_kernel(x, r):  # the launch returns the overflow flag
            self.check_overflow()

    def check_overflow(self, flags: tuple | None = None) -> None:
        """Raises OverflowError naming the particle if a list overflowed since the last check.
        flags: (overflow, overflow_need) already read (else they are read here)."""
        over, need = (self.overflow[None], self.overflow_need[None]) if flags is None \
            else map(int, flags)
        if over:
            i = over - 1
            raise OverflowError(f"neighbour list overflow: particle {i} has {need} neighbours "
                                f"within the skin, capacity is {self.capacity}; raise "
                                f"neighbors.capacity to at least {need} or lower neighbors.skin")

    @property
    def builds(self) -> int:
        """Number of list builds so far."""
        return int(self.builds_done[None])

    def pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """Current list as unique pairs (i < j), sorted; includes pairs within the skin."""
        return list_pairs(self.nbr.to_numpy()[:self.n], self.count.to_numpy()[:self.n])


def slot_table(dtype, rows: int, slots: int, comp: int | None = None):
    """A (rows, slots) field of a Verlet list (neighbour ids or spring histories; comp:
    components of a vector entry), laid out slot-major: entry (i, k) is next to (i + 1, k).

    A half list's row holds a few pairs (2-D: about 3 of 16 or 24 slots), so row-major rows
    used one or two cache lines out of every two or three, a sparse stride whose speed
    depended on where the table landed: the 2-D 100k coupled step cost 35-45 % more CPU
    when the spring table started at 0-40 bytes into a cache line than at 48 or 56 (CPU,
    1 thread, every other layout the same, December 2026), and each table offset depends on
    every field allocated before it. Slot-major, the first slots of consecutive particles
    are dense streams: the step measured as fast as the best row-major layout or faster on 1
    and 2 threads in 2-D and 3-D, also with a rebuild every step, except the 2-D 100k bed at the
    default capacity 16 on 1 thread (8 % slower than it, 18 % faster than the layout it
    replaced; bench/ab.py, README "Against LAMMPS"). On a GPU the threads of consecutive
    particles read consecutive entries (not tested: no GPU lent). Kernels index (i, k)
    either way."""
    f = ti.field(dtype) if comp is None else ti.Vector.field(comp, dtype)
    ti.root.dense(ti.j, slots).dense(ti.i, rows).place(f)
    return f


def list_pairs(nbr: np.ndarray, count: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique pairs (i < j), sorted, of a Verlet list given as its slots (n, capacity) and
    the slots used per particle (n,)."""
    n = len(count)
    ii = np.repeat(np.arange(n), count)
    jj = np.concatenate([nbr[i, :c] for i, c in enumerate(count)]) if n else np.zeros(0, int)
    keep = ii < jj
    i, j = ii[keep], jj[keep]
    s = np.lexsort((j, i))
    return i[s], j[s]


def brute_force_pairs(x: np.ndarray, r: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """O(N^2) oracle: all pairs i < j with |x_i - x_j| < r_i + r_j + margin, sorted."""
    d2 = np.sum((x[:, None, :] - x[None, :, :]) ** 2, axis=-1)
    reach = (r[:, None] + r[None, :] + margin) ** 2
    i, j = np.nonzero(np.triu(d2 < reach, k=1))
    return i, j
