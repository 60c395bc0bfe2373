"""Alias-free shadow maps: exact hard shadows by rasterizing casters at the receivers themselves.

Aila & Laine, "Alias-Free Shadow Maps", EGSR 2004 (notes: research/afsm_hpc.md, section 1).

The receivers are projected into the light's image plane without snapping to a grid: six cube faces
around a point or spot light (each receiver in exactly one face, so none is missed; a spot light's
first face looks down its axis), one orthographic plane for a directional light. A 2D kd-tree over
the projected receivers (axis-aligned splits at the highest differing bit of their Morton codes,
built from keys sorted in numpy, bounds in a kernel) holds, per node, the 2D bounds of its
receivers, their 3D box (which bounds their depth range, and is tested against the caster's plane
rather than against a depth interval: a tighter test for the same cost), and how many of them are
already fully shadowed. Each caster is clipped to the near
plane of each face, projected, and binned to the work units (subtrees dealt out to threads) whose
rectangles its projected box overlaps, by walking the top of the face's tree
(``bin_casters_kernel``), so that a unit touches only its own casters rather than scanning all of
them; then it is rasterized hierarchically into each unit of its bin: nodes are
culled by bounds, by depth (every receiver in front of the caster's plane), by an edge of the
projected caster, or because all their receivers are already fully shadowed; nodes wholly inside
the caster and wholly behind it are shadowed at once; leaf receivers are decided by the shared
predicate of ``geom.py``.

Guarantee: exact. Every culling and every whole-node decision holds with a margin far above the
rounding of the projection, so the result is the predicate's, bit for bit equal to ``raycast``
(semi-transparent casters included: node and receiver optical depths are summed as the same
fixed-point integers). Known costs, not failures: receivers clustered in light space (grazing
light) make deep trees; casters passing within ``NEAR_REL * scene.scale`` of a point light cannot
be bounded in the image plane and are tested against every receiver of every face they reach
(counted as ``afsm/near-light triangles``).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import warp as wp

from . import parallel
from .geom import seg_tri_blocked_dir, seg_tri_blocked_point
from .lights import DirectionalLight, Light, PointLight, SpotLight
from .raycast import _transmittance
from .receivers import Receivers
from .results import ShadowResult
from .scene import Scene
from .trees import build_kd_forest

wp.set_module_options({"enable_backward": False})

__all__ = ["AfsmConfig", "afsm"]

#: Relative margin of every culling and whole-node decision (image-plane units: 1 across a cube
#: face, scene units for a directional light); the projection rounds at about 1e-7.
EPS = 1e-5
#: Near plane of the cube faces, and the radius around a point light inside which a caster
#: counts as near-light, as fractions of ``Scene.scale``.
NEAR_REL = 1e-4
_STACK = 64
#: Receivers per thread of the per-receiver kernels: Warp's CPU launch copies a kernel's arguments
#: for every thread (about 10 ns with ten arrays), as much as a projection costs.
BLOCK = 256
#: Work units to cut the trees into (at least, and per thread): with casters binned to units a unit
#: costs only its own casters, so units may be many (more balance across threads). 64 and 256 were
#: within the noise of each other on tree, city and soup at 512 x 512 (one-thread CPU time, two runs).
UNITS, UNITS_PER_THREAD = 256, 128
_Stack = wp.types.vector(length=_STACK, dtype=wp.int32)
_Counts = wp.types.vector(length=10, dtype=wp.int64)
_COUNTERS = ("nodes visited", "culled by bounds", "culled by depth", "culled by edge", "culled fully shadowed",
             "points tested", "fully shadowed nodes", "triangles rasterized", "points culled", "groups culled")
#: Receivers per group inside a leaf: each group's rectangle is tested (box and edges) before its
#: receivers are; a cheaper step than a tree level (no stack, no depth test).
GROUP = 8


@dataclasses.dataclass(frozen=True)
class AfsmConfig:
    """Options of :func:`afsm`.

    Attributes:
        leaf_size: receivers per kd-tree leaf (a leaf may hold more at the depth cap).
        depth_cap: deepest kd-tree level; at most 60 (the traversal stack holds 64 nodes).
    """

    leaf_size: int = 32
    depth_cap: int = 40

    def __post_init__(self):
        if int(self.leaf_size) != self.leaf_size or self.leaf_size < 1:
            raise ValueError(f"leaf_size must be a positive integer, got {self.leaf_size!r}")
        if int(self.depth_cap) != self.depth_cap or not (1 <= self.depth_cap <= _STACK - 4):
            raise ValueError(f"depth_cap must be an integer in [1, {_STACK - 4}], got {self.depth_cap!r}")


# --- light space ----------------------------------------------------------------------------------


def _basis(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([1.0, 0.0, 0.0]) if abs(w[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(helper, w)
    u /= np.linalg.norm(u)
    return u, np.cross(w, u)


def _faces(light: Light) -> tuple[np.ndarray, bool]:
    """``(F, 3, 3)`` frames (u, v, w) of the image planes, and whether they are orthographic."""
    if isinstance(light, DirectionalLight):
        w = np.asarray(light.direction, dtype=np.float64)
        return np.asarray([[*_basis(w), w]]), True
    a = np.asarray(light.direction if isinstance(light, SpotLight) else (0.0, 0.0, 1.0), dtype=np.float64)
    b, c = _basis(a)
    frames = []
    for w, u in ((a, b), (b, c), (c, a)):
        for sign in (1.0, -1.0):
            ws = sign * w
            frames.append([u, np.cross(ws, u), ws])
    return np.asarray(frames), False


# --- receivers into the image planes, and the kd-trees ---------------------------------------------

#: Low key bits that carry the receiver's index (below 2^21 receivers; more are argsorted).
_INDEX_BITS = 21


@wp.func
def _spread_bits(v: wp.uint64) -> wp.uint64:
    v = (v | (v << wp.uint64(8))) & wp.uint64(0x00FF00FF)
    v = (v | (v << wp.uint64(4))) & wp.uint64(0x0F0F0F0F)
    v = (v | (v << wp.uint64(2))) & wp.uint64(0x33333333)
    return (v | (v << wp.uint64(1))) & wp.uint64(0x55555555)


@wp.func
def _project_receiver(
    i: int, positions: wp.array[wp.vec3], origin: wp.vec3d, frames: wp.array[wp.mat33d], ortho: int,
    lo: wp.vec2d, inv_span: wp.vec2d, shift: wp.uint64, xy: wp.array[wp.vec2], key: wp.array[wp.uint64],
):
    """Receiver ``i``'s face (the cube face its direction from the light leaves through: the
    largest depth, ties to the first face), image-plane coordinates, and a sort key: the face in
    the high bits, the Morton code of the quantized coordinates below, and with ``shift > 0`` the
    receiver's index in the low ``shift`` bits (one sort of the keys then gives the order, no
    argsort). A receiver at the light gets the largest key (no face)."""
    p = positions[i]
    q = wp.vec3d(wp.float64(p[0]), wp.float64(p[1]), wp.float64(p[2]))
    face = int(0)
    x = wp.float64(0.0)
    y = wp.float64(0.0)
    if ortho == 0:
        q = q - origin
        # the faces' depth axes are +-a, +-b, +-c (``_faces``): three dot products give all six
        # depths exactly (negation is exact); selects, not branches, pick the first largest
        best = wp.float64(0.0)
        for k in range(3):
            d = wp.dot(frames[2 * k][2], q)
            up = d > best
            best = wp.where(up, d, best)
            face = wp.where(up, 2 * k, face)
            down = -d > best
            best = wp.where(down, -d, best)
            face = wp.where(down, 2 * k + 1, face)
        if best <= wp.float64(0.0):
            key[i] = wp.uint64(0xFFFFFFFFFFFFFFFF)
            return
        m = frames[face]
        inv = wp.float64(1.0) / best
        x = wp.dot(m[0], q) * inv
        y = wp.dot(m[1], q) * inv
    else:
        m = frames[0]
        x = wp.dot(m[0], q)
        y = wp.dot(m[1], q)
    xy[i] = wp.vec2(wp.float32(x), wp.float32(y))
    qx = wp.clamp((x - lo[0]) * inv_span[0] * wp.float64(65535.0), wp.float64(0.0), wp.float64(65535.0))
    qy = wp.clamp((y - lo[1]) * inv_span[1] * wp.float64(65535.0), wp.float64(0.0), wp.float64(65535.0))
    code = _spread_bits(wp.uint64(wp.int32(qx))) | (_spread_bits(wp.uint64(wp.int32(qy))) << wp.uint64(1))  # via int32: one instruction
    key[i] = (((wp.uint64(face) << wp.uint64(32)) | code) << shift) | wp.uint64(i)


@wp.kernel(enable_backward=False)
def project_receivers_kernel(
    base: int, positions: wp.array[wp.vec3], origin: wp.vec3d, frames: wp.array[wp.mat33d], ortho: int,
    lo: wp.vec2d, inv_span: wp.vec2d, shift: wp.uint64, xy: wp.array[wp.vec2], key: wp.array[wp.uint64],
):
    """:func:`_project_receiver` for a block of ``BLOCK`` receivers per thread."""
    start = (base + wp.tid()) * BLOCK
    for i in range(start, wp.min(start + BLOCK, positions.shape[0])):
        _project_receiver(i, positions, origin, frames, ortho, lo, inv_span, shift, xy, key)


@wp.kernel(enable_backward=False)
def block_bounds_kernel(base: int, positions: wp.array[wp.vec3], lower: wp.array[wp.vec3], upper: wp.array[wp.vec3]):
    """The box of each block of ``BLOCK`` receivers."""
    b = base + wp.tid()
    lo = positions[b * BLOCK]
    hi = lo
    for i in range(b * BLOCK, wp.min((b + 1) * BLOCK, positions.shape[0])):
        lo = wp.min(lo, positions[i])
        hi = wp.max(hi, positions[i])
    lower[b] = lo
    upper[b] = hi


@wp.kernel(enable_backward=False)
def gather_receivers_kernel(
    base: int, keys: wp.array[wp.uint64], mask: wp.uint64, order: wp.array[wp.int32], xy: wp.array[wp.vec2],
    positions: wp.array[wp.vec3], ids: wp.array[wp.int32], tree_xy: wp.array[wp.vec2], tree_pos: wp.array[wp.vec3],
):
    """The receivers in tree order: the index in a packed key's low bits, or ``order`` (unpacked);
    a block of ``BLOCK`` per thread."""
    start = (base + wp.tid()) * BLOCK
    for j in range(start, wp.min(start + BLOCK, ids.shape[0])):
        i = int(0)
        if order.shape[0] > 0:
            i = order[j]
        else:
            i = int(keys[j] & mask)
        ids[j] = i
        tree_xy[j] = xy[i]
        tree_pos[j] = positions[i]


@wp.kernel(enable_backward=False)
def inner_bounds_kernel(n_nodes: int, child: wp.array[wp.vec2i], rect: wp.array[wp.vec4], lower: wp.array[wp.vec3],
                        upper: wp.array[wp.vec3]):
    """One thread: inner nodes' bounds from their children's, last node first (preorder numbers
    children after their parent)."""
    for j in range(n_nodes):
        k = n_nodes - 1 - j
        kids = child[k]
        if kids[0] >= 0:
            a = rect[kids[0]]
            b = rect[kids[1]]
            rect[k] = wp.vec4(wp.min(a[0], b[0]), wp.max(a[1], b[1]), wp.min(a[2], b[2]), wp.max(a[3], b[3]))
            lower[k] = wp.min(lower[kids[0]], lower[kids[1]])
            upper[k] = wp.max(upper[kids[0]], upper[kids[1]])


@wp.kernel(enable_backward=False)
def leaf_bounds_kernel(
    base: int, leaves: wp.array[wp.int32], span: wp.array[wp.vec2i], xy: wp.array[wp.vec2],
    positions: wp.array[wp.vec3], rect: wp.array[wp.vec4], lower: wp.array[wp.vec3], upper: wp.array[wp.vec3],
    group_rect: wp.array[wp.vec4],
):
    """Bounds of each leaf's receivers (in tree order), and of each group of ``GROUP`` of them
    from the leaf's first receiver on."""
    node = leaves[base + wp.tid()]
    r = span[node]
    a = xy[r[0]]
    box = wp.vec4(a[0], a[0], a[1], a[1])
    group = box
    lo = positions[r[0]]
    hi = lo
    for i in range(r[0], r[1]):
        a = xy[i]
        if (i - r[0]) % GROUP == 0:
            group = wp.vec4(a[0], a[0], a[1], a[1])
        group = wp.vec4(wp.min(group[0], a[0]), wp.max(group[1], a[0]), wp.min(group[2], a[1]), wp.max(group[3], a[1]))
        group_rect[r[0] + (i - r[0]) // GROUP * GROUP] = group
        box = wp.vec4(wp.min(box[0], a[0]), wp.max(box[1], a[0]), wp.min(box[2], a[1]), wp.max(box[3], a[1]))
        lo = wp.min(lo, positions[i])
        hi = wp.max(hi, positions[i])
    rect[node] = box
    lower[node] = lo
    upper[node] = hi


# --- casters in the image planes ------------------------------------------------------------------

@wp.func
def _overlaps(r: wp.vec4, b: wp.vec4) -> bool:
    return r[1] >= b[0] and b[1] >= r[0] and r[3] >= b[2] and b[3] >= r[2]


_SKIP, _BOUNDED, _UNBOUNDED = 0, 1, 2
#: Units per caster kept by the counting walk (``setup_casters_kernel``) for the binning to copy.
SLOTS = 2
_NOOP_EDGE = wp.constant(wp.vec4(0.0, 0.0, 1.0e30, 0.0))  # never culls, never forbids a whole node


@wp.func
def _outside(a0: wp.vec3d, a1: wp.vec3d, a2: wp.vec3d, r: wp.vec4, ortho: int) -> bool:
    """Whether the triangle ``a0 a1 a2`` (face coordinates) lies wholly beyond one side of the
    pyramid (a slab for a directional light) through the face's root rectangle ``r``, grown by
    the box margin: no receiver of the face is then behind it (a segment from the light to a
    receiver stays inside that pyramid)."""
    g = wp.float64(EPS) * (wp.float64(1.0) + wp.float64(wp.max(wp.max(wp.abs(r[0]), wp.abs(r[1])), wp.max(wp.abs(r[2]), wp.abs(r[3])))))
    x0 = wp.float64(r[0]) - g
    x1 = wp.float64(r[1]) + g
    y0 = wp.float64(r[2]) - g
    y1 = wp.float64(r[3]) + g
    z = wp.vec3d(a0[2], a1[2], a2[2])
    if ortho != 0:
        z = wp.vec3d(wp.float64(1.0))
    x = wp.vec3d(a0[0], a1[0], a2[0])
    y = wp.vec3d(a0[1], a1[1], a2[1])
    zero = wp.float64(0.0)
    if wp.min(x - x1 * z) > zero or wp.min(x0 * z - x) > zero:
        return True
    return wp.min(y - y1 * z) > zero or wp.min(y0 * z - y) > zero


@wp.func
def _project_caster(
    f: int, c: int, a0: wp.vec3d, a1: wp.vec3d, a2: wp.vec3d, ortho: int, z_near: wp.float64, face_scale: wp.float64,
    r: wp.vec4, edges: wp.array3d[wp.vec4], box: wp.array2d[wp.vec4],
) -> int:
    """One caster (vertices ``a0 a1 a2`` in face ``f``'s coordinates) in that image plane: clipped
    to the near plane (cube faces), projected, and turned into edge functions (positive inside,
    with margins) and a grown bounding box; its status. A caster whose box misses the face's root
    rectangle ``r`` is skipped (the binning would give it no unit), so only the casters that reach
    a unit are written. Slivers (area about the rounding) get no edges and never shadow a whole
    node."""
    px = wp.vec4d()
    py = wp.vec4d()
    count = int(0)
    if ortho != 0:
        px = wp.vec4d(a0[0], a1[0], a2[0], wp.float64(0.0))
        py = wp.vec4d(a0[1], a1[1], a2[1], wp.float64(0.0))
        count = 3
    else:
        for k in range(3):
            a = a0
            b = a1
            if k == 1:
                a = a1
                b = a2
            elif k == 2:
                a = a2
                b = a0
            a_in = a[2] >= z_near
            if a_in:
                px[count] = a[0] / a[2]
                py[count] = a[1] / a[2]
                count += 1
            if a_in != (b[2] >= z_near):  # the edge crosses the near plane
                x = a + (z_near - a[2]) / (b[2] - a[2]) * (b - a)
                px[count] = x[0] / z_near
                py[count] = x[1] / z_near
                count += 1
    if count < 3:
        return _SKIP
    extent = face_scale
    area = wp.float64(0.0)
    for k in range(count):
        j = (k + 1) % count
        extent = wp.max(extent, face_scale + wp.max(wp.abs(px[k]), wp.abs(py[k])))
        area += px[k] * py[j] - px[j] * py[k]
    grow = wp.float64(EPS) * extent
    bx = wp.vec4d(px[0], px[0], py[0], py[0])
    for k in range(count):
        bx = wp.vec4d(wp.min(bx[0], px[k]), wp.max(bx[1], px[k]), wp.min(bx[2], py[k]), wp.max(bx[3], py[k]))
    grown = wp.vec4(wp.float32(bx[0] - grow), wp.float32(bx[1] + grow), wp.float32(bx[2] - grow), wp.float32(bx[3] + grow))
    if not _overlaps(r, grown):
        return _SKIP
    box[f, c] = grown
    for k in range(4):
        edges[f, c, k] = _NOOP_EDGE
    if wp.abs(wp.float64(0.5) * area) <= grow * grow:  # a sliver: an edge nothing is ever well inside
        edges[f, c, 0] = wp.vec4(0.0, 0.0, 0.0, 1.0)
        return _BOUNDED
    orient = wp.sign(area)
    for k in range(count):
        j = (k + 1) % count
        dx = px[j] - px[k]
        dy = py[j] - py[k]
        length = wp.sqrt(dx * dx + dy * dy)
        if length > wp.float64(0.0):
            nx = -dy * orient / length
            ny = dx * orient / length
            reach = wp.max(wp.max(wp.abs(px[k]), wp.abs(py[k])), wp.max(wp.abs(px[j]), wp.abs(py[j])))
            margin = wp.float64(EPS) * (face_scale + reach)
            edges[f, c, k] = wp.vec4(wp.float32(nx), wp.float32(ny), wp.float32(-(nx * px[k] + ny * py[k])), wp.float32(margin))
    return _BOUNDED


@wp.func
def _start_node(node: int, st: int, b: wp.vec4, rect: wp.array[wp.vec4], child: wp.array[wp.vec2i]) -> int:
    """Where a caster's rasterization into the unit rooted at ``node`` may start: down from it
    while exactly one child's rectangle overlaps the caster's box ``b`` (the other would be culled
    by bounds; a node the caster covers whole keeps both children), so the walk from the unit's
    root to the caster's corner of it is made once, here, instead of per visit."""
    k = node
    if st == _BOUNDED:
        while child[k][0] >= 0:
            kids = child[k]
            a = _overlaps(rect[kids[0]], b)
            c = _overlaps(rect[kids[1]], b)
            if a == c:
                break
            k = wp.where(a, kids[0], kids[1])
    return k


@wp.func
def _walk_units(root: int, st: int, b: wp.vec4, unit_of: wp.array[wp.int32], rect: wp.array[wp.vec4],
                child: wp.array[wp.vec2i], write: int, limit: int, pair_unit: wp.array[wp.int32],
                pair_start: wp.array[wp.int32]) -> int:
    """The units a caster of status ``st`` and box ``b`` is binned to (a walk over the top of its
    face's tree from ``root``): how many; the first ``limit`` of them are written from
    ``pair_unit[write]`` on, with the node to start from in each (``pair_start``, :func:`_start_node`)."""
    n = int(0)
    if st == _BOUNDED and not _overlaps(rect[root], b):
        return n
    stack = _Stack()  # nodes known to overlap: children are tested before they are pushed
    stack[0] = root
    top = int(1)
    while top > 0:
        top -= 1
        node = stack[top]
        if unit_of[node] >= 0:
            if n < limit:
                pair_unit[write + n] = unit_of[node]
                pair_start[write + n] = _start_node(node, st, b, rect, child)
            n += 1
            continue
        kids = child[node]
        if st != _BOUNDED or _overlaps(rect[kids[1]], b):
            stack[top] = kids[1]
            top += 1
        if st != _BOUNDED or _overlaps(rect[kids[0]], b):
            stack[top] = kids[0]
            top += 1
    return n


@wp.kernel(enable_backward=False)
def setup_casters_kernel(
    base: int, verts: wp.array[wp.vec3], normals: wp.array[wp.vec3], frames: wp.array[wp.mat33d], origin: wp.vec3d,
    ortho: int, z_near: wp.float64, near_radius: wp.float64, face_scale: wp.float64, face_root: wp.array[wp.int32],
    rect: wp.array[wp.vec4], unit_of: wp.array[wp.int32], child: wp.array[wp.vec2i],
    status: wp.array2d[wp.int32], edges: wp.array3d[wp.vec4], box: wp.array2d[wp.vec4], near: wp.array[wp.int32],
    count: wp.array[wp.int32], slot_unit: wp.array[wp.int32], slot_start: wp.array[wp.int32],
):
    """One caster in every image plane (:func:`_project_caster`), and how many work units the
    binning will give it in each (``count[face * C + caster]``: the first of the binning's two
    passes, made here).

    A caster whose box comes within ``near_radius`` of a point light may pass below the near plane
    inside a face's pyramid: it is unbounded there (no 2D culling). A caster wholly below the near
    plane and not near the light cannot reach the face's receivers. Faces without receivers, and
    faces whose receivers' pyramid the caster lies beside (:func:`_outside`), are skipped before
    any projection: on the test scenes a caster reaches one or two of the six faces."""
    c = base + wp.tid()
    n_casters = normals.shape[0]
    n = normals[c]  # status and count come zeroed (_SKIP, no unit): only the casters that reach a face write
    if n[0] == 0.0 and n[1] == 0.0 and n[2] == 0.0:  # the predicate never blocks with a zero normal
        return
    v0 = verts[3 * c]
    v1 = verts[3 * c + 1]
    v2 = verts[3 * c + 2]
    r0 = wp.vec3d(wp.float64(v0[0]), wp.float64(v0[1]), wp.float64(v0[2])) - origin
    r1 = wp.vec3d(wp.float64(v1[0]), wp.float64(v1[1]), wp.float64(v1[2])) - origin
    r2 = wp.vec3d(wp.float64(v2[0]), wp.float64(v2[1]), wp.float64(v2[2])) - origin
    is_near = bool(False)
    if ortho == 0:  # the box's distance from the light (origin subtracted: the same bits as before)
        lo = wp.min(wp.min(r0, r1), r2)
        hi = wp.max(wp.max(r0, r1), r2)
        gap = wp.max(wp.max(lo, -hi), wp.vec3d(wp.float64(0.0)))
        if wp.length(gap) < near_radius:
            is_near = True
            near[c] = 1
    for f in range(frames.shape[0]):
        root = face_root[f]
        if root < 0:
            continue
        m = frames[f]
        a0 = m * r0
        a1 = m * r1
        a2 = m * r2
        st = int(_SKIP)
        if is_near:
            if wp.max(wp.max(a0[2], a1[2]), a2[2]) > wp.float64(0.0):
                st = _UNBOUNDED
        elif not _outside(a0, a1, a2, rect[root], ortho):
            st = _project_caster(f, c, a0, a1, a2, ortho, z_near, face_scale, rect[root], edges, box)
        if st != _SKIP:
            status[f, c] = st
            t = f * n_casters + c  # the first SLOTS units kept: most casters have no more
            count[t] = _walk_units(root, st, box[f, c], unit_of, rect, child, SLOTS * t, SLOTS, slot_unit, slot_start)


# --- kernels --------------------------------------------------------------------------------------


@wp.struct
class Tree:
    """The kd-trees of all faces, nodes in one array; receivers in tree order."""

    rect: wp.array[wp.vec4]  # xmin, xmax, ymin, ymax in the image plane
    lower: wp.array[wp.vec3]  # 3D box of the node's receivers
    upper: wp.array[wp.vec3]
    child: wp.array[wp.vec2i]  # left, right; -1 for a leaf
    span: wp.array[wp.vec2i]  # receiver range [begin, end)
    parent: wp.array[wp.int32]
    positions: wp.array[wp.vec3]
    xy: wp.array[wp.vec2]  # each receiver's image-plane point, the one its leaf's rect bounds
    group_rect: wp.array[wp.vec4]  # at each group's first receiver: the rect of its GROUP receivers


@wp.struct
class Casters:
    """The caster table and, per face and caster, the projected caster's status, edges and box."""

    verts: wp.array[wp.vec3]
    normals: wp.array[wp.vec3]
    depth: wp.array[wp.int64]
    status: wp.array2d[wp.int32]
    edges: wp.array3d[wp.vec4]  # (face, caster, edge): nx, ny, c, margin
    box: wp.array2d[wp.vec4]


@wp.struct
class State:
    """What the rasterization accumulates: per node, receivers fully shadowed below it, whether a
    caster covered it whole, and optical depth added to all of it; per receiver, the same."""

    node_shadowed: wp.array[wp.int32]
    node_covered: wp.array[wp.int32]
    node_depth: wp.array[wp.int64]
    shadowed: wp.array[wp.int32]
    depth: wp.array[wp.int64]


@wp.func
def _plane_range(n: wp.vec3, o: wp.vec3, lo: wp.vec3, hi: wp.vec3, s: float) -> wp.vec2:
    """Least and greatest of ``s * dot(n, x - o)`` over the box ``[lo, hi]``."""
    a = s * n
    least = wp.vec3(wp.where(a[0] > 0.0, lo[0], hi[0]), wp.where(a[1] > 0.0, lo[1], hi[1]), wp.where(a[2] > 0.0, lo[2], hi[2]))
    most = wp.vec3(wp.where(a[0] > 0.0, hi[0], lo[0]), wp.where(a[1] > 0.0, hi[1], lo[1]), wp.where(a[2] > 0.0, hi[2], lo[2]))
    return wp.vec2(wp.dot(a, least - o), wp.dot(a, most - o))


@wp.func
def _edge_range(e: wp.vec4, r: wp.vec4) -> wp.vec2:
    """Least and greatest of the edge function over the rectangle ``r``."""
    x_lo = wp.where(e[0] > 0.0, r[0], r[1])
    x_hi = wp.where(e[0] > 0.0, r[1], r[0])
    y_lo = wp.where(e[1] > 0.0, r[2], r[3])
    y_hi = wp.where(e[1] > 0.0, r[3], r[2])
    return wp.vec2(e[0] * x_lo + e[1] * y_lo + e[2], e[0] * x_hi + e[1] * y_hi + e[2])


@wp.func
def _mark_shadowed(state: State, tree: Tree, node: int, root: int, count: int):
    """``count`` more receivers below ``node`` are fully shadowed: tell its ancestors up to ``root``."""
    k = node
    while k != root:
        k = tree.parent[k]
        state.node_shadowed[k] = state.node_shadowed[k] + count


@wp.struct
class CasterView:
    """One caster as one face sees it, with what every node decision about it needs."""

    c: int
    face: int
    bounded: int
    normal: wp.vec3
    v0: wp.vec3
    side: float  # the sign of the light's side of the caster's plane
    sure: int  # whether the light is clearly off the plane (else no depth decision is made)
    margin: float
    depth: wp.int64  # optical depth, -1 for opaque
    box: wp.vec4  # the projected box and edges, loaded once for every node and receiver
    e0: wp.vec4
    e1: wp.vec4
    e2: wp.vec4
    e3: wp.vec4


@wp.func
def _edge_of(view: CasterView, k: int) -> wp.vec4:
    if k == 0:
        return view.e0
    if k == 1:
        return view.e1
    if k == 2:
        return view.e2
    return view.e3


@wp.func
def _rect_culled(view: CasterView, r: wp.vec4) -> bool:
    """The node decisions' 2D culls (box, edges) for a rect of receivers of a bounded caster."""
    if not _overlaps(r, view.box):
        return True
    for k in range(4):
        e = _edge_of(view, k)
        if _edge_range(e, r)[1] < -e[3]:
            return True
    return False


@wp.func
def _point_culled(view: CasterView, q: wp.vec2, p: wp.vec3) -> bool:
    """The node decisions' culls for one receiver (a node of one point, its rect ``q`` and box
    ``p``): outside the caster's box or an edge, or in front of its plane. Float32 work that spares
    the float64 predicate most of the receivers of a leaf the caster only grazes; the box first
    (the cheapest, and for a small caster the one that rejects most)."""
    if view.bounded != 0:
        b = view.box
        out = (q[0] < b[0]) or (q[0] > b[1]) or (q[1] < b[2]) or (q[1] > b[3])
        if out:
            return True
        # as the node test of a rect that is one point: value < -margin culls
        e0 = view.e0[0] * q[0] + view.e0[1] * q[1] + view.e0[2] < -view.e0[3]
        e1 = view.e1[0] * q[0] + view.e1[1] * q[1] + view.e1[2] < -view.e1[3]
        e2 = view.e2[0] * q[0] + view.e2[1] * q[1] + view.e2[2] < -view.e2[3]
        e3 = view.e3[0] * q[0] + view.e3[1] * q[1] + view.e3[2] < -view.e3[3]
        if e0 or e1 or e2 or e3:
            return True
    if view.sure != 0:
        return view.side * wp.dot(view.normal, p - view.v0) > view.margin
    return False


# what a node decision can be: the counter it goes to, or descend
_DESCEND, _CULL_BOUNDS, _CULL_DEPTH, _CULL_EDGE, _CULL_FULL, _SHADOW_NODE = -1, 1, 2, 3, 4, 6


@wp.func
def _classify(node: int, view: CasterView, tree: Tree, casters: Casters, state: State) -> int:
    """Cull the node, shadow it whole, or descend into it, each with a margin above rounding."""
    span = tree.span[node]
    if state.node_shadowed[node] == span[1] - span[0]:
        return _CULL_FULL
    rect = tree.rect[node]
    if view.bounded != 0 and not _overlaps(rect, view.box):
        return _CULL_BOUNDS
    behind = False
    if view.sure != 0:
        depth = _plane_range(view.normal, view.v0, tree.lower[node], tree.upper[node], view.side)
        if depth[0] > view.margin:  # every receiver between the light and the caster's plane
            return _CULL_DEPTH
        behind = depth[1] < -view.margin
    if view.bounded == 0:
        return _DESCEND
    inside = True
    for k in range(4):
        e = _edge_of(view, k)
        r = _edge_range(e, rect)
        if r[1] < -e[3]:
            return _CULL_EDGE
        if r[0] <= e[3]:
            inside = False
    if inside and behind:
        return _SHADOW_NODE
    return _DESCEND


@wp.func
def _shadow_node(node: int, root: int, view: CasterView, tree: Tree, state: State):
    """Every receiver below ``node`` is behind the caster: covered by an opaque one, or attenuated."""
    if view.depth < wp.int64(0):
        span = tree.span[node]
        fresh = span[1] - span[0] - state.node_shadowed[node]
        state.node_covered[node] = 1
        state.node_shadowed[node] = span[1] - span[0]
        _mark_shadowed(state, tree, node, root, fresh)
    else:
        state.node_depth[node] = state.node_depth[node] + view.depth


@wp.kernel(enable_backward=False)
def bin_casters_kernel(
    base: int, active: wp.array[wp.int32], face_root: wp.array[wp.int32], unit_of: wp.array[wp.int32],
    rect: wp.array[wp.vec4], child: wp.array[wp.vec2i], status: wp.array2d[wp.int32], box: wp.array2d[wp.vec4],
    offset: wp.array[wp.int32], count: wp.array[wp.int32], slot_unit: wp.array[wp.int32],
    slot_start: wp.array[wp.int32], pair_unit: wp.array[wp.int32], pair_start: wp.array[wp.int32],
):
    """Casters binned to work units by walking the top of their face's kd-tree (the nodes above
    the units): a bounded caster goes to each unit whose rectangle its projected box overlaps, an
    unbounded one to every unit of the face; the same test the rasterizer would make at the unit's
    root, so each unit gets exactly the casters it would otherwise have picked out of all of them.
    One thread per (face, caster) with a unit (``active``, flat indices; ``setup_casters_kernel``
    counted them and kept the first ``SLOTS`` units), writing its units from ``offset[thread]`` on:
    copied from the slots, walked again only for a caster with more units."""
    t = base + wp.tid()
    n_casters = status.shape[1]
    f = active[t] // n_casters
    c = active[t] % n_casters
    k = active[t]
    n = count[k]
    if n <= SLOTS:
        for j in range(n):
            pair_unit[offset[t] + j] = slot_unit[SLOTS * k + j]
            pair_start[offset[t] + j] = slot_start[SLOTS * k + j]
    else:
        _walk_units(face_root[f], status[f, c], box[f, c], unit_of, rect, child, offset[t], n, pair_unit, pair_start)


def _bin_casters(casters: Casters, tree: Tree, units: np.ndarray, face_root: np.ndarray, walk: dict,
                 unit_of: wp.array, device: str, threads: int) -> tuple[wp.array, wp.array, wp.array, int]:
    """Per work unit, the casters to rasterize into it, ascending: ``unit_start`` ``(U + 1,)`` and
    ``unit_casters``, a CSR list, the node each starts from (``_start_node``), and the list's
    length (pairs of unit and caster). ``walk``: each (face, caster)'s number of units, flat, and its first units
    (``_setup_casters``)."""
    n_casters = casters.status.shape[1]
    counts = walk["count"].numpy()
    active = np.flatnonzero(counts).astype(np.int32)
    counts = counts[active]
    offset = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int32)
    pairs = int(counts.sum())
    pair_unit = wp.zeros(max(pairs, 1), dtype=wp.int32, device=device)
    pair_start = wp.zeros(max(pairs, 1), dtype=wp.int32, device=device)
    parallel.launch_chunked(bin_casters_kernel, len(active), device=device, threads=threads, chunks_per_thread=_chunks(threads), min_chunk=4096,
                            inputs=[wp.array(active, dtype=wp.int32, device=device),
                                    wp.array(face_root, dtype=wp.int32, device=device), unit_of, tree.rect, tree.child,
                                    casters.status, casters.box, wp.array(offset, dtype=wp.int32, device=device),
                                    walk["count"], walk["slot_unit"], walk["slot_start"]],
                            outputs=[pair_unit, pair_start])
    pu = pair_unit.numpy()[:pairs]
    pc = np.repeat(active % n_casters, counts).astype(np.int32)
    # a unit's casters stay ascending, as a scan over all took them (a radix sort on 16-bit units)
    order = np.argsort(pu.astype(np.uint16) if len(units) <= 1 << 16 else pu, kind="stable")
    start = np.concatenate([[0], np.cumsum(np.bincount(pu, minlength=len(units)))]).astype(np.int32)
    ps = pair_start.numpy()[:pairs][order]
    return (wp.array(start, dtype=wp.int32, device=device), wp.array(pc[order] if pairs else np.zeros(1, np.int32),
            dtype=wp.int32, device=device), wp.array(ps if pairs else np.zeros(1, np.int32), dtype=wp.int32,
            device=device), pairs)


