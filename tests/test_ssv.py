"""Soft shadow volumes: blocked_bits equal to raycast for both structures, depth complexity equal
to a brute-force count, piercing and touching geometry, and the BSP's lists against the hemicube's."""

import numpy as np
import pytest

import warpshadow as ws
from warpshadow.raycast import raycast
from warpshadow.ssv import SsvConfig, ssv
from helpers import icosphere, merge, quad, random_soup

STRUCTURES = ("bsp", "hemicube")
GROUND = quad([(-4, 0, -4), (-4, 0, 4), (4, 0, 4), (4, 0, -4)])
RECT = ws.RectLight(center=(0.2, 4.0, 0.1), normal=(0, -1, 0), width=1.5, height=1.0)
DISK = ws.DiskLight(center=(-0.3, 3.5, 0.2), normal=(0.1, -1, 0.05), radius=0.6)


def _lift(part, dy):
    p, i = part
    p = np.asarray(p, np.float32).copy()
    p[:, 1] += dy
    return p, i


def _check(scene, rec, light, m, structure, *, min_shadow=10):
    res = ssv(scene, rec, light, samples=m, seed=3, config=SsvConfig(structure=structure))
    ref = raycast(scene, rec, light, samples=m, seed=3)
    bad = np.count_nonzero(np.any(res.blocked_bits != ref.blocked_bits, axis=1))
    assert bad == 0, f"{structure}, M={m}: {bad} of {len(rec)} receivers differ " \
                     f"(fallbacks {res.counters['ssv/fallback receivers']})"
    assert np.array_equal(res.visibility, ref.visibility)
    if m > 1:
        assert np.count_nonzero(ref.visibility < 1) >= min_shadow
    return res


def _camera_receivers(scene, w=48, h=36):
    cam = ws.Camera(position=(0.7, 6.5, 4.5), target=(0.0, 0.4, 0.0), fov_y_deg=55)
    return ws.receivers_from_camera(scene, cam, w, h)


@pytest.fixture(scope="module")
def soup_scene():
    rng = np.random.default_rng(1)
    return ws.Scene.from_arrays(*merge(GROUND, _lift(random_soup(rng, 60, spread=1.5, size=0.5), 1.5)))


@pytest.fixture(scope="module")
def sphere_scene():
    """A closed sphere and a closed box-ish blob over the ground: silhouettes of weight 2."""
    return ws.Scene.from_arrays(*merge(GROUND, icosphere(2, radius=0.8, center=(0.3, 1.4, -0.2)),
                                       icosphere(1, radius=0.4, center=(-1.2, 0.8, 0.9))))


@pytest.mark.parametrize("structure", STRUCTURES)
@pytest.mark.parametrize("m", [1, 32, 33, 256, 1100])  # 1100: past MAX_M, unbucketed
def test_open_soup_equals_raycast(soup_scene, structure, m):
    _check(soup_scene, _camera_receivers(soup_scene), RECT, m, structure)


SPHERE = ws.SphereLight(center=(0.1, 3.6, -0.1), radius=0.5)


@pytest.mark.parametrize("structure", STRUCTURES)
@pytest.mark.parametrize("light", [RECT, DISK, SPHERE], ids=["rect", "disk", "sphere"])
def test_closed_meshes_equal_raycast(sphere_scene, structure, light):
    res = _check(sphere_scene, _camera_receivers(sphere_scene), light, 64, structure)
    assert res.counters["ssv/silhouette edges"] > 0 and res.counters["ssv/reference rays"] > 0


@pytest.mark.parametrize("structure", STRUCTURES)
def test_non_manifold_edges_equal_raycast(structure):
    """Three and four triangles on one edge (a fin fan), and a doubled triangle."""
    a, b = np.array([-0.8, 1.5, 0.0]), np.array([0.8, 1.6, 0.1])
    fan = []
    for k, ang in enumerate(np.linspace(0.3, 2.8, 4)):
        c = 0.5 * (a + b) + 0.7 * np.array([np.cos(ang), 0.2 * k - 0.3, np.sin(ang)])
        fan.append(np.array([a, b, c], np.float32))
    tri = np.array([[-1.5, 1.0, -1.0], [-0.5, 1.1, -1.2], [-1.0, 1.2, -0.3]], np.float32)
    pts = np.concatenate(fan + [tri, tri])
    scene = ws.Scene.from_arrays(*merge(GROUND, (pts, np.arange(len(pts), dtype=np.int32).reshape(-1, 3))))
    _check(scene, _camera_receivers(scene), RECT, 64, structure)


@pytest.mark.parametrize("name, light_path, m", [("cornell", "/World/CeilingLight", 64),
                                                 ("city", "/World/SkyDisk", 33)])
def test_usd_scenes_with_their_area_lights(sample_scene, name, light_path, m):
    scene = sample_scene(name)
    rec = ws.receivers_from_camera(scene, scene.cameras["/World/Camera"], 48, 36)
    for structure in STRUCTURES:
        _check(scene, rec, scene.lights[light_path], m, structure)


