"""AFSM's casters in the image planes: clipped, projected, turned into edge functions, and binned
to the work units whose rectangles their boxes overlap.

The set-up projects 8 casters at a time in float64 vectors (:mod:`.caster_simd`, the same bits;
casters near the light or clipped by the near plane stay scalar), then walks each to its units.
Caster set-up, main alternated in one process, 512^2, medians of 7: city 1.49x / 1.33x (1 / 2
threads), tree sun 1.20x / 1.12x, tree lamp 1.23x / 1.24x, soup 1.23x / 1.20x. The walks (to the
units, on to the start node, and the binning's) test a node's two children from one record of
their rectangles (``kids_rect_kernel``, :func:`.caster_simd.kids_overlap`: one 4-wide compare
instead of two scalar overlap tests on two rectangles): set-up alone, against the vectorised one
alternated, medians of 25, 1 / 2 threads: city 1.16x / 1.09x, tree sun 1.21x / 1.09x, tree lamp
1.12x / 1.09x, soup 1.14x / 1.13x.

Counted, not built: dropping a (unit, caster) pair at binning when the caster's plane (or its
distance from the light) puts every receiver of the start node in front of it. On the city at
512^2 that drops 7.2k of 37.4k pairs; 5.6k of them (the plane test) the rasterizer already culls
by depth at their first node, so it would save one view load and one node test a pair (a few
tenths of a millisecond); on the tree and the soup it drops 1-3% of the pairs.

Tried and dropped (same bits, each against the vectorised set-up alternated in one locked
process, 512^2, one thread, medians of 25 set-up calls), for the walks to the units, now most of
the set-up (city 2.4 of 3.7 ms, tree sun 3.5 of 4.4, soup 3.1 of 3.8):
- a 32 x 32 grid per face over its root rectangle, each cell holding where the walk of any box
  inside it goes (down while one child's rectangle misses the cell), the walk started there for
  a box inside one cell (76% of the city's): set-up 1.00x city, 0.95x tree sun, tree lamp, soup
  (with a stricter rule, one child's rectangle containing the cell, its paths stopped about five
  levels down on the city, short of the units at about ten);
- the eight casters of a block walked in lock step, one step of each walk a round (a native
  snippet, so that their chains of loads overlap): 0.96x city, 0.84x tree sun, 0.86x tree lamp,
  0.77x soup; with selects instead of the per-lane branches, every lane stepping each round,
  0.86x, 0.97x, 0.89x, 1.03x: the walks do not gain from overlapping their loads);
- the walks' loop as one native function reading the kd-tree by raw pointers (no stride or sign
  arithmetic on the chain of dependent loads) and the children's overlap bits by one mask move:
  set-up 1.01x tree sun, 1.01x tree lamp, 1.07x city, 0.93x soup (perf: 75% of the tree's set-up
  samples are in the walks, a chain of about 13 dependent levels a caster);
- a block's shared path: the union of the block's bounded boxes walked down from the root once
  (exact: a box inside the union misses every child the union misses, and the rectangles nest),
  each caster's walk started where that walk stopped: set-up, two runs, medians of 30 and 40,
  tree sun 0.95x / 0.95x, tree lamp 0.95x / 0.94x, city 1.16x / 1.13x, soup 0.98x / 0.96x (the
  tree's neighbouring casters in the table are too far apart for a shared path);
- the casters reordered once per scene (cached) in the Morton order of their centroids, with the
  shared path: set-up 1.01-1.16x but rasterize 0.91-1.00x (tree sun points culled 1.01M -> 1.15M:
  the order in which a unit's casters shadow its receivers changes how many stay live); by
  descending area: set-up 0.84-0.98x, rasterize 0.95-1.05x. The table's own (mesh) order is kept."""

from __future__ import annotations

import numpy as np
import warp as wp

from .. import parallel
from ..scene import Scene
from .caster_simd import LANES, KidsRect, kids_overlap, setup_lanes
from .forest import BLOCK, EPS, Tree, _opts, _overlaps, _reused, _Stack

wp.set_module_options({"enable_backward": False})

