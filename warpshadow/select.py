"""``ws.shadows``: one entry point over every method, and ``method="auto"``.

Methods register here as they land; only registered methods are offered (by the CLI too), and
the baselines only where their optional package is installed.
``auto`` picks the cheapest exact method by a documented cost model (:func:`_auto`,
:data:`COST_MODEL`) and says which and why in ``result.choice``.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable

import numpy as np

from .lights import Light
from .receivers import Receivers
from .results import ShadowResult
from .scene import Scene

__all__ = ["available_methods", "shadows"]

#: Every method the design names, and whether it has landed yet.
PLANNED_METHODS = ("raycast", "afsm", "hpc", "ssv", "spsv", "shadowmap", "embree", "auto")


@dataclasses.dataclass(frozen=True)
class _Method:
    """How ``shadows()`` calls one method: its function, its config class (``None``: it takes
    none) and which of the common keywords it takes."""

    module: str
    function: str
    config: str | None
    takes: tuple[str, ...]

    def __call__(self, scene, receivers, light, *, config, **common) -> ShadowResult:
        mod = importlib.import_module(self.module, __package__)
        name = self.function
        if self.config is None:
            if config is not None:
                raise ValueError(f"method {name!r} takes no config")
        else:
            cls = getattr(mod, self.config)
            if config is not None and not isinstance(config, cls):
                raise TypeError(f"method {name!r} takes a config of type {self.config}, got {type(config).__name__}")
            common["config"] = config
        kwargs = {k: v for k, v in common.items() if k in self.takes or k == "config"}
        return getattr(mod, name)(scene, receivers, light, **kwargs)


_ALL = ("samples", "seed", "threads", "progress")
_METHODS: dict[str, Callable[..., ShadowResult]] = {
    "raycast": _Method(".raycast", "raycast", None, _ALL),
    "afsm": _Method(".afsm", "afsm", "AfsmConfig", ("threads", "progress")),
    "hpc": _Method(".hpc", "hpc", "HpcConfig", _ALL),
    "spsv": _Method(".spsv.render", "spsv", "SpsvConfig", ("threads",)),
    "ssv": _Method(".ssv.ssv", "ssv", "SsvConfig", _ALL),
    "embree": _Method(".baselines.embree", "embree", None, _ALL),
    "shadowmap": _Method(".baselines.pyrender_sm", "shadowmap", "ShadowMapConfig", ("progress",)),
}


def _shadowmap_available() -> bool:
    # installed, that is; a missing GL context is a clear error when it runs (no context is made here)
    import importlib.util

    return importlib.util.find_spec("pyrender") is not None


def _embree_available() -> bool:
    from .baselines.embree import available

    return available()


#: Methods that need an optional package, and the check that it is installed.
_OPTIONAL = {"embree": _embree_available, "shadowmap": _shadowmap_available}


def available_methods() -> list[str]:
    """Methods that work in this version (and whose optional packages are installed), ``auto`` last."""
    return [name for name in _METHODS if name not in _OPTIONAL or _OPTIONAL[name]()] + ["auto"]


#: The cost model of ``method="auto"``: seconds on one core of the development machine, fitted
#: to ``bench/ssv.py`` (three scenes, M = 16..1024, 256^2 receivers); N receivers, M samples, T
#: casters, S potential silhouette edges of the light. Within about 2x there; dense occluders
#: under large lights make raycast and HPC slower than it says.
COST_MODEL = {
    "raycast": "N M (1.09e-8 log2 T - 8.5e-8), at least 1e-9 N M",
    "hpc": "2.3e-5 T (1 + M / 256)",
    "ssv": "2.5e-6 N + 9.3e-9 N M + 3.6e-5 S",
}


def _costs(n: int, m: int, t: int, s: int) -> dict[str, float]:
    import math

    return {"raycast": max(n * m * (1.09e-8 * math.log2(max(t, 2)) - 8.5e-8), 1e-9 * n * m),
            "hpc": 2.3e-5 * t * (1.0 + m / 256.0),
            "ssv": 2.5e-6 * n + 9.3e-9 * n * m + 3.6e-5 * s}


def _cull_casters(scene: Scene, receivers: Receivers, light: Light) -> tuple[Scene, int]:
    """The scene less the casters that can meet no segment from a receiver to the light: every
    such segment lies in the box of the receivers and the light, so a caster whose box misses it
    is left out (exact: the same bits). Nothing is culled for a light at infinity."""
    from .lights import CylinderLight

    ids = scene.caster_ids()
    if light.is_distant or not len(ids) or not len(receivers):
        return scene, 0
    if light.is_planar:
        ext = light.polygon().astype(np.float64)
    elif isinstance(light, CylinderLight):
        ext = np.asarray(light.center, np.float64) + light.extent * np.array([[-1.0] * 3, [1.0] * 3])
    elif light.is_area:
        ext = np.asarray(light.center, np.float64) + float(light.radius) * np.array([[-1.0] * 3, [1.0] * 3])
    else:
        ext = light.hard_sample()[:, :3].astype(np.float64)
    pts = np.vstack([receivers.positions.astype(np.float64), ext])
    margin = 1e-6 * scene.scale
    lo, hi = pts.min(0) - margin, pts.max(0) + margin
    tri = scene.points.astype(np.float64)[scene.indices]
    meets = np.all(tri.max(axis=1) >= lo, axis=1) & np.all(tri.min(axis=1) <= hi, axis=1)
    keep = np.ones(scene.num_triangles, bool)
    keep[ids] = meets[ids]
    drop = int(np.count_nonzero(~keep))
    if drop == 0:
        return scene, 0
    return keep_triangles(scene, keep), drop


def keep_triangles(scene: Scene, keep) -> Scene:
    """The scene with only the triangles where ``keep`` ``(T,)`` is true (points, prims, lights and
    cameras kept as they are): the casters of a light's shadow link, or those culled out."""
    sel = np.flatnonzero(np.asarray(keep, bool))
    return Scene.from_arrays(scene.points, scene.indices[sel],
                             opacity=None if scene.opacity is None else scene.opacity[sel],
                             prim_paths=scene.prim_paths, tri_prim=scene.tri_prim[sel],
                             tri_face=None if scene.tri_face is None else scene.tri_face[sel], lights=scene.lights,
                             cameras=scene.cameras, meters_per_unit=scene.meters_per_unit, up_axis=scene.up_axis,
                             source=scene.source)


