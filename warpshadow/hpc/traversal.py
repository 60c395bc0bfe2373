"""HPC's traversal: each triangle of a chunk cast into one work unit's part of the receiver tree.

See :mod:`warpshadow.hpc` for the order of the descent (whole light, groups, samples) and the
paper's optimisations it keeps.

The predicate at a leaf (:func:`test_receivers`, a third of the cast's cycles on the dense rows
before this) takes the planes that depend only on the triangle and the sample once per call
(:func:`predicate_planes`), visits only the candidate receivers, and decides them four at a time
in float64 vectors (:func:`_blocked_lanes`, gathered by their bits, the scalar operations lane by
lane): the shared predicate's answer bit for bit (tests compare them on
random and tie inputs). Measured (locked, old and new alternated in one process, wall medians of 3,
1 / 2 threads, with the lanes taken only from four candidates): blobs 2.03 -> 1.58 s / 1.04 -> 0.86 s,
bunny 0.78 -> 0.67 s / 0.43 -> 0.40 s; candidates gathered into the lanes from one (the bunny's
calls test about 2.8 receivers): bunny 0.82 -> 0.67 s / 0.45 -> 0.38 s, city 0.62 -> 0.56 s /
0.37 -> 0.36 s. Not kept: a leaf's receivers tested against the group's volume four at a time
(``volumes._point_in`` in lanes, in :func:`cast_leaf`): 1.01x on the bunny, 0.95x on the blobs.

The receiver-by-receiver cast (:func:`cast_points`), chosen per node where the whole light's
volumes stop: why. A cycle-counter profile (one thread) put the bunny's cost a triangle at about
110k cycles in :func:`cast_triangle`, 98k of it in the groups' and samples' descents below those
nodes, for about 39 new bits: a small triangle under a large light reaches few samples from each
receiver, but the groups' volumes are nearly as wide as the whole light's. Taken receiver by
receiver (its own projection bounds, then the predicate on the samples inside them), the bunny
went 256 -> 94 node visits and 845 -> 219 predicate calls a triangle. It costs about 440 cycles a
receiver kept and grows with the receivers in the penumbra (now less: a leaf's receivers have
their bounds eight at a time in 8-wide float64 vectors, :func:`volumes.point_bounds_lanes`, and each
group's samples are matched against them without branches, :func:`_within_lanes`, also in
:func:`_samples_within`; locked, old and new alternated in one process, wall medians of 6, 1 / 2
threads: bunny 0.385 -> 0.337 s / 0.201 -> 0.178, city 0.451 -> 0.446 / 0.256 -> 0.228, Cornell
0.074 -> 0.069 / 0.053 -> 0.052; the bunny's cast_points about 170 cycles a receiver it keeps after
the volumes, 28.7k of 62k a triangle by a cycle-counter build; tried after it and not kept, locked,
each alternated with it in one process, 1 thread: cast_triangle's first test, the start node's
projection bounds, made before the call in :func:`_cast_frontier` (city 0.386 -> 0.410 s, bunny
0.357 -> 0.362: of the city's 9.3 casts a triangle 6.9 end at their start, 4.2k of its 26k cycles,
so most presumably by the volumes' test, not counted apart), and :func:`group_sides` keeping each
sample's plane value from its first loop (city 0.372 -> 0.374, bunny 0.343 -> 0.337)), so it is
chosen where a node holds at
most ``HpcConfig.point_receivers`` receivers per sample its box reaches (the blobs and the spheres,
whose penumbrae cover hundreds of receivers a triangle, mostly keep the volumes). Tried and not
kept (locked, alternated in one process, one thread): each leaf's samples cut by its own
projection bounds and its receivers filtered four at a time in vectors (bunny 0.421 -> 0.420 s,
blobs 1.72 -> 1.63, spheres200k:2 1.53 -> 1.70, within noise); a grid over the light's samples
for each receiver's bounds instead of the live samples' bits (bunny 0.49 -> 0.60 s, blobs 1.64 ->
1.92: it visits every sample of the cells, live or not); each leaf's receivers gathered per live
sample first and decided by one :func:`_record_hits` call a sample (its planes once, four receivers
a vector): bunny 0.43 -> 0.59 s, blobs 1.66 -> 1.98 with the masks in a local vector, 0.54 -> 0.61
and 1.88 -> 2.21 in per-unit scratch words (a call decides one or two receivers).

Later (locked, alternated in one process, one thread, wall medians): a group's few samples at a
node where the descent stops go to its receivers directly (:func:`cast_samples_direct`), and the
whole light's descent tests the volumes before the projection (see the commits' numbers). Tried
and not kept: a per-triangle box of the receivers its whole-light volumes may hold (the root box
clipped by their planes at set-up), tested before each cast from a frontier node and at each node
of the descent: it took 5.8 of the city's 6.7 casts a triangle that end at their start for six
comparisons each, yet city 0.350 -> 0.362 s, bunny 0.371 -> 0.379 (those casts cost little; at the
frontier only: city 0.403 -> 0.383, bunny 0.415 -> 0.434, blobs 1.45 -> 1.55); the projection
only at the nodes where the descent stops (spheres200k:2 232 -> 277 node visits a triangle);
each leaf's samples in :func:`cast_samples_direct` cut by its projection bounds (predicate calls
halved, blobs 1.21 -> 1.13 s, spheres200k:2 0.96 -> 0.98, bunny 0.42 -> 0.41: noise); the path's
masks of all groups in one walk to the root (blobs 1.18 -> 1.24, bunny and spheres even); the pool
words' check at once only for more than four candidates (blobs 1.06 -> 1.18, bunny 0.34 -> 0.35).
Counted for a node's direct groups in one call: the blobs' groups go direct at 24.7 nodes a
triangle, 1.37 groups a node (none of them a leaf; 65 :func:`_direct_leaf` calls a triangle), the
bunny's at 3.7, 1.21 a node, so merging groups could spare at most a quarter of those calls. Built
instead: one :func:`_leaf_hits` call for all the leaves below such a node (65 -> 34 calls a
triangle; each receiver's samples, its leaf's less its known words, passed as a word; the calls
spanning the first to the last leaf with samples; bits and counters equal): blobs 1.010 -> 1.105 s
and 0.946 -> 1.062 at one thread, 0.448 -> 0.415 and 0.464 -> 0.495 at two, bunny 0.274 -> 0.274
and 0.306 -> 0.306 (two locked runs, 5 and 9 rounds): the words' set-up in Warp cost more than the
calls it spared.

Inlining: Warp's generated CPU functions take ``Tree``, ``LightSet``, ``Tris`` and ``Store`` by
value, and the compiler left :func:`cast_triangle` out of line (about 2.3 KB of structs copied a
call, 9.3 calls a triangle on the city). :func:`cast_group`, :func:`cast_triangle` and
:func:`_cast_frontier` are ``@wp.func(inline=True)`` (forced inline; objdump of the module's .o
shows none of them left). Inlining only :func:`cast_triangle` made the compiler put
:func:`cast_group` and :func:`_cast_frontier` out of line instead (city 0.43 -> 0.47 s, 0.42 ->
0.42); inlining :func:`cast_cluster` as well (then out of line) was no faster (city 0.377 -> 0.403
s, bunny 0.331 -> 0.320 at one thread) and its module took 31 s to compile. Locked, the branch's
previous commit alternated in one process, wall medians, 1 / 2 threads: city 0.394 -> 0.334 s /
0.245 -> 0.228, bunny 0.357 -> 0.343 / 0.178 -> 0.170, blobs 0.939 -> 0.869 / 0.600 -> 0.607. The
cost: the package's first compile (cold cache, first call) 10.8 -> 21.9 s, the .o 177 -> 485 KB.
That was three copies of the whole cast: the kernel's own loop for ``cluster_split`` 0 and
:func:`cast_cluster`'s two frontier flushes (``nm``: the kernel twice at 112 KB, cast_cluster 207
KB). The kernel now always goes through :func:`cast_cluster`, which casts its frontier at one call
site (the same casts in the same order): the traversal module's cold compile 23.2 -> 8.4 s and
15.0 -> 7.2 s (two locked runs, main's package against this one, each in an empty cache), its .o
486 -> 156 KB (cast_cluster 104 KB, the kernel 12 KB), and the same speed (locked, main alternated
in one process, wall medians of 6, 1 / 2 threads: city 0.345 -> 0.344 s / 0.231 -> 0.242, bunny
0.361 -> 0.338 / 0.192 -> 0.190, blobs 0.931 -> 0.838 / 0.445 -> 0.457; bits equal). Left out of line:
:func:`cast_cluster` (one call a cluster and unit), :func:`volumes.build_side` (no struct: four
vectors, an array, about 170 bytes of arguments; at most two calls a group and triangle) and
:func:`volumes.cluster_out`, which copies ``Tris`` and ``LightSet`` (about 1.2 KB, objdump's ``rep
movsq``) at each of its 2-3 calls a triangle; a cycle-counter build puts its two children's calls,
work included, at 1.6k of the blobs' 77k cycles a triangle, 1.0k of the bunny's, 0.3k of the city's
24k. Forced inline it was no faster (locked, alternated in one process, wall medians of 4, 1 / 2
threads: city 0.374 -> 0.376 s / 0.219 -> 0.223, bunny 0.356 -> 0.358 / 0.169 -> 0.173, blobs
0.784 -> 0.787 / 0.411 -> 0.422), so it stays out of line.
"""

