"""HPC: blocked bits equal to ``raycast`` and the oracle, streaming and memory, the hierarchy, config.

Every comparison is ``np.array_equal`` of ``blocked_bits`` (and visibility) against ``raycast``
with the same samples and, on small cases, the brute-force ``raycast_oracle``. HPC decides single
pairs with the shared predicate of ``geom.py`` on the same caster rows, and whole nodes only with
margins far above rounding, so no mismatch is allowed anywhere, ties included. Exact ties built
on purpose (receivers on a caster's plane, casters touching the light, triangles whose plane holds
light samples) say so.
"""

import hashlib
import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

import warpshadow as ws
from helpers import icosphere, merge, quad, random_soup
from warpshadow.hpc import storage as hpc_storage
from warpshadow.hpc import HpcConfig, hpc
from warpshadow.raycast import raycast, raycast_oracle

ROOT = pathlib.Path(__file__).resolve().parents[1]
LIGHTS = {
    "rect": ws.RectLight(center=(0.13, 2.6, -0.07), normal=(0.05, -1.0, 0.1), width=1.3, height=0.8),
    "disk": ws.DiskLight(center=(-0.21, 2.3, 0.17), normal=(-0.1, -1.0, 0.05), radius=0.7),
    "point": ws.PointLight(position=(0.31, 2.7, -0.13)),
}


def _assert_same(res, ref, rec, name):
    """Exact equality of bits and visibility, the first mismatching receivers printed on failure."""
    assert res.visibility.shape == ref.visibility.shape == (len(rec),)
    if ref.blocked_bits is None:
        assert res.blocked_bits is None
        bad = np.flatnonzero(res.visibility != ref.visibility)
    else:
        assert res.blocked_bits.shape == ref.blocked_bits.shape and res.blocked_bits.dtype == np.uint32
        bad = np.flatnonzero((res.blocked_bits != ref.blocked_bits).any(axis=1) | (res.visibility != ref.visibility))
    if len(bad):
        rows = "\n".join(f"  receiver {i} at {rec.positions[i].tolist()}: hpc {res.visibility[i]!r}, "
                         f"{name} {ref.visibility[i]!r}" for i in bad[:10])
        pytest.fail(f"hpc differs from {name} at {len(bad)} of {len(rec)} receivers:\n{rows}")


def check(casters, rec, light, *, samples=32, seed=0, oracle=True, scene=None, **kw):
    """HPC's result, asserted equal to raycast's (and the oracle's); returns (hpc, raycast)."""
    scene = casters if scene is None else scene
    res = hpc(casters, rec, light, samples=samples, seed=seed, **kw)
    assert res.method == "hpc" and res.visibility.dtype == np.float32
    ref = raycast(scene, rec, light, samples=samples, seed=seed)
    _assert_same(res, ref, rec, "raycast")
    if oracle:
        _assert_same(res, raycast_oracle(scene, rec, light, samples=samples, seed=seed), rec, "raycast_oracle")
    return res, ref


def _ground(half=3.0, y=-1.5, n=1):
    g = np.linspace(-half, half, n + 1)
    x, z = np.meshgrid(g, g, indexing="ij")
    pts = np.stack([x, np.full_like(x, y), z], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    a = (i * (n + 1) + j).reshape(-1)
    b, c, d = a + 1, a + n + 2, a + n + 1
    return pts.astype(np.float32), np.concatenate([np.stack([a, c, b], 1), np.stack([a, d, c], 1)]).astype(np.int32)


def _soup_scene(rng, n_tri=120):
    return ws.Scene.from_arrays(*merge(random_soup(rng, n_tri, spread=1.0, size=0.3), _ground()))


def _receivers(rng, n=600):
    """Receivers in the soup's volume and on the ground below it."""
    k = n // 2
    air = rng.uniform(-1.4, 1.4, (k, 3))
    floor = np.c_[rng.uniform(-3, 3, n - k), np.full(n - k, -1.49), rng.uniform(-3, 3, n - k)]
    return ws.Receivers.from_points(np.concatenate([air, floor]))


def _partial(res):
    return int(np.count_nonzero((res.visibility > 0.0) & (res.visibility < 1.0)))


# --- agreement -------------------------------------------------------------------------------------


@pytest.mark.parametrize("light_name", list(LIGHTS))
@pytest.mark.parametrize("m", [1, 31, 32, 33, 64])
def test_random_soups_equal_raycast_and_oracle(rng, light_name, m):
    scene = _soup_scene(rng)
    rec = _receivers(rng)
    res, _ = check(scene, rec, LIGHTS[light_name], samples=m, seed=7)
    assert 0.05 < res.visibility.mean() < 0.95
    if light_name != "point" and m > 1:
        assert _partial(res) > 50  # penumbrae, not only umbrae and light
    if light_name == "point":
        assert res.num_samples == 1 and res.blocked_bits is None


@pytest.mark.parametrize("light_name", ["rect", "disk"])
def test_256_samples_over_a_ground(rng, light_name):
    scene = _soup_scene(rng, 200)
    cam = ws.Camera(position=(0.3, 4.0, 5.0), target=(0, -1, 0), fov_y_deg=55.0)
    rec = ws.receivers_from_camera(scene, cam, 64, 48)
    res, _ = check(scene, rec, LIGHTS[light_name], samples=256, seed=3, oracle=False)
    assert res.blocked_bits.shape == (len(rec), 8)
    assert _partial(res) > 200


@pytest.mark.parametrize("where", ["close", "far"])
def test_closed_meshes_with_lights_close_and_far(rng, where):
    spheres = [icosphere(2, radius=r, center=c) for r, c in ((0.5, (0.0, 0.0, 0.0)), (0.3, (0.9, 0.5, -0.4)),
                                                             (0.25, (-0.8, -0.6, 0.7)))]
    scene = ws.Scene.from_arrays(*merge(*spheres, _ground()))
    if where == "close":  # just above the top sphere, larger than it
        light = ws.RectLight(center=(0.05, 0.62, 0.03), normal=(0.0, -1.0, 0.0), width=1.6, height=1.2)
    else:
        light = ws.DiskLight(center=(10.0, 60.0, -5.0), normal=(-0.16, -0.98, 0.08), radius=3.0)
    rec = _receivers(rng, 800)
    res, _ = check(scene, rec, light, samples=33, seed=1)
    assert _partial(res) > 20
    inside = np.linalg.norm(rec.positions, axis=1) < 0.45  # inside the closed unit sphere: all blocked
    assert inside.any() and np.all(res.visibility[inside] == 0.0)


def _dense_scene(rng, count=5, subdivisions=3, radius=0.2):
    """Closed icospheres of 1,280 small triangles each (edges about 0.06 of their radius) over a
    ground of receivers, with receivers on the spheres too (just off their surface)."""
    centres = rng.uniform([-1.2, 0.2, -1.2], [1.2, 0.9, 1.2], (count, 3))
    spheres = [icosphere(subdivisions, radius=radius, center=c) for c in centres]
    g = np.linspace(-2.5, 2.5, 36)
    x, z = np.meshgrid(g, g)
    ground = np.stack([x.ravel(), np.full(x.size, -0.2), z.ravel()], 1)
    on = np.concatenate([(p[::7] - c) * 1.002 + c for (p, _), c in zip(spheres, centres)])
    return ws.Scene.from_arrays(*merge(*spheres)), ws.Receivers.from_points(np.concatenate([ground, on]))


DENSE_LIGHTS = {"near": ws.RectLight(center=(0.1, 1.25, 0.0), normal=(0.0, -1.0, 0.0), width=2.2, height=1.7),
                "far": ws.DiskLight(center=(8.0, 40.0, -3.0), normal=(-0.2, -1.0, 0.07), radius=1.0)}
DENSE_CONFIGS = {"clusters off": HpcConfig(cluster_size=1), "clusters on": HpcConfig(),
                 "clusters of 64, shallow frontier": HpcConfig(cluster_size=64, cluster_split=16, units_per_thread=1),
                 "groups only, no sample-by-sample cutoff": HpcConfig(sample_cutoff=0),
                 "every group sample by sample": HpcConfig(sample_cutoff=32),
                 "receiver by receiver off": HpcConfig(point_receivers=0.0),
                 "receiver by receiver wherever a node has live samples": HpcConfig(point_receivers=1e9,
                                                                                     point_candidates=1e9),
                 "few samples by their volumes below every node": HpcConfig(sample_direct=0),
                 "few samples to the receivers directly below every node": HpcConfig(sample_direct=1 << 30,
                                                                                   sample_cutoff=32)}


@pytest.mark.parametrize("where", list(DENSE_LIGHTS))
def test_dense_closed_meshes_clusters_on_and_off(rng, where):
    """Thousands of small triangles (6,400) in closed meshes, a light near them (larger than a
    sphere, just above the highest) and one far: every cluster setting gives raycast's bits."""
    scene, rec = _dense_scene(rng)
    light = DENSE_LIGHTS[where]
    ref = raycast(scene, rec, light, samples=33, seed=2)
    assert _partial(ref) > (100 if where == "near" else 10) and np.count_nonzero(ref.visibility == 1.0) > 100
    assert np.count_nonzero(ref.visibility == 0.0) > 20
    points, direct = {}, {}
    for name, config in DENSE_CONFIGS.items():
        res = hpc(scene, rec, light, samples=33, seed=2, config=config)
        _assert_same(res, ref, rec, f"raycast ({name})")
        points[name] = res.counters["hpc/point receivers"]
        direct[name] = res.counters["hpc/groups cast to their receivers directly"]
    # the receiver-by-receiver cast is taken by default and where forced, and not where it is off
    assert points["receiver by receiver off"] == 0 and points["clusters on"] > 0
    assert points["receiver by receiver wherever a node has live samples"] > points["clusters on"]
    # so are the few samples' direct tests below small nodes
    assert direct["few samples by their volumes below every node"] == 0 < direct["clusters on"]
    assert direct["few samples to the receivers directly below every node"] > direct["clusters on"]


@pytest.mark.parametrize("name, light_path, m", [("cornell", "/World/CeilingLight", 64),
                                                  ("cornell", "/World/CeilingLight", 256),
                                                  ("city", "/World/SkyDisk", 33)])
def test_usd_scenes_with_their_area_lights_equal_raycast(sample_scene, name, light_path, m):
    scene = sample_scene(name)
    light = scene.lights[light_path]
    rec = ws.receivers_from_camera(scene, scene.cameras["/World/Camera"], 64, 48)
    res, _ = check(scene, rec, light, samples=m, oracle=False)
    assert np.count_nonzero(res.visibility == 1.0) > 20 and _partial(res) > 50


# --- where the paper's method is fragile -------------------------------------------------------------


def test_triangles_crossing_the_lights_plane(rng):
    """Big triangles pierce the rect light's plane, some through the light itself: their planes hold
    samples on both sides (and the light's plane cuts them), so the groups straddle."""
    light = LIGHTS["rect"]
    c = np.asarray(light.center)
    tris = []
    for k in range(12):
        p = c + rng.uniform(-1.0, 1.0, 3) * np.array([0.8, 0.6, 0.8])
        tris.append(np.array([p + rng.uniform(-0.9, 0.9, 3) for _ in range(3)]))
    tris.append(np.array([c + (-0.2, -1.0, -0.1), c + (0.3, 1.0, 0.0), c + (0.1, 0.2, 0.6)]))  # through the light
    pts = np.concatenate(tris).astype(np.float32)
    crossing = (pts.reshape(-1, 3), np.arange(len(pts)).reshape(-1, 3))
    scene = ws.Scene.from_arrays(*merge(crossing, random_soup(rng, 60, spread=1.0, size=0.3), _ground()))
    rec = _receivers(rng, 800)
    res, _ = check(scene, rec, light, samples=64, seed=2)
    assert res.counters["hpc/straddling groups"] > 0
    assert _partial(res) > 50


def test_casters_touching_the_light(rng):
    """A wall whose top edge runs through the light's centre, and a plate coplanar with the light
    holding it (exact ties: samples on a caster's plane or edge)."""
    light = ws.RectLight(center=(0.0, 2.0, 0.0), normal=(0.0, -1.0, 0.0), width=1.0, height=0.75)
    wall = quad([(-0.125, 0.5, -1.0), (-0.125, 0.5, 1.0), (-0.125, 2.0, 1.0), (-0.125, 2.0, -1.0)])
    plate = quad([(0.25, 2.0, -0.5), (0.25, 2.0, 0.5), (1.5, 2.0, 0.5), (1.5, 2.0, -0.5)])
    edge = quad([(-1.0, 2.0, 0.0), (-1.0, 1.0, 0.0), (1.0, 1.0, 0.0), (1.0, 2.0, 0.0)])  # edge on the light's axis
    scene = ws.Scene.from_arrays(*merge(wall, plate, edge, random_soup(rng, 40, spread=1.0, size=0.3), _ground()))
    rec = _receivers(rng, 800)
    res, _ = check(scene, rec, light, samples=32, seed=5)
    assert _partial(res) > 50


def test_receivers_on_caster_planes(rng):
    """Receivers exactly on the plane of a caster (dyadic coordinates: ties on purpose), on its
    edges and vertices, and on the plane of a wall; the open segment is not blocked there."""
    x0, x1, z0, z1 = -0.5, 0.75, -0.625, 0.5
    parts = [quad([(x0, 1.0, z0), (x0, 1.0, z1), (x1, 1.0, z1), (x1, 1.0, z0)]),
             quad([(0.25, -1.0, 0.75), (0.25, 3.0, 0.75), (0.25, 3.0, 1.5), (0.25, -1.0, 1.5)])]
    scene = ws.Scene.from_arrays(*merge(*parts, random_soup(rng, 50, spread=1.5, size=0.3)))
    g = np.arange(-1.0, 1.0, 0.0625)
    on_y1 = np.stack(np.meshgrid(g, [1.0], g), -1).reshape(-1, 3)
    corners = np.array([[x0, 1.0, z0], [x1, 1.0, z1], [x0, 1.0, 0.0], [0.0, 1.0, z1]])
    on_x = np.stack(np.meshgrid([0.25], np.arange(-0.5, 2.5, 0.125), np.arange(0.75, 1.5, 0.0625)), -1).reshape(-1, 3)
    rec = ws.Receivers.from_points(np.concatenate([on_y1, corners, on_x, rng.uniform(-1.5, 1.5, (300, 3))]))
    light = ws.RectLight(center=(0.125, 2.5, 0.0625), normal=(0.0, -1.0, 0.0), width=1.0, height=0.5)
    res, _ = check(scene, rec, light, samples=33, seed=0)
    assert _partial(res) > 20


def test_degenerate_and_edge_on_triangles(rng):
    """Zero-area triangles (never block), slivers, and triangles edge-on to the light's centre."""
    light = LIGHTS["disk"]
    c = np.asarray(light.center)
    tris = [np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [1.0, 0.0, 0.0]]),  # collinear
            np.array([[0.2, 0.1, 0.0], [0.2, 0.1, 0.0], [0.4, 0.3, 0.1]]),  # repeated vertex
            np.array([[-0.5, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 1e-7, 0.0]])]  # a sliver
    for _ in range(8):  # planes through the light's centre
        a, b = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)
        tris.append(np.array([a, b, a + 0.3 * (c - a)]))
    pts = np.concatenate(tris).astype(np.float32)
    scene = ws.Scene.from_arrays(*merge((pts, np.arange(len(pts)).reshape(-1, 3)), random_soup(rng, 40), _ground()))
    rec = _receivers(rng, 600)
    check(scene, rec, light, samples=32, seed=4)


