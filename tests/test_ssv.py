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


def test_no_receivers_build_no_bvh_and_give_an_empty_result():
    """SSV with no receivers returns an empty answer and leaves raycast's casters and BVH (what its
    reference rays and fallbacks use) unbuilt: nothing is built where nothing is queried."""
    scene = ws.Scene.from_arrays(*merge(GROUND, _lift(icosphere(1, radius=0.5), 1.5)))
    res = ssv(scene, ws.Receivers.from_points(np.zeros((0, 3), np.float32)), RECT, samples=32)
    assert res.blocked_bits.shape == (0, 1) and res.visibility.shape == (0,)
    assert ("raycast casters", "cpu", True) not in scene._device_cache
    ssv(scene, ws.Receivers.from_points(np.array([[0.0, 0.01, 0.0]], np.float32)), RECT, samples=32)
    assert ("raycast casters", "cpu", True) in scene._device_cache  # a receiver: built (the key is right)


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


import warp as wp  # noqa: E402

from warpshadow.ssv.wedges import _gap, hull_search  # noqa: E402


@wp.func
def _full_search(a: wp.vec3d, d: wp.vec3d, c1: wp.vec3d, r1: wp.float64, c2: wp.vec3d, r2: wp.float64,
                 iterations: int) -> wp.float64:
    """The golden-section search as it was before it stopped early: every iteration, then its final
    margin ``best - slack`` (<= 0 is a meet)."""
    dd = wp.max(wp.dot(d, d), wp.float64(1.0e-300))
    phi = wp.float64(0.6180339887498949)
    lo = wp.float64(0.0)
    hi = wp.float64(1.0)
    x1 = hi - phi * (hi - lo)
    x2 = lo + phi * (hi - lo)
    f1 = _gap(a, d, dd, c1, r1, c2, r2, x1)
    f2 = _gap(a, d, dd, c1, r1, c2, r2, x2)
    for _ in range(iterations):
        if f1 < f2:
            hi = x2
            x2 = x1
            f2 = f1
            x1 = hi - phi * (hi - lo)
            f1 = _gap(a, d, dd, c1, r1, c2, r2, x1)
        else:
            lo = x1
            x1 = x2
            f1 = f2
            x2 = lo + phi * (hi - lo)
            f2 = _gap(a, d, dd, c1, r1, c2, r2, x2)
    best = wp.min(wp.min(f1, f2), wp.min(_gap(a, d, dd, c1, r1, c2, r2, wp.float64(0.0)),
                                         _gap(a, d, dd, c1, r1, c2, r2, wp.float64(1.0))))
    slack = (wp.length(c2 - c1) + wp.abs(r2 - r1)) * (hi - lo) + wp.float64(1.0e-12)
    return best - slack


@wp.kernel
def _search_pair_kernel(a: wp.array[wp.vec3d], b: wp.array[wp.vec3d], c1: wp.array[wp.vec3d],
                        r1: wp.array[wp.float64], c2: wp.vec3d, r2: wp.array[wp.float64], iterations: int,
                        got: wp.array[wp.int32], want: wp.array[wp.float64]):
    i = wp.tid()
    d = b[i] - a[i]
    got[i] = int(hull_search(a[i], d, c1[i], r1[i], c2, r2[i], iterations))
    want[i] = _full_search(a[i], d, c1[i], r1[i], c2, r2[i], iterations)


def test_hull_search_stops_early_with_the_full_searchs_answer(rng):
    """hull_search returns as soon as an iterate's gap is <= 0: the same answer as every iteration
    run out, on random pairs and on pairs moved (both radii grown alike, which lowers the gap by the
    same amount at every t) so that the gap's minimum lies just below or just above 0 and around the
    final slack, where a looser stopping rule would answer otherwise."""
    k = 4000
    a = rng.normal(size=(k, 3)) * 3
    b = a + rng.normal(size=(k, 3))
    c1, r1 = rng.normal(size=(k, 3)), rng.uniform(0, 0.5, k)
    c2 = np.array([0.0, 5.0, 0.0])
    d = b - a
    gap = np.full(k, np.inf)  # dense scan of the gap's minimum over t
    for t in np.linspace(0.0, 1.0, 4001):
        c = c1 + t * (c2 - c1)
        s = np.clip(np.einsum("ij,ij->i", c - a, d) / np.einsum("ij,ij->i", d, d), 0, 1)
        gap = np.minimum(gap, np.linalg.norm(a + s[:, None] * d - c, axis=1) - (r1 + t * (1.0 - r1)))
    offsets = np.array([1e-9, -1e-9, 1e-6, -1e-6, 1e-4, -1e-4, 3e-4, 6e-4, 1e-3, 2e-3, 1e-2])
    grow = np.where(np.arange(k) % 2 == 0, 0.0, gap - rng.choice(offsets, k))  # odd rows: min gap ~ offset
    ok = r1 + grow >= 0
    arrs = [wp.array(np.ascontiguousarray(v[ok]), dtype=wp.vec3d) for v in (a, b, c1)]
    n = int(ok.sum())
    got = wp.zeros(n, dtype=wp.int32)
    want = wp.zeros(n, dtype=wp.float64)
    answers = []
    for iterations in (0, 18, 30):
        wp.launch(_search_pair_kernel, n, inputs=[*arrs, wp.array(r1[ok] + grow[ok], dtype=wp.float64),
                                                 wp.vec3d(*c2), wp.array(1.0 + grow[ok], dtype=wp.float64),
                                                 iterations], outputs=[got, want], device="cpu")
        g, w = got.numpy().astype(bool), want.numpy()
        assert np.array_equal(g, w <= 0.0), iterations
        answers.append(w)
    w = np.concatenate(answers)
    # both answers, and final margins near 0 on either side (gaps that only the slack keeps)
    assert np.count_nonzero(w <= 0) > 100 and np.count_nonzero(w > 0) > 100
    assert np.count_nonzero((w > -1e-3) & (w <= 0)) > 20 and np.count_nonzero((w > 0) & (w < 1e-3)) > 20


# --- slivers, the kept structures, the kernel-built BSP --------------------------------------------


def _sliver_soup(rng, n_tri, *, spread=1.5, size=0.5, thin=1e-7):
    """Near-collinear triangles: the third corner on the segment of the other two, moved ``thin *
    size`` off it (then rounded to float32, which is most of the offset)."""
    a = rng.uniform(-spread, spread, (n_tri, 3))
    b = a + rng.uniform(-size, size, (n_tri, 3))
    off = rng.normal(size=(n_tri, 3))
    c = a + rng.uniform(0.2, 0.8, (n_tri, 1)) * (b - a) + thin * size * off / np.linalg.norm(off, axis=1, keepdims=True)
    pts = np.stack([a, b, c], 1).reshape(-1, 3).astype(np.float32)
    return pts, np.arange(3 * n_tri, dtype=np.int32).reshape(-1, 3)


@pytest.fixture(scope="module")
def sliver_scene():
    """Half slivers, half ordinary triangles, over the ground."""
    rng = np.random.default_rng(5)
    return ws.Scene.from_arrays(*merge(GROUND, _lift(_sliver_soup(rng, 60), 1.6),
                                       _lift(random_soup(rng, 60, spread=1.5, size=0.4), 1.6)))


@pytest.mark.parametrize("structure, whole", [("bsp", True), ("bsp", False), ("hemicube", True)])
def test_sliver_soup_equals_raycast_and_rarely_falls_back(sliver_scene, structure, whole):
    """A sliver's weight comes from its own plane (exact to a rounding however thin it is), so it
    is decided wherever the receiver is not on that plane: at most 0.5% of receivers fall back,
    whether the slivers go edge by edge or whole (a thin cone of three planes)."""
    rec = _camera_receivers(sliver_scene, 64, 48)
    res = ssv(sliver_scene, rec, RECT, samples=64, seed=3, config=SsvConfig(structure=structure, whole_triangles=whole))
    ref = raycast(sliver_scene, rec, RECT, samples=64, seed=3)
    assert np.array_equal(res.blocked_bits, ref.blocked_bits)
    c = res.counters
    if structure == "bsp" and whole:
        assert c["ssv/whole triangles"] > 5 * len(rec)
    else:
        assert c["ssv/whole triangles"] == 0 and c["ssv/silhouette edges"] > 10 * len(rec)
    assert c["ssv/fallback receivers"] / len(rec) <= 0.005


def test_receivers_on_a_sliver_plane_demote_it_and_stay_exact():
    """Receivers exactly on the planes of slivers (p on the triangle's plane: its weight is no
    sign), given one by one and together: the sliver is tested directly, nothing falls back."""
    rng = np.random.default_rng(9)
    pts, idx = _lift(_sliver_soup(rng, 30, size=0.6), 1.6)
    scene = ws.Scene.from_arrays(*merge(GROUND, (pts, idx), _lift(random_soup(rng, 30, spread=1.5, size=0.4), 1.6)))
    tri = pts[idx].astype(np.float64)
    # points on each sliver's plane (float32 rounding moves them off by about 1e-8, inside the band)
    on = tri[:, 0] + rng.uniform(-1.5, 1.5, (len(tri), 1)) * (tri[:, 1] - tri[:, 0]) - np.array([0.0, 0.6, 0.0])
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    on -= np.einsum("ij,ij->i", on - tri[:, 0], n)[:, None] * n
    rec = ws.Receivers.from_points(on.astype(np.float32))
    ref = raycast(scene, rec, RECT, samples=64)
    for structure in STRUCTURES:
        res = ssv(scene, rec, RECT, samples=64, config=SsvConfig(structure=structure))
        assert np.array_equal(res.blocked_bits, ref.blocked_bits)
        assert res.counters["ssv/fallback receivers"] <= 1
    for k in range(0, len(rec), 7):
        one = ssv(scene, ws.Receivers.from_points(rec.positions[k:k + 1]), RECT, samples=64)
        assert np.array_equal(one.blocked_bits[0], ref.blocked_bits[k])


