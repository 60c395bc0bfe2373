"""``ssv()``: soft shadow volumes for ray tracing, behind the common signature."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import warp as wp

from ..lights import Light
from ..parallel import launch_chunked
from ..receivers import Receivers
from ..results import ShadowResult
from ..scene import Scene
from .bsp import build_bsp
from .hemicube import build_hemicube, cell_of
from .integrate import FALLBACK_DEGENERATE, FALLBACK_OVERFLOW, FALLBACK_REFERENCE, FALLBACK_TIE, SsvInputs, ssv_kernel
from .wedges import edge_table, light_bounds

__all__ = ["SsvConfig", "ssv"]


@dataclasses.dataclass(frozen=True)
class SsvConfig:
    """Knobs of SSV (none changes a bit of the result).

    Attributes:
        structure: ``"bsp"`` (P5, the default) or ``"hemicube"`` (P4).
        leaf_edges, leaf_receivers, max_depth: the BSP's split rule (see :mod:`.bsp`).
        resolution, per_level: the hemicube's finest cells a face side and its storage rule.
        delta: the orientation tolerance below which a receiver falls back to shadow rays.
    """

    structure: str = "bsp"
    leaf_edges: int = 24
    leaf_receivers: int = 8
    max_depth: int = 40
    resolution: int = 32
    per_level: int = 8
    delta: float = 1e-9

    def __post_init__(self):
        if self.structure not in ("bsp", "hemicube"):
            raise ValueError(f"structure must be 'bsp' or 'hemicube', got {self.structure!r}")
        for name in ("leaf_edges", "leaf_receivers", "max_depth", "resolution", "per_level"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if not (0.0 < float(self.delta) < 1e-3):
            raise ValueError(f"delta must be in (0, 1e-3), got {self.delta!r}")


def _candidates(config: SsvConfig, points: np.ndarray, table, centre, radius, counters: dict, scene, light):
    """Per receiver, ranges into one candidate array: ``(cand, ranges (N, slots, 2))``."""
    n = len(points)
    if config.structure == "bsp":
        tree = build_bsp(points, table, centre, radius, leaf_edges=config.leaf_edges,
                         leaf_receivers=config.leaf_receivers, max_depth=config.max_depth)
        ranges = np.stack([tree.start[tree.leaf_of], tree.start[tree.leaf_of + 1]], 1)[:, None, :]
        counters.update({"ssv/bsp nodes": tree.nodes, "ssv/bsp depth": tree.depth,
                         "ssv/structure entries": tree.entries, "ssv/bsp leaves": len(tree.certain),
                         "ssv/bsp certain entries": int(tree.certain.sum())})
        return tree.edges, ranges
    cube = scene.device_cache(("ssv hemicube", light, config.resolution, config.per_level),
                              lambda: build_hemicube(table, centre, radius, resolution=config.resolution,
                                                     per_level=config.per_level))
    dirs = points - centre
    parts, ranges, offset = [], np.zeros((n, cube.levels, 2), np.int64), 0
    for lvl in range(cube.levels):
        cell = cell_of(dirs, lvl)
        ranges[:, lvl, 0] = cube.start[lvl][cell] + offset
        ranges[:, lvl, 1] = cube.start[lvl][cell + 1] + offset
        parts.append(cube.edges[lvl])
        offset += len(cube.edges[lvl])
    counters.update({"ssv/structure entries": cube.entries, "ssv/hemicube levels": cube.levels})
    return np.concatenate(parts) if parts else np.zeros(0, np.int32), ranges


def ssv(scene: Scene, receivers: Receivers, light: Light, *, samples: int = 64, seed: int = 0,
        config: SsvConfig | None = None, threads: int | None = None, progress=None,
        _depth: bool = False) -> ShadowResult:
    """Visibility of an area ``light``'s ``samples`` from every receiver, by soft shadow volumes.

    Receivers are taken one at a time (no gathering): the BSP is refined around the receivers
    given, the hemicube does not depend on them. A point, spot or directional light needs no
    silhouettes: its one sample is one shadow ray. Opaque casters only.
    """
    from ..raycast import _Casters, _light_samples, raycast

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
    from .bsp import _filter_kernel

    for kernel in (ssv_kernel, _filter_kernel):
        wp.load_module(kernel.module, device="cpu")
    timings["compile"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    pts, _, _ = _light_samples(light, samples, seed)
    m = len(pts)
    words = (m + 31) // 32
    n = len(receivers)
    ids = scene.caster_ids()
    tris = scene.points[scene.indices[ids]]
    # built once per scene and light: receivers given one by one reuse it
    table = scene.device_cache(("ssv edge table", light), lambda: edge_table(tris, light, scene.scale))
    margin = 1e-5 * scene.scale
    centre, radius, poly = light_bounds(light, margin)
    positions = receivers.positions.astype(np.float64)
    cand, ranges = _candidates(config, positions, table, centre, radius, counters, scene, light)
    timings["structure"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    inp = SsvInputs()
    inp.a = wp.array(table.a if len(table) else np.zeros((1, 3), np.float32), dtype=wp.vec3)
    inp.b = wp.array(table.b if len(table) else np.zeros((1, 3), np.float32), dtype=wp.vec3)
    inp.tri_start = wp.array(table.tri_start, dtype=wp.int32)
    inp.third = wp.array(table.third if len(table.third) else np.zeros((1, 3), np.float32), dtype=wp.vec3)
    inp.cand = wp.array(cand if len(cand) else np.zeros(1, np.int32), dtype=wp.int32)
    inp.ranges = wp.array(ranges.astype(np.int32), dtype=wp.vec2i) if n else wp.zeros((1, 1), dtype=wp.vec2i)
    inp.direct = wp.array(table.direct.reshape(-1, 3) if len(table.direct) else np.zeros((0, 3), np.float32),
                          dtype=wp.vec3)
    if poly is not None and light.is_planar:
        c = np.asarray(light.center, np.float64)
        out = poly - c
        grown = poly + margin * out / np.linalg.norm(out, axis=1, keepdims=True)
        inp.poly = wp.array(grown.astype(np.float32), dtype=wp.vec3)
        inp.poly_count = len(grown)
        inp.light_centre = wp.vec3d(*c)
        inp.light_normal = wp.vec3d(*np.asarray(light.normal, np.float64))
    else:
        inp.poly = wp.zeros(1, dtype=wp.vec3)
        inp.poly_count = 0
        inp.light_centre = wp.vec3d(0.0, 0.0, 0.0)
        inp.light_normal = wp.vec3d(0.0, 0.0, 1.0)
    inp.margin = float(margin)
    from .integrate import BUCKET

    nb = -(-m // BUCKET)
    padded = np.concatenate([pts, np.repeat(pts[-1:], nb * BUCKET - m, axis=0)]).astype(np.float32).astype(np.float64)
    inp.bucket_lo = wp.array(padded.reshape(nb, BUCKET, 3).min(1), dtype=wp.vec3d)
    inp.bucket_hi = wp.array(padded.reshape(nb, BUCKET, 3).max(1), dtype=wp.vec3d)
    casters = scene.device_cache(("raycast casters", "cpu", True), lambda: _Casters(scene, "cpu", with_bvh=True))
    bits = wp.zeros((max(n, 1), words), dtype=wp.uint32)
    stats = wp.zeros((max(n, 1), 4), dtype=wp.int32)
    keep = bool(_depth)  # tests: keep rel + direct hits per sample, D(s) - D(s_0) up to D(s_0)
    depth_out = wp.zeros((max(n, 1), m) if keep else (1, 1), dtype=wp.int32)
    if n and casters.count:
        from .integrate import MAX_M

        batch = 16384  # receivers a launch, each with a scratch row of counts
        scratch = wp.zeros((min(batch, n), min(m, MAX_M)), dtype=wp.int32)
        pos = wp.array(receivers.positions, dtype=wp.vec3)
        spts = wp.array(pts.astype(np.float32), dtype=wp.vec3)
        for lo in range(0, n, batch):
            hi = min(n, lo + batch)

            def step(done, total, lo=lo):
                if progress is not None:
                    progress(lo + done, n)

            launch_chunked(ssv_kernel, hi - lo,
                           inputs=[lo, pos, spts, inp, casters.bvh.nodes, casters.verts, casters.normals, casters.depth,
                                   float(config.delta), int(keep), lo, scratch],
                           outputs=[bits, stats, depth_out], threads=threads, min_chunk=64, progress=step)
    timings["integrate"] = time.perf_counter() - t0
    b = bits.numpy()[:n]
    st = stats.numpy()[:n]
    blocked = np.unpackbits(b.view(np.uint8), axis=1, bitorder="little")[:, :m]
    vis = (1.0 - blocked.sum(axis=1) / m).astype(np.float32) if n else np.zeros(0, np.float32)
    codes = st[:, 2]
    counters.update({
        "ssv/candidate wedges": int(st[:, 0].sum()), "ssv/silhouette edges": int(st[:, 1].sum()),
        "ssv/reference rays": int(st[:, 3].sum()), "ssv/fallback receivers": int(np.count_nonzero(codes)),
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
