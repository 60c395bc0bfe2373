"""The work items of a bake: one ``(light, frame, block of receivers)`` each, computed by one function.

:func:`warpshadow.bake.bake` cuts its shadows into items so that any set of workers can compute
them and the client still writes exactly the local bake. That holds because a receiver's result
depends on nothing but the scene, the light, ``(samples, seed)`` and the receiver itself: every
receiver takes the same light samples (:meth:`Light.samples` is a function of the light, ``M`` and
the seed only), every method decides each (receiver, sample) pair by the shared predicate of
``geom.py`` (so a block computes the bits the whole would, whichever exact method ``auto`` picks
for it, and whatever casters it culls), and irradiance sums a receiver's own samples in sample
order. The local bake runs the same items through the same :func:`bake_item`, one after another.

Blocks (:func:`prim_blocks`, :func:`texel_tiles`) are whole prims of vertex receivers (a prim
larger than an item is cut into runs of its vertices) or square tiles of a lightmap, sized to
about :data:`ITEM_RAYS` shadow rays (receivers x light samples; one sample for a hard light).
"""

from __future__ import annotations

import threading
import time
import weakref

import numpy as np

__all__ = ["ITEM_RAYS", "LocalRunner", "assemble", "bake_item", "check_method", "prim_blocks", "texel_tiles"]

#: Shadow rays (receivers x samples) a work item aims at: about 3 s of raycast on one core of the
#: development machine (the city's rays ran at about 1.4 M/s a core in bench/bake.py), long enough
#: that a scheduler's milliseconds per task vanish, short enough that a lost worker costs little.
ITEM_RAYS = 1 << 22

# method="auto": the method a frame's first item chose, per (scene, light), reused by the rest of
# its items in this process (see bake_item); dropped with the scene.
_auto_choices: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_auto_lock = threading.Lock()


def check_method(method: str) -> None:
    """Raise ``ValueError`` for a method ``shadows`` would refuse, before any item runs."""
    from .select import PLANNED_METHODS, available_methods

    if method not in available_methods():
        state = "is not implemented yet" if method in PLANNED_METHODS else "is unknown"
        raise ValueError(f"method {method!r} {state}; available: {', '.join(available_methods())}")


def bake_item(scene, light, positions, normals, *, method: str = "auto", samples: int = 64, seed: int = 0,
              threads: int | None = None) -> dict:
    """Visibility and irradiance of ``light`` at one block of receivers: the one computation of a bake.

    Args:
        scene: the frame's :class:`Scene` (its device caches are kept between calls).
        light: the frame's light.
        positions, normals: ``(K, 3)`` float32 receivers, as given (already off their surfaces).
        method, samples, seed, threads: as for :func:`warpshadow.shadows`.

    ``method="auto"`` runs auto on the first item of a scene and light in this process and the
    method it chose on the rest, on the whole scene: auto's per-call work (culling casters to the
    block's box, which makes a new scene whose structures are built again, and the edge table of
    its cost model) would otherwise be paid on every item, often more than the rays themselves.
    The choice is one of speed only: every method auto picks is exact, so the bits are the same.

    Returns:
        ``{"visibility": (K,) float32, "irradiance": (K, 3) float32, "method": str, "reason":
        str | None (auto's, on the item that chose), "seconds": float}``.
    """
    from .receivers import Receivers
    from .environment import irradiance
    from .select import describe_choice, shadows

    start = time.perf_counter()
    rec = Receivers.from_points(positions, normals)
    run = method
    if method == "auto":
        with _auto_lock:
            run = _auto_choices.get(scene, {}).get(light, "auto")
    res = shadows(scene, rec, light, method=run, samples=samples, seed=seed, threads=threads)
    if run == "auto" and len(rec):
        with _auto_lock:
            _auto_choices.setdefault(scene, {})[light] = res.method
    irr = irradiance(rec, light, res, seed=seed) if len(rec) else np.zeros((0, 3), np.float32)
    return {"visibility": np.asarray(res.visibility, np.float32), "irradiance": np.asarray(irr, np.float32),
            "method": res.method, "reason": describe_choice(res.choice),
            "seconds": time.perf_counter() - start}