def test_receivers_one_by_one_on_slivers(sliver_scene):
    rec = _camera_receivers(sliver_scene, 12, 9)
    ref = raycast(sliver_scene, rec, RECT, samples=32)
    for k in range(0, len(rec), 5):
        one = ssv(sliver_scene, ws.Receivers.from_points(rec.positions[k:k + 1]), RECT, samples=32)
        assert np.array_equal(one.blocked_bits[0], ref.blocked_bits[k])


@pytest.mark.parametrize("structure", STRUCTURES)
def test_a_second_call_builds_nothing_and_gives_the_same_bits(soup_scene, structure):
    """Same casters, light pose and receivers: a new sample count, seed or intensity only
    integrates; a new light pose or new receivers build again."""
    import dataclasses

    from warpshadow.ssv import cache

    cache.clear()
    cfg = SsvConfig(structure=structure)
    rec = _camera_receivers(soup_scene, 24, 18)
    first = ssv(soup_scene, rec, RECT, samples=32, config=cfg)
    assert first.counters["ssv/structure builds"] == 2  # the edge table and the BSP (hemicube)
    assert first.counters["ssv/node mask builds"] == int(structure == "bsp")  # the node tests' masks, kept with it
    again = ssv(soup_scene, rec, RECT, samples=32, config=cfg)
    assert again.counters["ssv/structure builds"] == 0 and again.counters["ssv/node mask builds"] == 0
    assert np.array_equal(again.blocked_bits, first.blocked_bits)
    brighter = dataclasses.replace(RECT, intensity=7.0)
    other = ssv(soup_scene, rec, brighter, samples=64, seed=5, config=cfg)
    assert other.counters["ssv/structure builds"] == 0 and other.counters["ssv/node mask builds"] == 0
    assert np.array_equal(other.blocked_bits, raycast(soup_scene, rec, RECT, samples=64, seed=5).blocked_bits)
    # the same content in a new Scene object is found too (keys are digests, not identities)
    copy = ws.Scene.from_arrays(soup_scene.points.copy(), soup_scene.indices.copy())
    assert ssv(copy, rec, RECT, samples=32, config=cfg).counters["ssv/structure builds"] == 0
    moved = dataclasses.replace(RECT, center=(0.25, 4.0, 0.1))
    assert ssv(soup_scene, rec, moved, samples=32, config=cfg).counters["ssv/structure builds"] == 2
    fewer = ws.Receivers.from_points(rec.positions[::2])
    assert ssv(soup_scene, fewer, RECT, samples=32, config=cfg).counters["ssv/structure builds"] == int(
        structure == "bsp")


def test_pipeline_reuses_the_structures_while_nothing_moves():
    """Frames with fixed receivers and light pose build nothing after the first; moving the
    casters builds again; every frame equals raycast."""
    from warpshadow.pipeline import ShadowPipeline
    from warpshadow.ssv import cache

    cache.clear()
    pts, idx = merge(GROUND, icosphere(2, radius=0.6, center=(0.0, 1.2, 0.0)))
    rec = _camera_receivers(ws.Scene.from_arrays(pts, idx), 20, 15)
    pipe = ShadowPipeline(ws.Scene.from_arrays(pts, idx), RECT, receivers=rec, method="ssv", samples=32)
    builds = []
    for f in range(3):
        moved = pts.astype(np.float64).copy()
        if f == 2:
            moved[len(GROUND[0]):] += (0.2, 0.0, 0.1)
        pipe.update(points=moved, light=RECT.__class__(**{**RECT.__dict__, "intensity": 1.0 + f}))
        frame = pipe.run()
        builds.append(frame.result.counters["ssv/structure builds"])
        ref = raycast(ws.Scene.from_arrays(moved, idx), rec, RECT, samples=32)
        assert np.array_equal(frame.result.blocked_bits, ref.blocked_bits)
    assert builds == [2, 0, 2]


def test_kernel_bsp_lists_hold_every_silhouette_and_fixed_weights_are_right(sphere_scene):
    """For every receiver: each edge with ``J != 0`` from it whose segment meets its light pyramid
    (brute force over the whole edge table, sampled along the edge) is in its leaf's list, and
    where the list says ``J`` is fixed, that ``J`` is the receiver's own."""
    from warpshadow.ssv.bsp import build_bsp
    from warpshadow.ssv.wedges import edge_table, light_bounds

    table = edge_table(sphere_scene.points[sphere_scene.indices], RECT, sphere_scene.scale)
    rec = _camera_receivers(sphere_scene, 32, 24)
    centre, radius, _ = light_bounds(RECT, 1e-5 * sphere_scene.scale)
    tree = build_bsp(rec.positions.astype(np.float64), table, centre, radius, leaf_edges=8, leaf_receivers=2)
    assert tree.depth > 3 and tree.certain > 0 and tree.bytes > 0
    start, end = tree.leaf_start.numpy(), tree.leaf_end.numpy()
    edges, jfix = tree.edges.numpy(), tree.jfix.numpy()
    p = rec.positions.astype(np.float64)
    side = np.einsum("kj,nj->nk", table.sil_plane[:, :3], p) + table.sil_plane[:, 3]  # (N, K)
    per_tri = -np.sign(side)
    j = np.stack([per_tri[:, table.tri_start[e]:table.tri_start[e + 1]].sum(1) for e in range(len(table))], 1)
    corners = RECT.polygon().astype(np.float64)
    lam = np.linspace(0, 1, 9)
    pieces = table.a[:, None, :] + lam[None, :, None] * (table.b - table.a)[:, None, :]  # (E, 9, 3)
    checked = 0
    for i in range(len(rec)):
        listed = set(edges[start[i]:end[i]].tolist())
        fixed = dict(zip(edges[start[i]:end[i]].tolist(), jfix[start[i]:end[i]].tolist()))
        # an edge point inside the pyramid: behind p's four side planes and before the light's plane
        rel = pieces - p[i]
        inside = np.ones(pieces.shape[:2], bool)
        for k in range(4):
            nk = -np.cross(corners[k] - p[i], corners[(k + 1) % 4] - p[i])  # inward (p below the light)
            inside &= np.einsum("epj,j->ep", rel, nk) >= 0
        inside &= pieces[..., 1] < RECT.center[1]
        needed = np.flatnonzero((j[i] != 0) & inside.any(1))
        assert set(needed.tolist()) <= listed
        for e, jf in fixed.items():
            if jf != 0:
                assert jf == j[i, e]
        checked += len(needed)
    assert checked > 100