def _auto(scene: Scene, receivers: Receivers, light: Light, samples: int) -> tuple[str, str, dict]:
    """``(method, reason, costs)``: the exact method ``auto`` runs (see :data:`COST_MODEL`).

    Only as much as the case needs: a hard light (point, spot, directional) is one shadow ray a
    receiver, and raycast was the fastest hard method at the benchmark sizes; an area light with
    one sample, or a scene with semi-transparent casters, goes to raycast too (no light hierarchy
    for one sample; only raycast takes fractional opacity with area lights); below 32 samples the
    soft methods' set-up outweighs what they save. Otherwise the cost model decides among raycast,
    HPC and SSV (SSV's potential silhouettes are counted then: the edge table is kept for SSV).
    An area light's subtended angle is not used: a hard method would not give its samples' bits.
    Before this, :func:`_cull_casters` leaves out casters no segment can meet; receivers are all
    kept (every one gets its answer).
    """
    n, m = len(receivers), int(samples)
    if not light.is_area:
        return "raycast", "hard light: one shadow ray a receiver", {}
    if _only_rays(light):
        return "raycast", f"{_describe(light)}: only ray casting takes it exactly", {}
    if scene.opacity is not None and np.any((scene.opacity > 0) & (scene.opacity < 1)):
        return "raycast", "semi-transparent casters: only raycast takes them with an area light", {}
    if m <= 1:
        return "raycast", "one light sample: no light hierarchy to build", {}
    t = len(scene.caster_ids())
    if m < 32 or n == 0 or t == 0:
        return "raycast", f"{m} samples, {n} receivers, {t} casters: too little to set up for", {}
    from .ssv.wedges import edge_table

    ids = scene.caster_ids()
    table = scene.device_cache(("ssv edge table", light),
                               lambda: edge_table(scene.points[scene.indices[ids]], light, scene.scale))
    costs = _costs(n, m, t, len(table))
    name = min(costs, key=costs.get)
    reason = (f"cost model ({n} receivers, {m} samples, {t} casters, {len(table)} potential silhouettes): "
              + ", ".join(f"{k} {v:.3g} s" for k, v in sorted(costs.items(), key=lambda kv: kv[1])))
    return name, reason, costs