#: Near plane of the cube faces, and the radius around a point light inside which a caster
#: counts as near-light, as fractions of ``Scene.scale``.
NEAR_REL = 1e-4
_SKIP, _BOUNDED, _UNBOUNDED = 0, 1, 2
#: Units per caster kept by the counting walk (``setup_casters_kernel``) for the binning to copy;
#: a caster with more is walked again. On the tree at 512^2 15% of the casters reach 3-5 units (a
#: corner of four is common): binning, one thread, 2 slots / 4 slots 3.01 / 1.60 ms (tree sun),
#: 3.69 / 2.42 (tree lamp), 1.83 / 1.60 (city).
SLOTS = 4
_NOOP_EDGE = wp.constant(wp.vec4(0.0, 0.0, 1.0e30, 0.0))  # never culls, never forbids a whole node


@wp.struct
class Casters:
    """The caster table and, per face and caster, the projected caster's status, edges and box."""

    verts: wp.array[wp.vec3]
    normals: wp.array[wp.vec3]
    depth: wp.array[wp.int64]
    status: wp.array2d[wp.int32]
    edges: wp.array3d[wp.vec4]  # (face, caster, edge): nx, ny, c, margin
    box: wp.array2d[wp.vec4]


@wp.func
def _outside(a0: wp.vec3d, a1: wp.vec3d, a2: wp.vec3d, r: wp.vec4, ortho: int) -> bool:
    """Whether the triangle ``a0 a1 a2`` (face coordinates) lies wholly beyond one side of the
    pyramid (a slab for a directional light) through the face's root rectangle ``r``, grown by
    the box margin: no receiver of the face is then behind it (a segment from the light to a
    receiver stays inside that pyramid)."""
    reach = wp.max(wp.max(wp.abs(r[0]), wp.abs(r[1])), wp.max(wp.abs(r[2]), wp.abs(r[3])))
    g = wp.float64(EPS) * (wp.float64(1.0) + wp.float64(reach))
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
def _start_node(node: int, st: int, b: wp.vec4, kids_rect: wp.array[KidsRect], child: wp.array[wp.vec2i]) -> int:
    """Where a caster's rasterization into the unit rooted at ``node`` may start: down from it
    while exactly one child's rectangle overlaps the caster's box ``b`` (the other would be culled
    by bounds; a node the caster covers whole keeps both children), so the walk from the unit's
    root to the caster's corner of it is made once, here, instead of per visit."""
    k = node
    if st == _BOUNDED:
        while child[k][0] >= 0:
            kids = child[k]
            m = kids_overlap(kids_rect, k, b)
            if m == 0 or m == 3:
                break
            k = wp.where(m == 1, kids[0], kids[1])
    return k


@wp.func
def _walk_units(root: int, st: int, b: wp.vec4, unit_of: wp.array[wp.int32], rect: wp.array[wp.vec4],
                child: wp.array[wp.vec2i], kids_rect: wp.array[KidsRect], write: int, limit: int,
                pair_unit: wp.array[wp.int32], pair_start: wp.array[wp.int32]) -> int:
    """The units a caster of status ``st`` and box ``b`` is binned to (a walk over the top of its
    face's tree from ``root``): how many; the first ``limit`` of them are written from
    ``pair_unit[write]`` on, with the node to start from in each (``pair_start``, :func:`_start_node`)."""
    n = int(0)
    if st == _BOUNDED and not _overlaps(rect[root], b):
        return n
    k = root
    if st == _BOUNDED:
        # most casters are small: down from the root while exactly one child overlaps (a select, not
        # a push and a pop per level), to the caster's one unit or to the node where the walk forks
        while unit_of[k] < 0:  # the nodes above the units are inner nodes
            kids = child[k]
            m = kids_overlap(kids_rect, k, b)
            if m == 0:
                return n
            if m == 3:
                break
            k = wp.where(m == 1, kids[0], kids[1])
        if unit_of[k] >= 0:
            if limit > 0:
                pair_unit[write] = unit_of[k]
                pair_start[write] = _start_node(k, st, b, kids_rect, child)
            return 1
    stack = _Stack()  # nodes known to overlap: children are tested before they are pushed
    stack[0] = k
    top = int(1)
    while top > 0:
        top -= 1
        node = stack[top]
        if unit_of[node] >= 0:
            if n < limit:
                pair_unit[write + n] = unit_of[node]
                pair_start[write + n] = _start_node(node, st, b, kids_rect, child)
            n += 1
            continue
        kids = child[node]
        m = int(3)
        if st == _BOUNDED:
            m = kids_overlap(kids_rect, node, b)
        if (m & 2) != 0:
            stack[top] = kids[1]
            top += 1
        if (m & 1) != 0:
            stack[top] = kids[0]
            top += 1
    return n


