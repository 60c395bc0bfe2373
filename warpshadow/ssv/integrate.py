"""Per receiver: silhouette edges, relative depth complexity over the light samples, one
reference ray, and the fallback to shadow rays when any of it is not to be trusted.

For receiver ``p`` and samples ``s_0 .. s_{M-1}``, moving the segment's far end from ``s_0`` to
``s_j`` along the chord sweeps the triangle ``(p, s_0, s_j)``; ``D`` changes by
``sign(n_e . (s_j - p)) * J_e`` for every candidate edge ``e`` with ``J_e(p) != 0`` that crosses
that triangle, so ``rel_j = D(s_j) - D(s_0)`` needs no ray (path (B) of research/ssv.md). The
direct triangles (those meeting the light) are tested against every sample by the shared
predicate instead. Then ``r*``, a sample of least ``rel`` that no direct triangle blocks, gets
one shadow ray: if it is clear, exactly the samples of least ``rel`` (and no direct hit) are
visible; if not, none is (``D >= 0`` everywhere).

Every orientation test is made in float64 and normalized; a value within ``delta`` of 0 where it
decides a crossing, an edge through ``p``, an adjacent corner on ``p``'s plane through the edge,
more than ``MAX_SIL`` silhouette edges, or no usable ``r*``: the receiver casts all ``M`` shadow
rays with the shared predicate instead, and is counted. So the result is the predicate's,
receiver by receiver.
"""

from __future__ import annotations

import warp as wp

from ..geom import seg_tri_blocked_point, to_f64
from ..bvh import BvhNodes
from ..raycast import _make_tracers

wp.set_module_options({"enable_backward": False})

__all__ = ["MAX_SIL", "SsvInputs", "ssv_kernel"]

#: Most silhouette edges one receiver keeps before it falls back to shadow rays.
MAX_SIL = 128
_Sil = wp.types.vector(length=MAX_SIL, dtype=wp.int32)
_Plane = wp.types.vector(length=MAX_SIL, dtype=wp.float64)
#: Most samples the bucketed integration keeps one count each for, in a scratch row per receiver
#: (more: two passes over the samples, no buckets).
MAX_M = 1024
#: Consecutive samples a bucket holds (correlated multi-jittered samples: a strip of strata).
BUCKET = 16
_, _trace = _make_tracers(False, False, False)

FALLBACK_DEGENERATE, FALLBACK_OVERFLOW, FALLBACK_TIE, FALLBACK_REFERENCE = 1, 2, 3, 4


@wp.struct
class SsvInputs:
    """Edges, candidates, direct triangles and the light's bounding polygon."""

    a: wp.array[wp.vec3]
    b: wp.array[wp.vec3]
    tri_start: wp.array[wp.int32]
    third: wp.array[wp.vec3]
    cand: wp.array[wp.int32]
    ranges: wp.array2d[wp.vec2i]  # per receiver, [begin, end) into cand, a few slots
    direct: wp.array[wp.vec3]  # three sorted corners per direct triangle
    poly: wp.array[wp.vec3]
    poly_count: int
    bucket_lo: wp.array[wp.vec3d]  # box of samples [BUCKET k, BUCKET (k + 1))
    bucket_hi: wp.array[wp.vec3d]
    light_centre: wp.vec3d
    light_normal: wp.vec3d
    margin: wp.float64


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
def _outside_pyramid(p: wp.vec3d, a: wp.vec3d, b: wp.vec3d, poly: wp.array[wp.vec3], count: int,
                     centre: wp.vec3d, normal: wp.vec3d, g: wp.float64) -> bool:
    """Conservatively, whether segment ``a b`` misses every segment from ``p`` to the light's
    bounding polygon (``count`` corners counter-clockwise about ``normal``, grown by ``g``).
    Receivers near the light's plane cull nothing. (Arrays, not the struct: Warp passes a
    struct to a function by value.)"""
    if count == 0:
        return False
    side = wp.dot(normal, p - centre)
    if wp.abs(side) <= g:
        return False
    s = wp.sign(side)
    nl = normal * s
    if wp.dot(nl, a - centre) < -g and wp.dot(nl, b - centre) < -g:
        return True
    for k in range(count):
        n = wp.cross(to_f64(poly[k]) - p, to_f64(poly[(k + 1) % count]) - p) * (-s)
        m = g * wp.length(n)
        if wp.dot(n, a - p) < -m and wp.dot(n, b - p) < -m:
            return True
    return False


