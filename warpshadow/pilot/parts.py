"""The problem's parts a pilot runs on: boxes and Morton orders, receiver subsets, copies of the
scene's structure cache (twins), and the share of a run its stages took."""

from __future__ import annotations

import copy

import numpy as np

from ..receivers import Receivers
from ..scene import Scene


def column_box(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)``, float64 ``(3,)``: the box of ``points`` ``(N, 3)`` (``N > 0``), column by column.
    The same values as ``points.min(axis=0)`` (a float32 minimum converted is the converted values'
    minimum), 25x faster here: NumPy reduces axis 0 of an ``(N, 3)`` array row by row (1.8 ms for 65k
    points against 0.07 ms for three column reductions, a sixth of a 12 ms hard call)."""
    lo = np.array([points[:, k].min() for k in range(points.shape[1])], np.float64)
    hi = np.array([points[:, k].max() for k in range(points.shape[1])], np.float64)
    return lo, hi


def morton_order(points: np.ndarray) -> np.ndarray:
    """``(N,)`` indices sorting ``points`` ``(N, 3)`` along a Morton (Z-order) curve of their box."""
    if not len(points):
        return np.zeros(0, np.int64)
    q = np.asarray(points, np.float64)
    lo, hi = column_box(q)
    u = np.clip((q - lo) / np.maximum(hi - lo, 1e-30) * 1023.0, 0, 1023).astype(np.uint32)
    code = np.zeros(len(q), np.uint32)  # (30 bits: the same codes as in uint64, 20% faster)
    for axis in range(3):  # spread 10 bits to every third bit (the usual magic numbers)
        x = np.ascontiguousarray(u[:, axis])
        for shift, mask in ((16, 0x030000FF), (8, 0x0300F00F), (4, 0x030C30C3), (2, 0x09249249)):
            x = (x | (x << np.uint32(shift))) & np.uint32(mask)
        code |= x << np.uint32(axis)
    return np.argsort(code, kind="stable")


def _twin(scene: Scene) -> Scene:
    """The scene with a copy of its structure cache: what a pilot builds stays there."""
    twin = copy.copy(scene)
    twin._device_cache = dict(scene._device_cache)
    return twin


def _kept_structures(twin: Scene) -> tuple[int, set]:
    """What is built and kept now: the twin's structure cache, and SSV's content-keyed cache
    (:mod:`warpshadow.ssv.cache`), which lives beside the scene rather than in it."""
    from ..ssv import cache as ssv_cache

    return len(twin._device_cache), ssv_cache.keys()


def _stage_seconds(res, stages, dt: float, wall: float) -> float | None:
    """The part of a run's ``dt`` (on the pick's clock) that its ``stages`` took: their share of
    the run's wall time (``timings`` are wall seconds), or ``None`` where a stage is not reported.
    ``stages`` are timed on the calling thread: a stage's seconds summed over several threads are
    no share of the wall time (HPC's ``setup`` and ``cast`` came to 0.94-1 of it on two threads)."""
    if not stages:
        return None
    vals = [res.timings.get(k) for k in stages]
    if any(v is None for v in vals):
        return None
    return dt * min(1.0, float(sum(vals)) / wall) if wall > 0 else 0.0


def _subset(receivers: Receivers, idx: np.ndarray) -> Receivers:
    return Receivers.from_points(receivers.positions[idx], receivers.normals[idx])
