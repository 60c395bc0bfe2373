"""Split-plane shadow volumes: exact at every pixel, split == zfail, culling changes no stencil,
watertight volumes, per-tile accounting, and Z-pass going wrong where it must."""

import numpy as np
import pytest

import warpshadow as ws
from warpshadow.raycast import raycast
from warpshadow.spsv import MODES, SpsvConfig, render
from warpshadow.spsv.volumes import pieces

EXACT = ("split", "zfail", "oracle", "zfail+bounds")


def _blocked_ref(scene, img, light):
    return raycast(scene, img.receivers, light, samples=1).visibility < 1.0


def _assert_exact(scene, img, light):
    ref = _blocked_ref(scene, img, light)
    got = img.result.visibility < 1.0
    assert np.array_equal(got, ref), f"{img.mode}: {np.count_nonzero(got != ref)} of {len(ref)} pixels differ"
    return ref


def _box(lo, hi):
    """A closed axis-aligned box, outward-wound."""
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    p = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], np.float32)
    f = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                  [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]], np.int32)
    return p, f


def _scene(*parts):
    pts, idx, prim = [], [], []
    base = 0
    for k, (p, f) in enumerate(parts):
        pts.append(p)
        idx.append(f + base)
        prim.append(np.full(len(f), k))
        base += len(p)
    return ws.Scene.from_arrays(np.concatenate(pts), np.concatenate(idx), prim_paths=[f"/p{k}" for k in range(len(parts))],
                                tri_prim=np.concatenate(prim))


def _ground(r=6.0, z=0.0):
    return (np.array([[-r, -r, z], [r, -r, z], [r, r, z], [-r, r, z]], np.float32), np.array([[0, 1, 2], [0, 2, 3]], np.int32))


@pytest.fixture(scope="module")
def blocks():
    """Two boxes and an open, bent sheet over a ground: closed and open casters, self-shadowing."""
    sheet = (np.array([[-3, 1, 1.5], [-1, 1, 1.8], [-1, 3, 1.6], [-3, 3, 1.2], [-2, 2, 2.4]], np.float32),
             np.array([[0, 1, 4], [1, 2, 4], [2, 3, 4]], np.int32))  # three of four faces of a pyramid: open
    return _scene(_ground(), _box((-0.5, -0.5, 0.0), (0.5, 0.5, 1.0)), _box((1.0, -2.0, 0.5), (2.0, -1.2, 2.0)), sheet)


CAMERA = ws.Camera(position=(4.0, -7.0, 6.0), target=(0.0, 0.0, 0.5), up=(0, 0, 1), fov_y_deg=50.0)


@pytest.mark.parametrize("light", [ws.PointLight(position=(0.7, 0.4, 5.0)),
                                   ws.DirectionalLight(direction=(0.3, 0.2, -1.0)),
                                   ws.SpotLight(position=(-1.0, -2.0, 4.0), direction=(0, 0, -1), cone_angle_deg=40)],
                         ids=["point", "directional", "spot"])
@pytest.mark.parametrize("mode", MODES)
def test_every_mode_on_closed_and_open_casters(blocks, light, mode):
    img = render(blocks, CAMERA, light, width=80, height=60, mode=mode)
    ref = _assert_exact(blocks, img, light)  # the eye is far from every volume: even Z-pass is right
    assert 50 < np.count_nonzero(ref) < len(ref) - 50
    assert img.report.counts["volumes_near_unsafe"] == 0
    assert img.shadow.shape == (60, 80) and np.isnan(img.shadow).sum() == 80 * 60 - len(img.receivers)


@pytest.mark.parametrize("name, light_path", [("cornell", None), ("city", None), ("tree", "/World/Sun"),
                                              ("tree", "/World/Lamp")])
def test_usd_scenes_exact_at_every_pixel(sample_scene, name, light_path):
    scene = sample_scene(name)
    if name == "cornell":
        light = ws.PointLight(position=np.asarray(scene.lights["/World/CeilingLight"].center) - (0.0, 0.3, 0.0))
    elif name == "city":
        light = ws.PointLight(position=scene.lights["/World/SkyDisk"].center)
    else:
        light = scene.lights[light_path]
    cam = scene.cameras["/World/Camera"]
    stencils = {}
    for mode in ("split", "zfail", "oracle"):
        img = render(scene, cam, light, width=72, height=54, mode=mode)
        ref = _assert_exact(scene, img, light)
        stencils[mode] = img
    assert np.count_nonzero(ref) > 20 and np.count_nonzero(~ref) > 20
    sp, zf = stencils["split"], stencils["zfail"]
    pix = sp.receivers.pixel
    # split's stencil is zfail's at every receiver, but for the few the guard decides by a ray
    differ = np.count_nonzero(sp.stencil.reshape(-1)[pix] != zf.stencil.reshape(-1)[pix])
    assert differ <= sp.report.counts["fallback_pixels"]


