"""HPC's shadow volumes of a triangle and a set of light samples, and the per-triangle set-up.

See :mod:`warpshadow.hpc` for the method. Every volume is built in float64, positive inside, and
every decision taken with it keeps a margin (``MARGIN_REL``) far above its rounding.

On the CPU two of the cast's tests run in clang vector types inside native snippets (Warp writes
scalar code): :func:`proj_bounds` over a box's eight corners at once (``SIMD_BOUNDS``) and
:func:`classify` over a volume's four planes at once (``SIMD_CLASSIFY``); both give the scalar
functions' bits (tests compare them on random and tie inputs). Measured (locked A/B runs, separate
processes, wall medians of 3; the shared machine's noise is about 10%): the bounds 1.06-1.10x on
the bunny, within the noise on the city and the Cornell box; the planes 1.0-1.2x on the bunny,
city and Cornell box, within the noise on the blobs. Not kept: a point's four planes at once in
:func:`_point_in` (0.84-1.0x in one such run).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ..geom import to_f64
from ..lights import DiskLight, Light, PointLight, RectLight

wp.set_module_options({"enable_backward": False})

#: Margin of every cull and whole-node decision, as a fraction of the extent of the receivers and
#: the light (and of their coordinates' size); the float64 volumes round at about 1e-15 of it.
MARGIN_REL = 1e-8
#: Light samples closer than this fraction of the extent to a triangle's plane get no volumes
#: (the planes through them and an edge would round at the margin's scale): the receivers decide.
NEAR_REL = 1e-6
#: Triangles whose normal (twice their area) is at most this fraction of their longest edge
#: squared get no volumes (their planes' directions would round): only the projection test culls
#: them, and the predicate decides.
SLIVER_REL = 1e-9
_FAR = 1.0e300
_HAS_POS, _HAS_NEG, _HAS_NEAR = 1, 2, 4  # which sides of a triangle's plane hold samples
_OUT, _PARTIAL, _IN = 0, 1, 2



# --- device structures ----------------------------------------------------------------------------



@wp.struct
class Volume:
    """A shadow volume of one triangle and a set of light points (see the module docstring).
    ``kind`` 0: the points straddle the triangle's plane, nothing can be culled with it."""

    t: wp.vec4d
    p0: wp.vec4d
    p1: wp.vec4d
    p2: wp.vec4d
    u0: wp.vec4d
    u1: wp.vec4d
    u2: wp.vec4d
    kind: int



@wp.struct
class LightSet:
    points: wp.array[wp.vec3]  # the samples, as the predicate takes them
    points64: wp.array[wp.vec3d]
    corners: wp.array[wp.vec3d]  # 8 per group, then 8 for the whole light
    groups: int
    count: int
    low: wp.float64  # HpcConfig.low_fraction
    near: wp.float64  # samples closer than this to a triangle's plane get no volume (NEAR_REL)
    origin: wp.vec3d  # the light's frame: its centre, and rows e1, e2, n (n off the light's plane)
    frame: wp.mat33d
    rects: wp.array[wp.vec4d]  # per group, then the whole light: umin, umax, vmin, vmax in the frame
    uv: wp.array[wp.vec2d]  # each sample in the frame (the plane's coordinates)
    cutoff: int  # HpcConfig.sample_cutoff
    direct: int  # HpcConfig.sample_direct
    point_keep: wp.float64  # HpcConfig.point_candidates
    point_per: wp.float64  # HpcConfig.point_receivers
    thick: wp.float64  # the samples' largest distance from the light's plane (float32 rounding)
    box_lo: wp.vec3d  # the world box of the samples
    box_hi: wp.vec3d


@wp.struct
class Tris:
    verts: wp.array[wp.vec3]  # sorted vertices, 3 per triangle (the caster table's rows)
    nhat: wp.array[wp.vec3d]
    status: wp.array[wp.int32]  # 0 never blocks, 1 volumes, 2 sliver: predicate only
    sides: wp.array[wp.int32]  # which sides of the plane hold samples (_HAS_POS, _HAS_NEG, _HAS_NEAR)
    local: wp.array[wp.vec3d]  # the vertices in the light's frame
    hmax: wp.array[wp.float64]  # the triangle's largest height over the light's plane
    pos: wp.array[Volume]  # against the whole light's part on the side of the normal
    neg: wp.array[Volume]  # and on the other side
    small: wp.array[wp.int32]  # 1: cast sample by sample below the whole light's volumes
    count: int
    order: wp.array[wp.int32]  # the triangles left after set-up, cluster by cluster
    clusters: wp.array[wp.vec2i]  # each cluster's range of ``order``
    cbox: wp.array[wp.vec3d]  # per cluster: world box lo, hi, then the box in the light's frame lo, hi



# --- volumes --------------------------------------------------------------------------------------


@wp.func
def _range(pl: wp.vec4d, lo: wp.vec3d, hi: wp.vec3d) -> wp.vec2d:
    """Least and greatest value of plane ``pl`` over the box ``[lo, hi]``."""
    half = wp.float64(0.5)
    c = (lo + hi) * half
    h = (hi - lo) * half
    v = pl[0] * c[0] + pl[1] * c[1] + pl[2] * c[2] + pl[3]
    r = wp.abs(pl[0]) * h[0] + wp.abs(pl[1]) * h[1] + wp.abs(pl[2]) * h[2]
    return wp.vec2d(v - r, v + r)


