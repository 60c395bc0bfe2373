"""``ws.shadows``: one entry point over every method, and ``method="auto"``.

Methods register here as they land; only registered methods are offered (by the CLI too), and
the baselines only where their optional package is installed.
``auto`` picks the fastest exact method by timing short pilot runs of the candidates on this very
case (:mod:`warpshadow.pilot`, cached by content), decides receivers that have no penumbra without
a method where that pays (:mod:`warpshadow.penumbra`), and says what it picked, why, and the
predicted and measured seconds in ``result.choice``.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable

import numpy as np

from .lights import Light
from .receivers import Receivers
from .results import ShadowResult
from .scene import Scene

__all__ = ["available_methods", "check_light", "describe_choice", "shadows"]

#: Every method the design names, and whether it has landed yet.
PLANNED_METHODS = ("raycast", "afsm", "hpc", "ssv", "spsv", "shadowmap", "embree", "auto")


@dataclasses.dataclass(frozen=True)
class _Method:
    """How ``shadows()`` calls one method: its function, its config class (``None``: it takes
    none) and which of the common keywords it takes."""

    module: str
    function: str
    config: str | None
    takes: tuple[str, ...]

    def __call__(self, scene, receivers, light, *, config, **common) -> ShadowResult:
        mod = importlib.import_module(self.module, __package__)
        name = self.function
        if self.config is None:
            if config is not None:
                raise ValueError(f"method {name!r} takes no config")
        else:
            cls = getattr(mod, self.config)
            if config is not None and not isinstance(config, cls):
                raise TypeError(f"method {name!r} takes a config of type {self.config}, got {type(config).__name__}")
            common["config"] = config
        kwargs = {k: v for k, v in common.items() if k in self.takes or k == "config"}
        return getattr(mod, name)(scene, receivers, light, **kwargs)


_ALL = ("samples", "seed", "threads", "progress")
_METHODS: dict[str, Callable[..., ShadowResult]] = {
    "raycast": _Method(".raycast", "raycast", None, _ALL),
    "afsm": _Method(".afsm", "afsm", "AfsmConfig", ("threads", "progress")),
    "hpc": _Method(".hpc", "hpc", "HpcConfig", _ALL + ("session",)),  # (auto's split runs: HpcSession)
    "spsv": _Method(".spsv.render", "spsv", "SpsvConfig", ("threads",)),
    "ssv": _Method(".ssv.ssv", "ssv", "SsvConfig", _ALL),
    "embree": _Method(".baselines.embree", "embree", None, _ALL),
    "shadowmap": _Method(".baselines.pyrender_sm", "shadowmap", "ShadowMapConfig", ("progress",)),
}


def _shadowmap_available() -> bool:
    # installed, that is; a missing GL context is a clear error when it runs (no context is made here)
    import importlib.util

    return importlib.util.find_spec("pyrender") is not None


def _embree_available() -> bool:
    from .baselines.embree import available

    return available()


#: Methods that need an optional package, and the check that it is installed.
_OPTIONAL = {"embree": _embree_available, "shadowmap": _shadowmap_available}


def available_methods() -> list[str]:
    """Methods that work in this version (and whose optional packages are installed), ``auto`` last."""
    return [name for name in _METHODS if name not in _OPTIONAL or _OPTIONAL[name]()] + ["auto"]


#: Casters are left out only where at least one in this many can be: the culled scene is a copy
#: whose caster ids, table and BVH are all built afresh (on the million-triangle row the cull left
#: out 2 triangles, the ground, and cost 0.8 s, a sixth of AFSM's whole run there).
CULL_MIN_SHARE = 64


def _cull_casters(scene: Scene, receivers: Receivers, light: Light) -> tuple[Scene, int]:
    """The scene less the casters that can meet no segment from a receiver to the light: every
    such segment lies in the box of the receivers and the light, so a caster whose box misses it
    is left out (exact: the same bits). Nothing is culled for a light at infinity, nor where fewer
    than one caster in ``CULL_MIN_SHARE`` could be."""
    from .lights import CylinderLight

    ids = scene.caster_ids()
    if light.is_distant or not len(ids) or not len(receivers):
        return scene, 0
    if light.is_planar:
        ext = light.polygon().astype(np.float64)
    elif isinstance(light, CylinderLight):
        ext = np.asarray(light.center, np.float64) + light.extent * np.array([[-1.0] * 3, [1.0] * 3])
    elif light.is_area:
        ext = np.asarray(light.center, np.float64) + float(light.radius) * np.array([[-1.0] * 3, [1.0] * 3])
    else:
        ext = light.hard_sample()[:, :3].astype(np.float64)
    from .pilot import column_box

    (rlo, rhi), (elo, ehi) = column_box(receivers.positions), column_box(np.asarray(ext, np.float64))
    # the pad from the box of all the points (a superset of the referenced ones, so a pad at least
    # ``1e-6 * scene.scale``): the scene's own bounds (a pass over its indices) are left to the
    # methods, which on a culled copy compute that copy's instead
    plo, phi = column_box(scene.points)
    margin = 1e-6 * max(float(np.linalg.norm(phi - plo)), float(np.abs(np.concatenate([plo, phi])).max()), 1e-30)
    lo, hi = np.minimum(rlo, elo) - margin, np.maximum(rhi, ehi) + margin
    if np.all(plo >= lo) and np.all(phi <= hi):  # every point inside the region: no caster can go
        return scene, 0
    # a triangle's box misses the region iff on some axis all three vertices lie below it (or all
    # above): one bit per axis and side for each vertex, ANDed over a triangle's three (the same
    # comparisons as boxes of float64 corners, without a (T, 3, 3) float64 temporary)
    p = scene.points.astype(np.float64)
    side = np.zeros(len(p), np.uint8)
    for axis in range(3):
        side |= (p[:, axis] < lo[axis]).astype(np.uint8) << np.uint8(2 * axis)
        side |= (p[:, axis] > hi[axis]).astype(np.uint8) << np.uint8(2 * axis + 1)
    idx = scene.indices
    meets = (side[idx[:, 0]] & side[idx[:, 1]] & side[idx[:, 2]]) == 0
    keep = np.ones(scene.num_triangles, bool)
    keep[ids] = meets[ids]
    drop = int(np.count_nonzero(~keep))
    if drop * CULL_MIN_SHARE < len(ids):  # (none, or too few to pay for a copy of the scene)
        return scene, 0
    return keep_triangles(scene, keep), drop


def keep_triangles(scene: Scene, keep) -> Scene:
    """The scene with only the triangles where ``keep`` ``(T,)`` is true (points, prims, lights and
    cameras kept as they are): the casters of a light's shadow link, or those culled out."""
    sel = np.flatnonzero(np.asarray(keep, bool))
    return Scene.from_arrays(scene.points, scene.indices[sel],
                             opacity=None if scene.opacity is None else scene.opacity[sel],
                             prim_paths=scene.prim_paths, tri_prim=scene.tri_prim[sel],
                             tri_face=None if scene.tri_face is None else scene.tri_face[sel], lights=scene.lights,
                             cameras=scene.cameras, meters_per_unit=scene.meters_per_unit, up_axis=scene.up_axis,
                             source=scene.source)


