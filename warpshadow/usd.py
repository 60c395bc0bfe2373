"""USD import: a stage becomes a :class:`~warpshadow.Scene` of world-space triangles, lights and cameras.

Supported (``pip install warpshadow[usd]``; ``pxr`` is imported only inside the functions here):

- ``UsdGeom.Mesh``: polygons of any size fan-triangulated (``Scene.tri_face`` is the source face),
  ``holeIndices`` dropped, faces of fewer than 3 vertices skipped. Winding follows the right-hand rule
  about the authored front side in world space: ``orientation = leftHanded`` flips it, and so does a
  world transform of negative determinant (a mirror), so closed meshes stay outward-facing.
- ``UsdGeom.Cube`` (``size``) and ``UsdGeom.Sphere`` (``radius``, a closed 24 x 12 UV sphere),
  outward-facing whatever their ``orientation``.
- Instanceable references (instance proxies are traversed) and ``UsdGeom.PointInstancer`` (its
  ``invisibleIds``/``inactiveIds`` mask applied, the prototype root's own transform included, nested
  instancers inside prototypes too). Prototypes below an instancer are imaged only through it; prototypes
  elsewhere may be ``over`` or ``class`` prims, and their visibility counts from the prototype root down
  (an invisible container above them does not hide the instances).
- ``UsdLux`` Rect, Disk, Sphere (point, spot through ``ShapingAPI``, or spherical), Distant (soft when
  ``inputs:angle`` > 0; UsdLux's fallback is 0.53), Dome and Dome_1 (its ``poleAxis`` applied; a
  latitude-longitude EXR ``texture:file`` weights it; a texture that is missing, not an EXR or in
  another format is read as a uniform dome, noted in the warning) and Cylinder lights (not
  ``treatAsLine``); ``ShadowAPI`` ``shadow:enable`` as ``Light.shadow``; the shadow and light link
  collections through :func:`light_links` (bake and render apply them); perspective
  ``UsdGeom.Camera``\\ s. ``metersPerUnit`` and ``upAxis`` are recorded. Light sizes take the
  world transform's scale: rect width and height the lengths of its X and Y axes, a disk radius their
  geometric mean, a sphere radius the geometric mean of all three.
- Visibility and purpose: invisible subtrees (lights and cameras in them included) and
  ``guide``/``proxy`` gprims and lights are skipped; ``default`` and ``render`` are imported.

Not supported, and reported once through a :class:`UsdImportWarning` that lists the prims: other gprims
(Cone, Cylinder, Capsule, Plane, curves, points, NURBS), meshes without faces, Portal, line and
mesh lights, orthographic cameras, lights whose values no warpshadow light accepts (zero size).
Subdivision surfaces (``subdivisionScheme`` other than ``none``) import as their control cage, which is
what they are authored as; the limit surface differs from it by up to a fraction of a face. Light
``normalize``, colour temperature, shaping falloff and spot focus are not read (they shape emission,
not visibility). Point-instancer velocities/motion blur and projective transforms are ignored.

Prim paths: a triangle from an instance proxy keeps the proxy's path
(``/World/BlockA/Geo/Box``). A triangle from a point instance is named by the prototype gprim's path
and the instance's index in the instancer's arrays (before masking): ``/World/Trees/Protos/Pine/Crown
[instance 3]``; when the prototype lives outside the instancer the instancer is named too,
``/World/Protos/Pine/Crown[instance 3 of /World/Trees]``. Nested instancers append one bracket per level,
innermost first.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import re
import types
import warnings

import numpy as np

from .camera import Camera
from .lights import (CylinderLight, DirectionalLight, DiskLight, DomeLight, Light, PointLight, RectLight,
                     SphereLight, SpotLight)
from .scene import Scene, SceneError

__all__ = ["LightLinks", "UsdImportWarning", "light_links", "load_usd"]

#: UV sphere tessellation of ``UsdGeom.Sphere``: segments around the axis, rings pole to pole.
SPHERE_SEGMENTS = 24
SPHERE_RINGS = 12
#: Number of skipped prims named in the warning (the count is always complete).
MAX_LISTED = 40


class UsdImportWarning(UserWarning):
    """Prims that :func:`load_usd` skipped (invisible, guide/proxy, unsupported, empty)."""


def _import_pxr() -> types.SimpleNamespace:
    try:
        from pxr import Gf, Usd, UsdGeom, UsdLux
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("warpshadow.load_usd needs usd-core (the pxr module): pip install warpshadow[usd]") from exc
    return types.SimpleNamespace(Gf=Gf, Usd=Usd, UsdGeom=UsdGeom, UsdLux=UsdLux)


@dataclasses.dataclass
class _Importer:
    """What one load accumulates: per-prim arrays (concatenated once at the end), lights, cameras."""

    px: types.SimpleNamespace
    path: pathlib.Path
    time: object
    xfc: object
    points: list = dataclasses.field(default_factory=list)
    tris: list = dataclasses.field(default_factory=list)
    faces: list = dataclasses.field(default_factory=list)
    tri_prim: list = dataclasses.field(default_factory=list)
    prim_paths: list = dataclasses.field(default_factory=list)
    n_points: int = 0
    point_ranges: list = dataclasses.field(default_factory=list)
    lights: dict = dataclasses.field(default_factory=dict)
    cameras: dict = dataclasses.field(default_factory=dict)
    skipped: list = dataclasses.field(default_factory=list)
    notes: list = dataclasses.field(default_factory=list)

    def error(self, prim_path, reason: str) -> SceneError:
        return SceneError(f"{self.path}: {prim_path}: {reason}")

    def skip(self, prim, reason: str) -> None:
        self.skipped.append(f"{prim.GetPath()} ({reason})")

    def add(self, points, tris, faces, mats, flip, labels) -> None:
        """Append one gprim placed ``K`` times: local ``points (V,3)``, ``tris (T,3)``, ``faces (T,)``,
        row-vector matrices ``mats (K,4,4)``, per-placement winding ``flip (K,)`` and ``labels`` (K)."""
        k, v = len(mats), len(points)
        world = np.einsum("vi,kij->kvj", points, mats[:, :3, :3]) + mats[:, None, 3, :3]
        base = self.n_points + v * np.arange(k)
        per = np.where(flip[:, None, None], tris[None][:, :, [0, 2, 1]], tris[None])
        self.points.append(world.reshape(-1, 3))
        self.tris.append((per + base[:, None, None]).reshape(-1, 3))
        self.faces.append(np.tile(faces, k))
        self.tri_prim.append(np.repeat(len(self.prim_paths) + np.arange(k), len(tris)))
        self.prim_paths.extend(labels)
        self.point_ranges.extend((int(b), int(b) + v) for b in base)
        self.n_points += k * v


def load_usd(path, time=None) -> Scene:
    """Import a USD stage as a :class:`~warpshadow.Scene` (see the module docstring for what is read).

    Args:
        path: a ``.usd``/``.usda``/``.usdc``/``.usdz`` file.
        time: time code to evaluate at; ``None`` takes the stage's start time code when it authors a
            time range, else the earliest time sample of each attribute (its default if it has none).

    Returns:
        The scene in world space, with ``lights`` and ``cameras`` keyed by prim path.

    Raises:
        ImportError: usd-core is not installed.
        SceneError: the file is missing or not USD, holds no triangles, or holds non-finite geometry;
            the message names the file (and the prim).
    """
    px = _import_pxr()
    path = pathlib.Path(path)
    stage = _open_stage(px, path)
    t = _time_code(px, stage, time)
    imp = _Importer(px=px, path=path, time=t, xfc=px.UsdGeom.XformCache(t))
    root = stage.GetPseudoRoot()
    _walk(imp, root, lambda prim: np.asarray(imp.xfc.GetLocalToWorldTransform(prim)), np.eye(4)[None], [""], True)
    if imp.skipped:
        listed = "; ".join(imp.skipped[:MAX_LISTED]) + ("; ..." if len(imp.skipped) > MAX_LISTED else "")
        warnings.warn(f"{path}: skipped {len(imp.skipped)} prims: {listed}", UsdImportWarning, stacklevel=2)
    if imp.notes:
        warnings.warn(f"{path}: " + "; ".join(imp.notes[:MAX_LISTED]), UsdImportWarning, stacklevel=2)
    if not imp.tris or not sum(len(x) for x in imp.tris):
        raise SceneError(f"{path}: the stage has no geometry (no triangles from Mesh, Cube or Sphere prims)")
    return Scene.from_arrays(
        np.concatenate(imp.points),
        np.concatenate(imp.tris),
        prim_paths=imp.prim_paths,
        tri_prim=np.concatenate(imp.tri_prim),
        tri_face=np.concatenate(imp.faces),
        lights=imp.lights,
        cameras=imp.cameras,
        meters_per_unit=px.UsdGeom.GetStageMetersPerUnit(stage),
        up_axis=str(px.UsdGeom.GetStageUpAxis(stage)),
        source=str(path),
        prim_points=np.asarray(imp.point_ranges, np.int64).reshape(-1, 2),
    )


def _open_stage(px, path: pathlib.Path):
    if not path.exists():
        raise SceneError(f"{path}: no such file")
    if not path.is_file():
        raise SceneError(f"{path}: not a file")
    try:
        stage = px.Usd.Stage.Open(str(path))
    except Exception as exc:  # pxr raises Tf.ErrorException for unreadable or unknown formats
        # Keep the quoted commentary of each Tf error, not the C++ source locations.
        reason = "; ".join(re.findall(r": '([^']*)'", str(exc))) or str(exc).strip()
        raise SceneError(f"{path}: not a readable USD file ({reason})") from exc
    if stage is None:
        raise SceneError(f"{path}: not a readable USD file")
    return stage


def _time_code(px, stage, time):
    if time is not None:
        return px.Usd.TimeCode(float(time))
    if stage.HasAuthoredTimeCodeRange():
        return px.Usd.TimeCode(stage.GetStartTimeCode())
    return px.Usd.TimeCode.EarliestTime()


def _walk(imp: _Importer, root, rel_xform, placement, suffixes, top: bool) -> None:
    """Import the subtree under ``root``; a gprim's world matrices are ``rel_xform(prim) @ placement[k]``.

    The top-level walk (from the pseudo-root, default predicate) also reads lights and cameras; walks of
    point-instancer prototypes accept ``over``/``class`` prototypes and read geometry only.
    """
    Usd, UsdGeom, UsdLux = imp.px.Usd, imp.px.UsdGeom, imp.px.UsdLux
    pred = Usd.PrimDefaultPredicate if top else Usd.PrimIsActive & Usd.PrimIsLoaded
    it = iter(Usd.PrimRange(root, Usd.TraverseInstanceProxies(pred)))
    for prim in it:
        if prim.IsPseudoRoot():
            continue
        if UsdGeom.Imageable(prim).GetVisibilityAttr().Get(imp.time) == UsdGeom.Tokens.invisible:
            imp.skip(prim, "invisible")  # visibility is pruning: nothing below can be visible
            it.PruneChildren()
        elif prim.IsA(UsdGeom.PointInstancer):
            _instancer(imp, prim, rel_xform(prim), placement, suffixes)
            it.PruneChildren()  # prototypes below are imaged only through the instancer
        elif prim.IsA(UsdGeom.Gprim):
            if _skip_purpose(imp, prim):
                continue
            mats = rel_xform(prim)[None] @ placement
            _gprim(imp, prim, mats, [str(prim.GetPath()) + s for s in suffixes])
            if prim.HasAPI(UsdLux.LightAPI):
                imp.skip(prim, f"unsupported mesh light on {prim.GetTypeName()}")
        elif top and prim.HasAPI(UsdLux.LightAPI):
            if not _skip_purpose(imp, prim):
                _light(imp, prim)
        elif top and prim.IsA(UsdGeom.Camera):
            _camera(imp, prim)


def _skip_purpose(imp: _Importer, prim) -> bool:
    purpose = imp.px.UsdGeom.Imageable(prim).ComputePurpose()
    if purpose in (imp.px.UsdGeom.Tokens.guide, imp.px.UsdGeom.Tokens.proxy):
        imp.skip(prim, f"purpose {purpose}")
        return True
    return False


# --- geometry ------------------------------------------------------------------------------------


def _gprim(imp: _Importer, prim, mats, labels) -> None:
    """Tessellate one Mesh/Cube/Sphere and add it at each of the world matrices ``mats (K,4,4)``."""
    polys = _polygons(imp, prim)
    if polys is None:
        imp.skip(prim, f"unsupported {prim.GetTypeName() or 'untyped'} gprim")
        return
    points, counts, indices, holes, left_handed = polys
    if not np.all(np.isfinite(points)):
        bad = int(np.argwhere(~np.isfinite(points))[0][0])
        raise imp.error(prim.GetPath(), f"point {bad} is not finite: {points[bad].tolist()}")
    try:
        tris, faces = fan_triangulate(counts, indices, holes, len(points))
    except ValueError as exc:
        raise imp.error(prim.GetPath(), str(exc)) from exc
    if not len(tris):
        imp.skip(prim, "mesh with no faces")
        return
    if not np.all(np.isfinite(mats)):
        raise imp.error(prim.GetPath(), "world transform is not finite")
    flip = (np.linalg.det(mats[:, :3, :3]) < 0) != left_handed
    imp.add(points, tris, faces, mats, flip, labels)


def _polygons(imp: _Importer, prim):
    """``(points, counts, indices, holes, left_handed)`` of a supported gprim, else ``None``."""
    UsdGeom, t = imp.px.UsdGeom, imp.time
    if prim.IsA(UsdGeom.Mesh):
        mesh = UsdGeom.Mesh(prim)
        points = _array(mesh.GetPointsAttr().Get(t), np.float64, (-1, 3))
        counts = _array(mesh.GetFaceVertexCountsAttr().Get(t), np.int64, (-1,))
        indices = _array(mesh.GetFaceVertexIndicesAttr().Get(t), np.int64, (-1,))
        holes = _array(mesh.GetHoleIndicesAttr().Get(t), np.int64, (-1,))
        left = mesh.GetOrientationAttr().Get(t) == UsdGeom.Tokens.leftHanded
        return points, counts, indices, holes, left
    if prim.IsA(UsdGeom.Cube):
        return (*cube_polygons(float(UsdGeom.Cube(prim).GetSizeAttr().Get(t))), np.zeros(0, np.int64), False)
    if prim.IsA(UsdGeom.Sphere):
        radius = float(UsdGeom.Sphere(prim).GetRadiusAttr().Get(t))
        return (*sphere_polygons(radius), np.zeros(0, np.int64), False)
    return None


def _array(value, dtype, shape) -> np.ndarray:
    if value is None:
        return np.zeros((0, 3) if shape == (-1, 3) else (0,), dtype)
    return np.asarray(value, dtype=dtype).reshape(shape)


def fan_triangulate(counts, indices, holes=(), n_points: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Fan-triangulate polygons given USD-style ``faceVertexCounts``/``faceVertexIndices``.

    Face ``f`` with corners ``c0..c(n-1)`` gives triangles ``(c0, ck, ck+1)``, ``k = 1..n-2``. Faces
    listed in ``holes`` and faces of fewer than 3 corners give none.

    Returns:
        ``tris (T, 3)`` int64 vertex indices and ``faces (T,)`` int64 source face of each triangle.

    Raises:
        ValueError: counts negative or not summing to ``len(indices)``; indices or holes out of range.
    """
    counts = np.asarray(counts, dtype=np.int64).reshape(-1)
    indices = np.asarray(indices, dtype=np.int64).reshape(-1)
    holes = np.asarray(holes, dtype=np.int64).reshape(-1)
    if counts.size and counts.min() < 0:
        raise ValueError("faceVertexCounts has a negative entry")
    if int(counts.sum()) != len(indices):
        raise ValueError(f"faceVertexCounts sum to {int(counts.sum())} but faceVertexIndices has {len(indices)}")
    if n_points is not None and indices.size and (indices.min() < 0 or indices.max() >= n_points):
        raise ValueError(f"faceVertexIndices out of range [0, {n_points})")
    if holes.size and (holes.min() < 0 or holes.max() >= len(counts)):
        raise ValueError(f"holeIndices out of range [0, {len(counts)})")
    n_tri = np.maximum(counts - 2, 0)
    n_tri[holes] = 0
    faces = np.repeat(np.arange(len(counts)), n_tri)
    k = np.arange(len(faces)) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri) + 1
    start = (np.cumsum(counts) - counts)[faces]
    corners = np.stack([start, start + k, start + k + 1], axis=1)
    return indices[corners].reshape(-1, 3), faces


