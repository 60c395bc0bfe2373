"""Light types, their deterministic sample points, and the bounding polygons of planar lights.

Lights only describe where light comes from; whether it arrives is the business of the shadow
methods (pbrt's split between ``SampleLi`` and ``Unoccluded``). Every method reads a light through
:meth:`Light.samples`, homogeneous points ``(x, y, z, w)``: ``w = 1`` for a point in space,
``w = 0`` for a direction *towards* a light at infinity. That one form lets the visibility
predicate treat point, area and directional lights alike.

Sampling of area lights is correlated multi-jittered (Kensler, "Correlated Multi-Jittered
Sampling", Pixar TM 13-01, 2013) over the unit square: no two samples share a 2D stratum, one of
the ``m`` horizontal strata, or one of the vertical substrata (see :func:`cmj_unit_square`).
Samples are then ordered along a Morton curve of their position so that contiguous runs of
sample indices are compact on the light (hierarchical methods group them). The square maps to a disk by Shirley and Chiu's concentric map and to a sphere by the
area-preserving cylinder map, both of which keep strata disjoint. The same ``(light, m, seed)``
gives the same samples on every call and every machine.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

__all__ = [
    "CylinderLight",
    "DirectionalLight",
    "DiskLight",
    "DomeLight",
    "Light",
    "PointLight",
    "RectLight",
    "SphereLight",
    "SpotLight",
    "cmj_unit_square",
]


def _vec3(value, name: str) -> tuple[float, float, float]:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.shape != (3,):
        raise ValueError(f"{name} must have 3 components, got shape {np.shape(value)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return tuple(float(x) for x in arr)


def _unit(value, name: str) -> tuple[float, float, float]:
    v = np.asarray(_vec3(value, name))
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        raise ValueError(f"{name} must be a non-zero vector, got {v.tolist()}")
    return tuple(float(x) for x in v / n)


def _positive(value, name: str) -> float:
    v = float(value)
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return v


@dataclasses.dataclass(frozen=True)
class Light:
    """Fields common to every light.

    Attributes:
        intensity: radiometric scale, USD ``intensity * 2**exposure`` [unitless].
        color: linear RGB colour.
        shadow: whether the light casts shadows (UsdLux ``shadow:enable``).
    """

    intensity: float = dataclasses.field(default=1.0, kw_only=True)
    color: tuple[float, float, float] = dataclasses.field(default=(1.0, 1.0, 1.0), kw_only=True)
    shadow: bool = dataclasses.field(default=True, kw_only=True)

    #: True for lights with an extent (soft shadows); False for point, spot, directional.
    is_area = False
    #: True for rect and disk lights, whose samples lie on one plane.
    is_planar = False
    #: True for lights at infinity (directional, dome): samples are directions, ``w = 0``.
    is_distant = False

    def __post_init__(self):
        object.__setattr__(self, "color", _vec3(self.color, "color"))
        if not math.isfinite(float(self.intensity)):
            raise ValueError(f"intensity must be finite, got {self.intensity!r}")

    def samples(self, m: int = 1, seed: int = 0) -> np.ndarray:
        """Homogeneous light samples.

        Args:
            m: number of samples asked for; lights without extent always give one.
            seed: decorrelates sample sets; the same seed gives the same samples.

        Returns:
            ``(k, 4)`` float32, ``k = m`` for area lights and ``1`` otherwise; ``w = 1`` for points,
            ``w = 0`` for the unit direction towards a light at infinity.
        """
        raise NotImplementedError

    def hard_sample(self) -> np.ndarray:
        """The single sample hard-shadow methods use: the position, the centre, or the direction."""
        raise NotImplementedError


def _check_count(m: int) -> int:
    if int(m) != m or m < 1:
        raise ValueError(f"number of light samples must be a positive integer, got {m!r}")
    return int(m)


def _homogeneous(points: np.ndarray, w: float) -> np.ndarray:
    out = np.empty((len(points), 4), dtype=np.float32)
    out[:, :3] = points
    out[:, 3] = w
    return out


@dataclasses.dataclass(frozen=True)
class PointLight(Light):
    """An isotropic point light at ``position`` [scene units]."""

    position: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "position", _vec3(self.position, "position"))

    def sample_points(self, m: int = 1, seed: int = 0) -> np.ndarray:
        """``(1, 3)`` float32: the position, whatever ``m`` is (soft methods use one sample)."""
        _check_count(m)
        return np.asarray([self.position], dtype=np.float32)

    def samples(self, m: int = 1, seed: int = 0) -> np.ndarray:
        return _homogeneous(self.sample_points(m, seed), 1.0)

    def hard_sample(self) -> np.ndarray:
        return self.samples(1)


@dataclasses.dataclass(frozen=True)
class SpotLight(PointLight):
    """A point light whose emission is limited to a cone.

    The cone limits emission, not visibility: shadow methods report occlusion in every direction and
    shading applies the cone. ``cone_angle_deg`` is the half-angle, as in UsdLux ``shaping:cone:angle``.
    """

    direction: tuple[float, float, float] = (0.0, -1.0, 0.0)
    cone_angle_deg: float = 45.0

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "direction", _unit(self.direction, "direction"))
        angle = float(self.cone_angle_deg)
        if not (0.0 < angle <= 180.0):
            raise ValueError(f"cone_angle_deg must be in (0, 180], got {self.cone_angle_deg!r}")


@dataclasses.dataclass(frozen=True)
class DirectionalLight(Light):
    """A light at infinity; ``direction`` is the way its light travels (USD: the light's world -Z).

    ``angle_deg`` (UsdLux ``angle``) is the sun's angular diameter. With 0 the light is hard (one
    direction); above 0 it is soft: :meth:`samples` gives ``m`` directions spread uniformly in solid
    angle over the cone of that diameter about the direction towards the light (correlated
    multi-jittered, see the module doc), and only ray casting takes it exactly.
    """

    direction: tuple[float, float, float] = (0.0, -1.0, 0.0)
    angle_deg: float = 0.0
    is_distant = True

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "direction", _unit(self.direction, "direction"))
        angle = float(self.angle_deg)
        if not (math.isfinite(angle) and 0.0 <= angle < 180.0):
            raise ValueError(f"angle_deg must be in [0, 180), got {self.angle_deg!r}")
        object.__setattr__(self, "angle_deg", angle)

    @property
    def is_area(self) -> bool:  # a sun of some size gives soft shadows
        return self.angle_deg > 0.0

    def sample_directions(self, m: int, seed: int = 0) -> np.ndarray:
        """``(m, 3)`` float32 unit directions towards the light, uniform over the cone (one, the
        centre, for a hard light)."""
        m = _check_count(m)
        toward = -np.asarray(self.direction, np.float64)
        if not self.is_area:
            return toward[None].astype(np.float32)
        uv = cmj_unit_square(m, seed)
        cos_max = math.cos(math.radians(0.5 * self.angle_deg))
        cos_t = 1.0 - uv[:, 0] * (1.0 - cos_max)
        sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t * cos_t))
        phi = 2.0 * math.pi * uv[:, 1]
        u, v = _axes_about(toward)
        d = np.outer(cos_t, toward) + np.outer(sin_t * np.cos(phi), u) + np.outer(sin_t * np.sin(phi), v)
        return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)

    def samples(self, m: int = 1, seed: int = 0) -> np.ndarray:
        return _homogeneous(self.sample_directions(m, seed), 0.0)

    def hard_sample(self) -> np.ndarray:
        return _homogeneous(-np.asarray([self.direction], dtype=np.float64), 0.0)


def _axes_about(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing ``n`` to an orthonormal frame."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u, v, _ = _frame(n, helper)
    return u, v


@dataclasses.dataclass(frozen=True)
class DomeLight(Light):
    """Light from every direction at infinity (UsdLux ``DomeLight``): sky visibility.

    A receiver's visibility is the cosine-weighted fraction of the directions above its surface
    (about its normal) that escape to infinity unblocked, estimated from ``M`` deterministic
    directions (:func:`warpshadow.environment.hemisphere_uv` mapped about each normal), each a
    segment to infinity under the shared predicate. Its irradiance is ``pi * intensity * color``
    times that fraction for a uniform dome, or ``pi / M`` times the sum of the radiance of the
    unblocked directions with ``texture_file``, a latitude-longitude EXR (OpenEXR's convention, the
    dome's +Y up; ``rotation`` is the dome's local-to-world 3x3, row vectors as in USD).
    Receivers without a normal sample the whole sphere uniformly and receive no irradiance.
    Only ray casting takes it; it has no centre for a hard method to use.
    """

    texture_file: str | None = None
    rotation: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    is_area = True
    is_distant = True

    def __post_init__(self):
        super().__post_init__()
        r = np.asarray(self.rotation, np.float64)
        if r.shape != (3, 3) or not np.all(np.isfinite(r)) or abs(np.linalg.det(r)) < 1e-12:
            raise ValueError(f"rotation must be an invertible 3x3 matrix, got {np.shape(self.rotation)}")
        r = r / np.linalg.norm(r, axis=1, keepdims=True)
        object.__setattr__(self, "rotation", tuple(tuple(float(x) for x in row) for row in r))
        if self.texture_file is not None:
            object.__setattr__(self, "texture_file", str(self.texture_file))

    def samples(self, m: int = 1, seed: int = 0) -> np.ndarray:
        raise ValueError("a DomeLight's directions depend on each receiver's normal: "
                         "see warpshadow.environment.sky_directions")

    def hard_sample(self) -> np.ndarray:
        raise ValueError("a DomeLight has no centre for a hard-shadow method: use method='raycast'")


class _AreaLight(Light):
    is_area = True

    def _map_square(self, uv: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _aspect(self) -> float:
        return 1.0

    def sample_points(self, m: int, seed: int = 0) -> np.ndarray:
        """``(m, 3)`` float32 points on the light, stratified and deterministic (see module doc)."""
        m = _check_count(m)
        uv = cmj_unit_square(m, seed, aspect=self._aspect())
        return self._map_square(uv).astype(np.float32)

    def samples(self, m: int = 1, seed: int = 0) -> np.ndarray:
        return _homogeneous(self.sample_points(m, seed), 1.0)

    def hard_sample(self) -> np.ndarray:
        return _homogeneous(np.asarray([self.center], dtype=np.float32), 1.0)


def _frame(normal, u_axis) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Orthonormal (u, v, n) with v = n x u, u projected off n."""
    n = np.asarray(normal, dtype=np.float64)
    u = np.asarray(u_axis, dtype=np.float64)
    u = u - n * float(u @ n)
    norm = float(np.linalg.norm(u))
    if norm < 1e-9:
        raise ValueError("u_axis must not be parallel to normal")
    u = u / norm
    return u, np.cross(n, u), n


