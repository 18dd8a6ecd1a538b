"""The drop-and-roll deposition (tpd_taichi.deposit.roll) against closed forms and against an
independent check of static stability: every particle rests on the floor or on contacts
that hold its weight with compressive forces alone (rigid, frictionless supports)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from tpd_taichi.deposit import roll


def test_disk_settles_in_the_nest_of_two_touching_disks():
    x = np.array([[1.0, 1.0], [3.0, 1.0], [2.3, 10.0]])
    y, unsettled = roll(x, np.ones(3), [0.0], [10.0])
    assert unsettled == 0
    assert np.allclose(y[:2], x[:2])                          # placed particles never move
    assert np.allclose(y[2], [2.0, 1.0 + math.sqrt(3.0)], atol=1e-12)


def test_sphere_settles_in_a_tetrahedral_nest():
    c = np.array([[2.0, 2.0, 1.0], [4.0, 2.0, 1.0], [3.0, 2.0 + math.sqrt(3.0), 1.0]])
    centre = c.mean(axis=0)
    x = np.vstack([c, [centre[0] + 0.3, centre[1] - 0.2, 10.0]])
    y, unsettled = roll(x, np.ones(4), [0.0, 0.0], [10.0, 10.0])
    assert unsettled == 0
    # the apex of a regular tetrahedron of edge 2 above the triangle: height 2 sqrt(2/3)
    assert np.allclose(y[3], [centre[0], centre[1], 1.0 + 2.0 * math.sqrt(2.0 / 3.0)],
                       atol=1e-12)


def test_sphere_rolls_off_a_single_sphere_onto_the_floor_in_its_vertical_plane():
    x = np.array([[5.0, 5.0, 1.0], [5.3, 5.1, 10.0]])
    y, _ = roll(x, np.ones(2), [0.0, 0.0], [10.0, 10.0])
    assert y[1, 2] == pytest.approx(1.0)                          # on the floor
    assert np.linalg.norm(y[1] - y[0]) == pytest.approx(2.0)      # still touching
    h = (y[1] - y[0])[:2]
    assert np.allclose(h / np.linalg.norm(h), np.array([0.3, 0.1]) / math.hypot(0.3, 0.1))


def test_sphere_too_big_for_a_groove_rolls_along_it_to_the_floor():
    # two spheres 0.5 apart: the third cannot pass between them, rolls down the groove's
    # circle (in the plane x = 4.25) and stops on the floor touching both
    x = np.array([[3.0, 5.0, 1.0], [5.5, 5.0, 1.0], [4.25, 5.4, 10.0]])
    y, _ = roll(x, np.ones(3), [0.0, 0.0], [10.0, 10.0])
    assert y[2, 0] == pytest.approx(4.25)
    assert y[2, 2] == pytest.approx(1.0)
    assert np.allclose(np.linalg.norm(y[:2] - y[2], axis=1), 2.0)
    assert y[2, 1] == pytest.approx(5.0 + math.sqrt(4.0 - 1.25 ** 2))


def test_a_wall_is_a_support():
    # a disk falling onto one disk next to the wall rolls towards the wall and rests on both
    x = np.array([[1.5, 1.0], [1.2, 10.0]])
    y, unsettled = roll(x, np.ones(2), [0.0], [10.0])
    assert unsettled == 0
    assert y[1, 0] == pytest.approx(1.0)                          # touching the wall x = 0
    assert np.linalg.norm(y[1] - y[0]) == pytest.approx(2.0)


def test_sphere_balanced_on_top_of_another_rolls_off_without_crossing_anything():
    # an unjittered simple-cubic stack: every sphere lands exactly on top of one below and
    # must roll off in some direction, checking every contact on its way from the top
    g = np.arange(4) * 2.05 + 1.1
    x = np.array([(a, b, 1.0 + 2.05 * c) for c in range(6) for b in g for a in g])
    r = np.ones(len(x))
    y, unsettled = roll(x, r, [0.0, 0.0], [8.2, 8.2], seed=3)
    assert unsettled == 0
    gap = np.linalg.norm(y[:, None] - y[None], axis=2) - 2.0
    np.fill_diagonal(gap, np.inf)
    assert gap.min() > -1e-9
    assert np.all((y[:, :2] >= 1.0 - 1e-12) & (y[:, :2] <= 7.2 + 1e-12))
    assert np.all(y[:, 2] >= 1.0 - 1e-12)


def test_sphere_on_the_saddle_of_two_touching_spheres_does_not_stay_there():
    # dropped exactly above the middle of two touching spheres: on both, compressive forces,
    # but at the top of its circle (unstable); it rolls off along the circle to the floor
    x = np.array([[4.0, 5.0, 1.0], [6.0, 5.0, 1.0], [5.0, 5.0, 10.0]])
    y, unsettled = roll(x, np.ones(3), [0.0, 0.0], [10.0, 10.0], seed=1)
    assert unsettled == 0
    assert y[2, 2] == pytest.approx(1.0)
    assert y[2, 0] == pytest.approx(5.0)
    assert abs(y[2, 1] - 5.0) == pytest.approx(math.sqrt(3.0))
    assert np.allclose(np.linalg.norm(y[:2] - y[2], axis=1), 2.0)


def _loose_fill(rng, n, dim, width, top):
    r = rng.uniform(0.9, 1.1, n)
    x = np.concatenate([rng.uniform(1.1, width - 1.1, (n, dim - 1)),
                        rng.uniform(1.1, top, (n, 1))], axis=1)
    keep = [0]  # no overlap at the start: greedy thinning
    for i in range(1, n):
        if np.all(np.linalg.norm(x[keep] - x[i], axis=1) > r[keep] + r[i]):
            keep.append(i)
    return x[keep], r[keep]


def _held(normals: np.ndarray, dim: int) -> bool:
    """Whether some compressive forces f >= 0 on these unit contact normals balance a unit
    weight (sum f n = e_z): tried on every subset of at most dim contacts (Caratheodory)."""
    ez = np.zeros(dim)
    ez[-1] = 1.0
    for k in range(1, dim + 1):
        for sub in itertools.combinations(range(len(normals)), k):
            N = normals[list(sub)].T
            f, *_ = np.linalg.lstsq(N, ez, rcond=None)
            if np.all(f >= -1e-9) and np.allclose(N @ f, ez, atol=1e-7):
                return True
    return False


@pytest.mark.parametrize("dim", [2, 3])
def test_random_fill_rolls_into_a_stable_packing_without_overlap(dim):
    rng = np.random.default_rng(7)
    width = 12.0
    x, r = _loose_fill(rng, 400 if dim == 2 else 900, dim, width, 300.0)
    y, unsettled = roll(x, r, [0.0] * (dim - 1), [width] * (dim - 1), seed=1)
    assert unsettled == 0
    # independent checks, brute force over all pairs
    gap = np.linalg.norm(y[:, None] - y[None], axis=2) - (r[:, None] + r[None])
    np.fill_diagonal(gap, np.inf)
    assert gap.min() > -1e-9
    assert np.all(y[:, :-1] - r[:, None] > -1e-12)
    assert np.all(width - y[:, :-1] - r[:, None] > -1e-12)
    assert np.all(y[:, -1] - r > -1e-12)
    tol = 1e-9
    for i in range(len(r)):
        if y[i, -1] - r[i] < tol:
            continue                                              # on the floor
        normals = []
        # the supports: the particles placed before it (lower at the start) and the walls
        for j in np.flatnonzero((gap[i] < tol) & (x[:, -1] < x[i, -1])):
            d = y[i] - y[j]
            normals.append(d / np.linalg.norm(d))
        for a in range(dim - 1):                                  # side walls
            e = np.zeros(dim)
            if y[i, a] - r[i] < tol:
                e[a] = 1.0
                normals.append(e.copy())
            if width - y[i, a] - r[i] < tol:
                e[a] = -1.0
                normals.append(e.copy())
        assert normals and _held(np.array(normals), dim), (i, y[i], len(normals))
    # a packing, not a heap of towers: every particle off the floor touches at least two
    # supports, and the bulk is dense (3-D sequential deposition: about 0.58)
    if dim == 3:
        bulk = (y[:, -1] > 4) & (y[:, -1] < np.quantile(y[:, -1], 0.7))
        z_lo, z_hi = 4.0, float(np.quantile(y[:, -1], 0.7))
        vol = (4.0 / 3.0 * math.pi * r[bulk] ** 3).sum()
        phi = vol / (width * width * (z_hi - z_lo))
        assert 0.5 < phi < 0.64, phi
