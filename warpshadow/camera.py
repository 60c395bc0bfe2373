"""Pinhole camera and its primary rays.

Image convention: ``width x height`` pixels, row 0 at the top, pixel ``(row, col)`` has flat index
``row * width + col`` and its ray passes through the pixel centre ``(col + 0.5, row + 0.5)``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .lights import _unit, _vec3

__all__ = ["Camera"]


@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole camera looking from ``position`` at ``target``.

    Attributes:
        position: eye point [scene units].
        target: a point on the view axis [scene units].
        up: approximate up vector; made orthogonal to the view axis.
        fov_y_deg: full vertical field of view [degrees], in (0, 180).
        near: primary rays ignore geometry closer than this [scene units].
        aspect: width / height of the film (USD apertures), the default image shape; images
            of another shape keep ``fov_y_deg`` and square pixels.
    """

    position: tuple[float, float, float] = (0.0, 0.0, 5.0)
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    fov_y_deg: float = 45.0
    near: float = 0.0
    aspect: float | None = None

    def __post_init__(self):
        object.__setattr__(self, "position", _vec3(self.position, "position"))
        object.__setattr__(self, "target", _vec3(self.target, "target"))
        object.__setattr__(self, "up", _unit(self.up, "up"))
        fov = float(self.fov_y_deg)
        if not (0.0 < fov < 180.0):
            raise ValueError(f"fov_y_deg must be in (0, 180), got {self.fov_y_deg!r}")
        near = float(self.near)
        if not math.isfinite(near) or near < 0.0:
            raise ValueError(f"near must be a finite number >= 0, got {self.near!r}")
        if self.aspect is not None:
            a = float(self.aspect)
            if not math.isfinite(a) or a <= 0.0:
                raise ValueError(f"aspect must be a positive finite number, got {self.aspect!r}")
        forward = np.subtract(self.target, self.position)
        if np.linalg.norm(forward) < 1e-12:
            raise ValueError("target must differ from position")
        if np.linalg.norm(np.cross(forward, self.up)) < 1e-9 * np.linalg.norm(forward):
            raise ValueError("up must not be parallel to the view direction")

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Right, up and forward unit vectors (float64)."""
        f = np.subtract(self.target, self.position)
        f = f / np.linalg.norm(f)
        r = np.cross(f, self.up)
        r = r / np.linalg.norm(r)
        return r, np.cross(r, f), f

    def image_height(self, width: int) -> int:
        """The image height that matches the film's aspect at ``width`` (4:3 when unknown)."""
        return max(1, round(width / (self.aspect or 4.0 / 3.0)))

    def rays(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """Primary rays through the pixel centres.

        Returns:
            origins ``(H*W, 3)`` float32 (the eye moved ``near`` along each ray) and unit
            directions ``(H*W, 3)`` float32, in flat pixel order.
        """
        width, height = int(width), int(height)
        if width < 1 or height < 1:
            raise ValueError(f"image size must be at least 1x1, got {width}x{height}")
        aspect = width / height  # square pixels; the vertical field of view is kept
        r, u, f = self.basis()
        half_h = math.tan(math.radians(self.fov_y_deg) * 0.5)
        half_w = half_h * aspect
        cols = (np.arange(width) + 0.5) / width * 2.0 - 1.0
        rows = 1.0 - (np.arange(height) + 0.5) / height * 2.0
        x = np.tile(cols * half_w, height)
        y = np.repeat(rows * half_h, width)
        d = f[None, :] + x[:, None] * r[None, :] + y[:, None] * u[None, :]
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = np.asarray(self.position)[None, :] + self.near * d
        return o.astype(np.float32), d.astype(np.float32)
