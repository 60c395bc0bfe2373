"""Per receiver: silhouette edges, relative depth complexity over the light samples, one
reference ray, and the fallback to shadow rays when any of it is not to be trusted.

For receiver ``p`` and samples ``s_0 .. s_{M-1}``, moving the segment's far end from ``s_0`` to
``s_j`` along the chord sweeps the triangle ``(p, s_0, s_j)``; ``D`` changes by
``sign(n_e . (s_j - p)) * J_e`` for every candidate edge ``e`` with ``J_e(p) != 0`` that crosses
that triangle, so ``rel_j = D(s_j) - D(s_0)`` needs no ray (path (B) of research/ssv.md). The
direct triangles (those meeting the light) are tested against every sample by the shared
predicate instead.

Whole triangles (planar lights, the BSP). An *isolated* triangle (``EdgeTable.unit``: none of its
edges shared, a soup's) that lies strictly between ``p`` and the light's plane, ``p`` clearly off
its plane, is taken whole instead of edge by edge: a sample is behind it exactly inside the cone
of the three planes through ``p`` and its edges, and such a sample is blocked whatever else it
sees, so it is *flagged*, not counted (its edges are left out of ``rel``: the BSP keeps a
triangle's three edges together, so a receiver finds all or none). Whole triangles go first;
edges skip flagged samples and runs; every sample flagged: no edge and no ray.

Reference. ``r*``, a sample of least ``rel`` among the *free* ones (no flag, no direct hit; the
others are blocked), gets one shadow ray: if it is clear, ``D(r*) = 0`` and exactly the free
samples of its ``rel`` are visible; if not, every free sample is at least as deep (``D >= 0``)
and none is. No free sample: all blocked.

Weights. A triangle's sign in ``J`` is the side of its own plane ``p`` lies on. Taken from the
plane of the triangle (float32 corners: the cross product of their float64 differences is exact
to a rounding, however thin the triangle), it is decided wherever ``p`` is more than
``1e-9 (|p| + 1)`` off the plane. Within that band (a receiver on a caster's plane, seen edge on)
the triangle is *demoted* for that receiver: left out of its edges' ``J`` and tested against every
sample by the shared predicate, like a direct triangle. Edges whose ``J`` the BSP found fixed over
the receiver's node come with it and are not weighed again.

Candidates by node (the BSP, ``SsvConfig.node_tests``). Before the receivers' kernel,
:func:`node_candidates_kernel` takes a leaf's candidates for up to eight of its receivers at once
(a receiver a lane of a float64 vector, :func:`.simd.node_candidates`): each edge is loaded once
for the group and tested for every lane without a branch, by the same values as the loop below
(the light's plane, the pyramid, the isolated triangle's rule, ``J``, the band of demotion and
the test of an edge through ``p``); the masks are kept with the BSP.
Each receiver's loop then visits, by their bits, only the candidates kept (a silhouette, a
triangle to demote, a whole triangle) and counts the others from the masks, so its decisions and
counts are those of the loop over every candidate. Blobs, soup and slivers 128 x 128, one thread,
warm, alternated 5 times in one locked run: M = 64 1.27-1.30x, M = 256 1.10-1.17x; bunny
1.07-1.10x. The node's tests also leave each receiver a byte a candidate, its ``J`` (``jrow``;
-128 where a triangle is to be demoted or ``J`` is fixed over the node), so the loop reads the
weight instead of loading the edge's triangles' planes and the edge's ends: blobs 128 x 128, warm,
alternated 5-7 times with the previous commit in one locked run, 1.07-1.10x at M = 64 (1 and 2
threads), 1.04-1.09x at 256; soup, bunny and slivers 0.97-1.07x.

Where no triangle is direct, each sample's ``rel`` (its counter plus its runs') with the least
and most of them, and then the bits, go 16 samples at a time (:func:`.simd.rel_row`,
:func:`.simd.bits_row`: integers, so the same values; blobs / soup 128 x 128, one thread, warm,
alternated 5 times in one locked run: M = 256 1.14x / 1.11x, M = 64 1.01x / 1.11x).

Samples (planar lights). A silhouette's region (the samples whose chord from ``r`` crosses it) is
the convex cone of three unit planes through ``p``: across its own plane from ``r``, and on the
edge's side of the planes through ``r`` and each end of the edge cut to the slab between ``p`` and
the light's plane (the wedge opposite, on ``r``'s side, cannot be crossed). A whole triangle's
region is a cone of three planes too. The samples are Morton-ordered, so runs of ``4``, ``16``
and ``64`` are compact on the light: a region tests the box of a run first, skips it where the
box lies clearly outside one plane, updates the run's counter (or flag) where it lies clearly
inside all three, and only where a plane passes through the box goes down a level, testing there
only the planes the box straddled (to the single samples last); where M <= 64 an edge's region,
and where M <= 256 a whole triangle's, skips the levels of 16 and 4 and tests its samples straight,
16 at a time, with the same decisions; above M = 64 an edge's region in a row without flags skips
the level of 64 instead (every run of 16 against all three planes, :func:`.simd.edge_walk16`: the
same sums a sample) (:func:`.regions.make_over_samples`). Every test is against a margin of
``delta * far`` (``far`` bounds ``|s - p|``), so a box decides only what each of its samples
would decide alike.

Any value within its margin where it decides a crossing, an edge through ``p``, more than
``MAX_SIL`` silhouettes (edges and whole triangles) or ``MAX_DEMOTED`` demoted triangles, or a
clear reference ray with a free sample shallower than it elsewhere (rounding gone wrong): the
receiver casts all ``M`` shadow rays with the shared predicate instead, and is counted. So the
result is the predicate's, receiver by receiver.
"""

