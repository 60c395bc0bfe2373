"""Shadow rays to infinity for lights with extent at infinity: a soft sun and a dome (sky visibility).

Exact in the sense of the whole package: every (receiver, direction) pair is a segment from the
receiver to infinity decided by the shared predicate of ``geom.py`` (``seg_tri_blocked_dir``),
through raycast's tracer (:func:`warpshadow.raycast._make_tracers`, its directional variant), so
the brute-force oracle agrees bit for bit. ``raycast`` and ``raycast_oracle`` hand these lights
here; nothing else changes in how they trace.

- A soft sun (:class:`~warpshadow.DirectionalLight` with ``angle_deg > 0``): the same ``M``
  directions in the sun's cone for every receiver (:meth:`DirectionalLight.sample_directions`).
- A dome (:class:`~warpshadow.DomeLight`): ``M`` directions per receiver, cosine-distributed over
  the hemisphere about its normal. The unit square's correlated multi-jittered points
  (:func:`~warpshadow.lights.cmj_unit_square`) go through Shirley and Chiu's concentric disk and
  Malley's projection up to the hemisphere, in a frame built from the normal (Duff et al. 2017,
  "Building an orthonormal basis, revisited"), all in float64 in :func:`sky_direction`; the
  fraction of unblocked directions is then the cosine-weighted visibility of the sky, and
  ``pi / M`` times the radiance summed over them the irradiance (:func:`irradiance`).

Where it is known to fall short: the dome is sampled, not integrated (``M`` directions give the
cosine-weighted fraction to about ``1 / sqrt(M)``, stratified); the direction at a grazing angle
(on the disk's rim) is a measure-zero tie.
"""

from __future__ import annotations

import functools
import math
import time

import numpy as np
import warp as wp

from . import parallel
from .bvh import BvhNodes, empty_nodes
from .raycast import _transmittance  # the same optical-depth rule as raycast's kernels
from .lights import CylinderLight, DirectionalLight, DomeLight, Light, cmj_unit_square
from .receivers import Receivers
from .results import ShadowResult, unpack_bits
from .scene import Scene

wp.set_module_options({"enable_backward": False})

__all__ = ["environment_visibility", "hemisphere_uv", "irradiance", "sky_directions"]

#: Receivers per host chunk when irradiance is summed over (receiver, sample) pairs in NumPy.
IRRADIANCE_CHUNK = 4096


@wp.func
def concentric_disk(u: wp.float64, v: wp.float64) -> wp.vec2d:
    """Shirley and Chiu's area-preserving map of ``[0, 1)^2`` onto the unit disk."""
    a = wp.float64(2.0) * u - wp.float64(1.0)
    b = wp.float64(2.0) * v - wp.float64(1.0)
    if a == wp.float64(0.0) and b == wp.float64(0.0):
        return wp.vec2d(wp.float64(0.0), wp.float64(0.0))
    quarter = wp.float64(math.pi / 4.0)
    r = b
    phi = wp.float64(math.pi / 2.0) - quarter * (a / b)
    if wp.abs(a) > wp.abs(b):
        r = a
        phi = quarter * (b / a)
    return wp.vec2d(r * wp.cos(phi), r * wp.sin(phi))


@wp.func
def sky_direction(n: wp.vec3, uv: wp.vec2d) -> wp.vec3:
    """Direction ``uv`` of a receiver with normal ``n``: cosine-distributed about ``n`` (Malley's
    method over the concentric disk), or uniform over the sphere when ``n`` is zero."""
    nd = wp.vec3d(wp.float64(n[0]), wp.float64(n[1]), wp.float64(n[2]))
    length = wp.length(nd)
    one = wp.float64(1.0)
    if length == wp.float64(0.0):  # no surface: every direction counts alike
        z = one - wp.float64(2.0) * uv[1]
        s = wp.sqrt(wp.max(wp.float64(0.0), one - z * z))
        phi = wp.float64(2.0 * math.pi) * uv[0]
        return wp.vec3(wp.float32(s * wp.cos(phi)), wp.float32(s * wp.sin(phi)), wp.float32(z))
    nd = nd / length
    d = concentric_disk(uv[0], uv[1])
    h = wp.sqrt(wp.max(wp.float64(0.0), one - d[0] * d[0] - d[1] * d[1]))
    sign = wp.float64(1.0)
    if nd[2] < wp.float64(0.0):
        sign = wp.float64(-1.0)
    a = -one / (sign + nd[2])
    b = nd[0] * nd[1] * a
    t = wp.vec3d(one + sign * nd[0] * nd[0] * a, sign * b, -sign * nd[0])
    bt = wp.vec3d(b, sign + nd[1] * nd[1] * a, -nd[1])
    w = d[0] * t + d[1] * bt + h * nd
    return wp.vec3(wp.float32(w[0]), wp.float32(w[1]), wp.float32(w[2]))


