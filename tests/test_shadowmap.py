"""The pyrender shadow-map baseline: right where it should be, wrong where shadow maps are.

Its error is measured against ``raycast`` and asserted only where it must hold: small but not zero
at the default resolution on a closed-form case (a square occluder over a plane), larger at a
low resolution (aliasing), and acne on lit surfaces with a tiny bias.
"""

import numpy as np
import pytest

import warpshadow as ws
from helpers import merge, quad
from warpshadow.raycast import raycast

pytest.importorskip("pyrender")
from warpshadow.baselines.pyrender_sm import ShadowMapConfig, available, shadowmap  # noqa: E402

_ok, _why = available()
pytestmark = pytest.mark.skipif(not _ok, reason=_why or "no GL context")

LIGHTS = {
    "directional": ws.DirectionalLight(direction=(0.3, -1.0, 0.2)),
    "spot": ws.SpotLight(position=(0.4, 4.0, 0.3), direction=(-0.1, -1.0, -0.05), cone_angle_deg=60.0),
}


def _case(width=160, height=120):
    ground = quad([(-3, 0, -3), (-3, 0, 3), (3, 0, 3), (3, 0, -3)])
    occluder = quad([(-0.5, 1, -0.5), (-0.5, 1, 0.5), (0.5, 1, 0.5), (0.5, 1, -0.5)])
    scene = ws.Scene.from_arrays(*merge(ground, occluder))
    cam = ws.Camera(position=(0.2, 6.0, 3.0), target=(0, 0, 0), fov_y_deg=50.0)
    return scene, ws.receivers_from_camera(scene, cam, width, height)


def _errors(res, ref):
    d = np.abs(res.visibility.astype(np.float64) - ref.visibility)
    return float(d.mean()), float(np.mean((res.visibility >= 0.5) != (ref.visibility >= 0.5)))


@pytest.mark.parametrize("light_name", list(LIGHTS))
def test_shadow_of_a_square_occluder_and_aliasing_at_low_resolution(light_name):
    scene, rec = _case()
    light = LIGHTS[light_name]
    ref = raycast(scene, rec, light)
    assert np.count_nonzero(ref.visibility == 0.0) > 200  # the shadow is on the ground
    fine = shadowmap(scene, rec, light)
    coarse = shadowmap(scene, rec, light, config=ShadowMapConfig(resolution=256))
    mae_fine, wrong_fine = _errors(fine, ref)
    mae_coarse, _ = _errors(coarse, ref)
    assert fine.method == "shadowmap" and fine.visibility.dtype == np.float32 and fine.blocked_bits is None
    assert wrong_fine < 0.005  # the shadow is where raycast has it, up to its edge
    assert 0.0 < mae_fine < mae_coarse  # but not exact, and worse with fewer texels


def test_a_tiny_bias_gives_acne_on_lit_surfaces():
    scene, rec = _case()
    light = ws.DirectionalLight(direction=(0.8, -0.35, 0.2))  # grazing
    ref = raycast(scene, rec, light)
    lit = ref.visibility == 1.0
    default = shadowmap(scene, rec, light)
    tiny = shadowmap(scene, rec, light, config=ShadowMapConfig(bias_scale=0.01))
    acne_default = np.mean(default.visibility[lit] < 1.0)
    acne_tiny = np.mean(tiny.visibility[lit] < 1.0)
    assert acne_tiny > 0.05 and acne_tiny > 5 * acne_default


def test_dispatch_and_what_it_cannot_take(rng):
    scene, rec = _case(48, 36)
    light = LIGHTS["directional"]
    assert "shadowmap" in ws.available_methods()
    via = ws.shadows(scene, rec, light, method="shadowmap", config=ShadowMapConfig(resolution=512))
    assert np.array_equal(via.visibility, shadowmap(scene, rec, light, config=ShadowMapConfig(resolution=512)).visibility)
    with pytest.raises(ValueError, match="no shadow maps for point lights"):
        shadowmap(scene, rec, ws.PointLight(position=(0, 3, 0)))
    with pytest.raises(ValueError, match="directional and spot"):
        shadowmap(scene, rec, ws.RectLight(center=(0, 3, 0), normal=(0, -1, 0), width=1, height=1))
    with pytest.raises(ValueError, match="receivers_from_camera"):
        shadowmap(scene, ws.Receivers.from_points(rec.positions), light)
    with pytest.raises(ValueError, match="opaque"):
        shadowmap(ws.Scene.from_arrays(scene.points, scene.indices, opacity=np.full(4, 0.5)), rec, light)
    with pytest.raises(TypeError, match="ShadowMapConfig"):
        ws.shadows(scene, rec, light, method="shadowmap", config=object())
    for bad in ({"resolution": 1000}, {"resolution": 32}, {"bias_scale": -1.0}, {"bias_scale": float("nan")}):
        with pytest.raises(ValueError):
            ShadowMapConfig(**bad)


def test_cli_refuses_a_point_light_in_one_line(tiny_stage, tmp_path, capsys):
    from warpshadow import cli

    argv = ["render", str(tiny_stage), "--method", "shadowmap", "--width", "16", "--height", "12", "--out",
            str(tmp_path)]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no shadow maps for point lights" in err[0]
