"""The rasterizer by itself: coverage ties, watertight meshes, clipping, and a worked tile count."""

import numpy as np

import warpshadow as ws
from warpshadow.spsv.hwmodel import HwParams, model
from warpshadow.spsv.raster import (KIND_QUAD, TILE, ZFAIL, ZPASS, StencilSetup, View, clip, frame_from_samples,
                                    setup_polygons)
from warpshadow.spsv.render import per_polygon_work

W, H = 32, 24
# a camera looking down -z from z = 10 with a 90 degree field: window x = 16 + 12 * x_world / depth ...
CAM = ws.Camera(position=(0.0, 0.0, 10.0), target=(0.0, 0.0, 0.0), up=(0, 1, 0), fov_y_deg=90.0)


def _view():
    return View(CAM, W, H, 1.0)


def _world_at_window(view, xy, depth):
    """World points whose window position is ``xy`` at eye depth ``depth`` (inverse projection)."""
    r, u, f = view.camera.basis()
    x = (xy[:, 0] / view.width * 2.0 - 1.0) * view.tan_w * depth
    y = (1.0 - xy[:, 1] / view.height * 2.0) * view.tan_h * depth
    return view.eye + x[:, None] * r + y[:, None] * u + np.reshape(depth, (-1, 1)) * f


def _polys(view, corners_list, depth=5.0, weight=1):
    """Polygons at eye depth ``depth`` with the given window corners, wound to face the eye."""
    homog, count, planes = [], [], []
    for corners in corners_list:
        w = _world_at_window(view, np.asarray(corners, np.float64), depth)
        n = np.cross(w[1] - w[0], w[2] - w[0])
        if n @ (view.eye - w[0]) < 0:
            w, n = w[::-1], -n
        h = np.zeros((4, 4))
        h[:len(w), :3], h[:len(w), 3] = w, 1.0
        homog.append(h)
        count.append(len(w))
        planes.append(np.r_[n, -n @ w[0]])
    k = len(homog)
    return setup_polygons(view, np.array(homog), np.array(count), np.array(planes), np.full(k, KIND_QUAD),
                          np.full(k, weight), np.zeros(k, np.int32))


def _coverage(view, polys):
    """Stencil with no depth test: the signed coverage count at every pixel centre."""
    frame = frame_from_samples(view, np.zeros(0, np.int32), np.zeros((0, 3)))
    setup = StencilSetup(frame, polys, np.array([[-1e9, -1e9, 1e9, 1e9]]), np.array([[-1.0, 2.0]]))
    return setup, setup.run(np.full(len(setup.pair_poly), ZPASS, np.int32), hz=False, bounds=False, depth_test=False)


def test_triangles_with_vertices_on_pixel_centres_cover_each_pixel_once():
    """A fan of triangles around pixel centres and edges through them: ties everywhere."""
    view = _view()
    c = np.array([12.5, 9.5])
    ring = np.array([[4.5, 3.5], [12.5, 1.5], [20.5, 3.5], [22.5, 9.5], [20.5, 17.5], [12.5, 19.5], [4.5, 17.5],
                     [2.5, 9.5]])
    tris = [[c, ring[i], ring[(i + 1) % 8]] for i in range(8)]
    polys = _polys(view, tris)
    _, res = _coverage(view, polys)
    cover = np.abs(res.stencil.reshape(H, W))
    assert cover.max() == 1  # no pixel counted twice, not even the centre every triangle touches
    # every pixel centre strictly inside the octagon is covered exactly once
    from matplotlib.path import Path

    ys, xs = np.mgrid[0:H, 0:W] + 0.5
    pts = np.stack([xs.ravel(), ys.ravel()], 1)
    inside = Path(ring).contains_points(pts, radius=-1e-9).reshape(H, W)
    on_boundary = Path(ring).contains_points(pts, radius=1e-9).reshape(H, W) != inside
    assert np.array_equal(cover[~on_boundary], inside[~on_boundary].astype(int))


def test_a_closed_surface_sums_to_zero_with_ties(rng):
    """A closed triangulated box, corners snapped to pixel centres in window space: front and
    back faces cancel at every pixel, the ones exactly on shared edges included."""
    view = _view()
    pts_win = np.array([[6.5, 4.5], [20.5, 4.5], [20.5, 16.5], [6.5, 16.5]])
    front = _world_at_window(view, pts_win, 4.0)
    back = _world_at_window(view, pts_win, 8.0)
    v = np.vstack([front, back])
    faces = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4], [1, 2, 6], [1, 6, 5],
                      [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])
    homog = np.zeros((12, 4, 4))
    homog[:, :3, :3] = v[faces]
    homog[:, :3, 3] = 1.0
    n = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    planes = np.concatenate([n, -np.einsum("ij,ij->i", n, v[faces[:, 0]])[:, None]], 1)
    polys = setup_polygons(view, homog, np.full(12, 3), planes, np.full(12, KIND_QUAD), np.ones(12, np.int32),
                           np.zeros(12, np.int32))
    _, res = _coverage(view, polys)
    assert not res.stencil.any()
    # 15 x 13 pixel centres lie in or on the rectangle; the tie rule keeps one of each pair of
    # opposite edges: 14 x 12, once for the front face and once for the back face
    assert res.updates.sum() == 2 * 14 * 12


