"""The one visibility predicate, as ``@wp.func`` building blocks every method shares.

Light sample ``l`` is visible from receiver ``p`` iff no caster triangle meets the open segment
``(p, l)`` (for a light at infinity, the open ray from ``p`` towards it). For triangle ``(a, b, c)``
this is decided by signs of plane values:

- the triangle plane: ``p`` and ``l`` strictly on opposite sides (a receiver or a light *on* the
  plane is not blocked by it: the segment is open);
- the three edge planes through the light (point light: through ``l`` and the edge; directional:
  through the edge, parallel to the light direction): ``p`` strictly inside all three, with the
  same sign.

Arithmetic. The inputs are float32; every plane value is computed in float64 from them, where the
differences and products of float32 numbers are nearly exact. So the predicate is the geometry to
about 1e-12 of the scene's size: a triangle it accepts truly meets the segment, and every method
may find its candidates geometrically (boxes, frusta, image-plane polygons, all with margins far
above that) and still agree bit for bit. In float32 it would not be: the plane through a distant
light and a small triangle's edge carries errors larger than the triangle near it.

Operands. Each caster enters as a row of the caster table (:func:`caster_table`): its vertices
sorted lexicographically, ``v0 < v1 < v2``. The predicate is defined on that form, and every method
reads the same table.

Watertightness. An edge's plane is always built from its endpoints in sorted order, so two
triangles sharing an edge compute exactly the same edge value. A value of exactly zero (the segment
through the edge itself) is given to the triangle whose interior lies on the side of the edge's
positive normal when the triangle is taken in sorted order, so a segment through a shared edge of
a surface that does not fold over as seen from the light is blocked exactly once. Segments through
a vertex, and edges on a silhouette as seen from the light, are measure-zero ties left to the
arithmetic.
"""

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func
def to_f64(v: wp.vec3) -> wp.vec3d:
    return wp.vec3d(wp.float64(v[0]), wp.float64(v[1]), wp.float64(v[2]))


@wp.func
def edge_value_point(l: wp.vec3d, lo: wp.vec3d, hi: wp.vec3d, p: wp.vec3d) -> wp.float64:
    """Value at ``p`` of the plane through point light ``l`` and the sorted edge ``lo < hi``."""
    return wp.dot(wp.cross(lo - l, hi - l), p - l)


@wp.func
def edge_value_dir(t: wp.vec3d, lo: wp.vec3d, hi: wp.vec3d, p: wp.vec3d) -> wp.float64:
    """Value at ``p`` of the plane through the sorted edge ``lo < hi`` parallel to direction ``t``."""
    return wp.dot(wp.cross(hi - lo, t), p - lo)


@wp.func
def _edge_inside(e: wp.float64, s: wp.float64) -> bool:
    # strictly on the side s, or exactly on the edge plane with the tie going to side s = +1
    return e * s > wp.float64(0.0) or (e == wp.float64(0.0) and s > wp.float64(0.0))


@wp.func
def edges_inside(e01: wp.float64, e12: wp.float64, e02: wp.float64) -> bool:
    """Whether a point with edge values ``e01, e12, e02`` (edges of the sorted triangle) lies strictly
    inside the triangle's shadow cone or prism, on either side, with the shared-edge tie rule.

    Taken in sorted order the triangle's boundary runs v0 -> v1 -> v2 -> v0, so the interior lies on
    the same side of edges 01 and 12 and on the other side of edge 02 (built as v0 -> v2)."""
    one = wp.float64(1.0)
    if _edge_inside(e01, one) and _edge_inside(e12, one) and _edge_inside(e02, -one):
        return True
    return _edge_inside(e01, -one) and _edge_inside(e12, -one) and _edge_inside(e02, one)


@wp.func
def opposite_sides(sp: wp.float64, sl: wp.float64) -> bool:
    """Strictly opposite signs: the open segment crosses the plane."""
    zero = wp.float64(0.0)
    return (sp > zero and sl < zero) or (sp < zero and sl > zero)


@wp.func
def seg_tri_blocked_point(p: wp.vec3, l: wp.vec3, v0: wp.vec3, v1: wp.vec3, v2: wp.vec3) -> bool:
    """Whether the caster with sorted vertices ``v0 < v1 < v2`` meets the open segment from ``p`` to ``l``."""
    a = to_f64(v0)
    b = to_f64(v1)
    c = to_f64(v2)
    pd = to_f64(p)
    ld = to_f64(l)
    n = wp.cross(b - a, c - a)
    if not opposite_sides(wp.dot(n, pd - a), wp.dot(n, ld - a)):
        return False
    return edges_inside(edge_value_point(ld, a, b, pd), edge_value_point(ld, b, c, pd), edge_value_point(ld, a, c, pd))


@wp.func
def seg_tri_blocked_dir(p: wp.vec3, t: wp.vec3, v0: wp.vec3, v1: wp.vec3, v2: wp.vec3) -> bool:
    """Whether the caster with sorted vertices ``v0 < v1 < v2`` meets the open ray from ``p`` towards ``t``."""
    a = to_f64(v0)
    b = to_f64(v1)
    c = to_f64(v2)
    pd = to_f64(p)
    td = to_f64(t)
    n = wp.cross(b - a, c - a)
    if not opposite_sides(wp.dot(n, pd - a), wp.dot(n, td)):
        return False
    return edges_inside(edge_value_dir(td, a, b, pd), edge_value_dir(td, b, c, pd), edge_value_dir(td, a, c, pd))


