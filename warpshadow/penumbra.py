"""Receivers without a penumbra: a conservative per-receiver proof that a planar area light's
samples are all blocked or all visible, so that such a receiver needs one answer, not M rays.

For receiver ``p`` the segments to the light fill the *shaft*, the pyramid from ``p`` over the
light's bounding polygon (``Light.polygon``, inflated by a scene-relative margin, so it holds every
sample). A caster

- *misses* the shaft when a plane separates them: its own plane (``p`` and every corner on one
  side), one of the shaft's side planes, the light's plane, the plane through ``p`` parallel to it,
  or one of the planes through ``p`` and a triangle edge (every corner outside it);
- *covers* the shaft when every corner's segment crosses its plane and passes inside its three
  edge planes through ``p``: the cone from ``p`` over a triangle is convex, so the segment to every
  point of the polygon, every sample among them, then meets the triangle's interior.

A shaft covered only by several triangles together (across an edge of a mesh) is not proven
covered: only a single covering triangle decides "all blocked".

Every test holds with a margin of ``MARGIN_REL * scene.scale`` (times the plane normal's length):
far above the shared predicate's float64 error (about 1e-12 of the scene's size) and the float32
rounding of the samples, so where it says "all blocked" (one caster covers) or "all visible"
(every caster met misses) raycast's predicate gives every sample that answer, bit for bit. Any
other receiver, or one whose shaft box holds more than ``MAX_VISITS`` casters, is left undecided:
the method picked by ``auto`` computes it. The casters are found by a box query of the shaft's box
over raycast's BVH where it is on the scene (its casters' boxes padded by ``1e-6 * scene.scale``,
the same padding), else over a ``wp.Bvh`` of their padded boxes built for the test (slab-free:
undecided is always a safe answer). Both visit the casters whose boxes meet the shaft's (a test
checks that the statuses agree where fewer than ``MAX_VISITS`` are met; past it the visit order
decides which receivers are left undecided).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from . import parallel
from .bvh import STACK as BVH_STACK
from .bvh import WIDTH as BVH_WIDTH
from .bvh import BvhNodes, boxes_overlap, leaf_range, overlap_mask
from .lights import Light
from .scene import Scene

wp.set_module_options({"enable_backward": False})

__all__ = ["MARGIN_REL", "MAX_VISITS", "classify_receivers", "load"]

#: Margin of every separation test, as a fraction of ``Scene.scale``.
MARGIN_REL = 1e-6
#: Casters a receiver may look at before it is left undecided (a large light over a crowded scene).
MAX_VISITS = 256
#: Where raycast keeps its casters and BVH on a scene (``Scene.device_cache``).
RAYCAST_CASTERS = ("raycast casters", "cpu", True)
#: Corners of the polygon bounding a disk light (``DiskLight.polygon``).
MAX_CORNERS = 16

UNDECIDED = -1
ALL_VISIBLE = 0
ALL_BLOCKED = 1


@wp.func
def _corners_outside(nrm: wp.vec3d, o: wp.vec3d, side: wp.float64, tol: wp.float64, poly: wp.array[wp.vec3d],
                     count: int) -> bool:
    """Whether every corner lies strictly on side ``-side`` of the plane ``nrm . (x - o) = 0``."""
    for k in range(count):
        if wp.dot(nrm, poly[k] - o) * side > -tol:
            return False
    return True


@wp.func
def _tri_outside(nrm: wp.vec3d, o: wp.vec3d, tol: wp.float64, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d) -> bool:
    """Whether the triangle lies strictly on the negative side of the plane ``nrm . (x - o) = 0``."""
    return wp.dot(nrm, a - o) < -tol and wp.dot(nrm, b - o) < -tol and wp.dot(nrm, c - o) < -tol


@wp.func
def classify_caster(p: wp.vec3d, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, poly: wp.array[wp.vec3d], count: int,
                    lc: wp.vec3d, ln: wp.vec3d, side: wp.float64, g: wp.float64) -> int:
    """``ALL_VISIBLE`` (misses the shaft), ``ALL_BLOCKED`` (covers it) or ``UNDECIDED``; ``side``
    is the sign of ``p`` against the light's plane, ``g`` the margin (a length)."""
    # the light's plane, and the plane through p parallel to it: segments lie strictly between
    if _tri_outside(ln * side, lc, g, a, b, c) or _tri_outside(-ln * side, p, g, a, b, c):
        return ALL_VISIBLE
    # the shaft's side planes (polygon counter-clockwise about the light normal)
    for k in range(count):
        n = wp.cross(poly[k] - p, poly[(k + 1) % count] - p) * (-side)
        if _tri_outside(n, p, g * wp.length(n), a, b, c):
            return ALL_VISIBLE
    # the triangle's plane: p and every corner on one side
    n = wp.cross(b - a, c - a)
    tol = g * wp.length(n)
    sp = wp.dot(n, p - a)
    crossing = bool(True)
    if sp > tol and _corners_outside(-n, a, wp.float64(1.0), tol, poly, count):
        return ALL_VISIBLE
    if sp < -tol and _corners_outside(n, a, wp.float64(1.0), tol, poly, count):
        return ALL_VISIBLE
    if sp > tol:
        crossing = _corners_outside(n, a, wp.float64(1.0), tol, poly, count)
    elif sp < -tol:
        crossing = _corners_outside(-n, a, wp.float64(1.0), tol, poly, count)
    else:
        crossing = False
    # the planes through p and each edge, oriented so the third vertex is inside
    inside = bool(True)
    for e in range(3):
        u = a
        v = b
        w = c
        if e == 1:
            u = b
            v = c
            w = a
        elif e == 2:
            u = c
            v = a
            w = b
        en = wp.cross(u - p, v - p)
        etol = g * wp.length(en)
        sw = wp.dot(en, w - p)
        if wp.abs(sw) <= etol:
            inside = False  # p (nearly) in the triangle's plane or a sliver: no cover
            continue
        if sw < wp.float64(0.0):
            en = -en
        if _corners_outside(en, p, wp.float64(1.0), etol, poly, count):
            return ALL_VISIBLE
        if not _corners_outside(-en, p, wp.float64(1.0), etol, poly, count):
            inside = False
    if crossing and inside:
        return ALL_BLOCKED
    return UNDECIDED