def test_near_clipping_cuts_shared_edges_identically():
    """Two triangles sharing an edge that crosses the near plane: after clipping the shared edge
    still covers every pixel once."""
    view = View(CAM, W, H, 4.0)
    a = np.array([-6.0, -5.0, 9.0])   # behind the near plane (depth 1)
    b = np.array([5.0, 4.0, 2.0])     # in front (depth 8)
    c1 = np.array([6.0, -6.0, 3.0])
    c2 = np.array([-7.0, 6.0, 4.0])
    homog = np.zeros((2, 4, 4))
    homog[0, :3, :3], homog[1, :3, :3] = [a, c1, b], [a, b, c2]
    homog[:, :3, 3] = 1.0
    planes = []
    for t in homog[:, :3, :3]:
        n = np.cross(t[1] - t[0], t[2] - t[0])
        planes.append(np.r_[n, -n @ t[0]])
    polys = setup_polygons(view, homog, np.full(2, 3), np.array(planes), np.full(2, KIND_QUAD), np.ones(2, np.int32),
                           np.zeros(2, np.int32))
    assert polys.count.max() > 3  # clipping added vertices
    _, res = _coverage(view, polys)
    assert np.abs(res.stencil).max() == 1


def test_clip_keeps_the_side_and_cuts_from_the_smaller_end():
    poly = np.array([[[0.0, 0, 0, 1], [2, 0, 0, 1], [2, 2, 0, 1], [0, 2, 0, 1]]])
    out, count = clip(poly, np.array([4]), np.array([-1.0, 0, 0, 1.0]))  # keep x <= 1
    assert count[0] == 4
    assert np.allclose(out[0, :4, 0], [0, 1, 1, 0])
    rev = clip(poly[:, ::-1].copy(), np.array([4]), np.array([-1.0, 0, 0, 1.0]))[0]
    assert {tuple(p) for p in out[0, :4]} == {tuple(p) for p in rev[0, :4]}  # bit-identical cut points


def test_one_rectangle_worked_by_hand():
    """A rectangle over pixel columns 0..15 and rows 0..7, two whole tiles: pixels, quads and
    cycles counted by hand."""
    view = _view()
    polys = _polys(view, [[[0.0, 0.0], [16.0, 0.0], [16.0, 8.0], [0.0, 8.0]]])
    setup, res = _coverage(view, polys)
    touched = res.code != 1
    # its bounds reach the tiles right of and below it (x = 16, y = 8), which may count as touched
    # (an edge runs along their border) but get no pixel
    assert res.pixels.sum() == 16 * 8
    assert res.quads.sum() == 8 * 4
    work = per_polygon_work(res, len(polys))
    tiles = int(work["tiles"][0])
    assert 2 <= tiles <= 4 and tiles == np.count_nonzero(touched)
    hw = HwParams()
    rep = model(work, hw)
    # setup 1, coarse tiles / 1, cull tiles, fine 32 / 2 = 16, depth/stencil 128 / 8 = 16,
    # memory (5 * 128 + 128 updates + 8 * tiles) / 32
    mem = (5 * 128 + 128 + 8 * tiles) / 32
    assert rep.stage_cycles["fine"] == 16 and rep.stage_cycles["depth_stencil"] == 16
    assert rep.cycles == max(1, tiles, 16, mem) + 10 + 5 + 2


def test_tile_culling_is_conservative_at_tile_edges(rng):
    """Random polygons at random depths against random receiver depths: whatever the tile culling
    drops, the stencil is the same as with no culling, in both modes."""
    view = _view()
    k = 40
    polys_list = []
    for _ in range(k):
        c = rng.uniform(0, [W, H])
        polys_list.append(c + rng.uniform(-9, 9, (3, 2)))
    polys = _polys(view, polys_list, depth=5.0)
    pix = np.arange(W * H, dtype=np.int32)
    ys, xs = np.divmod(pix, W)
    near_tile = (xs // TILE + ys // TILE) % 2 == 1  # whole tiles in front of the polygons, or behind
    depth = np.where(near_tile, rng.uniform(3.0, 4.999, W * H), rng.uniform(5.001, 7.0, W * H))
    pts = _world_at_window(view, np.stack([xs + 0.5, ys + 0.5], 1), depth)
    frame = frame_from_samples(view, pix, pts)
    setup = StencilSetup(frame, polys, np.array([[-1e9, -1e9, 1e9, 1e9]]), np.array([[-1.0, 2.0]]))
    for m in (ZPASS, ZFAIL):
        mode = np.full(len(setup.pair_poly), m, np.int32)
        on = setup.run(mode, hz=True, bounds=False)
        off = setup.run(mode, hz=False, bounds=False)
        assert np.array_equal(on.stencil, off.stencil) and on.updates.sum() == off.updates.sum()
        done = on.code == 0
        assert (on.pixels * done).sum() < off.pixels.sum()
        assert on.stencil.any()
