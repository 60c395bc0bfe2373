"""``ws.shadows``: one entry point over every method, and ``method="auto"``.

Methods register here as they land; only registered methods are offered (by the CLI too), and
the baselines only where their optional package is installed.
``auto`` is ray casting for now: the cost model that picks the cheapest exact method for the
scene and light is still to come.
"""

from __future__ import annotations

from collections.abc import Callable

from .lights import Light
from .receivers import Receivers
from .results import ShadowResult
from .scene import Scene

__all__ = ["available_methods", "shadows"]

#: Every method the design names, and whether it has landed yet.
PLANNED_METHODS = ("raycast", "afsm", "hpc", "ssv", "spsv", "shadowmap", "embree", "auto")


def _raycast(scene, receivers, light, *, samples, seed, config, threads, progress):
    from .raycast import raycast

    if config is not None:
        raise ValueError("method 'raycast' takes no config")
    return raycast(scene, receivers, light, samples=samples, seed=seed, threads=threads, progress=progress)


def _afsm(scene, receivers, light, *, samples, seed, config, threads, progress):
    from .afsm import AfsmConfig, afsm

    if config is not None and not isinstance(config, AfsmConfig):
        raise TypeError(f"method 'afsm' takes an AfsmConfig, got {type(config).__name__}")
    return afsm(scene, receivers, light, config=config, threads=threads, progress=progress)


def _hpc(scene, receivers, light, *, samples, seed, config, threads, progress):
    from .hpc import HpcConfig, hpc

    if config is not None and not isinstance(config, HpcConfig):
        raise TypeError(f"method 'hpc' takes an HpcConfig, got {type(config).__name__}")
    return hpc(scene, receivers, light, samples=samples, seed=seed, config=config, threads=threads,
               progress=progress)


def _embree(scene, receivers, light, *, samples, seed, config, threads, progress):
    from .baselines.embree import embree

    if config is not None:
        raise ValueError("method 'embree' takes no config")
    return embree(scene, receivers, light, samples=samples, seed=seed, threads=threads, progress=progress)


def _shadowmap(scene, receivers, light, *, samples, seed, config, threads, progress):
    from .baselines.pyrender_sm import ShadowMapConfig, shadowmap

    if config is not None and not isinstance(config, ShadowMapConfig):
        raise TypeError(f"method 'shadowmap' takes a ShadowMapConfig, got {type(config).__name__}")
    return shadowmap(scene, receivers, light, config=config, progress=progress)


def _spsv(scene, receivers, light, *, samples, seed, config, threads, progress):
    from .spsv.render import SpsvConfig, spsv

    if config is not None and not isinstance(config, SpsvConfig):
        raise TypeError(f"method 'spsv' takes an SpsvConfig, got {type(config).__name__}")
    return spsv(scene, receivers, light, config=config, threads=threads)


def _ssv(scene, receivers, light, *, samples, seed, config, threads, progress):
    from .ssv import SsvConfig, ssv

    if config is not None and not isinstance(config, SsvConfig):
        raise TypeError(f"method 'ssv' takes an SsvConfig, got {type(config).__name__}")
    return ssv(scene, receivers, light, samples=samples, seed=seed, config=config, threads=threads,
               progress=progress)


_METHODS: dict[str, Callable[..., ShadowResult]] = {"raycast": _raycast, "afsm": _afsm, "hpc": _hpc, "spsv": _spsv,
                                                    "ssv": _ssv, "embree": _embree, "shadowmap": _shadowmap}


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


def _auto(scene: Scene, light: Light) -> str:
    return "raycast"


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
        light: any light; area lights give soft shadows with ``samples`` samples.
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
    name = _auto(scene, light) if method == "auto" else method
    if name not in _METHODS:
        state = "is not implemented yet" if name in PLANNED_METHODS else "is unknown"
        raise ValueError(f"method {method!r} {state}; available: {', '.join(available_methods())}")
    return _METHODS[name](
        scene, receivers, light, samples=samples, seed=seed, config=config, threads=threads, progress=progress
    )
