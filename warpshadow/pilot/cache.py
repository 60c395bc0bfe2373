"""What :mod:`warpshadow.pilot` keeps for the process: picks cached by content (a repeat is
deterministic and costs no pilot), the methods already warmed up, and the set-up rates measured."""

from __future__ import annotations

import collections
import hashlib

import numpy as np

from ..lights import Light
from ..receivers import Receivers
from ..scene import Scene

#: Decided choices kept, most recent last.
CACHE_SIZE = 64

_CHOICES: collections.OrderedDict = collections.OrderedDict()
_WARMED: set = set()  # (method, kind of light) already run once in this process
_SETUP_RATES: dict = {}  # set-up costs measured in this process (see setup_of, _setup_estimate)


def clear_cache() -> None:
    """Forget every cached pick and every set-up cost measured in this process (a one-shot call
    then pays all of its pilot, as ``bench/auto.py`` times it)."""
    _CHOICES.clear()
    _SETUP_RATES.clear()


def content_key(scene: Scene, receivers: Receivers, light: Light, samples: int, seed: int, threads, config) -> str:
    """A digest of everything a pick depends on."""
    h = hashlib.blake2b(digest_size=16)
    for arr in (scene.points, scene.indices, scene.opacity, receivers.positions):
        if arr is not None:
            a = np.ascontiguousarray(arr)
            h.update(repr((a.dtype.str, a.shape)).encode())
            h.update(a.tobytes())
    h.update(repr((light, int(samples), int(seed), threads, config.key())).encode())
    return h.hexdigest()


def cached(key: str) -> dict | None:
    if key in _CHOICES:
        _CHOICES.move_to_end(key)
        return dict(_CHOICES[key])
    return None


def remember(key: str, decision: dict) -> None:
    _CHOICES[key] = dict(decision)
    while len(_CHOICES) > CACHE_SIZE:
        _CHOICES.popitem(last=False)
