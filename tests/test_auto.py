"""method="auto": exact on every case, each candidate picked where it is built to win by a wide
margin, deterministic for a given input, and receivers without a penumbra decided without a method."""

import itertools
import time

import numpy as np
import pytest

import warpshadow as ws
from warpshadow import penumbra
from warpshadow.pilot import AutoConfig, Pilot, clear_cache
from warpshadow.raycast import raycast, raycast_oracle
from warpshadow.select import _runner
from warpshadow.ssv import cache as ssv_cache
from helpers import icosphere, merge, quad, random_soup

GROUND = quad([(-4, 0, -4), (-4, 0, 4), (4, 0, 4), (4, 0, -4)])
BOX = quad([(-0.5, 1.0, -0.5), (-0.5, 1.0, 0.5), (0.5, 1.0, 0.5), (0.5, 1.0, -0.5)])
RECT = ws.RectLight(center=(0.2, 4.0, 0.1), normal=(0, -1, 0), width=1.5, height=1.0)
BIG = ws.RectLight(center=(0.2, 3.0, 0.1), normal=(0, -1, 0), width=3.0, height=3.0)
#: Pilots that try every candidate (no budget) on larger parts, for the tests of what wins, timed
#: by this process's CPU time: the machine running the tests is shared, and other processes'
#: load moves wall-clock times by several times but not the CPU work a method does.
MEASURE = AutoConfig(budget=float("inf"), setup_share=float("inf"), min_seconds=0.0, penumbra=False, cache=False,
                     pilot_fraction=0.05, min_pilot=1024, repeats=3, timer=time.process_time)


def _receivers(scene, w=64, h=48):
    cam = ws.Camera(position=(0.7, 6.5, 4.5), target=(0.0, 0.4, 0.0), fov_y_deg=55)
    return ws.receivers_from_camera(scene, cam, w, h)


def _ground(n, half=3.0):
    u = (np.arange(n) + 0.5) / n * 2 * half - half
    x, z = np.meshgrid(u, u)
    pos = np.stack([x.ravel(), np.full(x.size, 1e-3), z.ravel()], 1)
    return ws.Receivers.from_points(pos, np.tile([0.0, 1.0, 0.0], (len(pos), 1)))


def _run(scene, rec, light, m, config=None):
    res = ws.shadows(scene, rec, light, method="auto", samples=m, config=config)
    ref = raycast(scene, rec, light, samples=m)
    assert np.array_equal(res.visibility, ref.visibility)
    if res.blocked_bits is not None:
        assert np.array_equal(res.blocked_bits, ref.blocked_bits)
    ch = res.choice
    assert res.method == ch["method"] and ch["reason"] and ch["measured seconds"] > 0
    return res


def test_hard_lights_one_sample_and_translucent_casters_are_exact():
    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(2, radius=0.5, center=(0, 1, 0))))
    rec = _receivers(scene, 96, 72)
    for light in (ws.PointLight(position=(0, 4, 0)), ws.DirectionalLight(direction=(0.2, -1, 0)),
                  ws.SpotLight(position=(0.3, 4, 0), direction=(0, -1, 0), cone_angle_deg=40)):
        res = _run(scene, rec, light, 1)
        assert "hard light" in res.choice["reason"] and res.method in AutoConfig().hard_candidates
    assert "one light sample" in _run(scene, rec, RECT, 1).choice["reason"]
    glass = ws.Scene.from_arrays(scene.points, scene.indices, opacity=np.full(scene.num_triangles, 0.5))
    res = _run(glass, _receivers(glass, 32, 24), RECT, 64)
    assert res.method == "raycast" and "semi-transparent" in res.choice["reason"]


def test_a_box_under_a_large_light_and_many_samples_goes_to_hpc():
    """Two triangles over the ground: HPC's cost grows with triangles, raycast's with N x M rays and SSV's
    with receivers. At 256 x 192 camera pixels (29k receivers) HPC was ~2.8x faster than SSV here (CPU
    time) until SSV's walks got faster: then they tied (22 against 23 ms, warm); at 512 x 384 HPC is
    1.7-1.9x faster (54-74 against 92-137 ms, one locked run), so the case built for HPC is that one."""
    scene = ws.Scene.from_arrays(*merge(GROUND, BOX))
    res = _run(scene, _receivers(scene, 512, 384), BIG, 1024, MEASURE)
    assert res.method == "hpc", res.choice["notes"]
    preds = res.choice["predictions"]
    # the lowest prediction or, HPC being before SSV in the tie-break order, within the margin of it
    # (a CI run predicted SSV 0.075 s and HPC 0.081 s, and picked HPC by that rule)
    assert preds["hpc"] <= min(preds.values()) * (1.0 + AutoConfig().margin)
    assert res.choice["predicted seconds"] == preds["hpc"]


def test_a_dense_sphere_and_many_samples_goes_to_ssv():
    """5,120 small triangles: too many for HPC, too many rays for raycast at M = 1024."""
    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(4, radius=1.0, center=(0, 1.3, 0))))
    res = _run(scene, _receivers(scene, 96, 72), RECT, 1024, MEASURE)
    assert res.method == "ssv", res.choice["notes"]
    preds = res.choice["predictions"]
    assert {"raycast", "ssv"} <= set(preds) and preds["ssv"] == min(preds.values())
    # HPC was piloted too: predicted slower, or its pilot stopped once it cost more than the best total
    assert "hpc" in preds or "more than the best total" in res.choice["notes"]["hpc"]


def test_few_samples_on_a_dense_mesh_go_to_raycast():
    """Eight samples: the soft methods' set-up over 20k triangles costs more than all the rays."""
    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(5, radius=1.0, center=(0, 1.3, 0))))
    res = _run(scene, _receivers(scene), RECT, 8, MEASURE)
    assert res.method == "raycast", res.choice["notes"]


def test_the_pick_is_cached_by_content_and_deterministic_with_a_fixed_clock():
    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(2, radius=0.8, center=(0, 1.3, 0))))
    rec = _receivers(scene)
    clear_cache()
    first = _run(scene, rec, RECT, 64, AutoConfig(min_pilot=128))
    assert not first.choice["cached"] and first.choice["pilot runs"] > 0
    same = ws.Scene.from_arrays(scene.points.copy(), scene.indices.copy())  # another object, same content
    again = _run(same, rec, RECT, 64, AutoConfig(min_pilot=128))
    assert again.choice["cached"] and again.choice["pilot runs"] == 0 and again.choice["pilot seconds"] == 0
    assert (again.method, again.choice["predictions"]) == (first.method, first.choice["predictions"])
    other = _run(same, rec, RECT, 32, AutoConfig(min_pilot=128))  # another sample count: another case
    assert not other.choice["cached"]

    def ticking():  # every timed call lasts exactly one tick: the pick depends on the input alone
        counter = itertools.count()
        return lambda: next(counter) * 1e-3

    fixed = {"cache": False, "budget": np.inf, "setup_share": np.inf, "min_seconds": 0.0, "min_pilot": 128}
    picks = [_run(scene, rec, RECT, 64, AutoConfig(**fixed, timer=ticking())).choice for _ in range(2)]
    assert picks[0]["predictions"] == picks[1]["predictions"] and picks[0]["method"] == picks[1]["method"]
    assert len(picks[0]["predictions"]) == 3


def test_the_budget_stops_later_pilots_and_only_the_pick_keeps_what_its_pilot_built():
    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(3, radius=1.0, center=(0, 1.3, 0))))
    rec = _receivers(scene)
    res = _run(scene, rec, RECT, 64, AutoConfig(cache=False, budget=0.0, min_pilot=128))
    assert set(res.choice["predictions"]) == {"raycast"}
    assert all("not piloted" in res.choice["notes"][m] for m in ("ssv", "hpc"))
    for keep in ("raycast", "ssv"):
        sc = ws.Scene.from_arrays(scene.points, scene.indices)
        ssv_cache.clear()
        before = ssv_cache.keys()
        pilot = Pilot(_runner(RECT, 64, 0, None), sc, rec, MEASURE)
        for method in ("raycast", "ssv"):
            assert pilot.predict(method, float("inf")) > 0
        assert ssv_cache.keys() - before  # SSV's pilot built its edge table and BSP (kept by content)
        pilot.keep(keep)
        built = {k[0] if isinstance(k, tuple) else k for k in sc._device_cache}
        assert "raycast casters" in built
        assert bool(ssv_cache.keys() - before) == (keep == "ssv")  # the loser's structures are dropped


def test_bad_config():
    scene = ws.Scene.from_arrays(*merge(GROUND, BOX))
    with pytest.raises(TypeError, match="AutoConfig"):
        ws.shadows(scene, _receivers(scene, 8, 6), RECT, method="auto", config=object())
    for bad in ({"pilot_fraction": 0.0}, {"min_pilot": 0}, {"budget": -1.0}, {"margin": 2.0}, {"soft_candidates": ()}):
        with pytest.raises(ValueError):
            AutoConfig(**bad)