from __future__ import annotations

import warp as wp

from ..bvh import lowest_bit64
from ..geom import edges_inside, opposite_sides, to_f64
from .storage import Store, Tree, _Counts, _box, _full, _popcount, _set_mask
from .volumes import (_FAR, _HAS_NEAR, _HAS_NEG, _HAS_POS, _IN, _OUT, _PARTIAL, Index8, LightSet, Tris, Volume,
                      _hsv_edge, _plane, _point_in, _rect_misses, build_side, classify, cluster_out, point_bounds,
                      point_bounds_lanes, proj_bounds, proj_out)

wp.set_module_options({"enable_backward": False})

#: A leaf with at most this many receivers left inside a group's volume tests them directly
#: for each sample, without the sample's own volume.
DIRECT_RECEIVERS = 4
_STACK = 64
_Stack = wp.types.vector(length=_STACK, dtype=wp.int32)
_Known = wp.types.vector(length=_STACK, dtype=wp.uint32)
_GROUPS = 8  # cast_points takes lights of at most this many groups (M = 256)
_Groups = wp.types.vector(length=_GROUPS, dtype=wp.uint32)
_COUNTERS = ("node visits", "volume tests", "bits set", "early terminations", "receiver tests",
             "triangle casts culled at their start", "triangle casts", "straddling groups", "cluster-unit pairs",
             "clusters culled at unit roots", "cluster volume tests", "cluster node culls", "leaf visits",
             "sample volumes built", "groups cast sample by sample", "point receivers",
             "groups cast to their receivers directly")
_N_COUNTERS = len(_COUNTERS)


# --- casting --------------------------------------------------------------------------------------


@wp.struct
class Planes:
    """The predicate's planes for one triangle and one light sample (:func:`predicate_planes`)."""

    a: wp.vec3d  # the sorted triangle's first vertex
    l: wp.vec3d  # the sample
    n: wp.vec3d  # the triangle's normal, (v1 - v0) x (v2 - v0)
    sl: wp.float64  # the sample's value of the triangle's plane
    e01: wp.vec3d  # each sorted edge's plane through the sample: (lo - l) x (hi - l)
    e12: wp.vec3d
    e02: wp.vec3d


@wp.func
def predicate_planes(v0: wp.vec3, v1: wp.vec3, v2: wp.vec3, l32: wp.vec3) -> Planes:
    """What :func:`geom.seg_tri_blocked_point` computes for the triangle ``v0 < v1 < v2`` and the
    sample ``l32`` before it looks at the receiver, by the same operations on the same operands
    (``geom.edge_value_point``'s cross products, the plane's normal and its value at the sample),
    so that :func:`planes_blocked` gives its answer bit for bit: it builds four cross products per
    receiver, which a leaf's receivers share for one triangle and sample."""
    pl = Planes()
    a = to_f64(v0)
    b = to_f64(v1)
    c = to_f64(v2)
    l = to_f64(l32)
    pl.a = a
    pl.l = l
    pl.n = wp.cross(b - a, c - a)
    pl.sl = wp.dot(pl.n, l - a)
    pl.e01 = wp.cross(a - l, b - l)
    pl.e12 = wp.cross(b - l, c - l)
    pl.e02 = wp.cross(a - l, c - l)
    return pl


@wp.func
def planes_blocked(pl: Planes, p32: wp.vec3) -> bool:
    """:func:`geom.seg_tri_blocked_point` for the receiver ``p32`` from :func:`predicate_planes`."""
    p = to_f64(p32)
    if not opposite_sides(wp.dot(pl.n, p - pl.a), pl.sl):
        return False
    return edges_inside(wp.dot(pl.e01, p - pl.l), wp.dot(pl.e12, p - pl.l), wp.dot(pl.e02, p - pl.l))


@wp.func
def _claim_block(store: Store, u: int, leaf: int, g: int, need: int) -> int:
    """The start of a new block of ``need`` words for ``leaf``'s group ``g`` in unit ``u``'s stretch
    of the pool (recorded in ``store.slot``), or -1 where the stretch ran out (flagged in
    ``store.overflow``; the caller stops)."""
    cur = store.cursor[u]
    if cur + need > store.capacity[u]:
        store.overflow[u] = 1
        return -1
    store.cursor[u] = cur + need
    store.slot[leaf, g] = cur
    return cur


@wp.func
def _test_receiver(u: int, leaf: int, g: int, bit: wp.uint32, i: int, slot: int, pl: Planes, tree: Tree,
                   store: Store, counts: _Counts):
    """The predicate at the leaf's receiver ``i`` unless its bit is known set; returns the counts,
    the leaf's block (allocated on its first blocked receiver) and 0 where the unit's stretch ran
    out (flagged; the caller stops)."""
    span = tree.span[leaf]
    base = store.offset[u]
    k = i - span[0]
    if slot >= 0:
        if (store.pool[base + slot + k] & bit) != wp.uint32(0):
            return counts, slot, 1
    counts[4] += wp.int64(1)
    if planes_blocked(pl, tree.positions[i]):
        if slot < 0:
            need = span[1] - span[0]
            slot = _claim_block(store, u, leaf, g, need)
            if slot < 0:
                return counts, slot, 0
        w = base + slot + k
        store.pool[w] = store.pool[w] | bit
        counts[2] += wp.int64(1)
    return counts, slot, 1


#: Whether :func:`test_receivers` decides a leaf's candidate receivers four at a time in float64
#: vectors on the CPU (:func:`_blocked_lanes`; leaves of at most 64 receivers).
SIMD_RECEIVERS = True

_LANES_SNIPPET = """
{
    // the plane values as planes_blocked computes them: p - a and p - l by components, each dot
    // product in the expression form of wp::dot (a0 * b0 + a1 * b1 + a2 * b2), so that it contracts
    // into FMAs exactly where the scalar code's does, one receiver a lane
    const float* P = (const float*)wp::address(positions, first);
    unsigned long long hits = 0;
#if defined(__CUDA_ARCH__)
    for (unsigned long long c = cand; c != 0; c &= c - 1) {
        const int k = __ffsll((long long)c) - 1;
        const double x = P[3 * k], y = P[3 * k + 1], z = P[3 * k + 2];
        const double ax = x - pl.a[0], ay = y - pl.a[1], az = z - pl.a[2];
        const double sp = pl.n[0] * ax + pl.n[1] * ay + pl.n[2] * az;
        const double lx = x - pl.l[0], ly = y - pl.l[1], lz = z - pl.l[2];
        const double e01 = pl.e01[0] * lx + pl.e01[1] * ly + pl.e01[2] * lz;
        const double e12 = pl.e12[0] * lx + pl.e12[1] * ly + pl.e12[2] * lz;
        const double e02 = pl.e02[0] * lx + pl.e02[1] * ly + pl.e02[2] * lz;
        const bool cross = (sp > 0.0 && pl.sl < 0.0) || (sp < 0.0 && pl.sl > 0.0);
        const bool in = (e01 >= 0.0 && e12 >= 0.0 && e02 < 0.0) || (e01 < 0.0 && e12 < 0.0 && e02 >= 0.0);
        hits |= (unsigned long long)(cross && in) << k;
    }
#else
    typedef double d4 __attribute__((ext_vector_type(4)));
    typedef long l4 __attribute__((ext_vector_type(4)));  // what a d4 comparison gives
    const double sl = pl.sl;
    unsigned long long c = cand;
    while (c != 0) {
        int ks[4], nk = 0;
        for (; c != 0 && nk < 4; c &= c - 1)
            ks[nk++] = __builtin_ctzll(c);
        d4 x, y, z;
        for (int j = 0; j < 4; ++j) {
            const int k = ks[j < nk ? j : nk - 1];  // past the last candidate: that one again
            x[j] = P[3 * k];
            y[j] = P[3 * k + 1];
            z[j] = P[3 * k + 2];
        }
        const d4 ax = x - pl.a[0], ay = y - pl.a[1], az = z - pl.a[2];
        const d4 sp = pl.n[0] * ax + pl.n[1] * ay + pl.n[2] * az;
        const d4 lx = x - pl.l[0], ly = y - pl.l[1], lz = z - pl.l[2];
        const d4 e01 = pl.e01[0] * lx + pl.e01[1] * ly + pl.e01[2] * lz;
        const d4 e12 = pl.e12[0] * lx + pl.e12[1] * ly + pl.e12[2] * lz;
        const d4 e02 = pl.e02[0] * lx + pl.e02[1] * ly + pl.e02[2] * lz;
        const d4 zero = 0.0;
        const l4 cross = sl < 0.0 ? (sp > zero) : (sl > 0.0 ? (sp < zero) : (l4)0);
        const l4 in = ((e01 >= zero) & (e12 >= zero) & (e02 < zero)) | ((e01 < zero) & (e12 < zero) & (e02 >= zero));
        const l4 hit = cross & in;
        for (int j = 0; j < nk; ++j)
            hits |= (unsigned long long)(hit[j] & 1) << ks[j];
    }
#endif
    return hits;
}
"""


