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


def caster_table(points: np.ndarray, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The predicate's operands for triangles ``indices`` ``(C, 3)`` of ``points`` ``(V, 3)``.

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
