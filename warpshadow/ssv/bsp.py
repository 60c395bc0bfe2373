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

from .wedges import EdgeTable, hull_of_balls_meets_segment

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


def _filter(table: EdgeTable, ids: np.ndarray, lo: np.ndarray, hi: np.ndarray, light_c, light_r):
    """The edges of ``ids`` that can matter in box ``[lo, hi]``, and whether ``J`` is fixed there."""
    if not len(ids):
        return ids, np.zeros(0, bool)
    c = 0.5 * (lo + hi)
    r = 0.5 * float(np.linalg.norm(hi - lo)) * (1.0 + 1e-9) + 1e-12
    a, b = table.a[ids].astype(np.float64), table.b[ids].astype(np.float64)
    near = hull_of_balls_meets_segment(a, b, np.broadcast_to(c, a.shape), np.full(len(a), r), light_c, light_r)
    ids = ids[near]
    # silhouette-region trimming over the box's corners
    corners = np.array([[(lo, hi)[i >> k & 1][k] for k in range(3)] for i in range(8)])
    starts, ends = table.tri_start[ids], table.tri_start[ids + 1]
    per = ends - starts
    rows = np.concatenate([np.arange(s, e) for s, e in zip(starts, ends)]) if len(ids) else np.zeros(0, np.int64)
    v = table.sil_plane[rows, :3] @ corners.T + table.sil_plane[rows, 3:4]  # (rows, 8)
    tol = 1e-9 * (np.abs(corners).max() + 1.0)
    pos, neg = np.all(v > tol, axis=1), np.all(v < -tol, axis=1)
    fixed_row = pos | neg
    sigma = np.where(pos, -1, np.where(neg, 1, 0))
    seg = np.r_[0, np.cumsum(per)]
    fixed = np.add.reduceat(fixed_row.astype(np.int64), seg[:-1]) == per if len(ids) else np.zeros(0, bool)
    j = np.add.reduceat(sigma, seg[:-1]) if len(ids) else np.zeros(0, np.int64)
    keep = ~(fixed & (j == 0))
    return ids[keep], fixed[keep]


def build_bsp(points: np.ndarray, table: EdgeTable, light_centre: np.ndarray, light_radius: float, *,
              leaf_edges: int = 24, leaf_receivers: int = 8, max_depth: int = 40, shrink: float = 0.9,
              patience: int = 3) -> Bsp:
    """The BSP over receivers ``points`` ``(N, 3)`` for the potential silhouettes of ``table``."""
    pts = np.asarray(points, np.float64)
    n = len(pts)
    leaf_of = np.zeros(n, np.int32)
    lists, certain_counts = [], []
    nodes, depth, entries = 0, 0, 0
    level = [(np.arange(n), np.arange(len(table), dtype=np.int64), 0)] if n else []
    lvl = 0
    while level:
        nxt = []
        for members, cand, stall in level:
            lo, hi = pts[members].min(0), pts[members].max(0)
            ids, fixed = _filter(table, cand, lo, hi, light_centre, light_radius)
            nodes += 1
            entries += len(ids)
            depth = max(depth, lvl)
            if len(ids) > leaf_edges and len(members) > leaf_receivers and lvl < max_depth:
                axis = int(np.argmax(hi - lo))
                order = members[np.argsort(pts[members, axis], kind="stable")]
                half = len(order) // 2
                kids = (order[:half], order[half:])
                sizes = []
                for kid in kids:
                    klo, khi = pts[kid].min(0), pts[kid].max(0)
                    sizes.append(len(_filter(table, ids, klo, khi, light_centre, light_radius)[0]))
                stall = 0 if min(sizes) <= shrink * len(ids) else stall + 1
                if stall <= patience:
                    nxt.extend((kid, ids, stall) for kid in kids)
                    continue
            leaf = len(lists)
            leaf_of[members] = leaf
            order = np.argsort(~fixed, kind="stable")  # certain first
            lists.append(ids[order])
            certain_counts.append(int(fixed.sum()))
        level = nxt
        lvl += 1
    start = np.r_[0, np.cumsum([len(x) for x in lists])].astype(np.int32)
    edges = np.concatenate(lists).astype(np.int32) if lists else np.zeros(0, np.int32)
    return Bsp(leaf_of, start, edges, np.asarray(certain_counts, np.int32), nodes, depth, entries)
