"""ShadowPipeline: frame after frame equal to a fresh shadows() on the moved scene, with the
casters' device table and BVH kept and refitted."""

import numpy as np
import pytest
import warp as wp

import warpshadow as ws
from warpshadow.pipeline import ShadowPipeline
from warpshadow.shading import direct_irradiance
from helpers import icosphere, merge, quad

FLOOR = quad([(-3, 0, -3), (-3, 0, 3), (3, 0, 3), (3, 0, -3)])
BALL = icosphere(2, radius=0.6, center=(0.0, 1.2, 0.0))


def _light(t):
    return ws.RectLight(center=(1.2 * np.cos(t), 3.0, 0.4 * np.sin(t)), normal=(0, -1, 0), width=0.8, height=0.6)


@pytest.mark.parametrize("method", ["raycast", "hpc", "ssv"])
def test_frames_equal_fresh_shadows(method):
    pts, idx = merge(FLOOR, BALL)
    nfloor = len(FLOOR[0])
    pipe = ShadowPipeline(ws.Scene.from_arrays(pts, idx), _light(0.0), method=method, samples=32)
    bvh = None
    for f in range(4):
        moved = pts.astype(np.float64).copy()
        moved[nfloor:] += (0.3 * np.sin(f), 0.4 * np.cos(f) - 0.4, 0.1 * f)
        arg = wp.array(moved.astype(np.float32), dtype=wp.vec3) if f % 2 else moved
        pipe.update(points=arg, light=_light(0.7 * f))
        frame = pipe.run()
        fresh = ws.Scene.from_arrays(moved, idx)
        rec = ws.receivers_from_vertices(fresh)
        ref = ws.shadows(fresh, rec, _light(0.7 * f), method=method, samples=32)
        assert np.array_equal(frame.result.blocked_bits, ref.blocked_bits)
        assert np.array_equal(frame.visibility.numpy(), ref.visibility)
        assert np.allclose(frame.irradiance.numpy(), direct_irradiance(rec, _light(0.7 * f), ref), rtol=1e-6)
        cached = pipe.scene._device_cache.get(("raycast casters", "cpu", True))
        if cached is not None and method == "raycast":
            bvh = bvh or cached.bvh
            assert cached.bvh is bvh  # refitted, not rebuilt
    assert 0.0 < frame.visibility.numpy().mean() < 1.0
    assert pipe.frames == 4


def test_camera_receivers_and_errors():
    pts, idx = merge(FLOOR, BALL)
    cam = ws.Camera(position=(0.5, 4.0, 4.0), target=(0, 0.5, 0), fov_y_deg=50)
    pipe = ShadowPipeline(ws.Scene.from_arrays(pts, idx), ws.PointLight(position=(0, 3, 0)),
                          receivers=(cam, 32, 24), method="raycast")
    frame = pipe.run()
    assert frame.receivers.shape == (24, 32) and len(frame.visibility) == len(frame.receivers)
    with pytest.raises(ValueError, match="topology"):
        pipe.update(points=pts[:-3])
    with pytest.raises(ValueError, match="receivers"):
        ShadowPipeline(ws.Scene.from_arrays(pts, idx), ws.PointLight(position=(0, 3, 0)), receivers="pixels")
    with pytest.raises(TypeError):
        pipe.update(light="sun")
    pipe.update(light_position=wp.array(np.array([0.5, 3.0, 0.2], np.float32)))  # a pose as a wp.array
    assert pipe.light.position == pytest.approx((0.5, 3.0, 0.2))
    moved = pipe.run()
    ref = ws.shadows(pipe.scene, moved.receivers, ws.PointLight(position=(0.5, 3.0, 0.2)), method="raycast")
    assert np.array_equal(moved.visibility.numpy(), ref.visibility)


class _Clock:
    """An injected clock: each reading advances by ``step``, whatever the wall time, so that
    nothing about a pick or a drift depends on timing luck."""

    def __init__(self, step=1e-3):
        self.now, self.step = 0.0, step

    def __call__(self):
        self.now += self.step
        return self.now


