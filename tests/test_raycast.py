"""Reference visibility: closed-form shadows, the brute-force oracle, threads, watertightness."""

import numpy as np
import pytest

import warpshadow as ws
from helpers import icosphere, merge, quad, random_soup
import warpshadow.raycast as rc
from warpshadow.raycast import raycast, raycast_oracle

LIGHTS = {
    "point": ws.PointLight(position=(0.31, 2.7, -0.13)),
    "directional": ws.DirectionalLight(direction=(0.23, -1.0, 0.41)),
    "spot": ws.SpotLight(position=(-0.4, 2.2, 0.3), direction=(0, -1, 0), cone_angle_deg=60),
    "rect": ws.RectLight(center=(0.1, 2.5, 0.05), normal=(0, -1, 0), u_axis=(1, 0, 0.2), width=1.3, height=0.7),
    "disk": ws.DiskLight(center=(-0.2, 2.4, 0.1), normal=(0.1, -1, 0), radius=0.6),
    "sphere": ws.SphereLight(center=(0.0, 2.6, 0.0), radius=0.4),
}


def _assert_same(a, b):
    assert np.array_equal(a.visibility, b.visibility)
    if a.blocked_bits is None:
        assert b.blocked_bits is None
    else:
        assert np.array_equal(a.blocked_bits, b.blocked_bits)


@pytest.mark.parametrize("light_name", list(LIGHTS))
@pytest.mark.parametrize("translucent", [False, True])
def test_raycast_equals_oracle_on_random_soups(rng, light_name, translucent):
    pts, idx = random_soup(rng, 150)
    opacity = rng.choice([0.0, 0.3, 0.75, 1.0], size=len(idx)).astype(np.float32) if translucent else None
    scene = ws.Scene.from_arrays(pts, idx, opacity=opacity)
    rec = ws.Receivers.from_points(rng.uniform(-1.6, 1.6, (400, 3)))
    a = raycast(scene, rec, LIGHTS[light_name], samples=33, seed=1)
    b = raycast_oracle(scene, rec, LIGHTS[light_name], samples=33, seed=1)
    _assert_same(a, b)
    vis = a.visibility
    assert 0.05 < vis.mean() < 0.95  # the case is not trivial
    if LIGHTS[light_name].is_area:  # the light-frustum candidate lists are exercised
        assert a.counters["raycast/gathered receivers"] > 0
    else:  # scattered receivers: groups overflow their lists and trace ray by ray
        assert a.counters["raycast/gathered groups"] < len(rec) / 16
    if translucent:  # partial transmittance occurs, so the translucent path is exercised
        assert np.any((vis > 0.01) & (vis < 0.99) & (vis * 33 % 1 > 0.01))


