"""AFSM's caster set-up, ``LANES`` casters at a time in float64 vectors (clang's vector extensions
in a native snippet: Warp's code generator writes scalar code).

:func:`setup_lanes` is ``casters._setup_caster`` for casters ``first .. first + LANES - 1``, one
caster a lane: their vertices loaded and moved to the light, the near-light test, and per face
the transform, the outside-the-pyramid test (``casters._outside``), the projection, box, root
overlap and edge functions (``casters._project_caster``), the same float64 operations in the same
order, one operation a statement and no contraction, so the box and edges are the scalar code's
to the bit. It writes ``status``, ``box`` and ``edges`` of the lanes it decides, and leaves to
the caller's scalar code (as bits of its result) the lanes it does not: a caster near the light,
one with a vertex that is not finite, and one that the near plane clips in some face (a
perspective face where some but not all of its vertices lie in front of the near plane). A
caster with a zero normal is skipped, as the scalar code skips it. The walks to the units stay
scalar (``casters._walk_units``). ``tests/test_afsm_casters.py`` checks it against the scalar
path bit for bit, with ties placed on the near plane, the pyramid, the root rectangle, slivers
and zero-length edges. Under CUDA it leaves every lane to the scalar code (not compiled here: no
GPU was lent).

:func:`kids_overlap` is the walks' step: which of a node's two children has a rectangle that
overlaps a caster's box, both from one record (``KidsRect``) in one 4-wide float compare, the
same four comparisons per child as ``forest._overlaps``; tested against it with touching boxes.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})

#: Casters set up at once (one 512-bit vector of float64).
LANES = 8

_MIN = "(((a) <= (b)) ? (a) : (((b) == (b)) ? (b) : (a)))"  # wp::min on floats (C's fmin), as Warp writes it
_MAX = "(((a) >= (b)) ? (a) : (((b) == (b)) ? (b) : (a)))"


def _snippet(w: int) -> str:
    lanes = "\n".join(f"        x{v}[k] = (double)p[{3 * v}]; y{v}[k] = (double)p[{3 * v + 1}]; z{v}[k] = (double)p[{3 * v + 2}];"
                      for v in range(3))
    return f"""
#if defined(__CUDA_ARCH__)
    return {(1 << w) - 1}ull;  // the caller's scalar code sets them all up