def _moved(pts, nfloor, f):
    moved = pts.astype(np.float64).copy()
    moved[nfloor:] += (0.3 * np.sin(f), 0.2 * np.cos(f) - 0.2, 0.1 * f)
    return moved


def test_auto_picks_once_per_topology_and_light_class_and_stays_exact():
    """Frames after the first run the kept pick with no pilot (the counters say so) and give
    raycast's bits on the moved scene; a light of another kind pilots again."""
    from warpshadow.pilot import AutoConfig

    ball = icosphere(3, radius=0.6, center=(0.0, 1.2, 0.0))
    pts, idx = merge(FLOOR, ball)
    nfloor = len(FLOOR[0])
    config = AutoConfig(min_pilot=128, cache=False, timer=_Clock())
    pipe = ShadowPipeline(ws.Scene.from_arrays(pts, idx), _light(0.0), samples=32, config=config)
    bvhs = []
    for f in range(4):
        moved = _moved(pts, nfloor, f)
        pipe.update(points=moved, light=_light(0.7 * f))
        frame = pipe.run()
        fresh = ws.Scene.from_arrays(moved, idx)
        ref = ws.shadows(fresh, ws.receivers_from_vertices(fresh), _light(0.7 * f), method="raycast", samples=32)
        assert np.array_equal(frame.result.blocked_bits, ref.blocked_bits)
        assert np.array_equal(frame.visibility.numpy(), ref.visibility)
        ch = frame.result.choice
        if f == 0:
            assert ch["pilot runs"] > 0 and not ch["kept pick"]
            first = ch["method"]
        else:
            assert ch["pilot runs"] == 0 and frame.result.counters["auto/pilot runs"] == 0
            assert ch["kept pick"] and ch["method"] == first
        if f >= 2:  # the kept pick runs on the whole scene, whose BVH is refitted, not rebuilt
            bvhs.append(pipe.scene._device_cache[("raycast casters", "cpu", True)].bvh)
    assert first == "raycast" and bvhs[0] is bvhs[1]
    assert pipe.pilots == 1
    pipe.update(light=ws.PointLight(position=(0.3, 3.0, 0.1)))  # another light class: pick again
    frame = pipe.run()
    assert frame.result.choice["pilot runs"] > 0 and pipe.pilots == 2
    ref = ws.shadows(pipe.scene, frame.receivers, pipe.light, method="raycast")
    assert np.array_equal(frame.visibility.numpy(), ref.visibility)
    assert pipe.run().result.choice["pilot runs"] == 0


def test_auto_pilots_again_when_a_frame_drifts_from_the_kept_pick():
    from warpshadow.pilot import AutoConfig

    ball = icosphere(3, radius=0.6, center=(0.0, 1.2, 0.0))
    pts, idx = merge(FLOOR, ball)
    clock = _Clock()
    pipe = ShadowPipeline(ws.Scene.from_arrays(pts, idx), _light(0.0), samples=32,
                          config=AutoConfig(min_pilot=128, cache=False, timer=clock), drift=2.0)
    runs = [pipe.run().result.choice["pilot runs"] for _ in range(3)]  # pilot, reference, within the drift
    assert runs[0] > 0 and runs[1:] == [0, 0]
    clock.step *= 3.0  # this frame measures 3x the reference: more than the drift allows
    drifted = pipe.run().result.choice
    assert drifted["pilot runs"] == 0 and "piloting again" in drifted["notes"]["pipeline"]
    again = pipe.run()
    assert again.result.choice["pilot runs"] > 0 and pipe.pilots == 2
    ref = ws.shadows(pipe.scene, again.receivers, pipe.light, method="raycast", samples=32)
    assert np.array_equal(again.result.blocked_bits, ref.blocked_bits)
    with pytest.raises(ValueError, match="drift"):
        ShadowPipeline(pipe.scene, _light(0.0), drift=1.0)
