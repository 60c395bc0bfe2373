"""Baking: a new layer over the untouched stage, primvars equal to raycast at the vertices,
instances as constants, identical files twice, nothing written on errors."""

import hashlib
import math
import os
import pathlib
import re

import numpy as np
import pytest

import warpshadow as ws
from warpshadow import cli
from warpshadow.bake import bake
from warpshadow.raycast import raycast
from warpshadow.shading import direct_irradiance

pxr = pytest.importorskip("pxr")
from pxr import Usd, UsdGeom  # noqa: E402


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _primvar(stage, path, name):
    pv = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath(path)).GetPrimvar(name)
    return np.asarray(pv.Get()), pv.GetInterpolation()


@pytest.mark.parametrize("which", ["tiny", "cornell"])
def test_bake_writes_vertex_primvars_equal_to_raycast(tiny_stage, repo_root, tmp_path, which):
    src = tiny_stage if which == "tiny" else repo_root / "usd_scenes" / "cornell.usda"
    before = _digest(src)
    out = tmp_path / "out" / "baked.usda"
    summary = bake(src, out, method="auto", samples=16)
    assert _digest(src) == before
    stage = Usd.Stage.Open(str(out))
    assert stage.GetRootLayer().subLayerPaths == [str(pathlib.Path(os.path.relpath(src, out.parent)))]
    scene = ws.load_usd(src)
    rec = ws.receivers_from_vertices(scene)
    (light_path, light), = scene.lights.items()
    ref = raycast(scene, rec, light, samples=16)
    irr = direct_irradiance(rec, light, ref)
    vis = np.zeros(len(scene.points), np.float32)
    vis[rec.vertex] = ref.visibility
    ir = np.zeros((len(scene.points), 3), np.float32)
    ir[rec.vertex] = irr
    for k, path in enumerate(scene.prim_paths):
        lo, hi = scene.prim_points[k]
        got, interp = _primvar(stage, path, "primvars:warpshadow:visibility")
        assert interp == "vertex" and np.array_equal(got, vis[lo:hi])
        got, _ = _primvar(stage, path, "primvars:warpshadow:irradiance")
        assert np.allclose(got, ir[lo:hi], rtol=1e-6)
    assert summary["written"]["mesh"] == len(scene.prim_paths)
    assert summary["lights"][light_path]["method"] == "raycast"
    if which == "cornell":
        assert np.any(vis == 0) and np.any(vis == 1) and np.any((vis > 0) & (vis < 1))
    # the source stage's own prims are untouched and still there through the sublayer
    assert stage.GetPrimAtPath(scene.prim_paths[0]).GetTypeName() == "Mesh"


def test_bake_twice_gives_identical_files(tiny_stage, tmp_path):
    a, b = tmp_path / "a.usda", tmp_path / "b.usda"
    bake(tiny_stage, a, samples=8)
    bake(tiny_stage, b, samples=8)
    assert a.read_text().replace("a.usda", "") == b.read_text().replace("b.usda", "")
    assert _digest(a) == _digest(b)


def test_instances_get_one_value_each(sample_scene, repo_root, tmp_path):
    src = repo_root / "usd_scenes" / "city.usda"
    out = tmp_path / "city.usda"
    summary = bake(src, out, samples=8)
    assert summary["written"]["instance"] > 1 and summary["written"]["instancer"] == 1
    stage = Usd.Stage.Open(str(out))
    scene = sample_scene("city")
    rec = ws.receivers_from_vertices(scene)
    ref = raycast(scene, rec, scene.lights["/World/SkyDisk"], samples=8)
    vis = np.zeros(len(scene.points))
    used = np.zeros(len(scene.points), bool)
    vis[rec.vertex], used[rec.vertex] = ref.visibility, True
    # an instance proxy's vertices: their mean is the constant on the instance prim
    k = next(i for i, p in enumerate(scene.prim_paths) if "[" not in p and stage.GetPrimAtPath(p).IsInstanceProxy())
    inst = stage.GetPrimAtPath(scene.prim_paths[k])
    while not inst.IsInstance():
        inst = inst.GetParent()
    members = [i for i, p in enumerate(scene.prim_paths) if p.startswith(str(inst.GetPath()) + "/")]
    idx = np.concatenate([np.arange(*scene.prim_points[i]) for i in members])
    got, interp = _primvar(stage, str(inst.GetPath()), "primvars:warpshadow:visibility")
    assert interp == "constant" and got[0] == pytest.approx(vis[idx[used[idx]]].mean(), rel=1e-6)
    # the point instancer: one value per instance, the mean over that instance's vertices
    inst_path = "/World/City/Scatter"
    got, interp = _primvar(stage, inst_path, "primvars:warpshadow:visibility")
    n = len(UsdGeom.PointInstancer(stage.GetPrimAtPath(inst_path)).GetProtoIndicesAttr().Get())
    assert interp == "vertex" and got.shape == (n,)
    for i in (0, 7, n - 1):
        members = [k for k, p in enumerate(scene.prim_paths) if re.search(rf"\[instance {i}\]$", p)]
        idx = np.concatenate([np.arange(*scene.prim_points[k]) for k in members])
        assert got[i] == pytest.approx(vis[idx[used[idx]]].mean(), rel=1e-6)