from __future__ import annotations

import warp as wp

from ..geom import seg_tri_blocked_point, to_f64
from ..bvh import BvhNodes
from ..raycast import _make_tracers
from .regions import all_flags_set, edge_over_samples, flag_set, unit_cone, unit_here, unit_over_samples
from .simd import LANE_FIELDS, LANES, bits_row, lowest_bit, node_candidates, popcount, rel_row, zero_row

wp.set_module_options({"enable_backward": False})

__all__ = ["MAX_DEMOTED", "MAX_POLY", "MAX_SIL", "RUNS", "SsvInputs", "node_candidates_kernel", "ssv_kernel"]

#: Most silhouette edges one receiver keeps before it falls back to shadow rays.
MAX_SIL = 512
_Sil = wp.types.vector(length=MAX_SIL, dtype=wp.int32)
#: Most triangles one receiver demotes to direct tests before it falls back.
MAX_DEMOTED = 8
_Demoted = wp.types.vector(length=MAX_DEMOTED, dtype=wp.int32)
#: Most corners of the light's bounding polygon (a disk's is 16).
MAX_POLY = 16
_PolyV = wp.types.vector(length=MAX_POLY, dtype=wp.float64)
#: Sample runs of the hierarchy, coarse to fine: consecutive Morton-ordered samples per box.
RUNS = (64, 16, 4)
_, _trace = _make_tracers(False, False, False)

FALLBACK_DEGENERATE, FALLBACK_OVERFLOW, FALLBACK_TIE, FALLBACK_REFERENCE = 1, 2, 3, 4
#: Not a fallback: the receiver has so many silhouettes that its M rays cost less (``SsvInputs.ray_sil``).
RAYS_BY_COST = 5


@wp.struct
class SsvInputs:
    """Edges, candidates, direct triangles, the light's bounding polygon and the sample boxes."""

    a: wp.array[wp.vec3]
    b: wp.array[wp.vec3]
    tri_start: wp.array[wp.int32]
    sil_plane: wp.array[wp.vec4d]  # per adjacent triangle, its unit plane (see EdgeTable)
    tri_caster: wp.array[wp.int32]  # per adjacent triangle, its row in the caster table
    cand: wp.array[wp.int32]
    cand_j: wp.array[wp.int32]  # per candidate, J where fixed over its node, else 0
    ranges: wp.array2d[wp.vec2i]  # per receiver, [begin, end) into cand, a few slots
    direct: wp.array[wp.vec3]  # three sorted corners per direct triangle
    poly: wp.array[wp.vec3]
    poly_count: int
    sxyz: wp.array[wp.float64]  # the samples as float64, all x, then all y, then all z (simd.run16's loads)
    box_c: wp.array[wp.vec3d]  # sample boxes' centres and half extents: runs of 64, 16, 4 (offsets below)
    box_h: wp.array[wp.vec3d]
    bxyz: wp.array[wp.float64]  # the boxes' centres and half extents as float64 columns, 16 padding (simd.edge_walk)
    hxyz: wp.array[wp.float64]
    off16: int
    off4: int
    start: int  # the path's start r: the sample nearest the light's centre (its rays to the edges are short)
    light_centre: wp.vec3d
    light_normal: wp.vec3d
    light_radius: wp.float64
    margin: wp.float64
    ray_sil: int  # a receiver with more silhouettes than this casts its rays instead
    unit: wp.array[wp.int32]  # per edge, its isolated triangle's row in unit_tri or -1 (EdgeTable.unit)
    unit_lead: wp.array[wp.int32]  # per edge, 1 where it is its isolated triangle's edge of least id
    unit_tri: wp.array[wp.vec3]  # three corners per isolated triangle
    use_units: int  # 0 where a receiver's list may hold some of a triangle's edges only (the hemicube)
    use_masks: int  # 1 where node_candidates_kernel has decided the candidate loop (one slot a receiver)
    moff: wp.array[wp.int32]  # per receiver, where its four mask rows start in masks (keep, pyramid, whole, degenerate)
    masks: wp.array[wp.uint32]
    jrow: wp.array[wp.int8]  # per receiver from 8 * moff, a byte a candidate: J where the node's tests weighed it, else -128


