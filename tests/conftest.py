"""Shared test setup: a repo-local Warp kernel cache and one Warp init per session."""

import os
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]
os.environ.setdefault("WARP_CACHE_PATH", str(ROOT / ".warp_cache"))

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import warp as wp  # noqa: E402

wp.config.log_level = wp.LOG_ERROR
wp.config.quiet = True
wp.init()

try:
    from hypothesis import HealthCheck, settings
except ImportError:  # the [test] extra has it; only the property-based tests need it
    settings = None
if settings is not None:
    # "ci" (the default): a fixed seed and a small budget, the same examples every run; "long":
    # fresh examples and many of them, for a local run (WARPSHADOW_HYPOTHESIS=long, or
    # pytest --hypothesis-profile=long). Renders take tenths of a second: no deadline.
    _quiet = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    settings.register_profile("ci", max_examples=20, derandomize=True, database=None, print_blob=True, **_quiet)
    settings.register_profile("long", max_examples=400, print_blob=True, **_quiet)
    settings.load_profile(os.environ.get("WARPSHADOW_HYPOTHESIS", "ci"))


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def repo_root():
    return ROOT


@pytest.fixture(scope="session")
def sample_scene():
    """``load(name)``: a stage of ``usd_scenes/`` as a Scene, loaded once per session."""
    pytest.importorskip("pxr")
    import warpshadow as ws

    cache = {}

    def load(name):
        if name not in cache:
            cache[name] = ws.load_usd(ROOT / "usd_scenes" / f"{name}.usda")
        return cache[name]

    return load


@pytest.fixture
def tiny_stage(tmp_path):
    """A USD stage in ``tmp_path``: a 4x4 ground, a 1x1 blocker 1 above it, a point lamp at 3 and a
    camera looking straight down from 5."""
    pytest.importorskip("pxr")
    from pxr import Gf, Usd, UsdGeom, UsdLux

    path = tmp_path / "tiny.usda"
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    for name, y, r in (("Ground", 0, 2), ("Blocker", 1, 0.5)):
        mesh = UsdGeom.Mesh.Define(stage, f"/World/{name}")
        mesh.CreatePointsAttr([(-r, y, -r), (-r, y, r), (r, y, r), (r, y, -r)])
        mesh.CreateFaceVertexCountsAttr([4])
        mesh.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    light = UsdLux.SphereLight.Define(stage, "/World/Lamp")
    light.CreateTreatAsPointAttr(True)
    UsdGeom.XformCommonAPI(light).SetTranslate(Gf.Vec3d(0.1, 3, 0.05))
    cam = UsdGeom.Camera.Define(stage, "/World/Camera")
    cam.CreateFocalLengthAttr(18.0)
    UsdGeom.XformCommonAPI(cam).SetTranslate(Gf.Vec3d(0, 5, 0))
    UsdGeom.XformCommonAPI(cam).SetRotate(Gf.Vec3f(-90, 0, 0))
    stage.GetRootLayer().Save()
    return path