def test_errors_write_nothing(tiny_stage, tmp_path, capsys):
    out = tmp_path / "never.usda"
    with pytest.raises(ws.SceneError, match="no light"):
        bake(tiny_stage, out, lights=["/World/Nope"])
    with pytest.raises(ValueError, match="new file"):
        bake(tiny_stage, tiny_stage)
    with pytest.raises(ws.SceneError):
        bake(tmp_path / "missing.usda", out)
    with pytest.raises(ValueError, match="unknown"):
        bake(tiny_stage, out, method="magic")
    with pytest.raises(ValueError, match="texels"):
        bake(tiny_stage, out, texels=0)
    assert not out.exists() and not list(tmp_path.glob("tmp*"))
    assert cli.main(["bake", str(tiny_stage), "--out", str(out), "--light", "/World/Nope"]) == 2
    assert "no light" in capsys.readouterr().err and not out.exists()
    assert cli.main(["bake", str(tiny_stage), "--out", str(out), "--samples", "4"]) == 0
    assert "wrote" in capsys.readouterr().out and out.exists()


def _grid_stage(path, *, u_span=None, animate=False):
    """A 5 x 5-point grid floor (face-varying st = ((x + 2) / u_span, (z + 2) / 4) if ``u_span``),
    a plate above it (sliding along x over time codes 1..3 if ``animate``) and a point lamp."""
    from pxr import Gf, Sdf, UsdLux

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    n = 5
    xs = np.linspace(-2, 2, n)
    floor = UsdGeom.Mesh.Define(stage, "/World/Floor")
    pts = [(float(x), 0.0, float(z)) for z in xs for x in xs]
    floor.CreatePointsAttr(pts)
    quads = [(j * n + i, (j + 1) * n + i, (j + 1) * n + i + 1, j * n + i + 1) for j in range(n - 1) for i in range(n - 1)]
    floor.CreateFaceVertexCountsAttr([4] * len(quads))
    floor.CreateFaceVertexIndicesAttr([v for q in quads for v in q])
    if u_span:
        st = [((pts[v][0] + 2) / u_span, (pts[v][2] + 2) / 4) for q in quads for v in q]
        UsdGeom.PrimvarsAPI(floor).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                 UsdGeom.Tokens.faceVarying).Set(st)
    plate = UsdGeom.Mesh.Define(stage, "/World/Plate")
    plate.CreatePointsAttr([(-0.6, 1.0, -0.6), (-0.6, 1.0, 0.6), (0.6, 1.0, 0.6), (0.6, 1.0, -0.6)])
    plate.CreateFaceVertexCountsAttr([4])
    plate.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    if animate:
        stage.SetStartTimeCode(1)
        stage.SetEndTimeCode(3)
        op = UsdGeom.Xformable(plate).AddTranslateOp()
        for t, x in ((1, -1.0), (2, 0.0), (3, 1.0)):
            op.Set(Gf.Vec3d(x, 0, 0), t)
    lamp = UsdLux.SphereLight.Define(stage, "/World/Lamp")
    lamp.CreateTreatAsPointAttr(True)
    UsdGeom.XformCommonAPI(lamp).SetTranslate(Gf.Vec3d(0.1, 3, 0.05))
    stage.GetRootLayer().Save()
    return path