def test_tree_with_a_small_disk_at_its_lamp(sample_scene):
    scene = sample_scene("tree")
    lamp = scene.lights["/World/Lamp"]
    light = ws.DiskLight(center=lamp.position, normal=(0.0, -1.0, 0.0), radius=0.02 * scene.scale)
    rec = ws.receivers_from_camera(scene, scene.cameras["/World/Camera"], 40, 30)
    _check(scene, rec, light, 32, "bsp")


def _brute_depth(scene, points, samples):
    """``(N, M)`` triangles crossed by each open segment, float64 (generic positions only)."""
    tri = scene.points[scene.indices].astype(np.float64)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    out = np.zeros((len(points), len(samples)), np.int64)
    for j, s in enumerate(samples.astype(np.float64)):
        p = points.astype(np.float64)
        d = s[None, :] - p
        e1, e2 = b - a, c - a
        h = np.cross(d[:, None, :], e2[None])
        det = np.einsum("tj,ntj->nt", e1, h)
        with np.errstate(divide="ignore", invalid="ignore"):
            f = 1.0 / det
            q = p[:, None, :] - a[None]
            u = f * np.einsum("ntj,ntj->nt", q, h)
            qe = np.cross(q, e1[None])
            v = f * np.einsum("nj,ntj->nt", d, qe)
            t = f * np.einsum("tj,ntj->nt", e2, qe)
        hit = (u > 0) & (v > 0) & (u + v < 1) & (t > 0) & (t < 1)
        out[:, j] = hit.sum(axis=1)
    return out


@pytest.mark.parametrize("structure", STRUCTURES)
def test_depth_complexity_equals_a_brute_force_count(structure):
    """Two closed spheres stacked under the light: the ground below them is behind four surfaces."""
    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(2, radius=0.4, center=(0.2, 1.1, 0.1)),
                                        icosphere(2, radius=0.5, center=(0.2, 2.4, 0.1))))
    rec = _camera_receivers(scene, 24, 18)
    res = ssv(scene, rec, RECT, samples=32, seed=1, config=SsvConfig(structure=structure), _depth=True)
    pts = RECT.samples(32, 1)[:, :3].astype(np.float32)
    ref = _brute_depth(scene, rec.positions, pts)
    assert res.counters["ssv/fallback receivers"] == 0
    got = res.depth - res.depth[:, :1]
    want = ref - ref[:, :1]
    assert np.array_equal(got, want)
    assert np.all(ref % 2 == 0)  # closed meshes, outside them: crossed an even number of times
    assert ref.max() >= 4  # behind both spheres: the count itself, not just zero or not


@pytest.mark.parametrize("structure", STRUCTURES)
def test_geometry_piercing_and_touching_the_light(structure):
    """A blade through the light's rectangle, a plate touching its edge, a receiver grid right
    under the light: exact, the piercing triangles tested directly."""
    blade = (np.array([[0.0, 3.5, -0.3], [0.4, 4.5, -0.2], [0.3, 4.4, 0.4]], np.float32), np.array([[0, 1, 2]], np.int32))
    touch = quad([(0.95, 4.0, -0.5), (1.5, 3.6, -0.5), (1.5, 3.6, 0.5), (0.95, 4.0, 0.5)])
    scene = ws.Scene.from_arrays(*merge(GROUND, blade, touch, _lift(icosphere(1, radius=0.5), 1.5)))
    rec = _camera_receivers(scene)
    grid = np.stack(np.meshgrid(np.linspace(-1, 1, 9), [3.0], np.linspace(-1, 1, 9)), -1).reshape(-1, 3)
    res = _check(scene, rec, RECT, 64, structure)
    assert res.counters["ssv/direct triangles"] >= 1
    near = ws.Receivers.from_points(grid)
    _check(scene, near, RECT, 64, structure, min_shadow=1)


@pytest.mark.parametrize("structure", STRUCTURES)
def test_receivers_in_umbra_lit_and_close_to_casters(structure):
    plate = quad([(-2, 1.0, -2), (-2, 1.0, 2), (2, 1.0, 2), (2, 1.0, -2)])  # wide: full umbra under it
    scene = ws.Scene.from_arrays(*merge(GROUND, plate))
    under = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 5), [0.5, 0.999], np.linspace(-0.5, 0.5, 5)), -1).reshape(-1, 3)
    above = under + np.array([0.0, 1.0, 0.0])  # lit, some just above the plate
    rec = ws.Receivers.from_points(np.vstack([under, above]))
    res = ssv(scene, rec, RECT, samples=64, config=SsvConfig(structure=structure))
    assert np.all(res.visibility[:len(under)] == 0) and np.all(res.visibility[len(under):] == 1)
    assert "ssv/fallback receivers" in res.counters


def test_bsp_lists_are_shorter_than_the_hemicube_on_dense_geometry():
    """A large light over a dense sphere: a hemicube cell lists wedges at every distance."""
    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(3, radius=1.0, center=(0.0, 1.6, 0.0))))
    light = ws.RectLight(center=(0.0, 4.5, 0.0), normal=(0, -1, 0), width=3.0, height=3.0)
    rec = _camera_receivers(scene, 40, 30)
    bsp = _check(scene, rec, light, 32, "bsp")
    cube = _check(scene, rec, light, 32, "hemicube")
    assert bsp.counters["ssv/candidate wedges"] < cube.counters["ssv/candidate wedges"]


