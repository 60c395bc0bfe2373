"""Pilot runs behind ``method="auto"``: each candidate method timed on a small part of the problem
and extrapolated by the way its cost scales, instead of a fitted cost model.

Why pilots. The methods' costs depend on things no cheap statistic captures (how coherent the
receivers are, how many silhouettes a receiver sees, how deep HPC's traversal goes) and they move
every time a method gets faster; a constant fitted to one benchmark goes stale at each landing and
was 10-60x off on scenes it was not fitted to. A pilot measures the method as it is, on this scene,
this light, this machine; nothing here knows a method's speed.

What is run. Receivers are put in Morton order (a hard light's coherent receivers keep theirs)
and taken in runs of consecutive receivers (``RUN``) spread evenly along it: stratified over the
scene, as dense as the whole set within a run. The first candidate (raycast, the reference) first
builds its per-scene set-up alone (``SETUP_ALONE``: a call with no receivers builds the BVH, which
the answer needs anyway and SSV's pilot shares), then runs warm on ``n`` receivers (a 64th, at
least ``min_pilot``). That time scaled to all receivers bounds the whole problem from above; where
that bound is under ``min_seconds`` nothing else is run (the cheap case: its bits are part of the
answer, then the rest). Otherwise, and for every later candidate whose work is per receiver (SSV,
AFSM), a run on 16 receivers (for a later one first cold, which builds what it caches, then again
warm) and one on ``n`` give a cost per call ``F`` and per receiver ``c``: ``F + c N``. A stage
whose cost is far from linear in the receivers is fitted apart (``POWER_STAGES``: SSV's BSP, as
``s_n (N / n)^b``, ``b`` through both sizes within ``POWER_RANGE``); its share of each run is read
from the stage times the method reports. A later candidate's main run takes as many receivers as
the first's where its warm-up's rate allows (``MAIN_SHARE``): its bits are part of the answer.
HPC's work is per triangle (each is cast into all receivers): its receivers' part is first timed
with no triangles on 16 and ``n`` receivers, and HPC is not piloted where that alone, scaled to all
receivers, is over the budget left; it then runs on all receivers with a 256th of the triangles
(a screen; where that is more than ``min_triangles``, a quarter of it first, screened the same
way, the rest cast on into the same session only past that screen: on the city a first run cost
20-65 ms for a lowest prediction 3-8x the best total), in blocks of Morton-ordered triangles no
shorter than its clusters (neighbours together, as its clusters want them); of its time
the part its per-triangle stages report (``PER_TRIANGLE_STAGES``) is the triangles' part, the rest
the receivers' part ``R`` (where a version reports no such stages, ``R`` is timed in a run with no
triangles). A triangle costs less among all of them than among a few (their shadows overlap and fill
HPC's masks early), so a second run on ``TRIANGLE_GROWTH`` (4) times as many triangles fits the
triangles' part as ``a T^k``, ``k`` within ``TRIANGLE_POWER``, and the prediction is ``R + a T^k``.
The second run takes none of the first's triangles, and it is made where the budget pays for it,
or where it decides the pick (the best total lies between HPC's lowest prediction, ``k`` at its
floor, and its linear one), never where that lowest prediction is over ``SCREEN_ERROR`` (2) times
the best total; else the first run is extrapolated linearly (the fit's highest). Both runs give
exact bits for their casters on every receiver: where HPC is picked they are ORed into the answer
(a sample is blocked by all the casters iff by some part of them) and its final run takes only the
other casters (``select._rest_of_casters``). All three cast into one ``HpcSession`` (one receiver
tree and bit storage; the later triangles meet the masks the earlier ones filled, as in one run):
the second run's time is then that of the next triangles among the first's, and the fit is of the
cumulative cost ``C(T) = a T^k`` through ``n1`` and ``n1 + n2`` triangles. Where the scene has no more triangles than the first run
takes, HPC's pilot is its whole run: under an area light it then goes first, and its run is the
answer. For a hard light on a scene with no BVH yet and ``quick_casters`` casters or more, AFSM
(which builds nothing per scene) runs on every receiver and is the answer with no pilot at all (a
structural rule); with fewer, raycast's set-up is estimated by one call on every 64th caster with no
receivers, and AFSM runs where that exceeds ``quick_seconds`` (``select._hard_quick``). Predictions are of
what is left to do: a set-up a pilot built is kept on the scene for the method if it is picked, so
it is not counted in.

Budget. Candidates are piloted in order; where the first one's predicted total is below
``min_seconds`` no other is. A later candidate whose first, smallest run already takes longer than
the best predicted total is dropped; its per-scene set-up (SSV's edge table), lost where it
loses, must fit in what is left of the budget (and within ``setup_share`` of the best total):
bounded by ``SETUP_BOUND`` times the first candidate's set-up, timed alone; where that bound is
over it, the candidate is not piloted (under an infinite budget, or with no first set-up timed, it
is estimated instead, on every 64th and 32nd triangle: that estimate cost 30-37 ms on the city,
more than the budget, and came out 5-8x high). It is piloted only while what the pilots have spent
(the warm-ups that built structures included: the method keeps them if picked, but they are lost
where it loses; less the first candidate's runs, part of the answer and the price of knowing what
any other must beat; of a later candidate's main run only what it cost over the best predicted
total's rate for its receivers, whose bits are part of the answer), plus one call as cheap as the
cheapest seen, stays within ``budget`` times the best
predicted total, and its main run takes no more receivers than its share of what is left pays
for (the budget left is split evenly among it and the candidates after it). Every pilot run on
whole receivers with all the casters gave exact bits, so every one of them (not only the pick's)
is part of the answer: those receivers are not computed again. The structures a pilot builds live
on a copy of the scene's cache (a later pilot's copy takes what an earlier one built and it uses
too: ``SHARED``, raycast's BVH for SSV) and are kept only for the method that is picked, so
nothing stays that the chosen method does not use. Set-up costs measured by an estimate are kept
for the process (``_SETUP_RATES``; :func:`clear_cache` forgets them) and reused by later picks.

Clock. Pilots are compared by the process's CPU time (``AutoConfig.clock``): on a shared machine
other processes' load moves wall times by several times between runs, not the work a method does.
Predictions are reported in wall seconds, at the wall-to-CPU ratio each method's pilot runs had.

Robust pick. Predictions are compared in wall seconds, each at its own method's pilots'
wall-to-CPU ratio (CPU seconds do not see how well a method keeps the threads busy: on the soup
they kept SSV over HPC, 2.2x faster in wall time). The smallest wins unless an earlier candidate
is within ``margin`` of it
(timings are noisy: a near tie goes to the earlier candidate, a stable rule). The pick is cached
by content (scene, light, receivers, samples, seed, threads, config), so a repeat is
deterministic and costs no pilot; ``ShadowPipeline`` keeps one per topology and light class
instead (moving vertices change the content every frame).

Known limits (``bench/auto.py``, a contended two-core machine). HPC's ``k`` through two pilot runs
is noisy (0.48-0.99 where all the triangles gave 0.75-0.86), hence clipped to a measured range: its
prediction over its run was 1.34 on the soup, where the second run decided the pick; where the
budget pays for no second run and it does not decide the pick, it is the linear one, 2.0-2.7x high
on the tree, the city's vertices and the blobs (where HPC's run took 2-4.3x the fastest); SSV's BSP
exponent is fitted through 16 and 512-736 receivers (0.50-0.76) and falls past them (0.44 from
1,024 to all on the city's pixels and vertices, measured warm), so SSV's prediction came out
1.3-2.4x above its whole run on the city's rows and raycast kept the city's vertices at 1.9x SSV's
time; raycast decides between gathered lists and BVH walks by timing inside each call, so its pilot
can take the other way from its whole run (2.4x on the city once). A trial of SSV that loses costs
its edge table and warm-up (40-90 ms on the city, the blobs and the tree, 15-25% of the best total
there), so SSV is now tried only where ``SETUP_BOUND`` times raycast's BVH build fits in the budget
left: on none of the dense soft rows of ``bench/auto.py`` today (the bound is over it, or on the soup
HPC's pilot runs used it up), the city's vertices included, where SSV and raycast are a near tie
(SSV at 0.8-1.03x raycast's time in this round's runs), and the penumbra probe
(its caster boxes' BVH and 256 receivers: 20-30 ms on the city and its vertices, 9-13 ms on the
bunny) runs for a test that then decides too few receivers to run. Where HPC wins (the soup),
raycast's pilots and set-up (25-35 ms there, 15-20% of HPC's run) are lost whole: its final run goes
on from its session over every receiver. Piloting HPC right after raycast (its runs are part of the answer
if it wins) took the soup from 1.48-1.57 to 1.11-1.29x the fastest, but its first run, lost, took
the bunny from 1.15-1.43 to 1.35-1.51x and starved SSV's pilot on the city's vertices (1.30-1.53 to
1.72-1.77x, raycast picked), so the order stayed raycast, SSV, HPC. Both reasons went (the bunny's
raycast bound is now under ``min_seconds``, and SSV's set-up bound keeps it from the city's
vertices either way), so HPC now goes second: its screen costs 10-40 ms and its runs' bits are the
answer where it wins, and SSV's trial, which builds its edge table, comes last, judged against the
better of both. Casting HPC's first run in two
calls (a quarter first, screened, the rest only where HPC kept a chance) never stopped at the
quarter on the bench's rows in the final locked run, and on the tree the cumulative first run came
out cheaper and its lowest prediction then called for a second run (0.16 s, lost): dropped. One first run of HPC on the soup
took 3.7x its usual time (in a bench's first round), its screen dropped it, and that round picked
raycast at 3.9x HPC's time.
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import hashlib
import time
from collections.abc import Callable

import numpy as np

from .lights import Light
from .receivers import Receivers
from .scene import Scene

__all__ = ["AutoConfig", "Pilot", "clear_cache", "morton_order"]

#: Methods whose work is per triangle, timed on triangle subsets. (Timed on receiver subsets where
#: a scene has few triangles, HPC's rate came out 4x low on a box over a ground: its tree over
#: spread runs of receivers culls more than over all of them.)
TRIANGLE_SCALED = ("hpc",)
#: Receivers of the warm-up run (structures built, not timed into the rate).
WARMUP_RECEIVERS = 16
#: Receivers a run of Morton-ordered receivers holds in a pilot, by method, and most runs. Short
#: runs spread widely sample raycast's per-receiver cost (which varies across the scene) best;
#: SSV builds a BSP over its receivers whose cells near a run's edge are as large as the gap to the
#: next run, so its runs are longer (their edge a smaller share). 128 for SSV, now that its BSP is
#: fitted apart (``POWER_STAGES``): its predicted over true CPU time was 0.83-1.03 on the tree, the
#: city and the bunny, where runs of 256 (4 runs in 1,024 receivers) gave 0.48-1.00, and 2.08 on
#: the city in another run.
RUN = {"ssv": 128}
DEFAULT_RUN = 8
#: Runs for hard lights, whatever the method: raycast gathers casters once for each 32 consecutive
#: receivers (``raycast.HARD_GROUP``), which in shorter runs would span several far-apart runs.
HARD_RUN = 64
MAX_BLOCKS = 32
#: Runs of Morton-ordered triangles in HPC's pilot and in set-up estimates.
TRIANGLE_BLOCKS = 16
#: Triangles of HPC's second pilot run over its first's (a 64th, at least ``min_triangles``), and
#: the range of the power of the triangles its per-triangle part is fitted as (``R + a T^k``).
#: Overlapping shadows fill HPC's masks early in a whole run (later triangles meet fully shadowed
#: nodes), so a triangle costs less among all of them than among a few: from a 64th to all, k was
#: 0.86 on the soup, 0.81 on the bunny, 0.75 on the city (a 16th to all: 0.81-0.88), where a
#: linear extrapolation from a 64th was 1.5-4.4x high. Fitted through a 64th and a 32nd, k came out
#: 0.18-1.47 from timing noise alone (the same triangles twice) and, clipped to [0.3, 1], put HPC at
#: 0.18x its time on the city, where auto then picked it at 4.1x the fastest; through a 64th and a
#: 16th, 0.48-0.99 (0.98-0.99 on the soup, whose cost a triangle falls only past a 16th). Hence
#: 4x and k within [0.75, 0.9]: where k is really 1 (shadows that never overlap) the prediction
#: from a 16th is at most 16^0.1 = 1.3x low, where it is 0.6 at most 16^0.15 = 1.5x high.
TRIANGLE_GROWTH = 4
#: HPC's first run takes a ``TRIANGLE_GROWTH``-th of its pilot's triangles (a 256th, at least
#: ``min_triangles``), and no second run is made where even its lowest prediction from that run
#: (``k`` at its floor) is over this many times the best total: one first run on the soup once took
#: 2.4x its usual time, and with no such margin HPC, 2.2x faster than the rest there, was dropped.
SCREEN_ERROR = 2.0
TRIANGLE_POWER = (0.75, 0.9)
#: HPC's stages whose time is per triangle (where a run reports them; else the receivers' part is
#: timed in a run with no triangles).
PER_TRIANGLE_STAGES = ("setup", "cast")
#: Share of the triangles a later candidate's set-up is first estimated on.
SETUP_FRACTION = 1.0 / 64.0
#: A later candidate's per-scene set-up is taken to cost at most this many times the first
#: candidate's, timed alone; where that bound is within what is left of the budget, its set-up
#: is not estimated (the estimate, two calls on a 64th and a 32nd of the triangles, cost 21 ms on
#: the city, 8% of the best total there). SSV's edge table took 0.69-0.98x raycast's BVH build on
#: every row of ``bench/auto.py`` (about 0.36x, estimated, on the million triangles).
SETUP_BOUND = 4.0
#: Structures on the scene's cache that a method uses and another's pilot may have built first:
#: SSV traces its reference rays through raycast's caster table and BVH. A later pilot's twin
#: takes them from an earlier one's (built once; kept only if the pick is one that uses them).
SHARED = {"ssv": (("raycast casters", "cpu", True),)}
#: Methods whose call with no receivers does their per-scene set-up alone (raycast: its caster
#: table and BVH). The first candidate's set-up is timed apart by such a call, on the pick's clock,
#: and its main run, warm, then times tracing alone (subtracting the wall time of the set-up the
#: method reports from a CPU time gave 0 s on the city under load, and nothing else was piloted).
SETUP_ALONE = ("raycast",)
#: Stages fitted as a power of the receiver count, by method: SSV's BSP over its receivers
#: (``"structure"``) costs far less per receiver over many receivers than over a pilot's few. From
#: 1,024 receivers to all of them its CPU time grew as N^0.43 on the city's pixels and N^0.8-0.95
#: on the bunny, the blobs and the soup; a per-receiver rate from the pilot put SSV 2-4x too high.
POWER_STAGES = {"ssv": ("structure",)}
#: Receivers in each run of such a method's warm-up (16 receivers: 4 runs spread over the scene).
#: SSV's BSP has a part that grows with the receivers' spread, not their count (the potential
#: silhouettes in the light's pyramid over their box): over one run of 16 it was 0.2 ms, over
#: 512 spread receivers 23 ms, over all 17,793 of the city's vertices 115 ms (N^0.45 from 512 on),
#: so a fit through one run of 16 and 512 came out 0.65 and SSV's prediction too high.
WARMUP_SPAN = 4
#: Range of that power, fitted through the two pilot sizes (over a few receivers the BSP is mostly
#: a fixed cost: the fit through 16 and 1,024 receivers alone came out 0.2-0.55).
POWER_RANGE = (0.5, 1.0)
#: A later candidate's main run takes as many receivers as the first's (``min_pilot`` or a 64th)
#: where that many at its warm-up's rate a receiver (per-call cost included: an over-estimate, 5-13x
#: SSV's real rate on the city) would cost at most this share of the best predicted total. Its bits
#: are part of the answer (kept whichever method wins), but its time is still charged to the
#: budget for the candidates after it, as a pilot's is.
MAIN_SHARE = 0.25
#: Decided choices kept, most recent last.
CACHE_SIZE = 64

_CHOICES: collections.OrderedDict = collections.OrderedDict()
_WARMED: set = set()  # (method, kind of light) already run once in this process
_SETUP_RATES: dict = {}  # set-up costs measured in this process (see setup_of, _setup_estimate)


@dataclasses.dataclass(frozen=True)
class AutoConfig:
    """How ``method="auto"`` pilots and picks.

    Attributes:
        soft_candidates: exact methods tried for area lights, in tie-break order (HPC before SSV:
            its screen is cheap and its bits are the answer where it wins; SSV's trial builds an
            edge table that is lost where it loses, so it goes last, against the best of both).
        hard_candidates: exact methods tried for point, spot and directional lights.
        pilot_fraction: share of the receivers (or, for HPC, of the triangles) a pilot run takes.
        min_pilot: receivers at least in a pilot run; below ``4 * min_pilot`` receivers there is
            nothing worth piloting and raycast runs. 512: raycast's main pilot run is part of the
            answer but costs its own rate, 2-5x SSV's or HPC's where they win (1,024 of them took
            70-140 ms on the city's vertices and the soup); over 256 instead of 1,024 receivers
            its predicted over true CPU time rose by 0-25% on the dense rows.
        min_triangles: triangles at least in HPC's pilot.
        budget: pilots stop once they have cost this share of the best predicted time.
        min_seconds: later candidates are piloted only where the best predicted total is longer:
            a call of any method costs milliseconds of set-up (5-40 ms measured here), so below
            this no second pilot pays for itself within ``budget``.
        quick_seconds: for a hard light on a scene with no BVH yet, where raycast's BVH alone
            would take longer than this (estimated on a few triangles), AFSM, which builds nothing
            per scene, runs on every receiver straight away and is the answer (no other pilot:
            on every hard row of ``bench/auto.py`` a cold raycast was 2.5-10x slower than AFSM,
            almost all of it the BVH build; a BVH already on the scene, as in ``ShadowPipeline``,
            makes raycast a pure trace and it is piloted as usual).
        quick_casters: for a hard light on a scene with no BVH yet and at least this many casters,
            AFSM runs straight away without even that estimate (a structural rule, no pilot at all:
            the estimate is one raycast call on a 64th of the casters, 2-14 ms, up to a fifth of a
            hard row's whole time; on every hard row of ``bench/auto.py`` with 3,000 casters or more
            a cold raycast took 1.3-1.8x AFSM's time, and the estimate, 0.07-0.3 s there, was
            always far over ``quick_seconds``).
        setup_share: a later candidate whose per-scene set-up (bounded by the first's, or estimated
            on a few triangles) would take more than this share of the best predicted total, or
            more than what is left of ``budget``, is not piloted (if it lost, its set-up would be
            lost: the budget is the overhead allowed).
        margin: a candidate earlier in the list wins unless a later one is predicted faster by
            more than this share.
        penumbra: try the no-penumbra test (:mod:`warpshadow.penumbra`) for planar area lights.
        penumbra_min: share of the pilot receivers it must decide for it to run on all.
        repeats: timed runs of each pilot size, the fastest kept (a busy machine only adds time).
        clock: ``"cpu"`` (default): pilots are compared by this process's CPU time, which other
            processes' load does not move (on a shared machine it moved wall times 2-7x from one
            run to the next here, CPU time by about 10%); it does not see how evenly a method
            keeps its threads busy (1.1-1.9x on two cores). ``"wall"``: wall-clock seconds.
        cache: reuse a pick made for the same content in this process.
        timer: a clock to time pilots with instead (tests inject their own); predictions are then
            in its units.
    """

    soft_candidates: tuple[str, ...] = ("raycast", "hpc", "ssv")
    hard_candidates: tuple[str, ...] = ("raycast", "afsm", "hpc")
    pilot_fraction: float = 1.0 / 64.0
    min_pilot: int = 512
    min_triangles: int = 64
    budget: float = 0.1
    min_seconds: float = 0.25
    quick_seconds: float = 0.01
    quick_casters: int = 1024
    setup_share: float = 0.5
    margin: float = 0.15
    penumbra: bool = True
    penumbra_min: float = 0.5
    repeats: int = 1
    clock: str = "cpu"
    cache: bool = True
    timer: Callable[[], float] | None = dataclasses.field(default=None, compare=False)

    def __post_init__(self):
        if not 0.0 < self.pilot_fraction <= 0.5:
            raise ValueError(f"pilot_fraction must be in (0, 0.5], got {self.pilot_fraction!r}")
        for name in ("min_pilot", "min_triangles", "repeats", "quick_casters"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        for name in ("margin", "penumbra_min"):
            if not 0.0 <= float(getattr(self, name)) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)!r}")
        for name in ("budget", "setup_share", "min_seconds", "quick_seconds"):  # inf: pilot every candidate
            if not float(getattr(self, name)) >= 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if self.clock not in ("cpu", "wall"):
            raise ValueError(f"clock must be 'cpu' or 'wall', got {self.clock!r}")
        if not self.soft_candidates or not self.hard_candidates:
            raise ValueError("auto needs at least one candidate method for each kind of light")

    def key(self) -> tuple:
        """The fields that change a pick (not the clock or the cache switch)."""
        return tuple((f.name, getattr(self, f.name)) for f in dataclasses.fields(self)
                     if f.name not in ("timer", "cache"))


def clear_cache() -> None:
    """Forget every cached pick and every set-up cost measured in this process (a one-shot call
    then pays all of its pilot, as ``bench/auto.py`` times it)."""
    _CHOICES.clear()
    _SETUP_RATES.clear()


def column_box(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)``, float64 ``(3,)``: the box of ``points`` ``(N, 3)`` (``N > 0``), column by column.
    The same values as ``points.min(axis=0)`` (a float32 minimum converted is the converted values'
    minimum), 25x faster here: NumPy reduces axis 0 of an ``(N, 3)`` array row by row (1.8 ms for 65k
    points against 0.07 ms for three column reductions, a sixth of a 12 ms hard call)."""
    lo = np.array([points[:, k].min() for k in range(points.shape[1])], np.float64)
    hi = np.array([points[:, k].max() for k in range(points.shape[1])], np.float64)
    return lo, hi