@wp.func
def _plane(n: wp.vec3d, p: wp.vec3d) -> wp.vec4d:
    return wp.vec4d(n[0], n[1], n[2], -wp.dot(n, p))


@wp.func
def _ratio(q: wp.vec3d, u: wp.vec3d, nl: wp.vec3d, r: wp.vec2d) -> wp.vec2d:
    x = wp.dot(q, u) / wp.dot(q, nl)
    return wp.vec2d(wp.min(r[0], x), wp.max(r[1], x))


@wp.func
def _edge_planes(p0: wp.vec3d, p1: wp.vec3d, w: wp.vec3d, nl: wp.vec3d, pts: wp.array[wp.vec3d], first: int,
                 a: wp.vec3d, level: wp.float64):
    """Penumbra and umbra planes through edge ``p0 p1`` (third vertex ``w``, unit normal ``nl``
    towards the points) over the points' part at least ``level`` beyond the triangle's plane (through
    ``a``) of the box with corners ``pts[first:first+8]``: its corners there, and where its edges
    cross that level. In the plane across the edge a point ``(x, y)`` (``x`` towards ``w``, ``y >= level``) gives the
    plane of normal ``u - (x / y) nl``; the largest ratio is the widest wedge behind the triangle,
    the smallest the narrowest, both at vertices of that convex part."""
    d = wp.normalize(p1 - p0)
    u = wp.normalize(wp.cross(nl, d))
    if wp.dot(u, w - p0) < wp.float64(0.0):
        u = -u
    r = wp.vec2d(wp.float64(_FAR), wp.float64(-_FAR))
    for k in range(8):
        pk = pts[first + k]
        yk = wp.dot(nl, pk - a)
        if yk >= level:
            r = _ratio(pk - p0, u, nl, r)
        for axis in range(3):
            k2 = k ^ (1 << axis)
            if k2 > k:
                pk2 = pts[first + k2]
                y2 = wp.dot(nl, pk2 - a)
                if (yk - level) * (y2 - level) < wp.float64(0.0):
                    q = pk + (pk2 - pk) * ((level - yk) / (y2 - yk))
                    r = _ratio(q - p0, u, nl, r)
    one = wp.float64(1.0)
    wide = (u - nl * r[1]) / wp.sqrt(one + r[1] * r[1])
    narrow = (u - nl * r[0]) / wp.sqrt(one + r[0] * r[0])
    return _plane(wide, p0), _plane(narrow, p0)


@wp.func
def build_side(a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, nhat: wp.vec3d, pts: wp.array[wp.vec3d], first: int,
               side: wp.float64, level: wp.float64) -> Volume:
    """The volume of triangle ``a b c`` (unit normal ``nhat``) and the part of the box with corners
    ``pts[first:first+8]`` at least ``level`` on the ``side`` of its plane; ``kind`` 0 when there is
    no such part."""
    vol = Volume()
    vol.kind = 0
    nl = nhat * side
    reach = wp.float64(-_FAR)
    for k in range(first, first + 8):
        reach = wp.max(reach, wp.dot(nl, pts[k] - a))
    if reach < level:
        return vol
    vol.t = _plane(nl, a)
    p0, u0 = _edge_planes(a, b, c, nl, pts, first, a, level)
    p1, u1 = _edge_planes(b, c, a, nl, pts, first, a, level)
    p2, u2 = _edge_planes(a, c, b, nl, pts, first, a, level)
    vol.p0 = p0
    vol.u0 = u0
    vol.p1 = p1
    vol.u1 = u1
    vol.p2 = p2
    vol.u2 = u2
    vol.kind = 1
    return vol


_OUT, _PARTIAL, _IN = 0, 1, 2



@wp.func
def _edge_step(pl: wp.vec4d, bit: int, lo: wp.vec3d, hi: wp.vec3d, inside: int, m: wp.float64) -> wp.vec2i:
    if (inside & bit) != 0:
        return wp.vec2i(_PARTIAL, inside)
    r = _range(pl, lo, hi)
    if r[1] < -m:
        return wp.vec2i(_OUT, inside)
    if r[0] > m:
        return wp.vec2i(_PARTIAL, inside | bit)
    return wp.vec2i(_PARTIAL, inside)


#: Whether :func:`classify` evaluates a volume's four planes at once in 4-wide float64 vectors on
#: the CPU (:func:`_classify_lanes`); the scalar steps (:func:`classify_scalar`) otherwise.
SIMD_CLASSIFY = True