def prim_blocks(scene, receivers, cap: int) -> list[np.ndarray]:
    """Vertex receivers (ordered by vertex, as :func:`receivers_from_vertices` gives them) in
    blocks of whole prims of at most ``cap`` receivers; a prim with more is cut into runs of ``cap``.

    Returns:
        index arrays into ``receivers``, in order, covering each receiver once.
    """
    cap, n = max(1, int(cap)), len(receivers)
    if n == 0:
        return []
    if scene.prim_points is not None and receivers.vertex is not None:
        owner = np.full(len(scene.points), -1, np.int64)
        for k, (lo, hi) in enumerate(scene.prim_points):
            owner[lo:hi] = k
        prim = owner[receivers.vertex]
        starts = np.flatnonzero(np.r_[True, prim[1:] != prim[:-1]])
    else:
        starts = np.zeros(1, np.int64)
    ends = np.r_[starts[1:], n]
    ranges, begin = [], None
    for s, e in zip(starts.tolist(), ends.tolist()):
        if begin is not None and e - begin > cap:
            ranges.append((begin, s))
            begin = None
        if e - s > cap:
            ranges += [(a, min(a + cap, e)) for a in range(s, e, cap)]
            continue
        begin = s if begin is None else begin
    if begin is not None:
        ranges.append((begin, n))
    return [np.arange(a, b) for a, b in ranges]


def texel_tiles(texel: np.ndarray, n: int, cap: int) -> list[np.ndarray]:
    """Lightmap receivers (flat texel indices ``row * n + col``) in square tiles of the ``n x n``
    map, the side a power of two with at most ``cap`` texels a tile.

    Returns:
        index arrays into ``texel``, one per tile that holds any, in tile order.
    """
    side = 1
    while (2 * side) ** 2 <= max(1, int(cap)) and 2 * side <= n:
        side *= 2
    texel = np.asarray(texel, np.int64)
    if not len(texel):
        return []
    tile = (texel // n // side) * (-(-n // side)) + (texel % n) // side
    order = np.argsort(tile, kind="stable")
    return np.split(order, np.flatnonzero(np.diff(tile[order])) + 1)


def assemble(sizes: dict, results) -> tuple[dict, dict]:
    """Put the items' results back together.

    Args:
        sizes: ``{(frame, light, target): receivers}``, every target of the bake.
        results: ``(key, indices, result)`` per item, in submission order.

    Returns:
        ``({key: (visibility (K,), irradiance (K, 3))}, {light: {"method", "seconds", "choice"}})``.

    Raises:
        RuntimeError: a receiver no item covered (a runner lost an item).
    """
    arrays = {key: (np.zeros(k, np.float32), np.zeros((k, 3), np.float32), np.zeros(k, bool))
              for key, k in sizes.items()}
    lights: dict = {}
    for key, idx, r in results:
        vis, irr, seen = arrays[key]
        vis[idx], irr[idx], seen[idx] = r["visibility"], r["irradiance"], True
        info = lights.setdefault(key[1], {"methods": set(), "seconds": 0.0, "choice": None})
        info["choice"] = info["choice"] or r["reason"]
        info["methods"].add(r["method"])
        info["seconds"] += r["seconds"]
    for key, (_, _, seen) in arrays.items():
        if not seen.all():
            raise RuntimeError(f"work items of {key} left {int((~seen).sum())} receivers uncomputed")
    summary = {path: {"method": ", ".join(sorted(info["methods"])), "seconds": info["seconds"],
                      "choice": info["choice"]} for path, info in lights.items()}
    return {key: (vis, irr) for key, (vis, irr, _) in arrays.items()}, summary


class LocalRunner:
    """Runs a bake's items here, one after another, as they are submitted (the Dask runner,
    :class:`warpshadow.distributed.DaskRunner`, has the same methods)."""

    def __init__(self, options: dict):
        self._options = dict(options)
        self._done: list = []
        self.times: dict[str, float] = {}

    def scene(self, scene):
        """The handle items of this frame refer to: here, the scene itself."""
        return scene

    def submit(self, label: str, scene, light, entries, progress=None) -> None:
        """Run ``entries`` (``(key, indices, receivers)`` each) of one light and frame."""
        update = progress(label) if progress is not None else None
        for k, (key, idx, rec) in enumerate(entries):
            r = bake_item(scene, light, rec.positions[idx], rec.normals[idx], **self._options)
            self._done.append((key, idx, r))
            if update is not None:
                update(k + 1, len(entries))

    def frame_done(self) -> None:
        """Called after each frame's items are submitted."""

    def results(self) -> list:
        """``(key, indices, result)`` of every item, in submission order."""
        return self._done

    def summary(self) -> dict:
        return {"items": len(self._done), "workers": 1}
