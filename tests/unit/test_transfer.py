"""transfer.Bundle: every field of a group to and from NumPy through one kernel, exactly."""

import numpy as np
import taichi as ti

from tpd_taichi.transfer import Bundle, bundles


def test_bundle_round_trips_every_kind_of_field_exactly():
    """f64 vectors, f32 and i32 scalars, i64 and f64 0-D fields and a matrix field, of several
    shapes (some alike) in the kernel's one loop: pushed values come back bit for bit (f32
    and integers up to 2^53 through the f64 buffer); a partial push leaves the fields it does
    not name as they were."""
    rng = np.random.default_rng(0)
    fields = dict(x=ti.Vector.field(3, ti.f64, shape=7), s=ti.field(ti.f32, shape=(2, 5)),
                  k=ti.field(ti.i32, shape=7), z=ti.field(ti.i64, shape=()),
                  m=ti.Matrix.field(2, 2, ti.f64, shape=3), w=ti.field(ti.f64, shape=()),
                  u=ti.Vector.field(2, ti.f32, shape=(2, 5)))
    b = Bundle(fields)
    want = dict(x=rng.normal(size=(7, 3)), s=rng.normal(size=(2, 5)).astype(np.float32),
                k=rng.integers(-2**31, 2**31 - 1, size=7, dtype=np.int32),
                z=np.array(2**53 - 1, dtype=np.int64), m=rng.normal(size=(3, 2, 2)),
                w=np.array(-0.3), u=rng.normal(size=(2, 5, 2)).astype(np.float32))
    b.push(want)
    got = b.pull()
    for name, a in want.items():
        assert got[name].dtype == a.dtype and got[name].shape == a.shape, name
        assert np.array_equal(got[name], a), name
        # the fields themselves hold the values in their own layout (Taichi's own copy),
        # not only a layout that the bundle's two directions agree on
        assert np.array_equal(fields[name].to_numpy(), a), name
    want.update(k=np.arange(7, dtype=np.int32), z=np.array(-5, dtype=np.int64))
    b.push(dict(k=want["k"], z=want["z"]))
    again = b.pull()
    for name, a in want.items():
        assert np.array_equal(again[name], a), name
        assert np.array_equal(fields[name].to_numpy(), a), name


def test_fields_in_rows_are_seen_with_their_live_rows_only():
    """A field named in rows (a capacity of which `live` rows are in use) pulls and pushes
    its first `live` rows; a push zeroes the rows beyond them; other fields keep their shape."""
    fields = dict(x=ti.Vector.field(2, ti.f64, shape=6), n=ti.field(ti.i32, shape=(6, 3)),
                  t=ti.field(ti.f64, shape=4))
    b = Bundle(fields, rows=("x", "n"))
    b.push(dict(x=np.ones((6, 2)), n=np.ones((6, 3), np.int32), t=np.ones(4)))
    b.live = 4
    x = np.arange(8.0).reshape(4, 2)
    b.push(dict(x=x, n=np.full((4, 3), 7, np.int32), t=np.arange(4.0)))
    got = b.pull()
    assert got["x"].shape == (4, 2) and got["n"].shape == (4, 3) and got["t"].shape == (4,)
    assert np.array_equal(got["x"], x) and np.array_equal(got["t"], np.arange(4.0))
    full = fields["x"].to_numpy()
    assert np.array_equal(full[:4], x) and np.array_equal(full[4:], np.zeros((2, 2)))
    assert np.array_equal(fields["n"].to_numpy()[4:], np.zeros((2, 3), np.int32))
    b.push(dict(t=np.zeros(4)))  # a partial push keeps the live rows of the others
    assert np.array_equal(b.pull()["x"], x)


def test_bundles_sharing_one_kernel_copy_each_group_alone():
    """bundles(): groups of fields with one copy kernel between them; a push or pull of one
    group reads and writes its own fields only (each with its own live rows)."""
    a = dict(x=ti.Vector.field(2, ti.f64, shape=5), s=ti.field(ti.f64, shape=()))
    b = dict(y=ti.field(ti.i32, shape=5), z=ti.field(ti.f64, shape=(3, 2)),
             s2=ti.field(ti.f64, shape=()))
    bs = bundles(dict(a=a, b=b), rows=("x", "y"))
    assert sorted(bs) == ["a", "b"] and bs["a"].rows == {"x"} and bs["b"].rows == {"y"}
    wb = dict(y=np.arange(5, dtype=np.int32), z=np.arange(6.0).reshape(3, 2), s2=np.array(4.0))
    bs["b"].push(wb)
    wa = dict(x=np.full((5, 2), 2.5), s=np.array(-1.0))
    bs["a"].push(wa)
    for bundle, want, fields in ((bs["a"], wa, a), (bs["b"], wb, b)):
        got = bundle.pull()
        for name, v in want.items():
            assert np.array_equal(got[name], v), name
            assert np.array_equal(fields[name].to_numpy(), v), name
    bs["a"].live = 2
    bs["a"].push(dict(x=np.ones((2, 2))))
    assert np.array_equal(a["x"].to_numpy(), np.vstack([np.ones((2, 2)), np.zeros((3, 2))]))
    assert np.array_equal(bs["b"].pull()["y"], wb["y"])  # the other group's rows untouched


def test_a_bundle_cannot_join_a_copy_kernel_in_use():
    """The shared kernel compiles the bundles it held at its first copy: a later one is
    refused, not silently left out of it."""
    import pytest

    first = bundles(dict(a=dict(x=ti.field(ti.f64, shape=3))))["a"]
    first.push(dict(x=np.arange(3.0)))
    with pytest.raises(RuntimeError, match="in use"):
        Bundle(dict(y=ti.field(ti.f64, shape=3)), _copier=first._copier)
