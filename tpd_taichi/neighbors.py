"""Neighbour search: a cell list built by counting sort, feeding a Verlet list with a skin.

The Verlet list is also the store of each contact's tangential history: particle i owns up to
``capacity`` slots (j, xi_ij), sorted by j, and a rebuild carries xi over to the new list for the
pairs that survive. Both (i, j) and (j, i) are stored, so the force pass is a pure gather (no
float atomics). A rebuild is triggered when any particle has moved more than skin / 2 since
the last build (flag set by the integrator), which guarantees no contact is missed.

Counting sort: count particles per cell (integer atomics), exclusive prefix sum, scatter. Each
particle's list is then sorted by j so that runs are deterministic whatever the thread count.
A full list is never truncated silently: ``overflow`` holds the particle and the slots it needed.

:func:`brute_force_pairs` is the O(N^2) oracle used by the tests.
"""


import numpy as np
import taichi as ti


@ti.data_oriented
class NeighborList:
    """Cell list + Verlet list for N particles in the box [0, width] x [0, height] (m).

    Args:
        n: particle count. capacity: slots per particle. width, height: box (m).
        cell_size: smallest cell edge (m), >= 2 r_max + skin. skin: Verlet skin (m).
        friction: keep a tangential history per slot.
    """

    def __init__(self, n: int, capacity: int, width: float, height: float, cell_size: float,
                 skin: float, friction: bool):
        self.n, self.capacity, self.skin, self.friction = n, capacity, skin, friction
        self.ncx = max(1, int(width // cell_size))
        self.ncy = max(1, int(height // cell_size))
        self.inv_cw = self.ncx / width
        self.inv_ch = self.ncy / height
        ncell = self.ncx * self.ncy
        self.cell_count = ti.field(ti.i32, ncell)
        self.cell_start = ti.field(ti.i32, ncell + 1)
        self.cell_of = ti.field(ti.i32, n)
        self.slot = ti.field(ti.i32, n)
        self.sorted = ti.field(ti.i32, n)
        self.nbr = ti.field(ti.i32, (n, capacity))
        self.count = ti.field(ti.i32, n)
        self.new_nbr = ti.field(ti.i32, (n, capacity))
        self.new_count = ti.field(ti.i32, n)
        hist = (n, capacity) if friction else (1, 1)
        self.xi = ti.field(ti.f64, hist)  # tangential spring displacement per slot (m)
        self.new_xi = ti.field(ti.f64, hist)
        self.x_ref = ti.Vector.field(2, ti.f64, n)  # positions at the last build (m)
        self.rebuild = ti.field(ti.i32, ())
        self.overflow = ti.field(ti.i32, ())  # particle id + 1 of an overflowing list, or 0
        self.overflow_need = ti.field(ti.i32, ())
        self.builds_done = ti.field(ti.i32, ())

    @ti.func
    def cell_xy(self, p):
        cx = ti.min(ti.max(ti.cast(ti.floor(p[0] * self.inv_cw), ti.i32), 0), self.ncx - 1)
        cy = ti.min(ti.max(ti.cast(ti.floor(p[1] * self.inv_ch), ti.i32), 0), self.ncy - 1)
        return cx, cy

    @ti.func
    def _bin(self, x: ti.template()):
        for c in range(self.ncx * self.ncy):
            if self.rebuild[None]:
                self.cell_count[c] = 0
        for i in range(self.n):
            if not self.rebuild[None]:
                continue
            cx, cy = self.cell_xy(x[i])
            c = cy * self.ncx + cx
            self.cell_of[i] = c
            self.slot[i] = ti.atomic_add(self.cell_count[c], 1)

    @ti.func
    def _prefix(self):
        if self.rebuild[None]:
            for c in range(self.ncx * self.ncy):  # serial: inside a branch
                self.cell_start[c + 1] = self.cell_start[c] + self.cell_count[c]

    @ti.func
    def _scatter(self):
        for i in range(self.n):
            if self.rebuild[None]:
                self.sorted[self.cell_start[self.cell_of[i]] + self.slot[i]] = i

    @ti.func
    def _gather(self, x: ti.template(), r: ti.template()):
        for i in range(self.n):
            if not self.rebuild[None]:
                continue
            xi_, ri = x[i], r[i]
            cx, cy = self.cell_xy(xi_)
            cnt = 0
            for oy in ti.static(range(-1, 2)):
                for ox in ti.static(range(-1, 2)):
                    nx, ny = cx + ox, cy + oy
                    if 0 <= nx < self.ncx and 0 <= ny < self.ncy:
                        c = ny * self.ncx + nx
                        for s in range(self.cell_start[c], self.cell_start[c + 1]):
                            j = self.sorted[s]
                            if j != i:
                                d = xi_ - x[j]
                                reach = ri + r[j] + self.skin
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
                    h = 0.0
                    if o < old_n and self.nbr[i, o] == j:
                        h = self.xi[i, o]
                    self.new_xi[i, a] = h

    @ti.func
    def _commit(self, x: ti.template()):
        for i in range(self.n):
            if not self.rebuild[None]:
                continue
            for a in range(self.new_count[i]):
                self.nbr[i, a] = self.new_nbr[i, a]
                if ti.static(self.friction):
                    self.xi[i, a] = self.new_xi[i, a]
            self.count[i] = self.new_count[i]
            self.x_ref[i] = x[i]

    @ti.func
    def update(self, x: ti.template(), r: ti.template()):
        """Rebuild when the rebuild flag is set (each loop is gated, so a kernel may call this
        every step at the cost of a flag test per element)."""
        self._bin(x)
        self._prefix()
        self._scatter()
        self._gather(x, r)
        self._commit(x)
        if self.rebuild[None]:
            self.builds_done[None] += 1
        self.rebuild[None] = 0

    @ti.kernel
    def _build_kernel(self, x: ti.template(), r: ti.template()):
        self.rebuild[None] = 1
        self.update(x, r)

    def build(self, x, r) -> None:
        """Rebuild the cell list and the Verlet list now from positions x and radii r."""
        self._build_kernel(x, r)
        self.check_overflow()

    def check_overflow(self) -> None:
        """Raises OverflowError naming the particle if a list overflowed since the last check."""
        if self.overflow[None]:
            i, need = self.overflow[None] - 1, self.overflow_need[None]
            raise OverflowError(f"neighbour list overflow: particle {i} has {need} neighbours "
                                f"within the skin, capacity is {self.capacity}; raise "
                                f"neighbors.capacity to at least {need} or lower neighbors.skin")

    @property
    def builds(self) -> int:
        """Number of list builds so far."""
        return int(self.builds_done[None])

    def pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """Current list as unique pairs (i < j), sorted; includes pairs within the skin."""
        nb, cnt = self.nbr.to_numpy(), self.count.to_numpy()
        ii = np.repeat(np.arange(self.n), cnt)
        jj = np.concatenate([nb[i, :c] for i, c in enumerate(cnt)]) if self.n else np.zeros(0, int)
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
