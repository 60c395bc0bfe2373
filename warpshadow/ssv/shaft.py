"""The shaft cull of the BSP: the edges that every receiver of a node would drop by its own
pyramid test (:mod:`.integrate`), found once for the node.

A receiver ``p`` keeps an edge unless both its ends lie beyond the light's plane or outside one
side of the pyramid from ``p`` over the light's bounding polygon, each with the margin ``g``. A
side value ``det(c_q - p, c_q+1 - p, x - p)`` is affine in ``p`` (six times a tetrahedron's
volume), so over a node's box of receivers it is largest at the box's centre plus the half
extents against its gradient; the margin is bounded over the box the same way, and rounding is
covered by a relative slack. So an edge the shaft drops is one each receiver would drop.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .wedges import hull_quick, hull_search

wp.set_module_options({"enable_backward": False})

__all__ = ["Shaft", "make_shaft", "shaft_misses", "shaft_misses_all", "triangle_kept"]


@wp.struct
class Shaft:
    """A convex polygon holding the one each receiver's pyramid test is built on (``count`` 0: no
    shaft cull), the light's centre and normal, and the margin of those tests."""

    poly: wp.array[wp.vec3d]
    count: int
    centre: wp.vec3d
    normal: wp.vec3d
    margin: wp.float64


def make_shaft(poly: np.ndarray | None, centre=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0), margin: float = 0.0) -> Shaft:
    """The shaft cull's inputs: ``poly`` ``(K, 3)`` the polygon the receivers' pyramids are built
    on, counter-clockwise about ``normal`` (``None``: no cull), the light's centre, normal and the
    pyramid tests' margin. More than four corners (a disk's sixteen) are replaced by the square
    about them in the light's plane: a looser shaft, so a conservative cull, at a quarter of the
    side tests."""
    sh = Shaft()
    if poly is not None:
        poly = np.asarray(poly, np.float64)
        if len(poly) > 4:
            c = np.asarray(centre, np.float64)
            n = np.asarray(normal, np.float64) / np.linalg.norm(normal)
            u = poly[0] - c
            u -= n * (u @ n)
            u /= np.linalg.norm(u)
            v = np.cross(n, u)  # u x v = n: counter-clockwise about n, as the polygon
            half = np.linalg.norm(poly - c, axis=1).max() * (1.0 + 1e-9)
            poly = c + half * np.array([u + v, -u + v, -u - v, u - v])
    sh.poly = wp.array(poly if poly is not None else np.zeros((1, 3)), dtype=wp.vec3d)
    sh.count = 0 if poly is None else len(poly)
    sh.centre = wp.vec3d(*np.asarray(centre, np.float64))
    sh.normal = wp.vec3d(*np.asarray(normal, np.float64))
    sh.margin = float(margin)
    return sh


@wp.func
def _abs_dot(n: wp.vec3d, h: wp.vec3d) -> wp.float64:
    return wp.abs(n[0]) * h[0] + wp.abs(n[1]) * h[1] + wp.abs(n[2]) * h[2]


@wp.func
def _side_max(x: wp.vec3d, c0: wp.vec3d, c1: wp.vec3d, c: wp.vec3d, h: wp.vec3d, r: wp.float64,
              sg: wp.float64) -> wp.float64:
    """The largest value over the box (centre ``c``, half extents ``h``) of a receiver's pyramid
    side through ``c0 c1`` at point ``x``, plus a rounding slack (see :func:`shaft_misses`)."""
    n = wp.cross(c0 - x, c1 - x)
    return sg * wp.dot(n, c - x) + _abs_dot(n, h) + wp.float64(1.0e-9) * wp.length(n) * (wp.length(c - x) + r)


@wp.func
def shaft_misses_all(v0: wp.vec3d, v1: wp.vec3d, v2: wp.vec3d, blo: wp.vec3d, bhi: wp.vec3d, sh: Shaft) -> bool:
    """Whether all three points lie outside one pyramid side (or beyond the light's plane) from
    every point of the box (see the module docstring); a segment is the triangle with two equal corners."""
    if sh.count == 0:
        return False
    c = wp.float64(0.5) * (blo + bhi)
    h = wp.float64(0.5) * (bhi - blo)
    r = wp.length(h)
    g = sh.margin
    side = wp.dot(sh.normal, c - sh.centre)
    reach = _abs_dot(sh.normal, h) + g * wp.float64(1.000001) + wp.float64(1.0e-9) * (wp.length(c - sh.centre) + r)
    if wp.abs(side) <= reach:
        return False  # some receivers may be near the light's plane, where nothing is culled
    sg = wp.sign(side)
    nl = sh.normal * sg
    gl = -g * wp.float64(1.000001)
    if wp.dot(nl, v0 - sh.centre) < gl and wp.dot(nl, v1 - sh.centre) < gl and wp.dot(nl, v2 - sh.centre) < gl:
        return True
    for q in range(sh.count):
        c0 = sh.poly[q]
        c1 = sh.poly[(q + 1) % sh.count]
        lim = g * (wp.length(c0 - c) + r) * wp.length(c1 - c0) * wp.float64(1.000001)
        if (_side_max(v0, c0, c1, c, h, r, sg) < -lim and _side_max(v1, c0, c1, c, h, r, sg) < -lim
                and _side_max(v2, c0, c1, c, h, r, sg) < -lim):
            return True
    return False


@wp.func
def shaft_misses(a: wp.vec3d, b: wp.vec3d, blo: wp.vec3d, bhi: wp.vec3d, sh: Shaft) -> bool:
    """Whether segment ``a b`` fails the pyramid test of every receiver in the box ``[blo, bhi]``
    (see the module docstring); a box reaching within the margin of the light's plane culls
    nothing. The segment is the triangle ``a b b``: one set of bounds serves both."""
    return shaft_misses_all(a, b, b, blo, bhi, sh)


@wp.func
def triangle_kept(v0: wp.vec3d, v1: wp.vec3d, v2: wp.vec3d, blo: wp.vec3d, bhi: wp.vec3d, c: wp.vec3d,
                  r: wp.float64, light_c: wp.vec3d, light_r: wp.float64, sh: Shaft) -> bool:
    """The keep rule for each edge of an isolated triangle, one answer for all three (a receiver
    takes the triangle whole or edge by edge, and must find all three edges or none): some edge
    passes the hull test, and no pyramid side of the node's receivers has all three corners
    outside (a triangle inside the hull but none of whose edges is, cuts it across: the reference
    ray sees it)."""
    # the same rule with the hull's searches, its dearest part, after the shaft's test
    q0 = hull_quick(v0, v1 - v0, c, r, light_c, light_r)
    q1 = hull_quick(v1, v2 - v1, c, r, light_c, light_r)
    q2 = hull_quick(v2, v0 - v2, c, r, light_c, light_r)
    if q0 == 0 and q1 == 0 and q2 == 0:
        return False
    if shaft_misses_all(v0, v1, v2, blo, bhi, sh):
        return False
    if q0 == 1 or q1 == 1 or q2 == 1:
        return True
    if q0 == 2:
        if hull_search(v0, v1 - v0, c, r, light_c, light_r, 18):
            return True
    if q1 == 2:
        if hull_search(v1, v2 - v1, c, r, light_c, light_r, 18):
            return True
    if q2 == 2:
        if hull_search(v2, v0 - v2, c, r, light_c, light_r, 18):
            return True
    return False
