"""Baking: a new layer over the untouched stage, primvars equal to raycast at the vertices,
instances as constants, identical files twice, nothing written on errors."""

import hashlib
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
