"""Direct lighting: closed forms, and tape gradients against finite differences (visibility fixed)."""

import math

import numpy as np
import pytest
import warp as wp

import warpshadow as ws
from warpshadow.raycast import raycast
from warpshadow.shading import DirectLighting, direct_irradiance
from helpers import merge, quad


def _floor_receivers(n=7, y=0.0):
    xs = np.linspace(-1.0, 1.0, n)
    pts = np.stack(np.meshgrid(xs, [y], xs), -1).reshape(-1, 3)
    return ws.Receivers.from_points(pts, np.tile([0.0, 1.0, 0.0], (len(pts), 1)))


EMPTY = ws.Scene.from_arrays(np.zeros((0, 3)), np.zeros((0, 3), np.int32))


def test_point_light_inverse_square_and_cosine():
    rec = _floor_receivers()
    light = ws.PointLight(position=(0.3, 2.0, -0.2), intensity=5.0, color=(1.0, 0.5, 0.25))
    res = raycast(EMPTY, rec, light)
    e = direct_irradiance(rec, light, res)
    d = np.asarray(light.position) - rec.positions
    r = np.linalg.norm(d, axis=1)
    want = 5.0 * (d[:, 1] / r) / r**2
    assert np.allclose(e, want[:, None] * np.array([1.0, 0.5, 0.25]), rtol=1e-5)


