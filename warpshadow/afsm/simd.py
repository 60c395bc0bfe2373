"""AFSM's per-receiver loops in float vectors (clang's vector extensions in native snippets:
Warp's code generator writes scalar code): the rasterization's leaf cull, ``LANES`` receivers at
a time; the receivers' projection; a leaf's bounds.

:func:`leaf_cull` makes, for receivers ``g .. g + n - 1`` (``n <= LANES``) and one caster, the
float32 culls of :func:`receiver_out` (the scalar test it mirrors): outside the caster's
projected box or wholly outside one of its edges (value below ``-margin``) where the caster is
bounded, or in front of its plane (``side * dot(normal, p - o) > margin``) where the light is
clearly off that plane. The same float32 operations in the same order: each edge value as Warp
writes ``e.x * q.x + e.y * q.y + e.z`` (one operation a statement, so nothing is contracted),
the plane's ``dot`` in the expression form Warp's ``dot`` has (one expression, so that the
compiler contracts it, or not, as it does the scalar ``dot``), then ``side *`` it. Receivers
already fully shadowed are not live. The result packs the live receivers not culled as bits
``0 .. n - 1`` and, from bit 16, how many live ones were culled. ``tests/test_afsm.py`` checks it
against :func:`receiver_out` bit for bit, ties placed exactly on values the scalar code computed.
Under CUDA a scalar loop of the same operations.

:func:`edge_class` is the node decision's edge test (:func:`edge_class_scalar`: each edge's least
and greatest value over a node's rectangle against its margin) for the four edges at once, the
same operations again; tested the same way.

:func:`leaf_cull_span` makes :func:`leaf_cull`'s tests for up to ``SPAN`` receivers (a leaf) in
one call, ``WIDE`` (16) receivers a pass, each pass's bits by one mask move (``_wide_cull``);
:func:`leaf_cull_caster` (the rasterizer's) is the same with the caster's box,
edges, normal and vertex read from the caster tables. :func:`project_lanes` is ``forest._project_receiver`` (face, Morton key and
image-plane point) for ``PROJECT_LANES`` receivers in float64 vectors, the same operations in the
same order. :func:`leaf_bounds_lanes` is a leaf's bounds, 8 receivers at a time; where a bound
is zero or NaN (whose bits the scalar loop's order decides) it leaves the leaf to the scalar loop.
Each has a test against the scalar code, bit for bit; under CUDA each leaves its work to the
scalar code (none of these CUDA branches has been compiled here).
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})

__all__ = ["LANES", "PROJECT_LANES", "SPAN", "leaf_cull_caster", "leaf_cull_span", "edge_class", "edge_class_scalar", "leaf_cull", "project_lanes", "receiver_out"]

#: Receivers culled at once (one 256-bit vector of float32). Rasterize, one thread, old and new
#: alternated in one process, 512^2, old (groups of 4 tested scalar, branch-free) / new: 8 lanes
#: tree sun 1.35x, city 1.25x, soup 1.25x, tree lamp 1.26x; 16 lanes tree 1.23x, city 1.16x; 4
#: lanes 1.24x, 1.16x (leaves hold 17-32 receivers: 16 lanes waste most of a second vector).
LANES = 8


@wp.func
def receiver_out(q: wp.vec2, p: wp.vec3, b: wp.vec4, e0: wp.vec4, e1: wp.vec4, e2: wp.vec4, e3: wp.vec4,
                 normal: wp.vec3, o: wp.vec3, side: float, margin: float, bounded: int, sure: int) -> int:
    """1 where the receiver at image-plane point ``q`` and position ``p`` is culled by the caster:
    outside its box ``b`` or an edge (``bounded``), or in front of its plane (``sure``)."""
    out = int(q[0] < b[0]) | int(q[0] > b[1]) | int(q[1] < b[2]) | int(q[1] > b[3])
    out = out | int(e0[0] * q[0] + e0[1] * q[1] + e0[2] < -e0[3]) | int(e1[0] * q[0] + e1[1] * q[1] + e1[2] < -e1[3])
    out = out | int(e2[0] * q[0] + e2[1] * q[1] + e2[2] < -e2[3]) | int(e3[0] * q[0] + e3[1] * q[1] + e3[2] < -e3[3])
    out = out & bounded
    return out | (sure & int(side * wp.dot(normal, p - o) > margin))


def _deinterleave(w: int) -> str:
    """C that loads ``w`` image-plane points (``xq``) and positions (``pq``) as whole vectors and
    splits them into coordinates by shuffles (a copy per lane was most of a cull's time)."""
    if w != 8:  # the lane-by-lane copy, for other widths
        return f"""        float a[{2 * w}], c[{3 * w}];
        __builtin_memcpy(a, xq, {8 * w});
        __builtin_memcpy(c, pq, {12 * w});
        for (int k = 0; k < {w}; ++k) {{
            qx[k] = a[2 * k]; qy[k] = a[2 * k + 1];
            px[k] = c[3 * k]; py[k] = c[3 * k + 1]; pz[k] = c[3 * k + 2];
        }}"""
    return """        fw b0, b1, a0, a1, a2;
        __builtin_memcpy(&b0, xq, 32); __builtin_memcpy(&b1, xq + 8, 32);
        __builtin_memcpy(&a0, pq, 32); __builtin_memcpy(&a1, pq + 8, 32); __builtin_memcpy(&a2, pq + 16, 32);
        qx = __builtin_shufflevector(b0, b1, 0, 2, 4, 6, 8, 10, 12, 14);
        qy = __builtin_shufflevector(b0, b1, 1, 3, 5, 7, 9, 11, 13, 15);
        fw tx = __builtin_shufflevector(a0, a1, 0, 3, 6, 9, 12, 15, 0, 0);
        fw ty = __builtin_shufflevector(a0, a1, 1, 4, 7, 10, 13, 0, 0, 0);
        fw tz = __builtin_shufflevector(a0, a1, 2, 5, 8, 11, 14, 0, 0, 0);
        px = __builtin_shufflevector(tx, a2, 0, 1, 2, 3, 4, 5, 10, 13);
        py = __builtin_shufflevector(ty, a2, 0, 1, 2, 3, 4, 8, 11, 14);
        pz = __builtin_shufflevector(tz, a2, 0, 1, 2, 3, 4, 9, 12, 15);"""


def _snippet(w: int) -> str:
    edges = "\n".join(
        f"        fw v{k} = e{k}[0] * qx;\n        fw u{k} = e{k}[1] * qy;\n        v{k} = v{k} + u{k};\n"
        f"        v{k} = v{k} + e{k}[2];" for k in range(4))
    return f"""
#if defined(__CUDA_ARCH__)
    int keep = 0, culled = 0;
    for (int k = 0; k < n; ++k) {{
        wp::vec2 q = wp::index(xy, g + k);
        wp::vec3 p = wp::index(positions, g + k);
        int out = (q[0] < b[0]) | (q[0] > b[1]) | (q[1] < b[2]) | (q[1] > b[3]);
        {{  // one operation a statement, as Warp writes the scalar test
        float v0 = e0[0] * q[0]; float u0 = e0[1] * q[1]; v0 = v0 + u0; v0 = v0 + e0[2];
        float v1 = e1[0] * q[0]; float u1 = e1[1] * q[1]; v1 = v1 + u1; v1 = v1 + e1[2];
        float v2 = e2[0] * q[0]; float u2 = e2[1] * q[1]; v2 = v2 + u2; v2 = v2 + e2[2];
        float v3 = e3[0] * q[0]; float u3 = e3[1] * q[1]; v3 = v3 + u3; v3 = v3 + e3[2];
        out |= (v0 < -e0[3]) | (v1 < -e1[3]) | (v2 < -e2[3]) | (v3 < -e3[3]);
        }}
        out &= bounded;
        wp::vec3 d = wp::sub(p, o);
        float s = side * wp::dot(normal, d);
        out |= sure & (s > margin);
        int live = wp::index(shadowed, g + k) == 0;
        culled += live & out;
        keep |= (live & (1 - out)) << k;
    }}
    return keep | (culled << 16);
#else
    typedef float fw __attribute__((ext_vector_type({w})));
    typedef int iw __attribute__((ext_vector_type({w})));
    const float* xq = (const float*)wp::address(xy, g);
    const float* pq = (const float*)wp::address(positions, g);
    const int* sq = (const int*)wp::address(shadowed, g);
    fw qx, qy, px, py, pz;
    iw sh;
    if (g + {w} <= xy.shape[0]) {{  // lanes past n read the next receivers: masked off below
{_deinterleave(w)}
        __builtin_memcpy(&sh, sq, {4 * w});
    }} else {{  // the trees' last receivers: lanes past them read the last one again, masked off
        for (int k = 0; k < {w}; ++k) {{
            int j = k < n ? k : n - 1;
            qx[k] = xq[2 * j]; qy[k] = xq[2 * j + 1];
            px[k] = pq[3 * j]; py[k] = pq[3 * j + 1]; pz[k] = pq[3 * j + 2];
            sh[k] = sq[j];
        }}
    }}
    iw out = (qx < b[0]) | (qx > b[1]) | (qy < b[2]) | (qy > b[3]);
    {{
#pragma clang fp contract(off)
{edges}
        out = out | (v0 < -e0[3]) | (v1 < -e1[3]) | (v2 < -e2[3]) | (v3 < -e3[3]);
    }}
    out = out & (bounded != 0 ? -1 : 0);
    fw dx = px - o[0], dy = py - o[1], dz = pz - o[2];
    fw d = normal[0] * dx + normal[1] * dy + normal[2] * dz;
    fw s = side * d;
    out = out | ((s > margin) & (sure != 0 ? -1 : 0));
    iw lane = {{{", ".join(str(k) for k in range(w))}}};
    iw live = (lane < n) & (sh == 0);
    iw kept = live & ~out;
    iw gone = live & out;
    int keep = 0, culled = 0;
    for (int k = 0; k < {w}; ++k) {{
        keep |= kept[k] & (1 << k);
        culled -= gone[k];
    }}
    return keep | (culled << 16);
#endif
"""


@wp.func_native(_snippet(LANES))
def leaf_cull(xy: wp.array[wp.vec2], positions: wp.array[wp.vec3], shadowed: wp.array[wp.int32], g: int, n: int,
              b: wp.vec4, e0: wp.vec4, e1: wp.vec4, e2: wp.vec4, e3: wp.vec4, normal: wp.vec3, o: wp.vec3,
              side: float, margin: float, bounded: int, sure: int) -> int:
    """Receivers ``g .. g + n - 1`` (``n <= LANES``; contiguous arrays) against one caster:
    the live ones not culled as bits, and from bit 16 how many live ones were culled."""
    ...


#: Receivers :func:`leaf_cull_span` culls in one call (``SPAN_RUNS`` runs of ``LANES``): its result
#: packs their bits (0-47), how many were culled (48-55) and how many runs kept none (56-63).
SPAN_RUNS = 6
SPAN = SPAN_RUNS * LANES


def _span_snippet(w: int) -> str:
    """:func:`_snippet`'s vector cull over up to ``SPAN`` receivers, a run of ``w`` at a time, in
    one native call (the rasterizer's loop over runs cost a call and its arguments per run)."""
    return f"""
    unsigned long long all = 0;
    int culled_all = 0, empty = 0;
#if defined(__CUDA_ARCH__)
    for (int k = 0; k < total; ++k) {{
        int i = g0 + k;
        wp::vec2 q = wp::index(xy, i);
        wp::vec3 p = wp::index(positions, i);
        int out = (q[0] < b[0]) | (q[0] > b[1]) | (q[1] < b[2]) | (q[1] > b[3]);
        {{  // one operation a statement, as Warp writes the scalar test
        float v0 = e0[0] * q[0]; float u0 = e0[1] * q[1]; v0 = v0 + u0; v0 = v0 + e0[2];
        float v1 = e1[0] * q[0]; float u1 = e1[1] * q[1]; v1 = v1 + u1; v1 = v1 + e1[2];
        float v2 = e2[0] * q[0]; float u2 = e2[1] * q[1]; v2 = v2 + u2; v2 = v2 + e2[2];
        float v3 = e3[0] * q[0]; float u3 = e3[1] * q[1]; v3 = v3 + u3; v3 = v3 + e3[2];
        out |= (v0 < -e0[3]) | (v1 < -e1[3]) | (v2 < -e2[3]) | (v3 < -e3[3]);
        }}
        out &= bounded;
        wp::vec3 d = wp::sub(p, o);
        float s = side * wp::dot(normal, d);
        out |= sure & (s > margin);
        int live = wp::index(shadowed, i) == 0;
        culled_all += live & out;
        all |= (unsigned long long)(live & (1 - out)) << k;
    }}
    for (int r0 = 0; r0 < total; r0 += {w})
        empty += ((all >> r0) & {(1 << w) - 1}ull) == 0;
#else
{_wide_cull()}
#endif
    return all | ((unsigned long long)culled_all << 48) | ((unsigned long long)empty << 56);
"""


#: Receivers one pass of :func:`_wide_cull` culls (one 512-bit vector of float32).
WIDE = 16


def _wide_cull() -> str:
    """The CPU branch of :func:`_span_snippet`: :func:`_snippet`'s tests, ``WIDE`` receivers a
    pass (half the passes of runs of 8: a leaf of 17-32 receivers takes 2 instead of 3-4), the
    arrays' addresses taken once (a ``wp::address`` a run was its stride and sign arithmetic), and
    each pass's kept and culled lanes turned into bits by one mask move of the compare (``bool``
    vectors) and a popcount instead of two reductions over the lanes (perf, tree sun 512^2: the
    reductions' shuffles held about 9% of the rasterizer's samples). The same float32 operations
    in the same order and form, so the same bits; "runs of ``LANES`` that kept none" still counts
    the span's runs of 8. Rasterize, one thread, 512^2, main alternated in one process, paired
    medians of 24, two runs (with the ``CasterView`` and lowest-bit clean-ups of ``raster.py``):
    tree sun 1.04x / 1.04x, tree lamp 1.05x / 1.03x, city 1.04x / 1.03x, soup 1.02x / 1.00x. The
    mask move alone, on runs of 8, had measured 0.99-1.03x (an earlier round)."""
    lanes = ", ".join(str(k) for k in range(WIDE))
    ev, od = ", ".join(str(2 * k) for k in range(WIDE)), ", ".join(str(2 * k + 1) for k in range(WIDE))

    def take(first: int) -> str:  # lanes 3k + first of three 16-float loads, in two shuffles
        lo = [3 * k + first for k in range(WIDE) if 3 * k + first < 32]
        hi = [3 * k + first - 32 + 16 for k in range(WIDE) if 3 * k + first >= 32]
        t = ", ".join(str(v) for v in lo + [0] * (WIDE - len(lo)))
        u = ", ".join(str(v) for v in list(range(len(lo))) + hi)
        return f"__builtin_shufflevector(__builtin_shufflevector(a0, a1, {t}), a2, {u})"

    edges = "\n".join(
        f"            fw v{k} = e{k}[0] * qx;\n            fw u{k} = e{k}[1] * qy;\n            v{k} = v{k} + u{k};\n"
        f"            v{k} = v{k} + e{k}[2];" for k in range(4))
    return f"""
    typedef float fw __attribute__((ext_vector_type({WIDE})));
    typedef int iw __attribute__((ext_vector_type({WIDE})));
    typedef bool bw __attribute__((ext_vector_type({WIDE})));
    const float* X = (const float*)wp::address(xy, g0);
    const float* P = (const float*)wp::address(positions, g0);
    const int* S = (const int*)wp::address(shadowed, g0);
    const int avail = xy.shape[0] - g0;  // receivers from g0 to the arrays' end
    const iw lane = {{{lanes}}};
    const iw bounded_mask = bounded != 0 ? -1 : 0, sure_mask = sure != 0 ? -1 : 0;
    for (int r0 = 0; r0 < total; r0 += {WIDE}) {{
        const int n = total - r0 < {WIDE} ? total - r0 : {WIDE};
        const float* xq = X + 2 * r0;
        const float* pq = P + 3 * r0;
        fw qx, qy, px, py, pz;
        iw sh;
        if (r0 + {WIDE} <= avail) {{  // lanes past n read the next receivers: masked off below
            fw b0, b1, a0, a1, a2;
            __builtin_memcpy(&b0, xq, {4 * WIDE}); __builtin_memcpy(&b1, xq + {WIDE}, {4 * WIDE});
            __builtin_memcpy(&a0, pq, {4 * WIDE}); __builtin_memcpy(&a1, pq + {WIDE}, {4 * WIDE});
            __builtin_memcpy(&a2, pq + {2 * WIDE}, {4 * WIDE});
            qx = __builtin_shufflevector(b0, b1, {ev});
            qy = __builtin_shufflevector(b0, b1, {od});
            px = {take(0)};
            py = {take(1)};
            pz = {take(2)};
            __builtin_memcpy(&sh, S + r0, {4 * WIDE});
        }} else {{  // the trees' last receivers: lanes past them read the last one again, masked off
            for (int k = 0; k < {WIDE}; ++k) {{
                int j = k < n ? k : n - 1;
                qx[k] = xq[2 * j]; qy[k] = xq[2 * j + 1];
                px[k] = pq[3 * j]; py[k] = pq[3 * j + 1]; pz[k] = pq[3 * j + 2];
                sh[k] = S[r0 + j];
            }}
        }}
        iw out = (qx < b[0]) | (qx > b[1]) | (qy < b[2]) | (qy > b[3]);
        {{
#pragma clang fp contract(off)
{edges}
            out = out | (v0 < -e0[3]) | (v1 < -e1[3]) | (v2 < -e2[3]) | (v3 < -e3[3]);
        }}
        out = out & bounded_mask;
        fw dx = px - o[0], dy = py - o[1], dz = pz - o[2];
        fw d = normal[0] * dx + normal[1] * dy + normal[2] * dz;
        fw s = side * d;
        out = out | ((s > margin) & sure_mask);
        iw live = (lane < n) & (sh == 0);
        bw kept = __builtin_convertvector(live & ~out, bw);
        bw gone = __builtin_convertvector(live & out, bw);
        unsigned short keep = 0, lost = 0;
        __builtin_memcpy(&keep, &kept, 2);
        __builtin_memcpy(&lost, &gone, 2);
        all |= (unsigned long long)keep << r0;
        culled_all += __builtin_popcount(lost);
        empty += (keep & 0xFF) == 0;  // the runs of 8 in this pass (the second only where it exists)
        if (n > 8) empty += (keep >> 8) == 0;
    }}"""


@wp.func_native(_span_snippet(LANES))
def leaf_cull_span(xy: wp.array[wp.vec2], positions: wp.array[wp.vec3], shadowed: wp.array[wp.int32], g0: int,
                   total: int, b: wp.vec4, e0: wp.vec4, e1: wp.vec4, e2: wp.vec4, e3: wp.vec4, normal: wp.vec3,
                   o: wp.vec3, side: float, margin: float, bounded: int, sure: int) -> wp.uint64:
    """:func:`leaf_cull` for receivers ``g0 .. g0 + total - 1`` (``total <= SPAN``) in runs of
    ``LANES``: the live ones not culled as bits 0-47, how many live ones were culled from bit 48,
    and how many runs kept none from bit 56."""
    ...


def _caster_snippet(w: int) -> str:
    """:func:`_span_snippet` with the caster's box, edges, normal and first vertex read in the
    snippet from the caster arrays (references, so each is one vector or broadcast load from the
    table) instead of arriving as arguments: the rasterizer held them in its ``CasterView``, which
    lives on the stack, and copied them there once a leaf (perf, tree sun 512^2: a failed
    store-to-load forward at each leaf test's start, whose window held 8.3% of the kernel's
    samples, 3.4% after). The same values and operations. Rasterize, one thread, 512^2, the
    branch's last commit alternated in one process, paired medians over 5 runs of 5-61 repeats:
    tree lamp 1.01-1.025x in every run, tree sun 0.99-1.02x, city 0.99-1.04x, soup 0.97-1.09x:
    a small gain, most of the stall was hidden behind other work."""
    return """
    const wp::vec_t<4, wp::float32>& b = wp::index(box, face, c);
    const wp::vec_t<4, wp::float32>& e0 = wp::index(edges, face, c, 0);
    const wp::vec_t<4, wp::float32>& e1 = wp::index(edges, face, c, 1);
    const wp::vec_t<4, wp::float32>& e2 = wp::index(edges, face, c, 2);
    const wp::vec_t<4, wp::float32>& e3 = wp::index(edges, face, c, 3);
    const wp::vec_t<3, wp::float32>& normal = wp::index(normals, c);
    const wp::vec_t<3, wp::float32>& o = wp::index(verts, 3 * c);
""" + _span_snippet(w)


@wp.func_native(_caster_snippet(LANES))
def leaf_cull_caster(xy: wp.array[wp.vec2], positions: wp.array[wp.vec3], shadowed: wp.array[wp.int32], g0: int,
                     total: int, box: wp.array2d[wp.vec4], edges: wp.array3d[wp.vec4], normals: wp.array[wp.vec3],
                     verts: wp.array[wp.vec3], face: int, c: int, side: float, margin: float, bounded: int,
                     sure: int) -> wp.uint64:
    """:func:`leaf_cull_span` against caster ``c`` as face ``face`` sees it: its box
    (``box[face, c]``), edges (``edges[face, c]``), normal and first vertex (``verts[3 * c]``)
    read from the caster arrays."""
    ...


@wp.func
def _edge_range(e: wp.vec4, r: wp.vec4) -> wp.vec2:
    """Least and greatest of the edge function over the rectangle ``r``."""
    x_lo = wp.where(e[0] > 0.0, r[0], r[1])
    x_hi = wp.where(e[0] > 0.0, r[1], r[0])
    y_lo = wp.where(e[1] > 0.0, r[2], r[3])
    y_hi = wp.where(e[1] > 0.0, r[3], r[2])
    return wp.vec2(e[0] * x_lo + e[1] * y_lo + e[2], e[0] * x_hi + e[1] * y_hi + e[2])


@wp.func
def edge_class_scalar(r: wp.vec4, e0: wp.vec4, e1: wp.vec4, e2: wp.vec4, e3: wp.vec4) -> int:
    """What a caster's four edges say of the rectangle ``r``: 1 if one of them culls it (its
    greatest value below ``-margin``), else 2 if it lies inside all of them (each least value
    above ``margin``), else 0; the scalar test :func:`edge_class` mirrors."""
    inside = int(2)
    for k in range(4):
        e = e0
        if k == 1:
            e = e1
        elif k == 2:
            e = e2
        elif k == 3:
            e = e3
        v = _edge_range(e, r)
        if v[1] < -e[3]:
            return 1
        if v[0] <= e[3]:
            inside = 0
    return inside


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    int inside = 2;
    for (int k = 0; k < 4; ++k) {
        float x_lo = ex[k] > 0.0f ? r[0] : r[1], x_hi = ex[k] > 0.0f ? r[1] : r[0];
        float y_lo = ey[k] > 0.0f ? r[2] : r[3], y_hi = ey[k] > 0.0f ? r[3] : r[2];
        float lo = ex[k] * x_lo; float a = ey[k] * y_lo; lo = lo + a; lo = lo + ec[k];
        float hi = ex[k] * x_hi; float b = ey[k] * y_hi; hi = hi + b; hi = hi + ec[k];
        if (hi < -em[k]) return 1;
        if (lo <= em[k]) inside = 0;
    }
    return inside;
#else
    typedef float f4 __attribute__((ext_vector_type(4)));
    typedef int i4 __attribute__((ext_vector_type(4)));
    f4 x, y, c, m;
    __builtin_memcpy(&x, &ex, 16);
    __builtin_memcpy(&y, &ey, 16);
    __builtin_memcpy(&c, &ec, 16);
    __builtin_memcpy(&m, &em, 16);
    i4 px = x > 0.0f, py = y > 0.0f;
    f4 r0 = r[0], r1 = r[1], r2 = r[2], r3 = r[3];
    f4 x_lo = px ? r0 : r1, x_hi = px ? r1 : r0;
    f4 y_lo = py ? r2 : r3, y_hi = py ? r3 : r2;
    i4 cull, in;
    {
#pragma clang fp contract(off)
        f4 lo = x * x_lo;
        f4 a = y * y_lo;
        lo = lo + a;
        lo = lo + c;
        f4 hi = x * x_hi;
        f4 b = y * y_hi;
        hi = hi + b;
        hi = hi + c;
        cull = hi < -m;
        in = lo <= m;
    }
    if (cull[0] | cull[1] | cull[2] | cull[3]) return 1;
    return (in[0] | in[1] | in[2] | in[3]) ? 0 : 2;
#endif
""")
def edge_class(r: wp.vec4, ex: wp.vec4, ey: wp.vec4, ec: wp.vec4, em: wp.vec4) -> int:
    """:func:`edge_class_scalar` with the four edges in columns (``ex[k], ey[k], ec[k], em[k]``:
    edge ``k``'s ``nx, ny, c, margin``), all four at once in a 4-wide float vector on the CPU."""
    ...


#: Receivers projected at once by :func:`project_lanes` (one 512-bit vector of float64).
PROJECT_LANES = 8


def _project_snippet(w: int) -> str:
    lanes = ", ".join(str(k) for k in range(w))
    return f"""
#if defined(__CUDA_ARCH__)
    return start;  // the caller's scalar loop projects them all
#else
    typedef double dw __attribute__((ext_vector_type({w})));
    typedef long lw __attribute__((ext_vector_type({w})));
    typedef unsigned long uw __attribute__((ext_vector_type({w})));
    typedef int iw __attribute__((ext_vector_type({w})));
    typedef float fw __attribute__((ext_vector_type({w})));
    const double* F = (const double*)wp::address(frames, 0);
    const int n_faces = frames.shape[0];
    const uw lane = {{{lanes}}};
    int i = start;
    for (; i + {w} <= end; i += {w}) {{
        float c[{3 * w}];
        __builtin_memcpy(c, wp::address(positions, i), {12 * w});
        dw qx, qy, qz;
        for (int k = 0; k < {w}; ++k) {{
            qx[k] = (double)c[3 * k]; qy[k] = (double)c[3 * k + 1]; qz[k] = (double)c[3 * k + 2];
        }}
        lw face = 0;
        lw live = -1;
        if (ortho == 0) {{
            qx = qx - origin[0]; qy = qy - origin[1]; qz = qz - origin[2];
            dw best = 0.0;
            for (int k = 0; k < 3; ++k) {{
                const double* a = F + 9 * (2 * k) + 6;  // face 2k's depth axis; face 2k + 1 has its negation
                dw d = a[0] * qx + a[1] * qy + a[2] * qz;  // wp::dot's expression
                lw up = d > best;
                best = up ? d : best;
                face = up ? (lw)(2 * k) : face;
                dw nd = -d;
                lw down = nd > best;
                best = down ? nd : best;
                face = down ? (lw)(2 * k + 1) : face;
            }}
            live = best > 0.0;  // the scalar code's ``best <= 0``: no face
        }}
        // each lane's frame, selected face by face (the same doubles: a lane-by-lane load of
        // F[9 * face + c] was more than half of the projection's time)
        dw m[9];
        for (int c = 0; c < 9; ++c) m[c] = F[c];
        for (int f = 1; f < n_faces; ++f) {{
            const lw is = face == (lw)f;
            for (int c = 0; c < 9; ++c) {{
                const dw v = F[9 * f + c];
                m[c] = is ? v : m[c];
            }}
        }}
        const dw m0x = m[0], m0y = m[1], m0z = m[2], m1x = m[3], m1y = m[4], m1z = m[5];
        const dw m2x = m[6], m2y = m[7], m2z = m[8];
        dw x = m0x * qx + m0y * qy + m0z * qz;
        dw y = m1x * qx + m1y * qy + m1z * qz;
        if (ortho == 0) {{
            dw depth = m2x * qx + m2y * qy + m2z * qz;
            dw inv = 1.0 / depth;
            x = x * inv;
            y = y * inv;
        }}
        dw tx = x - lo[0];
        tx = tx * inv_span[0];
        tx = tx * 65535.0;
        dw ty = y - lo[1];
        ty = ty * inv_span[1];
        ty = ty * 65535.0;
        // wp::clamp(t, 0, 65535) = fmin(fmax(0, t), 65535) with C's NaN rules, as Warp writes them
        const dw zero = 0.0, top = 65535.0;
        tx = (zero >= tx) ? zero : ((tx == tx) ? tx : zero);
        tx = (tx <= top) ? tx : top;
        ty = (zero >= ty) ? zero : ((ty == ty) ? ty : zero);
        ty = (ty <= top) ? ty : top;
        uw vx = __builtin_convertvector(__builtin_convertvector(tx, iw), uw);
        uw vy = __builtin_convertvector(__builtin_convertvector(ty, iw), uw);
        vx = (vx | (vx << 8)) & 0x00FF00FFul;  vy = (vy | (vy << 8)) & 0x00FF00FFul;
        vx = (vx | (vx << 4)) & 0x0F0F0F0Ful;  vy = (vy | (vy << 4)) & 0x0F0F0F0Ful;
        vx = (vx | (vx << 2)) & 0x33333333ul;  vy = (vy | (vy << 2)) & 0x33333333ul;
        vx = (vx | (vx << 1)) & 0x55555555ul;  vy = (vy | (vy << 1)) & 0x55555555ul;
        uw code = vx | (vy << 1);
        uw k64 = ((((uw)face << 32) | code) << (unsigned long)shift) | (lane + (unsigned long)i);
        const uw none = 0xFFFFFFFFFFFFFFFFul;
        k64 = live != 0 ? k64 : none;
        __builtin_memcpy(wp::address(key, i), &k64, {8 * w});
        fw fx = __builtin_convertvector(x, fw), fy = __builtin_convertvector(y, fw);
        float* o = (float*)wp::address(xy, i);
        for (int k = 0; k < {w}; ++k) {{
            if (live[k] != 0) {{  // the scalar code writes no point for a receiver with no face
                o[2 * k] = fx[k];
                o[2 * k + 1] = fy[k];
            }}
        }}
    }}
    return i;
#endif
"""


@wp.func_native(_project_snippet(PROJECT_LANES))
def project_lanes(positions: wp.array[wp.vec3], origin: wp.vec3d, frames: wp.array[wp.mat33d], ortho: int,
                  lo: wp.vec2d, inv_span: wp.vec2d, shift: wp.uint64, key: wp.array[wp.uint64], xy: wp.array[wp.vec2],
                  start: int, end: int) -> int:
    """``forest._project_receiver`` for receivers ``start, start + 1, ...`` in runs of
    ``PROJECT_LANES`` (float64 vectors, the same operations in the same order); returns the first
    receiver not projected (fewer than ``PROJECT_LANES`` before ``end`` are left to the caller's
    scalar loop, and all of them under CUDA)."""
    ...


def _bounds_snippet() -> str:
    return f"""
#if defined(__CUDA_ARCH__)
    return 0;  // the caller's scalar loop
#else
    if (end - begin < 8) return 0;
    typedef float fw __attribute__((ext_vector_type(8)));
    fw qx, qy, px, py, pz;
    const float* xq = (const float*)wp::address(xy, begin);
    const float* pq = (const float*)wp::address(positions, begin);
{_deinterleave(8)}
#define WS_MIN(a, b) (((a) <= (b)) ? (a) : (((b) == (b)) ? (b) : (a)))  // wp::min on floats (C's fmin)
#define WS_MAX(a, b) (((a) >= (b)) ? (a) : (((b) == (b)) ? (b) : (a)))
    fw x0 = qx, x1 = qx, y0 = qy, y1 = qy, lx = px, ly = py, lz = pz, hx = px, hy = py, hz = pz;
    int i = begin + 8;
    while (i < end) {{
        int j = i + 8 <= end ? i : end - 8;  // the last run overlaps the one before: min and max repeat
        xq = (const float*)wp::address(xy, j);
        pq = (const float*)wp::address(positions, j);
{_deinterleave(8)}
        x0 = WS_MIN(x0, qx); x1 = WS_MAX(x1, qx); y0 = WS_MIN(y0, qy); y1 = WS_MAX(y1, qy);
        lx = WS_MIN(lx, px); ly = WS_MIN(ly, py); lz = WS_MIN(lz, pz);
        hx = WS_MAX(hx, px); hy = WS_MAX(hy, py); hz = WS_MAX(hz, pz);
        i += 8;
    }}
    float r[10];
    fw* v[10] = {{&x0, &x1, &y0, &y1, &lx, &ly, &lz, &hx, &hy, &hz}};
    for (int c = 0; c < 10; ++c) {{
        float m = (*v[c])[0];
        for (int k = 1; k < 8; ++k) {{
            float b = (*v[c])[k];
            m = (c == 0 || c == 2 || (c >= 4 && c < 7)) ? WS_MIN(m, b) : WS_MAX(m, b);
        }}
        // equal values have equal bits but for +-0 (and NaNs): there the order of the scalar loop decides
        if (m == 0.0f || m != m) return 0;
        r[c] = m;
    }}
#undef WS_MIN
#undef WS_MAX
    wp::vec4* rp = wp::address(rect, node);
    *rp = wp::vec4(r[0], r[1], r[2], r[3]);
    *wp::address(lower, node) = wp::vec3(r[4], r[5], r[6]);
    *wp::address(upper, node) = wp::vec3(r[7], r[8], r[9]);
    return 1;
#endif
"""


@wp.func_native(_bounds_snippet())
def leaf_bounds_lanes(xy: wp.array[wp.vec2], positions: wp.array[wp.vec3], begin: int, end: int, node: int,
                      rect: wp.array[wp.vec4], lower: wp.array[wp.vec3], upper: wp.array[wp.vec3]) -> int:
    """``forest.leaf_bounds_kernel``'s bounds of receivers ``begin .. end - 1`` written at
    ``node``, 8 receivers at a time in float vectors; 0 (nothing written) where the caller's
    scalar loop must make them: fewer than 8 receivers, a bound that is zero (``-0`` and ``+0``
    compare equal, and which one the scalar loop keeps depends on its order) or NaN, and under CUDA.
    Any other bound is the scalar loop's to the bit: min and max pick one of their operands, and
    equal nonzero floats are the same bits."""
    ...
