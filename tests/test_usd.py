"""USD import: transforms, winding, triangulation, instancing, visibility, lights, cameras, errors.

Stages are authored in ``tmp_path``; expected values are worked out by hand in the comments (USD
xformOps apply right to left: ``xformOpOrder = [translate, rotate, scale]`` scales first).
"""

import math
import subprocess
import sys
import warnings

import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, Vt  # noqa: E402

import warpshadow as ws  # noqa: E402
from warpshadow.usd import UsdImportWarning, fan_triangulate, load_usd  # noqa: E402

TRI = [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)]


# --- helpers ---------------------------------------------------------------------------------------


def new_stage(tmp_path, name="s.usda"):
    path = tmp_path / name
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    return stage, path


def add_mesh(stage, path, points, counts=None, indices=None, **attrs):
    m = UsdGeom.Mesh.Define(stage, path)
    m.CreatePointsAttr([Gf.Vec3f(*p) for p in points])
    m.CreateFaceVertexCountsAttr(counts if counts is not None else [len(points)])
    m.CreateFaceVertexIndicesAttr(indices if indices is not None else list(range(len(points))))
    if "orientation" in attrs:
        m.CreateOrientationAttr(attrs["orientation"])
    if "holes" in attrs:
        m.CreateHoleIndicesAttr(attrs["holes"])
    return m


def add_box(stage, path):
    """Unit cube [0,1]^3 as an outward-facing Mesh."""
    pts = [(x, y, z) for z in (0, 1) for y in (0, 1) for x in (0, 1)]
    quads = [0, 4, 6, 2, 1, 3, 7, 5, 0, 1, 5, 4, 2, 6, 7, 3, 0, 2, 3, 1, 4, 5, 7, 6]
    return add_mesh(stage, path, pts, [4] * 6, quads)


def load(stage, path, **kw):
    stage.GetRootLayer().Save()
    return load_usd(path, **kw)


def tri_points(scene, prim_path):
    """(T, 3, 3) world corners of the triangles of one prim, in winding order."""
    pid = scene.prim_paths.index(prim_path)
    return scene.points[scene.indices[scene.tri_prim == pid]].astype(np.float64)


def geometric_normals(corners):
    n = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def signed_volume(corners) -> float:
    return float(np.einsum("ij,ij->i", corners[:, 0], np.cross(corners[:, 1], corners[:, 2])).sum() / 6.0)


def per_prim_volumes(scene) -> np.ndarray:
    c = scene.points[scene.indices].astype(np.float64)
    v = np.einsum("ij,ij->i", c[:, 0], np.cross(c[:, 1], c[:, 2])) / 6.0
    return np.bincount(scene.tri_prim, weights=v, minlength=len(scene.prim_paths))


def is_closed(indices) -> bool:
    """Every directed edge is matched by exactly one opposite edge (closed and consistently wound)."""
    e = np.concatenate([indices[:, [0, 1]], indices[:, [1, 2]], indices[:, [2, 0]]])
    fwd = {tuple(x) for x in e.tolist()}
    return len(fwd) == len(e) and all((b, a) in fwd for a, b in fwd)


# --- geometry and transforms -------------------------------------------------------------------------


def test_nested_transforms(tmp_path):
    stage, path = new_stage(tmp_path)
    parent = UsdGeom.Xform.Define(stage, "/World")
    parent.AddTranslateOp().Set((1, 2, 3))
    parent.AddRotateZOp().Set(90)
    parent.AddScaleOp().Set((2, 2, 2))
    child = add_mesh(stage, "/World/Tri", TRI)
    child.AddTranslateOp().Set((0, 1, 0))
    child.AddRotateXOp().Set(90)
    child.AddScaleOp().Set((1, 2, 3))
    scene = load(stage, path)
    # (1,0,0): scale -> (1,0,0), Rx90 -> (1,0,0), +(0,1,0) -> (1,1,0); x2 -> (2,2,0), Rz90 -> (-2,2,0), + -> (-1,4,3)
    # (0,1,0): -> (0,2,0) -> (0,0,2) -> (0,1,2); -> (0,2,4) -> (-2,0,4) -> (-1,2,7)
    # (0,0,1): -> (0,0,3) -> (0,-3,0) -> (0,-2,0); -> (0,-4,0) -> (4,0,0) -> (5,2,3)
    expected = [[-1, 4, 3], [-1, 2, 7], [5, 2, 3]]
    np.testing.assert_allclose(tri_points(scene, "/World/Tri")[0], expected, atol=1e-5)
    assert scene.points.dtype == np.float32 and scene.indices.dtype == np.int32
    assert scene.source == str(path)