def test_shadows_method_spsv_equals_raycast_on_camera_receivers(sample_scene):
    scene = sample_scene("cornell")
    light = ws.SpotLight(position=np.asarray(scene.lights["/World/CeilingLight"].center) - (0.0, 0.05, 0.0),
                         direction=(0, -1, 0), cone_angle_deg=80)
    rec = ws.receivers_from_camera(scene, scene.cameras["/World/Camera"], 64, 48)
    res = ws.shadows(scene, rec, light, method="spsv")
    ref = raycast(scene, rec, light, samples=1)
    assert res.method == "spsv" and np.array_equal(res.visibility, ref.visibility)
    assert 0 < np.count_nonzero(res.visibility == 0) < len(rec)
    assert "spsv" in ws.available_methods()


def test_shadows_method_spsv_refuses_what_it_cannot_do(blocks):
    light = ws.PointLight(position=(0, 0, 5))
    with pytest.raises(ValueError, match="receivers_from_camera"):
        ws.shadows(blocks, ws.Receivers.from_points([[0, 0, 0.1]]), light, method="spsv")
    rec = ws.receivers_from_camera(blocks, CAMERA, 16, 12)
    with pytest.raises(ValueError, match="area lights"):
        ws.shadows(blocks, rec, ws.RectLight(center=(0, 0, 5), normal=(0, 0, -1), width=1, height=1), method="spsv")
    with pytest.raises(TypeError, match="SpsvConfig"):
        ws.shadows(blocks, rec, light, method="spsv", config=object())
    translucent = ws.Scene.from_arrays(blocks.points, blocks.indices, opacity=np.full(blocks.num_triangles, 0.5))
    with pytest.raises(ValueError, match="semi-transparent"):
        ws.shadows(translucent, rec, light, method="spsv")
    with pytest.raises(ValueError, match="mode"):
        render(blocks, CAMERA, light, width=8, mode="zpass+split")
    for bad in ({"plane": "p3"}, {"piece_size": 0}, {"straddle": "both"}, {"delta_rel": 1e-3}):
        with pytest.raises(ValueError):
            SpsvConfig(**bad)


# --- where Z-pass fails ------------------------------------------------------------------------------


def test_eye_in_shadow_breaks_zpass_not_split():
    """The eye sits under a plate, inside its shadow volume, looking at the shadowed ground."""
    plate = (np.array([[-3, -3, 3], [3, -3, 3], [3, 3, 3], [-3, 3, 3]], np.float32), np.array([[0, 1, 2], [0, 2, 3]], np.int32))
    scene = _scene(_ground(8.0), plate, _box((-0.4, -0.4, 0.0), (0.4, 0.4, 0.8)))
    light = ws.PointLight(position=(0.0, 0.0, 6.0))
    cam = ws.Camera(position=(0.5, -1.5, 1.8), target=(0.0, 2.0, 0.0), up=(0, 0, 1), fov_y_deg=70.0)
    wrong = render(scene, cam, light, width=64, height=48, mode="zpass")
    ref = _blocked_ref(scene, wrong, light)
    bad = np.count_nonzero((wrong.result.visibility < 1.0) != ref)
    assert bad > 1000  # Z-pass misses the plate's volume the eye starts in (1945 of 2170 pixels)
    for mode in ("split", "oracle", "zfail"):
        img = render(scene, cam, light, width=64, height=48, mode=mode)
        _assert_exact(scene, img, light)
    split = render(scene, cam, light, width=64, height=48, mode="split")
    assert split.report.counts["volumes_near_unsafe"] >= 1
    assert split.report.counts["volume_tiles_zpass"] > 0  # the other volumes still use Z-pass