def _make_rasterize_kernel(directional: bool, translucent: bool):
    """One thread per work unit (a subtree of one face's kd-tree): every caster of the unit's bin
    (those whose projected box overlaps the unit's rectangle, and the unbounded ones) is rasterized
    into the subtree. Units own their nodes and receivers, so threads never share a write."""

    @wp.func
    def view_of(c: int, face: int, status: int, casters: Casters, s: wp.vec3, scale: float) -> CasterView:
        view = CasterView()
        view.c = c
        view.face = face
        view.bounded = int(status == _BOUNDED)
        view.normal = casters.normals[c]
        view.v0 = casters.verts[3 * c]
        view.margin = EPS * wp.length(view.normal) * scale
        light_side = wp.dot(view.normal, s - view.v0)
        view.sure = int(wp.abs(light_side) > view.margin)
        if wp.static(directional):
            light_side = wp.dot(view.normal, s)
            view.sure = int(wp.abs(light_side) > EPS * wp.length(view.normal))
        view.side = wp.sign(light_side)
        if view.bounded != 0:
            view.box = casters.box[face, c]
            view.e0 = casters.edges[face, c, 0]
            view.e1 = casters.edges[face, c, 1]
            view.e2 = casters.edges[face, c, 2]
            view.e3 = casters.edges[face, c, 3]
        view.depth = wp.int64(-1)
        if wp.static(translucent):
            view.depth = casters.depth[c]
        return view

    @wp.func
    def test_leaf(node: int, root: int, view: CasterView, tree: Tree, casters: Casters, state: State, s: wp.vec3) -> wp.vec3i:
        """The shared predicate for each receiver of a leaf not yet fully shadowed and not culled
        by the float32 tests (its group's rect, then its own point); how many were tested, how many
        culled, and how many groups were culled."""
        span = tree.span[node]
        v = casters.verts
        tested = int(0)
        culled = int(0)
        groups = int(0)
        g = span[0]
        while g < span[1]:
            g_end = wp.min(g + GROUP, span[1])
            if view.bounded != 0:
                if _rect_culled(view, tree.group_rect[g]):
                    groups += 1
                    g = g_end
                    continue
            for i in range(g, g_end):
                if state.shadowed[i] != 0:
                    continue
                p = tree.positions[i]
                if _point_culled(view, tree.xy[i], p):
                    culled += 1
                    continue
                tested += 1
                hit = bool(False)
                if wp.static(directional):
                    hit = seg_tri_blocked_dir(p, s, v[3 * view.c], v[3 * view.c + 1], v[3 * view.c + 2])
                else:
                    hit = seg_tri_blocked_point(p, s, v[3 * view.c], v[3 * view.c + 1], v[3 * view.c + 2])
                if hit:
                    if view.depth < wp.int64(0):
                        state.shadowed[i] = 1
                        state.node_shadowed[node] = state.node_shadowed[node] + 1
                        _mark_shadowed(state, tree, node, root, 1)
                    else:
                        state.depth[i] = state.depth[i] + view.depth
            g = g_end
        return wp.vec3i(tested, culled, groups)

    @wp.kernel(enable_backward=False, module="unique")
    def rasterize_kernel(
        base: int, units: wp.array[wp.vec2i], unit_start: wp.array[wp.int32], unit_casters: wp.array[wp.int32],
        start_node: wp.array[wp.int32], tree: Tree, casters: Casters, s: wp.vec3, scale: float, state: State, counters: wp.array2d[wp.int64],
    ):
        u = base + wp.tid()
        root = units[u][0]
        face = units[u][1]
        stack = _Stack()
        counts = _Counts()  # kept local and written once: rows of neighbouring units share cache lines
        for j in range(unit_start[u], unit_start[u + 1]):  # the unit's bin (bin_casters_kernel)
            c = unit_casters[j]
            status = casters.status[face, c]
            counts[7] += wp.int64(1)
            view = view_of(c, face, status, casters, s, scale)
            stack[0] = start_node[j]  # marks still go up to the unit's root
            top = int(1)
            while top > 0:
                top -= 1
                node = stack[top]
                counts[0] += wp.int64(1)
                decision = _classify(node, view, tree, casters, state)
                if decision == _SHADOW_NODE:
                    _shadow_node(node, root, view, tree, state)
                if decision != _DESCEND:
                    counts[decision] += wp.int64(1)
                    continue
                kids = tree.child[node]
                if kids[0] >= 0:
                    stack[top] = kids[0]
                    stack[top + 1] = kids[1]
                    top += 2
                else:
                    tc = test_leaf(node, root, view, tree, casters, state, s)
                    counts[5] += wp.int64(tc[0])
                    counts[8] += wp.int64(tc[1])
                    counts[9] += wp.int64(tc[2])
        for k in range(10):
            counters[u, k] = counts[k]

    return rasterize_kernel


