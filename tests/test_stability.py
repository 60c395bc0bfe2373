"""Where each method is known to fail: the failure reproduced and measured, the exact methods' immunity asserted.

Shadow maps (pyrender): acne with a small bias, light leaking with a large one, aliasing at low
resolution; the error is measured and asserted to be there, never to be zero. Exact methods
(raycast, AFSM, HPC, SSV, and SPSV on camera receivers, every exact SPSV mode): equal to each other
bit for bit on the same cases, far from the origin too, where float32 receivers are the first thing to break (for all of
them alike). Bad input: the same clear errors, or the same defined answer, from every method.
Z-pass shadow volumes going wrong (eye in shadow, a volume through the near plane) are in
``test_spsv.py``; SSV's light-piercing geometry in ``test_ssv.py``, its reference on an edge here.
"""

import numpy as np
import pytest

import warpshadow as ws
from helpers import icosphere, merge, quad, random_soup

EXACT = ("raycast", "afsm", "hpc", "ssv")
EXACT_SOFT = ("raycast", "hpc", "ssv")  # AFSM gives an area light's hard shadow of its centre


def _same(results):
    ref = results[0]
    for res in results[1:]:
        assert np.array_equal(res.visibility, ref.visibility), (res.method, ref.method)


def _plate_over_ground(offset=(0.0, 0.0, 0.0)):
    o = np.asarray(offset, dtype=np.float64)
    ground = quad([(-3, 0, -3), (-3, 0, 3), (3, 0, 3), (3, 0, -3)])
    plate = quad([(-0.5, 0.15, -0.5), (-0.5, 0.15, 0.5), (0.5, 0.15, 0.5), (0.5, 0.15, -0.5)])  # close above
    pts, idx = merge(ground, plate)
    return ws.Scene.from_arrays(pts.astype(np.float64) + o, idx), o


# --- shadow maps: measured, never zero -------------------------------------------------------------

def _shadowmap_or_skip():
    pytest.importorskip("pyrender")
    from warpshadow.baselines.pyrender_sm import available

    ok, why = available()
    if not ok:
        pytest.skip(why)
    from warpshadow.baselines.pyrender_sm import ShadowMapConfig, shadowmap

    return ShadowMapConfig, shadowmap


def test_shadow_map_leaks_light_under_a_contact_occluder_with_a_large_bias():
    ShadowMapConfig, shadowmap = _shadowmap_or_skip()
    scene, _ = _plate_over_ground()
    cam = ws.Camera(position=(0.2, 6.0, 3.0), target=(0, 0, 0), fov_y_deg=40.0)
    rec = ws.receivers_from_camera(scene, cam, 160, 120)
    light = ws.DirectionalLight(direction=(1.0, -1.0, 0.3))
    ref = ws.shadows(scene, rec, light, method="raycast").visibility
    under = (ref == 0.0) & (rec.positions[:, 1] < 0.01)  # the ground in the plate's shadow
    assert under.sum() > 100
    leak = {b: float(np.mean(shadowmap(scene, rec, light, config=ShadowMapConfig(bias_scale=b)).visibility[under]))
            for b in (1.0, 300.0)}
    assert leak[300.0] > 0.5 and leak[300.0] > leak[1.0] + 0.3  # the shadow detaches: light under the plate


def test_shadow_map_error_falls_with_resolution_but_never_reaches_zero():
    ShadowMapConfig, shadowmap = _shadowmap_or_skip()
    scene = ws.Scene.from_arrays(*merge(quad([(-3, 0, -3), (-3, 0, 3), (3, 0, 3), (3, 0, -3)]),
                                        icosphere(2, radius=0.6, center=(0.0, 1.0, 0.0))))
    cam = ws.Camera(position=(0.2, 6.0, 3.0), target=(0, 0, 0), fov_y_deg=40.0)
    rec = ws.receivers_from_camera(scene, cam, 160, 120)
    light = ws.DirectionalLight(direction=(0.4, -1.0, 0.25))
    ref = ws.shadows(scene, rec, light, method="raycast").visibility
    lit = (rec.normals.astype(np.float64) @ -np.asarray(light.direction)) > 0.0
    err = {r: float(np.abs(shadowmap(scene, rec, light, config=ShadowMapConfig(resolution=r)).visibility
                           - ref)[lit].mean()) for r in (256, 4096)}
    assert err[256] > err[4096] > 0.0


