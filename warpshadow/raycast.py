"""Reference visibility: shadow rays, one per (receiver, light sample), through a BVH.

Exact by construction: every candidate triangle is decided by the shared predicate of ``geom.py``,
so the result is the predicate itself. The BVH is our own (``bvh.SegmentBvh``) over the casters'
boxes, padded so that rounding in the slab tests can only add candidates, never drop one; it
replaced a ``wp.Bvh`` box query per ray (1.4-2.5x faster per thread on the bench's crowded rows)
and is used rather than ``wp.Mesh``'s any-hit query, whose built-in ray-triangle test is a
different predicate. Traversal only chooses *which* triangles are tested. The brute-force oracle
(:func:`raycast_oracle`, tests only) tests every caster for every pair and must agree bit for bit.

Candidate lists. Before its rays, a thread gathers the casters that may meet any of its
segments, with a few BVH box queries along the way to the light, all conservative: for an area
light, one receiver and its light frustum (the pyramid over the light's bounding polygon, whose
planes cull further); for hard shadows, ``HARD_GROUP`` consecutive receivers (a camera row) and the
volume swept from their box to the light. Its segments then test only that list. A crowded list
(more than ``MAX_CANDIDATES``) falls back to one BVH ray query per segment, and where lists do not
pay on a scene at all (casters crowding the shadow rays), a short timed probe switches them off
(at its first run already where most of that run's lists overflow). Not kept: the probe's places
after the first taken two at a time by the calling thread and a helper, each timing its own runs
(two threads, the probe's median: city hard 1.10 -> 1.32 ms, cornell hard 1.20 -> 1.42 ms; with the
first place paired too, city vertices hard 0.24 -> 0.53 ms, where the first place alone decides).
A hard group whose list overflowed (or that takes no list) walks the BVH as one packet of its
opaque segments (``bvh.make_packet_any_hit``: each node loaded once for the group; city vertices
hard 1.19x, soup hard 1.12-1.22x; a leaf's primitive boxes tested 8 segments at a time, which needs
the segments by column in ``rays``, one ``bvh.RAY_BLOCK`` a group: 1.05-1.14x more); translucent
casters go segment by segment. Likewise an
area-light receiver whose list overflowed walks the BVH with its samples 32 at a time, as shafts
from its position (``bvh.make_shaft_any_hit``; opaque casters): blobs soft 1.50x, city vertices
soft 1.20-1.28x, tree soft 1.10x (one thread). A shaft's samples first test the last blocker of the
receiver's previous shaft (its box, then the predicate): tree soft 1.13x, city vertices soft 1.09x,
blobs 1.02x more (a test of each sample's predicate without the box gate: blobs 0.95x). Not kept:
a receiver's first sample walked alone, its blocker the first shaft's cache (tree soft 1.04x,
blobs 0.97x, city vertices soft 0.96x); hard groups skipping the zero-budget gather that finds
groups meeting no caster (city vertices hard 1.05-1.17x, tree 0.95-1.06x: within the noise);
hard receivers ordered by their direction from a point light (octahedral map, 2D Morton, then
distance), which makes a group's packet a thin cone from the light: on the city's vertices it cut
the packets' node loads 15% and box calls 20% (``bench/raycast_counts.py --packets``), but every
ray tests the same nodes, boxes and casters in any order, and the call moved 1.01x.
None of this changes a bit: every candidate set contains every caster the predicate could accept.

Occluder cache (rays walked one at a time). Opaque casters: a thread first tests the caster that blocked its last blocked
segment (the previous sample of the receiver, or a previous receiver of its hard group), then its
list or the BVH. Which blocker decides an opaque segment does not matter, so no bit changes;
translucent casters sum every crossed one and skip it. Measured 1.2-1.5x on the rows that walk the
BVH ray by ray where blockers are shared (tree, soup, city vertices soft), about even on the blobs.

Semi-transparent casters: the transmittance of a segment is ``exp(-sum of optical depths)`` of
the triangles it crosses, the depths summed as 2**-40 fixed-point integers
(``Scene.optical_depth_fixed``), so the result does not depend on the order the triangles are
met in. An opaque triangle ends the segment at once.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import warp as wp

from . import parallel
from .bvh import STACK as _GATHER_STACK
from .bvh import WIDTH as BVH_WIDTH
from .bvh import (PACKET, RAY_BLOCK, BvhNodes, SegmentBvh, boxes_overlap, empty_nodes, incoherent, inverse_direction,
                  bit_count, leaf_range, make_any_hit, make_packet_any_hit, make_shaft_any_hit, morton_order,
                  overlap_mask, put_ray)
from .geom import seg_tri_blocked_dir, seg_tri_blocked_point
from .lights import Light
from .receivers import Receivers
from .results import ShadowResult
from .scene import OPTICAL_DEPTH_SCALE, Scene

wp.set_module_options({"enable_backward": False})

__all__ = ["raycast", "raycast_oracle"]

_INV_DEPTH_SCALE = 1.0 / OPTICAL_DEPTH_SCALE
_FAR = 1.0e30

#: Most candidates a list holds; past it the receiver (or group) traces ray by ray.
MAX_CANDIDATES = 64
#: Boxes an area-light receiver may look at while gathering, and slabs covering its frustum.
MAX_GATHER_VISITS = 2 * MAX_CANDIDATES
FRUSTUM_SLABS = 8
#: Receivers per thread for hard shadows, sharing one gather of the casters near their segments,
#: with the boxes a group may look at and the slabs covering its swept volume.
HARD_GROUP = 32
HARD_GATHER_VISITS = 64
HARD_SLABS = 4
#: Whether incoherent receivers (``bvh.incoherent``) are traced in 3D Morton order (results put
#: back in the caller's order).
MORTON_ORDER = True
#: Whether a thread tests the caster that blocked its last blocked segment (the previous sample of
#: the receiver, or a previous receiver of a hard group) before its list or the BVH: an opaque
#: segment's answer does not depend on which blocker is found. Translucent casters sum every one.
#: A miss clears it until the next blocker found (even or 1.04-1.09x against keeping it: blobs,
#: soup); two or four recent blockers paid less than one (one run: tree, soup, blobs, city vertices).
OCCLUDER_CACHE = True
#: Whether a hard group whose list overflowed walks the BVH as one packet of segments
#: (``bvh.make_packet_any_hit``) rather than segment by segment (opaque casters).
PACKETS = True
#: Whether an area-light receiver whose list overflowed walks the BVH with its samples as packets of
#: 32 segments sharing its position (``bvh.make_shaft_any_hit``) rather than ray by ray (opaque casters).
SHAFTS = True
#: Whether a shaft's samples first test the last blocker the receiver's previous shaft found.
SHAFT_CACHE = True
#: The lists probe stops at its first run, choosing rays, where fewer of that run's threads than
#: this fraction gathered a list that did not overflow.
PROBE_MIN_GATHERED = 0.25
# the list, and its length (or -1: no list) in the last slot: Warp passes vectors by value
_Candidates = wp.types.vector(length=MAX_CANDIDATES + 1, dtype=wp.int32)
_GatherStack = wp.types.vector(length=_GATHER_STACK, dtype=wp.int32)


@wp.struct
class AreaLightBounds:
    """What the frustum gather needs of an area light: its box, and for a planar light its plane
    and a polygon (``count`` corners, inflated by ``margin``) bounding every sample. ``planar = 0``
    culls nothing (sphere lights, and hard shadows)."""

    lower: wp.vec3
    upper: wp.vec3
    center: wp.vec3
    normal: wp.vec3
    margin: float
    planar: int
    count: int


@wp.func
def absorb(total: wp.int64, d: wp.int64) -> wp.int64:
    """Optical depth after one more crossed caster; -1 once an opaque one is met."""
    if d < wp.int64(0) or total < wp.int64(0):
        return wp.int64(-1)
    return total + d


@wp.func
def _outside_frustum(p: wp.vec3, c: int, verts: wp.array[wp.vec3], light: AreaLightBounds, poly: wp.array[wp.vec3]) -> bool:
    """Conservatively, whether caster ``c`` lies wholly outside the pyramid from ``p`` over the
    light's bounding polygon (counter-clockwise about the light normal), so that it meets no
    segment from ``p`` to a sample. Receivers within ``margin`` of the light's plane cull nothing."""
    if light.planar == 0:
        return False
    side = wp.dot(light.normal, p - light.center)
    if wp.abs(side) <= light.margin:
        return False
    s = wp.sign(side)
    a = verts[3 * c]
    b = verts[3 * c + 1]
    e = verts[3 * c + 2]
    nl = light.normal * s  # points from the light's plane towards p: beyond the light is negative
    g = light.margin
    if wp.dot(nl, a - light.center) < -g and wp.dot(nl, b - light.center) < -g and wp.dot(nl, e - light.center) < -g:
        return True
    for k in range(light.count):
        # side plane through p and one polygon edge; the pyramid's inside is where -s * value > 0
        n = wp.cross(poly[k] - p, poly[(k + 1) % light.count] - p) * (-s)
        m = g * wp.length(n)
        if wp.dot(n, a - p) < -m and wp.dot(n, b - p) < -m and wp.dot(n, e - p) < -m:
            return True
    return False


