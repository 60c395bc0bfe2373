"""Occluder gradients of soft visibility (grad.py) against closed forms and against central finite
differences of the exact unoccluded area (convex clipping in the light's plane, independent of the
code under test)."""

import numpy as np
import pytest

import warpshadow as ws
from warpshadow.raycast import raycast
from helpers import icosphere, merge, quad

H_LIGHT = 2.0
RECT = ws.RectLight(center=(0.0, 0.0, H_LIGHT), normal=(0, 0, -1), u_axis=(1, 0, 0), width=1.0, height=0.8)
DISK = ws.DiskLight(center=(0.0, 0.0, H_LIGHT), normal=(0, 0, -1), radius=0.5)
DISK_SIDES = 2048  # the exact reference clips to a polygon this fine (area error ~ 4e-7)


# --- the exact reference: lit area by convex clipping in the light's plane ---------------------

def _hull(pts):
    """Counter-clockwise convex hull (Andrew's monotone chain) of (k, 2) points."""
    pts = sorted(map(tuple, pts))

    def half(seq):
        out = []
        for q in seq:
            while len(out) >= 2 and (out[-1][0] - out[-2][0]) * (q[1] - out[-2][1]) - \
                    (out[-1][1] - out[-2][1]) * (q[0] - out[-2][0]) <= 0:
                out.pop()
            out.append(q)
        return out

    lower, upper = half(pts), half(reversed(pts))
    return np.array(lower[:-1] + upper[:-1])


def _clip(poly, clipper):
    """Sutherland-Hodgman, vectorised over the subject: convex ``poly`` inside counter-clockwise
    convex ``clipper``."""
    out = np.asarray(poly, np.float64)
    for k in range(len(clipper)):
        if not len(out):
            break
        a, b = clipper[k], clipper[(k + 1) % len(clipper)]
        nxt = np.roll(out, -1, axis=0)
        sc = (b[0] - a[0]) * (out[:, 1] - a[1]) - (b[1] - a[1]) * (out[:, 0] - a[0])
        sn = np.roll(sc, -1)
        cross = (sc >= 0) != (sn >= 0)
        t = np.where(cross, sc / np.where(cross, sc - sn, 1.0), 0.0)
        cand = np.stack([out, out + (nxt - out) * t[:, None]], 1).reshape(-1, 2)
        keep = np.stack([sc >= 0, cross], 1).reshape(-1)
        out = cand[keep]
    return out


def _area(poly):
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _light_polygon(light):
    if isinstance(light, ws.RectLight):
        return np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * [light.width / 2, light.height / 2]
    ang = 2 * np.pi * np.arange(DISK_SIDES) / DISK_SIDES
    return light.radius * np.stack([np.cos(ang), np.sin(ang)], 1)


def _shadow_polygon(p, verts):
    """Projection from ``p`` onto the light's plane z = H_LIGHT (light-centred xy) of a convex
    occluder given by its vertices, all strictly between p and the plane: their hull."""
    k = (H_LIGHT - p[2]) / (verts[:, 2] - p[2])
    return _hull(p[:2] + (verts[:, :2] - p[:2]) * k[:, None])


def exact_visibility(p, occluders, light):
    """Unoccluded fraction of ``light`` from ``p`` with one or two convex occluders (vertex arrays),
    by inclusion-exclusion over convex clips."""
    lp = _light_polygon(light)
    shadows = [_clip(lp, _shadow_polygon(p, v)) for v in occluders]
    blocked = sum(_area(s) for s in shadows)
    if len(shadows) == 2 and len(shadows[0]) and len(shadows[1]):
        blocked -= _area(_clip(shadows[0], shadows[1]))
    assert len(shadows) <= 2
    return 1.0 - blocked / _area(lp)


def fd_gradient(points, groups, receivers, weights, light, h=1e-6):
    """Central differences of ``sum_i w_i V_i`` in every coordinate of every point; ``groups`` lists
    the point indices of each convex occluder."""
    base = points.astype(np.float64)
    rec = receivers.astype(np.float64)

    def f(x):
        return sum(w * exact_visibility(p, [x[g] for g in groups], light) for p, w in zip(rec, weights) if w)

    out = np.zeros_like(base)
    for i in range(len(base)):
        for c in range(3):
            xp, xm = base.copy(), base.copy()
            xp[i, c] += h
            xm[i, c] -= h
            out[i, c] = (f(xp) - f(xm)) / (2 * h)
    return out