@wp.func
def _opposite(x: wp.float64, y: wp.float64, delta: wp.float64) -> int:
    """Whether ``x`` and ``y`` have opposite signs: 0 no, 1 yes, 2 one of them too near 0."""
    if wp.min(wp.abs(x), wp.abs(y)) <= delta:
        return 2
    if (x > wp.float64(0.0)) == (y > wp.float64(0.0)):
        return 0
    return 1


@wp.func
def _flat_cross(er: wp.float64, es: wp.float64, ea: wp.float64, eb: wp.float64, j: int, delta: wp.float64) -> wp.vec2i:
    """One silhouette against one sample of a planar light, from the normalized plane values at
    the path's start ``er`` and the sample ``es`` (the edge's plane) and ``ea, eb`` (the planes
    through the start and each end): ``(change of D, 1 if too close to tell)``."""
    c1 = _opposite(er, es, delta)
    c2 = _opposite(ea, eb, delta)
    if c1 == 0 or c2 == 0:
        return wp.vec2i(0, 0)
    if c1 == 2 or c2 == 2:
        return wp.vec2i(0, 1)
    if es > wp.float64(0.0):
        return wp.vec2i(j, 0)
    return wp.vec2i(-j, 0)


@wp.func
def _direct_hits(p: wp.vec3, s: wp.vec3, direct: wp.array[wp.vec3]) -> int:
    hits = int(0)
    for t in range(direct.shape[0] // 3):
        if seg_tri_blocked_point(p, s, direct[3 * t], direct[3 * t + 1], direct[3 * t + 2]):
            hits += 1
    return hits


@wp.func
def _rel(p: wp.vec3d, r: wp.vec3d, s: wp.vec3d, sil: _Sil, jv: _Sil, ns: int, inp: SsvInputs, delta: wp.float64) -> wp.vec2i:
    """``(rel, ok)``: the change of D from ``r`` to ``s`` over the kept silhouettes."""
    rel = int(0)
    if r[0] == s[0] and r[1] == s[1] and r[2] == s[2]:
        return wp.vec2i(0, 1)
    for k in range(ns):
        e = sil[k]
        a = to_f64(inp.a[e])
        b = to_f64(inp.b[e])
        code = _crosses(p, r, s, a, b, delta)
        if code == 2:
            return wp.vec2i(0, 0)
        if code == 1:
            f = wp.dot(wp.cross(a - p, b - p), s - p)
            if f > wp.float64(0.0):
                rel += jv[k]
            else:
                rel -= jv[k]
    return wp.vec2i(rel, 1)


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
    code = int(0)
    for slot in range(inp.ranges.shape[1]):
        rg = inp.ranges[i, slot]
        for k in range(rg[0], rg[1]):
            e = inp.cand[k]
            ncand += 1
            a = to_f64(inp.a[e])
            b = to_f64(inp.b[e])
            if _outside_pyramid(p, a, b, inp.poly, inp.poly_count, inp.light_centre, inp.light_normal, inp.margin):
                continue
            ne = wp.cross(a - p, b - p)
            lne = wp.length(ne)
            if lne <= wp.float64(1.0e-12) * wp.length(a - p) * wp.length(b - p):
                code = FALLBACK_DEGENERATE
                continue
            j = int(0)
            for t in range(inp.tri_start[e], inp.tri_start[e + 1]):
                c = to_f64(inp.third[t])
                v = wp.dot(ne, c - p)
                if wp.abs(v) <= delta * lne * wp.length(c - p):
                    code = FALLBACK_DEGENERATE
                if v > wp.float64(0.0):
                    j += 1
                elif v < wp.float64(0.0):
                    j -= 1
            if j == 0:
                continue
            if ns == MAX_SIL:
                code = FALLBACK_OVERFLOW
                continue
            sil[ns] = e
            jv[ns] = j
            ns += 1
    nref = int(0)
    if code == 0 and ns == 0 and inp.direct.shape[0] == 0:
        # no silhouette from here: D is the same at every sample, one ray decides them all
        met, total = _trace(p32, samples[0], bvh, verts, normals, depth)
        nref = 1
        if met:
            for w in range(bits.shape[1]):
                left = m - 32 * w
                if left >= 32:
                    bits[i, w] = ~wp.uint32(0)
                else:
                    bits[i, w] = (wp.uint32(1) << wp.uint32(left)) - wp.uint32(1)
        stats[i, 0] = ncand
        stats[i, 1] = ns
        stats[i, 2] = code
        stats[i, 3] = nref
        return
    r = to_f64(samples[0])
    # planar light: each silhouette becomes three planes through p (its own, and those through the
    # path's start r and each end of the edge cut to the slab between p and the light's plane); a
    # sample's crossing is then three dot products (see the module docstring)
    flat = False
    side = wp.float64(0.0)
    if inp.poly_count > 0:
        side = wp.dot(inp.light_normal, p - inp.light_centre)
        flat = wp.abs(side) > inp.margin
    ne_x = _Plane()
    ne_y = _Plane()
    ne_z = _Plane()
    na_x = _Plane()
    na_y = _Plane()
    na_z = _Plane()
    nb_x = _Plane()
    nb_y = _Plane()
    nb_z = _Plane()
    er = _Plane()
    if flat and code == 0:
        nl = inp.light_normal * wp.sign(side)  # towards p
        hp = wp.abs(side)
        for k in range(ns):
            e = sil[k]
            a = to_f64(inp.a[e])
            b = to_f64(inp.b[e])
            ha = wp.dot(nl, a - inp.light_centre)
            hb = wp.dot(nl, b - inp.light_centre)
            # keep the part with 0 <= h <= hp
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
            n_e = wp.normalize(wp.cross(a - p, b - p))
            ne_x[k] = n_e[0]
            ne_y[k] = n_e[1]
            ne_z[k] = n_e[2]
            if t0 >= t1:
                er[k] = wp.float64(0.0)  # nothing of it between p and the light: never crossed
                continue
            ac = a + t0 * (b - a)
            bc = a + t1 * (b - a)
            n_a = wp.cross(r - p, ac - p)
            n_b = wp.cross(r - p, bc - p)
            la = wp.length(n_a)
            lb = wp.length(n_b)
            if la == wp.float64(0.0) or lb == wp.float64(0.0):
                code = FALLBACK_TIE
                break
            n_a = n_a / la
            n_b = n_b / lb
            na_x[k] = n_a[0]
            na_y[k] = n_a[1]
            na_z[k] = n_a[2]
            nb_x[k] = n_b[0]
            nb_y[k] = n_b[1]
            nb_z[k] = n_b[2]
            er[k] = wp.dot(n_e, r - p) / wp.length(r - p)
            if wp.abs(er[k]) <= delta:
                code = FALLBACK_TIE
                break
    best = int(2147483647)
    free_best = int(2147483647)
    ref = int(-1)
    met = bool(False)
    if flat and code == 0 and m <= MAX_M:
        # bucketed: edge by edge, a bucket of samples whose box lies clearly on one side of the
        # edge's plane (r's side) or of the plane through r and the edge is skipped whole
        row = i - scratch_base
        for js in range(m):
            scratch[row, js] = 0
        for k in range(ns):
            if er[k] == wp.float64(0.0):
                continue
            n_e = wp.vec3d(ne_x[k], ne_y[k], ne_z[k])
            n_a = wp.vec3d(na_x[k], na_y[k], na_z[k])
            n_b = wp.vec3d(nb_x[k], nb_y[k], nb_z[k])
            for bk in range(inp.bucket_lo.shape[0]):
                lo = inp.bucket_lo[bk]
                hi = inp.bucket_hi[bk]
                cen = wp.float64(0.5) * (lo + hi) - p
                ext = wp.float64(0.5) * (hi - lo)
                far = wp.length(cen) + wp.length(ext)
                ec = wp.dot(n_e, cen)
                eh = wp.abs(n_e[0]) * ext[0] + wp.abs(n_e[1]) * ext[1] + wp.abs(n_e[2]) * ext[2]
                if er[k] > wp.float64(0.0) and ec - eh > delta * far:
                    continue
                if er[k] < wp.float64(0.0) and ec + eh < -delta * far:
                    continue
                va = wp.dot(n_a, cen)
                wa = wp.abs(n_a[0]) * ext[0] + wp.abs(n_a[1]) * ext[1] + wp.abs(n_a[2]) * ext[2]
                vb = wp.dot(n_b, cen)
                wb = wp.abs(n_b[0]) * ext[0] + wp.abs(n_b[1]) * ext[1] + wp.abs(n_b[2]) * ext[2]
                if va - wa > delta * far and vb - wb > delta * far:
                    continue
                if va + wa < -delta * far and vb + wb < -delta * far:
                    continue
                for js in range(bk * BUCKET, wp.min(m, (bk + 1) * BUCKET)):
                    d = to_f64(samples[js]) - p
                    inv = wp.float64(1.0) / wp.length(d)
                    step = _flat_cross(er[k], wp.dot(n_e, d) * inv, wp.dot(n_a, d) * inv, wp.dot(n_b, d) * inv,
                                       jv[k], delta)
                    if step[1] != 0:
                        code = FALLBACK_TIE
                        break
                    scratch[row, js] = scratch[row, js] + step[0]
                if code != 0:
                    break
            if code != 0:
                break
        if code == 0:
            for js in range(m):
                best = wp.min(best, scratch[row, js])
                if scratch[row, js] < free_best and _direct_hits(p32, samples[js], inp.direct) == 0:
                    free_best = scratch[row, js]
                    ref = js
            if ref < 0 or free_best != best:
                code = FALLBACK_REFERENCE
        if code == 0:
            met, total = _trace(p32, samples[ref], bvh, verts, normals, depth)
            nref = 1
            for js in range(m):
                hits = _direct_hits(p32, samples[js], inp.direct)
                if keep_depth != 0:
                    depth_out[i, js] = scratch[row, js] + hits
                if met or scratch[row, js] > best or hits > 0:
                    bits[i, js // 32] = bits[i, js // 32] | (wp.uint32(1) << wp.uint32(js % 32))
    for ps in range(2):
        if code != 0 or (flat and m <= MAX_M):
            break
        if ps == 1:
            # the reference must be a least-rel sample that no direct triangle blocks
            if ref < 0 or free_best != best:
                code = FALLBACK_REFERENCE
                break
            met, total = _trace(p32, samples[ref], bvh, verts, normals, depth)
            nref = 1
        for js in range(m):
            s = to_f64(samples[js])
            rel = int(0)
            if flat:
                d = s - p
                inv = wp.float64(1.0) / wp.length(d)
                for k in range(ns):
                    if er[k] == wp.float64(0.0):
                        continue
                    step = _flat_cross(er[k], (ne_x[k] * d[0] + ne_y[k] * d[1] + ne_z[k] * d[2]) * inv,
                                       (na_x[k] * d[0] + na_y[k] * d[1] + na_z[k] * d[2]) * inv,
                                       (nb_x[k] * d[0] + nb_y[k] * d[1] + nb_z[k] * d[2]) * inv, jv[k], delta)
                    if step[1] != 0:
                        code = FALLBACK_TIE
                        break
                    rel += step[0]
            else:
                rs = _rel(p, r, s, sil, jv, ns, inp, delta)
                rel = rs[0]
                if rs[1] == 0:
                    code = FALLBACK_TIE
            if code != 0:
                break
            hits = _direct_hits(p32, samples[js], inp.direct)
            if ps == 0:
                best = wp.min(best, rel)
                if rel < free_best and hits == 0:
                    free_best = rel
                    ref = js
            else:
                if keep_depth != 0:
                    depth_out[i, js] = rel + hits
                if met or rel > best or hits > 0:
                    bits[i, js // 32] = bits[i, js // 32] | (wp.uint32(1) << wp.uint32(js % 32))
    if code != 0:
        nref = 0
        for w in range(bits.shape[1]):
            bits[i, w] = wp.uint32(0)
        for js in range(m):
            met, total = _trace(p32, samples[js], bvh, verts, normals, depth)
            if met:
                bits[i, js // 32] = bits[i, js // 32] | (wp.uint32(1) << wp.uint32(js % 32))
    stats[i, 0] = ncand
    stats[i, 1] = ns
    stats[i, 2] = code
    stats[i, 3] = nref