@pytest.mark.parametrize("light", [RECT, DISK], ids=["rect", "disk"])
@pytest.mark.parametrize("leaf_receivers, ray_cost", [(1, 16.0), (8, 16.0), (20, 16.0), (8, 0.5)])
def test_node_tests_keep_what_each_receivers_loop_keeps(light, leaf_receivers, ray_cost):
    """A leaf's candidates tested for up to eight of its receivers at once (``node_tests``) against
    each receiver's own loop: the same bits (raycast's) and the same counts of candidates, of those
    in the pyramid, of silhouettes, whole triangles, box and sample tests and fallbacks, where
    receivers meet slivers (whole), loose and closed triangles (J fixed over a node or not), lie on
    a triangle's plane (demoted), in the air, on the light's plane (no pyramid) and above it (a triangle above the light too); leaves
    of one receiver, of eight and of up to twenty (several groups a leaf); a low ``ray_cost`` stops
    loops part way (the counts up to where they stop)."""
    rng = np.random.default_rng(23)
    sl_pts, sl_idx = _lift(_sliver_soup(rng, 25, size=0.6), 1.6)
    # upright triangles in the planes x = 0.5 and z = -0.25 (exact in float32) and receivers on those
    # planes below them: demoted
    upright = (np.array([[0.5, 1.5, -0.4], [0.5, 1.9, 0.2], [0.5, 1.6, 0.3], [-0.6, 1.5, -0.25], [0.2, 1.8, -0.25],
                         [-0.1, 1.4, -0.25]], np.float32), np.array([[0, 1, 2], [3, 4, 5]], np.int32))
    above = (np.array([[-0.3, 4.6, -0.3], [0.4, 4.7, -0.2], [0.0, 4.65, 0.4]], np.float32), np.array([[0, 1, 2]], np.int32))
    # a closed tetrahedron with a face in the plane x = 0.25 and receivers on that plane below it: the
    # face's edges each have a second triangle off the plane (J of +-1 from it), so the face is
    # demoted only where the node's weights leave such an edge to the loop
    tetra = (np.array([[0.25, 1.5, -1.0], [0.25, 1.9, -0.6], [0.25, 1.6, -0.5], [0.55, 1.7, -0.7]], np.float32),
             np.array([[0, 1, 2], [0, 3, 1], [1, 3, 2], [2, 3, 0]], np.int32))
    on = np.concatenate([np.stack([np.full(6, 0.5), np.linspace(0.2, 1.2, 6), np.linspace(-0.3, 0.2, 6)], 1),
                         np.stack([np.linspace(-0.5, 0.1, 6), np.linspace(0.2, 1.2, 6), np.full(6, -0.25)], 1),
                         np.stack([np.full(6, 0.25), np.linspace(0.2, 1.2, 6), np.linspace(-0.9, -0.6, 6)], 1)])
    scene = ws.Scene.from_arrays(*merge(GROUND, (sl_pts, sl_idx), _lift(random_soup(rng, 40, spread=1.5, size=0.4), 1.4),
                                        icosphere(2, radius=0.4, center=(0.4, 1.0, -0.3)), upright, above, tetra))
    centre = np.asarray(light.center, np.float64)
    t = np.linspace(-1.8, 1.8, 16)
    x, z = np.meshgrid(t, t)
    pts = np.concatenate([np.stack([x.ravel(), np.full(x.size, 1e-3), z.ravel()], 1), on,
                          rng.uniform([-2, 0.1, -2], [2, 3.0, 2], (40, 3)),
                          centre + rng.uniform([-1, 0.3, -1], [1, 0.8, 1], (8, 3)),
                          light.sample_points(8, seed=1).astype(np.float64)])
    rec = ws.Receivers.from_points(pts.astype(np.float32))
    ref = raycast(scene, rec, light, samples=64)
    got = {}
    for node_tests in (True, False):
        cfg = SsvConfig(node_tests=node_tests, leaf_receivers=leaf_receivers, ray_cost=ray_cost)
        res = ssv(scene, rec, light, samples=64, config=cfg)
        assert np.array_equal(res.blocked_bits, ref.blocked_bits)
        got[node_tests] = {k: v for k, v in res.counters.items() if k not in ("ssv/structure builds", "ssv/structure bytes",
                                                                              "ssv/node mask builds")}
        assert ("node tests" in res.timings) == node_tests
    assert got[True] == got[False]
    c = got[True]
    assert c["ssv/whole triangles"] > 0 and c["ssv/silhouette edges"] > (100 if ray_cost >= 1 else 0)
    assert c["ssv/candidates in pyramid"] < c["ssv/candidate wedges"] and c["ssv/demoted triangles"] > 0
    if ray_cost < 1:
        assert c["ssv/rays by cost"] > 20


def test_receivers_with_many_silhouettes_cast_rays_by_cost(soup_scene):
    """A low ``ray_cost`` sends every receiver with silhouettes to its shadow rays: the same
    bits, counted apart from the fallbacks."""
    rec = _camera_receivers(soup_scene, 16, 12)
    ref = raycast(soup_scene, rec, RECT, samples=64)
    every = ssv(soup_scene, rec, RECT, samples=64, config=SsvConfig(ray_cost=1e-3))
    never = ssv(soup_scene, rec, RECT, samples=64, config=SsvConfig(ray_cost=float("inf")))
    assert np.array_equal(every.blocked_bits, ref.blocked_bits) and np.array_equal(never.blocked_bits, ref.blocked_bits)
    assert every.counters["ssv/rays by cost"] > len(rec) // 2 and never.counters["ssv/rays by cost"] == 0
    assert every.counters["ssv/fallback receivers"] == 0
    with pytest.raises(ValueError, match="ray_cost"):
        SsvConfig(ray_cost=0.0)


def test_welding_through_the_index_buffer_gives_the_same_edge_table(sphere_scene):
    """Corners welded from the mesh's points (what ssv does) or from every corner: the same
    potential silhouettes with the same adjacency, as sets (the order of ids may differ)."""
    from warpshadow.ssv.wedges import edge_table, weld

    tris = sphere_scene.points[sphere_scene.indices]
    plain = edge_table(tris, RECT, sphere_scene.scale)
    welded = edge_table(tris, RECT, sphere_scene.scale, vertex_ids=weld(sphere_scene.points)[sphere_scene.indices])

    def edges(t):
        out = set()
        for e in range(len(t)):
            ends = tuple(sorted((tuple(t.a[e]), tuple(t.b[e]))))
            thirds = tuple(sorted(map(tuple, t.third[t.tri_start[e]:t.tri_start[e + 1]])))
            out.add((ends, thirds))
        return out

    assert len(plain) > 100 and edges(plain) == edges(welded)


def _pyramid_keeps(p, a, b, light, margin):
    """``(N, E)``: whether receiver ``p``'s own pyramid test (``integrate``) keeps edge ``a b``,
    in float64 over the same grown float32 polygon."""
    from warpshadow.ssv.ssv import _grown_poly
    from warpshadow.ssv.wedges import light_bounds

    poly = _grown_poly(light, margin, light_bounds(light, margin)[2]).astype(np.float64)
    c, nrm = np.asarray(light.center, np.float64), np.asarray(light.normal, np.float64)
    a, b = a.astype(np.float64), b.astype(np.float64)
    side = (p - c) @ nrm
    keep = np.ones((len(p), len(a)), bool)
    for i in np.flatnonzero(np.abs(side) > margin):
        s = np.sign(side[i])
        keep[i] &= ~(((a - c) @ (s * nrm) < -margin) & ((b - c) @ (s * nrm) < -margin))
        for q in range(len(poly)):
            n = -s * np.cross(poly[q] - p[i], poly[(q + 1) % len(poly)] - p[i])
            lim = margin * np.linalg.norm(n)
            keep[i] &= ~(((a - p[i]) @ n < -lim) & ((b - p[i]) @ n < -lim))
    return keep


@pytest.mark.parametrize("light", [RECT, DISK], ids=["rect", "disk"])
def test_shaft_cull_keeps_every_edge_a_receiver_keeps(sphere_scene, light):
    """The BSP's lists culled against each node's shaft to the light hold every edge that a
    receiver's own pyramid test keeps and that is a silhouette from it (brute force over the
    unculled lists); receivers below, above and on the light's plane; ssv with and without the
    cull gives the same bits and silhouettes."""
    from warpshadow.ssv.bsp import build_bsp
    from warpshadow.ssv.shaft import make_shaft
    from warpshadow.ssv.ssv import _grown_poly
    from warpshadow.ssv.wedges import edge_table, light_bounds

    table = edge_table(sphere_scene.points[sphere_scene.indices], light, sphere_scene.scale)
    cam = _camera_receivers(sphere_scene, 24, 18).positions
    rng = np.random.default_rng(5)
    extra = np.asarray(light.center) + rng.uniform(-1.2, 1.2, (120, 3)) * [1, 0, 1]
    extra[:40, 1] += 0.8  # above the light
    extra[40:80, 1] += rng.uniform(-2e-5, 2e-5, 40) * sphere_scene.scale  # on its plane, within the margin
    extra[80:, 1] -= rng.uniform(0.05, 0.3, 40)  # just below
    p = np.concatenate([cam, extra]).astype(np.float32).astype(np.float64)
    margin = 1e-5 * sphere_scene.scale
    centre, radius, poly = light_bounds(light, margin)
    shaft = make_shaft(_grown_poly(light, margin, poly), light.center, light.normal, margin)
    plain = build_bsp(p, table, centre, radius, leaf_edges=8, leaf_receivers=2)
    culled = build_bsp(p, table, centre, radius, leaf_edges=8, leaf_receivers=2, shaft=shaft)
    side = np.einsum("kj,nj->nk", table.sil_plane[:, :3], p) + table.sil_plane[:, 3]
    j = np.stack([-np.sign(side[:, table.tri_start[e]:table.tri_start[e + 1]]).sum(1) for e in range(len(table))], 1)
    keep = _pyramid_keeps(p, table.a, table.b, light, margin) & (j != 0)
    lists = [(t.leaf_start.numpy(), t.leaf_end.numpy(), t.edges.numpy()) for t in (plain, culled)]
    needed_total = 0
    for i in range(len(p)):
        before, after = (set(e[s[i]:t[i]].tolist()) for s, t, e in lists)
        needed = {e for e in before if keep[i, e]}
        assert needed <= after, f"receiver {i}: {sorted(needed - after)} dropped"
        needed_total += len(needed)
    assert needed_total > 50
    lengths = [int((t.leaf_end.numpy() - t.leaf_start.numpy()).sum()) for t in (plain, culled)]
    assert lengths[1] < lengths[0]  # the receivers' lists, summed
    rec = ws.Receivers.from_points(p.astype(np.float32), np.tile([0.0, 1.0, 0.0], (len(p), 1)))
    # the cull changes the counts the split rule reads, so the two trees may split apart and keep
    # different edges that no receiver needs; at 24 edges a leaf both split alike on this scene
    on = ssv(sphere_scene, rec, light, samples=64, config=SsvConfig(ray_cost=float("inf"), leaf_edges=24))
    off = ssv(sphere_scene, rec, light, samples=64,
              config=SsvConfig(ray_cost=float("inf"), shaft_cull=False, leaf_edges=24))
    ref = raycast(sphere_scene, rec, light, samples=64)
    assert np.array_equal(on.blocked_bits, ref.blocked_bits) and np.array_equal(off.blocked_bits, ref.blocked_bits)
    assert on.counters["ssv/silhouette edges"] == off.counters["ssv/silhouette edges"] > 0
    # M = 64: an edge's samples go straight, no boxes (simd.edge_direct)
    assert on.counters["ssv/box tests"] == 0
    assert on.counters["ssv/sample tests"] <= 64 * on.counters["ssv/silhouette edges"]