def _penumbra_grid(lo, hi, n):
    xs = np.linspace(lo, hi, n)
    return np.stack(np.meshgrid(xs, xs * 0.9 + 0.013), -1).reshape(-1, 2)


def _receivers(xy, z=0.0):
    return ws.Receivers.from_points(np.column_stack([xy, np.full(len(xy), z)]).astype(np.float32))


# --- closed form: a square occluder parallel to a square light ----------------------------------

SQ_LIGHT = ws.RectLight(center=(0.0, 0.0, H_LIGHT), normal=(0, 0, -1), u_axis=(1, 0, 0), width=1.0, height=1.0)


def _square_closed_form(p, c, s, z_occ):
    """V and dV/d(translation x), dV/d(scale) of the overlap of the projected square with the light."""
    k = (H_LIGHT - p[2]) / (z_occ - p[2])
    centre, size = p[:2] + (c[:2] - p[:2]) * k, s * k
    ov, d_shift, d_size = [], [], []
    for a in range(2):
        lo, hi = max(-0.5, centre[a] - size / 2), min(0.5, centre[a] + size / 2)
        inside_hi, inside_lo = float(centre[a] + size / 2 < 0.5), float(centre[a] - size / 2 > -0.5)
        o = max(0.0, hi - lo)
        ov.append(o)
        d_shift.append((inside_hi - inside_lo) * k if o > 0 else 0.0)
        d_size.append((inside_hi + inside_lo) * k / 2 if o > 0 else 0.0)
    v = 1.0 - ov[0] * ov[1]
    return v, -d_shift[0] * ov[1], -(d_size[0] * ov[1] + ov[0] * d_size[1])


def test_square_over_square_light_matches_the_closed_form():
    """Translation and scale derivatives of V for penumbra receivers, within 3% (each receiver alone)."""
    c, s, z_occ = np.array([0.11, 0.07, 1.0]), 0.6, 1.0
    corners = c + s * np.array([[-0.5, -0.5, 0], [0.5, -0.5, 0], [0.5, 0.5, 0], [-0.5, 0.5, 0]])
    scene = ws.Scene.from_arrays(*quad(corners))
    pts = scene.points.astype(np.float64)
    rec = _receivers(np.array([[0.71, 0.63], [0.66, 0.12], [-0.43, 0.31], [0.02, -0.61], [0.93, 0.02]]))
    checked = 0
    for i, p in enumerate(rec.positions.astype(np.float64)):
        v, dx, ds = _square_closed_form(p, c, s, z_occ)
        assert 0.0 < v < 1.0  # penumbra
        w = np.zeros(len(rec))
        w[i] = 1.0
        g = ws.visibility_vjp(scene, rec, SQ_LIGHT, w, samples=64, seed=3, method=None)
        assert g.points[:, 0].sum() == pytest.approx(dx, rel=0.03, abs=1e-6)
        assert (g.points * (pts - c)).sum() / s == pytest.approx(ds, rel=0.03, abs=1e-6)
        checked += dx != 0.0
    assert checked >= 4


# --- finite differences of the exact area ---------------------------------------------------------

def _tilted_triangle():
    return np.array([[-0.35, -0.2, 0.9], [0.4, -0.1, 1.2], [0.05, 0.45, 1.05]], np.float32), np.array([[0, 1, 2]])


@pytest.mark.parametrize("light", [RECT, DISK], ids=["rect", "disk"])
def test_triangle_matches_finite_differences(light, rng):
    pts, idx = _tilted_triangle()
    scene = ws.Scene.from_arrays(pts, idx)
    rec = _receivers(_penumbra_grid(-1.6, 1.6, 6))
    w = rng.uniform(0.5, 1.5, len(rec))
    vis = np.array([exact_visibility(p, [pts.astype(np.float64)], light) for p in rec.positions.astype(np.float64)])
    assert np.count_nonzero((vis > 0) & (vis < 1)) >= 10
    g = ws.visibility_vjp(scene, rec, light, w, samples=64, method=None)
    fd = fd_gradient(scene.points, [np.arange(3)], rec.positions, w, light)
    # convex: no stratum sees the boundary end, so only rounding and the reference's polygon disk
    # remain (measured: 7e-10 rect, 1.6e-6 disk)
    assert np.abs(g.points - fd).max() <= 2e-5 * np.abs(fd).max()