@wp.func
def _shaft_box(p: wp.vec3d, poly: wp.array[wp.vec3d], count: int, g: wp.float64):
    """The float32 box of the shaft from ``p`` to the light's polygon, grown by ``g``."""
    lo = p
    hi = p
    for k in range(count):
        lo = wp.min(lo, poly[k])
        hi = wp.max(hi, poly[k])
    return (wp.vec3(float(lo[0] - g), float(lo[1] - g), float(lo[2] - g)),
            wp.vec3(float(hi[0] + g), float(hi[1] + g), float(hi[2] + g)))


@wp.func
def _classify_item(verts: wp.array[wp.vec3], item: int, p: wp.vec3d, poly: wp.array[wp.vec3d], count: int,
                   lc: wp.vec3d, ln: wp.vec3d, side: wp.float64, g: wp.float64) -> int:
    """:func:`classify_caster` of the caster ``item`` (its three vertices at ``3 item``) in float64."""
    t = 3 * item
    a = wp.vec3d(wp.float64(verts[t][0]), wp.float64(verts[t][1]), wp.float64(verts[t][2]))
    b = wp.vec3d(wp.float64(verts[t + 1][0]), wp.float64(verts[t + 1][1]), wp.float64(verts[t + 1][2]))
    c = wp.vec3d(wp.float64(verts[t + 2][0]), wp.float64(verts[t + 2][1]), wp.float64(verts[t + 2][2]))
    return classify_caster(p, a, b, c, poly, count, lc, ln, side, g)