def test_casters_that_cannot_meet_a_segment_are_culled_exactly():
    """A far cluster of spheres behind the light and outside the receivers' box: auto leaves it
    out (it can block no segment) and still gives raycast's bits on the whole scene."""
    far = [icosphere(1, radius=0.3, center=(8.0 + k, 9.0, -7.0)) for k in range(3)]
    near = icosphere(1, radius=0.5, center=(0, 1, 0))
    scene = ws.Scene.from_arrays(*merge(GROUND, near, *far))
    rec = _receivers(scene, 32, 24)
    res = _run(scene, rec, RECT, 64)
    # the far spheres, and the ground too: every receiver lies above it and so does the light
    assert res.choice["culled casters"] == 3 * len(far[0][1]) + len(GROUND[1])
    assert _run(scene, rec, ws.DirectionalLight(direction=(0.1, -1, 0)), 1).choice["culled casters"] == 0
    # only the ground could go, 2 of 1,282 casters: under one in CULL_MIN_SHARE, not worth a copy
    from warpshadow.select import CULL_MIN_SHARE

    from warpshadow import select

    dense = ws.Scene.from_arrays(*merge(GROUND, icosphere(3, radius=0.5, center=(0, 1, 0))))
    rec = _receivers(dense, 32, 24)
    assert 2 * CULL_MIN_SHARE < dense.num_triangles
    saved, select.CULL_MIN_SHARE = select.CULL_MIN_SHARE, 10**9  # any cull at all
    try:
        assert select._cull_casters(dense, rec, RECT)[1] == len(GROUND[1])  # without the threshold
    finally:
        select.CULL_MIN_SHARE = saved
    assert _run(dense, rec, RECT, 64).choice["culled casters"] == 0


def test_the_cull_leaves_the_scenes_bounds_to_the_methods():
    """The cull pads its region from the box of all the points, at least the scene's own scale, and
    computes no bounds on the scene it copies (a unique over its indices: 4.3 ms on the tree, then
    computed again on the culled copy by the methods): the same casters go as with the scene's scale."""
    from warpshadow import select

    far = [icosphere(1, radius=0.3, center=(8.0 + k, 9.0, -7.0)) for k in range(3)]
    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(1, radius=0.5, center=(0, 1, 0)), *far))
    rec = _receivers(ws.Scene.from_arrays(scene.points, scene.indices), 32, 24)
    culled, dropped = select._cull_casters(scene, rec, RECT)
    assert dropped == 3 * len(far[0][1]) + len(GROUND[1])
    assert "bounds" not in scene._device_cache
    assert 1e-6 * scene.scale <= 1e-6 * max(np.linalg.norm(scene.points.max(0) - scene.points.min(0)),
                                            np.abs(scene.points).max())


@pytest.mark.parametrize("seed", range(4))
def test_the_penumbra_test_is_sound_against_the_oracle(seed):
    """Wherever it decides, every sample's bit is what the brute-force oracle says."""
    rng = np.random.default_rng(seed)
    soup = random_soup(rng, 30, spread=1.5, size=0.4)
    cover = quad([(-0.6, 2.0, -0.6), (-0.6, 2.0, 0.6), (0.6, 2.0, 0.6), (0.6, 2.0, -0.6)])
    scene = ws.Scene.from_arrays(*merge((soup[0] + np.array([0, 1.0, 0], np.float32), soup[1]), cover))
    light = (ws.RectLight(center=(0.1, 4.0, 0.0), normal=(0, -1, 0), width=0.3, height=0.2) if seed % 2 else
             ws.DiskLight(center=(0.0, 4.0, 0.1), normal=(0.1, -1, 0.05), radius=0.15))
    pos = np.column_stack([rng.uniform(-3, 3, 300), rng.uniform(-0.5, 0.5, 300), rng.uniform(-3, 3, 300)])
    status, _ = penumbra.classify_receivers(scene, pos, light)
    ref = raycast_oracle(scene, ws.Receivers.from_points(pos), light, samples=64).blocked()
    assert np.all(ref[status == penumbra.ALL_BLOCKED]) and not np.any(ref[status == penumbra.ALL_VISIBLE])
    assert np.count_nonzero(status == penumbra.ALL_BLOCKED) > 10 and np.count_nonzero(status == 0) > 10


@pytest.mark.parametrize("seed", range(4))
def test_the_penumbra_test_over_raycasts_bvh_decides_as_over_its_own_boxes(seed):
    """Where raycast's BVH is on the scene the test walks it instead of building boxes of its own:
    with fewer casters than ``MAX_VISITS`` both visit every caster whose box meets the shaft's, so
    every status is the same, and sound against the oracle; no boxes of its own are built."""
    rng = np.random.default_rng(seed)
    soup = random_soup(rng, 40, spread=1.5, size=0.4)
    cover = quad([(-0.6, 2.0, -0.6), (-0.6, 2.0, 0.6), (0.6, 2.0, 0.6), (0.6, 2.0, -0.6)])
    parts = ((soup[0] + np.array([0, 1.0, 0], np.float32), soup[1]), cover)
    light = (ws.RectLight(center=(0.1, 4.0, 0.0), normal=(0, -1, 0), width=0.3, height=0.2) if seed % 2 else
             ws.DiskLight(center=(0.0, 4.0, 0.1), normal=(0.1, -1, 0.05), radius=0.15))
    pos = np.column_stack([rng.uniform(-3, 3, 300), rng.uniform(-0.5, 0.5, 300), rng.uniform(-3, 3, 300)])
    own, _ = penumbra.classify_receivers(ws.Scene.from_arrays(*merge(*parts)), pos, light)
    scene = ws.Scene.from_arrays(*merge(*parts))
    raycast(scene, ws.Receivers.from_points(np.zeros((0, 3), np.float32)), light, samples=64)  # its BVH alone
    assert penumbra.RAYCAST_CASTERS in scene._device_cache
    status, _ = penumbra.classify_receivers(scene, pos, light)
    assert ("penumbra boxes", "cpu") not in scene._device_cache
    assert np.array_equal(status, own)
    ref = raycast_oracle(scene, ws.Receivers.from_points(pos), light, samples=64).blocked()
    assert np.all(ref[status == penumbra.ALL_BLOCKED]) and not np.any(ref[status == penumbra.ALL_VISIBLE])
    assert np.count_nonzero(status == penumbra.ALL_BLOCKED) > 10 and np.count_nonzero(status == 0) > 10


def test_a_light_too_small_for_any_penumbra_runs_no_method():
    """A tiny light far above a square: no ground vertex lies in its penumbra (a band 1e-4 wide), so
    each one is decided by the penumbra test and no method runs on them (raycast traces only the 64
    receivers that bound what the test can decide), with raycast's bits. (The
    square is off the grid's symmetry: a shaft across the diagonal between its two triangles is
    covered by neither alone, and is left undecided.)"""
    scene = ws.Scene.from_arrays(*merge(GROUND, quad([(-1.05, 1, -0.9), (-1.05, 1, 1.1), (1.0, 1, 1.1),
                                                      (1.0, 1, -0.9)])))
    rec = _ground(32)
    tiny = ws.RectLight(center=(0.0, 50.0, 0.0), normal=(0, -1, 0), width=0.01, height=0.01)
    res = _run(scene, rec, tiny, 40, AutoConfig(cache=False, min_pilot=128))  # 40: a part-filled last word
    assert res.method == "penumbra test" and res.choice["penumbra test"]
    assert res.counters["auto/penumbra receivers decided"] == len(rec)
    assert 0 < res.counters["auto/penumbra receivers blocked"] < len(rec)
    # no rays at all: with 4 casters HPC's pilot would be its whole run, so raycast's bound on 64
    # receivers is not traced (``select.WHOLE_PENUMBRA_MIN``) and the probe alone decides
    assert res.counters["auto/pilot runs"] == 0 and not any(k.startswith("raycast/") for k in res.counters)
    assert "64 receivers traced by raycast" in res.choice["notes"]["penumbra test"] or \
        "decided" in res.choice["notes"]["penumbra test"]
    # a larger light: the receivers near the shadow's edge have a penumbra and go to the method
    wide = ws.RectLight(center=(0.0, 5.0, 0.0), normal=(0, -1, 0), width=0.6, height=0.6)
    res = _run(scene, rec, wide, 64, AutoConfig(cache=False, min_pilot=128))
    decided = res.counters["auto/penumbra receivers decided"]
    assert res.choice["penumbra test"] and len(rec) // 2 < decided < len(rec) and res.method != "penumbra test"


def test_the_bake_summary_gives_the_pick_the_reason_and_both_times(tmp_path, repo_root):
    pytest.importorskip("pxr")
    from warpshadow.bake import bake

    summary = bake(repo_root / "usd_scenes" / "cornell.usda", tmp_path / "baked.usda", samples=32)
    for info in summary["lights"].values():
        line = info["choice"]
        assert line.startswith(f"auto picked {info['method']}") and "measured" in line


def _ticking(step=1e-3):
    counter = itertools.count()
    return lambda: next(counter) * step