@wp.func
def _orient(a: wp.vec3d, b: wp.vec3d, u: wp.vec3d, v: wp.vec3d) -> wp.float64:
    """``(b - a) x (u - a) . (v - a)`` over the product of the three lengths."""
    ba = b - a
    ua = u - a
    va = v - a
    den = wp.length(ba) * wp.length(ua) * wp.length(va)
    if den == wp.float64(0.0):
        return wp.float64(0.0)
    return wp.dot(wp.cross(ba, ua), va) / den


@wp.func
def _crosses(p: wp.vec3d, r: wp.vec3d, s: wp.vec3d, a: wp.vec3d, b: wp.vec3d, delta: wp.float64) -> int:
    """Whether segment ``a b`` crosses triangle ``(p, r, s)``: 0 no, 1 yes, 2 too close to tell."""
    ca = _orient(p, r, s, a)
    cb = _orient(p, r, s, b)
    plane = int(2)
    if ca * cb < wp.float64(0.0) and wp.min(wp.abs(ca), wp.abs(cb)) > delta:
        plane = 1
    elif ca * cb > wp.float64(0.0) and wp.min(wp.abs(ca), wp.abs(cb)) > delta:
        return 0
    q1 = _orient(a, b, p, r)
    q2 = _orient(a, b, r, s)
    q3 = _orient(a, b, s, p)
    hi = wp.max(q1, wp.max(q2, q3))
    lo = wp.min(q1, wp.min(q2, q3))
    if hi > delta and lo < -delta:
        return 0
    if lo > delta or hi < -delta:
        if plane == 1:
            return 1
    return 2


