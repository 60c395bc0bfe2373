"""warpshadow: exact and physically-based shadows as NVIDIA Warp kernels on the CPU.

Public API; see DESIGN.md. Importing this module imports no pxr, pyrender, OpenEXR or matplotlib.
"""

from .camera import Camera
from .lights import DirectionalLight, DiskLight, Light, PointLight, RectLight, SphereLight, SpotLight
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
    "DirectionalLight",
    "DiskLight",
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