def test_closed_mesh_matches_finite_differences_and_inner_vertices_get_zero(rng):
    pts, idx = icosphere(1, radius=0.3, center=(0.1, -0.05, 1.0))
    scene = ws.Scene.from_arrays(pts, idx)
    rec = _receivers(_penumbra_grid(-1.3, 1.3, 5))
    w = rng.uniform(0.5, 1.5, len(rec))
    g = ws.visibility_vjp(scene, rec, RECT, w, samples=64, method=None)
    fd = fd_gradient(scene.points, [np.arange(len(pts))], rec.positions, w, RECT)
    assert np.abs(g.points - fd).max() <= 2e-5 * np.abs(fd).max()
    # the top and bottom of the sphere are silhouettes from no receiver: exactly zero
    inner = np.abs(pts[:, 2] - 1.0) > 0.27
    assert inner.any() and np.all(g.points[inner] == 0.0)
    assert np.count_nonzero(np.abs(g.points).sum(1)) > len(pts) // 3


def test_edges_hidden_by_another_occluder_match_finite_differences(rng):
    """A triangle between a sphere and the light hides part of the sphere's silhouette: only the
    visible parts of each outline count (inclusion-exclusion gives the exact union)."""
    sph = icosphere(1, radius=0.3, center=(0.1, -0.05, 0.8))
    tri = (np.array([[-0.3, -0.3, 1.3], [0.45, -0.2, 1.35], [0.0, 0.35, 1.3]], np.float32), np.array([[0, 1, 2]]))
    pts, idx = merge(sph, tri)
    scene = ws.Scene.from_arrays(pts, idx)
    n_s = len(sph[0])
    rec = _receivers(_penumbra_grid(-1.2, 1.2, 4))
    w = rng.uniform(0.5, 1.5, len(rec))
    g = ws.visibility_vjp(scene, rec, RECT, w, samples=64, method=None, edge_samples=64)
    fd = fd_gradient(scene.points, [np.arange(n_s), np.arange(n_s, n_s + 3)], rec.positions, w, RECT)
    # strata where an outline passes under the other occluder are the only error, falling with
    # edge_samples (measured 3.5%, 2.1%, 0.44%, 0.13% of the norm at 4, 16, 64, 256): 1% at 64
    assert np.linalg.norm(g.points - fd) <= 0.01 * np.linalg.norm(fd)
    assert np.abs(g.points[n_s:]).max() > 0 and np.abs(g.points[:n_s]).max() > 0


def test_receiver_and_light_translation_gradients_match_finite_differences(rng):
    pts, idx = _tilted_triangle()
    scene = ws.Scene.from_arrays(pts, idx)
    rec = _receivers(_penumbra_grid(-1.5, 1.5, 4))
    w = rng.uniform(0.5, 1.5, len(rec))
    g = ws.visibility_vjp(scene, rec, RECT, w, samples=64, method=None)
    occ = [pts.astype(np.float64)]
    h = 1e-6
    for i, p in enumerate(rec.positions.astype(np.float64)):
        for c in range(3):
            e = np.eye(3)[c] * h
            fd = w[i] * (exact_visibility(p + e, occ, RECT) - exact_visibility(p - e, occ, RECT)) / (2 * h)
            assert g.receivers[i, c] == pytest.approx(fd, abs=2e-3 * np.abs(g.receivers).max())
    # the light moved by d sees what it sees with the occluder and the receivers moved by -d
    for c in range(3):
        e = np.eye(3)[c] * h
        fd = sum(wi * (exact_visibility(p - e, [occ[0] - e], RECT) - exact_visibility(p + e, [occ[0] + e], RECT))
                 for p, wi in zip(rec.positions.astype(np.float64), w)) / (2 * h)
        assert g.light_center[c] == pytest.approx(fd, abs=2e-3 * np.abs(g.light_center).max())