@dataclasses.dataclass(frozen=True)
class RectLight(_AreaLight):
    """A one-sided rectangle of ``width`` along ``u_axis`` and ``height`` along ``normal x u_axis``.

    ``normal`` points the way the light emits (UsdLux RectLight: local -Z). Visibility is computed
    for both sides; shading applies the one-sidedness.
    """

    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    normal: tuple[float, float, float] = (0.0, -1.0, 0.0)
    u_axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    width: float = 1.0
    height: float = 1.0
    is_planar = True

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "center", _vec3(self.center, "center"))
        object.__setattr__(self, "normal", _unit(self.normal, "normal"))
        u, _, _ = _frame(self.normal, _unit(self.u_axis, "u_axis"))
        object.__setattr__(self, "u_axis", tuple(float(x) for x in u))
        object.__setattr__(self, "width", _positive(self.width, "width"))
        object.__setattr__(self, "height", _positive(self.height, "height"))

    @property
    def area(self) -> float:
        return self.width * self.height

    def _aspect(self) -> float:
        return self.width / self.height

    def _map_square(self, uv):
        u, v, _ = _frame(self.normal, self.u_axis)
        c = np.asarray(self.center)
        return c + np.outer(uv[:, 0] - 0.5, u * self.width) + np.outer(uv[:, 1] - 0.5, v * self.height)

    def polygon(self) -> np.ndarray:
        """``(4, 3)`` float32 corners, counter-clockwise about ``normal``."""
        return self._map_square(np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64)).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class DiskLight(_AreaLight):
    """A one-sided disk of ``radius`` about ``center``, emitting along ``normal``."""

    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    normal: tuple[float, float, float] = (0.0, -1.0, 0.0)
    radius: float = 0.5
    is_planar = True

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "center", _vec3(self.center, "center"))
        object.__setattr__(self, "normal", _unit(self.normal, "normal"))
        object.__setattr__(self, "radius", _positive(self.radius, "radius"))

    @property
    def area(self) -> float:
        return math.pi * self.radius**2

    def _axes(self):
        n = np.asarray(self.normal)
        helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        u, v, _ = _frame(n, helper)
        return u, v

    def _map_square(self, uv):
        # Shirley & Chiu concentric map: area preserving, strata stay disjoint.
        a = 2.0 * uv[:, 0] - 1.0
        b = 2.0 * uv[:, 1] - 1.0
        first = np.abs(a) > np.abs(b)
        safe_a = np.where(a == 0.0, 1.0, a)
        safe_b = np.where(b == 0.0, 1.0, b)
        r = np.where(first, a, b)
        phi = np.where(first, (math.pi / 4.0) * (b / safe_a), (math.pi / 2.0) - (math.pi / 4.0) * (a / safe_b))
        phi = np.where((a == 0.0) & (b == 0.0), 0.0, phi)
        u, v = self._axes()
        c = np.asarray(self.center)
        return c + self.radius * (np.outer(r * np.cos(phi), u) + np.outer(r * np.sin(phi), v))

    def polygon(self, n: int = 16) -> np.ndarray:
        """``(n, 3)`` float32 regular polygon circumscribing the disk (it bounds every sample)."""
        if n < 3:
            raise ValueError(f"polygon needs n >= 3, got {n}")
        u, v = self._axes()
        ang = 2.0 * math.pi * (np.arange(n) + 0.5) / n
        r = self.radius / math.cos(math.pi / n) * (1.0 + 1e-6)
        c = np.asarray(self.center)
        return (c + r * (np.outer(np.cos(ang), u) + np.outer(np.sin(ang), v))).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class SphereLight(_AreaLight):
    """A spherical light of ``radius``; samples cover its surface uniformly.

    Only ray casting takes it (the sphere itself casts no shadow); methods built on a planar light
    reject it. USD SphereLights with ``treatAsPoint`` or radius 0 import as :class:`PointLight`.
    """

    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: float = 0.5

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "center", _vec3(self.center, "center"))
        object.__setattr__(self, "radius", _positive(self.radius, "radius"))

    @property
    def area(self) -> float:
        return 4.0 * math.pi * self.radius**2

    def _aspect(self) -> float:
        return 2.0  # the map stretches u over 2*pi and v over 2: keep strata near square

    def _map_square(self, uv):
        z = 1.0 - 2.0 * uv[:, 1]
        s = np.sqrt(np.maximum(0.0, 1.0 - z * z))
        phi = 2.0 * math.pi * uv[:, 0]
        return np.asarray(self.center) + self.radius * np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=1)