def cube_polygons(size: float = 2.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``UsdGeom.Cube`` of edge ``size`` centred at the origin: 8 points and 6 outward quads."""
    bits = np.arange(8)
    points = (np.stack([bits & 1, (bits >> 1) & 1, (bits >> 2) & 1], axis=1) - 0.5) * size
    quads = [0, 4, 6, 2, 1, 3, 7, 5, 0, 1, 5, 4, 2, 6, 7, 3, 0, 2, 3, 1, 4, 5, 7, 6]  # -x +x -y +y -z +z
    return points.astype(np.float64), np.full(6, 4, np.int64), np.asarray(quads, np.int64)


def sphere_polygons(radius: float = 1.0, segments: int = SPHERE_SEGMENTS, rings: int = SPHERE_RINGS):
    """Closed UV sphere about the z axis: pole triangles and quads between rings, all outward.

    Returns ``(points (2 + (rings-1)*segments, 3), counts, indices)``.
    """
    theta = np.pi * np.arange(1, rings) / rings
    phi = 2.0 * np.pi * np.arange(segments) / segments
    ring = np.stack([np.outer(np.sin(theta), np.cos(phi)), np.outer(np.sin(theta), np.sin(phi)),
                     np.repeat(np.cos(theta)[:, None], segments, axis=1)], axis=2).reshape(-1, 3)
    points = radius * np.concatenate([[[0.0, 0.0, 1.0]], ring, [[0.0, 0.0, -1.0]]])
    j, j1 = np.arange(segments), (np.arange(segments) + 1) % segments
    bottom = len(points) - 1
    top_caps = np.stack([np.zeros(segments, np.int64), 1 + j, 1 + j1], axis=1)
    i = np.arange(rings - 2)[:, None]
    a, b = 1 + i * segments, 1 + (i + 1) * segments
    quads = np.stack([a + j, b + j, b + j1, a + j1], axis=2).reshape(-1, 4)
    last = 1 + (rings - 2) * segments
    bottom_caps = np.stack([np.full(segments, bottom), last + j1, last + j], axis=1)
    counts = np.concatenate([np.full(segments, 3), np.full(len(quads), 4), np.full(segments, 3)])
    indices = np.concatenate([top_caps.ravel(), quads.ravel(), bottom_caps.ravel()])
    return points, counts.astype(np.int64), indices.astype(np.int64)


def _instancer(imp: _Importer, prim, rel, placement, suffixes) -> None:
    """Import every prototype of a PointInstancer at its instances (``rel``: the instancer's matrix)."""
    UsdGeom, t = imp.px.UsdGeom, imp.time
    inst = UsdGeom.PointInstancer(prim)
    xforms = inst.ComputeInstanceTransformsAtTime(
        t, t, UsdGeom.PointInstancer.IncludeProtoXform, UsdGeom.PointInstancer.IgnoreMask
    )
    xforms = np.asarray(xforms, dtype=np.float64).reshape(-1, 4, 4)
    proto_idx = _array(inst.GetProtoIndicesAttr().Get(t), np.int64, (-1,))
    targets = inst.GetPrototypesRel().GetForwardedTargets()
    if len(xforms) != len(proto_idx):
        imp.skip(prim, "point instancer whose transforms could not be computed")
        return
    if proto_idx.size and (proto_idx.min() < 0 or proto_idx.max() >= len(targets)):
        raise imp.error(prim.GetPath(), f"protoIndices out of range [0, {len(targets)})")
    mask = np.asarray(inst.ComputeMaskAtTime(t), dtype=bool).reshape(-1)
    keep = mask if mask.size == len(proto_idx) else np.ones(len(proto_idx), bool)
    for j, target in enumerate(targets):
        ids = np.flatnonzero(keep & (proto_idx == j))
        proto = prim.GetStage().GetPrimAtPath(target)
        if not ids.size:
            continue
        if not proto.IsValid():
            imp.skip(prim, f"missing prototype {target}")
            continue
        inside = target.HasPrefix(prim.GetPath())
        tag = "" if inside else f" of {prim.GetPath()}"
        # placement of instance i inside outer placement k: xform_i @ rel @ placement_k
        inner = (xforms[ids] @ rel)[None] @ placement[:, None]
        inner_suffixes = [f"[instance {i}{tag}]{s}" for s in suffixes for i in ids]
        _walk(imp, proto, _relative_to(imp, proto), inner.reshape(-1, 4, 4), inner_suffixes, False)


def _relative_to(imp: _Importer, root):
    """Transform of a prim below ``root`` relative to it; ``root``'s own transform is in the instance's."""

    def rel(prim):
        if prim == root:
            return np.eye(4)
        return np.asarray(imp.xfc.ComputeRelativeTransform(prim, root)[0], dtype=np.float64)

    return rel


# --- lights and cameras --------------------------------------------------------------------------


def _light(imp: _Importer, prim) -> None:
    """Add a UsdLux light in world space to ``imp.lights``, or record it as skipped."""
    UsdLux, t = imp.px.UsdLux, imp.time
    api = UsdLux.LightAPI(prim)
    intensity = float(api.GetIntensityAttr().Get(t)) * 2.0 ** float(api.GetExposureAttr().Get(t))
    shadow = UsdLux.ShadowAPI(prim).GetShadowEnableAttr().Get(t)
    common = dict(intensity=intensity, color=tuple(api.GetColorAttr().Get(t)), shadow=shadow is None or bool(shadow))
    m = np.asarray(imp.xfc.GetLocalToWorldTransform(prim), dtype=np.float64)
    origin, ex, ey, ez = m[3, :3], m[0, :3], m[1, :3], m[2, :3]
    sx, sy, sz = (float(np.linalg.norm(a)) for a in (ex, ey, ez))
    try:
        rotation = m[:3, :3] / np.maximum(np.array([[sx], [sy], [sz]]), 1e-300)
        light = _make_light(imp, prim, common, origin, ex, ez, (sx, sy, sz), rotation)
    except ValueError as exc:
        imp.skip(prim, f"invalid {prim.GetTypeName()}: {exc}")
        return
    if light is None:
        imp.skip(prim, f"unsupported light {prim.GetTypeName()}")
    else:
        imp.lights[str(prim.GetPath())] = light


def _make_light(imp: _Importer, prim, common, origin, ex, ez, scale, rotation) -> Light | None:
    UsdLux, t = imp.px.UsdLux, imp.time
    sx, sy, sz = scale
    if prim.IsA(UsdLux.RectLight):
        rect = UsdLux.RectLight(prim)
        w, h = float(rect.GetWidthAttr().Get(t)) * sx, float(rect.GetHeightAttr().Get(t)) * sy
        return RectLight(center=origin, normal=-ez, u_axis=ex, width=w, height=h, **common)
    if prim.IsA(UsdLux.DiskLight):
        radius = float(UsdLux.DiskLight(prim).GetRadiusAttr().Get(t)) * math.sqrt(sx * sy)
        return DiskLight(center=origin, normal=-ez, radius=radius, **common)
    if prim.IsA(UsdLux.DistantLight):
        angle = float(UsdLux.DistantLight(prim).GetAngleAttr().Get(t))
        return DirectionalLight(direction=-ez, angle_deg=angle, **common)
    if prim.IsA(UsdLux.CylinderLight):
        cyl = UsdLux.CylinderLight(prim)
        if bool(cyl.GetTreatAsLineAttr().Get(t)):
            return None  # a line light: no side to sample
        length = float(cyl.GetLengthAttr().Get(t)) * sx
        radius = float(cyl.GetRadiusAttr().Get(t)) * math.sqrt(sy * sz)
        return CylinderLight(center=origin, axis=ex, radius=radius, length=length, **common)
    if prim.IsA(UsdLux.DomeLight):
        return DomeLight(texture_file=_dome_texture(imp, UsdLux.DomeLight(prim)), rotation=rotation, **common)
    if prim.IsA(UsdLux.DomeLight_1):
        dome = UsdLux.DomeLight_1(prim)
        pole = str(dome.GetPoleAxisAttr().Get(t) or "scene")
        if pole == "Z" or (pole == "scene" and str(imp.px.UsdGeom.GetStageUpAxis(prim.GetStage())) == "Z"):
            # the dome's pole (its texture's +Y) turned onto +Z before its own transform: Rx(+90)
            rotation = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]) @ rotation
        return DomeLight(texture_file=_dome_texture(imp, dome), rotation=rotation, **common)
    if prim.IsA(UsdLux.SphereLight):
        sphere = UsdLux.SphereLight(prim)
        radius = float(sphere.GetRadiusAttr().Get(t)) * (sx * sy * sz) ** (1.0 / 3.0)
        if not (bool(sphere.GetTreatAsPointAttr().Get(t)) or radius == 0.0):
            return SphereLight(center=origin, radius=radius, **common)
        cone = UsdLux.ShapingAPI(prim).GetShapingConeAngleAttr().Get(t)
        if cone is not None and float(cone) < 180.0:
            return SpotLight(position=origin, direction=-ez, cone_angle_deg=float(cone), **common)
        return PointLight(position=origin, **common)
    return None