def test_fully_lit_and_umbra_receivers_contribute_zero():
    plate = quad([(-2.0, -2.0, 1.0), (2.0, -2.0, 1.0), (2.0, 2.0, 1.0), (-2.0, 2.0, 1.0)])  # umbra under it
    far = quad([(5.0, 5.0, 1.0), (5.5, 5.0, 1.0), (5.5, 5.5, 1.0), (5.0, 5.5, 1.0)])  # shadows nothing here
    scene = ws.Scene.from_arrays(*merge(plate, far))
    rec = _receivers(np.array([[0.0, 0.0], [0.3, -0.2], [-0.6, 0.4]]))
    assert np.all(raycast(scene, rec, RECT, samples=64).visibility == 0.0)
    g = ws.visibility_vjp(scene, rec, RECT, np.ones(len(rec)), method="raycast")
    assert np.all(g.points == 0.0) and np.all(g.receivers == 0.0) and np.all(g.visibility == 0.0)
    lit = ws.Scene.from_arrays(*far)
    g = ws.visibility_vjp(lit, rec, DISK, np.ones(len(rec)), method="raycast")
    assert np.all(g.points == 0.0) and np.all(g.visibility == 1.0)
    assert g.counters["grad/silhouette edges"] == 0


def test_returns_the_methods_visibility_and_ignores_threads():
    pts, idx = icosphere(1, radius=0.3, center=(0.1, -0.05, 1.0))
    scene = ws.Scene.from_arrays(pts, idx)
    rec = _receivers(_penumbra_grid(-1.3, 1.3, 4))
    w = np.linspace(-1, 2, len(rec))
    g1 = ws.visibility_vjp(scene, rec, DISK, w, samples=64, seed=5, method="ssv", threads=1)
    g2 = ws.visibility_vjp(scene, rec, DISK, w, samples=64, seed=5, method="raycast", threads=2)
    assert np.array_equal(g1.visibility, raycast(scene, rec, DISK, samples=64, seed=5).visibility)
    assert np.array_equal(g1.visibility, g2.visibility)
    assert np.array_equal(g1.points, g2.points) and np.array_equal(g1.receivers, g2.receivers)


def test_welded_copies_share_the_gradient():
    """An unwelded mesh (each triangle its own vertices) gets, summed over each position's copies,
    the gradient of the welded one."""
    pts, idx = icosphere(1, radius=0.3, center=(0.1, -0.05, 1.0))
    soup = pts[idx.ravel()]
    rec = _receivers(_penumbra_grid(-1.3, 1.3, 4))
    w = np.ones(len(rec))
    g = ws.visibility_vjp(ws.Scene.from_arrays(pts, idx), rec, RECT, w, method=None)
    gs = ws.visibility_vjp(ws.Scene.from_arrays(soup, np.arange(len(soup)).reshape(-1, 3)), rec, RECT, w, method=None)
    summed = np.zeros_like(g.points)
    np.add.at(summed, idx.ravel(), gs.points)
    assert np.allclose(summed, g.points, rtol=1e-9, atol=1e-12 * np.abs(g.points).max())


def test_bad_input_is_refused():
    pts, idx = _tilted_triangle()
    scene = ws.Scene.from_arrays(pts, idx)
    rec = _receivers(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="rect or disk"):
        ws.visibility_vjp(scene, rec, ws.PointLight(position=(0, 0, 2)), np.ones(2))
    with pytest.raises(ValueError, match="grad_visibility"):
        ws.visibility_vjp(scene, rec, RECT, np.ones(3))
    with pytest.raises(ValueError, match="edge_samples"):
        ws.visibility_vjp(scene, rec, RECT, np.ones(2), edge_samples=0)
    with pytest.raises(ValueError, match="opaque"):
        ws.visibility_vjp(ws.Scene.from_arrays(pts, idx, opacity=[0.5]), rec, RECT, np.ones(2))


# --- DirectLighting(geometry_grad=True) on the tape ------------------------------------------------

_GL_X, _GL_W = np.polynomial.legendre.leggauss(12)


