"""Receivers: the points whose visibility is computed, with normals and their image or vertex map.

The offset rule, the only place a receiver is moved off its surface: a point found on triangle
``t`` moves by ``RECEIVER_OFFSET_REL * scene.scale`` along ``t``'s unit geometric normal, on the
side it was seen from (camera receivers) or the side the vertex normal points to (vertex
receivers). ``scene.scale`` (the larger of the bounds' diagonal and the largest coordinate) bounds
the float32 rounding of points on the surface, so the offset is about 100 times that rounding:
every receiver is strictly on one side of its own triangle, and no method needs a bias of its own.
:meth:`Receivers.from_points` takes points exactly as given.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import warp as wp

from .camera import Camera
from .scene import Scene

wp.set_module_options({"enable_backward": False})

__all__ = ["RECEIVER_OFFSET_REL", "Receivers", "receiver_offset", "receivers_from_camera", "receivers_from_vertices"]

#: Receiver offset as a fraction of ``Scene.scale`` (see the module docstring).
RECEIVER_OFFSET_REL = 1e-5


def receiver_offset(scene: Scene) -> float:
    """The distance receivers are moved off their surface [scene units]."""
    return RECEIVER_OFFSET_REL * scene.scale


def _points3(values, name: str, n: int | None = None) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3 or (n is not None and len(arr) != n):
        want = f"({n}, 3)" if n is not None else "(N, 3)"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.argwhere(~np.isfinite(arr))[0][0])
        raise ValueError(f"{name} must be finite: row {bad} is {arr[bad].tolist()}")
    return np.ascontiguousarray(arr, dtype=np.float32)


@dataclasses.dataclass(eq=False)
class Receivers:
    """Receiver points.

    Attributes:
        positions: ``(N, 3)`` float32 [scene units], already off their surfaces.
        normals: ``(N, 3)`` float32 unit surface normals on the receiving side (zero if unknown).
        pixel: ``(N,)`` int32 flat pixel index ``row * W + col``, for camera receivers.
        shape: ``(H, W)`` of the image, for camera receivers.
        triangle: ``(N,)`` int32 triangle the receiver lies on, where known.
        vertex: ``(N,)`` int32 scene vertex, for vertex receivers.
        camera: the camera of camera receivers (image-space methods render from it).
    """

    positions: np.ndarray
    normals: np.ndarray
    pixel: np.ndarray | None = None
    shape: tuple[int, int] | None = None
    triangle: np.ndarray | None = None
    vertex: np.ndarray | None = None
    camera: Camera | None = None

    @classmethod
    def from_points(cls, positions, normals=None) -> Receivers:
        """Receivers at ``positions`` ``(N, 3)``, unmoved; ``normals`` ``(N, 3)`` optional."""
        pos = _points3(positions, "positions")
        nrm = np.zeros_like(pos) if normals is None else _points3(normals, "normals", len(pos))
        return cls(positions=pos, normals=nrm)

    def __len__(self) -> int:
        return len(self.positions)

    def image(self, values, *, background: float = np.nan) -> np.ndarray:
        """Scatter per-receiver ``values`` ``(N, ...)`` into an ``(H, W, ...)`` float32 image."""
        if self.pixel is None or self.shape is None:
            raise ValueError("these receivers have no pixel map (they did not come from a camera)")
        values = np.asarray(values)
        if len(values) != len(self):
            raise ValueError(f"expected {len(self)} values, got {len(values)}")
        h, w = self.shape
        out = np.full((h * w, *values.shape[1:]), background, dtype=np.float32)
        out[self.pixel] = values
        return out.reshape(h, w, *values.shape[1:])


def _offset(points: np.ndarray, normals: np.ndarray, scene: Scene) -> np.ndarray:
    return (points.astype(np.float64) + receiver_offset(scene) * normals).astype(np.float32)


def _face_normals(scene: Scene) -> np.ndarray:
    p = scene.points.astype(np.float64)
    i = scene.indices
    return np.cross(p[i[:, 1]] - p[i[:, 0]], p[i[:, 2]] - p[i[:, 0]])


@wp.kernel
def cast_primary_rays_kernel(
    mesh: wp.uint64,
    origins: wp.array[wp.vec3],
    dirs: wp.array[wp.vec3],
    face: wp.array[wp.int32],
    hit: wp.array[wp.vec3],
):
    i = wp.tid()
    q = wp.mesh_query_ray(mesh, origins[i], dirs[i], 1.0e30)
    if q.result:
        face[i] = q.face
        hit[i] = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
    else:
        face[i] = -1


def receivers_from_camera(scene: Scene, camera: Camera, width: int, height: int, *, device: str = "cpu") -> Receivers:
    """One receiver per pixel centre whose primary ray meets geometry (the nearest surface).

    Every triangle counts as a surface, whatever its opacity. Returns receivers with ``pixel``,
    ``shape = (height, width)`` and ``triangle``; pixels that see nothing get no receiver.
    """
    origins, dirs = camera.rays(width, height)
    n = len(origins)
    if scene.num_triangles == 0:
        face = np.full(n, -1, np.int32)
        hit = np.zeros((n, 3), np.float32)
    else:
        mesh = scene.device_cache(("primary mesh", device), lambda: _build_mesh(scene, device))
        face_wp = wp.empty(n, dtype=wp.int32, device=device)
        hit_wp = wp.empty(n, dtype=wp.vec3, device=device)
        wp.launch(
            cast_primary_rays_kernel,
            dim=n,
            inputs=[
                mesh.id,
                wp.array(origins, dtype=wp.vec3, device=device),
                wp.array(dirs, dtype=wp.vec3, device=device),
            ],
            outputs=[face_wp, hit_wp],
            device=device,
        )
        face, hit = face_wp.numpy(), hit_wp.numpy()
    seen = np.flatnonzero(face >= 0)
    tri = face[seen]
    nrm = _face_normals(scene)[tri] if len(tri) else np.zeros((0, 3))
    length = np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm = np.divide(nrm, length, out=np.zeros_like(nrm), where=length > 0)
    facing = np.sum(nrm * dirs[seen], axis=1) > 0
    nrm[facing] *= -1.0
    return Receivers(
        positions=_offset(hit[seen], nrm, scene),
        normals=nrm.astype(np.float32),
        pixel=seen.astype(np.int32),
        shape=(int(height), int(width)),
        triangle=tri.astype(np.int32),
        camera=camera,
    )


def _build_mesh(scene: Scene, device: str) -> wp.Mesh:
    return wp.Mesh(
        points=wp.array(scene.points, dtype=wp.vec3, device=device),
        indices=wp.array(scene.indices.reshape(-1), dtype=wp.int32, device=device),
    )


def receivers_from_vertices(scene: Scene) -> Receivers:
    """One receiver per vertex used by a triangle, offset along the area-weighted vertex normal.

    Vertices whose normal vanishes (only degenerate triangles around them) keep a zero normal and
    are not moved.
    """
    fn = _face_normals(scene)
    acc = np.zeros((len(scene.points), 3))
    for k in range(3):
        np.add.at(acc, scene.indices[:, k], fn)
    used = np.unique(scene.indices)
    nrm = acc[used]
    length = np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm = np.divide(nrm, length, out=np.zeros_like(nrm), where=length > 0)
    return Receivers(
        positions=_offset(scene.points[used], nrm, scene),
        normals=nrm.astype(np.float32),
        vertex=used.astype(np.int32),
    )
