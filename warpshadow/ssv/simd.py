"""Regions of light samples walked in vectors (clang's vector extensions in native snippets: Warp's
code generator writes scalar code), for :func:`.regions.make_over_samples`: a run of 16 samples
against an edge's region (:func:`run16`, :func:`run16_one`), an edge's whole walk over the box
levels (:func:`edge_walk`; :func:`edge_walk16` without the level of 64, what the integration
uses) and a whole triangle's (:func:`unit_walk`), or either straight over
the samples where M is small (:func:`edge_direct`, :func:`unit_direct`). For
:mod:`.integrate`: a BSP leaf's candidates for eight receivers at once (:func:`node_candidates`),
a row's sums and its bits (:func:`rel_row`, :func:`bits_row`), a row zeroed (:func:`zero_row`).
Each makes the decisions of the scalar code it replaces, from the same values:
``tests/test_ssv.py`` compares them bit for bit, ties placed exactly on computed box and sample
values.

:func:`run16` and :func:`run16_one` settle samples ``lo .. lo + 15`` of a row as the scalar loop
of :func:`.regions.make_over_samples` does, with the same operations in the same order and
precision: each sample's offset ``d = double(s) - p``, the plane values ``n . d`` written as
``Warp``'s ``dot`` writes them (``n.x d.x + n.y d.y + n.z d.z``, one expression, so that the
compiler contracts them, or not, as it does the scalar ``dot``), then ``+ o`` and the two minima
as compare-and-select (three planes), or the one plane's value alone. A sample inside
(``v > tie``) gets ``inside`` added to its counter; the result is 1 where a sample lies within
``tie`` of the planes (``-tie <= v <= tie``, which is ``|v| <= tie``) and is not flagged (flags
read only where ``flagged`` is set). ``tests/test_ssv.py`` checks the values' decisions bit for
bit against the scalar loop, ties placed exactly on computed values. Under CUDA the scalar loop.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})

__all__ = ["LANES", "LANE_FIELDS", "bits_row", "edge_direct", "edge_walk", "edge_walk16", "lowest_bit", "node_candidates", "popcount", "rel_row", "run16",
           "run16_one", "unit_direct", "unit_walk", "zero_row"]


def _snippet(three: bool) -> str:
    if three:
        scal_v = """
        double v0 = n0[0] * dx + n0[1] * dy + n0[2] * dz;
        double v1 = n1[0] * dx + n1[1] * dy + n1[2] * dz;
        double v2 = n2[0] * dx + n2[1] * dy + n2[2] * dz;
        v0 = v0 + o0; v1 = v1 + o1; v2 = v2 + o2;
        double v = v0 < v1 ? v0 : v1;
        v = v < v2 ? v : v2;"""
        vec_v = """
    dv v0 = n0[0] * dx + n0[1] * dy + n0[2] * dz;
    dv v1 = n1[0] * dx + n1[1] * dy + n1[2] * dz;
    dv v2 = n2[0] * dx + n2[1] * dy + n2[2] * dz;
    v0 = v0 + o0; v1 = v1 + o1; v2 = v2 + o2;
    dv v = v0 < v1 ? v0 : v1;
    v = v < v2 ? v : v2;"""
    else:
        scal_v = """
        double v = n0[0] * dx + n0[1] * dy + n0[2] * dz;"""
        vec_v = """
    dv v = n0[0] * dx + n0[1] * dy + n0[2] * dz;"""
    return f"""
#if defined(__CUDA_ARCH__)
    int tied = 0;
    for (int j = 0; j < 16; ++j) {{
        wp::vec3 s = wp::index(samples, lo + j);
        double dx = (double)s[0] - p[0], dy = (double)s[1] - p[1], dz = (double)s[2] - p[2];{scal_v}
        int free_ = 1;
        if (flagged != 0) free_ = wp::index(scratch, row, fcol + lo + j) == 0;
        int* c = &wp::index(scratch, row, lo + j);
        *c = *c + (v > tie) * inside;
        tied |= (v <= tie && v >= -tie) & free_;
    }}
    return tied;
#else
    typedef double dv __attribute__((ext_vector_type(16)));
    typedef int iv __attribute__((ext_vector_type(16)));
    const int m = sxyz.shape[0] / 3;
    const double* sx = (const double*)wp::address(sxyz, lo);
    dv x, y, z;
    __builtin_memcpy(&x, sx, 128);
    __builtin_memcpy(&y, sx + m, 128);
    __builtin_memcpy(&z, sx + 2 * m, 128);
    dv dx = x - p[0], dy = y - p[1], dz = z - p[2];{vec_v}
    iv in = __builtin_convertvector(v > tie, iv);
    iv near_ = __builtin_convertvector((v <= tie) & (v >= -tie), iv);
    int* c = &wp::index(scratch, row, lo);
    int* f = &wp::index(scratch, row, fcol + lo);
    if (scratch.strides[1] == 4) {{
        iv cv;
        __builtin_memcpy(&cv, c, 64);
        cv = cv + (in & inside);
        __builtin_memcpy(c, &cv, 64);
        if (flagged != 0) {{
            iv fv;
            __builtin_memcpy(&fv, f, 64);
            near_ = near_ & (fv == 0);
        }}
    }} else {{
        for (int j = 0; j < 16; ++j) {{
            int* cj = &wp::index(scratch, row, lo + j);
            *cj = *cj + (in[j] & inside);
            if (flagged != 0) near_[j] = near_[j] & -(int)(wp::index(scratch, row, fcol + lo + j) == 0);
        }}
    }}
    int tied = 0;
    for (int j = 0; j < 16; ++j) tied |= near_[j];
    return tied & 1;
#endif
"""


@wp.func_native(_snippet(True))
def run16(samples: wp.array[wp.vec3], sxyz: wp.array[wp.float64], lo: int, p: wp.vec3d, n0: wp.vec3d, n1: wp.vec3d, n2: wp.vec3d,
          o0: wp.float64, o1: wp.float64, o2: wp.float64, tie: wp.float64, inside: int,
          scratch: wp.array2d[wp.int32], row: int, fcol: int, flagged: int) -> int:
    """Samples ``lo .. lo + 15`` against three planes (a plane not straddled: zero normal, huge
    offset); ``fcol``: where the row's flags start."""
    ...


@wp.func_native(_snippet(False))
def run16_one(samples: wp.array[wp.vec3], sxyz: wp.array[wp.float64], lo: int, p: wp.vec3d, n0: wp.vec3d, tie: wp.float64, inside: int,
              scratch: wp.array2d[wp.int32], row: int, fcol: int, flagged: int) -> int:
    """Samples ``lo .. lo + 15`` against one plane."""
    ...