_NORMAL64_SNIPPET = """
{
#pragma clang fp contract(off)
    const double a0 = b[0], a1 = b[1], a2 = b[2], c0 = c[0], c1 = c[1], c2 = c[2];
    const double o0 = a[0], o1 = a[1], o2 = a[2];
    const double u0 = a0 - o0, u1 = a1 - o1, u2 = a2 - o2;
    const double w0 = c0 - o0, w1 = c1 - o1, w2 = c2 - o2;
    double x = u1 * w2, y = u2 * w0, z = u0 * w1;
    const double tx = u2 * w1, ty = u0 * w2, tz = u1 * w0;
    x = x - tx;
    y = y - ty;
    z = z - tz;
    return wp::vec3((float)x, (float)y, (float)z);
}
"""


@wp.func_native(_NORMAL64_SNIPPET)
def _normal64(a: wp.vec3, b: wp.vec3, c: wp.vec3) -> wp.vec3:
    """``(b - a) x (c - a)`` in float64, each product and difference rounded as ``np.cross`` rounds
    them (``x = u1 * w2 - u2 * w1``, no contraction into FMAs), then once to float32."""
    ...


@wp.func
def _vertex_less(a: wp.vec3, b: wp.vec3) -> bool:
    """``a < b`` lexicographically (NumPy's boolean masks in :func:`caster_table_numpy`)."""
    return a[0] < b[0] or (a[0] == b[0] and (a[1] < b[1] or (a[1] == b[1] and a[2] < b[2])))


@wp.kernel
def _caster_rows_kernel(points: wp.array(dtype=wp.vec3), indices: wp.array2d(dtype=wp.int32),
                        verts: wp.array(dtype=wp.vec3), normals: wp.array(dtype=wp.vec3)):
    """Row ``tid`` of the caster table: gathered, sorted by the same network, its normal."""
    t = wp.tid()
    v0 = points[indices[t, 0]]
    v1 = points[indices[t, 1]]
    v2 = points[indices[t, 2]]
    if _vertex_less(v1, v0):
        s = v0
        v0 = v1
        v1 = s
    if _vertex_less(v2, v1):
        s = v1
        v1 = v2
        v2 = s
    if _vertex_less(v1, v0):
        s = v0
        v0 = v1
        v1 = s
    verts[3 * t] = v0
    verts[3 * t + 1] = v1
    verts[3 * t + 2] = v2
    normals[t] = _normal64(v0, v1, v2)


def caster_table(points: np.ndarray, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The predicate's operands for triangles ``indices`` ``(C, 3)`` of ``points`` ``(V, 3)``.

    Returns:
        ``verts`` ``(C, 3, 3)`` float32, each triangle's vertices sorted lexicographically, and
        ``normals`` ``(C, 3)`` float32, ``(v1 - v0) x (v2 - v0)`` of the sorted vertices, computed in
        float64 and rounded once (for culling decisions with margins; the predicate computes its own).

    A Warp kernel on the CPU, a thread per triangle, bit for bit :func:`caster_table_numpy` (the
    same comparisons, the cross product's roundings; tested).
    """
    points = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
    indices = np.asarray(indices).reshape(-1, 3)
    count = len(indices)
    if count == 0 or indices.min() < 0 or indices.max() >= len(points):
        return caster_table_numpy(points, indices)  # NumPy's negative indices, and its IndexError past the end
    indices = np.ascontiguousarray(indices, dtype=np.int32)
    verts = np.empty((count, 3, 3), np.float32)
    normals = np.empty((count, 3), np.float32)
    wp.launch(_caster_rows_kernel, dim=count, device="cpu",
              inputs=[wp.array(points, dtype=wp.vec3, device="cpu", copy=False),
                      wp.array(indices, dtype=wp.int32, device="cpu", copy=False)],
              outputs=[wp.array(verts.reshape(-1, 3), dtype=wp.vec3, device="cpu", copy=False),
                       wp.array(normals, dtype=wp.vec3, device="cpu", copy=False)])
    return verts, normals


def caster_table_numpy(points: np.ndarray, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`caster_table` in NumPy, the tests' reference (a gather, a sorting network by boolean
    masks, ``np.cross`` in float64); the same arguments and results.

    Returns:
        ``verts`` ``(C, 3, 3)`` float32, each triangle's vertices sorted lexicographically, and
        ``normals`` ``(C, 3)`` float32, ``(v1 - v0) x (v2 - v0)`` of the sorted vertices, computed in
        float64 and rounded once (for culling decisions with margins; the predicate computes its own).
    """
    v = points[indices].astype(np.float32)  # (C, 3, 3)

    def less(a, b):
        eq0, eq1 = a[:, 0] == b[:, 0], a[:, 1] == b[:, 1]
        return (a[:, 0] < b[:, 0]) | (eq0 & ((a[:, 1] < b[:, 1]) | (eq1 & (a[:, 2] < b[:, 2]))))

    for i, j in ((0, 1), (1, 2), (0, 1)):  # a sorting network for three
        swap = less(v[:, j], v[:, i])
        vi = v[swap, i].copy()
        v[swap, i] = v[swap, j]
        v[swap, j] = vi
    w = v.astype(np.float64)
    normals = np.cross(w[:, 1] - w[:, 0], w[:, 2] - w[:, 0]).astype(np.float32)
    return np.ascontiguousarray(v), np.ascontiguousarray(normals)
