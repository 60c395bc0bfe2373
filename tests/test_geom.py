"""The caster table's Warp kernel (:func:`warpshadow.geom.caster_table`) against its NumPy reference,
bit for bit: random triangles, ties in x and y, repeated vertices, signed zeros, degenerate and
near-degenerate (sliver) triangles, where an FMA-contracted cross product rounds differently."""

import numpy as np
import pytest

from warpshadow.geom import caster_table, caster_table_numpy


def _same_bits(points, indices):
    got, want = caster_table(points, indices), caster_table_numpy(points, indices)
    for g, w in zip(got, want):
        assert g.dtype == w.dtype == np.float32 and g.shape == w.shape
        assert np.array_equal(g.view(np.uint32), w.view(np.uint32))


def _slivers(rng, n):
    """Vertices of mixed magnitudes (differences of 40 bits and more: inexact float64 products), the
    third on the line through the first two but for its float32 rounding, so the cross product
    cancels: an FMA-contracted cross rounds 356 of these 3000 normals differently (checked with
    exact fractions)."""
    mag = 2.0 ** rng.integers(-12, 12, (n, 2, 3))
    ab = rng.uniform(-1, 1, (n, 2, 3)) * mag
    c = ab[:, 0] + rng.uniform(-2, 2, (n, 1)) * (ab[:, 1] - ab[:, 0])
    return np.concatenate([ab, c[:, None]], 1).reshape(-1, 3).astype(np.float32)


@pytest.mark.parametrize("case", ["random", "ties", "zeros", "slivers", "float64_int64"])
def test_caster_table_kernel_matches_numpy(case):
    rng = np.random.default_rng(15)
    if case == "random":
        points = (rng.normal(size=(2000, 3)) * 100).astype(np.float32)
        indices = rng.integers(0, 2000, (10000, 3)).astype(np.int32)
    elif case == "ties":  # a small lattice: equal x, equal x and y, repeated vertices
        points = rng.integers(-2, 3, (40, 3)).astype(np.float32)
        indices = rng.integers(0, 40, (10000, 3)).astype(np.int32)
    elif case == "zeros":  # +0 and -0 compare equal: the sort keeps their order, the rows keep their bits
        points = rng.integers(-1, 2, (60, 3)).astype(np.float32)
        zero = points == 0
        points[zero] = np.where(rng.random(zero.sum()) < 0.5, 0.0, -0.0)
        indices = rng.integers(0, 60, (10000, 3)).astype(np.int32)
    elif case == "slivers":
        points = _slivers(rng, 3000)
        indices = np.arange(len(points), dtype=np.int32).reshape(-1, 3)[rng.permutation(3000)]
    else:  # the table takes float64 points and int64 indices as NumPy does (rounded after the gather)
        points = rng.normal(size=(500, 3)) * 1e3 + 1e6
        indices = rng.integers(0, 500, (3000, 3))
    _same_bits(points, indices)


def test_caster_table_edge_cases():
    points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    verts, normals = caster_table(points, np.zeros((0, 3), np.int32))  # no casters
    assert verts.shape == (0, 3, 3) and normals.shape == (0, 3) and verts.dtype == normals.dtype == np.float32
    negative = np.array([[-1, 0, 1], [2, -2, 0]])  # NumPy's meaning: counted from the end, as the kernel's rows
    for got, want in zip(caster_table(points, negative), caster_table(points, negative % len(points))):
        assert np.array_equal(got.view(np.uint32), want.view(np.uint32))
    with pytest.raises(IndexError):  # past the end: an error, not a read beyond the points
        caster_table(points, np.array([[0, 1, 3]], np.int32))
    _same_bits(points, np.array([[2, 1, 0], [0, 0, 0], [1, 1, 2]], np.int32))  # sorted, point, segment
