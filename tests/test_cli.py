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



# --- the command line as a new user meets it -------------------------------------------------------


def _env():
    import os
    import pathlib

    env = dict(os.environ)
    root = str(pathlib.Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.pop("WARPSHADOW_VERBOSE", None)
    return env


def test_importing_warpshadow_prints_nothing():
    proc = subprocess.run([sys.executable, "-c", "import warpshadow; warpshadow.Scene"], capture_output=True,
                          text=True, env=_env())
    assert proc.returncode == 0 and proc.stdout == "" and proc.stderr == ""


def test_help_lists_every_command_and_every_option_with_its_default():
    parser = cli.build_parser()
    top = parser.format_help()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    assert set(sub.choices) == {"info", "render", "bake"}
    for name, command in sub.choices.items():
        assert name in top
        text = " ".join(command.format_help().split())
        for action in command._actions:
            if not action.option_strings or action.dest == "help":
                continue
            assert action.help, f"{name} {action.option_strings[0]} has no help"
            assert "(default" in action.help or "(required)" in action.help or \
                f"(default: {action.default})" in text, f"{name} {action.option_strings[0]} shows no default"


@pytest.mark.parametrize("command", ["bake", "render"])
def test_output_under_a_regular_file_is_one_line_naming_it(tiny_stage, tmp_path, capsys, command):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    out = blocker / "sub" / ("b.usda" if command == "bake" else "o")
    assert cli.main([command, str(tiny_stage), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(out) in err[0] and "Traceback" not in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "tiny.usda"]


def test_unwritable_output_is_one_line_naming_it(tiny_stage, tmp_path, capsys, monkeypatch):
    import os

    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    if os.geteuid() == 0:  # root writes anywhere: let the permission check see what another user would
        real = os.access
        monkeypatch.setattr(os, "access", lambda p, mode: False if str(p) == str(locked) else real(p, mode))
    try:
        for argv in (["bake", str(tiny_stage), "--out", str(locked / "b.usda")],
                     ["render", str(tiny_stage), "--out", str(locked / "o")]):
            assert cli.main(argv) == 2
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and str(locked) in err[0]
        assert list(locked.iterdir()) == []
    finally:
        locked.chmod(0o700)


@pytest.mark.parametrize("argv, message", [
    (["bake", "{stage}", "--out", "{out}", "--sun", "north"], "'north'"),
    (["bake", "{stage}", "--out", "{out}", "--sun", "10,95"], "10,95"),
    (["bake", "{stage}", "--out", "{out}", "--sky", "-1"], "-1"),
    (["bake", "{stage}", "--out", "{out}", "--samples", "0"], "--samples"),
    (["bake", "{bare}", "--out", "{out}"], "--sky or --sun"),
    (["render", "{stage}", "--out", "{dir}", "--sky", "--sun", "1,2"], "--sky or --sun"),
])
def test_light_options_errors_are_one_line_and_write_nothing(tiny_stage, tmp_path, capsys, argv, message):
    from pxr import Usd, UsdGeom

    bare = tmp_path / "bare.usda"
    stage = Usd.Stage.CreateNew(str(bare))
    UsdGeom.Cube.Define(stage, "/Box")
    stage.GetRootLayer().Save()
    fill = {"stage": str(tiny_stage), "out": str(tmp_path / "o" / "b.usda"), "bare": str(bare),
            "dir": str(tmp_path / "o")}
    assert cli.main([a.format(**fill) for a in argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("warpshadow: error:") and message in err[0]
    assert not (tmp_path / "o").exists()


def test_rates_are_printed_only_for_ray_casters_and_count_what_was_done(tiny_stage, tmp_path, capsys):
    import re

    assert cli.main(["render", str(tiny_stage), "--width", "24", "--height", "16", "--out", str(tmp_path),
                     "--sky", "--samples", "8", "--name", "r"]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    n = int(re.search(r"(\d+) receivers", line)[1])
    rays = int(re.search(r"; ([\d,]+) shadow rays", line)[1].replace(",", ""))
    seconds, rate = (float(x) for x in re.search(r"in ([\d.e+-]+) s of tracing, ([\d.e+-]+) M rays/s", line).groups())
    assert rays == n * 8 and 0 < n <= 24 * 16
    assert rate == pytest.approx(rays / seconds / 1e6, rel=0.05, abs=0.01)
    assert cli.main(["render", str(tiny_stage), "--width", "24", "--height", "16", "--out", str(tmp_path),
                     "--method", "afsm", "--name", "a"]) == 0
    assert "rays/s" not in capsys.readouterr().out


def test_render_with_sun_on_a_bare_stage_frames_every_vertex(tmp_path):
    from pxr import Usd, UsdGeom

    from warpshadow.io.exr import read_exr

    path = tmp_path / "bare.usda"
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    ground = UsdGeom.Mesh.Define(stage, "/Ground")  # a long strip and a small box: the strip sets the frame
    ground.CreatePointsAttr([(-20, -3, 0), (20, -3, 0), (20, 3, 0), (-20, 3, 0)])
    ground.CreateFaceVertexCountsAttr([4])
    ground.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    UsdGeom.Cube.Define(stage, "/Box").AddTranslateOp().Set((0, 0, 1))
    stage.GetRootLayer().Save()
    assert cli.main(["render", str(path), "--out", str(tmp_path / "o"), "--sun", "90,60,0", "--width", "64",
                     "--height", "48", "--name", "v"]) == 0
    vis = read_exr(tmp_path / "o" / "v.exr")[0]["visibility"]
    cols = np.flatnonzero((~np.isnan(vis)).any(axis=0))
    assert cols[0] <= 4 and cols[-1] >= 59  # the strip spans the width, within the 5% border
    assert np.count_nonzero(vis == 0) > 0  # the box's shadow
    scene = __import__("warpshadow").load_usd(path)
    cam = cli._framing_camera(scene, 64 / 48)
    origins, dirs = cam.rays(64, 48)
    f = np.asarray(cam.target) - np.asarray(cam.position)
    f /= np.linalg.norm(f)
    q = scene.points.astype(np.float64) - np.asarray(cam.position)
    # every vertex is in front and inside the pyramid of the outermost pixel rays
    corner_cos = np.min(dirs @ f)
    assert np.all((q @ f) / np.linalg.norm(q, axis=1) >= corner_cos - 1e-6)


def test_render_applies_the_light_links(tmp_path):
    from pxr import Gf, Usd, UsdGeom, UsdLux

    from warpshadow.io.exr import read_exr

    path = tmp_path / "links.usda"
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    for name, y, r in (("Ground", 0, 2), ("Blocker", 1, 0.5)):
        mesh = UsdGeom.Mesh.Define(stage, f"/World/{name}")
        mesh.CreatePointsAttr([(-r, y, -r), (-r, y, r), (r, y, r), (r, y, -r)])
        mesh.CreateFaceVertexCountsAttr([4])
        mesh.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    cam = UsdGeom.Camera.Define(stage, "/World/Camera")
    cam.CreateFocalLengthAttr(18.0)
    UsdGeom.XformCommonAPI(cam).SetTranslate(Gf.Vec3d(0, 5, 0))
    UsdGeom.XformCommonAPI(cam).SetRotate(Gf.Vec3f(-90, 0, 0))
    for name in ("Plain", "NoBlocker", "BlockerOnly"):
        light = UsdLux.SphereLight.Define(stage, f"/World/{name}")
        light.CreateTreatAsPointAttr(True)
        UsdGeom.XformCommonAPI(light).SetTranslate(Gf.Vec3d(0.1, 3, 0.05))
    api = UsdLux.LightAPI(stage.GetPrimAtPath("/World/NoBlocker"))
    api.GetShadowLinkCollectionAPI().CreateExcludesRel().AddTarget("/World/Blocker")
    lit = UsdLux.LightAPI(stage.GetPrimAtPath("/World/BlockerOnly")).GetLightLinkCollectionAPI()
    lit.CreateIncludeRootAttr(False)
    lit.CreateIncludesRel().AddTarget("/World/Blocker")
    stage.GetRootLayer().Save()
    images = {}
    for name in ("Plain", "NoBlocker", "BlockerOnly"):
        assert cli.main(["render", str(path), "--light", f"/World/{name}", "--width", "24", "--height", "16",
                         "--out", str(tmp_path / "o"), "--name", name]) == 0
        images[name] = read_exr(tmp_path / "o" / f"{name}.exr")[0]["visibility"]
    seen = ~np.isnan(images["Plain"])
    assert np.any(images["Plain"][seen] == 0) and np.all(images["NoBlocker"][seen] == 1)  # its shadow gone
    blocker_lit = images["BlockerOnly"][seen] == 1
    assert 0 < np.count_nonzero(blocker_lit) < np.count_nonzero(images["Plain"][seen] == 1)  # the ground dark
