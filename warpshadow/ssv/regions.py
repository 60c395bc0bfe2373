"""Regions of the light samples for soft shadow volumes: convex cones of three planes through the
receiver (a silhouette's region behind it from the path's start, a whole triangle's shadow),
walked over the hierarchy of Morton-ordered sample runs (see :mod:`.integrate`).

Every decision is against a margin ``tie``: a box of samples is decided only where each of its
samples would be decided alike, a sample within ``tie`` of a plane is reported as a tie (its
receiver then casts shadow rays).
"""

from __future__ import annotations

import warp as wp

from ..geom import to_f64
from .simd import edge_direct, edge_walk, edge_walk16, run16, run16_one, unit_direct, unit_walk

wp.set_module_options({"enable_backward": False})

__all__ = ["all_flags_set", "cone_box", "cone_sample", "edge_over_samples", "flag_set", "make_over_samples",
           "unit_cone", "unit_here", "unit_over_samples"]


@wp.func(inline=True)
def cone_box(pl: wp.mat33d, ab: wp.mat33d, cen: wp.vec3d, ext: wp.vec3d, mask: int, tie: wp.float64) -> int:
    """A box of samples (centre ``p + cen``, half extents ``ext``) against the planes of ``mask``
    (rows of ``pl``, ``ab`` their absolute values; inside is positive): -1 if the box lies wholly
    outside one of them, else the planes the box still straddles (0: every sample inside, none
    within ``tie`` of a plane)."""
    left = mask
    for k in range(3):
        if (mask >> k) & 1 != 0:
            v = pl[k, 0] * cen[0] + pl[k, 1] * cen[1] + pl[k, 2] * cen[2]
            w = ab[k, 0] * ext[0] + ab[k, 1] * ext[1] + ab[k, 2] * ext[2]
            if v + w < -tie:
                return -1
            if v - w > tie:
                left = left & ~(1 << k)
    return left


@wp.func(inline=True)
def cone_sample(pl: wp.mat33d, d: wp.vec3d, mask: int, tie: wp.float64) -> int:
    """One sample ``p + d`` against the planes of ``mask``: 0 outside, 1 inside, 2 too close to tell."""
    res = int(1)
    for k in range(3):
        if (mask >> k) & 1 != 0:
            v = pl[k, 0] * d[0] + pl[k, 1] * d[1] + pl[k, 2] * d[2]
            if v < -tie:
                return 0
            if v <= tie:
                res = 2
    return res


@wp.func(inline=True)
def abs33(m: wp.mat33d) -> wp.mat33d:
    return wp.mat33d(wp.abs(m[0, 0]), wp.abs(m[0, 1]), wp.abs(m[0, 2]), wp.abs(m[1, 0]), wp.abs(m[1, 1]),
                     wp.abs(m[1, 2]), wp.abs(m[2, 0]), wp.abs(m[2, 1]), wp.abs(m[2, 2]))


@wp.func(inline=True)
def flag_set(scratch: wp.array2d[wp.int32], row: int, col: int, flagged: int) -> bool:
    """Whether flag ``col`` of the row is set; a row without flags (``flagged`` 0) is not read."""
    if flagged == 0:
        return False
    return scratch[row, col] != 0


@wp.func
def all_flags_set(scratch: wp.array2d[wp.int32], row: int, col: int, count: int) -> bool:
    """Whether flags ``col .. col + count - 1`` of the row are all set."""
    for q in range(count):
        if scratch[row, col + q] == 0:
            return False
    return True