@wp.kernel(enable_backward=False)
def classify_receivers_kernel(base: int, bvh: wp.uint64, verts: wp.array[wp.vec3], receivers: wp.array[wp.vec3],
                              poly: wp.array[wp.vec3d], count: int, lc: wp.vec3d, ln: wp.vec3d, g: wp.float64,
                              max_visits: int, status: wp.array[wp.int32], visited: wp.array[wp.int32]):
    i = base + wp.tid()
    pf = receivers[i]
    p = wp.vec3d(wp.float64(pf[0]), wp.float64(pf[1]), wp.float64(pf[2]))
    h = wp.dot(ln, p - lc)
    status[i] = UNDECIDED
    if wp.abs(h) <= wp.float64(4.0) * g:  # too near the light's plane for a shaft
        return
    side = wp.sign(h)
    lo32, hi32 = _shaft_box(p, poly, count, g)
    query = wp.bvh_query_aabb(bvh, lo32, hi32)
    item = int(0)
    n = int(0)
    undecided = bool(False)
    while wp.bvh_query_next(query, item):
        n += 1
        if n > max_visits:
            visited[i] = n
            return
        r = _classify_item(verts, item, p, poly, count, lc, ln, side, g)
        if r == ALL_BLOCKED:
            status[i] = ALL_BLOCKED
            visited[i] = n
            return
        if r == UNDECIDED:
            undecided = True
    visited[i] = n
    if not undecided:
        status[i] = ALL_VISIBLE


_Stack = wp.types.vector(length=BVH_STACK, dtype=wp.int32)


@wp.kernel(enable_backward=False)
def classify_receivers_nodes_kernel(base: int, nodes: BvhNodes, verts: wp.array[wp.vec3],
                                    receivers: wp.array[wp.vec3], poly: wp.array[wp.vec3d], count: int, lc: wp.vec3d,
                                    ln: wp.vec3d, g: wp.float64, max_visits: int, status: wp.array[wp.int32],
                                    visited: wp.array[wp.int32]):
    """:func:`classify_receivers_kernel` over raycast's BVH (``bvh.SegmentBvh``: its casters' boxes
    padded by ``1e-6 * scene.scale``, as :class:`_Boxes` pads them; ``verts`` in its order), so that
    no BVH of boxes is built for the test where raycast's is on the scene already."""
    i = base + wp.tid()
    pf = receivers[i]
    p = wp.vec3d(wp.float64(pf[0]), wp.float64(pf[1]), wp.float64(pf[2]))
    h = wp.dot(ln, p - lc)
    status[i] = UNDECIDED
    if wp.abs(h) <= wp.float64(4.0) * g:  # too near the light's plane for a shaft
        return
    side = wp.sign(h)
    lo32, hi32 = _shaft_box(p, poly, count, g)
    n = int(0)
    undecided = bool(False)
    stack = _Stack()
    stack[0] = 0
    top = int(1)
    while top > 0:
        top -= 1
        node = stack[top]
        refs = nodes.ref[node]
        hits = overlap_mask(nodes.box, node, lo32, hi32)
        for k in range(wp.static(BVH_WIDTH)):
            if (hits >> k) & 1 == 0:
                continue
            r = refs[k]
            if r >= 0:
                stack[top] = r
                top += 1
                continue
            span = leaf_range(r)
            for item in range(span[0], span[1]):
                pb = nodes.pbox[item]
                if not boxes_overlap(wp.vec3(pb[0], pb[1], pb[2]), wp.vec3(pb[3], pb[4], pb[5]), lo32, hi32):
                    continue
                n += 1
                if n > max_visits:
                    visited[i] = n
                    return
                res = _classify_item(verts, item, p, poly, count, lc, ln, side, g)
                if res == ALL_BLOCKED:
                    status[i] = ALL_BLOCKED
                    visited[i] = n
                    return
                if res == UNDECIDED:
                    undecided = True
    visited[i] = n
    if not undecided:
        status[i] = ALL_VISIBLE