_CLASSIFY_SNIPPET = """
{
#pragma clang fp contract(off)
    const double half = 0.5;
    const double c0 = (lo[0] + hi[0]) * half, c1 = (lo[1] + hi[1]) * half, c2 = (lo[2] + hi[2]) * half;
    const double h0 = (hi[0] - lo[0]) * half, h1 = (hi[1] - lo[1]) * half, h2 = (hi[2] - lo[2]) * half;
    const double nm = -m;
    double rl[4], rh[4];
#if defined(__CUDA_ARCH__)
    const wp::vec4d pl[4] = {vol.t, vol.p0, vol.p1, vol.p2};
    for (int e = 0; e < 4; ++e) {
        double v = pl[e][0] * c0 + pl[e][1] * c1;
        v = v + pl[e][2] * c2;
        v = v + pl[e][3];
        double r = fabs(pl[e][0]) * h0 + fabs(pl[e][1]) * h1;
        r = r + fabs(pl[e][2]) * h2;
        rl[e] = v - r;
        rh[e] = v + r;
    }
#else
    typedef double d4 __attribute__((ext_vector_type(4)));
    typedef long long l4 __attribute__((ext_vector_type(4)));
    const l4 bits = 0x7fffffffffffffffLL;
    d4 a0 = {vol.t[0], vol.p0[0], vol.p1[0], vol.p2[0]};
    d4 a1 = {vol.t[1], vol.p0[1], vol.p1[1], vol.p2[1]};
    d4 a2 = {vol.t[2], vol.p0[2], vol.p1[2], vol.p2[2]};
    d4 a3 = {vol.t[3], vol.p0[3], vol.p1[3], vol.p2[3]};
    d4 x = a0 * c0, y = a1 * c1;
    d4 v = x + y;
    y = a2 * c2;
    v = v + y;
    v = v + a3;
    x = (d4)((l4)a0 & bits) * h0;
    y = (d4)((l4)a1 & bits) * h1;
    d4 r = x + y;
    y = (d4)((l4)a2 & bits) * h2;
    r = r + y;
    d4 vl = v - r, vh = v + r;
    __builtin_memcpy(rl, &vl, 32);
    __builtin_memcpy(rh, &vh, 32);
#endif
    if ((inside & 1) == 0) {
        if (rl[0] > m)
            return wp::vec2i(0, inside);
        if (rh[0] < nm)
            inside |= 1;
    }
    for (int e = 1; e < 4; ++e) {
        const int bit = 1 << e;
        if ((inside & bit) != 0)
            continue;
        if (rh[e] < nm)
            return wp::vec2i(0, inside);
        if (rl[e] > m)
            inside |= bit;
    }
    if (inside == 15 && umbra != 0) {
        const wp::vec4d ul[3] = {vol.u0, vol.u1, vol.u2};
        int in = 1;
        for (int e = 0; e < 3; ++e) {
            double v = ul[e][0] * c0 + ul[e][1] * c1;
            v = v + ul[e][2] * c2;
            v = v + ul[e][3];
            double r = fabs(ul[e][0]) * h0 + fabs(ul[e][1]) * h1;
            r = r + fabs(ul[e][2]) * h2;
            in &= (v - r) > m;
        }
        if (in)
            return wp::vec2i(2, inside);
    }
    return wp::vec2i(1, inside);
}
"""


@wp.func_native(_CLASSIFY_SNIPPET)
def _classify_lanes(vol: Volume, lo: wp.vec3d, hi: wp.vec3d, inside: int, m: wp.float64, umbra: int) -> wp.vec2i:
    """:func:`classify_scalar`'s answer with the ranges of the volume's plane ``t`` and its three
    penumbra planes over the box computed at once, one plane a lane of 4-wide float64 vectors, each
    lane the scalar :func:`_range`'s operations in its order (no contraction into FMAs, ``|x|`` by
    clearing the sign bit); then the same steps on them, in the same order, as the scalar code
    (which leaves out the planes it does not need: computing them changes no answer). The scalar
    ranges where compiled for CUDA."""
    ...


@wp.func
def classify_scalar(vol: Volume, lo: wp.vec3d, hi: wp.vec3d, inside: int, m: wp.float64, umbra: int) -> wp.vec2i:
    """(OUT, PARTIAL or IN; the planes the box is inside of: bit 0 the far side of ``t``, bits 1-3
    the penumbra planes). Planes set in ``inside`` on entry are not evaluated again."""
    if (inside & 1) == 0:
        r = _range(vol.t, lo, hi)
        if r[0] > m:
            return wp.vec2i(_OUT, inside)
        if r[1] < -m:
            inside = inside | 1
    s = _edge_step(vol.p0, 2, lo, hi, inside, m)
    if s[0] == _OUT:
        return s
    s = _edge_step(vol.p1, 4, lo, hi, s[1], m)
    if s[0] == _OUT:
        return s
    s = _edge_step(vol.p2, 8, lo, hi, s[1], m)
    if s[0] == _OUT:
        return s
    inside = s[1]
    if inside == 15 and umbra != 0:
        if _range(vol.u0, lo, hi)[0] > m and _range(vol.u1, lo, hi)[0] > m and _range(vol.u2, lo, hi)[0] > m:
            return wp.vec2i(_IN, inside)
    return wp.vec2i(_PARTIAL, inside)



@wp.func
def classify(vol: Volume, lo: wp.vec3d, hi: wp.vec3d, inside: int, m: wp.float64, umbra: int) -> wp.vec2i:
    """:func:`classify_scalar`'s answer, by :func:`_classify_lanes` where ``SIMD_CLASSIFY``."""
    if wp.static(SIMD_CLASSIFY):
        return _classify_lanes(vol, lo, hi, inside, m, umbra)
    return classify_scalar(vol, lo, hi, inside, m, umbra)