def test_every_pilot_run_is_part_of_the_answer_and_ssv_reuses_raycasts_bvh():
    """Pilots of raycast and SSV on different receivers: both runs' bits are kept (more receivers
    come from the pilot than either run holds), the rest is computed once, and SSV's pilot traced
    through the BVH raycast's pilot built instead of building its own."""
    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(3, radius=0.8, center=(0, 1.3, 0))))
    rec = _receivers(scene, 96, 72)
    config = AutoConfig(cache=False, budget=np.inf, setup_share=np.inf, min_seconds=0.0, min_pilot=256,
                        penumbra=False, soft_candidates=("raycast", "ssv"), timer=_ticking())
    res = _run(scene, rec, RECT, 64, config)
    assert res.counters["auto/receivers from the pilot"] > 256  # each run holds 256
    pilot = Pilot(_runner(RECT, 64, 0, None), ws.Scene.from_arrays(scene.points, scene.indices), rec, config)
    pilot.predict("raycast", float("inf"))
    pilot.predict("ssv", 1.0)
    key = ("raycast casters", "cpu", True)
    assert pilot.twins["ssv"]._device_cache[key] is pilot.twins["raycast"]._device_cache[key]
    (a, ra), (b, rb) = pilot.partial["raycast"], pilot.partial["ssv"]
    assert len(np.setdiff1d(b, a)) > 0
    for ids, part in ((a, ra), (b, rb)):  # each pilot's kept bits are raycast's on its receivers
        ref = raycast(scene, ws.Receivers.from_points(rec.positions[ids], rec.normals[ids]), RECT, samples=64)
        assert np.array_equal(part.visibility, ref.visibility) and np.array_equal(part.blocked_bits, ref.blocked_bits)


def test_a_hard_light_with_no_bvh_yet_goes_to_afsm_where_the_bvh_alone_costs_more():
    """The set-up estimate read on an injected clock (one tick a reading: one call is a tick, times
    the triangle ratio): over ``quick_seconds`` AFSM runs on everything and is the answer, with
    raycast's bits; with a BVH already on the scene raycast is piloted as usual."""
    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(3, radius=0.8, center=(0, 1.3, 0))))
    rec = _receivers(scene, 96, 72)
    light = ws.PointLight(position=(0.2, 4.0, 0.1))
    config = AutoConfig(cache=False, min_pilot=256, timer=_ticking(1e-3), quick_seconds=1e-3, quick_casters=10**9)
    res = _run(scene, rec, light, 1, config)
    assert res.method == "afsm" and "BVH alone" in res.choice["reason"]
    assert res.counters["auto/receivers from the pilot"] == len(rec)
    slow = _run(scene, rec, light, 1, AutoConfig(cache=False, min_pilot=256, timer=_ticking(1e-3),
                                                 quick_seconds=np.inf, quick_casters=10**9))
    assert "BVH alone" not in slow.choice["reason"]
    warm = ws.Scene.from_arrays(scene.points, scene.indices)
    raycast(warm, rec, light)  # builds the BVH on the scene
    again = _run(warm, rec, light, 1, config)
    assert "BVH alone" not in again.choice["reason"] and again.method == "raycast"


def test_an_hpc_pilot_that_is_its_whole_run_goes_first_and_is_the_answer():
    """Two caster triangles under an area light: HPC's pilot takes every triangle, so it runs first
    and its run is the answer (no other candidate is piloted), with raycast's bits."""
    scene = ws.Scene.from_arrays(*merge(GROUND, BOX))
    rec = _receivers(scene, 96, 72)
    res = _run(scene, rec, BIG, 64, AutoConfig(cache=False, min_pilot=256, penumbra=False, timer=_ticking()))
    assert res.method == "hpc" and "whole problem" in res.choice["reason"]
    assert set(res.choice["predictions"]) == {"hpc"} and res.choice["pilot runs"] == 1
    assert all("whole problem" in res.choice["notes"][m] for m in ("raycast", "ssv"))
    assert res.counters["auto/receivers from the pilot"] == len(rec)


class _Modelled:
    """Methods of known cost on an injected clock: a call on ``n`` receivers costs ``fixed + rate n``
    ticks, plus, the first time on a scene (its structure cache empty of it), a set-up of ``setup``
    ticks per triangle, kept on the scene as a real method's BVH or edge table would be."""

    def __init__(self, costs):
        self.costs, self.now, self.calls = costs, 0.0, []

    def clock(self):
        return self.now

    def __call__(self, method, scene, receivers, casters=None):
        fixed, rate, setup = self.costs[method]
        key = ("modelled set-up", method)
        if key not in scene._device_cache:
            scene._device_cache[key] = True
            self.now += setup * scene.num_triangles
        self.now += fixed + rate * len(receivers)
        self.calls.append((method, scene.num_triangles, len(receivers)))
        n = len(receivers)
        return ws.ShadowResult(method, np.ones(n, np.float32), np.zeros((n, 1), np.uint32), 32)


def test_pilots_extrapolate_a_per_call_and_per_receiver_cost_and_leave_the_set_up_out():
    """On methods whose cost is known exactly, each prediction is the cost of the whole run on the
    scene the pilot leaves (fixed + rate N: the set-up each pilot built is not paid again), however
    large the set-up: the first candidate's is timed apart by a call with no receivers (a set-up
    folded into its first run once read as all or nothing of it), a later one's by its warm-up."""
    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(2, radius=0.8, center=(0, 1.3, 0))))
    rec = _ground(160)  # 25,600 receivers
    costs = {"raycast": (2e-3, 40e-6, 1e-2), "ssv": (5e-3, 9e-6, 3e-3)}  # set-ups of 3.2 s and 1 s
    model = _Modelled(costs)
    config = AutoConfig(cache=False, budget=np.inf, setup_share=np.inf, min_seconds=0.0, timer=model.clock)
    pilot = Pilot(model, scene, rec, config)
    t = scene.num_triangles
    first = pilot.predict("raycast", float("inf"))
    on_scene = [(m, k) for m, tris, k in model.calls if tris == t]  # (not the first use's one triangle)
    assert on_scene[:2] == [("raycast", 0), ("raycast", pilot.n_pilot)]  # set-up alone, then the main run
    later = pilot.predict("ssv", first)
    for method, pred in (("raycast", first), ("ssv", later)):
        fixed, rate, _ = costs[method]
        assert pred == pytest.approx(fixed + rate * len(rec), rel=1e-9), pilot.notes[method]
    assert "raycast" in pilot.setups and costs["raycast"][2] * t > 3 * first


def test_a_structure_stage_is_extrapolated_as_a_power_of_the_receivers():
    """``_fit`` against closed forms: the linear part through both sizes, the structure as
    ``s1 (N / n1)^b`` with ``b`` fitted through both sizes inside ``POWER_RANGE``."""
    from warpshadow.pilot import POWER_RANGE

    scene = ws.Scene.from_arrays(*merge(GROUND, BOX))
    rec = _ground(100)
    n, n0, n1 = len(rec), 16, 1024
    pilot = Pilot(_runner(RECT, 64, 0, None), scene, rec, AutoConfig())
    fixed, rate = 1e-3, 5e-6
    for b_true, b_used in ((0.7, 0.7), (0.2, POWER_RANGE[0]), (1.4, POWER_RANGE[1])):
        s = [2e-3 * k ** b_true for k in (n0, n1)]
        pred = pilot._fit("ssv", n0, fixed + rate * n0, n1, fixed + rate * n1, power=tuple(s))
        assert pred == pytest.approx(fixed + rate * n + s[1] * (n / n1) ** b_used, rel=1e-9)
        assert f"N^{b_used:.2f}" in pilot.notes["ssv"]


def test_no_penumbra_boxes_are_built_where_raycasts_bits_show_penumbrae_nearly_everywhere():
    """A large light over a soup of small triangles: nearly every ground receiver sees some samples
    blocked and others not (raycast's bits on 64 stratified receivers say so), so the conservative
    test, which decides only receivers whose samples all agree, could not pay: its caster boxes
    are not built and it is not run; auto's bits are raycast's. A tiny light far above a square
    (every receiver all lit or all blocked) does run it."""
    rng = np.random.default_rng(3)
    pts, idx = random_soup(rng, 400, spread=3.5, size=0.25)
    scene = ws.Scene.from_arrays(*merge(GROUND, (pts + np.array([0, 1.2, 0], np.float32), idx)))
    rec = _ground(64)
    light = ws.RectLight(center=(0.0, 3.0, 0.0), normal=(0, -1, 0), width=4.0, height=4.0)
    res = _run(scene, rec, light, 32, AutoConfig(cache=False, min_pilot=128))
    note = res.choice["notes"]["penumbra test"]
    assert "receivers traced by raycast have no penumbra" in note and not res.choice["penumbra test"], note
    assert int(note.split("%")[0]) < 50 and ("penumbra boxes", "cpu") not in scene._device_cache
    assert "auto/penumbra receivers decided" not in res.counters