def morton_order(points: np.ndarray) -> np.ndarray:
    """``(N,)`` indices sorting ``points`` ``(N, 3)`` along a Morton (Z-order) curve of their box."""
    if not len(points):
        return np.zeros(0, np.int64)
    q = np.asarray(points, np.float64)
    lo, hi = column_box(q)
    u = np.clip((q - lo) / np.maximum(hi - lo, 1e-30) * 1023.0, 0, 1023).astype(np.uint32)
    code = np.zeros(len(q), np.uint32)  # (30 bits: the same codes as in uint64, 20% faster)
    for axis in range(3):  # spread 10 bits to every third bit (the usual magic numbers)
        x = np.ascontiguousarray(u[:, axis])
        for shift, mask in ((16, 0x030000FF), (8, 0x0300F00F), (4, 0x030C30C3), (2, 0x09249249)):
            x = (x | (x << np.uint32(shift))) & np.uint32(mask)
        code |= x << np.uint32(axis)
    return np.argsort(code, kind="stable")


def content_key(scene: Scene, receivers: Receivers, light: Light, samples: int, seed: int, threads, config) -> str:
    """A digest of everything a pick depends on."""
    h = hashlib.blake2b(digest_size=16)
    for arr in (scene.points, scene.indices, scene.opacity, receivers.positions):
        if arr is not None:
            a = np.ascontiguousarray(arr)
            h.update(repr((a.dtype.str, a.shape)).encode())
            h.update(a.tobytes())
    h.update(repr((light, int(samples), int(seed), threads, config.key())).encode())
    return h.hexdigest()


