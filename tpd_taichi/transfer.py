"""Host <-> device copies of many Taichi fields in one kernel launch.

``field.to_numpy()`` / ``from_numpy()`` compile (or load from the offline cache) and link one
small kernel per field, the first time each field is copied: about 25-30 ms each on a 2-core
CPU with a warm cache, and a Simulation copies some 70 fields (state, walls, tables). A
:class:`Bundle` copies a fixed group of fields through one flat f64 buffer with one kernel
for both directions, so a group costs one kernel instantiation however many fields it holds;
the bundles made together by :func:`bundles` (an engine's groups) share one kernel, and each
copy is one parallel loop.

The copies are exact: f32, i32 and i64 values round-trip through f64 unchanged (integers up
to 2^53).

Fields allocated for more rows than are in use (an engine's particle fields are sized to a
capacity bucket, so that beds of nearby sizes share compiled kernels: see
:func:`tpd_taichi.engine.bucket`) are named in ``rows``: their first axis is read and written
only up to :attr:`Bundle.live` rows.
"""

import itertools
import math

import numpy as np
import taichi as ti


def _layout(fld):
    """(shape, components, numpy dtype) of a scalar or vector/matrix field."""
    shape = tuple(fld.shape)
    n = getattr(fld, "n", None)
    m = getattr(fld, "m", None)
    if n is None:  # scalar field
        ncomp, cshape = 1, ()
    elif m in (None, 1) and getattr(fld, "ndim", 1) == 1:
        ncomp, cshape = n, (n,)
    else:
        ncomp, cshape = n * m, (n, m)
    return shape, ncomp, cshape, ti.lang.util.to_numpy_type(fld.dtype)


@ti.func
def _index(k, shape: ti.template()):
    """The grouped index of row-major linear index k in a field of this shape."""
    I = ti.Vector(ti.static([0] * len(shape)))
    for d in ti.static(range(len(shape) - 1, -1, -1)):
        I[d] = k % shape[d]
        k //= shape[d]
    return I


@ti.data_oriented
class _Copier:
    """The one copy kernel of a set of bundles (see :func:`bundles`): bundle ``which`` to or
    from its buffer. A kernel costs its translation and loading at every run's start-up
    (about 10-30 ms each on a 2-core CPU with a warm cache) and its compilation with a cold
    one, whatever it holds; so a set of bundles shares one, each field once per bundle that
    holds it. And each launch runs one parallel loop over the elements of its bundle's
    largest field, whatever the bundle holds: on the CPU every parallel loop of a launch
    wakes Taichi's thread pool (about 0.1 ms on a 2-core VM, even for a loop of no
    iteration), which a loop per field, or per bundle and shape, paid for every field or
    bundle at every copy."""

    def __init__(self):
        self.plans = []  # per bundle: [(shape, [(field, offset, components, comps)])]
        self.used = False  # the kernel is compiled with the bundles added before its first use

    def add(self, spec, fields) -> int:
        if self.used:
            raise RuntimeError("a bundle added to a copy kernel already in use")
        by_shape: dict = {}  # shape -> the fields of that shape, in order of first appearance
        for (off, shape, ncomp, cshape, _), f in zip(spec, fields):
            comps = list(itertools.product(*[range(c) for c in cshape]))  # () for a scalar
            by_shape.setdefault(shape, []).append((f, off, ncomp, comps))
        self.plans.append(list(by_shape.items()))
        return len(self.plans) - 1

    @ti.kernel
    def copy(self, buf: ti.types.ndarray(dtype=ti.f64, ndim=1), out: ti.i32, which: ti.i32,
             span: ti.i32):
        """Every field of bundle `which` into buf (out = 1) or from it (out = 0); span: the
        element count of its largest field (1 for 0-D fields only). Direction and bundle are
        run-time arguments: one kernel for all, one parallel loop per launch."""
        for k in range(span):
            for b in ti.static(range(len(self.plans))):
                if which == b:
                    for g in ti.static(range(len(self.plans[b]))):
                        shape, items = ti.static(self.plans[b][g])
                        if ti.static(len(shape) == 0):
                            if k == 0:
                                for q in ti.static(range(len(items))):
                                    f, off, ncomp, comps = ti.static(items[q])
                                    if ti.static(len(comps[0]) == 0):
                                        if out:
                                            buf[off] = ti.cast(f[None], ti.f64)
                                        else:
                                            f[None] = ti.cast(buf[off], f.dtype)
                                    elif out:
                                        for c in ti.static(range(ncomp)):
                                            buf[off + c] = ti.cast(f[None][comps[c]], ti.f64)
                                    else:
                                        for c in ti.static(range(ncomp)):
                                            f[None][comps[c]] = ti.cast(buf[off + c], f.dtype)
                        elif k < ti.static(math.prod(shape)):
                            I = _index(k, shape)
                            for q in ti.static(range(len(items))):
                                f, off, ncomp, comps = ti.static(items[q])
                                if ti.static(len(comps[0]) == 0):
                                    if out:
                                        buf[off + k] = ti.cast(f[I], ti.f64)
                                    else:
                                        f[I] = ti.cast(buf[off + k], f.dtype)
                                elif out:
                                    for c in ti.static(range(ncomp)):
                                        buf[off + k * ncomp + c] = ti.cast(f[I][comps[c]],
                                                                           ti.f64)
                                else:
                                    for c in ti.static(range(ncomp)):
                                        f[I][comps[c]] = ti.cast(buf[off + k * ncomp + c],
                                                                 f.dtype)