@wp.kernel(enable_backward=False)
def sky_directions_kernel(base: int, normals: wp.array[wp.vec3], uv: wp.array[wp.vec2d],
                          out: wp.array2d[wp.vec3]):
    i = base + wp.tid()
    for j in range(uv.shape[0]):
        out[i - base, j] = sky_direction(normals[i], uv[j])


def _make_visibility_kernel(per_receiver: bool, translucent: bool, brute_force: bool):
    """Visibility of ``M`` directions from one receiver per thread: the same directions for all
    (``per_receiver = False``, a soft sun) or :func:`sky_direction` of each receiver's normal (a dome)."""
    from .raycast import _make_tracers

    _, trace = _make_tracers(True, translucent, brute_force)

    @wp.kernel(enable_backward=False, module="unique")
    def trace_directions_kernel(
        base: int, bvh: BvhNodes, verts: wp.array[wp.vec3], normals: wp.array[wp.vec3], depth: wp.array[wp.int64],
        receivers: wp.array[wp.vec3], receiver_normals: wp.array[wp.vec3], dirs: wp.array[wp.vec3],
        uv: wp.array[wp.vec2d], bits: wp.array2d[wp.uint32], visibility: wp.array[wp.float32],
    ):
        i = base + wp.tid()
        p = receivers[i]
        m = uv.shape[0]
        if wp.static(not per_receiver):
            m = dirs.shape[0]
        n_blocked = int(0)
        transmitted = wp.float64(0.0)
        for w in range(bits.shape[1]):
            word = wp.uint32(0)
            for k in range(wp.min(32, m - w * 32)):
                j = w * 32 + k
                d = wp.vec3()
                if wp.static(per_receiver):
                    d = sky_direction(receiver_normals[i], uv[j])
                else:
                    d = dirs[j]
                met, total = trace(p, d, bvh, verts, normals, depth)
                if met:
                    word = word | (wp.uint32(1) << wp.uint32(k))
                    n_blocked += 1
                if wp.static(translucent):
                    transmitted += _transmittance(total)
            bits[i, w] = word
        if wp.static(translucent):
            visibility[i] = wp.float32(transmitted / wp.float64(m))
        else:
            visibility[i] = wp.float32(m - n_blocked) / wp.float32(m)

    return trace_directions_kernel


_KERNELS = {(per, tr, brute): _make_visibility_kernel(per, tr, brute)
            for per in (False, True) for tr in (False, True) for brute in (False, True)}


def hemisphere_uv(m: int, seed: int = 0) -> np.ndarray:
    """``(m, 2)`` float64 points of the unit square a dome's directions come from (the same
    correlated multi-jittered set as every light's, :func:`~warpshadow.lights.cmj_unit_square`)."""
    return cmj_unit_square(m, seed)


def sky_directions(normals, m: int, seed: int = 0) -> np.ndarray:
    """``(N, m, 3)`` float32 directions of a dome from receivers with ``normals`` ``(N, 3)``,
    exactly those the visibility kernel traces (for other ray casters: the Embree baseline)."""
    nrm = np.ascontiguousarray(np.asarray(normals, np.float32).reshape(-1, 3))
    out = wp.zeros((max(len(nrm), 1), m), dtype=wp.vec3, device="cpu")
    if len(nrm):
        wp.launch(sky_directions_kernel, dim=len(nrm),
                  inputs=[0, wp.array(nrm, dtype=wp.vec3), wp.array(hemisphere_uv(m, seed), dtype=wp.vec2d)],
                  outputs=[out], device="cpu")
    return out.numpy()[: len(nrm)]


