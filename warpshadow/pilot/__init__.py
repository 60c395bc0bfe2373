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
HPC's work is per triangle (each is cast into all receivers; its receivers' part is not timed apart
first: two calls with no triangles on 16 and ``n`` receivers cost 5.5-8 ms, as much as that part
itself, and measured a slope of noise): it runs on all receivers with a 256th of the triangles
(a screen; where that is more than ``min_triangles``, a quarter of it first, screened the same
way, the rest cast on into the same session only past that screen: on the city a first run cost
20-65 ms for a lowest prediction 3-8x the best total; where that quarter holds several runs of
triangles, the first half of each run goes first, and the rest of the quarter only where that half
could still pass: its per-triangle part bounds the quarter's from below, so scaled by the quarter's
own triangles it gives the same verdict soundly, on the city 11-16 ms of screen instead of 19-22),
in blocks of Morton-ordered triangles no shorter than its clusters (neighbours together, as its clusters want
them); of its time the receivers' part ``R`` is the share of its wall time its per-receiver stages report
(``PER_RECEIVER_STAGES``, wall seconds on the calling thread), the rest the triangles' part (where a
version reports no such stages, ``R`` is timed in a run with no triangles). A triangle costs less
among all of them than among a few (their shadows overlap and fill HPC's masks early), so a second run on
``TRIANGLE_GROWTH`` (4) times as many triangles fits the triangles' part as ``a T^k``, ``k`` within
``TRIANGLE_POWER``, and the prediction is ``R + a T^k``. The second run takes none of the first's triangles, and it
is made where the budget pays for it, or where it decides the pick (the best total lies between HPC's lowest
prediction, ``k`` at its floor, and its linear one), never where that lowest prediction is over ``SCREEN_ERROR``
(2) times the best total; else the first run is extrapolated linearly (the fit's highest). Both runs give
exact bits for their casters on every receiver they cast into: where HPC is picked they are ORed
into the answer (a sample is blocked by all the casters iff by some part of them) and its final run
takes only the other casters (``select._rest_of_casters``). All three cast into one ``HpcSession``
(one receiver tree and bit storage; the later triangles meet the masks the earlier ones filled, as
in one run) over the receivers no earlier pilot run computed (``triangle_receivers``: raycast's main
run and its penumbra bound's rays gave exact bits for all the casters there, spliced in where HPC
wins; cast over every receiver, they had been lost, 20 ms of the soup's 33 ms of lost pilot):
the second run's time is then that of the next triangles among the first's, and the fit is of the
cumulative cost ``C(T) = a T^k`` through ``n1`` and ``n1 + n2`` triangles. Where the scene has no
more triangles than the first run takes, HPC's pilot is its whole run: under an area light it then goes first, and
its run is the answer. For a hard light on a scene with no BVH yet and ``quick_casters`` casters or more, AFSM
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
raycast's set-up and its 16-receiver warm-up (13 ms there) are lost, and its main run and bound rays
(20 ms) are spliced in at raycast's own rate, about 4x HPC's a receiver there. Piloting HPC right
after raycast (its runs are part of the answer if it wins) took the soup from 1.48-1.57 to
1.11-1.29x the fastest, but its first run, lost, took the bunny from 1.15-1.43 to 1.35-1.51x and
starved SSV's pilot on the city's vertices (1.30-1.53 to 1.72-1.77x, raycast picked), so the order
stayed raycast, SSV, HPC. Both reasons went (the bunny's
raycast bound is now under ``min_seconds``, and SSV's set-up bound keeps it from the city's
vertices either way), so HPC now goes second: its screen costs 10-40 ms and its runs' bits are the
answer where it wins, and SSV's trial, which builds its edge table, comes last, judged against the
better of both. An earlier version of casting HPC's first run in two
calls (a quarter first, screened, the rest only where HPC kept a chance), before its runs cast into
one session, never stopped at the quarter on the bench's rows in that round's final locked run, and on
the tree the cumulative first run came out cheaper and its lowest prediction then called for a second
run (0.16 s, lost): dropped then. The quarter screen in one session now stops HPC's pilot on the city,
its vertices and the blobs (the tree's passes it, as HPC's run there took 1.4-1.9x raycast's). One
first run of HPC on the soup took 3.7x its usual time (in a bench's first round), its screen dropped it, and that
round picked raycast at 3.9x HPC's time.

No lower bound on HPC's time skips its screen: the only sound per-triangle floor is its set-up of
a triangle that reaches a receiver (2.2 us of CPU on the city, 32,628 such triangles: 72 ms, where
raycast's whole run took 0.22-0.29 s), since a triangle among many that meets only filled masks
costs little more; to rule HPC out on the city a floor would need 55-70% of HPC's mean cost a
triangle there (13.3 us of wall). HPC first in the order (``soft_candidates``, where the soup's
features favour it) took the soup from 1.39 to 1.21x HPC's time, but only because its runs spent
the budget and raycast went unpiloted: on the city the same order picked HPC at 2.29x raycast's.
Where HPC wins, splitting its run into the pilot's two triangle runs and the rest costs 10-25% over
one call on the soup (215-254 against 180-208 ms): its per-call cost and each call's ramp, and the
pilot's triangles cast into empty masks before HPC's own order (largest shadows first) would.
One HPC call over every receiver and caster instead (the pilots' bits thrown away) was slower
still: on the soup auto took 263 ms with it against 229 ms with the splice (HPC alone 173 ms; medians
of 3, one locked process), as the splice keeps raycast's pilot receivers and HPC's pilot triangles.

Layout. :mod:`.rules` holds the rules' constants, :mod:`.config` :class:`AutoConfig`, :mod:`.cache`
the picks and set-up rates kept for the process (content-keyed), :mod:`.parts` the problem's parts
(Morton orders, receiver subsets, scene twins, stage shares), :mod:`.trials` the :class:`Pilot`
(its budget and pick), :mod:`.receiver_trials` the trials of a candidate whose work is per receiver
and :mod:`.triangle_trials` those of one whose work is per triangle (HPC).
"""

from __future__ import annotations

from .cache import cached, clear_cache, content_key, remember
from .config import AutoConfig
from .parts import _twin, column_box, morton_order
from .rules import (MAIN_SHARE, POWER_RANGE, RUN, SCREEN_ERROR, SETUP_ALONE, SETUP_BOUND, SHARED, TRIANGLE_POWER,
                    TRIANGLE_SCALED, WARMUP_RECEIVERS, WARMUP_SPAN)
from .trials import Pilot

__all__ = ["AutoConfig", "Pilot", "clear_cache", "morton_order"]