def test_frames_are_time_samples_equal_to_raycast_at_each_frame(tmp_path):
    src = _grid_stage(tmp_path / "anim.usda", animate=True)
    out = tmp_path / "anim_baked.usda"
    assert cli.main(["bake", str(src), "--out", str(out), "--frames", "1:3"]) == 0
    stage = Usd.Stage.Open(str(out))
    pv = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/Floor")).GetPrimvar("primvars:warpshadow:visibility")
    assert list(pv.GetAttr().GetTimeSamples()) == [1.0, 2.0, 3.0]
    seen = []
    for t in (1, 2, 3):
        scene = ws.load_usd(src, time=t)
        rec = ws.receivers_from_vertices(scene)
        ref = raycast(scene, rec, scene.lights["/World/Lamp"])
        vis = np.zeros(len(scene.points), np.float32)
        vis[rec.vertex] = ref.visibility
        k = scene.prim_paths.index("/World/Floor")
        lo, hi = scene.prim_points[k]
        got = np.asarray(pv.Get(Usd.TimeCode(t)))
        assert np.array_equal(got, vis[lo:hi])
        seen.append(got)
    assert not np.array_equal(seen[0], seen[2])  # the shadow moved with the plate
    assert cli.main(["bake", str(src), "--out", str(out), "--frames", "3:1"]) == 2


def test_lightmap_texels_equal_raycast_at_the_texel_receivers(tmp_path):
    """Each texel's receiver is where the floor's uv map puts its centre, moved off the floor by
    the receiver offset; the EXR's texels equal raycast there."""
    pytest.importorskip("OpenEXR")
    from pxr import UsdShade

    from warpshadow.io.exr import read_exr
    from warpshadow.receivers import receiver_offset

    src = _grid_stage(tmp_path / "uv.usda", u_span=4.0)
    out = tmp_path / "uv_baked.usda"
    summary = bake(src, out, texels=16)
    assert summary["written"]["lightmap"] == 1 and summary["written"]["lightmap binding"] == 1
    exr = tmp_path / "uv_baked_lightmaps" / "_World_Floor_Lamp.exr"
    channels, attrs = read_exr(exr)
    assert attrs["warpshadow:mesh"] == "/World/Floor"
    rows, cols = np.mgrid[0:16, 0:16]
    u, v = (cols + 0.5) / 16, 1.0 - (rows + 0.5) / 16
    scene = ws.load_usd(src)
    p = np.stack([4 * u - 2, np.full(u.shape, receiver_offset(scene)), 4 * v - 2], -1).reshape(-1, 3)
    rec = ws.Receivers.from_points(p, np.tile([0.0, 1.0, 0.0], (len(p), 1)))
    ref = raycast(scene, rec, scene.lights["/World/Lamp"]).visibility.reshape(16, 16)
    assert np.all(channels["coverage"] == 1)
    assert np.array_equal(channels["visibility"], ref)
    assert np.any(ref == 0) and np.any(ref == 1)
    baked = Usd.Stage.Open(str(out))
    mat, _ = UsdShade.MaterialBindingAPI(baked.GetPrimAtPath("/World/Floor")).ComputeBoundMaterial()
    tex = UsdShade.Shader(baked.GetPrimAtPath(str(mat.GetPath()) + "/Lightmap"))
    assert tex.GetInput("file").Get().path == "./uv_baked_lightmaps/_World_Floor_Lamp.exr"
    # the plate has no st: no lightmap, and its vertex primvars are there as always
    assert not list((tmp_path / "uv_baked_lightmaps").glob("*Plate*"))


def test_lightmap_texels_outside_the_uv_layout_are_empty_and_marked(tmp_path):
    pytest.importorskip("OpenEXR")
    from warpshadow.io.exr import read_exr

    src = _grid_stage(tmp_path / "half.usda", u_span=8.0)  # the floor fills the map's left half
    bake(src, tmp_path / "half_baked.usda", texels=16)
    channels, _ = read_exr(tmp_path / "half_baked_lightmaps" / "_World_Floor_Lamp.exr")
    assert np.all(channels["coverage"][:, :8] == 1) and np.all(channels["coverage"][:, 8:] == 0)
    assert np.all(np.isnan(channels["visibility"][:, 8:])) and not np.any(np.isnan(channels["visibility"][:, :8]))

    bake(src, tmp_path / "again.usda", texels=16)  # baking twice: identical lightmaps too
    assert (tmp_path / "again_lightmaps" / "_World_Floor_Lamp.exr").read_bytes() == \
        (tmp_path / "half_baked_lightmaps" / "_World_Floor_Lamp.exr").read_bytes()