@wp.func_native(_LANES_SNIPPET)
def _blocked_lanes(pl: Planes, positions: wp.array[wp.vec3], first: int, cand: wp.uint64) -> wp.uint64:
    """Bit ``k`` set where :func:`planes_blocked` holds for ``positions[first + k]``, of the bits
    ``k`` set in ``cand``: four of those receivers at once in 4-wide float64 vectors (gathered by
    their bits; a last vector short of four repeats its last receiver), each lane the scalar code's
    operations (``p - a``, ``p - l`` and the dot products in ``wp::dot``'s expression form, so
    contracted into FMAs exactly as it is; :func:`geom.edges_inside`'s tie rule written out: ``e *
    1 > 0 or e == 0`` is ``e >= 0``, ``e * -1 > 0`` is ``e < 0``). The scalar loop where compiled
    for CUDA."""
    ...


_KNOWN_SNIPPET = """
{
    // every word's test, without branches or a chain through the candidates' bits, so that it runs
    // in vectors
    const unsigned int* w = (const unsigned int*)wp::address(pool, first);
    unsigned long long known = 0;
    for (int k = 0; k < n; ++k)
        known |= (unsigned long long)((w[k] & bit) != 0u) << k;
    return known;
}
"""


@wp.func_native(_KNOWN_SNIPPET)
def _known_lanes(pool: wp.array[wp.uint32], first: int, n: int, bit: wp.uint32) -> wp.uint64:
    """Bit ``k`` set where ``pool[first + k]`` (``k < n <= 64``) has ``bit`` set."""
    ...


@wp.func
def _record_hits(u: int, leaf: int, g: int, bit: wp.uint32, cand: wp.uint64, pl: Planes, slot: int, tree: Tree,
                 store: Store, counts: _Counts) -> _Counts:
    """What :func:`_test_receiver` does for each of the candidates ``cand`` of a leaf of at most 64
    receivers, the predicate decided by :func:`_blocked_lanes` for those not known blocked: the
    same block, bits and counters."""
    span = tree.span[leaf]
    base = store.offset[u]
    tested = cand
    # the leaf's words at once: a walk through the candidates' bits, one word each, was dearer where
    # every receiver is a candidate (cast_samples_direct): bunny 0.347 -> 0.323 s and 0.339 ->
    # 0.336, Cornell 0.069 -> 0.067, the city, blobs and spheres200k:2 within noise (one thread)
    if slot >= 0:
        tested = cand & ~_known_lanes(store.pool, base + slot, span[1] - span[0], bit)
    counts[4] += wp.int64(_popcount(wp.uint32(tested & wp.uint64(0xFFFFFFFF))) + _popcount(wp.uint32(tested >> wp.uint64(32))))
    if tested == wp.uint64(0):
        return counts
    h = _blocked_lanes(pl, tree.positions, span[0], tested)
    while h != wp.uint64(0):
        k = lowest_bit64(h)
        h = h & (h - wp.uint64(1))
        if slot < 0:
            need = span[1] - span[0]
            slot = _claim_block(store, u, leaf, g, need)
            if slot < 0:
                return counts
        w = base + slot + k
        store.pool[w] = store.pool[w] | bit
        counts[2] += wp.int64(1)
    return counts


#: A leaf's receivers, one 32-bit word of sample bits each, then the count of pairs tested and the
#: mask of the receivers with a word (:func:`_leaf_hits`; leaves of at most 32).
_Words = wp.types.vector(length=34, dtype=wp.uint32)

_LEAF_HITS_SNIPPET = """
{
    // predicate_planes' planes for each sample by the same wp:: operations on the same operands,
    // and each receiver's plane values as in _blocked_lanes (so the same bits); the receivers'
    // positions and their side of the triangle's plane once for all the samples
    const float* P = (const float*)wp::address(positions, first);
    const wp::vec3d a((double)v0[0], (double)v0[1], (double)v0[2]);
    const wp::vec3d b((double)v1[0], (double)v1[1], (double)v1[2]);
    const wp::vec3d c((double)v2[0], (double)v2[1], (double)v2[2]);
    const wp::vec3d nrm = wp::cross(wp::sub(b, a), wp::sub(c, a));
    const unsigned int* K = known >= 0 ? (const unsigned int*)wp::address(pool, known) : nullptr;
    wp::vec_t<34, wp::uint32> out;
#if defined(__CUDA_ARCH__)
    for (unsigned int rest = todo; rest != 0u; rest &= rest - 1u) {
        const int s = __ffs((int)rest) - 1;
        const wp::vec3 l32 = *wp::address(points, j0 + s);
        const wp::vec3d l((double)l32[0], (double)l32[1], (double)l32[2]);
        const double sl = wp::dot(nrm, wp::sub(l, a));
        const wp::vec3d e01 = wp::cross(wp::sub(a, l), wp::sub(b, l));
        const wp::vec3d e12 = wp::cross(wp::sub(b, l), wp::sub(c, l));
        const wp::vec3d e02 = wp::cross(wp::sub(a, l), wp::sub(c, l));
        for (int k = 0; k < n; ++k) {
            const double x = P[3 * k], y = P[3 * k + 1], z = P[3 * k + 2];
            const double ax = x - a[0], ay = y - a[1], az = z - a[2];
            const double sp = nrm[0] * ax + nrm[1] * ay + nrm[2] * az;
            const double lx = x - l[0], ly = y - l[1], lz = z - l[2];
            const double f01 = e01[0] * lx + e01[1] * ly + e01[2] * lz;
            const double f12 = e12[0] * lx + e12[1] * ly + e12[2] * lz;
            const double f02 = e02[0] * lx + e02[1] * ly + e02[2] * lz;
            const bool cross = (sp > 0.0 && sl < 0.0) || (sp < 0.0 && sl > 0.0);
            const bool in = (f01 >= 0.0 && f12 >= 0.0 && f02 < 0.0) || (f01 < 0.0 && f12 < 0.0 && f02 >= 0.0);
            if (cross && in)
                out[k] |= 1u << s;
        }
    }
#else
    typedef double d4 __attribute__((ext_vector_type(4)));
    typedef long l4 __attribute__((ext_vector_type(4)));  // what a d4 comparison gives
    const int nv = (n + 3) >> 2;
    d4 X[8], Y[8], Z[8], SP[8];
    l4 W[8];
    for (int v = 0; v < nv; ++v) {
        for (int j = 0; j < 4; ++j) {
            const int k = 4 * v + j < n ? 4 * v + j : n - 1;  // past the last receiver: that one again
            X[v][j] = P[3 * k];
            Y[v][j] = P[3 * k + 1];
            Z[v][j] = P[3 * k + 2];
        }
        const d4 ax = X[v] - a[0], ay = Y[v] - a[1], az = Z[v] - a[2];
        SP[v] = nrm[0] * ax + nrm[1] * ay + nrm[2] * az;
        W[v] = (l4)0;
    }
    const d4 zero = 0.0;
    const float* L = (const float*)wp::address(points, j0);
    for (unsigned int rest = todo; rest != 0u; rest &= rest - 1u) {
        const int s = __builtin_ctz(rest);
        const wp::vec3d l((double)L[3 * s], (double)L[3 * s + 1], (double)L[3 * s + 2]);
        const double sl = wp::dot(nrm, wp::sub(l, a));
        const wp::vec3d e01 = wp::cross(wp::sub(a, l), wp::sub(b, l));
        const wp::vec3d e12 = wp::cross(wp::sub(b, l), wp::sub(c, l));
        const wp::vec3d e02 = wp::cross(wp::sub(a, l), wp::sub(c, l));
        const l4 bit = (l4)(long)(1u << s);
        for (int v = 0; v < nv; ++v) {
            const d4 lx = X[v] - l[0], ly = Y[v] - l[1], lz = Z[v] - l[2];
            const d4 f01 = e01[0] * lx + e01[1] * ly + e01[2] * lz;
            const d4 f12 = e12[0] * lx + e12[1] * ly + e12[2] * lz;
            const d4 f02 = e02[0] * lx + e02[1] * ly + e02[2] * lz;
            const l4 cross = sl < 0.0 ? (SP[v] > zero) : (sl > 0.0 ? (SP[v] < zero) : (l4)0);
            const l4 in = ((f01 >= zero) & (f12 >= zero) & (f02 < zero))
                        | ((f01 < zero) & (f12 < zero) & (f02 >= zero));
            W[v] |= cross & in & bit;
        }
    }
    for (int k = 0; k < n; ++k)
        out[k] = (wp::uint32)W[k >> 2][k & 3];
#endif
    // the receivers' words known blocked dropped, as test_receivers skips them
    unsigned int tested = 0u, seen = 0u;
    for (int k = 0; k < n; ++k) {
        const unsigned int old = K ? K[k] : 0u;
#if defined(__CUDA_ARCH__)
        tested += __popc(todo & ~old);
#else
        tested += __builtin_popcount(todo & ~old);
#endif
        out[k] &= ~old;
        seen |= (unsigned int)(out[k] != 0u) << k;
    }
    out[32] = tested;
    out[33] = seen;
    return out;
}
"""