def test_isolated_triangles_are_marked_and_taken_whole(soup_scene, sphere_scene):
    """The edge table marks exactly the triangles none of whose edges another triangle shares
    (brute force over welded corners: a soup's, not a closed sphere's nor a strip's), each with
    one lead edge; ssv taking them whole or edge by edge gives raycast's bits, receivers given one
    by one too, with fewer box and sample tests whole."""
    from warpshadow.ssv.wedges import edge_table

    strip = (np.array([[-2, 1, -2], [-1, 1, -2], [-2, 1.1, -1], [-1, 1.1, -1]], np.float32),
             np.array([[0, 1, 2], [1, 3, 2]], np.int32))
    lone = (np.array([[1.5, 1.2, 1.5], [2.0, 1.3, 1.6], [1.7, 1.25, 2.1]], np.float32), np.array([[0, 1, 2]], np.int32))
    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(1, radius=0.4, center=(0.3, 1.0, 0.2)), strip, lone))
    table = edge_table(scene.points[scene.indices], RECT, scene.scale)
    tris = scene.points[scene.indices]
    keys = [tuple(sorted((tuple(t[k]), tuple(t[(k + 1) % 3])))) for t in tris for k in range(3)]
    uses = {}
    for key in keys:
        uses[key] = uses.get(key, 0) + 1
    lonely = {tuple(map(tuple, t)) for t, ks in zip(tris, np.reshape(keys, (len(tris), 3, 2, 3)).tolist())
              if all(uses[tuple(map(tuple, k))] == 1 for k in ks)}
    marked = {tuple(map(tuple, t)) for t in table.unit_tri}
    assert marked == lonely and len(marked) == 1  # the lone triangle; the ground quad and the strip share edges
    assert np.count_nonzero(table.unit >= 0) == 3 and np.count_nonzero(table.unit_lead) == 1
    assert table.unit[table.unit_lead][0] == 0

    rec = _camera_receivers(soup_scene, 32, 24)
    ref = raycast(soup_scene, rec, RECT, samples=64)
    whole = ssv(soup_scene, rec, RECT, samples=64, config=SsvConfig(ray_cost=float("inf")))
    edges = ssv(soup_scene, rec, RECT, samples=64, config=SsvConfig(ray_cost=float("inf"), whole_triangles=False))
    assert np.array_equal(whole.blocked_bits, ref.blocked_bits) and np.array_equal(edges.blocked_bits, ref.blocked_bits)
    assert whole.counters["ssv/whole triangles"] > len(rec) and edges.counters["ssv/whole triangles"] == 0
    def tests(res):  # an edge's region tests its runs of 16 sample by sample, a triangle's goes down to boxes of 4
        return res.counters["ssv/box tests"] + res.counters["ssv/sample tests"]

    assert tests(whole) < tests(edges)
    for k in range(0, len(rec), 23):
        one = ssv(soup_scene, ws.Receivers.from_points(rec.positions[k:k + 1]), RECT, samples=64)
        assert np.array_equal(one.blocked_bits[0], ref.blocked_bits[k])
    # where whole triangles cover the light from a receiver, nothing else is needed (no ray)
    pts, idx = _lift(random_soup(np.random.default_rng(2), 300, spread=1.0, size=0.6), 2.0)
    dense = ws.Scene.from_arrays(*merge(GROUND, (pts, idx)))
    g = np.stack(np.meshgrid(np.linspace(-1, 1, 10), np.linspace(-1, 1, 10)), -1).reshape(-1, 2)
    under = ws.Receivers.from_points(np.c_[g[:, 0], np.full(100, 1e-3), g[:, 1]].astype(np.float32))
    shut = ssv(dense, under, RECT, samples=64)
    ref = raycast(dense, under, RECT, samples=64)
    assert np.array_equal(shut.blocked_bits, ref.blocked_bits) and shut.counters["ssv/fallback receivers"] == 0
    assert np.count_nonzero(ref.visibility == 0) > 50 and shut.counters["ssv/reference rays"] < 50


def test_generated_soups_equal_raycast():
    """Property-based: generated soups (loose triangles, taken whole, sometimes beside a closed
    sphere and a strip of shared edges), a rect or disk light tilted at random, receivers on the
    ground, in the air, above the light and on its plane: SSV's bits are raycast's. Budget: the
    hypothesis profiles of ``tests/conftest.py`` (20 derandomized examples in CI)."""
    hyp = pytest.importorskip("hypothesis")
    st = hyp.strategies
    whole = []

    @hyp.given(seed=st.integers(0, 2**31 - 1), disk=st.booleans(), extra=st.booleans(),
               m=st.sampled_from([16, 64, 256]))
    def check(seed, disk, extra, m):
        rng = np.random.default_rng(seed)
        parts = [GROUND, _lift(random_soup(rng, int(rng.integers(5, 40)), spread=1.5,
                                           size=float(rng.uniform(0.1, 0.8))), float(rng.uniform(0.5, 2.5)))]
        if extra:
            parts += [icosphere(1, radius=0.3, center=tuple(rng.uniform([-1, 0.5, -1], [1, 2, 1]))),
                      (np.array([[-1, 1, 1], [0, 1.1, 1], [-1, 1.2, 2], [0, 1.3, 2]], np.float32),
                       np.array([[0, 1, 2], [1, 3, 2]], np.int32))]
        scene = ws.Scene.from_arrays(*merge(*parts))
        normal = np.array([0.0, -1.0, 0.0]) + rng.normal(scale=0.3, size=3)
        centre = (float(rng.uniform(-0.5, 0.5)), 3.5, float(rng.uniform(-0.5, 0.5)))
        light = (ws.DiskLight(center=centre, normal=tuple(normal), radius=float(rng.uniform(0.2, 1.0))) if disk else
                 ws.RectLight(center=centre, normal=tuple(normal), width=float(rng.uniform(0.3, 2.0)),
                              height=float(rng.uniform(0.3, 2.0))))
        pts = np.concatenate([rng.uniform([-2, 0.001, -2], [2, 0.001, 2], (40, 3)),
                              rng.uniform([-2, 0.1, -2], [2, 3.0, 2], (16, 3)),
                              np.asarray(centre) + rng.uniform([-1, 0.2, -1], [1, 0.6, 1], (4, 3)),
                              np.asarray(centre) + rng.uniform([-1, 0, -1], [1, 0, 1], (4, 3))])
        rec = ws.Receivers.from_points(pts.astype(np.float32))
        res = ssv(scene, rec, light, samples=m, seed=seed % 7)
        ref = raycast(scene, rec, light, samples=m, seed=seed % 7)
        hyp.note(f"counters {res.counters}")
        assert np.array_equal(res.blocked_bits, ref.blocked_bits)
        whole.append(res.counters["ssv/whole triangles"])

    check()
    assert sum(whole) > 0  # the cases took triangles whole


def test_samples_all_alike_with_silhouettes_match_the_oracle():
    """Receivers with silhouettes in their pyramid whose samples are all alike (a plate covers the
    light from them, a small sphere's silhouettes lie inside the pyramid: the reference ray is
    blocked, so every bit is set without a per-sample loop) and receivers partly shadowed by the
    sphere alone: bits equal the brute-force oracle's, given together and one by one."""
    from warpshadow.raycast import raycast_oracle

    plate = _lift(quad([(-2, 0, -2), (-2, 0, 2), (2, 0, 2), (2, 0, -2)]), 1.0)
    scene = ws.Scene.from_arrays(*merge(GROUND, plate, icosphere(2, radius=0.25, center=(0.3, 2.6, 0.0))))
    x = np.linspace(-0.5, 1.2, 18)
    below = np.stack([x, np.full_like(x, 1e-3), np.zeros_like(x)], 1)  # under the plate
    above = np.stack([x * 1.5, np.full_like(x, 1.2), np.full_like(x, 0.1)], 1)  # between the plate and the sphere
    pts = np.concatenate([below, above]).astype(np.float32)
    rec = ws.Receivers.from_points(pts, np.tile([0.0, 1.0, 0.0], (len(pts), 1)))
    m = 64
    ref = raycast_oracle(scene, rec, RECT, samples=m)
    res = ssv(scene, rec, RECT, samples=m)
    assert np.array_equal(res.blocked_bits, ref.blocked_bits)
    full = partial = 0
    for k in range(len(pts)):
        one = ssv(scene, ws.Receivers.from_points(pts[k:k + 1], rec.normals[k:k + 1]), RECT, samples=m)
        assert np.array_equal(one.blocked_bits[0], ref.blocked_bits[k])
        if one.counters["ssv/silhouette edges"] > 0 and one.counters["ssv/fallback receivers"] == 0:
            blocked = int(np.unpackbits(one.blocked_bits[0].view(np.uint8))[:m].sum())
            full += blocked == m
            partial += 0 < blocked < m
    assert full >= 3 and partial >= 3  # both kinds were met


