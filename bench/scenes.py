"""The benchmark scenes: the ``usd_scenes/`` stages, each with a hard and a soft light, and scaled variants.

Each entry gives the stage, its camera, a hard light every hard method takes (shadow maps need a
directional or a spot light: a point light is given as a spot light with a wide cone, which
shadows the same everywhere) and a soft light (the stage's own area light, or a small disk at the
tree's lamp). Scaled variants copy a scene's triangles ``k`` times, copy ``j`` moved by
``j * COPY_OFFSET_REL * scale`` (the copies stay where the scene is, the shadows nearly so).
"""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np

import warpshadow as ws

ROOT = pathlib.Path(__file__).resolve().parents[1]
COPY_OFFSET_REL = 1e-4
_COPY_DIR = np.array([0.31, 0.17, 0.23])


@dataclasses.dataclass
class BenchScene:
    name: str
    scene: ws.Scene
    camera: ws.Camera
    hard: ws.Light
    soft: ws.Light
    copies: int = 1


def _spot_at(position, scene) -> ws.SpotLight:
    """A spot light at ``position`` aiming at the scene's centre, its cone wide enough for the receivers."""
    lo, hi = scene.bounds
    target = (np.asarray(lo) + np.asarray(hi)) / 2
    d = target - np.asarray(position, dtype=np.float64)
    return ws.SpotLight(position=tuple(position), direction=tuple(d / np.linalg.norm(d)), cone_angle_deg=60.0)


def copies(scene: ws.Scene, k: int) -> ws.Scene:
    """The scene's triangles ``k`` times (see the module docstring)."""
    if k == 1:
        return scene
    step = COPY_OFFSET_REL * scene.scale * _COPY_DIR / np.linalg.norm(_COPY_DIR)
    pts = np.concatenate([scene.points.astype(np.float64) + j * step for j in range(k)])
    idx = np.concatenate([scene.indices + j * len(scene.points) for j in range(k)])
    opacity = None if scene.opacity is None else np.tile(scene.opacity, k)
    return ws.Scene.from_arrays(pts, idx, opacity=opacity, lights=scene.lights, cameras=scene.cameras,
                                meters_per_unit=scene.meters_per_unit, up_axis=scene.up_axis)


def load(name: str, k: int = 1) -> BenchScene:
    scene = ws.load_usd(ROOT / "usd_scenes" / f"{name}.usda")
    camera = scene.cameras["/World/Camera"]
    if name == "cornell":
        soft = scene.lights["/World/CeilingLight"]
        hard = _spot_at(np.asarray(soft.center) - np.array([0.0, 0.05, 0.0]), scene)
    elif name == "city":
        soft = scene.lights["/World/SkyDisk"]
        hard = _spot_at(soft.center, scene)
    elif name == "tree":
        hard = scene.lights["/World/Sun"]
        lamp = scene.lights["/World/Lamp"]
        soft = ws.DiskLight(center=lamp.position, normal=(0.0, -1.0, 0.0), radius=0.02 * scene.scale)
    else:
        raise ValueError(f"no benchmark scene {name!r}")
    return BenchScene(name if k == 1 else f"{name} x{k}", copies(scene, k), camera, hard, soft, k)


def from_stage(path) -> BenchScene:
    """Any stage with a camera: its first directional or point light as the hard light (a point
    light as a spot, as above), its first area light, or else a small disk at the hard light, soft."""
    scene = ws.load_usd(path)
    if not scene.cameras:
        raise ValueError(f"{path}: the stage has no camera to take receivers from")
    camera = next(iter(scene.cameras.values()))
    lights = list(scene.lights.values())
    hard = next((light for light in lights if isinstance(light, (ws.DirectionalLight, ws.PointLight))), None)
    soft = next((light for light in lights if light.is_area and light.is_planar), None)
    if hard is None and soft is None:
        raise ValueError(f"{path}: the stage has no light")
    if hard is None:
        hard = _spot_at(soft.center, scene)
    elif isinstance(hard, ws.PointLight) and not isinstance(hard, ws.SpotLight):
        hard = _spot_at(hard.position, scene)
    if soft is None:
        at = hard.position if isinstance(hard, ws.PointLight) else np.mean(scene.bounds, axis=0) + scene.scale * \
            -np.asarray(hard.direction)
        soft = ws.DiskLight(center=tuple(at), normal=(0.0, -1.0, 0.0), radius=0.02 * scene.scale)
    return BenchScene(pathlib.Path(path).stem, scene, camera, hard, soft)


NAMES = ("cornell", "tree", "city")
