"""pyrender shadow maps: the rasterized baseline, behind ``ws.shadows(..., method="shadowmap")``.

The scene is rendered from the receivers' camera twice, headless through EGL, with no ambient light
and one light: without shadows and with pyrender's shadow map. At each receiver's pixel the
visibility is the ratio of the two (pyrender filters its shadow test with a 3x3 PCF, so it can be
fractional). What pyrender's shadow map is, from its source (research/ecosystem.md, section C):
a directional light's map is an orthographic view over the whole scene, a spot light's a
perspective view over its cone; the depth bias is ``max(0.001 (1 - n.l), 0.0001) / w`` in
normalized depth. Point lights have no shadow maps in pyrender (a clear error here).

Options (:class:`ShadowMapConfig`): the map's resolution, and a factor on pyrender's bias (applied
to a copy of its shaders). The surfaces are flat-shaded, white, double-sided. A receiver whose pixel
is dark even without shadows (its surface faces away from the light, or lies outside a spot light's
cone) gets visibility 0: the shadow map cannot say more there; ``shadowmap/unlit receivers`` counts
them. All triangles are opaque casters here: scenes with semi-transparent or non-casting triangles
are refused.

pyrender 0.1.45 predates numpy 2: ``np.infty`` is restored before it is imported.
"""

from __future__ import annotations

import dataclasses
import math
import os
import pathlib
import shutil
import tempfile
import time

import numpy as np

from ..lights import DirectionalLight, Light, PointLight, SpotLight
from ..receivers import Receivers
from ..results import ShadowResult
from ..scene import Scene

__all__ = ["GLContextError", "ShadowMapConfig", "available", "shadowmap"]

#: The system packages pyrender's EGL context needs (Debian/Ubuntu names).
EGL_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1"
#: The light's radiance; any positive value gives the same ratios.
_INTENSITY = 3.0
#: Unshadowed pixel values below this count as unlit.
_UNLIT = 1e-4


class GLContextError(RuntimeError):
    """No OpenGL context could be made for pyrender (headless: EGL)."""


@dataclasses.dataclass(frozen=True)
class ShadowMapConfig:
    """Options of :func:`shadowmap`.

    Attributes:
        resolution: shadow-map width and height in texels (a power of two, 64 to 16384).
        bias_scale: factor on pyrender's depth bias (1: pyrender's own; small values show acne,
            large ones light leaking and detached shadows).
    """

    resolution: int = 2048
    bias_scale: float = 1.0

    def __post_init__(self):
        r = self.resolution
        if isinstance(r, bool) or int(r) != r or r < 64 or r > 16384 or (int(r) & (int(r) - 1)):
            raise ValueError(f"resolution must be a power of two in [64, 16384], got {r!r}")
        if not (math.isfinite(float(self.bias_scale)) and self.bias_scale >= 0.0):
            raise ValueError(f"bias_scale must be a finite number >= 0, got {self.bias_scale!r}")


def _import():
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    if not hasattr(np, "infty"):
        np.infty = np.inf  # pyrender 0.1.45 still uses it (mmatl/pyrender#288)
    try:
        import pyrender
    except ImportError as exc:
        raise ImportError(f"method 'shadowmap' needs pyrender: pip install 'warpshadow[baseline]' ({exc})") from exc
    return pyrender


_RENDERERS: dict[tuple[int, int], object] = {}


def _renderer(width: int, height: int):
    pyrender = _import()
    key = (width, height)
    if key not in _RENDERERS:
        try:
            _RENDERERS[key] = pyrender.OffscreenRenderer(width, height)
        except Exception as exc:  # PyOpenGL raises many kinds here
            raise GLContextError(f"pyrender could not create an EGL context ({type(exc).__name__}: {exc}); it needs the "
                               f"system packages {EGL_PACKAGES}") from exc
    return _RENDERERS[key]


def available() -> tuple[bool, str]:
    """Whether shadow maps can be rendered here, and why not."""
    try:
        _import()
    except ImportError as exc:
        return False, str(exc)
    try:
        _renderer(8, 8)
    except GLContextError as exc:
        return False, str(exc)
    return True, ""


_SHADERS: dict[float, pathlib.Path] = {}
_PROGRAMS: dict[tuple[int, int, float], object] = {}


def _shader_dir(bias_scale: float) -> pathlib.Path | None:
    """A copy of pyrender's shaders with the bias scaled, made once per factor (None: pyrender's own)."""
    if bias_scale == 1.0:
        return None
    if bias_scale not in _SHADERS:
        pyrender = _import()
        src = pathlib.Path(pyrender.__file__).parent / "shaders"
        dst = pathlib.Path(tempfile.mkdtemp(prefix="warpshadow-shaders-"))
        shutil.copytree(src, dst, dirs_exist_ok=True)
        frag = dst / "mesh.frag"
        text = frag.read_text()
        old = "float bias = max(0.001 * (1.0 - nl), 0.0001) / proj_coords.w;"
        if old not in text:
            raise RuntimeError("this pyrender's mesh.frag has no bias line to scale; bias_scale needs pyrender 0.1.45")
        frag.write_text(text.replace(old, f"float bias = {float(bias_scale):.9g} * max(0.001 * (1.0 - nl), 0.0001) "
                                          "/ proj_coords.w;"))
        _SHADERS[bias_scale] = dst
    return _SHADERS[bias_scale]


def _look_along(direction, position) -> np.ndarray:
    """A 4x4 pose whose -Z axis points along ``direction``, at ``position``."""
    z = -np.asarray(direction, dtype=np.float64)
    z /= np.linalg.norm(z)
    helper = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, np.cross(z, x), z, position
    return pose


