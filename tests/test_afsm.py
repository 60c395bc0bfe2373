"""AFSM: bit-exact agreement with ``raycast`` and the oracle, the hierarchy's counters, config, CLI.

Every comparison is ``np.array_equal`` of visibility against ``raycast`` and, on small cases, the
brute-force ``raycast_oracle``. AFSM evaluates the shared predicate of ``geom.py`` on the same
caster table, so its culling may only skip casters the predicate would reject: no mismatch is
allowed anywhere, ties included (a tie is decided by the same arithmetic on the same operands).
Cases are still built with non-symmetric lights and receivers so that exact ties are rare, except
where a test constructs one on purpose (receivers on a caster's plane, at the light, edge-on and
zero-area triangles) and says so.
"""

import dataclasses

import numpy as np
import pytest

import warpshadow as ws
from helpers import icosphere, merge, quad, random_soup
from warpshadow.afsm import AfsmConfig, afsm
from warpshadow.raycast import raycast, raycast_oracle

HARD_LIGHTS = {
    "point": ws.PointLight(position=(0.31, 2.7, -0.13)),
    # the cone limits emission, not visibility: receivers outside it are shadowed as for a point light
    "spot": ws.SpotLight(position=(-0.4, 2.2, 0.3), direction=(0.15, -1.0, 0.05), cone_angle_deg=30.0),
    "directional": ws.DirectionalLight(direction=(0.23, -1.0, 0.41)),
}

COUNTERS = (
    "afsm/nodes visited",
    "afsm/culled by bounds",
    "afsm/culled by depth",
    "afsm/culled by edge",
    "afsm/culled fully shadowed",
    "afsm/points tested",
    "afsm/fully shadowed nodes",
    "afsm/near-light triangles",
)


# --- helpers ---------------------------------------------------------------------------------------


def _assert_same(res, ref, rec, name):
    """Exact equality of visibility, with the first mismatches printed when it fails."""
    assert res.visibility.shape == ref.visibility.shape == (len(rec),)
    if np.array_equal(res.visibility, ref.visibility):
        return
    bad = np.flatnonzero(res.visibility != ref.visibility)
    rows = "\n".join(f"  receiver {i} at {rec.positions[i].tolist()}: afsm {res.visibility[i]!r}, "
                     f"{name} {ref.visibility[i]!r}" for i in bad[:10])
    pytest.fail(f"afsm differs from {name} at {len(bad)} of {len(rec)} receivers:\n{rows}")


def check(scene, rec, light, *, oracle=True, **kw):
    """AFSM's result, asserted equal to raycast's (and the oracle's); returns (afsm, raycast)."""
    res = afsm(scene, rec, light, **kw)
    assert res.method == "afsm"
    assert res.blocked_bits is None
    assert res.visibility.dtype == np.float32
    ref = raycast(scene, rec, light)
    _assert_same(res, ref, rec, "raycast")
    if oracle:
        _assert_same(res, raycast_oracle(scene, rec, light), rec, "raycast_oracle")
    return res, ref