@wp.func
def _hsv_edge(p0: wp.vec3d, p1: wp.vec3d, w: wp.vec3d, l: wp.vec3d) -> wp.vec4d:
    """The plane through edge ``p0 p1`` and the point ``l``, unit normal, positive towards ``w``."""
    n = wp.normalize(wp.cross(p1 - p0, l - p0))
    if wp.dot(n, w - p0) < wp.float64(0.0):
        n = -n
    return _plane(n, p0)



@wp.func
def _box_corner(lo: wp.vec3d, hi: wp.vec3d, k: int) -> wp.vec3d:
    """Corner ``k`` (bits: x, y, z take ``hi``) of the box ``[lo, hi]``."""
    return wp.vec3d(wp.where((k & 1) != 0, hi[0], lo[0]), wp.where((k & 2) != 0, hi[1], lo[1]),
                    wp.where((k & 4) != 0, hi[2], lo[2]))


@wp.func
def _grow_shadow_bounds(b: wp.vec4d, x: wp.vec3d, q: wp.vec3d, thick: wp.float64, m: wp.float64) -> wp.vec4d:
    """The bounds ``b`` (umin, umax, vmin, vmax) on the light's plane grown by ``x`` seen from ``q``
    (both in the light's frame), widened by the light's thickness and the margin ``m``."""
    inv = wp.float64(1.0) / (q[2] - x[2])
    f = q[2] * inv
    # |x - q| bounded by its L1 norm (no square root; the bounds only grow, and they are a cull)
    err = thick * (wp.abs(x[0] - q[0]) + wp.abs(x[1] - q[1]) + wp.abs(x[2] - q[2])) * inv + m
    pu = q[0] + (x[0] - q[0]) * f
    pv = q[1] + (x[1] - q[1]) * f
    return wp.vec4d(wp.min(b[0], pu - err), wp.max(b[1], pu + err), wp.min(b[2], pv - err), wp.max(b[3], pv + err))


#: Whether :func:`proj_bounds` runs its eight corners at once in 8-wide float64 vectors on the CPU
#: (:func:`_proj_bounds_lanes`); the scalar loop (:func:`proj_bounds_scalar`) otherwise.
SIMD_BOUNDS = True

# The loop both bound snippets share: the 8 lanes' points q (in the light's frame) projected through
# the triangle's three corners x0..x2 onto the light's plane, each bound widened by its error bound.
_BOUNDS_LOOP = """    d8 q0, q1, q2;
    __builtin_memcpy(&q0, qa[0], 64);
    __builtin_memcpy(&q1, qa[1], 64);
    __builtin_memcpy(&q2, qa[2], 64);
    const l8 bits = 0x7fffffffffffffffLL;
    d8 umin = far, umax = -far, vmin = far, vmax = -far;
    const wp::vec3d xs[3] = {x0, x1, x2};
    for (int j = 0; j < 3; ++j) {
        const double xx = xs[j][0], xy = xs[j][1], xz = xs[j][2];
        d8 inv = 1.0 / (q2 - xz);
        d8 f = q2 * inv;
        d8 dx = xx - q0, dy = xy - q1, dz = xz - q2;
        d8 s = (d8)((l8)dx & bits) + (d8)((l8)dy & bits);
        s = s + (d8)((l8)dz & bits);
        d8 err = thick * s;
        err = err * inv;
        err = err + m;
        d8 pu = dx * f;
        pu = q0 + pu;
        d8 pv = dy * f;
        pv = q1 + pv;
        d8 t = pu - err;
        umin = umin <= t ? umin : t;
        t = pu + err;
        umax = umax >= t ? umax : t;
        t = pv - err;
        vmin = vmin <= t ? vmin : t;
        t = pv + err;
        vmax = vmax >= t ? vmax : t;
    }
"""

#: C++ of the scalar (CUDA) branches: the bounds ``b`` (``umin, umax, vmin, vmax``, a ``double[4]``
#: or a ``wp::vec4d``) grown by the shadow of the triangle ``x0, x1, x2`` from the point ``q`` (in
#: the light's frame), widened by ``thick`` and ``m``: :func:`_grow_shadow_bounds`'s operations in
#: its order. The box corners' snippet and the receivers' one both use it.
_GROW_SCALAR = """const wp::vec3d xs[3] = {x0, x1, x2};
for (int j = 0; j < 3; ++j) {
    const wp::vec3d x = xs[j];
    double inv = 1.0 / (q[2] - x[2]);
    double f = q[2] * inv;
    double s = fabs(x[0] - q[0]) + fabs(x[1] - q[1]);
    s = s + fabs(x[2] - q[2]);
    double err = thick * s;
    err = err * inv;
    err = err + m;
    double pu = (x[0] - q[0]) * f;
    pu = q[0] + pu;
    double pv = (x[1] - q[1]) * f;
    pv = q[1] + pv;
    b[0] = wp::min(b[0], pu - err); b[1] = wp::max(b[1], pu + err);
    b[2] = wp::min(b[2], pv - err); b[3] = wp::max(b[3], pv + err);
}
"""


