"""P5's spatial structure: a BSP over the receivers' space, refined only where receivers are.

Built level by level from the known receivers (what a lazy build would make for them, research
notes section 6): a node holds its receivers' box and the candidate edges of its parent that can
still matter inside it. An edge is dropped from a node when

- no segment from the node to the light can meet it: the segment misses the hull of the node's
  bounding ball and the light's (:func:`hull_of_balls_meets_segment`), or
- silhouette-region trimming: the node lies wholly on one side of each of the edge's triangle
  planes, so ``J`` is the same from every point of it, and that ``J`` is 0.

Edges kept with ``J`` fixed over the node (it lies in the "exactly one side" region of a
manifold edge, say) go to the node's ``certain`` list, the rest to its ``uncertain`` list (P5's
enclosing and intersecting lists play this part: the first need no silhouette test per
receiver). A node is split at the median of its receivers along its box's longest axis while it
has more than ``leaf_edges`` candidates and more than ``leaf_receivers`` receivers, unless the
splits stop shrinking the lists (both children keep more than ``shrink`` of them, ``patience``
levels in a row: a large light's lists shrink only once nodes are small) or the depth reaches
``max_depth``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import warp as wp

from ..geom import to_f64
from .wedges import EdgeTable, hull_meets

wp.set_module_options({"enable_backward": False})

__all__ = ["Bsp", "build_bsp"]


@dataclasses.dataclass
class Bsp:
    """Leaves and their candidate edges.

    Attributes:
        leaf_of: ``(N,)`` leaf of each receiver.
        start: ``(L + 1,)`` CSR offsets into ``edges`` per leaf (certain first, then uncertain).
        edges: candidate edge ids.
        certain: ``(L,)`` how many of each leaf's edges are certain.
        nodes: nodes built.
        depth: deepest level.
        entries: list entries over all nodes (memory).
    """

    leaf_of: np.ndarray
    start: np.ndarray
    edges: np.ndarray
    certain: np.ndarray
    nodes: int
    depth: int
    entries: int


@wp.kernel
def _filter_kernel(base: int, node: wp.array[wp.int32], edge: wp.array[wp.int32], lo: wp.array[wp.vec3d],
                   hi: wp.array[wp.vec3d], a: wp.array[wp.vec3], b: wp.array[wp.vec3], tri_start: wp.array[wp.int32],
                   sil_plane: wp.array[wp.vec4d], light_c: wp.vec3d, light_r: wp.float64,
                   keep: wp.array[wp.int32], fixed: wp.array[wp.int32]):
    i = base + wp.tid()
    k = node[i]
    e = edge[i]
    blo = lo[k]
    bhi = hi[k]
    c = wp.float64(0.5) * (blo + bhi)
    r = wp.float64(0.5) * wp.length(bhi - blo) * wp.float64(1.0 + 1.0e-9) + wp.float64(1.0e-12)
    ea = to_f64(a[e])
    if not hull_meets(ea, to_f64(b[e]) - ea, c, r, light_c, light_r, 18):
        keep[i] = 0
        return
    # silhouette-region trimming: each adjacent triangle's plane against the box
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
    keep[i] = int(not (all_fixed == 1 and j == 0))
    fixed[i] = all_fixed


def _filter(table: EdgeTable, node: np.ndarray, ids: np.ndarray, lo: np.ndarray, hi: np.ndarray, light_c, light_r,
            dev) -> tuple[np.ndarray, np.ndarray]:
    """For pairs (``node``, edge ``ids``): whether the edge can matter in the node's box
    ``[lo, hi][node]``, and whether its ``J`` is fixed over the box."""
    from ..parallel import launch_chunked

    k = len(ids)
    if not k:
        return np.zeros(0, bool), np.zeros(0, bool)
    keep = wp.zeros(k, dtype=wp.int32)
    fixed = wp.zeros(k, dtype=wp.int32)
    launch_chunked(_filter_kernel, k, inputs=[wp.array(node.astype(np.int32), dtype=wp.int32),
                                              wp.array(ids.astype(np.int32), dtype=wp.int32),
                                              wp.array(lo, dtype=wp.vec3d), wp.array(hi, dtype=wp.vec3d), *dev,
                                              wp.vec3d(*np.asarray(light_c, np.float64)), float(light_r)],
                   outputs=[keep, fixed], min_chunk=4096)
    return keep.numpy().astype(bool), fixed.numpy().astype(bool)


def build_bsp(points: np.ndarray, table: EdgeTable, light_centre: np.ndarray, light_radius: float, *,
              leaf_edges: int = 24, leaf_receivers: int = 8, max_depth: int = 40, shrink: float = 0.9,
              patience: int = 3) -> Bsp:
    """The BSP over receivers ``points`` ``(N, 3)`` for the potential silhouettes of ``table``,
    built a level at a time (every node of a level filtered in one batch)."""
    pts = np.asarray(points, np.float64)
    n = len(pts)
    leaf_of = np.zeros(n, np.int32)
    lists, certain_counts = [], []
    nodes, depth, entries = 0, 0, 0
    dev = [wp.array(table.a if len(table) else np.zeros((1, 3), np.float32), dtype=wp.vec3),
           wp.array(table.b if len(table) else np.zeros((1, 3), np.float32), dtype=wp.vec3),
           wp.array(table.tri_start, dtype=wp.int32),
           wp.array(table.sil_plane if len(table.sil_plane) else np.zeros((1, 4)), dtype=wp.vec4d)]

    def filtered(members_list, parent_ids):
        lo = np.array([pts[mb].min(0) for mb in members_list])
        hi = np.array([pts[mb].max(0) for mb in members_list])
        node = np.repeat(np.arange(len(members_list)), [len(x) for x in parent_ids])
        ids = np.concatenate(parent_ids) if parent_ids else np.zeros(0, np.int64)
        keep, fixed = _filter(table, node, ids, lo, hi, light_centre, light_radius, dev)
        bounds = np.r_[0, np.cumsum([len(x) for x in parent_ids])]
        return [(ids[bounds[k]:bounds[k + 1]][keep[bounds[k]:bounds[k + 1]]],
                 fixed[bounds[k]:bounds[k + 1]][keep[bounds[k]:bounds[k + 1]]]) for k in range(len(members_list))]

    level = []
    if n:
        (ids, fixed), = filtered([np.arange(n)], [np.arange(len(table), dtype=np.int64)])
        level = [(np.arange(n), ids, fixed, 0)]
    lvl = 0
    while level:
        splitting, kids = [], []
        for k, (members, ids, fixed, stall) in enumerate(level):
            nodes += 1
            entries += len(ids)
            depth = max(depth, lvl)
            if len(ids) > leaf_edges and len(members) > leaf_receivers and lvl < max_depth:
                box = pts[members]
                axis = int(np.argmax(box.max(0) - box.min(0)))
                order = members[np.argsort(box[:, axis], kind="stable")]
                half = len(order) // 2
                splitting.append(k)
                kids.extend((order[:half], order[half:]))
        results = filtered(kids, [level[k][1] for k in splitting for _ in range(2)]) if kids else []
        split_ok = set()
        nxt = []
        for q, k in enumerate(splitting):
            members, ids, fixed, stall = level[k]
            (i0, f0), (i1, f1) = results[2 * q], results[2 * q + 1]
            stall = 0 if min(len(i0), len(i1)) <= shrink * len(ids) else stall + 1
            if stall <= patience:
                split_ok.add(k)
                nxt.append((kids[2 * q], i0, f0, stall))
                nxt.append((kids[2 * q + 1], i1, f1, stall))
        for k, (members, ids, fixed, stall) in enumerate(level):
            if k in split_ok:
                continue
            leaf_of[members] = len(lists)
            order = np.argsort(~fixed, kind="stable")  # certain first
            lists.append(ids[order])
            certain_counts.append(int(fixed.sum()))
        level = nxt
        lvl += 1
    start = np.r_[0, np.cumsum([len(x) for x in lists])].astype(np.int32)
    edges = np.concatenate(lists).astype(np.int32) if lists else np.zeros(0, np.int32)
    return Bsp(leaf_of, start, edges, np.asarray(certain_counts, np.int32), nodes, depth, entries)
