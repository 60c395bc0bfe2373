"""AFSM's receiver build (``afsm/forest.py``, ``trees.py``): the paths that replaced others give the
same arrays, bit for bit, as the ones they replaced (which stay for CUDA and the unpacked keys)."""

import numpy as np
import pytest
import warp as wp

from warpshadow.afsm import forest as af
from warpshadow.trees import build_kd_forest

SHIFT = 21


def _keys_and_points(rng, n, *, at_light=0):
    """Sorted packed keys over ``n`` receivers (the index in the low ``SHIFT`` bits; clustered high
    bits, so some leaves reach the depth cap), their image-plane points and positions with ties,
    bounds at ``+0`` and ``-0`` in one leaf and NaNs (where the loop's order decides the bits)."""
    high = rng.integers(0, 1 << 20, n).astype(np.uint64)
    high[rng.random(n) < 0.2] = 777  # many equal keys: a leaf past leaf_size at the depth cap
    keys = (high << np.uint64(SHIFT)) | np.arange(n, dtype=np.uint64)
    keys[rng.permutation(n)[:at_light]] = ~np.uint64(0)
    keys = np.sort(keys)
    xy = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    pos = rng.uniform(-3, 3, (n, 3)).astype(np.float32)
    pick = lambda frac: rng.random(n) < frac  # noqa: E731
    xy[pick(0.05)] = xy[0]
    pos[:, 1] = np.abs(pos[:, 1])
    pos[pick(0.3), 1] = 0.0
    pos[pick(0.3), 1] = -0.0
    xy[pick(0.01), 0] = np.nan
    pos[pick(0.01), 2] = np.nan
    return keys, xy, pos


@pytest.mark.parametrize("n, leaf_size, at_light", [(5000, 32, 0), (3001, 7, 40), (700, 1, 0), (40, 32, 3)])
def test_gather_with_leaf_bounds_equals_the_gather_then_the_bounds(rng, n, leaf_size, at_light):
    """``gather_leaves_kernel`` (the points read into tree order and each leaf's bounds made in the
    same pass) against the two passes it replaced (``gather_receivers_kernel``, then
    ``leaf_bounds_kernel``: vector bounds, else the scalar loop): the same ids, points and bounds to
    the bit, with leaves of one receiver, leaves past ``leaf_size`` at the depth cap, a leaf block's
    last leaf (``LEAF_BLOCK``), receivers at the light past the trees, ``+0`` / ``-0`` and NaNs."""
    keys, xy, pos = _keys_and_points(rng, n, at_light=at_light)
    n_tree = n - at_light
    key = wp.array(keys, dtype=wp.uint64)
    forest = build_kd_forest(key, SHIFT, np.array([0, n_tree]), leaf_size, 12, 64, "cpu")
    span, leaves = forest["span"], forest["leaves"]
    n_nodes = span.shape[0]
    args = [wp.array(pos, dtype=wp.vec3), wp.array(xy, dtype=wp.vec2)]
    out = {}
    for name in ("two passes", "one pass"):
        txy, tpos = (wp.array(np.full((n_tree, k), 5.0, np.float32), dtype=t) for k, t in ((2, wp.vec2), (3, wp.vec3)))
        ids = wp.full(n_tree, -7, dtype=wp.int32)
        bounds = [wp.array(np.full((n_nodes, k), 9.0, np.float32), dtype=t)
                  for k, t in ((4, wp.vec4), (3, wp.vec3), (3, wp.vec3))]
        if name == "two passes":
            wp.launch(af.gather_receivers_kernel, dim=-(-n_tree // af.BLOCK),
                      inputs=[0, key, wp.uint64(SHIFT), wp.zeros(0, dtype=wp.int32), *args], outputs=[ids, txy, tpos])
            wp.launch(af.leaf_bounds_kernel, dim=leaves.shape[0], inputs=[0, leaves, span, txy, tpos], outputs=bounds)
        else:
            wp.launch(af.gather_leaves_kernel, dim=-(-leaves.shape[0] // af.LEAF_BLOCK),
                      inputs=[0, leaves, span, key, wp.uint64(SHIFT), *args], outputs=[ids, txy, tpos, *bounds])
        leaf_rows = leaves.numpy()
        out[name] = [ids.numpy(), txy.numpy(), tpos.numpy(), *(b.numpy()[leaf_rows] for b in bounds)]
    for a, b in zip(out["two passes"], out["one pass"]):
        assert np.array_equal(a.view(np.uint32), b.view(np.uint32))
    lower_y = out["one pass"][4][:, 1]
    assert n < 500 or np.count_nonzero((lower_y == 0) & np.signbit(lower_y)) and np.count_nonzero((lower_y == 0) & ~np.signbit(lower_y))
    sizes = np.diff(span.numpy()[leaf_rows], axis=1)[:, 0]
    assert sizes.min() >= 1 and (leaf_size > 1 or sizes.max() > 1)


def test_inner_bounds_hold_both_children(rng):
    """``inner_bounds_kernel`` (its loop in C on the CPU) makes each inner node's rectangle and box
    the least and greatest of its two children's, to the bit, over a forest of several trees; a
    bound that leaves out a child, or a node done before its children, fails it."""
    n = 4000
    keys = np.sort((rng.integers(0, 3, n).astype(np.uint64) << np.uint64(32 + SHIFT))
                   | (rng.integers(0, 1 << 24, n).astype(np.uint64) << np.uint64(SHIFT)) | np.arange(n, dtype=np.uint64))
    tree_start = np.searchsorted(keys, np.arange(4, dtype=np.uint64) << np.uint64(32 + SHIFT))
    forest = build_kd_forest(wp.array(keys, dtype=wp.uint64), SHIFT, tree_start, 8, 40, 64, "cpu")
    child = forest["child"].numpy()
    m = len(child)
    rect = rng.uniform(-1, 1, (m, 4)).astype(np.float32)
    rect[:, 1] = rect[:, 0] + rng.uniform(0, 1, m).astype(np.float32)
    lower = rng.uniform(-3, 3, (m, 3)).astype(np.float32)
    upper = lower + rng.uniform(0, 1, (m, 3)).astype(np.float32)
    inner = child[:, 0] >= 0
    rect[inner], lower[inner], upper[inner] = 99.0, 99.0, -99.0  # overwritten from the leaves up
    arrays = [wp.array(rect, dtype=wp.vec4), wp.array(lower, dtype=wp.vec3), wp.array(upper, dtype=wp.vec3)]
    wp.launch(af.inner_bounds_kernel, dim=1, inputs=[m, forest["child"]], outputs=arrays)
    got_rect, got_lower, got_upper = (a.numpy() for a in arrays)
    want_rect, want_lower, want_upper = rect.copy(), lower.copy(), upper.copy()
    for k in range(m - 1, -1, -1):
        a, b = child[k]
        if a >= 0:
            want_rect[k] = [min(want_rect[a, 0], want_rect[b, 0]), max(want_rect[a, 1], want_rect[b, 1]),
                            min(want_rect[a, 2], want_rect[b, 2]), max(want_rect[a, 3], want_rect[b, 3])]
            want_lower[k] = np.minimum(want_lower[a], want_lower[b])
            want_upper[k] = np.maximum(want_upper[a], want_upper[b])
    assert inner.sum() > 100
    for got, want in ((got_rect, want_rect), (got_lower, want_lower), (got_upper, want_upper)):
        assert np.array_equal(got.view(np.uint32), want.view(np.uint32))
