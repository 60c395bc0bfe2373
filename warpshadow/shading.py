"""Direct lighting from a shadow result, differentiable on ``wp.Tape``.

Irradiance at receiver ``p`` with unit normal ``n`` (thesis Eq. 2.6 without the BRDF, which is
applied after: radiance = albedo / pi * irradiance for a Lambertian receiver):

- area light (rect, disk, sphere), ``M`` samples ``l_j``:
  ``E = intensity * color * area / M * sum_j V_j max(0, n . w_j) max(0, n_l . -w_j) / |l_j - p|^2``
  with ``w_j`` the unit direction from ``p`` to ``l_j`` and ``n_l`` the light's normal there (rect
  and disk lights emit on the side their normal points to; a sphere light's normal points out);
- point light: ``E = intensity * color * V max(0, n . w) / |l - p|^2`` (a spot light: zero outside
  its cone, which limits emission, not visibility);
- directional light: ``E = intensity * color * V max(0, n . w)``, ``w`` towards the light.

``V_j`` are the result's per-sample visibilities (1 - the blocked bit; a hard result's
visibility, which is a transmittance for semi-transparent casters). They are inputs, held fixed:
by default the gradients are those of the geometry and emission terms only. Gradients flow to
the light's ``intensity``, ``color`` and ``position`` (its centre, or for a directional light the
direction towards it; the samples move with it rigidly) and to each receiver's ``albedo``.

With ``geometry_grad=True`` (rect and disk lights, opaque casters) the tape also carries the
visibility's own derivative, the boundary term of :mod:`warpshadow.grad` with the integrand above:
``points.grad`` gets ``dL/d(scene.points)`` and ``position.grad`` adds the shadows' motion as the
light moves. It is the derivative of the converged irradiance ``intensity * color * ∫ V G dA``
that the ``M`` samples estimate, recorded with ``wp.Tape.record_func``.

Receivers with a zero normal (``Receivers.from_points`` without normals) receive nothing.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import warp as wp

from .lights import DirectionalLight, DiskLight, Light, PointLight, RectLight, SphereLight, SpotLight
from .receivers import Receivers
from .results import ShadowResult, unpack_bits
from .scene import Scene

__all__ = ["DirectLighting", "direct_irradiance"]

KIND_PLANAR, KIND_SPHERE, KIND_POINT, KIND_SPOT, KIND_DIRECTIONAL = 0, 1, 2, 3, 4


@wp.kernel
def _terms_kernel(
    points: wp.array[wp.vec3],
    normals: wp.array[wp.vec3],
    vis: wp.array2d[wp.float32],
    offsets: wp.array[wp.vec3],
    kind: int,
    light_normal: wp.vec3,
    spot_dir: wp.vec3,
    cos_cone: float,
    position: wp.array[wp.vec3],
    acc: wp.array[wp.float32],
):
    # one thread per (receiver, sample), summed with an atomic add: a loop-carried sum in a dynamic
    # loop would not differentiate in Warp (and a CPU launch runs serially, so the adds never race)
    i, j = wp.tid()
    p = points[i]
    n = normals[i]
    term = float(0.0)
    if kind == KIND_DIRECTIONAL:
        w = wp.normalize(position[0])  # the direction towards the light
        term = wp.max(wp.dot(n, w), 0.0)
    else:
        d = position[0] + offsets[j] - p
        r2 = wp.dot(d, d)
        w = d / wp.sqrt(r2)
        cp = wp.max(wp.dot(n, w), 0.0)
        if kind == KIND_PLANAR:
            term = cp * wp.max(wp.dot(light_normal, -w), 0.0) / r2
        elif kind == KIND_SPHERE:
            term = cp * wp.max(wp.dot(wp.normalize(offsets[j]), -w), 0.0) / r2
        else:
            term = cp / r2
            if kind == KIND_SPOT and wp.dot(spot_dir, -w) < cos_cone:
                term = 0.0
    wp.atomic_add(acc, i, vis[i, j] * term)


@wp.kernel
def _shade_kernel(
    acc: wp.array[wp.float32],
    scale: float,
    intensity: wp.array[wp.float32],
    color: wp.array[wp.vec3],
    albedo: wp.array[wp.vec3],
    irradiance: wp.array[wp.vec3],
    radiance: wp.array[wp.vec3],
):
    i = wp.tid()
    ir = intensity[0] * color[0] * (acc[i] * scale)
    irradiance[i] = ir
    radiance[i] = wp.cw_mul(albedo[i], ir) * (1.0 / wp.pi)


def _per_sample_visibility(result: ShadowResult, n: int) -> np.ndarray:
    if result.blocked_bits is None:
        return np.asarray(result.visibility, np.float32).reshape(n, 1)
    vis = 1.0 - unpack_bits(result.blocked_bits, result.num_samples).astype(np.float32)
    if not np.allclose(vis.mean(axis=1), result.visibility, atol=1e-6):
        raise ValueError("this result's per-sample transmittance is not known (semi-transparent casters): "
                         "shade it from a hard result, or with opaque casters")
    return vis


class DirectLighting:
    """Irradiance and Lambertian radiance of ``light`` at ``receivers`` given ``result``, as
    ``wp.array`` s that a ``wp.Tape`` records.

    Attributes:
        intensity: ``(1,)`` float32; ``color``: ``(1,)`` vec3; ``position``: ``(1,)`` vec3 (the
            centre, or the direction towards a directional light); ``albedo``: ``(N,)`` vec3. With
            ``requires_grad``, their ``.grad`` fill on ``tape.backward``.
        irradiance, radiance: ``(N,)`` vec3 outputs of :meth:`evaluate`.

    Example::

        shade = DirectLighting(rec, light, res, seed=0, albedo=0.8, requires_grad=True)
        tape = wp.Tape()
        with tape:
            shade.evaluate()
        tape.backward(grads={shade.radiance: wp.ones(len(rec), dtype=wp.vec3)})
        shade.position.grad  # d(sum of radiance)/d(light centre), visibility held fixed

    With ``scene=scene, geometry_grad=True`` (``result`` must be of that scene, light and seed),
    ``shade.points`` ``(V,)`` vec3 holds ``scene.points`` and after ``tape.backward`` its ``.grad``
    is ``d(sum of radiance)/d(points)`` through the shadows; ``edge_samples`` and ``threads`` are
    those of :func:`warpshadow.visibility_vjp`.
    """

    def __init__(self, receivers: Receivers, light: Light, result: ShadowResult, *, seed: int = 0, albedo=1.0,
                 requires_grad: bool = False, device: str = "cpu", scene: Scene | None = None,
                 geometry_grad: bool = False, edge_samples: int = 16, threads: int | None = None):
        n = len(receivers)
        if geometry_grad:
            if not isinstance(scene, Scene):
                raise ValueError("geometry_grad=True needs the result's scene: DirectLighting(..., scene=scene)")
            if not isinstance(light, (RectLight, DiskLight)):
                raise ValueError(f"geometry_grad takes a rect or disk light, got {type(light).__name__}")
            if not requires_grad:
                raise ValueError("geometry_grad=True needs requires_grad=True")
        if len(result.visibility) != n:
            raise ValueError(f"result has {len(result.visibility)} receivers, receivers {n}")
        m = result.num_samples
        vis = _per_sample_visibility(result, n)
        cos_cone, spot_dir, light_normal, scale = -2.0, (0.0, 0.0, 1.0), (0.0, 0.0, 1.0), 1.0
        if isinstance(light, DirectionalLight):
            kind, pos, offsets = KIND_DIRECTIONAL, -np.asarray(light.direction, np.float64), np.zeros((1, 3))
        elif isinstance(light, PointLight):
            kind, pos, offsets = KIND_POINT, np.asarray(light.position, np.float64), np.zeros((1, 3))
            if isinstance(light, SpotLight):
                kind, spot_dir = KIND_SPOT, light.direction
                cos_cone = math.cos(math.radians(light.cone_angle_deg))
        elif isinstance(light, (RectLight, DiskLight, SphereLight)):
            pos = np.asarray(light.center, np.float64)
            pts = light.samples(m, seed)[:, :3].astype(np.float64)
            offsets = pts - pos
            scale = light.area / m
            kind = KIND_SPHERE if isinstance(light, SphereLight) else KIND_PLANAR
            if kind == KIND_PLANAR:
                light_normal = light.normal
        else:
            raise ValueError(f"no shading for {type(light).__name__}")
        if vis.shape[1] != len(offsets):
            raise ValueError(f"result has {vis.shape[1]} samples per receiver, the light gives {len(offsets)}")
        alb = np.broadcast_to(np.asarray(albedo, np.float32), (n, 3)) if np.ndim(albedo) <= 1 \
            else np.asarray(albedo, np.float32)
        if alb.shape != (n, 3):
            raise ValueError(f"albedo must be a scalar, an RGB triple or (N, 3), got {np.shape(albedo)}")
        kw = dict(device=device, requires_grad=requires_grad)
        self._device = device
        self._static = [wp.array(receivers.positions, dtype=wp.vec3, device=device),
                        wp.array(receivers.normals, dtype=wp.vec3, device=device),
                        wp.array(vis, dtype=wp.float32, device=device),
                        wp.array(offsets.astype(np.float32), dtype=wp.vec3, device=device), kind,
                        wp.vec3(*light_normal), wp.vec3(*spot_dir), float(cos_cone)]
        self._scale = float(scale)
        self._m = len(offsets)
        self.position = wp.array(pos.astype(np.float32)[None, :], dtype=wp.vec3, **kw)
        self.intensity = wp.array(np.array([light.intensity], np.float32), dtype=wp.float32, **kw)
        self.color = wp.array(np.asarray(light.color, np.float32)[None, :], dtype=wp.vec3, **kw)
        self.albedo = wp.array(np.ascontiguousarray(alb), dtype=wp.vec3, **kw)
        self._acc = wp.zeros(n, dtype=wp.float32, **kw)
        self.irradiance = wp.zeros(n, dtype=wp.vec3, **kw)
        self.radiance = wp.zeros(n, dtype=wp.vec3, **kw)
        self._n = n
        self._geometry = None
        self.points = None
        if geometry_grad:
            self.points = wp.array(scene.points, dtype=wp.vec3, **kw)
            self._geometry = dict(scene=scene, receivers=receivers, light=light, edge_samples=edge_samples,
                                  seed=seed, threads=threads)

    def evaluate(self, *, tape: wp.Tape | None = None) -> wp.array:
        """Fill ``irradiance`` and ``radiance`` (recorded by an active tape); returns ``radiance``.

        With ``geometry_grad``, the visibility's backward goes on ``tape`` (default: the active one)."""
        if self._n:
            self._acc.zero_()
            wp.launch(_terms_kernel, dim=(self._n, self._m), inputs=[*self._static, self.position],
                      outputs=[self._acc], device=self._device)
            if self._geometry is not None:
                self._record_geometry(tape)
            wp.launch(_shade_kernel, dim=self._n,
                      inputs=[self._acc, self._scale, self.intensity, self.color, self.albedo],
                      outputs=[self.irradiance, self.radiance], device=self._device)
        return self.radiance

    def _record_geometry(self, tape: wp.Tape | None) -> None:
        # recorded between the two kernels: on the way back _shade_kernel's adjoint has filled
        # acc.grad (dL/d(sum of sample terms) per receiver) before this runs
        if tape is None:
            tape = getattr(getattr(wp._src.context, "runtime", None), "tape", None)
        if tape is None:
            raise ValueError("geometry_grad records on a wp.Tape: evaluate inside `with tape:` or pass tape=")
        geo = self._geometry
        light = dataclasses.replace(geo["light"], center=tuple(float(x) for x in self.position.numpy()[0]))

        def backward():
            from .grad import boundary_term

            # acc ~ (M / A) * integral of V G over the light, so each receiver weighs M / A
            weights = self._acc.grad.numpy().astype(np.float64) * (self._m / light.area)
            g_pts, g_rec, _, _ = boundary_term(geo["scene"], geo["receivers"], light, weights, shaded=True,
                                               edge_samples=geo["edge_samples"], seed=geo["seed"],
                                               threads=geo["threads"], device=self._device)
            self.points.grad.assign(self.points.grad.numpy() + g_pts.astype(np.float32))
            # the light moved by d sees the shadows of everything else moved by -d
            shift = -(g_pts.sum(axis=0) + g_rec.sum(axis=0))
            self.position.grad.assign(self.position.grad.numpy() + shift.astype(np.float32)[None, :])

        tape.record_func(backward, arrays=[self.points, self.position, self._acc])


def direct_irradiance(receivers: Receivers, light: Light, result: ShadowResult, *, seed: int = 0) -> np.ndarray:
    """``(N, 3)`` float32 irradiance (see the module docstring); ``seed`` must be the one the
    result's samples were drawn with."""
    shade = DirectLighting(receivers, light, result, seed=seed)
    shade.evaluate()
    return shade.irradiance.numpy()
