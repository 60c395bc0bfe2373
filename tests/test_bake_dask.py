"""Bakes on a Dask cluster: the same files, byte for byte, as the local bake, whatever the partition
into work items; a worker killed mid-bake changes nothing; an unreachable scheduler writes nothing."""

import logging
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

import warpshadow as ws
from warpshadow import cli
from warpshadow import distributed as distributed_module
from warpshadow.bake import bake
from warpshadow.workitems import prim_blocks, texel_tiles

pxr = pytest.importorskip("pxr")
pytest.importorskip("OpenEXR")
distributed = pytest.importorskip("distributed")
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def client():
    """One local cluster of two worker processes for the module (it takes a few seconds to start)."""
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                       silence_logs=logging.ERROR)
    with distributed.Client(cluster) as c:
        yield c
    cluster.close()


def _files(out: pathlib.Path) -> dict:
    """The layer and every lightmap a bake to ``out`` wrote, by name."""
    found = {out.name: out.read_bytes()}
    folder = out.parent / f"{out.stem}_lightmaps"
    if folder.exists():
        found.update({f"{folder.name}/{p.name}": p.read_bytes() for p in sorted(folder.iterdir())})
    return found


def _city_with_uv(tmp_path) -> pathlib.Path:
    """city.usda under a layer that gives its ground plane planar st, so the city has a lightmap."""
    path = tmp_path / "city_uv.usda"
    layer = Sdf.Layer.CreateNew(str(path))
    layer.subLayerPaths.append(str(ROOT / "usd_scenes" / "city.usda"))
    stage = Usd.Stage.Open(layer)
    ground = stage.GetPrimAtPath("/World/Ground")
    pts = np.asarray(UsdGeom.Mesh(ground).GetPointsAttr().Get())
    st = np.stack([(pts[:, 0] + 40) / 80, (pts[:, 2] + 40) / 80], -1)
    UsdGeom.PrimvarsAPI(ground).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                              UsdGeom.Tokens.vertex).Set(st.tolist())
    layer.Save()
    return path


def _animated_stage(path) -> pathlib.Path:
    """A 9 x 9-point floor with st, a plate sliding over it along x over time codes 1..3, a disk
    light above (soft shadows) and a point lamp."""
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    n, xs = 9, np.linspace(-2, 2, 9)
    floor = UsdGeom.Mesh.Define(stage, "/World/Floor")
    pts = [(float(x), 0.0, float(z)) for z in xs for x in xs]
    floor.CreatePointsAttr(pts)
    quads = [(j * n + i, (j + 1) * n + i, (j + 1) * n + i + 1, j * n + i + 1)
             for j in range(n - 1) for i in range(n - 1)]
    floor.CreateFaceVertexCountsAttr([4] * len(quads))
    floor.CreateFaceVertexIndicesAttr([v for q in quads for v in q])
    UsdGeom.PrimvarsAPI(floor).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex).Set(
        [((x + 2) / 4, (z + 2) / 4) for x, _, z in pts])
    plate = UsdGeom.Mesh.Define(stage, "/World/Plate")
    plate.CreatePointsAttr([(-0.6, 1.0, -0.6), (-0.6, 1.0, 0.6), (0.6, 1.0, 0.6), (0.6, 1.0, -0.6)])
    plate.CreateFaceVertexCountsAttr([4])
    plate.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(3)
    op = UsdGeom.Xformable(plate).AddTranslateOp()
    for t, x in ((1, -1.0), (2, 0.0), (3, 1.0)):
        op.Set(Gf.Vec3d(x, 0, 0), t)
    disk = UsdLux.DiskLight.Define(stage, "/World/Disk")
    disk.CreateRadiusAttr(0.5)
    UsdGeom.XformCommonAPI(disk).SetTranslate(Gf.Vec3d(0.2, 3, 0.1))
    UsdGeom.XformCommonAPI(disk).SetRotate(Gf.Vec3f(-90, 0, 0))
    lamp = UsdLux.SphereLight.Define(stage, "/World/Lamp")
    lamp.CreateTreatAsPointAttr(True)
    UsdGeom.XformCommonAPI(lamp).SetTranslate(Gf.Vec3d(-0.3, 2.5, 0.2))
    stage.GetRootLayer().Save()
    return path


# --- the partition -----------------------------------------------------------------------------------