def load() -> None:
    """Load (or compile) the kernels now, so that timing a call does not time that."""
    wp.load_module(classify_receivers_kernel.module, device="cpu")


class _Boxes:
    """A ``wp.Bvh`` over the casters' boxes, padded so rounding can only add candidates."""

    def __init__(self, scene: Scene):
        tris = scene.caster_table()[0]  # (T, 3, 3) float32
        pad = MARGIN_REL * scene.scale
        # the float32 corners' min and max, taken vertex by vertex (an axis-1 reduction of the
        # (T, 3, 3) table took 5.6 ms on the city, 0.4 ms this way), then padded in float64
        lo = np.minimum(np.minimum(tris[:, 0], tris[:, 1]), tris[:, 2]).astype(np.float64)
        hi = np.maximum(np.maximum(tris[:, 0], tris[:, 1]), tris[:, 2]).astype(np.float64)
        self.lowers = wp.array((lo - pad).astype(np.float32), dtype=wp.vec3)
        self.uppers = wp.array((hi + pad).astype(np.float32), dtype=wp.vec3)
        # (Warp's default builder: the median split built in 11.5 ms what it builds in 19 ms on the
        # city, but its tree made the test over all receivers 10-13% slower on the city and Cornell)
        self.bvh = wp.Bvh(self.lowers, self.uppers)


def classify_receivers(scene: Scene, positions: np.ndarray, light: Light, *, threads: int | None = None
                       ) -> tuple[np.ndarray, int]:
    """Per receiver ``ALL_BLOCKED`` (1), ``ALL_VISIBLE`` (0) or ``UNDECIDED`` (-1) for a planar area
    light (see the module docstring), and the casters looked at in all.

    Args:
        scene: the casters (opacity 0 or 1; a semi-transparent caster does not block a sample wholly).
        positions: ``(N, 3)`` float32 receiver points.
        light: a planar area light (:class:`RectLight`, :class:`DiskLight`).
        threads: CPU threads, default all cores.
    """
    if not light.is_planar:
        raise ValueError(f"the penumbra test needs a planar area light, got {type(light).__name__}")
    pos = np.ascontiguousarray(positions, dtype=np.float32).reshape(-1, 3)
    n = len(pos)
    rays = scene._device_cache.get(RAYCAST_CASTERS)  # raycast's BVH, where a call built it already
    if rays is not None and rays.bvh is not None:
        kernel, count, tree, verts = classify_receivers_nodes_kernel, rays.count, rays.bvh.nodes, rays.verts
    else:
        casters = scene.device_casters("cpu")
        count, verts = casters.count, casters.verts
        if count:
            tree = scene.device_cache(("penumbra boxes", "cpu"), lambda: _Boxes(scene)).bvh.id
        kernel = classify_receivers_kernel
    if count == 0:
        return np.zeros(n, np.int32), 0
    margin = MARGIN_REL * scene.scale
    c = np.asarray(light.center, np.float64)
    poly = light.polygon().astype(np.float64)
    out = poly - c
    poly = poly + 10.0 * margin * out / np.linalg.norm(out, axis=1, keepdims=True)
    status = wp.full(n, UNDECIDED, dtype=wp.int32)
    visited = wp.zeros(n, dtype=wp.int32)
    if n:
        wp.load_module(kernel.module, device="cpu")
        parallel.launch_chunked(
            kernel, n, threads=threads, min_chunk=256,
            inputs=[tree, verts, wp.array(pos, dtype=wp.vec3), wp.array(poly, dtype=wp.vec3d),
                    len(poly), wp.vec3d(*c), wp.vec3d(*np.asarray(light.normal, np.float64)), wp.float64(margin),
                    MAX_VISITS],
            outputs=[status, visited])
    return status.numpy(), int(visited.numpy().sum())