def test_left_handed_and_mirror_transforms_flip_winding(tmp_path):
    stage, path = new_stage(tmp_path)
    flat = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]  # right-handed normal +Z
    add_mesh(stage, "/R", flat)
    add_mesh(stage, "/L", flat, orientation="leftHanded")
    add_mesh(stage, "/M", flat).AddScaleOp().Set((-1, 1, 1))  # mirror: the true normal stays +Z
    add_mesh(stage, "/LM", flat, orientation="leftHanded").AddScaleOp().Set((-1, 1, 1))
    box = add_box(stage, "/Box")
    box.AddTranslateOp().Set((5, 0, 0))
    box.AddScaleOp().Set((1, -2, 1))  # a mirrored closed box must stay outward-facing
    scene = load(stage, path)
    z = {p: geometric_normals(tri_points(scene, p))[0][2] for p in ("/R", "/L", "/M", "/LM")}
    assert z == pytest.approx({"/R": 1.0, "/L": -1.0, "/M": 1.0, "/LM": -1.0})
    np.testing.assert_allclose(tri_points(scene, "/M")[0][:, 0], [0, 0, -1])  # x of a, c, b: rewound
    assert signed_volume(tri_points(scene, "/Box")) == pytest.approx(2.0)


def test_polygons_fan_triangulated_with_face_map_and_holes(tmp_path):
    stage, path = new_stage(tmp_path)
    pts = [(float(i), float(i * i % 7), float(i % 3)) for i in range(30)]
    counts = [4, 5, 2, 3, 6]  # quad, pentagon, a 2-gon (skipped), a triangle (a hole), hexagon
    indices = [10, 11, 12, 13, 20, 21, 22, 23, 24, 1, 2, 3, 4, 5, 0, 9, 8, 7, 6, 29]
    add_mesh(stage, "/Poly", pts, counts, indices, holes=[3])
    scene = load(stage, path)
    expected = [[10, 11, 12], [10, 12, 13], [20, 21, 22], [20, 22, 23], [20, 23, 24],
                [0, 9, 8], [0, 8, 7], [0, 7, 6], [0, 6, 29]]
    np.testing.assert_array_equal(scene.indices, expected)
    np.testing.assert_array_equal(scene.tri_face, [0, 0, 1, 1, 1, 4, 4, 4, 4])
    np.testing.assert_allclose(scene.points, np.asarray(pts, np.float32))


def test_fan_triangulate_rejects_bad_topology():
    with pytest.raises(ValueError, match="sum to 4"):
        fan_triangulate([4], [0, 1, 2])
    with pytest.raises(ValueError, match="out of range"):
        fan_triangulate([3], [0, 1, 5], n_points=3)
    with pytest.raises(ValueError, match="holeIndices"):
        fan_triangulate([3], [0, 1, 2], holes=[1])


def test_cube_and_sphere_gprims(tmp_path):
    stage, path = new_stage(tmp_path)
    cube = UsdGeom.Cube.Define(stage, "/Cube")
    cube.CreateSizeAttr(3.0)
    cube.AddTranslateOp().Set((10, 0, 0))
    sphere = UsdGeom.Sphere.Define(stage, "/Sphere")
    sphere.CreateRadiusAttr(2.0)
    UsdGeom.Cube.Define(stage, "/DefaultCube").AddTranslateOp().Set((0, 10, 0))
    scene = load(stage, path)
    c = tri_points(scene, "/Cube")
    np.testing.assert_allclose([c.reshape(-1, 3).min(0), c.reshape(-1, 3).max(0)], [[8.5, -1.5, -1.5], [11.5, 1.5, 1.5]])
    assert len(c) == 12 and signed_volume(c - (10, 0, 0)) == pytest.approx(27.0)
    d = tri_points(scene, "/DefaultCube").reshape(-1, 3)  # default size 2
    np.testing.assert_allclose([d.min(0), d.max(0)], [[-1, 9, -1], [1, 11, 1]])
    s = tri_points(scene, "/Sphere")
    np.testing.assert_allclose([s.reshape(-1, 3).min(0), s.reshape(-1, 3).max(0)], [[-2, -2, -2], [2, 2, 2]], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(s.reshape(-1, 3), axis=1), 2.0, rtol=1e-6)
    vol = signed_volume(s)
    assert 0.9 * (4 / 3) * math.pi * 8 < vol < (4 / 3) * math.pi * 8  # outward, inscribed
    sid = scene.prim_paths.index("/Sphere")
    assert is_closed(scene.indices[scene.tri_prim == sid])
    assert np.all(np.einsum("ij,ij->i", geometric_normals(s), s.mean(axis=1)) > 0)  # every face outward


