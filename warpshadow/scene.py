"""Scene: world-space triangles with per-triangle provenance and opacity, plus lights and cameras.

A scene is plain numpy data; Warp objects (arrays, the BVH over the casters) are built lazily, once
per device, the first time a method asks for them.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .camera import Camera
    from .lights import Light

__all__ = ["Scene", "SceneError"]


class SceneError(Exception):
    """A scene could not be loaded or is unusable (missing file, not USD, no geometry, ...)."""


#: Fixed-point scale for optical depth ``-log(1 - opacity)``. Summing integers is exact and
#: independent of the order triangles are met in, so every method gets the same transmittance bits.
OPTICAL_DEPTH_SCALE = float(2**40)


@dataclasses.dataclass(eq=False)
class Scene:
    """World-space triangle soup.

    Attributes:
        points: ``(V, 3)`` float32 vertex positions [scene units].
        indices: ``(T, 3)`` int32 vertex indices per triangle.
        opacity: ``(T,)`` float32 in [0, 1], or ``None`` when every triangle is opaque.
            Triangles of opacity 0 cast no shadow.
        prim_paths: source prim of each group of triangles (``"/triangles"`` for arrays).
        tri_prim: ``(T,)`` int32 index into ``prim_paths``.
        tri_face: ``(T,)`` int32 index of the source polygon within its prim.
        lights: lights by prim path (or any name).
        cameras: cameras by prim path (or any name).
        meters_per_unit: USD ``metersPerUnit``.
        up_axis: USD ``upAxis``, ``"Y"`` or ``"Z"``.
        source: the file the scene came from, if any.
        prim_points: ``(P, 2)`` int64 range ``[begin, end)`` of ``points`` each entry of
            ``prim_paths`` owns (from USD: its gprim's points, in the gprim's order), or ``None``.
    """

    points: np.ndarray
    indices: np.ndarray
    opacity: np.ndarray | None = None
    prim_paths: list[str] = dataclasses.field(default_factory=lambda: ["/triangles"])
    tri_prim: np.ndarray | None = None
    tri_face: np.ndarray | None = None
    lights: dict[str, Light] = dataclasses.field(default_factory=dict)
    cameras: dict[str, Camera] = dataclasses.field(default_factory=dict)
    meters_per_unit: float = 1.0
    up_axis: str = "Y"
    source: str | None = None
    prim_points: np.ndarray | None = None
    _device_cache: dict = dataclasses.field(default_factory=dict, repr=False)

    @classmethod
    def from_arrays(
        cls,
        points,
        indices,
        *,
        opacity=None,
        prim_paths: list[str] | None = None,
        tri_prim=None,
        tri_face=None,
        lights: dict | None = None,
        cameras: dict | None = None,
        meters_per_unit: float = 1.0,
        up_axis: str = "Y",
        source: str | None = None,
        prim_points=None,
    ) -> Scene:
        """Build and validate a scene; raises ``ValueError`` naming the bad field."""
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must have shape (V, 3), got {pts.shape}")
        if not np.all(np.isfinite(pts)):
            bad = int(np.argwhere(~np.isfinite(pts))[0][0])
            raise ValueError(f"points must be finite: point {bad} is {pts[bad].tolist()}")
        idx = np.asarray(indices)
        if idx.size and not np.issubdtype(idx.dtype, np.integer):
            raise ValueError(f"indices must be integers, got dtype {idx.dtype}")
        idx = idx.astype(np.int64).reshape(-1, 3) if idx.size else np.zeros((0, 3), np.int64)
        if np.asarray(indices).size % 3:
            raise ValueError("indices must have shape (T, 3)")
        if len(idx) and (idx.min() < 0 or idx.max() >= len(pts)):
            bad = int(np.argwhere((idx < 0) | (idx >= len(pts)))[0][0])
            raise ValueError(f"indices out of range [0, {len(pts)}): triangle {bad} is {idx[bad].tolist()}")
        n_tri = len(idx)
        if opacity is not None:
            opacity = np.asarray(opacity, dtype=np.float32).reshape(-1)
            if opacity.shape != (n_tri,):
                raise ValueError(f"opacity must have shape ({n_tri},), got {opacity.shape}")
            if not np.all(np.isfinite(opacity)) or opacity.min(initial=0) < 0 or opacity.max(initial=0) > 1:
                raise ValueError("opacity must be finite and in [0, 1]")
        prim_paths = list(prim_paths) if prim_paths is not None else ["/triangles"]
        tri_prim = _int_column(tri_prim, n_tri, "tri_prim", default=0)
        if n_tri and (tri_prim.min() < 0 or tri_prim.max() >= len(prim_paths)):
            raise ValueError(f"tri_prim must index prim_paths (len {len(prim_paths)})")
        tri_face = _int_column(tri_face, n_tri, "tri_face", default=None)
        mpu = float(meters_per_unit)
        if not math.isfinite(mpu) or mpu <= 0:
            raise ValueError(f"meters_per_unit must be positive, got {meters_per_unit!r}")
        if up_axis not in ("Y", "Z"):
            raise ValueError(f"up_axis must be 'Y' or 'Z', got {up_axis!r}")
        return cls(
            points=np.ascontiguousarray(pts, dtype=np.float32),
            indices=np.ascontiguousarray(idx, dtype=np.int32),
            opacity=opacity,
            prim_paths=prim_paths,
            tri_prim=tri_prim,
            tri_face=tri_face,
            lights=dict(lights or {}),
            cameras=dict(cameras or {}),
            meters_per_unit=mpu,
            up_axis=up_axis,
            source=source,
            prim_points=None if prim_points is None else _prim_points(prim_points, len(prim_paths), len(pts)),
        )

    @property
    def num_triangles(self) -> int:
        return len(self.indices)

    @property
    def bounds(self) -> np.ndarray:
        """``(2, 3)`` float64 lower and upper corner of the referenced vertices (computed once: a
        scene's arrays are not to be changed after construction)."""

        def build():
            if not len(self.indices):
                return np.zeros((2, 3))
            # A mask, not np.unique: the same vertices without a sort (at a million
            # triangles about 0.04 s against 1 s). float32 extremes widened exactly.
            used_mask = np.zeros(len(self.points), dtype=bool)
            used_mask[self.indices.ravel()] = True
            used = self.points[used_mask]
            return np.stack([used.min(axis=0), used.max(axis=0)]).astype(np.float64)

        return self.device_cache("bounds", build).copy()

    @property
    def scale(self) -> float:
        """Length that sets the scene's epsilons: the larger of the bounds' diagonal and the
        largest coordinate magnitude (float32 rounding grows with both)."""
        b = self.bounds
        return max(float(np.linalg.norm(b[1] - b[0])), float(np.abs(b).max()), 1e-30)

    def triangle_prim(self, t: int) -> str:
        """Prim path of triangle ``t``."""
        return self.prim_paths[int(self.tri_prim[t])]

    def caster_ids(self) -> np.ndarray:
        """``(C,)`` int32 ids of the triangles that cast shadows (opacity > 0)."""
        if self.opacity is None:
            return np.arange(self.num_triangles, dtype=np.int32)
        return np.flatnonzero(self.opacity > 0).astype(np.int32)

    def caster_table(self) -> tuple[np.ndarray, np.ndarray]:
        """The visibility predicate's operands for :meth:`caster_ids`, built once: ``(C, 3, 3)``
        float32 lexicographically sorted vertices and ``(C, 3)`` float32 plane normals
        (see :func:`warpshadow.geom.caster_table`)."""

        def build():
            from .geom import caster_table

            return caster_table(self.points, self.indices[self.caster_ids()])

        return self.device_cache("caster table", build)

    def caster_depth(self) -> np.ndarray | None:
        """Each caster's fixed-point optical depth (``optical_depth_fixed`` of its triangle, in
        :meth:`caster_ids` order), or None where the scene is opaque."""
        depth = self.optical_depth_fixed()
        return depth[self.caster_ids()] if depth is not None else None

    def device_casters(self, device: str = "cpu"):
        """The caster table and optical depths as Warp arrays on ``device``, uploaded once.

        Returns a namespace: ``verts`` ``(3C,)`` vec3 (three sorted vertices per caster, gathered so
        hot loops have no index indirection), ``normals`` ``(C,)`` vec3, ``depth`` ``(C,)`` int64
        fixed-point optical depths (one zero when the scene is opaque), ``count`` ``C``."""

        def build():
            import types

            import warp as wp

            verts, normals = self.caster_table()
            depth = self.caster_depth()
            depth = depth if depth is not None else np.zeros(1, np.int64)
            return types.SimpleNamespace(
                verts=wp.array(verts.reshape(-1, 3), dtype=wp.vec3, device=device),
                normals=wp.array(normals, dtype=wp.vec3, device=device),
                depth=wp.array(depth, dtype=wp.int64, device=device),
                count=len(normals),
            )

        return self.device_cache(("device casters", device), build)

    def optical_depth_fixed(self) -> np.ndarray | None:
        """``(T,)`` int64 fixed-point ``-log(1 - opacity) * 2**40``; ``-1`` marks opaque triangles.

        ``None`` when the scene has no opacity (every caster is opaque).
        """
        if self.opacity is None:
            return None
        a = self.opacity.astype(np.float64)
        with np.errstate(divide="ignore"):
            depth = np.rint(-np.log1p(-a) * OPTICAL_DEPTH_SCALE)
        depth = np.where(a >= 1.0, -1.0, depth)
        return depth.astype(np.int64)

    def device_cache(self, key, build):
        """Memoise a device-side structure (``build()``) under ``key`` for the scene's lifetime."""
        if key not in self._device_cache:
            self._device_cache[key] = build()
        return self._device_cache[key]

    def summary(self) -> dict:
        """Counts and bounds, as ``warpshadow info`` prints them."""
        b = self.bounds
        return {
            "prims": len(self.prim_paths),
            "triangles": self.num_triangles,
            "vertices": len(self.points),
            "lights": {k: type(v).__name__ for k, v in self.lights.items()},
            "cameras": list(self.cameras),
            "bounds": [b[0].tolist(), b[1].tolist()],
            "meters_per_unit": self.meters_per_unit,
            "up_axis": self.up_axis,
            "translucent triangles": int(np.count_nonzero(self.opacity < 1)) if self.opacity is not None else 0,
        }


def _prim_points(values, n_prims: int, n_points: int) -> np.ndarray:
    arr = np.asarray(values, dtype=np.int64)
    if arr.shape != (n_prims, 2) or (
        n_prims and (arr.min() < 0 or arr.max() > n_points or np.any(arr[:, 0] > arr[:, 1]))
    ):
        raise ValueError(f"prim_points must be ({n_prims}, 2) ranges [begin, end) of points, got {arr.shape}")
    return arr


def _int_column(values, n: int, name: str, *, default) -> np.ndarray:
    if values is None:
        return np.full(n, default, np.int32) if default is not None else np.arange(n, dtype=np.int32)
    arr = np.asarray(values).reshape(-1)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    return arr.astype(np.int32)