def describe_choice(choice: dict | None) -> str | None:
    """One line for a summary: the pick, why, and its predicted and measured seconds."""
    if not choice:
        return None
    pred = choice.get("predicted seconds")
    times = (f"predicted {pred:.3g} s, " if pred is not None else "") + f"measured {choice['measured seconds']:.3g} s"
    pilot = f", pilot {choice['pilot seconds']:.3g} s" if choice.get("pilot runs") else ""
    return f"auto picked {choice['method']}: {choice['reason']}; {times}{pilot}" + (
        " (pick cached)" if choice.get("cached") else "")


#: Methods that take every light soft and exactly (the others: see :func:`check_light`).
_RAY_METHODS = ("raycast", "embree")


def _only_rays(light: Light) -> bool:
    """A dome, a soft sun or a cylinder: lights only the ray casters take soft."""
    from .lights import CylinderLight

    return (light.is_distant and light.is_area) or isinstance(light, CylinderLight)


def _describe(light: Light) -> str:
    from .lights import DirectionalLight

    if isinstance(light, DirectionalLight):
        return f"a soft DirectionalLight (angle {light.angle_deg:g} deg)"
    return f"a {type(light).__name__}"


def check_light(name: str, light: Light) -> None:
    """Refuse, clearly, a light the method cannot do exactly: a dome or a soft sun anywhere but
    the ray casters (no centre a hard method could use), a cylinder in HPC and SSV (planar and
    sphere lights only). AFSM takes a cylinder's centre, as for every area light; SPSV and the
    shadow map refuse area lights themselves."""
    from .lights import CylinderLight

    if name in _RAY_METHODS or not _only_rays(light):
        return
    if isinstance(light, CylinderLight) and name not in ("hpc", "ssv"):
        return
    raise ValueError(f"method {name!r} does not take {_describe(light)} exactly; "
                     f"use method='raycast' (or 'auto', 'embree')")