# An edge's region over the box levels (runs of 64, then 16) and the straddled runs' samples, in one
# native function: a group of four runs of 64 at a time, their 16 runs of 16 in one 16-wide vector.
# The box values with contraction off, as Warp writes cone_box (a product, a sum, each its own
# statement); the samples' plane values as run16's (Warp's dot, one expression).
def _box_runs16(base: str) -> str:
    """C++ testing 16 boxes of sample runs at once (centres ``bx``, half sizes ``hx``, by column, from
    index ``base``) against a receiver's three planes, each box only against the planes its parent box
    straddles (``par``): leaves ``out`` (-1 where a plane has the box outside) and ``left`` (the planes
    it straddles). The region walk tests its runs of 16 this way, the whole-triangle walk its runs of 4."""
    return """            dv cx, cy, cz, ex, ey, ez;
            __builtin_memcpy(&cx, bx + @, 128);
            __builtin_memcpy(&cy, bx + nb + @, 128);
            __builtin_memcpy(&cz, bx + 2 * nb + @, 128);
            __builtin_memcpy(&ex, hx + @, 128);
            __builtin_memcpy(&ey, hx + nb + @, 128);
            __builtin_memcpy(&ez, hx + 2 * nb + @, 128);
            cx = cx - p[0]; cy = cy - p[1]; cz = cz - p[2];
            iv out = 0, left = par;
            for (int k = 0; k < 3; ++k) {
                dv t0 = P[k][0] * cx; dv t1 = P[k][1] * cy; dv t2 = P[k][2] * cz;
                dv v = t0 + t1; v = v + t2;
                dv u0 = A[k][0] * ex; dv u1 = A[k][1] * ey; dv u2 = A[k][2] * ez;
                dv w = u0 + u1; w = w + u2;
                iv on = -((par >> k) & 1);
                out = out | (__builtin_convertvector((v + w) < ntie, iv) & on);
                left = left & ~(__builtin_convertvector((v - w) > tie, iv) & on & (1 << k));
            }
""".replace("@", base)


#: C++ of the walks' set-up: the region's three planes ``pl`` as ``P``, their absolute values ``A``
#: (a box's half extent along a plane's normal), and ``ntie``.
_PLANES = """    double P[3][3], A[3][3];
    for (int k = 0; k < 3; ++k)
        for (int j = 0; j < 3; ++j) {
            P[k][j] = pl.data[k][j];
            A[k][j] = fabs(pl.data[k][j]);
        }
    const double ntie = -tie;
"""


#: C++ loading samples ``lo .. lo + 15`` (coordinates ``sx`` by column, ``m`` a column) as their
#: offsets ``dx, dy, dz`` from the receiver ``p``, 16 lanes.
_LOAD16 = """                dv x, y, z;
                __builtin_memcpy(&x, sx + lo, 128);
                __builtin_memcpy(&y, sx + m + lo, 128);
                __builtin_memcpy(&z, sx + 2 * m + lo, 128);
                dv dx = x - p[0], dy = y - p[1], dz = z - p[2];
"""


def _box3(b: str) -> str:
    """C++ testing one box of sample runs (centre ``bx``, half size ``hx``, by column, index ``b``)
    against the three planes ``P`` (their absolute values ``A``) at ``tie``, the statements in the
    scalar walk's order, under the caller's ``fp contract(off)``: ``out`` where a plane has the box
    outside, ``left`` the planes it straddles. The region walk's runs of 64 and the direct walks'
    both use it."""
    return """const double cx = bx[$] - p[0], cy = bx[nb + $] - p[1], cz = bx[2 * nb + $] - p[2];
const double ex = hx[$], ey = hx[nb + $], ez = hx[2 * nb + $];
int out = 0, left = 7;
for (int k = 0; k < 3; ++k) {
    double t0 = P[k][0] * cx; double t1 = P[k][1] * cy; double t2 = P[k][2] * cz;
    double v = t0 + t1; v = v + t2;
    double u0 = A[k][0] * ex; double u1 = A[k][1] * ey; double u2 = A[k][2] * ez;
    double w = u0 + u1; w = w + u2;
    out |= (v + w) < ntie;
    left &= ~((int)((v - w) > tie) << k);
}
""".replace("$", b)


