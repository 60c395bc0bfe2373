"""A shadow pipeline for simulation loops: structures and kernels kept between frames.

``ShadowPipeline(scene, light, receivers="vertices")`` holds the topology, the light and, for ray
casting, the casters' device table and BVH. Each frame, ``update(points=..., light=...)`` takes
new vertex positions (numpy or ``wp.array``, same count, same triangles) and/or a new light pose;
``run()`` returns visibility and irradiance as ``wp.array`` s on the pipeline's device.

What is kept: the index buffer, prims, opacity; the kernels (compiled once per process); for
``raycast`` (and for methods that call it) the caster table's device arrays, updated in place,
and the BVH (``bvh.SegmentBvh``), refitted instead of rebuilt. What is rebuilt each frame: the
receivers (vertex or camera receivers move with the geometry) and any structure that depends on
them or on the light (HPC's trees, SPSV's volumes). SSV keeps its edge table and BSP itself,
keyed on content (``warpshadow.ssv.cache``): a frame in which neither the casters, the light's
pose nor the receivers moved builds nothing (``counters["ssv/structure builds"]``), one in which
any of them moved builds both again. The result is the chosen method's, bit for bit the same as
a fresh ``ws.shadows`` on the moved scene.

``method="auto"`` picks once per topology and light class: the pick (its method, whether the
penumbra test runs) is kept under a key of the index buffer, the receiver count, the light's type
and the samples, seed, threads and config (not vertex positions or the light's pose, which move
every frame), and later frames run it with no pilot (``result.choice["pilot runs"] == 0``,
``choice["kept pick"]``). It pilots again when that key changes, or when a frame's measured time
(on ``AutoConfig.timer`` where one is given) is more than ``drift`` times the first frame run
with the kept pick, or less than its ``1/drift``: the scene has changed enough that another
method may now win.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import warp as wp

from .camera import Camera
from .lights import Light
from .receivers import Receivers, receivers_from_camera, receivers_from_vertices
from .results import ShadowResult
from .scene import Scene

__all__ = ["Frame", "ShadowPipeline"]


@dataclasses.dataclass
class Frame:
    """One frame's output.

    Attributes:
        visibility: ``(N,)`` float32 ``wp.array``.
        irradiance: ``(N,)`` vec3 ``wp.array`` (thesis Eq. 2.6).
        receivers: the frame's receivers.
        result: the method's :class:`ShadowResult`.
        seconds: wall time of the frame, by stage.
    """

    visibility: wp.array
    irradiance: wp.array
    receivers: Receivers
    result: ShadowResult
    seconds: dict


class ShadowPipeline:
    """Shadows frame after frame of a scene whose vertices and light move (topology fixed).

    Args:
        scene: the first frame's scene.
        light: the light (any kind).
        receivers: ``"vertices"`` (every vertex, with its normal), ``(camera, width, height)``
            for camera receivers, or fixed :class:`Receivers`.
        method, samples, seed, config, threads: as :func:`warpshadow.shadows`.
        device: where the outputs live (the methods run on the CPU).
    """

    def __init__(self, scene: Scene, light: Light, *, receivers="vertices", method: str = "auto", samples: int = 64,
                 seed: int = 0, config=None, threads: int | None = None, device: str = "cpu",
                 drift: float = 2.0):
        if not isinstance(scene, Scene):
            raise TypeError(f"scene must be warpshadow.Scene, got {type(scene).__name__}")
        if not isinstance(light, Light):
            raise TypeError(f"light must be a warpshadow light, got {type(light).__name__}")
        if not (isinstance(receivers, Receivers) or receivers == "vertices"
                or (isinstance(receivers, tuple) and len(receivers) == 3 and isinstance(receivers[0], Camera))):
            raise ValueError("receivers must be 'vertices', (camera, width, height) or Receivers")
        self.scene, self.light = scene, light
        self._receivers = receivers
        self.method, self.samples, self.seed, self.config, self.threads = method, samples, seed, config, threads
        self.device = device
        if not float(drift) > 1.0:
            raise ValueError(f"drift must be > 1, got {drift!r}")
        self.drift = float(drift)
        self._casters = None  # raycast's device table and BVH, kept across frames
        self.frames = 0
        self.pilots = 0  # frames in which auto piloted (the rest ran a kept pick)
        self._pick = None  # auto: (key, decision, reference seconds or None)
        self._topology = None

    def update(self, *, points=None, light: Light | None = None, light_position=None) -> None:
        """New vertex positions ``(V, 3)`` (numpy or ``wp.array``), a new light, and/or a new
        position ``(3,)`` (numpy or ``wp.array``) of the light (a point or spot light's position, an
        area light's centre, a directional light's direction)."""
        if light_position is not None:
            pos = light_position.numpy() if isinstance(light_position, wp.array) else np.asarray(light_position)
            pos = tuple(float(x) for x in np.asarray(pos, np.float64).reshape(-1)[:3])
            base = light if light is not None else self.light
            field = next((f for f in ("position", "center", "direction") if hasattr(base, f)), None)
            light = dataclasses.replace(base, **{field: pos})
        if light is not None:
            if not isinstance(light, Light):
                raise TypeError(f"light must be a warpshadow light, got {type(light).__name__}")
            self.light = light
        if points is None:
            return
        pts = points.numpy() if isinstance(points, wp.array) else np.asarray(points)
        pts = np.asarray(pts, np.float64).reshape(-1, 3)
        if pts.shape != self.scene.points.shape:
            raise ValueError(f"points must have shape {self.scene.points.shape} (the topology is fixed), "
                             f"got {pts.shape}")
        s = self.scene
        new = Scene.from_arrays(pts, s.indices, opacity=s.opacity, prim_paths=s.prim_paths, tri_prim=s.tri_prim,
                                tri_face=s.tri_face, lights=s.lights, cameras=s.cameras,
                                meters_per_unit=s.meters_per_unit, up_axis=s.up_axis, source=s.source)
        self._carry_casters(new)
        self.scene = new

    def _carry_casters(self, new: Scene) -> None:
        """Give the new scene the old device table and BVH, updated in place and refitted."""
        old = self.scene._device_cache.get(("raycast casters", "cpu", True))
        if old is None or old.bvh is None or old.count != len(new.caster_ids()):
            return
        old.refit(new)
        new._device_cache[("raycast casters", "cpu", True)] = old

    def _frame_receivers(self) -> Receivers:
        r = self._receivers
        if isinstance(r, Receivers):
            return r
        if r == "vertices":
            return receivers_from_vertices(self.scene)
        cam, w, h = r
        return receivers_from_camera(self.scene, cam, w, h)

    def _pick_key(self, rec: Receivers) -> tuple:
        """What a kept pick depends on: topology, receiver count, light class, the call's options."""
        if self._topology is None:  # the index buffer never changes (update() checks the shape)
            import hashlib

            self._topology = hashlib.blake2b(np.ascontiguousarray(self.scene.indices).tobytes(),
                                             digest_size=16).hexdigest()
        cfg = self.config.key() if hasattr(self.config, "key") else self.config  # a wrong type: shadows() says so
        light = self.light
        return (self._topology, len(rec), type(light).__name__, light.is_area, self.samples, self.seed,
                self.threads, cfg)

    def _auto(self, rec: Receivers) -> ShadowResult:
        """``method="auto"`` with the pick kept across frames (see the module docstring)."""
        from .select import _auto, shadows

        if not self.light.shadow:  # nothing casts its shadows: no pilot either way
            return shadows(self.scene, rec, self.light, method="auto", samples=self.samples, seed=self.seed,
                           config=self.config, threads=self.threads)
        key = self._pick_key(rec)
        if self._pick is not None and self._pick[0] == key:
            _, decision, ref = self._pick
            res = _auto(self.scene, rec, self.light, samples=self.samples, seed=self.seed, config=self.config,
                        threads=self.threads, progress=None, decided=decision)
            took = res.choice["measured seconds"]
            if ref is None:  # the first frame on the kept pick: what later ones are compared with
                self._pick = (key, decision, took)
            elif not ref / self.drift <= took <= ref * self.drift:
                self._pick = None  # drifted: pilot again next frame
                res.choice["notes"]["pipeline"] = (f"{took:.3g} s against {ref:.3g} s for the kept pick: "
                                                   "piloting again next frame")
            return res
        res = shadows(self.scene, rec, self.light, method="auto", samples=self.samples, seed=self.seed,
                      config=self.config, threads=self.threads)
        ch = res.choice
        self.pilots += ch["pilot runs"] > 0
        decision = {"method": ch["method"], "penumbra": ch["penumbra test"], "reason": ch["reason"],
                    "predictions": dict(ch["predictions"]), "notes": dict(ch["notes"]), "reuse": None,
                    "partials": []}
        self._pick = (key, decision, None)
        return res

    def run(self) -> Frame:
        """Shadows and irradiance of the current frame."""
        from .select import shadows
        from .shading import DirectLighting

        t0 = time.perf_counter()
        rec = self._frame_receivers()
        t1 = time.perf_counter()
        if self.method == "auto":
            res = self._auto(rec)
        else:
            res = shadows(self.scene, rec, self.light, method=self.method, samples=self.samples, seed=self.seed,
                          config=self.config, threads=self.threads)
        t2 = time.perf_counter()
        shade = DirectLighting(rec, self.light, res, seed=self.seed, device=self.device)
        shade.evaluate()
        vis = wp.array(res.visibility, dtype=wp.float32, device=self.device)
        t3 = time.perf_counter()
        self.frames += 1
        return Frame(vis, shade.irradiance, rec, res,
                     {"receivers": t1 - t0, "shadows": t2 - t1, "shading": t3 - t2})