#: Methods that take every light soft and exactly (the others: see :func:`_check_light`).
_RAY_METHODS = ("raycast", "embree")


def _only_rays(light: Light) -> bool:
    """A dome, a soft sun or a cylinder: lights only the ray casters take soft."""
    from .lights import CylinderLight

    return (light.is_distant and light.is_area) or isinstance(light, CylinderLight)


def _describe(light: Light) -> str:
    from .lights import DirectionalLight

    if isinstance(light, DirectionalLight):
        return f"a soft DirectionalLight (angle {light.angle_deg:g} deg)"
    return f"a {type(light).__name__}"


def _check_light(name: str, light: Light) -> None:
    """Refuse, clearly, a light the method cannot do exactly: a dome or a soft sun anywhere but
    the ray casters (no centre a hard method could use), a cylinder in HPC and SSV (planar and
    sphere lights only). AFSM takes a cylinder's centre, as for every area light; SPSV and the
    shadow map refuse area lights themselves."""
    from .lights import CylinderLight

    if name in _RAY_METHODS or not _only_rays(light):
        return
    if isinstance(light, CylinderLight) and name not in ("hpc", "ssv"):
        return
    raise ValueError(f"method {name!r} does not take {_describe(light)} exactly; "
                     f"use method='raycast' (or 'auto', 'embree')")


def shadows(
    scene: Scene,
    receivers: Receivers,
    light: Light,
    *,
    method: str = "auto",
    samples: int = 64,
    seed: int = 0,
    config=None,
    threads: int | None = None,
    progress=None,
) -> ShadowResult:
    """Visibility of ``light`` from every receiver.

    Args:
        scene: casters.
        receivers: ``N`` points (see :func:`receivers_from_camera`, :meth:`Receivers.from_points`).
        light: any light; area lights give soft shadows with ``samples`` samples. A light with
            ``shadow=False`` (UsdLux ``shadow:enable = false``) is shadowed by nothing: visibility 1.
        method: one of :func:`available_methods`.
        samples: light samples ``M`` for soft shadows.
        seed: sample set; all soft methods take the same samples for the same light, ``M`` and seed.
        config: the method's config dataclass, ``None`` for its defaults.
        threads: CPU threads, default all cores.
        progress: optional ``callback(done, total)``.

    Returns:
        :class:`ShadowResult`.
    """
    if not isinstance(scene, Scene):
        raise TypeError(f"scene must be warpshadow.Scene, got {type(scene).__name__}")
    if not isinstance(light, Light):
        raise TypeError(f"light must be a warpshadow light, got {type(light).__name__}")
    if not isinstance(receivers, Receivers):
        raise TypeError(f"receivers must be warpshadow.Receivers, got {type(receivers).__name__}")
    choice = None
    if not light.shadow:  # UsdLux shadow:enable = false: nothing casts this light's shadows
        scene = keep_triangles(scene, np.zeros(scene.num_triangles, bool))
    if method == "auto":
        if config is not None:
            raise ValueError("method 'auto' takes no config (it picks the method)")
        scene, culled = _cull_casters(scene, receivers, light)
        name, reason, costs = _auto(scene, receivers, light, samples)
        choice = {"method": name, "reason": reason, "costs": costs, "culled casters": culled}
    else:
        name = method
    if name not in _METHODS:
        state = "is not implemented yet" if name in PLANNED_METHODS else "is unknown"
        raise ValueError(f"method {method!r} {state}; available: {', '.join(available_methods())}")
    _check_light(name, light)
    result = _METHODS[name](
        scene, receivers, light, samples=samples, seed=seed, config=config, threads=threads, progress=progress
    )
    if choice is not None:
        result.choice = choice
    return result
