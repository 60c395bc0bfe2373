"""AFSM's rasterization: each work unit's casters rasterized hierarchically into its subtree,
then each receiver's visibility resolved.

Tried and dropped: a node's rect, 3D box, children and span in one 64-byte record (a struct
array written by the leaf- and inner-bounds kernels), so that a visit of the walk reads one place
instead of five arrays. Same bits; main alternated in one process, 512^2, paired medians of 31:
rasterize 1.02-1.06x on the tree and the city at one thread, 0.97-1.06x at two, but the build
0.93-0.98x for writing the records, so wall 0.96-1.03x (tree sun, lamp, city; 1 and 2 threads).
A unit's subtree stays in cache across its casters, so the separate arrays cost little.

Also tried and dropped (same bits, rasterize at one thread, 512^2, old and new alternated in one
process): a node of at most T receivers culled as one range of receivers instead of descending
(each hit's leaf found from the node, covered nodes' receivers flagged one by one): node visits
fell 40-75% but receivers culled rose 50-150%, T = 64-192 even or slower on the tree, the city and
the soup, so a receiver culled costs about as much as a visit saves; a run of ``LANES`` tested
against the caster's box first, its edges and plane only where a live receiver is inside the box
(0.87-0.96x: the branch per run costs more than the tests it skips); the leaf cull's lane flags
packed by a mask move instead of a loop over the lanes (0.99-1.03x, though perf had put 8% of the
samples on that loop's shuffles; with passes of 16 and the addresses taken once it pays, see
``simd._wide_cull``).

Tried and dropped later (same bits and counters, rasterize at one thread, 512^2, the previous
code alternated in one process, paired medians of 24-30): both children of a node classified at
once when it is popped (one native call: overlap, fully-shadowed, the plane range of both boxes
and the eight edge ranges in one 8-wide compare, branch-free), so that the stack holds only nodes
to descend into: 0.98-1.01x (tree sun, tree lamp, city, soup). perf had put about 30% of the
tree's rasterize samples in the walk and its classification, spread over index arithmetic,
loads and branches with no hot spot; deciding both children in full costs about what the
branches it removes did (most children, 226k of 322k visits on the tree sun, are descended into,
so little is skipped either way). The leaf cull without its plane test where the leaf's box lies
wholly behind the caster's plane (a branch on it in the cull): 0.97-1.01x."""

from __future__ import annotations

import warp as wp

from ..bvh import lowest_bit64
from ..geom import seg_tri_blocked_dir, seg_tri_blocked_point
from ..raycast import _transmittance
from .casters import _BOUNDED, Casters
from .forest import EPS, Tree, _overlaps, _reused, _Stack
from .simd import SPAN, edge_class, leaf_cull_caster

wp.set_module_options({"enable_backward": False})

_Counts = wp.types.vector(length=10, dtype=wp.int64)
_COUNTERS = ("nodes visited", "culled by bounds", "culled by depth", "culled by edge", "culled fully shadowed",
             "points tested", "fully shadowed nodes", "triangles rasterized", "points culled", "groups culled")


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
    box: wp.vec4  # the projected box, for the children's overlap test (the leaf cull reads the caster table's)
    ex: wp.vec4  # the four edges by column: nx, ny, c and margin of each (for simd.edge_class)
    ey: wp.vec4
    ec: wp.vec4
    em: wp.vec4


# what a node decision can be: the counter it goes to, or descend
_DESCEND, _CULL_BOUNDS, _CULL_DEPTH, _CULL_EDGE, _CULL_FULL, _SHADOW_NODE = -1, 1, 2, 3, 4, 6


@wp.func
def _classify(node: int, view: CasterView, tree: Tree, casters: Casters, state: State) -> int:
    """Cull the node, shadow it whole, or descend into it, each with a margin above rounding."""
    span = tree.span[node]
    if state.node_shadowed[node] == span[1] - span[0]:
        return _CULL_FULL
    rect = tree.rect[node]  # it overlaps the caster's box: tested before it was pushed, or by the binning
    behind = False
    if view.sure != 0:
        depth = _plane_range(view.normal, view.v0, tree.lower[node], tree.upper[node], view.side)
        if depth[0] > view.margin:  # every receiver between the light and the caster's plane
            return _CULL_DEPTH
        behind = depth[1] < -view.margin
    if view.bounded == 0:
        return _DESCEND
    edges = edge_class(rect, view.ex, view.ey, view.ec, view.em)  # the four edges at once
    if edges == 1:
        return _CULL_EDGE
    if edges == 2 and behind:
        return _SHADOW_NODE
    return _DESCEND