class _PowerHpc:
    """A fake HPC on an injected clock: a call with ``T`` caster triangles costs ``R + a T^k`` ticks
    (its receivers' part ``R`` whatever the triangles), as overlapping triangles that fill its masks
    early make a real one's per-triangle cost fall with ``T``."""

    def __init__(self, r, a, k):
        self.r, self.a, self.k, self.now, self.calls = r, a, k, 0.0, []

    def clock(self):
        return self.now

    def __call__(self, method, scene, receivers, casters=None, session=None):
        tris = scene.num_triangles if casters is None else len(casters)
        # a run that casts on into a session's storage costs its triangles' share of the cumulative
        # cost: R + a ((before + T)^k - before^k), as the real one's filled masks make it
        before = 0 if session is None else session.triangles
        self.now += self.r + self.a * ((before + tris) ** self.k - before ** self.k)
        if session is not None:
            session.triangles += tris
        self.calls.append(tris)
        n = len(receivers)
        return ws.ShadowResult(method, np.ones(n, np.float32), np.zeros((n, 1), np.uint32), 32)


def _sphere_scene():
    return ws.Scene.from_arrays(*merge(GROUND, icosphere(3, radius=0.8, center=(0, 1.3, 0))))  # 1,282 triangles


@pytest.mark.parametrize("k_true", [0.8, 0.85, 0.5, 1.0])
def test_hpcs_total_is_fitted_as_its_receivers_part_plus_a_power_of_the_triangles(k_true):
    """Two pilot runs (a 64th of the triangles, at least ``min_triangles``, then ``TRIANGLE_GROWTH``
    times as many) and one with no triangles give ``R``, ``a`` and ``k``: the prediction is the fake's
    closed form ``R + a T^k`` exactly, with ``k`` clipped to ``TRIANGLE_POWER`` (then extrapolated
    from the larger run at the clipped power)."""
    from warpshadow.pilot import TRIANGLE_POWER

    scene, rec = _sphere_scene(), _ground(16)
    model = _PowerHpc(r=0.25, a=0.01, k=k_true)
    config = AutoConfig(cache=False, budget=np.inf, timer=model.clock)
    pilot = Pilot(model, scene, rec, config)
    t = scene.num_triangles
    pred = pilot.predict("hpc", float("inf"))
    timed = [c for c in model.calls if c != 1]  # (not the first use's one triangle)
    assert timed[0] >= config.min_triangles and 0 in timed and timed[-1] > timed[0], timed
    n2 = timed[-1] + next(c for c in timed if c)  # the second run cast on from the first: the fit is cumulative
    k = min(max(k_true, TRIANGLE_POWER[0]), TRIANGLE_POWER[1])
    assert pred == pytest.approx(0.25 + 0.01 * n2 ** k_true * (t / n2) ** k, rel=1e-9), pilot.notes["hpc"]
    if k == k_true:
        assert pred == pytest.approx(0.25 + 0.01 * t ** k_true, rel=1e-9)
    assert f"^{k:.2f}" in pilot.notes["hpc"]


def test_hpcs_prediction_over_the_receivers_left_is_scaled_to_every_receiver():
    """Where an earlier pilot computed some receivers, HPC's runs cast into the others only, and its
    prediction is scaled to all of them, as every other candidate's is: a fake whose cost is
    proportional to the receivers is predicted the same with a quarter of them computed as with none."""
    scene, rec = _sphere_scene(), _ground(32)
    preds = []
    for done in (None, np.arange(0, len(rec), 4)):
        model = _PowerHpc(r=0.25, a=0.01, k=0.8)
        clock = model.__call__

        def call(method, scene_, receivers, casters=None, session=None, model=model, clock=clock):
            before = model.now
            out = clock(method, scene_, receivers, casters, session)
            model.now = before + (model.now - before) * len(receivers) / len(rec)  # cost per receiver
            return out

        pilot = Pilot(call, scene, rec, AutoConfig(cache=False, budget=np.inf, timer=model.clock))
        if done is not None:
            pilot.partial["raycast"] = (done, None)
        preds.append(pilot.predict("hpc", float("inf")))
        if done is not None:
            assert pilot.triangle_receivers("hpc")[0].size == len(rec) - len(done)
    assert preds[1] == pytest.approx(preds[0], rel=1e-9)


def test_hpcs_second_run_is_made_only_where_the_budget_pays_for_it_or_it_decides_the_pick():
    """With a budget too small for a second run, HPC's one run is extrapolated linearly (at most what
    the fit could give) unless the best total lies between the lowest (``k`` at its floor) and the
    highest (linear) prediction: then only the second run can tell whether HPC wins."""
    from warpshadow.pilot import TRIANGLE_POWER

    scene, rec = _sphere_scene(), _ground(16)
    t = scene.num_triangles
    truth = 0.25 + 0.01 * t ** 0.8
    for best, runs in ((1e3, 1), (truth * 1.2, 2), (1e-3 + 0.25, 1)):
        model = _PowerHpc(r=0.25, a=0.01, k=0.8)
        pilot = Pilot(model, scene, rec, AutoConfig(cache=False, budget=1e-6, timer=model.clock))
        pred = pilot.predict("hpc", best)
        with_triangles = [c for c in model.calls if c > 1]
        assert len(with_triangles) == runs, (best, pilot.notes["hpc"])
        n1 = with_triangles[0]
        if runs == 2:
            assert pred == pytest.approx(truth, rel=1e-9)
        elif best > 1:  # HPC wins at its linear (highest) prediction: no second run needed
            assert pred == pytest.approx(0.25 + 0.01 * n1 ** 0.8 * t / n1, rel=1e-9) and pred < best
        else:  # its first run alone costs more than the best total
            assert pred is None
    assert TRIANGLE_POWER[0] < 0.8


def test_hpcs_pilot_runs_take_disjoint_casters_and_their_bits_are_ored_into_the_answer():
    """HPC's two pilot runs take disjoint casters (the second none of the first's), and where HPC is
    picked its final run takes only the rest, its bits ORed with the runs': raycast's bits and
    visibility exactly, also where the parts are every caster and no run is left."""
    from warpshadow.select import _rest_of_casters

    scene, rec = _sphere_scene(), _ground(16)
    model = _PowerHpc(r=0.25, a=0.01, k=0.8)
    pilot = Pilot(model, scene, rec, AutoConfig(cache=False, budget=np.inf, timer=model.clock))
    pilot.predict("hpc", float("inf"))
    (a, _), (b, _) = pilot.triangle_parts["hpc"]
    assert len(np.intersect1d(a, b)) == 0 and len(b) == 4 * len(a) and len(a) >= 64
    real = _ground(40)
    run = _runner(RECT, 64, 0, None)
    ids = scene.caster_ids()
    order = np.random.default_rng(3).permutation(ids)
    rows = np.sort(np.random.default_rng(4).choice(len(real), 700, replace=False))
    sub = ws.Receivers.from_points(real.positions[rows], real.normals[rows])
    ref = raycast(scene, sub, RECT, samples=64)
    for cuts in ((100, 500), (300, len(ids))):  # a rest left for the final run, then none
        parts = [(np.sort(order[i:j]), run("hpc", scene, real, np.ascontiguousarray(scene.points[scene.indices[
            np.sort(order[i:j])]]))) for i, j in ((0, cuts[0]), cuts)]
        out = _rest_of_casters(scene, sub, RECT, "hpc", parts, rows, samples=64, seed=0, threads=None, progress=None)
        assert np.array_equal(out.blocked_bits, ref.blocked_bits) and np.array_equal(out.visibility, ref.visibility)
        assert out.counters["auto/casters from the pilot"] == cuts[1]