@wp.func
def _setup_caster(
    c: int, verts: wp.array[wp.vec3], normals: wp.array[wp.vec3], frames: wp.array[wp.mat33d], origin: wp.vec3d,
    ortho: int, z_near: wp.float64, near_radius: wp.float64, face_scale: wp.float64, face_root: wp.array[wp.int32],
    rect: wp.array[wp.vec4],
    status: wp.array2d[wp.int32], edges: wp.array3d[wp.vec4], box: wp.array2d[wp.vec4], near: wp.array[wp.int32],
):
    """Caster ``c`` in every image plane (:func:`_project_caster`): its status, box and edges in
    each face (``setup_casters_kernel`` then walks it to its units).

    A caster whose box comes within ``near_radius`` of a point light may pass below the near plane
    inside a face's pyramid: it is unbounded there (no 2D culling). A caster wholly below the near
    plane and not near the light cannot reach the face's receivers. Faces without receivers, and
    faces whose receivers' pyramid the caster lies beside (:func:`_outside`), are skipped before
    any projection: on the test scenes a caster reaches one or two of the six faces."""
    n = normals[c]  # status comes zeroed (_SKIP): only the casters that reach a face write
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


@wp.kernel(enable_backward=False)
def kids_rect_kernel(base: int, child: wp.array[wp.vec2i], rect: wp.array[wp.vec4], kids_rect: wp.array[KidsRect]):
    """Each inner node's children's rectangles in one record (:func:`.caster_simd.kids_overlap`),
    a block of ``BLOCK`` nodes per thread."""
    first = (base + wp.tid()) * BLOCK
    for k in range(first, wp.min(first + BLOCK, child.shape[0])):
        kids = child[k]
        if kids[0] >= 0:
            a = rect[kids[0]]
            c = rect[kids[1]]
            kids_rect[k] = KidsRect(a[0], a[2], c[0], c[2], a[1], a[3], c[1], c[3])


@wp.kernel(enable_backward=False)
def setup_casters_kernel(
    base: int, verts: wp.array[wp.vec3], normals: wp.array[wp.vec3], frames: wp.array[wp.mat33d], origin: wp.vec3d,
    ortho: int, z_near: wp.float64, near_radius: wp.float64, face_scale: wp.float64, face_root: wp.array[wp.int32],
    rect: wp.array[wp.vec4], unit_of: wp.array[wp.int32], child: wp.array[wp.vec2i],
    status: wp.array2d[wp.int32], edges: wp.array3d[wp.vec4], box: wp.array2d[wp.vec4], near: wp.array[wp.int32],
    count: wp.array[wp.int32], slot_unit: wp.array[wp.int32], slot_start: wp.array[wp.int32],
    kids_rect: wp.array[KidsRect],
):
    """:func:`_setup_caster` for a block of ``caster_simd.LANES`` casters per thread, and how many
    work units the binning will give each in each face (``count[face * C + caster]``: the first of
    the binning's two passes, made here). The block is projected in float64 vectors
    (:func:`.caster_simd.setup_lanes`, the same bits); the casters it leaves (near the light,
    clipped by the near plane, not finite), the table's last partial block and all of them under
    CUDA go to the scalar :func:`_setup_caster`. The walks to the units come after, one caster
    at a time, from this one place (with a second call site in the scalar function the tree's
    set-up was 0.91x the old kernel's instead of 1.06x)."""
    first = (base + wp.tid()) * LANES
    n_casters = normals.shape[0]
    last = wp.min(first + LANES, n_casters)
    left = wp.uint64((1 << LANES) - 1)  # every lane to the scalar set-up, unless the vector one takes them
    if last - first == LANES:
        left = setup_lanes(first, verts, normals, frames, origin, ortho, z_near, near_radius, face_scale, face_root,
                           rect, _NOOP_EDGE, status, edges, box)
    for c in range(first, last):
        if ((left >> wp.uint64(c - first)) & wp.uint64(1)) != wp.uint64(0):
            _setup_caster(c, verts, normals, frames, origin, ortho, z_near, near_radius, face_scale, face_root, rect,
                          status, edges, box, near)
    for f in range(frames.shape[0]):
        root = face_root[f]
        if root < 0:
            continue
        for c in range(first, last):
            st = status[f, c]
            if st != _SKIP:
                t = f * n_casters + c  # the first SLOTS units kept: most casters have no more
                count[t] = _walk_units(root, st, box[f, c], unit_of, rect, child, kids_rect, SLOTS * t, SLOTS,
                                       slot_unit, slot_start)