@wp.func
def _gather(
    bvh: BvhNodes, lo: wp.vec3, hi: wp.vec3, reach_lo: wp.vec3, reach_hi: wp.vec3, slabs: int, max_visits: int,
    p: wp.vec3, verts: wp.array[wp.vec3], light: AreaLightBounds, poly: wp.array[wp.vec3],
) -> _Candidates:
    """The casters whose boxes meet the volume swept by ``[lo + t reach_lo, hi + t reach_hi]``,
    ``t`` in [0, 1], less those outside the light frustum of ``p`` (see :func:`_outside_frustum`).

    The sweep holds every segment from the box to a point light (``reach = l - lo|hi``), to a light
    at infinity (``far * direction``) or, from ``p`` (``lo = hi = p``), to an area light's box; it
    is covered by ``slabs`` boxes, slices along the way, far tighter than one box around it.
    Rounding in the slab boxes is covered by the padding of the casters' boxes. The count goes in
    the last slot: -1 past ``MAX_CANDIDATES`` or past ``max_visits`` caster boxes met."""
    cand = _Candidates()
    n = int(0)
    visits = int(0)
    stack = _GatherStack()
    for slab in range(slabs):
        t0 = float(slab) / float(slabs)
        t1 = float(slab + 1) / float(slabs)
        qlo = lo + wp.min(t0 * reach_lo, t1 * reach_lo)
        qhi = hi + wp.max(t0 * reach_hi, t1 * reach_hi)
        stack[0] = 0
        top = int(1)
        while top > 0:
            top -= 1
            node = stack[top]
            refs = bvh.ref[node]
            hits = overlap_mask(bvh.box, node, qlo, qhi)  # all entries at once, in vectors
            for k in range(wp.static(BVH_WIDTH)):
                if (hits >> k) & 1 == 0:
                    continue  # (an unused entry's inverted box overlaps nothing)
                r = refs[k]
                if r >= 0:
                    stack[top] = r
                    top += 1
                    continue
                span = leaf_range(r)
                for item in range(span[0], span[1]):
                    pb = bvh.pbox[item]
                    if not boxes_overlap(wp.vec3(pb[0], pb[1], pb[2]), wp.vec3(pb[3], pb[4], pb[5]), qlo, qhi):
                        continue
                    visits += 1
                    if visits > max_visits or n == MAX_CANDIDATES:
                        cand[MAX_CANDIDATES] = -1
                        return cand
                    seen = _outside_frustum(p, item, verts, light, poly)
                    for j in range(n):
                        if cand[j] == item:
                            seen = True
                    if not seen:
                        cand[n] = item
                        n += 1
    cand[MAX_CANDIDATES] = n
    return cand