def _walk(skip64: bool) -> str:
    """C++ of :func:`edge_walk` (``skip64`` False) or :func:`edge_walk16` (True)."""
    box64 = """
#if defined(__CUDA_ARCH__)
    return wp::vec3i(-1, 0, 0);
#else
    typedef double dv __attribute__((ext_vector_type(16)));
    typedef int iv __attribute__((ext_vector_type(16)));
    typedef bool bv __attribute__((ext_vector_type(16)));
    const int m = sxyz.shape[0] / 3;
    const int n16 = off4 - off16;
    const int n64 = off16;
    const double* bx = (const double*)wp::address(bxyz, 0);
    const double* hx = (const double*)wp::address(hxyz, 0);
    const double* sx = (const double*)wp::address(sxyz, 0);
    const bool dense = scratch.strides[1] == 4;
    int* cnt = &wp::index(scratch, row, 0);
    const int cs = scratch.strides[1] / 4;
""" + _PLANES + """    int nbox = 0, nsam = 0;
    for (int g0 = 0; g0 < n64; g0 += 4) {
        const int ng = n64 - g0 < 4 ? n64 - g0 : 4;
"""
    if skip64:
        # every run of 16 against all three planes; runs of 64 are not tested
        level64 = """        int c64[4] = {-1, -1, -1, -1};
        for (int l = 0; l < ng; ++l) c64[l] = 7;
"""
    else:
        level64 = """        int c64[4] = {-1, -1, -1, -1};
        {
#pragma clang fp contract(off)
            for (int l = 0; l < ng; ++l) {
                const int b = g0 + l;
""" + _box3("b") + """                c64[l] = out ? -1 : left;
            }
        }
"""
    rest = """        for (int l = 0; l < ng; ++l)
            if (c64[l] == 0) cnt[cs * (m + g0 + l)] += inside;
        const int q0 = 4 * g0;
        const int nq = n16 - q0 < 16 ? n16 - q0 : 16;
        iv par = {c64[0], c64[0], c64[0], c64[0], c64[1], c64[1], c64[1], c64[1],
                  c64[2], c64[2], c64[2], c64[2], c64[3], c64[3], c64[3], c64[3]};
        if (nq < 16)
            for (int j = nq; j < 16; ++j) par[j] = -1;
        iv c1;
        {
#pragma clang fp contract(off)
            const int b = off16 + q0;
""" + _box_runs16("b") + """            c1 = left | out;  // out: -1 where a plane has the box outside
        }
        const unsigned tested = __builtin_bit_cast(unsigned short, __builtin_convertvector(par > 0, bv));
        const unsigned inner = tested & __builtin_bit_cast(unsigned short, __builtin_convertvector(c1 == 0, bv));
        const unsigned strad = tested & __builtin_bit_cast(unsigned short, __builtin_convertvector(c1 > 0, bv));
        const int before = nbox;
        nbox += ng + __builtin_popcount(tested);
        if (dense && nq == 16) {
            iv cv, add = __builtin_convertvector(c1 == 0 & par > 0, iv) & inside;
            int* c16 = cnt + m + off16 + q0;
            __builtin_memcpy(&cv, c16, 64);
            cv = cv + add;
            __builtin_memcpy(c16, &cv, 64);
        } else {
            for (unsigned s = inner; s; s &= s - 1) cnt[cs * (m + off16 + q0 + __builtin_ctz(s))] += inside;
        }
        for (unsigned s = strad; s; s &= s - 1) {
            const int j = __builtin_ctz(s);
            const int c = c1[j];
            const int lo = 16 * (q0 + j);
            const int hi = lo + 16 < m ? lo + 16 : m;
            nsam += hi - lo;
            double n0[3], n1[3], n2[3];
            double o0 = (c & 1) ? 0.0 : 1.0e300, o1 = (c & 2) ? 0.0 : 1.0e300, o2 = (c & 4) ? 0.0 : 1.0e300;
            const bool one = c == 1 || c == 2 || c == 4;
            const int k1 = c == 1 ? 0 : (c == 2 ? 1 : 2);
            for (int q = 0; q < 3; ++q) {
                n0[q] = (c & 1) ? P[0][q] : 0.0;
                n1[q] = (c & 2) ? P[1][q] : 0.0;
                n2[q] = (c & 4) ? P[2][q] : 0.0;
            }
            int tied = 0;
            if (hi - lo == 16) {
""" + _LOAD16 + """                dv v;
                if (one) {
                    v = P[k1][0] * dx + P[k1][1] * dy + P[k1][2] * dz;
                } else {
                    dv v0 = n0[0] * dx + n0[1] * dy + n0[2] * dz;
                    dv v1 = n1[0] * dx + n1[1] * dy + n1[2] * dz;
                    dv v2 = n2[0] * dx + n2[1] * dy + n2[2] * dz;
                    v0 = v0 + o0; v1 = v1 + o1; v2 = v2 + o2;
                    v = v0 < v1 ? v0 : v1;
                    v = v < v2 ? v : v2;
                }
                iv in = __builtin_convertvector(v > tie, iv);
                iv near_ = __builtin_convertvector((v <= tie) & (v >= ntie), iv);
                if (dense) {
                    iv cv;
                    __builtin_memcpy(&cv, cnt + lo, 64);
                    cv = cv + (in & inside);
                    __builtin_memcpy(cnt + lo, &cv, 64);
                } else {
                    for (int t = 0; t < 16; ++t) cnt[cs * (lo + t)] += in[t] & inside;
                }
                for (int t = 0; t < 16; ++t) tied |= near_[t];
            } else {
                for (int js = lo; js < hi; ++js) {
                    double dx = sx[js] - p[0], dy = sx[m + js] - p[1], dz = sx[2 * m + js] - p[2];
                    double v;
                    if (one) {
                        v = P[k1][0] * dx + P[k1][1] * dy + P[k1][2] * dz;
                    } else {
                        double v0 = n0[0] * dx + n0[1] * dy + n0[2] * dz;
                        double v1 = n1[0] * dx + n1[1] * dy + n1[2] * dz;
                        double v2 = n2[0] * dx + n2[1] * dy + n2[2] * dz;
                        v0 = v0 + o0; v1 = v1 + o1; v2 = v2 + o2;
                        v = v0 < v1 ? v0 : v1;
                        v = v < v2 ? v : v2;
                    }
                    cnt[cs * js] += (v > tie) * inside;
                    tied |= (v <= tie && v >= ntie);
                }
            }
            if (tied & 1) {
                // the boxes the scalar walk had tested when it met this run
                const unsigned upto = (2u << j) - 1u;
                return wp::vec3i(1, before + (j >> 2) + 1 + __builtin_popcount(tested & upto), nsam);
            }
        }
    }
    return wp::vec3i(0, nbox, nsam);
#endif
"""
    body = box64 + level64 + rest
    if skip64:
        body = body.replace("nbox += ng + __builtin_popcount(tested);", "nbox += __builtin_popcount(tested);")
        body = body.replace("before + (j >> 2) + 1 + __builtin_popcount(tested & upto)", "before + __builtin_popcount(tested & upto)")
    return body


_WALK = _walk(False)
_WALK16 = _walk(True)


@wp.func_native(_WALK)
def edge_walk(pl: wp.mat33d, p: wp.vec3d, inside: int, tie: wp.float64, sxyz: wp.array[wp.float64],
              bxyz: wp.array[wp.float64], hxyz: wp.array[wp.float64], nb: int, off16: int, off4: int,
              scratch: wp.array2d[wp.int32], row: int) -> wp.vec3i:
    """An edge's region ``pl`` over every sample of a row without flags, as the scalar walk of
    :func:`.regions.make_over_samples` does it (the same counters, decisions and counts):
    ``bxyz`` / ``hxyz`` the boxes' centres and half extents, all x, then all y, then all z, ``nb``
    boxes and 16 doubles of padding; ``(-1, 0, 0)`` under CUDA (the caller walks it itself)."""
    ...


@wp.func_native(_WALK16)
def edge_walk16(pl: wp.mat33d, p: wp.vec3d, inside: int, tie: wp.float64, sxyz: wp.array[wp.float64],
                bxyz: wp.array[wp.float64], hxyz: wp.array[wp.float64], nb: int, off16: int, off4: int,
                scratch: wp.array2d[wp.int32], row: int) -> wp.vec3i:
    """:func:`edge_walk` without the level of 64: every run of 16 tested against all three planes
    in the 16-wide vector, then the straddled runs. Each sample's sum (its counter and its runs')
    is :func:`edge_walk`'s wherever neither ties; counts and the runs' own counters differ."""
    ...


