"""Reference visibility: shadow rays, one per (receiver, light sample), through a BVH.

Exact by construction: every candidate triangle is decided by the shared predicate of ``geom.py``,
so the result is the predicate itself. The BVH is a ``wp.Bvh`` over the casters' boxes (padded
so that rounding in the slab test can only add candidates, never drop one) rather than
``wp.Mesh``'s any-hit query, whose built-in ray-triangle test is a different predicate; with the
same boxes traversal only chooses *which* triangles are tested. The brute-force oracle
(:func:`raycast_oracle`, tests only) tests every caster for every pair and must agree bit for bit.

Semi-transparent casters: the transmittance of a segment is ``exp(-sum of optical depths)`` of
the triangles it crosses, the depths summed as 2**-40 fixed-point integers
(``Scene.optical_depth_fixed``), so the result does not depend on the order the triangles are
met in. An opaque triangle ends the segment at once.
"""

from __future__ import annotations

import time

import numpy as np
import warp as wp

from . import parallel
from .geom import seg_tri_blocked_dir, seg_tri_blocked_point
from .lights import Light
from .receivers import Receivers
from .results import ShadowResult
from .scene import OPTICAL_DEPTH_SCALE, Scene

wp.set_module_options({"enable_backward": False})

__all__ = ["raycast", "raycast_oracle"]

_INV_DEPTH_SCALE = 1.0 / OPTICAL_DEPTH_SCALE
_FAR = 1.0e30
#: Casters per BVH leaf: 4 traced about 6% faster than 1 on an 82k-triangle sphere over a plane.
BVH_LEAF_SIZE = 4