def cached(key: str) -> dict | None:
    if key in _CHOICES:
        _CHOICES.move_to_end(key)
        return dict(_CHOICES[key])
    return None


def remember(key: str, decision: dict) -> None:
    _CHOICES[key] = dict(decision)
    while len(_CHOICES) > CACHE_SIZE:
        _CHOICES.popitem(last=False)


def _twin(scene: Scene) -> Scene:
    """The scene with a copy of its structure cache: what a pilot builds stays there."""
    twin = copy.copy(scene)
    twin._device_cache = dict(scene._device_cache)
    return twin


def _kept_structures(twin: Scene) -> tuple[int, set]:
    """What is built and kept now: the twin's structure cache, and SSV's content-keyed cache
    (:mod:`warpshadow.ssv.cache`), which lives beside the scene rather than in it."""
    from .ssv import cache as ssv_cache

    return len(twin._device_cache), ssv_cache.keys()


def _stage_seconds(res, stages, dt: float, wall: float) -> float | None:
    """The part of a run's ``dt`` (on the pick's clock) that its ``stages`` took: their share of
    the run's wall time (``timings`` are wall seconds), or ``None`` where a stage is not reported."""
    if not stages:
        return None
    vals = [res.timings.get(k) for k in stages]
    if any(v is None for v in vals):
        return None
    return dt * min(1.0, float(sum(vals)) / wall) if wall > 0 else 0.0


