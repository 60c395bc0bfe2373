"""method="auto": picks what its cost model says on cases built for each method, always exactly."""

import numpy as np
import pytest

import warpshadow as ws
from warpshadow.raycast import raycast
from warpshadow.select import _costs
from helpers import icosphere, merge, quad

GROUND = quad([(-4, 0, -4), (-4, 0, 4), (4, 0, 4), (4, 0, -4)])
RECT = ws.RectLight(center=(0.2, 4.0, 0.1), normal=(0, -1, 0), width=1.5, height=1.0)


def _receivers(scene, w=64, h=48):
    cam = ws.Camera(position=(0.7, 6.5, 4.5), target=(0.0, 0.4, 0.0), fov_y_deg=55)
    return ws.receivers_from_camera(scene, cam, w, h)


def _run(scene, rec, light, m):
    res = ws.shadows(scene, rec, light, method="auto", samples=m)
    ref = raycast(scene, rec, light, samples=m)
    assert np.array_equal(res.visibility, ref.visibility)
    if res.blocked_bits is not None:
        assert np.array_equal(res.blocked_bits, ref.blocked_bits)
    assert res.method == res.choice["method"] and res.choice["reason"]
    return res


def test_hard_lights_one_sample_and_few_samples_go_to_raycast():
    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(1, radius=0.5, center=(0, 1, 0))))
    rec = _receivers(scene)
    assert _run(scene, rec, ws.PointLight(position=(0, 4, 0)), 1).method == "raycast"
    assert "hard light" in _run(scene, rec, ws.DirectionalLight(direction=(0.2, -1, 0)), 1).choice["reason"]
    assert "one light sample" in _run(scene, rec, RECT, 1).choice["reason"]
    assert _run(scene, rec, RECT, 16).method == "raycast"


def test_few_large_triangles_and_many_samples_go_to_hpc():
    """Two boxes of 12 triangles over the ground: HPC's cost grows with triangles only."""
    box = quad([(-0.5, 1.0, -0.5), (-0.5, 1.0, 0.5), (0.5, 1.0, 0.5), (0.5, 1.0, -0.5)])
    scene = ws.Scene.from_arrays(*merge(GROUND, box))
    res = _run(scene, _receivers(scene), RECT, 256)
    assert res.method == "hpc"
    costs = res.choice["costs"]
    assert costs["hpc"] == min(costs.values())


def test_many_small_triangles_and_many_samples_go_to_ssv():
    """A finely tessellated sphere: too many triangles for HPC, too many rays for raycast."""
    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(4, radius=1.0, center=(0, 1.3, 0))))
    res = _run(scene, _receivers(scene, 96, 72), RECT, 1024)
    assert res.method == "ssv"
    n, t = len(_receivers(scene, 96, 72)), scene.num_triangles - res.choice["culled casters"]
    assert res.choice["costs"] == pytest.approx(_costs(n, 1024, t, res.counters["ssv/potential silhouettes"]))


def test_semi_transparent_casters_go_to_raycast():
    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(1, radius=0.5, center=(0, 1, 0))))
    scene = ws.Scene.from_arrays(scene.points, scene.indices, opacity=np.full(scene.num_triangles, 0.5))
    res = _run(scene, _receivers(scene, 16, 12), RECT, 64)
    assert res.method == "raycast" and "semi-transparent" in res.choice["reason"]
    with pytest.raises(ValueError, match="no config"):
        ws.shadows(scene, _receivers(scene, 8, 6), RECT, method="auto", config=object())


def test_casters_that_cannot_meet_a_segment_are_culled_exactly():
    """A far cluster of spheres behind the light and outside the receivers' box: auto leaves it
    out (it can block no segment) and still gives raycast's bits on the whole scene."""
    far = [icosphere(1, radius=0.3, center=(8.0 + k, 9.0, -7.0)) for k in range(3)]
    near = icosphere(1, radius=0.5, center=(0, 1, 0))
    scene = ws.Scene.from_arrays(*merge(GROUND, near, *far))
    rec = _receivers(scene, 32, 24)
    res = _run(scene, rec, RECT, 64)
    # the far spheres, and the ground too: every receiver lies above it and so does the light
    assert res.choice["culled casters"] == 3 * len(far[0][1]) + len(GROUND[1])
    assert _run(scene, rec, ws.DirectionalLight(direction=(0.1, -1, 0)), 1).choice["culled casters"] == 0
