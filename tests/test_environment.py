"""Lights at infinity with extent and the cylinder light: samples where they belong, raycast equal to
the brute-force oracle bit for bit, closed forms for the dome, and clear refusals elsewhere."""

import math

import numpy as np
import pytest

import warpshadow as ws
from warpshadow.environment import irradiance, latlong_lookup, sky_directions
from warpshadow.raycast import raycast, raycast_oracle

from helpers import merge, quad


def _ground_and_plate(h=1.0, half=0.5):
    """A 6 x 6 ground at y = 0 and a 2*half square plate at height h above the origin."""
    g = quad([(-3, 0, -3), (-3, 0, 3), (3, 0, 3), (3, 0, -3)])
    b = quad([(-half, h, -half), (-half, h, half), (half, h, half), (half, h, -half)])
    return ws.Scene.from_arrays(*merge(g, b))


def _ground_receivers(n=9, y=1e-4):
    xs = np.linspace(-2.5, 2.5, n)
    pts = np.array([(x, y, z) for x in xs for z in xs])
    return ws.Receivers.from_points(pts, np.tile([0.0, 1.0, 0.0], (len(pts), 1)))


def test_soft_sun_directions_fill_its_cone_and_a_hard_sun_has_one():
    sun = ws.DirectionalLight(direction=(0.2, -1.0, 0.3), angle_deg=4.0)
    d = sun.sample_directions(256, seed=3).astype(np.float64)
    toward = -np.asarray(sun.direction)
    cos = d @ toward
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-6)
    assert cos.min() >= math.cos(math.radians(2.0)) - 1e-6  # inside the half-angle
    assert cos.max() > math.cos(math.radians(0.3)) and cos.min() < math.cos(math.radians(1.8))  # spread over it
    assert sun.is_area and np.array_equal(sun.samples(256, 3)[:, :3], sun.sample_directions(256, 3))
    hard = ws.DirectionalLight(direction=(0.2, -1.0, 0.3))
    assert not hard.is_area and len(hard.samples(64)) == 1
    with pytest.raises(ValueError, match="angle_deg"):
        ws.DirectionalLight(angle_deg=-1.0)


def test_cylinder_samples_lie_on_its_side():
    cyl = ws.CylinderLight(center=(1, 2, 3), axis=(0, 0, 2), radius=0.25, length=3.0)
    p = cyl.sample_points(200, seed=1).astype(np.float64) - (1, 2, 3)
    assert np.allclose(np.hypot(p[:, 0], p[:, 1]), 0.25, atol=1e-6)
    assert np.abs(p[:, 2]).max() <= 1.5 + 1e-6 and np.ptp(p[:, 2]) > 2.5
    n = cyl.sample_normals(200, seed=1)
    assert np.allclose(n[:, 2], 0.0) and np.allclose(np.sum(n[:, :2] * p[:, :2], axis=1), 0.25, atol=1e-6)
    assert cyl.area == pytest.approx(2 * math.pi * 0.25 * 3.0)


def test_sky_directions_are_above_each_surface_and_cosine_distributed():
    normals = np.array([[0, 1, 0], [0, 0, -1], [0.6, 0, 0.8], [0, 0, 1]], np.float32)
    d = sky_directions(normals, 1024, seed=0).astype(np.float64)
    cos = np.einsum("nmi,ni->nm", d, normals.astype(np.float64))
    assert np.allclose(np.linalg.norm(d, axis=2), 1.0, atol=1e-5)
    assert cos.min() >= -1e-6
    # cosine-distributed: E[cos] = 2/3 and E[cos^2] = 1/2 over the hemisphere
    assert np.allclose(cos.mean(axis=1), 2.0 / 3.0, atol=0.01) and np.allclose((cos**2).mean(axis=1), 0.5, atol=0.01)
    # without a normal: the whole sphere, uniformly
    whole = sky_directions(np.zeros((1, 3)), 1024, seed=0)[0].astype(np.float64)
    assert np.allclose(whole.mean(axis=0), 0.0, atol=0.02)


@pytest.mark.parametrize("light", [ws.DomeLight(intensity=2.0),
                                   ws.DirectionalLight(direction=(0.4, -1, 0.2), angle_deg=12),
                                   ws.CylinderLight(center=(0, 3, 0), length=2.0, radius=0.3)],
                         ids=["dome", "soft sun", "cylinder"])
def test_raycast_equals_the_oracle_bit_for_bit(light):
    scene = _ground_and_plate()
    rec = _ground_receivers()
    res, ref = raycast(scene, rec, light, samples=64), raycast_oracle(scene, rec, light, samples=64)
    assert np.array_equal(res.blocked_bits, ref.blocked_bits) and np.array_equal(res.visibility, ref.visibility)
    vis = res.visibility
    assert np.any(vis < 1) and np.any(vis > 0)
    # the same through shadows(): auto picks raycast for these lights and says why
    auto = ws.shadows(scene, rec, light, samples=64)
    assert auto.choice["method"] == "raycast" and "only ray casting" in auto.choice["reason"]
    assert np.array_equal(auto.blocked_bits, res.blocked_bits)