def test_hpcs_first_run_is_a_screen_and_no_second_run_is_made_where_it_cannot_win():
    """HPC's first run takes a ``TRIANGLE_GROWTH``-th of its pilot's triangles; where even its lowest
    prediction (``k`` at its floor) is over ``SCREEN_ERROR`` times the best total, no second run is
    made, whatever the budget. Where it has more than ``min_triangles``, a quarter of it is cast
    first and screened the same way: past that screen the rest casts on into the same session."""
    from warpshadow.pilot import SCREEN_ERROR, TRIANGLE_POWER

    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(5, radius=0.8, center=(0, 1.3, 0))))  # 20,482
    rec = _ground(16)
    t = scene.num_triangles
    model = _PowerHpc(r=0.01, a=0.01, k=0.8)
    config = AutoConfig(cache=False, budget=np.inf, timer=model.clock)
    pilot = Pilot(model, scene, rec, config)
    n1 = pilot._triangle_take(scene, first=True)
    assert n1 == int(np.ceil(t * config.pilot_fraction / 4))
    # it is cast in two calls, a quarter first (a screen of its own) and then the rest into the same session
    n_q = len(pilot._triangle_blocks(scene, n1 // 4, 16))
    first = 0.01 + 0.01 * n1 ** 0.8
    lowest_q = 0.01 + 0.01 * n_q ** 0.8 * (t / n_q) ** TRIANGLE_POWER[0]
    lowest = 0.01 + 0.01 * n1 ** 0.8 * (t / n1) ** TRIANGLE_POWER[0]
    assert lowest_q < lowest
    for best, runs in ((lowest_q / SCREEN_ERROR * 0.95, 1), ((lowest_q + lowest) / 2 / SCREEN_ERROR, 2),
                       (lowest / SCREEN_ERROR * 1.1, 3)):
        model.calls.clear()
        pilot = Pilot(model, scene, rec, config)
        assert first < best
        pilot.predict("hpc", best)
        calls = [c for c in model.calls if c > 1]
        assert len(calls) == runs and calls[0] == n_q, pilot.notes["hpc"]
        assert ("screened on a quarter" in pilot.notes["hpc"]) == (runs == 1)
        (quarter, _), *rest = pilot.triangle_parts["hpc"]  # disjoint parts, each kept for the answer
        assert len(quarter) == n_q and all(len(np.intersect1d(quarter, p)) == 0 for p, _ in rest)


def test_hpcs_screen_stops_after_half_its_quarter_where_that_half_alone_rules_hpc_out():
    """Where the screen's quarter has several runs of triangles, the first half of each is cast first:
    the quarter's per-triangle part is at least that half's (the rest cast on into the same session
    costs no less than nothing), so where that half's part scaled at the floor power by the quarter's
    own triangles is over ``SCREEN_ERROR`` times the best total the quarter's lowest prediction is too,
    and the rest is not cast. Else the rest of the quarter follows and the screen goes on as before."""
    from warpshadow.pilot import SCREEN_ERROR, TRIANGLE_POWER

    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(5, radius=0.8, center=(0, 1.3, 0))))  # 20,482
    rec = _ground(16)
    t = scene.num_triangles
    model = _PowerHpc(r=0.01, a=0.01, k=0.8)
    config = AutoConfig(cache=False, budget=np.inf, timer=model.clock, pilot_fraction=1 / 16)
    pilot = Pilot(model, scene, rec, config)
    runs = pilot._triangle_runs(scene, pilot._triangle_take(scene, first=True) // 4, 16)
    n_q = len(np.unique(np.concatenate(runs)))
    n_h = sum(-(-len(r) // 2) for r in runs)
    assert len(runs) > 1 and n_q == sum(len(r) for r in runs)
    lo = TRIANGLE_POWER[0]
    floor = 0.01 + 0.01 * n_h ** 0.8 * (t / n_q) ** lo  # (the quarter's triangles, not the half's: sound)
    lowest_q = 0.01 + 0.01 * n_q ** 0.8 * (t / n_q) ** lo
    own = 0.01 + 0.01 * n_h ** 0.8 * (t / n_h) ** lo  # the half extrapolated by its own triangles
    assert floor < (floor + lowest_q) / 2 < own  # (which would stop the second case: not a bound)
    for best, calls in ((floor / SCREEN_ERROR * 0.95, [n_h]), ((floor + lowest_q) / 2 / SCREEN_ERROR, [n_h, n_q - n_h]),
                        (lowest_q / SCREEN_ERROR * 1.05, None)):
        model.calls.clear()
        pilot = Pilot(model, scene, rec, config)
        pred = pilot.predict("hpc", best)
        made = [c for c in model.calls if c > 1]
        if calls is None:  # past the screen: the rest of its first run follows
            assert made[:2] == [n_h, n_q - n_h] and len(made) > 2, pilot.notes["hpc"]
        else:
            assert made == calls, (made, pilot.notes["hpc"])
        if calls == [n_h]:
            assert "screened on half of a quarter" in pilot.notes["hpc"]
            assert pred == pytest.approx(0.01 + 0.01 * n_h ** 0.8 * t / n_h, rel=1e-9)
            assert lowest_q > SCREEN_ERROR * best  # the whole quarter would have ruled it out too
        parts = [p for p, _ in pilot.triangle_parts["hpc"]]  # disjoint, each kept for the answer
        assert sum(map(len, parts)) == len(np.unique(np.concatenate(parts)))


class _StagedHpc:
    """A fake HPC on the real clock that reports its stages (as the real one does: the per-receiver
    ``build`` and ``resolve`` the pilot reads, and the per-triangle ones), and records
    ``(triangles, receivers)`` of every call."""

    def __init__(self):
        self.calls = []

    def __call__(self, method, scene, receivers, casters=None, session=None):
        tris = scene.num_triangles if casters is None else len(casters)
        self.calls.append((tris, len(receivers)))
        n = len(receivers)
        return ws.ShadowResult(method, np.ones(n, np.float32), np.zeros((n, 1), np.uint32), 32,
                               timings={"build": 0.0, "setup": 0.0, "cast": 0.0, "resolve": 0.0})


def test_hpcs_receivers_part_is_not_timed_apart_on_a_subset_of_the_receivers():
    """HPC's first pilot call with triangles casts into all receivers; no call with no triangles on a
    part of them comes before it (that test's two calls cost 5.5-8 ms on the city and the soup, as much
    as the receivers' part itself, and never ruled HPC out): its screen times the receivers' part from
    the stages it reports."""
    scene, rec = _sphere_scene(), _ground(48)
    model = _StagedHpc()
    pilot = Pilot(model, scene, rec, AutoConfig(cache=False, budget=0.1))
    pilot.predict("hpc", 1e3)
    timed = [c for c in model.calls if c[0] != 1]  # (not the first use's one triangle)
    assert timed and timed[0][0] >= 64 and all(n == len(rec) for _, n in timed), model.calls


class _ThreadedHpc(_PowerHpc):
    """A fake HPC on fake wall and CPU clocks (``wall``, ``cpu``) that reports its stages as the real
    one does: ``build`` and ``resolve`` wall seconds on the calling thread (its receivers' part ``r``
    between them), ``setup`` and ``cast`` summed over ``threads`` threads (its triangles' part, on
    every thread at once). A call of ``T`` triangles takes ``r + a T^k`` of wall, ``threads`` times
    that of CPU (cumulative in a session, as :class:`_PowerHpc`)."""

    def __init__(self, r, a, k, threads=2):
        super().__init__(r, a, k)
        self.threads, self.cpu = threads, 0.0

    def wall(self):
        return self.now

    def __call__(self, method, scene, receivers, casters=None, session=None):
        before = self.now
        out = super().__call__(method, scene, receivers, casters, session)
        part = self.now - before - self.r
        self.cpu += self.threads * (self.now - before)
        out.timings.update(build=0.75 * self.r, resolve=0.25 * self.r, setup=0.1 * self.threads * part,
                           cast=0.9 * self.threads * part)
        return out


def test_hpcs_receivers_part_is_the_share_of_its_wall_time_its_receivers_stages_took(monkeypatch):
    """HPC's per-triangle stages are summed over its threads (more than its wall time on two threads),
    its receivers' stages are wall seconds on the calling thread: the receivers' part is their share
    of the wall time, like with like, and the prediction on the CPU clock is the fake's closed form
    ``threads (r + a T^k)`` exactly (its wall time at the pilots' wall-to-CPU ratio). Taken as the share
    of the per-triangle stages, capped at 1, the receivers' part was 0 and HPC's prediction too high."""
    import types

    from warpshadow.pilot import trials

    scene, rec = _sphere_scene(), _ground(16)
    t = scene.num_triangles
    model = _ThreadedHpc(r=0.1, a=0.01, k=0.8)
    monkeypatch.setattr(trials, "time", types.SimpleNamespace(perf_counter=model.wall, process_time=lambda: model.cpu))
    pilot = Pilot(model, scene, rec, AutoConfig(cache=False, budget=np.inf))
    assert pilot.config.timer is None  # (the stage times are read only on the real clocks)
    pred = pilot.predict("hpc", float("inf"))
    timed = [c for c in model.calls if c != 1]
    assert timed == [64, 256], timed  # no call with no triangles: the receivers' part is from the stages
    assert pred == pytest.approx(2 * (0.1 + 0.01 * t ** 0.8), rel=1e-9), pilot.notes["hpc"]
    assert pilot.wall_seconds("hpc", pred) == pytest.approx(0.1 + 0.01 * t ** 0.8, rel=1e-9)
    assert "receivers' part 0.2 s" in pilot.notes["hpc"]


def test_a_hard_light_on_a_fresh_scene_with_many_casters_goes_to_afsm_with_no_estimate():
    """At ``quick_casters`` casters or more, a hard light on a scene with no BVH yet runs AFSM on
    every receiver with no set-up estimate (one run: AFSM's, the answer), with raycast's bits."""
    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(3, radius=0.8, center=(0, 1.3, 0))))
    rec = _receivers(scene, 96, 72)
    light = ws.PointLight(position=(0.2, 4.0, 0.1))
    res = _run(scene, rec, light, 1, AutoConfig(cache=False, min_pilot=256, quick_casters=1000))
    assert res.method == "afsm" and res.choice["pilot runs"] == 1 and "casters" in res.choice["reason"]
    assert "not piloted" in res.choice["notes"]["raycast"]
    few = _run(scene, rec, light, 1, AutoConfig(cache=False, min_pilot=256, quick_casters=10**6,
                                                quick_seconds=np.inf))
    assert few.method != "afsm" or "casters (at least" not in few.choice["reason"]


def test_a_later_candidates_main_run_takes_the_first_ones_receivers_where_its_warm_up_allows():
    """SSV's main run takes ``n_pilot`` receivers (its bits are part of the answer) where its warm-up's
    rate times that is at most ``MAIN_SHARE`` of the best total; else what the budget left pays for."""
    from warpshadow.pilot import MAIN_SHARE

    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(2, radius=0.8, center=(0, 1.3, 0))))
    rec = _ground(160)
    for rate, big in ((1e-6, True), (1e-3, False)):
        model = _Modelled({"raycast": (2e-3, 40e-6, 0.0), "ssv": (0.0, rate, 0.0)})
        config = AutoConfig(cache=False, budget=0.1, setup_share=np.inf, min_seconds=0.0, timer=model.clock)
        pilot = Pilot(model, scene, rec, config)
        best = pilot.predict("raycast", float("inf"))
        model.calls.clear()
        pilot.predict("ssv", best)
        sizes = [k for m, tris, k in model.calls if m == "ssv" and tris == scene.num_triangles]
        assert (max(sizes) == pilot.n_pilot) == big, (sizes, rate * pilot.n_pilot / best, MAIN_SHARE)


