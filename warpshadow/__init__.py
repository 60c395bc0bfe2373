"""warpshadow: exact and physically-based shadows as NVIDIA Warp kernels on the CPU.

Public API; see DESIGN.md. Importing this module imports no pxr, pyrender, OpenEXR or matplotlib,
and prints nothing: Warp's banner and its CUDA-driver warning are kept quiet unless the environment
sets ``WARPSHADOW_VERBOSE=1`` (or Warp was initialised before with its own settings).
"""

import os as _os


def _init_warp() -> None:
    """Initialise Warp quietly: ``wp.config.quiet`` drops the banner; the warning that no CUDA
    driver was found is written by Warp's native library straight to file descriptor 2, so that
    descriptor points at the null device while Warp loads it."""
    import sys

    import warp as wp

    if _os.environ.get("WARPSHADOW_VERBOSE", "") not in ("", "0"):
        return
    from warp._src import context as _context

    if getattr(_context, "runtime", None) is not None:  # already initialised: not ours to change
        return
    wp.config.quiet = True
    wp.config.log_level = getattr(wp, "LOG_ERROR", wp.config.log_level)
    sys.stderr.flush()
    try:
        saved = _os.dup(2)
    except OSError:  # no descriptor 2 to guard
        wp.init()
        return
    try:
        with open(_os.devnull, "w") as null:
            _os.dup2(null.fileno(), 2)
            wp.init()
    finally:
        _os.dup2(saved, 2)
        _os.close(saved)


_init_warp()

from .camera import Camera
from .lights import (CylinderLight, DirectionalLight, DiskLight, DomeLight, Light, PointLight, RectLight, SphereLight,
                     SpotLight)
from .receivers import Receivers, receivers_from_camera, receivers_from_vertices
from .results import ShadowResult, compare
from .scene import Scene, SceneError
from .select import available_methods, shadows
from .usd import load_usd
from .grad import visibility_vjp
from . import spsv  # ws.spsv.render: shadow volumes with their work and cycle report

__version__ = "0.1.0"

__all__ = [
    "Camera",
    "CylinderLight",
    "DirectionalLight",
    "DiskLight",
    "DomeLight",
    "Light",
    "PointLight",
    "Receivers",
    "RectLight",
    "Scene",
    "SceneError",
    "ShadowResult",
    "SphereLight",
    "SpotLight",
    "available_methods",
    "compare",
    "load_usd",
    "receivers_from_camera",
    "receivers_from_vertices",
    "shadows",
    "spsv",
    "visibility_vjp",
]