def _dome_texture(imp: _Importer, dome) -> str | None:
    """The dome's latitude-longitude EXR, resolved; ``None`` (a uniform dome, noted in the warning)
    when it authors none, or one that is missing, not an EXR or not in latitude-longitude form."""
    t, prim = imp.time, dome.GetPrim()
    asset = dome.GetTextureFileAttr().Get(t)
    if asset is None or not asset.path:
        return None
    fmt = str(dome.GetTextureFormatAttr().Get(t) or "automatic")
    resolved = asset.resolvedPath or ""
    if fmt not in ("automatic", "latlong"):
        reason = f"texture format {fmt}"
    elif not resolved:
        reason = f"texture {asset.path} not found"
    elif not resolved.lower().endswith(".exr"):
        reason = f"texture {asset.path} is not an EXR"
    else:
        return resolved
    imp.notes.append(f"{prim.GetPath()}: DomeLight {reason}, read as a uniform dome")
    return None


def _camera(imp: _Importer, prim) -> None:
    """Add a perspective UsdGeom.Camera (world transform included) to ``imp.cameras``."""
    Gf = imp.px.Gf
    cam = imp.px.UsdGeom.Camera(prim).GetCamera(imp.time)
    if cam.projection != Gf.Camera.Perspective:
        imp.skip(prim, "orthographic camera")
        return
    frustum = cam.frustum
    position = np.asarray(frustum.GetPosition(), dtype=np.float64)
    forward = np.asarray(frustum.ComputeViewDirection(), dtype=np.float64)
    fov = math.degrees(2.0 * math.atan(cam.verticalAperture / (2.0 * cam.focalLength)))
    try:
        imp.cameras[str(prim.GetPath())] = Camera(
            position=position,
            target=position + forward / np.linalg.norm(forward),
            up=tuple(frustum.ComputeUpVector()),
            fov_y_deg=fov,
            near=float(cam.clippingRange.min),
            aspect=cam.horizontalAperture / cam.verticalAperture,
        )
    except (ValueError, ZeroDivisionError) as exc:
        imp.skip(prim, f"invalid camera: {exc}")