def _make_visibility_kernel(directional: bool, translucent: bool, brute_force: bool):
    """Kernel variant: light samples as points or directions, opaque or translucent casters,
    BVH traversal or every caster in index order."""

    @wp.func
    def blocks(p: wp.vec3, s: wp.vec3, c: int, verts: wp.array[wp.vec3], normals: wp.array[wp.vec3]) -> bool:
        if wp.static(directional):
            return seg_tri_blocked_dir(p, s, verts[3 * c], verts[3 * c + 1], verts[3 * c + 2], normals[c])
        return seg_tri_blocked_point(p, s, verts[3 * c], verts[3 * c + 1], verts[3 * c + 2], normals[c])

    @wp.kernel(enable_backward=False, module="unique")
    def visibility_kernel(
        base: int,
        bvh: wp.uint64,
        verts: wp.array[wp.vec3],
        normals: wp.array[wp.vec3],
        depth: wp.array[wp.int64],
        receivers: wp.array[wp.vec3],
        samples: wp.array[wp.vec3],
        bits: wp.array2d[wp.uint32],
        visibility: wp.array[wp.float32],
    ):
        i = base + wp.tid()
        p = receivers[i]
        m = samples.shape[0]
        n_blocked = int(0)
        transmitted = wp.float64(0.0)
        for w in range(bits.shape[1]):
            word = wp.uint32(0)
            for k in range(wp.min(32, m - w * 32)):
                s = samples[w * 32 + k]
                met = bool(False)
                opaque = bool(not wp.static(translucent))
                total = wp.int64(0)
                if wp.static(brute_force):
                    for c in range(verts.shape[0] // 3):
                        if blocks(p, s, c, verts, normals):
                            met = True
                            if wp.static(translucent):
                                if depth[c] < wp.int64(0):
                                    opaque = True
                                    break
                                total += depth[c]
                            else:
                                break
                else:
                    d = s
                    max_t = float(_FAR)
                    if wp.static(not directional):
                        d = s - p
                        max_t = 1.0
                    query = wp.bvh_query_ray(bvh, p, d)
                    item = int(0)
                    while wp.bvh_query_next(query, item, max_t):
                        c = item
                        if blocks(p, s, c, verts, normals):
                            met = True
                            if wp.static(translucent):
                                if depth[c] < wp.int64(0):
                                    opaque = True
                                    break
                                total += depth[c]
                            else:
                                break
                if met:
                    word = word | (wp.uint32(1) << wp.uint32(k))
                    n_blocked += 1
                if wp.static(translucent):
                    if not (met and opaque):
                        transmitted += wp.exp(-wp.float64(total) * wp.float64(_INV_DEPTH_SCALE))
            bits[i, w] = word
        if wp.static(translucent):
            visibility[i] = wp.float32(transmitted / wp.float64(m))
        else:
            visibility[i] = wp.float32(m - n_blocked) / wp.float32(m)

    return visibility_kernel


_KERNELS = {
    (directional, translucent, brute): _make_visibility_kernel(directional, translucent, brute)
    for directional in (False, True)
    for translucent in (False, True)
    for brute in (False, True)
}


class _Casters:
    """The caster table on the device (three sorted vertices and a normal per caster, gathered so
    the hot loop has no index indirection), the optical depths, and the BVH over padded boxes."""

    def __init__(self, scene: Scene, device: str, *, with_bvh: bool):
        ids = scene.caster_ids()
        self.count = len(ids)
        corners, normals = scene.caster_table()  # (C, 3, 3), (C, 3)
        self.verts = wp.array(corners.reshape(-1, 3), dtype=wp.vec3, device=device)
        self.normals = wp.array(normals, dtype=wp.vec3, device=device)
        depth = scene.optical_depth_fixed()
        depth = depth[ids] if depth is not None else np.zeros(1, np.int64)
        self.depth = wp.array(depth, dtype=wp.int64, device=device)
        self.bvh = None
        if with_bvh and self.count:
            corners = corners.astype(np.float64)
            pad = 1e-6 * scene.scale
            lowers = (corners.min(axis=1) - pad).astype(np.float32)
            uppers = (corners.max(axis=1) + pad).astype(np.float32)
            self.lowers = wp.array(lowers, dtype=wp.vec3, device=device)
            self.uppers = wp.array(uppers, dtype=wp.vec3, device=device)
            self.bvh = wp.Bvh(self.lowers, self.uppers, constructor="sah" if device == "cpu" else None,
                              leaf_size=BVH_LEAF_SIZE)


def _light_samples(light: Light, samples: int, seed: int) -> tuple[np.ndarray, bool, bool]:
    """(k, 3) sample positions or directions, whether directional, whether soft."""
    soft = light.is_area
    hs = light.samples(samples, seed) if soft else light.hard_sample()
    directional = bool(hs[0, 3] == 0.0)
    return np.ascontiguousarray(hs[:, :3]), directional, soft


def _run(
    scene: Scene,
    receivers: Receivers,
    light: Light,
    *,
    samples: int,
    seed: int,
    brute_force: bool,
    threads: int | None,
    device: str,
    progress,
) -> ShadowResult:
    if not isinstance(receivers, Receivers):
        raise TypeError(f"receivers must be warpshadow.Receivers, got {type(receivers).__name__}")
    timings: dict[str, float] = {}
    pts, directional, soft = _light_samples(light, samples, seed)
    translucent = scene.opacity is not None
    kernel = _KERNELS[(directional, translucent, brute_force)]
    t0 = time.perf_counter()
    wp.load_module(kernel.module, device=device)
    timings["compile"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    key = ("raycast casters", device, not brute_force)
    geo = scene.device_cache(key, lambda: _Casters(scene, device, with_bvh=not brute_force))
    timings["build"] = time.perf_counter() - t0

    n, m = len(receivers), len(pts)
    words = (m + 31) // 32
    bits = wp.zeros((n, words), dtype=wp.uint32, device=device)
    vis = wp.ones(n, dtype=wp.float32, device=device)
    t0 = time.perf_counter()
    if geo.count and n:
        inputs = [
            geo.bvh.id if geo.bvh is not None else wp.uint64(0),
            geo.verts,
            geo.normals,
            geo.depth,
            wp.array(receivers.positions, dtype=wp.vec3, device=device),
            wp.array(pts, dtype=wp.vec3, device=device),
        ]
        parallel.launch_chunked(
            kernel, n, inputs=inputs, outputs=[bits, vis], device=device, threads=threads,
            min_chunk=max(16, 8192 // m), progress=progress,
        )
    timings["trace"] = time.perf_counter() - t0
    bits_np = bits.numpy()
    blocked = int(np.unpackbits(bits_np.view(np.uint8)).sum())
    counters = {"raycast/shadow rays": n * m, "raycast/blocked rays": blocked, "raycast/casters": geo.count}
    return ShadowResult(
        method="raycast_oracle" if brute_force else "raycast",
        visibility=vis.numpy(),
        blocked_bits=bits_np if soft else None,
        num_samples=m,
        timings=timings,
        counters=counters,
    )


def raycast(
    scene: Scene,
    receivers: Receivers,
    light: Light,
    *,
    samples: int = 64,
    seed: int = 0,
    threads: int | None = None,
    device: str = "cpu",
    progress=None,
) -> ShadowResult:
    """Visibility of ``light`` from each receiver by shadow rays.

    Args:
        scene: the casters.
        receivers: ``N`` receiver points.
        light: point, spot and directional lights give hard shadows (one ray per receiver); area
            lights (rect, disk, sphere) soft shadows with ``samples`` rays per receiver.
        samples: light samples ``M`` for area lights.
        seed: sample set, see :meth:`Light.samples`.
        threads: CPU threads (default all cores); results do not depend on it.
        device: Warp device.
        progress: optional ``callback(done, total)`` over receivers.

    Returns:
        :class:`ShadowResult` with ``visibility`` ``(N,)`` and, for area lights, ``blocked_bits``
        ``(N, ceil(M / 32))``.
    """
    return _run(scene, receivers, light, samples=samples, seed=seed, brute_force=False,
                threads=threads, device=device, progress=progress)


def raycast_oracle(scene: Scene, receivers: Receivers, light: Light, *, samples: int = 64, seed: int = 0) -> ShadowResult:
    """Brute force, O(receivers x samples x triangles): every caster tested for every segment with
    the same predicate. For tests on small scenes."""
    return _run(scene, receivers, light, samples=samples, seed=seed, brute_force=True,
                threads=1, device="cpu", progress=None)