def test_volume_crossing_the_near_plane_breaks_zpass_not_split():
    """A post beside the eye casts its volume through the near plane; the eye itself is lit."""
    post = _box((-1.2, -6.05, 0.0), (-1.0, -5.75, 3.0))
    scene = _scene(_ground(8.0), post)
    light = ws.PointLight(position=(-3.0, -5.9, 1.0))
    cam = ws.Camera(position=(0.0, -6.5, 1.0), target=(2.0, 3.0, 0.0), up=(0, 0, 1), fov_y_deg=80.0, near=0.9)
    zpass = render(scene, cam, light, width=64, height=48, mode="zpass")
    ref = _blocked_ref(scene, zpass, light)
    assert raycast(scene, ws.Receivers.from_points([cam.position]), light, samples=1).visibility[0] == 1.0
    assert np.count_nonzero((zpass.result.visibility < 1.0) != ref) > 1000  # every pixel, 1564
    for mode in ("split", "oracle"):
        img = render(scene, cam, light, width=64, height=48, mode=mode)
        _assert_exact(scene, img, light)
        assert img.report.counts["volumes_near_unsafe"] >= 1


# --- invariants ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["split", "zpass+bounds", "zfail", "oracle"])
def test_culling_changes_neither_stencil_nor_updates(blocks, mode):
    light = ws.PointLight(position=(0.7, 0.4, 5.0))
    on = render(blocks, CAMERA, light, width=96, height=72, mode=mode)
    off = render(blocks, CAMERA, light, width=96, height=72, mode=mode, cull=False)
    pix = on.receivers.pixel
    assert np.array_equal(on.stencil.reshape(-1)[pix], off.stencil.reshape(-1)[pix])
    assert on.report.counts["stencil_updates"] == off.report.counts["stencil_updates"]
    culled = sum(on.report.counts[k] for k in ("culled_zpass", "culled_zfail"))
    if mode != "zfail":  # plain Z-fail has no tile culling to turn off
        assert culled > 0 and on.report.counts["pixels"] < off.report.counts["pixels"]


@pytest.mark.parametrize("light", [ws.PointLight(position=(0.7, 0.4, 5.0)), ws.DirectionalLight(direction=(0.3, 0.2, -1.0))],
                         ids=["point", "directional"])
def test_volumes_are_watertight(blocks, light):
    """Without a depth test every fragment counts: each closed volume sums to 0 at every pixel."""
    img = render(blocks, CAMERA, light, width=96, height=72, mode="zfail", depth_test=False)
    assert img.report.counts["volumes_near_unsafe"] == 0
    assert img.report.counts["stencil_updates"] > 10_000
    assert not img.stencil.any()


def test_split_equals_zfail_and_does_per_tile_what_it_chose(sample_scene):
    scene = sample_scene("tree")
    light = scene.lights["/World/Sun"]
    cam = scene.cameras["/World/Camera"]
    cfg = SpsvConfig(piece_size=64)
    split = render(scene, cam, light, width=96, height=72, mode="split", config=cfg)
    oracle = render(scene, cam, light, width=96, height=72, mode="oracle", config=cfg)
    zfail = render(scene, cam, light, width=96, height=72, mode="zfail", config=cfg)
    assert np.array_equal(split.result.visibility, zfail.result.visibility)
    flagged = split.report.counts["fallback_pixels"]
    pix = split.receivers.pixel
    assert np.count_nonzero(split.stencil.reshape(-1)[pix] != zfail.stencil.reshape(-1)[pix]) <= flagged
    # per (volume, tile): split's work is that of the mode it chose, from the oracle's two passes
    costs, g = oracle.group_tile["costs"], split.group_tile
    at = np.searchsorted(costs["key"], g["key"])
    assert np.array_equal(costs["key"][at], g["key"])
    for what in ("pixels", "updates"):
        chosen = np.where(g["zfail"], costs[f"zfail_{what}"][at], costs[f"zpass_{what}"][at])
        assert np.array_equal(g[what], chosen), what
        lo = np.minimum(costs[f"zpass_{what}"], costs[f"zfail_{what}"]).sum()
        hi = np.maximum(costs[f"zpass_{what}"], costs[f"zfail_{what}"]).sum()
        assert lo <= g[what].sum() <= hi
    assert g["zfail"].any() and not g["zfail"].all()
    # the oracle is the lower bound in what it minimises
    assert oracle.report.counts["pixels"] <= split.report.counts["pixels"]