@wp.func_native(_LEAF_HITS_SNIPPET)
def _leaf_hits(positions: wp.array[wp.vec3], first: int, n: int, v0: wp.vec3, v1: wp.vec3, v2: wp.vec3,
               points: wp.array[wp.vec3], j0: int, todo: wp.uint32, pool: wp.array[wp.uint32], known: int) -> _Words:
    """Word ``k`` (``k < n <= 32``): bit ``s`` set where :func:`planes_blocked` of
    :func:`predicate_planes` ``(v0, v1, v2, points[j0 + s])`` holds for ``positions[first + k]``,
    of the bits ``s`` set in ``todo`` and not in ``pool[known + k]`` (``known`` -1: none known);
    word 32: the pairs of a receiver and a sample of ``todo`` not known, word 33: bit ``k`` set
    where word ``k`` is not 0. Every receiver for every sample: the receivers' positions
    (four a 4-wide float64 vector) and their values of the triangle's plane once, then each sample's
    planes by :func:`predicate_planes`' ``wp::`` operations and each vector's tests as in
    :func:`_blocked_lanes`, so the shared predicate's answer bit for bit. Receiver by receiver
    where compiled for CUDA."""
    ...


@wp.func
def _direct_leaf(u: int, leaf: int, g: int, todo: wp.uint32, t: int, tree: Tree, light: LightSet, tris: Tris,
                 store: Store, counts: _Counts) -> _Counts:
    """What :func:`test_receivers` does for each sample of ``todo`` at every receiver of ``leaf``
    (at most 32), by one :func:`_leaf_hits` call: the same block, bits and counters (the receivers
    known blocked for a sample are tested too, and their answers dropped)."""
    span = tree.span[leaf]
    n = span[1] - span[0]
    if n <= 0:
        return counts
    slot = store.slot[leaf, g]
    base = store.offset[u]
    hits = _leaf_hits(tree.positions, span[0], n, tris.verts[3 * t], tris.verts[3 * t + 1], tris.verts[3 * t + 2],
                      light.points, 32 * g, todo, store.pool, wp.where(slot >= 0, base + slot, -1))
    counts[4] += wp.int64(hits[32])
    seen = hits[33]
    while seen != wp.uint32(0):
        k = lowest_bit64(wp.uint64(seen))
        seen = seen & (seen - wp.uint32(1))
        if slot < 0:
            slot = _claim_block(store, u, leaf, g, n)
            if slot < 0:
                return counts
        w = base + slot + k
        store.pool[w] = store.pool[w] | hits[k]
        counts[2] += wp.int64(_popcount(hits[k]))
    return counts


@wp.func
def test_receivers(u: int, leaf: int, g: int, j: int, cand: wp.uint64, tree: Tree, light: LightSet, tris: Tris, t: int,
                   store: Store, counts: _Counts) -> _Counts:
    """The predicate for sample ``j`` at the receivers of ``leaf`` not yet known blocked, of those
    in ``cand`` (bit ``k``: the leaf's ``k``-th receiver; receivers past the 64th are always in),
    in the leaf's order. The planes that do not depend on the receiver once per call
    (:func:`predicate_planes`), and only the receivers in ``cand`` visited (by their bits): a call
    tests about 3 receivers of a leaf's 16 on the dense rows."""
    span = tree.span[leaf]
    size = span[1] - span[0]
    if size <= 0:
        return counts
    rest = cand & (~wp.uint64(0) >> wp.uint64(64 - wp.min(size, 64)))
    if rest == wp.uint64(0) and size <= 64:
        return counts
    bit = wp.uint32(1) << wp.uint32(j - 32 * g)
    slot = store.slot[leaf, g]
    pl = predicate_planes(tris.verts[3 * t], tris.verts[3 * t + 1], tris.verts[3 * t + 2], light.points[j])
    ok = int(1)
    if wp.static(SIMD_RECEIVERS):
        if size <= 64:
            return _record_hits(u, leaf, g, bit, rest, pl, slot, tree, store, counts)
    while rest != wp.uint64(0):
        k = lowest_bit64(rest)
        rest = rest & (rest - wp.uint64(1))
        counts, slot, ok = _test_receiver(u, leaf, g, bit, span[0] + k, slot, pl, tree, store, counts)
        if ok == 0:
            return counts
    for i in range(span[0] + 64, span[1]):
        counts, slot, ok = _test_receiver(u, leaf, g, bit, i, slot, pl, tree, store, counts)
        if ok == 0:
            return counts
    return counts


@wp.func
def _leaf_and(u: int, leaf: int, g: int, tree: Tree, store: Store) -> wp.uint32:
    """The samples of group ``g`` blocked at every receiver of ``leaf`` one by one."""
    slot = store.slot[leaf, g]
    if slot < 0:
        return wp.uint32(0)
    span = tree.span[leaf]
    base = store.offset[u] + slot - span[0]
    acc = ~wp.uint32(0)
    for i in range(span[0], span[1]):
        acc = acc & store.pool[base + i]
    return acc



_WITHIN_SNIPPET = """
{
    // the same four comparisons for every sample, without branches, so that they run in vectors
    const double* q = (const double*)wp::address(uv, first);
    const double u0 = reach[0], u1 = reach[1], v0 = reach[2], v1 = reach[3];
    unsigned int seen = 0;
    for (int s = 0; s < n; ++s) {
        const double u = q[2 * s], v = q[2 * s + 1];
        seen |= (unsigned int)((u >= u0) & (u <= u1) & (v >= v0) & (v <= v1)) << s;
    }
    return seen;
}
"""


@wp.func_native(_WITHIN_SNIPPET)
def _within_lanes(reach: wp.vec4d, uv: wp.array[wp.vec2d], first: int, n: int) -> wp.uint32:
    """Bit ``s`` set where ``uv[first + s]`` (``s < n <= 32``) lies inside ``reach`` (umin, umax,
    vmin, vmax, bounds included): the comparisons of the scalar loop, without its branches."""
    ...


@wp.func
def _samples_within(reach: wp.vec4d, g: int, light: LightSet) -> wp.uint32:
    """The samples of group ``g`` inside the bounds ``reach`` on the light's plane."""
    return _within_lanes(reach, light.uv, 32 * g, wp.min(32, light.count - 32 * g))