@dataclasses.dataclass(frozen=True)
class CylinderLight(_AreaLight):
    """A cylinder's side emitting outwards (UsdLux ``CylinderLight``: local X axis, no end caps):
    ``length`` along ``axis``, ``radius`` about it; samples cover the side uniformly.

    Only ray casting takes it soft; hard-shadow methods use its centre, as for every area light.
    """

    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    radius: float = 0.5
    length: float = 1.0

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "center", _vec3(self.center, "center"))
        object.__setattr__(self, "axis", _unit(self.axis, "axis"))
        object.__setattr__(self, "radius", _positive(self.radius, "radius"))
        object.__setattr__(self, "length", _positive(self.length, "length"))

    @property
    def area(self) -> float:
        return 2.0 * math.pi * self.radius * self.length

    @property
    def extent(self) -> float:
        """Half the diagonal of its box: every sample lies within this of the centre."""
        return math.hypot(0.5 * self.length, self.radius)

    def _aspect(self) -> float:
        return 2.0 * math.pi * self.radius / self.length  # u runs round, v along: near-square strata

    def _map_square(self, uv):
        a = np.asarray(self.axis)
        u, v = _axes_about(a)
        phi = 2.0 * math.pi * uv[:, 0]
        along = (uv[:, 1] - 0.5) * self.length
        return (np.asarray(self.center) + np.outer(along, a)
                + self.radius * (np.outer(np.cos(phi), u) + np.outer(np.sin(phi), v)))

    def sample_normals(self, m: int, seed: int = 0) -> np.ndarray:
        """``(m, 3)`` float64 outward unit normals at :meth:`sample_points` (radial)."""
        pts = self.sample_points(m, seed).astype(np.float64) - np.asarray(self.center)
        a = np.asarray(self.axis)
        radial = pts - np.outer(pts @ a, a)
        return radial / np.linalg.norm(radial, axis=1, keepdims=True)