def make_over_samples(mark: bool, simd: bool = True, direct: bool = True, skip64: bool = True):
    """The walk of one region (the convex cone of three planes ``pl``, inside positive) over the
    sample hierarchy. A row of ``scratch`` holds ``W = M + boxes`` counters (per sample, then per
    run of samples: a run decided whole gets one update) and then ``W`` flags, set where a sample
    or a whole run is known blocked. ``mark``: the region is a whole triangle's, its samples are
    blocked, so set their flags (and a run's where all its parts are set); otherwise add
    ``inside`` to its samples' counters. Flagged runs are skipped either way, and a flagged
    sample's tie does not count: their depth does not matter any more. A box tests only the
    planes its parent straddles. Runs of 64 and 16 are tested as boxes. Below them an edge's
    region (which reaches across the light) tests a straddled run of 16 sample by sample without
    a branch a sample (one dot product where one plane passes through the run): boxes of 4 and
    then their samples cost more in mispredicted branches, whose outcomes no predictor learns as
    every region is new, than the samples they save (blobs, 64 x 64 receivers, M = 256, one
    thread: 178 -> 162 ms warm). Where two or three planes pass through the run (a thin wedge,
    the usual case on small closed meshes under a large light), the planes it does not straddle
    get a zero normal and a huge offset and the least of three dot products decides each sample,
    with plain comparisons: per-sample masks and ``wp.min``'s NaN handling (an earlier least of
    the planes, since removed) were about half of the blobs' kernel time (128 x 128 receivers, one thread,
    warm: M = 256 0.80 -> 0.53 s, M = 64 0.45 -> 0.39 s). A whole triangle's cone, small and
    thin, keeps the boxes of 4 in the scalar walk (16 samples straight were 29% slower on the
    slivers there; see ``direct`` below for the vector walk's straight path; straight only
    where one of its planes passes, with the faster loop, was within noise: soup and slivers
    M = 256 8% faster, M = 64 5-8% slower). ``simd``: an edge's full run of 16 goes to
    :func:`.simd.run16` / :func:`.simd.run16_one` (the same values and decisions in 16-wide
    float64 vectors from the samples' float64 columns ``sxyz``; blobs 128 x 128, one thread,
    CPU time, two alternations in one locked run: M = 256 0.57/0.57 -> 0.34/0.40 s, M = 64
    0.26/0.30 -> 0.20/0.23 s); a shorter last run keeps the scalar loop. In a row without flags
    (no whole triangle taken), an edge's whole walk goes to :func:`.simd.edge_walk16` (with
    ``skip64`` off, the tests' reference, to :func:`.simd.edge_walk`: the runs of
    64 of a group of four, then their 16 runs of 16 in one 16-wide vector, each child against
    the planes its parent straddles, then the straddled runs (the same decisions, counters and
    counts; on a tie the counters of runs decided before it may differ, and the receiver casts
    rays; see ``skip64`` below). Blobs / bunny 64 x 64, one thread, CPU time, old and new alternated 9 times in one
    process: M = 256 0.117 -> 0.093 s / 0.025 -> 0.021 s. Not where there is one run of 64 only
    (M <= 64, the 16-wide vector a quarter used): there, with it against without, integrate
    stage, blobs / bunny 128 x 128, one thread, alternated 7 times in one process, 0.212 / 0.211 s
    and 0.060 / 0.056 s. A whole
    triangle's walk (``M`` a multiple of 64, above 256 where ``direct`` takes the rest) goes to
    :func:`.simd.unit_walk`: a run of 64 at a
    time, its runs of 16 in a 4-wide vector, theirs of 4 in a 16-wide one, the straddled runs'
    samples 16 at a time, flags read and set as the scalar walk does (soup / slivers 64 x 64, one
    thread, CPU time, alternated 7 times in one process: M = 64 0.137 -> 0.080 s / 0.083 ->
    0.055 s, M = 256 0.222 -> 0.116 s / 0.158 -> 0.096 s). ``direct`` (on by default): an edge's
    region where M <= 64 and a whole triangle's where M <= 256 go to :func:`.simd.edge_direct` /
    :func:`.simd.unit_direct` instead: each run of 64 as a box (where there are several), then its
    samples straight, 16 at a time against all three planes, without the levels of 16 and 4 (a
    plane a box lies inside of is above ``tie`` at its samples, so the least of the three decides
    as the least of the straddled ones does: the same depths, flags and ties). Warm, one thread,
    128 x 128, old and new alternated in one locked run, Embree in the same run: M = 64 blobs
    1.37x, soup 1.57x, slivers 1.56x, bunny 1.41x; M = 256 (whole triangles only) soup 1.14-1.46x,
    slivers 1.14x. An edge's region straight at M = 256 was slower on the blobs (0.86x): there the
    boxes of 16 skip most samples. ``skip64`` (on by default): that vector walk of an edge's
    region leaves out the level of 64 (:func:`.simd.edge_walk16`): every run of 16 is tested
    against all three planes in its 16-wide vector, which costs the same whatever its parent
    decided, so the four scalar box tests above it only cost (the same sums a sample, so the
    same bits; more box tests counted, 1.49x). Bunny / blobs 128 x 128, M = 256, warm, one
    thread, alternated 5 times with main in one locked run: 1.05x / 1.06x. Returns ``(1 on a
    tie, boxes tested, samples tested)``."""

    @wp.func(inline=True)
    def settle(v: wp.float64, tie: wp.float64, inside: int, scratch: wp.array2d[wp.int32], row: int, fcol: int,
               col: int, flagged: int) -> int:
        """One sample of an edge's region at ``v``, the least of its planes there (below ``-tie`` outside,
        within ``tie`` a tie, above it inside, as :func:`cone_sample` decides): ``inside``
        added to its counter where it is inside; 1 on a tie at an unflagged sample."""
        free = int(1)
        if flagged != 0:
            free = int(scratch[row, fcol] == 0)
        scratch[row, col] = scratch[row, col] + int(v > tie) * inside  # a flagged sample's count is never read
        return int(wp.abs(v) <= tie) & free

    @wp.func
    def over(p: wp.vec3d, pl: wp.mat33d, inside: int, tie: wp.float64, samples: wp.array[wp.vec3],
             sxyz: wp.array[wp.float64], box_c: wp.array[wp.vec3d], box_h: wp.array[wp.vec3d], bxyz: wp.array[wp.float64],
             hxyz: wp.array[wp.float64], off16: int, off4: int, scratch: wp.array2d[wp.int32], row: int,
             flagged: int) -> wp.vec3i:
        if wp.static(simd and direct):
            # an edge's region where M <= 64, a whole triangle's where M <= 256: runs of 64 as boxes,
            # then their samples straight
            if wp.static(mark):
                if off16 <= 4:
                    walked = unit_direct(pl, p, 1, tie, sxyz, bxyz, hxyz, box_c.shape[0], off16, off4, scratch,
                                         row, flagged)
                    if walked[0] >= 0:
                        return walked
            else:
                if off16 == 1:
                    walked = edge_direct(pl, p, inside, tie, sxyz, bxyz, hxyz, box_c.shape[0], off16, off4,
                                         scratch, row, flagged)
                    if walked[0] >= 0:
                        return walked
        if wp.static(simd and not mark):
            if flagged == 0 and off16 > 1:  # one run of 64 (M <= 64): the scalar walk is as fast
                walked = wp.static(edge_walk16 if skip64 else edge_walk)(pl, p, inside, tie, sxyz, bxyz, hxyz,
                                                                       box_c.shape[0], off16, off4, scratch, row)
                if walked[0] >= 0:
                    return walked
        if wp.static(simd and mark):
            if flagged != 0:
                walked = unit_walk(pl, p, tie, sxyz, bxyz, hxyz, box_c.shape[0], off16, off4, scratch, row)
                if walked[0] >= 0:
                    return walked
        m = samples.shape[0]
        fl = m + box_c.shape[0]  # where the flags start
        n16 = off4 - off16
        n4 = box_c.shape[0] - off4
        ab = abs33(pl)
        nbox = int(0)
        nsam = int(0)
        for g in range(off16):
            if flag_set(scratch, row, fl + m + g, flagged):
                continue
            nbox += 1
            c = cone_box(pl, ab, box_c[g] - p, box_h[g], 7, tie)
            if c == 0:
                if wp.static(mark):
                    scratch[row, fl + m + g] = 1
                else:
                    scratch[row, m + g] = scratch[row, m + g] + inside
            if c <= 0:
                continue
            full16 = int(1)
            for q in range(4 * g, wp.min(4 * g + 4, n16)):
                bq = off16 + q
                if flag_set(scratch, row, fl + m + bq, flagged):
                    continue
                nbox += 1
                c1 = cone_box(pl, ab, box_c[bq] - p, box_h[bq], c, tie)
                if c1 == 0:
                    if wp.static(mark):
                        scratch[row, fl + m + bq] = 1
                    else:
                        scratch[row, m + bq] = scratch[row, m + bq] + inside
                    continue
                if c1 < 0:
                    full16 = 0
                    continue
                if wp.static(mark):
                    # a whole triangle's cone is small and thin: runs of 4 as boxes, then their samples
                    full4 = int(1)
                    for w in range(4 * q, wp.min(4 * q + 4, n4)):
                        bw = off4 + w
                        if flag_set(scratch, row, fl + m + bw, flagged):
                            continue
                        nbox += 1
                        c2 = cone_box(pl, ab, box_c[bw] - p, box_h[bw], c1, tie)
                        if c2 == 0:
                            scratch[row, fl + m + bw] = 1
                            continue
                        if c2 < 0:
                            full4 = 0
                            continue
                        full = int(1)
                        for js in range(4 * w, wp.min(4 * w + 4, m)):
                            if flag_set(scratch, row, fl + js, flagged):
                                continue
                            nsam += 1
                            st = cone_sample(pl, to_f64(samples[js]) - p, c2, tie)
                            if st == 2:
                                return wp.vec3i(1, nbox, nsam)
                            if st == 1:
                                scratch[row, fl + js] = 1
                            else:
                                full = 0
                        if full == 1:
                            scratch[row, fl + m + bw] = 1
                        else:
                            full4 = 0
                    if full4 == 1:
                        scratch[row, fl + m + bq] = 1
                    else:
                        full16 = 0
                else:
                    # an edge's region reaches across the light: the run's 16 samples straight
                    lo = 16 * q
                    hi = wp.min(lo + 16, m)
                    nsam += hi - lo
                    tied = int(0)
                    if c1 == 1 or c1 == 2 or c1 == 4:
                        # one plane through the run (the common case): one dot product a sample
                        k = wp.where(c1 == 1, 0, wp.where(c1 == 2, 1, 2))
                        n = wp.vec3d(pl[k, 0], pl[k, 1], pl[k, 2])
                        if wp.static(simd) and hi - lo == 16:
                            tied = run16_one(samples, sxyz, lo, p, n, tie, inside, scratch, row, fl, flagged)
                        else:
                            for js in range(lo, hi):
                                tied = tied | settle(wp.dot(n, to_f64(samples[js]) - p), tie, inside, scratch, row,
                                                     fl + js, js, flagged)
                    else:
                        # two or three planes: a plane the run does not straddle gets a zero normal
                        # and a huge offset, so a sample costs three dot products and two plain
                        # minima, the least of the masked planes without per-sample masks and
                        # wp.min's NaN handling (which doubled the chain)
                        big = wp.float64(1.0e300)
                        zero = wp.vec3d()
                        n0 = wp.where((c1 & 1) != 0, wp.vec3d(pl[0, 0], pl[0, 1], pl[0, 2]), zero)
                        n1 = wp.where((c1 & 2) != 0, wp.vec3d(pl[1, 0], pl[1, 1], pl[1, 2]), zero)
                        n2 = wp.where((c1 & 4) != 0, wp.vec3d(pl[2, 0], pl[2, 1], pl[2, 2]), zero)
                        o0 = wp.where((c1 & 1) != 0, wp.float64(0.0), big)
                        o1 = wp.where((c1 & 2) != 0, wp.float64(0.0), big)
                        o2 = wp.where((c1 & 4) != 0, wp.float64(0.0), big)
                        if wp.static(simd) and hi - lo == 16:
                            tied = run16(samples, sxyz, lo, p, n0, n1, n2, o0, o1, o2, tie, inside, scratch, row, fl,
                                         flagged)
                        else:
                            for js in range(lo, hi):
                                d = to_f64(samples[js]) - p
                                v0 = wp.dot(n0, d) + o0
                                v1 = wp.dot(n1, d) + o1
                                v2 = wp.dot(n2, d) + o2
                                v = wp.where(v0 < v1, v0, v1)
                                v = wp.where(v < v2, v, v2)
                                tied = tied | settle(v, tie, inside, scratch, row, fl + js, js, flagged)
                    if tied != 0:
                        return wp.vec3i(1, nbox, nsam)
            if wp.static(mark):
                if full16 == 1:
                    scratch[row, fl + m + g] = 1
        return wp.vec3i(0, nbox, nsam)

    return over