#else
    {{
#pragma clang fp contract(off)
    typedef double dw __attribute__((ext_vector_type({w})));
    typedef long lw __attribute__((ext_vector_type({w})));
    typedef float fw __attribute__((ext_vector_type({w})));
    typedef int iw __attribute__((ext_vector_type({w})));
#define WS_MIN(a, b) {_MIN}
#define WS_MAX(a, b) {_MAX}
#define WS_ABS(v) ((dw)((lw)(v) & 0x7FFFFFFFFFFFFFFFl))
    const float* V = (const float*)wp::address(verts, 3 * first);
    const float* N = (const float*)wp::address(normals, first);
    dw x0, y0, z0, x1, y1, z1, x2, y2, z2;
    lw skip;
    for (int k = 0; k < {w}; ++k) {{
        const float* p = V + 9 * k;
{lanes}
        skip[k] = (N[3 * k] == 0.0f && N[3 * k + 1] == 0.0f && N[3 * k + 2] == 0.0f) ? -1 : 0;
    }}
    x0 = x0 - origin[0]; y0 = y0 - origin[1]; z0 = z0 - origin[2];
    x1 = x1 - origin[0]; y1 = y1 - origin[1]; z1 = z1 - origin[2];
    x2 = x2 - origin[0]; y2 = y2 - origin[1]; z2 = z2 - origin[2];
    // lanes left to the scalar code: not finite (x - x is NaN), near the light
    dw fin = (x0 - x0) + (y0 - y0) + (z0 - z0) + (x1 - x1) + (y1 - y1) + (z1 - z1) + (x2 - x2) + (y2 - y2) + (z2 - z2);
    lw left = ~(fin == 0.0);
    if (ortho == 0) {{
        dw lx = WS_MIN(x0, x1), ly = WS_MIN(y0, y1), lz = WS_MIN(z0, z1);
        lx = WS_MIN(lx, x2); ly = WS_MIN(ly, y2); lz = WS_MIN(lz, z2);
        dw hx = WS_MAX(x0, x1), hy = WS_MAX(y0, y1), hz = WS_MAX(z0, z1);
        hx = WS_MAX(hx, x2); hy = WS_MAX(hy, y2); hz = WS_MAX(hz, z2);
        dw nhx = -hx, nhy = -hy, nhz = -hz;
        dw gx = WS_MAX(lx, nhx), gy = WS_MAX(ly, nhy), gz = WS_MAX(lz, nhz);
        const dw zero = 0.0;
        gx = WS_MAX(gx, zero); gy = WS_MAX(gy, zero); gz = WS_MAX(gz, zero);
        dw sq = gx * gx;
        dw sy = gy * gy;
        sq = sq + sy;
        dw sz = gz * gz;
        sq = sq + sz;
        dw len = __builtin_elementwise_sqrt(sq);
        left = left | (len < near_radius);
    }}
    left = left & ~skip;
    const lw todo = ~(left | skip);
    const double* F = (const double*)wp::address(frames, 0);
    const int n_faces = frames.shape[0];
    for (int f = 0; f < n_faces; ++f) {{
        const int root = wp::index(face_root, f);
        if (root < 0) continue;
        const double* m = F + 9 * f;
        dw a[3][3];  // a[vertex][axis] = frames[f] * r (Warp's mat-vec: column by column)
        const dw* xs[3] = {{&x0, &x1, &x2}};
        const dw* ys[3] = {{&y0, &y1, &y2}};
        const dw* zs[3] = {{&z0, &z1, &z2}};
        for (int v = 0; v < 3; ++v)
            for (int i = 0; i < 3; ++i) {{
                dw t = m[3 * i] * *xs[v];
                dw u = m[3 * i + 1] * *ys[v];
                t = t + u;
                dw s = m[3 * i + 2] * *zs[v];
                a[v][i] = t + s;
            }}
        // casters._outside: wholly beyond one side of the pyramid through the root rectangle
        const wp::vec4 r = wp::index(rect, root);
        const float reach = wp::max(wp::max(wp::abs(r[0]), wp::abs(r[1])), wp::max(wp::abs(r[2]), wp::abs(r[3])));
        const double g = 1e-05 * (1.0 + (double)reach);
        const double X0 = (double)r[0] - g, X1 = (double)r[1] + g, Y0 = (double)r[2] - g, Y1 = (double)r[3] + g;
        dw zz[3];
        for (int v = 0; v < 3; ++v) zz[v] = ortho != 0 ? (dw)1.0 : a[v][2];
        dw t1[3], t2[3], t3[3], t4[3];
        for (int v = 0; v < 3; ++v) {{
            t1[v] = X1 * zz[v]; t1[v] = a[v][0] - t1[v];
            t2[v] = X0 * zz[v]; t2[v] = t2[v] - a[v][0];
            t3[v] = Y1 * zz[v]; t3[v] = a[v][1] - t3[v];
            t4[v] = Y0 * zz[v]; t4[v] = t4[v] - a[v][1];
        }}
        // wp::min of a vec3d: fmin of the first two, then of the third
        lw out = (WS_MIN(WS_MIN(t1[0], t1[1]), t1[2]) > 0.0) | (WS_MIN(WS_MIN(t2[0], t2[1]), t2[2]) > 0.0);
        out = out | (WS_MIN(WS_MIN(t3[0], t3[1]), t3[2]) > 0.0) | (WS_MIN(WS_MIN(t4[0], t4[1]), t4[2]) > 0.0);
        lw live = todo & ~out;
        dw px[3], py[3];
        if (ortho != 0) {{
            for (int v = 0; v < 3; ++v) {{ px[v] = a[v][0]; py[v] = a[v][1]; }}
        }} else {{
            lw in0 = a[0][2] >= z_near, in1 = a[1][2] >= z_near, in2 = a[2][2] >= z_near;
            lw all = in0 & in1 & in2;
            left = left | (live & (in0 | in1 | in2) & ~all);  // clipped: the scalar code
            live = live & all;  // none in front: nothing to project (status _SKIP)
            for (int v = 0; v < 3; ++v) {{ px[v] = a[v][0] / a[v][2]; py[v] = a[v][1] / a[v][2]; }}
        }}
        bool any = false;
        for (int k = 0; k < {w}; ++k) any |= live[k] != 0;
        if (!any) continue;
        // casters._project_caster for three vertices
        dw extent = face_scale;
        dw area = 0.0;
        for (int k = 0; k < 3; ++k) {{
            const int j = (k + 1) % 3;
            dw e = WS_MAX(WS_ABS(px[k]), WS_ABS(py[k]));
            e = face_scale + e;
            extent = WS_MAX(extent, e);
            dw t = px[k] * py[j];
            dw u = px[j] * py[k];
            t = t - u;
            area = area + t;
        }}
        const dw grow = 1e-05 * extent;
        dw b0 = px[0], b1 = px[0], b2 = py[0], b3 = py[0];
        for (int k = 0; k < 3; ++k) {{
            b0 = WS_MIN(b0, px[k]); b1 = WS_MAX(b1, px[k]); b2 = WS_MIN(b2, py[k]); b3 = WS_MAX(b3, py[k]);
        }}
        fw g0 = __builtin_convertvector(b0 - grow, fw), g1 = __builtin_convertvector(b1 + grow, fw);
        fw g2 = __builtin_convertvector(b2 - grow, fw), g3 = __builtin_convertvector(b3 + grow, fw);
        iw hit = (r[1] >= g0) & (g1 >= r[0]) & (r[3] >= g2) & (g3 >= r[2]);
        live = live & __builtin_convertvector(hit, lw);
        dw half = 0.5 * area;
        dw gg = grow * grow;
        lw sliver = WS_ABS(half) <= gg;
        dw orient = area < 0.0 ? (dw)-1.0 : (dw)1.0;
        fw ex[3], ey[3], ec[3], em[3];
        lw ok[3];
        for (int k = 0; k < 3; ++k) {{
            const int j = (k + 1) % 3;
            dw dx = px[j] - px[k];
            dw dy = py[j] - py[k];
            dw l2 = dx * dx;
            dw l3 = dy * dy;
            l2 = l2 + l3;
            dw length = __builtin_elementwise_sqrt(l2);
            ok[k] = length > 0.0;
            dw nx = 0.0 - dy;  // wp::neg of a scalar is 0 - x (+0 for a zero), of a vector -x
            nx = nx * orient;
            nx = nx / length;
            dw ny = dx * orient;
            ny = ny / length;
            dw rk = WS_MAX(WS_ABS(px[k]), WS_ABS(py[k]));
            dw rj = WS_MAX(WS_ABS(px[j]), WS_ABS(py[j]));
            rk = WS_MAX(rk, rj);
            dw margin = face_scale + rk;
            margin = 1e-05 * margin;
            dw c0 = nx * px[k];
            dw c1 = ny * py[k];
            c0 = c0 + c1;
            c0 = 0.0 - c0;
            ex[k] = __builtin_convertvector(nx, fw); ey[k] = __builtin_convertvector(ny, fw);
            ec[k] = __builtin_convertvector(c0, fw); em[k] = __builtin_convertvector(margin, fw);
        }}
        for (int k = 0; k < {w}; ++k) {{
            if (live[k] == 0) continue;
            const int c = first + k;
            *wp::address(status, f, c) = 1;  // _BOUNDED
            *wp::address(box, f, c) = wp::vec4(g0[k], g1[k], g2[k], g3[k]);
            wp::vec4* e = wp::address(edges, f, c, 0);
            e[3] = noop;
            if (sliver[k] != 0) {{
                e[0] = wp::vec4(0.0f, 0.0f, 0.0f, 1.0f);
                e[1] = noop;
                e[2] = noop;
                continue;
            }}
            for (int q = 0; q < 3; ++q)
                e[q] = ok[q][k] != 0 ? wp::vec4(ex[q][k], ey[q][k], ec[q][k], em[q][k]) : noop;
        }}
    }}
#undef WS_MIN
#undef WS_MAX
#undef WS_ABS
    unsigned long long bits = 0;
    for (int k = 0; k < {w}; ++k) bits |= (unsigned long long)(left[k] != 0) << k;
    return bits;
    }}
