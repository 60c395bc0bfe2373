"""The cycle model: a hand-worked case, monotone in the work, one finite stage gives work / rate."""

import math

import numpy as np
import pytest

from warpshadow.spsv.hwmodel import WORK_FIELDS, HwParams, model, work_array

FREE = dict(setup_cyc_per_tri=0.0, setup_lat=0.0, coarse_tiles_per_cyc=math.inf, cull_cyc_per_tile=0.0, hz_lat=0.0,
            fine_quads_per_cyc=math.inf, zs_px_per_cyc=math.inf, zs_lat=0.0, mem_bytes_per_cyc=math.inf)


def test_one_triangle_worked_by_hand():
    w = work_array(1)
    w["tiles"], w["culled_zpass"], w["quads"], w["pixels"], w["bytes"] = 4, 1, 24, 96, 192
    w["depth_pass"], w["depth_fail"], w["stencil_updates"] = 60, 36, 60
    rep = model(w)
    # setup 1, coarse 4 / 1, cull 4 x 1, fine 24 / 2 = 12, depth/stencil 96 / 8 = 12, memory 192 / 32 = 6
    assert rep.stage_cycles == {"setup": 1.0, "coarse": 4.0, "cull": 4.0, "fine": 12.0, "depth_stencil": 12.0,
                                "memory": 6.0}
    assert rep.cycles == 12.0 + 10 + 5 + 2  # the bottleneck, then the fill latency once
    assert model(w, HwParams(pipelined=False)).cycles == 1 + 4 + 4 + 12 + 12 + 6 + 17
    assert rep.counts["triangles"] == 1 and rep.counts["stencil_updates"] == 60 and rep.counts["culled_zpass"] == 1
    assert sum(rep.bottleneck.values()) == 1 and rep.bottleneck["fine"] == 1  # first of the tied stages


@pytest.mark.parametrize("pipelined", [True, False])
def test_cycles_never_fall_when_work_rises(rng, pipelined):
    hw = HwParams(pipelined=pipelined)
    w = work_array(200)
    for name in WORK_FIELDS:
        w[name] = rng.integers(0, 500, 200)
    base = model(w, hw).cycles
    for name in WORK_FIELDS:
        more = w.copy()
        more[name] += rng.integers(0, 50, 200)
        assert model(more, hw).cycles >= base, name
    grown = np.concatenate([w, w[:10]])  # more triangles
    assert model(grown, hw).cycles > base


@pytest.mark.parametrize("stage, field, rate", [("coarse_tiles_per_cyc", "tiles", 3.0),
                                                ("fine_quads_per_cyc", "quads", 2.0),
                                                ("zs_px_per_cyc", "pixels", 8.0),
                                                ("mem_bytes_per_cyc", "bytes", 32.0)])
def test_one_finite_stage_costs_its_work_over_its_rate(rng, stage, field, rate):
    w = work_array(50)
    for name in WORK_FIELDS:
        w[name] = rng.integers(0, 1000, 50)
    hw = HwParams(**{**FREE, stage: rate})
    assert model(w, hw).cycles == pytest.approx(w[field].sum() / rate, rel=1e-12)


def test_empty_work_and_bad_input():
    assert model(work_array(0)).cycles == 0.0
    for bad in ({"zs_px_per_cyc": 0.0}, {"setup_lat": -1.0}, {"hz_lat": math.inf}, {"fine_quads_per_cyc": math.nan}):
        with pytest.raises(ValueError):
            HwParams(**bad)
    with pytest.raises(ValueError, match="structured"):
        model(np.zeros(3))
    w = work_array(2)
    w["pixels"] = -1
    with pytest.raises(ValueError, match="negative"):
        model(w)


def test_depth_bounds_are_stored_outward_on_the_format_grid(rng):
    from warpshadow.spsv.hwmodel import store_depth_bounds

    z = np.sort(rng.uniform(0.0, 1.0, (2000, 2)), axis=1)
    z[:5] = [[0.0, 1.0], [0.5, 0.5], [1 / 65535, 2 / 65535], [np.inf, -np.inf], [1.0, 1.0]]
    for bits in (16, 24):
        q = 2**bits - 1
        s = store_depth_bounds(z, bits)
        fin = np.isfinite(z[:, 0])
        assert np.all(s[fin, 0] <= z[fin, 0]) and np.all(s[fin, 1] >= z[fin, 1])
        assert np.all(z[fin, 0] - s[fin, 0] <= 2.0 / q) and np.all(s[fin, 1] - z[fin, 1] <= 2.0 / q)
        assert np.allclose(s[fin] * q, np.round(s[fin] * q), rtol=0, atol=1e-6)  # on the grid
        assert np.array_equal(s[3], [np.inf, -np.inf])  # an empty tile stays empty
    assert np.array_equal(store_depth_bounds(z, None), z)
    for bad in (8, 32, True, "24"):
        with pytest.raises(ValueError, match="depth_bits"):
            HwParams(depth_bits=bad)


def test_depth_format_changes_the_tiles_culled_never_the_shadows():
    """The low-resolution buffer at 16 and 24 bits and exact: the stencil and the shadows are
    the same bit for bit (and equal to the predicate's); with the bounds only growing as the
    format coarsens, a fixed mode culls fewer tiles by depth, and the split plane's choices
    (the depth ranges it compares) may change."""
    import warpshadow as ws
    from warpshadow.raycast import raycast
    from warpshadow.spsv import render

    box = np.array([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.5, 0.5, 0.0], [-0.5, 0.5, 0.0],
                    [-0.5, -0.5, 1.0], [0.5, -0.5, 1.0], [0.5, 0.5, 1.0], [-0.5, 0.5, 1.0]], np.float32)
    faces = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                      [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])
    ground = np.array([[-6, -6, 0], [6, -6, 0], [6, 6, 0], [-6, 6, 0]], np.float32)
    scene = ws.Scene.from_arrays(np.vstack([ground, box]), np.vstack([[[0, 1, 2], [0, 2, 3]], faces + 4]))
    cam = ws.Camera(position=(4.0, -7.0, 6.0), target=(0.0, 0.0, 0.5), up=(0, 0, 1), fov_y_deg=50.0)
    light = ws.PointLight(position=(0.7, 0.4, 5.0))
    rec = ws.receivers_from_camera(scene, cam, 96, 72)
    ref = raycast(scene, rec, light).visibility
    culled = {}
    for mode in ("zpass+bounds", "zfail+bounds", "split"):
        imgs = {b: render(scene, cam, light, width=96, height=72, mode=mode, receivers=rec, hw=HwParams(depth_bits=b))
                for b in (16, 24, None)}
        for b, img in imgs.items():
            assert np.array_equal(img.result.visibility, ref), (mode, b)
            assert np.array_equal(img.stencil.reshape(-1)[rec.pixel], imgs[None].stencil.reshape(-1)[rec.pixel])
            c = img.report.counts
            culled[mode, b] = (c["culled_bounds"], c["culled_zpass"] + c["culled_zfail"], c["pixels"])
        if mode != "split":
            for k in range(2):  # coarser bounds cull no more tiles
                assert culled[mode, 16][k] <= culled[mode, 24][k] <= culled[mode, None][k], (mode, culled)
    assert any(culled[m, 16] != culled[m, None] for m in ("zpass+bounds", "zfail+bounds", "split"))
