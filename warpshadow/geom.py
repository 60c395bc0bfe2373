"""The one visibility predicate, as ``@wp.func`` building blocks every method shares.

Light sample ``l`` is visible from receiver ``p`` iff no caster triangle meets the open segment
``(p, l)`` (for a light at infinity, the open ray from ``p`` towards it). For triangle ``(a, b, c)``
this is decided by signs of plane values, each a dot product with a plane normal:

- the triangle plane, ``n = (b - a) x (c - a)``: ``p`` and ``l`` strictly on opposite sides
  (a receiver or a light *on* the plane is not blocked by it: the segment is open);
- the three edge planes through the light (point light: through ``l`` and the edge; directional:
  through the edge, parallel to the light direction): ``p`` strictly inside all three, with the
  same sign.

Methods that rasterize from the light (AFSM), build per-sample hard shadow volumes (HPC) or cut
by shadow planes (SPSV, SSV) evaluate exactly these functions on exactly these operands, which is
what makes them agree bit for bit with ray casting.

Operands. Each caster enters as a row of the caster table (:func:`caster_table`): its vertices
sorted lexicographically, ``v0 < v1 < v2``, and its plane normal. The predicate is defined on that
form, and every method reads the same table, which is what makes them agree bit for bit.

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
def edge_value_point(l: wp.vec3, lo: wp.vec3, hi: wp.vec3, p: wp.vec3) -> float:
    """Value at ``p`` of the plane through point light ``l`` and the sorted edge ``lo < hi``."""
    return wp.dot(wp.cross(lo - l, hi - l), p - l)


@wp.func
def edge_value_dir(t: wp.vec3, lo: wp.vec3, hi: wp.vec3, p: wp.vec3) -> float:
    """Value at ``p`` of the plane through the sorted edge ``lo < hi`` parallel to direction ``t``."""
    return wp.dot(wp.cross(hi - lo, t), p - lo)


@wp.func
def _edge_inside(e: float, s: float) -> bool:
    # strictly on the side s, or exactly on the edge plane with the tie going to side s = +1
    return e * s > 0.0 or (e == 0.0 and s > 0.0)


@wp.func
def edges_inside(e01: float, e12: float, e02: float) -> bool:
    """Whether a point with edge values ``e01, e12, e02`` (edges of the sorted triangle) lies strictly
    inside the triangle's shadow cone or prism, on either side, with the shared-edge tie rule.

    Taken in sorted order the triangle's boundary runs v0 -> v1 -> v2 -> v0, so the interior lies on
    the same side of edges 01 and 12 and on the other side of edge 02 (built as v0 -> v2)."""
    if _edge_inside(e01, 1.0) and _edge_inside(e12, 1.0) and _edge_inside(e02, -1.0):
        return True
    return _edge_inside(e01, -1.0) and _edge_inside(e12, -1.0) and _edge_inside(e02, 1.0)


@wp.func
def opposite_sides(sp: float, sl: float) -> bool:
    """Strictly opposite signs: the open segment crosses the plane."""
    return (sp > 0.0 and sl < 0.0) or (sp < 0.0 and sl > 0.0)


@wp.func
def seg_tri_blocked_point(p: wp.vec3, l: wp.vec3, v0: wp.vec3, v1: wp.vec3, v2: wp.vec3, n: wp.vec3) -> bool:
    """Whether caster ``(v0, v1, v2, n)`` (a caster-table row) meets the open segment from ``p`` to ``l``."""
    if not opposite_sides(wp.dot(n, p - v0), wp.dot(n, l - v0)):
        return False
    return edges_inside(edge_value_point(l, v0, v1, p), edge_value_point(l, v1, v2, p), edge_value_point(l, v0, v2, p))


@wp.func
def seg_tri_blocked_dir(p: wp.vec3, t: wp.vec3, v0: wp.vec3, v1: wp.vec3, v2: wp.vec3, n: wp.vec3) -> bool:
    """Whether caster ``(v0, v1, v2, n)`` meets the open ray from ``p`` towards direction ``t``."""
    if not opposite_sides(wp.dot(n, p - v0), wp.dot(n, t)):
        return False
    return edges_inside(edge_value_dir(t, v0, v1, p), edge_value_dir(t, v1, v2, p), edge_value_dir(t, v0, v2, p))


def caster_table(points: np.ndarray, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The predicate's operands for triangles ``indices`` ``(C, 3)`` of ``points`` ``(V, 3)``.

    Returns:
        ``verts`` ``(C, 3, 3)`` float32, each triangle's vertices sorted lexicographically, and
        ``normals`` ``(C, 3)`` float32, ``(v1 - v0) x (v2 - v0)`` of the sorted vertices, computed in
        float64 and rounded once.
    """
    v = points[indices].astype(np.float32)  # (C, 3, 3)

    def less(a, b):
        return (a[:, 0] < b[:, 0]) | ((a[:, 0] == b[:, 0]) & ((a[:, 1] < b[:, 1]) | ((a[:, 1] == b[:, 1]) & (a[:, 2] < b[:, 2]))))

    for i, j in ((0, 1), (1, 2), (0, 1)):  # a sorting network for three
        swap = less(v[:, j], v[:, i])
        vi = v[swap, i].copy()
        v[swap, i] = v[swap, j]
        v[swap, j] = vi
    w = v.astype(np.float64)
    normals = np.cross(w[:, 1] - w[:, 0], w[:, 2] - w[:, 0]).astype(np.float32)
    return np.ascontiguousarray(v), np.ascontiguousarray(normals)
