"""HPC's receiver kd-tree and bit storage: node masks and the on-demand pool of per-receiver words.

See :mod:`warpshadow.hpc` (bit storage) for the scheme and why it needs no atomics.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .. import parallel
from ..bvh import spread3
from ..trees import build_kd_forest, sort_keys
from ..geom import to_f64
from .volumes import LightSet, Volume

wp.set_module_options({"enable_backward": False})

#: Words of per-receiver bits each work unit's stretch of the pool starts with at least, before it
#: grows 4x at a time.
POOL_START_WORDS = 256
#: Each unit's stretch starts at its receivers' dense words divided by this. 1 (default): a unit's
#: blocks (one per leaf and group at most) always fit, so no unit runs out and casts a chunk again;
#: with 4, 5-40 units of every bench row ran out once and re-cast a chunk (Cornell box 0.107 /
#: 0.064 s on one / two threads against 0.086 / 0.056 with 1, the city 0.63 / 0.36 against 0.61 /
#: 0.33, the bunny 0.91 / 0.48 against 0.88 / 0.46). On the CPU the pool is reserved zeroed
#: (``calloc``) and read in place, so the pages no block was written to take no memory.
POOL_START_DIVISOR = 1
_Counts = wp.types.vector(length=17, dtype=wp.int64)  # traversal._COUNTERS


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



@wp.kernel(enable_backward=False)
def push_down_kernel(parent: wp.array[wp.int32], mask: wp.array2d[wp.uint32]):
    """One thread, over the nodes in preorder (a parent before its children): each node's mask
    ORed with its parent's, which by then holds its whole path's (``parent``: -1 at a root)."""
    for k in range(mask.shape[0]):
        p = parent[k]
        if p >= 0:
            for g in range(mask.shape[1]):
                mask[k, g] = mask[k, g] | mask[p, g]


def _morton3(q: np.ndarray) -> np.ndarray:
    """30-bit Morton codes of ``(N, 3)`` integer cells in ``[0, 1024)``."""

    def spread(v):  # 10 bits to every third of 30
        v = v.astype(np.uint64) & np.uint64(0x3FF)
        v = (v | (v << np.uint64(16))) & np.uint64(0x30000FF)
        v = (v | (v << np.uint64(8))) & np.uint64(0x300F00F)
        v = (v | (v << np.uint64(4))) & np.uint64(0x30C30C3)
        return (v | (v << np.uint64(2))) & np.uint64(0x9249249)

    return (spread(q[:, 0]) << np.uint64(2)) | (spread(q[:, 1]) << np.uint64(1)) | spread(q[:, 2])


@wp.kernel(enable_backward=False)
def receiver_keys_kernel(base: int, positions: wp.array[wp.vec3], lo: wp.vec3d, extent: wp.vec3d,
                         keys: wp.array[wp.uint64]):
    """Per receiver: the 30-bit Morton code of its cell of 1024^3 over the box, above its index."""
    i = base + wp.tid()
    p = wp.cw_div(to_f64(positions[i]) - lo, extent) * wp.float64(1024.0)
    code = wp.uint64(0)
    for a in range(3):
        c = wp.clamp(int(wp.floor(p[a])), 0, 1023)  # as NumPy's clip of the truncated cell (p >= 0 here)
        code = code | (spread3(wp.uint64(c)) << wp.uint64(2 - a))  # c < 1024: the bits of _morton3
    keys[i] = (code << wp.uint64(32)) | wp.uint64(i)


@wp.kernel(enable_backward=False)
def gather_receivers_kernel(base: int, keys: wp.array[wp.uint64], positions: wp.array[wp.vec3],
                            tree_pos: wp.array[wp.vec3], ids: wp.array[wp.int32]):
    """Per tree position: its receiver (the sorted key's low bits) and the receiver's position."""
    k = base + wp.tid()
    i = int(keys[k] & wp.uint64(0xFFFFFFFF))
    ids[k] = i
    tree_pos[k] = positions[i]


@wp.kernel(enable_backward=False)
def finish_tree_kernel(positions: wp.array[wp.vec3], span: wp.array[wp.vec2i], child: wp.array[wp.vec2i],
                       parent: wp.array[wp.int32], unit_of: wp.array[wp.int32], lower: wp.array[wp.vec3],
                       upper: wp.array[wp.vec3], last: wp.array[wp.int32], depth: wp.array[wp.int32],
                       owner: wp.array[wp.int32], leaf_of: wp.array[wp.int32]):
    """One thread, over the nodes of :func:`warpshadow.trees.build_kd_forest` (preorder): boxes
    and each subtree's end from the leaves up, then depths and owning work units (``unit_of``: the
    unit a node is the root of, or -1) from the root down, and each receiver's leaf."""
    n = span.shape[0]
    for k in range(n - 1, -1, -1):  # children come after their parent in preorder
        kids = child[k]
        if kids[0] < 0:
            r = span[k]
            lo = positions[r[0]]
            hi = lo
            for i in range(r[0], r[1]):
                lo = wp.min(lo, positions[i])
                hi = wp.max(hi, positions[i])
                leaf_of[i] = k
            lower[k] = lo
            upper[k] = hi
            last[k] = k + 1
        else:
            lower[k] = wp.min(lower[kids[0]], lower[kids[1]])
            upper[k] = wp.max(upper[kids[0]], upper[kids[1]])
            last[k] = last[kids[1]]  # the right subtree is numbered after the left
    for k in range(n):
        p = parent[k]
        depth[k] = 0
        owner[k] = unit_of[k]
        if p >= 0:
            depth[k] = depth[p] + 1
            if owner[k] < 0:
                owner[k] = owner[p]