@pytest.mark.parametrize("suffix", [".usdc", ".usd"])
def test_binary_layers(tiny_stage, tmp_path, suffix):
    out = tmp_path / f"baked{suffix}"
    bake(tiny_stage, out, samples=4)
    assert out.read_bytes()[:8] == b"PXR-USDC"
    stage = Usd.Stage.Open(str(out))
    got, _ = _primvar(stage, "/World/Ground", "primvars:warpshadow:visibility")
    assert got.shape == (4,)


# --- real stages: Warp's bundled assets, lights added from the command line -------------------------


def _warp_assets():
    try:
        import warp.examples

        folder = pathlib.Path(warp.examples.get_asset_directory())
    except (ImportError, AttributeError):
        return []
    return [folder / f"{name}.usd" for name in ("bunny", "rocks", "bear", "nonuniform", "square_cloth")
            if (folder / f"{name}.usd").is_file()]


def _baked_vertex_values(out, scene, rec, name):
    """The baked primvar ``name`` gathered back to ``rec``'s vertices."""
    stage = Usd.Stage.Open(str(out))
    vals = np.zeros((len(scene.points), 3) if name.endswith("irradiance") else len(scene.points), np.float32)
    for k, path in enumerate(scene.prim_paths):
        lo, hi = scene.prim_points[k]
        vals[lo:hi] = _primvar(stage, path, name)[0]
    return vals[rec.vertex]


@pytest.mark.parametrize("asset", _warp_assets() or [pytest.param(None, marks=pytest.mark.skip("no Warp assets"))],
                         ids=lambda p: p.stem if p else "none")
@pytest.mark.parametrize("flag", [["--sky", "2"], ["--sun", "30,50"]], ids=["sky", "sun"])
@pytest.mark.filterwarnings("ignore::warpshadow.usd.UsdImportWarning")  # the cloth's dome texture is absent
def test_warp_assets_bake_with_sky_or_sun_equal_to_raycast(asset, flag, tmp_path):
    before = _digest(asset)
    out = tmp_path / "baked.usda"
    assert cli.main(["bake", str(asset), "--out", str(out), "--samples", "8", *flag]) == 0
    assert _digest(asset) == before
    scene = ws.load_usd(out)  # the sublayered geometry and the light the bake authored
    name = "Sky" if flag[0] == "--sky" else "Sun"
    light = scene.lights[f"/WarpshadowLights/{name}"]
    if name == "Sky":
        assert isinstance(light, ws.DomeLight) and light.intensity == 2.0
    else:  # azimuth 30, elevation 50 about the stage's up axis, UsdLux's sun angle
        assert isinstance(light, ws.DirectionalLight) and light.angle_deg == pytest.approx(0.53)
        up = np.array([0, 0, 1.0]) if scene.up_axis == "Z" else np.array([0, 1.0, 0])
        assert -np.dot(light.direction, up) == pytest.approx(math.sin(math.radians(50)), abs=1e-6)
    rec = ws.receivers_from_vertices(scene)
    ref = raycast(scene, rec, light, samples=8)
    own = [p for p in scene.lights if not p.startswith("/WarpshadowLights")]
    prefix = "primvars:warpshadow:" if not own else f"primvars:warpshadow:{name}:"
    assert np.array_equal(_baked_vertex_values(out, scene, rec, prefix + "visibility"), ref.visibility)
    from warpshadow.environment import irradiance

    np.testing.assert_allclose(_baked_vertex_values(out, scene, rec, prefix + "irradiance"),
                               irradiance(rec, light, ref), rtol=1e-6, atol=1e-7)


# --- lights, linking and metadata of authored stages ----------------------------------------------------