# A whole triangle's cone marks the samples behind it: the same walk over runs of 64, 16 and 4 and
# their samples as the scalar one, a run of 64 at a time, each level's boxes in one vector, with
# contraction off throughout (Warp writes cone_box's and cone_sample's products and sums apart).
_UNIT = """
#if defined(__CUDA_ARCH__)
    return wp::vec3i(-1, 0, 0);
#else
#pragma clang fp contract(off)
    typedef double dv __attribute__((ext_vector_type(16)));
    typedef int iv __attribute__((ext_vector_type(16)));
    typedef bool bv __attribute__((ext_vector_type(16)));
    typedef double d4 __attribute__((ext_vector_type(4)));
    typedef int i4 __attribute__((ext_vector_type(4)));
    typedef bool b4 __attribute__((ext_vector_type(4)));
    const int m = sxyz.shape[0] / 3;
    if (m % 64 != 0 || scratch.strides[1] != 4) return wp::vec3i(-1, 0, 0);
    const int n64 = off16;
    const int fl = m + nb;
    const double* bx = (const double*)wp::address(bxyz, 0);
    const double* hx = (const double*)wp::address(hxyz, 0);
    const double* sx = (const double*)wp::address(sxyz, 0);
    int* f = &wp::index(scratch, row, fl);  // flags: samples, then boxes
""" + _PLANES + """    const iv bit = {1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024, 2048, 4096, 8192, 16384, 32768};
    int nbox = 0, nsam = 0;
    for (int g = 0; g < n64; ++g) {
        if (f[m + g] != 0) continue;
        int c64;
        {
""" + _box3("g") + """            c64 = out ? -1 : left;
        }
        const int before = nbox;
        nbox += 1;
        if (c64 == 0) f[m + g] = 1;
        if (c64 <= 0) continue;
        // its four runs of 16
        const int b16 = off16 + 4 * g;
        i4 c16;
        unsigned t16;
        {
            d4 cx, cy, cz, ex, ey, ez;
            __builtin_memcpy(&cx, bx + b16, 32);
            __builtin_memcpy(&cy, bx + nb + b16, 32);
            __builtin_memcpy(&cz, bx + 2 * nb + b16, 32);
            __builtin_memcpy(&ex, hx + b16, 32);
            __builtin_memcpy(&ey, hx + nb + b16, 32);
            __builtin_memcpy(&ez, hx + 2 * nb + b16, 32);
            cx = cx - p[0]; cy = cy - p[1]; cz = cz - p[2];
            i4 out = 0, left = c64;
            for (int k = 0; k < 3; ++k) {
                if (((c64 >> k) & 1) == 0) continue;
                d4 t0 = P[k][0] * cx; d4 t1 = P[k][1] * cy; d4 t2 = P[k][2] * cz;
                d4 v = t0 + t1; v = v + t2;
                d4 u0 = A[k][0] * ex; d4 u1 = A[k][1] * ey; d4 u2 = A[k][2] * ez;
                d4 w = u0 + u1; w = w + u2;
                out = out | __builtin_convertvector((v + w) < ntie, i4);
                left = left & ~(__builtin_convertvector((v - w) > tie, i4) & (1 << k));
            }
            c16 = left | out;
            i4 fv;
            __builtin_memcpy(&fv, f + m + b16, 16);
            t16 = __builtin_bit_cast(unsigned char, __builtin_convertvector(fv == 0, b4)) & 15u;
            const unsigned in16 = t16 & __builtin_bit_cast(unsigned char, __builtin_convertvector(c16 == 0, b4));
            for (int j = 0; j < 4; ++j) f[m + b16 + j] |= (in16 >> j) & 1;
        }
        const unsigned s16 = t16 & __builtin_bit_cast(unsigned char, __builtin_convertvector(c16 > 0, b4)) & 15u;
        // the 16 runs of 4 below the straddled runs of 16
        const int b4_ = off4 + 16 * g;
        iv par = {c16[0], c16[0], c16[0], c16[0], c16[1], c16[1], c16[1], c16[1],
                  c16[2], c16[2], c16[2], c16[2], c16[3], c16[3], c16[3], c16[3]};
        const unsigned s16x = ((s16 & 1) ? 0x000Fu : 0) | ((s16 & 2) ? 0x00F0u : 0) | ((s16 & 4) ? 0x0F00u : 0)
                            | ((s16 & 8) ? 0xF000u : 0);
        iv fv4;
        __builtin_memcpy(&fv4, f + m + b4_, 64);
        const unsigned t4 = s16x & __builtin_bit_cast(unsigned short, __builtin_convertvector(fv4 == 0, bv));
        iv c4 = -1;
        if (t4) {
""" + _box_runs16("b4_") + """            c4 = left | out;
        }
        const unsigned in4 = t4 & __builtin_bit_cast(unsigned short, __builtin_convertvector(c4 == 0, bv));
        const unsigned s4 = t4 & __builtin_bit_cast(unsigned short, __builtin_convertvector(c4 > 0, bv));
        // the samples of the straddled runs of 4, a run of 16 at a time
        const int nb_g = before + 1;
        for (int r = 0; r < 4; ++r) {
            const unsigned sr = (s4 >> (4 * r)) & 15u;
            if (!sr) continue;
            const int lo = 64 * g + 16 * r;
            iv cs = {c4[4 * r], c4[4 * r], c4[4 * r], c4[4 * r], c4[4 * r + 1], c4[4 * r + 1], c4[4 * r + 1],
                     c4[4 * r + 1], c4[4 * r + 2], c4[4 * r + 2], c4[4 * r + 2], c4[4 * r + 2], c4[4 * r + 3],
                     c4[4 * r + 3], c4[4 * r + 3], c4[4 * r + 3]};
            const unsigned srx = ((sr & 1) ? 0x000Fu : 0) | ((sr & 2) ? 0x00F0u : 0) | ((sr & 4) ? 0x0F00u : 0)
                               | ((sr & 8) ? 0xF000u : 0);
            iv fs;
            __builtin_memcpy(&fs, f + lo, 64);
            const unsigned ts = srx & __builtin_bit_cast(unsigned short, __builtin_convertvector(fs == 0, bv));
""" + _LOAD16 + """            iv out = 0, near_ = 0;
            for (int k = 0; k < 3; ++k) {
                dv t0 = P[k][0] * dx; dv t1 = P[k][1] * dy; dv t2 = P[k][2] * dz;
                dv v = t0 + t1; v = v + t2;
                iv on = -((cs >> k) & 1);
                out = out | (__builtin_convertvector(v < ntie, iv) & on);
                near_ = near_ | (__builtin_convertvector(v <= tie, iv) & on);
            }
            const unsigned o = __builtin_bit_cast(unsigned short, __builtin_convertvector(out != 0, bv));
            const unsigned nr = __builtin_bit_cast(unsigned short, __builtin_convertvector(near_ != 0, bv));
            const unsigned tied = ts & ~o & nr;
            if (tied) {
                // the boxes and samples the scalar walk had tested when it met the first tie
                const int j = __builtin_ctz(tied);
                const unsigned upto = (2u << j) - 1u;
                const unsigned up4 = (2u << (4 * r + (j >> 2))) - 1u;
                return wp::vec3i(1, nb_g + __builtin_popcount(t16 & ((2u << r) - 1u)) + __builtin_popcount(t4 & up4),
                                 nsam + __builtin_popcount(ts & upto));
            }
            nsam += __builtin_popcount(ts);
            fs = fs | (((bit & (int)(ts & ~o)) != 0) & 1);  // inside: behind the triangle
            __builtin_memcpy(f + lo, &fs, 64);
        }
        nbox += __builtin_popcount(t16) + __builtin_popcount(t4);
        // runs all of whose parts are now flagged are flagged (as the scalar walk's full flags)
        unsigned done4 = in4;
        for (unsigned s = s4; s; s &= s - 1) {
            const int w = __builtin_ctz(s);
            const int* q = f + 64 * g + 4 * w;
            done4 |= (unsigned)((q[0] != 0) & (q[1] != 0) & (q[2] != 0) & (q[3] != 0)) << w;
        }
        fv4 = fv4 | (((bit & (int)done4) != 0) & 1);
        __builtin_memcpy(f + m + b4_, &fv4, 64);
        int full64 = 1;
        for (int j = 0; j < 4; ++j) {
            const unsigned kids = (unsigned)((__builtin_bit_cast(unsigned short, __builtin_convertvector(fv4 != 0, bv))
                                              >> (4 * j)) & 15u);
            if ((s16 >> j) & 1) f[m + b16 + j] |= kids == 15u;
            full64 &= f[m + b16 + j] != 0;
        }
        f[m + g] |= full64;
    }
    return wp::vec3i(0, nbox, nsam);
#endif
"""