def _integrate_convex(poly, fn):
    """∫ fn over a convex polygon: a fan of triangles, each by a collapsed 12 x 12 Gauss rule."""
    u = 0.5 * (_GL_X + 1.0)
    wu = 0.5 * _GL_W
    s, t = np.meshgrid(u, u, indexing="ij")
    ws_, wt_ = np.meshgrid(wu, wu, indexing="ij")
    total = 0.0
    for k in range(1, len(poly) - 1):
        a, b, c = poly[0], poly[k], poly[k + 1]
        jac = abs((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
        # Duffy: (s, t) in the square -> a + s (b - a) + s t (c - b), Jacobian s * jac
        x = a + s[..., None] * (b - a) + (s * t)[..., None] * (c - b)
        total += float(np.sum(ws_ * wt_ * s * jac * fn(x)))
    return total


def exact_irradiance_sum(p_all, occ, light_xy, weights):
    """``sum_i w_i ∫_U G_i dA`` for upward receivers under the z = H_LIGHT rect light (centred at
    ``light_xy``) with one convex occluder: the light's integral less the shadow's."""
    lp = _light_polygon(RECT) + light_xy
    total = 0.0
    for p, w in zip(p_all, weights):

        def g(x):
            d = np.concatenate([x - p[:2], np.full(x.shape[:-1] + (1,), H_LIGHT - p[2])], -1)
            r2 = (d * d).sum(-1)
            return (d[..., 2] / np.sqrt(r2)) ** 2 / r2  # cos at the receiver = cos at the light here

        shadow = _clip(lp, _shadow_polygon(p, occ))
        total += w * (_integrate_convex(lp, g) - (_integrate_convex(shadow, g) if len(shadow) >= 3 else 0.0))
    return total


def test_direct_lighting_records_the_occluder_and_light_gradients_on_the_tape():
    wp = pytest.importorskip("warp")
    from warpshadow.shading import DirectLighting

    pts, idx = _tilted_triangle()
    scene = ws.Scene.from_arrays(pts, idx)
    light = ws.RectLight(center=RECT.center, normal=RECT.normal, u_axis=RECT.u_axis, width=RECT.width,
                         height=RECT.height, intensity=2.0, color=(1.0, 0.5, 0.25))
    xy = _penumbra_grid(-1.4, 1.4, 4)
    rec = ws.Receivers.from_points(np.column_stack([xy, np.zeros(len(xy))]), np.tile([0.0, 0.0, 1.0], (len(xy), 1)))
    res = raycast(scene, rec, light, samples=4096, seed=2)
    shade = DirectLighting(rec, light, res, seed=2, requires_grad=True, scene=scene, geometry_grad=True)
    tape = wp.Tape()
    with tape:
        shade.evaluate()
    tape.backward(grads={shade.irradiance: wp.ones(len(rec), dtype=wp.vec3)})
    scale = light.intensity * sum(light.color)  # d(sum of irradiance channels)/d(∫ V G)
    w = np.full(len(rec), scale)
    p_all = rec.positions.astype(np.float64)
    occ = pts.astype(np.float64)
    h = 1e-6
    fd = np.zeros_like(occ)
    for i in range(3):
        for c in range(3):
            e = np.zeros_like(occ)
            e[i, c] = h
            fd[i, c] = (exact_irradiance_sum(p_all, occ + e, [0, 0], w)
                        - exact_irradiance_sum(p_all, occ - e, [0, 0], w)) / (2 * h)
    got = shade.points.grad.numpy()
    # the geometry term, taken at each stratum's midpoint, is the only error (measured 1.4e-4)
    assert np.abs(got - fd).max() <= 1e-3 * np.abs(fd).max()
    # the light's centre: the samples' smooth term plus the shadows' motion; the first is a
    # 4096-sample estimate (measured 0.3% off here, 2.5% with 1024 samples)
    fd_light = np.array([(exact_irradiance_sum(p_all, occ, np.eye(3)[c, :2] * h, w)
                          - exact_irradiance_sum(p_all, occ, -np.eye(3)[c, :2] * h, w)) / (2 * h) for c in range(2)])
    assert np.abs(shade.position.grad.numpy()[0, :2] - fd_light).max() <= 0.01 * np.abs(fd_light).max()


def test_shadow_design_example_recovers_the_occluder_and_the_light(repo_root):
    """examples/shadow_design.py: gradient descent through the shadows' boundary term makes the loss
    fall 10x and ends within 1% of the true position (of its distance from the origin), for an
    occluder and for a light."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("shadow_design", repo_root / "examples" / "shadow_design.py")
    design = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(design)
    for target in ("occluder", "light"):
        out = design.run(target, quiet=True)
        assert out["losses"][-1] <= 0.1 * out["losses"][0]
        assert np.linalg.norm(out["found"] - out["truth"]) <= 0.01 * np.linalg.norm(out["truth"])
        assert np.linalg.norm(out["start"] - out["truth"]) >= 0.2  # it had somewhere to go


def test_direct_lighting_geometry_grad_refuses_what_it_cannot_do():
    from warpshadow.shading import DirectLighting

    pts, idx = _tilted_triangle()
    scene = ws.Scene.from_arrays(pts, idx)
    rec = _receivers(np.zeros((2, 2)))
    res = raycast(scene, rec, RECT, samples=16)
    with pytest.raises(ValueError, match="scene"):
        DirectLighting(rec, RECT, res, requires_grad=True, geometry_grad=True)
    with pytest.raises(ValueError, match="requires_grad"):
        DirectLighting(rec, RECT, res, scene=scene, geometry_grad=True)
    sphere = ws.SphereLight(center=(0, 0, 2), radius=0.3)
    with pytest.raises(ValueError, match="rect or disk"):
        DirectLighting(rec, sphere, raycast(scene, rec, sphere, samples=16), requires_grad=True, scene=scene,
                       geometry_grad=True)
    shade = DirectLighting(rec, RECT, res, requires_grad=True, scene=scene, geometry_grad=True)
    with pytest.raises(ValueError, match="wp.Tape"):
        shade.evaluate()  # no tape to record the visibility's backward on


def _l_prism(scale=0.45, width=0.5):
    """A closed, non-convex mesh: an L profile (x, z) extruded along y, tilted. Returns the points,
    the triangles and the vertex indices of its two convex halves (whose union it is)."""
    prof = np.array([(0, 0), (2, 0), (2, 1), (1, 1), (1, 2), (0, 2)], float) * scale
    pts = np.array([(x, y, z) for y in (0.0, width) for x, z in prof])  # 0-5 at y = 0, 6-11 at y = w
    cap = [(0, 1, 2), (0, 2, 3), (0, 3, 4), (0, 4, 5)]
    tris = cap + [(a + 6, c + 6, b + 6) for a, b, c in cap]
    for k in range(6):
        a, b = k, (k + 1) % 6
        tris += [(a, b + 6, b), (a, a + 6, b + 6)]
    ang = 0.35
    rot = np.array([[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]])
    tilt = np.array([[1, 0, 0], [0, np.cos(0.3), -np.sin(0.3)], [0, np.sin(0.3), np.cos(0.3)]])
    pts = (pts - [0.45, 0.25, 0.45]) @ (tilt @ rot).T + [0.05, 0.02, 1.05]
    halves = [np.array([0, 1, 2, 3, 6, 7, 8, 9]), np.array([0, 3, 4, 5, 6, 9, 10, 11])]
    return pts.astype(np.float32), np.array(tris, np.int32), halves


def test_non_convex_closed_mesh_matches_finite_differences(rng):
    """An L-shaped closed mesh hides parts of its own silhouette from some receivers; its shadow is
    the union of its two convex halves' (inclusion-exclusion)."""
    pts, idx, halves = _l_prism()
    scene = ws.Scene.from_arrays(pts, idx)
    rec = _receivers(_penumbra_grid(-1.3, 1.3, 4))
    w = rng.uniform(0.5, 1.5, len(rec))
    g = ws.visibility_vjp(scene, rec, RECT, w, method=None, edge_samples=64)
    fd = fd_gradient(scene.points, halves, rec.positions, w, RECT)
    # measured 2.1%, 0.36%, 0.083% of the norm at edge_samples 16, 64, 256
    assert np.linalg.norm(g.points - fd) <= 0.01 * np.linalg.norm(fd)
    # the reference's union is the mesh's shadow: it matches 4096 shadow rays (measured 1.2e-3): the visibility the boundary term differentiates is raycast's
    res = raycast(scene, rec, RECT, samples=4096, seed=1)
    exact = np.array([exact_visibility(p, [pts[h].astype(np.float64) for h in halves], RECT)
                      for p in rec.positions.astype(np.float64)])
    assert np.abs(res.visibility - exact).max() < 0.01