def _candidates(scene: Scene, receivers: Receivers, light: Light, samples: int, config) -> tuple[tuple[str, ...], str]:
    """The exact methods worth piloting for this case, and why others are left out."""
    if _only_rays(light):
        return ("raycast",), f"{_describe(light)}: only ray casting takes it exactly"
    if light.is_area:
        if scene.opacity is not None and np.any((scene.opacity > 0) & (scene.opacity < 1)):
            return ("raycast",), "semi-transparent casters: only raycast takes them with an area light"
        if samples <= 1:
            return ("raycast",), "one light sample: a shadow ray a receiver, nothing for a soft method to share"
    if not len(scene.caster_ids()):
        return ("raycast",), "no casters"
    if len(receivers) < 4 * config.min_pilot:
        return ("raycast",), f"{len(receivers)} receivers: too few to pilot"
    return (config.soft_candidates, "area light") if light.is_area else (config.hard_candidates, "hard light")


def _pilots_nothing(scene, receivers, light, samples, config) -> bool:
    """Whether the pick is structural, with no pilot: one candidate, or a hard light on a scene with
    no BVH yet and ``config.quick_casters`` casters or more (AFSM straight away, ``_hard_quick``). A
    cached pick saves nothing there, so no content key is computed for it (0.4-0.9 ms on the hard
    rows of ``bench/auto.py``, whose AFSM runs take 7-35 ms)."""
    candidates, why = _candidates(scene, receivers, light, samples, config)
    return len(candidates) == 1 or (_hard_without_bvh(scene, candidates, why)
                                    and len(scene.caster_ids()) >= config.quick_casters)


def _hard_without_bvh(scene, candidates, why) -> bool:
    """Whether this is :func:`_hard_quick`'s case: a hard light on a scene with no BVH yet, raycast
    first and AFSM among the candidates."""
    return (why == "hard light" and candidates[0] == "raycast" and "afsm" in candidates
            and ("raycast casters", "cpu", True) not in scene._device_cache)


def _runner(light: Light, samples: int, seed: int, threads):
    def run(method, scene, receivers, casters=None, session=None):
        extra = {} if session is None else {"session": session}
        return _METHODS[method](scene if casters is None else casters, receivers, light, samples=samples, seed=seed,
                                config=None, threads=threads, progress=None, **extra)

    return run


def _hard_quick(scene, receivers, light, samples, seed, threads, config, stats) -> dict | None:
    """A hard light on a scene with no BVH yet: where it has ``config.quick_casters`` casters or
    more, or raycast's BVH alone would take longer than ``config.quick_seconds`` (estimated on a few
    triangles), AFSM, which builds nothing per scene, runs on all receivers and is the answer (see
    ``AutoConfig.quick_casters``, ``quick_seconds``); else ``None``."""
    from .pilot import Pilot

    pilot = Pilot(_runner(light, samples, seed, threads), scene, receivers, config, kind=type(light).__name__,
                  hard=True)
    casters = len(scene.caster_ids())
    if casters >= config.quick_casters:  # the structural rule: no estimate (see AutoConfig.quick_casters)
        est, why = None, f"{casters} casters (at least {config.quick_casters}): raycast would build its BVH over them all"
    else:
        est = pilot.setup_of("raycast")
        why = f"raycast's BVH alone would take about {est:.3g} s, over {config.quick_seconds:.3g} s"
        stats["pilot seconds"] += pilot.spent
        stats["pilot runs"] += pilot.runs
        if est <= config.quick_seconds:
            pilot.keep("")
            return None
    spent = pilot.spent
    try:
        _, res = pilot.whole("afsm")
    except (ValueError, TypeError, NotImplementedError):  # AFSM refuses this light
        pilot.keep("")
        return None
    pilot.keep("afsm")
    wall = pilot.spent - spent
    stats["pilot seconds"] += wall
    stats["pilot seconds kept"] = wall
    stats["pilot runs"] += 1
    return {"method": "afsm", "reuse": res, "predictions": {"afsm": wall},
            "notes": {"raycast": f"not piloted: {why}" if est is None else
                      f"its BVH alone would take about {est:.3g} s (estimated on a few triangles)"},
            "reason": f"hard light on a scene with no BVH yet: {why}; afsm builds nothing per scene and ran on "
                      "every receiver (its run is the answer, no other pilot)"}


#: Receivers the first candidate traces before the penumbra test is tried (see :func:`_penumbra_bound`).
PENUMBRA_BOUND = 64
#: Receivers (stratified) the penumbra test is tried on before it runs on all: the share it decides
#: there is known to a few per cent, and each costs up to ``penumbra.MAX_VISITS`` caster tests
#: (1,000 of them took 30 ms on the city, for a test then left unused).
PENUMBRA_PROBE = 256


