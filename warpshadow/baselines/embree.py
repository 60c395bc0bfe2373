"""Embree shadow rays (through embreex): the baseline users have today, behind ``ws.shadows``.

The same segments as :func:`warpshadow.raycast.raycast`: from each receiver to each light sample
(``t`` in ``(0, 1)`` of ``sample - receiver``), or towards a directional light with no far limit,
with the same samples for the same ``(light, samples, seed)`` (a dome: the same directions about
each receiver's normal, :func:`warpshadow.environment.sky_directions`). Embree decides each segment
with its own watertight ray-triangle test in float32, not the shared predicate of ``geom.py``, so it agrees
with ``raycast`` away from ties: segments grazing an edge or a vertex may differ (measured on the
sample scenes: at most 116 of 268M receiver-sample pairs, ``bench/hpc.py``). Binary visibility
only: casters of opacity 0 are left out, fractional opacities are refused.

Rays are traced in batches of at most ``BATCH_RAYS`` (memory stays bounded at any ``M``), each batch
split over ``threads`` (embreex releases the GIL in ``run``).
"""

from __future__ import annotations

import concurrent.futures
import time

import numpy as np

from .. import parallel
from ..lights import DomeLight, Light
from ..receivers import Receivers
from ..results import ShadowResult, pack_bits
from ..scene import Scene

__all__ = ["BATCH_RAYS", "available", "embree"]

#: Most rays per batch (about 28 bytes each while a batch is traced).
BATCH_RAYS = 1 << 22


def available() -> bool:
    """Whether embreex imports (``pip install warpshadow[bench]``)."""
    try:
        import embreex.rtcore_scene  # noqa: F401
    except ImportError:
        return False
    return True


def _scene(scene: Scene):
    import embreex.mesh_construction as mc
    import embreex.rtcore_scene as rtcs

    es = rtcs.EmbreeScene()
    tris = scene.points[scene.indices[scene.caster_ids()]].astype(np.float32)
    if len(tris):
        mc.TriangleMesh(es, tris)
    return es


def embree(
    scene: Scene,
    receivers: Receivers,
    light: Light,
    *,
    samples: int = 64,
    seed: int = 0,
    threads: int | None = None,
    progress=None,
) -> ShadowResult:
    """Visibility of ``light`` from each receiver by Embree occlusion rays.

    Args:
        scene: the casters (opacity 0 or 1 only).
        receivers: ``N`` receiver points.
        light: any light, as for ``raycast``: area lights give ``samples`` rays per receiver.
        samples, seed: the light samples, see :meth:`Light.samples`.
        threads: CPU threads, default all cores.
        progress: optional ``callback(done, total)`` over receivers.

    Returns:
        :class:`ShadowResult` (``method="embree"``), with ``blocked_bits`` for area lights.
    """
    if not isinstance(scene, Scene):
        raise TypeError(f"scene must be warpshadow.Scene, got {type(scene).__name__}")
    if not isinstance(receivers, Receivers):
        raise TypeError(f"receivers must be warpshadow.Receivers, got {type(receivers).__name__}")
    if not available():
        raise ImportError("method 'embree' needs embreex: pip install 'warpshadow[bench]'")
    if scene.opacity is not None and ((scene.opacity > 0.0) & (scene.opacity < 1.0)).any():
        raise ValueError("method 'embree' gives binary visibility only; this scene has semi-transparent casters "
                         "(use method='raycast')")
    threads = parallel.default_threads() if threads is None else int(threads)
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    soft = light.is_area
    dome = isinstance(light, DomeLight)  # directions about each receiver's normal, as raycast traces them
    hs = np.zeros((samples, 4), np.float32) if dome else light.samples(samples, seed) if soft else light.hard_sample()
    directional = bool(hs[0, 3] == 0.0)
    pts = hs[:, :3].astype(np.float32)
    m, n = len(pts), len(receivers)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    es = _scene(scene)
    timings["build"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    blocked = np.zeros((n, m), dtype=bool)
    per = max(1, BATCH_RAYS // m)
    pool = concurrent.futures.ThreadPoolExecutor(threads) if threads > 1 else None
    try:
        for lo in range(0, n, per):
            p = receivers.positions[lo:lo + per].astype(np.float32)
            origins = np.repeat(p, m, axis=0)
            if dome:
                from ..environment import sky_directions

                dirs = sky_directions(receivers.normals[lo:lo + per], m, seed).reshape(-1, 3)
                tfar = np.full(len(origins), np.inf, np.float32)
            elif directional:
                dirs = np.tile(pts, (len(p), 1))
                tfar = np.full(len(origins), np.inf, np.float32)
            else:
                dirs = (np.tile(pts, (len(p), 1)) - origins).astype(np.float32)
                tfar = np.ones(len(origins), np.float32)
            k = len(origins)
            parts = [(k * i // (4 * threads), k * (i + 1) // (4 * threads)) for i in range(4 * threads)]

            def run(a_b, o=origins, d=dirs, f=tfar):
                a, b = a_b
                return np.asarray(es.run(o[a:b], d[a:b], dists=f[a:b], query="OCCLUDED"))

            hits = [run((0, k))] if pool is None else list(pool.map(run, parts))
            hit = np.concatenate(hits) if len(hits) > 1 else hits[0]
            blocked[lo:lo + len(p)] = (hit if hit.dtype == bool else hit != -1).reshape(len(p), m)
            if progress:
                progress(min(n, lo + per), n)
    finally:
        if pool is not None:
            pool.shutdown()
    timings["trace"] = time.perf_counter() - t0
    n_blocked = blocked.sum(axis=1)
    visibility = ((m - n_blocked).astype(np.float32) / np.float32(m)).astype(np.float32)
    counters = {"embree/shadow rays": n * m, "embree/blocked rays": int(n_blocked.sum()),
                "embree/casters": len(scene.caster_ids())}
    return ShadowResult("embree", visibility, pack_bits(blocked) if soft else None, m, timings, counters)