def test_shadow_map_is_wrong_on_the_tree_where_afsm_is_exact(sample_scene):
    ShadowMapConfig, shadowmap = _shadowmap_or_skip()
    scene = sample_scene("tree")
    rec = ws.receivers_from_camera(scene, scene.cameras["/World/Camera"], 96, 72)
    sun = scene.lights["/World/Sun"]
    ref = ws.shadows(scene, rec, sun, method="raycast").visibility
    lit = (rec.normals.astype(np.float64) @ -np.asarray(sun.direction)) > 0.0
    sm = shadowmap(scene, rec, sun).visibility  # pyrender's defaults: 2048^2, its own bias
    err = np.abs(sm - ref)[lit]
    assert err.mean() > 0.01 and np.mean(err > 0.5) > 0.01  # measured: light leaks through the canopy
    assert np.array_equal(ws.shadows(scene, rec, sun, method="afsm").visibility, ref)


# --- exact methods: immune --------------------------------------------------------------------------

@pytest.mark.parametrize("offset", [0.0, 1e4, 1e5])
def test_exact_methods_far_from_the_origin(offset):
    """At 1e5 scene units float32 resolves about 0.008: the receivers (offset 1e-5 of the scene's
    size off their surfaces) can land on the wrong side, and every method sees the same wrong
    receivers. The methods still agree bit for bit; what differs from the scene at the origin is
    measured."""
    scene, o = _plate_over_ground((offset, 0.5 * offset, -offset))
    near, _ = _plate_over_ground()
    cam = ws.Camera(position=tuple(o + (0.2, 6.0, 3.0)), target=tuple(o), fov_y_deg=40.0)
    rec = ws.receivers_from_camera(scene, cam, 64, 48)
    soft = ws.RectLight(center=tuple(o + (0.3, 3.0, 0.2)), normal=(0.0, -1.0, 0.0), width=1.0, height=0.6)
    hard = ws.PointLight(position=tuple(o + (0.3, 3.0, 0.2)))
    _same([ws.shadows(scene, rec, hard, method=m) for m in EXACT + ("spsv",)])
    results = [ws.shadows(scene, rec, soft, method=m, samples=33) for m in EXACT_SOFT]
    _same(results)
    assert all(np.array_equal(r.blocked_bits, results[0].blocked_bits) for r in results)
    cam0 = ws.Camera(position=(0.2, 6.0, 3.0), target=(0, 0, 0), fov_y_deg=40.0)
    rec0 = ws.receivers_from_camera(near, cam0, 64, 48)
    vis0 = ws.shadows(near, rec0, ws.PointLight(position=(0.3, 3.0, 0.2)), method="raycast").visibility
    vis = ws.shadows(scene, rec, hard, method="raycast").visibility
    if offset == 0.0:
        assert np.array_equal(vis, vis0)
    elif len(vis) == len(vis0):
        # measured, not asserted: how many receivers the float32 coordinates moved across a surface
        print(f"offset {offset:g}: {np.count_nonzero(vis != vis0)} of {len(vis)} receivers differ from the origin")


@pytest.mark.parametrize("offset", [0.0, 3e4, 1e5])
@pytest.mark.parametrize("lift", [0.0, 3.0])
def test_spsv_modes_far_from_the_origin(offset, lift):
    """SPSV's every exact mode at 256 x 192 (issue 17: at 3e4 split was wrong at 239 of 43k
    receivers, at 1e5 split at 1,303 and Z-fail at 3,152, projections leaving their tiles), and
    Z-pass too, the eye and near plane being outside every volume here. Far out the receiver
    offset (1e-5 of the scene's size, 0.5 at 3e4) lifts the ground's receivers above the plate
    and nothing is in shadow; with the plate and light ``lift`` higher the shadow stays."""
    from warpshadow.spsv import render

    scene, o = _plate_over_ground((offset, 0.5 * offset, -offset))
    if lift:
        pts = scene.points.astype(np.float64)
        pts[4:, 1] += lift
        scene = ws.Scene.from_arrays(pts, scene.indices)
    cam = ws.Camera(position=tuple(o + (0.2, 6.0 + lift, 3.0)), target=tuple(o), fov_y_deg=40.0)
    rec = ws.receivers_from_camera(scene, cam, 256, 192)
    hard = ws.PointLight(position=tuple(o + (0.3, 3.0 + lift, 0.2)))
    ref = ws.shadows(scene, rec, hard, method="raycast").visibility
    if lift or not offset:
        assert np.count_nonzero(ref == 0) > 100
    for mode in ("split", "zfail", "oracle", "zpass"):
        img = render(scene, cam, hard, width=256, height=192, mode=mode, receivers=rec)
        assert img.report.counts["volumes_near_unsafe"] == 0
        wrong = int(np.count_nonzero(img.result.visibility != ref))
        print(f"offset {offset:g}, lift {lift:g}, {mode}: {wrong} of {len(ref)} receivers wrong, "
              f"{img.report.counts['fallback_pixels']} decided by the guard's shadow rays")
        assert wrong == 0