@wp.kernel(enable_backward=False)
def scan_counts_kernel(count: wp.array[wp.int32], offset: wp.array[wp.int32], total: wp.array[wp.int32]):
    """One thread: where each (face, caster)'s units go in the list of pairs (an exclusive scan of
    ``count``), and the pairs in all."""
    n = int(0)
    for t in range(count.shape[0]):
        offset[t] = n
        n += count[t]
    total[0] = n


@wp.kernel(enable_backward=False)
def bin_casters_kernel(
    base: int, face_root: wp.array[wp.int32], unit_of: wp.array[wp.int32], rect: wp.array[wp.vec4],
    child: wp.array[wp.vec2i], status: wp.array2d[wp.int32], box: wp.array2d[wp.vec4], offset: wp.array[wp.int32],
    count: wp.array[wp.int32], slot_unit: wp.array[wp.int32], slot_start: wp.array[wp.int32],
    kids_rect: wp.array[KidsRect], pair_unit: wp.array[wp.int32], pair_start: wp.array[wp.int32],
    pair_caster: wp.array[wp.int32],
):
    """Casters binned to work units by walking the top of their face's kd-tree (the nodes above
    the units): a bounded caster goes to each unit whose rectangle its projected box overlaps, an
    unbounded one to every unit of the face; the same test the rasterizer would make at the unit's
    root, so each unit gets exactly the casters it would otherwise have picked out of all of them.
    A block of ``BLOCK`` (face, caster)s per thread (flat, ``face * C + caster``; ``setup_casters_kernel``
    counted their units and kept the first ``SLOTS``), each writing its units from ``offset`` on,
    in the order of the walk: copied from the slots, walked again only for a caster with more."""
    n_casters = status.shape[1]
    first = (base + wp.tid()) * BLOCK
    for k in range(first, wp.min(first + BLOCK, count.shape[0])):
        n = count[k]
        if n == 0:
            continue
        f = k // n_casters
        c = k % n_casters
        o = offset[k]
        for j in range(n):
            pair_caster[o + j] = c
        if n <= SLOTS:
            for j in range(n):
                pair_unit[o + j] = slot_unit[SLOTS * k + j]
                pair_start[o + j] = slot_start[SLOTS * k + j]
        else:
            _walk_units(face_root[f], status[f, c], box[f, c], unit_of, rect, child, kids_rect, o, n, pair_unit,
                        pair_start)


@wp.kernel(enable_backward=False)
def group_pairs_kernel(
    pair_unit: wp.array[wp.int32], pair_caster: wp.array[wp.int32], pair_start: wp.array[wp.int32],
    unit_start: wp.array[wp.int32], unit_casters: wp.array[wp.int32], start_node: wp.array[wp.int32],
):
    """One thread: the pairs grouped by unit (a counting sort: stable, so each unit's casters stay
    ascending), ``unit_start`` ``(U + 1,)`` the CSR offsets."""
    n_units = unit_start.shape[0] - 1
    for u in range(n_units + 1):
        unit_start[u] = 0
    for j in range(pair_unit.shape[0]):
        unit_start[pair_unit[j] + 1] = unit_start[pair_unit[j] + 1] + 1
    for u in range(n_units):
        unit_start[u + 1] = unit_start[u + 1] + unit_start[u]
    for j in range(pair_unit.shape[0]):  # unit_start[u] moves to unit u's end, then back
        u = pair_unit[j]
        w = unit_start[u]
        unit_casters[w] = pair_caster[j]
        start_node[w] = pair_start[j]
        unit_start[u] = w + 1
    for v in range(n_units):
        u = n_units - v
        unit_start[u] = unit_start[u - 1]
    unit_start[0] = 0


