"""The trials of a candidate whose work is per receiver (raycast, SSV, AFSM): the first candidate's
set-up alone and main run, a later one's warm-up and main run, and the fit ``F + c N`` (with a stage
fitted as a power of ``N`` apart); a mixin of :class:`~warpshadow.pilot.Pilot`."""

from __future__ import annotations

import time

import numpy as np

from ..receivers import Receivers
from ..scene import Scene

from .cache import _SETUP_RATES
from . import parts
from .parts import _kept_structures, _stage_seconds
from .rules import (MAIN_SHARE, POWER_RANGE, POWER_STAGES, SETUP_ALONE, SETUP_BOUND, SETUP_FRACTION, WARMUP_RECEIVERS,
                    WARMUP_SPAN)


class ReceiverTrials:
    """Per-receiver trials of :class:`~warpshadow.pilot.Pilot` (which holds the state they use)."""

    def _setup_estimate(self, method: str, twin: Scene, warm: np.ndarray) -> float:
        """Seconds the method's warm-up (its per-scene set-up, e.g. SSV's edge table, and one small
        call) would take: the warm-up receivers run on a 64th (``SETUP_FRACTION``) and a 32nd of
        the triangles (stratified blocks of neighbours); the difference scaled to all of them, plus
        the rest. The fit is kept for the process (per method and clock) and reused by later picks:
        the two calls and the triangles' order cost 30-50 ms on the city, a tenth of SSV's whole run
        there (not for an injected clock)."""
        t = len(twin.caster_ids())
        take = max(self.config.min_triangles, int(np.ceil(t * SETUP_FRACTION)))
        if 2 * take >= t:
            return 0.0
        key = (method, self.config.clock, "set-up fit")
        if self.config.timer is None and key in _SETUP_RATES:
            fixed, slope = _SETUP_RATES[key]
            return fixed + slope * t
        times = []
        for k in (take, 2 * take):
            # runs of neighbouring triangles: SSV's edge table over every k-th one (no shared edges,
            # each edge a silhouette) came out 5x the real one on the city's vertices
            sel = self._triangle_blocks(twin, k)
            part = Scene.from_arrays(twin.points, twin.indices[sel],
                                     opacity=None if twin.opacity is None else twin.opacity[sel])
            dt, _ = self._timed(lambda part=part: self.run(method, part, parts._subset(self.receivers, warm)))
            self._charge(self.last_total)
            times.append((len(sel), dt))
        (n0, t0), (n1, t1) = times
        # at most the larger call's mean rate: two calls of a few ms differ by noise as much as by
        # the set-up, and the difference is scaled 32x (on the blobs under a load of 6-8 on two
        # cores it once came to 0.73 s for an edge table of 0.04 s, and SSV went unpiloted)
        slope = min(max(0.0, t1 - t0) / max(1, n1 - n0), t1 / max(1, n1))
        fixed = max(0.0, t0 - slope * n0)
        if self.config.timer is None:
            _SETUP_RATES[key] = (fixed, slope)
        return fixed + slope * t

    def _predict_receivers(self, method: str, twin: Scene, best: float, first: bool) -> float | None:
        if first:
            return self._predict_first(method, twin)
        # a method with a stage fitted as a power of the receivers (SSV's BSP) warms up on runs that
        # span the scene as its main run's do (``WARMUP_SPAN``): see there
        warm = self._blocks(WARMUP_RECEIVERS, method, WARMUP_SPAN if method in POWER_STAGES else None)
        ref = max(self.setup_clocked.values(), default=None)  # the first candidate's set-up, timed alone
        # its set-up is lost where it loses: it must fit in what is left of the budget (and within
        # ``setup_share`` of the best total). Within half the best total alone, SSV's edge table and
        # warm-up, lost, cost the blobs and the tree 60-190 ms, 20-25% of raycast's whole run there
        share = min(self.config.setup_share * best, self.config.budget * best - self.charged)
        if ref is not None and SETUP_BOUND * ref <= share:
            est = 0.0  # bounded by the first's set-up: it cannot be over the share (no estimate run)
        elif ref is not None and np.isfinite(self.config.budget):
            # not bounded within the share: not piloted, and not estimated either (the estimate, two
            # calls on parts of the triangles, cost 30-37 ms on the city, more than the budget there,
            # and came out at 5-8x SSV's real set-up, so it ruled SSV out all the same)
            self.notes[method] = (f"not piloted: its set-up for this scene is bounded only by {SETUP_BOUND:g}x "
                                  f"{next(iter(self.setup_clocked))}'s, {SETUP_BOUND * ref:.3g} s, over "
                                  f"{max(0.0, share):.3g} s (what is left of the budget, at most "
                                  f"{self.config.setup_share:.0%} of the best total {best:.3g} s)")
            return None
        else:
            est = self._setup_estimate(method, twin, warm)
        if est > share:
            self.notes[method] = (f"not piloted: its set-up for this scene would take about {est:.3g} s, "
                                  f"over {max(0.0, share):.3g} s (what is left of the budget, at most "
                                  f"{self.config.setup_share:.0%} of the best total {best:.3g} s)")
            return None
        before, kept = _kept_structures(twin)
        # stage times are wall seconds of the real clock: not mixed into an injected one
        stages = POWER_STAGES.get(method) if self.config.timer is None else None
        t_w, res_w = self._timed(lambda: self.run(method, twin, parts._subset(self.receivers, warm)), repeat=False)
        s0 = _stage_seconds(res_w, stages, t_w, self.last_wall)  # its structure, built over few
        after, now = _kept_structures(twin)
        built = after > before or bool(now - kept)
        if built:  # what it built is used if the method is picked: then part of the answer's time
            self.builds[method] = self.last_wall
        # charged all the same: where the method loses, what it built is lost (not charged, SSV's
        # warm-up, its edge table, left the budget to a main run that lost 25-95 ms more on the blobs
        # and the tree, where raycast won)
        self._charge(self.last_total)
        if t_w > best:
            self.notes[method] = f"its warm-up on {len(warm)} receivers took {t_w:.3g} s, more than the best total"
            return None
        r_w = t_w - (s0 or 0.0)
        if built:  # time the warm-up size again, warm (its structure is looked up, not built)
            t_w, res_w = self._timed(lambda: self.run(method, twin, parts._subset(self.receivers, warm)))
            self._charge(self.last_total)
            r_w = t_w - (_stage_seconds(res_w, stages, t_w, self.last_wall) or 0.0)
        self.floor = min(self.floor, t_w)
        # the main run sized to what is left of the budget, at the warm-up's (high) rate a receiver
        # (an equal share of it for this and each candidate after it: on the soup, SSV's main run
        # once took all that was left and HPC, the fastest, was not piloted)
        spare = self.config.budget * best - self.charged
        left = spare / max(1, self.waiting)
        # it goes on where what is left, less one call as cheap as the cheapest seen for each later
        # candidate, pays for two calls of the warm-up's size (its share alone stopped SSV on the
        # city's vertices, where HPC's receivers'-part test, since removed, then ruled HPC out, and
        # raycast was picked at 1.5-2x SSV's time); its main run then takes its share, at least ``low``
        # receivers
        if spare - (self.waiting - 1) * self.floor < 2.0 * t_w:
            self.notes[method] = f"not piloted past its warm-up: {self.charged:.3g} s of the budget spent"
            return None
        low = 2 * self._run_length(method)  # the warm-up's rate counts its per-call cost too: high
        rate_w = max(t_w / len(warm), 1e-12)
        if rate_w * self.n_pilot <= MAIN_SHARE * best:
            # as many receivers as the first candidate's main run: the bits are part of the answer, so
            # at worst those receivers cost this method's rate instead of the pick's; sized by the
            # budget instead, SSV's main run on the city took 264 receivers (two runs), where its cost a
            # receiver is still 3-4x what it is over all of them, and raycast won at 1.9x SSV's time
            size = self.n_pilot
        else:
            size = int(min(self.n_pilot, max(low, (left - t_w) / rate_w)))
        a = self._blocks(size, method)
        t_a, res_a = self._timed(lambda: self.run(method, twin, parts._subset(self.receivers, a)))
        self.partial[method] = (a, res_a)  # exact bits: part of the answer whichever method wins
        self.kept[method] = self.last_wall
        # charged only for what it cost over the best predicted rate on those receivers: they are not
        # computed again, so the rest is work the answer needed anyway (charged whole, SSV's main run
        # on the soup left 1.9 ms of the budget, HPC, 2.3x faster than SSV there, went unpiloted and
        # auto took 2.8x the fastest method's time)
        self._charge(max(0.0, self.last_total - best * len(a) / max(1, len(self.receivers))))
        s1 = _stage_seconds(res_a, stages, t_a, self.last_wall)
        if s0 is None or s1 is None:  # no stage to fit apart: all of it per call and per receiver
            return self._fit(method, len(warm), t_w, len(a), t_a)
        return self._fit(method, len(warm), r_w, len(a), t_a - s1, power=(s0, s1))

    def _predict_first(self, method: str, twin: Scene) -> float:
        """The first candidate: its per-scene set-up first, alone (``SETUP_ALONE``: a call with no
        receivers builds the BVH, which the answer needs anyway and SSV's pilot shares), then its
        main run, warm, whose bits are part of the answer. That run's time scaled to all receivers
        bounds the whole problem from above (the per-call cost is scaled up too); where that bound
        is under ``min_seconds`` no other candidate is piloted, so the warm-up run that splits the
        per-call from the per-receiver cost is skipped. Not charged to the budget: the price of
        knowing what any other candidate must beat. A method without a set-up call has the set-up
        it reports (``timings["build"]``) taken out of its cold main run, at its share of the run's
        wall time."""
        n = len(self.receivers)
        if method in SETUP_ALONE:
            before = _kept_structures(twin)
            none = Receivers.from_points(np.zeros((0, 3), np.float32))
            dt, _ = self._timed(lambda: self.run(method, twin, none), repeat=False)
            if _kept_structures(twin) != before:
                self.setups[method] = self.last_wall
                self.setup_clocked[method] = dt
        a = self._blocks(self.n_pilot, method)
        before, kept = _kept_structures(twin)
        gathers = []
        for _ in range(3):  # wall seconds of taking receivers apart (select._splice_pays), the least of three:
            g0 = time.perf_counter()  # (tens of us each, scaled 30-90x there: a pause in one must not count)
            sub = parts._subset(self.receivers, a)
            gathers.append(time.perf_counter() - g0)
        self.gather = (len(a), min(gathers))
        t_a, res_a = self._timed(lambda: self.run(method, twin, sub), repeat=False)
        after, now = _kept_structures(twin)
        self.partial[method] = (a, res_a)
        self.kept[method] = self.last_wall
        if method not in SETUP_ALONE and (after > before or now - kept) and self.config.timer is None:
            t_a -= _stage_seconds(res_a, ("build",), t_a, self.last_wall) or 0.0  # a set-up, not per receiver
        self.floor = min(self.floor, t_a)
        n1 = len(a)
        upper = t_a * n / max(1, n1)
        if upper < self.config.min_seconds:
            self.notes[method] = (f"{n1} of {n} receivers in {t_a:.3g} s: at most {upper:.3g} s for all, "
                                  f"under {self.config.min_seconds:.3g} s (no other candidate piloted)")
            return upper
        warm = self._blocks(WARMUP_RECEIVERS, method)
        t_w, _ = self._timed(lambda: self.run(method, twin, parts._subset(self.receivers, warm)))
        self.floor = min(self.floor, t_w)
        return self._fit(method, len(warm), t_w, n1, t_a)

    def _fit(self, method: str, n0: int, t_w: float, n1: int, t_a: float, power: tuple | None = None) -> float:
        """A per-call plus a per-receiver cost through two warm pilot sizes, extrapolated to all; with
        ``power`` (the ``POWER_STAGES``' seconds at both sizes, left out of ``t_w`` and ``t_a``), those
        stages as ``s1 (N / n1)^b``, ``b`` through both sizes within ``POWER_RANGE``."""
        n = len(self.receivers)
        if t_a > t_w and n1 > n0:
            rate = (t_a - t_w) / (n1 - n0)
            fixed = max(0.0, t_w - rate * n0)
        else:  # noise hid the difference: all of it per receiver
            rate, fixed = t_a / max(1, n1), 0.0
        note = (f"{n0} and {n1} of {n} receivers in {t_w:.3g} s and {t_a:.3g} s: {fixed:.3g} s + "
                f"{rate * 1e6:.3g} us a receiver")
        pred = fixed + rate * n
        if power is not None:
            s0, s1 = power
            lo, hi = POWER_RANGE
            b = hi if s0 <= 0 or s1 <= 0 or n1 <= n0 else float(np.clip(np.log(s1 / s0) / np.log(n1 / n0), lo, hi))
            part = s1 * (n / max(1, n1)) ** b
            pred += part
            note += (f", and its {'+'.join(POWER_STAGES[method])} {s0:.3g} s and {s1:.3g} s: "
                     f"{part:.3g} s for all (N^{b:.2f})")
        self.notes[method] = note
        return pred