_PROJ_SNIPPET = """
{
#pragma clang fp contract(off)
    const double far = 1.0e300;
#if defined(__CUDA_ARCH__)
    wp::vec4d b(far, -far, far, -far);
    for (int k = 0; k < 8; ++k) {
        wp::vec3d p((k & 1) ? hi[0] : lo[0], (k & 2) ? hi[1] : lo[1], (k & 4) ? hi[2] : lo[2]);
        wp::vec3d q = wp::mul(frame, wp::sub(p, origin));
        if (q[2] <= top)
            return wp::vec4d(-far, far, -far, far);
""" + _GROW_SCALAR + """    }
    return b;
#else
    typedef double d8 __attribute__((ext_vector_type(8)));
    typedef long long l8 __attribute__((ext_vector_type(8)));
    double qa[3][8];
    int whole = 0;
    for (int k = 0; k < 8; ++k) {
        wp::vec3d p((k & 1) ? hi[0] : lo[0], (k & 2) ? hi[1] : lo[1], (k & 4) ? hi[2] : lo[2]);
        wp::vec3d q = wp::mul(frame, wp::sub(p, origin));
        whole |= q[2] <= top;
        qa[0][k] = q[0];
        qa[1][k] = q[1];
        qa[2][k] = q[2];
    }
    if (whole)
        return wp::vec4d(-far, far, -far, far);
""" + _BOUNDS_LOOP + """    wp::vec4d b(umin[0], umax[0], vmin[0], vmax[0]);
    for (int k = 1; k < 8; ++k) {
        b[0] = b[0] <= umin[k] ? b[0] : umin[k];
        b[1] = b[1] >= umax[k] ? b[1] : umax[k];
        b[2] = b[2] <= vmin[k] ? b[2] : vmin[k];
        b[3] = b[3] >= vmax[k] ? b[3] : vmax[k];
    }
    return b;
#endif
}
"""


@wp.func_native(_PROJ_SNIPPET)
def _proj_bounds_lanes(lo: wp.vec3d, hi: wp.vec3d, x0: wp.vec3d, x1: wp.vec3d, x2: wp.vec3d, top: wp.float64,
                       frame: wp.mat33d, origin: wp.vec3d, thick: wp.float64, m: wp.float64) -> wp.vec4d:
    """:func:`proj_bounds_scalar`'s bounds from its arguments: the box's eight corners taken to the
    light's frame one by one with the same code, then the three vertices seen from all eight at
    once, lane ``k`` corner ``k``, each lane the scalar loop's operations in its order (no
    contraction into FMAs, ``|x|`` by clearing the sign bit); the four bounds are the least and
    greatest of the same 24 values, ties kept as ``wp.min`` / ``wp.max`` keep them (the first in the
    scalar loop's order, corner by corner), so the same bits, signs of zero included (none is NaN:
    every corner is farther from the light's plane than the triangle, or the whole plane is
    returned first). The scalar loop where compiled for CUDA."""
    ...


@wp.func
def proj_bounds_scalar(lo: wp.vec3d, hi: wp.vec3d, t: int, tris: Tris, light: LightSet, m: wp.float64) -> wp.vec4d:
    """Bounds (umin, umax, vmin, vmax) on the light's plane, with the margin, of the light points
    a segment from the box ``[lo, hi]`` through the triangle can reach: for a box wholly farther
    from that plane than the triangle, the triangle seen from any point of the box covers a part
    of the plane inside the 2D bounds of its vertices projected from the box's corners (central
    projection keeps convex hulls, and nothing of the triangle reaches the plane through the corner
    parallel to the light's). The whole plane when the box is not that far."""
    top = tris.hmax[t] + m
    far = wp.float64(_FAR)
    b = wp.vec4d(far, -far, far, -far)
    for k in range(8):
        p = _box_corner(lo, hi, k)
        q = light.frame * (p - light.origin)
        if q[2] <= top:
            return wp.vec4d(-far, far, -far, far)
        for i in range(3):
            x = tris.local[3 * t + i]
            b = _grow_shadow_bounds(b, x, q, light.thick, m)
    return b


@wp.func
def proj_bounds(lo: wp.vec3d, hi: wp.vec3d, t: int, tris: Tris, light: LightSet, m: wp.float64) -> wp.vec4d:
    """:func:`proj_bounds_scalar`'s bounds, by :func:`_proj_bounds_lanes` where ``SIMD_BOUNDS``."""
    if wp.static(SIMD_BOUNDS):
        return _proj_bounds_lanes(lo, hi, tris.local[3 * t], tris.local[3 * t + 1], tris.local[3 * t + 2],
                                  tris.hmax[t] + m, light.frame, light.origin, light.thick, m)
    return proj_bounds_scalar(lo, hi, t, tris, light, m)


@wp.func
def point_bounds(p: wp.vec3d, t: int, tris: Tris, light: LightSet, m: wp.float64) -> wp.vec4d:
    """:func:`proj_bounds_scalar` of the box ``[p, p]``, from its one corner: the same operations
    on the same operands (its eight corners are ``p``, and the least and greatest of eight equal
    values are that value), so the same bounds, with a third of :func:`proj_bounds`'s work."""
    top = tris.hmax[t] + m
    far = wp.float64(_FAR)
    q = light.frame * (p - light.origin)
    if q[2] <= top:
        return wp.vec4d(-far, far, -far, far)
    b = wp.vec4d(far, -far, far, -far)
    for i in range(3):
        b = _grow_shadow_bounds(b, tris.local[3 * t + i], q, light.thick, m)
    return b


