"""HPC's receiver kd-tree and bit storage: node masks and the on-demand pool of per-receiver words.

See :mod:`warpshadow.hpc` (bit storage) for the scheme and why it needs no atomics.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ..trees import group_by_unit, split_nodes, work_units
from ..geom import to_f64
from .volumes import LightSet, Volume

wp.set_module_options({"enable_backward": False})

#: Words of per-receiver bits each work unit's stretch of the pool starts with at least (else a
#: quarter of its receivers' dense words), before it grows 4x at a time.
POOL_START_WORDS = 256
_Counts = wp.types.vector(length=15, dtype=wp.int64)  # traversal._COUNTERS


@wp.struct
class Tree:
    """The receivers' kd-tree; receivers in tree order; work units and their node ranges."""

    lower: wp.array[wp.vec3]
    upper: wp.array[wp.vec3]
    child: wp.array[wp.vec2i]  # -1 for a leaf
    span: wp.array[wp.vec2i]  # receiver range [begin, end)
    parent: wp.array[wp.int32]
    owner: wp.array[wp.int32]  # work unit of the node, -1 above the units
    positions: wp.array[wp.vec3]
    unit_root: wp.array[wp.int32]
    unit_nodes: wp.array[wp.vec2i]  # the unit's contiguous node range



@wp.struct
class Store:
    mask: wp.array2d[wp.uint32]  # (node, group): samples blocked for every receiver below
    slot: wp.array2d[wp.int32]  # (node, group): start of the leaf's block in its unit's stretch, or -1
    pool: wp.array[wp.uint32]
    offset: wp.array[wp.int32]  # per unit: its stretch of the pool
    capacity: wp.array[wp.int32]
    cursor: wp.array[wp.int32]
    overflow: wp.array[wp.int32]
    # per unit, the volumes of the triangle being cast, built on first use (stamp: its serial)
    gstamp: wp.array2d[wp.int32]  # (unit, group)
    gbits: wp.array2d[wp.vec3ui]  # (unit, group): samples beyond the upper side, the lower, near
    gvol: wp.array2d[Volume]  # (unit, 2 * group + side)
    sstamp: wp.array2d[wp.int32]  # (unit, sample)
    svol: wp.array2d[Volume]  # (unit, sample)



@wp.func
def _popcount(x: wp.uint32) -> int:
    v = x - ((x >> wp.uint32(1)) & wp.uint32(0x55555555))
    v = (v & wp.uint32(0x33333333)) + ((v >> wp.uint32(2)) & wp.uint32(0x33333333))
    v = (v + (v >> wp.uint32(4))) & wp.uint32(0x0F0F0F0F)
    return int((v * wp.uint32(0x01010101)) >> wp.uint32(24))


@wp.func
def _full(light: LightSet, g: int) -> wp.uint32:
    k = wp.min(32, light.count - 32 * g)
    return ~wp.uint32(0) >> wp.uint32(32 - k)


@wp.func
def _box(tree: Tree, node: int):
    return to_f64(tree.lower[node]), to_f64(tree.upper[node])


@wp.func
def _set_mask(store: Store, node: int, g: int, bits: wp.uint32, counts: _Counts) -> _Counts:
    old = store.mask[node, g]
    store.mask[node, g] = old | bits
    counts[2] += wp.int64(_popcount(bits & ~old))
    return counts



@wp.kernel(enable_backward=False)
def resolve_kernel(base: int, tree: Tree, light: LightSet, store: Store, leaf_of: wp.array[wp.int32],
                   ids: wp.array[wp.int32], bits: wp.array2d[wp.uint32], visibility: wp.array[wp.float32]):
    """Per receiver: its leaf's mask (holding its path's, see ``_Storage.push_down``) OR its own block;
    the dense words and the visible fraction."""
    i = base + wp.tid()
    leaf = leaf_of[i]
    first = tree.span[leaf][0]
    blocked = int(0)
    for g in range(light.groups):
        word = store.mask[leaf, g]  # pushed down: the leaf's path's masks
        slot = store.slot[leaf, g]
        if slot >= 0:
            word = word | store.pool[store.offset[tree.owner[leaf]] + slot + i - first]
        bits[ids[i], g] = word
        blocked += _popcount(word)
    visibility[ids[i]] = wp.float32(light.count - blocked) / wp.float32(light.count)  # as raycast