def test_light_inside_a_closed_caster_shadows_everything_outside(rng):
    shell = icosphere(2, radius=1.0)
    scene = ws.Scene.from_arrays(*merge(shell, random_soup(rng, 30, spread=3.0, size=0.3)))
    outside = rng.normal(size=(500, 3))
    outside = 1.5 * outside / np.linalg.norm(outside, axis=1, keepdims=True) * rng.uniform(1.0, 2.0, (500, 1))
    rec = ws.Receivers.from_points(outside)
    for light, methods in ((ws.PointLight(position=(0.1, 0.05, -0.07)), EXACT),
                           (ws.DiskLight(center=(0.1, 0.05, -0.07), normal=(0.0, -1.0, 0.0), radius=0.3), EXACT_SOFT)):
        results = [ws.shadows(scene, rec, light, method=m, samples=16) for m in methods]
        _same(results)
        assert np.all(results[0].visibility == 0.0)


# --- bad input: the same answer everywhere -------------------------------------------------------------

def test_bad_input_everywhere(rng):
    with pytest.raises(ValueError, match="finite"):
        ws.Scene.from_arrays([[0, 0, 0], [1, np.nan, 0], [0, 1, 0]], [[0, 1, 2]])
    empty = ws.Scene.from_arrays(np.zeros((0, 3)), np.zeros((0, 3), np.int32))
    rec = ws.Receivers.from_points(rng.uniform(-1, 1, (50, 3)))
    lights = (ws.PointLight(position=(0, 3, 0)), ws.RectLight(center=(0, 3, 0), normal=(0, -1, 0), width=1, height=1))
    for light in lights:  # no casters: all lit, from every method
        for m in EXACT:
            assert np.all(ws.shadows(empty, rec, light, method=m, samples=8).visibility == 1.0), m
    scene = ws.Scene.from_arrays(*random_soup(rng, 20))
    for m in EXACT_SOFT:
        with pytest.raises(ValueError):
            ws.shadows(scene, rec, lights[1], method=m, samples=0)
    cam = ws.Camera(position=(0, 0, 5), target=(0, 0, 0))
    for scn in (empty, scene):  # no receivers, or no casters: spsv too
        seen = ws.receivers_from_camera(scn, cam, 16, 12)
        res = ws.shadows(scn, seen, lights[0], method="spsv")
        assert res.visibility.shape == (len(seen),)
        assert np.array_equal(res.visibility, ws.shadows(scn, seen, lights[0], method="raycast").visibility)
    nowhere = ws.Receivers.from_points(np.zeros((0, 3)))
    for m in EXACT:
        assert ws.shadows(scene, nowhere, lights[0], method=m).visibility.shape == (0,)
    for m in EXACT_SOFT:
        assert ws.shadows(scene, nowhere, lights[1], method=m, samples=8).blocked_bits.shape == (0, 1)


# --- SSV: light-piercing geometry and a reference ray through a vertex -------------------------------

@pytest.mark.parametrize("structure", ["bsp", "hemicube"])
def test_ssv_falls_back_where_its_reference_ray_meets_an_edge(structure):
    """The receiver at the origin, a caster vertex at exactly half way to the path's first sample
    (float32 halving is exact): the path's start lies on that edge's plane, a tie SSV must not
    decide. It falls back to shadow rays for that receiver, and the bits equal raycast's."""
    from warpshadow.raycast import raycast
    from warpshadow.ssv import SsvConfig, ssv

    from warpshadow.ssv.ssv import path_start

    light = ws.RectLight(center=(0.1, 3.0, 0.05), normal=(0.0, -1.0, 0.0), width=1.0, height=0.8)
    pts = light.samples(64, 0)[:, :3].astype(np.float32)
    s0 = pts[path_start(pts)]  # the sample SSV's paths start from
    a = (s0 * np.float32(0.5)).astype(np.float32)
    tri = np.array([a, a + np.float32([0.3, 0.05, 0.0]), a + np.float32([0.0, 0.07, 0.25])], np.float32)
    ground = quad([(-3, -1, -3), (-3, -1, 3), (3, -1, 3), (3, -1, -3)])
    scene = ws.Scene.from_arrays(*merge(ground, (tri, np.array([[0, 1, 2]], np.int32))))
    rec = ws.Receivers.from_points([[0.0, 0.0, 0.0], [0.4, 0.0, 0.1]])
    res = ssv(scene, rec, light, samples=64, seed=0, config=SsvConfig(structure=structure))
    ref = raycast(scene, rec, light, samples=64, seed=0)
    assert np.array_equal(res.blocked_bits, ref.blocked_bits)
    assert res.counters["ssv/fallback receivers"] >= 1
    assert 0 < ref.visibility[0] < 1  # the triangle shadows part of the light from the origin