def test_a_later_candidates_main_run_is_charged_only_over_the_best_rate_on_its_receivers():
    """A later candidate's main run gives exact bits for its receivers (they are not computed again),
    so the budget is charged only what it cost over the best predicted total's rate on them: nothing
    where it is cheaper a receiver than the best, the excess where it is dearer. (Charged whole,
    SSV's main run on the soup used up the budget and HPC, the fastest, went unpiloted.)"""
    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(2, radius=0.8, center=(0, 1.3, 0))))
    rec = _ground(160)
    for rate in (1e-6, 100e-6):  # SSV cheaper, then dearer a receiver than raycast's 40 us
        model = _Modelled({"raycast": (2e-3, 40e-6, 0.0), "ssv": (0.0, rate, 0.0)})
        config = AutoConfig(cache=False, budget=np.inf, setup_share=np.inf, min_seconds=0.0, timer=model.clock)
        pilot = Pilot(model, scene, rec, config)
        best = pilot.predict("raycast", float("inf"))
        charges = []
        charge = pilot._charge
        pilot._charge = lambda dt: (charges.append(dt), charge(dt))
        model.calls.clear()
        assert pilot.predict("ssv", best) is not None
        n = max(k for m, tris, k in model.calls if m == "ssv" and tris == scene.num_triangles)
        assert n == pilot.n_pilot
        whole = pilot.last_total  # the main run's calls, the last timed
        assert whole == pytest.approx(config.repeats * rate * n)
        assert charges[-1] == pytest.approx(max(0.0, whole - best * n / len(rec)))
        assert (charges[-1] > 0.0) == (rate > 40e-6)


def test_the_pick_compares_predicted_wall_seconds():
    """Each prediction is taken to wall seconds at its method's own pilots' wall-to-CPU ratio before
    the pick: a method that keeps two threads busy wins over one predicted lower in CPU seconds."""
    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(2, radius=0.8, center=(0, 1.3, 0))))
    pilot = Pilot(lambda *a: None, scene, _ground(64), AutoConfig(cache=False, budget=np.inf, min_seconds=0.0))
    cpu = {"raycast": 1.0, "ssv": 2.0, "hpc": 0.8}
    pilot.predict = lambda method, best: cpu[method]
    pilot.clocked = {"raycast": 1.0, "ssv": 1.0, "hpc": 1.0}
    pilot.walled = {"raycast": 0.5, "ssv": 0.2, "hpc": 1.0}  # wall: 0.5, 0.4, 0.8
    method, preds, why = pilot.pick(("raycast", "ssv", "hpc"))
    assert method == "ssv" and preds == cpu and why == "fastest predicted"
    pilot.walled["ssv"] = 0.23  # wall 0.46: within the margin of... itself, raycast 0.5 within 15%
    assert pilot.pick(("raycast", "ssv", "hpc"))[0] == "raycast"


def test_a_later_set_up_is_not_estimated_where_the_first_ones_bounds_it():
    """SSV's set-up estimate (calls on parts of the triangles) is skipped where ``SETUP_BOUND`` times
    raycast's set-up, timed alone, is within ``setup_share`` of the best total, and run otherwise
    only with no budget: under one, SSV is then not piloted at all (nor estimated)."""
    from warpshadow.pilot import SETUP_BOUND

    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(2, radius=0.8, center=(0, 1.3, 0))))
    rec = _ground(160)
    t = scene.num_triangles
    for setup, estimated in ((1e-7, False), (1e-3, True)):
        model = _Modelled({"raycast": (2e-3, 40e-6, setup), "ssv": (5e-3, 9e-6, 1e-6)})
        config = AutoConfig(cache=False, budget=np.inf, setup_share=0.5, min_seconds=0.0, timer=model.clock)
        pilot = Pilot(model, scene, rec, config)
        best = pilot.predict("raycast", float("inf"))
        assert (SETUP_BOUND * setup * t <= 0.5 * best) != estimated
        pilot.predict("ssv", best)
        parts = [tris for m, tris, k in model.calls if m == "ssv" and 1 < tris < t]
        assert bool(parts) == estimated, model.calls
    # under a finite budget a set-up the bound does not settle is not estimated: SSV is not piloted at all
    model = _Modelled({"raycast": (2e-3, 40e-6, 1e-3), "ssv": (5e-3, 9e-6, 1e-6)})
    pilot = Pilot(model, scene, rec, AutoConfig(cache=False, setup_share=0.5, min_seconds=0.0, timer=model.clock))
    best = pilot.predict("raycast", float("inf"))
    assert SETUP_BOUND * 1e-3 * t > 0.5 * best
    model.calls.clear()
    assert pilot.predict("ssv", best) is None and not [c for c in model.calls if c[0] == "ssv"], model.calls
    assert "bounded only by" in pilot.notes["ssv"]


def test_auto_picks_hpc_and_its_pilot_runs_casters_are_part_of_the_answer():
    """On an injected clock (every reading a tick, so every call costs the same) HPC, first and
    predicted at one call, is picked; its pilot run's bits on part of the casters are ORed into the
    answer and its final run takes only the other casters: raycast's bits and visibility exactly."""
    rng = np.random.default_rng(11)
    pts, idx = random_soup(rng, 300, spread=1.2, size=0.3)
    scene = ws.Scene.from_arrays(*merge(GROUND, (pts + np.array([0.0, 1.8, 0.0], np.float32), idx)))
    rec = _receivers(scene, 64, 48)
    config = AutoConfig(soft_candidates=("hpc", "raycast"), cache=False, penumbra=False, min_pilot=256,
                        min_seconds=0.0, timer=_ticking())
    res = _run(scene, rec, RECT, 64, config)
    assert res.method == "hpc", res.choice["notes"]
    assert 0 < res.counters["auto/casters from the pilot"] < len(scene.caster_ids())
    vis = res.visibility
    assert np.any(vis == 0.0) and np.any((vis > 0.0) & (vis < 1.0))  # umbrae and penumbrae


def test_hpcs_session_leaves_out_the_receivers_raycasts_pilot_computed_and_splices_their_bits(monkeypatch):
    """Where HPC, piloted after raycast, is picked, its pilot runs and its final run cast into a
    session over the receivers raycast's pilot did not compute, and raycast's bits on those it did
    are spliced in: raycast's bits and visibility exactly, and no HPC call on every receiver."""
    from warpshadow import select

    rng = np.random.default_rng(11)
    pts, idx = random_soup(rng, 300, spread=1.2, size=0.3)
    scene = ws.Scene.from_arrays(*merge(GROUND, (pts + np.array([0.0, 1.8, 0.0], np.float32), idx)))
    rec = _receivers(scene, 64, 48)
    hpc, sizes = select._METHODS["hpc"], []

    def recording(casters, receivers, light, **kw):
        if len(casters) > 1:  # (not the first use's one triangle)
            sizes.append(len(receivers))
        return hpc(casters, receivers, light, **kw)

    monkeypatch.setitem(select._METHODS, "hpc", recording)
    config = AutoConfig(soft_candidates=("raycast", "hpc"), cache=False, penumbra=False, min_pilot=256,
                        min_seconds=0.0, budget=np.inf, timer=_ticking())
    res = _run(scene, rec, RECT, 64, config)
    assert res.method == "hpc", res.choice["notes"]
    spliced = res.counters["auto/receivers from the pilot"]
    assert 256 <= spliced < len(rec) and 0 < res.counters["auto/casters from the pilot"] < len(scene.caster_ids())
    assert len(sizes) >= 2 and set(sizes) == {len(rec) - spliced}, sizes


