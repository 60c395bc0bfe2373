"""A run of 16 light samples against an edge's region in vectors (clang's vector extensions in a
native snippet: Warp's code generator writes scalar code), for :func:`.regions.make_over_samples`.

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

__all__ = ["run16", "run16_one"]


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