@wp.func
def sample_volume(u: int, serial: int, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, t: int, tris: Tris, light: LightSet,
                  store: Store, j: int, counts: _Counts):
    """Sample ``j``'s hard shadow volume (its umbra planes are its penumbra planes); ``kind`` 0
    (culls nothing) within ``light.near`` of the triangle's plane, where its edge planes would be
    ill-conditioned."""
    if store.sstamp[u, j] == serial:
        return store.svol[u, j], counts
    counts[13] += wp.int64(1)
    vol = Volume()
    vol.kind = 0
    if tris.status[t] == 1:
        nh = tris.nhat[t]
        l = light.points64[j]
        s = wp.dot(nh, l - a)
        if wp.abs(s) > light.near:
            nl = nh
            if s < wp.float64(0.0):
                nl = -nh
            vol.t = _plane(nl, a)
            vol.p0 = _hsv_edge(a, b, c, l)
            vol.p1 = _hsv_edge(b, c, a, l)
            vol.p2 = _hsv_edge(a, c, b, l)
            vol.u0 = vol.p0
            vol.u1 = vol.p1
            vol.u2 = vol.p2
            vol.kind = 1
    store.svol[u, j] = vol
    store.sstamp[u, j] = serial
    return vol, counts


@wp.func
def group_sides(u: int, serial: int, g: int, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, t: int, tris: Tris,
                light: LightSet, store: Store) -> wp.vec3ui:
    """Group ``g``'s samples split by the triangle's plane: (beyond it on the normal's side, on the
    other side, near it), each side's penumbra volume in ``store.gvol``. Samples closer to the
    plane than ``light.low`` times the farthest on their side are counted near: they would widen
    their side's volume towards the whole half-space behind the triangle, and go down one by one."""
    if store.gstamp[u, g] == serial:
        return store.gbits[u, g]
    count = wp.min(32, light.count - 32 * g)
    out = wp.vec3ui(wp.uint32(0), wp.uint32(0), wp.uint32(0))
    if tris.status[t] != 1:
        out[2] = _full(light, g)
    else:
        nh = tris.nhat[t]
        top_pos = wp.float64(0.0)
        top_neg = wp.float64(0.0)
        for s in range(count):
            v = wp.dot(nh, light.points64[32 * g + s] - a)
            top_pos = wp.max(top_pos, v)
            top_neg = wp.max(top_neg, -v)
        level_pos = wp.max(light.near, top_pos * light.low)
        level_neg = wp.max(light.near, top_neg * light.low)
        for s in range(count):
            bit = wp.uint32(1) << wp.uint32(s)
            v = wp.dot(nh, light.points64[32 * g + s] - a)
            if v >= level_pos and v > light.near:
                out[0] = out[0] | bit
            elif -v >= level_neg and -v > light.near:
                out[1] = out[1] | bit
            else:
                out[2] = out[2] | bit
        if out[0] != wp.uint32(0):
            store.gvol[u, 2 * g] = build_side(a, b, c, nh, light.corners, 8 * g, wp.float64(1.0), level_pos)
        if out[1] != wp.uint32(0):
            store.gvol[u, 2 * g + 1] = build_side(a, b, c, nh, light.corners, 8 * g, wp.float64(-1.0), level_neg)
    store.gbits[u, g] = out
    store.gstamp[u, g] = serial
    return out



@wp.func
def _any_inside(node: int, tree: Tree, vp: Volume, vn: Volume, sides: int, m: wp.float64) -> bool:
    """Whether a receiver of ``node`` may lie in the volume of either side's samples."""
    span = tree.span[node]
    for i in range(span[0], span[1]):
        p = to_f64(tree.positions[i])
        if (sides & _HAS_POS) != 0 and _point_in(vp, p, m):
            return True
        if (sides & _HAS_NEG) != 0 and _point_in(vn, p, m):
            return True
    return False


@wp.func
def cast_leaf(u: int, serial: int, leaf: int, g: int, todo: wp.uint32, vol: Volume, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d,
              t: int, tree: Tree, light: LightSet, tris: Tris, store: Store, m: wp.float64, umbra: int, narrow: int,
              counts: _Counts) -> _Counts:
    """The samples ``todo`` of group ``g`` against ``leaf``, whose box their penumbra volume ``vol``
    cuts: the receivers outside ``vol`` are dropped first, then each sample's hard shadow volume is
    tested against the box of the rest, and where it is partial the predicate decides them."""
    counts[12] += wp.int64(1)
    count = wp.min(32, light.count - 32 * g)
    if narrow != 0:
        # only samples inside the triangle's projection from the leaf's box onto the light can be
        # blocked there: for a small triangle under a large light, a few of the group's (1.3-1.7x
        # less CPU time on the dense bench rows, 2.4-4x fewer predicate calls)
        blo, bhi = _box(tree, leaf)
        todo = todo & _samples_within(proj_bounds(blo, bhi, t, tris, light, m), g, light)
        if todo == wp.uint32(0):
            return counts
    span = tree.span[leaf]
    cand = ~wp.uint64(0)
    lo = wp.vec3d(wp.float64(_FAR), wp.float64(_FAR), wp.float64(_FAR))
    hi = -lo
    for i in range(span[0], span[1]):
        p = to_f64(tree.positions[i])
        k = i - span[0]
        if k < 64:
            if not _point_in(vol, p, m):
                cand = cand & ~(wp.uint64(1) << wp.uint64(k))
                continue
        lo = wp.min(lo, p)
        hi = wp.max(hi, p)
    counts[1] += wp.int64(span[1] - span[0])
    if lo[0] > hi[0]:
        return counts
    size = span[1] - span[0]
    left = wp.max(0, size - 64)
    if size > 0:
        keep = cand & (~wp.uint64(0) >> wp.uint64(64 - wp.min(size, 64)))
        left += _popcount(wp.uint32(keep & wp.uint64(0xFFFFFFFF))) + _popcount(wp.uint32(keep >> wp.uint64(32)))
    direct = left <= DIRECT_RECEIVERS  # a sample's volume costs about as much as that many predicates
    for s in range(count):
        bit = wp.uint32(1) << wp.uint32(s)
        if (todo & bit) == wp.uint32(0):
            continue
        j = 32 * g + s
        if direct:
            counts = test_receivers(u, leaf, g, j, cand, tree, light, tris, t, store, counts)
            continue
        sv, counts = sample_volume(u, serial, a, b, c, t, tris, light, store, j, counts)
        decision = _PARTIAL
        if sv.kind == 1:
            counts[1] += wp.int64(1)
            decision = classify(sv, lo, hi, 0, m, umbra)[0]
        if decision == _IN and cand == ~wp.uint64(0):
            counts = _set_mask(store, leaf, g, bit, counts)
        elif decision != _OUT:
            counts = test_receivers(u, leaf, g, j, cand, tree, light, tris, t, store, counts)
    every = _leaf_and(u, leaf, g, tree, store)
    if every != wp.uint32(0):
        store.mask[leaf, g] = store.mask[leaf, g] | every
    return counts


@wp.func
def cast_samples_direct(u: int, node0: int, g: int, live: wp.uint32, t: int, tree: Tree, light: LightSet, tris: Tris,
                        store: Store, counts: _Counts) -> _Counts:
    """The few samples ``live`` of group ``g`` at every receiver below the small node ``node0`` by the
    predicate, those known blocked at a node on the way left out: no hard shadow volumes built or
    tested. Why: below a node of a few dozen receivers, a sample's volume and its tests at each node
    cost more than the predicate at all of them. A leaf of at most 32 receivers takes all its
    samples in one :func:`_direct_leaf` call (its receivers loaded into vectors and their side of the
    triangle's plane computed once, not once a sample by :func:`test_receivers`): the blobs made
    about 169 such calls a triangle of about 9 receivers each, 2.6 a leaf; locked, the previous
    commit alternated in one process, wall medians of 5, 1 / 2 threads: blobs 1.035 -> 0.837 s /
    0.471 -> 0.416, bunny 0.307 -> 0.309 / 0.162 -> 0.160 (4.5 such groups a triangle); bits and
    counters unchanged."""
    stack = _Stack()
    stack[0] = node0
    top = int(1)
    while top > 0:
        top -= 1
        node = stack[top]
        counts[0] += wp.int64(1)
        todo = live & ~store.mask[node, g]
        if todo == wp.uint32(0):
            counts[3] += wp.int64(1)
            continue
        kids = tree.child[node]
        if kids[0] >= 0:
            stack[top] = kids[0]
            stack[top + 1] = kids[1]
            top += 2
            continue
        counts[12] += wp.int64(1)
        span = tree.span[node]
        if wp.static(SIMD_RECEIVERS) and span[1] - span[0] <= 32:
            counts = _direct_leaf(u, node, g, todo, t, tree, light, tris, store, counts)
            continue
        while todo != wp.uint32(0):
            s = lowest_bit64(wp.uint64(todo))
            todo = todo & (todo - wp.uint32(1))
            counts = test_receivers(u, node, g, 32 * g + s, ~wp.uint64(0), tree, light, tris, t, store, counts)
    return counts