def test_hpcs_session_over_the_receivers_the_penumbra_test_and_raycasts_pilot_left():
    """Under a light so small that the penumbra test decides most receivers, HPC (picked after
    raycast) casts into a session over those it left that raycast's pilot did not compute; the three
    parts together are raycast's bits and visibility exactly."""
    rng = np.random.default_rng(11)
    pts, idx = random_soup(rng, 300, spread=1.2, size=0.3)
    scene = ws.Scene.from_arrays(*merge(GROUND, (pts + np.array([0.0, 1.8, 0.0], np.float32), idx)))
    rec = _receivers(scene, 96, 72)
    light = ws.RectLight(center=(0.2, 4.0, 0.1), normal=(0, -1, 0), width=0.05, height=0.05)
    config = AutoConfig(soft_candidates=("raycast", "hpc"), cache=False, min_pilot=32, min_triangles=4,
                        min_seconds=0.0, budget=np.inf, timer=_ticking())
    res = _run(scene, rec, light, 64, config)
    assert res.method == "hpc" and res.choice["penumbra test"], res.choice["notes"]
    decided = res.counters["auto/penumbra receivers decided"]
    assert 0 < decided < len(rec) - 4 * 32 and res.counters["auto/receivers from the pilot"] >= 32
    assert 0 < res.counters["auto/casters from the pilot"] < len(scene.caster_ids())


def test_hpcs_final_run_casts_on_from_its_pilot_runs_session_with_raycasts_bits():
    """Where HPC's pilot runs cast into a session over the pilot's receivers, the final run takes
    the other casters into that session on those receivers and keeps the rows asked for: raycast's
    bits and visibility exactly."""
    from warpshadow.hpc import HpcSession
    from warpshadow.select import _rest_of_casters

    scene, real = _sphere_scene(), _ground(40)
    run = _runner(RECT, 64, 0, None)
    ids = np.random.default_rng(5).permutation(scene.caster_ids())
    session = HpcSession()
    parts = [(np.sort(ids[i:j]), run("hpc", scene, real, np.ascontiguousarray(
        scene.points[scene.indices[np.sort(ids[i:j])]]), session=session)) for i, j in ((0, 80), (80, 400))]
    rows = np.sort(np.random.default_rng(6).choice(len(real), 900, replace=False))
    sub = ws.Receivers.from_points(real.positions[rows], real.normals[rows])
    out = _rest_of_casters(scene, sub, RECT, "hpc", parts, rows, samples=64, seed=0, threads=None, progress=None,
                           session=(session, real))
    ref = raycast(scene, sub, RECT, samples=64)
    assert np.array_equal(out.blocked_bits, ref.blocked_bits) and np.array_equal(out.visibility, ref.visibility)
    assert session.runs == 3 and session.triangles == len(ids)


def test_hpcs_split_screen_parts_and_final_run_give_raycasts_bits():
    """The real HPC through a screen whose quarter has several runs: the half-run parts (and, past
    the screen, the rest of its pilot runs) cast into one session, and the final run of the other
    casters from it gives raycast's bits and visibility exactly, where the screen stops at the half
    and where it goes on."""
    from warpshadow.select import _rest_of_casters

    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(4, radius=0.8, center=(0, 1.3, 0))))  # 5,122
    rec = _ground(16)
    ref = raycast(scene, rec, RECT, samples=64)
    config = AutoConfig(cache=False, budget=np.inf, pilot_fraction=0.25)
    for best, parts_at_least in ((1e-9, 1), (1e3, 3)):
        pilot = Pilot(_runner(RECT, 64, 0, None), scene, rec, config)
        assert len(pilot._triangle_runs(scene, pilot._triangle_take(scene, first=True) // 4, 16)) > 1
        pilot.predict("hpc", best)
        parts = pilot.triangle_parts["hpc"]
        assert len(parts) >= parts_at_least and (len(parts) == 1) == (best < 1), pilot.notes["hpc"]
        out = _rest_of_casters(scene, rec, RECT, "hpc", parts, np.arange(len(rec)), samples=64, seed=0,
                               threads=None, progress=None, session=(pilot.sessions["hpc"], rec))
        assert np.array_equal(out.blocked_bits, ref.blocked_bits) and np.array_equal(out.visibility, ref.visibility)

def test_ssvs_warm_up_receivers_span_the_scene_in_short_runs():
    """SSV's warm-up (``WARMUP_RECEIVERS``) takes runs of ``WARMUP_SPAN`` consecutive receivers in
    Morton order spread from one end of it to the other (its BSP's spread-dependent part is then in
    both pilot sizes), where its main runs' length (``RUN``) alone would give one run at one end."""
    from warpshadow.pilot import RUN, WARMUP_RECEIVERS, WARMUP_SPAN

    rec = _ground(64)
    pilot = Pilot(lambda *a, **k: None, _sphere_scene(), rec, AutoConfig(cache=False))
    rank = np.empty(len(rec), np.int64)
    rank[pilot.order] = np.arange(len(rec))
    for run, runs in ((WARMUP_SPAN, WARMUP_RECEIVERS // WARMUP_SPAN), (None, 1)):
        pos = np.sort(rank[pilot._blocks(WARMUP_RECEIVERS, "ssv", run)])
        starts = pos[np.r_[True, np.diff(pos) > 1]]
        assert len(pos) == WARMUP_RECEIVERS and len(starts) == runs, pos
        assert pos[0] == 0 and (runs == 1 or pos[-1] == len(rec) - 1)
    assert RUN["ssv"] > WARMUP_RECEIVERS


def test_column_box_equals_numpys_axis_reductions():
    """The receivers' box taken column by column (cull, Morton order) is NumPy's axis-0 min and max
    exactly, for float32 and float64 points, converted to float64."""
    from warpshadow.pilot import column_box

    rng = np.random.default_rng(5)
    for dtype in (np.float32, np.float64):
        p = (rng.standard_normal((1000, 3)) * 1e3).astype(dtype)
        lo, hi = column_box(p)
        assert lo.dtype == hi.dtype == np.float64
        assert np.array_equal(lo, p.min(axis=0).astype(np.float64))
        assert np.array_equal(hi, p.max(axis=0).astype(np.float64))


def test_the_penumbra_tests_caster_boxes_are_the_padded_float64_corner_boxes():
    """The boxes taken vertex by vertex are the corners' float64 min and max, padded, then rounded to
    float32, exactly as an axis-1 reduction of the float64 table gives them."""
    from warpshadow.penumbra import MARGIN_REL, _Boxes

    rng = np.random.default_rng(8)
    pts, idx = random_soup(rng, 300, spread=2.0, size=0.3)
    scene = ws.Scene.from_arrays(*merge(GROUND, (pts, idx)))
    boxes = _Boxes(scene)
    verts = scene.caster_table()[0].astype(np.float64)
    pad = MARGIN_REL * scene.scale
    assert np.array_equal(boxes.lowers.numpy(), (verts.min(axis=1) - pad).astype(np.float32))
    assert np.array_equal(boxes.uppers.numpy(), (verts.max(axis=1) + pad).astype(np.float32))


def test_the_penumbra_bounds_rays_are_part_of_the_answer(monkeypatch):
    """Where raycast's bits on ``PENUMBRA_BOUND`` stratified receivers show too few without a penumbra
    for the test to run, those receivers' bits are kept among the pilot's parts (not traced again)
    and the answer is still raycast's bit for bit."""
    from warpshadow import select

    seen = {}
    compute = select._compute

    def spy(*args, **kwargs):
        seen["partials"] = [len(done) for done, _ in args[5]["partials"]]
        return compute(*args, **kwargs)

    monkeypatch.setattr(select, "_compute", spy)
    rng = np.random.default_rng(3)
    pts, idx = random_soup(rng, 400, spread=3.5, size=0.25)
    scene = ws.Scene.from_arrays(*merge(GROUND, (pts + np.array([0, 1.2, 0], np.float32), idx)))
    light = ws.RectLight(center=(0.0, 3.0, 0.0), normal=(0, -1, 0), width=4.0, height=4.0)
    # (not HPC: its final run goes on from its session over every receiver, and no part is kept)
    res = _run(scene, _ground(64), light, 32, AutoConfig(cache=False, min_pilot=128,
                                                         soft_candidates=("raycast", "ssv")))
    assert not res.choice["penumbra test"] and "receivers traced by raycast" in res.choice["notes"]["penumbra test"]
    assert select.PENUMBRA_BOUND in seen["partials"], seen
    assert res.counters["auto/receivers from the pilot"] >= select.PENUMBRA_BOUND


def test_morton_order_in_uint32_is_the_uint64_order():
    """The pilot's Morton codes computed in uint32 (30 bits) sort the receivers exactly as the same
    codes in uint64 do, ties kept in their given order."""
    from warpshadow.pilot import morton_order

    rng = np.random.default_rng(9)
    p = np.concatenate([rng.random((3000, 3)), np.repeat(rng.random((50, 3)), 4, axis=0)]).astype(np.float32)
    q = p.astype(np.float64)
    lo, hi = q.min(axis=0), q.max(axis=0)
    u = np.clip((q - lo) / np.maximum(hi - lo, 1e-30) * 1023.0, 0, 1023).astype(np.uint64)
    code = np.zeros(len(q), np.uint64)
    for axis in range(3):
        x = u[:, axis]
        for shift, mask in ((16, 0x030000FF), (8, 0x0300F00F), (4, 0x030C30C3), (2, 0x09249249)):
            x = (x | (x << np.uint64(shift))) & np.uint64(mask)
        code |= x << np.uint64(axis)
    assert np.array_equal(morton_order(p), np.argsort(code, kind="stable"))


def test_a_later_candidate_goes_on_past_its_warm_up_where_the_budget_less_the_later_ones_floor_pays():
    """SSV's main run is made where what is left of the budget, less one call as cheap as the cheapest
    seen for each candidate after it, pays for two warm-up calls, even where its even share would not:
    then at its least size (``low``). Where not even that is left, it stops after its warm-up."""
    from warpshadow.pilot import RUN

    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(2, radius=0.8, center=(0, 1.3, 0))))
    rec = _ground(160)  # 25,600 receivers
    t_w = 0.01  # SSV's warm-up call on 16 receivers
    build = 1e-6 * scene.num_triangles  # SSV's set-up, built by its cold warm-up call
    for spare, goes in ((0.03, True), (0.02, False)):  # budget less the warm-ups' charge
        model = _Modelled({"raycast": (2e-3, 40e-6, 0.0), "ssv": (t_w - 16e-9, 1e-9, 1e-6)})
        probe = Pilot(model, scene, rec, AutoConfig(cache=False, timer=model.clock))
        best = probe.predict("raycast", float("inf"))
        # both warm-up calls are charged, the cold one with what it built (lost where SSV loses)
        config = AutoConfig(cache=False, budget=(spare + 2 * t_w + build) / best, setup_share=np.inf,
                            min_seconds=0.0, timer=model.clock)
        pilot = Pilot(model, scene, rec, config)
        best = pilot.predict("raycast", float("inf"))
        pilot.waiting = 2  # SSV, then HPC
        model.calls.clear()
        pred = pilot.predict("ssv", best)
        assert spare / 2 < 2 * t_w  # its even share alone would have stopped it
        sizes = [k for m, tris, k in model.calls if m == "ssv" and tris == scene.num_triangles]
        assert (pred is not None) == goes, pilot.notes["ssv"]
        if goes:
            assert max(sizes) == 2 * RUN["ssv"], sizes


def test_pilot_parts_are_spliced_in_only_where_their_runs_saved_more_than_the_splice_costs():
    """Where the pilot's runs on whole receivers took less than taking the receivers apart would
    (raycast's hard rays on a few casters: tens of ns a receiver), the pick runs on every receiver
    instead and its pilot parts are left out; either way auto's bits are raycast's."""
    from warpshadow.select import _splice_pays

    scene = ws.Scene.from_arrays(*merge(GROUND, BOX))
    rec = _ground(64)
    pilot = Pilot(_runner(RECT, 64, 0, None), scene, rec, AutoConfig())
    pilot.partial, pilot.kept = {"raycast": None}, {"raycast": 1e-3}
    pilot.gather = (512, 1e-3 * 512 / len(rec) * 0.9)  # the splice of all receivers: 0.9 ms
    assert _splice_pays(pilot, len(rec))
    pilot.gather = (512, 1e-3 * 512 / len(rec) * 1.1)
    assert not _splice_pays(pilot, len(rec))
    pilot.gather = (0, 0.0)  # not measured: kept
    assert _splice_pays(pilot, len(rec))
    # end to end: whatever the rule decides on measured times, auto follows it and its bits are
    # raycast's; with taking receivers apart made dear (20 ms a subset against hard rays on a box,
    # tens of ns a receiver), the rule must refuse the splice. (Which way a soft light's run goes
    # is a matter of timing, so the test does not assert it: it failed once under load.)
    from warpshadow import select
    from warpshadow.pilot import parts

    original, rule = parts._subset, select._splice_pays  # (every caller looks _subset up in ``parts``)

    def slow(receivers, idx):
        time.sleep(0.02)
        return original(receivers, idx)

    for light, m, dear in ((RECT, 64, False), (ws.PointLight(position=(0.2, 4.0, 0.1)), 1, True)):
        said = []
        parts._subset = slow if dear else original
        select._splice_pays = lambda pilot, n: said.append(rule(pilot, n)) or said[-1]
        try:
            res = _run(scene, rec, light, m, AutoConfig(cache=False, min_pilot=128, min_seconds=10.0, penumbra=False,
                                                        soft_candidates=("raycast", "ssv")))
        finally:
            parts._subset, select._splice_pays = original, rule
        spliced = res.counters.get("auto/receivers from the pilot", 0)
        assert res.method == "raycast" and len(said) == 1, res.choice["notes"]
        assert (spliced > 0) == said[0] and ("pilot parts" in res.choice["notes"]) == (not said[0])
        if dear:
            assert not said[0], res.choice["notes"]


def test_a_later_candidates_warm_up_that_builds_its_set_up_is_charged_to_the_budget():
    """SSV's cold warm-up builds its edge table: kept if SSV is picked, lost where it loses, so it is
    charged like any pilot run (not charged, it left the budget to a main run that lost 25-95 ms
    more on the blobs and the tree, where raycast won)."""
    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(2, radius=0.8, center=(0, 1.3, 0))))
    rec = _ground(160)
    setup = 1e-5  # a tick per triangle: SSV's set-up, built by its first call on the scene
    model = _Modelled({"raycast": (2e-3, 40e-6, 0.0), "ssv": (1e-3, 9e-6, setup)})
    config = AutoConfig(cache=False, budget=np.inf, setup_share=np.inf, min_seconds=0.0, timer=model.clock)
    pilot = Pilot(model, scene, rec, config)
    best = pilot.predict("raycast", float("inf"))
    charges = []
    charge = pilot._charge
    pilot._charge = lambda dt: (charges.append(dt), charge(dt))
    assert pilot.predict("ssv", best) is not None
    assert "ssv" in pilot.builds  # its warm-up built what its main run and a final run reuse
    cold = setup * scene.num_triangles + 1e-3 + 9e-6 * 16
    assert charges[0] == pytest.approx(cold)  # the first charge is the cold warm-up, its build included


