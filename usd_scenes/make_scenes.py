"""Write the sample scenes cornell.usda, tree.usda and city.usda next to this file.

Run ``python usd_scenes/make_scenes.py``. Needs only usd-core (pxr) and numpy; the output is
deterministic (fixed seeds, coordinates rounded to 4 decimals). Every scene is Y up, metersPerUnit 1,
with a camera at /World/Camera. What each scene exercises: README.md beside this file.
"""

from __future__ import annotations

import pathlib

import numpy as np
from pxr import Gf, Usd, UsdGeom, UsdLux, Vt

HERE = pathlib.Path(__file__).resolve().parent
DIGITS = 4  # coordinate rounding: keeps files small and byte-identical across runs


# --- polygon soups: (points (V,3), faceVertexCounts, faceVertexIndices), right-handed, outward ---


def box(size, base_at_zero: bool = True):
    """Axis-aligned box of ``size = (w, h, d)`` centred on x and z, its base at y = 0 (or centred)."""
    w, h, d = size
    bits = np.arange(8)
    pts = (np.stack([bits & 1, (bits >> 1) & 1, (bits >> 2) & 1], axis=1) - 0.5) * (w, h, d)
    if base_at_zero:
        pts[:, 1] += h / 2
    quads = [0, 4, 6, 2, 1, 3, 7, 5, 0, 1, 5, 4, 2, 6, 7, 3, 0, 2, 3, 1, 4, 5, 7, 6]
    return pts, [4] * 6, quads


def grid(nx: int, nz: int, x_range, z_range, height=None, flip: bool = False):
    """``nx x nz`` quads over the xz rectangle, facing +Y (``flip``: -Y); ``height(x, z)`` gives y."""
    xs = np.linspace(*x_range, nx + 1)
    zs = np.linspace(*z_range, nz + 1)
    gx, gz = np.meshgrid(xs, zs, indexing="ij")
    gy = np.zeros_like(gx) if height is None else height(gx, gz)
    pts = np.stack([gx, gy, gz], axis=-1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(nx), np.arange(nz), indexing="ij")
    v = (i * (nz + 1) + j).ravel()
    quads = np.stack([v, v + 1, v + nz + 2, v + nz + 1], axis=1)
    if flip:
        quads = quads[:, ::-1]
    return pts, [4] * len(quads), quads.ravel()


def cylinder(r_bottom: float, r_top: float, y0: float, y1: float, segments: int = 16):
    """Closed (capped) truncated cone about the y axis."""
    phi = 2 * np.pi * np.arange(segments) / segments
    ring = np.stack([np.cos(phi), np.zeros(segments), -np.sin(phi)], axis=1)  # counter-clockwise seen from +y
    pts = np.concatenate([ring * r_bottom + (0, y0, 0), ring * r_top + (0, y1, 0)])
    j, j1 = np.arange(segments), (np.arange(segments) + 1) % segments
    sides = np.stack([j, j1, segments + j1, segments + j], axis=1)
    counts = [4] * segments + [segments, segments]
    indices = np.concatenate([sides.ravel(), j[::-1], segments + j])
    return pts, counts, indices


def leaf(length: float, width: float, thickness: float):
    """A flattened octahedron: a closed diamond-shaped leaf in the xz plane, 6 points, 8 triangles."""
    pts = np.array([[length, 0, 0], [-length, 0, 0], [0, thickness, 0], [0, -thickness, 0],
                    [0, 0, width], [0, 0, -width]], dtype=np.float64)
    tris = [0, 2, 4, 4, 2, 1, 1, 2, 5, 5, 2, 0, 0, 4, 3, 4, 1, 3, 1, 5, 3, 5, 0, 3]
    return pts, [3] * 8, tris


def pyramid(w: float, d: float, y0: float, y1: float):
    """Closed four-sided pyramid: base ``w x d`` at y0, apex at y1."""
    pts = np.array([[-w / 2, y0, -d / 2], [w / 2, y0, -d / 2], [w / 2, y0, d / 2], [-w / 2, y0, d / 2],
                    [0, y1, 0]], dtype=np.float64)
    return pts, [4, 3, 3, 3, 3], [0, 1, 2, 3, 0, 4, 1, 1, 4, 2, 2, 4, 3, 3, 4, 0]


def gable(w: float, d: float, y0: float, y1: float):
    """Closed triangular prism roof: ridge along z at height y1 over a ``w x d`` base at y0."""
    pts = np.array([[-w / 2, y0, -d / 2], [w / 2, y0, -d / 2], [0, y1, -d / 2],
                    [-w / 2, y0, d / 2], [w / 2, y0, d / 2], [0, y1, d / 2]], dtype=np.float64)
    return pts, [3, 3, 4, 4, 4], [0, 2, 1, 3, 4, 5, 0, 1, 4, 3, 1, 2, 5, 4, 2, 0, 3, 5]