def _morton3(q: np.ndarray) -> np.ndarray:
    """30-bit Morton codes of ``(N, 3)`` integer cells in ``[0, 1024)``."""

    def spread(v):  # 10 bits to every third of 30
        v = v.astype(np.uint64) & np.uint64(0x3FF)
        v = (v | (v << np.uint64(16))) & np.uint64(0x30000FF)
        v = (v | (v << np.uint64(8))) & np.uint64(0x300F00F)
        v = (v | (v << np.uint64(4))) & np.uint64(0x30C30C3)
        return (v | (v << np.uint64(2))) & np.uint64(0x9249249)

    return (spread(q[:, 0]) << np.uint64(2)) | (spread(q[:, 1]) << np.uint64(1)) | spread(q[:, 2])


class _Receivers:
    """The kd-tree over the receivers, its work units, and per-tree-order receiver ids and leaves."""

    def __init__(self, positions: np.ndarray, config, threads: int, device: str):
        n = len(positions)
        p = positions.astype(np.float64)
        lo, hi = p.min(axis=0), p.max(axis=0)
        cells = np.clip((p - lo) / np.where(hi > lo, hi - lo, 1.0) * 1024.0, 0, 1023).astype(np.int64)
        keys = _morton3(cells)
        order = np.argsort(keys, kind="stable")
        keys = keys[order]
        nodes = split_nodes(keys, np.array([[0, n]]), config.leaf_size, config.depth_cap)
        units = work_units(nodes, np.zeros(n, np.int64), max(1, config.units_per_thread * threads))
        nodes, units = group_by_unit(nodes, units)
        begin, end, left, right = nodes["begin"], nodes["end"], nodes["left"], nodes["right"]
        sorted_pos = positions[order].astype(np.float32)
        n_nodes = len(begin)
        lower = np.zeros((n_nodes, 3), np.float32)
        upper = np.zeros((n_nodes, 3), np.float32)
        leaves = np.flatnonzero(left < 0)
        lb = begin[leaves]
        srt = np.argsort(lb)
        lower[leaves[srt]] = np.minimum.reduceat(sorted_pos, lb[srt], axis=0)
        upper[leaves[srt]] = np.maximum.reduceat(sorted_pos, lb[srt], axis=0)
        depth = nodes["depth"]
        inner = np.flatnonzero(left >= 0)
        for level in range(int(depth.max(initial=0)), -1, -1):
            k = inner[depth[inner] == level]
            lower[k] = np.minimum(lower[left[k]], lower[right[k]])
            upper[k] = np.maximum(upper[left[k]], upper[right[k]])
        leaf_of = np.repeat(leaves[srt], (end - begin)[leaves[srt]]).astype(np.int32)  # leaves tile [0, n) in order
        owner = np.full(n_nodes, -1, np.int64)
        owner[units[:, 0]] = np.arange(len(units))
        for level in range(1, int(depth.max(initial=0)) + 1):
            k = np.flatnonzero((depth == level) & (owner < 0))
            owner[k] = owner[nodes["parent"][k]]
        first = np.full(len(units), n_nodes, np.int64)
        last = np.zeros(len(units), np.int64)
        mine = owner >= 0
        np.minimum.at(first, owner[mine], np.flatnonzero(mine))
        np.maximum.at(last, owner[mine], np.flatnonzero(mine) + 1)
        self.n_nodes, self.n_units = n_nodes, len(units)
        self.box = sorted_pos.min(axis=0).astype(np.float64), sorted_pos.max(axis=0).astype(np.float64)
        self.depth, self.parent = depth, nodes["parent"]
        self.unit_receivers = end[units[:, 0]] - begin[units[:, 0]]
        arr = lambda a, dt: wp.array(np.ascontiguousarray(a), dtype=dt, device=device)  # noqa: E731
        tree = Tree()
        tree.lower, tree.upper = arr(lower, wp.vec3), arr(upper, wp.vec3)
        tree.child = arr(np.stack([left, right], 1).astype(np.int32), wp.vec2i)
        tree.span = arr(np.stack([begin, end], 1).astype(np.int32), wp.vec2i)
        tree.parent = arr(nodes["parent"].astype(np.int32), wp.int32)
        tree.owner = arr(owner.astype(np.int32), wp.int32)
        tree.positions = arr(sorted_pos, wp.vec3)
        tree.unit_root = arr(units[:, 0].astype(np.int32), wp.int32)
        tree.unit_nodes = arr(np.stack([first, last], 1).astype(np.int32), wp.vec2i)
        self.tree = tree
        self.leaf_of = arr(leaf_of, wp.int32)
        self.ids = arr(order.astype(np.int32), wp.int32)