def _make_tracers(directional: bool, translucent: bool, brute_force: bool):
    """``blocks(p, s, c, ...)``, whether caster ``c`` blocks the segment from ``p`` to sample ``s``
    (a point, or a direction), and ``trace(p, s, bvh, verts, normals, depth) -> (met, total)``
    over the BVH (``bvh.BvhNodes``, casters in BVH order: :class:`_Casters`) or, for the oracle,
    every caster: whether the segment meets a caster, and its optical depth (-1: it meets an opaque
    one). Kernels walk candidate lists themselves: Warp passes a list to a function by value, a
    copy per segment."""
    blocks, trace, _ = _make_tracer_parts(directional, translucent, brute_force)
    return blocks, trace


def _make_tracer_parts(directional: bool, translucent: bool, brute_force: bool, simd: bool | None = None):
    """:func:`_make_tracers`' ``blocks`` and ``trace``, and ``trace_hit(...) -> (met, total, hit)``,
    ``trace`` that also returns the caster an opaque segment was stopped by (-1: none, or
    translucent casters), for occluder caching."""

    @wp.func
    def blocks(p: wp.vec3, s: wp.vec3, c: int, verts: wp.array[wp.vec3], normals: wp.array[wp.vec3]) -> bool:
        if wp.static(directional):
            return seg_tri_blocked_dir(p, s, verts[3 * c], verts[3 * c + 1], verts[3 * c + 2])
        return seg_tri_blocked_point(p, s, verts[3 * c], verts[3 * c + 1], verts[3 * c + 2])

    walk = make_any_hit(blocks, translucent, simd)

    @wp.func
    def trace_hit(p: wp.vec3, s: wp.vec3, bvh: BvhNodes, verts: wp.array[wp.vec3], normals: wp.array[wp.vec3],
                  depth: wp.array[wp.int64]):
        met = bool(False)
        total = wp.int64(0)
        hit = int(-1)
        if wp.static(brute_force):
            for c in range(verts.shape[0] // 3):
                if blocks(p, s, c, verts, normals):
                    met = True
                    if wp.static(not translucent):
                        hit = c
                        break
                    total = absorb(total, depth[c])  # depth holds one entry per caster only then
                    if total < wp.int64(0):
                        break
        else:
            d = s
            max_t = float(_FAR)
            if wp.static(not directional):
                d = s - p
                max_t = 1.0
            met, total, hit = walk(bvh, p, s, d, max_t, verts, normals, depth)
        return met, total, hit

    @wp.func
    def trace(p: wp.vec3, s: wp.vec3, bvh: BvhNodes, verts: wp.array[wp.vec3], normals: wp.array[wp.vec3],
              depth: wp.array[wp.int64]):
        met, total, hit = trace_hit(p, s, bvh, verts, normals, depth)
        return met, total

    return blocks, trace, trace_hit


@wp.func
def _transmittance(total: wp.int64) -> wp.float64:
    if total < wp.int64(0):
        return wp.float64(0.0)
    return wp.exp(-wp.float64(total) * wp.float64(_INV_DEPTH_SCALE))


def _make_visibility_kernel(directional: bool, translucent: bool, brute_force: bool, group: int,
                            simd: bool | None = None):
    """Visibility of M light samples from ``group`` consecutive receivers per thread.

    The thread first gathers the casters near all its segments (:func:`_gather`: for an area light,
    ``group = 1`` and the receiver's light frustum; for hard shadows, the volume swept from the
    group's box to the light), then tests each segment against that list, or through the BVH where
    the list overflowed, or against every caster (the oracle)."""
    blocks, trace, trace_hit = _make_tracer_parts(directional, translucent, brute_force, simd)
    slabs = FRUSTUM_SLABS if group == 1 else HARD_SLABS
    packets = PACKETS and group > 1 and not translucent and not brute_force
    assert group <= PACKET
    packet = make_packet_any_hit(blocks)
    shafts = SHAFTS and group == 1 and not translucent and not brute_force and not directional
    shaft = make_shaft_any_hit(blocks)

    @wp.kernel(enable_backward=False, module="unique")
    def visibility_kernel(
        base: int, bvh: BvhNodes, verts: wp.array[wp.vec3], normals: wp.array[wp.vec3], depth: wp.array[wp.int64],
        receivers: wp.array[wp.vec3], samples: wp.array[wp.vec3], light: AreaLightBounds, poly: wp.array[wp.vec3],
        scene_center: wp.vec3, scene_radius: float, max_visits: int,
        bits: wp.array2d[wp.uint32], visibility: wp.array[wp.float32], gathered: wp.array[wp.int32],
        cached: wp.array[wp.int32], rays: wp.array[wp.float32],
    ):
        g = base + wp.tid()
        first = g * group
        last = wp.min(first + group, receivers.shape[0])
        m = samples.shape[0]
        cand = _Candidates()
        n = int(-1)
        if wp.static(not brute_force):
            lo = receivers[first]
            hi = lo
            for i in range(first + 1, last):
                lo = wp.min(lo, receivers[i])
                hi = wp.max(hi, receivers[i])
            reach_lo = light.lower - lo
            reach_hi = light.upper - hi
            if wp.static(directional):  # far enough to leave the scene's bounding sphere
                far = wp.length(0.5 * (lo + hi) - scene_center) + wp.length(hi - lo) + scene_radius
                reach_lo = far * samples[0]
                reach_hi = far * samples[0]
            cand = _gather(bvh, lo, hi, reach_lo, reach_hi, wp.static(slabs), max_visits, lo, verts, light, poly)
            n = cand[MAX_CANDIDATES]
            gathered[g] = n
        if wp.static(packets):
            if n < 0:  # the group's segments walk the BVH together, as one packet
                s = samples[0]
                max_t = float(1.0)
                if wp.static(directional):
                    max_t = float(_FAR)
                for i in range(first, last):
                    p = receivers[i]
                    d = s
                    if wp.static(not directional):
                        d = s - p
                    put_ray(rays, g * RAY_BLOCK, i - first, p, inverse_direction(d))
                blocked = packet(bvh, rays, g * RAY_BLOCK, last - first, s, max_t, verts, normals)
                for i in range(first, last):
                    b = (blocked >> wp.uint32(i - first)) & wp.uint32(1)
                    bits[i, 0] = b
                    visibility[i] = 1.0 - wp.float32(b)
                cached[g] = 0
                return
        if wp.static(shafts):
            if n < 0:  # the receiver's samples walk the BVH 32 at a time, sharing its position
                p = receivers[first]
                n_blocked = int(0)
                shaft_hit = int(-1)
                shaft_cached = int(0)
                for w in range(bits.shape[1]):
                    # the last blocker found first, on every sample of the next word
                    word, found, pre = shaft(bvh, p, samples, w * 32, wp.min(32, m - w * 32), shaft_hit, verts,
                                             normals)
                    if wp.static(SHAFT_CACHE) and found >= 0:
                        shaft_hit = found
                    shaft_cached += pre
                    bits[first, w] = word
                    n_blocked += bit_count(word)
                visibility[first] = wp.float32(m - n_blocked) / wp.float32(m)
                cached[g] = shaft_cached
                return
        last_hit = int(-1)  # the caster that blocked this thread's last blocked segment (opaque)
        hits = int(0)
        for i in range(first, last):
            p = receivers[i]
            n_blocked = int(0)
            transmitted = wp.float64(0.0)
            for w in range(bits.shape[1]):
                word = wp.uint32(0)
                for k in range(wp.min(32, m - w * 32)):
                    s = samples[w * 32 + k]
                    met = bool(False)
                    total = wp.int64(0)
                    if wp.static(OCCLUDER_CACHE and not translucent):
                        # the last blocker first: an opaque segment's answer is any blocker's
                        if last_hit >= 0:
                            met = blocks(p, s, last_hit, verts, normals)
                            if met:
                                hits += 1
                            else:  # tested again only once the walk finds a blocker: misses cost
                                last_hit = -1
                    if not met:
                        if n < 0:
                            met, total, hit = trace_hit(p, s, bvh, verts, normals, depth)
                            if met:
                                last_hit = hit
                        for j in range(n):
                            if blocks(p, s, cand[j], verts, normals):
                                met = True
                                if wp.static(not translucent):
                                    last_hit = cand[j]
                                    break
                                total = absorb(total, depth[cand[j]])
                                if total < wp.int64(0):
                                    break
                    if met:
                        word = word | (wp.uint32(1) << wp.uint32(k))
                        n_blocked += 1
                    if wp.static(translucent):
                        transmitted += _transmittance(total)
                bits[i, w] = word
            if wp.static(translucent):
                visibility[i] = wp.float32(transmitted / wp.float64(m))
            else:
                visibility[i] = wp.float32(m - n_blocked) / wp.float32(m)
        cached[g] = hits

    return visibility_kernel


_KERNELS = {
    (hard, directional, translucent, brute): _make_visibility_kernel(directional, translucent, brute,
                                                                      HARD_GROUP if hard else 1)
    for hard in (True, False)
    for directional in ((False, True) if hard else (False,))
    for translucent in (False, True)
    for brute in (False, True)
}


class _Casters:
    """The casters as the kernels read them. With a BVH (``bvh.SegmentBvh`` over the casters' boxes,
    padded by ``1e-6 * scene.scale``): ``verts`` ``(3C,)``, ``normals`` and ``depth`` permuted into
    BVH order, so that a leaf's casters lie together and the BVH's indices address them directly;
    ``threads`` build it (its levels over CPU threads; the same tree at any count). Without (the
    oracle): the scene's device table as it is."""

    def __init__(self, scene: Scene, device: str, *, with_bvh: bool, threads: int | None = 1):
        self.bvh = None
        self.device = device
        verts, normals = scene.caster_table()
        if not (with_bvh and len(normals)):
            table = scene.device_casters(device)
            self.count, self.verts, self.normals, self.depth = table.count, table.verts, table.normals, table.depth
            return
        # the permuted rows straight from the table: the scene's unpermuted device copy is not made
        self.count = len(normals)
        lowers, uppers = self._boxes(verts, scene.scale)
        self.bvh = SegmentBvh(lowers, uppers, device=device, threads=threads)
        order = self.bvh.order
        self.verts = wp.array(verts[order].reshape(-1, 3), dtype=wp.vec3, device=device)
        self.normals = wp.array(normals[order], dtype=wp.vec3, device=device)
        depth = scene.caster_depth()
        depth = depth[order] if depth is not None else np.zeros(1, np.int64)
        self.depth = wp.array(depth, dtype=wp.int64, device=device)

    @staticmethod
    def _boxes(verts: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
        # the three corners' min and max as two elementwise passes, then in float64 (exact, so the
        # same values): a min and max over axis 1 of the (C, 3, 3) table in float64 took 6-7 ms at 35k
        pad = 1e-6 * scale
        lo = np.minimum(np.minimum(verts[:, 0], verts[:, 1]), verts[:, 2]).astype(np.float64)
        hi = np.maximum(np.maximum(verts[:, 0], verts[:, 1]), verts[:, 2]).astype(np.float64)
        return lo - pad, hi + pad

    def refit(self, scene: Scene) -> None:
        """Moved vertices, same triangles (``ShadowPipeline``): the rows updated in place, the BVH refitted."""
        verts, normals = scene.caster_table()
        order = self.bvh.order
        self.verts.assign(verts[order].reshape(-1, 3))
        self.normals.assign(normals[order])
        self.bvh.refit(*self._boxes(verts, scene.scale))


def _light_samples(light: Light, samples: int, seed: int) -> tuple[np.ndarray, bool, bool]:
    """(k, 3) sample positions or directions, whether directional, whether soft."""
    soft = light.is_area
    hs = light.samples(samples, seed) if soft else light.hard_sample()
    directional = bool(hs[0, 3] == 0.0)
    return np.ascontiguousarray(hs[:, :3]), directional, soft


def _light_bounds(light: Light, pts: np.ndarray, scale: float, device: str) -> tuple[AreaLightBounds, wp.array]:
    """The box of the samples and, for a planar area light, its plane and bounding polygon, inflated
    by a scene-relative margin so that rounding in the culling tests can only keep a caster, never
    drop one. Hard shadows use only the box (their single sample; unused for a direction)."""
    margin = 1e-5 * scale
    bounds = AreaLightBounds()
    bounds.margin = margin
    if light.is_planar:
        c = np.asarray(light.center, dtype=np.float64)
        poly = light.polygon().astype(np.float64)
        out = poly - c
        poly = poly + margin * out / np.linalg.norm(out, axis=1, keepdims=True)
        corners = np.vstack([poly, pts])
        bounds.center, bounds.normal = wp.vec3(*c), wp.vec3(*light.normal)
        bounds.planar, bounds.count = 1, len(poly)
    else:
        corners, poly = pts.astype(np.float64), np.zeros((1, 3))
        bounds.planar, bounds.count = 0, 0
    bounds.lower = wp.vec3(*(corners.min(axis=0) - margin))
    bounds.upper = wp.vec3(*(corners.max(axis=0) + margin))
    return bounds, wp.array(poly.astype(np.float32), dtype=wp.vec3, device=device)


_SCRATCH = threading.local()
#: Largest packets' scratch (floats) kept between calls.
SCRATCH_KEEP = 1 << 22


def _packet_scratch(size: int, device: str) -> wp.array:
    """A float32 array of at least ``size`` for the hard groups' packets (``rays``: each group's slot
    is written before it is read), kept between calls per calling thread and device: a fresh one each
    call had its pages faulted in by the kernel's first writes (0.43 MB on the city's vertices)."""
    kept = getattr(_SCRATCH, "arrays", None)
    if kept is None:
        kept = _SCRATCH.arrays = {}
    buf = kept.get(device)
    if buf is None or buf.shape[0] < size:
        buf = wp.empty(size, dtype=wp.float32, device=device)
        if size <= SCRATCH_KEEP:
            kept[device] = buf
    return buf


def _probe_run(cmd, start: int, budget_index: int, budget: int) -> None:
    """One timed run of the lists probe: the recorded launch ``cmd`` from group ``start`` with
    ``budget`` boxes to gather from (0: no lists), the kernel's argument ``budget_index``."""
    cmd.set_param_at_index(0, start)
    cmd.set_param_at_index(budget_index, budget)
    cmd.launch()


def _probe_lists(kernel, launches: int, inputs: list, outputs: list, device: str, visits: int) -> bool:
    """Whether candidate lists (gathered looking at up to ``visits`` boxes) pay on this scene and
    light. Runs of 1/512 of the launches, at spread-out places taken in a scrambled order, are
    traced with and without them, in turn, until one way is clearly the faster after three runs or
    more (eight at most); that way is kept for all. Both ways give the same bits, so the choice
    changes only the time."""
    if launches < 64:  # too little work to matter
        return True
    # runs of 32 launches (a hard group is 32 receivers) where the call has 192 times that: shorter
    # ones timed too noisily (cornell hard, 6144 groups: the 1.7x slower arm was picked 3 times in 10
    # with runs of 12); short calls keep short runs (city-vertices hard, 556 groups: lists cost 1.8x)
    block = max(1, launches // 512, min(32, launches // 192))
    # one launch recorded and replayed with its start and budget changed: packing every argument
    # anew cost about 26 us a run (38 against 12 us for a one-group run; up to 16 runs)
    cmd = wp.launch(kernel, dim=block, inputs=[0, *inputs, visits], outputs=outputs, device=device, record_cmd=True)
    spent = [0.0, 0.0]
    for k, place in enumerate((0, 5, 2, 7, 4, 1, 6, 3)):
        # the arm run second at a place finds its receivers and nodes in cache: alternate the first
        arms = ((0, visits), (1, 0)) if k % 2 == 0 else ((1, 0), (0, visits))
        for arm, budget in arms:
            # this thread's CPU time, not wall time: other processes on a shared machine would
            # otherwise decide the choice (the trial launches run on the calling thread)
            t0 = time.thread_time()
            start = (launches - block) * place // 7
            _probe_run(cmd, start, len(inputs) + 1, budget)
            spent[arm] += time.thread_time() - t0
            if k == 0 and arm == 0:
                # where most lists overflow, the threads gather and then walk the BVH all the same:
                # lists cannot pay, and the rest of the probe would only cost time
                g = outputs[2].numpy()[start:start + block]
                if np.count_nonzero(g >= 0) < PROBE_MIN_GATHERED * len(g):
                    return False
        if k >= 2 and (spent[1] > 1.5 * spent[0] or spent[0] > 1.5 * spent[1]):
            break
    return spent[0] <= spent[1]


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
    if light.is_distant and light.is_area:  # a soft sun or a dome: rays to infinity, environment.py
        from .environment import environment_visibility

        return environment_visibility(scene, receivers, light, samples=samples, seed=seed, brute_force=brute_force,
                                      threads=threads, device=device, progress=progress)
    timings: dict[str, float] = {}
    pts, directional, soft = _light_samples(light, samples, seed)
    translucent = scene.opacity is not None
    hard = not soft
    kernel = _KERNELS[(hard, directional, translucent, brute_force)]
    t0 = time.perf_counter()
    wp.load_module(kernel.module, device=device)
    timings["compile"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    key = ("raycast casters", device, not brute_force)
    geo = scene.device_cache(key, lambda: _Casters(scene, device, with_bvh=not brute_force, threads=threads))
    timings["build"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    n, m = len(receivers), len(pts)
    # incoherent receivers (a shuffled set) traced in Morton order, so that neighbouring threads and
    # a hard group's receivers lie near each other: shared caches, tight gathers. Coherent ones
    # (camera rows, mesh-order vertices) keep theirs: sorting them paid nothing measurable and cost
    # up to 2x on cornell hard (bench/raycast.py, one run). Each receiver's bits depend on nothing
    # else, so the order changes no bit.
    spatial = MORTON_ORDER and not brute_force and incoherent(receivers.positions)
    order = morton_order(receivers.positions) if spatial else None
    launches = -(-n // HARD_GROUP) if hard else n
    bits = wp.zeros((n, (m + 31) // 32), dtype=wp.uint32, device=device)
    vis = wp.ones(n, dtype=wp.float32, device=device)
    gathered = wp.full(launches, -1, dtype=wp.int32, device=device)
    cached = wp.zeros(launches, dtype=wp.int32, device=device)
    rays = _packet_scratch(launches * RAY_BLOCK if hard else 0, device)  # the packets' segments
    outputs = [bits, vis, gathered, cached, rays]
    if geo.count and n:
        positions = receivers.positions
        if order is not None:
            positions = positions[order]
        # the caller's float32 rows read in place on the CPU (a copy cost its pages' faults)
        alias = wp.get_device(device).is_cpu and positions.dtype == np.float32 and positions.flags.c_contiguous
        inputs = [geo.bvh.nodes if geo.bvh is not None else empty_nodes(device), geo.verts, geo.normals, geo.depth,
                  wp.array(positions, dtype=wp.vec3, device=device, copy=not alias)]
        lo, hi = scene.bounds
        inputs += [wp.array(pts, dtype=wp.vec3, device=device), *_light_bounds(light, pts, scene.scale, device),
                   wp.vec3(*((lo + hi) / 2)), float(np.linalg.norm(hi - lo) / 2)]
        if hard:
            budget, min_chunk = HARD_GATHER_VISITS, max(1, 4096 // HARD_GROUP)
        else:
            budget, min_chunk = MAX_GATHER_VISITS, max(16, 8192 // m)
        if not brute_force and not _probe_lists(kernel, launches, inputs, outputs, device, budget):
            budget = 0
        # one thread and no progress to report: one launch (each costs about 0.07 ms of argument packing)
        single = progress is None and (parallel.default_threads() if threads is None else threads) == 1
        parallel.launch_chunked(kernel, launches, inputs=[*inputs, budget], outputs=outputs, device=device,
                                threads=threads, min_chunk=min_chunk, progress=progress,
                                chunks_per_thread=1 if single else 4)
    bits_np, vis_np = bits.numpy(), vis.numpy()
    if order is not None:
        bits_np[order], vis_np[order] = bits_np.copy(), vis_np.copy()
    timings["trace"] = time.perf_counter() - t0
    blocked = int(np.bitwise_count(bits_np).sum())  # (unpacking them took ms at 196k receivers)
    counters = {"raycast/shadow rays": n * m, "raycast/blocked rays": blocked, "raycast/casters": geo.count}
    if not brute_force:
        g = gathered.numpy()
        counters[f"raycast/gathered {'groups' if hard else 'receivers'}"] = int(np.count_nonzero(g >= 0))
        counters["raycast/candidates gathered"] = int(g[g > 0].sum())
        counters["raycast/occluder cache hits"] = int(cached.numpy().sum())
        if hard and PACKETS and not translucent:
            counters["raycast/packet groups"] = int(np.count_nonzero(g < 0))
        if soft and SHAFTS and not translucent:
            counters["raycast/shaft receivers"] = int(np.count_nonzero(g < 0))
    return ShadowResult(
        method="raycast_oracle" if brute_force else "raycast",
        visibility=vis_np,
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