def environment_visibility(scene: Scene, receivers: Receivers, light: Light, *, samples: int, seed: int,
                           brute_force: bool, threads: int | None, device: str, progress) -> ShadowResult:
    """Visibility of a soft sun or a dome; ``raycast`` and ``raycast_oracle`` call this (their
    arguments and result)."""
    from .raycast import _Casters

    if not (light.is_distant and light.is_area):
        raise ValueError(f"environment_visibility takes a soft DirectionalLight or a DomeLight, not {light!r}")
    per_receiver = isinstance(light, DomeLight)
    timings: dict[str, float] = {}
    translucent = scene.opacity is not None
    kernel = _KERNELS[(per_receiver, translucent, brute_force)]
    t0 = time.perf_counter()
    wp.load_module(kernel.module, device=device)
    timings["compile"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    geo = scene.device_cache(("raycast casters", device, not brute_force),
                             lambda: _Casters(scene, device, with_bvh=not brute_force, threads=threads))
    timings["build"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if per_receiver:
        uv = hemisphere_uv(samples, seed)
        dirs = np.zeros((1, 3), np.float32)
    else:
        dirs = light.sample_directions(samples, seed)
        uv = np.zeros((1, 2))
    n, m = len(receivers), (len(uv) if per_receiver else len(dirs))
    bits = wp.zeros((n, (m + 31) // 32), dtype=wp.uint32, device=device)
    vis = wp.ones(n, dtype=wp.float32, device=device)
    if geo.count and n:
        inputs = [geo.bvh.nodes if geo.bvh is not None else empty_nodes(device), geo.verts, geo.normals, geo.depth,
                  wp.array(receivers.positions, dtype=wp.vec3, device=device),
                  wp.array(receivers.normals, dtype=wp.vec3, device=device),
                  wp.array(dirs, dtype=wp.vec3, device=device), wp.array(uv, dtype=wp.vec2d, device=device)]
        parallel.launch_chunked(kernel, n, inputs=inputs, outputs=[bits, vis], device=device, threads=threads,
                                min_chunk=max(16, 8192 // m), progress=progress)
    elif progress:
        progress(n, n)
    timings["trace"] = time.perf_counter() - t0
    bits_np = bits.numpy()
    blocked = int(np.unpackbits(bits_np.view(np.uint8)).sum())
    counters = {"raycast/shadow rays": n * m, "raycast/blocked rays": blocked, "raycast/casters": geo.count}
    return ShadowResult(method="raycast_oracle" if brute_force else "raycast", visibility=vis.numpy(),
                        blocked_bits=bits_np, num_samples=m, timings=timings, counters=counters)


# --- irradiance ------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=8)
def _texture(path: str) -> np.ndarray:
    """``(H, W, 3)`` float32 radiance of a latitude-longitude EXR (R, G, B; a single channel as grey)."""
    from .io.exr import read_exr

    channels, _ = read_exr(path)
    if all(c in channels for c in "RGB"):
        img = np.stack([channels[c] for c in "RGB"], axis=-1)
    elif len(channels) == 1:
        img = np.repeat(next(iter(channels.values()))[..., None], 3, axis=-1)
    else:
        raise ValueError(f"{path}: a dome texture needs R, G, B channels (or one), got {sorted(channels)}")
    img = np.nan_to_num(img.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    img.setflags(write=False)
    return img


def latlong_lookup(texture: np.ndarray, rotation, dirs: np.ndarray) -> np.ndarray:
    """Radiance ``(..., 3)`` of world directions ``dirs`` ``(..., 3)`` in a latitude-longitude map
    (OpenEXR: column 0 is longitude +pi, row 0 latitude +pi/2; longitude 0 is the dome's +Z,
    +pi/2 its +X), nearest texel; ``rotation`` the dome's local-to-world rows."""
    r = np.asarray(rotation, np.float64)
    local = dirs.astype(np.float64) @ r.T
    local /= np.maximum(np.linalg.norm(local, axis=-1, keepdims=True), 1e-300)
    lat = np.arcsin(np.clip(local[..., 1], -1.0, 1.0))
    lon = np.arctan2(local[..., 0], local[..., 2])
    h, w = texture.shape[:2]
    col = np.clip(((math.pi - lon) / (2.0 * math.pi) * w).astype(np.int64), 0, w - 1)
    row = np.clip(((0.5 * math.pi - lat) / math.pi * h).astype(np.int64), 0, h - 1)
    return texture[row, col]


def irradiance(receivers: Receivers, light: Light, result: ShadowResult, *, seed: int = 0) -> np.ndarray:
    """``(N, 3)`` float32 irradiance of a dome, a soft sun or a cylinder light from ``result``'s bits.

    - dome: ``pi / M * sum_j L(w_j) V_j`` over the cosine-distributed directions ``w_j`` (so
      ``pi * intensity * color * visibility`` for a uniform dome), ``L`` the texture's radiance
      times ``intensity * color``; receivers without a normal get 0;
    - soft sun: ``intensity * color / M * sum_j V_j max(0, n . w_j)``;
    - cylinder: ``intensity * color * area / M * sum_j V_j max(0, n . w_j) max(0, n_j . -w_j) / r_j^2``
      (``n_j`` the side's outward normal at sample ``j``), as for every area light.
    Other lights: :func:`warpshadow.shading.direct_irradiance`.
    """
    if not isinstance(light, (DomeLight, CylinderLight, DirectionalLight)):
        from .shading import direct_irradiance

        return direct_irradiance(receivers, light, result, seed=seed)
    if isinstance(light, DirectionalLight) and not light.is_area:
        from .shading import direct_irradiance

        return direct_irradiance(receivers, light, result, seed=seed)
    n, m = len(receivers), result.num_samples
    if len(result.visibility) != n:
        raise ValueError(f"result has {len(result.visibility)} receivers, receivers {n}")
    emit = float(light.intensity) * np.asarray(light.color, np.float64)
    out = np.zeros((n, 3), np.float64)
    if isinstance(light, CylinderLight):
        pts = light.sample_points(m, seed).astype(np.float64)
        lnrm = light.sample_normals(m, seed)
    elif isinstance(light, DirectionalLight):
        dirs = light.sample_directions(m, seed).astype(np.float64)
    else:
        texture = _texture(light.texture_file) if light.texture_file else None
    for lo in range(0, n, IRRADIANCE_CHUNK):
        hi = min(n, lo + IRRADIANCE_CHUNK)
        vis = 1.0 - unpack_bits(result.blocked_bits[lo:hi], m).astype(np.float64)  # (k, M)
        nrm = receivers.normals[lo:hi].astype(np.float64)
        if isinstance(light, DomeLight):
            has = np.linalg.norm(nrm, axis=1) > 0
            if texture is None:
                out[lo:hi] = np.pi * has[:, None] * vis.mean(axis=1)[:, None] * emit
            else:
                w = sky_directions(nrm, m, seed)  # (k, M, 3): the traced directions
                rad = latlong_lookup(texture, light.rotation, w).astype(np.float64)  # (k, M, 3)
                out[lo:hi] = np.pi / m * has[:, None] * np.einsum("km,kmc->kc", vis, rad) * emit
        elif isinstance(light, DirectionalLight):
            cos = np.maximum(nrm @ dirs.T, 0.0)
            out[lo:hi] = (vis * cos).mean(axis=1)[:, None] * emit
        else:
            d = pts[None] - receivers.positions[lo:hi, None].astype(np.float64)  # (k, M, 3)
            r2 = np.einsum("kmi,kmi->km", d, d)
            w = d / np.sqrt(r2)[..., None]
            cp = np.maximum(np.einsum("kmi,ki->km", w, nrm), 0.0)
            cl = np.maximum(-np.einsum("kmi,mi->km", w, lnrm), 0.0)
            out[lo:hi] = (light.area / m) * np.sum(vis * cp * cl / r2, axis=1)[:, None] * emit
    return out.astype(np.float32)