# --- correlated multi-jittered sampling (Kensler 2013), vectorised over uint32 -------------------

_M32 = np.uint64(0xFFFFFFFF)


def _mul(x: np.ndarray, c) -> np.ndarray:
    return (x * np.uint64(c)) & _M32


def _permute(i: np.ndarray, length: int, p: int) -> np.ndarray:
    """Kensler's hashed permutation of ``[0, length)``, with cycle walking."""
    w = length - 1
    for s in (1, 2, 4, 8, 16):
        w |= w >> s
    w = np.uint64(w)
    p = np.uint64(p & 0xFFFFFFFF)
    out = i.astype(np.uint64)
    todo = np.ones(out.shape, dtype=bool)
    x = out.copy()
    while todo.any():
        y = x[todo]
        y ^= p
        y = _mul(y, 0xE170893D)
        y ^= p >> np.uint64(16)
        y ^= (y & w) >> np.uint64(4)
        y ^= p >> np.uint64(8)
        y = _mul(y, 0x0929EB3F)
        y ^= p >> np.uint64(23)
        y ^= (y & w) >> np.uint64(1)
        y = _mul(y, int(np.uint64(1) | (p >> np.uint64(27))))
        y = _mul(y, 0x6935FA69)
        y ^= (y & w) >> np.uint64(11)
        y = _mul(y, 0x74DCB303)
        y ^= (y & w) >> np.uint64(2)
        y = _mul(y, 0x9E501CC3)
        y ^= (y & w) >> np.uint64(2)
        y = _mul(y, 0xC860A3DF)
        y &= w
        y ^= y >> np.uint64(5)
        x[todo] = y
        out[todo] = y
        todo = out >= np.uint64(length)
    return ((out + p) % np.uint64(length)).astype(np.int64)


