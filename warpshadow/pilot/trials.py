"""The :class:`Pilot`: times candidate methods on parts of one problem, within a budget, and picks
one (see :mod:`warpshadow.pilot`); its trials are in :mod:`.receiver_trials` and
:mod:`.triangle_trials`."""

from __future__ import annotations

import time

import numpy as np

from ..receivers import Receivers
from ..scene import Scene

from .cache import _SETUP_RATES, _WARMED
from .config import AutoConfig
from . import parts
from .parts import _kept_structures, _twin, column_box, morton_order
from .receiver_trials import ReceiverTrials
from .rules import DEFAULT_RUN, HARD_RUN, MAX_BLOCKS, RUN, SETUP_FRACTION, SHARED, TRIANGLE_BLOCKS, TRIANGLE_SCALED
from .triangle_trials import TriangleTrials


class Pilot(ReceiverTrials, TriangleTrials):
    """Times candidate methods on parts of one problem (see :mod:`warpshadow.pilot`).

    Args:
        run: ``run(method, scene, receivers, casters=None) -> ShadowResult``, the method called
            with the problem's light, samples, seed and threads (``casters``: a triangle array that
            replaces the scene's casters).
        scene: the (culled) casters.
        receivers: the receivers the method will run on.
        config: :class:`AutoConfig`.
        kind: the kind of light (each kind has kernels of its own to load once).
        hard: whether the light gives hard shadows (longer runs, see ``HARD_RUN``).
        order: the receivers' Morton order, if the caller has it.
        twins: copies of the scene (:func:`_twin`) on which a method's set-up was built already.
    """

    def __init__(self, run, scene: Scene, receivers: Receivers, config: AutoConfig, *, kind: str = "",
                 hard: bool = False, order: np.ndarray | None = None, twins: dict | None = None):
        self.run, self.scene, self.receivers, self.config, self.kind = run, scene, receivers, config, kind
        self.hard = hard
        self.timer = config.timer or (time.process_time if config.clock == "cpu" else time.perf_counter)
        self.current = ""  # the method being piloted
        self.clocked: dict[str, float] = {}  # its pilot seconds on the pick's clock, and on the wall
        self.walled: dict[str, float] = {}
        self._order = order  # computed on first use: a hard light's quick path needs none
        n = len(receivers)
        self.n_pilot = max(config.min_pilot, int(round(n * config.pilot_fraction)))
        self.floor = float("inf")  # the cheapest pilot call seen: what any further pilot costs at least
        self.spent = 0.0  # every pilot second
        self.charged = 0.0  # those counted against the budget
        self.runs = 0
        self.twins: dict[str, Scene] = dict(twins or {})  # a method's copy of the scene (built before: taken over)
        self.outside: dict[str, set] = {}  # per method: what its pilots left in SSV's cache
        self.notes: dict[str, str] = {}
        self.memo: dict = {}
        self.results: dict = {}  # method -> a pilot run that covered the whole problem
        self.triangle_parts: dict = {}  # method -> [(caster ids, its run on all receivers with them)]
        self.kept_triangles: dict[str, float] = {}  # method -> wall seconds of those runs
        # method -> its HpcSession: each triangle run casts on into the storage of the ones before
        # (one tree, masks filled by the earlier triangles), and the final run on the rest goes on from it
        self.sessions: dict = {}
        self.partial: dict = {}  # method -> (receiver indices, its pilot run on them)
        self.kept: dict[str, float] = {}  # method -> wall seconds of that run, part of the answer if picked
        self.setups: dict[str, float] = {}  # method -> wall seconds of its set-up call (kept on the scene)
        self.setup_clocked: dict[str, float] = {}  # the same on the pick's clock
        self.builds: dict[str, float] = {}  # method -> wall seconds of the warm-up that built its structures
        self.waiting = 1  # candidates from the one piloted now to the last (the budget left is shared)
        self.gather = (0, 0.0)  # (receivers, seconds) of taking the first candidate's main run's receivers apart

    @property
    def order(self) -> np.ndarray:
        """The receivers' Morton order (sorting 65k receivers costs about 7-10 ms: done once, when
        needed). For a hard light, coherent receivers (camera rows, mesh-order vertices) keep their
        own order: raycast gathers casters for runs of consecutive receivers as given, so runs of
        them are what its whole run traces, and no sort is paid on a job of a few tens of ms."""
        if self._order is None:
            from ..bvh import incoherent

            pos = self.receivers.positions
            self._order = np.arange(len(pos)) if self.hard and not incoherent(pos) else morton_order(pos)
        return self._order

    def _timed(self, fn, *, repeat: bool = True):
        """Seconds of ``fn()`` on the pick's clock (the fastest of ``config.repeats`` runs: load
        only ever adds time), and its result. Wall seconds, less the kernel compile or cache load a
        run reports, are what ``spent`` sums; the budget counts the clock's (``last_total``)."""
        best, out, total = float("inf"), None, 0.0
        for _ in range(self.config.repeats if repeat else 1):
            w0, c0 = time.perf_counter(), self.timer()
            out = fn()
            dt, wall = self.timer() - c0, time.perf_counter() - w0
            wall = max(0.0, wall - float(out.timings.get("compile", 0.0)))
            if self.config.timer is None and self.config.clock == "wall":
                dt = wall
            dt = max(0.0, dt)
            self.spent += wall
            self.runs += 1
            best = min(best, dt)
            total += dt
            self.clocked[self.current] = self.clocked.get(self.current, 0.0) + dt
            self.walled[self.current] = self.walled.get(self.current, 0.0) + wall
        self.last_total = total
        self.last_wall = wall
        return best, out

    def _charge(self, dt: float) -> None:
        """Count ``dt`` (the last timed call's runs) against the budget."""
        self.charged += dt

    def predict(self, method: str, best: float) -> float | None:
        """Predicted seconds of ``method`` on the whole problem, or ``None`` (with a note) where it
        cannot take the problem or cannot win against ``best``."""
        if method not in self.twins:
            self.twins[method] = _twin(self.scene)
            for key in SHARED.get(method, ()):  # built by an earlier pilot: used, not built again
                have = next((t._device_cache[key] for t in self.twins.values() if key in t._device_cache), None)
                if have is not None:
                    self.twins[method]._device_cache.setdefault(key, have)
        twin = self.twins[method]
        self.current = method
        _, kept = _kept_structures(twin)
        try:
            self._first_use(method)
            if method in TRIANGLE_SCALED:
                return self._predict_triangles(method, twin, best)
            return self._predict_receivers(method, twin, best, first=not np.isfinite(best))
        except (ValueError, TypeError, NotImplementedError) as exc:  # the method refuses this light or scene
            self.notes[method] = f"cannot run: {' '.join(str(exc).split())[:120]}"
            return None
        finally:
            self.outside.setdefault(method, set()).update(_kept_structures(twin)[1] - kept)

    def _first_use(self, method: str) -> None:
        """Run ``method`` once, untimed, on one triangle and a few receivers: its first call in a
        process loads kernel modules (not all of which it reports as compile time), which no
        later call pays."""
        key = (method, self.kind)
        if key in _WARMED:
            return
        lo, hi = column_box(self.receivers.positions)
        mid = (lo + hi) / 2
        d = np.maximum(hi - lo, 1e-3)
        tri = Scene.from_arrays(np.array([mid, mid + [d[0], 0, 0], mid + [0, 0, d[2]]]), np.array([[0, 1, 2]]))
        few = parts._subset(self.receivers, self.order[:: max(1, len(self.order) // 8)][:8])
        if method == "hpc":
            self.run(method, tri, few, np.ascontiguousarray(tri.points[tri.indices]))
        else:
            self.run(method, tri, few)
        _WARMED.add(key)

    def _run_length(self, method: str) -> int:
        return HARD_RUN if self.hard else RUN.get(method, DEFAULT_RUN)

    def _blocks(self, size: int, method: str, run: int | None = None) -> np.ndarray:
        """About ``size`` receivers: runs of ``RUN[method]`` consecutive receivers in Morton order
        (fewer runs when ``size`` is small), spread evenly along it. A run keeps its receivers as
        dense as the whole set, so that what a method builds over them costs per receiver what it
        will; the spread covers the scene."""
        n = len(self.order)
        count = max(1, min(MAX_BLOCKS, size // (run or self._run_length(method))))
        run = max(1, -(-size // count))
        starts = np.linspace(0, max(0, n - run), count).astype(np.int64)
        return np.unique(np.concatenate([self.order[s:s + run] for s in starts]))

    def _triangle_blocks(self, scene: Scene, take: int, run: int = 1, exclude: np.ndarray | None = None) -> np.ndarray:
        """About ``take`` caster ids in at most ``TRIANGLE_BLOCKS`` runs of Morton-ordered triangles
        spread evenly (neighbours stay together, as a method's clusters would have them), each run at
        least ``run`` long (fewer runs where ``take`` is small), none of them in ``exclude``."""
        return np.unique(np.concatenate(self._triangle_runs(scene, take, run, exclude)))

    def _triangle_runs(self, scene: Scene, take: int, run: int = 1, exclude: np.ndarray | None = None) -> list:
        """The runs of :meth:`_triangle_blocks`, each an array of caster ids, in their order along the
        Morton curve (all the casters left, as one run, where ``take`` is as many)."""
        ids = scene.caster_ids()
        key = ("triangle order", len(ids))
        if key not in self.memo:  # (the centroids' order: three times the centroid is the same box's
            # order, and a sum of three gathers costs half the mean of a (T, 3, 3) gather, 2.9 against 5.4 ms
            # on the city)
            tri = scene.indices[ids]
            p = scene.points
            self.memo[key] = ids[morton_order(p[tri[:, 0]] + p[tri[:, 1]] + p[tri[:, 2]])]
        order = self.memo[key]
        if exclude is not None:
            order = order[~np.isin(order, exclude)]
            ids = np.sort(order)
        t = len(ids)
        if take >= t:
            return [ids]
        count = max(1, min(TRIANGLE_BLOCKS, take // max(1, run)))
        size = max(1, -(-take // count))
        starts = np.linspace(0, t - size, count).astype(np.int64)
        return [order[s:s + size] for s in starts]

    def setup_of(self, method: str) -> float:
        """Seconds ``method``'s call with its per-scene set-up (raycast's BVH) would take here at
        most, from one call with no receivers on every 64th triangle, scaled to all of them (or at
        the rate such a call measured earlier in this process, on as many triangles to a power of
        two); nothing is built on the scene."""
        self.current = method
        self._first_use(method)
        t = len(self.scene.caster_ids())
        take = max(self.config.min_triangles, int(np.ceil(t * SETUP_FRACTION)))
        if take >= t:
            return 0.0
        # every k-th caster: a BVH build's cost hardly depends on which triangles (a Morton order of
        # all of them, as HPC's pilot takes, cost 16 ms on the city, as much as the call itself)
        ids = self.scene.caster_ids()
        sel = ids[:: max(1, t // take)]
        # a rate measured in this process on a sample of the same size (to a power of two) is reused:
        # the call costs 2-6 ms, a fifth of a hard job of 20 ms (not for an injected clock)
        key = (method, self.config.clock, int(np.log2(len(sel))))
        if self.config.timer is None and key in _SETUP_RATES:
            return _SETUP_RATES[key] * t
        part = Scene.from_arrays(self.scene.points, self.scene.indices[sel],
                                 opacity=None if self.scene.opacity is None else self.scene.opacity[sel])
        none = Receivers.from_points(np.zeros((0, 3), np.float32))  # the set-up alone: nothing traced
        dt, _ = self._timed(lambda: self.run(method, part, none), repeat=False)
        # one small call scaled up by the triangles: its per-call cost is scaled too (an over-estimate)
        if self.config.timer is None:
            _SETUP_RATES[key] = dt / len(sel)
        return dt * t / len(sel)

    def whole(self, method: str):
        """``method`` on the whole problem, timed: ``(seconds on the pick's clock, result)``; its
        result is the answer, and what it built is kept if :meth:`keep` keeps ``method``."""
        self.current = method
        self._first_use(method)
        twin = self.twins.setdefault(method, _twin(self.scene))
        dt, res = self._timed(lambda: self.run(method, twin, self.receivers), repeat=False)
        self.results[method] = res
        self.kept[method] = self.last_wall
        return dt, res

    def pick(self, candidates: tuple[str, ...]) -> tuple[str, dict[str, float], str]:
        """``(method, predictions, why)`` over ``candidates`` in order (see the module docstring)."""
        preds: dict[str, float] = {}
        best = float("inf")
        t = len(self.scene.caster_ids())
        whole = [m for m in candidates if m in TRIANGLE_SCALED and self._triangle_take(self.scene) >= t]
        if whole and not self.hard and np.isfinite(self.config.budget):
            # a candidate whose pilot is its whole run (HPC on a scene of so few triangles under an
            # area light, its best case) goes first: its run is the answer, and no other pilot could
            # then save anything (under a hard light HPC was slower than AFSM on cornell: not there)
            p = self.predict(whole[0], best)
            if p is not None and whole[0] in self.results:
                for other in candidates:
                    if other != whole[0]:
                        self.notes[other] = f"not piloted: {whole[0]}'s pilot run was the whole problem"
                return whole[0], {whole[0]: p}, "its pilot run was the whole problem (no other piloted)"
        for i, method in enumerate(candidates):
            self.waiting = len(candidates) - i
            first = preds.get(candidates[0])
            if first is not None and first < self.config.min_seconds:
                self.notes[method] = (f"not piloted: {candidates[0]}'s predicted total, {first:.3g} s, is below "
                                      f"{self.config.min_seconds:.3g} s")
                continue
            # a pilot costs at least about the cheapest call seen so far
            whole = method in TRIANGLE_SCALED and self._triangle_take(self.scene) >= len(self.scene.caster_ids())
            # (a scene of so few triangles is HPC's best case: its pilot is its whole run, kept if it wins)
            if preds and not whole and self.charged + self.floor > self.config.budget * best:
                self.notes[method] = (f"not piloted: {self.charged:.3g} s spent, the budget is "
                                      f"{self.config.budget:.0%} of {best:.3g} s")
                continue
            p = self.predict(method, best)
            if p is not None:
                preds[method] = p
                best = min(best, p)
        if not preds:
            return candidates[0], preds, "no candidate could be piloted"
        # compared in wall seconds (each at its own pilots' wall-to-CPU ratio): what the user waits for.
        # CPU seconds do not see how well a method keeps two threads busy; compared by them, the soup
        # kept SSV (predicted 0.69 s of wall) over HPC (0.49 s), which ran in 0.27 s against SSV's 0.65 s
        wall = {m: self.wall_seconds(m, p) for m, p in preds.items()}
        fastest = min(wall, key=wall.get)
        for method in candidates:  # the earliest within the margin of the fastest
            if method in wall and wall[method] <= wall[fastest] * (1.0 + self.config.margin):
                why = "fastest predicted" if method == fastest else \
                    f"within {self.config.margin:.0%} of the fastest ({fastest}), and earlier in the order"
                return method, preds, why
        return fastest, preds, "fastest predicted"

    def wall_seconds(self, method: str, predicted: float) -> float:
        """``predicted`` (on the pick's clock) in wall seconds, at the ratio the method's pilot runs had."""
        c, w = self.clocked.get(method, 0.0), self.walled.get(method, 0.0)
        if self.config.timer is not None or c <= 0:  # an injected clock is the truth
            return predicted
        return predicted * w / c

    def keep(self, method: str) -> None:
        """Keep what ``method``'s pilot built on the scene; the other pilots' builds are dropped."""
        twin = self.twins.get(method)
        if twin is not None:
            self.scene._device_cache.update(twin._device_cache)
        self.twins.clear()
        from ..ssv import cache as ssv_cache

        for other, built in self.outside.items():
            if other != method:
                ssv_cache.drop(built - self.outside.get(method, set()))
        self.outside.clear()