def _ground_grid(n, half, y=0.0, height=None):
    """An ``n x n``-quad grid over ``[-half, half]^2`` at height ``y`` (or ``height(x, z)``)."""
    g = np.linspace(-half, half, n + 1)
    x, z = np.meshgrid(g, g, indexing="ij")
    h = np.full_like(x, y) if height is None else height(x, z)
    pts = np.stack([x, h, z], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    a = (i * (n + 1) + j).reshape(-1)
    b, c, d = a + 1, a + n + 2, a + n + 1
    idx = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return pts.astype(np.float32), idx.astype(np.int32)


def _rect(x0, x1, z0, z1, y, n=1):
    """An axis-aligned rectangle at height ``y`` as an ``n x n``-quad grid (shared interior edges)."""
    gx, gz = np.linspace(x0, x1, n + 1), np.linspace(z0, z1, n + 1)
    x, z = np.meshgrid(gx, gz, indexing="ij")
    pts = np.stack([x, np.full_like(x, y), z], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    a = (i * (n + 1) + j).reshape(-1)
    b, c, d = a + 1, a + n + 2, a + n + 1
    return pts.astype(np.float32), np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.int32)


def _scatter(rng, n, lo, hi, size):
    """``n`` small random triangles (corners within ``size``) centred uniformly in the box ``[lo, hi]``."""
    centers = rng.uniform(lo, hi, (n, 1, 3))
    pts = (centers + rng.uniform(-size, size, (n, 3, 3))).reshape(-1, 3)
    return pts.astype(np.float32), np.arange(3 * n, dtype=np.int32).reshape(-1, 3)


def _towards_light(light, p):
    """(N, 3) float64 unit vectors from points ``p`` towards ``light``."""
    if isinstance(light, ws.DirectionalLight):
        return np.broadcast_to(-np.asarray(light.direction), p.shape)
    d = np.asarray(light.position) - p
    return d / np.linalg.norm(d, axis=1, keepdims=True)


# --- random soups and camera receivers -------------------------------------------------------------

SOUP_LIGHTS = {**HARD_LIGHTS, "point inside": ws.PointLight(position=(0.11, 0.07, -0.13))}


@pytest.mark.parametrize("light_name", list(SOUP_LIGHTS))
@pytest.mark.parametrize("translucent", [False, True])
def test_random_soups_equal_raycast_and_oracle(rng, light_name, translucent):
    pts, idx = random_soup(rng, 200)
    opacity = rng.choice([0.0, 0.3, 0.75, 1.0], size=len(idx)).astype(np.float32) if translucent else None
    scene = ws.Scene.from_arrays(pts, idx, opacity=opacity)
    rec = ws.Receivers.from_points(rng.uniform(-1.6, 1.6, (1500, 3)))
    res, _ = check(scene, rec, SOUP_LIGHTS[light_name])
    vis = res.visibility
    assert 0.05 < vis.mean() < 0.95  # the case is not trivial
    if translucent:  # partial transmittance occurs
        assert np.count_nonzero((vis > 0.0) & (vis < 1.0)) > 50


@pytest.mark.parametrize("light_name", list(HARD_LIGHTS))
def test_camera_receivers_over_a_ground_equal_oracle(rng, light_name):
    ground = quad([(-3, 0, -3), (-3, 0, 3), (3, 0, 3), (3, 0, -3)])
    pts, idx = random_soup(rng, 150, spread=1.0, size=0.25)
    pts[:, 1] += 1.2
    scene = ws.Scene.from_arrays(*merge(ground, (pts, idx)))
    cam = ws.Camera(position=(0.3, 5.0, 4.0), target=(0, 0, 0), fov_y_deg=50.0)
    rec = ws.receivers_from_camera(scene, cam, 96, 72)
    res, _ = check(scene, rec, HARD_LIGHTS[light_name])
    assert 0.05 < res.visibility.mean() < 0.95


# --- the sample USD scenes from their cameras ------------------------------------------------------

def _usd_light(scene, name, which):
    if name == "cornell":  # a point light just below the rect light's centre
        c = np.asarray(scene.lights["/World/CeilingLight"].center)
        return ws.PointLight(position=c - np.array([0.0, 0.3, 0.0]))
    if name == "city":
        return ws.PointLight(position=scene.lights["/World/SkyDisk"].center)
    return scene.lights[which]


@pytest.mark.parametrize("name, which", [("cornell", None), ("city", None), ("tree", "/World/Sun"),
                                         ("tree", "/World/Lamp")])
def test_usd_scenes_from_their_cameras_equal_raycast(sample_scene, name, which):
    scene = sample_scene(name)
    light = _usd_light(scene, name, which)
    rec = ws.receivers_from_camera(scene, scene.cameras["/World/Camera"], 96, 72)
    res, _ = check(scene, rec, light, oracle=False)
    vis = res.visibility
    assert np.count_nonzero(vis == 0.0) > 20 and np.count_nonzero(vis == 1.0) > 20


# --- a point light with casters all around it -------------------------------------------------------


@pytest.mark.parametrize("light_name", ["point", "spot"])
def test_point_light_surrounded_by_casters(rng, light_name):
    """A holed icosphere shell around an off-centre light, inner and outer casters, and receivers on
    all six faces of a cube around it and inside the shell: every direction from the light matters."""
    c = np.array([0.137, -0.071, 0.093])
    light = (ws.PointLight(position=c) if light_name == "point"
             else ws.SpotLight(position=c, direction=(0.2, -1.0, 0.1), cone_angle_deg=35.0))
    shell_pts, shell_idx = icosphere(2, radius=1.0)
    shell = (shell_pts, shell_idx[rng.uniform(size=len(shell_idx)) > 0.25])  # holes
    dirs = rng.normal(size=(40, 3))
    inner_pts, inner_idx = random_soup(rng, 40, spread=0.08, size=0.08)
    inner_pts += np.repeat(c + 0.45 * dirs / np.linalg.norm(dirs, axis=1, keepdims=True), 3, axis=0)
    outer_pts, outer_idx = random_soup(rng, 60, spread=1.8, size=0.2)
    scene = ws.Scene.from_arrays(*merge(shell, (inner_pts, inner_idx), (outer_pts, outer_idx)))
    faces, labels = [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            uv = rng.uniform(-2.3, 2.3, (500, 2))
            p = np.insert(uv, axis, sign * 2.3 + rng.uniform(-0.05, 0.05, 500), axis=1)
            faces.append(p)
            labels += [(axis, sign)] * 500
    inside = rng.normal(size=(300, 3))
    inside *= (rng.uniform(0.1, 0.85, 300) / np.linalg.norm(inside, axis=1))[:, None]
    rec = ws.Receivers.from_points(np.concatenate([*faces, inside]))
    res, _ = check(scene, rec, light)
    vis = res.visibility
    for f in range(6):  # each cube face sees the light through the holes, and is shadowed elsewhere
        part = vis[500 * f:500 * (f + 1)]
        assert 0.03 < part.mean() < 0.97, f"cube face {labels[500 * f]}: mean visibility {part.mean()}"
    assert 0.3 < vis[3000:].mean() < 1.0


# --- grazing light ---------------------------------------------------------------------------------

GRAZING = {
    "directional 1.7 deg": ws.DirectionalLight(direction=(1.0, -0.03, 0.37)),
    "directional 0.2 deg": ws.DirectionalLight(direction=(-0.61, -0.0035, 1.0)),
    "point at the edge, just above": ws.PointLight(position=(-2.6, 0.06, 0.31)),
    "point over a crest, just above": ws.PointLight(position=(0.21, 0.05, 0.31)),
}


@pytest.mark.parametrize("light_name", list(GRAZING))
def test_grazing_light_over_a_bumpy_ground(light_name):
    def height(x, z):
        return 0.03 * np.sin(3.1 * x + 0.3) * np.cos(2.7 * z - 0.2) + 0.01 * np.sin(7.3 * x - 5.1 * z)

    scene = ws.Scene.from_arrays(*_ground_grid(32, 2.0, height=height))
    cam = ws.Camera(position=(0.13, 4.0, 0.07), target=(0, 0, 0), up=(0, 0, -1), fov_y_deg=50.0)
    rec = ws.receivers_from_camera(scene, cam, 96, 96)
    res, _ = check(scene, rec, GRAZING[light_name])
    assert 0.01 < res.visibility.mean() < 0.99


# --- receivers across shadow boundaries ------------------------------------------------------------

#: Relative offsets across a boundary, inside (negative) and outside (positive).
JITTER = np.array([-1e-4, -3e-5, -1e-5, -3e-6, -1e-6, 1e-6, 3e-6, 1e-5, 3e-5, 1e-4])
SQUARE = (-0.43, 0.61, -0.37, 0.52, 1.0)  # x0, x1, z0, z1, height


#: Steps of one float32 ulp across a boundary, where only the predicate's rounding decides.
ULPS = np.arange(-6, 7)


def _ulp_steps(g, axis):
    """Copies of points ``g`` (N, 3) rounded to float32, coordinate ``axis`` moved by each of ``ULPS``."""
    g = g.astype(np.float32)
    out = []
    for k in ULPS:
        q = g.copy()
        for _ in range(abs(k)):
            q[:, axis] = np.nextafter(q[:, axis], np.float32(np.sign(k) * np.inf))
        out.append(q)
    return out


def _ground_shadow(light, q):
    """Where the shadow of points ``q`` (N, 3) falls on the plane y = 0, float64."""
    q = np.asarray(q, np.float64)
    if isinstance(light, ws.DirectionalLight):
        t = np.asarray(light.direction)
        return q + np.outer(q[:, 1] / -t[1], t)
    l = np.asarray(light.position)
    return l + (q - l) * (l[1] / (l[1] - q[:, 1]))[:, None]


@pytest.mark.parametrize("light_name", list(HARD_LIGHTS))
@pytest.mark.parametrize("translucent", [False, True])
def test_receivers_jittered_across_shadow_boundaries(light_name, translucent):
    """Receivers at +-1e-4 .. +-1e-6 (relative) and at -6 .. 6 float32 ulps across the shadow of a
    square's four edges and of its diagonal (the two triangles' shared edge, which must attenuate
    exactly once). Within a few ulps the predicate's own rounding decides; AFSM's culling margins
    must leave every such receiver to the predicate."""
    light = HARD_LIGHTS[light_name]
    x0, x1, z0, z1, h = SQUARE
    square = quad([(x0, h, z0), (x0, h, z1), (x1, h, z1), (x1, h, z0)])
    ground = quad([(-6, -0.002, -6), (-6, -0.002, 6), (6, -0.002, 6), (6, -0.002, -6)])
    opacity = np.array([0.5, 0.5, 1.0, 1.0], np.float32) if translucent else None
    scene = ws.Scene.from_arrays(*merge(square, ground), opacity=opacity)
    f = np.linspace(0.05, 0.95, 15)
    size = max(x1 - x0, z1 - z0)
    points, inside, mag = [], [], []
    edges = [((x0, z0 + f * (z1 - z0)), (-1, 0)), ((x1, z0 + f * (z1 - z0)), (1, 0)),
             ((x0 + f * (x1 - x0), z0), (0, -1)), ((x0 + f * (x1 - x0), z1), (0, 1))]
    for (ex, ez), (ox, oz) in edges:
        q = np.stack(np.broadcast_arrays(ex, h, ez), 1)
        g = _ground_shadow(light, q)  # the boundary on the ground, a scaled copy of the edge
        for d in JITTER:
            points.append(g + size * d * np.array([ox, 0.0, oz]))
            inside.append(np.full(len(g), d < 0))
            mag.append(np.full(len(g), abs(d)))
        for q in _ulp_steps(g, 0 if ox else 2):
            points.append(q)
            inside.append(np.zeros(len(g), bool))  # undecided: compared with the references only
            mag.append(np.zeros(len(g)))
    n_edges = sum(len(p) for p in points)
    diag = np.stack([x0 + f * (x1 - x0), np.full_like(f, h), z0 + f * (z1 - z0)], 1)
    g = _ground_shadow(light, diag)
    across = np.array([z1 - z0, 0.0, -(x1 - x0)]) / np.hypot(x1 - x0, z1 - z0)
    for d in JITTER:
        points.append(g + size * d * across)
        inside.append(np.ones(len(g), bool))
        mag.append(np.full(len(g), abs(d)))
    for q in _ulp_steps(g, 0):
        points.append(q)
        inside.append(np.ones(len(g), bool))
        mag.append(np.zeros(len(g)))
    pos = np.concatenate(points)
    pos[:, 1] = 0.0
    inside, mag = np.concatenate(inside), np.concatenate(mag)
    rec = ws.Receivers.from_points(pos)
    res, _ = check(scene, rec, light)
    vis = res.visibility
    expect = np.where(inside, 0.5 if translucent else 0.0, 1.0)
    # at 1e-4 of the square's size the closed form is beyond float32 rounding; closer in, only the
    # references decide (the predicate's float32 rounding is part of the definition)
    far = mag >= 1e-4
    assert np.allclose(vis[far], expect[far], atol=1e-6)
    diagonal = np.arange(len(pos)) >= n_edges
    assert np.allclose(vis[diagonal], expect[diagonal], atol=1e-6)  # the shared edge: exactly once
    near = (mag > 0) & (mag < 1e-4)
    print(f"{light_name}: {np.count_nonzero(np.abs(vis - expect)[near] > 1e-6)} of {np.count_nonzero(near)} "
          f"receivers within 1e-4 of an edge's shadow fall on the other side by float32 rounding; "
          f"{np.count_nonzero(vis[mag == 0] < 1)} of {np.count_nonzero(mag == 0)} ulp-stepped ones are shadowed "
          f"(equal in afsm and raycast)")


# --- edge-on and zero-area triangles ----------------------------------------------------------------

# dyadic coordinates, so the degenerate cases below are exactly degenerate in float32
EDGE_ON_POINT = ws.PointLight(position=(0.3125, 2.6875, -0.1875))
EDGE_ON_LIGHTS = {
    "point": EDGE_ON_POINT,
    "spot": ws.SpotLight(position=EDGE_ON_POINT.position, direction=(0.1, -1.0, 0.2), cone_angle_deg=40.0),
    "directional": ws.DirectionalLight(direction=(0.375, -1.0, 0.0)),  # no z component
}


def _degenerate_casters(rng, light):
    """Edge-on triangles (the light exactly in their plane) and zero-area ones (repeated vertices,
    exactly collinear vertices, one pointing at the light), as a (points, indices) soup."""
    tris = []
    if isinstance(light, ws.DirectionalLight):  # planes z = const contain the direction exactly
        for _ in range(30):
            zc = np.float32(rng.uniform(-1.5, 1.5))
            xy = rng.uniform(-1.5, 1.5, (3, 2))
            tris.append(np.column_stack([xy, np.full(3, zc)]))
    else:  # planes x = lx and z = lz through the light
        lx, _, lz = light.position
        for k in range(30):
            a = rng.uniform(-1.5, 1.5, (3, 2))
            a[:, 0] = rng.uniform(-1.5, 2.0, 3)  # y, from the receivers to above the light
            col = np.full(3, lx if k % 2 else lz)
            tris.append(np.column_stack([col, a[:, 0], a[:, 1]]) if k % 2
                        else np.column_stack([a[:, 1], a[:, 0], col]))
    for _ in range(20):
        v, w = rng.uniform(-1.2, 1.2, (2, 3))
        tris.append(np.stack([v, v, w]))  # a repeated vertex
        tris.append(np.stack([v, v, v]))  # a point
        a = np.round(rng.uniform(-1, 1, 3) * 64) / 64
        d = np.round(rng.uniform(-1, 1, 3) * 32) / 128
        tris.append(np.stack([a, a + d, a + 2 * d]))  # exactly collinear
    if not isinstance(light, ws.DirectionalLight):
        l = np.asarray(light.position)
        for _ in range(10):
            d = np.round(rng.uniform(-1, 1, 3) * 16) / 64
            tris.append(np.stack([l + d, l + 2 * d, l + 4 * d]))  # collinear, on a line through the light
    pts = np.concatenate(tris).astype(np.float32)
    return pts, np.arange(len(pts), dtype=np.int32).reshape(-1, 3)


@pytest.mark.parametrize("light_name", list(EDGE_ON_LIGHTS))
def test_edge_on_and_zero_area_triangles(rng, light_name):
    light = EDGE_ON_LIGHTS[light_name]
    degenerate = _degenerate_casters(rng, light)
    rec_pts = rng.uniform(-1.6, 1.6, (1500, 3))
    if light_name != "directional":
        rec_pts[:200, 0] = light.position[0]  # receivers in the edge-on planes themselves
        rec_pts[200:400, 2] = light.position[2]
    rec = ws.Receivers.from_points(rec_pts)
    alone, _ = check(ws.Scene.from_arrays(*degenerate), rec, light)
    assert np.all(alone.visibility == 1.0)  # none of them blocks any segment, by the predicate
    mixed = ws.Scene.from_arrays(*merge(degenerate, random_soup(rng, 120)))
    res, _ = check(mixed, rec, light)
    assert 0.05 < res.visibility.mean() < 0.95


# --- triangles at and behind the light -------------------------------------------------------------


@pytest.mark.parametrize("light_name", ["point", "spot"])
@pytest.mark.parametrize("eps", [1e-6, 1e-5, 1e-4, 1e-3])
def test_triangles_through_the_near_plane_and_behind_the_light(rng, light_name, eps):
    """Triangles with a vertex within ``eps`` of the light, with an edge passing ``eps`` beside it
    (crossing every near plane a projection could use), a tiny cap just beside it that shadows a
    wide cone, a large triangle whose plane passes ``eps`` from it, and casters behind it; receivers
    all around."""
    l = np.array([0.31, 0.52, -0.13])
    light = (ws.PointLight(position=l) if light_name == "point"
             else ws.SpotLight(position=l, direction=(0.0, -1.0, 0.1), cone_angle_deg=25.0))
    tris = []
    for _ in range(8):  # a vertex right at the light: thin bands of directions from u to w
        u, w = rng.normal(size=(2, 3))
        far = l + 0.8 * w / np.linalg.norm(w)
        tris.append(np.stack([l + eps * u / np.linalg.norm(u), far + rng.uniform(-0.08, 0.08, 3),
                              far + rng.uniform(-0.08, 0.08, 3)]))
    e = np.eye(3)
    for axis in range(3):  # an edge along each axis straddling the light, eps beside it: a lune
        side, other = e[(axis + 1) % 3], e[(axis + 2) % 3]
        tris.append(np.stack([l - 0.6 * e[axis] + eps * side, l + 0.7 * e[axis] + eps * side,
                              l + 0.1 * e[axis] + 0.5 * side + 0.3 * other]))
    # a tiny cap beside the light on +x: shadows the cone of directions within about 60 deg of +x
    tris.append(l + eps * np.array([[0.5, -1.0, -1.0], [0.5, 1.0, -0.8], [0.5, 0.1, 1.2]]))
    # a large triangle in the plane eps below the light, with the light 10 eps outside one edge
    # (seen from the light the edge is nearly on its horizon): shadows receivers just below level
    tris.append(np.array([[0.0, 0.0, 10 * eps], [-1.5, 0.0, 1.9], [1.7, 0.0, 2.1]]) + l - [0.0, eps, 0.0])
    behind_pts, behind_idx = random_soup(rng, 30, spread=0.5, size=0.2)
    behind_pts += (l + [0.0, 1.3, 0.0]).astype(np.float32)  # above the light, away from the spot's cone
    pts = np.concatenate(tris).astype(np.float32)
    scene = ws.Scene.from_arrays(*merge((pts, np.arange(len(pts), dtype=np.int32).reshape(-1, 3)),
                                        (behind_pts, behind_idx)))
    dirs = rng.normal(size=(2000, 3))
    around = l + dirs / np.linalg.norm(dirs, axis=1, keepdims=True) * rng.uniform(0.05, 2.5, (2000, 1))
    rec = ws.Receivers.from_points(around)
    res, _ = check(scene, rec, light)
    vis = res.visibility
    assert 0.1 < vis.mean() < 0.9
    counters = res.counters
    print(f"eps {eps:g} {light_name}: afsm/near-light triangles = {counters.get('afsm/near-light triangles')}")


def test_directional_casters_far_upstream_and_downstream(rng):
    """Casters far towards the light (100 scene sizes up the direction) still shadow; casters past
    the receivers (downstream) never do."""
    light = HARD_LIGHTS["directional"]
    t = np.asarray(light.direction)
    rec = ws.Receivers.from_points(rng.uniform(-1.0, 1.0, (1500, 3)))
    up_pts, up_idx = random_soup(rng, 80, spread=1.0, size=0.3)
    up_pts = (up_pts - 100.0 * t).astype(np.float32)
    down_pts, down_idx = random_soup(rng, 80, spread=1.0, size=0.3)
    down_pts = (down_pts + 3.0 * t).astype(np.float32)
    res, _ = check(ws.Scene.from_arrays(*merge((up_pts, up_idx), (down_pts, down_idx))), rec, light)
    assert 0.05 < res.visibility.mean() < 0.95
    only_down, _ = check(ws.Scene.from_arrays(down_pts, down_idx), rec, light)
    assert np.all(only_down.visibility == 1.0)


# --- receivers facing away, at the light, on casters' planes ---------------------------------------


@pytest.mark.parametrize("light_name", list(HARD_LIGHTS))
def test_receivers_facing_away_from_the_light(rng, light_name):
    """Normals carry no meaning for visibility: a receiver whose surface faces away is decided by
    the segment alone (here mostly shadowed by its own closed mesh)."""
    light = HARD_LIGHTS[light_name]
    sphere = icosphere(2, radius=0.6, center=(0.07, 1.0, -0.11))
    ground = quad([(-3, 0, -3), (-3, 0, 3), (3, 0, 3), (3, 0, -3)])
    scene = ws.Scene.from_arrays(*merge(sphere, ground))
    verts = ws.receivers_from_vertices(scene)
    cam = ws.Camera(position=(0.3, 4.0, 3.0), target=(0, 0.5, 0), fov_y_deg=50.0)
    seen = ws.receivers_from_camera(scene, cam, 64, 48)
    flipped = ws.Receivers(positions=seen.positions, normals=-seen.normals)
    p = rng.uniform(-2.0, 2.0, (500, 3)) * [1, 0.5, 1] + [0, 1.0, 0]
    away = ws.Receivers.from_points(p, -_towards_light(light, p))
    for rec in (flipped, away):
        check(scene, rec, light)
    res, _ = check(scene, verts, light)
    on_sphere = np.arange(len(verts)) < len(sphere[0])
    facing = np.sum(verts.normals * _towards_light(light, verts.positions.astype(np.float64)), axis=1)
    back = on_sphere & (facing < -0.3)
    assert np.count_nonzero(back) > 30 and np.all(res.visibility[back] == 0.0)


@pytest.mark.parametrize("light_name", list(HARD_LIGHTS))
def test_receivers_at_the_light_and_on_caster_planes(rng, light_name):
    """Exact ties on purpose: the open segment is not blocked by a plane holding an endpoint."""
    x0, x1, z0, z1 = -0.5, 0.75, -0.625, 0.5
    light = HARD_LIGHTS[light_name]
    if light_name != "directional":  # on the plane y = 2 of a caster, with dyadic coordinates
        light = dataclasses.replace(light, position=(0.125, 2.0, 0.0625))
    parts = [quad([(x0, 1.0, z0), (x0, 1.0, z1), (x1, 1.0, z1), (x1, 1.0, z0)]),  # y = 1
             quad([(1.0, 2.0, -1.0), (1.0, 2.0, 1.0), (2.0, 2.0, 1.0), (2.0, 2.0, -1.0)]),  # y = 2, beside
             quad([(0.25, -1.0, 0.75), (0.25, 3.0, 0.75), (0.25, 3.0, 1.5), (0.25, -1.0, 1.5)])]  # x = 0.25
    scene = ws.Scene.from_arrays(*merge(*parts, random_soup(rng, 60, spread=1.5, size=0.3)))
    g = np.arange(-1.0, 1.0, 0.0625)
    on_y1 = np.stack(np.meshgrid(g, [1.0], g), -1).reshape(-1, 3)  # on the y = 1 caster's plane
    corners = np.array([[x0, 1.0, z0], [x1, 1.0, z1], [x0, 1.0, 0.0], [0.0, 1.0, z1]])  # its vertices, edges
    on_x = np.stack(np.meshgrid([0.25], np.arange(-0.5, 2.5, 0.125), np.arange(0.75, 1.5, 0.0625)), -1).reshape(-1, 3)
    pts = [on_y1, corners, on_x, rng.uniform(-1.5, 1.5, (400, 3))]
    if light_name != "directional":
        pts.append(np.repeat(np.asarray([light.position]), 5, axis=0))  # exactly at the light
    rec = ws.Receivers.from_points(np.concatenate(pts))
    res, _ = check(scene, rec, light)
    if light_name != "directional":
        assert np.all(res.visibility[-5:] == 1.0)  # p == l: an empty segment
    alone, _ = check(ws.Scene.from_arrays(*merge(*parts)), rec, light)
    # from y = 1, x < 0: the y = 1 caster holds the receiver, the y = 2 caster holds the light (or is
    # missed, for the direction), and the x = 0.25 wall is never crossed
    n1 = len(on_y1) + len(corners)
    clear = rec.positions[:n1, 0] < 0.0
    assert np.count_nonzero(clear) > 400 and np.all(alone.visibility[:n1][clear] == 1.0)


# --- semi-transparent stacks ----------------------------------------------------------------------

#: (x0, x1, z0, z1, y, opacity) of overlapping layers, each a 3 x 3-quad grid
LAYERS = [(-1.1, 0.6, -0.9, 0.8, 0.5, 0.3), (-0.4, 1.2, -1.2, 0.3, 0.9, 0.5), (-0.8, 0.9, -0.2, 1.1, 1.3, 0.75),
          (0.1, 0.7, -0.6, 0.4, 1.7, 0.2), (-1.0, -0.5, -1.0, -0.5, 1.1, 1.0), (-0.3, 0.5, -0.1, 0.6, 2.0, 0.35)]


@pytest.mark.parametrize("light_name", list(HARD_LIGHTS))
def test_semi_transparent_stacks(light_name):
    light = HARD_LIGHTS[light_name]
    parts = [_rect(x0, x1, z0, z1, y, n=3) for x0, x1, z0, z1, y, _ in LAYERS]
    opacity = np.concatenate([np.full(len(p[1]), a, np.float32) for p, (*_, a) in zip(parts, LAYERS)])
    ground = quad([(-4, -0.01, -4), (-4, -0.01, 4), (4, -0.01, 4), (4, -0.01, -4)])
    scene = ws.Scene.from_arrays(*merge(*parts, ground), opacity=np.concatenate([opacity, [0.6, 0.6]]))
    g = np.linspace(-2.5, 2.5, 70) + 0.0037
    pos = np.stack(np.meshgrid(g, [0.0], g + 0.0011), -1).reshape(-1, 3)
    rec = ws.Receivers.from_points(pos)
    res, _ = check(scene, rec, light)
    vis = res.visibility
    # closed form in float64: the product of (1 - opacity) of the layers each segment crosses
    p = pos.astype(np.float64)
    expect = np.ones(len(p))
    clear = np.ones(len(p), bool)
    for x0, x1, z0, z1, y, a in LAYERS:
        if isinstance(light, ws.DirectionalLight):
            t = np.asarray(light.direction)
            q = p + np.outer((y - p[:, 1]) / t[1], t)  # up the beam, towards the light
        else:
            l = np.asarray(light.position)
            q = p + (l - p) * ((y - p[:, 1]) / (l[1] - p[:, 1]))[:, None]
        ds = np.minimum.reduce([np.abs(q[:, 0] - x0), np.abs(q[:, 0] - x1), np.abs(q[:, 2] - z0), np.abs(q[:, 2] - z1)])
        clear &= ds > 1e-4  # far from every layer's outline: the closed form is unambiguous
        hit = (q[:, 0] > x0) & (q[:, 0] < x1) & (q[:, 2] > z0) & (q[:, 2] < z1)
        expect[hit] *= 1.0 - float(np.float32(a))
    assert np.count_nonzero(clear) > 0.9 * len(p)
    assert np.max(np.abs(vis[clear] - expect[clear])) <= 1e-6
    assert len(np.unique(np.round(vis, 6))) >= 8  # many overlaps, each its own transmittance


# --- the hierarchy is real -------------------------------------------------------------------------


@pytest.mark.parametrize("light_name", ["point", "directional"])
def test_hierarchy_tests_few_points_where_most_receivers_are_lit(rng, light_name):
    """300 x 300 receivers on a big ground, a few small casters: AFSM tests a tiny fraction of the
    receiver-triangle pairs a brute-force method would."""
    light = ws.PointLight(position=(1.3, 6.0, -0.7)) if light_name == "point" else HARD_LIGHTS["directional"]
    ground = _ground_grid(10, 10.0)
    casters = _scatter(rng, 25, (-7.0, 0.5, -7.0), (7.0, 1.5, 7.0), 0.15)
    scene = ws.Scene.from_arrays(*merge(ground, casters))
    g = np.linspace(-9.5, 9.5, 300) + 0.0013
    rec = ws.Receivers.from_points(np.stack(np.meshgrid(g, [1e-3], g - 0.0007), -1).reshape(-1, 3))
    res, _ = check(scene, rec, light)
    assert res.visibility.mean() > 0.9
    tested = res.counters["afsm/points tested"]
    pairs = len(rec) * scene.num_triangles
    print(f"{light_name}: points tested {tested} = {tested / pairs:.2e} of {pairs} receiver-triangle pairs")
    assert tested < 0.05 * pairs
    assert set(COUNTERS) <= set(res.counters)
    assert all(isinstance(res.counters[k], (int, np.integer)) and res.counters[k] >= 0 for k in COUNTERS)
    assert {"project", "build", "rasterize"} <= set(res.timings)


def test_hierarchy_culls_by_bounds_depth_edge_and_shadows_whole_nodes(rng):
    """A large rotated occluder over a ground (its shadow holds whole nodes), small casters under it
    (met after their nodes are shadowed), the ground itself behind every receiver (depth)."""
    ground = _ground_grid(8, 10.0)
    c, s = np.cos(0.35), np.sin(0.35)
    corners = np.array([(-3.0, -3.0), (-3.0, 3.0), (3.0, 3.0), (3.0, -3.0)]) @ np.array([[c, -s], [s, c]]).T
    big = quad([(x + 0.4, 1.5, z - 0.3) for x, z in corners])
    small = _scatter(rng, 30, (-2.0, 0.4, -2.0), (2.5, 1.2, 1.5), 0.2)  # in the big one's shadow
    scene = ws.Scene.from_arrays(*merge(big, small, ground))
    g = np.linspace(-9.5, 9.5, 200) + 0.0013
    rec = ws.Receivers.from_points(np.stack(np.meshgrid(g, [1e-3], g - 0.0007), -1).reshape(-1, 3))
    light = ws.PointLight(position=(0.7, 7.0, -0.4))
    res, _ = check(scene, rec, light)
    assert 0.1 < np.mean(res.visibility == 0.0) < 0.6
    k = res.counters
    print({name: k[name] for name in COUNTERS})
    for name in ("afsm/nodes visited", "afsm/culled by bounds", "afsm/culled by depth", "afsm/culled by edge",
                 "afsm/fully shadowed nodes", "afsm/points culled", "afsm/groups culled"):
        assert k[name] > 0, name
    assert k["afsm/points tested"] < 0.05 * len(rec) * scene.num_triangles


@pytest.mark.parametrize("light_name", ["point", "directional"])
def test_casters_binned_to_units_are_exactly_those_overlapping_them(rng, light_name):
    """Each work unit's bin holds exactly the casters whose projected box overlaps its rectangle (or
    that are unbounded), checked against every (unit, caster) pair; and binning is real: the pairs
    are a small fraction of units x casters, so a unit no longer scans every caster."""
    from warpshadow.afsm import casters as ac
    from warpshadow.afsm import forest as af
    from warpshadow.afsm import method as am

    light = ws.PointLight(position=(0.3, 6.0, -0.2)) if light_name == "point" else HARD_LIGHTS["directional"]
    ground = _ground_grid(10, 10.0)
    casters = _scatter(rng, 2000, (-8.0, 0.5, -8.0), (8.0, 2.0, 8.0), 0.1)
    scene = ws.Scene.from_arrays(*merge(ground, casters))
    g = np.linspace(-9.5, 9.5, 160) + 0.0013
    rec = ws.Receivers.from_points(np.stack(np.meshgrid(g, [1e-3], g - 0.0007), -1).reshape(-1, 3))
    res, _ = check(scene, rec, light, oracle=False)
    k = res.counters
    units, n_casters, pairs = k["afsm/work units"], k["afsm/casters"], k["afsm/unit caster pairs"]
    print(f"{light_name}: {pairs} unit-caster pairs of {units} x {n_casters} = {pairs / (units * n_casters):.2e}")
    assert units >= 64 and pairs < 0.05 * units * n_casters
    assert pairs == k["afsm/triangles rasterized"]

    frames, ortho = am._faces(light)
    sample = light.hard_sample()[0]
    origin = np.zeros(3) if ortho else sample[:3].astype(np.float64)
    tree, forest = af._build_forest(rec.positions, frames, ortho, origin, AfsmConfig(), 2, "cpu", {})
    unit_arr = forest["units"]
    cas, _, unit_counts, unit_of = ac._setup_casters(scene, frames, ortho, origin, tree, forest, "cpu", 2)
    start, lists, _, n_pairs = ac._bin_casters(cas, tree, unit_arr, forest["face_root"], unit_counts, unit_of, "cpu", 2)
    start, lists = start.numpy(), lists.numpy()
    rect, status, box = tree.rect.numpy(), cas.status.numpy(), cas.box.numpy()
    for u, (root, face) in enumerate(unit_arr):
        r, b = rect[root], box[face]
        overlap = (r[1] >= b[:, 0]) & (b[:, 1] >= r[0]) & (r[3] >= b[:, 2]) & (b[:, 3] >= r[2])
        expect = np.flatnonzero((status[face] == ac._UNBOUNDED) | ((status[face] == ac._BOUNDED) & overlap))
        assert np.array_equal(lists[start[u]:start[u + 1]], expect), u
    assert n_pairs == start[-1]


def test_crowded_soup_where_starts_below_a_covered_node_once_lost_shadow():
    """Regression: 20k small triangles over a 512 x 512 ground grid under a point light (the
    benchmark's soup). A rasterization that started below the unit's root entered a node another
    caster had covered whole, counted its receivers a second time, and culled a node that still held
    lit receivers: six receivers came out lit that raycast shadows."""
    rng = np.random.default_rng(7)  # bench/crowded.py's soup, to the bit
    centres = rng.uniform((-2.0, 0.3, -2.0), (2.0, 1.5, 2.0), (20000, 1, 3))
    tri = (centres + rng.uniform(-0.06, 0.06, (20000, 3, 3))).reshape(-1, 3)
    ground = np.array([(-3, 0, -3), (-3, 0, 3), (3, 0, 3), (3, 0, -3)], np.float32), np.array([[0, 1, 2], [0, 2, 3]])
    scene = ws.Scene.from_arrays(*merge(ground, (tri.astype(np.float32), np.arange(60000).reshape(-1, 3))))
    g = (np.arange(512) + 0.5) / 512 * 5.0 - 2.5
    x, z = np.meshgrid(g, g)
    rec = ws.Receivers.from_points(np.stack([x.ravel(), np.full(x.size, 1e-3), z.ravel()], 1).astype(np.float32))
    res, ref = check(scene, rec, ws.PointLight(position=(0.3, 4.0, -0.2)), oracle=False, threads=2)
    assert 0.2 < ref.visibility.mean() < 0.9


def _quads_over_crowd(rng, quads, casters, side):
    """``quads`` large quads that cover whole nodes, ``casters`` small ones around and below them
    (whose rasterizations start deep in the units), over a ground grid of ``side^2`` receivers."""
    big = [quad([(x0, y, z0), (x0, y, z0 + w), (x0 + w, y, z0 + w), (x0 + w, y, z0)])
           for x0, z0, y, w in rng.uniform((-2.5, -2.5, 0.6, 0.5), (1.5, 1.5, 1.6, 1.6), (quads, 4))]
    small = _scatter(rng, casters, (-3.0, 0.2, -3.0), (3.0, 2.0, 3.0), 0.08)
    scene = ws.Scene.from_arrays(*merge(*big, small, _ground_grid(4, 4.0)))
    g = np.linspace(-3.5, 3.5, side) + 0.0013
    return scene, ws.Receivers.from_points(np.stack(np.meshgrid(g, [1e-3], g - 0.0007), -1).reshape(-1, 3))


@pytest.mark.parametrize("leaf_size", [1, 4, 32])
def test_crowds_under_large_occluders_with_small_leaves(rng, leaf_size):
    """Large quads that cover whole nodes, met in every order with many small casters around and
    below them (whose rasterizations start deep in the units), over a dense ground grid."""
    scene, rec = _quads_over_crowd(rng, 6, 3000, 220)
    for light in (ws.PointLight(position=(0.3, 5.0, -0.2)), HARD_LIGHTS["directional"]):
        res, ref = check(scene, rec, light, oracle=False, config=AfsmConfig(leaf_size=leaf_size))
        assert 0.2 < ref.visibility.mean() < 0.95
        assert res.counters["afsm/fully shadowed nodes"] > 0


def test_node_shadow_counts_are_the_shadowed_receivers_below(rng, monkeypatch):
    """After the rasterization, each node of a work unit not under a covered node counts exactly
    the receivers below it that are shadowed (one by one, or under a covered node): the count a
    node is culled by when it reaches its receivers. Counts are told up the tree once a leaf; too
    many lose shadows (the bits tests catch that), too few cost the culls, and only this test sees
    it. Large quads covering whole nodes and small casters around them, at two leaf sizes."""
    from warpshadow.afsm import method

    scene, rec = _quads_over_crowd(rng, 4, 1500, 120)
    seen = {}
    new_state, bin_casters = method._new_state, method._bin_casters

    def keep_state(*a):
        seen["state"] = new_state(*a)
        return seen["state"]

    def keep_tree(casters, tree, units, *a):
        seen["tree"], seen["units"] = tree, units
        return bin_casters(casters, tree, units, *a)

    monkeypatch.setattr(method, "_new_state", keep_state)
    monkeypatch.setattr(method, "_bin_casters", keep_tree)
    for leaf_size in (4, 32):
        res, ref = check(scene, rec, ws.PointLight(position=(0.3, 5.0, -0.2)), oracle=False,
                         config=AfsmConfig(leaf_size=leaf_size))
        tree, state = seen["tree"], seen["state"]
        child, span, parent = tree.child.numpy(), tree.span.numpy(), tree.parent.numpy()
        counts, covered = state.node_shadowed.numpy(), state.node_covered.numpy()  # covers pushed down
        shadowed = state.shadowed.numpy() != 0
        for k in np.flatnonzero(child[:, 0] < 0):  # a receiver under a covered node is shadowed
            shadowed[span[k, 0]:span[k, 1]] |= covered[k] != 0
        in_unit = np.zeros(len(parent), bool)
        for root in seen["units"][:, 0]:  # a unit's subtree is the run of nodes from its root (preorder)
            size = 1
            while root + size < len(parent) and span[root + size, 0] < span[root, 1]:
                size += 1
            in_unit[root:root + size] = True
        check_nodes = np.flatnonzero(in_unit & (covered == 0))
        want = np.array([shadowed[span[k, 0]:span[k, 1]].sum() for k in check_nodes])
        assert np.array_equal(counts[check_nodes], want)
        assert want.max() > leaf_size and res.counters["afsm/fully shadowed nodes"] > 0
        assert (covered != 0).any() and 0.2 < ref.visibility.mean() < 0.95


def _node_spans(begin, end, left, right):
    """Each node as ((begin, end), left child's span or None, right child's span or None)."""
    span = lambda k: (int(begin[k]), int(end[k])) if k >= 0 else None  # noqa: E731
    return sorted((span(k), span(left[k]), span(right[k])) for k in range(len(begin)))


@pytest.mark.parametrize("case", ["distinct", "duplicates", "one leaf each", "depth cap"])
def test_kernel_kd_forest_makes_split_nodes_trees_and_work_units(rng, case):
    """``trees.build_kd_forest`` (kernels, preorder) against ``split_nodes`` and ``work_units``
    (NumPy, breadth first): the same nodes as receiver ranges with the same children, the same
    units; every subtree a contiguous run of nodes from its root; and keys with the receiver index
    packed below them give the same trees as the bare keys."""
    import warp as wp

    from warpshadow.trees import build_kd_forest, split_nodes, work_units

    n = 3000
    bits = {"duplicates": 6}.get(case, 30)
    faces = rng.integers(0, 4, n).astype(np.uint64)  # tree 2 stays empty: a face without receivers
    faces[faces == 2] = 3
    keys = np.sort((faces << np.uint64(32)) | rng.integers(0, 1 << bits, n).astype(np.uint64))
    leaf, cap = {"one leaf each": (1, 40), "depth cap": (4, 5)}.get(case, (16, 40))
    tree_start = np.searchsorted(keys, np.arange(5, dtype=np.uint64) << np.uint64(32))
    roots = np.stack([tree_start[:-1], tree_start[1:]], 1)
    roots = roots[roots[:, 1] > roots[:, 0]]
    ref = split_nodes(keys, roots, leaf, cap)
    face = (keys >> np.uint64(32)).astype(np.int64)
    ref_units = work_units(ref, face, 64)
    shift = 12
    for packed in (False, True):
        k = (keys << np.uint64(shift)) | np.arange(n, dtype=np.uint64) if packed else keys
        out = build_kd_forest(wp.array(k, dtype=wp.uint64, device="cpu"), shift if packed else 0, tree_start,
                              leaf, cap, 64, "cpu")
        span, child, parent = out["span"].numpy(), out["child"].numpy(), out["parent"].numpy()
        assert _node_spans(span[:, 0], span[:, 1], child[:, 0], child[:, 1]) == _node_spans(
            ref["begin"], ref["end"], ref["left"], ref["right"])
        assert out["root"][2] == -1 and all(out["root"][t] >= 0 for t in (0, 1, 3))
        size = np.ones(len(span), np.int64)  # nodes in each subtree, children after parents in preorder
        for j in range(len(span) - 1, -1, -1):
            if child[j, 0] >= 0:
                size[j] += size[child[j, 0]] + size[child[j, 1]]
                assert child[j, 0] == j + 1 and child[j, 1] == j + 1 + size[child[j, 0]]
                assert parent[child[j, 0]] == parent[child[j, 1]] == j
        leaves = out["leaves"].numpy()
        assert np.array_equal(np.sort(leaves), np.flatnonzero(child[:, 0] < 0))
        got = sorted((tuple(span[u]), int(t)) for u, t in out["units"])
        want = sorted(((int(ref["begin"][u]), int(ref["end"][u])), int(t)) for u, t in ref_units)
        assert got == want


def test_top_bit_instruction_equals_the_bit_length(rng):
    """``trees._top_bit`` (count leading zeros, the split bit of a node) against Python's
    ``bit_length``, on every single bit, each bit with all lower ones set, and random keys of every
    length: an index off by one moves every split and fails here before the forest test."""
    import warp as wp

    from warpshadow.trees import _top_bit

    @wp.kernel(enable_backward=False)
    def top_bits(x: wp.array[wp.uint64], fast: wp.array[wp.uint64]):
        i = wp.tid()
        fast[i] = _top_bit(x[i])

    one = np.uint64(1)
    single = [one << np.uint64(b) for b in range(64)]
    filled = [(one << np.uint64(b)) - one for b in range(1, 64)] + [np.uint64(0xFFFFFFFFFFFFFFFF)]
    spread = [rng.integers(1 << 61, 1 << 62, dtype=np.uint64) >> np.uint64(s) for s in range(62) for _ in range(4)]
    x = np.array(single + filled + spread, dtype=np.uint64)
    assert (x > 0).all()
    fast = wp.empty(len(x), dtype=wp.uint64, device="cpu")
    wp.launch(top_bits, dim=len(x), inputs=[wp.array(x, dtype=wp.uint64, device="cpu")], outputs=[fast], device="cpu")
    want = np.array([int(v).bit_length() - 1 for v in x], dtype=np.uint64)
    assert np.array_equal(fast.numpy(), want)


@pytest.mark.parametrize("threads", [1, 2, 3, 7])
def test_threaded_key_sort_equals_one_sort(rng, threads):
    """``trees.sort_keys`` (partition, then the pieces sorted on threads) gives ``np.sort``'s array
    for spread, clustered and duplicated keys, and refuses bad input."""
    from warpshadow.trees import SORT_MIN_THREADED, sort_keys

    n = SORT_MIN_THREADED + 12345
    spread = rng.integers(0, 1 << 56, n, dtype=np.uint64)
    clustered = (spread & np.uint64(0xFF)) | np.uint64(5 << 40)  # 256 values, each many times
    at_light = spread.copy()
    at_light[rng.random(n) < 0.6] = ~np.uint64(0)  # receivers at the light: the largest key
    for keys in (spread, clustered, at_light, spread[:1000], np.zeros(0, np.uint64)):
        out = keys.copy()
        sort_keys(out, threads=threads)
        assert np.array_equal(out, np.sort(keys))
    with pytest.raises(ValueError, match="threads"):
        sort_keys(spread.copy(), threads=0)
    with pytest.raises(ValueError, match="1-D"):
        sort_keys(spread[:100].reshape(10, 10), threads=threads)

def test_gather_moves_receivers_into_tree_order_with_its_look_ahead(rng):
    """The gather (reading ``_AHEAD`` receivers ahead for the caches) puts each receiver's index,
    point and position at its tree position, packed in the keys or from an order, over blocks
    whose last receivers have none ahead (sizes around ``BLOCK`` and below ``_AHEAD``)."""
    import warp as wp

    from warpshadow.afsm import forest as af

    shift = 21
    for n in (1, af._AHEAD - 1, af._AHEAD + 1, af.BLOCK, 2 * af.BLOCK + 37):
        perm = rng.permutation(n)
        pos = rng.standard_normal((n, 3)).astype(np.float32)
        xy = rng.standard_normal((n, 2)).astype(np.float32)
        high = np.sort(rng.integers(0, 1 << 30, n)).astype(np.uint64) << np.uint64(shift)
        for packed in (True, False):
            keys = high | perm.astype(np.uint64) if packed else high
            order = np.zeros(0, np.int32) if packed else perm.astype(np.int32)
            out = [wp.empty(n, dtype=t, device="cpu") for t in (wp.int32, wp.vec2, wp.vec3)]
            wp.launch(af.gather_receivers_kernel, dim=-(-n // af.BLOCK), device="cpu",
                      inputs=[0, wp.array(keys, dtype=wp.uint64), wp.uint64(shift if packed else 0),
                              wp.array(order, dtype=wp.int32), wp.array(pos, dtype=wp.vec3),
                              wp.array(xy, dtype=wp.vec2)], outputs=out)
            ids, tree_xy, tree_pos = (a.numpy() for a in out)
            assert np.array_equal(ids, perm)
            assert np.array_equal(tree_xy, xy[perm]) and np.array_equal(tree_pos, pos[perm])


def test_receivers_argsorted_past_the_packed_index_bits(rng, monkeypatch):
    """Past ``2 ** _INDEX_BITS`` receivers the keys are argsorted instead of packed: the same bits
    (shown here with 4 index bits, so a few hundred receivers take that path)."""
    from warpshadow.afsm import forest as af

    pts, idx = random_soup(rng, 150)
    scene = ws.Scene.from_arrays(pts, idx)
    rec = ws.Receivers.from_points(rng.uniform(-1.6, 1.6, (700, 3)))
    monkeypatch.setattr(af, "_INDEX_BITS", 4)
    for light in (HARD_LIGHTS["point"], HARD_LIGHTS["directional"]):
        check(scene, rec, light)


# --- threads and configs ---------------------------------------------------------------------------


@pytest.mark.parametrize("translucent", [False, True])
def test_threads_leaf_size_and_depth_cap_do_not_change_a_bit(rng, translucent, monkeypatch):
    # the kernels of even work over receivers run on one thread below forest.ONE_THREAD_BELOW: split
    # them here too, and once with the default (one thread for them, the rest split)
    ground = quad([(-3, 0, -3), (-3, 0, 3), (3, 0, 3), (3, 0, -3)])
    pts, idx = random_soup(rng, 200, spread=1.0, size=0.3)
    pts[:, 1] += 1.2
    n = len(idx) + 2
    opacity = rng.choice([0.3, 0.75, 1.0], size=n).astype(np.float32) if translucent else None
    scene = ws.Scene.from_arrays(*merge(ground, (pts, idx)), opacity=opacity)
    cam = ws.Camera(position=(0.3, 5.0, 4.0), target=(0, 0, 0), fov_y_deg=50.0)
    rec = ws.receivers_from_camera(scene, cam, 120, 90)
    light = HARD_LIGHTS["point"]
    ref = raycast(scene, rec, light)
    runs = {"threads=2, small kernels on one": afsm(scene, rec, light, threads=2)}
    monkeypatch.setattr("warpshadow.afsm.forest.ONE_THREAD_BELOW", 0)
    runs.update({"threads=1": afsm(scene, rec, light, threads=1), "threads=2": afsm(scene, rec, light, threads=2)})
    for cfg in (AfsmConfig(leaf_size=1), AfsmConfig(leaf_size=64), AfsmConfig(depth_cap=3),
                AfsmConfig(leaf_size=1, depth_cap=3), AfsmConfig(leaf_size=3, depth_cap=7)):
        runs[str(cfg)] = afsm(scene, rec, light, config=cfg, threads=2)
    runs["threads=3"] = afsm(scene, rec, light, threads=3)
    for name, r in runs.items():
        _assert_same(r, ref, rec, f"raycast (afsm {name})")
    assert 0.05 < ref.visibility.mean() < 0.95
    # one and two threads cut the same work units (at least 256), and units own their nodes and are
    # rasterized whole: however the chunks are cut (by count on one thread, by each unit's casters
    # on more, heaviest first) every unit does the same work
    assert runs["threads=2"].counters == runs["threads=1"].counters == runs["threads=2, small kernels on one"].counters



def test_positions_read_in_place_or_converted_and_more_threads_than_cores(rng, monkeypatch):
    """On the CPU the kernels read a float32 receiver array in place (no copy); they must leave it
    as it was, and a float64 or strided array (converted first) or a thread count above the cores
    (the forest then built beside more gather chunks) must give the same bits as raycast; the key
    sort is split over the threads here whatever the receiver count."""
    import dataclasses as dc

    monkeypatch.setattr("warpshadow.trees.SORT_MIN_THREADED", 1)
    monkeypatch.setattr("warpshadow.afsm.forest.ONE_THREAD_BELOW", 0)  # every kernel split over the threads

    ground = quad([(-3, 0, -3), (-3, 0, 3), (3, 0, 3), (3, 0, -3)])
    pts, idx = random_soup(rng, 150, spread=1.0, size=0.3)
    pts[:, 1] += 1.2
    scene = ws.Scene.from_arrays(*merge(ground, (pts, idx)))
    cam = ws.Camera(position=(0.3, 5.0, 4.0), target=(0, 0, 0), fov_y_deg=50.0)
    rec = ws.receivers_from_camera(scene, cam, 100, 80)
    light = HARD_LIGHTS["point"]
    ref = raycast(scene, rec, light)
    before = rec.positions.copy()
    _assert_same(afsm(scene, rec, light, threads=2), ref, rec, "raycast (float32 in place)")
    assert np.array_equal(rec.positions, before)
    wide = np.zeros((len(rec), 6), np.float32)
    wide[:, ::2] = rec.positions
    for name, positions in (("float64", rec.positions.astype(np.float64)), ("strided", wide[:, ::2])):
        other = dc.replace(rec, positions=positions)
        _assert_same(afsm(scene, other, light, threads=2), ref, rec, f"raycast ({name} positions)")
    first = afsm(scene, rec, light, threads=5)
    _assert_same(first, ref, rec, "raycast (5 threads)")
    assert 0.05 < ref.visibility.mean() < 0.95
    # the build's buffers are kept between calls: a later, larger call with other answers must
    # leave an earlier result as it was, and a smaller one after it must still be exact
    big = ws.receivers_from_camera(scene, ws.Camera(position=(-2.0, 4.0, 3.0), target=(0, 0, 0), fov_y_deg=60.0),
                                   160, 120)
    _assert_same(afsm(scene, big, HARD_LIGHTS["directional"], threads=2), raycast(scene, big, HARD_LIGHTS["directional"]),
                 big, "raycast (larger call after)")
    _assert_same(first, ref, rec, "raycast (the earlier result, after a larger call)")
    _assert_same(afsm(scene, rec, light, threads=1), ref, rec, "raycast (smaller call after a larger one)")

# --- API, config, dispatch, CLI --------------------------------------------------------------------


def test_config_defaults_validation_and_frozen():
    cfg = AfsmConfig()
    assert (cfg.leaf_size, cfg.depth_cap) == (32, 40)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.leaf_size = 4
    for bad in ({"leaf_size": 0}, {"leaf_size": -3}, {"depth_cap": 0}, {"depth_cap": -1}):
        with pytest.raises(ValueError):
            AfsmConfig(**bad)


@pytest.mark.parametrize("light", [ws.RectLight(center=(0, 3, 0)), ws.DiskLight(center=(0, 3, 0)),
                                   ws.SphereLight(center=(0, 3, 0))], ids=["rect", "disk", "sphere"])
def test_area_lights_give_the_hard_shadow_of_their_centre(rng, light):
    scene = ws.Scene.from_arrays(*random_soup(rng, 120))
    rec = ws.Receivers.from_points(rng.uniform(-1.5, 1.5, (500, 3)))
    res = afsm(scene, rec, light)
    centre = raycast(scene, rec, ws.PointLight(position=light.center))
    assert res.blocked_bits is None and np.array_equal(res.visibility, centre.visibility)
    assert 0.05 < res.visibility.mean() < 0.95


def test_shadows_dispatch_empty_receivers_and_no_casters(rng):
    pts, idx = random_soup(rng, 60)
    scene = ws.Scene.from_arrays(pts, idx)
    rec = ws.Receivers.from_points(rng.uniform(-1.5, 1.5, (300, 3)))
    light = HARD_LIGHTS["point"]
    assert "afsm" in ws.available_methods()
    direct = afsm(scene, rec, light)
    via = ws.shadows(scene, rec, light, method="afsm")
    assert via.method == "afsm" and np.array_equal(via.visibility, direct.visibility)
    cfg = ws.shadows(scene, rec, light, method="afsm", config=AfsmConfig(leaf_size=2, depth_cap=5), threads=1)
    assert np.array_equal(cfg.visibility, direct.visibility)
    empty = ws.Receivers.from_points(np.zeros((0, 3)))
    assert afsm(scene, empty, light).visibility.shape == (0,)
    nothing = ws.Scene.from_arrays(pts, idx, opacity=np.zeros(len(idx), np.float32))  # nothing casts
    assert np.all(afsm(nothing, rec, light).visibility == 1.0)


# --- generated scenes (hypothesis: 20 examples in CI, 400 with WARPSHADOW_HYPOTHESIS=long) ----------


def test_generated_crowds_equal_raycast():
    """Generated scenes of large quads (whole-node covers) and small triangles over a grid of
    receivers, random lights and leaf sizes: AFSM's bits equal raycast's. The culls, the start
    nodes below units' roots and the group tests are all exercised where covers and crowds mix.
    The 400-example run (``WARPSHADOW_HYPOTHESIS=long``) found the double count that the soup
    regression above pins down; the 20 examples of CI did not."""
    pytest.importorskip("hypothesis")
    from hypothesis import given
    from hypothesis import strategies as st

    @given(seed=st.integers(0, 2**31 - 1), n_big=st.integers(0, 6), n_small=st.integers(1, 400),
           leaf=st.sampled_from([1, 2, 5, 32]), kind=st.sampled_from(["point", "directional", "spot"]),
           translucent=st.booleans())
    def run(seed, n_big, n_small, leaf, kind, translucent):
        rng = np.random.default_rng(seed)
        big = [quad([(x0, y, z0), (x0, y, z0 + w), (x0 + w, y, z0 + w), (x0 + w, y, z0)])
               for x0, z0, y, w in rng.uniform((-2.5, -2.5, 0.6, 0.3), (1.5, 1.5, 1.8, 1.8), (n_big, 4))]
        small = _scatter(rng, n_small, (-2.5, 0.2, -2.5), (2.5, 2.0, 2.5), rng.uniform(0.03, 0.3))
        parts = [*big, small, _ground_grid(2, 3.5)]
        pts, idx = merge(*parts)
        opacity = rng.choice([0.3, 1.0], size=len(idx)).astype(np.float32) if translucent else None
        scene = ws.Scene.from_arrays(pts, idx, opacity=opacity)
        g = np.linspace(-3.0, 3.0, 150) + rng.uniform(-0.01, 0.01)  # units deep enough to start below their roots
        rec = ws.Receivers.from_points(np.stack(np.meshgrid(g, [1e-3], g - 0.0007), -1).reshape(-1, 3))
        light = {"point": ws.PointLight(position=tuple(rng.uniform((-1, 3, -1), (1, 6, 1)))),
                 "directional": ws.DirectionalLight(direction=tuple(rng.uniform((-0.5, -1, -0.5), (0.5, -0.6, 0.5)))),
                 "spot": ws.SpotLight(position=tuple(rng.uniform((-1, 3, -1), (1, 6, 1))), direction=(0.1, -1.0, 0.05),
                                      cone_angle_deg=40.0)}[kind]
        check(scene, rec, light, oracle=False, config=AfsmConfig(leaf_size=leaf), threads=2)

    run()


def test_buffers_kept_between_calls_carry_nothing_over(rng):
    """The caster, pair and state buffers a thread keeps between calls (``forest._reused``) are
    views of its last, larger call's memory: a smaller call after a larger one (fewer casters,
    faces and pairs), and the larger one again, each give raycast's bits, and the same counters as
    when run first."""
    big = ws.Scene.from_arrays(*merge(_ground_grid(6, 6.0), _scatter(rng, 3000, (-5.0, 0.3, -5.0), (5.0, 2.5, 5.0), 0.15)))
    small = ws.Scene.from_arrays(*merge(_ground_grid(2, 6.0), _scatter(rng, 200, (-4.0, 0.5, -4.0), (4.0, 1.5, 4.0), 0.3)))
    g = np.linspace(-5.5, 5.5, 90) + 0.0013
    rec = ws.Receivers.from_points(np.stack(np.meshgrid(g, [1e-3], g - 0.0007), -1).reshape(-1, 3))
    point = ws.PointLight(position=(0.3, 4.0, -0.2))
    first = {}
    for name, scene, light in [("big", big, point), ("small", small, point), ("small sun", small, HARD_LIGHTS["directional"]),
                               ("big", big, point), ("small", small, point)]:
        res, ref = check(scene, rec, light, oracle=False)
        assert 0.02 < ref.visibility.mean() < 0.98
        assert first.setdefault(name, res.counters) == res.counters, name


def test_reused_views_follow_each_request():
    """``forest._reused`` hands back its kept view while the length and shape repeat, and a view of
    the requested length and shape (over the same or a grown buffer, or a new dtype's) when they
    change: a view kept from another request would give a wrong size here."""
    import warp as wp

    from warpshadow.afsm.forest import _reused

    a = _reused("test view", 40, wp.int32, "cpu")
    assert a.shape == (40,) and _reused("test view", 40, wp.int32, "cpu") is a
    b = _reused("test view", 24, wp.int32, "cpu", (2, 12))
    assert b.shape == (2, 12) and b.ptr == a.ptr  # the same memory, not grown
    assert _reused("test view", 24, wp.int32, "cpu").shape == (24,)
    c = _reused("test view", 40, wp.int32, "cpu")
    assert c.shape == (40,) and c.ptr == a.ptr
    d = _reused("test view", 100, wp.int32, "cpu", (25, 4))
    assert d.shape == (25, 4) and _reused("test view", 100, wp.int32, "cpu", (25, 4)) is d
    e = _reused("test view", 100, wp.int64, "cpu", (25, 4))
    assert e.dtype == wp.int64 and e.shape == (25, 4)
    assert _reused("test view", 40, wp.int32, "cpu").dtype == wp.int32


def test_faces_kept_per_axis_equal_fresh_frames():
    """``method._faces`` keeps the frames per light axis: each kept, read-only frame set equals
    the frames computed afresh bit for bit, a zero's sign included (axes that differ only there
    are kept apart; a key of numbers would merge them)."""
    from warpshadow.afsm.method import _faces, _frames_of

    lights = [ws.PointLight(position=(0.3, 4.0, -0.2)), ws.DirectionalLight(direction=(0.23, -1.0, 0.41)),
              ws.DirectionalLight(direction=(0.0, -1.0, 0.0)), ws.DirectionalLight(direction=(-0.0, -1.0, -0.0)),
              ws.SpotLight(position=(0.0, 3.0, 0.0), direction=(0.1, -1.0, 0.05), cone_angle_deg=40.0),
              ws.SpotLight(position=(0.0, 3.0, 0.0), direction=(-0.0, -1.0, 0.0), cone_angle_deg=40.0)]
    for _ in range(2):  # the second round reads the kept frames
        for light in lights:
            frames, ortho = _faces(light)
            axis = light.direction if isinstance(light, (ws.DirectionalLight, ws.SpotLight)) else (0.0, 0.0, 1.0)
            fresh = _frames_of(np.asarray(axis, dtype=np.float64), ortho)
            assert ortho == isinstance(light, ws.DirectionalLight) and not frames.flags.writeable
            assert frames.shape == fresh.shape == ((1 if ortho else 6), 3, 3)
            assert frames.tobytes() == fresh.tobytes(), light


def _leaf_cull_kernels():
    """``values``: each receiver's four edge values and plane value as the scalar test computes
    them (Warp's operations); ``compare``: per trial, :func:`simd.leaf_cull`'s result and the same
    packed result made receiver by receiver with :func:`simd.receiver_out`, and
    :func:`simd.leaf_cull_span`'s result on the same receivers (its wide passes on the ties)."""
    import warp as wp

    from warpshadow.afsm.simd import leaf_cull, leaf_cull_span, receiver_out

    @wp.kernel(enable_backward=False, module="unique")
    def values(xy: wp.array[wp.vec2], positions: wp.array[wp.vec3], trial: wp.array[wp.int32],
               edges: wp.array2d[wp.vec4], normal: wp.array[wp.vec3], o: wp.array[wp.vec3], side: wp.array[float],
               out: wp.array2d[float]):
        i = wp.tid()
        t = trial[i]
        q = xy[i]
        for k in range(4):
            e = edges[t, k]
            out[i, k] = e[0] * q[0] + e[1] * q[1] + e[2]
        out[i, 4] = side[t] * wp.dot(normal[t], positions[i] - o[t])

    @wp.kernel(enable_backward=False, module="unique")
    def compare(xy: wp.array[wp.vec2], positions: wp.array[wp.vec3], shadowed: wp.array[wp.int32],
                start: wp.array[wp.int32], count: wp.array[wp.int32], box: wp.array[wp.vec4], edges: wp.array2d[wp.vec4],
                normal: wp.array[wp.vec3], o: wp.array[wp.vec3], side: wp.array[float], margin: wp.array[float],
                flags: wp.array[wp.vec2i], got: wp.array[wp.int32], want: wp.array[wp.int32],
                got_span: wp.array[wp.uint64]):
        t = wp.tid()
        g = start[t]
        n = count[t]
        got[t] = leaf_cull(xy, positions, shadowed, g, n, box[t], edges[t, 0], edges[t, 1], edges[t, 2], edges[t, 3],
                           normal[t], o[t], side[t], margin[t], flags[t][0], flags[t][1])
        got_span[t] = leaf_cull_span(xy, positions, shadowed, g, n, box[t], edges[t, 0], edges[t, 1], edges[t, 2],
                                     edges[t, 3], normal[t], o[t], side[t], margin[t], flags[t][0], flags[t][1])
        keep = int(0)
        culled = int(0)
        for k in range(n):
            i = g + k
            out = receiver_out(xy[i], positions[i], box[t], edges[t, 0], edges[t, 1], edges[t, 2], edges[t, 3],
                               normal[t], o[t], side[t], margin[t], flags[t][0], flags[t][1])
            live = int(shadowed[i] == 0)
            culled += live & out
            keep = keep | ((live & (1 - out)) << k)
        want[t] = keep | (culled << 16)

    return values, compare


def test_vector_leaf_cull_equals_the_scalar_receiver_test(rng):
    """The rasterization's ``LANES``-wide leaf cull (``simd.leaf_cull``) gives, bit for bit, the
    scalar per-receiver test's answer: random casters (bounded or not, the light sure of its side
    or not), runs of every length up to ``LANES`` (the last ones ending at the arrays' end, where
    lanes read the last receiver again), receivers already shadowed; and ties: one receiver of
    each tie trial sits exactly on a value the scalar code computed (an edge's margin, the plane's
    margin, a box side), so one rounding of difference, or a ``<`` for a ``<=``, changes a bit."""
    import warp as wp

    from warpshadow.afsm.simd import LANES

    n_rec, trials = 4096, 3000
    xy = rng.uniform(-1, 1, (n_rec, 2)).astype(np.float32)
    pos = rng.uniform(-2, 2, (n_rec, 3)).astype(np.float32)
    shadowed = (rng.random(n_rec) < 0.15).astype(np.int32)
    count = rng.integers(1, LANES + 1, trials).astype(np.int32)
    start = rng.integers(0, n_rec - LANES, trials).astype(np.int32)
    start[-40:] = n_rec - count[-40:]  # runs that end at the last receiver
    centre = rng.uniform(-0.8, 0.8, (trials, 2))
    half = rng.uniform(0.05, 1.0, (trials, 2))
    box = np.stack([centre[:, 0] - half[:, 0], centre[:, 0] + half[:, 0], centre[:, 1] - half[:, 1],
                    centre[:, 1] + half[:, 1]], 1).astype(np.float32)
    ang = rng.uniform(0, 2 * np.pi, (trials, 4))
    edges = np.stack([np.cos(ang), np.sin(ang), rng.uniform(0.0, 1.5, (trials, 4)),
                      rng.uniform(1e-6, 1e-2, (trials, 4))], -1).astype(np.float32)
    normal = rng.normal(size=(trials, 3)).astype(np.float32)
    o = rng.uniform(-1, 1, (trials, 3)).astype(np.float32)
    side = rng.choice([-1.0, 1.0], trials).astype(np.float32)
    margin = rng.uniform(1e-6, 1e-2, trials).astype(np.float32)
    flags = rng.integers(0, 2, (trials, 2)).astype(np.int32)
    flags[: trials // 2] = 1
    # ties: receiver ``start + k`` of trial t put exactly on its scalar values
    tie = np.arange(trials) % 3 == 0
    k = rng.integers(0, count)
    j = start + k
    values_k, compare_k = _leaf_cull_kernels()
    vals = wp.zeros((n_rec, 5), dtype=float)
    trial_of = np.full(n_rec, 0, np.int32)
    tie_idx = np.flatnonzero(tie)
    tie_idx = tie_idx[np.unique(j[tie_idx], return_index=True)[1]]  # one trial per receiver
    trial_of[j[tie_idx]] = tie_idx
    r = j[tie_idx]  # the tied receiver passes every other test by far: inside the box and edges, behind the plane
    box[tie_idx] = np.stack([xy[r, 0] - 0.5, xy[r, 0] + 0.5, xy[r, 1] - 0.5, xy[r, 1] + 0.5], 1)
    edges[tie_idx, :, 2] = 0.5 - (edges[tie_idx, :, 0] * xy[r, None, 0] + edges[tie_idx, :, 1] * xy[r, None, 1])
    side[tie_idx] = -np.sign(np.einsum("ij,ij->i", normal[tie_idx].astype(np.float64), pos[r] - o[tie_idx]))
    wp.launch(values_k, dim=n_rec, inputs=[wp.array(xy, dtype=wp.vec2), wp.array(pos, dtype=wp.vec3),
              wp.array(trial_of, dtype=wp.int32), wp.array(edges, dtype=wp.vec4), wp.array(normal, dtype=wp.vec3),
              wp.array(o, dtype=wp.vec3), wp.array(side, dtype=float)], outputs=[vals])
    v = vals.numpy()
    for t in tie_idx:
        r = j[t]
        shadowed[r] = 0
        what = rng.integers(0, 3)
        if what == 0:  # one edge's margin at its value: ``v < -margin`` false, barely
            e = rng.integers(0, 4)
            edges[t, e, 3] = -v[r, e]
            flags[t, 0] = 1
        elif what == 1:  # the plane's margin at its value: ``s > margin`` false, barely
            margin[t] = v[r, 4]
            flags[t, 1] = 1
        else:  # a box side through the receiver
            box[t, rng.integers(0, 4)] = xy[r, rng.integers(0, 2)]
            flags[t, 0] = 1
    got = wp.zeros(trials, dtype=wp.int32)
    want = wp.zeros(trials, dtype=wp.int32)
    got_span = wp.zeros(trials, dtype=wp.uint64)
    wp.launch(compare_k, dim=trials,
              inputs=[wp.array(xy, dtype=wp.vec2), wp.array(pos, dtype=wp.vec3), wp.array(shadowed, dtype=wp.int32),
                      wp.array(start, dtype=wp.int32), wp.array(count, dtype=wp.int32), wp.array(box, dtype=wp.vec4),
                      wp.array(edges, dtype=wp.vec4), wp.array(normal, dtype=wp.vec3), wp.array(o, dtype=wp.vec3),
                      wp.array(side, dtype=float), wp.array(margin, dtype=float), wp.array(flags, dtype=wp.vec2i)],
              outputs=[got, want, got_span])
    got, want = got.numpy(), want.numpy()
    bad = np.flatnonzero(got != want)
    assert not len(bad), f"{len(bad)} of {trials} trials differ, first {bad[:5]}: {got[bad[:5]]} vs {want[bad[:5]]}"
    # the span's wide passes on the same ties: bits, culled count, and one run (of at most LANES) empty or not
    span = got_span.numpy()
    span_want = ((want & 0xFFFF).astype(np.uint64) | ((want >> 16).astype(np.uint64) << np.uint64(48))
                 | ((want & 0xFFFF) == 0).astype(np.uint64) << np.uint64(56))
    bad = np.flatnonzero(span != span_want)
    assert not len(bad), f"span: {len(bad)} of {trials} trials differ, first {bad[:5]}"
    kept, culled = want & 0xFFFF, want >> 16
    assert np.count_nonzero(kept) > trials // 4 and np.count_nonzero(culled) > trials // 4
    assert np.count_nonzero(kept[tie_idx]) > len(tie_idx) // 2  # the tied receivers mostly kept (not culled)


def test_vector_node_edge_test_equals_the_scalar_one(rng):
    """The node decision's four edges at once (``simd.edge_class``) give, bit for bit, the scalar
    loop's answer (cull, inside, neither) on random rectangles and edges, never-culling edges
    (``casters._NOOP_EDGE``) and sliver edges (``(0, 0, 0, 1)``), and on ties: a margin set exactly
    to a least or greatest value the scalar code computed (a ``<`` for a ``<=``, or one rounding
    of difference, changes the answer)."""
    import warp as wp

    from warpshadow.afsm.simd import _edge_range, edge_class, edge_class_scalar

    @wp.kernel(enable_backward=False, module="unique")
    def ranges(rect: wp.array[wp.vec4], edges: wp.array2d[wp.vec4], out: wp.array2d[wp.vec2]):
        t, k = wp.tid()
        out[t, k] = _edge_range(edges[t, k], rect[t])

    @wp.kernel(enable_backward=False, module="unique")
    def compare(rect: wp.array[wp.vec4], edges: wp.array2d[wp.vec4], got: wp.array[wp.int32], want: wp.array[wp.int32]):
        t = wp.tid()
        e0, e1, e2, e3 = edges[t, 0], edges[t, 1], edges[t, 2], edges[t, 3]
        got[t] = edge_class(rect[t], wp.vec4(e0[0], e1[0], e2[0], e3[0]), wp.vec4(e0[1], e1[1], e2[1], e3[1]),
                            wp.vec4(e0[2], e1[2], e2[2], e3[2]), wp.vec4(e0[3], e1[3], e2[3], e3[3]))
        want[t] = edge_class_scalar(rect[t], e0, e1, e2, e3)

    trials = 6000
    lo = rng.uniform(-1, 1, (trials, 2))
    size = rng.uniform(0, 0.3, (trials, 2)) * (rng.random((trials, 1)) < 0.9)  # some rectangles are points
    rect = np.stack([lo[:, 0], lo[:, 0] + size[:, 0], lo[:, 1], lo[:, 1] + size[:, 1]], 1).astype(np.float32)
    ang = rng.uniform(0, 2 * np.pi, (trials, 4))
    edges = np.stack([np.cos(ang), np.sin(ang), rng.uniform(-0.3, 1.5, (trials, 4)),
                      rng.uniform(1e-6, 1e-2, (trials, 4))], -1).astype(np.float32)
    edges[::7, 3] = (0.0, 0.0, 1.0e30, 0.0)  # a triangle's unused fourth edge
    edges[::11, 0] = (0.0, 0.0, 0.0, 1.0)  # a sliver's edge
    edges[::13, 1, 0] = 0.0  # an axis-parallel edge (the select's other side)
    tie = np.flatnonzero(np.arange(trials) % 3 == 0)
    k = rng.integers(0, 4, len(tie))
    on_lo = rng.random(len(tie)) < 0.5
    edges[tie, :, 2] = np.where(np.arange(4) == k[:, None], edges[tie, :, 2], 2.0)  # the others: inside by far
    v2 = wp.zeros((trials, 4), dtype=wp.vec2)
    wp.launch(ranges, dim=(trials, 4), inputs=[wp.array(rect, dtype=wp.vec4), wp.array(edges, dtype=wp.vec4)], outputs=[v2])
    v = v2.numpy()
    edges[tie, k, 3] = np.where(on_lo, v[tie, k, 0], -v[tie, k, 1])  # lo == margin, or hi == -margin
    got = wp.zeros(trials, dtype=wp.int32)
    want = wp.zeros(trials, dtype=wp.int32)
    wp.launch(compare, dim=trials, inputs=[wp.array(rect, dtype=wp.vec4), wp.array(edges, dtype=wp.vec4)], outputs=[got, want])
    got, want = got.numpy(), want.numpy()
    assert np.array_equal(got, want), f"{np.count_nonzero(got != want)} of {trials} differ"
    assert all(np.count_nonzero(want == c) > trials // 20 for c in (0, 1, 2)), np.bincount(want)
    hi_ties = tie[~on_lo]
    assert np.count_nonzero(want[hi_ties] != 1) > len(hi_ties) // 3  # at hi == -margin: not culled, barely


def test_vector_projection_equals_the_scalar_one(rng):
    """The receivers' projection in float64 vectors (``simd.project_lanes``, inside
    ``forest.project_receivers_kernel``) gives, bit for bit, the scalar ``forest._project_receiver``'s
    keys and image-plane points: cube faces and an orthographic plane, with and without the index in
    the keys, block ends that leave a scalar tail, and ties: receivers on the cube's diagonals (two or
    three faces tie on depth: the first wins), at the light (no face: the largest key, no point
    written), on a face's edge, and outside the quantized range (clamped both ways)."""
    import warp as wp

    from warpshadow.afsm import forest
    from warpshadow.afsm.method import _faces

    @wp.kernel(enable_backward=False, module="unique")
    def scalar(positions: wp.array[wp.vec3], origin: wp.vec3d, frames: wp.array[wp.mat33d], ortho: int, lo: wp.vec2d,
               inv_span: wp.vec2d, shift: wp.uint64, key: wp.array[wp.uint64], xy: wp.array[wp.vec2]):
        forest._project_receiver(wp.tid(), positions, origin, frames, ortho, lo, inv_span, shift, key, xy)

    n = 4 * forest.BLOCK + 13  # the last block ends with a tail shorter than a vector
    origin = np.array([0.31, 2.7, -0.13], np.float32).astype(np.float64)  # a receiver can sit on it exactly
    p = rng.normal(size=(n, 3)) * rng.choice([1e-3, 1.0, 30.0], (n, 1))
    k = np.arange(0, n, 5)
    p[k] = rng.choice([-1.0, 1.0], (len(k), 3)) * rng.uniform(0.1, 3, (len(k), 1))  # |x| = |y| = |z|
    p[k[::2], rng.integers(0, 3)] *= 0.5  # two axes tie
    p[np.arange(3, n, 17)] = 0.0  # at the light
    p[np.arange(4, n, 19), 0] = 0.0  # on a face's edge for some frames
    pos = (p + origin).astype(np.float32)
    pos[np.arange(3, n, 17)] = origin
    for light in (ws.PointLight(position=tuple(origin)), ws.SpotLight(position=tuple(origin), direction=(0.2, -1.0, 0.1),
                  cone_angle_deg=40.0), ws.DirectionalLight(direction=(0.23, -1.0, 0.41))):
        frames, ortho = _faces(light)
        o = np.zeros(3) if ortho else origin
        lo = np.array([-0.7, -1.3]) if ortho else np.array([-1.0, -1.0])
        span = np.array([1.9, 2.2]) if ortho else np.array([2.0, 2.0])  # orthographic: some points outside
        for shift in (21, 0):
            got, want = {}, {}
            for out, kernel in ((got, forest.project_receivers_kernel), (want, scalar)):
                key = wp.array(np.full(n, 7, np.uint64), dtype=wp.uint64)
                xy = wp.array(np.full((n, 2), 0.25, np.float32), dtype=wp.vec2)
                args = [wp.array(pos, dtype=wp.vec3), wp.vec3d(*o), wp.array(frames, dtype=wp.mat33d), int(ortho),
                        wp.vec2d(*lo), wp.vec2d(*(1.0 / span)), wp.uint64(shift)]
                if kernel is scalar:
                    wp.launch(kernel, dim=n, inputs=args, outputs=[key, xy])
                else:
                    wp.launch(kernel, dim=-(-n // forest.BLOCK), inputs=[0, *args], outputs=[key, xy])
                out["key"], out["xy"] = key.numpy(), xy.numpy()
            assert np.array_equal(got["key"], want["key"]), (type(light).__name__, shift)
            assert np.array_equal(got["xy"].view(np.uint32), want["xy"].view(np.uint32)), (type(light).__name__, shift)
            keys = want["key"] >> np.uint64(shift)
            if not ortho:
                assert np.count_nonzero(want["key"] == np.uint64(0xFFFFFFFFFFFFFFFF)) >= n // 17
                faces = keys[want["key"] != np.uint64(0xFFFFFFFFFFFFFFFF)] >> np.uint64(32)
                assert len(np.unique(faces)) == 6
            else:
                u = (want["xy"] - lo) / span  # points clamped below and above on both axes
                assert all(np.count_nonzero(u[:, a] < 0) > 10 and np.count_nonzero(u[:, a] > 1) > 10 for a in (0, 1))


def test_vector_leaf_bounds_equal_the_scalar_ones(rng):
    """A leaf's bounds made 8 receivers at a time (``simd.leaf_bounds_lanes`` in
    ``forest.leaf_bounds_kernel``) are the scalar loop's, bit for bit: leaves of 1 to 70 receivers
    (runs shorter than a vector, an overlapping last run), repeated values, and the cases where
    the order of the loop decides: bounds at ``-0`` and ``+0`` (both in one leaf) and NaNs."""
    import warp as wp

    from warpshadow.afsm import forest

    @wp.kernel(enable_backward=False, module="unique")
    def scalar(leaves: wp.array[wp.int32], span: wp.array[wp.vec2i], xy: wp.array[wp.vec2], positions: wp.array[wp.vec3],
               rect: wp.array[wp.vec4], lower: wp.array[wp.vec3], upper: wp.array[wp.vec3]):
        node = leaves[wp.tid()]
        r = span[node]
        a = xy[r[0]]
        box = wp.vec4(a[0], a[0], a[1], a[1])
        lo = positions[r[0]]
        hi = lo
        for i in range(r[0], r[1]):
            a = xy[i]
            box = wp.vec4(wp.min(box[0], a[0]), wp.max(box[1], a[0]), wp.min(box[2], a[1]), wp.max(box[3], a[1]))
            lo = wp.min(lo, positions[i])
            hi = wp.max(hi, positions[i])
        rect[node] = box
        lower[node] = lo
        upper[node] = hi

    sizes = np.concatenate([np.arange(1, 71), rng.integers(1, 70, 300)])
    ends = np.cumsum(sizes)
    span = np.stack([ends - sizes, ends], 1).astype(np.int32)
    n = int(ends[-1])
    xy = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    pos = rng.uniform(-3, 3, (n, 3)).astype(np.float32)
    pick = lambda frac: rng.random(n) < frac  # noqa: E731
    xy[pick(0.05)] = xy[0]  # repeated values
    pos[:, 1] = np.abs(pos[:, 1])
    pos[pick(0.3), 1] = 0.0  # a ground at y = 0: +0 and -0 in one leaf, and bounds at zero
    pos[pick(0.3), 1] = -0.0
    pos[pick(0.1), 1] = 1.5
    xy[pick(0.02), 0] = np.nan
    pos[pick(0.02), 2] = np.nan
    leaves = rng.permutation(len(span)).astype(np.int32)  # leaves not in node order
    out = {}
    for name in ("vector", "scalar"):
        arrays = [wp.array(np.full((len(span), k), 9.0, np.float32), dtype=t) for k, t in ((4, wp.vec4), (3, wp.vec3), (3, wp.vec3))]
        args = [wp.array(leaves, dtype=wp.int32), wp.array(span, dtype=wp.vec2i), wp.array(xy, dtype=wp.vec2),
                wp.array(pos, dtype=wp.vec3)]
        if name == "vector":
            wp.launch(forest.leaf_bounds_kernel, dim=len(leaves), inputs=[0, *args], outputs=arrays)
        else:
            wp.launch(scalar, dim=len(leaves), inputs=args, outputs=arrays)
        out[name] = np.concatenate([a.numpy() for a in arrays], 1)
    assert np.array_equal(out["vector"].view(np.uint32), out["scalar"].view(np.uint32))
    lower_y = out["scalar"][:, 5]
    assert np.count_nonzero((lower_y == 0) & np.signbit(lower_y)) and np.count_nonzero((lower_y == 0) & ~np.signbit(lower_y))
    assert np.count_nonzero((out["scalar"][:, 0] != 0) & (sizes >= 8)) > 300  # bounds the vectors make


def test_vector_leaf_span_equals_runs_of_the_scalar_receiver_test(rng):
    """The cull of up to ``simd.SPAN`` receivers in one call (``simd.leaf_cull_span``, the
    rasterizer's) packs, bit for bit, what the scalar receiver test says run by run: the kept
    receivers' bits, how many live ones were culled, and how many runs of ``LANES`` kept none;
    spans of every length (partial last runs, spans ending at the arrays' end), shadowed receivers,
    bounded or not, the light sure of its side or not. (The cull of each run is the vector code
    that ``test_vector_leaf_cull_equals_the_scalar_receiver_test`` checks on ties.) The same for
    ``simd.leaf_cull_caster``, which reads the caster from tables as the rasterizer's (its values
    in face 1, other values in face 0 and in the other vertices, so a wrong index changes bits)."""
    import warp as wp

    from warpshadow.afsm.simd import LANES, SPAN, leaf_cull_caster, leaf_cull_span, receiver_out

    @wp.kernel(enable_backward=False, module="unique")
    def compare(xy: wp.array[wp.vec2], positions: wp.array[wp.vec3], shadowed: wp.array[wp.int32],
                start: wp.array[wp.int32], count: wp.array[wp.int32], box: wp.array[wp.vec4], edges: wp.array2d[wp.vec4],
                normal: wp.array[wp.vec3], o: wp.array[wp.vec3], side: wp.array[float], margin: wp.array[float],
                flags: wp.array[wp.vec2i], table_box: wp.array2d[wp.vec4], table_edges: wp.array3d[wp.vec4],
                table_verts: wp.array[wp.vec3], got: wp.array[wp.uint64], got_table: wp.array[wp.uint64],
                want: wp.array[wp.uint64]):
        t = wp.tid()
        g = start[t]
        n = count[t]
        got[t] = leaf_cull_span(xy, positions, shadowed, g, n, box[t], edges[t, 0], edges[t, 1], edges[t, 2],
                                edges[t, 3], normal[t], o[t], side[t], margin[t], flags[t][0], flags[t][1])
        got_table[t] = leaf_cull_caster(xy, positions, shadowed, g, n, table_box, table_edges, normal, table_verts, 1, t,
                                        side[t], margin[t], flags[t][0], flags[t][1])
        keep = wp.uint64(0)
        culled = wp.uint64(0)
        empty = wp.uint64(0)
        run = wp.uint64(0)
        for k in range(n):
            i = g + k
            out = receiver_out(xy[i], positions[i], box[t], edges[t, 0], edges[t, 1], edges[t, 2], edges[t, 3],
                               normal[t], o[t], side[t], margin[t], flags[t][0], flags[t][1])
            live = int(shadowed[i] == 0)
            culled += wp.uint64(live & out)
            bit = wp.uint64(live & (1 - out))
            keep = keep | (bit << wp.uint64(k))
            run = run | bit
            if k % LANES == LANES - 1 or k == n - 1:
                if run == wp.uint64(0):
                    empty += wp.uint64(1)
                run = wp.uint64(0)
        want[t] = keep | (culled << wp.uint64(48)) | (empty << wp.uint64(56))

    n_rec, trials = 4096, 3000
    xy = rng.uniform(-1, 1, (n_rec, 2)).astype(np.float32)
    pos = rng.uniform(-2, 2, (n_rec, 3)).astype(np.float32)
    shadowed = (rng.random(n_rec) < 0.15).astype(np.int32)
    count = rng.integers(1, SPAN + 1, trials).astype(np.int32)
    start = rng.integers(0, n_rec - SPAN, trials).astype(np.int32)
    start[-60:] = n_rec - count[-60:]  # spans that end at the last receiver
    centre = rng.uniform(-0.8, 0.8, (trials, 2))
    half = rng.uniform(0.05, 1.0, (trials, 2))
    box = np.stack([centre[:, 0] - half[:, 0], centre[:, 0] + half[:, 0], centre[:, 1] - half[:, 1],
                    centre[:, 1] + half[:, 1]], 1).astype(np.float32)
    ang = rng.uniform(0, 2 * np.pi, (trials, 4))
    edges = np.stack([np.cos(ang), np.sin(ang), rng.uniform(0.0, 1.5, (trials, 4)),
                      rng.uniform(1e-6, 1e-2, (trials, 4))], -1).astype(np.float32)
    normal = rng.normal(size=(trials, 3)).astype(np.float32)
    flags = rng.integers(0, 2, (trials, 2)).astype(np.int32)
    flags[: trials // 2] = 1
    o = rng.uniform(-1, 1, (trials, 3)).astype(np.float32)
    table_box = np.stack([box[rng.permutation(trials)], box])
    table_edges = np.stack([edges[rng.permutation(trials)], edges])
    table_verts = rng.uniform(-1, 1, (trials, 3, 3)).astype(np.float32)
    table_verts[:, 0] = o
    got = wp.zeros(trials, dtype=wp.uint64)
    got_table = wp.zeros(trials, dtype=wp.uint64)
    want = wp.zeros(trials, dtype=wp.uint64)
    wp.launch(compare, dim=trials,
              inputs=[wp.array(xy, dtype=wp.vec2), wp.array(pos, dtype=wp.vec3), wp.array(shadowed, dtype=wp.int32),
                      wp.array(start, dtype=wp.int32), wp.array(count, dtype=wp.int32), wp.array(box, dtype=wp.vec4),
                      wp.array(edges, dtype=wp.vec4), wp.array(normal, dtype=wp.vec3), wp.array(o, dtype=wp.vec3),
                      wp.array(rng.choice([-1.0, 1.0], trials).astype(np.float32), dtype=float),
                      wp.array(rng.uniform(1e-6, 1e-2, trials).astype(np.float32), dtype=float),
                      wp.array(flags, dtype=wp.vec2i), wp.array(table_box, dtype=wp.vec4),
                      wp.array(table_edges, dtype=wp.vec4), wp.array(table_verts.reshape(-1, 3), dtype=wp.vec3)],
              outputs=[got, got_table, want])
    got, got_table, want = got.numpy(), got_table.numpy(), want.numpy()
    for res in (got, got_table):
        bad = np.flatnonzero(res != want)
        assert not len(bad), f"{len(bad)} of {trials} trials differ, first {bad[:5]}: {res[bad[:5]]} vs {want[bad[:5]]}"
    kept = want & np.uint64((1 << 48) - 1)
    empty = want >> np.uint64(56)
    assert np.count_nonzero(kept >> np.uint64(32)) > trials // 10  # receivers kept past the first 32
    assert np.count_nonzero(empty) > trials // 4 and np.count_nonzero(kept) > trials // 4