def _subset(receivers: Receivers, idx: np.ndarray) -> Receivers:
    return Receivers.from_points(receivers.positions[idx], receivers.normals[idx])


class Pilot:
    """Times candidate methods on parts of one problem (see the module docstring).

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
            from .bvh import incoherent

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
        few = _subset(self.receivers, self.order[:: max(1, len(self.order) // 8)][:8])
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
            return ids
        count = max(1, min(TRIANGLE_BLOCKS, take // max(1, run)))
        size = max(1, -(-take // count))
        starts = np.linspace(0, t - size, count).astype(np.int64)
        return np.unique(np.concatenate([order[s:s + size] for s in starts]))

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
            dt, _ = self._timed(lambda part=part: self.run(method, part, _subset(self.receivers, warm)))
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
        t_w, res_w = self._timed(lambda: self.run(method, twin, _subset(self.receivers, warm)), repeat=False)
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
            t_w, res_w = self._timed(lambda: self.run(method, twin, _subset(self.receivers, warm)))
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
        # city's vertices, where HPC's receivers' part then ruled HPC out, and raycast was picked at
        # 1.5-2x SSV's time); its main run then takes its share, at least ``low`` receivers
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
        t_a, res_a = self._timed(lambda: self.run(method, twin, _subset(self.receivers, a)))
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
            sub = _subset(self.receivers, a)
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
        t_w, _ = self._timed(lambda: self.run(method, twin, _subset(self.receivers, warm)))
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

    def _triangle_run(self, method: str, twin: Scene, sel: np.ndarray):
        """HPC on all receivers with the casters ``sel``: ``(seconds, result, receivers' part)``, the
        receivers' part from the per-triangle stages the run reports (their share of its wall time:
        their wall seconds taken from a CPU time left it at 0 under load, and HPC 1.3-4x too high),
        else timed once in a run with no triangles (an injected clock: stage times are wall
        seconds)."""
        from .hpc import HpcSession

        tris = np.ascontiguousarray(twin.points[twin.indices[sel]])
        session = self.sessions.setdefault(method, HpcSession()) if method == "hpc" else None
        # (with a session, once: a repeat would cast the same triangles into masks they filled)
        t_s, res = self._timed(lambda: self.run(method, twin, self.receivers, tris, session=session),
                               repeat=session is None)
        self._charge(self.last_total)
        self.floor = min(self.floor, t_s)
        cast = (_stage_seconds(res, PER_TRIANGLE_STAGES, t_s, self.last_wall)
                if self.config.timer is None else None)
        if cast is not None or len(sel) == len(twin.caster_ids()):  # (the whole problem: no split needed)
            return t_s, res, t_s - (cast or 0.0)
        if ("receivers' part", method) not in self.memo:
            t_r, _ = self._timed(lambda: self.run(method, twin, self.receivers, np.zeros((0, 3, 3), np.float32)))
            self._charge(self.last_total)
            self.memo[("receivers' part", method)] = min(t_r, t_s)
        return t_s, res, self.memo[("receivers' part", method)]

    def _predict_triangles(self, method: str, twin: Scene, best: float) -> float | None:
        """HPC's total as ``R + a T^k``: its receivers' part ``R`` and its per-triangle part timed at
        two triangle counts (``TRIANGLE_GROWTH`` apart), ``k`` through both within ``TRIANGLE_POWER``;
        the second run is made where the budget pays for it or where it decides the pick."""
        t = len(twin.caster_ids())
        from .hpc import HpcConfig

        run = HpcConfig().cluster_size  # runs no shorter than a cluster: a cluster is what HPC culls
        if np.isfinite(best) and self.config.timer is None:
            # its first run on all receivers costs at least its receivers' part (its tree over them):
            # timed on the main pilot's receivers with no triangle, scaled to all; where that alone is
            # over the budget left, no run (on the city's pixels it was 0.046 s of a 0.09 s first run,
            # a sixth of the best total, for a method 2.8x slower than the pick)
            # (two sizes, a per-call and a per-receiver cost: one call on 512 receivers scaled to all
            # put the soup's at 0.08 s, 4-7x its real one, and HPC, the fastest there, went unpiloted)
            none = np.zeros((0, 3, 3), np.float32)
            sizes = []
            for size in (WARMUP_RECEIVERS, self.n_pilot):
                few = self._blocks(size, method)
                t_0, _ = self._timed(lambda few=few: self.run(method, twin, _subset(self.receivers, few), none),
                                     repeat=False)
                self._charge(self.last_total)
                sizes.append((len(few), t_0))
            (m0, u0), (m1, u1) = sizes
            slope = max(0.0, u1 - u0) / max(1, m1 - m0)
            floor = u0 + slope * (len(self.receivers) - m0)
            left = self.config.budget * best - self.charged
            if floor > left:
                self.notes[method] = (f"not piloted: its receivers' part alone, about {floor:.3g} s (timed on "
                                      f"{m0} and {m1} receivers), is over the budget left, {max(0.0, left):.3g} s")
                return None
        lo, hi = TRIANGLE_POWER
        take = self._triangle_take(twin, first=True)
        quarter = take // TRIANGLE_GROWTH
        screened = ""
        if np.isfinite(best) and take > self.config.min_triangles and quarter >= run and take < t:
            # the screen on a quarter of the first run first (cast into the same session: where HPC goes
            # on, the rest of the first run casts on from it, so nothing is paid twice): on the city its
            # first run cost 25-65 ms for a lowest prediction of 1.5-4 s, 3-8x the best total
            sel = self._triangle_blocks(twin, quarter, run)
            t_q, res, t_r = self._triangle_run(method, twin, sel)
            self._keep_triangle_part(method, sel, res)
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
        if t_s > best:  # all the triangles cost at least what some of them do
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
        from .ssv import cache as ssv_cache

        for other, built in self.outside.items():
            if other != method:
                ssv_cache.drop(built - self.outside.get(method, set()))
        self.outside.clear()
