"""SSV's structures kept between calls, keyed on content.

The edge table depends on the casters and the light's pose; the BSP on those and the receivers'
positions; the hemicube on the casters and the light. Keys are digests of exactly those inputs
(the caster table's bytes, the light's geometric fields, the receivers' float32 positions), never
object identities, so a second call with the same content (a new sample count, seed or light
intensity; a pipeline frame in which nothing moved) finds them, and anything that moved misses.
At most ``MAX_ENTRIES`` structures are kept, the least recently used dropped first.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import threading

import numpy as np

__all__ = ["MAX_ENTRIES", "clear", "drop", "get", "keys", "light_key", "receivers_key", "scene_key"]

#: Structures kept at once (edge tables, BSPs and hemicubes together).
MAX_ENTRIES = 6
_ENTRIES: collections.OrderedDict = collections.OrderedDict()
_LOCK = threading.Lock()
#: Light fields that do not change a shadow's geometry.
_NOT_GEOMETRY = {"intensity", "color", "shadow"}


def _digest(*arrays) -> str:
    h = hashlib.blake2b(digest_size=20)
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.view(np.uint8).reshape(-1))
    return h.hexdigest()


def scene_key(scene) -> str:
    """Digest of the casters (the caster table's sorted float32 corners), once per Scene."""
    return scene.device_cache("ssv content key", lambda: _digest(scene.caster_table()[0]))


def light_key(light) -> tuple:
    """The light's type and geometric fields (not intensity, colour or the shadow flag)."""
    fields = tuple((f.name, getattr(light, f.name)) for f in dataclasses.fields(light) if f.name not in _NOT_GEOMETRY)
    return (type(light).__name__, fields)


def receivers_key(positions: np.ndarray) -> str:
    return _digest(np.asarray(positions, np.float32))


def get(key, build):
    """``(value, built)``: the structure under ``key``, built by ``build()`` if it is not kept."""
    with _LOCK:
        if key in _ENTRIES:
            _ENTRIES.move_to_end(key)
            return _ENTRIES[key], False
    value = build()
    with _LOCK:
        _ENTRIES[key] = value
        _ENTRIES.move_to_end(key)
        while len(_ENTRIES) > MAX_ENTRIES:
            _ENTRIES.popitem(last=False)
    return value, True


def clear() -> None:
    """Drop every kept structure (benchmarks timing a cold call; freeing memory)."""
    with _LOCK:
        _ENTRIES.clear()


def keys() -> set:
    """The keys of the structures kept now (``auto``'s pilots: what a pilot run built)."""
    with _LOCK:
        return set(_ENTRIES)


def drop(dropped) -> None:
    """Forget the structures under ``dropped`` (a pilot's, where its method was not picked)."""
    with _LOCK:
        for key in dropped:
            _ENTRIES.pop(key, None)