def test_disk_light_on_its_axis_matches_the_closed_form():
    """A Lambertian disk of radiance L, radius R, at height h over a parallel receiver on its axis:
    E = pi L R^2 / (R^2 + h^2)."""
    rad, h = 0.5, 1.5
    light = ws.DiskLight(center=(0.0, h, 0.0), normal=(0, -1, 0), radius=rad, intensity=2.0)
    rec = ws.Receivers.from_points([[0.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    res = raycast(EMPTY, rec, light, samples=4096, seed=2)
    e = direct_irradiance(rec, light, res, seed=2)[0, 0]
    assert e == pytest.approx(math.pi * 2.0 * rad**2 / (rad**2 + h**2), rel=5e-3)


def test_shadow_and_one_sidedness_and_spot_cone():
    plate = quad([(-0.2, 1.0, -0.2), (-0.2, 1.0, 0.2), (0.2, 1.0, 0.2), (0.2, 1.0, -0.2)])
    scene = ws.Scene.from_arrays(*plate)
    rec = ws.Receivers.from_points([[0.0, 0.0, 0.0], [1.5, 0.0, 0.0]], [[0, 1, 0], [0, 1, 0]])
    up = ws.RectLight(center=(0.0, 2.0, 0.0), normal=(0, 1, 0), width=0.3, height=0.3)  # emits away
    assert np.all(direct_irradiance(rec, up, raycast(scene, rec, up, samples=16)) == 0.0)
    down = ws.RectLight(center=(0.0, 2.0, 0.0), normal=(0, -1, 0), width=0.3, height=0.3)
    e = direct_irradiance(rec, down, raycast(scene, rec, down, samples=16))
    assert np.all(e[0] == 0.0) and np.all(e[1] > 0.0)  # under the plate: fully shadowed
    spot = ws.SpotLight(position=(0.0, 2.0, 0.0), direction=(0, -1, 0), cone_angle_deg=20.0)
    e = direct_irradiance(rec, spot, raycast(EMPTY, rec, spot))
    assert e[0, 0] > 0.0 and e[1, 0] == 0.0  # the second receiver is outside the cone


@pytest.mark.parametrize("light", [ws.RectLight(center=(0.2, 2.0, 0.1), normal=(0, -1, 0), width=0.8, height=0.5,
                                                intensity=3.0, color=(1.0, 0.8, 0.6)),
                                   ws.SphereLight(center=(0.2, 2.0, 0.1), radius=0.3, intensity=3.0),
                                   ws.PointLight(position=(0.2, 2.0, 0.1), intensity=3.0),
                                   ws.DirectionalLight(direction=(0.3, -1.0, 0.2), intensity=3.0)],
                         ids=["rect", "sphere", "point", "directional"])
def test_gradients_match_finite_differences(light):
    """d(sum of radiance)/d(intensity, colour, position, albedo) on the tape against central
    differences of the same kernel, visibility held fixed (a plate shadows some samples)."""
    plate = quad([(-0.3, 1.0, -0.3), (-0.3, 1.0, 0.1), (0.1, 1.0, 0.1), (0.1, 1.0, -0.3)])
    scene = ws.Scene.from_arrays(*merge(plate))
    rec = _floor_receivers(5)
    res = raycast(scene, rec, light, samples=64, seed=1)
    assert 0 < np.count_nonzero(res.visibility < 1) < len(rec)
    albedo = np.linspace(0.2, 0.9, 3 * len(rec)).reshape(-1, 3)
    shade = DirectLighting(rec, light, res, seed=1, albedo=albedo, requires_grad=True)
    tape = wp.Tape()
    with tape:
        shade.evaluate()
    tape.backward(grads={shade.radiance: wp.ones(len(rec), dtype=wp.vec3)})
    grads = {"intensity": shade.intensity.grad.numpy().copy(), "color": shade.color.grad.numpy().copy(),
             "position": shade.position.grad.numpy().copy(), "albedo": shade.albedo.grad.numpy().copy()}
    base = {"intensity": shade.intensity.numpy().copy(), "color": shade.color.numpy().copy(),
            "position": shade.position.numpy().copy(), "albedo": shade.albedo.numpy().copy()}

    def total(name, delta):
        probe = DirectLighting(rec, light, res, seed=1, albedo=albedo)
        arr = getattr(probe, name)
        arr.assign(base[name] + delta)
        return float(probe.evaluate().numpy().astype(np.float64).sum())

    for name, g in grads.items():
        h = 1e-2 if name == "position" else 1e-1
        flat = g.reshape(-1)
        for k in range(min(flat.size, 6)):
            delta = np.zeros(base[name].size, np.float32)
            delta[k] = h
            delta = delta.reshape(base[name].shape)
            fd = (total(name, delta) - total(name, -delta)) / (2 * h)
            # within 2% of the gradient's largest component (cosine clamps make kinks)
            assert abs(flat[k] - fd) <= 2e-2 * np.abs(flat).max() + 1e-4, (name, k, flat[k], fd)
    assert np.any(grads["position"] != 0)


def test_fully_shadowed_receivers_get_no_gradient():
    wall = quad([(-3, 1.0, -3), (-3, 1.0, 3), (3, 1.0, 3), (3, 1.0, -3)])
    scene = ws.Scene.from_arrays(*wall)
    rec = _floor_receivers(3)
    light = ws.RectLight(center=(0.0, 2.0, 0.0), normal=(0, -1, 0), width=0.5, height=0.5)
    res = raycast(scene, rec, light, samples=16)
    assert np.all(res.visibility == 0)
    shade = DirectLighting(rec, light, res, requires_grad=True)
    tape = wp.Tape()
    with tape:
        shade.evaluate()
    tape.backward(grads={shade.radiance: wp.ones(len(rec), dtype=wp.vec3)})
    assert not shade.position.grad.numpy().any() and not shade.intensity.grad.numpy().any()


def test_bad_input():
    rec = _floor_receivers(2)
    light = ws.RectLight(center=(0.0, 2.0, 0.0), normal=(0, -1, 0))
    res = raycast(EMPTY, rec, light, samples=8)
    with pytest.raises(ValueError, match="albedo"):
        DirectLighting(rec, light, res, albedo=np.ones((3, 2)))
    with pytest.raises(ValueError, match="samples"):  # an 8-sample result for a one-sample light
        DirectLighting(rec, ws.PointLight(position=(0, 2, 0)), res)
    with pytest.raises(ValueError, match="receivers"):
        DirectLighting(_floor_receivers(3), light, res)
