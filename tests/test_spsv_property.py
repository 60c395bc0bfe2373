"""Property-based exactness of split-plane shadow volumes: generated scenes, cameras and lights.

Each example is a ground, a random soup of triangles (sometimes a closed box, sometimes an open
height field of shared edges), shifted up to 1e5 from the origin; a camera high, low, grazing the
ground or inside a caster's shadow volume (sometimes with a near plane that cuts volumes); a light
anywhere, exactly at a caster vertex (float32), a hair away from one, beside the camera (near the
near plane), or at infinity. Asserted at every receiver against the shared predicate
(``raycast``):

- ``split``, ``zfail`` and ``oracle`` equal it;
- ``zpass`` equals it wherever the pixel's near-plane point lies outside every volume: Z-pass
  counts from there;
- with no depth test, every pixel sums to minus the winding number of its near-plane point, 0
  outside every volume (the volumes are closed and rasterized watertight).

Near-plane points are not float32 receivers (far from the origin rounding would move them), so
they are judged by an independent float64 crossing count (``_crossings``), which leaves out the
points within 1e-7 of the scene's size of a plane that decides them.

Budgets (``tests/conftest.py``): the ``ci`` profile (default) runs a fixed, derandomized set of
twenty examples a test; ``WARPSHADOW_HYPOTHESIS=long`` (or ``--hypothesis-profile=long``) runs 400
fresh ones. A failure found here becomes a plain regression test in ``test_spsv.py``.
"""

import numpy as np
import pytest

pytest.importorskip("hypothesis")
from hypothesis import given, note  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import warpshadow as ws  # noqa: E402
from warpshadow.raycast import raycast  # noqa: E402
from warpshadow.spsv import render  # noqa: E402
from warpshadow.spsv.raster import View  # noqa: E402
from warpshadow.spsv.render import BEHIND_REL  # noqa: E402

G = 6.0  # ground half-width
SHIFT = np.array([1.0, 0.5, -1.0])  # the direction scenes are moved away from the origin in


def _box(lo, hi):
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    p = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], np.float64)
    f = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                  [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]], np.int32)
    return p, f


@st.composite
def _scenes(draw):
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    o = draw(st.sampled_from([0.0, 0.0, 1e2, 1e4, 3e4, 1e5])) * SHIFT
    n = draw(st.integers(1, 10))
    size = draw(st.sampled_from([0.1, 0.5, 1.5]))
    soup = (rng.uniform((-3, 0.2, -3), (3, 2.5, 3), (n, 1, 3)) + rng.uniform(-size, size, (n, 3, 3))).reshape(-1, 3)
    pts = [np.array([[-G, 0, -G], [-G, 0, G], [G, 0, G], [G, 0, -G]], np.float64), soup]
    idx = [np.array([[0, 1, 2], [0, 2, 3]]), 4 + np.arange(3 * n).reshape(-1, 3)]
    if draw(st.booleans()):  # a closed caster
        lo = rng.uniform((-3, 0.3, -3), (2, 1.5, 2))
        bp, bf = _box(lo, lo + rng.uniform(0.3, 1.2, 3))
        idx.append(bf + sum(len(p) for p in pts))
        pts.append(bp)
    if draw(st.booleans()):  # an open mesh of shared edges: a little height field
        k = draw(st.integers(2, 4))
        gx, gz = np.meshgrid(np.linspace(-2, 2, k + 1), np.linspace(-2, 2, k + 1))
        hp = np.stack([gx.ravel(), rng.uniform(0.5, 2.0, gx.size), gz.ravel()], 1) + rng.uniform(-1, 1, 3) * (1, 0, 1)
        v = np.arange((k + 1) ** 2).reshape(k + 1, k + 1)
        a, b, c, d = v[:-1, :-1].ravel(), v[:-1, 1:].ravel(), v[1:, 1:].ravel(), v[1:, :-1].ravel()
        idx.append(np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]) + sum(len(p) for p in pts))
        pts.append(hp)
    scene = ws.Scene.from_arrays((np.concatenate(pts) + o).astype(np.float32), np.concatenate(idx))
    return scene, o, n