def _penumbra_bound(scene, receivers, order, light, samples, seed, threads, method, stats, timer, clock):
    """``(share, twins, set-up seconds on timer and on clock, (receivers, result, seconds))``: the share
    of ``PENUMBRA_BOUND`` receivers (stratified along ``order``) whose samples ``method`` finds all
    blocked or all visible. The penumbra test is conservative, so it can decide no larger a share;
    where that is under ``penumbra_min`` neither its caster boxes (a BVH: 35-75 ms on the city, the
    tree, the blobs) nor its probe are built. The rays need ``method``'s set-up (the BVH), which its
    pilot takes over (``twins``). Their bits are exact: where no receiver is then left to the
    penumbra test they are part of the answer, as every whole-receiver pilot run's are (3-12 ms of
    rays on the soft rows of ``bench/auto.py``)."""
    from .pilot import _twin, parts

    run = _runner(light, samples, seed, threads)
    twin = _twin(scene)
    few = np.sort(order[:: max(1, len(order) // PENUMBRA_BOUND)][:PENUMBRA_BOUND])
    t0, c0 = timer(), clock()
    before = len(twin._device_cache)
    run(method, twin, Receivers.from_points(np.zeros((0, 3), np.float32)))
    setup = (timer() - t0, clock() - c0) if len(twin._device_cache) > before else None
    t1 = timer()
    res = run(method, twin, parts._subset(receivers, few))
    stats["pilot seconds"] += timer() - t0
    stats["pilot runs"] += 2
    vis = res.visibility
    return float(np.mean((vis == 0.0) | (vis == 1.0))), {method: twin}, setup, (few, res, timer() - t1)


#: Where HPC's pilot is its whole run (so few casters: ``_whole_pilot``), the share of the probe's
#: receivers the penumbra test must decide for it to run on all (else ``AutoConfig.penumbra_min``), and
#: raycast's bound before the probe is not traced. HPC's hierarchy decides whole nodes of receivers in
#: umbra or in full light at once, so the receivers the test decides cost HPC far less than their
#: share: on the Cornell box (20 casters) the test decided 60% and HPC on the 40% left took 0.044 s
#: against 0.056 s on all; with the test auto took 0.093 s, without it 0.075 s, HPC alone 0.063 s
#: (medians of 5, one locked run). Where it decides nearly all (a light too small for any
#: penumbra), no method runs at all.
WHOLE_PENUMBRA_MIN = 0.9


def _whole_pilot(scene, candidates, config) -> bool:
    """Whether a candidate's pilot is its whole run (HPC on a scene of no more casters than its first
    pilot run takes, ``Pilot.pick``'s first case; see ``WHOLE_PENUMBRA_MIN``)."""
    from .pilot import TRIANGLE_SCALED

    t = len(scene.caster_ids())
    take = max(config.min_triangles, int(np.ceil(t * config.pilot_fraction)))
    return np.isfinite(config.budget) and take >= t and any(m in TRIANGLE_SCALED for m in candidates)


def _pilot_clock(config):
    """The clock pilots are compared by (``AutoConfig.clock``, or the injected ``timer``)."""
    import time

    return config.timer or (time.process_time if config.clock == "cpu" else time.perf_counter)


def _decide(scene, receivers, light, samples, seed, threads, config, timer) -> tuple[dict, np.ndarray | None, dict]:
    """The pick for this case (see :mod:`warpshadow.pilot`): ``(decision, penumbra status or
    None, pilot statistics)``. For a planar area light, raycast's bits on a few stratified
    receivers first bound what the penumbra test could decide (:func:`_penumbra_bound`); where
    that reaches ``config.penumbra_min`` the test is tried on ``PENUMBRA_PROBE`` stratified
    receivers and run on all of them only if it decides at least that share of those; the methods
    are then piloted on the receivers it leaves undecided."""
    from . import penumbra
    from .pilot import SETUP_ALONE, SHARED, Pilot, morton_order

    candidates, why = _candidates(scene, receivers, light, samples, config)
    stats = {"pilot seconds": 0.0, "pilot runs": 0, "penumbra seconds": 0.0, "pilot seconds kept": 0.0}
    decision = {"method": candidates[0], "penumbra": False, "predictions": {}, "notes": {}, "reuse": None,
                "partials": []}
    if len(candidates) == 1:
        decision["reason"] = why
        return decision, None, stats
    if _hard_without_bvh(scene, candidates, why):
        quick = _hard_quick(scene, receivers, light, samples, seed, threads, config, stats)
        if quick is not None:
            decision.update(quick)
            return decision, None, stats
    status, rest, order, twins, setup, traced = None, receivers, None, {}, None, None
    whole = why == "area light" and _whole_pilot(scene, candidates, config)
    if why == "area light" and config.penumbra and light.is_planar:
        # sorted once: the pilot takes it over (not where HPC's pilot is its whole run: its probe
        # takes receivers strided as given, and sorting 65k receivers cost 8-11 ms of a 60 ms call)
        order = np.arange(len(receivers)) if whole else morton_order(receivers.positions)
        bound = None
        if candidates[0] in SETUP_ALONE and not whole:  # (whole: the probe alone, its boxes of few casters)
            bound, twins, setup, traced = _penumbra_bound(scene, receivers, order, light, samples, seed, threads,
                                                  candidates[0], stats, timer, _pilot_clock(config))
            decision["notes"]["penumbra test"] = (f"{bound:.0%} of {PENUMBRA_BOUND} receivers traced by "
                                                  f"{candidates[0]} have no penumbra: at most what it can decide")
    if order is not None and (bound is None or bound >= config.penumbra_min):
        k = max(2, len(receivers) // PENUMBRA_PROBE)
        penumbra.load()
        t0 = timer()
        # on the twin whose BVH the bound's rays built: the test walks raycast's BVH (no boxes of its own:
        # 20 ms on the city, plus 10 ms for a second copy of the casters, for a probe of 4 ms)
        probed = twins.get(candidates[0], scene)
        probe, _ = penumbra.classify_receivers(probed, receivers.positions[order[::k]], light, threads=threads)
        stats["pilot seconds"] += timer() - t0
        share = float(np.mean(probe != penumbra.UNDECIDED))
        need = max(config.penumbra_min, WHOLE_PENUMBRA_MIN) if whole else config.penumbra_min
        decision["notes"]["penumbra test"] = (f"decided {share:.0%} of {len(probe)} pilot receivers" + (
            f" (HPC's pilot is its whole run: the test runs where it decides {need:.0%})" if whole else ""))
        if share < need:  # not used: its boxes are not kept
            scene._device_cache.pop(("penumbra boxes", "cpu"), None)
        else:
            t0 = timer()
            status, _ = penumbra.classify_receivers(probed, receivers.positions, light, threads=threads)
            stats["penumbra seconds"] = timer() - t0
            decision["penumbra"] = True
            undecided = np.flatnonzero(status == penumbra.UNDECIDED)
            if not len(undecided):
                decision.update(method="penumbra test", reason="no receiver has a penumbra: each one decided by "
                                "the penumbra test, no method run")
                return decision, status, stats
            rest = Receivers.from_points(receivers.positions[undecided], receivers.normals[undecided])
            order = None
            if len(rest) < 4 * config.min_pilot:
                for twin in twins.values():  # the BVH the bound's rays built: the reference runs on it
                    scene._device_cache.update(twin._device_cache)
                decision.update(method=candidates[0], reason=f"{len(rest)} receivers left with a penumbra: too "
                                "few to pilot")
                return decision, status, stats
    pilot = Pilot(_runner(light, samples, seed, threads), scene, rest, config,
                  kind=type(light).__name__, hard=not light.is_area, order=None if whole else order, twins=twins)
    if setup is not None:
        pilot.setups[candidates[0]], pilot.setup_clocked[candidates[0]] = setup
    if traced is not None and status is None:  # the bound's rays, over these very receivers: kept
        name = f"{candidates[0]} (penumbra bound)"
        pilot.partial[name], pilot.kept[name] = (traced[0], traced[1]), traced[2]
    method, preds, rule = pilot.pick(candidates)
    pilot.keep(method)
    decision["reuse"] = pilot.results.get(method)
    # HPC's pilot runs on parts of the casters (all receivers, exact bits): ORed into the answer
    decision["triangle parts"] = pilot.triangle_parts.get(method) if decision["reuse"] is None else None
    # (and the session they cast into, over the receivers no earlier pilot run computed, their indices
    # into ``rest``: the final run goes on from it there)
    decision["triangle session"] = None
    if decision["triangle parts"] and method in pilot.sessions:
        idx, sub = pilot.triangle_receivers(method)
        decision["triangle session"] = (pilot.sessions[method], sub, idx)
    # every pilot run on whole receivers of the real casters gave exact bits: all are kept, the pick's first
    # (where HPC's final run goes on from a session over every receiver, none: it covers them all; over
    # the others, all of them, whatever the splice costs: nothing else computes their receivers)
    session_all = decision["triangle session"] is not None and decision["triangle session"][2] is None
    decision["partials"] = [] if session_all else [
        pilot.partial[m] for m in sorted(pilot.partial, key=lambda m: m != method)]
    if (decision["partials"] and status is None and decision["triangle session"] is None
            and not _splice_pays(pilot, len(receivers))):
        decision["notes"]["pilot parts"] = ("not spliced into the answer: their runs took less than taking "
                                            "the receivers apart would")
        decision["partials"] = []
    stats["pilot seconds"] += pilot.spent
    # the pilot runs whose bits are part of the answer (the pick's, and every whole-receiver run)
    used = [method] if decision["reuse"] is not None or not decision["partials"] \
        else [m for m in pilot.partial] + [method]
    # (and the set-up its pilots built for it, the BVH it traces and its own structures: SSV's edge
    # table; the predictions leave that out, it is built already, but the pick's reported one has it)
    setup = sum(t for m, t in pilot.setups.items() if m == method or method in SHARED) + pilot.builds.get(method, 0.0)
    stats["pilot seconds kept"] = (sum(pilot.kept.get(m, 0.0) for m in set(used)) + setup
                                   + (pilot.kept_triangles.get(method, 0.0) if decision["triangle parts"] else 0.0))
    decision["set-up seconds"] = setup
    stats["pilot runs"] += pilot.runs
    decision["predictions"] = {m: pilot.wall_seconds(m, p) for m, p in preds.items()}
    decision["notes"].update(pilot.notes)
    ranked = ", ".join(f"{m} {t:.3g} s" for m, t in sorted(decision["predictions"].items(), key=lambda kv: kv[1]))
    decision["method"] = method
    decision["reason"] = (f"{why}: pilot runs predict {ranked or 'nothing'}; {method}: {rule}"
                          + (f"; {len(receivers) - len(rest)} receivers decided by the penumbra test"
                             if decision["penumbra"] else "")
                          + ("; its pilot run covered the whole problem and is the answer"
                             if decision["reuse"] is not None else ""))
    return decision, status, stats


def _splice_pays(pilot, n: int) -> bool:
    """Whether the pilot runs on whole receivers save more than splicing them into the answer costs:
    their runs' wall seconds against taking the other receivers apart (the first candidate's main
    run's receivers were taken apart in ``pilot.gather``; scaled to all ``n``, a floor on the splice,
    which also assembles the parts). On the Cornell box's hard light (65k receivers at 43 ns each)
    the parts' rays saved 0.4-0.6 ms and the splice cost 3.5 ms: auto took 13.2 ms with them, 9.6
    without (medians of 15, one run); under an area light a receiver's rays cost microseconds."""
    size, seconds = pilot.gather
    if size <= 0 or pilot.config.timer is not None:  # (an injected clock: kept as before, deterministic)
        return True
    saved = sum(pilot.kept.get(m, 0.0) for m in pilot.partial)
    return saved >= seconds * n / size


def _assemble(n: int, samples: int, soft: bool, status, parts) -> tuple[np.ndarray, np.ndarray | None]:
    """Visibility and bits of all ``n`` receivers: the penumbra test's answers (``status``, or
    ``None``) and each ``(indices, visibility, bits)`` part's."""
    from .penumbra import ALL_BLOCKED

    m = int(samples)
    words = (m + 31) // 32
    vis = np.ones(n, np.float32)
    bits = np.zeros((n, words), np.uint32) if soft else None
    if status is not None:
        full = np.full(words, 0xFFFFFFFF, np.uint32)
        if m % 32:
            full[-1] = np.uint32((1 << (m % 32)) - 1)
        blocked = status == ALL_BLOCKED
        bits[blocked] = full
        vis[blocked] = 0.0
    for idx, v, b in parts:
        vis[idx] = v
        if soft:
            bits[idx] = b
    return vis, bits


def _pilot_parts(base: np.ndarray, decision: dict) -> tuple[list, np.ndarray]:
    """What the pilot runs already computed, as ``(indices, visibility, bits)`` parts over the
    receivers ``base`` (each receiver once, the pick's runs first), and the receivers left."""
    if decision.get("reuse") is not None:  # a pilot run that covered every triangle and receiver
        res = decision["reuse"]
        return [(base, res.visibility, res.blocked_bits)], base[:0]
    covered = np.zeros(len(base), bool)
    parts = []
    for done, res in decision.get("partials") or ():
        new = ~covered[done]
        if not new.any():
            continue
        parts.append((base[done[new]], res.visibility[new], None if res.blocked_bits is None else
                      res.blocked_bits[new]))
        covered[done[new]] = True
    return parts, base[~covered]


def _rest_of_casters(scene, sub, light, name, parts, rows, *, samples, seed, threads, progress,
                     session=None) -> ShadowResult:
    """``name`` on the receivers ``sub`` with only the casters its pilot runs did not take, its bits
    ORed with those runs' (``parts``: ``(caster ids, result over the pilot's receivers)``, ``rows``:
    ``sub``'s rows there). Exact: a sample is blocked by the casters iff by one of them, so by some
    part of them; the visibility is then counted from the bits as every method counts it.
    ``session``: ``(HpcSession, the pilot's receivers)`` the pilot runs cast into: the run goes on
    from it on those receivers (its tree and masks reused), ``rows`` taken."""
    ids = scene.caster_ids()
    done = np.concatenate([sel for sel, _ in parts])
    rest = ids[~np.isin(ids, done)]
    m = int(samples)
    if len(rest):
        tris = np.ascontiguousarray(scene.points[scene.indices[rest]])
        if session is not None:
            main = _METHODS[name](tris, session[1], light, samples=samples, seed=seed, config=None,
                                  threads=threads, progress=progress, session=session[0])
            bits = main.blocked_bits[rows]
        else:
            main = _METHODS[name](tris, sub, light, samples=samples, seed=seed, config=None, threads=threads,
                                  progress=progress)
            bits = main.blocked_bits.copy()
    else:
        main = None
        bits = np.zeros((len(sub), (m + 31) // 32), np.uint32)
    for _, res in parts:
        bits |= res.blocked_bits[rows]
    blocked = np.bitwise_count(bits).sum(axis=1, dtype=np.int64)
    vis = (np.float32(m) - blocked.astype(np.float32)) / np.float32(m)  # as raycast: (m - blocked) / m
    out = ShadowResult(name, vis.astype(np.float32), bits, m, timings=dict(main.timings) if main else {},
                       counters=dict(main.counters) if main else {}, config=main.config if main else None)
    out.counters["auto/casters from the pilot"] = int(len(done))
    return out


def _compute(scene, receivers, light, name, status, decision, *, samples, seed, threads, progress) -> ShadowResult:
    """The receivers' result: those the penumbra test decided, those pilot runs already computed
    (each pilot's bits are exact, whichever method ran it, so all are kept), the rest by the pick."""
    from .penumbra import UNDECIDED

    n = len(receivers)
    base = np.flatnonzero(status == UNDECIDED) if status is not None else np.arange(n)
    parts, todo = _pilot_parts(base, decision)
    main = None
    if len(todo):
        sub = receivers if len(todo) == n else Receivers.from_points(receivers.positions[todo],
                                                                       receivers.normals[todo])
        if decision.get("triangle parts"):
            rows = np.searchsorted(base, todo)  # (positions in ``base``: the pilot's receivers)
            session = decision.get("triangle session")
            if session is not None and session[2] is not None:  # a session over the receivers no pilot ran
                pos = rows
                rows = np.searchsorted(session[2], pos)
                if not np.array_equal(session[2][rows], pos):
                    raise AssertionError("auto: HPC's session does not hold the receivers left to compute")
            if session is not None:
                session = session[:2]  # (the session, its receivers): what _rest_of_casters casts into
            main = _rest_of_casters(scene, sub, light, name, decision["triangle parts"], rows, samples=samples,
                                    seed=seed, threads=threads, progress=progress, session=session)
        else:
            main = _METHODS[name](scene, sub, light, samples=samples, seed=seed, config=None, threads=threads,
                                  progress=progress)
        if len(todo) == n:
            return main
    from_pilot = int(sum(len(p[0]) for p in parts))
    if main is not None:
        parts.append((todo, main.visibility, main.blocked_bits))
    elif decision.get("reuse") is not None:
        main = decision["reuse"]
    vis, bits = _assemble(n, samples, light.is_area, status, parts)
    result = ShadowResult(main.method if main else name, vis, bits, main.num_samples if main else int(samples),
                          timings=dict(main.timings) if main else {}, counters=dict(main.counters) if main else {},
                          config=main.config if main else None)
    result.counters["auto/receivers from the pilot"] = from_pilot
    if status is not None:
        result.counters.update({"auto/penumbra receivers decided": int(n - len(base)),
                                "auto/penumbra receivers blocked": int(np.count_nonzero(status == 1))})
    return result


def _auto(scene: Scene, receivers: Receivers, light: Light, *, samples: int, seed: int, config, threads,
          progress, decided: dict | None = None) -> ShadowResult:
    """``method="auto"``: casters no segment can meet left out (:func:`_cull_casters`), the exact
    method picked by pilot runs (:mod:`warpshadow.pilot`, cached by content), receivers without a
    penumbra decided by :mod:`warpshadow.penumbra` where that pays, and the rest computed by the
    pick. ``result.choice`` gives the pick, the reason, the predicted and the measured seconds.
    ``decided``: a pick made before (:class:`ShadowPipeline` keeps one per topology and light
    class), run without any pilot."""
    import time

    from .pilot import AutoConfig, cached, content_key, remember

    config = config or AutoConfig()
    if not isinstance(config, AutoConfig):
        raise TypeError(f"method 'auto' takes a config of type AutoConfig, got {type(config).__name__}")
    timer = config.timer or time.perf_counter
    original, culled = scene, 0
    # not where a BVH is on the scene already (a culled copy would build its own) nor for a kept
    # pick (ShadowPipeline: the BVH it refits lives on the whole scene)
    if decided is None and ("raycast casters", "cpu", True) not in scene._device_cache:
        scene, culled = _cull_casters(scene, receivers, light)
    key = content_key(original, receivers, light, samples, seed, threads, config) \
        if config.cache and decided is None and not _pilots_nothing(scene, receivers, light, samples, config) else None
    decision = cached(key) if key is not None else decided
    hit = decision is not None
    stats = {"pilot seconds": 0.0, "pilot runs": 0, "penumbra seconds": 0.0, "pilot seconds kept": 0.0}
    status = None
    if decision is None:
        decision, status, stats = _decide(scene, receivers, light, samples, seed, threads, config, timer)
        if key is not None:
            remember(key, {k: v for k, v in decision.items()
                            if k not in ("reuse", "partials", "triangle parts", "triangle session")})
    t0 = timer()
    if decision["penumbra"] and status is None:
        from .penumbra import classify_receivers

        status, _ = classify_receivers(scene, receivers.positions, light, threads=threads)
    name = decision["method"]
    if decided is not None and name not in _METHODS:  # "penumbra test" alone last time: the rest by the reference
        name = "raycast"
    result = _compute(scene, receivers, light, name, status, decision, samples=samples, seed=seed, threads=threads,
                      progress=progress)
    # the pick's own pilot runs that are part of the answer count as its time, not as overhead
    measured = timer() - t0 + stats["penumbra seconds"] + stats["pilot seconds kept"]
    predicted = decision["predictions"].get(name)
    if predicted is not None:  # with the set-up its pilots built for it: comparable with the measured time
        predicted += decision.get("set-up seconds", 0.0)
    result.timings["auto pilot"] = stats["pilot seconds"]
    result.counters["auto/pilot runs"] = stats["pilot runs"]
    result.choice = {
        "method": name, "reason": decision["reason"],
        "predicted seconds": predicted, "measured seconds": measured,
        "pilot seconds": stats["pilot seconds"], "pilot runs": stats["pilot runs"],
        "pilot seconds kept": stats["pilot seconds kept"],
        "overhead": (stats["pilot seconds"] - stats["pilot seconds kept"]) / measured if measured > 0 else 0.0,
        "predictions": dict(decision["predictions"]), "notes": dict(decision["notes"]),
        "penumbra test": decision["penumbra"], "cached": hit, "culled casters": culled,
        "kept pick": decided is not None,
    }
    return result

def shadows(
    scene: Scene,
    receivers: Receivers,
    light: Light,
    *,
    method: str = "auto",
    samples: int = 64,
    seed: int = 0,
    config=None,
    threads: int | None = None,
    progress=None,
) -> ShadowResult:
    """Visibility of ``light`` from every receiver.

    Args:
        scene: casters.
        receivers: ``N`` points (see :func:`receivers_from_camera`, :meth:`Receivers.from_points`).
        light: any light; area lights give soft shadows with ``samples`` samples. A light with
            ``shadow=False`` (UsdLux ``shadow:enable = false``) is shadowed by nothing: visibility 1.
        method: one of :func:`available_methods`.
        samples: light samples ``M`` for soft shadows.
        seed: sample set; all soft methods take the same samples for the same light, ``M`` and seed.
        config: the method's config dataclass, ``None`` for its defaults (``auto``:
            :class:`warpshadow.pilot.AutoConfig`).
        threads: CPU threads, default all cores.
        progress: optional ``callback(done, total)``.

    Returns:
        :class:`ShadowResult`.
    """
    if not isinstance(scene, Scene):
        raise TypeError(f"scene must be warpshadow.Scene, got {type(scene).__name__}")
    if not isinstance(light, Light):
        raise TypeError(f"light must be a warpshadow light, got {type(light).__name__}")
    if not isinstance(receivers, Receivers):
        raise TypeError(f"receivers must be warpshadow.Receivers, got {type(receivers).__name__}")
    if not light.shadow:  # UsdLux shadow:enable = false: nothing casts this light's shadows
        scene = keep_triangles(scene, np.zeros(scene.num_triangles, bool))
    if method == "auto":
        return _auto(scene, receivers, light, samples=samples, seed=seed, config=config, threads=threads,
                     progress=progress)
    if method not in _METHODS:
        state = "is not implemented yet" if method in PLANNED_METHODS else "is unknown"
        raise ValueError(f"method {method!r} {state}; available: {', '.join(available_methods())}")
    check_light(method, light)
    return _METHODS[method](
        scene, receivers, light, samples=samples, seed=seed, config=config, threads=threads, progress=progress
    )