# --- instancing ---------------------------------------------------------------------------------------


def test_instanceable_references(tmp_path):
    stage, path = new_stage(tmp_path)
    stage.CreateClassPrim("/Protos")
    UsdGeom.Xform.Define(stage, "/Protos/Thing")
    add_mesh(stage, "/Protos/Thing/Tri", TRI)
    a = UsdGeom.Xform.Define(stage, "/World/A")
    a.AddTranslateOp().Set((10, 0, 0))
    b = UsdGeom.Xform.Define(stage, "/World/B")
    b.AddTranslateOp().Set((0, 0, -5))
    b.AddRotateYOp().Set(90)
    for x in (a, b):
        x.GetPrim().GetReferences().AddInternalReference("/Protos/Thing")
        x.GetPrim().SetInstanceable(True)
    scene = load(stage, path)
    assert sorted(scene.prim_paths) == ["/World/A/Tri", "/World/B/Tri"]  # the class prototype is not imaged
    np.testing.assert_allclose(tri_points(scene, "/World/A/Tri")[0], np.add(TRI, (10, 0, 0)), atol=1e-6)
    # Ry90: (x, y, z) -> (z, y, -x); then + (0, 0, -5)
    np.testing.assert_allclose(tri_points(scene, "/World/B/Tri")[0], [[0, 0, -6], [0, 1, -5], [1, 0, -5]], atol=1e-6)


def test_point_instancer(tmp_path):
    stage, path = new_stage(tmp_path)
    inst = UsdGeom.PointInstancer.Define(stage, "/World/Inst")
    inst.AddTranslateOp().Set((0, 10, 0))
    UsdGeom.Xform.Define(stage, "/World/Inst/Protos/P").AddTranslateOp().Set((0, 0, 1))  # prototype root xform
    add_mesh(stage, "/World/Inst/Protos/P/M", [(1, 0, 0), (0, 1, 0), (0, 0, 0)])  # normal +Z
    inst.CreatePrototypesRel().SetTargets(["/World/Inst/Protos/P"])
    inst.CreateProtoIndicesAttr([0, 0, 0, 0])
    inst.CreatePositionsAttr([(1, 0, 0), (0, 2, 0), (0, 0, 3), (50, 50, 50)])
    h = math.sqrt(0.5)
    inst.CreateOrientationsAttr(Vt.QuathArray([Gf.Quath(1, 0, 0, 0), Gf.Quath(h, 0, 0, h),
                                               Gf.Quath(0, 0, 1, 0), Gf.Quath(1, 0, 0, 0)]))
    inst.CreateScalesAttr([(1, 1, 1), (2, 2, 2), (1, 1, -1), (1, 1, 1)])
    inst.CreateInvisibleIdsAttr([3])
    scene = load(stage, path)
    assert scene.num_triangles == 3  # the prototype itself is not imaged, instance 3 is masked
    # proto-space corners a=(1,0,1) b=(0,1,1) c=(0,0,1); then scale, rotate, + position, + (0,10,0)
    expected = {
        0: [[2, 10, 1], [1, 11, 1], [1, 10, 1]],
        1: [[0, 14, 2], [-2, 12, 2], [0, 12, 2]],  # x2, Rz90 (x,y)->(-y,x), +(0,2,0)
        2: [[-1, 10, 4], [0, 10, 4], [0, 11, 4]],  # z->-z, Ry180 (x,z)->(-x,-z), +(0,0,3); mirrored: a,c,b
    }
    for i, corners in expected.items():
        got = tri_points(scene, f"/World/Inst/Protos/P/M[instance {i}]")
        np.testing.assert_allclose(got[0], corners, atol=1e-3)  # orientations are half floats
        assert geometric_normals(got)[0] == pytest.approx([0, 0, 1], abs=1e-3)


