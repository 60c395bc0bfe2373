"""Soft shadow volumes for ray tracing: Laine et al. 2005 (hemicube, P4) and Lehtinen et al. 2006
(lazy BSP, P5). ``ssv(scene, receivers, light, samples=M)``; see :mod:`.integrate` for how one
receiver is done and when it falls back to shadow rays."""

from .ssv import SsvConfig, ssv

__all__ = ["SsvConfig", "ssv"]