#: A receiver's :func:`point_bounds`, eight receivers at a time (:func:`point_bounds_lanes`):
#: lane ``k`` of each quarter, umin, umax, vmin, vmax.
Bounds8 = wp.types.vector(length=32, dtype=wp.float64)
Index8 = wp.types.vector(length=8, dtype=wp.int32)

_POINTS_SNIPPET = """
{
#pragma clang fp contract(off)
    const double far = 1.0e300;
    const float* P = (const float*)wp::address(positions, 0);
    wp::vec_t<32, double> out;
#if defined(__CUDA_ARCH__)
    for (int k = 0; k < n; ++k) {
        const int i = idx[k];
        wp::vec3d p((double)P[3 * i], (double)P[3 * i + 1], (double)P[3 * i + 2]);
        wp::vec3d q = wp::mul(frame, wp::sub(p, origin));
        double b[4] = {far, -far, far, -far};
        if (q[2] <= top) {
            b[0] = -far; b[1] = far; b[2] = -far; b[3] = far;
        } else {
""" + _GROW_SCALAR + """        }
        out[k] = b[0]; out[8 + k] = b[1]; out[16 + k] = b[2]; out[24 + k] = b[3];
    }
    return out;
#else
    typedef double d8 __attribute__((ext_vector_type(8)));
    typedef long long l8 __attribute__((ext_vector_type(8)));
    double qa[3][8];
    int whole[8];
    for (int k = 0; k < 8; ++k) {
        const int i = idx[k < n ? k : n - 1];  // past the last receiver: that one again
        wp::vec3d p((double)P[3 * i], (double)P[3 * i + 1], (double)P[3 * i + 2]);
        wp::vec3d q = wp::mul(frame, wp::sub(p, origin));
        whole[k] = q[2] <= top;
        qa[0][k] = q[0];
        qa[1][k] = q[1];
        qa[2][k] = q[2];
    }
""" + _BOUNDS_LOOP + """    for (int k = 0; k < 8; ++k) {
        out[k] = whole[k] ? -far : umin[k];
        out[8 + k] = whole[k] ? far : umax[k];
        out[16 + k] = whole[k] ? -far : vmin[k];
        out[24 + k] = whole[k] ? far : vmax[k];
    }
    return out;
#endif
}
"""


@wp.func_native(_POINTS_SNIPPET)
def _point_bounds_lanes(positions: wp.array[wp.vec3], idx: Index8, n: int, x0: wp.vec3d, x1: wp.vec3d, x2: wp.vec3d,
                        top: wp.float64, frame: wp.mat33d, origin: wp.vec3d, thick: wp.float64,
                        m: wp.float64) -> Bounds8:
    """:func:`point_bounds` of the receivers ``positions[idx[k]]``, ``k < n <= 8``, eight at once
    in 8-wide float64 vectors (lane ``k`` receiver ``k``; lanes past ``n`` repeat the last): each
    receiver taken to the light's frame with the scalar code's ``frame * (p - origin)``, then the
    three vertices seen from it by :func:`_grow_shadow_bounds`'s operations in its order (no
    contraction into FMAs, ``|x|`` by clearing the sign bit, ``wp.min`` / ``wp.max``'s tie rule),
    so the same bits; the whole plane where the receiver is not farther from the light's plane than
    the triangle. Receiver by receiver where compiled for CUDA."""
    ...


@wp.func
def point_bounds_lanes(positions: wp.array[wp.vec3], idx: Index8, n: int, t: int, tris: Tris, light: LightSet,
                       m: wp.float64) -> Bounds8:
    """:func:`point_bounds` of ``to_f64(positions[idx[k]])`` for ``k < n``, by :func:`_point_bounds_lanes`."""
    return _point_bounds_lanes(positions, idx, n, tris.local[3 * t], tris.local[3 * t + 1], tris.local[3 * t + 2],
                               tris.hmax[t] + m, light.frame, light.origin, light.thick, m)


@wp.func
def _rect_misses(b: wp.vec4d, rect: wp.vec4d) -> bool:
    return b[1] < rect[0] or b[0] > rect[1] or b[3] < rect[2] or b[2] > rect[3]


@wp.func
def proj_out(lo: wp.vec3d, hi: wp.vec3d, t: int, tris: Tris, light: LightSet, rect: wp.vec4d, m: wp.float64) -> bool:
    """Whether no segment from the box ``[lo, hi]`` to a sample inside ``rect`` meets the triangle,
    seen on the light's plane (:func:`proj_bounds`); False when the box is not wholly farther from
    that plane than the triangle."""
    return _rect_misses(proj_bounds(lo, hi, t, tris, light, m), rect)