def _ground_stage(path, *, boxes=(("BoxA", (-1.0, 0.0)),), n=12, meta=True):
    """A Y-up stage: an n x n-quad ground mesh of 6 x 6 at y = 0 and unit box meshes resting on it
    at the given (x, z); returns the stage (saved by the caller)."""
    from pxr import Gf, UsdGeom

    stage = Usd.Stage.CreateNew(str(path))
    if meta:
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(stage.GetPrimAtPath("/World"))
    xs = np.linspace(-3, 3, n + 1)
    pts = [(x, 0.0, z) for z in xs for x in xs]
    quads = [[j * (n + 1) + i, (j + 1) * (n + 1) + i, (j + 1) * (n + 1) + i + 1, j * (n + 1) + i + 1]
             for j in range(n) for i in range(n)]
    ground = UsdGeom.Mesh.Define(stage, "/World/Ground")
    ground.CreatePointsAttr([Gf.Vec3f(*p) for p in pts])
    ground.CreateFaceVertexCountsAttr([4] * len(quads))
    ground.CreateFaceVertexIndicesAttr([int(i) for q in quads for i in q])
    corners = [(x, y, z) for z in (-0.5, 0.5) for y in (0.0, 1.0) for x in (-0.5, 0.5)]
    faces = [0, 4, 6, 2, 1, 3, 7, 5, 0, 1, 5, 4, 2, 6, 7, 3, 0, 2, 3, 1, 4, 5, 7, 6]
    for name, (x, z) in boxes:
        box = UsdGeom.Mesh.Define(stage, f"/World/{name}")
        box.CreatePointsAttr([Gf.Vec3f(cx + x, cy, cz + z) for cx, cy, cz in corners])
        box.CreateFaceVertexCountsAttr([4] * 6)
        box.CreateFaceVertexIndicesAttr(faces)
    return stage


def _sun(stage, path="/World/Sun", angle=0.0, direction_deg=-60.0):
    from pxr import UsdLux

    sun = UsdLux.DistantLight.Define(stage, path)
    sun.CreateAngleAttr(angle)
    sun.AddRotateXOp().Set(direction_deg)  # -Z tilted down towards -Y
    return sun


def _ground_values(out, name="primvars:warpshadow:visibility"):
    stage = Usd.Stage.Open(str(out))
    return _primvar(stage, "/World/Ground", name)[0]


def test_uniform_dome_over_a_ground_and_a_box(tmp_path):
    from pxr import UsdLux

    src = tmp_path / "dome.usda"
    stage = _ground_stage(src, boxes=(("BoxA", (0.0, 0.0)),))
    UsdLux.DomeLight.Define(stage, "/World/Sky").CreateIntensityAttr(1.5)
    roof = UsdGeom.Mesh.Define(stage, "/World/Roof")  # facing up, above everything: nothing hides its sky
    roof.CreatePointsAttr([(2, 2, 2), (2, 2, 3), (3, 2, 3), (3, 2, 2)])
    roof.CreateFaceVertexCountsAttr([4])
    roof.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    stage.GetRootLayer().Save()
    out = tmp_path / "out.usda"
    summary = bake(src, out, samples=64)
    assert summary["lights"]["/World/Sky"]["method"] == "raycast"
    baked = Usd.Stage.Open(str(out))
    vis = _primvar(baked, "/World/Ground", "primvars:warpshadow:visibility")[0]
    irr = _primvar(baked, "/World/Ground", "primvars:warpshadow:irradiance")[0]
    # unblocked: the roof's corners see the whole sky above them, visibility 1, irradiance pi x radiance
    assert np.all(_primvar(baked, "/World/Roof", "primvars:warpshadow:visibility")[0] == 1.0)
    np.testing.assert_allclose(_primvar(baked, "/World/Roof", "primvars:warpshadow:irradiance")[0],
                               np.pi * 1.5, rtol=1e-6)
    # on the ground: irradiance pi x radiance x visibility everywhere, less next to the box
    np.testing.assert_allclose(irr, np.pi * 1.5 * vis[:, None].repeat(3, axis=1), rtol=1e-6)
    g = np.asarray(UsdGeom.Mesh(baked.GetPrimAtPath("/World/Ground")).GetPointsAttr().Get())
    near = np.max(np.abs(g[:, [0, 2]]), axis=1) <= 1.0
    far = np.max(np.abs(g[:, [0, 2]]), axis=1) >= 2.5
    assert vis[near].mean() < vis[far].mean() and vis[near].max() < 1.0
    assert np.all(vis[far] > 0.8)