def test_dome_under_a_plate_matches_the_form_factor_and_open_sky_is_pi_radiance():
    h, half = 1.0, 0.5
    scene = _ground_and_plate(h, half)
    dome = ws.DomeLight(intensity=2.0, color=(1.0, 0.5, 0.25))
    under = ws.Receivers.from_points([[0, 1e-4, 0]], [[0, 1, 0]])
    res = raycast(scene, under, dome, samples=1024)
    # cosine-weighted fraction of the sky the plate hides: the point-to-parallel-rectangle form factor
    a = b = half / h
    corner = (a / math.sqrt(1 + a * a) * math.atan(b / math.sqrt(1 + a * a))
              + b / math.sqrt(1 + b * b) * math.atan(a / math.sqrt(1 + b * b))) / (2 * math.pi)
    assert res.visibility[0] == pytest.approx(1 - 4 * corner, abs=0.02)
    # above the plate nothing is in the way: visibility 1, irradiance pi * radiance
    top = ws.Receivers.from_points([[0.1, h + 1e-4, 0.2], [-0.3, h + 1e-4, 0.4]], [[0, 1, 0]] * 2)
    up = raycast(scene, top, dome, samples=64)
    assert np.all(up.visibility == 1.0)
    np.testing.assert_allclose(irradiance(top, dome, up), np.pi * 2.0 * np.array([[1.0, 0.5, 0.25]] * 2), rtol=1e-6)
    irr = irradiance(under, dome, res)
    np.testing.assert_allclose(irr, np.pi * 2.0 * res.visibility[0] * np.array([[1.0, 0.5, 0.25]]), rtol=1e-6)


def test_textured_dome_weights_the_directions_by_radiance(tmp_path):
    pytest.importorskip("OpenEXR")
    from warpshadow.io.exr import write_exr

    # upper half of the sky 3, lower half 1 (latitude > 0 is the dome's +Y)
    img = np.ones((8, 16), np.float32)
    img[:4] = 3.0
    path = tmp_path / "sky.exr"
    write_exr(path, {"R": img, "G": img, "B": img})
    dome = ws.DomeLight(intensity=1.0, texture_file=str(path))
    rec = ws.Receivers.from_points([[0, 0, 0], [0, 0, 0]], [[0, 1, 0], [0, -1, 0]])
    scene = ws.Scene.from_arrays(*quad([(10, 10, 10), (10, 10, 11), (10, 11, 11), (10, 11, 10)]))  # out of the way
    res = raycast(scene, rec, dome, samples=256)
    assert np.all(res.visibility == 1.0)
    irr = irradiance(rec, dome, res)
    np.testing.assert_allclose(irr[:, 0], [3.0 * np.pi, 1.0 * np.pi], rtol=1e-5)  # looking up, looking down
    # the lookup follows OpenEXR's convention: longitude 0 is +Z, +pi/2 is +X, column 0 is +pi
    ramp = np.tile(np.arange(16, dtype=np.float32), (8, 1))[..., None].repeat(3, axis=2)
    cols = latlong_lookup(ramp, np.eye(3), np.array([[0, 0, 1.0], [1.0, 0, 0], [0, 0, -1.0]]))[:, 0]
    assert list(cols) == [8, 4, 0]


def test_shadow_disabled_light_is_shadowed_by_nothing():
    scene = _ground_and_plate()
    rec = _ground_receivers()
    light = ws.DirectionalLight(direction=(0, -1, 0), shadow=False)
    for method in ("raycast", "afsm", "auto"):
        assert np.all(ws.shadows(scene, rec, light, method=method).visibility == 1.0)
    assert np.any(ws.shadows(scene, rec, ws.DirectionalLight(direction=(0, -1, 0))).visibility == 0.0)


@pytest.mark.parametrize("method", ["afsm", "hpc", "ssv", "spsv"])
def test_thesis_methods_refuse_what_they_cannot_do_exactly(method):
    scene = _ground_and_plate()
    rec = _ground_receivers(3)
    for light in (ws.DomeLight(), ws.DirectionalLight(angle_deg=1.0)):
        with pytest.raises(ValueError, match=f"method '{method}' does not take .*use method='raycast'"):
            ws.shadows(scene, rec, light, method=method)


def test_embree_takes_the_new_lights_on_the_same_directions():
    pytest.importorskip("embreex")
    scene = _ground_and_plate()
    rec = _ground_receivers()
    for light in (ws.DomeLight(), ws.DirectionalLight(direction=(0.4, -1, 0.2), angle_deg=12),
                  ws.CylinderLight(center=(0, 3, 0), length=2.0, radius=0.3)):
        ref = raycast(scene, rec, light, samples=64)
        got = ws.shadows(scene, rec, light, method="embree", samples=64)
        # Embree's own float32 test may differ on grazing ties only
        assert np.count_nonzero(got.blocked_bits != ref.blocked_bits) <= 2


def test_thesis_methods_called_directly_refuse_lights_they_cannot_do_exactly():
    """Not only through shadows(): afsm(), hpc() and ssv() themselves refuse a dome and a soft sun
    (and HPC and SSV a cylinder) with one clear message that names raycast."""
    from warpshadow.afsm import afsm
    from warpshadow.hpc import hpc
    from warpshadow.ssv import ssv

    pts = np.array([[-1, 0, -1], [1, 0, -1], [0, 0, 1], [-1, 1, -1], [1, 1, -1], [0, 1, 1]], np.float32)
    scene = ws.Scene.from_arrays(pts, np.array([[0, 1, 2], [3, 4, 5]]))
    rec = ws.Receivers.from_points(np.array([[0, 0.01, 0]], np.float32), np.array([[0, 1, 0]], np.float32))
    dome, sun = ws.DomeLight(), ws.DirectionalLight(direction=(0, -1, 0), angle_deg=2.0)
    cylinder = ws.CylinderLight(center=(0, 3, 0), axis=(1, 0, 0), radius=0.1, length=1.0)
    for method, lights in ((afsm, (dome, sun)), (hpc, (dome, sun, cylinder)), (ssv, (dome, sun, cylinder))):
        for light in lights:
            with pytest.raises(ValueError, match="raycast"):
                method(scene, rec, light)