@wp.func
def _hits(p: wp.vec3, s: wp.vec3, direct: wp.array[wp.vec3], demoted: _Demoted, nd: int,
          verts: wp.array[wp.vec3]) -> int:
    """Direct and demoted triangles the segment from ``p`` to ``s`` meets (the shared predicate)."""
    hits = int(0)
    for t in range(direct.shape[0] // 3):
        if seg_tri_blocked_point(p, s, direct[3 * t], direct[3 * t + 1], direct[3 * t + 2]):
            hits += 1
    for k in range(nd):
        c = demoted[k]
        if seg_tri_blocked_point(p, s, verts[3 * c], verts[3 * c + 1], verts[3 * c + 2]):
            hits += 1
    return hits


@wp.func
def _cone_outside_pyramid(v0: wp.vec3d, v1: wp.vec3d, v2: wp.vec3d, p: wp.vec3d, px: _PolyV, py: _PolyV,
                          pz: _PolyV, pm: _PolyV, count: int) -> bool:
    """Whether all three corners lie outside one side of ``p``'s pyramid (with its margin)."""
    for q in range(count):
        n = wp.vec3d(px[q], py[q], pz[q])
        if wp.dot(n, v0 - p) < -pm[q] and wp.dot(n, v1 - p) < -pm[q] and wp.dot(n, v2 - p) < -pm[q]:
            return True
    return False


@wp.func
def _clip_planes(p: wp.vec3d, r: wp.vec3d, a: wp.vec3d, b: wp.vec3d, nl: wp.vec3d, centre: wp.vec3d,
                 hp: wp.float64) -> wp.mat33d:
    """Rows: the unit planes through ``p`` and the edge, through ``p, r`` and each end of the edge
    cut to the slab between the light's plane and ``p`` (height ``hp`` along ``nl``); a zero
    matrix where nothing of the edge lies in the slab, a zero last row where ``r`` is in line."""
    ha = wp.dot(nl, a - centre)
    hb = wp.dot(nl, b - centre)
    t0 = wp.float64(0.0)
    t1 = wp.float64(1.0)
    dh = hb - ha
    if dh != wp.float64(0.0):
        ta = (wp.float64(0.0) - ha) / dh
        tb = (hp - ha) / dh
        t0 = wp.max(t0, wp.min(ta, tb))
        t1 = wp.min(t1, wp.max(ta, tb))
    elif ha < wp.float64(0.0) or ha > hp:
        t1 = wp.float64(-1.0)
    if t0 >= t1:
        return wp.mat33d()
    n_e = wp.normalize(wp.cross(a - p, b - p))
    n_a = wp.cross(r - p, a + t0 * (b - a) - p)
    n_b = wp.cross(r - p, a + t1 * (b - a) - p)
    la = wp.length(n_a)
    lb = wp.length(n_b)
    if la == wp.float64(0.0) or lb == wp.float64(0.0):
        return wp.matrix_from_rows(n_e, n_e, wp.vec3d())
    return wp.matrix_from_rows(n_e, n_a / la, n_b / lb)


@wp.func
def receiver_side(p: wp.vec3d, inp: SsvInputs):
    """Receiver ``p``'s view of a planar light: whether it is clearly off the light's plane
    (``flat``), its height ``side`` over it and the light's normal turned towards ``p``."""
    flat = bool(False)
    side = wp.float64(0.0)
    nl = inp.light_normal
    if inp.poly_count > 0:
        side = wp.dot(inp.light_normal, p - inp.light_centre)
        flat = wp.abs(side) > inp.margin
    if flat:
        nl = inp.light_normal * wp.sign(side)  # towards p
    return flat, side, nl


@wp.func
def receiver_pyramid(p: wp.vec3d, side: wp.float64, inp: SsvInputs):
    """The sides of ``p``'s pyramid over the light's bounding polygon (``p`` flat, at height
    ``side``): their normals ``px, py, pz`` and margins ``pm``."""
    px = _PolyV()
    py = _PolyV()
    pz = _PolyV()
    pm = _PolyV()
    for q in range(inp.poly_count):
        n = wp.cross(to_f64(inp.poly[q]) - p, to_f64(inp.poly[(q + 1) % inp.poly_count]) - p) * (-wp.sign(side))
        px[q] = n[0]
        py[q] = n[1]
        pz[q] = n[2]
        pm[q] = inp.margin * wp.length(n)
    return px, py, pz, pm


@wp.func
def plane_tol(p: wp.vec3d) -> wp.float64:
    """The band about a caster's plane within which ``p`` is taken to lie on it."""
    return wp.float64(1.0e-9) * (wp.max(wp.max(wp.abs(p[0]), wp.abs(p[1])), wp.abs(p[2])) + wp.float64(1.0))


@wp.kernel
def node_candidates_kernel(base: int, positions: wp.array[wp.vec3], inp: SsvInputs, members: wp.array2d[wp.int32],
                           lanes: wp.array2d[wp.float64]):
    """One group of a BSP leaf's receivers (``members`` row, up to ``LANES``): each receiver's
    view of the light into its lanes, then the leaf's candidates against all of them at once
    (:func:`.simd.node_candidates`), into ``inp.masks``."""
    gi = base + wp.tid()
    rg = inp.ranges[members[gi, 0], 0]  # the same leaf for every lane
    k0 = rg[0]
    k1 = rg[1]
    if k1 <= k0:
        return
    for l in range(wp.static(LANES)):
        r = members[gi, l]
        if r >= 0:
            p = to_f64(positions[r])
            flat, side, nl = receiver_side(p, inp)
            px = _PolyV()
            py = _PolyV()
            pz = _PolyV()
            pm = _PolyV()
            if flat:
                px, py, pz, pm = receiver_pyramid(p, side, inp)
            lanes[gi, l] = p[0]
            lanes[gi, 8 + l] = p[1]
            lanes[gi, 16 + l] = p[2]
            lanes[gi, 24 + l] = nl[0]
            lanes[gi, 32 + l] = nl[1]
            lanes[gi, 40 + l] = nl[2]
            lanes[gi, 48 + l] = wp.abs(side)
            lanes[gi, 56 + l] = plane_tol(p)
            lanes[gi, 64 + l] = wp.where(flat, wp.float64(1.0), wp.float64(0.0))
            lanes[gi, 72 + l] = wp.float64(1.0)
            for q in range(inp.poly_count):
                f = 8 * (wp.static(LANE_FIELDS) + 4 * q) + l
                lanes[gi, f] = px[q]
                lanes[gi, f + 8] = py[q]
                lanes[gi, f + 16] = pz[q]
                lanes[gi, f + 24] = pm[q]
        else:
            lanes[gi, 72 + l] = wp.float64(0.0)
    node_candidates(gi, k0, k1, lanes, inp.poly_count, inp.cand, inp.cand_j, inp.a, inp.b, inp.tri_start,
                        inp.sil_plane, inp.unit, inp.unit_lead, inp.unit_tri, inp.use_units, inp.light_centre,
                        inp.margin, members, inp.moff, inp.masks, inp.jrow)


@wp.func
def _all_bits(bits: wp.array2d[wp.uint32], i: int, m: int):
    """Receiver ``i``'s ``m`` bits all set."""
    for w in range(bits.shape[1]):
        left = m - 32 * w
        if left >= 32:
            bits[i, w] = ~wp.uint32(0)
        else:
            bits[i, w] = (wp.uint32(1) << wp.uint32(left)) - wp.uint32(1)


@wp.func
def _hit_bit(bits: wp.array2d[wp.uint32], i: int, js: int):
    bits[i, js // 32] = bits[i, js // 32] | (wp.uint32(1) << wp.uint32(js % 32))


@wp.kernel
def ssv_kernel(
    base: int,
    offset: int,
    positions: wp.array[wp.vec3],
    samples: wp.array[wp.vec3],
    inp: SsvInputs,
    bvh: BvhNodes,
    verts: wp.array[wp.vec3],
    normals: wp.array[wp.vec3],
    depth: wp.array[wp.int64],
    delta: wp.float64,
    keep_depth: int,
    scratch_base: int,
    scratch: wp.array2d[wp.int32],
    bits: wp.array2d[wp.uint32],
    stats: wp.array2d[wp.int32],
    depth_out: wp.array2d[wp.int32],
):
    i = offset + base + wp.tid()
    p32 = positions[i]
    p = to_f64(p32)
    m = samples.shape[0]
    sil = _Sil()
    jv = _Sil()
    ns = int(0)
    ncand = int(0)
    npyr = int(0)  # candidates inside the pyramid to the light
    nbox = int(0)
    nsam = int(0)
    nunit = int(0)
    code = int(0)
    demoted = _Demoted()
    nd = int(0)
    # the pyramid from p over the light's bounding polygon: its planes once per receiver
    flat, side, nl = receiver_side(p, inp)
    masked = inp.use_masks != 0
    px = _PolyV()
    py = _PolyV()
    pz = _PolyV()
    pm = _PolyV()
    if flat and not masked:  # masked: the node's tests had them
        px, py, pz, pm = receiver_pyramid(p, side, inp)
    g = inp.margin
    tol = plane_tol(p)
    for slot in range(inp.ranges.shape[1]):
        if code != 0:
            break
        rg = inp.ranges[i, slot]
        # masked: only the candidates node_candidates_kernel kept, by their bits; else every one
        nw = (rg[1] - rg[0] + 31) // 32
        mo = int(0)
        if masked:
            mo = inp.moff[i]
        w = int(-1)
        word = wp.uint32(0)
        k = rg[0] - 1
        klast = rg[1] - 1
        while code == 0:
            if masked:
                while word == wp.uint32(0) and w + 1 < nw:
                    w += 1
                    word = inp.masks[mo + w]
                if word == wp.uint32(0):
                    break
                k = rg[0] + 32 * w + lowest_bit(word)
                word = word & (word - wp.uint32(1))
            else:
                k += 1
                if k >= rg[1]:
                    break
                ncand += 1
            klast = k
            e = inp.cand[k]
            whole = int(-1)  # the isolated triangle's row where it is taken whole
            if masked:
                idx = k - rg[0]
                if (inp.masks[mo + 2 * nw + idx // 32] >> wp.uint32(idx % 32)) & wp.uint32(1) != wp.uint32(0):
                    whole = inp.unit[e]
            elif flat and inp.use_units != 0:
                u = inp.unit[e]
                if u >= 0:
                    v0 = to_f64(inp.unit_tri[3 * u])
                    v1 = to_f64(inp.unit_tri[3 * u + 1])
                    v2 = to_f64(inp.unit_tri[3 * u + 2])
                    if unit_here(p, v0, v1, v2, inp.sil_plane[inp.tri_start[e]], nl, inp.light_centre,
                                  wp.abs(side), g, tol):
                        # taken whole once, at its lead edge; its other edges are then skipped
                        if inp.unit_lead[e] == 0:
                            continue
                        if _cone_outside_pyramid(v0, v1, v2, p, px, py, pz, pm, inp.poly_count):
                            continue
                        whole = u
                        npyr += 1
            if whole >= 0:
                if ns == inp.ray_sil:
                    code = RAYS_BY_COST
                    break
                if ns == MAX_SIL:
                    code = FALLBACK_OVERFLOW
                    break
                sil[ns] = whole
                jv[ns] = 0  # marks a whole triangle (an edge's J is never 0 here)
                ns += 1
                nunit += 1
                continue
            if flat and not masked:
                a = to_f64(inp.a[e])
                b = to_f64(inp.b[e])
                # wholly beyond the light's plane, or outside one side of the pyramid
                if wp.dot(nl, a - inp.light_centre) < -g and wp.dot(nl, b - inp.light_centre) < -g:
                    continue
                out = bool(False)
                for q in range(inp.poly_count):
                    n = wp.vec3d(px[q], py[q], pz[q])
                    if wp.dot(n, a - p) < -pm[q] and wp.dot(n, b - p) < -pm[q]:
                        out = True
                        break
                if out:
                    continue
            if not masked:
                npyr += 1
            j = inp.cand_j[k]
            if j == 0 and masked:
                jb = int(inp.jrow[8 * mo + k - rg[0]])  # the node's tests weighed it (-128: not)
                if jb != -128:
                    j = jb
            if j == 0:
                for t in range(inp.tri_start[e], inp.tri_start[e + 1]):
                    pl = inp.sil_plane[t]
                    v = pl[0] * p[0] + pl[1] * p[1] + pl[2] * p[2] + pl[3]
                    if wp.abs(v) > tol:
                        if v < wp.float64(0.0):
                            j += 1
                        else:
                            j -= 1
                        continue
                    # p on the triangle's plane: test the triangle itself, sample by sample
                    c = inp.tri_caster[t]
                    seen = bool(False)
                    for q in range(nd):
                        if demoted[q] == c:
                            seen = True
                    if not seen:
                        if nd == MAX_DEMOTED:
                            code = FALLBACK_DEGENERATE
                        else:
                            demoted[nd] = c
                            nd += 1
            if j == 0:
                continue
            # only a silhouette is projected, so only a silhouette through p is degenerate (masked:
            # the node's tests had it)
            degenerate = bool(False)
            if masked:
                idx = k - rg[0]
                degenerate = (inp.masks[mo + 3 * nw + idx // 32] >> wp.uint32(idx % 32)) & wp.uint32(1) != wp.uint32(0)
            else:
                a = to_f64(inp.a[e])
                b = to_f64(inp.b[e])
                degenerate = wp.length(wp.cross(a - p, b - p)) <= wp.float64(1.0e-12) * wp.length(a - p) * wp.length(b - p)
            if degenerate:
                code = FALLBACK_DEGENERATE
                break
            if ns == inp.ray_sil:
                code = RAYS_BY_COST  # early stop: M rays cost less than this many silhouettes
                break
            if ns == MAX_SIL:
                code = FALLBACK_OVERFLOW
                break
            sil[ns] = e
            jv[ns] = j
            ns += 1
        if masked:
            # the counts the loop over every candidate has: up to where it stopped
            upto = klast - rg[0] + 1
            if code == 0:
                upto = rg[1] - rg[0]
            ncand += upto
            for q in range((upto + 31) // 32):
                pw = inp.masks[mo + nw + q]
                if 32 * q + 32 > upto:
                    pw = pw & ((wp.uint32(1) << wp.uint32(upto - 32 * q)) - wp.uint32(1))
                npyr += popcount(pw)
    nref = int(0)
    direct = inp.direct.shape[0] // 3 + nd
    if code == 0 and ns == 0 and direct == 0:
        # no silhouette from here: D is the same at every sample, one ray decides them all
        met, total = _trace(p32, samples[0], bvh, verts, normals, depth)
        nref = 1
        if met:
            _all_bits(bits, i, m)
    elif code == 0:
        row = i - scratch_base
        r = to_f64(samples[inp.start])
        tie = delta * (wp.length(inp.light_centre - p) + inp.light_radius)  # delta * a bound of |s - p|
        best = int(2147483647)
        worst = int(-2147483647)  # the largest rel of an unflagged sample (flat lights)
        free_best = int(2147483647)
        ref = int(-1)
        fl = m + inp.box_c.shape[0]  # the row's flags start here (see make_over_samples)
        zero_row(scratch, row, fl * (1 + int(nunit > 0)))  # counters, and flags where a triangle is taken whole
        if flat:
            # whole triangles first: the samples behind one are blocked, whatever else they see
            for k in range(ns):
                if jv[k] == 0:
                    u3 = 3 * sil[k]
                    cone = unit_cone(p, to_f64(inp.unit_tri[u3]), to_f64(inp.unit_tri[u3 + 1]),
                                      to_f64(inp.unit_tri[u3 + 2]))
                    if wp.length(cone[0]) == wp.float64(0.0):
                        code = FALLBACK_DEGENERATE  # an edge of it in line with p
                        break
                    eo = unit_over_samples(p, cone, 1, tie, samples, inp.sxyz, inp.box_c, inp.box_h, inp.bxyz, inp.hxyz, inp.off16, inp.off4,
                                            scratch, row, 1)
                    nbox += eo[1]
                    nsam += eo[2]
                    if eo[0] != 0:
                        code = FALLBACK_TIE
                        break
                    if all_flags_set(scratch, row, fl + m, inp.off16):
                        break  # every sample behind a whole triangle: nothing else matters
            shut = int(nunit > 0 and all_flags_set(scratch, row, fl + m, inp.off16))  # then no edge, no ray
            for k in range(ns):
                if code != 0 or shut != 0:
                    break
                if jv[k] == 0:
                    continue
                e = sil[k]
                cp = _clip_planes(p, r, to_f64(inp.a[e]), to_f64(inp.b[e]), nl, inp.light_centre, wp.abs(side))
                n_e = cp[0]
                if wp.length(n_e) == wp.float64(0.0):
                    continue  # nothing of it between p and the light: never crossed
                er = wp.dot(n_e, r - p)
                if wp.length(cp[2]) == wp.float64(0.0) or wp.abs(er) <= tie:
                    code = FALLBACK_TIE
                    break
                # the region behind the edge from r: across its plane from r, on the edge's side of
                # the planes through r and each end (the wedge opposite lies on r's side)
                sg = wp.sign(er)
                cone = wp.matrix_from_rows(-sg * n_e, sg * cp[1], -sg * cp[2])
                eo = edge_over_samples(p, cone, -int(sg) * jv[k], tie, samples, inp.sxyz, inp.box_c, inp.box_h, inp.bxyz, inp.hxyz, inp.off16,
                                        inp.off4, scratch, row, nunit)
                nbox += eo[1]
                nsam += eo[2]
                if eo[0] != 0:
                    code = FALLBACK_TIE
                    break
            summed = int(0)
            if code == 0 and direct == 0:
                # no direct triangle: the sums 16 samples at a time (the same integers as the loops below)
                got = rel_row(scratch, row, m, inp.off16, inp.off4, int(nunit > 0), fl)
                if got[2] != -2:
                    best = got[0]
                    worst = got[1]
                    ref = got[2]
                    free_best = best
                    summed = 1
            if summed != 0:
                pass
            elif code == 0 and nunit == 0 and direct == 0:
                # every sample free (the common case): rel, its least (the first sample of it is r*), its most
                for q in range((m + 3) // 4):
                    base = scratch[row, m + q // 16] + scratch[row, m + inp.off16 + q // 4] + scratch[row, m + inp.off4 + q]
                    for js in range(4 * q, wp.min(4 * q + 4, m)):
                        rel = scratch[row, js] + base
                        scratch[row, js] = rel
                        worst = wp.max(worst, rel)
                        if rel < best:
                            best = rel
                            ref = js
                free_best = best
            elif code == 0:
                # each sample's rel: its own counter plus its runs' (read once per run of 4)
                for q in range((m + 3) // 4):
                    b64 = m + q // 16
                    b16 = m + inp.off16 + q // 4
                    b4 = m + inp.off4 + q
                    base = scratch[row, b64] + scratch[row, b16] + scratch[row, b4]
                    fbase = int(0)
                    if nunit > 0:
                        fbase = scratch[row, fl + b64] + scratch[row, fl + b16] + scratch[row, fl + b4]
                    for js in range(4 * q, wp.min(4 * q + 4, m)):
                        rel = scratch[row, js] + base
                        scratch[row, js] = rel
                        flag = int(0)
                        if nunit > 0:
                            flag = scratch[row, fl + js] + fbase
                            scratch[row, fl + js] = flag
                        if flag == 0:
                            best = wp.min(best, rel)
                            worst = wp.max(worst, rel)
                            if rel < free_best:
                                if direct == 0 or _hits(p32, samples[js], inp.direct, demoted, nd, verts) == 0:
                                    free_best = rel
                                    ref = js
        else:
            # any light: rel by the crossing of each silhouette with the triangle (p, r, s)
            for js in range(m):
                s = to_f64(samples[js])
                rel = int(0)
                if not (r[0] == s[0] and r[1] == s[1] and r[2] == s[2]):
                    for k in range(ns):
                        a = to_f64(inp.a[sil[k]])
                        b = to_f64(inp.b[sil[k]])
                        cr = _crosses(p, r, s, a, b, delta)
                        if cr == 2:
                            code = FALLBACK_TIE
                            break
                        if cr == 1:
                            if wp.dot(wp.cross(a - p, b - p), s - p) > wp.float64(0.0):
                                rel += jv[k]
                            else:
                                rel -= jv[k]
                if code != 0:
                    break
                scratch[row, js] = rel
                best = wp.min(best, rel)
                if rel < free_best:
                    if direct == 0 or _hits(p32, samples[js], inp.direct, demoted, nd, verts) == 0:
                        free_best = rel
                        ref = js
        # r* = ref: a sample of least rel among those no whole or direct triangle blocks (the
        # others are blocked). Its ray clear: D(r*) = 0, so exactly the free samples of its rel are
        # visible; blocked: D(r*) > 0 and every free sample is at least as deep. None: all blocked.
        met = bool(True)
        if code == 0 and ref >= 0:
            met, total = _trace(p32, samples[ref], bvh, verts, normals, depth)
            nref = 1
            if not met and best < free_best:
                code = FALLBACK_REFERENCE  # a sample shallower than one with D = 0: rounding went wrong
        if code == 0 and keep_depth == 0 and direct == 0 and nunit == 0 and flat and (met or worst <= free_best):
            # every sample alike: all behind the reference's blocker, or (a clear reference, no
            # sample deeper than it) none blocked; the bits row is still zero then
            if met:
                _all_bits(bits, i, m)
        elif code == 0:
            written = int(-1)
            if direct == 0 and keep_depth == 0:
                written = bits_row(scratch, row, m, fl, int(nunit > 0), int(met), free_best, bits, i)
            word = wp.uint32(0)  # a word of bits at a time, written once
            for js in range(m * int(written != 0)):
                hits = int(0)
                if direct > 0:
                    hits = _hits(p32, samples[js], inp.direct, demoted, nd, verts)
                if keep_depth != 0:
                    depth_out[i, js] = scratch[row, js] + hits
                if met or scratch[row, js] > free_best or hits > 0 or flag_set(scratch, row, fl + js, nunit):
                    word = word | (wp.uint32(1) << wp.uint32(js % 32))
                if js % 32 == 31 or js == m - 1:
                    bits[i, js // 32] = word
                    word = wp.uint32(0)
    if code != 0:
        nref = 0
        for w in range(bits.shape[1]):
            bits[i, w] = wp.uint32(0)
        for js in range(m):
            met, total = _trace(p32, samples[js], bvh, verts, normals, depth)
            if met:
                _hit_bit(bits, i, js)
    stats[i, 0] = ncand
    stats[i, 1] = ns - nunit
    stats[i, 2] = code
    stats[i, 3] = nref
    stats[i, 4] = npyr
    stats[i, 5] = nbox
    stats[i, 6] = nsam
    stats[i, 7] = nunit
    stats[i, 8] = nd