def test_point_instancer_gprim_prototypes_outside(tmp_path):
    stage, path = new_stage(tmp_path)
    UsdGeom.Cube.Define(stage, "/Protos/Box").CreateSizeAttr(1.0)
    stage.GetPrimAtPath("/Protos").SetSpecifier(Sdf.SpecifierOver)  # an over: not imaged by itself
    UsdGeom.Imageable(stage.GetPrimAtPath("/Protos")).MakeInvisible()  # hides no instance: above the root
    inst = UsdGeom.PointInstancer.Define(stage, "/World/Scatter")
    inst.CreatePrototypesRel().SetTargets(["/Protos/Box"])
    inst.CreateProtoIndicesAttr([0, 0])
    inst.CreatePositionsAttr([(0, 0, 0), (4, 0, 0)])
    add_mesh(stage, "/World/Ground", TRI)
    scene = load(stage, path)
    assert scene.num_triangles == 1 + 2 * 12
    c = tri_points(scene, "/Protos/Box[instance 1 of /World/Scatter]").reshape(-1, 3)
    np.testing.assert_allclose([c.min(0), c.max(0)], [[3.5, -0.5, -0.5], [4.5, 0.5, 0.5]])


def test_nested_point_instancers(tmp_path):
    stage, path = new_stage(tmp_path)
    outer = UsdGeom.PointInstancer.Define(stage, "/W/Outer")
    inner = UsdGeom.PointInstancer.Define(stage, "/W/Outer/P/Inner")
    UsdGeom.Cube.Define(stage, "/W/Outer/P/Inner/Q/Box").CreateSizeAttr(1.0)
    inner.CreatePrototypesRel().SetTargets(["/W/Outer/P/Inner/Q/Box"])
    inner.CreateProtoIndicesAttr([0, 0])
    inner.CreatePositionsAttr([(0, 0, 0), (0, 5, 0)])
    outer.CreatePrototypesRel().SetTargets(["/W/Outer/P/Inner"])
    outer.CreateProtoIndicesAttr([0, 0])
    outer.CreatePositionsAttr([(10, 0, 0), (20, 0, 0)])
    scene = load(stage, path)
    assert scene.num_triangles == 4 * 12
    for (i, j), centre in {(0, 0): (10, 0, 0), (1, 0): (10, 5, 0), (0, 1): (20, 0, 0), (1, 1): (20, 5, 0)}.items():
        c = tri_points(scene, f"/W/Outer/P/Inner/Q/Box[instance {i}][instance {j}]")
        np.testing.assert_allclose(c.reshape(-1, 3).mean(axis=0), centre, atol=1e-6)


# --- visibility and purpose ---------------------------------------------------------------------------


def test_invisible_guide_and_unsupported_prims_are_skipped_with_one_warning(tmp_path):
    stage, path = new_stage(tmp_path)
    add_mesh(stage, "/World/Visible", TRI)
    UsdGeom.Xform.Define(stage, "/World/Hidden").MakeInvisible()
    add_mesh(stage, "/World/Hidden/Child", TRI)
    add_mesh(stage, "/World/Guide", TRI).CreatePurposeAttr(UsdGeom.Tokens.guide)
    add_mesh(stage, "/World/Proxy", TRI).CreatePurposeAttr(UsdGeom.Tokens.proxy)
    add_mesh(stage, "/World/Render", TRI).CreatePurposeAttr(UsdGeom.Tokens.render)
    UsdGeom.Cone.Define(stage, "/World/Cone")
    UsdGeom.Mesh.Define(stage, "/World/Empty")
    UsdLux.PortalLight.Define(stage, "/World/Portal")  # portals guide a dome, they light nothing
    stage.GetRootLayer().Save()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        scene = load_usd(path)
    assert sorted(scene.prim_paths) == ["/World/Render", "/World/Visible"]
    ours = [w for w in caught if issubclass(w.category, UsdImportWarning)]
    assert len(ours) == 1
    msg = str(ours[0].message)
    for name in ("/World/Hidden (invisible)", "/World/Guide (purpose guide)", "/World/Proxy (purpose proxy)",
                 "/World/Cone (unsupported Cone", "/World/Empty (mesh with no faces)",
                 "/World/Portal (unsupported light"):
        assert name in msg
    assert "/World/Hidden/Child" not in msg and "skipped 6 prims" in msg