@wp.func_native(_UNIT)
def unit_walk(pl: wp.mat33d, p: wp.vec3d, tie: wp.float64, sxyz: wp.array[wp.float64], bxyz: wp.array[wp.float64],
              hxyz: wp.array[wp.float64], nb: int, off16: int, off4: int, scratch: wp.array2d[wp.int32],
              row: int) -> wp.vec3i:
    """A whole triangle's cone ``pl`` over a row with flags, as the scalar walk of
    :func:`.regions.make_over_samples` marks it (the same flags, tie and counts; on a tie the
    flags may differ, the receiver then casts rays): a run of 64 at a time, its runs of 16 in a
    4-wide vector, their runs of 4 in a 16-wide one, the straddled runs' samples 16 at a time.
    ``(-1, 0, 0)`` under CUDA, where ``M`` is not a multiple of 64 or the row is strided (the
    caller walks it itself)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return __ffs((int)x) - 1;
#else
    return __builtin_ctz(x);
#endif
""")
def lowest_bit(x: wp.uint32) -> int:
    """The index of the lowest set bit of ``x`` (not zero)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return __popc(x);
#else
    return __builtin_popcount(x);
#endif
""")
def popcount(x: wp.uint32) -> int:
    """The set bits of ``x``."""
    ...


#: Receivers a node's candidates are tested for at once (:func:`node_candidates`' lanes).
LANES = 8
#: Per lane fields of a group's row in ``lanes`` before the pyramid planes (see node_candidates).
LANE_FIELDS = 10