@wp.func
def _below_full(node: int, root: int, tree: Tree, state: State) -> bool:
    """Whether a node between ``node`` (exclusive) and the unit's ``root`` has all its receivers
    shadowed. A rasterization that starts below the root must not enter such a node: its
    receivers under a covered node are counted there, not one by one, and testing them again
    would count them twice up the tree (and then cull nodes that still hold lit receivers)."""
    k = node
    while k != root:
        k = tree.parent[k]
        span = tree.span[k]
        if state.node_shadowed[k] == span[1] - span[0]:
            return True
    return False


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


#: Pairs ahead whose caster the rasterization asks the memory for: a unit's casters are spread
#: over the whole table (ascending, but far apart), so each pair's first reads of its caster
#: (status, normal, box, edges, vertices) missed the caches: a profile (perf) of the tree sun at
#: 512^2 put about 17% of the kernel's samples on those loads. Rasterize, one thread, main
#: alternated in one process, 512^2, medians of 7: 4 ahead tree sun 1.20x, lamp 1.30x, soup 1.28x,
#: city 1.00x (its casters of a unit lie close in the table); 2 ahead 1.18x, 1.18x, 1.22x, 1.02x.
_CASTER_AHEAD = 4


@wp.func_native("""
#if !defined(__CUDA_ARCH__)
    __builtin_prefetch(wp::address(status, face, c));
    __builtin_prefetch(wp::address(box, face, c));
    __builtin_prefetch(wp::address(edges, face, c, 0));
    __builtin_prefetch(wp::address(edges, face, c, 3));
    __builtin_prefetch(wp::address(normals, c));
    __builtin_prefetch(wp::address(verts, 3 * c));
    __builtin_prefetch(wp::address(verts, 3 * c + 2));
#endif
    return 0;
""")
def _prefetch_caster(status: wp.array2d[wp.int32], box: wp.array2d[wp.vec4], edges: wp.array3d[wp.vec4],
                     normals: wp.array[wp.vec3], verts: wp.array[wp.vec3], face: int, c: int) -> int:
    """A hint to the CPU's caches: caster ``c``'s data in face ``face`` will be read soon."""
    ...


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
            e0 = casters.edges[face, c, 0]  # the leaf cull reads the edges from the table (simd.leaf_cull_caster)
            e1 = casters.edges[face, c, 1]
            e2 = casters.edges[face, c, 2]
            e3 = casters.edges[face, c, 3]
            view.ex = wp.vec4(e0[0], e1[0], e2[0], e3[0])
            view.ey = wp.vec4(e0[1], e1[1], e2[1], e3[1])
            view.ec = wp.vec4(e0[2], e1[2], e2[2], e3[2])
            view.em = wp.vec4(e0[3], e1[3], e2[3], e3[3])
        view.depth = wp.int64(-1)
        if wp.static(translucent):
            view.depth = casters.depth[c]
        return view

    @wp.func
    def test_leaf(node: int, root: int, view: CasterView, tree: Tree, casters: Casters, state: State,
                  s: wp.vec3) -> wp.vec3i:
        """The shared predicate for each receiver of a leaf not yet fully shadowed and not culled
        by the float32 tests; how many were tested, how many culled, and how many runs of
        ``LANES`` receivers were culled whole.

        The float32 tests are the node decisions' culls (:func:`_classify`) for a point of
        receivers: outside the caster's box or wholly outside an edge (value below ``-margin``),
        or in front of the caster's plane. ``LANES`` receivers are culled at once,
        up to ``SPAN`` in one call (:func:`.simd.leaf_cull_caster`: vectors, no branch per
        receiver; a cull's outcome is unpredictable, and mispredicted branches cost more than the
        tests), and only the survivors then go to the predicate, in the order of the receivers.
        The cull reads the caster's box, edges, normal and vertex from the caster tables, not
        from ``view``: the view is a stack struct, and passing its fields cost a copy through the
        stack (a failed store-to-load forward) at each leaf's start."""
        span = tree.span[node]
        v = casters.verts
        shadowed = state.shadowed
        tested = int(0)
        culled = int(0)
        runs = int(0)
        hits = int(0)  # receivers this caster shadows here (the counts up the tree wait for the leaf's end)
        g = span[0]
        while g < span[1]:
            m = leaf_cull_caster(tree.xy, tree.positions, shadowed, g, wp.min(SPAN, span[1] - g), casters.box,
                                 casters.edges, casters.normals, v, view.face, view.c, view.side, view.margin,
                                 view.bounded, view.sure)
            culled += int((m >> wp.uint64(48)) & wp.uint64(0xFF))
            runs += int(m >> wp.uint64(56))
            keep = m & wp.uint64(0xFFFFFFFFFFFF)
            while keep != wp.uint64(0):
                i = g + lowest_bit64(keep)
                keep = keep & (keep - wp.uint64(1))
                p = tree.positions[i]
                tested += 1
                hit = bool(False)
                if wp.static(directional):
                    hit = seg_tri_blocked_dir(p, s, v[3 * view.c], v[3 * view.c + 1], v[3 * view.c + 2])
                else:
                    hit = seg_tri_blocked_point(p, s, v[3 * view.c], v[3 * view.c + 1], v[3 * view.c + 2])
                if hit:
                    if view.depth < wp.int64(0):
                        shadowed[i] = 1
                        hits += 1
                    else:
                        state.depth[i] = state.depth[i] + view.depth
            g += SPAN
        if hits > 0:  # told up the tree once a leaf: a walk up per receiver was 18% of the city's kernel
            state.node_shadowed[node] = state.node_shadowed[node] + hits
            _mark_shadowed(state, tree, node, root, hits)
        return wp.vec3i(tested, culled, runs)

    @wp.kernel(enable_backward=False, module="unique")
    def rasterize_kernel(
        base: int, units: wp.array[wp.vec2i], unit_start: wp.array[wp.int32], unit_casters: wp.array[wp.int32],
        start_node: wp.array[wp.int32], tree: Tree, casters: Casters, s: wp.vec3, scale: float, state: State,
        counters: wp.array2d[wp.int64],
    ):
        u = base + wp.tid()
        root = units[u][0]
        face = units[u][1]
        stack = _Stack()
        counts = _Counts()  # kept local and written once: rows of neighbouring units share cache lines
        end = unit_start[u + 1]
        for j in range(unit_start[u], end):  # the unit's bin (bin_casters_kernel)
            if j + _CASTER_AHEAD < end:
                _prefetch_caster(casters.status, casters.box, casters.edges, casters.normals, casters.verts, face,
                                 unit_casters[j + _CASTER_AHEAD])
            c = unit_casters[j]
            status = casters.status[face, c]
            counts[7] += wp.int64(1)
            view = view_of(c, face, status, casters, s, scale)
            stack[0] = start_node[j]  # marks still go up to the unit's root
            top = int(1)
            if _below_full(start_node[j], root, tree, state):
                counts[4] += wp.int64(1)
                top = 0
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
                if kids[0] >= 0:  # a child the caster's box misses is culled here, not pushed and popped
                    for k in range(2):
                        kid = kids[1 - k]
                        if view.bounded != 0 and not _overlaps(tree.rect[kid], view.box):
                            counts[0] += wp.int64(1)
                            counts[_CULL_BOUNDS] += wp.int64(1)
                        else:
                            stack[top] = kid
                            top += 1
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
def accumulate_nodes_kernel(n_nodes: int, parent: wp.array[wp.int32], translucent: int,
                            node_covered: wp.array[wp.int32], node_depth: wp.array[wp.int64]):
    """One thread: each node's cover and optical depth (``State``'s) made its own and its
    ancestors' (preorder numbers a parent before its children, so one pass in node order, in
    place; the depths are integers, so the sum is the same in any order). Arrays, not the
    ``State``: packing the struct cost this launch about 0.05 ms more (0.146 against 0.094 ms)."""
    for k in range(n_nodes):
        p = parent[k]
        if p >= 0:
            node_covered[k] = node_covered[k] | node_covered[p]
            if translucent != 0:
                node_depth[k] = node_depth[k] + node_depth[p]


