"""The rules' constants of :mod:`warpshadow.pilot` (how pilot runs are sized, split and fitted; the
measurements behind each are beside it)."""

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
#: HPC's stages whose time is per receiver (where a run reports them; else the receivers' part is
#: timed in a run with no triangles): wall seconds on the calling thread (its receiver tree and bit
#: storage, and the push-down and resolve), so their share of the call's wall time is a share of
#: like with like. Its per-triangle stages (``setup``, ``cast``) are summed over the threads: taken
#: as a share of the wall time they came to 0.94-1 of it on two threads (capped at 1), so the
#: receivers' part came out 0-1.3 ms against 4.7-6.9 ms of CPU in a run with no triangles, and
#: the screen's lowest prediction on the city 8.3x HPC's whole run (this share: 6.4x; the rest is
#: the first triangles' cost, 0.75 ms each against 19 us in the whole run).
PER_RECEIVER_STAGES = ("build", "resolve")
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