# A group of up to eight receivers of one BSP leaf against the leaf's candidates, a receiver a lane
# of a float64 vector: the candidate loop of integrate.ssv_kernel up to its choice of what to keep,
# from the same values. Warp's dot as one expression, Warp's statements (the J planes, the isolated
# triangle's plane) with contraction off. A lane is a receiver; its fields are read from `lanes`
# (row g, field f at f * 8 + lane): p (3), the normal towards p (3), |side|, tol, flat, valid,
# then per pyramid side its normal (3) and margin.
_NODE = """
#if defined(__CUDA_ARCH__)
    return 0;
#else
    typedef double dv __attribute__((ext_vector_type(8)));
    typedef long lv __attribute__((ext_vector_type(8)));
    typedef unsigned int uv __attribute__((ext_vector_type(8)));
    const double* L = (const double*)wp::address(lanes, g, 0);
    dv F[10 + 4 * 16];
    const int nf = 10 + 4 * nplanes;
    for (int f = 0; f < nf; ++f) __builtin_memcpy(&F[f], L + 8 * f, 64);
    const dv px = F[0], py = F[1], pz = F[2], nx = F[3], ny = F[4], nz = F[5], hp = F[6], tol = F[7];
    const lv flat = F[8] != 0.0, valid = F[9] != 0.0;
    const dv ntol = -tol;
    const dv hpg = hp - gm;
    const double ngm = -gm;
    int any_flat = 0;
    for (int l = 0; l < 8; ++l) any_flat |= (int)(flat[l] & valid[l]);
    const int nw = (k1 - k0 + 31) / 32;
    uv wk = 0, wp_ = 0, ww = 0, wd = 0;
    signed char* jr[8];  // each lane's row of weights (see jrow), or a spare one for an empty lane
    signed char spare[1];
    int jstep[8];
    for (int l = 0; l < 8; ++l) {
        const int r = wp::index(members, g, l);
        jr[l] = r < 0 ? spare : (signed char*)wp::address(jrow, 8 * wp::index(moff, r));
        jstep[l] = r < 0 ? 0 : 1;
    }
    for (int k = k0; k < k1; ++k) {
        lv jk = -128;  // the loop weighs it itself: J fixed over the node, a triangle to demote, no edge
        const int e = wp::index(cand, k);
        const wp::vec3 a32 = wp::index(a, e), b32 = wp::index(b, e);
        const double ax = (double)a32[0], ay = (double)a32[1], az = (double)a32[2];
        const double bx = (double)b32[0], by = (double)b32[1], bz = (double)b32[2];
        lv pass = 0, keep = 0, whole = 0, degen = 0;
        lv edge = valid;
        if (use_units != 0 && any_flat) {
            const int u = wp::index(unit, e);
            if (u >= 0) {
                const wp::vec3 c0 = wp::index(unit_tri, 3 * u), c1 = wp::index(unit_tri, 3 * u + 1),
                               c2 = wp::index(unit_tri, 3 * u + 2);
                const double v0x = (double)c0[0], v0y = (double)c0[1], v0z = (double)c0[2];
                const double v1x = (double)c1[0], v1y = (double)c1[1], v1z = (double)c1[2];
                const double v2x = (double)c2[0], v2y = (double)c2[1], v2z = (double)c2[2];
                const double d0x = v0x - lc[0], d0y = v0y - lc[1], d0z = v0z - lc[2];
                const double d1x = v1x - lc[0], d1y = v1y - lc[1], d1z = v1z - lc[2];
                const double d2x = v2x - lc[0], d2y = v2y - lc[1], d2z = v2z - lc[2];
                const dv h0 = nx * d0x + ny * d0y + nz * d0z;
                const dv h1 = nx * d1x + ny * d1y + nz * d1z;
                const dv h2 = nx * d2x + ny * d2y + nz * d2z;
                const dv m12 = h1 < h2 ? h1 : h2, x12 = h1 > h2 ? h1 : h2;
                const dv mn = h0 < m12 ? h0 : m12, mx = h0 > x12 ? h0 : x12;
                const wp::vec4d pl = wp::index(sil_plane, wp::index(tri_start, e));
                dv v;
                {
#pragma clang fp contract(off)
                    dv t0 = pl[0] * px; dv t1 = pl[1] * py;
                    v = t0 + t1;
                    dv t2 = pl[2] * pz;
                    v = v + t2;
                    v = v + pl[3];
                }
                const lv here = flat & valid & ~((mn <= gm) | (mx >= hpg)) & ((v > tol) | (v < ntol));
                if (wp::index(unit_lead, e) != 0) {
                    lv out = 0;
                    for (int q = 0; q < nplanes; ++q) {
                        const dv qx = F[10 + 4 * q], qy = F[11 + 4 * q], qz = F[12 + 4 * q], npm = -F[13 + 4 * q];
                        const dv w0 = qx * (v0x - px) + qy * (v0y - py) + qz * (v0z - pz);
                        const dv w1 = qx * (v1x - px) + qy * (v1y - py) + qz * (v1z - pz);
                        const dv w2 = qx * (v2x - px) + qy * (v2y - py) + qz * (v2z - pz);
                        out = out | ((w0 < npm) & (w1 < npm) & (w2 < npm));
                    }
                    whole = here & ~out;
                    pass = whole;
                    keep = whole;
                }
                edge = valid & ~here;
            }
        }
        int any_edge = 0;
        for (int l = 0; l < 8; ++l) any_edge |= (int)edge[l];
        if (any_edge) {
            const double ex = ax - lc[0], ey = ay - lc[1], ez = az - lc[2];
            const double fx = bx - lc[0], fy = by - lc[1], fz = bz - lc[2];
            const dv ha = nx * ex + ny * ey + nz * ez;
            const dv hb = nx * fx + ny * fy + nz * fz;
            lv out = (ha < ngm) & (hb < ngm);
            const dv dax = ax - px, day = ay - py, daz = az - pz;
            const dv dbx = bx - px, dby = by - py, dbz = bz - pz;
            for (int q = 0; q < nplanes; ++q) {
                const dv qx = F[10 + 4 * q], qy = F[11 + 4 * q], qz = F[12 + 4 * q], npm = -F[13 + 4 * q];
                const dv wa = qx * dax + qy * day + qz * daz;
                const dv wb = qx * dbx + qy * dby + qz * dbz;
                out = out | ((wa < npm) & (wb < npm));
            }
            const lv ok = edge & ~(flat & out);
            pass = pass | ok;
            {
                // the loop's test of an edge through p, written as Warp writes it: length(cross(a - p, b - p))
                // <= 1e-12 * length(a - p) * length(b - p) (cross and the sums of squares as in Warp's vec.h)
                const dv cx = day * dbz - daz * dby, cy = daz * dbx - dax * dbz, cz = dax * dby - day * dbx;
                dv sc = cx * cx; sc += cy * cy; sc += cz * cz;
                dv sa = dax * dax; sa += day * day; sa += daz * daz;
                dv sb = dbx * dbx; sb += dby * dby; sb += dbz * dbz;
                dv lcr, la, lb;
                for (int l = 0; l < 8; ++l) { lcr[l] = sqrt(sc[l]); la[l] = sqrt(sa[l]); lb[l] = sqrt(sb[l]); }
                dv bound;
                {
#pragma clang fp contract(off)
                    dv t = 1.0e-12 * la;
                    bound = t * lb;
                }
                degen = ok & (lcr <= bound);
            }
            if (wp::index(cand_j, k) != 0) {
                keep = keep | ok;
            } else {
                lv j = 0, dem = 0;
                const int t1_ = wp::index(tri_start, e + 1);
                for (int t = wp::index(tri_start, e); t < t1_; ++t) {
                    const wp::vec4d pl = wp::index(sil_plane, t);
                    dv v;
                    {
#pragma clang fp contract(off)
                        dv t0 = pl[0] * px; dv t1 = pl[1] * py;
                        v = t0 + t1;
                        dv t2 = pl[2] * pz;
                        v = v + t2;
                        v = v + pl[3];
                    }
                    const lv big = (v > tol) | (v < ntol);
                    j = j + (big & (v < 0.0) & 1) - (big & (v >= 0.0) & 1);
                    dem = dem | ~big;
                }
                keep = keep | (ok & ((j != 0) | dem));
                jk = (dem | (j < -127) | (j > 127)) ? (lv)-128 : j;
            }
        }
        const int idx = k - k0;
        for (int l = 0; l < 8; ++l) jr[l][idx * jstep[l]] = (signed char)jk[l];
        const unsigned bit = 1u << (idx & 31);
        wk |= __builtin_convertvector(keep, uv) & bit;
        wp_ |= __builtin_convertvector(pass, uv) & bit;
        ww |= __builtin_convertvector(whole, uv) & bit;
        wd |= __builtin_convertvector(degen, uv) & bit;
        if ((idx & 31) == 31 || k == k1 - 1) {
            const int w = idx >> 5;
            for (int l = 0; l < 8; ++l) {
                const int r = wp::index(members, g, l);
                if (r < 0) continue;
                const int o = wp::index(moff, r);
                wp::index(masks, o + w) = wk[l];
                wp::index(masks, o + nw + w) = wp_[l];
                wp::index(masks, o + 2 * nw + w) = ww[l];
                wp::index(masks, o + 3 * nw + w) = wd[l];
            }
            wk = 0; wp_ = 0; ww = 0; wd = 0;
        }
    }
    return 0;
#endif
"""


@wp.func_native(_NODE)
def node_candidates(g: int, k0: int, k1: int, lanes: wp.array2d[wp.float64], nplanes: int, cand: wp.array[wp.int32],
                    cand_j: wp.array[wp.int32], a: wp.array[wp.vec3], b: wp.array[wp.vec3],
                    tri_start: wp.array[wp.int32], sil_plane: wp.array[wp.vec4d], unit: wp.array[wp.int32],
                    unit_lead: wp.array[wp.int32], unit_tri: wp.array[wp.vec3], use_units: int, lc: wp.vec3d,
                    gm: wp.float64, members: wp.array2d[wp.int32], moff: wp.array[wp.int32],
                    masks: wp.array[wp.uint32], jrow: wp.array[wp.int8]) -> int:
    """Candidates ``k0 .. k1 - 1`` (one BSP leaf's) for the receivers of group ``g`` (``members``
    row ``g``, -1 for an empty lane) at once: per receiver four mask rows of its candidates from
    ``masks[moff[r]]``, what :func:`.integrate.ssv_kernel`'s candidate loop keeps (a silhouette,
    a triangle to demote or a whole triangle), what passes its pyramid test, what it takes
    whole, and which edges pass through ``p`` (its degenerate test); the same decisions from the
    same values (``tests/test_ssv.py`` compares them). And per receiver a row of weights from
    ``jrow[8 * moff[r]]``, a byte a candidate: its ``J`` from its triangles' planes, where the
    loop would weigh it so and demote none of them, else -128 (the loop weighs it itself).
    Returns 0 (under CUDA, where nothing is written)."""
    ...