def test_report_counts_add_up(blocks):
    light = ws.PointLight(position=(0.7, 0.4, 5.0))
    img = render(blocks, CAMERA, light, width=80, height=60, mode="split")
    c = img.report.counts
    assert c["pixels"] == c["depth_pass"] + c["depth_fail"] == int(img.work.sum()) == int(img.tile_work[:, 0].sum())
    assert c["stencil_updates"] == int(img.tile_work[:, 1].sum()) <= c["pixels"]
    culled = c["culled_scissor"] + c["culled_bounds"] + c["culled_zpass"] + c["culled_zfail"]
    assert 0 < culled < c["tiles"]
    assert c["bytes"] == 5 * c["pixels"] + c["stencil_updates"] + 8 * c["tiles"]
    assert c["volume_tiles_zpass"] + c["volume_tiles_zfail"] > 0
    assert img.report.cycles >= max(img.report.stage_cycles.values())


def test_pieces_are_compact_runs_of_one_prim(rng):
    tris = rng.normal(size=(1000, 3, 3)).astype(np.float32)
    prim = np.repeat([0, 1, 2], [500, 300, 200])
    ids = pieces(tris, prim, 64)
    for p in np.unique(ids):
        members = np.flatnonzero(ids == p)
        assert len(members) <= 64 and len(np.unique(prim[members])) == 1
    assert len(np.unique(ids)) == 8 + 5 + 4
    assert np.array_equal(pieces(tris, prim, None), prim)


def test_receivers_near_caster_edges_go_to_the_guard(rng):
    """A fine soup of triangles sharing edges with the ground: many receivers sit on volume
    boundaries, some are decided by shadow rays, every pixel is exact."""
    k = 200
    c = rng.uniform(-2, 2, (k, 2))
    tri = np.zeros((k, 3, 3), np.float32)
    tri[:, :, :2] = c[:, None, :] + rng.uniform(-0.3, 0.3, (k, 3, 2))
    tri[:, :, 2] = rng.uniform(0.0, 1.0, (k, 3))
    tri[:, 0, 2] = 0.0  # every triangle touches the ground
    scene = _scene(_ground(4.0), (tri.reshape(-1, 3), np.arange(3 * k, dtype=np.int32).reshape(k, 3)))
    light = ws.PointLight(position=(0.3, 0.1, 4.0))
    cam = ws.Camera(position=(0.0, -5.0, 5.0), target=(0, 0, 0), up=(0, 0, 1), fov_y_deg=55.0)
    for mode in ("split", "zfail"):
        img = render(scene, cam, light, width=128, height=96, mode=mode)
        _assert_exact(scene, img, light)


# --- regressions (issue 17, and what the property-based tests found) --------------------------------


def test_a_caster_vertex_at_the_float32_light_point():
    """Issue 17, defect 1: the light given in float64, a caster vertex at its float32 rounding.
    The predicate sees the float32 light at the vertex (no shadow from that caster); the volumes
    once saw the float64 one, a hair away, and cast a real shadow (27 of 4,239 receivers wrong)."""
    L = np.array([0.1, 2.1, 0.3])
    V = L.astype(np.float32)
    pts = np.vstack([[[-3, 0, -3], [-3, 0, 3], [3, 0, 3], [3, 0, -3]],
                     [V, V + (-0.4, -1.2, 0.3), V + (0.5, -1.0, 0.2)]]).astype(np.float32)
    scene = ws.Scene.from_arrays(pts, np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6]]))
    rec = ws.receivers_from_camera(scene, ws.Camera(position=(0.4, 4, 4.5), target=(0, 0.3, 0), fov_y_deg=50), 96, 72)
    from warpshadow.spsv.render import spsv

    for pos in (tuple(L), tuple(V.astype(np.float64))):
        light = ws.PointLight(position=pos)
        ref = raycast(scene, rec, light).visibility
        for mode in ("split", "zfail", "oracle"):
            res = spsv(scene, rec, light, mode=mode)
            wrong = int(np.count_nonzero(res.visibility != ref))
            print(f"light {pos}, {mode}: {wrong} of {len(rec)} receivers wrong")
            assert wrong == 0
        assert res.counters["spsv/degenerate casters"] == 1  # the caster through the light: left to the predicate


def _soup_under_a_low_camera():
    g = np.random.default_rng(0)
    tris = (g.uniform((-20, 0.5, -20), (20, 6, 20), (200, 1, 3)) + g.uniform(-2, 2, (200, 3, 3))).reshape(-1, 3)
    pts = np.vstack([[[-30, 0, -30], [-30, 0, 30], [30, 0, 30], [30, 0, -30]], tris]).astype(np.float32)
    scene = ws.Scene.from_arrays(pts, np.vstack([[[0, 1, 2], [0, 2, 3]], 4 + np.arange(600).reshape(-1, 3)]))
    return scene, ws.Camera(position=(0, 0.01, 0), target=(5, 0, 3), fov_y_deg=60), ws.PointLight(position=(1, 12, 0.5))