def test_nan_points_raise_scene_error_naming_prim(tmp_path):
    stage, path = new_stage(tmp_path)
    add_mesh(stage, "/World/Bad", [(0, 0, 0), (1, float("nan"), 0), (0, 1, 0)])
    with pytest.raises(ws.SceneError, match="/World/Bad"):
        load(stage, path)


# --- lights and cameras --------------------------------------------------------------------------------


@pytest.fixture
def lights(tmp_path):
    """One stage with every supported light type (and a triangle, so that it loads)."""
    stage, path = new_stage(tmp_path)
    UsdGeom.Xform.Define(stage, "/World").AddRotateYOp().Set(90)  # Ry90: (x, y, z) -> (z, y, -x)
    rect = UsdLux.RectLight.Define(stage, "/World/Rect")
    rect.CreateWidthAttr(2.0)
    rect.CreateHeightAttr(1.0)
    rect.CreateIntensityAttr(5.0)
    rect.CreateExposureAttr(2.0)
    rect.CreateColorAttr((1.0, 0.5, 0.25))
    rect.AddTranslateOp().Set((1, 2, 3))
    rect.AddRotateXOp().Set(-90)  # local Z -> +Y, so the emission (-Z) is -Y
    rect.AddScaleOp().Set((3, 0.5, 1))
    disk = UsdLux.DiskLight.Define(stage, "/Disk")
    disk.CreateRadiusAttr(0.5)
    disk.AddTranslateOp().Set((0, 1, 0))
    disk.AddRotateXOp().Set(90)  # local Z -> -Y: emission +Y
    disk.AddScaleOp().Set((2, 2, 2))
    UsdLux.ShadowAPI.Apply(disk.GetPrim()).CreateShadowEnableAttr(False)
    point = UsdLux.SphereLight.Define(stage, "/Point")
    point.CreateTreatAsPointAttr(True)
    point.AddTranslateOp().Set((4, 5, 6))
    UsdLux.SphereLight.Define(stage, "/Zero").CreateRadiusAttr(0.0)
    ball = UsdLux.SphereLight.Define(stage, "/Ball")
    ball.CreateRadiusAttr(0.25)
    ball.AddTranslateOp().Set((0, 7, 0))
    ball.AddScaleOp().Set((2, 2, 2))
    sun = UsdLux.DistantLight.Define(stage, "/Sun")
    sun.CreateAngleAttr(2.0)
    sun.AddRotateYOp().Set(90)
    spot = UsdLux.SphereLight.Define(stage, "/Spot")
    spot.CreateTreatAsPointAttr(True)
    UsdLux.ShapingAPI.Apply(spot.GetPrim()).CreateShapingConeAngleAttr(30.0)
    spot.AddTranslateOp().Set((0, 3, 0))
    add_mesh(stage, "/Geo", TRI)
    found = load(stage, path).lights
    assert set(found) == {"/World/Rect", "/Disk", "/Point", "/Zero", "/Ball", "/Sun", "/Spot"}
    return found


def test_rect_light(lights):
    r = lights["/World/Rect"]
    assert isinstance(r, ws.RectLight) and r.intensity == pytest.approx(20.0) and r.shadow  # 5 * 2**2
    assert r.color == pytest.approx((1.0, 0.5, 0.25))
    assert r.width == pytest.approx(6.0) and r.height == pytest.approx(0.5)  # 2 * 3 and 1 * 0.5
    # centre Ry90(1,2,3) = (3,2,-1); normal -Z -> Rx(-90) -> -Y; u: +X -> Ry90 -> -Z
    np.testing.assert_allclose([r.center, r.normal, r.u_axis], [[3, 2, -1], [0, -1, 0], [0, 0, -1]], atol=1e-6)