def signed_volume(pts, counts, indices) -> float:
    """Volume enclosed by a closed polygon soup (positive when it faces outward)."""
    pts, idx, vol, start = np.asarray(pts), np.asarray(indices), 0.0, 0
    for c in counts:
        f = pts[idx[start:start + c]]
        for k in range(1, c - 1):
            vol += float(np.dot(f[0], np.cross(f[k], f[k + 1]))) / 6.0
        start += c
    return vol


# --- authoring helpers ---------------------------------------------------------------------------


def new_stage(name: str) -> Usd.Stage:
    stage = Usd.Stage.CreateNew(str(HERE / name))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    return stage


def mesh(stage, path: str, soup, *, translate=None, rotate_y=None, scale=None) -> UsdGeom.Mesh:
    """Define a Mesh prim (subdivisionScheme none) from a polygon soup, with optional xform ops."""
    pts, counts, indices = soup
    pts = np.round(np.asarray(pts, dtype=np.float64), DIGITS)
    m = UsdGeom.Mesh.Define(stage, path)
    m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)))
    m.CreateFaceVertexCountsAttr(Vt.IntArray([int(c) for c in counts]))
    m.CreateFaceVertexIndicesAttr(Vt.IntArray([int(i) for i in np.asarray(indices).ravel()]))
    m.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    m.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*pts.min(axis=0)), Gf.Vec3f(*pts.max(axis=0))]))
    xform_ops(m, translate=translate, rotate_y=rotate_y, scale=scale)
    return m


def xform_ops(xformable, *, translate=None, rotate_y=None, rotate_x=None, scale=None) -> None:
    if translate is not None:
        xformable.AddTranslateOp().Set(Gf.Vec3d(*map(float, translate)))
    if rotate_y is not None:
        xformable.AddRotateYOp().Set(float(rotate_y))
    if rotate_x is not None:
        xformable.AddRotateXOp().Set(float(rotate_x))
    if scale is not None:
        xformable.AddScaleOp().Set(Gf.Vec3f(*map(float, scale)))


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> Gf.Matrix4d:
    """Local-to-world matrix of a prim at ``eye`` whose -Z axis points at ``target`` (+Y near ``up``)."""
    return Gf.Matrix4d().SetLookAt(Gf.Vec3d(*eye), Gf.Vec3d(*target), Gf.Vec3d(*up)).GetInverse()


def camera(stage, eye, target, *, focal: float, h_aperture: float, v_aperture: float) -> None:
    cam = UsdGeom.Camera.Define(stage, "/World/Camera")
    cam.CreateFocalLengthAttr(float(focal))
    cam.CreateHorizontalApertureAttr(float(h_aperture))
    cam.CreateVerticalApertureAttr(float(v_aperture))
    cam.CreateClippingRangeAttr(Gf.Vec2f(0.05, 1000.0))
    cam.AddTransformOp().Set(look_at(eye, target))


def light_common(light, intensity: float, color, exposure: float = 0.0) -> None:
    api = UsdLux.LightAPI(light)
    api.CreateIntensityAttr(float(intensity))
    api.CreateExposureAttr(float(exposure))
    api.CreateColorAttr(Gf.Vec3f(*color))


def random_rotations(rng, n: int) -> np.ndarray:
    """``(n, 3, 3)`` uniformly random rotation matrices (row-vector convention: ``p @ R``)."""
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    r = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                  2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                  2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1)
    return r.reshape(n, 3, 3).transpose(0, 2, 1)


# --- the scenes ----------------------------------------------------------------------------------

HALF = 2.75  # Cornell room half-width: the room is 5.5 units on each side


def make_cornell() -> None:
    stage = new_stage("cornell.usda")
    UsdGeom.Xform.Define(stage, "/World/Room")
    n, lo, hi = 16, -HALF, HALF
    floor = grid(n, n, (lo, hi), (lo, hi))
    mesh(stage, "/World/Room/Floor", floor)
    mesh(stage, "/World/Room/Ceiling", grid(n, n, (lo, hi), (lo, hi), flip=True), translate=(0, 2 * HALF, 0))
    # Walls: the floor grid turned upright; each faces into the room.
    walls = {"BackWall": ((0, HALF, lo), 90, 0), "FrontWall": ((0, HALF, hi), -90, 0),
             "LeftWall": ((lo, HALF, 0), 90, 90), "RightWall": ((hi, HALF, 0), 90, -90)}
    for name, (pos, rot_x, rot_y) in walls.items():
        m = mesh(stage, f"/World/Room/{name}", floor)
        m.AddTranslateOp().Set(Gf.Vec3d(*pos))
        m.AddRotateYOp().Set(float(rot_y))
        m.AddRotateXOp().Set(float(rot_x))
    UsdGeom.Xform.Define(stage, "/World/Blocks")
    mesh(stage, "/World/Blocks/Tall", box((1.65, 3.3, 1.65)), translate=(-0.95, 0, -0.8), rotate_y=17)
    mesh(stage, "/World/Blocks/Short", box((1.65, 1.65, 1.65)), translate=(0.95, 0, 0.85), rotate_y=-17)
    light = UsdLux.RectLight.Define(stage, "/World/CeilingLight")
    light.CreateWidthAttr(1.3)
    light.CreateHeightAttr(1.05)
    light_common(light, 20.0, (1.0, 0.85, 0.7))
    xform_ops(light, translate=(0, 2 * HALF - 0.05, 0), rotate_x=-90)  # local -Z (emission) -> world -Y
    camera(stage, (0.6, 5.0, HALF - 0.1), (0, 0.0, -0.6), focal=14.0, h_aperture=24.0, v_aperture=18.0)
    stage.GetRootLayer().Save()


