"""``ssv()``: soft shadow volumes for ray tracing, behind the common signature."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import warp as wp

from ..lights import Light
from ..parallel import default_threads, launch_chunked
from ..receivers import Receivers
from ..results import ShadowResult
from ..scene import Scene
from . import cache
from .bsp import KERNELS as BSP_KERNELS
from .bsp import build_bsp
from .shaft import make_shaft
from .hemicube import build_hemicube, cell_of
from .integrate import (FALLBACK_DEGENERATE, FALLBACK_OVERFLOW, FALLBACK_REFERENCE, FALLBACK_TIE, MAX_POLY,
                        RAYS_BY_COST, RUNS, SsvInputs, node_candidates_kernel, ssv_kernel)
from .simd import LANE_FIELDS, LANES
from .wedges import EdgeTable, edge_table, light_bounds, weld

__all__ = ["SsvConfig", "ssv"]


@dataclasses.dataclass(frozen=True)
class SsvConfig:
    """Knobs of SSV (none changes a bit of the result).

    Attributes:
        structure: ``"bsp"`` (P5, the default) or ``"hemicube"`` (P4).
        leaf_edges, leaf_receivers, max_depth: the BSP's split rule (see :mod:`.bsp`). Eight
            edges a leaf: on the Cornell box (38 potential silhouettes, 64k camera receivers) 24
            left two leaves of 32k receivers with 21 candidates each, 8 leaves 5.5 (warm, one
            thread, 125 -> 108 ms); the dense rows stop at ``leaf_receivers`` either way.
        resolution, per_level: the hemicube's finest cells a face side and its storage rule.
        delta: the orientation tolerance below which a receiver falls back to shadow rays.
        ray_cost: one shadow ray's cost in units of one silhouette's work per sqrt(M) samples: a
            receiver with more than ``ray_cost * M / (0.5 + sqrt(M))`` silhouettes stops gathering
            and casts its ``M`` rays instead (same bits; counted in ``ssv/rays by cost``, not as a
            fallback); ``inf`` never does. 32 since M <= 64 walks its samples straight
            (:func:`.simd.edge_direct`): kernel cycles on ``bench/ssv.py``'s blobs / bunny at M = 64,
            one thread, 16 -> 32 were 101.4 -> 94.2 ms / 28.1 -> 26.1 ms (24: 95.6 / 27.5, 48:
            95.1 / 26.1); at M = 256 no receiver of the bench rows reaches either bound.
        shaft_cull: the BSP drops from each node's list the edges that every receiver of the node
            would drop by its pyramid test (the shaft from the node's box to the light's
            polygon); off, each receiver culls the longer list itself.
        whole_triangles: with the BSP, a receiver takes an isolated triangle (a soup's) lying
            between it and the light whole: one region (its projection, +1 behind it) instead of
            its three edges' regions, which reach out to the light's border.
        node_tests: with the BSP, a leaf's candidates are tested for up to eight of its receivers
            at once (:func:`.simd.node_candidates`, a receiver a lane of a vector: each edge
            loaded once for the group, no branch a receiver), and each receiver's candidate loop
            visits only what that kept: its silhouettes, whole triangles and triangles to demote.
            The masks depend on the receivers, the BSP and the light's pose only, so they are kept
            with the BSP (``ssv/node mask builds``): a warm call does not test again.
    """

    structure: str = "bsp"
    leaf_edges: int = 8
    leaf_receivers: int = 8
    max_depth: int = 40
    resolution: int = 32
    per_level: int = 8
    delta: float = 1e-9
    ray_cost: float = 32.0
    shaft_cull: bool = True
    whole_triangles: bool = True
    node_tests: bool = True

    def __post_init__(self):
        if self.structure not in ("bsp", "hemicube"):
            raise ValueError(f"structure must be 'bsp' or 'hemicube', got {self.structure!r}")
        for name in ("leaf_edges", "leaf_receivers", "max_depth", "resolution", "per_level"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if not (0.0 < float(self.delta) < 1e-3):
            raise ValueError(f"delta must be in (0, 1e-3), got {self.delta!r}")
        if not float(self.ray_cost) > 0.0:
            raise ValueError(f"ray_cost must be positive, got {self.ray_cost!r}")


class _DeviceTable:
    """The edge table and its device arrays, kept together in the cache."""

    def __init__(self, table: EdgeTable):
        def arr(x, dtype, shape):
            return wp.array(x if len(x) else np.zeros(shape, x.dtype), dtype=dtype)

        self.table = table
        self.a = arr(table.a, wp.vec3, (1, 3))
        self.b = arr(table.b, wp.vec3, (1, 3))
        self.tri_start = wp.array(table.tri_start, dtype=wp.int32)
        self.sil_plane = arr(table.sil_plane, wp.vec4d, (1, 4))
        self.tri_caster = arr(table.tri, wp.int32, (1,))
        self.direct = wp.array(table.direct.reshape(-1, 3) if len(table.direct) else np.zeros((0, 3), np.float32),
                               dtype=wp.vec3)
        units = len(table.unit) == len(table)  # a table made without them: every edge on its own
        self.unit = wp.array(table.unit if units and len(table) else np.full(max(len(table), 1), -1, np.int32),
                             dtype=wp.int32)
        self.unit_lead = wp.array(table.unit_lead.astype(np.int32) if units and len(table) else
                                  np.zeros(max(len(table), 1), np.int32), dtype=wp.int32)
        self.unit_tri = arr(table.unit_tri.reshape(-1, 3), wp.vec3, (1, 3))
        self.bytes = sum(x.nbytes for x in (table.a, table.b, table.tri_start, table.sil_plane, table.tri,
                                              table.direct, table.unit, table.unit_lead, table.unit_tri))


class _Leaves:
    """A BSP and its per-receiver candidate ranges."""

    def __init__(self, tree):
        self.tree = tree
        n = tree.leaf_start.shape[0]
        self.ranges = wp.array(np.stack([tree.leaf_start.numpy(), tree.leaf_end.numpy()], 1).reshape(n, 1, 2),
                               dtype=wp.vec2i)
        self.bytes = tree.bytes + 8 * n
        self.members, self.moff, self.words = _groups(tree.leaf_start.numpy()[:n], tree.leaf_end.numpy()[:n])
        self.bytes += 4 * (self.members.size + self.moff.size + self.words) + 8 * self.words  # masks, weights
        self.masks = {}  # node_candidates_kernel's masks, by use_units: kept with the BSP (receivers, light pose)


def _groups(start: np.ndarray, end: np.ndarray):
    """The receivers of each leaf (equal candidate ranges) in groups of up to ``LANES``:
    ``(members (G, LANES) int32 wp.array, -1 for an empty lane; moff (N,) int32 wp.array, where
    each receiver's four mask rows start; words in all)``."""
    n = len(start)
    order = np.lexsort((np.arange(n), end, start))
    s, e = start[order], end[order]
    new_run = np.r_[True, (s[1:] != s[:-1]) | (e[1:] != e[:-1])] if n else np.zeros(0, bool)
    run_first = np.flatnonzero(new_run)
    at = np.arange(n) - run_first[np.cumsum(new_run) - 1]
    gid = np.cumsum(at % LANES == 0) - 1
    members = np.full((max(int(gid[-1]) + 1 if n else 0, 1), LANES), -1, np.int32)
    members[gid, at % LANES] = order
    words = 4 * ((end - start + 31) // 32)
    moff = (np.cumsum(words) - words).astype(np.int32)
    return (wp.array(members, dtype=wp.int32), wp.array(moff if n else np.zeros(1, np.int32), dtype=wp.int32),
            int(words.sum()))


def _structure(config: SsvConfig, positions: np.ndarray, dev: _DeviceTable, keys: tuple, centre, radius,
               shaft, counters: dict, threads):
    """Per receiver, ranges into one candidate array: ``(cand, cand_j, ranges (N, slots, 2), built,
    leaves)`` (``leaves``: the BSP's :class:`_Leaves`, ``None`` for the hemicube)."""
    table = dev.table
    if config.structure == "bsp":
        key = ("bsp", *keys, cache.receivers_key(positions), config.leaf_edges, config.leaf_receivers,
               config.max_depth, config.shaft_cull)
        leaves, built = cache.get(key, lambda: _Leaves(build_bsp(
            positions, table, centre, radius, leaf_edges=config.leaf_edges, leaf_receivers=config.leaf_receivers,
            max_depth=config.max_depth, shaft=shaft if config.shaft_cull else None, threads=threads)))
        tree = leaves.tree
        counters.update({"ssv/bsp nodes": tree.nodes, "ssv/bsp depth": tree.depth, "ssv/bsp leaves": tree.leaves,
                         "ssv/structure entries": tree.entries, "ssv/bsp certain entries": tree.certain,
                         "ssv/structure bytes": leaves.bytes + dev.bytes})
        return tree.edges, tree.jfix, leaves.ranges, built, leaves
    cube, built = cache.get(("hemicube", *keys, config.resolution, config.per_level),
                            lambda: build_hemicube(table, centre, radius, resolution=config.resolution,
                                                   per_level=config.per_level))
    n = len(positions)
    dirs = positions - centre
    parts, ranges, offset = [], np.zeros((n, cube.levels, 2), np.int32), 0
    for lvl in range(cube.levels):
        cell = cell_of(dirs, lvl)
        ranges[:, lvl, 0] = cube.start[lvl][cell] + offset
        ranges[:, lvl, 1] = cube.start[lvl][cell + 1] + offset
        parts.append(cube.edges[lvl])
        offset += len(cube.edges[lvl])
    cand = np.concatenate(parts) if parts else np.zeros(0, np.int32)
    counters.update({"ssv/structure entries": cube.entries, "ssv/hemicube levels": cube.levels,
                     "ssv/structure bytes": 4 * cube.entries + sum(4 * len(s) for s in cube.start) + dev.bytes})
    cand = wp.array(cand if len(cand) else np.zeros(1, np.int32), dtype=wp.int32)
    ranges = wp.array(ranges, dtype=wp.vec2i) if n else wp.zeros((1, 1), dtype=wp.vec2i)
    return cand, wp.zeros(cand.shape[0], dtype=wp.int32), ranges, built, None


def _sample_boxes(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Boxes of the runs of ``RUNS`` consecutive samples, coarse to fine, and where the second
    and third level start (float64 of the float32 samples the kernels read)."""
    p = pts.astype(np.float32).astype(np.float64)
    lo, hi = [], []
    for run in RUNS:
        k = -(-len(p) // run)
        padded = np.concatenate([p, np.repeat(p[-1:], k * run - len(p), axis=0)]).reshape(k, run, 3)
        lo.append(padded.min(1))
        hi.append(padded.max(1))
    return np.concatenate(lo), np.concatenate(hi), len(lo[0]), len(lo[0]) + len(lo[1])


def sample_inputs(inp: SsvInputs, pts: np.ndarray) -> None:
    """The samples' float64 columns and their runs' boxes (centres and half extents, rounded
    outwards so that a box holds every sample of its run), as vectors and as columns with 16
    doubles of padding (:func:`.simd.edge_walk` loads 16 boxes at a time)."""
    lo, hi, inp.off16, inp.off4 = _sample_boxes(pts)
    inp.sxyz = wp.array(np.ascontiguousarray(pts.astype(np.float32).astype(np.float64).T).reshape(-1), dtype=wp.float64)
    centre = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo) * (1.0 + 1e-12) + 1e-15 * np.abs(centre) + 1e-300
    inp.box_c = wp.array(centre, dtype=wp.vec3d)
    inp.box_h = wp.array(half, dtype=wp.vec3d)
    inp.bxyz, inp.hxyz = (wp.array(np.concatenate([x.T.reshape(-1), np.zeros(16)]), dtype=wp.float64)
                          for x in (centre, half))


def _grown_poly(light: Light, margin: float, poly) -> np.ndarray | None:
    """The light's bounding polygon grown by ``margin`` (float32, what the pyramid tests read)."""
    if poly is None or not light.is_planar:
        return None
    if len(poly) > MAX_POLY:
        raise ValueError(f"ssv takes lights bounded by at most {MAX_POLY} corners, got {len(poly)}")
    out = poly - np.asarray(light.center, np.float64)
    return (poly + margin * out / np.linalg.norm(out, axis=1, keepdims=True)).astype(np.float32)


def _light_inputs(inp: SsvInputs, light: Light, margin: float, centre, radius, grown) -> None:
    inp.margin = float(margin)
    inp.light_radius = float(radius)
    inp.light_centre = wp.vec3d(*np.asarray(centre, np.float64))
    if grown is not None:
        c = np.asarray(light.center, np.float64)
        inp.poly = wp.array(grown, dtype=wp.vec3)
        inp.poly_count = len(grown)
        inp.light_centre = wp.vec3d(*c)
        inp.light_radius = float(np.linalg.norm(grown.astype(np.float64) - c, axis=1).max())
        inp.light_normal = wp.vec3d(*np.asarray(light.normal, np.float64))
    else:
        inp.poly = wp.zeros(1, dtype=wp.vec3)
        inp.poly_count = 0
        inp.light_normal = wp.vec3d(0.0, 0.0, 1.0)


def _scratch(shape: tuple[int, int]) -> wp.array:
    """The receivers' scratch rows, not zeroed: the kernel zeroes the part of a row it reads
    (``simd.zero_row``) before its walks (a 17 MB memset a warm call at M = 256 otherwise).
    Tests fill it with garbage through this hook."""
    return wp.empty(shape, dtype=wp.int32)


def _blocked_count(b: np.ndarray, m: int) -> np.ndarray:
    """Per row of ``b`` ``(N, words)`` uint32, its set bits among the first ``m`` (what
    ``np.unpackbits`` and a sum count, without the ``(N, M)`` bytes)."""
    b = np.array(b, np.uint32, copy=True)
    if m % 32:
        b[:, m // 32] &= np.uint32((1 << (m % 32)) - 1)
        b[:, m // 32 + 1:] = 0
    return np.bitwise_count(b).sum(axis=1, dtype=np.int64)


def path_start(pts: np.ndarray) -> int:
    """The sample every receiver's path starts from: the one nearest the samples' mean (the rays
    from it through the edges' ends, which bound each edge's region, are then short)."""
    return int(np.argmin(np.linalg.norm(pts.astype(np.float64) - pts.astype(np.float64).mean(0), axis=1)))


def ssv(scene: Scene, receivers: Receivers, light: Light, *, samples: int = 64, seed: int = 0,
        config: SsvConfig | None = None, threads: int | None = None, progress=None,
        _depth: bool = False) -> ShadowResult:
    """Visibility of an area ``light``'s ``samples`` from every receiver, by soft shadow volumes.

    Receivers are taken one at a time (no gathering): the BSP is refined around the receivers
    given, the hemicube does not depend on them. Both, and the edge table, are kept between calls
    keyed on content (:mod:`.cache`): a call on the same casters, light pose and receivers only
    integrates (``counters["ssv/structure builds"]`` is 0). A point, spot or directional light
    needs no silhouettes: its one sample is one shadow ray. Opaque casters only.
    """
    from ..raycast import _Casters, _light_samples, raycast
    from ..select import check_light

    check_light("ssv", light)  # a dome, a soft sun, a cylinder: refused, naming raycast

    config = config or SsvConfig()
    if not isinstance(config, SsvConfig):
        raise TypeError(f"config must be an SsvConfig, got {type(config).__name__}")
    if scene.opacity is not None and np.any((scene.opacity > 0) & (scene.opacity < 1)):
        raise ValueError("ssv counts opaque casters only; this scene has semi-transparent ones: use method='raycast'")
    if not light.is_area:
        res = raycast(scene, receivers, light, samples=1, threads=threads, progress=progress)
        return dataclasses.replace(res, method="ssv", config=config)
    timings, counters = {}, {}
    t0 = time.perf_counter()
    for kernel in (ssv_kernel, *BSP_KERNELS):
        wp.load_module(kernel.module, device="cpu")
    timings["compile"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    pts, _, _ = _light_samples(light, samples, seed)
    m = len(pts)
    words = (m + 31) // 32
    n = len(receivers)
    keys = (cache.scene_key(scene), cache.light_key(light))

    def tabulate():
        ids = scene.caster_ids()
        welded = scene.device_cache("ssv welded vertices", lambda: weld(scene.points))
        return _DeviceTable(edge_table(scene.points[scene.indices[ids]], light, scene.scale,
                                       vertex_ids=welded[scene.indices[ids]]))

    dev, built_table = cache.get(("edges", *keys), tabulate)
    table = dev.table
    timings["edge table"] = time.perf_counter() - t0
    margin = 1e-5 * scene.scale
    centre, radius, poly = light_bounds(light, margin)
    grown = _grown_poly(light, margin, poly)
    shaft = None if grown is None else make_shaft(grown, light.center, light.normal, margin)
    positions = receivers.positions.astype(np.float64)
    cand, cand_j, ranges, built, leaves = _structure(config, positions, dev, keys, centre, radius, shaft, counters,
                                             threads)
    counters["ssv/structure builds"] = int(built_table) + int(built)
    timings["structure"] = time.perf_counter() - t0 - timings["edge table"]

    t0 = time.perf_counter()
    inp = SsvInputs()
    inp.a, inp.b, inp.tri_start, inp.sil_plane = dev.a, dev.b, dev.tri_start, dev.sil_plane
    inp.tri_caster, inp.direct = dev.tri_caster, dev.direct
    inp.cand, inp.cand_j, inp.ranges = cand, cand_j, ranges
    inp.unit, inp.unit_lead, inp.unit_tri = dev.unit, dev.unit_lead, dev.unit_tri
    # the BSP keeps a triangle's edges together; a depth count (tests) needs every crossing counted
    inp.use_units = int(config.structure == "bsp" and config.whole_triangles and not _depth)
    _light_inputs(inp, light, margin, centre, radius, grown)
    sample_inputs(inp, pts)
    inp.start = path_start(pts)
    inp.ray_sil = int(min(2**31 - 1, config.ray_cost * m / (0.5 + np.sqrt(m))))
    inp.use_masks = 0
    counters["ssv/node mask builds"] = 0
    inp.moff = wp.zeros(1, dtype=wp.int32)
    inp.masks = wp.zeros(1, dtype=wp.uint32)
    inp.jrow = wp.zeros(1, dtype=wp.int8)
    pos = wp.array(receivers.positions, dtype=wp.vec3) if n else None
    if leaves is not None and config.node_tests and n:
        # a leaf's candidates for up to LANES of its receivers at once: what each receiver's loop visits.
        # They depend on the receivers, the BSP and the light's pose only, so they are kept with the BSP.
        t1 = time.perf_counter()
        inp.use_masks = 1
        inp.moff = leaves.moff
        inp.masks, inp.jrow = leaves.masks.get(inp.use_units, (None, None))
        if inp.masks is None:
            inp.masks = wp.zeros(max(leaves.words, 1), dtype=wp.uint32)
            inp.jrow = wp.empty(max(8 * leaves.words, 1), dtype=wp.int8)  # every kept candidate's byte written
            groups = leaves.members.shape[0]
            lanes = wp.empty((groups, LANES * (LANE_FIELDS + 4 * inp.poly_count)), dtype=wp.float64)  # rows written first
            launch_chunked(node_candidates_kernel, groups, inputs=[pos, inp, leaves.members, lanes], outputs=[],
                           threads=threads, min_chunk=16, chunks_per_thread=16)
            leaves.masks[inp.use_units] = inp.masks, inp.jrow
            counters["ssv/node mask builds"] = 1
        timings["node tests"] = time.perf_counter() - t1
    # raycast's casters and BVH (the reference rays' and fallbacks'): not built where no receiver asks
    t1 = time.perf_counter()
    casters = scene.device_cache(("raycast casters", "cpu", True),
                                 lambda: _Casters(scene, "cpu", with_bvh=True, threads=threads)) if n else None
    timings["reference bvh"] = time.perf_counter() - t1  # ~0 where the scene already holds it
    bits = wp.zeros((max(n, 1), words), dtype=wp.uint32)
    stats = wp.zeros((max(n, 1), 9), dtype=wp.int32)
    keep = bool(_depth)  # tests: keep rel + direct hits per sample, D(s) - D(s_0) up to D(s_0)
    depth_out = wp.zeros((max(n, 1), m) if keep else (1, 1), dtype=wp.int32)
    if casters is not None and casters.count:
        width = 2 * (m + inp.box_c.shape[0])  # a count per sample, then one per run of samples; as many flags
        batch = max(256, min(16384, (1 << 22) // width))  # receivers a launch, each with a scratch row
        scratch = _scratch((min(batch, n), width))
        spts = wp.array(pts.astype(np.float32), dtype=wp.vec3)
        # many small chunks over several threads (receivers deep in penumbrae cost far more), one
        # launch a batch on one; without a progress callback the calling thread takes chunks from
        # the queue beside the helpers instead of handing each to the pool (a wake-up a chunk)
        per = 16 if (default_threads() if threads is None else int(threads)) > 1 else 1
        for lo_r in range(0, n, batch):
            hi_r = min(n, lo_r + batch)

            def step(done, total, lo_r=lo_r):
                if progress is not None:
                    progress(lo_r + done, n)

            args = dict(inputs=[lo_r, pos, spts, inp, casters.bvh.nodes, casters.verts, casters.normals,
                                casters.depth, float(config.delta), int(keep), lo_r, scratch],
                        outputs=[bits, stats, depth_out])
            # each thread replays one recorded launch (arguments packed once a thread: city vertices
            # 1.10-1.17x at two threads, bunny 1.05-1.09x); with a progress callback, the pool's launches
            launch_chunked(ssv_kernel, hi_r - lo_r, **args, threads=threads, min_chunk=64, chunks_per_thread=per,
                           progress=None if progress is None else step, replay=True)
    # the integration alone: the node tests and raycast's BVH have their own keys
    timings["integrate"] = time.perf_counter() - t0 - timings.get("node tests", 0.0) - timings["reference bvh"]
    b = bits.numpy()[:n]
    st = stats.numpy()[:n]
    vis = (1.0 - _blocked_count(b, m) / m).astype(np.float32) if n else np.zeros(0, np.float32)
    codes = st[:, 2]
    counters.update({
        "ssv/candidate wedges": int(st[:, 0].sum()), "ssv/silhouette edges": int(st[:, 1].sum()),
        "ssv/reference rays": int(st[:, 3].sum()), "ssv/candidates in pyramid": int(st[:, 4].sum()),
        "ssv/box tests": int(st[:, 5].sum()), "ssv/sample tests": int(st[:, 6].sum()),
        "ssv/whole triangles": int(st[:, 7].sum()), "ssv/demoted triangles": int(st[:, 8].sum()),
        "ssv/fallback receivers": int(np.count_nonzero((codes != 0) & (codes != RAYS_BY_COST))),
        "ssv/rays by cost": int(np.count_nonzero(codes == RAYS_BY_COST)),
        "ssv/fallback degenerate": int(np.count_nonzero(codes == FALLBACK_DEGENERATE)),
        "ssv/fallback overflow": int(np.count_nonzero(codes == FALLBACK_OVERFLOW)),
        "ssv/fallback tie": int(np.count_nonzero(codes == FALLBACK_TIE)),
        "ssv/fallback reference": int(np.count_nonzero(codes == FALLBACK_REFERENCE)),
        "ssv/potential silhouettes": len(table), "ssv/edges": table.num_edges_total,
        "ssv/direct triangles": len(table.direct)})
    res = ShadowResult("ssv", vis, b if n else np.zeros((0, words), np.uint32), m, timings=timings,
                       counters=counters, config=config)
    if keep:
        res.depth = depth_out.numpy()[:n]
    return res
