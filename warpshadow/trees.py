"""Receiver kd-trees and work units shared by AFSM and HPC.

Both methods gather their receivers first, sort them by a Morton key and cut the sorted order into
a kd-tree whose nodes are contiguous ranges; the upper subtrees are dealt out to threads as work
units. These helpers are host-side NumPy over those ranges; no method imports another's privates.
"""

from __future__ import annotations

import numpy as np

__all__ = ["group_by_unit", "split_nodes", "work_units"]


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
