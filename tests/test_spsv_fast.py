"""The stencil pass's shortcuts change nothing: every mode's shadows, stencil, per-pixel work,
counts and modelled cycles equal those of the reference path (``raster._REFERENCE``: every sample
through the per-sample float64 tests, no pass shared between modes), on fixed scenes and on the
property tests' generated ones (their budget: ``tests/conftest.py``'s profiles); and the
tile-level accept the shortcut rests on is checked against the per-sample coverage test it
stands in for."""

import numpy as np
import pytest
import warp as wp

import warpshadow as ws
from warpshadow.spsv import MODES, raster, render
from warpshadow.spsv.render import render_modes


def _images(scene, cam, light, w, h, rec, reference):
    old = raster._REFERENCE
    raster._REFERENCE = reference
    try:
        imgs = render_modes(scene, cam, light, width=w, height=h, receivers=rec)
        imgs["zfail, no depth test"] = render(scene, cam, light, width=w, height=h, mode="zfail", receivers=rec,
                                             depth_test=False)
        return imgs
    finally:
        raster._REFERENCE = old


def _assert_same(scene, cam, light, w, h):
    rec = ws.receivers_from_camera(scene, cam, w, h)
    ref = _images(scene, cam, light, w, h, rec, True)
    fast = _images(scene, cam, light, w, h, rec, False)
    assert tuple(fast) == (*MODES, "zfail, no depth test")
    for mode, a in ref.items():
        b = fast[mode]
        assert np.array_equal(a.shadow, b.shadow, equal_nan=True), mode
        assert np.array_equal(a.stencil, b.stencil) and np.array_equal(a.work, b.work), mode
        assert a.report.counts == b.report.counts and a.report.cycles == b.report.cycles, mode
        assert np.array_equal(a.tile_work, b.tile_work), mode
        for k in ("key", "pixels", "updates", "zfail"):
            assert np.array_equal(a.group_tile.get(k), b.group_tile.get(k)), (mode, k)
        ca, cb = a.group_tile.get("costs") or {}, b.group_tile.get("costs") or {}
        assert ca.keys() == cb.keys() and all(np.array_equal(ca[k], cb[k]) for k in ca), mode
    return fast


def _big_caster():
    """A large tilted plate close over a ground, seen from near: volume polygons that cover many
    whole tiles (the tile-level accept), and small triangles beside it (the per-sample tests)."""
    g = np.random.default_rng(3)
    small = (g.uniform((-4, 0.3, -4), (4, 1.5, 4), (30, 1, 3)) + g.uniform(-0.4, 0.4, (30, 3, 3))).reshape(-1, 3)
    pts = np.vstack([[[-8, 0, -8], [-8, 0, 8], [8, 0, 8], [8, 0, -8]],
                     [[-2, 1.0, -2], [-2, 1.4, 2], [2, 1.2, 2], [2, 0.9, -2]], small]).astype(np.float32)
    idx = np.vstack([[[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]], 8 + np.arange(90).reshape(-1, 3)])
    return ws.Scene.from_arrays(pts, idx)


@pytest.mark.parametrize("light", [ws.PointLight(position=(0.5, 5.0, 0.3)), ws.DirectionalLight(direction=(0.3, -1, 0.2)),
                                   ws.SpotLight(position=(-1, 4, 1), direction=(0, -1, 0), cone_angle_deg=60)],
                         ids=["point", "directional", "spot"])
def test_shortcuts_change_nothing_on_a_large_caster(light):
    scene = _big_caster()
    cam = ws.Camera(position=(3.0, 4.0, 5.0), target=(0.0, 0.5, 0.0), fov_y_deg=55.0)
    fast = _assert_same(scene, cam, light, 96, 72)
    assert fast["zfail"].report.counts["pixels"] > 20_000  # enough fragments for the test to mean something


def test_shortcuts_change_nothing_on_the_issue_scenes():
    from test_spsv import _soup_under_a_low_camera

    scene, cam, light = _soup_under_a_low_camera()
    _assert_same(scene, cam, light, 128, 96)
    o = 1e5 * np.array([1.0, 0.5, -1.0])  # far from the origin
    pts = np.vstack([o + [[-6, 0, -6], [-6, 0, 6], [6, 0, 6], [6, 0, -6]],
                     o + [[-1, 1, -1], [-1, 1.2, 1], [1, 1.1, 0.5]]]).astype(np.float32)
    scene = ws.Scene.from_arrays(pts, np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6]]))
    cam = ws.Camera(position=tuple(o + (3.0, 2.5, 3.0)), target=tuple(o), fov_y_deg=50.0)
    _assert_same(scene, cam, ws.PointLight(position=tuple(o + (0.2, 4.0, 0.1))), 64, 48)


hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given  # noqa: E402
from test_spsv_property import SIZES, cases  # noqa: E402


@given(case=cases(), size=SIZES)
def test_shortcuts_change_nothing_on_generated_scenes(case, size):
    scene, cam, light = case
    _assert_same(scene, cam, light, *size)


@wp.kernel(enable_backward=False)
def tile_inside_check_kernel(edges: wp.array[wp.vec4d], esig: wp.array[wp.float64], nv: int,
                             boxes: wp.array[wp.vec4d], pts: wp.array[wp.vec2d], per: int,
                             inside: wp.array[wp.int32], covered: wp.array[wp.int32]):
    b = wp.tid()
    inside[b] = int(raster._tile_inside(edges, esig, 0, nv, boxes[b]))
    n = int(0)
    for k in range(per):
        p = pts[b * per + k]
        if raster._covers(edges, esig, 0, nv, p[0], p[1], wp.float64(0.0)):
            n += 1
    covered[b] = n


def test_tile_accept_only_where_every_sample_is_covered(rng):
    """Boxes near a polygon's edges (some just inside, within rounding of an edge): wherever the
    tile-level accept holds, the per-sample test covers every point of the box tried (corners,
    edges, random interior points)."""
    c = np.array([[1.3, 0.2], [9.7, 1.1], [8.4, 7.9], [0.6, 6.3]]) * 1e3 + 0.1234567  # large window coordinates
    q = np.roll(c, -1, 0)
    swap = (c[:, 0] > q[:, 0]) | ((c[:, 0] == q[:, 0]) & (c[:, 1] > q[:, 1]))
    lo, hi = np.where(swap[:, None], q, c), np.where(swap[:, None], c, q)
    area = 0.5 * np.sum(c[:, 0] * q[:, 1] - q[:, 0] * c[:, 1])
    edges = np.concatenate([lo, hi], 1)
    esig = np.sign(area) * np.where(swap, -1.0, 1.0)
    # boxes hugging the edges: centres on an edge moved inward by 0 to 1e-6 of its length, or more
    t = rng.uniform(0.05, 0.95, 4000)
    e = rng.integers(0, 4, 4000)
    on = c[e] + t[:, None] * (q[e] - c[e])
    inward = (c.mean(0) - on) / np.linalg.norm(c.mean(0) - on, axis=1, keepdims=True)
    d = 10.0 ** rng.uniform(-10, 1, 4000)
    centre = on + inward * d[:, None]
    half = 10.0 ** rng.uniform(-9, 0.5, (4000, 2))
    boxes = np.concatenate([centre - half, centre + half], 1)
    per = 12
    u = rng.uniform(0, 1, (4000, per, 2))
    u[:, :4] = [[0, 0], [1, 0], [0, 1], [1, 1]]  # the corners themselves
    u[:, 4:6, 0] = 0.0
    u[:, 6:8, 1] = 1.0
    pts = boxes[:, None, :2] + u * (boxes[:, None, 2:] - boxes[:, None, :2])
    pts = np.minimum(np.maximum(pts, boxes[:, None, :2]), boxes[:, None, 2:])
    inside = wp.zeros(4000, dtype=wp.int32, device="cpu")
    covered = wp.zeros(4000, dtype=wp.int32, device="cpu")
    wp.launch(tile_inside_check_kernel, dim=4000,
              inputs=[raster._wp(edges, wp.vec4d), raster._wp(esig, wp.float64), 4, raster._wp(boxes, wp.vec4d),
                      raster._wp(pts.reshape(-1, 2), wp.vec2d), per], outputs=[inside, covered], device="cpu")
    acc, cov = inside.numpy().astype(bool), covered.numpy()
    assert 200 < np.count_nonzero(acc) < 3900  # both outcomes occur, and near the edges
    assert np.all(cov[acc] == per), f"{np.count_nonzero(cov[acc] != per)} accepted boxes with an uncovered point"
