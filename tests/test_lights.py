"""Light samples: deterministic, on the light, stratified; validation of light parameters."""

import math

import numpy as np
import pytest

import warpshadow as ws
from warpshadow.lights import cmj_unit_square


@pytest.mark.parametrize("m", [1, 2, 7, 31, 32, 33, 64, 100, 256])
@pytest.mark.parametrize("aspect", [1.0, 2.0, 0.3])
def test_cmj_strata_hold_one_sample_each(m, aspect):
    uv = cmj_unit_square(m, seed=5, aspect=aspect)
    assert uv.shape == (m, 2)
    assert uv.min() >= 0.0 and uv.max() < 1.0
    nx = max(1, int(math.sqrt(m * aspect)))
    ny = (m + nx - 1) // nx
    assert len(np.unique(np.floor(uv[:, 1] * m))) == m  # horizontal strata
    assert len(np.unique(np.floor(uv[:, 0] * nx * ny))) == m  # vertical substrata
    cells = np.floor(uv[:, 0] * nx) * (ny + 1) + np.floor(np.floor(uv[:, 1] * m) / nx)
    assert len(np.unique(cells)) == m  # 2D strata


def test_cmj_deterministic_and_seeded():
    a = cmj_unit_square(64, seed=3)
    assert np.array_equal(a, cmj_unit_square(64, seed=3))
    assert not np.array_equal(a, cmj_unit_square(64, seed=4))
    a[0] = -1  # the returned array is a copy: the cache is not corrupted
    assert cmj_unit_square(64, seed=3).min() >= 0


def test_cmj_runs_of_indices_are_compact():
    # Morton order: each run of 16 consecutive samples covers far less than the whole square.
    uv = cmj_unit_square(256, seed=0)
    spans = [np.ptp(uv[k : k + 16], axis=0).prod() for k in range(0, 256, 16)]
    assert max(spans) < 0.3


def test_rect_samples_on_light_and_stratified():
    light = ws.RectLight(center=(1, 2, 3), normal=(0, -1, 1), u_axis=(1, 0, 0), width=2.0, height=0.5)
    pts = light.sample_points(64, seed=2)
    assert pts.dtype == np.float32 and pts.shape == (64, 3)
    n = np.array([0, -1, 1]) / math.sqrt(2)
    u = np.array([1.0, 0.0, 0.0])
    v = np.cross(n, u)
    rel = pts - np.array([1, 2, 3])
    assert np.allclose(rel @ n, 0, atol=1e-5)
    su, sv = rel @ u / 2.0 + 0.5, rel @ v / 0.5 + 0.5
    assert np.allclose(np.stack([su, sv], 1), cmj_unit_square(64, 2, aspect=4.0), atol=1e-5)
    assert np.array_equal(pts, light.sample_points(64, seed=2))
    corners = light.polygon()
    assert np.allclose(np.sort(np.linalg.norm(corners - [1, 2, 3], axis=1)), math.hypot(1.0, 0.25), atol=1e-5)


def test_disk_samples_on_disk_and_spread():
    light = ws.DiskLight(center=(0, 5, 0), normal=(0, -1, 0), radius=2.0)
    pts = light.sample_points(256, seed=1)
    assert np.allclose(pts[:, 1], 5.0)
    r = np.hypot(pts[:, 0], pts[:, 2])
    assert r.max() <= 2.0 + 1e-5
    # area preserving: the inner disk of half the radius holds a quarter of the samples (+- 1 stratum row)
    assert abs(np.count_nonzero(r < 1.0) - 64) <= 16
    poly = light.polygon(8)
    # the polygon bounds the disk: every sample is inside every edge
    for k in range(8):
        a, b = poly[k][[0, 2]], poly[(k + 1) % 8][[0, 2]]
        cross = (b[0] - a[0]) * (pts[:, 2] - a[1]) - (b[1] - a[1]) * (pts[:, 0] - a[0])
        assert np.all(np.sign(cross) == np.sign(cross[0]))


def test_sphere_samples_on_surface():
    light = ws.SphereLight(center=(1, 1, 1), radius=0.5)
    pts = light.sample_points(100)
    assert np.allclose(np.linalg.norm(pts - 1.0, axis=1), 0.5, atol=1e-5)
    assert abs(pts[:, 2].mean() - 1.0) < 0.02


def test_point_like_lights_give_one_sample():
    assert ws.PointLight(position=(1, 2, 3)).samples(64).tolist() == [[1, 2, 3, 1]]
    d = ws.DirectionalLight(direction=(0, -2, 0)).samples(8)
    assert d.tolist() == [[0, 1, 0, 0]]  # towards the light, w = 0
    assert ws.RectLight().hard_sample()[0, 3] == 1.0


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: ws.RectLight(width=0.0), "width"),
        (lambda: ws.RectLight(height=-1.0), "height"),
        (lambda: ws.DiskLight(radius=0.0), "radius"),
        (lambda: ws.SphereLight(radius=float("nan")), "radius"),
        (lambda: ws.PointLight(position=(0, float("nan"), 0)), "position"),
        (lambda: ws.DirectionalLight(direction=(0, 0, 0)), "direction"),
        (lambda: ws.RectLight(normal=(0, 1, 0), u_axis=(0, 2, 0)), "u_axis"),
        (lambda: ws.SpotLight(cone_angle_deg=0.0), "cone_angle_deg"),
        (lambda: ws.PointLight(intensity=float("inf")), "intensity"),
    ],
)
def test_bad_lights_raise_naming_the_field(make, field):
    with pytest.raises(ValueError, match=field):
        make()


def test_sample_count_must_be_positive():
    with pytest.raises(ValueError, match="samples"):
        ws.RectLight().sample_points(0)
