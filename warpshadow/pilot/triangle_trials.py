"""The trials of a candidate whose work is per triangle (HPC): a screen and two runs on disjoint
triangle parts cast into one session (over the receivers no earlier pilot run computed), fitted as
its receivers' part plus a power of the triangles, ``R + a T^k``; a mixin of
:class:`~warpshadow.pilot.Pilot`."""

from __future__ import annotations

import numpy as np

from ..scene import Scene
from . import parts
from .parts import _stage_seconds
from .rules import PER_RECEIVER_STAGES, SCREEN_ERROR, TRIANGLE_GROWTH, TRIANGLE_POWER


class TriangleTrials:
    """Per-triangle trials of :class:`~warpshadow.pilot.Pilot` (which holds the state they use)."""

    def _triangle_take(self, twin: Scene, first: bool = False) -> int:
        """Triangles of HPC's pilot run (``first``: its first run, a ``TRIANGLE_GROWTH``-th of that)."""
        share = self.config.pilot_fraction / (TRIANGLE_GROWTH if first else 1)
        return max(self.config.min_triangles, int(np.ceil(len(twin.caster_ids()) * share)))

    def _keep_triangle_part(self, method: str, sel: np.ndarray, res) -> None:
        """A run on all receivers with the casters ``sel``: where ``method`` is picked its bits are
        ORed into the answer (a sample is blocked by all the casters iff by some part of them) and
        its final run takes only the other casters."""
        if res.blocked_bits is not None:
            self.triangle_parts.setdefault(method, []).append((sel, res))
            self.kept_triangles[method] = self.kept_triangles.get(method, 0.0) + self.last_wall

    def triangle_receivers(self, method: str) -> tuple[np.ndarray | None, object]:
        """``(indices, receivers)`` that ``method``'s runs on parts of the casters cast into: those no
        earlier pilot run on whole receivers computed (``partial``: raycast's main run and its penumbra
        bound's rays, exact bits for every caster, part of the answer), fixed at its first such run so
        that every run casts into one session over them (``indices`` ``None``: all receivers). Where
        HPC wins, those runs' bits are spliced in and nothing is cast into their receivers: on the soup,
        raycast's 512-receiver main run and 64 bound rays (20 ms) had been lost to a session over all."""
        key = ("triangle receivers", method)
        if key not in self.memo:
            covered = np.zeros(len(self.receivers), bool)
            for idx, _ in self.partial.values():
                covered[idx] = True
            idx = np.flatnonzero(~covered) if covered.any() and not covered.all() else None
            self.memo[key] = (idx, self.receivers if idx is None else parts._subset(self.receivers, idx))
        return self.memo[key]

    def _triangle_run(self, method: str, twin: Scene, sel: np.ndarray):
        """HPC with the casters ``sel`` on the receivers no earlier pilot computed (every receiver where
        ``sel`` is every caster): ``(seconds, result, receivers' part)``, the receivers' part from the
        per-receiver stages the run reports (``PER_RECEIVER_STAGES``: their share of its wall time,
        wall seconds against wall seconds; wall seconds taken from a CPU time left it at 0 under load,
        and HPC 1.3-4x too high), else timed once in a run with no triangles (an injected clock:
        stage times are wall seconds)."""
        from ..hpc import HpcSession

        tris = np.ascontiguousarray(twin.points[twin.indices[sel]])
        session = self.sessions.setdefault(method, HpcSession()) if method == "hpc" else None
        # (every caster: the run is the whole answer, on every receiver; else those no pilot computed)
        receivers = self.receivers if len(sel) == len(twin.caster_ids()) else self.triangle_receivers(method)[1]
        # (with a session, once: a repeat would cast the same triangles into masks they filled)
        t_s, res = self._timed(lambda: self.run(method, twin, receivers, tris, session=session),
                               repeat=session is None)
        self._charge(self.last_total)
        self.floor = min(self.floor, t_s)
        part = (_stage_seconds(res, PER_RECEIVER_STAGES, t_s, self.last_wall)
                if self.config.timer is None else None)
        # its times as over every receiver, as every other candidate's prediction is (HPC's cost grows
        # with the receivers its shadows cover; the ones left out are runs spread over the scene): where
        # an earlier pilot computed 576 of 2,048 receivers, a prediction over the rest alone would have
        # put HPC 1.4x low against the others
        scale = len(self.receivers) / max(1, len(receivers))
        self.memo[("receivers scale", method)] = scale
        if part is not None or len(sel) == len(twin.caster_ids()):  # (the whole problem: no split needed)
            return scale * t_s, res, scale * (t_s if part is None else part)
        if ("receivers' part", method) not in self.memo:
            t_r, _ = self._timed(lambda: self.run(method, twin, receivers, np.zeros((0, 3, 3), np.float32)))
            self._charge(self.last_total)
            self.memo[("receivers' part", method)] = min(t_r, t_s)
        return scale * t_s, res, scale * self.memo[("receivers' part", method)]

    def _screen_quarter(self, method: str, twin: Scene, quarter: int, run: int, best: float):
        """The screen's quarter of HPC's first run, cast into its session: ``(seconds, receivers' part,
        its triangles, None)``, or ``(.., .., .., linear prediction)`` where it stopped early. Where the
        quarter has several runs of triangles, the first half of each is cast first, and the rest only
        where the screen could still pass: the quarter's per-triangle part is at least its first run's
        (its other runs cost no less than nothing, cast on into the same session) and its receivers'
        part is the first call's, so where ``R + c_1 (T / n_q)^k_min``, with ``n_q`` the quarter's
        triangles, is already over ``SCREEN_ERROR`` times the best total, the whole quarter's lowest
        prediction is too: the same verdict, without the rest of it (on the city its 34 triangles cost
        19-22 ms of a 150-160 ms pick, and its lowest prediction came out 12-13x the best)."""
        t = len(twin.caster_ids())
        lo = TRIANGLE_POWER[0]
        runs = self._triangle_runs(twin, quarter, run)
        sel = np.unique(np.concatenate(runs))
        # the first half of each run (not a run alone: on the city the quarter's first run cost 2-4 ms of
        # casting, its second 13-16 ms)
        head = np.unique(np.concatenate([r[:-(-len(r) // 2)] for r in runs])) if len(runs) > 1 else sel
        t_h, res, t_r = self._triangle_run(method, twin, head)
        self._keep_triangle_part(method, head, res)
        if len(head) == len(sel):
            return t_h, t_r, sel, None
        c_h = max(0.0, t_h - t_r)
        floor = t_r + c_h * (t / len(sel)) ** lo
        if floor > SCREEN_ERROR * best:
            self.notes[method] = (f"{len(head)} of {t} triangles in {t_h:.3g} s: the screen's {len(sel)} at least "
                                  f"{floor:.3g} s, over {SCREEN_ERROR:g}x the best total (screened on half of a quarter "
                                  f"of its first run)")
            return t_h, t_r, head, t_r + c_h * t / len(head)
        tail = np.setdiff1d(sel, head)
        t_tail, res, r_tail = self._triangle_run(method, twin, tail)
        self._keep_triangle_part(method, tail, res)
        return t_r + c_h + max(0.0, t_tail - r_tail), t_r, sel, None

    def _predict_triangles(self, method: str, twin: Scene, best: float) -> float | None:
        """HPC's total as ``R + a T^k``: its receivers' part ``R`` and its per-triangle part timed at
        two triangle counts (``TRIANGLE_GROWTH`` apart), ``k`` through both within ``TRIANGLE_POWER``;
        the second run is made where the budget pays for it or where it decides the pick."""
        t = len(twin.caster_ids())
        from ..hpc import HpcConfig

        run = HpcConfig().cluster_size  # runs no shorter than a cluster: a cluster is what HPC culls
        # (no separate test of its receivers' part before the screen: two calls with no triangles, on 16
        # and on the main pilot's receivers, cost 5.5-8 ms on the city and the soup, as much as that part
        # itself in the screen's first run (its tree over all 46,521 receivers built in 5.9 ms), and gave
        # a per-receiver slope of timing noise (0 to 0.4 us between 3.0-4.3 ms calls): it never ruled HPC
        # out on a row of bench/auto.py. The screen's first run times that part from its stage times, and
        # it is charged; the pick's floor rule, one call as cheap as the cheapest seen, still applies)
        lo, hi = TRIANGLE_POWER
        take = self._triangle_take(twin, first=True)
        quarter = take // TRIANGLE_GROWTH
        screened = ""
        if np.isfinite(best) and take > self.config.min_triangles and quarter >= run and take < t:
            # the screen on a quarter of the first run first (cast into the same session: where HPC goes
            # on, the rest of the first run casts on from it, so nothing is paid twice): on the city its
            # first run cost 25-65 ms for a lowest prediction of 1.5-4 s, 3-8x the best total
            t_q, t_r, sel, stop = self._screen_quarter(method, twin, quarter, run, best)
            if stop is not None:
                return stop
            c_q = max(0.0, t_q - t_r)
            lowest_q = t_r + c_q * (t / len(sel)) ** lo
            if lowest_q > SCREEN_ERROR * best:
                self.notes[method] = (f"{len(sel)} of {t} triangles in {t_q:.3g} s: at least {lowest_q:.3g} s, "
                                      f"over {SCREEN_ERROR:g}x the best total (screened on a quarter of its first run)")
                return t_r + c_q * t / len(sel)
            rest = self._triangle_blocks(twin, take - len(sel), run, exclude=sel)
            t_rest, res, r_rest = self._triangle_run(method, twin, rest)
            self._keep_triangle_part(method, rest, res)
            sel = np.union1d(sel, rest)
            t_s = t_r + c_q + max(0.0, t_rest - r_rest)  # its receivers' part once, both parts' triangles
            screened = f" (screened on {quarter} first)"
        else:
            sel = self._triangle_blocks(twin, take, run)
            t_s, res, t_r = self._triangle_run(method, twin, sel)
            if len(sel) == t:  # the pilot was the whole problem: its result is the answer if it is picked
                self.results[method] = res
                self.kept[method] = self.last_wall
                self.notes[method] = f"all {t} triangles in {t_s:.3g} s (the whole problem)"
                return t_s
            self._keep_triangle_part(method, sel, res)
        # all the triangles cost at least what some of them do (the time measured on the receivers it
        # cast into, not scaled to all of them: a fact, not an estimate)
        if t_s / self.memo.get(("receivers scale", method), 1.0) > best:
            self.notes[method] = f"{len(sel)} of {t} triangles took {t_s:.3g} s, more than the best total"
            return None
        n1, c1 = len(sel), max(0.0, t_s - t_r)
        linear = t_r + c1 * t / n1  # the highest the fit can give, and (k = lo) the lowest
        lowest = t_r + c1 * (t / n1) ** lo
        take2 = min(t, TRIANGLE_GROWTH * n1)
        # the second run costs at most the first's per-triangle part scaled linearly
        cost2 = t_r + c1 * take2 / n1
        left = self.config.budget * best - self.charged
        # it wins only where predicted faster than the best by the margin (an earlier one keeps a near tie)
        decides = lowest * (1.0 + self.config.margin) < best <= linear * (1.0 + self.config.margin)
        hopeless = lowest > SCREEN_ERROR * best
        if c1 <= 0 or hopeless or not (cost2 <= left or decides):
            # (hopeless: it cannot win at any k in range even at SCREEN_ERROR times its first run's
            # error, so no second run: on the city and the tree that run, on a 64th, had cost
            # 0.14-0.23 s, a third of the best total there)
            self.notes[method] = (f"{n1} of {t} triangles in {t_s:.3g} s, of it the receivers' part {t_r:.3g} s: "
                                  f"{t_r:.3g} s + {c1 / n1 * 1e6:.3g} us a triangle{screened} (linear: no second run"
                                  + (f"; at least {lowest:.3g} s, over {SCREEN_ERROR:g}x the best total)"
                                     if hopeless else ")"))
            return linear
        sel2 = self._triangle_blocks(twin, take2, run, exclude=sel)  # other casters: its bits are kept too
        t_s2, res2, t_r2 = self._triangle_run(method, twin, sel2)
        self._keep_triangle_part(method, sel2, res2)
        if len(sel) + len(sel2) == t:  # both runs together took every caster: the answer is their bits
            self.notes[method] = (f"{n1} of {t} triangles in {t_s:.3g} s, then the other {len(sel2)} in "
                                  f"{t_s2:.3g} s (every triangle)")
            return t_s + t_s2
        n2, c2 = len(sel2), max(0.0, t_s2 - t_r2)
        if method in self.sessions:  # the second run cast on from the first: its time is the cost of
            # triangles n1 + 1 .. n1 + n2 among them, so the fit is of the cumulative cost C(T) = a T^k
            n2, c2 = n1 + n2, c1 + c2
        k = hi if c2 <= 0 or c1 <= 0 else float(np.clip(np.log(c2 / c1) / np.log(n2 / n1), lo, hi))
        pred = t_r + c2 * (t / n2) ** k
        self.notes[method] = (f"{n1} and {len(sel2)} of {t} triangles in {t_s:.3g} s and {t_s2:.3g} s, of them the "
                              f"receivers' part {t_r:.3g} s and {t_r2:.3g} s: {t_r:.3g} s + "
                              f"{c2:.3g} s (T / {n2})^{k:.2f}")
        return pred