_RASTERIZE = {(d, t): _make_rasterize_kernel(d, t) for d in (False, True) for t in (False, True)}


@wp.kernel(enable_backward=False)
def resolve_visibility_kernel(
    base: int, tree: Tree, state: State, leaves: wp.array[wp.int32], ids: wp.array[wp.int32], translucent: int,
    visibility: wp.array[wp.float32],
):
    """Per leaf, then per receiver of it: shadowed if it or a node above it was covered; else the
    transmittance of its own and its nodes' optical depths (fixed point, so the sum is raycast's to
    the bit). The walk up is made once per leaf."""
    leaf = leaves[base + wp.tid()]
    covered = bool(False)
    above = wp.int64(0)
    k = leaf
    while k >= 0:
        if state.node_covered[k] != 0:
            covered = True
        above += state.node_depth[k]
        k = tree.parent[k]
    span = tree.span[leaf]
    for i in range(span[0], span[1]):
        if covered or state.shadowed[i] != 0:
            visibility[ids[i]] = 0.0
        elif translucent != 0:
            visibility[ids[i]] = wp.float32(_transmittance(above + state.depth[i]))
        else:
            visibility[ids[i]] = 1.0


# --- host -----------------------------------------------------------------------------------------


def _receiver_box(pos: wp.array, device: str, threads: int) -> np.ndarray:
    """``(2, 3)`` the receivers' box: per block in a kernel, then over the blocks (NumPy's
    ``min(axis=0)`` over an ``(N, 3)`` array took 16 ms at 413k receivers)."""
    n_blocks = -(-pos.shape[0] // BLOCK)
    lower = wp.empty(n_blocks, dtype=wp.vec3, device=device)
    upper = wp.empty(n_blocks, dtype=wp.vec3, device=device)
    parallel.launch_chunked(block_bounds_kernel, n_blocks, device=device, threads=threads, min_chunk=64,
                            chunks_per_thread=_chunks(threads), inputs=[pos], outputs=[lower, upper])
    return np.stack([lower.numpy().min(axis=0), upper.numpy().max(axis=0)])


def _chunks(threads: int) -> int:
    """Chunks per thread of a launch: one on one thread (a launch packs its arguments, 0.1-0.3 ms
    with the trees' structs), else four (balance between threads)."""
    return 1 if threads == 1 else 4


def _build_forest(positions: np.ndarray, frames: np.ndarray, ortho: bool, origin: np.ndarray, config: AfsmConfig,
                  threads: int, device: str, timings: dict) -> tuple[Tree, dict]:
    """Project the receivers and build every face's kd-tree (``trees.build_kd_forest``); returns
    the tree and its ``ids`` (Warp: the receiver of each tree position), ``leaves`` (Warp),
    ``units`` ``(U, 2)`` (subtree root, face) and ``face_root`` ``(F,)`` (-1: no receivers)."""
    t0 = time.perf_counter()
    n = len(positions)
    pos = wp.array(positions, dtype=wp.vec3, device=device)
    if ortho:  # quantize over the extent of the receivers' box (corners projected); cube faces span [-1, 1]
        box = _receiver_box(pos, device, threads)
        corners = np.stack(np.meshgrid(*zip(*box), indexing="ij"), -1)
        uv = corners.reshape(-1, 3).astype(np.float64) @ frames[0, :2].T
        lo, hi = uv.min(axis=0), uv.max(axis=0)
    else:
        lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    shift = _INDEX_BITS if n < (1 << _INDEX_BITS) else 0  # keys hold 35 bits: 21 more for the index
    xy = wp.empty(n, dtype=wp.vec2, device=device)
    key = wp.empty(n, dtype=wp.uint64, device=device)
    parallel.launch_chunked(project_receivers_kernel, -(-n // BLOCK), device=device, threads=threads, chunks_per_thread=_chunks(threads), min_chunk=64,
                            inputs=[pos, wp.vec3d(*origin), wp.array(frames, dtype=wp.mat33d, device=device), int(ortho),
                                    wp.vec2d(*lo), wp.vec2d(*(1.0 / np.where(hi > lo, hi - lo, 1.0))),
                                    wp.uint64(shift)], outputs=[xy, key])
    timings["project"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    keys = key.numpy()
    if shift:
        keys.sort()  # in place, on the Warp array's memory: the order among equal keys changes no result
        order = wp.zeros(0, dtype=wp.int32, device=device)
    else:
        perm = np.argsort(keys)
        keys = key = wp.array(keys[perm], dtype=wp.uint64, device=device)
        keys = keys.numpy()
        order = wp.array(perm.astype(np.int32), dtype=wp.int32, device=device)
    # receivers at the light (the largest key) are in no tree
    tree_start = np.searchsorted(keys, (np.arange(len(frames) + 1, dtype=np.uint64) << np.uint64(32)) << np.uint64(shift))
    n_tree = int(tree_start[-1])
    forest = build_kd_forest(key, shift, tree_start, config.leaf_size, config.depth_cap,
                             max(UNITS, UNITS_PER_THREAD * threads), device)
    ids = wp.empty(n_tree, dtype=wp.int32, device=device)
    tree_xy = wp.empty(n_tree, dtype=wp.vec2, device=device)
    tree_pos = wp.empty(n_tree, dtype=wp.vec3, device=device)
    parallel.launch_chunked(gather_receivers_kernel, -(-n_tree // BLOCK), device=device, threads=threads, chunks_per_thread=_chunks(threads), min_chunk=64,
                            inputs=[key, wp.uint64((1 << shift) - 1), order, xy, pos], outputs=[ids, tree_xy, tree_pos])
    tree = _node_bounds(forest, tree_xy, tree_pos, device, threads)
    timings["build"] = time.perf_counter() - t0
    return tree, {"ids": ids, "leaves": forest["leaves"], "units": forest["units"], "face_root": forest["root"]}


def _node_bounds(forest: dict, xy: wp.array, positions: wp.array, device: str, threads: int) -> Tree:
    """Leaf bounds in a kernel over the leaves, inner nodes from their children in one thread."""
    n_nodes = forest["span"].shape[0]
    tree = Tree()
    tree.rect = wp.empty(n_nodes, dtype=wp.vec4, device=device)
    tree.lower = wp.empty(n_nodes, dtype=wp.vec3, device=device)
    tree.upper = wp.empty(n_nodes, dtype=wp.vec3, device=device)
    tree.child, tree.span, tree.parent = forest["child"], forest["span"], forest["parent"]
    tree.positions, tree.xy = positions, xy
    tree.group_rect = wp.empty(xy.shape[0], dtype=wp.vec4, device=device)
    leaves = forest["leaves"]
    parallel.launch_chunked(leaf_bounds_kernel, leaves.shape[0], device=device, threads=threads, chunks_per_thread=_chunks(threads), min_chunk=1024,
                            inputs=[leaves, tree.span, xy, positions],
                            outputs=[tree.rect, tree.lower, tree.upper, tree.group_rect])
    wp.launch(inner_bounds_kernel, dim=1, device=device, inputs=[n_nodes, tree.child],
              outputs=[tree.rect, tree.lower, tree.upper])
    return tree


def _setup_casters(scene: Scene, frames: np.ndarray, ortho: bool, origin: np.ndarray, tree: Tree, forest: dict,
                   device: str, threads: int):
    """The casters in every image plane: the table, the near-light count, each (face, caster)'s
    number of units ``(F * C,)`` with the first ``SLOTS`` of them (``walk``: Warp arrays) and each
    node's unit (-1: none; Warp)."""
    table = scene.device_casters(device)
    unit_of = np.full(tree.parent.shape[0], -1, np.int32)
    unit_of[forest["units"][:, 0]] = np.arange(len(forest["units"]), dtype=np.int32)
    unit_of = wp.array(unit_of, dtype=wp.int32, device=device)
    casters = Casters()
    casters.verts, casters.normals, casters.depth = table.verts, table.normals, table.depth
    shape = (len(frames), table.count)
    casters.status = wp.zeros(shape, dtype=wp.int32, device=device)  # _SKIP
    casters.edges = wp.empty((*shape, 4), dtype=wp.vec4, device=device)
    casters.box = wp.empty(shape, dtype=wp.vec4, device=device)  # read only where bounded
    near = wp.zeros(table.count, dtype=wp.int32, device=device)
    walk = {"count": wp.zeros(shape[0] * shape[1], dtype=wp.int32, device=device),
            "slot_unit": wp.empty(SLOTS * shape[0] * shape[1], dtype=wp.int32, device=device),
            "slot_start": wp.empty(SLOTS * shape[0] * shape[1], dtype=wp.int32, device=device)}
    parallel.launch_chunked(setup_casters_kernel, shape[1], device=device, threads=threads, chunks_per_thread=_chunks(threads), min_chunk=2048,
              inputs=[casters.verts, casters.normals, wp.array(frames, dtype=wp.mat33d, device=device), wp.vec3d(*origin),
                      int(ortho), NEAR_REL * scene.scale, 2.0 * NEAR_REL * scene.scale, scene.scale if ortho else 1.0,
                      wp.array(forest["face_root"], dtype=wp.int32, device=device), tree.rect, unit_of, tree.child],
              outputs=[casters.status, casters.edges, casters.box, near, walk["count"], walk["slot_unit"],
                       walk["slot_start"]])
    return casters, int(near.numpy().sum()), walk, unit_of


def _new_state(n_nodes: int, n_receivers: int, device: str) -> State:
    state = State()
    state.node_shadowed = wp.zeros(n_nodes, dtype=wp.int32, device=device)
    state.node_covered = wp.zeros(n_nodes, dtype=wp.int32, device=device)
    state.node_depth = wp.zeros(n_nodes, dtype=wp.int64, device=device)
    state.shadowed = wp.zeros(n_receivers, dtype=wp.int32, device=device)
    state.depth = wp.zeros(n_receivers, dtype=wp.int64, device=device)
    return state


def afsm(
    scene: Scene,
    receivers: Receivers,
    light: Light,
    *,
    config: AfsmConfig | None = None,
    threads: int | None = None,
    device: str = "cpu",
    progress=None,
) -> ShadowResult:
    """Exact hard shadows of a point, spot or directional light at ``receivers``.

    Args:
        scene: the casters.
        receivers: ``N`` receiver points, gathered first (the tree is built over all of them).
        light: :class:`PointLight`, :class:`SpotLight` (shadows in every direction; the cone
            limits emission, not visibility) or :class:`DirectionalLight`; an area light gives the
            hard shadow of its centre, as every hard-shadow method does.
        config: :class:`AfsmConfig`.
        threads: CPU threads, default all cores; results do not depend on it.
        device: Warp device.
        progress: optional ``callback(done, total)`` over work units.

    Returns:
        :class:`ShadowResult`: ``visibility`` ``(N,)`` float32 (0 or 1; the transmittance where
        casters are semi-transparent), equal bit for bit to :func:`warpshadow.raycast.raycast`.
    """
    from .select import check_light

    check_light("afsm", light)  # a dome or a soft sun has no centre: refused, naming raycast
    if light.is_area:  # a hard-shadow method: an area light shines from its centre (DESIGN.md)
        light = PointLight(position=light.center, intensity=light.intensity, color=light.color, shadow=light.shadow)
    if not isinstance(light, (PointLight, DirectionalLight)):
        raise ValueError(f"afsm takes point, spot, directional and area lights, not {type(light).__name__}")
    if not isinstance(receivers, Receivers):
        raise TypeError(f"receivers must be warpshadow.Receivers, got {type(receivers).__name__}")
    config = config or AfsmConfig()
    threads = parallel.default_threads() if threads is None else int(threads)
    timings, counters = {}, {}
    sample = light.hard_sample()[0]
    directional, translucent = bool(sample[3] == 0.0), scene.opacity is not None
    kernel = _RASTERIZE[(directional, translucent)]
    t0 = time.perf_counter()
    wp.load_module(kernel.module, device=device)
    wp.load_module(resolve_visibility_kernel.module, device=device)  # the module of every host-side kernel here
    timings["compile"] = time.perf_counter() - t0

    n = len(receivers)
    visibility = wp.ones(n, dtype=wp.float32, device=device)
    frames, ortho = _faces(light)
    origin = np.zeros(3) if ortho else sample[:3].astype(np.float64)
    if n == 0 or not len(scene.caster_ids()):
        return ShadowResult("afsm", visibility.numpy(), None, 1, timings, {"afsm/receivers": n}, config)
    tree, forest = _build_forest(receivers.positions, frames, ortho, origin, config, threads, device, timings)
    units = forest["units"]
    t0 = time.perf_counter()
    casters, n_near, unit_counts, unit_of = _setup_casters(scene, frames, ortho, origin, tree, forest, device, threads)
    timings["caster setup"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    unit_start, unit_casters, start_node, pairs = _bin_casters(casters, tree, units, forest["face_root"], unit_counts, unit_of,
                                                   device, threads)
    timings["binning"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    n_tree, n_nodes = tree.positions.shape[0], tree.parent.shape[0]
    state = _new_state(n_nodes, n_tree, device)
    unit_counters = wp.zeros((len(units), len(_COUNTERS)), dtype=wp.int64, device=device)
    parallel.launch_chunked(kernel, len(units), device=device, threads=threads, chunks_per_thread=_chunks(threads), min_chunk=1, progress=progress,
                            inputs=[wp.array(units, dtype=wp.vec2i, device=device), unit_start, unit_casters, start_node, tree,
                                    casters, wp.vec3(*sample[:3]),
                                    float(scene.scale), state], outputs=[unit_counters])
    timings["rasterize"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    leaves = forest["leaves"]
    parallel.launch_chunked(resolve_visibility_kernel, leaves.shape[0], device=device, threads=threads, chunks_per_thread=_chunks(threads),
                            inputs=[tree, state, leaves, forest["ids"], int(translucent)], outputs=[visibility],
                            min_chunk=256)
    timings["resolve"] = time.perf_counter() - t0
    totals = unit_counters.numpy().sum(axis=0)
    counters = {f"afsm/{name}": int(v) for name, v in zip(_COUNTERS, totals)}
    counters.update({"afsm/receivers": n, "afsm/nodes": n_nodes, "afsm/work units": len(units),
                     "afsm/unit caster pairs": pairs, "afsm/casters": casters.normals.shape[0],
                     "afsm/near-light triangles": n_near, "afsm/faces": len(frames)})
    return ShadowResult("afsm", visibility.numpy(), None, 1, timings, counters, config)