@pytest.mark.parametrize("m", [64, 256])
def test_small_closed_blobs_under_a_large_light_equal_the_oracle(m):
    """Small closed icospheres under a light much larger than they are: their silhouettes' regions
    are thin wedges, so most runs of 16 samples they reach are straddled by two or three planes
    (the branch-free path of ``regions.make_over_samples``). Bits equal raycast's together and
    the brute-force oracle's receiver by receiver, with nothing falling back."""
    from warpshadow.raycast import raycast_oracle

    rng = np.random.default_rng(5)
    blobs = [icosphere(2, radius=float(rng.uniform(0.1, 0.2)), center=tuple(c))
             for c in rng.uniform([-1.2, 0.5, -1.2], [1.2, 1.5, 1.2], (6, 3))]
    scene = ws.Scene.from_arrays(*merge(GROUND, *blobs))
    light = ws.RectLight(center=(0.0, 3.5, 0.0), normal=(0, -1, 0), width=2.5, height=2.5)
    t = np.linspace(-1.5, 1.5, 14)
    x, z = np.meshgrid(t, t)
    pts = np.stack([x.ravel(), np.full(x.size, 1e-3), z.ravel()], 1).astype(np.float32)
    rec = ws.Receivers.from_points(pts, np.tile([0.0, 1.0, 0.0], (len(pts), 1)))
    res = ssv(scene, rec, light, samples=m)
    ref = raycast(scene, rec, light, samples=m)
    assert np.array_equal(res.blocked_bits, ref.blocked_bits)
    assert res.counters["ssv/fallback receivers"] == 0
    assert res.counters["ssv/silhouette edges"] > 10 * len(pts) and res.counters["ssv/sample tests"] > 0
    assert np.count_nonzero((ref.visibility > 0) & (ref.visibility < 1)) >= 20  # penumbrae met
    pick = np.flatnonzero((ref.visibility > 0) & (ref.visibility < 1))[::9][:10]
    sub = ws.Receivers.from_points(pts[pick], rec.normals[pick])
    oracle = raycast_oracle(scene, sub, light, samples=m)
    for k, i in enumerate(pick):
        one = ssv(scene, ws.Receivers.from_points(pts[i:i + 1], rec.normals[i:i + 1]), light, samples=m)
        assert np.array_equal(one.blocked_bits[0], oracle.blocked_bits[k])


from warpshadow.ssv.simd import run16, run16_one  # noqa: E402


