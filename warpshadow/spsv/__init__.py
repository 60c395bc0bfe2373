"""Split-plane shadow volumes (Laine, Graphics Hardware 2005) and a cycle-counted model of 8x8 tile culling.

``render(scene, camera, light, width=..., mode="split")`` is the entry point (``render_modes``:
several modes from one setup); see :mod:`.render` for the modes and the exactness guard,
:mod:`.raster` for the rasterizer's conventions, :mod:`.volumes` for the volumes and
:mod:`.hwmodel` for the cycle model.
"""

from .hwmodel import HwParams, Report
from .render import MODES, SpsvConfig, SpsvImage, render, render_modes

__all__ = ["MODES", "HwParams", "Report", "SpsvConfig", "SpsvImage", "render", "render_modes"]
