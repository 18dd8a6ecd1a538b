"""Neighbour search against the O(N^2) oracle, including particles exactly on cell faces."""

import numpy as np
import pytest
import taichi as ti

from tpd_taichi.builder import find_pairs
from tpd_taichi.neighbors import NeighborList, brute_force_pairs

N, W, H = 240, 0.05, 0.04
R_MEAN, SKIN = 1e-3, 0.3e-3
R_MAX = 1.3 * R_MEAN


@pytest.fixture(scope="module")
def nl():
    x = ti.Vector.field(2, ti.f64, N)
    r = ti.field(ti.f64, N)
    lst = NeighborList(N, 48, (W, H), 2 * R_MAX + SKIN, SKIN, friction=False)

    def build(xa, ra):
        x.from_numpy(np.asarray(xa, np.float64))
        r.from_numpy(np.asarray(ra, np.float64))
        lst.build(x, r)
        return lst.pairs()

    build.list = lst
    return build


def _configs():
    rng = np.random.default_rng(7)
    out = {}
    r = R_MEAN * (1 + 0.3 * rng.uniform(-1, 1, N))
    out["uniform"] = (np.stack([rng.uniform(0, W, N), rng.uniform(0, H, N)], 1), r)
    # clustered: everything in a corner, many pairs per particle
    out["cluster"] = (np.stack([rng.uniform(0, W / 4, N), rng.uniform(0, H / 3, N)], 1), r)
    # exactly on cell faces and box edges (cell edges are k * W / ncx, l * H / ncy)
    ncx, ncy = int(W // (2 * R_MAX + SKIN)), int(H // (2 * R_MAX + SKIN))
    cx = np.arange(ncx + 1) * (W / ncx)
    cy = np.arange(ncy + 1) * (H / ncy)
    gx, gy = np.meshgrid(cx, cy)
    corners = np.stack([gx.ravel(), gy.ravel()], 1)          # cell corners and box corners
    corners = corners[rng.permutation(len(corners))[:N // 3]]
    k = N - len(corners)
    on = np.concatenate([corners, np.stack([rng.choice(cx, k // 2), rng.uniform(0, H, k // 2)], 1),
                         np.stack([rng.uniform(0, W, k - k // 2), rng.choice(cy, k - k // 2)],
                                  1)])
    assert on.shape == (N, 2)
    out["cell_faces"] = (on, r)
    # pairs at exactly the reach distance (excluded: strict <) and just inside it
    rr = np.full(N, R_MEAN)
    xs = []
    for m in range(N // 2):
        base = np.array([0.003 + (m % 10) * 0.0045, 0.003 + (m // 10) * 0.0035])
        gap = 2 * R_MEAN + SKIN * (1.0 if m % 2 else 1 - 1e-9)
        xs += [base, base + [gap, 0.0]]
    out["at_reach"] = (np.array(xs), rr)
    # identical dense lattice with spacing exactly 2 r (touching)
    nx = 20
    lat = np.array([[0.002 + 2 * R_MEAN * (q % nx), 0.002 + 2 * R_MEAN * (q // nx)]
                    for q in range(N)])
    out["lattice"] = (lat, rr)
    return out


CONFIGS = _configs()


@pytest.mark.parametrize("name", list(CONFIGS))
def test_cell_list_equals_brute_force(nl, name):
    x, r = CONFIGS[name]
    i, j = nl(x, r)
    bi, bj = brute_force_pairs(x, r, SKIN)
    assert len(bi) > 0
    assert np.array_equal(i, bi) and np.array_equal(j, bj), name


def test_list_is_symmetric_and_sorted(nl):
    x, r = CONFIGS["cluster"]
    nl(x, r)
    lst = nl.list
    nb, cnt = lst.nbr.to_numpy(), lst.count.to_numpy()
    sets = [set(nb[a, :cnt[a]].tolist()) for a in range(N)]
    for a in range(N):
        row = nb[a, :cnt[a]]
        assert np.all(np.diff(row) > 0)                 # sorted by j, no duplicates
        assert a not in sets[a]
        for b in row:
            assert a in sets[b]                         # (i, j) and (j, i) both stored


def test_overflow_names_particle():
    n = 12
    x = ti.Vector.field(2, ti.f64, n)
    r = ti.field(ti.f64, n)
    lst = NeighborList(n, 4, (W, H), 2 * R_MAX + SKIN, SKIN, friction=False)
    pos = np.zeros((n, 2)) + 0.02
    pos[:, 0] += np.arange(n) * 1e-4          # all within reach of each other
    x.from_numpy(pos)
    r.from_numpy(np.full(n, R_MEAN))
    with pytest.raises(OverflowError, match=r"particle \d+ has 11 neighbours.*capacity is 4"):
        lst.build(x, r)


@pytest.mark.parametrize("margin", [0.0, SKIN, -1e-9, 2e-3])
@pytest.mark.parametrize("name", ["uniform", "cluster", "lattice", "at_reach"])
def test_find_pairs_equals_brute_force(name, margin):
    x, r = CONFIGS[name]
    i, j = find_pairs(x, r, margin)
    bi, bj = brute_force_pairs(x, r, margin)
    assert np.array_equal(i, bi) and np.array_equal(j, bj)


def test_find_pairs_small_inputs():
    assert [len(a) for a in find_pairs(np.zeros((0, 2)), np.zeros(0))] == [0, 0]
    assert [len(a) for a in find_pairs(np.zeros((1, 2)), np.ones(1))] == [0, 0]
    i, j = find_pairs(np.array([[0.0, 0.0], [1.9, 0.0], [10.0, 0.0]]), np.ones(3))
    assert i.tolist() == [0] and j.tolist() == [1]
    i, j = find_pairs(np.array([[0.0, 0.0], [2.0, 0.0]]), np.ones(2))   # touching: not <
    assert len(i) == 0


def test_brute_force_oracle_by_hand():
    x = np.array([[0.0, 0.0], [2.5, 0.0], [0.0, 2.55], [5.0, 5.0]])
    r = np.ones(4)
    i, j = brute_force_pairs(x, r, 0.6)
    assert list(zip(i.tolist(), j.tolist())) == [(0, 1), (0, 2)]


# ------------------------------------------------------------------ 3-D (spheres)
W3, D3, H3 = 0.03, 0.025, 0.02


def _configs_3d():
    rng = np.random.default_rng(11)
    out = {}
    r = R_MEAN * (1 + 0.3 * rng.uniform(-1, 1, N))
    out["uniform"] = (np.stack([rng.uniform(0, W3, N), rng.uniform(0, D3, N),
                                rng.uniform(0, H3, N)], 1), r)
    out["cluster"] = (np.stack([rng.uniform(0, W3 / 4, N), rng.uniform(0, D3 / 4, N),
                                rng.uniform(0, H3 / 3, N)], 1), r)
    # exactly on cell faces, edges and corners (cell edges are k * L / n per axis)
    ext = (W3, D3, H3)
    nc = [int(e // (2 * R_MAX + SKIN)) for e in ext]
    planes = [np.arange(c + 1) * (e / c) for c, e in zip(nc, ext)]
    pts = []
    for q in range(N):
        kind = q % 3   # 0: a corner, 1: on an edge (two coordinates on planes), 2: on a face
        p = [rng.uniform(0, e) for e in ext]
        axes = rng.permutation(3)[:3 - kind]
        for a in axes:
            p[a] = rng.choice(planes[a])
        pts.append(p)
    out["cell_faces"] = (np.array(pts), r)
    return out


CONFIGS_3D = _configs_3d()


@pytest.fixture(scope="module")
def nl3():
    x = ti.Vector.field(3, ti.f64, N)
    r = ti.field(ti.f64, N)
    lst = NeighborList(N, 64, (W3, D3, H3), 2 * R_MAX + SKIN, SKIN, friction=True)

    def build(xa, ra):
        x.from_numpy(np.asarray(xa, np.float64))
        r.from_numpy(np.asarray(ra, np.float64))
        lst.build(x, r)
        return lst.pairs()

    return build


@pytest.mark.parametrize("name", list(CONFIGS_3D))
def test_cell_list_equals_brute_force_3d(nl3, name):
    x, r = CONFIGS_3D[name]
    i, j = nl3(x, r)
    bi, bj = brute_force_pairs(x, r, SKIN)
    assert len(bi) > 20
    assert np.array_equal(i, bi) and np.array_equal(j, bj), name


def test_find_pairs_equals_brute_force_3d():
    x, r = CONFIGS_3D["cluster"]
    i, j = find_pairs(x, r, SKIN)
    bi, bj = brute_force_pairs(x, r, SKIN)
    assert len(bi) > 20 and np.array_equal(i, bi) and np.array_equal(j, bj)


# ------------------------------------------------------------------ rebuilds on a large grid
@pytest.mark.parametrize("dim", [2, 3])
def test_rebuilds_on_a_large_grid_equal_the_reference(dim):
    """Lists rebuilt back to back while the particles move between the halves of a grid large
    enough that Taichi splits the loops over cells between threads: each rebuild starts from
    the previous build's cell offsets, and the scan over cells must not read them. It did on
    two threads (the scan ran as a parallel loop; the cells just below the middle of the grid
    lost particles in 5-40 % of such rebuilds, the race behind the 3-D parallel pour's
    blow-ups). The neighbour counts are checked afterwards against the sweep-and-prune
    reference (tested against brute force above): a pause between rebuilds hides the race."""
    rng = np.random.default_rng(5)
    r0, skin = 1e-3, 0.3e-3
    n, ext = (6000, (0.5, 0.5)) if dim == 2 else (3000, (0.08, 0.08, 0.08))
    lst = NeighborList(n, 64, ext, 2 * r0 + skin, skin, friction=False)
    assert lst.ncell > 30000   # split between threads (a grid of 7 000 cells was not, here)
    x = ti.Vector.field(dim, ti.f64, n)
    r = ti.field(ti.f64, n)
    r.from_numpy(np.full(n, r0))
    pos = rng.uniform(0.0, 1.0, (n, dim)) * np.array(ext)
    built = []
    for b in range(60):   # the bed fills the lower 70 % and the upper 70 % by turns
        pos[:, -1] = ext[-1] * rng.uniform(0.0, 0.7, n) + (0.3 * ext[-1] if b % 2 else 0.0)
        x.from_numpy(pos)
        lst.build(x, r)
        built.append((pos.copy(), lst.count.to_numpy()))
    bad = []
    for b, (p, count) in enumerate(built):
        ref = np.bincount(np.concatenate(find_pairs(p, np.full(n, r0), skin)), minlength=n)
        if not np.array_equal(count, ref):
            bad.append((b, int(np.sum(ref - count))))
    assert not bad, f"rebuilds that differ from the reference (build, entries missing): {bad}"