# --- shadow and light linking --------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class LightLinks:
    """Which of a scene's prims (entries of ``Scene.prim_paths``) cast a light's shadows and which
    it lights (UsdLux ``ShadowAPI`` and the light's ``collection:shadowLink`` /
    ``collection:lightLink``).

    Attributes:
        casters: ``(P,)`` bool, or ``None`` when every prim casts (the default collections).
            ``inputs:shadow:enable = false`` makes it all False: nothing casts.
        receivers: ``(P,)`` bool, or ``None`` when the light lights every prim.
    """

    casters: np.ndarray | None
    receivers: np.ndarray | None


def light_links(path, scene: Scene, light_path: str, time=None) -> LightLinks:
    """The links of light ``light_path`` of the stage at ``path`` over ``scene`` (loaded from it).

    Membership is ``UsdCollectionAPI``'s (``ComputeMembershipQuery``: includes, excludes,
    ``includeRoot``, expansion rules), asked of each prim entry's path; a point instance's entry
    (``/Protos/Pine/Crown[instance 3 of /World/Trees]``) is a member when its prototype path is, or
    any instancer it is placed by.
    """
    px = _import_pxr()
    stage = _open_stage(px, pathlib.Path(path))
    prim = stage.GetPrimAtPath(light_path)
    if not prim.IsValid() or not prim.HasAPI(px.UsdLux.LightAPI):
        raise SceneError(f"{path}: no light {light_path!r}")
    t = _time_code(px, stage, time)
    api = px.UsdLux.LightAPI(prim)
    shadow = px.UsdLux.ShadowAPI(prim).GetShadowEnableAttr().Get(t)
    n = len(scene.prim_paths)
    if shadow is not None and not bool(shadow):
        casters = np.zeros(n, bool)
    else:
        casters = _members(px, api.GetShadowLinkCollectionAPI(), scene.prim_paths)
    return LightLinks(casters=casters, receivers=_members(px, api.GetLightLinkCollectionAPI(), scene.prim_paths))


_BRACKET = re.compile(r"\[instance \d+(?: of (?P<inst>[^\]]+))?\]")


def _members(px, collection, labels) -> np.ndarray | None:
    """``(P,)`` bool membership of each label's prim, or ``None`` when the collection holds all."""
    include_root = collection.GetIncludeRootAttr().Get()
    if (include_root is None or bool(include_root)) and not collection.GetIncludesRel().GetTargets() \
            and not collection.GetExcludesRel().GetTargets():
        return None  # UsdLux's default: everything
    query = collection.ComputeMembershipQuery()
    Sdf = __import__("pxr.Sdf", fromlist=["Sdf"])
    out = np.zeros(len(labels), bool)
    for k, label in enumerate(labels):
        base = label.split("[", 1)[0]
        paths = [base] + [m["inst"] for m in _BRACKET.finditer(label) if m["inst"]]
        out[k] = any(query.IsPathIncluded(Sdf.Path(p)) for p in paths if p)
    return out