def test_a_later_set_up_must_fit_in_what_is_left_of_the_budget():
    """A later candidate's set-up, bounded by ``SETUP_BOUND`` times the first one's, is lost where it
    loses: where that bound is within ``setup_share`` of the best total but over what is left of the
    budget, the candidate is not piloted at all; with a budget that pays for it, it is."""
    from warpshadow.pilot import SETUP_BOUND

    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(2, radius=0.8, center=(0, 1.3, 0))))
    rec = _ground(160)
    t = scene.num_triangles
    best_guess = 2e-3 + 40e-6 * len(rec)
    setup = 0.2 * best_guess / (SETUP_BOUND * t)  # the bound: a fifth of the best total
    for budget, piloted in ((0.1, False), (0.3, True)):
        model = _Modelled({"raycast": (2e-3, 40e-6, setup), "ssv": (1e-3, 9e-6, 1e-7)})
        config = AutoConfig(cache=False, budget=budget, setup_share=0.5, min_seconds=0.0, timer=model.clock)
        pilot = Pilot(model, scene, rec, config)
        best = pilot.predict("raycast", float("inf"))
        ref = pilot.setup_clocked["raycast"]
        assert SETUP_BOUND * ref <= 0.5 * best and (SETUP_BOUND * ref > budget * best) != piloted
        model.calls.clear()
        assert (pilot.predict("ssv", best) is not None) == piloted, pilot.notes.get("ssv")
        assert bool([c for c in model.calls if c[0] == "ssv"]) == piloted
        if not piloted:
            assert "bounded only by" in pilot.notes["ssv"] and "left of the budget" in pilot.notes["ssv"]


def test_no_content_key_is_computed_where_the_pick_is_structural(monkeypatch):
    """A hard light on a fresh scene of many casters goes to AFSM with no pilot, and a single candidate
    needs none: a cached pick would save nothing, so no content key is computed (and the repeat is
    not a cache hit); where pilots run, the key is computed and the repeat is one."""
    from warpshadow import pilot, select

    calls = []
    key = pilot.content_key
    monkeypatch.setattr(pilot, "content_key", lambda *a: (calls.append(1), key(*a))[1])
    scene = ws.Scene.from_arrays(*merge(GROUND, icosphere(4, radius=0.8, center=(0, 1.3, 0))))
    assert len(scene.caster_ids()) >= AutoConfig().quick_casters
    rec = _receivers(scene, 96, 72)
    light = ws.PointLight(position=(0.2, 4.0, 0.1))
    for _ in range(2):
        res = ws.shadows(ws.Scene.from_arrays(scene.points, scene.indices), rec, light, method="auto")
        assert res.method == "afsm" and not res.choice["cached"]
    assert select._pilots_nothing(scene, rec, light, 1, AutoConfig()) and not calls
    assert not select._pilots_nothing(scene, rec, RECT, 64, AutoConfig())
    small = _receivers(scene, 16, 12)  # too few to pilot: raycast, one candidate
    assert select._pilots_nothing(scene, small, RECT, 64, AutoConfig())
    clear_cache()
    config = AutoConfig(min_seconds=0.0, penumbra=False)
    first = ws.shadows(scene, rec, RECT, method="auto", samples=16, config=config)
    again = ws.shadows(scene, rec, RECT, method="auto", samples=16, config=config)
    assert len(calls) == 2 and not first.choice["cached"] and again.choice["cached"]