@wp.func
def cast_sample(u: int, serial: int, node0: int, g: int, j: int, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, t: int, tree: Tree,
                light: LightSet, tris: Tris, store: Store, m: wp.float64, umbra: int, counts: _Counts) -> _Counts:
    """Sample ``j``'s hard shadow volume down the subtree of ``node0``."""
    vol, counts = sample_volume(u, serial, a, b, c, t, tris, light, store, j, counts)
    bit = wp.uint32(1) << wp.uint32(j - 32 * g)
    q = light.frame * (light.points64[j] - light.origin)
    rect = wp.vec4d(q[0], q[0], q[1], q[1])
    stack = _Stack()
    planes = _Stack()
    stack[0] = node0
    planes[0] = 0
    top = int(1)
    while top > 0:
        top -= 1
        node = stack[top]
        inside = planes[top]
        counts[0] += wp.int64(1)
        if (store.mask[node, g] & bit) != wp.uint32(0):
            counts[3] += wp.int64(1)
            continue
        lo, hi = _box(tree, node)
        decision = _PARTIAL
        if vol.kind == 1:
            counts[1] += wp.int64(1)
            r = classify(vol, lo, hi, inside, m, umbra)
            decision = r[0]
            inside = r[1]
        # the projection only where the sample has no volume: where it has one, the projection
        # culled too little to pay for itself (spheres200k:2 2.49 s against 1.98 s of CPU)
        if decision == _PARTIAL and vol.kind != 1:
            counts[1] += wp.int64(1)
            if proj_out(lo, hi, t, tris, light, rect, m):
                decision = _OUT
        if decision == _OUT:
            continue
        if decision == _IN:
            counts = _set_mask(store, node, g, bit, counts)
            continue
        kids = tree.child[node]
        if kids[0] >= 0:
            stack[top] = kids[0]
            planes[top] = inside
            stack[top + 1] = kids[1]
            planes[top + 1] = inside
            top += 2
        else:
            counts = test_receivers(u, node, g, j, ~wp.uint64(0), tree, light, tris, t, store, counts)
    return counts


@wp.func
def cast_side(u: int, serial: int, node0: int, g: int, target: wp.uint32, known0: wp.uint32, vol: Volume, a: wp.vec3d,
              b: wp.vec3d, c: wp.vec3d, t: int, tree: Tree, light: LightSet, tris: Tris, store: Store,
              m: wp.float64, umbra: int, narrow: int, counts: _Counts) -> _Counts:
    """The samples ``target`` of group ``g`` (all on one side of the triangle's plane), with their
    penumbra volume ``vol``, down the subtree of ``node0``."""
    stack = _Stack()
    planes = _Stack()
    knowns = _Known()
    stack[0] = node0
    planes[0] = 0
    knowns[0] = known0
    top = int(1)
    while top > 0:
        top -= 1
        node = stack[top]
        known = knowns[top] | store.mask[node, g]
        counts[0] += wp.int64(1)
        if (known & target) == target:
            counts[3] += wp.int64(1)
            continue
        counts[1] += wp.int64(1)
        lo, hi = _box(tree, node)
        r = classify(vol, lo, hi, planes[top], m, umbra)
        if r[0] == _OUT:
            continue

        if r[0] == _IN:
            counts = _set_mask(store, node, g, target, counts)
            continue
        kids = tree.child[node]
        if kids[0] >= 0:
            stack[top] = kids[0]
            planes[top] = r[1]
            knowns[top] = known
            stack[top + 1] = kids[1]
            planes[top + 1] = r[1]
            knowns[top + 1] = known
            top += 2
        else:
            counts = cast_leaf(u, serial, node, g, target & ~known, vol, a, b, c, t, tree, light, tris, store, m, umbra,
                               narrow, counts)
    return counts


@wp.func(inline=True)
def cast_group(u: int, serial: int, node0: int, g: int, known0: wp.uint32, live: wp.uint32, a: wp.vec3d, b: wp.vec3d,
               c: wp.vec3d, t: int, tree: Tree, light: LightSet, tris: Tris, store: Store, m: wp.float64, umbra: int,
               counts: _Counts) -> _Counts:
    """The samples ``live`` of group ``g`` down the subtree of ``node0`` (``known0``: samples blocked
    on the path to it; ``live``: the others inside :func:`proj_bounds` of its box, the only ones
    that can be blocked below). They are split by the side of the triangle's plane they lie on,
    each side with its own penumbra volume; samples within the margin of the plane go down one by
    one."""
    if live == wp.uint32(0):
        return counts
    # the leaves' own projection bounds only where the node's left out samples: where the triangle
    # seen from the node covers the whole group (large triangles, the Cornell box's walls) they
    # cost more than they cull (0.136 s against 0.110 s at 256^2, M = 256)
    narrow = wp.where(live != (~known0 & _full(light, g)), 1, 0)
    sides = group_sides(u, serial, g, a, b, c, t, tris, light, store)
    pos = sides[0] & live
    neg = sides[1] & live
    near = sides[2] & live
    if pos != wp.uint32(0) and neg != wp.uint32(0):
        counts[7] += wp.int64(1)
    for s in range(wp.min(32, light.count - 32 * g)):
        if (near & (wp.uint32(1) << wp.uint32(s))) != wp.uint32(0):
            counts = cast_sample(u, serial, node0, g, 32 * g + s, a, b, c, t, tree, light, tris, store, m, umbra,
                                 counts)
    if pos != wp.uint32(0):
        counts = cast_side(u, serial, node0, g, pos, known0, store.gvol[u, 2 * g], a, b, c, t, tree, light, tris,
                           store, m, umbra, narrow, counts)
    if neg != wp.uint32(0):
        counts = cast_side(u, serial, node0, g, neg, known0, store.gvol[u, 2 * g + 1], a, b, c, t, tree, light,
                           tris, store, m, umbra, narrow, counts)
    return counts


@wp.func
def _path_known(node: int, root: int, g: int, tree: Tree, store: Store) -> wp.uint32:
    known = wp.uint32(0)
    k = node
    while k >= 0:
        known = known | store.mask[k, g]
        if k == root:
            break
        k = tree.parent[k]
    return known



@wp.func
def cast_samples(u: int, serial: int, node: int, root: int, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, t: int, tree: Tree,
                 light: LightSet, tris: Tris, store: Store, m: wp.float64, umbra: int, counts: _Counts) -> _Counts:
    """Every sample not yet known blocked below ``node`` down its subtree with its own hard shadow
    volume: for a triangle small against the light, each sample's shadow is a thin pyramid that
    meets few nodes, while a group's penumbra volume is about as wide as the whole light's."""
    for g in range(light.groups):
        known = _path_known(node, root, g, tree, store)
        if known == _full(light, g):
            counts[3] += wp.int64(1)
            continue
        for s in range(wp.min(32, light.count - 32 * g)):
            if (known & (wp.uint32(1) << wp.uint32(s))) == wp.uint32(0):
                counts = cast_sample(u, serial, node, g, 32 * g + s, a, b, c, t, tree, light, tris, store, m, umbra,
                                     counts)
    return counts


@wp.func
def _clipped_area(b: wp.vec4d, rect: wp.vec4d) -> wp.float64:
    du = wp.min(b[1], rect[1]) - wp.max(b[0], rect[0])
    dv = wp.min(b[3], rect[3]) - wp.max(b[2], rect[2])
    return wp.max(du, wp.float64(0.0)) * wp.max(dv, wp.float64(0.0))


