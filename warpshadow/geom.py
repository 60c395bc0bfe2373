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

Watertightness. Each edge plane is built from the edge's endpoints in a canonical (lexicographic)
order and negated for the triangle whose winding runs the other way, so the two triangles sharing
an edge see exactly opposite values. A value of exactly zero (the segment through the edge itself)
is given to the triangle whose interior lies on the canonical positive side, so a ray through a
shared edge of a flat or convex-from-the-light surface is blocked exactly once. Rays through a
vertex, and edges on a silhouette as seen from the light, are measure-zero ties left to the
arithmetic.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func
def vec_less(a: wp.vec3, b: wp.vec3) -> bool:
    """Lexicographic order on points, the canonical order of an edge's endpoints."""
    if a[0] != b[0]:
        return a[0] < b[0]
    if a[1] != b[1]:
        return a[1] < b[1]
    return a[2] < b[2]


@wp.func
def tri_plane_normal(a: wp.vec3, b: wp.vec3, c: wp.vec3) -> wp.vec3:
    """Unnormalised normal of the triangle plane, right-handed in the winding."""
    return wp.cross(b - a, c - a)


@wp.func
def edge_flip(a: wp.vec3, b: wp.vec3) -> float:
    """+1 if the edge ``a -> b`` runs in canonical order, else -1."""
    if vec_less(a, b):
        return 1.0
    return -1.0


@wp.func
def edge_value_point(l: wp.vec3, a: wp.vec3, b: wp.vec3, p: wp.vec3) -> float:
    """Canonical value at ``p`` of the plane through point light ``l`` and edge ``{a, b}``."""
    lo = a
    hi = b
    if not vec_less(a, b):
        lo = b
        hi = a
    return wp.dot(wp.cross(lo - l, hi - l), p - l)


@wp.func
def edge_value_dir(t: wp.vec3, a: wp.vec3, b: wp.vec3, p: wp.vec3) -> float:
    """Canonical value at ``p`` of the plane through edge ``{a, b}`` parallel to direction ``t``."""
    lo = a
    hi = b
    if not vec_less(a, b):
        lo = b
        hi = a
    return wp.dot(wp.cross(hi - lo, t), p - lo)


@wp.func
def _edge_inside(w: float, f: float, s: float) -> bool:
    # w: the value in the triangle's own winding; f: its canonical flip; s: the sign asked for.
    return w * s > 0.0 or (w == 0.0 and f * s > 0.0)


@wp.func
def edges_inside(e0: float, e1: float, e2: float, f0: float, f1: float, f2: float) -> bool:
    """Whether a point with canonical edge values ``e*`` and flips ``f*`` lies strictly inside the
    triangle's shadow cone or prism (either sign), with the shared-edge tie rule."""
    w0 = e0 * f0
    w1 = e1 * f1
    w2 = e2 * f2
    if _edge_inside(w0, f0, 1.0) and _edge_inside(w1, f1, 1.0) and _edge_inside(w2, f2, 1.0):
        return True
    return _edge_inside(w0, f0, -1.0) and _edge_inside(w1, f1, -1.0) and _edge_inside(w2, f2, -1.0)


@wp.func
def opposite_sides(sp: float, sl: float) -> bool:
    """Strictly opposite signs: the open segment crosses the plane."""
    return (sp > 0.0 and sl < 0.0) or (sp < 0.0 and sl > 0.0)


@wp.func
def seg_tri_blocked_point(p: wp.vec3, l: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3) -> bool:
    """Whether triangle ``(a, b, c)`` meets the open segment from receiver ``p`` to point ``l``."""
    n = tri_plane_normal(a, b, c)
    if not opposite_sides(wp.dot(n, p - a), wp.dot(n, l - a)):
        return False
    e0 = edge_value_point(l, a, b, p)
    e1 = edge_value_point(l, b, c, p)
    e2 = edge_value_point(l, c, a, p)
    return edges_inside(e0, e1, e2, edge_flip(a, b), edge_flip(b, c), edge_flip(c, a))


@wp.func
def seg_tri_blocked_dir(p: wp.vec3, t: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3) -> bool:
    """Whether triangle ``(a, b, c)`` meets the open ray from ``p`` towards direction ``t``."""
    n = tri_plane_normal(a, b, c)
    if not opposite_sides(wp.dot(n, p - a), wp.dot(n, t)):
        return False
    e0 = edge_value_dir(t, a, b, p)
    e1 = edge_value_dir(t, b, c, p)
    e2 = edge_value_dir(t, c, a, p)
    return edges_inside(e0, e1, e2, edge_flip(a, b), edge_flip(b, c), edge_flip(c, a))