@wp.kernel(enable_backward=False)
def _run16_vs_scalar(samples: wp.array[wp.vec3], sxyz: wp.array[wp.float64], ps: wp.array[wp.vec3d],
                     ns: wp.array2d[wp.vec3d], masks: wp.array[wp.int32], pick: wp.array[wp.int32],
                     scratch: wp.array2d[wp.int32], tied: wp.array2d[wp.int32]):
    """Trial ``i``: row ``2 i`` by the snippets, row ``2 i + 1`` by the scalar loop of
    regions.make_over_samples; the tie is the scalar value at sample ``pick[i]`` (a tie exactly
    on a computed value, so one rounding apart in the vector code changes a decision)."""
    i = wp.tid()
    m = samples.shape[0]
    p = ps[i]
    c1 = masks[i]
    big = wp.float64(1.0e300)
    zero = wp.vec3d()
    n0 = wp.where((c1 & 1) != 0, ns[i, 0], zero)
    n1 = wp.where((c1 & 2) != 0, ns[i, 1], zero)
    n2 = wp.where((c1 & 4) != 0, ns[i, 2], zero)
    o0 = wp.where((c1 & 1) != 0, wp.float64(0.0), big)
    o1 = wp.where((c1 & 2) != 0, wp.float64(0.0), big)
    o2 = wp.where((c1 & 4) != 0, wp.float64(0.0), big)
    one = c1 == 1 or c1 == 2 or c1 == 4
    k = wp.where(c1 == 1, 0, wp.where(c1 == 2, 1, 2))
    d0 = wp.vec3d(wp.float64(samples[pick[i]][0]), wp.float64(samples[pick[i]][1]),
                  wp.float64(samples[pick[i]][2])) - p
    tie = wp.abs(wp.dot(ns[i, k], d0))
    if not one:
        va = wp.dot(n0, d0) + o0
        vb = wp.dot(n1, d0) + o1
        vc = wp.dot(n2, d0) + o2
        v = wp.where(va < vb, va, vb)
        tie = wp.abs(wp.where(v < vc, v, vc))
    inside = 1 + i % 3
    flagged = i % 2
    for lo in range(0, m, 16):
        if one:
            tied[2 * i, lo // 16] = run16_one(samples, sxyz, lo, p, ns[i, k], tie, inside, scratch, 2 * i, m,
                                              flagged)
        else:
            tied[2 * i, lo // 16] = run16(samples, sxyz, lo, p, n0, n1, n2, o0, o1, o2, tie, inside, scratch,
                                          2 * i, m, flagged)
        t = int(0)
        for js in range(lo, lo + 16):
            d = wp.vec3d(wp.float64(samples[js][0]), wp.float64(samples[js][1]), wp.float64(samples[js][2])) - p
            v = wp.dot(ns[i, k], d)
            if not one:
                va = wp.dot(n0, d) + o0
                vb = wp.dot(n1, d) + o1
                vc = wp.dot(n2, d) + o2
                v = wp.where(va < vb, va, vb)
                v = wp.where(v < vc, v, vc)
            free = int(1)
            if flagged != 0:
                free = int(scratch[2 * i + 1, m + js] == 0)
            r = 2 * i + 1
            scratch[r, js] = scratch[r, js] + int(v > tie) * inside
            t = t | (int(wp.abs(v) <= tie) & free)
        tied[2 * i + 1, lo // 16] = t


def test_run16_snippets_decide_as_the_scalar_loop():
    """simd.run16 / run16_one against the scalar loop they replace, bit for bit: random planes
    (unit and not), receivers near and far, every plane mask, ties placed exactly on a computed
    value, flags on every other trial."""
    rng = np.random.default_rng(13)
    m, trials = 64, 512
    pts = rng.uniform(-1, 1, (m, 3)).astype(np.float32)
    pts[:, 1] = 3.0
    ps = rng.normal(size=(trials, 3)) * rng.choice([1e-3, 1.0, 1e3], (trials, 1))
    ns = rng.normal(size=(trials, 3, 3)) * rng.choice([1e-7, 1.0, 3e5], (trials, 1, 1))
    masks = rng.integers(1, 8, trials).astype(np.int32)
    pick = rng.integers(0, m, trials).astype(np.int32)
    flags = (rng.random((2 * trials, m)) < 0.3).astype(np.int32)
    flags[1::2] = flags[0::2]
    init = rng.integers(-5, 5, (2 * trials, m)).astype(np.int32)
    init[1::2] = init[0::2]
    scratch = wp.array(np.concatenate([init, flags], axis=1), dtype=wp.int32)
    sxyz = pts.astype(np.float64).T.reshape(-1).copy()
    tied = wp.zeros((2 * trials, m // 16), dtype=wp.int32)
    wp.launch(_run16_vs_scalar, dim=trials,
              inputs=[wp.array(pts, dtype=wp.vec3), wp.array(sxyz, dtype=wp.float64), wp.array(ps, dtype=wp.vec3d),
                      wp.array(ns, dtype=wp.vec3d), wp.array(masks), wp.array(pick), scratch, tied], device="cpu")
    s, t = scratch.numpy(), tied.numpy()
    assert np.array_equal(s[0::2], s[1::2])
    assert np.array_equal(t[0::2], t[1::2])
    assert t[1::2].sum() >= trials // 4  # the ties were met (every other trial's tie sample is flagged)
    assert np.count_nonzero(s[1::2, :m] != init[1::2]) > trials * m // 8  # and counters moved


from warpshadow.ssv.integrate import SsvInputs  # noqa: E402
from warpshadow.ssv.regions import cone_box, make_over_samples  # noqa: E402
from warpshadow.ssv.ssv import sample_inputs  # noqa: E402

_edge_simd = make_over_samples(False, simd=True, direct=False, skip64=False)  # simd.edge_walk (and run16) where M > 64
_edge_simd16 = make_over_samples(False, simd=True, direct=False)  # simd.edge_walk16: no level of 64
_edge_scalar = make_over_samples(False, simd=False)


@wp.func
def _trial_tie(inp: SsvInputs, samples: wp.array[wp.vec3], p: wp.vec3d, pl: wp.mat33d, kind: int, b: int, k: int,
               terms: int) -> wp.float64:
    """The tie of a walk-against-scalar trial: ``kind`` 0 a tiny one; 1 / 2 the least ``v - w`` / the
    greatest ``-(v + w)`` over the planes of box ``b`` as cone_box computes them (the box sits exactly
    on the inside / outside margin); 3 sample ``b``'s value at plane ``k`` (a decision exactly on a
    computed value), by Warp's dot as an edge's region computes it (``terms`` 0) or products and
    sums apart as cone_sample writes a whole triangle's (1)."""
    tie = wp.float64(1.0e-30)
    cen = inp.box_c[b] - p
    ext = inp.box_h[b]
    inner = wp.float64(1.0e300)
    outer = wp.float64(-1.0e300)
    for q in range(3):
        v = pl[q, 0] * cen[0] + pl[q, 1] * cen[1] + pl[q, 2] * cen[2]
        w = wp.abs(pl[q, 0]) * ext[0] + wp.abs(pl[q, 1]) * ext[1] + wp.abs(pl[q, 2]) * ext[2]
        inner = wp.min(inner, v - w)
        outer = wp.max(outer, -(v + w))
    if kind == 1:
        tie = wp.abs(inner)
    elif kind == 2:
        tie = wp.abs(outer)
    elif kind == 3:
        s = samples[b % samples.shape[0]]
        d = wp.vec3d(wp.float64(s[0]), wp.float64(s[1]), wp.float64(s[2])) - p
        if terms != 0:
            tie = wp.abs(pl[k, 0] * d[0] + pl[k, 1] * d[1] + pl[k, 2] * d[2])
        else:
            tie = wp.abs(wp.dot(wp.vec3d(pl[k, 0], pl[k, 1], pl[k, 2]), d))
    return tie


@wp.kernel(enable_backward=False)
def _walk_vs_scalar(inp: SsvInputs, samples: wp.array[wp.vec3], ps: wp.array[wp.vec3d], cones: wp.array[wp.mat33d],
                    pick: wp.array2d[wp.int32], scratch: wp.array2d[wp.int32], out: wp.array[wp.vec3i]):
    """Trial ``i``: row ``2 i`` walked by simd.edge_walk, row ``2 i + 1`` by the scalar walk. The
    tie: ``pick[i, 0]`` 0 a tiny one; 1 / 2 the least ``v - w`` / the greatest ``-(v + w)`` over
    the planes of box ``pick[i, 1]`` as cone_box computes them (the box sits exactly on the
    inside / outside margin); 3 a sample's value at plane ``pick[i, 2]`` (so that a decision
    sits exactly on a computed value)."""
    i = wp.tid()
    p = ps[i]
    pl = cones[i]
    k = pick[i, 2]
    tie = _trial_tie(inp, samples, p, pl, pick[i, 0], pick[i, 1], k, 0)
    inside = pick[i, 3]
    out[2 * i] = _edge_simd(p, pl, inside, tie, samples, inp.sxyz, inp.box_c, inp.box_h, inp.bxyz, inp.hxyz,
                            inp.off16, inp.off4, scratch, 2 * i, 0)
    out[2 * i + 1] = _edge_scalar(p, pl, inside, tie, samples, inp.sxyz, inp.box_c, inp.box_h, inp.bxyz, inp.hxyz,
                                  inp.off16, inp.off4, scratch, 2 * i + 1, 0)


@wp.kernel(enable_backward=False)
def _walk16_vs_walk(inp: SsvInputs, samples: wp.array[wp.vec3], ps: wp.array[wp.vec3d], cones: wp.array[wp.mat33d],
                    pick: wp.array2d[wp.int32], scratch: wp.array2d[wp.int32], out: wp.array[wp.vec3i]):
    """As :func:`_walk_vs_scalar`, row ``2 i`` walked by simd.edge_walk16, row ``2 i + 1`` by simd.edge_walk."""
    i = wp.tid()
    p = ps[i]
    pl = cones[i]
    tie = _trial_tie(inp, samples, p, pl, pick[i, 0], pick[i, 1], pick[i, 2], 0)
    inside = pick[i, 3]
    out[2 * i] = _edge_simd16(p, pl, inside, tie, samples, inp.sxyz, inp.box_c, inp.box_h, inp.bxyz, inp.hxyz,
                              inp.off16, inp.off4, scratch, 2 * i, 0)
    out[2 * i + 1] = _edge_simd(p, pl, inside, tie, samples, inp.sxyz, inp.box_c, inp.box_h, inp.bxyz, inp.hxyz,
                                inp.off16, inp.off4, scratch, 2 * i + 1, 0)


@pytest.mark.parametrize("m", [64, 128, 200, 256, 320])
def test_edge_walk_decides_as_the_scalar_walk(m):
    """simd.edge_walk (box levels of 64 and 16 in vectors, then the straddled runs) against the
    scalar walk of regions.make_over_samples, bit for bit: counters, tie flag, box and sample
    counts. Cones of planes through a receiver and points around a rect light's samples (boxes
    outside, inside and straddled at both levels), ties placed exactly on a box's or a sample's
    computed value, M with a short last run (200) and with two groups of 64-boxes (320); at M = 64
    (one run of 64) both are the scalar walk."""
    inp, pts, nb, trials, init, s, o = _edge_trials(m, _walk_vs_scalar)
    tied, boxes, samp = o[1::2, 0], o[1::2, 1], o[1::2, 2]
    moved = s[1::2] != init
    assert np.array_equal(s[0::2][tied == 0], s[1::2][tied == 0])  # a tie's counters are dropped (rays)
    assert np.array_equal(o[0::2], o[1::2])
    assert tied.sum() >= trials // 20 and (tied == 0).sum() >= trials // 4  # ties met, and walks finished
    assert m == 64 or np.count_nonzero(moved[:, m:m + inp.off16]) > 0  # runs of 64 decided whole
    assert np.count_nonzero(moved[:, m + inp.off16:m + inp.off4]) > trials // 50  # runs of 16 decided whole
    assert np.count_nonzero(samp) > trials // 4 and boxes.max() > inp.off16  # runs walked sample by sample


@pytest.mark.parametrize("m", [128, 200, 256, 320])
def test_edge_walk16_sums_as_the_edge_walk(m):
    """simd.edge_walk16 (no level of 64: every run of 16 against all three planes) against
    simd.edge_walk on the same trials: each sample's sum (its counter and its runs', what rel
    reads) equal wherever neither walk tied; the runs of 64 never counted; ties still found."""
    inp, pts, nb, trials, init, s, o = _edge_trials(m, _walk16_vs_walk)
    tied = (o[0::2, 0] != 0) | (o[1::2, 0] != 0)
    js = np.arange(m)
    cols = np.stack([js, m + js // 64, m + inp.off16 + js // 16, m + inp.off4 + js // 4])

    def sums(rows):
        return rows[:, cols].sum(axis=1)

    assert np.array_equal(sums(s[0::2])[~tied], sums(s[1::2])[~tied])
    assert np.array_equal(s[0::2, m:m + inp.off16], init[:, m:m + inp.off16])  # no run of 64 counted
    assert np.count_nonzero(s[1::2, m:m + inp.off16] != init[:, m:m + inp.off16]) > 0  # edge_walk counted some
    assert o[0::2, 0].sum() >= trials // 20 and (~tied).sum() >= trials // 4


def _edge_trials(m, kernel):
    """The region-walk trials of :func:`test_edge_walk_decides_as_the_scalar_walk`, run by
    ``kernel``: ``(inp, pts, nb, trials, init, scratch rows, outputs)``."""
    rng = np.random.default_rng(m)
    light = ws.RectLight(center=(0.0, 0.0, 3.0), normal=(0.0, 0.0, -1.0), u_axis=(1.0, 0.0, 0.0), width=2.0,
                         height=1.5)
    pts = light.sample_points(m, seed=1)
    inp = SsvInputs()
    sample_inputs(inp, pts)
    nb = inp.box_c.shape[0]
    trials = 1500
    ps = np.column_stack([rng.uniform(-2, 2, trials), rng.uniform(-2, 2, trials), rng.uniform(-1, 2.5, trials)])
    cones = np.zeros((trials, 3, 3))
    for k in range(3):
        qa = rng.uniform(-1.6, 1.6, (trials, 3)) * [1, 1, 0] + [0, 0, 3]
        qb = rng.uniform(-1.6, 1.6, (trials, 3)) * [1, 1, 0] + [0, 0, 3]
        n = np.cross(qa - ps, qb - ps)
        cones[:, k] = n / np.linalg.norm(n, axis=1, keepdims=True) * rng.choice([-1.0, 1.0], (trials, 1))
    pick = np.column_stack([rng.choice(4, trials, p=[0.5, 0.15, 0.15, 0.2]), rng.integers(0, inp.off4, trials), rng.integers(0, 3, trials),
                            rng.choice([-2, -1, 1, 3], trials)]).astype(np.int32)
    width = 2 * (m + nb)
    init = rng.integers(-5, 5, (trials, width)).astype(np.int32)
    init[:, m + nb:] = 0
    scratch = wp.array(np.repeat(init, 2, axis=0), dtype=wp.int32)
    out = wp.zeros(2 * trials, dtype=wp.vec3i)
    wp.launch(kernel, dim=trials, inputs=[inp, wp.array(pts, dtype=wp.vec3), wp.array(ps, dtype=wp.vec3d),
                                          wp.array(cones, dtype=wp.mat33d), wp.array(pick), scratch, out],
              device="cpu")
    return inp, pts, nb, trials, init, scratch.numpy(), out.numpy()


from warpshadow.ssv.regions import unit_cone  # noqa: E402

_unit_simd = make_over_samples(True, simd=True, direct=False)  # simd.unit_walk
_unit_scalar = make_over_samples(True, simd=False)


@wp.kernel(enable_backward=False)
def _unit_vs_scalar(inp: SsvInputs, samples: wp.array[wp.vec3], ps: wp.array[wp.vec3d], tris: wp.array2d[wp.vec3d],
                    pick: wp.array2d[wp.int32], scratch: wp.array2d[wp.int32], out: wp.array[wp.vec3i]):
    """Trial ``i``: a whole triangle's cone marked on row ``2 i`` by simd.unit_walk, on row
    ``2 i + 1`` by the scalar walk; the tie as in :func:`_walk_vs_scalar`, the sample's value as
    cone_sample writes it (products and sums apart)."""
    i = wp.tid()
    p = ps[i]
    pl = unit_cone(p, tris[i, 0], tris[i, 1], tris[i, 2])
    k = pick[i, 2]
    tie = _trial_tie(inp, samples, p, pl, pick[i, 0], pick[i, 1], k, 1)
    out[2 * i] = _unit_simd(p, pl, 1, tie, samples, inp.sxyz, inp.box_c, inp.box_h, inp.bxyz, inp.hxyz,
                            inp.off16, inp.off4, scratch, 2 * i, 1)
    out[2 * i + 1] = _unit_scalar(p, pl, 1, tie, samples, inp.sxyz, inp.box_c, inp.box_h, inp.bxyz, inp.hxyz,
                                  inp.off16, inp.off4, scratch, 2 * i + 1, 1)


def _random_cones(rng, m, *, flagged, marks):
    """Inputs of the cone-walk tests: ``m`` samples of a rect light, 2,000 triangles between random
    receivers and the light (small to larger than the light), each trial's pick (kind, run, edge and,
    with ``marks``, a mark) and its scratch row: counts drawn from a few values and, with
    ``flagged``, flags already set on samples and runs (earlier triangles)."""
    light = ws.RectLight(center=(0.0, 0.0, 3.0), normal=(0.0, 0.0, -1.0), u_axis=(1.0, 0.0, 0.0), width=2.0,
                         height=1.5)
    pts = light.sample_points(m, seed=2)
    inp = SsvInputs()
    sample_inputs(inp, pts)
    nb = inp.box_c.shape[0]
    trials = 2000
    ps = np.column_stack([rng.uniform(-1.5, 1.5, trials), rng.uniform(-1.5, 1.5, trials), rng.uniform(-1, 0.5, trials)])
    t = rng.uniform(0.2, 0.9, (trials, 1, 1))
    centre = np.column_stack([rng.uniform(-1.3, 1.3, trials), rng.uniform(-1, 1, trials), np.full(trials, 3.0)])
    size = rng.choice([0.05, 0.3, 1.0, 3.0], (trials, 1, 1))
    corners = centre[:, None] + size * rng.normal(size=(trials, 3, 3)) * [1, 1, 0]
    tris = ps[:, None] + t * (corners - ps[:, None])
    cols = [rng.choice(4, trials, p=[0.5, 0.15, 0.15, 0.2]), rng.integers(0, nb, trials), rng.integers(0, 3, trials)]
    if marks:
        cols.append(rng.choice([-2, -1, 1, 3], trials))
    pick = np.column_stack(cols).astype(np.int32)
    width = 2 * (m + nb)
    init = np.zeros((trials, width), np.int32)
    if flagged:
        dense = rng.choice([0.0, 0.3, 0.9], (trials, 1))
        init[:, m + nb:2 * m + nb] = rng.random((trials, m)) < dense
        init[:, 2 * m + nb:] = rng.random((trials, nb)) < dense * 0.2
    init[:, :m + nb] = rng.integers(-3, 3, (trials, m + nb))
    return inp, pts, nb, trials, ps, tris, pick, width, init


@pytest.mark.parametrize("m", [64, 256, 320])
def test_unit_walk_marks_as_the_scalar_walk(m):
    """simd.unit_walk (a whole triangle's cone: runs of 64, 16 and 4 in vectors, then the straddled
    runs' samples) against the scalar walk of regions.make_over_samples, bit for bit: flags, tie
    flag, box and sample counts. Triangles of every size between a receiver and a rect light,
    flags already set on samples and runs (earlier triangles), ties exactly on computed values."""
    rng = np.random.default_rng(100 + m)
    inp, pts, nb, trials, ps, tris, pick, width, init = _random_cones(rng, m, flagged=True, marks=False)
    scratch = wp.array(np.repeat(init, 2, axis=0), dtype=wp.int32)
    out = wp.zeros(2 * trials, dtype=wp.vec3i)
    wp.launch(_unit_vs_scalar, dim=trials, inputs=[inp, wp.array(pts, dtype=wp.vec3), wp.array(ps, dtype=wp.vec3d),
                                                   wp.array(tris, dtype=wp.vec3d), wp.array(pick), scratch, out],
              device="cpu")
    s, o = scratch.numpy(), out.numpy()
    tied, boxes, samp = o[1::2, 0], o[1::2, 1], o[1::2, 2]
    assert np.array_equal(s[0::2][tied == 0], s[1::2][tied == 0])  # a tie's flags are dropped (rays)
    assert np.array_equal(o[0::2], o[1::2])
    moved = s[1::2] != init
    assert tied.sum() >= trials // 20 and (tied == 0).sum() >= trials // 4  # ties met, and walks finished
    for lo, hi in ((m + nb, 2 * m + nb), (2 * m + nb + inp.off16, 2 * m + nb + inp.off4),
                   (2 * m + nb + inp.off4, width)):
        assert np.count_nonzero(moved[tied == 0, lo:hi]) > trials // 20  # samples, runs of 16 and of 4 marked
    assert m == 64 or np.count_nonzero(moved[tied == 0, 2 * m + nb:2 * m + nb + inp.off16]) > 0  # runs of 64
    assert np.count_nonzero(samp) > trials // 4


from warpshadow.ssv.simd import bits_row, rel_row  # noqa: E402


@wp.kernel(enable_backward=False)
def _rel_bits_kernel(scratch: wp.array2d[wp.int32], m: int, off16: int, off4: int, flagged: int, fl: int,
                     met: wp.array[wp.int32], out: wp.array2d[wp.int32], bits: wp.array2d[wp.uint32]):
    row = wp.tid()
    got = rel_row(scratch, row, m, off16, off4, flagged, fl)
    out[row, 0] = got[0]
    out[row, 1] = got[1]
    out[row, 2] = got[2]
    out[row, 3] = bits_row(scratch, row, m, fl, flagged, met[row], got[0], bits, row)


@pytest.mark.parametrize("m", [16, 33, 64, 100, 256])
@pytest.mark.parametrize("flagged", [0, 1])
def test_rel_and_bits_rows_sum_and_set_as_the_loops(m, flagged):
    """The rows' sums 16 samples at a time (:func:`.simd.rel_row`) and their bits 32 a word
    (:func:`.simd.bits_row`) against the loops' rule in NumPy: each sample's count plus its runs'
    of 64, 16 and 4, the least and most over the unflagged samples and the first sample of the
    least (counts drawn from a few values, so the least is often shared), and bits set where the
    reference was met, the count exceeds the least or the sample is flagged; rows with every
    sample flagged too."""
    rng = np.random.default_rng(m + 7 * flagged)
    n64, n16, n4 = -(-m // 64), -(-m // 16), -(-m // 4)
    off16, off4 = n64, n64 + n16
    fl = m + n64 + n16 + n4
    rows = 300
    sc = rng.integers(-2, 3, (rows, 2 * fl)).astype(np.int32)
    if flagged:
        sc[:, fl:] = (rng.random((rows, fl)) < 0.03).astype(np.int32)
        sc[:5, fl:] = 1  # every sample flagged
    met = (rng.random(rows) < 0.2).astype(np.int32)
    js = np.arange(m)
    rel = sc[:, js] + sc[:, m + js // 64] + sc[:, m + off16 + js // 16] + sc[:, m + off4 + js // 4]
    flag = (sc[:, fl + js] + sc[:, fl + m + js // 64] + sc[:, fl + m + off16 + js // 16]
            + sc[:, fl + m + off4 + js // 4]) if flagged else np.zeros_like(rel)
    s = wp.array(sc, dtype=wp.int32)
    out = wp.zeros((rows, 4), dtype=wp.int32)
    bits = wp.zeros((rows, (m + 31) // 32), dtype=wp.uint32)
    wp.launch(_rel_bits_kernel, rows, inputs=[s, m, off16, off4, flagged, fl, wp.array(met, dtype=wp.int32)],
              outputs=[out, bits], device="cpu")
    got, back = out.numpy(), s.numpy()
    assert np.array_equal(back[:, :m], rel) and np.all(got[:, 3] == 0)
    if flagged:
        assert np.array_equal(back[:, fl:fl + m], flag)
    free = flag == 0
    best = np.where(free, rel, 2**31 - 1).min(1)
    worst = np.where(free, rel, -(2**31 - 1)).max(1)
    first = np.where(free.any(1), np.argmax(free & (rel == best[:, None]), axis=1), -1)
    assert np.array_equal(got[:, 0], best) and np.array_equal(got[:, 1], worst) and np.array_equal(got[:, 2], first)
    want = (met[:, None] != 0) | (rel > best[:, None]) | (flag != 0)
    assert np.array_equal(np.unpackbits(bits.numpy().view(np.uint8), axis=1, bitorder="little")[:, :m], want)


_edge_direct = make_over_samples(False, simd=True)  # simd.edge_direct where M <= 64
_unit_direct = make_over_samples(True, simd=True)  # simd.unit_direct where M <= 256


def _direct_kernel(mark: bool):
    first, second = (_unit_direct, _unit_scalar) if mark else (_edge_direct, _edge_scalar)

    def direct_vs_scalar(inp: SsvInputs, samples: wp.array[wp.vec3], ps: wp.array[wp.vec3d], tris: wp.array2d[wp.vec3d],
                         pick: wp.array2d[wp.int32], flagged: int, scratch: wp.array2d[wp.int32],
                         out: wp.array[wp.vec3i]):
        """Trial ``i``: row ``2 i`` by the direct walk, ``2 i + 1`` by the scalar walk, the region a
        whole triangle's cone (``mark``) or the planes through ``p`` and the three points; the
        tie on a box's or a sample's computed value, as in :func:`_unit_vs_scalar`."""
        i = wp.tid()
        p = ps[i]
        pl = unit_cone(p, tris[i, 0], tris[i, 1], tris[i, 2])
        if wp.static(not mark):
            pl = wp.matrix_from_rows(wp.normalize(wp.cross(tris[i, 0] - p, tris[i, 1] - p)),
                                     wp.normalize(wp.cross(tris[i, 1] - p, tris[i, 2] - p)),
                                     wp.normalize(wp.cross(tris[i, 2] - p, tris[i, 0] - p)))
        k = pick[i, 2]
        tie = _trial_tie(inp, samples, p, pl, pick[i, 0], pick[i, 1], k, wp.static(1 if mark else 0))
        out[2 * i] = first(p, pl, pick[i, 3], tie, samples, inp.sxyz, inp.box_c, inp.box_h, inp.bxyz, inp.hxyz,
                           inp.off16, inp.off4, scratch, 2 * i, flagged)
        out[2 * i + 1] = second(p, pl, pick[i, 3], tie, samples, inp.sxyz, inp.box_c, inp.box_h, inp.bxyz, inp.hxyz,
                                inp.off16, inp.off4, scratch, 2 * i + 1, flagged)

    return wp.kernel(direct_vs_scalar, enable_backward=False, module="unique")


_direct_kernels = {mark: _direct_kernel(mark) for mark in (False, True)}


@pytest.mark.parametrize("mark, m, flagged", [(False, 16, 0), (False, 40, 0), (False, 64, 0), (False, 64, 1),
                                              (True, 40, 1), (True, 64, 1), (True, 200, 1), (True, 256, 1)])
def test_direct_walk_decides_as_the_scalar_walk(mark, m, flagged):
    """simd.edge_direct (an edge's region, M <= 64) and simd.unit_direct (a whole triangle's cone,
    M <= 256) against the scalar walk: the same tie flag, and where there is no tie the same depth
    of every sample no flag holds (its counter plus its runs') or the same samples flagged
    (a sample's flag or its runs'). Small and large cones from triangles between a receiver and a
    rect light, flags already set (earlier triangles), ties exactly on computed box and sample
    values, M with a short last run of 16 (40) or of 64 (200)."""
    rng = np.random.default_rng(200 + m + 7 * mark + flagged)
    inp, pts, nb, trials, ps, tris, pick, width, init = _random_cones(rng, m, flagged=flagged, marks=True)
    scratch = wp.array(np.repeat(init, 2, axis=0), dtype=wp.int32)
    out = wp.zeros(2 * trials, dtype=wp.vec3i)
    wp.launch(_direct_kernels[mark], dim=trials,
              inputs=[inp, wp.array(pts, dtype=wp.vec3), wp.array(ps, dtype=wp.vec3d), wp.array(tris, dtype=wp.vec3d),
                      wp.array(pick), flagged, scratch, out], device="cpu")
    s, o = scratch.numpy(), out.numpy()
    assert np.array_equal(o[0::2, 0], o[1::2, 0])
    tied = o[1::2, 0]
    assert tied.sum() >= trials // 20 and (tied == 0).sum() >= trials // 4  # ties met, and walks finished
    js = np.arange(m)
    runs = (m + js // 64, m + inp.off16 + js // 16, m + inp.off4 + js // 4)

    def depth(x):
        return x[:, js] + sum(x[:, r] for r in runs)

    def held(x):  # flags start at m + nb: the samples', then the runs' (a run's flag at m + nb + its column)
        f = x[:, m + nb:]
        return (f[:, js] + sum(f[:, r] for r in runs)) != 0

    done = tied == 0
    direct, scalar = s[0::2][done], s[1::2][done]
    before = held(init[done])
    if mark:
        assert np.array_equal(held(direct), held(scalar))
        assert np.count_nonzero(held(scalar) & ~before) > trials * m // 50  # samples newly behind a triangle
    else:
        free = ~before
        assert np.array_equal(np.where(free, depth(direct), 0), np.where(free, depth(scalar), 0))
        assert np.count_nonzero(np.where(free, depth(scalar) != depth(init[done]), False)) > trials * m // 100


@pytest.mark.parametrize("m", [32, 64, 256])
def test_scratch_rows_left_unzeroed_change_no_bit(soup_scene, sphere_scene, sliver_scene, monkeypatch, m):
    """The receivers' scratch rows are not zeroed before the kernel (it zeroes what it reads):
    filled with garbage instead, every path (whole triangles, closed meshes' silhouettes, slivers
    demoted, a piercing triangle tested directly, a sphere light's crossing count, the depth
    counts) still gives raycast's bits and the brute-force depths."""
    import importlib

    ssv_module = importlib.import_module("warpshadow.ssv.ssv")  # the module, not the function of its name

    def garbage(shape):
        return wp.array(np.full(shape, 0x3A5A5A5A, np.int32), dtype=wp.int32)

    monkeypatch.setattr(ssv_module, "_scratch", garbage)
    blade = np.array([[0.0, 3.5, -0.3], [0.5, 4.4, 0.2], [0.3, 4.2, -0.6]], np.float32)  # through RECT's plane
    pierced = ws.Scene.from_arrays(*merge(GROUND, _lift(random_soup(np.random.default_rng(3), 20, spread=1.2, size=0.5), 1.5),
                                          (blade, np.arange(3, dtype=np.int32).reshape(1, 3))))
    for scene, light in ((soup_scene, RECT), (sphere_scene, DISK), (sphere_scene, SPHERE), (sliver_scene, RECT),
                         (pierced, RECT)):
        rec = _camera_receivers(scene, 32, 24)
        for structure in STRUCTURES:
            _check(scene, rec, light, m, structure, min_shadow=1)
    if m == 32:
        scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(2, radius=0.4, center=(0.2, 1.1, 0.1)),
                                            icosphere(2, radius=0.5, center=(0.2, 2.4, 0.1))))
        rec = _camera_receivers(scene, 24, 18)
        res = ssv(scene, rec, RECT, samples=32, seed=1, _depth=True)
        ref = _brute_depth(scene, rec.positions, RECT.samples(32, 1)[:, :3].astype(np.float32))
        assert np.array_equal(res.depth - res.depth[:, :1], ref - ref[:, :1])


def test_visibility_counts_only_the_first_m_bits():
    from warpshadow.ssv.ssv import _blocked_count

    rng = np.random.default_rng(0)
    for m in (1, 31, 32, 33, 64, 100, 256):
        words = (m + 31) // 32
        b = rng.integers(0, 2**32, (50, words), dtype=np.uint64).astype(np.uint32)  # stray bits past m too
        want = np.unpackbits(b.view(np.uint8), axis=1, bitorder="little")[:, :m].sum(axis=1)
        assert np.array_equal(_blocked_count(b, m), want)


@pytest.mark.parametrize("threads", [2, 3])
def test_replayed_chunks_over_threads_give_raycasts_bits(soup_scene, sphere_scene, threads):
    """The receivers' launch replayed chunk by chunk on each of several threads (the recorded
    launch's base and size changed only): raycast's bits, and the one-thread launch's counters;
    a progress callback (the pool's path) sees every receiver."""
    for scene, light in ((soup_scene, RECT), (sphere_scene, DISK)):
        rec = _camera_receivers(scene, 40, 30)
        one = ssv(scene, rec, light, samples=64, seed=3, threads=1)
        many = ssv(scene, rec, light, samples=64, seed=3, threads=threads)
        ref = raycast(scene, rec, light, samples=64, seed=3)
        assert np.array_equal(many.blocked_bits, ref.blocked_bits) and np.array_equal(one.blocked_bits, ref.blocked_bits)
        built = ("ssv/structure builds", "ssv/node mask builds")  # the second call reuses the first's
        assert {k: v for k, v in many.counters.items() if k not in built} == \
               {k: v for k, v in one.counters.items() if k not in built}
        seen = []
        ssv(scene, rec, light, samples=64, seed=3, threads=threads, progress=lambda done, n: seen.append((done, n)))
        assert seen and seen[-1] == (len(rec), len(rec))