def shadowmap(
    scene: Scene,
    receivers: Receivers,
    light: Light,
    *,
    config: ShadowMapConfig | None = None,
    progress=None,
) -> ShadowResult:
    """Visibility of a directional or spot light at camera receivers, from pyrender's shadow map.

    Args:
        scene: the triangles, all opaque.
        receivers: from :func:`warpshadow.receivers_from_camera` (the camera is rendered from).
        light: :class:`DirectionalLight` or :class:`SpotLight` (cone half-angle below 90 degrees).
        config: :class:`ShadowMapConfig`.
        progress: optional ``callback(done, total)`` over the two renders.

    Returns:
        :class:`ShadowResult` (``method="shadowmap"``), visibility in [0, 1] per receiver.
    """
    if not isinstance(receivers, Receivers):
        raise TypeError(f"receivers must be warpshadow.Receivers, got {type(receivers).__name__}")
    if receivers.camera is None or receivers.pixel is None:
        raise ValueError("method 'shadowmap' renders from a camera: give receivers from receivers_from_camera")
    if isinstance(light, PointLight) and not isinstance(light, SpotLight):
        raise ValueError("pyrender has no shadow maps for point lights (its SHADOWS_POINT is not implemented); "
                         "use a SpotLight or DirectionalLight, or method='afsm'")
    if not isinstance(light, (DirectionalLight, SpotLight)):
        raise ValueError(f"method 'shadowmap' takes directional and spot lights, not {type(light).__name__}")
    if isinstance(light, SpotLight) and light.cone_angle_deg >= 90.0:
        raise ValueError(f"pyrender's spot lights take cones under 90 degrees, got {light.cone_angle_deg}")
    if scene.opacity is not None and np.any(scene.opacity < 1.0):
        raise ValueError("method 'shadowmap' treats every triangle as an opaque caster; this scene has "
                         "semi-transparent or non-casting triangles (use method='raycast')")
    config = config or ShadowMapConfig()
    if not isinstance(config, ShadowMapConfig):
        raise TypeError(f"config must be a ShadowMapConfig, got {type(config).__name__}")
    height, width = receivers.shape
    camera = receivers.camera
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    pyrender = _import()
    import pyrender.light as pr_light
    import pyrender.renderer as pr_renderer
    import trimesh

    renderer = _renderer(width, height)
    key = (width, height, float(config.bias_scale))
    if key not in _PROGRAMS:  # compiled shaders, kept per renderer and bias
        _PROGRAMS[key] = pyrender.shader_program.ShaderProgramCache(shader_dir=_shader_dir(config.bias_scale))
    renderer._renderer._program_cache = _PROGRAMS[key]
    pr_light.SHADOW_TEX_SZ = pr_renderer.SHADOW_TEX_SZ = int(config.resolution)  # both import it by value

    tris = scene.points[scene.indices].astype(np.float64)
    mesh = trimesh.Trimesh(vertices=tris.reshape(-1, 3), faces=np.arange(3 * len(tris)).reshape(-1, 3),
                           process=False)
    material = pyrender.MetallicRoughnessMaterial(baseColorFactor=(1.0, 1.0, 1.0, 1.0), metallicFactor=0.0,
                                                  roughnessFactor=1.0, doubleSided=True)
    pr_scene = pyrender.Scene(ambient_light=np.zeros(3), bg_color=np.zeros(4))
    pr_scene.add(pyrender.Mesh.from_trimesh(mesh, material=material, smooth=False))
    r, u, f = camera.basis()
    cam_pose = np.eye(4)
    cam_pose[:3, 0], cam_pose[:3, 1], cam_pose[:3, 2], cam_pose[:3, 3] = r, u, -f, camera.position
    lo, hi = scene.bounds
    far = 10.0 * float(np.linalg.norm(np.subtract(hi, lo))) + float(np.linalg.norm(np.subtract(camera.position, lo)))
    pr_scene.add(pyrender.PerspectiveCamera(yfov=math.radians(camera.fov_y_deg), aspectRatio=width / height,
                                            znear=max(camera.near, 1e-4 * scene.scale), zfar=far), pose=cam_pose)
    if isinstance(light, DirectionalLight):
        pr_light_obj = pyrender.DirectionalLight(color=np.ones(3), intensity=_INTENSITY)
        flag = pyrender.RenderFlags.SHADOWS_DIRECTIONAL
        pose = _look_along(light.direction, np.zeros(3))
    else:
        outer = math.radians(light.cone_angle_deg)
        pr_light_obj = pyrender.SpotLight(color=np.ones(3), intensity=_INTENSITY * scene.scale ** 2,
                                          innerConeAngle=0.999 * outer, outerConeAngle=outer)
        flag = pyrender.RenderFlags.SHADOWS_SPOT
        pose = _look_along(light.direction, light.position)
    pr_light_obj._generate_shadow_texture(size=int(config.resolution))
    pr_scene.add(pr_light_obj, pose=pose)
    timings["build"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    images = []
    for k, flags in enumerate((pyrender.RenderFlags.NONE, flag)):
        color, _ = renderer.render(pr_scene, flags=flags)
        images.append(color.astype(np.float64).sum(axis=2).reshape(-1))
        if progress:
            progress(k + 1, 2)
    timings["render"] = time.perf_counter() - t0
    lit, shadowed = images[0][receivers.pixel], images[1][receivers.pixel]
    unlit = lit <= _UNLIT * 765.0
    vis = np.where(unlit, 0.0, np.clip(shadowed / np.where(unlit, 1.0, lit), 0.0, 1.0)).astype(np.float32)
    counters = {"shadowmap/unlit receivers": int(np.count_nonzero(unlit)),
                "shadowmap/resolution": int(config.resolution)}
    return ShadowResult("shadowmap", vis, None, 1, timings, counters, config)
