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