class _Receivers:
    """The kd-tree over the receivers, its work units, and per-tree-order receiver ids and leaves.

    Built in kernels (keys, ``trees.build_kd_forest``, then :func:`finish_tree_kernel`), on one
    thread: the NumPy build was 17 ms of the Cornell box's 65k receivers, serial, a fifth of its
    two-thread time; this one takes about 3 ms. ``threads`` sets only the number of work units.
    Nodes in preorder: a unit's subtree is the run of nodes from its root, children after parents."""

    def __init__(self, positions: np.ndarray, box, config, threads: int, device: str):
        n = len(positions)
        lo, hi = box  # the receivers' bounds
        pos = wp.array(np.ascontiguousarray(positions, dtype=np.float32), dtype=wp.vec3, device=device)
        key = wp.empty(n, dtype=wp.uint64, device=device)
        # the index in the low bits: equal codes keep the receivers' order, as a stable argsort would
        # on one thread: the build runs while the other threads set chunks up (hpc/schedule.py), and
        # starting threads cost more than they saved at the Cornell box's 65k receivers (5.3 ms
        # against 3.2 ms for the whole build; again with the shorter set-up of the sides' box
        # test, keys and gather on two threads: build 4.97 against 4.43 ms, the same wall)
        parallel.launch_chunked(receiver_keys_kernel, n, device=device, threads=1, min_chunk=4096,
                                inputs=[pos, wp.vec3d(*lo), wp.vec3d(*np.where(hi > lo, hi - lo, 1.0))],
                                outputs=[key])
        keys = key.numpy()
        sort_keys(keys, threads=1)  # in place on the CPU: numpy() is a view there
        if not wp.get_device(device).is_cpu:
            key = wp.array(keys, dtype=wp.uint64, device=device)
        forest = build_kd_forest(key, 32, np.array([0, n]), config.leaf_size, config.depth_cap,
                                 max(1, config.units_per_thread * threads), device)
        units = forest["units"]
        n_nodes = forest["span"].shape[0]
        arr = lambda a, dt: wp.array(np.ascontiguousarray(a), dtype=dt, device=device)  # noqa: E731
        unit_of = np.full(n_nodes, -1, np.int32)
        unit_of[units[:, 0]] = np.arange(len(units), dtype=np.int32)
        tree = Tree()
        tree.positions = wp.empty(n, dtype=wp.vec3, device=device)
        self.ids = wp.empty(n, dtype=wp.int32, device=device)
        parallel.launch_chunked(gather_receivers_kernel, n, device=device, threads=1, min_chunk=4096,
                                inputs=[key, pos], outputs=[tree.positions, self.ids])
        tree.child, tree.span, tree.parent = forest["child"], forest["span"], forest["parent"]
        tree.lower = wp.empty(n_nodes, dtype=wp.vec3, device=device)
        tree.upper = wp.empty(n_nodes, dtype=wp.vec3, device=device)
        tree.owner = wp.empty(n_nodes, dtype=wp.int32, device=device)
        last = wp.empty(n_nodes, dtype=wp.int32, device=device)
        depth = wp.empty(n_nodes, dtype=wp.int32, device=device)
        self.leaf_of = wp.empty(n, dtype=wp.int32, device=device)
        wp.launch(finish_tree_kernel, dim=1, device=device,
                  inputs=[tree.positions, tree.span, tree.child, tree.parent, arr(unit_of, wp.int32)],
                  outputs=[tree.lower, tree.upper, last, depth, tree.owner, self.leaf_of])
        roots = units[:, 0].astype(np.int32)
        tree.unit_root = arr(roots, wp.int32)
        tree.unit_nodes = arr(np.stack([roots, last.numpy()[roots]], 1).astype(np.int32), wp.vec2i)
        span = forest["span"].numpy()
        self.n_nodes, self.n_units = n_nodes, len(units)
        self.unit_receivers = (span[roots, 1] - span[roots, 0]).astype(np.int64)
        self.tree = tree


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
        self.capacity = np.maximum(POOL_START_WORDS,
                                   rec.unit_receivers * groups // POOL_START_DIVISOR).astype(np.int64)
        self.store.cursor = wp.zeros(rec.n_units, dtype=wp.int32, device=device)
        self.store.overflow = wp.zeros(rec.n_units, dtype=wp.int32, device=device)
        self.grows = 0  # pool reallocations: how many depends on the schedule (units stall together)
        self.stretch_grows = 0  # units' stretches grown 4x: not on the schedule (each unit's casts are)
        self._place(None)

    def _place(self, old: np.ndarray | None):
        offset = np.concatenate([[0], np.cumsum(self.capacity)[:-1]])
        if offset[-1] + self.capacity[-1] >= 2**31:
            raise MemoryError("hpc: per-receiver bit storage needs more than 2**31 words")
        pool = np.zeros(int(self.capacity.sum()), np.uint32)  # calloc: pages mapped when first written
        if old is not None:
            used = self.store.cursor.numpy()
            for u, (o_new, o_old) in enumerate(zip(offset, self._offset)):
                pool[o_new:o_new + used[u]] = old[o_old:o_old + used[u]]
        self._offset = offset
        cpu = wp.get_device(self.device).is_cpu
        self._pool_host = pool  # the Warp array is a view of it on the CPU: keep it alive
        self.store.pool = wp.array(pool, dtype=wp.uint32, device=self.device, copy=not cpu)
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
            self.stretch_grows += len(full)
        return full.astype(np.int32)

    def push_down(self, rec: _Receivers):
        """Every node's mask ORed into its descendants', so that a leaf's mask holds its path's.

        One pass over the nodes in preorder in one kernel (0.15-0.2 ms for the Cornell box's 11.9k
        nodes at M = 256): the level-by-level NumPy loop it replaces took 1.4 ms on the
        calling thread after the casts, and a kernel per node walking up to the root 2.4 ms (1.5
        ms on two threads)."""
        wp.launch(push_down_kernel, dim=1, device=self.device, inputs=[rec.tree.parent, self.store.mask])

    def nbytes(self) -> int:
        """Bytes of visibility bits: node masks, block slots and the pool's words in use (on the CPU
        the rest of the pool is reserved, never written, and takes no memory but its page tails)."""
        return 4 * (self.store.mask.size + self.store.slot.size + int(self.store.cursor.numpy().sum()))