def test_a_soft_sun_gives_a_penumbra_a_hard_one_does_not(tmp_path):
    values = {}
    for angle in (0.0, 8.0):
        src = tmp_path / f"sun{angle:g}.usda"
        stage = _ground_stage(src, n=24)
        _sun(stage, angle=angle)
        stage.GetRootLayer().Save()
        bake(src, tmp_path / f"out{angle:g}.usda", samples=64)
        values[angle] = _ground_values(tmp_path / f"out{angle:g}.usda")
        scene = ws.load_usd(src)
        rec = ws.receivers_from_vertices(scene)
        ref = raycast(scene, rec, scene.lights["/World/Sun"], samples=64)
        lo, hi = scene.prim_points[scene.prim_paths.index("/World/Ground")]
        mine = np.isin(rec.vertex, np.arange(lo, hi))
        assert np.array_equal(values[angle][rec.vertex[mine] - lo], ref.visibility[mine])
    hard, soft = values[0.0], values[8.0]
    assert set(np.unique(hard)) == {0.0, 1.0}
    assert np.count_nonzero((soft > 0) & (soft < 1)) > np.count_nonzero(hard == 0) // 4


def test_shadow_enable_false_and_shadow_link(tmp_path):
    from pxr import UsdLux

    src = tmp_path / "linked.usda"
    stage = _ground_stage(src, boxes=(("BoxA", (-1.5, 0.0)), ("BoxB", (1.5, 0.0))), n=24)
    plain = _sun(stage, "/World/Plain")
    off = _sun(stage, "/World/Off")
    UsdLux.ShadowAPI.Apply(off.GetPrim()).CreateShadowEnableAttr(False)
    linked = _sun(stage, "/World/Linked")
    coll = UsdLux.LightAPI(linked.GetPrim()).GetShadowLinkCollectionAPI()
    coll.CreateExcludesRel().AddTarget("/World/BoxB")
    stage.GetRootLayer().Save()
    out = tmp_path / "out.usda"
    bake(src, out, samples=4)
    vis = {n: _ground_values(out, f"primvars:warpshadow:{n}:visibility") for n in ("Plain", "Off", "Linked")}
    assert np.all(vis["Off"] == 1.0) and np.any(vis["Plain"] == 0.0)
    # the linked light's shadows are exactly those of a stage without BoxB
    src_a = tmp_path / "only_a.usda"
    stage_a = _ground_stage(src_a, boxes=(("BoxA", (-1.5, 0.0)),), n=24)
    _sun(stage_a, "/World/Linked")
    stage_a.GetRootLayer().Save()
    scene = ws.load_usd(src_a)
    rec = ws.receivers_from_vertices(scene)
    ref = raycast(scene, rec, scene.lights["/World/Linked"])
    lo, hi = scene.prim_points[scene.prim_paths.index("/World/Ground")]
    mine = np.isin(rec.vertex, np.arange(lo, hi))
    assert np.array_equal(vis["Linked"][rec.vertex[mine] - lo], ref.visibility[mine])
    assert np.count_nonzero(vis["Linked"] == 0) < np.count_nonzero(vis["Plain"] == 0)
    del plain


def test_light_link_leaves_unlinked_receivers_dark(tmp_path):
    from pxr import UsdLux

    src = tmp_path / "lightlink.usda"
    stage = _ground_stage(src)
    sun = _sun(stage)
    coll = UsdLux.LightAPI(sun.GetPrim()).GetLightLinkCollectionAPI()
    coll.CreateIncludeRootAttr(False)
    coll.CreateIncludesRel().AddTarget("/World/BoxA")
    stage.GetRootLayer().Save()
    out = tmp_path / "out.usda"
    bake(src, out, samples=4)
    baked = Usd.Stage.Open(str(out))
    assert np.all(_ground_values(out) == 0.0)
    assert np.all(_ground_values(out, "primvars:warpshadow:irradiance") == 0.0)
    box = _primvar(baked, "/World/BoxA", "primvars:warpshadow:visibility")[0]
    assert np.any(box == 1.0)  # the linked box is lit (its top faces the sun)


def _validation_errors(stage):
    from pxr import UsdValidation

    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    return {e.GetName() for e in UsdValidation.ValidationContext(validators).Validate(stage)}