@wp.kernel(enable_backward=False)
def resolve_visibility_kernel(
    base: int, tree: Tree, state: State, leaves: wp.array[wp.int32], ids: wp.array[wp.int32], translucent: int,
    visibility: wp.array[wp.float32],
):
    """Per leaf, then per receiver of it: shadowed if it or a node above it was covered; else the
    transmittance of its own and its nodes' optical depths (fixed point, so the sum is raycast's to
    the bit). The nodes' values come accumulated down the tree (:func:`accumulate_nodes_kernel`)."""
    leaf = leaves[base + wp.tid()]
    covered = state.node_covered[leaf] != 0
    above = state.node_depth[leaf]
    span = tree.span[leaf]
    for i in range(span[0], span[1]):
        if covered or state.shadowed[i] != 0:
            visibility[ids[i]] = 0.0
        elif translucent != 0:
            visibility[ids[i]] = wp.float32(_transmittance(above + state.depth[i]))
        else:
            visibility[ids[i]] = 1.0


def _new_state(n_nodes: int, n_receivers: int, device: str) -> State:
    """A zeroed state in buffers kept between calls (``forest._reused``: no page faults)."""
    state = State()
    state.node_shadowed = _reused("node shadowed", n_nodes, wp.int32, device)
    state.node_covered = _reused("node covered", n_nodes, wp.int32, device)
    state.node_depth = _reused("node depth", n_nodes, wp.int64, device)
    state.shadowed = _reused("shadowed", n_receivers, wp.int32, device)
    state.depth = _reused("depth", n_receivers, wp.int64, device)
    for a in (state.node_shadowed, state.node_covered, state.node_depth, state.shadowed, state.depth):
        a.zero_()
    return state