def test_receivers_one_by_one_equal_the_batch(soup_scene):
    rec = _camera_receivers(soup_scene, 16, 12)
    batch = ssv(soup_scene, rec, RECT, samples=32)
    for k in range(0, len(rec), 17):
        one = ssv(soup_scene, ws.Receivers.from_points(rec.positions[k:k + 1]), RECT, samples=32)
        assert np.array_equal(one.blocked_bits[0], batch.blocked_bits[k])


def test_method_ssv_and_errors(soup_scene):
    rec = _camera_receivers(soup_scene, 16, 12)
    res = ws.shadows(soup_scene, rec, RECT, method="ssv", samples=16)
    assert res.method == "ssv" and "ssv" in ws.available_methods()
    point = ws.shadows(soup_scene, rec, ws.PointLight(position=(0, 4, 0)), method="ssv")
    assert np.array_equal(point.visibility, raycast(soup_scene, rec, ws.PointLight(position=(0, 4, 0))).visibility)
    with pytest.raises(TypeError, match="SsvConfig"):
        ws.shadows(soup_scene, rec, RECT, method="ssv", config=object())
    for bad in ({"structure": "octree"}, {"leaf_edges": 0}, {"resolution": 0}, {"delta": 1.0}):
        with pytest.raises(ValueError):
            SsvConfig(**bad)
    with pytest.raises(ValueError, match="power of 2"):
        ssv(soup_scene, rec, RECT, config=SsvConfig(structure="hemicube", resolution=24))
    translucent = ws.Scene.from_arrays(soup_scene.points, soup_scene.indices,
                                       opacity=np.full(soup_scene.num_triangles, 0.5))
    with pytest.raises(ValueError, match="semi-transparent"):
        ssv(translucent, rec, RECT)
    with pytest.raises(ValueError):
        ssv(soup_scene, rec, RECT, samples=0)


def test_wedge_planes_hold_the_wedge(rng):
    """Points from which an edge overlaps the light (``x + t (q - x)``, ``x`` on the light, ``q`` on
    the edge, ``t >= 1``) lie behind the front and back planes (the light in front) and in front
    of the side planes, for every potential silhouette of a soup."""
    from warpshadow.ssv.wedges import edge_table

    tris = random_soup(rng, 40, spread=1.0, size=0.4)[0].reshape(-1, 3, 3)
    table = edge_table(tris, RECT, 10.0)
    assert len(table) > 50
    fb, sides = table.front_back, table.sides
    assert np.any(fb != 0) and np.any(sides != 0)
    x = RECT.samples(64, 5)[:, :3].astype(np.float64)
    a, b = table.a.astype(np.float64), table.b.astype(np.float64)
    for _ in range(20):
        lam = rng.uniform(0, 1, (len(a), 1))
        t = rng.uniform(1.0, 20.0, (len(a), 1))
        xs = x[rng.integers(0, len(x), len(a))]
        p = xs + t * (a + lam * (b - a) - xs)
        for k in range(2):
            f = np.einsum("ej,ej->e", fb[:, k, :3], p) + fb[:, k, 3]
            assert np.all(f <= 1e-9 * (1 + np.abs(p).max(1)))
            sd = np.einsum("ej,ej->e", sides[:, k, :3], p) + sides[:, k, 3]
            assert np.all(sd >= -1e-9 * (1 + np.abs(p).max(1)))
    # and the light's corners are in front of the front and back planes
    corners = RECT.polygon().astype(np.float64)
    vals = np.einsum("ekj,cj->ekc", fb[:, :, :3], corners) + fb[:, :, 3:4]
    assert np.all(vals >= -1e-9)


def test_hull_of_balls_test_never_misses(rng):
    """The BSP's culling test (the same Warp function) against a dense scan of the hull of two
    balls: it may keep a segment that misses, never drop one that meets."""
    from warpshadow.ssv.wedges import hull_of_balls_meets_segment

    k = 4000
    a = rng.normal(size=(k, 3)) * 3
    b = a + rng.normal(size=(k, 3))
    c1, r1 = rng.normal(size=(k, 3)), rng.uniform(0, 0.5, k)
    c2, r2 = np.array([0.0, 5.0, 0.0]), 1.0
    got = hull_of_balls_meets_segment(a, b, c1, r1, c2, r2)
    d = b - a
    gap = np.full(k, np.inf)
    for t in np.linspace(0.0, 1.0, 2001):
        c = c1 + t * (c2 - c1)
        s = np.clip(np.einsum("ij,ij->i", c - a, d) / np.einsum("ij,ij->i", d, d), 0, 1)
        gap = np.minimum(gap, np.linalg.norm(a + s[:, None] * d - c, axis=1) - (r1 + t * (r2 - r1)))
    assert not np.any((gap <= 0) & ~got)  # never drops a segment that meets the hull
    assert np.count_nonzero(got & (gap > 1e-3)) == 0 and 20 < np.count_nonzero(got) < k - 20