def test_disk_and_sphere_lights(lights):
    d = lights["/Disk"]
    assert isinstance(d, ws.DiskLight) and d.radius == pytest.approx(1.0) and d.shadow is False
    np.testing.assert_allclose([d.center, d.normal], [[0, 1, 0], [0, 1, 0]], atol=1e-6)
    assert all(lights[k].intensity == 1.0 and lights[k].shadow for k in ("/Point", "/Ball"))  # schema defaults
    assert type(lights["/Point"]) is ws.PointLight and lights["/Point"].position == pytest.approx((4, 5, 6))
    assert type(lights["/Zero"]) is ws.PointLight and lights["/Zero"].position == pytest.approx((0, 0, 0))
    b = lights["/Ball"]
    assert isinstance(b, ws.SphereLight) and b.radius == pytest.approx(0.5) and b.center == pytest.approx((0, 7, 0))


def test_distant_and_spot_lights(lights):
    s = lights["/Sun"]
    assert isinstance(s, ws.DirectionalLight) and s.angle_deg == pytest.approx(2.0)
    assert s.intensity == 50000.0 and s.shadow  # the DistantLight schema's default intensity
    np.testing.assert_allclose(s.direction, [-1, 0, 0], atol=1e-6)  # -Z -> Ry90 -> -X
    sp = lights["/Spot"]
    assert isinstance(sp, ws.SpotLight) and sp.cone_angle_deg == pytest.approx(30.0)
    np.testing.assert_allclose([sp.position, sp.direction], [[0, 3, 0], [0, 0, -1]], atol=1e-6)


def test_camera_and_stage_metadata(tmp_path):
    stage, path = new_stage(tmp_path)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    cam = UsdGeom.Camera.Define(stage, "/World/Camera")
    cam.CreateFocalLengthAttr(50.0)
    cam.CreateHorizontalApertureAttr(36.0)
    cam.CreateVerticalApertureAttr(24.0)
    cam.CreateClippingRangeAttr((0.5, 100.0))
    cam.AddTranslateOp().Set((1, 2, 3))
    cam.AddRotateYOp().Set(90)  # looks along -Z -> -X
    add_mesh(stage, "/World/Geo", TRI)
    scene = load(stage, path)
    c = scene.cameras["/World/Camera"]
    assert c.fov_y_deg == pytest.approx(math.degrees(2 * math.atan(24.0 / 100.0)))
    assert c.aspect == pytest.approx(1.5) and c.near == pytest.approx(0.5)
    np.testing.assert_allclose([c.position, c.target, c.up], [[1, 2, 3], [0, 2, 3], [0, 1, 0]], atol=1e-6)
    assert scene.meters_per_unit == pytest.approx(0.01) and scene.up_axis == "Z"


def test_time_code(tmp_path):
    stage, path = new_stage(tmp_path)
    m = add_mesh(stage, "/Tri", TRI)
    op = m.AddTranslateOp()
    op.Set((0, 0, 0), 1.0)
    op.Set((0, 9, 0), 10.0)
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(10)
    assert load(stage, path).points[:, 1].max() == pytest.approx(1.0)
    assert load_usd(path, time=10).points[:, 1].max() == pytest.approx(10.0)


# --- errors ---------------------------------------------------------------------------------------------


def test_missing_file(tmp_path):
    with pytest.raises(ws.SceneError, match="no such file") as info:
        load_usd(tmp_path / "nope.usda")
    assert "nope.usda" in str(info.value)


@pytest.mark.parametrize("name", ["notes.txt", "garbage.usda"])
def test_not_usd(tmp_path, name):
    bad = tmp_path / name
    bad.write_text("this is not a USD layer\n{ [\n")
    with pytest.raises(ws.SceneError, match="not a readable USD file") as info:
        load_usd(bad)
    assert name in str(info.value)


def test_stage_without_geometry(tmp_path):
    stage, path = new_stage(tmp_path)
    UsdGeom.Xform.Define(stage, "/World")
    with pytest.raises(ws.SceneError, match="no geometry") as info:
        load(stage, path)
    assert str(path) in str(info.value)


def test_import_warpshadow_does_not_import_pxr():
    code = "import sys, warpshadow; assert 'pxr' not in sys.modules; assert callable(warpshadow.load_usd)"
    subprocess.run([sys.executable, "-c", code], check=True)


# --- the sample scenes ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def samples(request):
    root = request.config.rootpath / "usd_scenes"
    return {n: load_usd(root / f"{n}.usda") for n in ("cornell", "tree", "city")}


def test_sample_scenes_common(samples):
    for name, scene in samples.items():
        assert set(scene.cameras) == {"/World/Camera"}, name
        assert scene.up_axis == "Y" and scene.meters_per_unit == 1.0, name
        assert (scene.source or "").endswith(f"{name}.usda")