@pytest.mark.parametrize("meta", [True, False], ids=["authored", "missing"])
def test_metadata_round_trips_and_validation_errors_are_a_subset(tmp_path, meta):
    from pxr import UsdGeom

    src = tmp_path / "meta.usda"
    stage = _ground_stage(src, meta=meta)
    _sun(stage)
    if meta:
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
        UsdGeom.SetStageMetersPerUnit(stage, 0.25)
        stage.SetTimeCodesPerSecond(30.0)
        stage.SetStartTimeCode(3.0)
        stage.SetEndTimeCode(9.0)
    stage.GetRootLayer().Save()
    out = tmp_path / "out.usda"
    bake(src, out, samples=4)
    a, b = Usd.Stage.Open(str(src)), Usd.Stage.Open(str(out))
    assert UsdGeom.GetStageMetersPerUnit(b) == UsdGeom.GetStageMetersPerUnit(a)
    assert UsdGeom.GetStageUpAxis(b) == UsdGeom.GetStageUpAxis(a)
    assert b.GetDefaultPrim().GetPath() == a.GetDefaultPrim().GetPath()
    for get in ("GetTimeCodesPerSecond", "GetStartTimeCode", "GetEndTimeCode"):
        assert getattr(b, get)() == getattr(a, get)()
    if meta:
        assert UsdGeom.GetStageMetersPerUnit(b) == 0.25 and b.GetEndTimeCode() == 9.0
    assert _validation_errors(b) <= _validation_errors(a)
    if not meta:  # the source's own errors stay, none added
        assert "MissingUpAxisMetadata" in _validation_errors(a)


def test_nested_point_instances_are_baked_on_the_outer_instancer(tmp_path):
    from pxr import UsdGeom

    src = tmp_path / "nested.usda"
    stage = _ground_stage(src, boxes=())
    outer = UsdGeom.PointInstancer.Define(stage, "/World/Outer")
    inner = UsdGeom.PointInstancer.Define(stage, "/World/Outer/P/Inner")
    UsdGeom.Cube.Define(stage, "/World/Outer/P/Inner/Q/Box").CreateSizeAttr(0.5)
    inner.CreatePrototypesRel().SetTargets(["/World/Outer/P/Inner/Q/Box"])
    inner.CreateProtoIndicesAttr([0, 0])
    inner.CreatePositionsAttr([(0, 0.25, 0), (0, 1.0, 0)])
    outer.CreatePrototypesRel().SetTargets(["/World/Outer/P/Inner"])
    outer.CreateProtoIndicesAttr([0, 0, 0])
    outer.CreatePositionsAttr([(-1.5, 0, 0), (1.5, 0, 0), (0, 0, 1.5)])
    _sun(stage, direction_deg=-50.0)
    stage.GetRootLayer().Save()
    out = tmp_path / "out.usda"
    summary = bake(src, out, samples=4)
    assert summary["written"]["instancer"] == 1
    got, interp = _primvar(Usd.Stage.Open(str(out)), "/World/Outer", "primvars:warpshadow:visibility")
    assert interp == "vertex" and len(got) == 3
    scene = ws.load_usd(src)
    rec = ws.receivers_from_vertices(scene)
    ref = raycast(scene, rec, scene.lights["/World/Sun"])
    vis = np.full(len(scene.points), np.nan)
    vis[rec.vertex] = ref.visibility
    for j in range(3):  # the outer bracket is the last one: each outer instance holds two inner boxes
        ranges = [scene.prim_points[k] for k, p in enumerate(scene.prim_paths) if p.endswith(f"[instance {j}]")]
        assert len(ranges) == 2
        v = np.concatenate([vis[lo:hi] for lo, hi in ranges])
        assert got[j] == pytest.approx(float(np.nanmean(v)), abs=1e-6)


def test_textured_dome_weights_the_baked_irradiance(tmp_path):
    pytest.importorskip("OpenEXR")
    from pxr import Sdf, UsdLux

    from warpshadow.io.exr import write_exr

    img = np.ones((8, 16), np.float32)
    img[:4] = 3.0  # the dome's upper half 3, lower half 1
    write_exr(tmp_path / "sky.exr", {"R": img, "G": 0.5 * img, "B": img})
    src = tmp_path / "textured.usda"
    stage = _ground_stage(src, boxes=())
    UsdLux.DomeLight.Define(stage, "/World/Sky").CreateTextureFileAttr(Sdf.AssetPath("./sky.exr"))
    stage.GetRootLayer().Save()
    out = tmp_path / "out.usda"
    bake(src, out, samples=32)
    assert np.all(_ground_values(out) == 1.0)  # nothing above the ground
    # an upward normal's hemisphere is the upper half: radiance 3 (1.5 in green) in every direction
    np.testing.assert_allclose(_ground_values(out, "primvars:warpshadow:irradiance"),
                               np.pi * np.array([[3.0, 1.5, 3.0]] * 13 * 13), rtol=1e-5)
