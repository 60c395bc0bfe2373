"""P5's spatial structure: a BSP over the receivers' space, refined only where receivers are.

Built in Warp kernels, level by level over every node of a level at once (what a lazy build would
make for the receivers given, research notes section 6): receivers are sorted along a Morton curve
of their box once, so that every node is a run ``[first, last)`` of the sorted receivers, split
where its codes' highest differing bit flips (a spatial halving of the node's cell, as in a
binary radix tree; at the run's middle where all codes are equal). A node holds its receivers'
box and the candidate edges of its parent that can still matter inside it. An edge is dropped
from a node when

- no segment from the node to the light can meet it: the segment misses the hull of the node's
  bounding ball and the light's (:func:`~.wedges.hull_meets`), or
- silhouette-region trimming: the node lies wholly on one side of each of the edge's triangle
  planes, so ``J`` is the same from every point of it, and that ``J`` is 0, or
- with a :class:`Shaft`: every receiver of the node would drop it by its own pyramid test.

The three edges of an isolated triangle (``EdgeTable.unit``) are kept or dropped together, by the
triangle (:func:`triangle_kept`), so that a receiver finds all three or none.

An edge kept with ``J`` fixed over the node (it lies in the "exactly one side" region of a manifold
edge, say) carries that ``J`` in its entry (P5's enclosing list: no silhouette test per receiver);
the others carry 0 (the intersecting list: each receiver weighs it). A node is split while it has
more than ``leaf_edges`` candidates and more than ``leaf_receivers`` receivers, unless the splits
stop shrinking its lists (both children keep more than ``shrink`` of them, ``patience`` levels in
a row: a large light's lists shrink only once nodes are small) or the depth reaches
``max_depth``. Per level the host reads back a handful of totals to size the next arrays; lists
are built by count, scan and scatter. Cost: each level touches every receiver once (boxes) and
every list entry once, so ``O(N log N)`` in receivers for bounded lists.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import warp as wp

from ..geom import to_f64
from .shaft import Shaft, make_shaft, shaft_misses, triangle_kept
from .wedges import EdgeTable, hull_quick, hull_search

wp.set_module_options({"enable_backward": False})

__all__ = ["Bsp", "build_bsp"]

#: Bits per axis of the receivers' Morton codes.
MORTON_BITS = 10
_MORTON_TOP = wp.constant(float((1 << MORTON_BITS) - 1))


@dataclasses.dataclass
class Bsp:
    """Leaves and their candidate edges, as Warp arrays.

    Attributes:
        leaf_start, leaf_end: ``(N,)`` int32 per receiver (in the order given), the range of its
            leaf's entries in ``edges``.
        edges: ``(K,)`` int32 candidate edge ids, leaf by leaf.
        jfix: ``(K,)`` int32 the edge's ``J`` where it is fixed over the leaf's node, else 0.
        nodes, leaves, depth: nodes built, leaves, deepest level.
        entries: (node, edge) pairs tested over all levels (the build's work); ``certain``: leaf
            entries with ``J`` fixed.
        bytes: bytes of the kept arrays.
    """

    leaf_start: wp.array
    leaf_end: wp.array
    edges: wp.array
    jfix: wp.array
    nodes: int
    leaves: int
    depth: int
    entries: int
    certain: int
    bytes: int


@wp.func
def _spread_bits(x: int) -> int:
    # 10 bits to every third of 30 (the classic Morton spread)
    x = (x | (x << 16)) & 0x030000FF
    x = (x | (x << 8)) & 0x0300F00F
    x = (x | (x << 4)) & 0x030C30C3
    x = (x | (x << 2)) & 0x09249249
    return x


@wp.kernel
def morton_codes_kernel(points: wp.array[wp.vec3d], lo: wp.vec3d, inv: wp.vec3d, codes: wp.array[wp.int32],
                        order: wp.array[wp.int32]):
    i = wp.tid()
    q = wp.cw_mul(points[i] - lo, inv)
    x = int(wp.clamp(float(q[0]), 0.0, _MORTON_TOP))
    y = int(wp.clamp(float(q[1]), 0.0, _MORTON_TOP))
    z = int(wp.clamp(float(q[2]), 0.0, _MORTON_TOP))
    codes[i] = (_spread_bits(x) << 2) | (_spread_bits(y) << 1) | _spread_bits(z)
    order[i] = i


@wp.kernel
def node_boxes_kernel(first: wp.array[wp.int32], last: wp.array[wp.int32], order: wp.array[wp.int32],
                      points: wp.array[wp.vec3d], lo: wp.array[wp.vec3d], hi: wp.array[wp.vec3d]):
    k = wp.tid()
    a = points[order[first[k]]]
    b = a
    for r in range(first[k] + 1, last[k]):
        q = points[order[r]]
        a = wp.min(a, q)
        b = wp.max(b, q)
    lo[k] = a
    hi[k] = b


@wp.kernel
def split_nodes_kernel(first: wp.array[wp.int32], last: wp.array[wp.int32], count: wp.array[wp.int32],
                       codes: wp.array[wp.int32], leaf_edges: int, leaf_receivers: int, deep_enough: int,
                       split: wp.array[wp.int32], mid: wp.array[wp.int32]):
    """Whether each node asks to split, and where: the first receiver whose code has the run's
    highest differing bit set (codes are sorted), or the run's middle where all codes agree."""
    k = wp.tid()
    f = first[k]
    n = last[k] - f
    want = int(count[k] > leaf_edges and n > leaf_receivers and deep_enough == 0)
    split[k] = want
    if want == 0:
        return
    x = codes[f] ^ codes[last[k] - 1]
    if x == 0:
        mid[k] = f + n // 2
        return
    bit = int(0)
    for b in range(30):
        if (x >> b) != 0:
            bit = b
    lo = f
    hi = last[k] - 1  # codes[hi] has the bit, codes[f] has not
    while hi - lo > 1:
        c = (lo + hi) // 2
        if (codes[c] >> bit) & 1 == 1:
            hi = c
        else:
            lo = c
    mid[k] = hi


@wp.kernel
def child_ranges_kernel(parents: wp.array[wp.int32], first: wp.array[wp.int32], last: wp.array[wp.int32],
                        mid: wp.array[wp.int32], start: wp.array[wp.int32], count: wp.array[wp.int32],
                        cfirst: wp.array[wp.int32], clast: wp.array[wp.int32], src_start: wp.array[wp.int32],
                        src_count: wp.array[wp.int32]):
    """Both children of each splitting node: their receivers, and their parent's list as source."""
    q = wp.tid()
    k = parents[q]
    cfirst[2 * q] = first[k]
    clast[2 * q] = mid[k]
    cfirst[2 * q + 1] = mid[k]
    clast[2 * q + 1] = last[k]
    for h in range(2):
        src_start[2 * q + h] = start[k]
        src_count[2 * q + h] = count[k]


@wp.kernel
def pair_nodes_kernel(pair_start: wp.array[wp.int32], pair_node: wp.array[wp.int32]):
    """Each pair's node, from the nodes' exclusive offsets into the pairs."""
    k = wp.tid()
    for i in range(pair_start[k], pair_start[k + 1]):
        pair_node[i] = k


@wp.kernel
def filter_pairs_kernel(base: int, pair_node: wp.array[wp.int32], pair_start: wp.array[wp.int32],
                        src_start: wp.array[wp.int32], src_edges: wp.array[wp.int32], lo: wp.array[wp.vec3d],
                        hi: wp.array[wp.vec3d], a: wp.array[wp.vec3], b: wp.array[wp.vec3],
                        tri_start: wp.array[wp.int32], sil_plane: wp.array[wp.vec4d], unit: wp.array[wp.int32],
                        unit_tri: wp.array[wp.vec3], light_c: wp.vec3d, light_r: wp.float64, shaft: Shaft,
                        keep: wp.array[wp.int32], jfix: wp.array[wp.int32]):
    """Pair ``i`` is the ``i - pair_start[k]``-th entry of node ``k``'s source list: whether its
    edge can matter in the node's box, and its ``J`` where that is fixed over the box (else 0)."""
    i = base + wp.tid()
    k = pair_node[i]
    e = src_edges[src_start[k] + i - pair_start[k]]
    blo = lo[k]
    bhi = hi[k]
    # silhouette-region trimming first (cheap): each adjacent triangle's plane against the box
    tol = wp.float64(1.0e-9) * (wp.max(wp.max(wp.abs(blo[0]), wp.abs(blo[1])), wp.abs(blo[2]))
                                + wp.max(wp.max(wp.abs(bhi[0]), wp.abs(bhi[1])), wp.abs(bhi[2])) + wp.float64(1.0))
    all_fixed = int(1)
    j = int(0)
    for t in range(tri_start[e], tri_start[e + 1]):
        pl = sil_plane[t]
        vmin = pl[3]
        vmax = pl[3]
        for q in range(3):
            x = pl[q] * blo[q]
            y = pl[q] * bhi[q]
            vmin += wp.min(x, y)
            vmax += wp.max(x, y)
        if vmin > tol:
            j -= 1
        elif vmax < -tol:
            j += 1
        else:
            all_fixed = 0
    keep[i] = 0
    jfix[i] = 0
    if all_fixed == 1 and j == 0:
        return
    c = wp.float64(0.5) * (blo + bhi)
    r = wp.float64(0.5) * wp.length(bhi - blo) * wp.float64(1.0 + 1.0e-9) + wp.float64(1.0e-12)
    u = unit[e]
    if u >= 0:
        if not triangle_kept(to_f64(unit_tri[3 * u]), to_f64(unit_tri[3 * u + 1]), to_f64(unit_tri[3 * u + 2]), blo,
                             bhi, c, r, light_c, light_r, shaft):
            return
        keep[i] = 1
        jfix[i] = j * all_fixed
        return
    ea = to_f64(a[e])
    eb = to_f64(b[e])
    # kept where it passes the hull test and the shaft's; the hull's search, the dearest part,
    # last: on the million-triangle row a third of the searched pairs are the shaft's to drop
    quick = hull_quick(ea, eb - ea, c, r, light_c, light_r)
    if quick == 0:
        return
    if shaft_misses(ea, eb, blo, bhi, shaft):
        return
    if quick == 2:
        if not hull_search(ea, eb - ea, c, r, light_c, light_r, 18):
            return
    keep[i] = 1
    jfix[i] = j * all_fixed


@wp.kernel
def scatter_kept_kernel(base: int, pair_edge_src: wp.array[wp.int32], pair_node: wp.array[wp.int32],
                        pair_start: wp.array[wp.int32], src_start: wp.array[wp.int32], keep: wp.array[wp.int32],
                        jfix: wp.array[wp.int32], pos: wp.array[wp.int32], out_edges: wp.array[wp.int32],
                        out_jfix: wp.array[wp.int32]):
    i = base + wp.tid()
    if keep[i] != 0:
        k = pair_node[i]
        out_edges[pos[i]] = pair_edge_src[src_start[k] + i - pair_start[k]]
        out_jfix[pos[i]] = jfix[i]


@wp.kernel
def node_counts_kernel(pair_start: wp.array[wp.int32], pos: wp.array[wp.int32], total: int,
                       start: wp.array[wp.int32], count: wp.array[wp.int32]):
    """A node's kept entries, from the exclusive scan ``pos`` of the keep flags."""
    k = wp.tid()
    s = total
    if pair_start[k] < pos.shape[0]:
        s = pos[pair_start[k]]
    e = total
    if pair_start[k + 1] < pos.shape[0]:
        e = pos[pair_start[k + 1]]
    start[k] = s
    count[k] = e - s


@wp.kernel
def accept_splits_kernel(parents: wp.array[wp.int32], count: wp.array[wp.int32], stall: wp.array[wp.int32],
                         ccount: wp.array[wp.int32], shrink: float, patience: int, accept: wp.array[wp.int32],
                         cstall: wp.array[wp.int32]):
    q = wp.tid()
    k = parents[q]
    s = stall[k] + 1
    if float(wp.min(ccount[2 * q], ccount[2 * q + 1])) <= shrink * float(count[k]):
        s = 0
    ok = int(s <= patience)
    accept[q] = ok
    cstall[2 * q] = s
    cstall[2 * q + 1] = s


@wp.kernel
def leaf_flags_kernel(split: wp.array[wp.int32], slot: wp.array[wp.int32], accept: wp.array[wp.int32],
                      count: wp.array[wp.int32], leaf: wp.array[wp.int32], leaf_size: wp.array[wp.int32]):
    """A node that does not split (or whose split is refused) is a leaf; ``slot`` is its place
    among the splitting nodes."""
    k = wp.tid()
    is_leaf = int(1)
    if split[k] != 0:
        if accept[slot[k]] != 0:
            is_leaf = 0
    leaf[k] = is_leaf
    leaf_size[k] = is_leaf * count[k]


@wp.kernel
def write_leaves_kernel(leaf: wp.array[wp.int32], start: wp.array[wp.int32], count: wp.array[wp.int32],
                        edges: wp.array[wp.int32], jfix: wp.array[wp.int32], out_pos: wp.array[wp.int32],
                        out_base: int, first: wp.array[wp.int32], last: wp.array[wp.int32],
                        order: wp.array[wp.int32], out_edges: wp.array[wp.int32], out_jfix: wp.array[wp.int32],
                        leaf_start: wp.array[wp.int32], leaf_end: wp.array[wp.int32]):
    k = wp.tid()
    if leaf[k] == 0:
        return
    o = out_pos[k]  # in this level's part; the receivers' ranges are into the whole list
    for j in range(count[k]):
        out_edges[o + j] = edges[start[k] + j]
        out_jfix[o + j] = jfix[start[k] + j]
    for r in range(first[k], last[k]):
        leaf_start[order[r]] = out_base + o
        leaf_end[order[r]] = out_base + o + count[k]


@wp.kernel
def select_kernel(flags: wp.array[wp.int32], pos: wp.array[wp.int32], out: wp.array[wp.int32]):
    """Indices of set flags, in order (``pos`` the exclusive scan of ``flags``)."""
    k = wp.tid()
    if flags[k] != 0:
        out[pos[k]] = k


@wp.kernel
def gather_children_kernel(accepted: wp.array[wp.int32], cfirst: wp.array[wp.int32], clast: wp.array[wp.int32],
                           cstart: wp.array[wp.int32], ccount: wp.array[wp.int32], cstall: wp.array[wp.int32],
                           clo: wp.array[wp.vec3d], chi: wp.array[wp.vec3d], first: wp.array[wp.int32],
                           last: wp.array[wp.int32], start: wp.array[wp.int32], count: wp.array[wp.int32],
                           stall: wp.array[wp.int32], lo: wp.array[wp.vec3d], hi: wp.array[wp.vec3d]):
    q = wp.tid()
    for h in range(2):
        c = 2 * accepted[q] + h
        o = 2 * q + h
        first[o] = cfirst[c]
        last[o] = clast[c]
        start[o] = cstart[c]
        count[o] = ccount[c]
        stall[o] = cstall[c]
        lo[o] = clo[c]
        hi[o] = chi[c]


KERNELS = (morton_codes_kernel, node_boxes_kernel, split_nodes_kernel, child_ranges_kernel, pair_nodes_kernel,
           filter_pairs_kernel, scatter_kept_kernel, node_counts_kernel, accept_splits_kernel, leaf_flags_kernel,
           write_leaves_kernel, select_kernel, gather_children_kernel)


def _scan(flags: wp.array) -> tuple[wp.array, int]:
    """Exclusive scan of an int32 array and its total."""
    n = flags.shape[0]
    if n == 0:
        return wp.zeros(0, dtype=wp.int32), 0
    pos = wp.empty(n, dtype=wp.int32)
    wp.utils.array_scan(flags, pos, inclusive=False)
    last = pos[n - 1:n].numpy()[0] + flags[n - 1:n].numpy()[0]
    return pos, int(last)


def _select(flags: wp.array) -> wp.array:
    pos, total = _scan(flags)
    out = wp.empty(total, dtype=wp.int32)
    if total:
        wp.launch(select_kernel, flags.shape[0], inputs=[flags, pos], outputs=[out])
    return out


def _offsets(count: wp.array) -> tuple[wp.array, int]:
    """``(K + 1,)`` exclusive offsets of ``count`` and the total."""
    pos, total = _scan(count)
    out = wp.empty(count.shape[0] + 1, dtype=wp.int32)
    if count.shape[0]:
        wp.copy(out, pos, count=count.shape[0])
    out[count.shape[0]:].fill_(total)
    return out, total


def _filter(node_count: int, src_start, src_count, src_edges, lo, hi, dev, light_c, light_r, shaft, threads):
    """Each node's source list filtered against its box: ``(start, count, edges, jfix, work)``."""
    from ..parallel import launch_chunked

    pair_start, pairs = _offsets(src_count)
    pair_node = wp.empty(pairs, dtype=wp.int32)
    if node_count:
        wp.launch(pair_nodes_kernel, node_count, inputs=[pair_start], outputs=[pair_node])
    keep = wp.empty(pairs, dtype=wp.int32)
    jfix = wp.empty(pairs, dtype=wp.int32)
    if pairs:
        launch_chunked(filter_pairs_kernel, pairs,
                       inputs=[pair_node, pair_start, src_start, src_edges, lo, hi, *dev, light_c, light_r, shaft],
                       outputs=[keep, jfix], threads=threads, min_chunk=4096)
    pos, kept = _scan(keep)
    edges = wp.empty(max(kept, 1), dtype=wp.int32)
    jout = wp.empty(max(kept, 1), dtype=wp.int32)
    if pairs:
        launch_chunked(scatter_kept_kernel, pairs,
                       inputs=[src_edges, pair_node, pair_start, src_start, keep, jfix, pos],
                       outputs=[edges, jout], threads=threads, min_chunk=16384)
    start = wp.empty(node_count, dtype=wp.int32)
    count = wp.empty(node_count, dtype=wp.int32)
    if node_count:
        wp.launch(node_counts_kernel, node_count, inputs=[pair_start, pos, kept], outputs=[start, count])
    return start, count, edges, jout, pairs


def build_bsp(points: np.ndarray, table: EdgeTable, light_centre: np.ndarray, light_radius: float, *,
              leaf_edges: int = 8, leaf_receivers: int = 8, max_depth: int = 40, shrink: float = 0.9,
              patience: int = 3, shaft: Shaft | None = None, threads: int | None = None) -> Bsp:
    """The BSP over receivers ``points`` ``(N, 3)`` for the potential silhouettes of ``table``;
    with a ``shaft`` (:func:`make_shaft`), every node's list also drops the edges that each of its
    receivers' pyramid tests would drop."""
    pts_np = np.ascontiguousarray(points, np.float64)
    n = len(pts_np)
    empty = wp.zeros(1, dtype=wp.int32)
    if n == 0:
        return Bsp(empty, empty, empty, empty, 0, 0, 0, 0, 0, 0)
    dev = [wp.array(table.a if len(table) else np.zeros((1, 3), np.float32), dtype=wp.vec3),
           wp.array(table.b if len(table) else np.zeros((1, 3), np.float32), dtype=wp.vec3),
           wp.array(table.tri_start, dtype=wp.int32),
           wp.array(table.sil_plane if len(table.sil_plane) else np.zeros((1, 4)), dtype=wp.vec4d),
           wp.array(table.unit if len(table.unit) == len(table) and len(table) else np.full(max(len(table), 1), -1, np.int32),
                    dtype=wp.int32),
           wp.array(table.unit_tri.reshape(-1, 3) if len(table.unit_tri) else np.zeros((1, 3), np.float32), dtype=wp.vec3)]
    light_c, light_r = wp.vec3d(*np.asarray(light_centre, np.float64)), float(light_radius)
    shaft = shaft if shaft is not None else make_shaft(None)
    pts = wp.array(pts_np, dtype=wp.vec3d)
    lo_all, hi_all = pts_np.min(0), pts_np.max(0)
    ext = np.maximum(hi_all - lo_all, 1e-300)
    codes = wp.empty(2 * n, dtype=wp.int32)
    order = wp.empty(2 * n, dtype=wp.int32)
    wp.launch(morton_codes_kernel, n, inputs=[pts, wp.vec3d(*lo_all), wp.vec3d(*((1 << MORTON_BITS) / ext))],
              outputs=[codes, order])
    wp.utils.radix_sort_pairs(codes, order, n)

    # the root: one node over every receiver, its source list every edge
    first = wp.array([0], dtype=wp.int32)
    last = wp.array([n], dtype=wp.int32)
    lo = wp.empty(1, dtype=wp.vec3d)
    hi = wp.empty(1, dtype=wp.vec3d)
    wp.launch(node_boxes_kernel, 1, inputs=[first, last, order, pts], outputs=[lo, hi])
    all_edges = wp.array(np.arange(max(len(table), 1), dtype=np.int32))
    start, count, edges, jfix, work = _filter(1, wp.zeros(1, dtype=wp.int32),
                                              wp.array([len(table)], dtype=wp.int32), all_edges, lo, hi, dev,
                                              light_c, light_r, shaft, threads)
    stall = wp.zeros(1, dtype=wp.int32)
    leaf_start = wp.zeros(n, dtype=wp.int32)
    leaf_end = wp.zeros(n, dtype=wp.int32)
    out_parts, out_total = [], 0
    nodes, leaves, depth, entries = 1, 0, 0, work
    lvl = 0
    while True:
        k = first.shape[0]
        split = wp.empty(k, dtype=wp.int32)
        mid = wp.zeros(k, dtype=wp.int32)
        wp.launch(split_nodes_kernel, k, inputs=[first, last, count, codes, leaf_edges, leaf_receivers,
                                                 int(lvl >= max_depth)], outputs=[split, mid])
        slot, _ = _scan(split)
        parents = _select(split)
        q = parents.shape[0]
        accept = wp.zeros(max(q, 1), dtype=wp.int32)
        if q:
            cfirst, clast, src_start, src_count = (wp.empty(2 * q, dtype=wp.int32) for _ in range(4))
            wp.launch(child_ranges_kernel, q, inputs=[parents, first, last, mid, start, count],
                      outputs=[cfirst, clast, src_start, src_count])
            clo = wp.empty(2 * q, dtype=wp.vec3d)
            chi = wp.empty(2 * q, dtype=wp.vec3d)
            wp.launch(node_boxes_kernel, 2 * q, inputs=[cfirst, clast, order, pts], outputs=[clo, chi])
            cstart, ccount, cedges, cjfix, work = _filter(2 * q, src_start, src_count, edges, clo, chi, dev,
                                                          light_c, light_r, shaft, threads)
            entries += work
            cstall = wp.empty(2 * q, dtype=wp.int32)
            wp.launch(accept_splits_kernel, q, inputs=[parents, count, stall, ccount, float(shrink), int(patience)],
                      outputs=[accept, cstall])
        leaf = wp.empty(k, dtype=wp.int32)
        leaf_size = wp.empty(k, dtype=wp.int32)
        wp.launch(leaf_flags_kernel, k, inputs=[split, slot if q else wp.zeros(k, dtype=wp.int32), accept, count],
                  outputs=[leaf, leaf_size])
        out_pos, size = _scan(leaf_size)
        part_edges = wp.empty(max(size, 1), dtype=wp.int32)
        part_jfix = wp.empty(max(size, 1), dtype=wp.int32)
        wp.launch(write_leaves_kernel, k, inputs=[leaf, start, count, edges, jfix, out_pos, out_total, first, last,
                                                  order], outputs=[part_edges, part_jfix, leaf_start, leaf_end])
        out_parts.append((part_edges[:size], part_jfix[:size]))
        out_total += size
        leaves += int(leaf.numpy().sum())
        depth = lvl
        if not q:
            break
        accepted = _select(accept[:q])
        a = accepted.shape[0]
        if not a:
            break
        nxt = [wp.empty(2 * a, dtype=t) for t in (wp.int32, wp.int32, wp.int32, wp.int32, wp.int32)]
        nlo, nhi = wp.empty(2 * a, dtype=wp.vec3d), wp.empty(2 * a, dtype=wp.vec3d)
        wp.launch(gather_children_kernel, a, inputs=[accepted, cfirst, clast, cstart, ccount, cstall, clo, chi],
                  outputs=[*nxt, nlo, nhi])
        first, last, start, count, stall = nxt
        lo, hi, edges, jfix = nlo, nhi, cedges, cjfix
        nodes += 2 * a
        lvl += 1
    out_edges = wp.empty(max(out_total, 1), dtype=wp.int32)
    out_jfix = wp.zeros(max(out_total, 1), dtype=wp.int32)
    at = 0
    for pe, pj in out_parts:
        size = pe.shape[0]
        if size:
            wp.copy(out_edges, pe, dest_offset=at, count=size)
            wp.copy(out_jfix, pj, dest_offset=at, count=size)
        at += size
    certain = int(np.count_nonzero(out_jfix.numpy()[:out_total])) if out_total else 0
    nbytes = 4 * (2 * n + 2 * max(out_total, 1))
    return Bsp(leaf_start, leaf_end, out_edges, out_jfix, nodes, leaves, depth, entries, certain, nbytes)
