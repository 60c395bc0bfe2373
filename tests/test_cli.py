"""The warpshadow command: info and render on a tiny stage, and clean failures."""

import subprocess
import sys

import numpy as np
import pytest

from warpshadow import cli

pxr = pytest.importorskip("pxr")
pytest.importorskip("OpenEXR")


def test_info_lists_the_stage(tiny_stage, capsys):
    assert cli.main(["info", str(tiny_stage)]) == 0
    out = capsys.readouterr().out
    assert "4 triangles" in out and "/World/Lamp: PointLight" in out and "/World/Camera" in out


def test_render_writes_exr_of_the_camera_shape(tiny_stage, tmp_path, capsys):
    from warpshadow.io.exr import read_exr

    out = tmp_path / "out"
    rc = cli.main(["render", str(tiny_stage), "--width", "24", "--height", "16", "--out", str(out), "--name", "v"])
    assert rc == 0
    channels, attrs = read_exr(out / "v.exr")
    vis = channels["visibility"]
    assert vis.shape == (16, 24)
    assert attrs["warpshadow:light"] == "/World/Lamp"
    seen = vis[~np.isnan(vis)]
    assert set(np.unique(seen)) <= {0.0, 1.0}
    assert 0 < np.count_nonzero(seen == 0.0)  # the blocker's shadow is on the ground
    assert vis[8, 12] == 1.0  # the image centre sees the blocker's lit top
    assert (out / "v.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = capsys.readouterr().out.strip().splitlines()[-1]
    assert "receivers" in summary and "rays/s" in summary


def test_render_warns_when_the_light_is_enclosed(tmp_path, capsys):
    from pxr import Gf, Usd, UsdGeom, UsdLux

    path = tmp_path / "boxed.usda"
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.Cube.Define(stage, "/World/Box").CreateSizeAttr(2.0)
    light = UsdLux.SphereLight.Define(stage, "/World/Lamp")
    light.CreateTreatAsPointAttr(True)
    cam = UsdGeom.Camera.Define(stage, "/World/Camera")
    UsdGeom.XformCommonAPI(cam).SetTranslate(Gf.Vec3d(0, 0, 6))
    stage.GetRootLayer().Save()
    assert cli.main(["render", str(path), "--width", "8", "--height", "8", "--out", str(tmp_path / "o")]) == 0
    assert "inside geometry" in capsys.readouterr().err


@pytest.mark.parametrize(
    "args, message",
    [
        (["render", "{missing}", "--out", "{out}"], "no such file"),
        (["render", "{stage}", "--light", "/World/Nope", "--out", "{out}"], "/World/Nope"),
        (["render", "{stage}", "--camera", "/World/Nope", "--out", "{out}"], "/World/Nope"),
        (["info", "{notusd}"], "notusd.txt"),
    ],
)
def test_bad_inputs_fail_with_one_line(tiny_stage, tmp_path, capsys, args, message):
    (tmp_path / "notusd.txt").write_text("hello\n")
    fill = {"missing": str(tmp_path / "missing.usda"), "out": str(tmp_path / "o"), "stage": str(tiny_stage),
            "notusd": str(tmp_path / "notusd.txt")}
    assert cli.main([a.format(**fill) for a in args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("warpshadow: error:") and message in err[0]


def test_unknown_method_is_refused_by_the_parser(tiny_stage, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "warpshadow.cli", "render", str(tiny_stage), "--method", "magic",
                           "--out", str(tmp_path)], capture_output=True, text=True)
    assert proc.returncode == 2 and "invalid choice" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("method", ["afsm", "hpc", "spsv"])
def test_render_with_an_exact_method_equals_raycast(tiny_stage, tmp_path, method):
    pytest.importorskip("OpenEXR")
    from warpshadow.io.exr import read_exr

    images = {}
    for name in (method, "raycast"):
        out = tmp_path / name
        argv = ["render", str(tiny_stage), "--method", name, "--width", "24", "--height", "16", "--out", str(out),
                "--name", "v"]
        assert cli.main(argv) == 0
        channels, attrs = read_exr(out / "v.exr")
        images[name] = channels["visibility"]
        assert attrs["warpshadow:method"] == name
    vis, ref = images[method], images["raycast"]
    assert vis.shape == (16, 24)
    assert np.array_equal(np.isnan(vis), np.isnan(ref))
    assert np.array_equal(vis[~np.isnan(vis)], ref[~np.isnan(vis)])
    assert np.count_nonzero(vis == 0.0) > 0  # the blocker's shadow is on the ground


def test_render_spsv_writes_the_stencil_work_of_every_mode(tiny_stage, tmp_path, capsys):
    from warpshadow.io.exr import read_png
    from warpshadow.spsv import MODES

    assert cli.main(["render", str(tiny_stage), "--method", "spsv", "--width", "32", "--height", "24",
                     "--out", str(tmp_path), "--name", "v"]) == 0
    out = capsys.readouterr().out
    work = {}
    for mode in MODES:
        path = tmp_path / f"v_work_{mode.replace('+', '_')}.png"
        assert f"wrote {path}" in out and f"spsv {mode}:" in out
        work[mode] = read_png(path)
        assert work[mode].shape == (24, 32, 3)
    # Z-fail processes the ground's own volume behind it: more work, so more non-black pixels
    lit = {m: np.count_nonzero(work[m].any(axis=2)) for m in MODES}
    assert lit["zfail"] > lit["zpass"] > 0