def test_cornell(samples):
    scene = samples["cornell"]
    light = scene.lights["/World/CeilingLight"]
    assert isinstance(light, ws.RectLight) and list(scene.lights) == ["/World/CeilingLight"]
    np.testing.assert_allclose(light.normal, [0, -1, 0], atol=1e-6)
    assert 5.3 < light.center[1] < 5.5
    np.testing.assert_allclose(scene.bounds, [[-2.75, 0, -2.75], [2.75, 5.5, 2.75]], atol=1e-5)
    centre = np.array([0.0, 2.75, 0.0])
    for wall in ("Floor", "Ceiling", "BackWall", "FrontWall", "LeftWall", "RightWall"):
        c = tri_points(scene, f"/World/Room/{wall}")
        inward = np.einsum("ij,ij->i", geometric_normals(c), centre - c.mean(axis=1))
        assert np.all(inward > 0), wall
    vols = per_prim_volumes(scene)
    assert vols[scene.prim_paths.index("/World/Blocks/Tall")] == pytest.approx(1.65 * 3.3 * 1.65, rel=1e-4)
    assert vols[scene.prim_paths.index("/World/Blocks/Short")] == pytest.approx(1.65**3, rel=1e-4)
    cam = scene.cameras["/World/Camera"]
    assert np.all(np.abs(cam.position) < (2.75, 5.5, 2.75))  # inside the closed room
    forward = cam.basis()[2]
    assert forward[1] < -0.5 and forward[2] < 0  # looking down, towards the back wall


def test_tree(samples):
    scene = samples["tree"]
    assert isinstance(scene.lights["/World/Sun"], ws.DirectionalLight)
    assert scene.lights["/World/Sun"].direction[1] < -0.5
    lamp = scene.lights["/World/Lamp"]
    assert type(lamp) is ws.PointLight and lamp.position[1] > scene.bounds[1][1]
    leaves = [i for i, p in enumerate(scene.prim_paths) if p.startswith("/World/Tree/Leaves/")]
    assert 2000 <= len(leaves) <= 4000
    vols = per_prim_volumes(scene)[leaves]
    assert np.all(vols > 0)  # every leaf is closed and outward-facing
    first = scene.indices[scene.tri_prim == leaves[0]]
    assert is_closed(first)


def test_city(samples):
    scene = samples["city"]
    disk = scene.lights["/World/SkyDisk"]
    assert isinstance(disk, ws.DiskLight) and list(scene.lights) == ["/World/SkyDisk"]
    np.testing.assert_allclose(disk.normal, [0, -1, 0], atol=1e-6)
    assert not any(p.startswith("/World/Prototypes") for p in scene.prim_paths)  # class prototypes not imaged
    blocks = {p.split("/")[3] for p in scene.prim_paths if p.startswith("/World/City/Block_")}
    assert len(blocks) == 24
    instances = {p.rsplit("[", 1)[1] for p in scene.prim_paths if "[instance" in p}
    assert len(instances) == 60
    assert not any(p.startswith("/World/City/Scatter/Prototypes") and "[" not in p for p in scene.prim_paths)
    vols = per_prim_volumes(scene)
    closed = [i for i, p in enumerate(scene.prim_paths) if p != "/World/Ground"]
    assert np.all(vols[closed] > 0)  # buildings, roofs and scattered gprims face outward


# --- dome, cylinder and soft distant lights; linking ----------------------------------------------------