@wp.func
def _few_per_point(node: int, reach: wp.vec4d, total: int, t: int, tree: Tree, light: LightSet, tris: Tris,
                   m: wp.float64) -> bool:
    """Whether a receiver of ``node`` keeps few of the ``total`` samples its box's projection
    bounds (``reach``) hold, estimated from the box's middle: a choice of work, not of bits."""
    span = tree.span[node]
    if wp.float64(span[1] - span[0]) > light.point_per * wp.float64(total):
        return False
    lo, hi = _box(tree, node)
    rect = light.rects[light.groups]
    whole = _clipped_area(reach, rect)
    if whole <= wp.float64(0.0):
        return True
    mid = _clipped_area(point_bounds((lo + hi) * wp.float64(0.5), t, tris, light, m), rect)
    return wp.float64(total) * mid <= light.point_keep * whole


@wp.func
def cast_points(u: int, node: int, lives: _Groups, t: int, tree: Tree, light: LightSet, tris: Tris, store: Store,
                m: wp.float64, cull: bool, sides: int, vp: Volume, vn: Volume, counts: _Counts) -> _Counts:
    """The samples ``lives`` (per group: those not known blocked on the path to ``node`` and
    inside the triangle's projection from its box) receiver by receiver below ``node``: the
    triangle's projection from the receiver itself onto the light's plane
    (:func:`volumes.point_bounds`) keeps the few samples that segment can reach, and the predicate
    decides those not yet known blocked; where the whole light's volumes hold (``cull``), a
    receiver outside both sides' is dropped before its first predicate call. For a triangle small
    against the light this is the whole cost: no group or sample volumes, no descent below
    ``node``.

    Both of the receiver's filters before the predicate are only filters (the predicate decides
    every bit), so they go where they are cheapest: the volumes only for a receiver left with
    samples to decide (they had been tested for every receiver of the leaf first, and dropped
    about 13% of the bunny's and 3% of the blobs'), and each group's samples matched against the
    receiver's bounds without testing the group's rectangle first (the match finds none where it
    misses; the test's branch was taken about half the time). Locked, the previous code alternated
    in one process, wall medians of 4 and 8, one thread: bunny 0.295 -> 0.284 s and 0.363 -> 0.348,
    blobs 1.060 -> 0.971 and 1.003 -> 0.957, city 0.422 -> 0.436 (it takes this cast 3 receivers a
    triangle: noise)."""
    stack = _Stack()
    stack[0] = node
    top = int(1)
    while top > 0:
        top -= 1
        leaf = stack[top]
        kids = tree.child[leaf]
        if kids[0] >= 0:
            stack[top] = kids[0]
            stack[top + 1] = kids[1]
            top += 2
            continue
        counts[12] += wp.int64(1)
        # the groups with samples left at this leaf, once for all its receivers (none: the leaf is
        # done), and the box of their rectangles on the light, which a receiver's bounds must meet
        # (each receiver had tested every group: blobs 1.068 -> 0.945 s, bunny 0.387 -> 0.375)
        leaf_lives = _Groups()
        open_groups = int(0)
        far = wp.float64(_FAR)
        rect = wp.vec4d(far, -far, far, -far)
        for g in range(light.groups):
            live = lives[g] & ~store.mask[leaf, g]
            leaf_lives[g] = live
            if live != wp.uint32(0):
                open_groups = open_groups | (1 << g)
                rg = light.rects[g]
                rect = wp.vec4d(wp.min(rect[0], rg[0]), wp.max(rect[1], rg[1]), wp.min(rect[2], rg[2]),
                                wp.max(rect[3], rg[3]))
        if open_groups == 0:
            continue
        span = tree.span[leaf]
        base = store.offset[u]
        touched = wp.uint64(0)
        for first in range(span[0], span[1], 8):
            # the leaf's receivers eight at a time, their bounds at once (point_bounds_lanes)
            nk = wp.min(8, span[1] - first)
            counts[15] += wp.int64(nk)
            ks = Index8()
            for r in range(nk):
                ks[r] = first + r
            bs = point_bounds_lanes(tree.positions, ks, nk, t, tris, light, m)
            for r in range(nk):
                i = ks[r]
                rb = wp.vec4d(bs[r], bs[8 + r], bs[16 + r], bs[24 + r])
                if _rect_misses(rb, rect):
                    continue
                rest = open_groups
                tested = int(0)
                while rest != 0:
                    g = lowest_bit64(wp.uint64(rest))
                    rest = rest & (rest - 1)
                    cand = leaf_lives[g] & _within_lanes(rb, light.uv, 32 * g, wp.min(32, light.count - 32 * g))
                    if cand == wp.uint32(0):
                        continue
                    slot = store.slot[leaf, g]
                    if slot >= 0:
                        cand = cand & ~store.pool[base + slot + i - span[0]]
                    if cand == wp.uint32(0):
                        continue
                    if tested == 0:  # the whole light's volumes, once a receiver has samples left
                        tested = 1
                        if cull:
                            counts[1] += wp.int64(1)  # a volume test only where one is made
                            p = to_f64(tree.positions[i])
                            inside = (sides & _HAS_POS) != 0 and _point_in(vp, p, m)
                            if not inside:
                                inside = (sides & _HAS_NEG) != 0 and _point_in(vn, p, m)
                            if not inside:
                                break
                    while cand != wp.uint32(0):
                        s = lowest_bit64(wp.uint64(cand))
                        cand = cand & (cand - wp.uint32(1))
                        j = 32 * g + s
                        pl = predicate_planes(tris.verts[3 * t], tris.verts[3 * t + 1], tris.verts[3 * t + 2],
                                              light.points[j])
                        counts[4] += wp.int64(1)
                        if planes_blocked(pl, tree.positions[i]):
                            if slot < 0:
                                need = span[1] - span[0]
                                slot = _claim_block(store, u, leaf, g, need)
                                if slot < 0:
                                    return counts
                            w = base + slot + i - span[0]
                            store.pool[w] = store.pool[w] | (wp.uint32(1) << wp.uint32(s))
                            counts[2] += wp.int64(1)
                            touched = touched | (wp.uint64(1) << wp.uint64(g))
        while touched != wp.uint64(0):
            g = lowest_bit64(touched)
            touched = touched & (touched - wp.uint64(1))
            every = _leaf_and(u, leaf, g, tree, store)
            if every != wp.uint32(0):
                store.mask[leaf, g] = store.mask[leaf, g] | every
    return counts