# --- the hierarchy, the storage, the knobs ------------------------------------------------------------


def test_the_hierarchy_is_real(rng):
    scene = ws.Scene.from_arrays(*merge(random_soup(rng, 300, spread=1.0, size=0.2), _ground(n=8)))
    cam = ws.Camera(position=(0.3, 4.0, 5.0), target=(0, -1, 0), fov_y_deg=55.0)
    rec = ws.receivers_from_camera(scene, cam, 96, 72)
    res, _ = check(scene, rec, LIGHTS["rect"], samples=64, oracle=False)
    c = res.counters
    pairs = len(rec) * 64 * scene.num_triangles
    assert c["hpc/volume tests"] < pairs / 100
    assert c["hpc/receiver tests"] < pairs / 100
    assert c["hpc/triangle casts culled at their start"] > c["hpc/triangle casts"] // 2
    assert c["hpc/early terminations"] > 0
    blocked = int(np.unpackbits(res.blocked_bits.view(np.uint8)).sum())
    assert c["hpc/bits set"] < blocked  # whole nodes decided at once: fewer writes than blocked pairs
    assert c["hpc/bit storage bytes"] > 0 and c["hpc/dense bit bytes"] == 4 * len(rec) * 2


def test_clusters_cull_for_all_their_triangles(rng):
    """A dense mesh under a far light, each triangle's shadow a small patch of a large ground: the
    clusters' volumes cull whole subtrees for all their triangles (counted), so the per-triangle
    triangles visit far fewer nodes, and need fewer volume tests, than casting each triangle from
    the units' roots, with the same bits."""
    scene, rec = _dense_scene(rng, count=4)
    light = DENSE_LIGHTS["far"]
    kw = {"samples": 32, "seed": 1, "threads": 1}
    # split_size 64 (the default until the leaves' predicate went to vectors): with 32 the whole
    # light's descent goes one level deeper for clusters and single triangles alike, and the
    # ratio below sits at 2.99x
    base = {"units_per_thread": 2, "cluster_split": 64, "split_size": 64}
    off = hpc(scene, rec, light, config=HpcConfig(cluster_size=1, **base), **kw)
    on = hpc(scene, rec, light, config=HpcConfig(cluster_size=16, **base), **kw)
    _assert_same(on, off, rec, "hpc without clusters")
    _assert_same(on, raycast(scene, rec, light, **kw), rec, "raycast")
    c, c0 = on.counters, off.counters
    assert c["hpc/cluster-unit pairs"] == c["hpc/work units"] * -(-c["hpc/triangles"] // 16)
    assert c["hpc/cluster node culls"] > 0 and c["hpc/clusters culled at unit roots"] > 0
    assert c0["hpc/cluster volume tests"] == 0 and c0["hpc/triangle casts"] == c0["hpc/work units"] * 5120
    # the upper levels are shared: triangle-level node visits drop several times over; what is
    # left of the volume tests is mostly the per-receiver tests at the leaves, which stay per triangle
    assert c["hpc/node visits"] * 3 < c0["hpc/node visits"]
    assert c["hpc/volume tests"] + c["hpc/cluster volume tests"] < 0.8 * c0["hpc/volume tests"]


def test_small_triangles_reach_few_samples_per_node(rng):
    """On a dense mesh under a near, large light, only the samples inside a triangle's projection
    from a node's box onto the light go on below it: with the sample-by-sample cutoff most groups
    go down one sample at a time, so the group descent reaches under half the leaves it reaches
    without the cutoff; both give raycast's bits. Both take far fewer predicate calls than the
    (receiver, sample, triangle) triples a cast without any hierarchy would test."""
    scene, rec = _dense_scene(rng, count=3)
    light = DENSE_LIGHTS["near"]
    kw = {"samples": 64, "seed": 3, "threads": 1}
    ref = raycast(scene, rec, light, **kw)
    # the receiver-by-receiver cast and the samples' direct tests off: they take over most of
    # these nodes (and are tested apart)
    groups = hpc(scene, rec, light, config=HpcConfig(sample_cutoff=0, point_receivers=0.0, sample_direct=0), **kw)
    one_by_one = hpc(scene, rec, light, config=HpcConfig(point_receivers=0.0, sample_direct=0), **kw)
    for res, name in ((groups, "cutoff 0"), (one_by_one, "default cutoff")):
        _assert_same(res, ref, rec, f"raycast ({name})")
        assert res.counters["hpc/receiver tests"] * 100 < len(rec) * 64 * scene.num_triangles
    c, c0 = one_by_one.counters, groups.counters
    assert c0["hpc/groups cast sample by sample"] == 0 < c["hpc/groups cast sample by sample"]
    assert c["hpc/leaf visits"] * 2 < c0["hpc/leaf visits"]


def test_knobs_threads_and_strict_mode_do_not_change_a_bit(rng):
    scene = _soup_scene(rng, 150)
    rec = _receivers(rng, 700)
    light = LIGHTS["disk"]
    ref = hpc(scene, rec, light, samples=40, seed=9)
    for kw in ({"threads": 1}, {"threads": 3}, {"config": HpcConfig(umbra=False)},
               {"config": HpcConfig(leaf_size=2, split_size=1, chunk_size=7, units_per_thread=1)},
               {"config": HpcConfig(leaf_size=64, split_size=100000, low_fraction=0.3, depth_cap=3)},
               {"config": HpcConfig(cluster_size=1)}, {"config": HpcConfig(cluster_size=3, cluster_split=1)},
               {"config": HpcConfig(small_edge=1e9, small_split=1)}, {"config": HpcConfig(sample_cutoff=0)},
               {"config": HpcConfig(sample_cutoff=32, split_size=8)}, {"config": HpcConfig(point_receivers=0.0)},
               {"config": HpcConfig(point_receivers=1e9, point_candidates=1e9, split_size=64)},
               {"config": HpcConfig(sample_direct=0)},
               {"config": HpcConfig(sample_direct=1 << 30, sample_cutoff=32, split_size=8, point_receivers=0.0)}):
        _assert_same(hpc(scene, rec, light, samples=40, seed=9, **kw), ref, rec, f"hpc {kw}")
    # umbrae decide whole nodes on the volume path (the receiver-by-receiver cast and the samples'
    # direct tests decide none, so they are off here: this soup's small triangles would take them
    # at most nodes)
    off = {"point_receivers": 0.0, "sample_direct": 0}
    volumes = hpc(scene, rec, light, samples=40, seed=9, config=HpcConfig(**off))
    strict = hpc(scene, rec, light, samples=40, seed=9, config=HpcConfig(umbra=False, **off))
    _assert_same(strict, ref, rec, "hpc strict")
    assert strict.counters["hpc/receiver tests"] > volumes.counters["hpc/receiver tests"]


def test_the_schedule_changes_no_work(rng):
    """The same work units (``units_per_thread`` x threads equal) cast on 1 or 3 threads, with one
    chunk in flight or many: each unit takes its chunks in order, so every work counter is equal,
    not only the bits."""
    scene = _soup_scene(rng, 300)
    rec = _receivers(rng, 900)
    light = LIGHTS["rect"]
    runs = [hpc(scene, rec, light, samples=64, threads=t, config=HpcConfig(chunk_size=20, units_per_thread=u,
                                                                           chunks_in_flight=w))
            for t, u, w in ((1, 6, 1), (3, 2, 1), (3, 2, 8), (2, 3, 3))]
    work = [{k: v for k, v in r.counters.items() if k != "hpc/pool grows"} for r in runs]
    assert work[0]["hpc/work units"] >= 6 and work[0]["hpc/triangle casts"] > 0
    for r, w in zip(runs[1:], work[1:]):
        _assert_same(r, runs[0], rec, "hpc on one thread")
        assert w == work[0]


def test_receiver_keys_kernel_equals_numpy_morton(rng):
    """The tree's sort keys from the kernel: the NumPy Morton code of each receiver's cell above its
    index, ties and a flat axis included."""
    import warp as wp

    from warpshadow.hpc.storage import _morton3, receiver_keys_kernel

    p = (rng.normal(size=(5000, 3)) * [3.0, 0.0, 7.0]).astype(np.float32)
    p[:10] = p[0]
    lo, hi = p.min(axis=0).astype(np.float64), p.max(axis=0).astype(np.float64)
    ext = np.where(hi > lo, hi - lo, 1.0)
    cells = np.clip((p.astype(np.float64) - lo) / ext * 1024.0, 0, 1023).astype(np.int64)
    want = (_morton3(cells) << np.uint64(32)) | np.arange(len(p), dtype=np.uint64)
    key = wp.empty(len(p), dtype=wp.uint64, device="cpu")
    wp.launch(receiver_keys_kernel, dim=len(p), inputs=[0, wp.array(p, dtype=wp.vec3), wp.vec3d(*lo), wp.vec3d(*ext)],
              outputs=[key], device="cpu")
    assert len(np.unique(cells[:, 0])) > 500 and np.array_equal(key.numpy(), want)


def test_push_down_and_column_bounds_equal_their_numpy_references(rng):
    """The push-down kernel leaves every node's mask the OR of its path's (root to node), as the
    level-by-level NumPy loop it replaced did, on a real tree with random masks; the receivers'
    per-column bounds equal NumPy's axis-0 reductions, NaN-free ties and a flat axis included."""
    import warp as wp

    from warpshadow.hpc.hpc import _column_bounds

    p = (rng.normal(size=(3000, 3)) * [2.0, 0.0, 5.0]).astype(np.float32)
    p[:7] = p[0]
    lo, hi = _column_bounds(p)
    assert lo.dtype == hi.dtype == np.float32
    assert np.array_equal(lo, p.min(axis=0)) and np.array_equal(hi, p.max(axis=0))
    rec = hpc_storage._Receivers(p, (lo.astype(np.float64), hi.astype(np.float64)), HpcConfig(leaf_size=8), 2, "cpu")
    storage = hpc_storage._Storage(rec, 3, 96, "cpu")
    masks = rng.integers(0, 2**32, size=(rec.n_nodes, 3), dtype=np.uint64).astype(np.uint32)
    masks &= rng.integers(0, 2**32, size=masks.shape, dtype=np.uint64).astype(np.uint32)  # sparser
    storage.store.mask = wp.array(masks, dtype=wp.uint32, device="cpu")
    storage.push_down(rec)
    parent = rec.tree.parent.numpy()
    assert parent[0] == -1 and (parent[1:] < np.arange(1, rec.n_nodes)).all()  # preorder
    want = masks.copy()
    for k in range(rec.n_nodes):
        a = parent[k]
        while a >= 0:
            want[k] |= masks[a]
            a = parent[a]
    assert rec.n_nodes > 300 and np.array_equal(storage.store.mask.numpy(), want)


def test_setup_sides_equal_the_sample_by_sample_ones(rng):
    """The set-up's sides of each triangle's plane that hold samples (the light's box first, the
    samples one by one only where the plane passes near it) equal those from every sample, for
    triangles far from the light, near it and cutting through it, and for planes through samples."""
    import warp as wp

    from warpshadow.hpc.hpc import HpcConfig, _prepare_chunk
    from warpshadow.hpc.volumes import _HAS_NEAR, _HAS_NEG, _HAS_POS, _light_set

    light = LIGHTS["rect"]
    lset, pts = _light_set(light, 256, 3, 0.0, np.zeros(3), "cpu")
    near = 1e-6 * 4.0
    lset.near = wp.float64(near)
    c = np.asarray(light.center, np.float64)
    tri = c + rng.normal(size=(3000, 3, 3)) * np.r_[np.full(1000, 0.3), np.full(1000, 1.5), np.full(1000, 6.0)][:, None, None]
    tri[:100, 0] = pts[rng.integers(0, len(pts), 100)]  # planes through a sample: near on that side
    tri[100:200] = pts[rng.integers(0, len(pts), (100, 3))]  # in the light's plane
    n = np.asarray(light.normal, np.float64) / np.linalg.norm(light.normal)
    e1 = np.cross(n, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    flat = rng.normal(size=(200, 3, 2)) @ np.stack([e1, np.cross(n, e1)])
    off = np.r_[np.full(50, 0.5), np.full(50, -0.5), np.full(50, 1.5), np.full(50, -3.0)] * near
    tri[200:400] = c + flat + (off[:, None] * n)[:, None]  # parallel to the light, within 3 near of it
    part = tri.astype(np.float32)
    box = (c - 10.0, c + 10.0)
    tris, _ = _prepare_chunk(part, lset, box, HpcConfig(), 1e-8, 0.0, c, "cpu")
    status, sides, nh = tris.status.numpy(), tris.sides.numpy(), tris.nhat.numpy()
    v = np.einsum("tsk,tk->ts", pts.astype(np.float64)[None] - part[:, :1].astype(np.float64), nh)
    want = (np.where((v > near).any(1), _HAS_POS, 0) | np.where((v < -near).any(1), _HAS_NEG, 0)
            | np.where((np.abs(v) <= near).any(1), _HAS_NEAR, 0))
    live = status == 1
    assert live.sum() > 2500
    for flag in (_HAS_POS, _HAS_NEG, _HAS_NEAR):
        assert ((want[live] & flag) != 0).sum() > 100
    assert ((want[live] & (_HAS_POS | _HAS_NEG)) == (_HAS_POS | _HAS_NEG)).sum() > 100
    assert np.array_equal(sides[live], want[live])


def test_streamed_schedule_order_window_and_grow():
    """``run_streamed`` with a fake cast: every unit takes every chunk once and in order (again
    after running out), no more than ``window`` chunks are set up and not retired, ``grow`` runs
    only with no cast running, chunks retire in order on the calling thread, and an error of the
    source reaches the caller."""
    import threading

    from warpshadow.hpc.schedule import run_streamed

    units, chunks, window = 5, 23, 3
    lock = threading.Lock()
    seen = {u: [] for u in range(units)}
    state = {"casting": 0, "in_flight": 0, "most": 0, "grows": 0}
    short = {(1, 4), (3, 4), (3, 9), (0, 22)}  # (unit, chunk) that run out of room once
    retired = []

    def prepare(k, part):
        with lock:
            state["in_flight"] += 1
            state["most"] = max(state["most"], state["in_flight"])
        return part * 10

    def cast(u, k, job):
        assert job == k * 10
        with lock:
            state["casting"] += 1
        seen[u].append(k)
        with lock:
            state["casting"] -= 1
            if (u, k) in short:
                short.discard((u, k))
                return True
        return False

    def grow():
        assert state["casting"] == 0
        state["grows"] += 1

    def retire(k, job):
        assert threading.current_thread() is threading.main_thread()
        with lock:
            state["in_flight"] -= 1
        retired.append(k)

    for threads in (1, 3):
        short = {(1, 4), (3, 4), (3, 9), (0, 22)}
        seen = {u: [] for u in range(units)}
        retired.clear()
        state.update(in_flight=0, most=0, grows=0)
        run_streamed(iter(range(chunks)), prepare, cast, grow, lambda: np.ones(units), threads=threads,
                     window=window, retire=retire)
        again = {1: [4], 3: [4, 9], 0: [22]}
        for u in range(units):  # each cast that ran out is repeated right after, nothing else is
            want = sorted(list(range(chunks)) + again.get(u, []))
            assert seen[u] == want
        assert retired == list(range(chunks)) and 1 <= state["most"] <= window and state["grows"] >= 3

    def bad():
        yield 0
        raise ValueError("a bad chunk")

    with pytest.raises(ValueError, match="a bad chunk"):
        run_streamed(bad(), prepare, cast, grow, lambda: np.ones(units), threads=2, window=window)


def test_work_split_by_estimated_cost(rng):
    """``parallel.chunk_ranges`` with a cost per element: contiguous ranges covering every element
    once, none holding more than its share of the work plus one element's."""
    from warpshadow.parallel import chunk_ranges

    for n, threads in ((1, 2), (7, 2), (40, 2), (1000, 3)):
        cost = rng.pareto(1.2, n) + 0.01  # heavy-tailed, as units under a shadow are
        ranges = chunk_ranges(n, threads, min_chunk=1, chunks_per_thread=8, cost=cost)
        assert ranges[0][0] == 0 and ranges[-1][1] == n and all(a[1] == b[0] for a, b in zip(ranges, ranges[1:]))
        count = min(threads * 8, n)
        assert max(cost[a:b].sum() for a, b in ranges) <= cost.sum() / count + cost.max() + 1e-9


def test_bit_storage_grows_on_demand_without_losing_a_bit(rng, monkeypatch):
    scene = _soup_scene(rng, 150)
    rec = _receivers(rng, 700)
    ref = raycast(scene, rec, LIGHTS["rect"], samples=64)
    monkeypatch.setattr(hpc_storage, "POOL_START_WORDS", 1)
    monkeypatch.setattr(hpc_storage, "POOL_START_DIVISOR", 1 << 30)  # every stretch starts at one word
    res = hpc(scene, rec, LIGHTS["rect"], samples=64, config=HpcConfig(chunk_size=16))
    # units that run out stall together until no cast runs, so the pool is reallocated fewer times
    # than stretches grow (each 4x from one word: several times per unit)
    assert res.counters["hpc/pool stretch grows"] >= 3 and res.counters["hpc/pool grows"] >= 1
    _assert_same(res, ref, rec, "raycast")
    # fully lit receivers take no words: the pool holds fewer words than receivers x words
    assert res.counters["hpc/pool words used"] < len(rec) * 2


def _stream_child(copies):
    """Run ``hpc_stream_child.py`` in a fresh process; its JSON line."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, str(ROOT / "tests" / "hpc_stream_child.py"), str(copies)], env=env,
                         capture_output=True, text=True, check=True, timeout=600)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_streamed_triangles_peak_rss_does_not_grow_with_their_number():
    """Peak RSS (Warp's buffers are not Python allocations, so not ``tracemalloc``) of one process
    streaming a dense scene (7,680 triangles of closed icospheres) once and of one streaming it ten
    times: within 4 MiB of each other, where keeping the set-up of the nine extra copies (about
    0.6 KiB a triangle: vertices, planes, two volumes) would take about 40 MiB. Same bits, equal to
    raycast's on one copy."""
    from hpc_stream_child import scene_and_receivers

    one, ten = _stream_child(1), _stream_child(10)
    assert ten["triangles"] == 10 * one["triangles"] == 76800
    assert ten["bits"] == one["bits"] and ten["storage"] == one["storage"]
    scene, rec, light = scene_and_receivers()
    ref = raycast(scene, rec, light, samples=32)
    assert hashlib.sha1(ref.blocked_bits.tobytes()).hexdigest() == one["bits"]
    assert 0.02 < ref.visibility.mean() < 0.98 and _partial(ref) > 50
    assert ten["peak_kib"] <= one["peak_kib"] + 4096, (one, ten)


def test_progress_over_triangles(rng):
    scene = _soup_scene(rng, 100)
    rec = _receivers(rng, 200)
    calls = []
    hpc(scene, rec, LIGHTS["rect"], samples=8, config=HpcConfig(chunk_size=30), progress=lambda d, t: calls.append((d, t)))
    assert calls[-1] == (scene.num_triangles, scene.num_triangles)
    assert [d for d, _ in calls] == sorted(d for d, _ in calls) and len(calls) == -(-scene.num_triangles // 30)
    streamed = []
    hpc(iter([scene.caster_table()[0]]), rec, LIGHTS["rect"], samples=8, progress=lambda d, t: streamed.append(t))
    assert streamed == [None]


# --- API and errors ---------------------------------------------------------------------------------


def test_lights_and_inputs_hpc_cannot_take(rng):
    scene = _soup_scene(rng, 20)
    rec = _receivers(rng, 20)
    for light in (ws.DirectionalLight(direction=(0.2, -1.0, 0.1)), ws.SphereLight(center=(0, 3, 0), radius=0.2)):
        with pytest.raises(ValueError, match="hpc takes point, spot, rect and disk lights"):
            hpc(scene, rec, light)
    translucent = ws.Scene.from_arrays(scene.points, scene.indices, opacity=np.full(scene.num_triangles, 0.5))
    with pytest.raises(ValueError, match="binary visibility"):
        hpc(translucent, rec, LIGHTS["rect"])
    with pytest.raises(ValueError, match=r"\(k, 3, 3\)"):
        hpc(iter([np.zeros((4, 3))]), rec, LIGHTS["rect"])
    with pytest.raises(ValueError, match="NaN"):
        hpc(np.full((2, 3, 3), np.nan), rec, LIGHTS["rect"])
    with pytest.raises(TypeError):
        hpc(scene, rec.positions, LIGHTS["rect"])
    with pytest.raises(TypeError, match="HpcConfig"):
        ws.shadows(scene, rec, LIGHTS["rect"], method="hpc", config=object())
    with pytest.raises(ValueError):
        hpc(scene, rec, LIGHTS["rect"], samples=0)
    for bad in ({"leaf_size": 0}, {"split_size": 1.5}, {"chunk_size": -1}, {"depth_cap": 99}, {"low_fraction": 1.0},
                {"units_per_thread": True}, {"cluster_size": 0}, {"cluster_split": 2.5}, {"small_edge": -1.0},
                {"small_edge": float("nan")}, {"small_split": 0}, {"sample_cutoff": -1}, {"sample_cutoff": 33},
                {"sample_cutoff": 2.5}, {"point_receivers": -1.0}, {"point_candidates": float("inf")},
                {"point_receivers": True}, {"sample_direct": -1}, {"sample_direct": 1.5}, {"sample_direct": True}):
        with pytest.raises(ValueError):
            HpcConfig(**bad)


def test_shadows_dispatch_spot_lights_empty_inputs(rng):
    scene = _soup_scene(rng, 60)
    rec = _receivers(rng, 300)
    assert "hpc" in ws.available_methods()
    via = ws.shadows(scene, rec, LIGHTS["rect"], method="hpc", samples=48, seed=2)
    _assert_same(via, hpc(scene, rec, LIGHTS["rect"], samples=48, seed=2), rec, "hpc")
    spot = ws.SpotLight(position=(-0.4, 2.2, 0.3), direction=(0.15, -1.0, 0.05), cone_angle_deg=30.0)
    check(scene, rec, spot)  # the cone limits emission, not visibility
    empty = ws.Receivers.from_points(np.zeros((0, 3)))
    out = hpc(scene, empty, LIGHTS["rect"], samples=8)
    assert out.visibility.shape == (0,) and out.blocked_bits.shape == (0, 1)
    none = hpc(iter([]), rec, LIGHTS["rect"], samples=8)
    assert np.all(none.visibility == 1.0) and not none.blocked_bits.any()
    # opacity 0 (casts nothing) and 1 (opaque) only: binary visibility, as raycast has it
    binary = ws.Scene.from_arrays(scene.points, scene.indices,
                                  opacity=rng.choice([0.0, 1.0], scene.num_triangles).astype(np.float32))
    res, _ = check(binary, rec, LIGHTS["rect"], samples=16)
    assert res.counters["hpc/triangles"] == len(binary.caster_ids()) < scene.num_triangles


@pytest.mark.parametrize("light_name", ["rect", "disk", "point"])
def test_a_session_casts_on_into_one_storage_its_calls_equal_one_call_on_their_triangles(rng, light_name):
    """``HpcSession``: calls on disjoint parts of the casters (one empty, and chunks smaller than a
    part, so a call streams several) each give the bits of every triangle cast so far, equal to
    raycast_oracle's on those triangles; the last equals raycast's on the whole scene. The session
    refuses another problem's receivers or light."""
    from warpshadow.hpc import HpcSession

    scene = _soup_scene(rng)
    rec = _receivers(rng, 300)
    light = LIGHTS[light_name]
    ids = rng.permutation(scene.caster_ids())
    tris = scene.points[scene.indices[ids]]
    cuts = [0, 7, 7, 60, len(ids)]
    session = HpcSession()
    kept = []
    for i, j in zip(cuts[:-1], cuts[1:]):
        res = hpc(tris[i:j], rec, light, samples=32, seed=3, session=session, config=HpcConfig(chunk_size=16))
        so_far = ws.Scene.from_arrays(tris[:j].reshape(-1, 3), np.arange(3 * j, dtype=np.int32).reshape(-1, 3))
        ref = raycast_oracle(so_far, rec, light, samples=32, seed=3)
        assert np.array_equal(res.visibility, ref.visibility)
        if light.is_area:
            assert np.array_equal(res.blocked_bits, ref.blocked_bits)
        kept.append((res, ref))
    assert session.runs == len(cuts) - 1 and session.triangles == len(ids)
    # a later call writes into the session's storage, never into an earlier call's result
    for res, ref in kept:
        assert np.array_equal(res.visibility, ref.visibility)
        if light.is_area:
            assert np.array_equal(res.blocked_bits, ref.blocked_bits)
    whole = raycast(scene, rec, light, samples=32, seed=3)
    assert np.array_equal(res.visibility, whole.visibility)
    assert 0.05 < res.visibility.mean() < 0.95
    with pytest.raises(ValueError, match="HpcSession"):
        hpc(tris[:5], _receivers(rng, 300), light, samples=32, seed=3, session=session,
            config=HpcConfig(chunk_size=16))
    with pytest.raises(ValueError, match="HpcSession"):
        hpc(tris[:5], rec, light, samples=32, seed=4, session=session, config=HpcConfig(chunk_size=16))
    with pytest.raises(TypeError, match="HpcSession"):
        hpc(tris[:5], rec, light, session=object())


def _bounds_pair_kernel():
    import warp as wp

    from warpshadow.hpc.volumes import LightSet, Tris, _proj_bounds_lanes, proj_bounds_scalar

    @wp.kernel(enable_backward=False)
    def pair(lo: wp.array[wp.vec3d], hi: wp.array[wp.vec3d], tris: Tris, light: LightSet, m: wp.float64,
             a: wp.array[wp.vec4d], b: wp.array[wp.vec4d]):
        i = wp.tid()
        a[i] = proj_bounds_scalar(lo[i], hi[i], i, tris, light, m)
        b[i] = _proj_bounds_lanes(lo[i], hi[i], tris.local[3 * i], tris.local[3 * i + 1], tris.local[3 * i + 2],
                                  tris.hmax[i] + m, light.frame, light.origin, light.thick, m)

    return pair


def test_projection_bounds_in_vectors_equal_the_scalar_loop_bit_for_bit(rng):
    """The eight corners' projection bounds in 8-wide vectors (``_proj_bounds_lanes``) equal the
    scalar loop's (``proj_bounds_scalar``) bit for bit, signs of zero included: random boxes and
    triangles in a rotated frame, boxes with a corner exactly at the triangle's height (the whole
    plane) or just past it, points, corners sharing coordinates with vertices, equal bounds from
    several corners (ties), zero thickness."""
    import warp as wp

    from warpshadow.hpc.volumes import LightSet, Tris

    pair = _bounds_pair_kernel()
    n = 4000
    for frame, origin, thick in ((np.linalg.qr(rng.normal(size=(3, 3)))[0], rng.normal(size=3), 1e-7),
                                 (np.eye(3), np.zeros(3), 0.0)):
        local = rng.normal(size=(n, 3, 3))
        local[:, :, 2] = -np.abs(local[:, :, 2]) - rng.uniform(0.0, 2.0, (n, 1))
        hmax = local[:, :, 2].max(axis=1)
        m = 1e-9
        lo = rng.normal(size=(n, 3)) * 2.0
        lo[:, 2] = hmax + m + rng.uniform(0.0, 3.0, n)
        hi = lo + rng.uniform(0.0, 2.0, (n, 3)) * (rng.random((n, 1)) < 0.9)  # a tenth are points
        k = np.arange(n)
        lo[k % 7 == 1, 2] = hmax[k % 7 == 1] + m  # a corner exactly at the height: the whole plane
        lo[k % 7 == 2, 2] = np.nextafter(hmax[k % 7 == 2] + m, np.inf)
        s = k % 7 == 3
        lo[s, :2] = local[s, 0, :2]  # corners over the vertices: zero offsets, ties between corners
        hi[s, :2] = lo[s, :2]
        s = k % 7 == 4
        hi[s, 0] = lo[s, 0] = local[s, 1, 0]
        # boxes given in the light's frame: back to the world for the scalar code's frame * (p - origin)
        wlo, whi = lo @ frame + origin, hi @ frame + origin
        wlo, whi = np.minimum(wlo, whi), np.maximum(wlo, whi)
        tris = Tris()
        tris.local = wp.array(local.reshape(-1, 3), dtype=wp.vec3d)
        tris.hmax = wp.array(hmax, dtype=wp.float64)
        light = LightSet()
        light.frame = wp.mat33d(*frame.ravel())
        light.origin = wp.vec3d(*origin)
        light.thick = wp.float64(thick)
        for box_lo, box_hi in ((lo, hi), (wlo, whi)):
            a = wp.zeros(n, dtype=wp.vec4d)
            b = wp.zeros(n, dtype=wp.vec4d)
            wp.launch(pair, dim=n, inputs=[wp.array(box_lo, dtype=wp.vec3d), wp.array(box_hi, dtype=wp.vec3d), tris,
                                           light, wp.float64(m)], outputs=[a, b])
            a, b = a.numpy(), b.numpy()
            assert np.array_equal(a.view(np.int64), b.view(np.int64))
            whole = a[:, 0] == -1e300
            assert 0 < whole.sum() < n - 1000


def _point_pair_kernel():
    import warp as wp

    from warpshadow.hpc.volumes import LightSet, Tris, point_bounds, proj_bounds_scalar

    @wp.kernel(enable_backward=False)
    def pair(p: wp.array[wp.vec3d], tris: Tris, light: LightSet, m: wp.float64, a: wp.array[wp.vec4d],
             b: wp.array[wp.vec4d]):
        i = wp.tid()
        a[i] = proj_bounds_scalar(p[i], p[i], i, tris, light, m)
        b[i] = point_bounds(p[i], i, tris, light, m)

    return pair


def test_point_bounds_equal_the_box_bounds_of_the_point_bit_for_bit(rng):
    """A receiver's own projection bounds (``point_bounds``, one corner) equal
    ``proj_bounds_scalar`` of the box ``[p, p]`` bit for bit: random points and triangles in a
    rotated frame and the identity, points exactly at the triangle's height plus the margin (the
    whole plane), just past it, and over a vertex (zero offsets)."""
    import warp as wp

    from warpshadow.hpc.volumes import LightSet, Tris

    pair = _point_pair_kernel()
    n = 3000
    for frame, origin, thick in ((np.linalg.qr(rng.normal(size=(3, 3)))[0], rng.normal(size=3), 1e-7),
                                 (np.eye(3), np.zeros(3), 0.0)):
        local = rng.normal(size=(n, 3, 3))
        local[:, :, 2] = -np.abs(local[:, :, 2]) - rng.uniform(0.0, 2.0, (n, 1))
        hmax = local[:, :, 2].max(axis=1)
        m = 1e-9
        q = rng.normal(size=(n, 3)) * 2.0
        q[:, 2] = hmax + m + rng.uniform(-1.0, 3.0, n)
        k = np.arange(n)
        q[k % 5 == 1, 2] = hmax[k % 5 == 1] + m
        q[k % 5 == 2, 2] = np.nextafter(hmax[k % 5 == 2] + m, np.inf)
        q[k % 5 == 3, :2] = local[k % 5 == 3, 0, :2]
        p = q @ frame + origin  # the scalar code takes world points to the frame itself
        tris = Tris()
        tris.local = wp.array(local.reshape(-1, 3), dtype=wp.vec3d)
        tris.hmax = wp.array(hmax, dtype=wp.float64)
        light = LightSet()
        light.frame = wp.mat33d(*frame.ravel())
        light.origin = wp.vec3d(*origin)
        light.thick = wp.float64(thick)
        a = wp.zeros(n, dtype=wp.vec4d)
        b = wp.zeros(n, dtype=wp.vec4d)
        wp.launch(pair, dim=n, inputs=[wp.array(p, dtype=wp.vec3d), tris, light, wp.float64(m)], outputs=[a, b])
        a, b = a.numpy(), b.numpy()
        assert np.array_equal(a.view(np.int64), b.view(np.int64))
        whole = a[:, 0] == -1e300
        assert 0 < whole.sum() < n - 1000


def _point_lanes_kernel():
    import warp as wp

    from warpshadow.geom import to_f64
    from warpshadow.hpc.volumes import Index8, LightSet, Tris, point_bounds, point_bounds_lanes

    @wp.kernel(enable_backward=False)
    def pair(p: wp.array[wp.vec3], idx: wp.array2d[wp.int32], n: wp.array[wp.int32], tris: Tris, light: LightSet,
             m: wp.float64, a: wp.array2d[wp.vec4d], b: wp.array2d[wp.vec4d]):
        t = wp.tid()
        ks = Index8()
        for k in range(8):
            ks[k] = idx[t, k]
        bs = point_bounds_lanes(p, ks, n[t], t, tris, light, m)
        for k in range(n[t]):
            a[t, k] = point_bounds(to_f64(p[ks[k]]), t, tris, light, m)
            b[t, k] = wp.vec4d(bs[k], bs[8 + k], bs[16 + k], bs[24 + k])

    return pair


def test_point_bounds_in_lanes_equal_point_bounds_bit_for_bit(rng):
    """Eight receivers' bounds at once (``point_bounds_lanes``, the receiver-by-receiver cast's)
    equal ``point_bounds`` of each, bit for bit: random float32 receivers and triangles in a rotated
    frame and the identity, any count of lanes from 1 to 8 (the rest repeat the last), receivers
    exactly at the triangle's height plus the margin (the whole plane; fails for ``<`` in place of
    ``<=``), just past it, and over a vertex (zero offsets)."""
    import warp as wp

    from warpshadow.hpc.volumes import LightSet, Tris

    pair = _point_lanes_kernel()
    n, r = 2000, 8 * 2000
    for frame, origin, thick, m in ((np.linalg.qr(rng.normal(size=(3, 3)))[0], rng.normal(size=3), 1e-7, 1e-9),
                                    (np.eye(3), np.zeros(3), 0.0, 0.0)):
        local = rng.normal(size=(n, 3, 3))
        local[:, :, 2] = -np.abs(local[:, :, 2]) - rng.uniform(0.0, 2.0, (n, 1))
        q = (rng.normal(size=(r, 3)) * 2.0).astype(np.float32)
        idx = rng.integers(0, r, (n, 8)).astype(np.int32)
        hmax = local[:, :, 2].max(axis=1)
        q[idx[:, 0], 2] = (hmax + m + rng.uniform(-1.0, 3.0, n)).astype(np.float32)
        q[idx[:, 1], :2] = local[:, 0, :2].astype(np.float32)
        p = (q.astype(np.float64) @ frame + origin).astype(np.float32)
        if thick == 0.0:  # the identity frame: the height exactly at some receivers, and just below
            hmax = p[idx[:, 2], 2].astype(np.float64) - m
            k = np.arange(n) % 3 == 1
            hmax[k] = np.nextafter(hmax[k], -np.inf)
            local[:, :, 2] = np.minimum(local[:, :, 2], hmax[:, None])
            local[:, 0, 2] = hmax
        tris = Tris()
        tris.local = wp.array(local.reshape(-1, 3), dtype=wp.vec3d)
        tris.hmax = wp.array(hmax, dtype=wp.float64)
        light = LightSet()
        light.frame = wp.mat33d(*frame.ravel())
        light.origin = wp.vec3d(*origin)
        light.thick = wp.float64(thick)
        cnt = rng.integers(1, 9, n).astype(np.int32)
        a = wp.zeros((n, 8), dtype=wp.vec4d)
        b = wp.zeros((n, 8), dtype=wp.vec4d)
        wp.launch(pair, dim=n, inputs=[wp.array(p, dtype=wp.vec3), wp.array(idx), wp.array(cnt), tris, light,
                                       wp.float64(m)], outputs=[a, b])
        a, b = a.numpy(), b.numpy()
        assert np.array_equal(a.view(np.int64), b.view(np.int64))
        used = np.arange(8)[None, :] < cnt[:, None]
        whole = (a[:, :, 0] == -1e300) & used
        assert 0 < whole.sum() < used.sum() - 1000


def _within_pair_kernel():
    import warp as wp

    from warpshadow.hpc.traversal import _within_lanes

    @wp.kernel(enable_backward=False)
    def pair(reach: wp.array[wp.vec4d], uv: wp.array[wp.vec2d], n: wp.array[wp.int32], a: wp.array[wp.uint32],
             b: wp.array[wp.uint32]):
        t = wp.tid()
        seen = wp.uint32(0)
        for s in range(n[t]):
            q = uv[32 * t + s]
            if q[0] >= reach[t][0] and q[0] <= reach[t][1] and q[1] >= reach[t][2] and q[1] <= reach[t][3]:
                seen = seen | (wp.uint32(1) << wp.uint32(s))
        a[t] = seen
        b[t] = _within_lanes(reach[t], uv, 32 * t, n[t])

    return pair


def test_samples_within_without_branches_equal_the_scalar_loop(rng):
    """The samples of a group inside a rectangle (``_within_lanes``, branch-free) are the scalar
    loop's: random rectangles and samples, samples exactly on each bound (inside: fails for a
    strict comparison), just outside, and groups short of 32 samples."""
    import warp as wp

    pair = _within_pair_kernel()
    n = 3000
    uv = rng.uniform(-1.0, 1.0, (n, 32, 2))
    lo = rng.uniform(-1.0, 0.5, (n, 2))
    hi = lo + rng.uniform(0.0, 1.0, (n, 2))
    reach = np.stack([lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1]], axis=1)
    for c in range(4):  # a sample on each bound, and one just outside it
        uv[:, c, c // 2] = reach[:, c]
        uv[:, 4 + c, c // 2] = np.nextafter(reach[:, c], np.inf if c % 2 else -np.inf)
    cnt = rng.integers(1, 33, n).astype(np.int32)
    cnt[: n // 2] = 32
    a = wp.zeros(n, dtype=wp.uint32)
    b = wp.zeros(n, dtype=wp.uint32)
    wp.launch(pair, dim=n, inputs=[wp.array(reach, dtype=wp.vec4d), wp.array(uv.reshape(-1, 2), dtype=wp.vec2d),
                                   wp.array(cnt)], outputs=[a, b])
    a, b = a.numpy(), b.numpy()
    assert np.array_equal(a, b)
    assert np.count_nonzero(a & 0xF) > n // 4 and np.count_nonzero(a) < n


def _classify_pair_kernel():
    import warp as wp

    from warpshadow.hpc.volumes import Volume, _classify_lanes, classify_scalar

    @wp.kernel(enable_backward=False)
    def pair(vols: wp.array[Volume], lo: wp.array[wp.vec3d], hi: wp.array[wp.vec3d], inside: wp.array[wp.int32],
             umbra: wp.array[wp.int32], m: wp.float64, a: wp.array[wp.vec2i], b: wp.array[wp.vec2i]):
        i = wp.tid()
        a[i] = classify_scalar(vols[i], lo[i], hi[i], inside[i], m, umbra[i])
        b[i] = _classify_lanes(vols[i], lo[i], hi[i], inside[i], m, umbra[i])

    return pair


def test_volume_classes_in_vectors_equal_the_scalar_steps(rng):
    """A volume's four planes against a box at once (``_classify_lanes``) give the scalar steps'
    (``classify_scalar``) class and inside bits on every input: planes that miss, hold or cut the
    box, planes whose range over it ends exactly at the margin (ties), boxes that are points,
    every ``inside`` on entry, with and without umbra planes; each class is reached."""
    import warp as wp

    from warpshadow.hpc.volumes import Volume

    pair = _classify_pair_kernel()
    n, m = 20000, 1e-9
    lo = rng.normal(size=(n, 3))
    hi = lo + rng.uniform(0.0, 1.0, (n, 3)) * (rng.random((n, 1)) < 0.9)
    c, h = (lo + hi) * 0.5, (hi - lo) * 0.5
    planes = np.empty((n, 7, 4))
    for e in range(7):
        nrm = rng.normal(size=(n, 3))
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        v, r = (nrm * c).sum(1), (np.abs(nrm) * h).sum(1)
        kind = rng.integers(0, 6, n)
        # d: the least value over the box (kind 0), the greatest (1), either end at +-m (2, 3: ties
        # up to rounding), cut (4), or far off either way (5)
        d = np.select([kind == 0, kind == 1, kind == 2, kind == 3, kind == 4],
                      [-(v - r) + rng.uniform(0, 0.1, n), -(v + r) - rng.uniform(0, 0.1, n), -(v - r) + m,
                       -(v + r) - m, -v], -v + rng.choice([-5.0, 5.0], n))
        planes[:, e, :3], planes[:, e, 3] = nrm, d
    planes[:, 0] *= -1.0  # t: positive outside, as in classify's use of the triangle's plane
    planes[n // 2:, 0] = -planes[n // 2:, 0]
    inside = rng.integers(0, 16, n).astype(np.int32)
    inside[: n // 2] = 0
    umbra = (rng.random(n) < 0.8).astype(np.int32)
    vols = []
    for i in range(n):
        vol = Volume()
        vol.t, vol.p0, vol.p1, vol.p2, vol.u0, vol.u1, vol.u2 = (wp.vec4d(*planes[i, e]) for e in range(7))
        vol.kind = 1
        vols.append(vol)
    a = wp.zeros(n, dtype=wp.vec2i)
    b = wp.zeros(n, dtype=wp.vec2i)
    wp.launch(pair, dim=n, inputs=[wp.array(vols, dtype=Volume), wp.array(lo, dtype=wp.vec3d),
                                   wp.array(hi, dtype=wp.vec3d), wp.array(inside, dtype=wp.int32),
                                   wp.array(umbra, dtype=wp.int32), wp.float64(m)], outputs=[a, b])
    a, b = a.numpy(), b.numpy()
    assert np.array_equal(a, b)
    for cls in (0, 1, 2):
        assert (a[:, 0] == cls).sum() > 50


def _predicate_pair_kernel():
    import warp as wp

    from warpshadow.geom import edge_value_point, seg_tri_blocked_point, to_f64
    from warpshadow.hpc.traversal import planes_blocked, predicate_planes

    @wp.kernel(enable_backward=False)
    def pair(p: wp.array[wp.vec3], l: wp.array[wp.vec3], v: wp.array[wp.vec3], a: wp.array[wp.int32],
             b: wp.array[wp.int32], va: wp.array2d[wp.float64], vb: wp.array2d[wp.float64]):
        i = wp.tid()
        v0, v1, v2 = v[3 * i], v[3 * i + 1], v[3 * i + 2]
        a[i] = wp.where(seg_tri_blocked_point(p[i], l[i], v0, v1, v2), 1, 0)
        pl = predicate_planes(v0, v1, v2, l[i])
        b[i] = wp.where(planes_blocked(pl, p[i]), 1, 0)
        x0, x1, x2, pd, ld = to_f64(v0), to_f64(v1), to_f64(v2), to_f64(p[i]), to_f64(l[i])
        n = wp.cross(x1 - x0, x2 - x0)
        va[i, 0] = wp.dot(n, pd - x0)
        va[i, 1] = wp.dot(n, ld - x0)
        va[i, 2] = edge_value_point(ld, x0, x1, pd)
        va[i, 3] = edge_value_point(ld, x1, x2, pd)
        va[i, 4] = edge_value_point(ld, x0, x2, pd)
        vb[i, 0] = wp.dot(pl.n, pd - pl.a)
        vb[i, 1] = pl.sl
        vb[i, 2] = wp.dot(pl.e01, pd - pl.l)
        vb[i, 3] = wp.dot(pl.e12, pd - pl.l)
        vb[i, 4] = wp.dot(pl.e02, pd - pl.l)

    return pair


def test_predicate_planes_per_sample_equal_the_shared_predicate_bit_for_bit(rng):
    """The predicate with its receiver-independent planes computed once per triangle and sample
    (``traversal.predicate_planes`` / ``planes_blocked``, what a leaf's receivers share) gives
    ``geom.seg_tri_blocked_point``'s answer and its five plane values bit for bit: random segments,
    receivers on the triangle's plane, segments through an edge or a vertex (ties, where a rounding
    difference would flip the answer), receivers at the vertices, degenerate triangles; both answers
    are reached."""
    import warp as wp

    pair = _predicate_pair_kernel()
    n = 6000
    tri = rng.normal(size=(n, 3, 3)).astype(np.float32)
    tri[n - 300:, 2] = tri[n - 300:, 1]  # degenerate: two equal vertices
    tri = np.sort(tri.view([("x", np.float32), ("y", np.float32), ("z", np.float32)]), axis=1).view(np.float32)
    tri = tri.reshape(n, 3, 3)
    lgt = (rng.normal(size=(n, 3)) * 3.0).astype(np.float32)
    w = rng.dirichlet([1.0, 1.0, 1.0], n)
    hit = np.einsum("nk,nkd->nd", w, tri.astype(np.float64))
    far = rng.uniform(0.2, 3.0, (n, 1))
    p = hit + (hit - lgt) * far  # behind the triangle, through its interior
    k = np.arange(n)
    s = k % 6 == 1  # through an edge: the edge's midpoint
    mid = 0.5 * (tri[:, 0] + tri[:, 1]).astype(np.float64)
    p[s] = (mid + (mid - lgt) * far)[s]
    s = k % 6 == 2  # through a vertex
    p[s] = (tri[:, 2] + (tri[:, 2] - lgt) * far)[s]
    s = k % 6 == 3  # on the triangle's plane
    p[s] = (hit + np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]) * 0.0 + (tri[:, 1] - tri[:, 0]) * far)[s]
    s = k % 6 == 4  # at a vertex
    p[s] = tri[s, 1]
    s = k % 6 == 5  # anywhere
    p[s] = rng.normal(size=(s.sum(), 3)) * 3.0
    p = p.astype(np.float32)
    a, b = wp.zeros(n, dtype=wp.int32), wp.zeros(n, dtype=wp.int32)
    va, vb = wp.zeros((n, 5), dtype=wp.float64), wp.zeros((n, 5), dtype=wp.float64)
    wp.launch(pair, dim=n, inputs=[wp.array(p, dtype=wp.vec3), wp.array(lgt, dtype=wp.vec3),
                                   wp.array(tri.reshape(-1, 3), dtype=wp.vec3)], outputs=[a, b, va, vb])
    a, b, va, vb = a.numpy(), b.numpy(), va.numpy(), vb.numpy()
    assert np.array_equal(a, b)
    assert np.array_equal(va.view(np.int64), vb.view(np.int64))
    assert 500 < a.sum() < n - 500
    assert (va == 0.0).sum() > 100  # ties reached


def test_lowest_bit_of_every_position():
    """``bvh.lowest_bit64`` (the receivers' candidate bits walked in order) on every single
    bit and on words with more bits set above it."""
    import warp as wp

    from warpshadow.bvh import lowest_bit64

    @wp.kernel(enable_backward=False)
    def low(x: wp.array[wp.uint64], out: wp.array[wp.int32]):
        i = wp.tid()
        out[i] = lowest_bit64(x[i])

    words = [np.uint64(1) << np.uint64(k) for k in range(64)]
    words += [(np.uint64(1) << np.uint64(k)) | np.uint64(0x8000000000000000) for k in range(64)]
    words += [np.uint64(0xFFFFFFFFFFFFFFFF) << np.uint64(k) for k in range(64)]
    out = wp.zeros(len(words), dtype=wp.int32)
    wp.launch(low, dim=len(words), inputs=[wp.array(np.array(words, np.uint64), dtype=wp.uint64)], outputs=[out])
    assert out.numpy().tolist() == list(range(64)) * 3


def test_known_words_without_branches_equal_the_scalar_test(rng):
    """``traversal._known_lanes`` (a leaf's receivers whose pool word already holds a sample's bit,
    all words at once) against NumPy: every bit position, leaves of 1-64 receivers, a start past
    the pool's first word, words with the bit and others set."""
    import warp as wp

    from warpshadow.hpc.traversal import _known_lanes

    @wp.kernel(enable_backward=False)
    def known(pool: wp.array[wp.uint32], first: wp.array[wp.int32], n: wp.array[wp.int32], bit: wp.array[wp.uint32],
              out: wp.array[wp.uint64]):
        i = wp.tid()
        out[i] = _known_lanes(pool, first[i], n[i], bit[i])

    pool = rng.integers(0, 2**32, 200, dtype=np.uint32) & rng.integers(0, 2**32, 200, dtype=np.uint32)
    cases = [(int(rng.integers(0, 130)), n, 1 << int(b)) for n in range(1, 65) for b in rng.integers(0, 32, 3)]
    cases += [(0, 64, 1 << b) for b in range(32)]
    first, n, bit = (np.array(c) for c in zip(*cases))
    out = wp.zeros(len(cases), dtype=wp.uint64)
    wp.launch(known, dim=len(cases), inputs=[wp.array(pool, dtype=wp.uint32), wp.array(first.astype(np.int32)),
                                             wp.array(n.astype(np.int32)), wp.array(bit.astype(np.uint32))],
              outputs=[out])
    want = [sum(1 << k for k in range(c[1]) if pool[c[0] + k] & c[2]) for c in cases]
    assert [int(x) for x in out.numpy()] == want
    assert any(w.bit_length() == 64 for w in want) and any(0 < w < 2**32 for w in want)


def test_receivers_in_vectors_equal_the_shared_predicate_bit_for_bit(rng):
    """A leaf's candidate receivers decided four at a time (``traversal._blocked_lanes``: leaves of
    every size from 1 to 64, all receivers, every other or every third a candidate, so short last
    vectors too) give ``geom.seg_tri_blocked_point``'s answer for each one:
    receivers behind the triangle, through its edges and vertices, on its plane, at its vertices
    and anywhere, light samples on either side; both answers reached."""
    import warp as wp

    from warpshadow.geom import seg_tri_blocked_point
    from warpshadow.hpc.traversal import _blocked_lanes, predicate_planes

    @wp.kernel(enable_backward=False)
    def pair(p: wp.array[wp.vec3], l: wp.array[wp.vec3], v: wp.array[wp.vec3], count: wp.array[wp.int32],
             a: wp.array[wp.uint64], b: wp.array[wp.uint64]):
        i = wp.tid()
        v0, v1, v2 = v[3 * i], v[3 * i + 1], v[3 * i + 2]
        ref = wp.uint64(0)
        for k in range(count[i]):
            if seg_tri_blocked_point(p[64 * i + k], l[i], v0, v1, v2):
                ref = ref | (wp.uint64(1) << wp.uint64(k))
        a[i] = ref
        cand = ~wp.uint64(0) >> wp.uint64(64 - count[i])
        if i % 2 == 1:  # every other receiver a candidate, then every third
            cand = cand & wp.where(i % 4 == 1, wp.uint64(0x5555555555555555), wp.uint64(0x9249249249249249))
        b[i] = _blocked_lanes(predicate_planes(v0, v1, v2, l[i]), p, 64 * i, cand)
        a[i] = ref & cand

    n = 1500
    tri = rng.normal(size=(n, 3, 3)).astype(np.float32)
    tri = np.sort(tri.view([("x", np.float32), ("y", np.float32), ("z", np.float32)]), axis=1).view(np.float32)
    tri = tri.reshape(n, 3, 3)
    lgt = (rng.normal(size=(n, 3)) * 3.0).astype(np.float32)
    t64 = tri.astype(np.float64)[:, None]  # (n, 1, 3, 3)
    w = rng.dirichlet([1.0, 1.0, 1.0], (n, 64))
    hit = np.einsum("nrk,nkd->nrd", w, tri.astype(np.float64))
    kind = rng.integers(0, 6, (n, 64))
    mid = 0.5 * (t64[:, :, 0] + t64[:, :, 1])
    through = np.select([kind[..., None] == 1, kind[..., None] == 2], [np.broadcast_to(mid, hit.shape),
                                                                      np.broadcast_to(t64[:, :, 2], hit.shape)], hit)
    far = rng.uniform(0.2, 3.0, (n, 64, 1))
    p = through + (through - lgt[:, None]) * far
    p = np.where(kind[..., None] == 3, hit + (t64[:, :, 1] - t64[:, :, 0]) * far, p)  # on the plane
    p = np.where(kind[..., None] == 4, np.broadcast_to(t64[:, :, 1], hit.shape), p)  # at a vertex
    p = np.where(kind[..., None] == 5, rng.normal(size=hit.shape) * 3.0, p)
    count = np.concatenate([np.arange(1, 65), rng.integers(1, 65, n - 64)]).astype(np.int32)
    a, b = wp.zeros(n, dtype=wp.uint64), wp.zeros(n, dtype=wp.uint64)
    wp.launch(pair, dim=n, inputs=[wp.array(p.reshape(-1, 3).astype(np.float32), dtype=wp.vec3),
                                   wp.array(lgt, dtype=wp.vec3), wp.array(tri.reshape(-1, 3), dtype=wp.vec3),
                                   wp.array(count, dtype=wp.int32)], outputs=[a, b])
    a, b = a.numpy(), b.numpy()
    assert np.array_equal(a, b)
    ones = sum(bin(int(x)).count("1") for x in a)
    assert 0.1 * count.sum() < ones < 0.9 * count.sum()


def test_a_leafs_receivers_for_all_its_samples_equal_the_shared_predicate_bit_for_bit(rng):
    """The direct path's leaf at once (``traversal._leaf_hits``: every receiver of a leaf of 1 to 32
    for each sample of a mask, the receivers' side of the triangle's plane taken once) gives
    ``geom.seg_tri_blocked_point``'s answer for each pair not known blocked in the pool's words
    (with and without such words), and counts the pairs tested: receivers behind the triangle from one
    sample, through its edges and vertices, on its plane, at a vertex and anywhere; samples around
    that one on either side, one on the triangle's plane; a fifth of the cases in small integers,
    where the planes' values are exact and ties (zeros) common; both answers reached."""
    import warp as wp

    from warpshadow.geom import seg_tri_blocked_point
    from warpshadow.hpc.traversal import _leaf_hits

    @wp.kernel(enable_backward=False)
    def pair(p: wp.array[wp.vec3], l: wp.array[wp.vec3], v: wp.array[wp.vec3], count: wp.array[wp.int32],
             todo: wp.array[wp.uint32], pool: wp.array[wp.uint32], want_tested: wp.array[wp.int32],
             a: wp.array2d[wp.uint32], b: wp.array2d[wp.uint32], tested: wp.array[wp.int32]):
        i = wp.tid()
        v0, v1, v2 = v[3 * i], v[3 * i + 1], v[3 * i + 2]
        for k in range(count[i]):
            ref = wp.uint32(0)
            for s in range(32):
                if (todo[i] >> wp.uint32(s)) & wp.uint32(1) != wp.uint32(0):
                    if seg_tri_blocked_point(p[32 * i + k], l[32 * i + s], v0, v1, v2):
                        ref = ref | (wp.uint32(1) << wp.uint32(s))
            a[i, k] = ref
        w = _leaf_hits(p, 32 * i, count[i], v0, v1, v2, l, 32 * i, todo[i], pool, wp.where(i % 2 == 0, -1, 32 * i))
        seen = wp.uint32(0)
        for k in range(count[i]):
            b[i, k] = w[k]
            old = wp.where(i % 2 == 0, wp.uint32(0), pool[32 * i + k])
            a[i, k] = a[i, k] & ~old
            if a[i, k] != wp.uint32(0):
                seen = seen | (wp.uint32(1) << wp.uint32(k))
        tested[i] = wp.where(w[32] == wp.uint32(want_tested[i]) and w[33] == seen, 1, 0)

    n = 600
    exact = np.arange(n) % 5 == 4  # small integers: every product exact, so many exact ties
    tri = rng.normal(size=(n, 3, 3)).astype(np.float32)
    tri[exact] = rng.integers(-3, 4, (exact.sum(), 3, 3))
    tri = np.sort(tri.view([("x", np.float32), ("y", np.float32), ("z", np.float32)]), axis=1).view(np.float32)
    tri = tri.reshape(n, 3, 3)
    t64 = tri.astype(np.float64)
    lgt = rng.normal(size=(n, 1, 3)) * 3.0
    lgt = lgt + rng.normal(size=(n, 32, 3)) * rng.choice([0.02, 0.3], (n, 1, 1))
    on_plane = t64[:, 0] + (t64[:, 1] - t64[:, 0]) * 2.0 - (t64[:, 2] - t64[:, 0]) * 0.5
    lgt[:, 31] = np.where(rng.random((n, 1)) < 0.3, on_plane, lgt[:, 31])
    lgt[exact] = rng.integers(-4, 5, (exact.sum(), 32, 3))
    lgt = lgt.astype(np.float32)
    w = rng.dirichlet([1.0, 1.0, 1.0], (n, 32))
    hit = np.einsum("nrk,nkd->nrd", w, t64)
    kind = rng.integers(0, 6, (n, 32))
    mid = 0.5 * (t64[:, None, 0] + t64[:, None, 1])
    through = np.select([kind[..., None] == 1, kind[..., None] == 2], [np.broadcast_to(mid, hit.shape),
                                                                      np.broadcast_to(t64[:, None, 2], hit.shape)], hit)
    far = rng.uniform(0.2, 3.0, (n, 32, 1))
    p = through + (through - lgt[:, :1].astype(np.float64)) * far
    p = np.where(kind[..., None] == 3, hit + (t64[:, None, 1] - t64[:, None, 0]) * far, p)  # on the plane
    p = np.where(kind[..., None] == 4, np.broadcast_to(t64[:, None, 1], hit.shape), p)  # at a vertex
    p = np.where(kind[..., None] == 5, rng.normal(size=hit.shape) * 3.0, p)
    p[exact] = rng.integers(-4, 5, (exact.sum(), 32, 3))
    count = np.concatenate([np.arange(1, 33), rng.integers(1, 33, n - 32)]).astype(np.int32)
    todo = rng.integers(0, 2**32, n, dtype=np.uint64).astype(np.uint32)
    todo[::3] = 0xFFFFFFFF
    todo[1::7] = 1 << rng.integers(0, 32, todo[1::7].size)
    # the odd cases with words known blocked (about a quarter of the bits), the even ones with none
    pool = (rng.integers(0, 2**32, (n, 32), dtype=np.uint64) & rng.integers(0, 2**32, (n, 32), dtype=np.uint64))
    pool = pool.astype(np.uint32)
    known = np.where((np.arange(n) % 2 == 1)[:, None] & (np.arange(32) < count[:, None]), pool, 0)
    want_tested = [sum(bin(int(t) & ~int(w)).count("1") for w in row[:c]) for t, row, c in zip(todo, known, count)]
    a, b = wp.zeros((n, 32), dtype=wp.uint32), wp.zeros((n, 32), dtype=wp.uint32)
    tested = wp.zeros(n, dtype=wp.int32)
    wp.launch(pair, dim=n, inputs=[wp.array(p.reshape(-1, 3).astype(np.float32), dtype=wp.vec3),
                                   wp.array(lgt.reshape(-1, 3), dtype=wp.vec3),
                                   wp.array(tri.reshape(-1, 3), dtype=wp.vec3), wp.array(count, dtype=wp.int32),
                                   wp.array(todo, dtype=wp.uint32), wp.array(pool.ravel(), dtype=wp.uint32),
                                   wp.array(np.array(want_tested, dtype=np.int32))], outputs=[a, b, tested])
    a, b = a.numpy(), b.numpy()
    assert np.array_equal(a, b)
    assert tested.numpy().all()  # the count of pairs tested and the mask of receivers hit
    ones = sum(bin(int(x)).count("1") for x in a.ravel())
    pairs = sum(int(c) * bin(int(t)).count("1") for c, t in zip(count, todo))
    assert 0.05 * pairs < ones < 0.95 * pairs


def test_hot_casts_stay_forced_inline():
    """The cast's hot callees take the structs by value; left out of line they copy them each call
    (see traversal's docstring), so they carry Warp's forced inline hint."""
    from warpshadow.hpc import traversal
    for f in (traversal.cast_group, traversal.cast_triangle, traversal._cast_frontier):
        assert f.inline_hint == "forceinline", f.key


def test_a_cluster_frontier_longer_than_the_stack_is_cast_in_full(rng):
    """A cluster whose frontier holds more nodes than the traversal's stack (64) is cast in parts at
    one call site (see cast_cluster): the same bits as raycast's, and every frontier node cast. A
    tight clump of small triangles near a large light shades the whole floor, and, smaller than
    any node, goes down to the leaves: its triangle casts run above 64 a triangle."""
    pts, idx = random_soup(rng, 40, spread=0.05, size=0.03)
    scene = ws.Scene.from_arrays(*merge((pts + np.float32([0.0, 1.6, 0.0]), idx), _ground()))
    floor = np.c_[rng.uniform(-3, 3, 1000), np.full(1000, -1.49), rng.uniform(-3, 3, 1000)]
    rec = ws.Receivers.from_points(floor)
    light = LIGHTS["disk"]
    kw = {"samples": 32, "seed": 9, "threads": 1}
    cfg = HpcConfig(leaf_size=2, split_size=1, cluster_split=1, cluster_size=64, units_per_thread=1)
    res = hpc(scene, rec, light, config=cfg, **kw)
    _assert_same(res, raycast(scene, rec, light, **kw), rec, "raycast")
    c = res.counters
    assert c["hpc/triangle casts"] > 64 * c["hpc/work units"] * c["hpc/triangles"], c


def test_the_cast_is_inlined_at_one_call_site():
    """cast_triangle and _cast_frontier are forced inline, so each call site is one more copy of the
    whole cast in the traversal module's object code (three copies compiled in 23 s, one in 8 s):
    the kernel reaches them only through cast_cluster, which casts its frontier at one site."""
    import ast
    import inspect

    from warpshadow.hpc import traversal
    calls = {}
    for node in ast.walk(ast.parse(inspect.getsource(traversal))):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
            calls[node.func.id] = calls.get(node.func.id, 0) + 1
    assert calls["cast_triangle"] == 1 and calls["_cast_frontier"] == 1 and calls["cast_cluster"] == 1
