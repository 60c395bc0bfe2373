"""Scene, camera and receiver construction: validation, the offset rule, the pixel map."""

import numpy as np
import pytest

import warpshadow as ws
from helpers import quad
from warpshadow.receivers import receiver_offset


def test_from_arrays_types_and_provenance():
    pts, idx = quad([(0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1)])
    s = ws.Scene.from_arrays(pts.astype(np.float64), idx.astype(np.int64))
    assert s.points.dtype == np.float32 and s.indices.dtype == np.int32
    assert s.triangle_prim(1) == "/triangles"
    assert s.tri_face.tolist() == [0, 1]
    assert np.allclose(s.bounds, [[0, 0, 0], [1, 0, 1]])


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"points": [[0, 0, 0], [1, np.nan, 0], [0, 1, 0]]}, "points"),
        ({"points": [[0, 0, 0], [np.inf, 0, 0], [0, 1, 0]]}, "points"),
        ({"indices": [[0, 1, 3]]}, "indices"),
        ({"indices": [[0, -1, 2]]}, "indices"),
        ({"indices": [[0.0, 1.0, 2.0]]}, "indices"),
        ({"opacity": [1.5]}, "opacity"),
        ({"opacity": [0.5, 0.5]}, "opacity"),
        ({"meters_per_unit": 0.0}, "meters_per_unit"),
    ],
)
def test_bad_arrays_raise_naming_the_field(kwargs, field):
    args = {"points": [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "indices": [[0, 1, 2]]}
    args.update(kwargs)
    with pytest.raises(ValueError, match=field):
        ws.Scene.from_arrays(args.pop("points"), args.pop("indices"), **args)


def test_optical_depth_fixed_point():
    pts, idx = quad([(0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1)])
    s = ws.Scene.from_arrays(pts, idx, opacity=[0.5, 1.0])
    d = s.optical_depth_fixed()
    assert d[1] == -1
    assert abs(d[0] / 2.0**40 - np.log(2.0)) < 1e-12


@pytest.mark.parametrize(
    "kwargs, field",
    [({"fov_y_deg": 0.0}, "fov_y_deg"), ({"fov_y_deg": 180.0}, "fov_y_deg"), ({"near": -1.0}, "near"),
     ({"target": (0, 0, 5)}, "target"), ({"position": (np.nan, 0, 0)}, "position"), ({"up": (0, 0, 1)}, "up")],
)
def test_bad_camera_raises(kwargs, field):
    with pytest.raises(ValueError, match=field):
        ws.Camera(**kwargs)


def test_camera_rays_through_pixel_centres():
    cam = ws.Camera(position=(0, 0, 0), target=(0, 0, -1), up=(0, 1, 0), fov_y_deg=90.0)
    o, d = cam.rays(4, 2)
    assert o.shape == (8, 3)
    # fov 90, aspect 2: pixel (row 0, col 0) centre is at x = -0.75 * 2, y = +0.5 on the z = -1 plane
    assert np.allclose(d[0] / -d[0, 2], [-1.5, 0.5, -1.0], atol=1e-6)
    assert np.allclose(d[7] / -d[7, 2], [1.5, -0.5, -1.0], atol=1e-6)


def _ground(size=2.0):
    return ws.Scene.from_arrays(*quad([(-size, 0, -size), (-size, 0, size), (size, 0, size), (size, 0, -size)]))


def test_receivers_from_camera_offset_and_pixel_map():
    s = _ground(1.0)
    cam = ws.Camera(position=(0, 3, 0), target=(0, 0, 0), up=(0, 0, -1), fov_y_deg=60.0)
    rec = ws.receivers_from_camera(s, cam, 16, 12)
    assert rec.shape == (12, 16)
    # the ground spans +-1 at distance 3: with fov 60 (half-height tan 30 * 3 = 1.73) some pixels miss
    assert 0 < len(rec) < 16 * 12
    assert np.allclose(rec.normals, [0, 1, 0])
    assert np.allclose(rec.positions[:, 1], receiver_offset(s), rtol=1e-3)
    # every receiver lies on its pixel's ray
    o, d = cam.rays(16, 12)
    rel = rec.positions - o[rec.pixel] - [0, receiver_offset(s), 0]
    cos = np.sum(rel * d[rec.pixel], axis=1) / np.linalg.norm(rel, axis=1)
    assert np.all(cos > 1 - 1e-6)
    img = rec.image(np.ones(len(rec)))
    assert img.shape == (12, 16) and np.count_nonzero(np.isnan(img)) == 16 * 12 - len(rec)


def test_receivers_from_below_face_the_camera():
    s = _ground()
    cam = ws.Camera(position=(0.1, -3, 0.2), target=(0, 0, 0), up=(0, 0, 1), fov_y_deg=30.0)
    rec = ws.receivers_from_camera(s, cam, 8, 8)
    assert len(rec) == 64
    assert np.allclose(rec.normals, [0, -1, 0])
    assert np.all(rec.positions[:, 1] < 0)


def test_offset_scales_with_scene():
    small, big = _ground(1.0), _ground(1000.0)
    assert receiver_offset(big) == pytest.approx(1000 * receiver_offset(small))


def test_receivers_from_vertices():
    pts, idx = quad([(0, 0, 0), (0, 0, 1), (1, 0, 1), (1, 0, 0)])  # normal +y
    pts = np.vstack([pts, [[5, 5, 5]]])  # an unused vertex gets no receiver
    s = ws.Scene.from_arrays(pts, idx)
    rec = ws.receivers_from_vertices(s)
    assert rec.vertex.tolist() == [0, 1, 2, 3]
    assert np.allclose(rec.normals, [0, 1, 0])
    assert np.allclose(rec.positions[:, 1], receiver_offset(s))


def test_from_points_unmoved_and_validated():
    rec = ws.Receivers.from_points([[1, 2, 3]])
    assert rec.positions.tolist() == [[1, 2, 3]] and rec.normals.tolist() == [[0, 0, 0]]
    with pytest.raises(ValueError, match="positions"):
        ws.Receivers.from_points([[1, np.nan, 3]])
    with pytest.raises(ValueError, match="normals"):
        ws.Receivers.from_points([[1, 2, 3]], [[0, 1]])


def test_bounds_cover_only_referenced_vertices():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(200, 3)).astype(np.float32)
    pts[7] = (1e6, -1e6, 1e6)  # unreferenced: must not widen the bounds
    idx = rng.integers(0, 200, size=(150, 3))
    idx[idx == 7] = 8
    s = ws.Scene.from_arrays(pts, idx)
    used = pts[sorted(set(idx.ravel().tolist()))].astype(np.float64)
    assert s.bounds.dtype == np.float64
    np.testing.assert_array_equal(s.bounds, [used.min(axis=0), used.max(axis=0)])