@wp.func(inline=True)
def cast_triangle(u: int, serial: int, start: int, root: int, t: int, tree: Tree, light: LightSet, tris: Tris,
                  store: Store, m: wp.float64, umbra: int, split: int, small_split: int, counts: _Counts) -> _Counts:
    """Triangle ``t`` into the subtree of ``start`` in unit ``u`` (root ``root``): the whole light's
    volumes (one per side of the triangle's plane that holds samples) down to nodes of ``split``
    receivers (``small_split`` for a small triangle), then the groups (or the samples)."""
    a = to_f64(tris.verts[3 * t])
    b = to_f64(tris.verts[3 * t + 1])
    c = to_f64(tris.verts[3 * t + 2])
    sides = tris.sides[t]
    vp = tris.pos[t]
    vn = tris.neg[t]
    cull = tris.status[t] == 1 and (sides & _HAS_NEAR) == 0
    small = tris.small[t] != 0
    stop = wp.where(small, small_split, split)
    counts[6] += wp.int64(1)
    stack = _Stack()
    planes = _Stack()
    stack[0] = start
    planes[0] = 0
    top = int(1)
    while top > 0:
        top -= 1
        node = stack[top]
        inside = planes[top]
        counts[0] += wp.int64(1)
        lo, hi = _box(tree, node)
        # the volumes first, the projection only where they leave the node partial (a node they
        # cull or decide needs none): 1.05-1.16x on every bench row but the blobs (0.97-1.07x)
        rp = wp.vec2i(_OUT, 0)
        rn = wp.vec2i(_OUT, 0)
        if cull:
            if (sides & _HAS_POS) != 0:
                counts[1] += wp.int64(1)
                rp = classify(vp, lo, hi, inside & 15, m, umbra)
            if (sides & _HAS_NEG) != 0:
                counts[1] += wp.int64(1)
                rn = classify(vn, lo, hi, inside >> 4, m, umbra)
            if rp[0] == _OUT and rn[0] == _OUT:
                if node == start:
                    counts[5] += wp.int64(1)
                continue
            if (rp[0] == _IN and (sides & _HAS_NEG) == 0) or (rn[0] == _IN and (sides & _HAS_POS) == 0):
                for g in range(light.groups):
                    counts = _set_mask(store, node, g, _full(light, g), counts)
                continue
        counts[1] += wp.int64(1)
        reach = proj_bounds(lo, hi, t, tris, light, m)
        if _rect_misses(reach, light.rects[light.groups]):
            if node == start:
                counts[5] += wp.int64(1)
            continue
        if cull:
            inside = rp[1] | (rn[1] << 4)
            kids = tree.child[node]
            span = tree.span[node]
            if kids[0] >= 0 and span[1] - span[0] > stop:
                stack[top] = kids[0]
                planes[top] = inside
                stack[top + 1] = kids[1]
                planes[top + 1] = inside
                top += 2
                continue
            counts[1] += wp.int64(span[1] - span[0])
            if not _any_inside(node, tree, vp, vn, sides, m):  # no receiver in the whole light's volumes
                continue
        if small:
            counts = cast_samples(u, serial, node, root, a, b, c, t, tree, light, tris, store, m, umbra, counts)
            continue
        lives = _Groups()
        knowns = _Groups()
        total = int(0)
        ahead = light.point_per > wp.float64(0.0) and light.groups <= _GROUPS
        if ahead:  # each group's samples first, to choose; the groups' loop below reuses them
            for g in range(light.groups):
                known = _path_known(node, root, g, tree, store)
                knowns[g] = known
                if known == _full(light, g):
                    counts[3] += wp.int64(1)
                    continue
                counts[1] += wp.int64(1)
                if _rect_misses(reach, light.rects[g]):
                    continue
                live = ~known & _samples_within(reach, g, light)
                lives[g] = live
                total += _popcount(live)
            if total == 0:
                continue
            if _few_per_point(node, reach, total, t, tree, light, tris, m):
                counts = cast_points(u, node, lives, t, tree, light, tris, store, m, cull, sides, vp, vn, counts)
                continue
        for g in range(light.groups):
            known = wp.uint32(0)
            live = wp.uint32(0)
            if ahead:
                known = knowns[g]
                live = lives[g]
            else:
                known = _path_known(node, root, g, tree, store)
                if known == _full(light, g):
                    counts[3] += wp.int64(1)
                    continue
                counts[1] += wp.int64(1)
                if _rect_misses(reach, light.rects[g]):
                    continue
                live = ~known & _samples_within(reach, g, light)
            if live == wp.uint32(0):
                continue
            if _popcount(live) <= light.cutoff:
                counts[14] += wp.int64(1)
                span = tree.span[node]
                if span[1] - span[0] <= light.direct:
                    counts[16] += wp.int64(1)
                    counts = cast_samples_direct(u, node, g, live, t, tree, light, tris, store, counts)
                    continue
                # few samples can be blocked below: each with its own hard shadow volume, a thin
                # pyramid that meets few nodes (no group volumes built)
                for s in range(wp.min(32, light.count - 32 * g)):
                    if (live & (wp.uint32(1) << wp.uint32(s))) != wp.uint32(0):
                        counts = cast_sample(u, serial, node, g, 32 * g + s, a, b, c, t, tree, light, tris, store, m,
                                             umbra, counts)
            else:
                counts = cast_group(u, serial, node, g, known, live, a, b, c, t, tree, light, tris, store, m, umbra,
                                    counts)
    return counts


@wp.func(inline=True)
def _cast_frontier(u: int, serial0: int, root: int, cl: wp.vec2i, front: _Stack, nf: int, tree: Tree, light: LightSet,
                   tris: Tris, store: Store, m: wp.float64, umbra: int, split: int, small_split: int,
                   counts: _Counts) -> _Counts:
    """Each triangle of a cluster (``cl``: its range of ``tris.order``) into the ``nf`` nodes of
    ``front``, triangle by triangle (its volumes, built on first use, serve all those nodes)."""
    for k in range(cl[0], cl[1]):
        t = tris.order[k]
        for f in range(nf):
            counts = cast_triangle(u, serial0 + t, front[f], root, t, tree, light, tris, store, m, umbra, split,
                                   small_split, counts)
    return counts


@wp.func
def cast_cluster(u: int, serial0: int, root: int, ci: int, tree: Tree, light: LightSet, tris: Tris, store: Store,
                 m: wp.float64, umbra: int, split: int, small_split: int, cluster_split: int,
                 counts: _Counts) -> _Counts:
    """Cluster ``ci`` down unit ``u``'s subtree with its box's conservative test
    (:func:`cluster_out`), once for all its triangles. A node of ``cluster_split`` receivers or
    fewer is on the frontier, where its triangles go on one by one; so is a larger node whose box
    is no wider than the cluster's and neither of whose children the test culls: starting the
    triangles of a large cluster (a Cornell box's walls) lower would cost them their whole-node
    umbra decisions near the root (0.15 s against 0.13 s on the Cornell box at 256^2, M = 256,
    before this rule). ``cluster_split`` 0: no descent, the frontier is the unit's root.

    The frontier is cast at one call site (a full frontier of ``_STACK`` nodes is cast before the
    descent goes on, the same casts in the same order as casting it when the next node comes):
    :func:`_cast_frontier` and :func:`cast_triangle` are forced inline, so each call site is a copy
    of the whole cast in the module's object code, and the first compile's time grows with them."""
    cl = tris.clusters[ci]
    front = _Stack()
    nf = int(0)
    stack = _Stack()
    known_in = _Stack()  # 1: the node was tested when its parent was, and survived
    top = int(0)
    if cluster_split > 0:
        counts[8] += wp.int64(1)
        stack[0] = root
        known_in[0] = 0
        top = 1
    else:
        front[0] = root
        nf = 1
    while top > 0 or nf > 0:
        while top > 0 and nf < _STACK:
            top -= 1
            node = stack[top]
            if known_in[top] == 0:
                counts[10] += wp.int64(1)
                lo, hi = _box(tree, node)
                if cluster_out(lo, hi, ci, tris, light, m):
                    if node == root:
                        counts[9] += wp.int64(1)
                    else:
                        counts[11] += wp.int64(1)
                    continue
            kids = tree.child[node]
            span = tree.span[node]
            if kids[0] >= 0 and span[1] - span[0] > cluster_split:
                counts[10] += wp.int64(2)
                lo0, hi0 = _box(tree, kids[0])
                lo1, hi1 = _box(tree, kids[1])
                out0 = cluster_out(lo0, hi0, ci, tris, light, m)
                out1 = cluster_out(lo1, hi1, ci, tris, light, m)
                size = wp.length(tris.cbox[4 * ci + 1] - tris.cbox[4 * ci])
                small = size < wp.length(to_f64(tree.upper[node]) - to_f64(tree.lower[node]))
                if out0 or out1 or small:
                    counts[11] += wp.int64(wp.where(out0, 1, 0) + wp.where(out1, 1, 0))
                    if not out0:
                        stack[top] = kids[0]
                        known_in[top] = 1
                        top += 1
                    if not out1:
                        stack[top] = kids[1]
                        known_in[top] = 1
                        top += 1
                    continue
            front[nf] = node
            nf += 1
        if nf > 0:
            counts = _cast_frontier(u, serial0, root, cl, front, nf, tree, light, tris, store, m, umbra, split,
                                    small_split, counts)
        nf = 0
    return counts


@wp.kernel(enable_backward=False)
def cast_kernel(base: int, unit_list: wp.array[wp.int32], tree: Tree, light: LightSet, tris: Tris, store: Store,
                m: wp.float64, umbra: int, split: int, small_split: int, cluster_split: int, serial0: int,
                counters: wp.array2d[wp.int64]):
    """Every cluster of the chunk, in order, into one work unit; then each node of the unit takes
    the AND of its children's masks. ``cluster_split`` 0: no cluster descent, each triangle from the
    unit's root."""
    u = unit_list[base + wp.tid()]
    root = tree.unit_root[u]
    counts = _Counts()
    for ci in range(tris.clusters.shape[0]):
        if store.overflow[u] != 0:
            break
        counts = cast_cluster(u, serial0, root, ci, tree, light, tris, store, m, umbra, split, small_split,
                              cluster_split, counts)
    r = tree.unit_nodes[u]
    for k in range(r[1] - 1, r[0] - 1, -1):
        kids = tree.child[k]
        if kids[0] >= 0:
            for g in range(light.groups):
                store.mask[k, g] = store.mask[k, g] | (store.mask[kids[0], g] & store.mask[kids[1], g])
    for k in range(_N_COUNTERS):
        counters[u, k] = counters[u, k] + counts[k]
