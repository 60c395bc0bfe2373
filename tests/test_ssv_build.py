"""SSV's cold build: the edge table's vectorised passes give NumPy's values bit for bit, so the
table (and every structure built on it) is what it was."""

import numpy as np
import pytest

from warpshadow.ssv import wedges


def _same(x, y):
    return x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x.view(np.uint8), y.view(np.uint8))


def test_rows_cross_and_extremes_equal_numpy(rng):
    u = rng.normal(size=(5000, 3)) * 10.0 ** rng.integers(-8, 8, (5000, 1))
    v = rng.normal(size=(5000, 3))
    v[:7] = u[:7] * 3.0  # parallel rows: a cross product of exact zeros and rounding
    assert _same(wedges._cross(u, v), np.cross(u, v))
    assert _same(wedges._cross(u.astype(np.float32), v.astype(np.float32)),
                 np.cross(u.astype(np.float32), v.astype(np.float32)))
    x = rng.normal(size=(3000, 4))
    x[5, 2] = np.nan  # propagated as max / min do
    x[6] = [-0.0, 0.0, -0.0, 0.0]
    assert _same(wedges._rows_max(x), x.max(axis=1)) and _same(wedges._rows_min(x), x.min(axis=1))


@pytest.mark.parametrize("n, top", [(100, 50), (20000, 300), (20000, 2**40), (70000, 2**20 - 1)])
def test_stable_order_is_numpys_stable_argsort(rng, n, top):
    key = rng.integers(0, top + 1, n).astype(np.int64)  # many equal keys where top is small
    key[:3] = [0, top, top]
    assert np.array_equal(wedges._stable_order(key, top), np.argsort(key, kind="stable"))


@pytest.mark.parametrize("spread", [10, 10**9])  # a table over the range, and the sort past it
def test_compact_ids_are_uniques_inverse(rng, spread):
    ids = rng.integers(-spread, spread, 6000)
    assert np.array_equal(wedges._compact_ids(ids), np.unique(ids, return_inverse=True)[1])
    assert len(wedges._compact_ids(np.zeros(0, np.int64))) == 0


def test_edge_table_with_sparse_vertex_ids_is_the_same(rng):
    """Weld ids spread over a large range (the sorting branch of the compaction) give the table
    that compact ids give."""
    from helpers import icosphere, merge
    import warpshadow as ws

    p, i = merge(icosphere(2, radius=0.8, center=(0.3, 1.4, -0.2)), icosphere(1, radius=0.4, center=(-1.2, 0.8, 0.9)))
    light = ws.RectLight(center=(0.2, 4.0, 0.1), normal=(0, -1, 0), width=1.5, height=1.0)
    tris = np.asarray(p, np.float32)[i]
    vid = wedges.weld(np.asarray(p, np.float32))[i]
    spread = vid.astype(np.int64) * 1_000_003 - 7  # the same order of ids, far apart
    a = wedges.edge_table(tris, light, 3.0, vertex_ids=vid)
    b = wedges.edge_table(tris, light, 3.0, vertex_ids=spread)
    assert len(a) > 100
    for f in ("a", "b", "tri_start", "third", "sil_plane", "direct", "tri", "unit", "unit_lead", "unit_tri"):
        assert _same(getattr(a, f), getattr(b, f)), f