def terrain_height(x, z):
    return 0.25 * np.sin(0.45 * x) * np.cos(0.38 * z) + 0.12 * np.sin(1.3 * x + 0.7 * z) - 0.1


def make_tree(n_leaves: int = 3000, seed: int = 7) -> None:
    stage = new_stage("tree.usda")
    mesh(stage, "/World/Terrain", grid(64, 64, (-16, 16), (-16, 16), height=terrain_height))
    UsdGeom.Xform.Define(stage, "/World/Tree")
    mesh(stage, "/World/Tree/Trunk", cylinder(0.32, 0.2, -0.4, 4.6))
    UsdGeom.Scope.Define(stage, "/World/Tree/Leaves")
    rng = np.random.default_rng(seed)
    # Crown: an ellipsoid shell, denser outside (r in [0.45, 1] of the radii).
    d = rng.normal(size=(n_leaves, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = (0.45**3 + (1 - 0.45**3) * rng.random(n_leaves)) ** (1 / 3)
    centres = (0.0, 6.0, 0.0) + d * r[:, None] * (2.8, 2.0, 2.8)
    rot = random_rotations(rng, n_leaves)
    size = 0.8 + 0.4 * rng.random(n_leaves)
    base_pts, counts, indices = leaf(0.2, 0.1, 0.015)
    for k in range(n_leaves):
        pts = (base_pts * size[k]) @ rot[k] + centres[k]
        mesh(stage, f"/World/Tree/Leaves/Leaf_{k:04d}", (pts, counts, indices))
    sun = UsdLux.DistantLight.Define(stage, "/World/Sun")
    sun.CreateAngleAttr(0.53)
    light_common(sun, 3.0, (1.0, 0.95, 0.85))
    direction = np.array([0.35, -1.0, -0.25])  # the way sunlight travels: down, at an angle
    sun.AddTransformOp().Set(look_at((0, 0, 0), direction, up=(0, 0, -1)))
    lamp = UsdLux.SphereLight.Define(stage, "/World/Lamp")
    lamp.CreateTreatAsPointAttr(True)
    lamp.CreateRadiusAttr(0.0)
    light_common(lamp, 50.0, (1.0, 1.0, 1.0), exposure=1.0)
    xform_ops(lamp, translate=(1.5, 10.5, 1.0))
    camera(stage, (0, 3.5, 16), (0, 4.5, 0), focal=35.0, h_aperture=36.0, v_aperture=24.0)
    stage.GetRootLayer().Save()


BUILDINGS = {  # prototype name -> its parts: (part name, polygon soup)
    "Tower": [("Body", box((4, 12, 4))), ("Roof", pyramid(4, 4, 12, 14.5))],
    "Slab": [("Body", box((8, 4, 6)))],
    "House": [("Body", box((3, 2.5, 4))), ("Roof", gable(3.4, 4.4, 2.5, 4.0))],
}


def make_prototypes(stage) -> None:
    """Building prototypes under a ``class`` prim: referenced by instances, never imaged themselves."""
    stage.CreateClassPrim("/World/Prototypes")
    for name, parts in BUILDINGS.items():
        UsdGeom.Xform.Define(stage, f"/World/Prototypes/{name}")
        for part, soup in parts:
            mesh(stage, f"/World/Prototypes/{name}/{part}", soup)
    hvac = UsdGeom.Cube.Define(stage, "/World/Prototypes/Slab/Hvac")  # a Cube gprim inside instances
    xform_ops(hvac, translate=(1.5, 4.5, 0.5), scale=(1.0, 0.5, 1.5))


def make_blocks(stage, rng) -> None:
    UsdGeom.Xform.Define(stage, "/World/City")
    names = list(BUILDINGS)
    for row in range(5):
        for col in range(5):
            if (row, col) == (2, 2):
                continue  # the plaza, where the point instancer puts its trees
            block = UsdGeom.Xform.Define(stage, f"/World/City/Block_{row}_{col}")
            proto = names[(row * 5 + col) % len(names)]
            block.GetPrim().GetReferences().AddInternalReference(f"/World/Prototypes/{proto}")
            block.GetPrim().SetInstanceable(True)
            xform_ops(block, translate=(14.0 * (col - 2), 0, 14.0 * (row - 2)), rotate_y=90 * int(rng.integers(4)),
                      scale=(1.0, float(np.round(0.8 + 0.6 * rng.random(), 2)), 1.0))


def make_scatter(stage, rng, n: int = 60) -> None:
    """A PointInstancer of trees (Cube trunk + Sphere crown) and bushes (a flattened Sphere)."""
    inst = UsdGeom.PointInstancer.Define(stage, "/World/City/Scatter")
    UsdGeom.Scope.Define(stage, "/World/City/Scatter/Prototypes")
    UsdGeom.Xform.Define(stage, "/World/City/Scatter/Prototypes/Tree")
    trunk = UsdGeom.Cube.Define(stage, "/World/City/Scatter/Prototypes/Tree/Trunk")
    xform_ops(trunk, translate=(0, 1.0, 0), scale=(0.15, 1.0, 0.15))
    crown = UsdGeom.Sphere.Define(stage, "/World/City/Scatter/Prototypes/Tree/Crown")
    crown.CreateRadiusAttr(1.2)
    xform_ops(crown, translate=(0, 2.8, 0))
    bush = UsdGeom.Sphere.Define(stage, "/World/City/Scatter/Prototypes/Bush")
    bush.CreateRadiusAttr(0.6)
    xform_ops(bush, translate=(0, 0.25, 0), scale=(1.0, 0.6, 1.0))
    inst.CreatePrototypesRel().SetTargets(["/World/City/Scatter/Prototypes/Tree", "/World/City/Scatter/Prototypes/Bush"])
    # Positions on the streets (x or z near an odd multiple of 7) and, for the first 12, in the plaza.
    along = np.round(rng.uniform(-34, 34, n), 2)
    across = 7.0 * rng.choice([-3, -1, 1, 3], n) + np.round(rng.uniform(-1.0, 1.0, n), 2)
    on_x = rng.random(n) < 0.5
    pos = np.stack([np.where(on_x, along, across), np.zeros(n), np.where(on_x, across, along)], axis=1)
    pos[:12, [0, 2]] = np.round(rng.uniform(-4.5, 4.5, (12, 2)), 2)
    yaw = np.radians(rng.uniform(0, 360, n))
    quats = [Gf.Quath(float(np.cos(a / 2)), 0.0, float(np.sin(a / 2)), 0.0) for a in yaw]
    s = np.round(rng.uniform(0.7, 1.3, n), 2)
    inst.CreateProtoIndicesAttr(Vt.IntArray([int(i) for i in (rng.random(n) < 0.3)]))
    inst.CreatePositionsAttr(Vt.Vec3fArray.FromNumpy(pos.astype(np.float32)))
    inst.CreateOrientationsAttr(Vt.QuathArray(quats))
    inst.CreateScalesAttr(Vt.Vec3fArray.FromNumpy(np.stack([s, s, s], axis=1).astype(np.float32)))


def make_city(seed: int = 11) -> None:
    stage = new_stage("city.usda")
    mesh(stage, "/World/Ground", grid(32, 32, (-40, 40), (-40, 40)))
    make_prototypes(stage)
    rng = np.random.default_rng(seed)
    make_blocks(stage, rng)
    make_scatter(stage, rng)
    sky = UsdLux.DiskLight.Define(stage, "/World/SkyDisk")
    sky.CreateRadiusAttr(6.0)
    light_common(sky, 30.0, (0.9, 0.95, 1.0))
    xform_ops(sky, translate=(5, 45, -3), rotate_x=-90)  # local -Z (emission) -> world -Y
    camera(stage, (48, 36, 48), (0, 0, 0), focal=28.0, h_aperture=36.0, v_aperture=24.0)
    stage.GetRootLayer().Save()


def _check_soups() -> None:
    for soup in [box((1, 2, 3)), cylinder(1, 0.5, 0, 2), leaf(0.2, 0.1, 0.015), pyramid(4, 4, 0, 2), gable(3, 4, 0, 1)]:
        assert signed_volume(*soup) > 0, "a closed part faces inward"


def main() -> None:
    _check_soups()
    make_cornell()
    make_tree()
    make_city()
    for name in ("cornell.usda", "tree.usda", "city.usda"):
        print(f"{name}: {(HERE / name).stat().st_size / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