@wp.func
def cluster_out(lo: wp.vec3d, hi: wp.vec3d, c: int, tris: Tris, light: LightSet, m: wp.float64) -> bool:
    """Whether no segment from the box ``[lo, hi]`` to a sample meets the box of cluster ``c``, so
    none meets a triangle of it. Two tests: the cluster's box misses the box of the receivers' box
    and the light (which holds every such segment); or, for a receiver box wholly farther from the
    light's plane than the cluster, :func:`proj_out`'s projection applied to the corners of the
    cluster's box in the light's frame (a central projection maps a box to the hull of its corners'
    images) misses the light's rectangle."""
    clo = tris.cbox[4 * c]
    chi = tris.cbox[4 * c + 1]
    for i in range(3):
        if clo[i] > wp.max(hi[i], light.box_hi[i]) + m or chi[i] < wp.min(lo[i], light.box_lo[i]) - m:
            return True
    llo = tris.cbox[4 * c + 2]
    lhi = tris.cbox[4 * c + 3]
    top = lhi[2] + m
    rect = light.rects[light.groups]
    far = wp.float64(_FAR)
    b = wp.vec4d(far, -far, far, -far)  # umin, umax, vmin, vmax
    for k in range(8):
        p = _box_corner(lo, hi, k)
        q = light.frame * (p - light.origin)
        if q[2] <= top:
            return False
        for i in range(8):
            x = _box_corner(llo, lhi, i)
            b = _grow_shadow_bounds(b, x, q, light.thick, m)
    return b[1] < rect[0] or b[0] > rect[1] or b[3] < rect[2] or b[2] > rect[3]


@wp.func
def _point_out(pl: wp.vec4d, p: wp.vec3d, m: wp.float64) -> bool:
    return pl[0] * p[0] + pl[1] * p[1] + pl[2] * p[2] + pl[3] < -m


@wp.func
def _point_in(vol: Volume, p: wp.vec3d, m: wp.float64) -> bool:
    """Whether ``p`` may lie in ``vol``: beyond its triangle's plane and inside its penumbra planes,
    up to the margin."""
    return not (-vol.t[0] * p[0] - vol.t[1] * p[1] - vol.t[2] * p[2] - vol.t[3] < -m or _point_out(vol.p0, p, m)
                or _point_out(vol.p1, p, m) or _point_out(vol.p2, p, m))



@wp.func
def _sides_of_box(nh: wp.vec3d, a: wp.vec3d, pts: wp.array[wp.vec3d], first: int, near: wp.float64) -> int:
    """``_HAS_POS`` (``_HAS_NEG``) when every corner of the box ``pts[first:first+8]`` (which holds
    every sample, padded) is more than twice ``near`` beyond (short of) the plane of unit normal
    ``nh`` through ``a``, so every sample is more than ``near`` from it on that side; else 0. Why
    twice: the plane's value at a sample is at least its least value at a corner, and the two
    computed values differ from the exact ones by rounding of about 1e-15 of the coordinates'
    size, far below ``near`` (``NEAR_REL`` of it). The sample-by-sample loop it stands in for was
    two thirds of the set-up kernel at M = 256 (the Cornell box's 3,096 triangles: 1.5 of 2.2 ms)."""
    lo = wp.float64(_FAR)
    hi = wp.float64(-_FAR)
    for k in range(first, first + 8):
        v = wp.dot(nh, pts[k] - a)
        lo = wp.min(lo, v)
        hi = wp.max(hi, v)
    two = wp.float64(2.0) * near
    if lo > two:
        return _HAS_POS
    if hi < -two:
        return _HAS_NEG
    return 0


@wp.kernel(enable_backward=False)
def setup_kernel(base: int, verts: wp.array[wp.vec3], light: LightSet, m: wp.float64, sliver: wp.float64,
                 nhat: wp.array[wp.vec3d], status: wp.array[wp.int32], sides: wp.array[wp.int32],
                 pos: wp.array[Volume], neg: wp.array[Volume], local: wp.array[wp.vec3d], hmax: wp.array[wp.float64]):
    """Per triangle: its unit normal, whether it can block at all, on which sides of its plane the
    samples lie, and its volumes against the whole light."""
    t = base + wp.tid()
    a = to_f64(verts[3 * t])
    b = to_f64(verts[3 * t + 1])
    c = to_f64(verts[3 * t + 2])
    la = light.frame * (a - light.origin)
    lb = light.frame * (b - light.origin)
    lc = light.frame * (c - light.origin)
    local[3 * t] = la
    local[3 * t + 1] = lb
    local[3 * t + 2] = lc
    hmax[t] = wp.max(wp.max(la[2], lb[2]), lc[2])
    n = wp.cross(b - a, c - a)  # the predicate's normal: exactly zero means it never blocks
    ln = wp.length(n)
    empty = Volume()
    empty.kind = 0
    pos[t] = empty
    neg[t] = empty
    sides[t] = 0
    if ln == wp.float64(0.0):
        status[t] = 0
        return
    e = wp.max(wp.max(wp.length(b - a), wp.length(c - b)), wp.length(c - a))
    nh = n / ln
    nhat[t] = nh
    if ln <= sliver * e * e:
        status[t] = 2
        return
    status[t] = 1
    first = 8 * light.groups
    flags = _sides_of_box(nh, a, light.corners, first, light.near)
    if flags == 0:  # the plane passes near the light's box: sample by sample
        for j in range(light.count):
            v = wp.dot(nh, light.points64[j] - a)
            if v > light.near:
                flags = flags | _HAS_POS
            elif v < -light.near:
                flags = flags | _HAS_NEG
            else:
                flags = flags | _HAS_NEAR
    sides[t] = flags
    if (flags & _HAS_POS) != 0:
        pos[t] = build_side(a, b, c, nh, light.corners, first, wp.float64(1.0), light.near)
    if (flags & _HAS_NEG) != 0:
        neg[t] = build_side(a, b, c, nh, light.corners, first, wp.float64(-1.0), light.near)