def test_prim_blocks_cover_every_receiver_once_in_whole_prims(sample_scene):
    scene = sample_scene("city")
    rec = ws.receivers_from_vertices(scene)
    owner = np.full(len(scene.points), -1)
    for k, (lo, hi) in enumerate(scene.prim_points):
        owner[lo:hi] = k
    prim = owner[rec.vertex]
    sizes = np.bincount(prim)
    for cap in (1, 97, 1000, len(rec)):
        blocks = prim_blocks(scene, rec, cap)
        assert np.array_equal(np.concatenate(blocks), np.arange(len(rec)))
        for b in blocks:
            assert 0 < len(b) <= cap or sizes[prim[b[0]]] > cap
            if len(np.unique(prim[b])) > 1 or sizes[prim[b[0]]] <= cap:  # a block of whole prims
                assert all(np.count_nonzero(prim[b] == p) == sizes[p] for p in np.unique(prim[b]))
    assert len(prim_blocks(scene, rec, len(rec))) == 1


def test_texel_tiles_are_square_tiles_covering_each_texel_once():
    rng = np.random.default_rng(3)
    n = 100
    texel = rng.choice(n * n, 3000, replace=False)
    for cap, side in ((1, 1), (100, 8), (4096, 64), (10**9, 64)):
        tiles = texel_tiles(texel, n, cap)
        assert np.array_equal(np.sort(np.concatenate(tiles)), np.arange(len(texel)))
        for t in tiles:
            rows, cols = texel[t] // n, texel[t] % n
            assert len(np.unique(rows // side)) == 1 and len(np.unique(cols // side)) == 1
    assert texel_tiles(np.zeros(0, np.int64), n, 64) == []


def test_any_partition_writes_the_same_bytes(repo_root, tmp_path):
    """Cornell: auto runs SSV on all the receivers at once but raycast on small blocks; the bits agree."""
    src = repo_root / "usd_scenes" / "cornell.usda"
    whole, parts = tmp_path / "whole" / "b.usda", tmp_path / "parts" / "b.usda"
    one = bake(src, whole, samples=64)
    many = bake(src, parts, samples=64, item_rays=2000)
    assert one["items"] == 1 and many["items"] > 20
    assert _files(whole) == _files(parts)
    with pytest.raises(ValueError, match="item_rays"):
        bake(src, tmp_path / "never.usda", item_rays=0)


# --- on a cluster ------------------------------------------------------------------------------------


def test_cli_dask_local_city_with_lightmaps_is_the_local_bake(tmp_path, capfd):
    src = _city_with_uv(tmp_path)
    local, farm = tmp_path / "local" / "city.usda", tmp_path / "dask" / "city.usda"
    common = ["--texels", "64", "--samples", "16"]
    assert cli.main(["bake", str(src), "--out", str(local), *common]) == 0
    capfd.readouterr()
    assert cli.main(["bake", str(src), "--out", str(farm), *common, "--dask", "local:2", "--item-rays", "60000"]) == 0
    out, err = capfd.readouterr()
    items = int(out.split(" work items on ")[0].split()[-1])
    assert items > 5 and " Dask worker(s)" in out
    assert "Warp" not in out + err and "CUDA" not in out + err  # no banner from any worker
    files = _files(farm)
    assert "city_lightmaps/_World_Ground_SkyDisk.exr" in files
    assert files == _files(local)


def test_frames_on_a_cluster_are_the_local_bake(client, tmp_path):
    src = _animated_stage(tmp_path / "anim.usda")
    local, farm = tmp_path / "local" / "anim.usda", tmp_path / "dask" / "anim.usda"
    kw = dict(frames=(1, 3), texels=16, samples=16)
    bake(src, local, **kw)
    seen = {}

    def progress(label):
        seen[label] = []
        return lambda done, total: seen[label].append((done, total))

    summary = bake(src, farm, client=client, item_rays=1000, progress=progress, **kw)
    assert summary["items"] > 3 * 2 * 4 and summary["workers"] >= 1
    # items done of items, per light and frame, over the whole cluster
    assert sorted(seen) == sorted(f"/World/{light} frame {t}" for light in ("Disk", "Lamp") for t in (1, 2, 3))
    assert sum(calls[-1][1] for calls in seen.values()) == summary["items"]
    for calls in seen.values():
        assert [d for d, _ in calls] == list(range(1, len(calls) + 1)) and calls[-1][0] == calls[-1][1]
    assert summary["bytes moved"]["scenes"] > 0 and summary["bytes moved"]["from workers"] > 0
    files = _files(farm)
    assert len(files) == 1 + 3 * 2  # the layer, a lightmap per light and frame
    assert files == _files(local)
    stage = Usd.Stage.Open(str(farm))
    pv = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/Floor")).GetPrimvar("primvars:warpshadow:Disk:visibility")
    assert list(pv.GetAttr().GetTimeSamples()) == [1.0, 2.0, 3.0]
    assert not np.array_equal(pv.Get(1), pv.Get(3))  # the shadow moved: the frames differ


class _KillFirstItem(distributed.WorkerPlugin):
    """Kills its worker's process when a bake item starts executing there, the first time on the
    whole cluster (a marker file says it has happened)."""

    name = "warpshadow-test-kill"

    def __init__(self, marker):
        self.marker = str(marker)

    def transition(self, key, start, finish, **kwargs):
        if finish == "executing" and "warpshadow-item" in str(key):
            try:
                fd = os.open(self.marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                return
            os.write(fd, str(os.getpid()).encode())
            os.close(fd)
            os._exit(1)


def test_a_worker_killed_mid_bake_changes_nothing(client, tmp_path):
    import cloudpickle

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this test file
    src = _animated_stage(tmp_path / "anim.usda")
    local, farm = tmp_path / "local" / "anim.usda", tmp_path / "dask" / "anim.usda"
    # one frame: its scene is on both workers before any item runs, so the kill races no broadcast
    kw = dict(texels=8, samples=16, method="raycast")
    bake(src, local, **kw)
    marker = tmp_path / "killed"
    client.register_plugin(_KillFirstItem(marker))
    try:
        bake(src, farm, client=client, item_rays=400, **kw)
    finally:
        client.unregister_worker_plugin(_KillFirstItem.name)
        cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    assert marker.exists()  # a worker died running an item
    assert _files(farm) == _files(local)
    assert not list(farm.parent.glob("tmp*"))


def test_mismatched_workers_are_refused_before_anything_runs(client, tiny_stage, tmp_path, monkeypatch):
    from warpshadow import distributed as wd

    monkeypatch.setattr(wd, "_code_digest", lambda: "not the workers' code")
    out = tmp_path / "never.usda"
    with pytest.raises(wd.ClusterError, match="different warpshadow"):
        bake(tiny_stage, out, client=client)
    assert not out.exists()


def test_unreachable_scheduler_is_one_line_and_writes_nothing(tiny_stage, tmp_path, capsys):
    out = tmp_path / "never" / "baked.usda"
    args = ["bake", str(tiny_stage), "--out", str(out), "--texels", "8"]
    assert cli.main([*args, "--dask", "tcp://127.0.0.1:9", "--dask-timeout", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("warpshadow: error: cannot reach the Dask scheduler at tcp://127.0.0.1:9")
    assert err.count("\n") == 1
    assert cli.main([*args, "--dask", "local:0"]) == 2
    assert "local:N" in capsys.readouterr().err
    assert not out.parent.exists() or not any(out.parent.iterdir())


def test_a_local_bake_imports_no_dask(tiny_stage, tmp_path):
    out = tmp_path / "baked.usda"
    code = ("import sys; from warpshadow import cli; rc = cli.main(['bake', sys.argv[1], '--out', sys.argv[2]]); "
            "print(rc, sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')))")
    run = subprocess.run([sys.executable, "-c", code, str(tiny_stage), str(out)], capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=120)
    assert run.stdout.strip().splitlines()[-1] == "0 []", run.stderr
    assert out.exists()


def test_a_worked_scene_still_pickles_for_a_peer(sample_scene):
    """Items work on a per-worker copy, so the scattered scene can still be sent on to another worker
    (the scheduler may drop a replica and have a peer fetch it); a scene holding Warp arrays cannot."""
    import pickle

    from warpshadow.distributed import run_item
    from warpshadow.workitems import bake_item

    scene = ws.Scene.from_arrays(sample_scene("cornell").points, sample_scene("cornell").indices,
                                 lights=sample_scene("cornell").lights)
    light = scene.lights["/World/CeilingLight"]
    rec = ws.receivers_from_vertices(scene)
    options = dict(method="raycast", samples=8, seed=0, threads=1)
    got = run_item(scene, light, rec.positions[:100], rec.normals[:100], options)
    again = pickle.loads(pickle.dumps(scene))
    want = bake_item(again, light, rec.positions[:100], rec.normals[:100], **options)
    assert np.array_equal(got["visibility"], want["visibility"]) and np.any(want["visibility"] < 1)
    assert np.array_equal(got["irradiance"], want["irradiance"])
    with pytest.raises(Exception):  # what the copy spares the scattered object: a worked scene does not pickle
        pickle.dumps(again)


@pytest.fixture(autouse=True)
def _bounded_stall(monkeypatch):
    """A stuck cluster fails the test within two minutes instead of hanging the suite."""
    monkeypatch.setattr(distributed_module, "STALL_SECONDS", 120.0)