class _Storage:
    """Node masks and the on-demand pool of per-receiver blocks (see the module docstring)."""

    def __init__(self, rec: _Receivers, groups: int, samples: int, device: str):
        self.device = device
        self.groups = groups
        self.store = Store()
        u = rec.n_units
        self.store.gstamp = wp.zeros((u, groups), dtype=wp.int32, device=device)
        self.store.gbits = wp.zeros((u, groups), dtype=wp.vec3ui, device=device)
        self.store.gvol = wp.empty((u, 2 * groups), dtype=Volume, device=device)
        self.store.sstamp = wp.zeros((u, samples), dtype=wp.int32, device=device)
        self.store.svol = wp.empty((u, samples), dtype=Volume, device=device)
        self.store.mask = wp.zeros((rec.n_nodes, groups), dtype=wp.uint32, device=device)
        self.store.slot = wp.full((rec.n_nodes, groups), -1, dtype=wp.int32, device=device)
        self.capacity = np.maximum(POOL_START_WORDS, rec.unit_receivers * groups // 4).astype(np.int64)
        self.store.cursor = wp.zeros(rec.n_units, dtype=wp.int32, device=device)
        self.store.overflow = wp.zeros(rec.n_units, dtype=wp.int32, device=device)
        self.grows = 0
        self._place(None)

    def _place(self, old: np.ndarray | None):
        offset = np.concatenate([[0], np.cumsum(self.capacity)[:-1]])
        if offset[-1] + self.capacity[-1] >= 2**31:
            raise MemoryError("hpc: per-receiver bit storage needs more than 2**31 words")
        pool = np.zeros(int(self.capacity.sum()), np.uint32)
        if old is not None:
            used = self.store.cursor.numpy()
            for u, (o_new, o_old) in enumerate(zip(offset, self._offset)):
                pool[o_new:o_new + used[u]] = old[o_old:o_old + used[u]]
        self._offset = offset
        self.store.pool = wp.array(pool, dtype=wp.uint32, device=self.device)
        self.store.offset = wp.array(offset.astype(np.int32), dtype=wp.int32, device=self.device)
        self.store.capacity = wp.array(self.capacity.astype(np.int32), dtype=wp.int32, device=self.device)

    def grow(self) -> np.ndarray:
        """Units whose stretch ran out, after growing their stretches 4x; empty when none did."""
        flags = self.store.overflow.numpy()
        full = np.flatnonzero(flags)
        if len(full):
            self.capacity[full] *= 4
            self._place(self.store.pool.numpy())
            self.store.overflow.zero_()
            self.grows += 1
        return full.astype(np.int32)

    def push_down(self, rec: _Receivers):
        """Every node's mask ORed into its descendants', so that a leaf's mask holds its path's."""
        mask = self.store.mask.numpy()
        for level in range(1, int(rec.depth.max(initial=0)) + 1):
            k = np.flatnonzero(rec.depth == level)
            mask[k] |= mask[rec.parent[k]]
        self.store.mask = wp.array(mask, dtype=wp.uint32, device=self.device)

    def nbytes(self) -> int:
        """Bytes of visibility bits: node masks, block slots and the pool."""
        return 4 * (self.store.mask.size + self.store.slot.size + self.store.pool.size)