def _randfloat(i: np.ndarray, p: int) -> np.ndarray:
    p = np.uint64(p & 0xFFFFFFFF)
    x = i.astype(np.uint64) ^ p
    x ^= x >> np.uint64(17)
    x ^= x >> np.uint64(10)
    x = _mul(x, 0xB36534E5)
    x ^= x >> np.uint64(12)
    x ^= x >> np.uint64(21)
    x = _mul(x, 0x93FC4795)
    x ^= np.uint64(0xDF6E307F)
    x ^= x >> np.uint64(17)
    x = _mul(x, int(np.uint64(1) | (p >> np.uint64(18))))
    return x.astype(np.float64) / 4294967808.0


def _morton2(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    def spread(v):
        v = v.astype(np.uint64) & np.uint64(0xFFFF)
        v = (v | (v << np.uint64(8))) & np.uint64(0x00FF00FF)
        v = (v | (v << np.uint64(4))) & np.uint64(0x0F0F0F0F)
        v = (v | (v << np.uint64(2))) & np.uint64(0x33333333)
        v = (v | (v << np.uint64(1))) & np.uint64(0x55555555)
        return v

    return spread(x) | (spread(y) << np.uint64(1))


@functools.lru_cache(maxsize=64)
def _cmj_cached(m: int, seed: int, aspect: float) -> np.ndarray:
    nx = max(1, int(math.sqrt(m * aspect)))
    ny = (m + nx - 1) // nx
    p = (seed * 0x9E3779B1 + 0x2545F491) & 0xFFFFFFFF
    s = _permute(np.arange(m), m, (p * 0x51633E2D) & 0xFFFFFFFF)
    sx = _permute(s % nx, nx, (p * 0x68BC21EB) & 0xFFFFFFFF)
    sy = _permute(s // nx, ny, (p * 0x02E5BE93) & 0xFFFFFFFF)
    jx = _randfloat(s, (p * 0x967A889B) & 0xFFFFFFFF)
    jy = _randfloat(s, (p * 0x368CC8B7) & 0xFFFFFFFF)
    uv = np.stack([(sx + (sy + jx) / ny) / nx, (s + jy) / m], axis=1)
    key = _morton2(np.minimum(uv[:, 0] * 65536.0, 65535.0), np.minimum(uv[:, 1] * 65536.0, 65535.0))
    uv = uv[np.argsort(key, kind="stable")]
    uv.setflags(write=False)
    return uv


def cmj_unit_square(m: int, seed: int = 0, *, aspect: float = 1.0) -> np.ndarray:
    """``(m, 2)`` float64 correlated multi-jittered points in ``[0, 1)^2``, Morton-ordered.

    With ``nx = floor(sqrt(m * aspect))`` columns and ``ny = ceil(m / nx)``, each sample lies in its
    own of the ``m`` horizontal strata ``v in [k/m, (k+1)/m)``, its own of the ``nx * ny`` vertical
    substrata ``u in [k/(nx*ny), (k+1)/(nx*ny))``, and its own 2D stratum: column ``floor(u * nx)``
    by row ``floor(floor(v * m) / nx)`` (rows of ``nx`` horizontal strata, the last one partial).
    """
    return _cmj_cached(_check_count(m), int(seed), float(aspect)).copy()
