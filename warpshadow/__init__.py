"""warpshadow: exact and physically-based shadows as NVIDIA Warp kernels on the CPU.

Public API; see DESIGN.md. This module imports no pxr, pyrender, OpenEXR or matplotlib.
"""

from .camera import Camera
from .lights import DirectionalLight, DiskLight, Light, PointLight, RectLight, SphereLight, SpotLight
from .scene import Scene, SceneError

__version__ = "0.1.0"

__all__ = [
    "Camera",
    "DirectionalLight",
    "DiskLight",
    "Light",
    "PointLight",
    "RectLight",
    "Scene",
    "SceneError",
    "SphereLight",
    "SpotLight",
]