edge_over_samples = make_over_samples(False)
unit_over_samples = make_over_samples(True)


@wp.func
def unit_here(p: wp.vec3d, v0: wp.vec3d, v1: wp.vec3d, v2: wp.vec3d, plane: wp.vec4d, nl: wp.vec3d,
               centre: wp.vec3d, hp: wp.float64, g: wp.float64, tol: wp.float64) -> bool:
    """Whether ``p`` takes an isolated triangle whole: it lies strictly between ``p`` and the
    light's plane (heights in ``(g, hp - g)`` along ``nl``) and ``p`` is clearly off its ``plane``
    (else its edges go one by one, and demote it). A function of ``p`` and the triangle only, so
    each of its three edges finds the same answer."""
    h0 = wp.dot(nl, v0 - centre)
    h1 = wp.dot(nl, v1 - centre)
    h2 = wp.dot(nl, v2 - centre)
    if wp.min(h0, wp.min(h1, h2)) <= g or wp.max(h0, wp.max(h1, h2)) >= hp - g:
        return False
    return wp.abs(plane[0] * p[0] + plane[1] * p[1] + plane[2] * p[2] + plane[3]) > tol


@wp.func
def unit_cone(p: wp.vec3d, v0: wp.vec3d, v1: wp.vec3d, v2: wp.vec3d) -> wp.mat33d:
    """The unit planes through ``p`` and each edge of a triangle, oriented inwards: a sample is
    behind the triangle (from ``p``, the triangle between) exactly inside all three. A zero
    matrix where an edge is in line with ``p``."""
    d0 = v0 - p
    d1 = v1 - p
    d2 = v2 - p
    n0 = wp.cross(d0, d1)
    n1 = wp.cross(d1, d2)
    n2 = wp.cross(d2, d0)
    q0 = wp.dot(n0, n0)
    q1 = wp.dot(n1, n1)
    q2 = wp.dot(n2, n2)
    s0 = wp.dot(d0, d0)
    s1 = wp.dot(d1, d1)
    s2 = wp.dot(d2, d2)
    thin = wp.float64(1.0e-24)  # (1e-12)^2: squared lengths, no roots for the test
    if q0 <= thin * s0 * s1 or q1 <= thin * s1 * s2 or q2 <= thin * s2 * s0:
        return wp.mat33d()
    sg = wp.sign(wp.dot(n0, d2))  # the same for all three: each is det(d0, d1, d2)
    return wp.matrix_from_rows(n0 * (sg / wp.sqrt(q0)), n1 * (sg / wp.sqrt(q1)), n2 * (sg / wp.sqrt(q2)))