# A row's per-sample depth counts and flags, 16 samples at a time: each sample's own counter plus its
# runs' (of 64, 16 and 4), written back, and the least / most count over the unflagged samples with
# the first sample of the least; integers, so the sums are exact in any order.
_REL = """
#if defined(__CUDA_ARCH__)
    return wp::vec3i(0, 0, -2);
#else
    if (scratch.strides[1] != 4) return wp::vec3i(0, 0, -2);
    typedef int iv __attribute__((ext_vector_type(16)));
    int* c = &wp::index(scratch, row, 0);
    int best = 2147483647, worst = -2147483647, ref = -1;
    const int m16 = m & ~15;
    for (int lo = 0; lo < m16; lo += 16) {
        const int* b4 = c + m + off4 + lo / 4;
        const iv add = {b4[0], b4[0], b4[0], b4[0], b4[1], b4[1], b4[1], b4[1],
                        b4[2], b4[2], b4[2], b4[2], b4[3], b4[3], b4[3], b4[3]};
        iv rel;
        __builtin_memcpy(&rel, c + lo, 64);
        rel = rel + (c[m + lo / 64] + c[m + off16 + lo / 16]) + add;
        __builtin_memcpy(c + lo, &rel, 64);
        iv use = -1;
        if (flagged != 0) {
            const int* f4 = c + fl + m + off4 + lo / 4;
            const iv fadd = {f4[0], f4[0], f4[0], f4[0], f4[1], f4[1], f4[1], f4[1],
                             f4[2], f4[2], f4[2], f4[2], f4[3], f4[3], f4[3], f4[3]};
            iv fv;
            __builtin_memcpy(&fv, c + fl + lo, 64);
            fv = fv + (c[fl + m + lo / 64] + c[fl + m + off16 + lo / 16]) + fadd;
            __builtin_memcpy(c + fl + lo, &fv, 64);
            use = fv == 0;
        }
        const iv lo_ = use != 0 ? rel : (iv)2147483647;
        const iv hi_ = use != 0 ? rel : (iv)(-2147483647);
        int vmin = lo_[0], vmax = hi_[0];
        for (int j = 1; j < 16; ++j) {
            vmin = lo_[j] < vmin ? lo_[j] : vmin;
            vmax = hi_[j] > vmax ? hi_[j] : vmax;
        }
        worst = vmax > worst ? vmax : worst;
        if (vmin < best) {
            best = vmin;
            for (int j = 0; j < 16; ++j)
                if (use[j] != 0 && rel[j] == vmin) { ref = lo + j; break; }
        }
    }
    for (int js = m16; js < m; ++js) {
        const int rel = c[js] + (c[m + js / 64] + c[m + off16 + js / 16] + c[m + off4 + js / 4]);
        c[js] = rel;
        int flag = 0;
        if (flagged != 0) {
            flag = c[fl + js] + (c[fl + m + js / 64] + c[fl + m + off16 + js / 16] + c[fl + m + off4 + js / 4]);
            c[fl + js] = flag;
        }
        if (flag == 0) {
            worst = rel > worst ? rel : worst;
            if (rel < best) { best = rel; ref = js; }
        }
    }
    return wp::vec3i(best, worst, ref);
#endif
"""


@wp.func_native(_REL)
def rel_row(scratch: wp.array2d[wp.int32], row: int, m: int, off16: int, off4: int, flagged: int,
            fl: int) -> wp.vec3i:
    """Each sample's ``rel`` (and, ``flagged``, its flag) as the sum of its counter and its runs'
    (columns ``m + ...`` of the row, flags from ``fl``), written back; ``(least, most, first
    sample of the least)`` over the unflagged samples (``(INT_MAX, -INT_MAX, -1)`` for none), as
    :func:`.integrate.ssv_kernel`'s loop finds them where no triangle is direct. ``(0, 0, -2)``
    under CUDA or on a strided row (the caller does it itself)."""
    ...


# A row's bits, 32 samples a word: blocked where the reference was met, the count is above the
# reference's or the sample is flagged.
_BITS = """
#if defined(__CUDA_ARCH__)
    return -1;
#else
    if (scratch.strides[1] != 4) return -1;
    typedef int iv __attribute__((ext_vector_type(16)));
    typedef bool bv __attribute__((ext_vector_type(16)));
    const int* c = &wp::index(scratch, row, 0);
    const int nw = (m + 31) / 32;
    for (int w = 0; w < nw; ++w) {
        const int lo = 32 * w;
        const int n = m - lo < 32 ? m - lo : 32;
        unsigned word = 0;
        if (met) {
            word = n == 32 ? ~0u : (1u << n) - 1u;
        } else if (n == 32) {
            iv r0, r1;
            __builtin_memcpy(&r0, c + lo, 64);
            __builtin_memcpy(&r1, c + lo + 16, 64);
            iv b0 = r0 > ref_rel, b1 = r1 > ref_rel;
            if (flagged != 0) {
                iv f0, f1;
                __builtin_memcpy(&f0, c + fl + lo, 64);
                __builtin_memcpy(&f1, c + fl + lo + 16, 64);
                b0 = b0 | (f0 != 0);
                b1 = b1 | (f1 != 0);
            }
            const unsigned w0 = __builtin_bit_cast(unsigned short, __builtin_convertvector(b0, bv));
            const unsigned w1 = __builtin_bit_cast(unsigned short, __builtin_convertvector(b1, bv));
            word = w0 | (w1 << 16);
        } else {
            for (int t = 0; t < n; ++t)
                if (c[lo + t] > ref_rel || (flagged != 0 && c[fl + lo + t] != 0)) word |= 1u << t;
        }
        wp::index(bits, i, w) = word;
    }
    return 0;
#endif
"""


@wp.func_native(_BITS)
def bits_row(scratch: wp.array2d[wp.int32], row: int, m: int, fl: int, flagged: int, met: int, ref_rel: int,
             bits: wp.array2d[wp.uint32], i: int) -> int:
    """Receiver ``i``'s ``m`` bits from its row of ``rel`` (and flags, ``flagged``): set where the
    reference ray ``met`` a caster, where ``rel`` exceeds the reference's ``ref_rel`` or the
    sample is flagged, as :func:`.integrate.ssv_kernel`'s loop sets them where no triangle is
    direct. -1 under CUDA or on a strided row (nothing written: the caller does it itself)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    for (int j = 0; j < n; ++j) wp::index(scratch, row, j) = 0;
#else
    if (scratch.strides[1] == 4) {
        __builtin_memset(&wp::index(scratch, row, 0), 0, 4 * (size_t)n);
    } else {
        for (int j = 0; j < n; ++j) wp::index(scratch, row, j) = 0;
    }
#endif
    return 0;
""")
def zero_row(scratch: wp.array2d[wp.int32], row: int, n: int) -> int:
    """Columns ``0 .. n - 1`` of a row set to 0."""
    ...