def bundles(groups: dict, rows=()) -> dict:
    """Bundles of several groups of fields (name -> {field name: field}) sharing one copy
    kernel (one kernel to compile and load at start-up, not one per group); ``rows`` as in
    :class:`Bundle`, for every group (each takes the names it holds)."""
    rows = frozenset(rows)
    copier = _Copier()
    return {g: Bundle(fields, rows=rows & set(fields), _copier=copier)
            for g, fields in groups.items()}


class Bundle:
    """A fixed, named group of fields copied to and from NumPy in one launch each way.

    Args:
        fields: name -> Taichi field (scalar, vector or matrix; any shape, 0-D included).
        rows: names of the fields whose first axis is a capacity of which only the first
            :attr:`live` rows are in use (pull returns those rows, push writes them and zeros
            the rest); ``live`` starts at the full first axis.

    Several groups share one kernel through :func:`bundles`.
    """

    def __init__(self, fields: dict, rows=(), _copier: "_Copier | None" = None):
        self.rows = frozenset(rows)
        unknown = self.rows - set(fields)
        if unknown:
            raise KeyError(f"rows not in this bundle: {sorted(unknown)}")
        self.live = None  # rows in use of the fields in self.rows (None: all)
        self.names = list(fields)
        self.fields = list(fields.values())
        self.spec = []   # (offset, shape, components, component shape, numpy dtype)
        off = 0
        for f in self.fields:
            shape, ncomp, cshape, dt = _layout(f)
            self.spec.append((off, shape, ncomp, cshape, dt))
            off += math.prod(shape) * ncomp
        self.size = max(off, 1)
        if self.size > 2**31 - 1:  # the kernel's buffer offsets are i32
            raise ValueError(f"{self.size} values in one copy of the fields {self.names}: more "
                             f"than the 2^31 - 1 a copy kernel can index (fewer particles or a "
                             f"smaller neighbors.capacity)")
        self._copier = _copier if _copier is not None else _Copier()
        self._which = self._copier.add(self.spec, self.fields)
        self._span = max([math.prod(sp[1]) for sp in self.spec] + [1])  # the copy loop's length

    def _copy(self, buf, out: int):
        """Every field into buf (out = 1) or from it (out = 0)."""
        self._copier.used = True
        self._copier.copy(buf, out, self._which, self._span)

    def _pack(self, buf):
        self._copy(buf, 1)

    def _unpack(self, buf):
        self._copy(buf, 0)

    def _shape(self, name, shape):
        """The shape a field is seen with: its live rows only, for a field in rows."""
        if name in self.rows and self.live is not None:
            return (min(int(self.live), shape[0]),) + shape[1:]
        return shape

    def pull(self) -> dict:
        """Every field as a NumPy array of its own dtype and shape (fresh copies), by name;
        a field in rows has its live rows only."""
        buf = np.empty(self.size, np.float64)
        self._pack(buf)
        out = {}
        for name, (off, shape, ncomp, cshape, dt) in zip(self.names, self.spec):
            shape = self._shape(name, shape)
            k = math.prod(shape) * ncomp
            out[name] = buf[off:off + k].reshape(shape + cshape).astype(dt)
        return out

    def push(self, arrays: dict) -> None:
        """Overwrite fields from NumPy arrays (or scalars, which fill a field) by name. Fields
        not named keep their values (they are read back first), so a partial update costs one
        extra launch."""
        names = set(arrays)
        unknown = names - set(self.names)
        if unknown:
            raise KeyError(f"not in this bundle: {sorted(unknown)}")
        buf = np.empty(self.size, np.float64)
        if names != set(self.names):
            self._pack(buf)
        for name, (off, shape, ncomp, cshape, _) in zip(self.names, self.spec):
            if name in arrays:
                a = np.asarray(arrays[name])
                full = math.prod(shape) * ncomp
                shape = self._shape(name, shape)
                buf[off + math.prod(shape) * ncomp:off + full] = 0.0  # rows not in use
                want = shape + cshape
                if a.ndim == 0:  # a scalar fills the field
                    a = np.broadcast_to(a, want)
                if a.shape != want:
                    raise ValueError(f"{name}: expected shape {want}, got {a.shape}")
                buf[off:off + math.prod(shape) * ncomp] = a.reshape(-1)
        self._unpack(buf)