#endif
"""


@wp.func_native(_snippet(LANES))
def setup_lanes(first: int, verts: wp.array[wp.vec3], normals: wp.array[wp.vec3], frames: wp.array[wp.mat33d],
                origin: wp.vec3d, ortho: int, z_near: wp.float64, near_radius: wp.float64, face_scale: wp.float64,
                face_root: wp.array[wp.int32], rect: wp.array[wp.vec4], noop: wp.vec4, status: wp.array2d[wp.int32],
                edges: wp.array3d[wp.vec4], box: wp.array2d[wp.vec4]) -> wp.uint64:
    """``casters._setup_caster``'s projection for casters ``first .. first + LANES - 1`` (all of
    them in the table), without the walks: the lanes it leaves to the scalar code as bits (all of
    them under CUDA). ``noop``: the edge that never culls (``casters._NOOP_EDGE``)."""
    ...


#: A node's two children's rectangles in one record (``kids_overlap``): both lower corners, then
#: both upper ones, ``x0 y0 x1 y1`` each (child 0's, child 1's).
KidsRect = wp.types.vector(length=8, dtype=wp.float32)


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    const float* p = (const float*)wp::address(kids_rect, k);
    int a = (p[4] >= b[0]) & (b[1] >= p[0]) & (p[5] >= b[2]) & (b[3] >= p[1]);
    int c = (p[6] >= b[0]) & (b[1] >= p[2]) & (p[7] >= b[2]) & (b[3] >= p[3]);
    return a | (c << 1);
#else
    typedef float f4 __attribute__((ext_vector_type(4)));
    typedef int i4 __attribute__((ext_vector_type(4)));
    const float* p = (const float*)wp::address(kids_rect, k);
    f4 lo, hi;
    __builtin_memcpy(&lo, p, 16);
    __builtin_memcpy(&hi, p + 4, 16);
    const f4 bl = {b[0], b[2], b[0], b[2]};
    const f4 bh = {b[1], b[3], b[1], b[3]};
    const i4 ok = (hi >= bl) & (bh >= lo);
    return ((ok[0] & ok[1]) & 1) | ((ok[2] & ok[3]) & 2);
#endif
""")
def kids_overlap(kids_rect: wp.array[KidsRect], k: int, b: wp.vec4) -> int:
    """Which children of node ``k`` have a rectangle that overlaps the box ``b`` (bit 0: the first,
    bit 1: the second): ``forest._overlaps`` (the same four float comparisons) for both at once,
    from one record (``kids_rect[k]``, ``casters.kids_rect_kernel``) in one 4-wide compare."""
    ...