def _bin_casters(casters: Casters, tree: Tree, units: np.ndarray, face_root: np.ndarray, walk: dict,
                 unit_of: wp.array, device: str, threads: int) -> tuple[wp.array, wp.array, wp.array, int]:
    """Per work unit, the casters to rasterize into it, ascending: ``unit_start`` ``(U + 1,)`` and
    ``unit_casters``, a CSR list, the node each starts from (``_start_node``), and the list's
    length (pairs of unit and caster). ``walk``: each (face, caster)'s number of units, flat, and its first units
    (``_setup_casters``). In kernels: the host only reads the number of pairs."""
    count = walk["count"]
    offset = _reused("pair offset", count.shape[0], wp.int32, device)
    total = wp.empty(1, dtype=wp.int32, device=device)
    wp.launch(scan_counts_kernel, dim=1, device=device, inputs=[count], outputs=[offset, total])
    pairs = int(total.numpy()[0])
    size = max(pairs, 1)
    pair_unit = _reused("pair unit", size, wp.int32, device)
    pair_start = _reused("pair start", size, wp.int32, device)
    pair_caster = _reused("pair caster", size, wp.int32, device)
    parallel.launch_chunked(bin_casters_kernel, -(-count.shape[0] // BLOCK), **_opts(device, threads), min_chunk=16,
                            inputs=[wp.array(face_root, dtype=wp.int32, device=device), unit_of, tree.rect, tree.child,
                                    casters.status, casters.box, offset, count, walk["slot_unit"], walk["slot_start"],
                                    walk["kids_rect"]],
                            outputs=[pair_unit, pair_start, pair_caster])
    unit_start = wp.empty(len(units) + 1, dtype=wp.int32, device=device)
    unit_casters = _reused("unit casters", size, wp.int32, device)
    start_node = _reused("start node", size, wp.int32, device)
    wp.launch(group_pairs_kernel, dim=1, device=device, inputs=[pair_unit[:pairs], pair_caster[:pairs], pair_start[:pairs]],
              outputs=[unit_start, unit_casters, start_node])
    return unit_start, unit_casters, start_node, pairs


def _setup_casters(scene: Scene, frames: np.ndarray, ortho: bool, origin: np.ndarray, tree: Tree, forest: dict,
                   device: str, threads: int):
    """The casters in every image plane: the table, the near-light count, each (face, caster)'s
    number of units ``(F * C,)`` with the first ``SLOTS`` of them (``walk``: Warp arrays) and each
    node's unit (-1: none; Warp)."""
    table = scene.device_casters(device)
    scale = scene.scale  # a property over the bounds: 30 us a read
    unit_of = np.full(tree.parent.shape[0], -1, np.int32)
    unit_of[forest["units"][:, 0]] = np.arange(len(forest["units"]), dtype=np.int32)
    unit_of = wp.array(unit_of, dtype=wp.int32, device=device)
    casters = Casters()
    casters.verts, casters.normals, casters.depth = table.verts, table.normals, table.depth
    shape = (len(frames), table.count)
    n = shape[0] * shape[1]
    # buffers kept between calls (forest._reused): fresh ones were faulted in page by page as the
    # kernel first wrote them (edges alone are 64 bytes per face and caster)
    casters.status = _reused("caster status", n, wp.int32, device, shape)
    casters.status.zero_()  # _SKIP
    casters.edges = _reused("caster edges", 4 * n, wp.vec4, device, (*shape, 4))
    casters.box = _reused("caster box", n, wp.vec4, device, shape)  # read only where bounded
    near = wp.zeros(table.count, dtype=wp.int32, device=device)
    walk = {"count": _reused("walk count", n, wp.int32, device),
            "slot_unit": _reused("slot unit", SLOTS * n, wp.int32, device),
            "slot_start": _reused("slot start", SLOTS * n, wp.int32, device)}
    walk["count"].zero_()
    n_nodes = tree.child.shape[0]
    walk["kids_rect"] = _reused("kids rect", n_nodes, KidsRect, device)
    # one launch (chunks on two threads cost more in packing than the copy takes: about 0.05 ms)
    wp.launch(kids_rect_kernel, dim=-(-n_nodes // BLOCK), device=device, inputs=[0, tree.child, tree.rect],
              outputs=[walk["kids_rect"]])
    parallel.launch_chunked(setup_casters_kernel, -(-shape[1] // LANES), **_opts(device, threads), min_chunk=256,
              inputs=[casters.verts, casters.normals, wp.array(frames, dtype=wp.mat33d, device=device), wp.vec3d(*origin),
                      int(ortho), NEAR_REL * scale, 2.0 * NEAR_REL * scale, scale if ortho else 1.0,
                      wp.array(forest["face_root"], dtype=wp.int32, device=device), tree.rect, unit_of, tree.child],
              outputs=[casters.status, casters.edges, casters.box, near, walk["count"], walk["slot_unit"],
                       walk["slot_start"], walk["kids_rect"]])
    return casters, int(near.numpy().sum()), walk, unit_of