@wp.kernel(enable_backward=False)
def drop_missing_kernel(base: int, tris: Tris, light: LightSet, lo: wp.vec3d, hi: wp.vec3d, m: wp.float64,
                        small_len: wp.float64):
    """After :func:`setup_kernel`: triangles whose whole-light volumes or projection miss the box of
    every receiver never block one (status 0); the others are marked small (cast sample by sample)
    where ``small_len`` (``HpcConfig.small_edge`` times the light's diameter) says so, below."""
    t = base + wp.tid()
    if tris.status[t] == 0:
        return
    if proj_out(lo, hi, t, tris, light, light.rects[light.groups], m):
        tris.status[t] = 0
        return
    sides = tris.sides[t]
    if tris.status[t] == 1 and (sides & _HAS_NEAR) == 0:
        out = True
        if (sides & _HAS_POS) != 0 and classify(tris.pos[t], lo, hi, 0, m, 0)[0] != _OUT:
            out = False
        if (sides & _HAS_NEG) != 0 and classify(tris.neg[t], lo, hi, 0, m, 0)[0] != _OUT:
            out = False
        if out:
            tris.status[t] = 0
            return
    a = to_f64(tris.verts[3 * t])
    b = to_f64(tris.verts[3 * t + 1])
    c = to_f64(tris.verts[3 * t + 2])
    # small: the light's spread of the penumbra (its size times d_r / d_l) is well above the
    # triangle's own hard shadow (its size times (d_l + d_r) / d_l), d_r taken to the nearest
    # point of the receivers' box
    e = wp.max(wp.max(wp.length(b - a), wp.length(c - b)), wp.length(c - a))
    cen = (a + b + c) / wp.float64(3.0)
    d_l = wp.length(cen - light.origin)
    d_r = wp.length(cen - wp.min(wp.max(cen, lo), hi))
    tris.small[t] = wp.where(e * (d_l + d_r) < small_len * d_r, 1, 0)


# --- host -----------------------------------------------------------------------------------------


def _light_set(light: Light, samples: int, seed: int, low: float, toward: np.ndarray,
               device: str) -> tuple[LightSet, np.ndarray]:
    """The samples, their groups' boxes and rectangles in the light's frame (for a point light,
    a frame whose normal points ``toward`` the receivers)."""
    if isinstance(light, PointLight):  # spot lights too: the cone limits emission, not visibility
        pts = light.sample_points(1, seed).astype(np.float32)
    elif isinstance(light, (RectLight, DiskLight)):
        pts = light.sample_points(samples, seed).astype(np.float32)
    else:
        raise ValueError(f"hpc takes point, spot, rect and disk lights, not {type(light).__name__} "
                         "(use method='raycast'; 'afsm' for a directional light)")
    m = len(pts)
    groups = -(-m // 32)
    p64 = pts.astype(np.float64)
    if isinstance(light, PointLight):
        center = p64[0]
        n = toward - center
        n = n / np.linalg.norm(n) if np.linalg.norm(n) > 0 else np.array([0.0, 0.0, 1.0])
    else:
        n = np.asarray(light.normal, dtype=np.float64)
        center = np.asarray(light.center, dtype=np.float64)
    e1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    frame = np.stack([e1, np.cross(n, e1), n])
    local = (p64 - center) @ frame.T
    pick = np.array([[(k >> 0) & 1, (k >> 1) & 1, (k >> 2) & 1] for k in range(8)])
    corners, rects = [], []
    tiny = 1e-12 * (1.0 + np.abs(local).max())
    for lo_i, hi_i in [(32 * g, min(m, 32 * g + 32)) for g in range(groups)] + [(0, m)]:
        lo = local[lo_i:hi_i].min(axis=0) - tiny
        hi = local[lo_i:hi_i].max(axis=0) + tiny
        corners.append(center + np.where(pick, hi, lo) @ frame)
        rects.append([lo[0], hi[0], lo[1], hi[1]])
    ls = LightSet()
    ls.points = wp.array(pts, dtype=wp.vec3, device=device)
    ls.points64 = wp.array(p64, dtype=wp.vec3d, device=device)
    ls.corners = wp.array(np.concatenate(corners), dtype=wp.vec3d, device=device)
    ls.groups, ls.count = groups, m
    ls.low = wp.float64(low)
    ls.near = wp.float64(0.0)  # set with the margin, once the extent is known
    ls.origin = wp.vec3d(*center)
    ls.frame = wp.mat33d(*frame.ravel())
    ls.rects = wp.array(np.asarray(rects), dtype=wp.vec4d, device=device)
    ls.cutoff = 0  # set from the config by hpc()
    ls.direct = 0
    ls.point_keep = wp.float64(0.0)
    ls.point_per = wp.float64(0.0)
    ls.uv = wp.array(np.ascontiguousarray(local[:, :2]), dtype=wp.vec2d, device=device)
    ls.thick = wp.float64(float(np.abs(local[:, 2]).max()) + tiny)
    ls.box_lo = wp.vec3d(*p64.min(axis=0))
    ls.box_hi = wp.vec3d(*p64.max(axis=0))
    return ls, pts