def _camera(draw, scene, o, n, light):
    kind = draw(st.sampled_from(["high", "low", "grazing", "under"]))
    near = draw(st.sampled_from([0.0, 0.0, 0.05, 0.4]))
    fov = draw(st.sampled_from([30.0, 60.0, 90.0]))
    ang = draw(st.floats(0.0, 2 * np.pi))
    horiz = np.array([np.cos(ang), 0.0, np.sin(ang)])
    if kind == "under":
        # inside the shadow volume of a soup triangle: beyond it from the light, above the ground
        c = scene.points[4 + 3 * draw(st.integers(0, n - 1)):][:3].astype(np.float64).mean(0)
        away = c - light if light.ndim == 1 else light[0]  # a position, or a direction [[dx, dy, dz]]
        t = draw(st.floats(0.05, 0.6))
        eye = c + t * away
        if eye[1] - o[1] > 0.02:
            note(f"camera under a caster, t={t}")
            return ws.Camera(position=tuple(eye), target=tuple(o + 2.0 * horiz), fov_y_deg=fov, near=near)
        kind = "low"
    height = {"high": draw(st.floats(3.0, 9.0)), "low": draw(st.floats(0.2, 1.0)),
              "grazing": 10.0 ** draw(st.floats(-3.0, -1.5)), "under": draw(st.floats(0.2, 1.0))}[kind]
    eye = o + draw(st.floats(2.0, 7.0)) * horiz + (0.0, height, 0.0)
    target = o + draw(st.floats(-2.0, 2.0)) * horiz[::-1] * (1, 0, -1)
    if kind == "grazing":
        target = eye - 8.0 * horiz - (0.0, height, 0.0)
    note(f"camera {kind}, height {height:g}, near {near}, fov {fov}")
    return ws.Camera(position=tuple(eye), target=tuple(target), fov_y_deg=fov, near=near)


@st.composite
def cases(draw):
    scene, o, n = draw(_scenes())
    kind = draw(st.sampled_from(["point", "vertex", "near vertex", "beside camera", "directional", "spot"]))
    soup = scene.points[4:4 + 3 * n].astype(np.float64)
    note(f"offset {o}, {n} soup triangles, light {kind}")
    if kind == "directional":
        d = np.array([draw(st.floats(-1, 1)), -draw(st.floats(0.2, 1.0)), draw(st.floats(-1, 1))])
        light = ws.DirectionalLight(direction=tuple(d))
        return scene, _camera(draw, scene, o, n, d[None, :]), light
    if kind in ("vertex", "near vertex"):
        pos = soup[draw(st.integers(0, len(soup) - 1))]  # exactly a float32 vertex
        if kind == "near vertex":
            step = 10.0 ** draw(st.floats(-7.0, -2.0)) * scene.scale
            pos = pos + step * np.array([draw(st.floats(-1, 1)), draw(st.floats(-1, 1)), draw(st.floats(-1, 1))])
    else:
        pos = o + np.array([draw(st.floats(-4, 4)), draw(st.floats(2.5, 8)), draw(st.floats(-4, 4))])
    cam = _camera(draw, scene, o, n, pos)
    if kind == "beside camera":
        # near the near plane: a light a short way off the eye
        step = 10.0 ** draw(st.floats(-4.0, -1.0))
        pos = np.asarray(cam.position) + step * np.array([draw(st.floats(-1, 1)), 1.0, draw(st.floats(-1, 1))])
    note(f"light at {tuple(pos)}")
    if kind == "spot":
        return scene, cam, ws.SpotLight(position=tuple(pos), direction=(0.0, -1.0, 0.0), cone_angle_deg=50.0)
    return scene, cam, ws.PointLight(position=tuple(pos))


def _near_points(cam, w, h, rec, near):
    """Every pixel's sample ray (to its receiver, or through its centre where there is none or it
    lies on or behind the near plane, as render samples them) at the render's near plane."""
    view = View(cam, w, h, near)
    eye = np.asarray(cam.position, np.float64)
    f = cam.basis()[2]
    d = view.pixel_rays()
    to_rec = rec.positions.astype(np.float64) - eye
    front = to_rec @ f > near * (1.0 + BEHIND_REL)
    d[rec.pixel[front]] = to_rec[front]
    return eye + d * (near / (d @ f))[:, None]