def test_dome_cylinder_and_soft_distant_lights(tmp_path):
    pytest.importorskip("OpenEXR")
    from warpshadow.io.exr import write_exr

    write_exr(tmp_path / "sky.exr", {c: np.ones((4, 8), np.float32) for c in "RGB"})
    stage, path = new_stage(tmp_path)
    add_mesh(stage, "/Geo", TRI)
    UsdLux.DomeLight.Define(stage, "/Plain").CreateIntensityAttr(0.5)
    tex = UsdLux.DomeLight.Define(stage, "/Textured")
    tex.CreateTextureFileAttr(Sdf.AssetPath("./sky.exr"))
    tex.AddRotateYOp().Set(90)
    UsdLux.DomeLight.Define(stage, "/Missing").CreateTextureFileAttr(Sdf.AssetPath("./nowhere.hdr"))
    cyl = UsdLux.CylinderLight.Define(stage, "/Tube")
    cyl.CreateLengthAttr(2.0)
    cyl.CreateRadiusAttr(0.1)
    cyl.AddTranslateOp().Set((0, 3, 0))
    cyl.AddRotateZOp().Set(90)  # local X (the axis) -> +Y
    cyl.AddScaleOp().Set((1.5, 2, 2))  # length 2 * 1.5, radius 0.1 * sqrt(2 * 2)
    UsdLux.DistantLight.Define(stage, "/DefaultSun")  # UsdLux's fallback angle 0.53: a soft sun
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        lights = load(stage, path).lights
    notes = " ".join(str(w.message) for w in caught if issubclass(w.category, UsdImportWarning))
    assert "/Missing: DomeLight texture ./nowhere.hdr not found, read as a uniform dome" in notes
    plain, textured, missing = lights["/Plain"], lights["/Textured"], lights["/Missing"]
    assert isinstance(plain, ws.DomeLight) and plain.intensity == 0.5 and plain.texture_file is None
    assert missing.texture_file is None
    assert textured.texture_file == str(tmp_path / "sky.exr")
    np.testing.assert_allclose(textured.rotation, [[0, 0, -1], [0, 1, 0], [1, 0, 0]], atol=1e-6)  # Ry(90) rows
    tube = lights["/Tube"]
    assert isinstance(tube, ws.CylinderLight)
    assert tube.length == pytest.approx(3.0) and tube.radius == pytest.approx(0.2)
    np.testing.assert_allclose([tube.center, tube.axis], [[0, 3, 0], [0, 1, 0]], atol=1e-6)
    sun = lights["/DefaultSun"]
    assert isinstance(sun, ws.DirectionalLight) and sun.angle_deg == pytest.approx(0.53) and sun.is_area


def test_light_links_follow_collection_membership(tmp_path):
    from warpshadow.usd import light_links

    stage, path = new_stage(tmp_path)
    for name in ("A", "B", "C/Inner"):
        add_mesh(stage, f"/World/{name}", TRI)
    plain = UsdLux.DistantLight.Define(stage, "/World/Plain")
    off = UsdLux.DistantLight.Define(stage, "/World/Off")
    UsdLux.ShadowAPI.Apply(off.GetPrim()).CreateShadowEnableAttr(False)
    linked = UsdLux.DistantLight.Define(stage, "/World/Linked")
    api = UsdLux.LightAPI(linked.GetPrim())
    api.GetShadowLinkCollectionAPI().CreateExcludesRel().AddTarget("/World/C")  # a whole subtree
    lights = api.GetLightLinkCollectionAPI()
    lights.CreateIncludeRootAttr(False)
    lights.CreateIncludesRel().AddTarget("/World/A")
    scene = load(stage, path)
    order = scene.prim_paths
    plain_links = light_links(path, scene, "/World/Plain")
    assert plain_links.casters is None and plain_links.receivers is None
    assert not light_links(path, scene, "/World/Off").casters.any()
    links = light_links(path, scene, "/World/Linked")
    assert dict(zip(order, links.casters)) == {"/World/A": True, "/World/B": True, "/World/C/Inner": False}
    assert dict(zip(order, links.receivers)) == {"/World/A": True, "/World/B": False, "/World/C/Inner": False}
    with pytest.raises(ws.SceneError, match="/World/Nope"):
        light_links(path, scene, "/World/Nope")
    del plain


@pytest.mark.parametrize("pole, up, turned", [("scene", "Y", False), ("scene", "Z", True), ("Z", "Y", True),
                                              ("Y", "Z", False)])
def test_dome_light_1_pole_axis(tmp_path, pole, up, turned):
    stage, path = new_stage(tmp_path)
    UsdGeom.SetStageUpAxis(stage, up)
    add_mesh(stage, "/Geo", TRI)
    dome = UsdLux.DomeLight_1.Define(stage, "/Dome")
    dome.CreatePoleAxisAttr(pole)
    light = load(stage, path).lights["/Dome"]
    assert isinstance(light, ws.DomeLight)
    # the row of the dome's +Y (its texture's top) in world space
    np.testing.assert_allclose(light.rotation[1], (0, 0, 1) if turned else (0, 1, 0), atol=1e-12)
