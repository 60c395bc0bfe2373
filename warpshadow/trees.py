"""Receiver kd-trees and work units shared by AFSM and HPC.

Both methods gather their receivers first, sort them by a Morton key and cut the sorted order into
a kd-tree whose nodes are contiguous ranges; the upper subtrees are dealt out to threads as work
units. These helpers are host-side NumPy over those ranges; no method imports another's privates.
"""

from __future__ import annotations

import concurrent.futures

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})

__all__ = ["build_kd_forest", "group_by_unit", "sort_keys", "split_nodes", "work_units"]

_STACK = 128  # a depth-first walk holds at most depth + 2 entries; depth caps stay below 64


def split_nodes(keys: np.ndarray, roots: np.ndarray, leaf_size: int, depth_cap: int):
    """The kd-tree nodes over receivers sorted by ``keys``, one tree per range in ``roots``.

    A node splits where the highest bit that differs across its keys turns on (an axis-aligned
    split of its Morton cell), or in the middle when all its keys are equal; it stays a leaf at
    ``leaf_size`` receivers or ``depth_cap`` levels. Nodes come breadth first, children after
    parents. Returns begin, end, left, right, parent, depth."""
    b, e = roots[:, 0], roots[:, 1]
    d = np.zeros(len(b), np.int64)
    frontier = np.arange(len(b))
    out = {"begin": [b], "end": [e], "depth": [d], "parent": [np.full(len(b), -1)], "left": [], "right": []}
    count = len(b)
    while len(frontier):
        split = (e - b > leaf_size) & (d < depth_cap)
        left, right = np.full(len(frontier), -1), np.full(len(frontier), -1)
        sb, se = b[split], e[split]
        diff = keys[sb] ^ keys[se - 1]
        _, exp = np.frexp(diff.astype(np.float64))  # exact: keys hold 35 bits at most
        top = np.maximum(exp - 1, 0).astype(np.uint64)
        mid = np.where(diff == 0, (sb + se) // 2, np.searchsorted(keys, (keys[se - 1] >> top) << top))
        k = len(sb)
        ids = count + np.arange(2 * k)
        left[split], right[split] = ids[:k], ids[k:]
        out["left"].append(left), out["right"].append(right)
        b, e = np.concatenate([sb, mid]), np.concatenate([mid, se])
        d = np.concatenate([d[split] + 1] * 2)
        out["begin"].append(b), out["end"].append(e), out["depth"].append(d)
        out["parent"].append(np.concatenate([frontier[split]] * 2))
        count += 2 * k
        frontier = ids
    return {name: np.concatenate(parts) for name, parts in out.items()}


def group_by_unit(nodes: dict, units: np.ndarray) -> tuple[dict, np.ndarray]:
    """Renumber the nodes so that each work unit's subtree is contiguous (the nodes above the units
    first): threads then write to disjoint stretches of memory, not to interleaved cache lines."""
    parent, depth = nodes["parent"], nodes["depth"]
    owner = np.full(len(parent), -1)
    owner[units[:, 0]] = np.arange(len(units))
    for level in range(1, int(depth.max(initial=0)) + 1):  # breadth-first: parents are settled first
        k = np.flatnonzero((depth == level) & (owner < 0))
        owner[k] = owner[parent[k]]
    new_of_old = np.empty(len(parent), np.int64)
    old_of_new = np.argsort(owner, kind="stable")
    new_of_old[old_of_new] = np.arange(len(parent))
    remap = lambda a: np.where(a >= 0, new_of_old[np.maximum(a, 0)], -1)  # noqa: E731
    out = {name: values[old_of_new] for name, values in nodes.items()}
    for name in ("left", "right", "parent"):
        out[name] = remap(out[name])
    units = units.copy()
    units[:, 0] = new_of_old[units[:, 0]]
    return out, units


def work_units(nodes: dict, face: np.ndarray, target: int) -> np.ndarray:
    """Subtree roots to share among threads: starting from the faces' roots, any subtree holding
    more than ``1 / target`` of the receivers is replaced by its two children (Morton splits are
    spatial, so the subtrees of one level can differ a lot in size)."""
    size = nodes["end"] - nodes["begin"]
    limit = max(1, int(size[nodes["parent"] < 0].sum()) // target)
    units = np.flatnonzero(nodes["parent"] < 0)
    while True:
        split = (size[units] > limit) & (nodes["left"][units] >= 0)
        if not split.any():
            break
        units = np.concatenate([units[~split], nodes["left"][units[split]], nodes["right"][units[split]]])
    # neighbouring subtrees cost alike (a canopy's shadow covers many): deal them out in a fixed
    # shuffled order so that every thread's chunks mix heavy and light ones
    units = units[np.random.default_rng(0).permutation(len(units))]
    return np.stack([units, face[nodes["begin"][units]]], 1).astype(np.int32)


# --- the same trees in kernels ---------------------------------------------------------------------



@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return (wp::uint64)(63 - __clzll((long long)x));
#else
    return (wp::uint64)(63 - __builtin_clzll(x));
#endif
""")
def _top_bit(x: wp.uint64) -> wp.uint64:
    """The index of the highest set bit of ``x > 0``, one instruction (a node's split bit: the loop
    from bit 63 down took 20-40 steps a node, since the keys proper start at bit 21)."""
    ...


@wp.func
def _lower_bound(keys: wp.array[wp.uint64], shift: wp.uint64, lo: int, hi: int, value: wp.uint64) -> int:
    """The first index in ``[lo, hi)`` whose key (``keys >> shift``) is at least ``value``."""
    a = lo
    b = hi
    while a < b:
        m = (a + b) // 2
        if (keys[m] >> shift) < value:
            a = m + 1
        else:
            b = m
    return a


@wp.kernel(enable_backward=False)
def build_kd_forest_kernel(
    keys: wp.array[wp.uint64], shift: wp.uint64, tree_start: wp.array[wp.int32], leaf_size: int, depth_cap: int,
    stack: wp.array[wp.vec4i], span: wp.array[wp.vec2i], child: wp.array[wp.vec2i], parent: wp.array[wp.int32],
    tree_root: wp.array[wp.int32], leaves: wp.array[wp.int32], count: wp.array[wp.int32],
):
    """One thread: the kd-tree of each range ``[tree_start[t], tree_start[t + 1])`` of the sorted
    ``keys >> shift``, split as :func:`split_nodes` splits, nodes numbered in preorder (left subtree
    first). Writes each node's span, children (-1: a leaf) and parent, each tree's root (-1: empty),
    the leaves, and ``count = (nodes, leaves)``."""
    n_nodes = int(0)
    n_leaves = int(0)
    for t in range(tree_start.shape[0] - 1):
        tree_root[t] = -1
        if tree_start[t + 1] <= tree_start[t]:
            continue
        tree_root[t] = n_nodes
        stack[0] = wp.vec4i(tree_start[t], tree_start[t + 1], -1, 0)  # begin, end, parent, depth
        top = int(1)
        while top > 0:
            top -= 1
            it = stack[top]
            node = n_nodes
            n_nodes += 1
            span[node] = wp.vec2i(it[0], it[1])
            parent[node] = it[2]
            child[node] = wp.vec2i(-1, -1)
            if it[2] >= 0:  # the left child is always numbered first
                kids = child[it[2]]
                if kids[0] < 0:
                    child[it[2]] = wp.vec2i(node, -1)
                else:
                    child[it[2]] = wp.vec2i(kids[0], node)
            if it[1] - it[0] > leaf_size and it[3] < depth_cap:
                last = keys[it[1] - 1] >> shift
                diff = (keys[it[0]] >> shift) ^ last
                mid = (it[0] + it[1]) // 2
                if diff != wp.uint64(0):  # where the highest differing bit turns on
                    b = _top_bit(diff)
                    mid = _lower_bound(keys, shift, it[0], it[1], (last >> b) << b)
                stack[top] = wp.vec4i(mid, it[1], node, it[3] + 1)  # pushed first, popped after the left subtree
                stack[top + 1] = wp.vec4i(it[0], mid, node, it[3] + 1)
                top += 2
            else:
                leaves[n_leaves] = node
                n_leaves += 1
    count[0] = n_nodes
    count[1] = n_leaves


@wp.kernel(enable_backward=False)
def cut_work_units_kernel(
    tree_root: wp.array[wp.int32], span: wp.array[wp.vec2i], child: wp.array[wp.vec2i], limit: int,
    stack: wp.array[wp.int32], units: wp.array[wp.vec2i], count: wp.array[wp.int32],
):
    """One thread: the subtrees :func:`work_units` picks (from each root, a subtree of more than
    ``limit`` receivers is replaced by its children), as (root, tree)."""
    n = int(0)
    for t in range(tree_root.shape[0]):
        if tree_root[t] < 0:
            continue
        stack[0] = tree_root[t]
        top = int(1)
        while top > 0:
            top -= 1
            node = stack[top]
            r = span[node]
            kids = child[node]
            if r[1] - r[0] > limit and kids[0] >= 0:
                stack[top] = kids[1]
                stack[top + 1] = kids[0]
                top += 2
            else:
                units[n] = wp.vec2i(node, t)
                n += 1
    count[0] = n


def build_kd_forest(keys: wp.array, shift: int, tree_start: np.ndarray, leaf_size: int, depth_cap: int,
                    target: int, device: str) -> dict:
    """The kd-trees and work units of :func:`split_nodes` and :func:`work_units`, in kernels.

    Args:
        keys: ``(N,)`` uint64 sort keys, ascending; the key proper is ``keys >> shift`` (the low
            bits may carry the receiver's index).
        shift: bits below the key proper.
        tree_start: ``(T + 1,)`` one tree per range of ``keys``.
        leaf_size, depth_cap: as :func:`split_nodes`.
        target: work units wanted at least (as :func:`work_units`).
        device: Warp device.

    Returns:
        ``span``, ``child``, ``parent`` (Warp arrays over the nodes, in preorder: a node's subtree
        is the run of nodes from it), ``leaves`` (Warp array), ``root`` ``(T,)`` (-1: an empty
        tree) and ``units`` ``(U, 2)`` int32 (subtree root, tree) in the fixed shuffled order of
        :func:`work_units`.
    """
    n = int(tree_start[-1] - tree_start[0])
    cap = 2 * max(n, 1)
    span = wp.empty(cap, dtype=wp.vec2i, device=device)
    child = wp.empty(cap, dtype=wp.vec2i, device=device)
    parent = wp.empty(cap, dtype=wp.int32, device=device)
    leaves = wp.empty(cap, dtype=wp.int32, device=device)
    root = wp.empty(len(tree_start) - 1, dtype=wp.int32, device=device)
    count = wp.zeros(2, dtype=wp.int32, device=device)
    wp.launch(build_kd_forest_kernel, dim=1, device=device,
              inputs=[keys, wp.uint64(shift), wp.array(np.asarray(tree_start, np.int32), dtype=wp.int32, device=device),
                      int(leaf_size), int(depth_cap), wp.empty(_STACK, dtype=wp.vec4i, device=device)],
              outputs=[span, child, parent, root, leaves, count])
    n_nodes, n_leaves = (int(v) for v in count.numpy())
    units = wp.empty(max(n_leaves, 1), dtype=wp.vec2i, device=device)
    wp.launch(cut_work_units_kernel, dim=1, device=device,
              inputs=[root, span, child, max(1, n // target), wp.empty(_STACK, dtype=wp.int32, device=device)],
              outputs=[units, count])
    unit_arr = units.numpy()[: int(count.numpy()[0])]
    # as work_units: neighbouring subtrees cost alike, so deal them out in a fixed shuffled order
    unit_arr = unit_arr[np.random.default_rng(0).permutation(len(unit_arr))].astype(np.int32)
    return {"span": span[:n_nodes], "child": child[:n_nodes], "parent": parent[:n_nodes],
            "leaves": leaves[:n_leaves], "root": root.numpy(), "units": unit_arr}


#: Below this many keys one ``np.sort`` is cheaper than starting threads for :func:`sort_keys`.
#: NumPy's sort of uint64 is vectorised (AVX-512 here) and its partition is not: AFSM's keys,
#: one run, 1 / 2 threads: 186k 1.2 / 1.8 ms, 262k 1.7 / 2.5, 413k 2.7 / 3.4, 744k 5.3 / 4.9,
#: 1M 7.8 / 7.2 (it was 1 << 16).
SORT_MIN_THREADED = 1 << 19


def sort_keys(keys: np.ndarray, *, threads: int) -> None:
    """Sort ``keys`` (1-D) ascending in place, on ``threads`` cores.

    ``np.sort`` runs on one core (about 8 ms at a million uint64 keys, the largest serial step of
    AFSM's build). ``np.partition`` at the ``threads - 1`` even cuts (about 1 ms: introselect)
    leaves every key of piece ``i`` at most every key of piece ``i + 1``, so the pieces are then
    sorted on their own threads (NumPy releases the GIL while it sorts): the same array as one
    sort, whatever the threads."""
    threads = int(threads)
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    if keys.ndim != 1:
        raise ValueError(f"keys must be 1-D, got shape {keys.shape}")
    n = len(keys)
    if threads == 1 or n < SORT_MIN_THREADED:
        keys.sort()
        return
    cuts = [n * i // threads for i in range(1, threads)]
    keys.partition(cuts)
    bounds = [0, *cuts, n]
    with concurrent.futures.ThreadPoolExecutor(threads, thread_name_prefix="warpshadow-sort") as pool:
        list(pool.map(lambda i: keys[bounds[i]:bounds[i + 1]].sort(), range(threads)))