def test_receivers_projecting_outside_their_pixels_tile():
    """Issue 17, defect 2: a low camera over a soup; the receiver offset moves projections up to
    8 px from their pixels, out of their tiles (206 of 35,245 receivers were wrong, and with no
    depth test Z-fail summed to non-zero at those pixels)."""
    from warpshadow.spsv.raster import TILE, View

    scene, cam, light = _soup_under_a_low_camera()
    rec = ws.receivers_from_camera(scene, cam, 256, 192)
    xy = View(cam, 256, 192, 1.0).window(rec.positions)
    cols, rows = rec.pixel % 256, rec.pixel // 256
    out = (np.floor(xy[:, 0] / TILE) != cols // TILE) | (np.floor(xy[:, 1] / TILE) != rows // TILE)
    assert np.count_nonzero(out) > 100  # the case still exercises what it is about
    ref = raycast(scene, rec, light).visibility
    from warpshadow.spsv.render import spsv

    for mode in ("split", "zfail"):
        wrong = int(np.count_nonzero(spsv(scene, rec, light, mode=mode).visibility != ref))
        print(f"{mode}: {wrong} of {len(rec)} receivers wrong")
        assert wrong == 0
    assert raycast(scene, ws.Receivers.from_points([cam.position]), light).visibility[0] == 1.0
    img = render(scene, cam, light, width=256, height=192, mode="zfail", receivers=rec, depth_test=False)
    assert img.report.counts["stencil_updates"] > 10_000 and not img.stencil.any()


def test_receivers_projecting_outside_the_image_far_from_the_origin():
    """Found by the property-based tests: at 1e5 from the origin a camera 0.001 above the ground
    has its float32 eye on the ground, the receivers land under it by the (scene-relative)
    offset, and some project far outside the image, beyond the guard band polygons were clipped
    to: the guard band now holds every receiver's projection."""
    o = 1e5 * np.array([1.0, 0.5, -1.0])
    tri = np.array([[100000.164, 50002.348, -100002.15], [100000.13, 50002.367, -100002.125],
                    [99999.98, 50002.438, -100002.125]])
    pts = np.vstack([o + [[-6, 0, -6], [-6, 0, 6], [6, 0, 6], [6, 0, -6]], tri]).astype(np.float32)
    scene = ws.Scene.from_arrays(pts, np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6]]))
    cam = ws.Camera(position=tuple(o + (2.0, 0.001, 0.0)), target=tuple(o + (-6.0, 0.0, 0.0)), fov_y_deg=30.0)
    light = ws.PointLight(position=tuple(o + (0.0, 3.0, 0.0)))
    rec = ws.receivers_from_camera(scene, cam, 40, 30)
    ref = raycast(scene, rec, light).visibility
    assert np.count_nonzero(ref == 0) > 100
    for mode in ("split", "zfail", "oracle"):
        img = render(scene, cam, light, width=40, height=30, mode=mode, receivers=rec)
        assert np.array_equal(img.result.visibility, ref), mode


def test_render_modes_equals_render_in_every_mode(blocks):
    """The shared setup changes nothing: each mode's stencil, work, shadows and report are those of
    its own render."""
    from warpshadow.spsv.render import render_modes

    light = ws.PointLight(position=(0.7, 0.4, 5.0))
    rec = ws.receivers_from_camera(blocks, CAMERA, 64, 48)
    many = render_modes(blocks, CAMERA, light, width=64, height=48, receivers=rec)
    assert tuple(many) == MODES
    for mode, img in many.items():
        one = render(blocks, CAMERA, light, width=64, height=48, mode=mode, receivers=rec)
        assert img.mode == mode
        assert np.array_equal(img.stencil, one.stencil) and np.array_equal(img.work, one.work), mode
        assert np.array_equal(img.result.visibility, one.result.visibility), mode
        assert img.report.counts == one.report.counts and img.report.cycles == one.report.cycles, mode
    with pytest.raises(ValueError, match="mode"):
        render_modes(blocks, CAMERA, light, width=64, height=48, modes=("split", "zpass+split"))