def _direct(mark: bool) -> str:
    """C++ of :func:`edge_direct` (``mark`` False) and :func:`unit_direct` (True)."""
    # the sample's plane values as the scalar walk writes them: an edge's as Warp's dot (one
    # expression, contracted as the scalar dot is), a whole triangle's as cone_sample's statements
    value = """
                dv t0 = P[k][0] * dx; dv t1 = P[k][1] * dy; dv t2 = P[k][2] * dz;
                dv vk = t0 + t1; vk = vk + t2;""" if mark else """
                dv vk = P[k][0] * dx + P[k][1] * dy + P[k][2] * dz;"""
    svalue = value.replace("dv ", "double ")
    return ("""
#if defined(__CUDA_ARCH__)
    return wp::vec3i(-1, 0, 0);
#else
    typedef double dv __attribute__((ext_vector_type(16)));
    typedef int iv __attribute__((ext_vector_type(16)));
    if (scratch.strides[1] != 4) return wp::vec3i(-1, 0, 0);
    const int MARK = @MARK;
    const int m = sxyz.shape[0] / 3;
    const int n64 = off16;
    const double* bx = (const double*)wp::address(bxyz, 0);
    const double* hx = (const double*)wp::address(hxyz, 0);
    const double* sx = (const double*)wp::address(sxyz, 0);
    int* cnt = &wp::index(scratch, row, 0);
    int* flg = cnt + m + nb;  // flags: samples, then boxes
    const bool fl_ = MARK || flagged != 0;
""" + _PLANES + """    int nbox = 0, nsam = 0;
    for (int g = 0; g < n64; ++g) {
        if (fl_ && flg[m + g] != 0) continue;
        if (n64 > 1) {
#pragma clang fp contract(off)
            nbox += 1;
""" + _box3("g") + """            if (out) continue;
            if (left == 0) {
                if (MARK) flg[m + g] = 1; else cnt[m + g] += inside;
                continue;
            }
        }
        const int hi0 = 64 * g + 64 < m ? 64 * g + 64 : m;
        int all = 1;  // every sample of the run flagged (a whole triangle's walk)
        for (int lo = 64 * g; lo < hi0; lo += 16) {
            const int len = hi0 - lo < 16 ? hi0 - lo : 16;
            nsam += len;
            const int f16 = fl_ ? flg[m + off16 + lo / 16] : 0;
            if (len == 16) {
""" + _LOAD16 + """                dv v;
                for (int k = 0; k < 3; ++k) {
@CONTRACT@VALUE
                    if (k == 0) v = vk; else v = v < vk ? v : vk;
                }
                iv in = __builtin_convertvector(v > tie, iv);
                iv near_ = __builtin_convertvector((v <= tie) & (v >= ntie), iv);
                if (fl_) {
                    const int* f4 = flg + m + off4 + lo / 4;
                    iv fr = 0;
                    if (MARK) fr = (iv){f4[0], f4[0], f4[0], f4[0], f4[1], f4[1], f4[1], f4[1],
                                        f4[2], f4[2], f4[2], f4[2], f4[3], f4[3], f4[3], f4[3]};
                    iv f;
                    __builtin_memcpy(&f, flg + lo, 64);
                    // flagged at a level the scalar walk reads (an edge's: not runs of 4): its depth no longer matters
                    iv held = (f | fr | f16) != 0;
                    near_ = near_ & ~held;
                    if (MARK) {
                        f = f | (in & 1);
                        __builtin_memcpy(flg + lo, &f, 64);
                        iv now = held | in;
                        for (int t = 0; t < 16; ++t) all &= now[t] != 0;
                    }
                }
                if (!MARK) {
                    iv cv;
                    __builtin_memcpy(&cv, cnt + lo, 64);
                    cv = cv + (in & inside);
                    __builtin_memcpy(cnt + lo, &cv, 64);
                }
                int tied = 0;
                for (int t = 0; t < 16; ++t) tied |= near_[t];
                if (tied & 1) return wp::vec3i(1, nbox, nsam);
            } else {
                for (int js = lo; js < hi0; ++js) {
                    const double dx = sx[js] - p[0], dy = sx[m + js] - p[1], dz = sx[2 * m + js] - p[2];
                    double v = 0.0;
                    for (int k = 0; k < 3; ++k) {
@CONTRACT@SVALUE
                        if (k == 0) v = vk; else v = v < vk ? v : vk;
                    }
                    const int held = fl_ ? (flg[js] | (MARK ? flg[m + off4 + js / 4] : 0) | f16) != 0 : 0;
                    if (v <= tie && v >= ntie && !held) return wp::vec3i(1, nbox, nsam);
                    if (MARK) {
                        if (v > tie) flg[js] = 1;
                        all &= held || v > tie;
                    } else {
                        cnt[js] += (v > tie) * inside;
                    }
                }
            }
        }
        if (MARK && all) flg[m + g] = 1;
    }
    return wp::vec3i(0, nbox, nsam);
#endif
""").replace("@MARK", "1" if mark else "0").replace(
        "@CONTRACT", "#pragma clang fp contract(off)" if mark else "").replace(
        "@SVALUE", svalue).replace("@VALUE", value)


@wp.func_native(_direct(False))
def edge_direct(pl: wp.mat33d, p: wp.vec3d, inside: int, tie: wp.float64, sxyz: wp.array[wp.float64],
                bxyz: wp.array[wp.float64], hxyz: wp.array[wp.float64], nb: int, off16: int, off4: int,
                scratch: wp.array2d[wp.int32], row: int, flagged: int) -> wp.vec3i:
    """An edge's region ``pl`` straight over the samples: each run of 64 as a box (where there
    are several), then a straddled run's samples 16 at a time against all three planes (the least
    decides). ``inside`` added to the counter of each sample inside, or of a run of 64 inside
    whole; returns ``(1 on a tie at a sample no flag holds, boxes, samples)``, ``(-1, 0, 0)``
    under CUDA or on a strided row."""
    ...


@wp.func_native(_direct(True))
def unit_direct(pl: wp.mat33d, p: wp.vec3d, inside: int, tie: wp.float64, sxyz: wp.array[wp.float64],
                bxyz: wp.array[wp.float64], hxyz: wp.array[wp.float64], nb: int, off16: int, off4: int,
                scratch: wp.array2d[wp.int32], row: int, flagged: int) -> wp.vec3i:
    """A whole triangle's cone ``pl`` straight over the samples, as :func:`edge_direct` walks an
    edge's: the samples inside flagged, a run of 64 flagged where all its samples are."""
    ...