def _crossings(scene, points, light):
    """Independent float64 reference at points that need not be float32 (near-plane points far from
    the origin would move by float32 rounding): ``(N,)`` how many casters with a volume the segment
    from each point to the light crosses, and whether a point lies within ``1e-7`` of the scene's
    size of a plane that decides it (a tie this reference does not try to settle)."""
    from warpshadow.spsv.volumes import degenerate_casters, light_facing, light_point

    lp = light_point(light)
    tris = scene.points[scene.indices].astype(np.float64)
    live = (light_facing(tris, lp) != 0.0) & ~degenerate_casters(tris, lp)  # the casters volumes are built of
    p = np.asarray(points, np.float64)
    count = np.zeros(len(p), np.int64)
    tie = np.zeros(len(p), bool)
    eps = 1e-7 * scene.scale
    for a, b, c in tris[live]:
        n = np.cross(b - a, c - a)
        sp = (p - a) @ n / np.linalg.norm(n)
        sl = (lp[:3] - a) @ n if lp[3] else lp[:3] @ n
        edge = []
        for u, v in ((a, b), (b, c), (c, a)):
            m = np.cross(u - lp[:3], v - lp[:3]) if lp[3] else np.cross(v - u, lp[:3])
            edge.append((p - u) @ m / np.linalg.norm(m))
        edge = np.stack(edge, 1)
        inside = np.all(edge > 0, 1) | np.all(edge < 0, 1)
        count += (sp * sl < 0) & inside
        tie |= (np.abs(sp) < eps) | (inside & (np.abs(edge).min(1) < eps))
        tie |= (sp * sl < 0) & (np.abs(edge).min(1) < eps)
    return count, tie


SIZES = st.sampled_from([(32, 24), (40, 30), (48, 36)])


@given(case=cases(), size=SIZES)
def test_spsv_equals_the_predicate_on_generated_scenes(case, size):
    scene, cam, light = case
    w, h = size
    rec = ws.receivers_from_camera(scene, cam, w, h)
    ref = raycast(scene, rec, light, samples=1).visibility
    for mode in ("split", "zfail", "oracle"):
        img = render(scene, cam, light, width=w, height=h, mode=mode, receivers=rec)
        bad = np.flatnonzero(img.result.visibility != ref)
        assert len(bad) == 0, f"{mode}: {len(bad)} of {len(ref)} receivers differ, e.g. pixels {rec.pixel[bad[:5]]}"
    img = render(scene, cam, light, width=w, height=h, mode="zpass", receivers=rec)
    count, tie = _crossings(scene, _near_points(cam, w, h, rec, img.near), light)
    ok = ((count == 0) & ~tie)[rec.pixel]
    note(f"zpass checked at {np.count_nonzero(ok)} of {len(ok)} receivers")
    bad = np.flatnonzero(ok & (img.result.visibility != ref))
    assert len(bad) == 0, f"zpass: {len(bad)} receivers differ whose near-plane point is lit"


@given(case=cases(), size=SIZES)
def test_volumes_are_watertight_with_no_depth_test(case, size):
    """With no depth test each pixel sums every fragment from the near plane to infinity: minus the
    winding number of its near-plane point, 0 outside every volume."""
    scene, cam, light = case
    w, h = size
    rec = ws.receivers_from_camera(scene, cam, w, h)
    img = render(scene, cam, light, width=w, height=h, mode="zfail", receivers=rec, depth_test=False)
    count, tie = _crossings(scene, _near_points(cam, w, h, rec, img.near), light)
    stencil = img.stencil.reshape(-1)
    note(f"{np.count_nonzero(count)} pixels start inside a volume, {np.count_nonzero(tie)} ties skipped")
    bad = np.flatnonzero(~tie & (stencil != -count))
    assert len(bad) == 0, f"{len(bad)} pixels sum to other than minus their winding number, e.g. {bad[:5]}"