@pytest.mark.parametrize("light_name", ["point", "directional"])
def test_hard_groups_from_a_camera_equal_oracle(rng, monkeypatch, light_name):
    monkeypatch.setattr(rc, "_probe_lists", lambda *a, **k: True)  # the lists are what is tested
    ground = quad([(-3, 0, -3), (-3, 0, 3), (3, 0, 3), (3, 0, -3)])
    pts, idx = random_soup(rng, 120, spread=1.0, size=0.25)
    pts[:, 1] += 1.2
    scene = ws.Scene.from_arrays(*merge(ground, (pts, idx)))
    cam = ws.Camera(position=(0.3, 5.0, 4.0), target=(0, 0, 0), fov_y_deg=50.0)
    rec = ws.receivers_from_camera(scene, cam, 96, 72)
    a = raycast(scene, rec, LIGHTS[light_name])
    _assert_same(a, raycast_oracle(scene, rec, LIGHTS[light_name]))
    groups = -(-len(rec) // rc.HARD_GROUP)
    assert 0.3 * groups < a.counters["raycast/gathered groups"] < groups  # lists mostly, rays where crowded
    assert 0.05 < a.visibility.mean() < 0.95


@pytest.mark.parametrize("use_lists", [False, True])
def test_group_lists_on_or_off_give_the_same_bits(rng, monkeypatch, use_lists):
    pts, idx = random_soup(rng, 300, spread=1.0, size=0.3)
    scene = ws.Scene.from_arrays(pts, idx)
    g = np.linspace(-1.5, 1.5, 140)
    rec = ws.Receivers.from_points(np.stack(np.meshgrid(g, [-1.4], g), -1).reshape(-1, 3))  # coherent rows
    monkeypatch.setattr(rc, "_probe_lists", lambda *a, **k: use_lists)
    a = raycast(scene, rec, LIGHTS["point"])
    _assert_same(a, raycast_oracle(scene, rec, LIGHTS["point"]))
    groups = -(-len(rec) // rc.HARD_GROUP)
    if use_lists:
        assert a.counters["raycast/candidates gathered"] > 0
    else:  # only groups whose hull meets no box at all count as gathered (with empty lists)
        assert a.counters["raycast/candidates gathered"] == 0 and a.counters["raycast/gathered groups"] < groups


@pytest.mark.parametrize("m", [1, 31, 32, 33, 64])
def test_bit_layout_across_word_boundaries(rng, m):
    pts, idx = random_soup(rng, 80)
    scene = ws.Scene.from_arrays(pts, idx)
    rec = ws.Receivers.from_points(rng.uniform(-1.5, 1.5, (200, 3)))
    a = raycast(scene, rec, LIGHTS["rect"], samples=m)
    _assert_same(a, raycast_oracle(scene, rec, LIGHTS["rect"], samples=m))
    assert a.blocked_bits.shape == (200, (m + 31) // 32)
    blocked = a.blocked()
    assert np.allclose(a.visibility, 1.0 - blocked.mean(axis=1))
    # unused bits of the last word stay clear
    if m % 32:
        assert np.all(a.blocked_bits[:, -1] >> np.uint32(m % 32) == 0)


@pytest.mark.parametrize("light_name", ["rect", "disk", "sphere"])
def test_receivers_all_around_an_area_light(rng, monkeypatch, light_name):
    """Receivers above, below and exactly in the light's plane, casters on both sides: the light
    frustum of each receiver points every way, and some frusta are flat."""
    monkeypatch.setattr(rc, "_probe_lists", lambda *a, **k: True)  # the lists are what is tested
    light = LIGHTS[light_name]
    c = np.asarray(light.center)
    pts, idx = random_soup(rng, 200, spread=1.5, size=0.35)
    scene = ws.Scene.from_arrays(pts + c.astype(np.float32), idx)
    around = c + rng.uniform(-2.0, 2.0, (600, 3))
    if light.is_planar:
        n = np.asarray(light.normal)
        around[:100] -= np.outer((around[:100] - c) @ n, n)  # in the light's plane
    rec = ws.Receivers.from_points(around)
    a = raycast(scene, rec, light, samples=32, seed=3)
    _assert_same(a, raycast_oracle(scene, rec, light, samples=32, seed=3))
    assert a.counters["raycast/gathered receivers"] > 300
    assert 0.1 < a.visibility.mean() < 0.95


@pytest.mark.parametrize("use_lists", [False, True])
@pytest.mark.parametrize("light_name", ["point", "directional", "disk"])
def test_occluder_cache_hits_and_changes_no_bit(rng, monkeypatch, use_lists, light_name):
    # large overlapping casters block many segments in a row, so the last blocker is often the
    # answer; it may be a caster that a receiver's own list or BVH walk would have found later, or
    # one a later receiver of the group never gathered: any blocker decides an opaque segment
    monkeypatch.setattr(rc, "_probe_lists", lambda *a, **k: use_lists)
    pts, idx = random_soup(rng, 60, spread=1.0, size=0.9)
    scene = ws.Scene.from_arrays(pts, idx)
    g = np.linspace(-1.5, 1.5, 48)
    rec = ws.Receivers.from_points(np.stack(np.meshgrid(g, [-1.4], g), -1).reshape(-1, 3))
    light = LIGHTS[light_name]
    a = raycast(scene, rec, light, samples=40)
    _assert_same(a, raycast_oracle(scene, rec, light, samples=40))
    blocked = a.counters["raycast/blocked rays"]
    if light_name != "disk" and not use_lists and rc.PACKETS:
        # hard groups that walk the BVH go as one packet, which keeps no cache; the bits are the oracle's
        assert a.counters["raycast/occluder cache hits"] == 0 and a.counters["raycast/packet groups"] > 0
    elif light_name == "disk" and not use_lists and rc.SHAFTS:
        # area-light receivers go as shafts of 32 samples, each shaft's samples first tested against
        # the last blocker of the receiver's previous one (here 40 samples: the last 8)
        assert a.counters["raycast/shaft receivers"] > 0.9 * len(rec)
        assert 0 < a.counters["raycast/occluder cache hits"] < 8 * len(rec)
    else:
        assert 0.1 * blocked < a.counters["raycast/occluder cache hits"] < blocked
    translucent = ws.Scene.from_arrays(pts, idx, opacity=np.full(len(idx), 0.5, np.float32))
    b = raycast(translucent, rec, light, samples=40)  # every crossed caster counts: no cache
    _assert_same(b, raycast_oracle(translucent, rec, light, samples=40))
    assert b.counters["raycast/occluder cache hits"] == 0


def test_crowded_frusta_fall_back_to_single_rays(rng):
    pts, idx = random_soup(rng, 700, spread=1.2, size=0.5)
    scene = ws.Scene.from_arrays(pts, idx)
    rec = ws.Receivers.from_points(rng.uniform(-1.6, 1.6, (300, 3)))
    a = raycast(scene, rec, LIGHTS["disk"], samples=33)
    _assert_same(a, raycast_oracle(scene, rec, LIGHTS["disk"], samples=33))
    assert 0 < a.counters["raycast/gathered receivers"] < 0.5 * len(rec)


def test_threads_and_chunks_do_not_change_a_bit(rng):
    pts, idx = random_soup(rng, 300)
    scene = ws.Scene.from_arrays(pts, idx)
    rec = ws.Receivers.from_points(rng.uniform(-1.5, 1.5, (5000, 3)))
    runs = [raycast(scene, rec, LIGHTS["disk"], samples=64, threads=t) for t in (1, 2, 7)]
    for r in runs[1:]:
        _assert_same(runs[0], r)
    calls = []
    raycast(scene, rec, LIGHTS["disk"], samples=64, threads=2, progress=lambda d, n: calls.append((d, n)))
    assert len(calls) > 4 and calls[-1] == (5000, 5000)


@pytest.mark.parametrize("light_name", ["point", "disk"])
def test_chunked_launches_equal_one_launch(rng, monkeypatch, light_name):
    pts, idx = random_soup(rng, 200)
    scene = ws.Scene.from_arrays(pts, idx)
    rec = ws.Receivers.from_points(rng.uniform(-1.5, 1.5, (3000, 3)))
    chunked = raycast(scene, rec, LIGHTS[light_name], samples=40, threads=2)
    from warpshadow import parallel

    monkeypatch.setattr(parallel, "chunk_ranges", lambda n, *a, **k: [(0, n)])
    _assert_same(chunked, raycast(scene, rec, LIGHTS[light_name], samples=40, threads=2))


def test_chunk_ranges_cover_exactly():
    from warpshadow.parallel import chunk_ranges

    for n in (1, 255, 256, 1000, 10007):
        r = chunk_ranges(n, 3, min_chunk=64)
        assert r[0][0] == 0 and r[-1][1] == n
        assert all(a[1] == b[0] for a, b in zip(r, r[1:]))


def test_launch_chunked_covers_each_element_once_and_never_waits_on_a_busy_helper():
    """The calling thread takes chunks beside ``threads - 1`` helpers: every element is launched
    exactly once (with and without a cost per element), and where the helpers are busy with other
    work the caller takes every chunk itself and returns without waiting for them."""
    import threading

    import warp as wp

    from warpshadow import parallel

    @wp.kernel(enable_backward=False, module="unique")
    def count_kernel(base: int, hits: wp.array[wp.int32]):
        wp.atomic_add(hits, base + wp.tid(), 1)

    n = 10007
    uneven = np.arange(n, dtype=np.float64) % 97
    for threads, cost, replay in ((2, None, False), (3, None, False), (2, uneven, False), (2, None, True),
                                  (3, uneven, True)):
        hits = wp.zeros(n, dtype=wp.int32)
        parallel.launch_chunked(count_kernel, n, inputs=[], outputs=[hits], threads=threads, min_chunk=16, cost=cost,
                                replay=replay)  # (replayed: one recorded launch a thread, its base and size set)
        assert np.array_equal(hits.numpy(), np.ones(n, np.int32)), (threads, cost is None, replay)
    release = threading.Event()
    blocker = parallel.helper_pool(2).submit(release.wait, 30.0)  # the one helper of 2 threads, busy
    try:
        hits = wp.zeros(n, dtype=wp.int32)
        done = threading.Event()
        caller = threading.Thread(target=lambda: (parallel.launch_chunked(
            count_kernel, n, inputs=[], outputs=[hits], threads=2, min_chunk=16), done.set()))
        caller.start()
        assert done.wait(20.0), "launch_chunked waited for a helper that was busy elsewhere"
        assert np.array_equal(hits.numpy(), np.ones(n, np.int32))
    finally:
        release.set()
        blocker.result()


def test_square_occluder_footprint_under_point_light():
    """Similar triangles: ground point g is shadowed iff the segment to L crosses the square at y = h."""
    h, light = 1.0, np.array([1.37, 3.0, 0.71])  # off to one side: the camera sees the shadow
    ground = quad([(-4, 0, -4), (-4, 0, 4), (4, 0, 4), (4, 0, -4)])
    square = quad([(-0.5, h, -0.5), (-0.5, h, 0.5), (0.5, h, 0.5), (0.5, h, -0.5)])
    scene = ws.Scene.from_arrays(*merge(ground, square))
    width = 128
    cam = ws.Camera(position=(0.0, 6.0, 0.0), target=(0, 0, 0), up=(0, 0, -1), fov_y_deg=40.0)
    rec = ws.receivers_from_camera(scene, cam, width, width)
    res = ws.shadows(scene, rec, ws.PointLight(position=light), method="raycast")
    on_ground = rec.triangle < 2
    g = rec.positions[on_ground].astype(np.float64)
    s = (light[1] - h) / (light[1] - g[:, 1])  # where the segment meets y = h, from the light
    x = light[0] + (g[:, 0] - light[0]) * s
    z = light[2] + (g[:, 2] - light[2]) * s
    shadowed = (np.abs(x) < 0.5) & (np.abs(z) < 0.5)
    # distance to the footprint's edge, in ground units; one pixel spans 2 * 6 * tan(20 deg) / width
    margin = np.minimum(np.abs(np.abs(x) - 0.5), np.abs(np.abs(z) - 0.5)) / s
    pixel = 2 * 6.0 * np.tan(np.radians(20.0)) / width
    far = margin > pixel
    assert np.count_nonzero(shadowed & far) > 500
    assert np.array_equal(res.visibility[on_ground][far] == 0.0, shadowed[far])
    assert np.all(res.visibility[~on_ground] == 1.0)  # the square's top sees the light
    assert res.blocked_bits is None


def test_straight_edge_penumbra_under_rect_light():
    """A receiver under a half-plane occluder sees the part of the light on the open side."""
    h, top, w = 1.0, 3.0, 1.2
    occluder = quad([(-100, h, -100), (-100, h, 100), (0, h, 100), (0, h, -100)])  # covers x < 0
    scene = ws.Scene.from_arrays(*occluder)
    light = ws.RectLight(center=(0, top, 0), normal=(0, -1, 0), u_axis=(1, 0, 0), width=w, height=0.8)
    gx = np.linspace(-0.28, 0.28, 37) + 0.0013
    rec = ws.Receivers.from_points(np.stack([gx, np.zeros_like(gx), np.full_like(gx, 0.2)], 1))
    m = 64
    res = raycast(scene, rec, light, samples=m)
    # the segment from g to sample s crosses y = h at x = g + (s - g) h / top: open iff s > -g (top - h) / h
    cut = -gx * (top - h) / h
    exact = np.clip((w / 2 - cut) / w, 0.0, 1.0)
    samples = light.sample_points(m)[:, 0].astype(np.float64)
    per_sample = (samples[None, :] > cut[:, None]).mean(axis=1)
    assert np.array_equal(res.visibility, per_sample.astype(np.float32))
    # stratified error bound: one sample per vertical substratum of the light, some substrata empty
    nx = int(np.sqrt(m * w / 0.8))
    strata = nx * ((m + nx - 1) // nx)
    assert np.max(np.abs(res.visibility - exact)) <= (1 + strata - m) / m + 1e-6
    assert 0.0 < exact.min() and exact.max() < 1.0  # every receiver is in the penumbra


def test_receivers_inside_closed_mesh_are_shadowed(rng):
    pts, idx = icosphere(3, radius=1.0)
    scene = ws.Scene.from_arrays(pts, idx)
    inside = rng.normal(size=(3000, 3))
    inside *= (rng.uniform(0, 0.9, 3000) / np.linalg.norm(inside, axis=1))[:, None]
    rec = ws.Receivers.from_points(inside)
    for light in (LIGHTS["point"], LIGHTS["directional"]):
        assert np.all(raycast(scene, rec, light).visibility == 0.0)
    res = raycast(scene, rec, ws.DiskLight(center=(0, 3, 0), radius=1.0), samples=64)
    assert np.all(res.blocked_bits == np.uint32(0xFFFFFFFF))


def test_segment_through_shared_edge_is_blocked_exactly_once():
    # two coplanar triangles sharing the diagonal x == z; the segment lies in the plane x == z
    pts = np.array([(0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1)], np.float32)
    idx = np.array([[0, 2, 1], [0, 3, 2]], np.int32)
    rec = ws.Receivers.from_points([[0.75, -1.0, 0.75], [0.5, -1.0, 0.5]])
    light = ws.PointLight(position=(0.25, 1.0, 0.25))
    opaque = raycast(ws.Scene.from_arrays(pts, idx), rec, light)
    assert opaque.visibility.tolist() == [0.0, 0.0]
    half = raycast(ws.Scene.from_arrays(pts, idx, opacity=[0.5, 0.5]), rec, light)
    assert np.allclose(half.visibility, 0.5, atol=1e-7)  # attenuated once, not twice or never


def test_small_triangle_near_receiver_under_a_far_light():
    """From city.usda: a 1 cm triangle next to a receiver, the light 50 units away. The segment
    passes 3e-4 outside the triangle's box; a float32 predicate called it blocked (its edge planes
    through the far light were off by more than that), which put raycast and the oracle apart."""
    tri = np.array([[21.223108291625977, 0.1987784206867218, 26.790756225585938],
                    [21.223224639892578, 0.2199999988079071, 26.786100387573242],
                    [21.237804412841797, 0.2199999988079071, 26.923154830932617]], np.float32)
    p = np.array([[21.22322, 0.21927013, 26.783056]], np.float32)
    light = ws.PointLight(position=(5.0, 45.0, -3.0))
    scene = ws.Scene.from_arrays(tri, [[0, 1, 2]])
    # where the segment crosses the triangle's plane, in float64: outside the triangle's box
    a, n = tri[0].astype(np.float64), np.cross(*(tri[1:].astype(np.float64) - tri[0]))
    q, l = p[0].astype(np.float64), np.asarray(light.position)
    x = q + np.dot(n, a - q) / np.dot(n, l - q) * (l - q)
    assert x[0] < tri[:, 0].min() - 1e-4
    rec = ws.Receivers.from_points(p)
    assert raycast(scene, rec, light).visibility.tolist() == [1.0]
    assert raycast_oracle(scene, rec, light).visibility.tolist() == [1.0]


def test_open_segment_endpoints_do_not_block():
    # receiver exactly on a caster's plane, light exactly on another's
    pts = np.array([(-1, 0, -1), (-1, 0, 1), (1, 0, 1), (-1, 2, -1), (-1, 2, 1), (1, 2, 1)], np.float32)
    idx = np.array([[0, 1, 2], [3, 4, 5]], np.int32)
    rec = ws.Receivers.from_points([[-0.5, 0.0, 0.5]])
    res = raycast(ws.Scene.from_arrays(pts, idx), rec, ws.PointLight(position=(-0.5, 2.0, 0.5)))
    assert res.visibility.tolist() == [1.0]


def test_transmittance_is_product_of_crossed_layers():
    layers = [quad([(-1, y, -1), (-1, y, 1), (1, y, 1), (1, y, -1)]) for y in (0.5, 1.0, 1.5)]
    opacity = np.repeat([0.2, 0.5, 0.9], 2).astype(np.float32)
    scene = ws.Scene.from_arrays(*merge(*layers), opacity=opacity)
    rec = ws.Receivers.from_points([[0.1, 0.0, 0.2], [0.1, 0.75, 0.2], [0.1, 3.0, 0.2]])
    res = raycast(scene, rec, ws.PointLight(position=(0.0, 2.0, 0.0)))
    assert np.allclose(res.visibility, [0.8 * 0.5 * 0.1, 0.5 * 0.1, 1.0], rtol=1e-6)


def test_empty_receivers_and_no_casters():
    pts, idx = random_soup(np.random.default_rng(0), 5)
    scene = ws.Scene.from_arrays(pts, idx, opacity=np.zeros(5, np.float32))  # nothing casts
    rec = ws.Receivers.from_points(np.zeros((3, 3)))
    assert raycast(scene, rec, LIGHTS["rect"], samples=8).visibility.tolist() == [1.0] * 3
    empty = ws.Receivers.from_points(np.zeros((0, 3)))
    assert raycast(scene, empty, LIGHTS["point"]).visibility.shape == (0,)


def test_shadows_dispatch_and_errors(rng):
    pts, idx = random_soup(rng, 20)
    scene = ws.Scene.from_arrays(pts, idx)
    rec = ws.Receivers.from_points(rng.uniform(-1, 1, (10, 3)))
    auto = ws.shadows(scene, rec, LIGHTS["rect"], samples=16)
    _assert_same(auto, ws.shadows(scene, rec, LIGHTS["rect"], method="raycast", samples=16))
    with pytest.raises(ValueError, match="unknown"):
        ws.shadows(scene, rec, LIGHTS["rect"], method="magic")
    with pytest.raises(TypeError):
        ws.shadows(scene, rec.positions, LIGHTS["rect"])


@pytest.mark.parametrize("crowded", [True, False])
def test_lists_probe_stops_at_its_first_run_where_lists_overflow(rng, monkeypatch, crowded):
    # crowded: scattered receivers under a dense soup, every group's list overflows, so the probe
    # must choose rays after one launch; sparse: a few small casters, lists hold, the probe times on
    n = 3000 if crowded else 6
    pts, idx = random_soup(rng, n, spread=1.0, size=0.25 if crowded else 0.05)
    scene = ws.Scene.from_arrays(pts, idx)
    if crowded:
        rec = ws.Receivers.from_points(rng.uniform(-1.5, 1.5, (64 * rc.HARD_GROUP, 3)) * [1, 0, 1] + [0, -1.4, 0])
    else:
        g = np.linspace(-1.5, 1.5, 46)
        rec = ws.Receivers.from_points(np.stack(np.meshgrid(g, [-1.4], g), -1).reshape(-1, 3))
    real_run, real_probe = rc._probe_run, rc._probe_lists
    launches, picks, starts = [], [], []

    def probe(*a, **k):
        picks.append(real_probe(*a, **k))
        return picks[-1]

    def run(cmd, start, budget_index, budget):  # each timed run of the probe (a replayed launch)
        launches.append(budget)
        starts.append(start)
        real_run(cmd, start, budget_index, budget)

    monkeypatch.setattr(rc, "_probe_lists", probe)
    monkeypatch.setattr(rc, "_probe_run", run)
    a = raycast(scene, rec, LIGHTS["point"], threads=1)
    _assert_same(a, raycast_oracle(scene, rec, LIGHTS["point"]))
    if crowded:
        assert picks == [False] and len(launches) == 1 and launches[0] > 0
    else:
        assert len(launches) >= 6  # both ways timed at three places at least
        # the replayed runs' budgets (both ways) and starts (three places at least)
        assert set(launches[:6]) == {0, rc.HARD_GATHER_VISITS} and len(set(starts)) >= 3


@pytest.mark.parametrize("light_name", ["point", "directional"])
def test_packets_of_hard_segments_equal_oracle(rng, monkeypatch, light_name):
    """Hard groups walking the BVH as packets (``bvh.make_packet_any_hit``): full groups and a
    last, partial one, receivers spread so that a packet's segments part ways at every level, and
    some segments parallel to the axes; bits equal the oracle's, every group walked as a packet."""
    monkeypatch.setattr(rc, "_probe_lists", lambda *a, **k: False)
    pts, idx = random_soup(rng, 400, spread=1.2, size=0.25)
    scene = ws.Scene.from_arrays(pts, idx)
    n = 5 * rc.HARD_GROUP + 7
    pos = rng.uniform(-1.6, 1.6, (n, 3)).astype(np.float32)
    light = LIGHTS[light_name]
    if light_name == "point":
        lp = np.asarray(light.position, np.float32)
        pos[:9, 1:] = lp[1:]  # segments along x
        pos[9:14, [0, 2]] = lp[[0, 2]]  # along y
    rec = ws.Receivers.from_points(pos)
    a = raycast(scene, rec, light)
    _assert_same(a, raycast_oracle(scene, rec, light))
    assert a.counters["raycast/packet groups"] == -(-n // rc.HARD_GROUP)
    assert 0.1 < a.visibility.mean() < 0.9


@pytest.mark.parametrize("light_name", ["rect", "disk", "sphere"])
@pytest.mark.parametrize("m", [1, 32, 45, 64])
def test_shafts_of_soft_samples_equal_oracle(rng, monkeypatch, light_name, m):
    """Area-light receivers walking the BVH with their samples as shafts (``bvh.make_shaft_any_hit``):
    full and partial words, receivers spread so that a shaft's segments part ways, some segments
    parallel to an axis (a receiver straight below or beside a sample); bits equal the oracle's,
    every receiver whose list overflowed walked as shafts."""
    monkeypatch.setattr(rc, "_probe_lists", lambda *a, **k: False)
    pts, idx = random_soup(rng, 300, spread=1.2, size=0.3)
    scene = ws.Scene.from_arrays(pts, idx)
    light = LIGHTS[light_name]
    pos = rng.uniform(-1.6, 1.6, (150, 3)).astype(np.float32)
    s = light.sample_points(m, seed=4).astype(np.float32)
    pos[:6] = s[0] - np.float32([0.0, 2.9, 0.0])  # the segment to sample 0 along y
    pos[6:9] = s[-1] - np.float32([3.1, 0.0, 0.0])  # the segment to the last sample along x
    pos[9:12] = s[m // 2] * np.float32([1.0, -1.0, 1.0])  # ... along y, from below the floor
    rec = ws.Receivers.from_points(pos)
    a = raycast(scene, rec, light, samples=m, seed=4)
    _assert_same(a, raycast_oracle(scene, rec, light, samples=m, seed=4))
    assert a.counters["raycast/shaft receivers"] == len(rec) - a.counters["raycast/gathered receivers"] > 100
    assert 0.05 < a.visibility.mean() < 0.95


def test_packets_scratch_kept_between_calls_and_threads(rng, monkeypatch):
    # the packets' scratch outlives a call (per calling thread): calls of growing and shrinking sizes
    # and one from another thread, the receivers' rows read in place, all equal to the oracle; a
    # scratch kept though smaller than the call's groups fails it
    monkeypatch.setattr(rc, "_probe_lists", lambda *a, **k: False)  # every group walks as a packet
    pts, idx = random_soup(rng, 150)
    scene = ws.Scene.from_arrays(pts, idx)
    light = LIGHTS["point"]
    sets = [rng.uniform(-1.6, 1.6, (k, 3)) for k in (300, 1200, 70, 2000)]
    refs = [raycast_oracle(scene, ws.Receivers.from_points(p), light) for p in sets]
    for p, ref in zip(sets, refs):
        rec = ws.Receivers.from_points(p)
        res = raycast(scene, rec, light, threads=1)
        assert res.counters["raycast/packet groups"] > 0
        _assert_same(res, ref)
        assert np.array_equal(rec.positions, np.asarray(p, np.float32))  # read in place, not written
    import threading

    out = {}
    worker = threading.Thread(target=lambda: out.setdefault("r", raycast(scene, ws.Receivers.from_points(sets[3]),
                                                                         light, threads=1)))
    worker.start()
    worker.join()
    _assert_same(out["r"], refs[3])
    kept = rc._SCRATCH.arrays["cpu"]
    assert kept.shape[0] >= -(-2000 // rc.HARD_GROUP) * rc.RAY_BLOCK
    # kept: a call no larger than the kept scratch gets that very buffer back (on this thread)
    assert rc._packet_scratch(16, "cpu").ptr == rc._packet_scratch(kept.shape[0], "cpu").ptr == kept.ptr
