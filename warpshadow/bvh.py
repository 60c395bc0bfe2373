"""Our own BVH over caster boxes, for any-hit segment queries and box gathers, shared by every ray cast.

Why not ``wp.Bvh`` / ``wp.Mesh``: their queries return candidates one call at a time through a
generic iterator, and ``wp.Mesh``'s triangle test is not the shared predicate of ``geom.py``. Here
the traversal is ours, so the primitives are tested in the loop that walks the nodes, in BVH order
(the caster rows are permuted so that each leaf's triangles lie next to each other).

Build: binned SAH (``BINS`` bins per axis, all three axes), one kernel launch per level of the
tree, a thread per node of that level binning and partitioning its primitives in place
(:func:`split_nodes_kernel`); a node whose centroids all fall in one bin is split at its middle.
It replaced a vectorised NumPy build of the same splits: 0.24 s to 0.03 s of CPU on the tree's 32k
triangles, the same node count and depth, the same trace times (one run, bench rows). Since then,
each keeping the trees bit for bit (order, node rows, refs, primitive boxes; city, tree, random sets,
tested against the code replaced): the binary boxes, the greedy collapse's queue and the node rows
in kernels (one thread each for the first two, :func:`binary_boxes_kernel`,
:func:`collapse_greedy_kernel`; the Python queue had cost 13-22 ms of the city's build, NumPy's boxes
twice 8-11); each node's boxes moved with ``perm`` in the split, so a node reads them in a row; the
levels over the caller's threads (raycast's ``threads``); the SAH sweeps skipping empty bins (1.08-1.15x);
the split's choice (bounds, binning, sweeps) a native snippet on the CPU, each bin's box in two
4-wide vectors (:func:`_split_choice`; 1.27-1.75x; CUDA launches the scalar kernel). Casters and
BVH at one thread (one locked run, old and new processes in turn): city 63-79 -> 22-34 ms, tree
61-65 -> 21 ms, a million triangles 3.1-3.3 -> 0.84-0.94 s; then the caster table as a kernel
(``geom.caster_table``: 8.2 -> 0.6 ms on the city, 0.2-0.5 s -> 9-14 ms on a million) and no unpermuted
upload: a cold first call's build (table, casters, BVH; one locked in-process A/B, 1/2 threads) city
36/34 -> 29/26 ms, tree 38/34 -> 31/24 ms. Then each level's ranges in one buffer allocated once and
one recorded launch replayed (a level had uploaded three arrays and packed its arguments anew), and
each bin's min/max stored whole (the compiler's masked store had stalled the next primitive's load of
the same bin): the binary build at one thread 1.11-1.12x (city, tree; in-process A/B). A level costs
0.36-0.4 ms at the top (about 10 ns a primitive) and up to 1.4 ms in the deep levels of 1-3.5k small
nodes; there the SAH sweeps visit only the bins in use, by the bits of a mask each primitive marks
(they had tested all 15 of each axis, a branch each): 1.09-1.13x more at 1 and 2 threads. Not kept:
bins set by their first primitive instead of cleared (a branch a primitive and axis; with the bit
sweeps 0.95-1.06x); before: the children's centroid bounds
found in the parent's partition pass (0.80-0.92x: the partition's extra min/max cost what the pass
saved); the levels' nodes handed to threads as whole subtrees (0.91-0.94x at two threads against
chunked levels: each subtree's Python loop and launches contend for the GIL). Layout:
``WIDTH``-wide nodes (8) collapsed from the binary tree greedily (the largest inner entry opened
first, :func:`_collapse_greedy`), each node's boxes in one row (``NodeBoxes``), so a visit tests all
children from one contiguous load; each entry's slab test takes its near and far planes by the
ray's direction signs, the walk compiled once per octant of the direction so that those planes
sit at constant offsets (:func:`_make_octant_walk`), all entries tested at once in float vectors
on the CPU (:func:`_make_entry_mask`, a native snippet with clang's vector extensions: Warp writes
scalar code; the scalar test under CUDA), as are box gathers (:func:`overlap_mask`).
Leaves list primitives in BVH order, each
with its own box (one 6-float record, ``PrimBox``), tested before the predicate.
Packets (:func:`make_packet_any_hit`): up to 32 segments walk the tree together, each node loaded
once for all of them and each segment slab-tested against its entries in vectors, and in a leaf
each primitive's box tested against 8 of the segments at once (they are stored by column,
:data:`RAY_BLOCK`); a segment
tests exactly the nodes and primitives its own walk would reach, in the same order, up to its
first hit (the same depth-first order, restricted to the nodes it meets). Shafts
(:func:`make_shaft_any_hit`): the same for up to 32 segments from one start, a receiver's soft
samples, their inverse directions kept in the thread rather than in a scratch array.
Refit: the boxes recomputed bottom-up from new caster boxes, the topology kept
(``ShadowPipeline`` between frames).

Measured (bench/raycast.py rows soup and blobs, one-thread CPU time against Embree in the same
run, a shared 2-core machine): 4-wide traced 1.5-2x faster than 2-wide; the sign-picked slab planes
1.3-1.4x faster than min/max of both; per-primitive boxes 1.2-1.4x; leaf sizes 1-8 and 8-32 bins
within the noise (4 and 16 kept; re-measured with vector node tests, packets and shafts: leaf size
3 pays on the soft rows, see ``LEAF_SIZE``, and 32 bins still 1.00-1.01x); visiting the nearest
child first paid nothing for any-hit rays, nor did branch-free pushes. Later (in-process A/B runs,
one thread, bits equal; soup, blobs, city vertices, tree): the walk per octant 1.04-1.29x on hard
rows, even on soft ones; primitive boxes by octant planes 1.03-1.10x; compare-and-select for min/max
1.03-1.14x; greedy collapse 1.01-1.03x;
dropped: 8-wide nodes 0.90-0.97x (the walk alone, two runs), a node's boxes and refs in one
128-byte row 1.00x (two processes in turn), starting each segment from a cut through the tree below
the nodes its thread's sweep meets (4-16 entries: 0.70-0.99x, 1.14x on city vertices soft).
The entries' slab tests in 4-wide vectors (where four scalar tests before any branch had cost
0.90-0.97x): 1.16-1.36x on every BVH-walking row (blobs, soup, tree, city, city vertices; one
thread, interleaved in one locked run, bits equal), even on cornell, whose rays use lists. With
the vectors, 8-wide nodes against 4-wide (two processes in turn, one locked run each): blobs,
city vertices soft, tree soft and soup 1.08-1.17x, city vertices hard 0.89-1.13x (noise), city
hard 0.85-0.96x (its lists' gathers), cornell and city soft within the noise. Packets of a hard
group's 32 segments (raycast): city vertices hard 1.19x, soup hard 1.12-1.22x, tree hard 1.05x.
A packet's primitive boxes by the signs' planes and compare-and-select (:func:`_prim_met`, as the
walk's) rather than ``slab_enter`` (both planes, NaN-safe min/max): soup hard 1.29x, tree hard
1.19x, city vertices hard 1.12x, city and cornell hard even (in-process A/B, one thread, two orders).
Shafts of a soft receiver's samples (raycast, in-process A/B, one locked run): blobs soft 188.9 ->
125.6 ms at one thread (Embree 0.59x -> 0.88x), city vertices soft 130.3 -> 101.5 ms. A packet's
primitive boxes against 8 segments at once (:func:`_make_packet_prims`): city vertices hard 1.07x,
soup hard 1.14x, tree hard 1.05x at one thread, 1.08-1.14x at two.
Not kept: a leaf's four primitive boxes in one vector test, loaded from their records (0.91-1.06x);
entries taken nearest first by a sorting network on their entry distances (0.67-0.74x); packets and
shafts prefetching every entry they take before walking any (nodes and leaves: city vertices hard
0.94-1.20x, soup and tree hard 0.94-0.96x, soft rows 0.86-0.96x; nodes alone no gain); a hard
group's packet to a point light walked from the light as a shaft (0.97-1.03x, in-process A/B);
a shaft's primitive boxes against 8 segments at once, as packets do (city vertices soft 1.27-1.33x,
but tree and blobs soft 0.91x; above 8 segments only, blobs 0.95x), and a shaft's inverse
directions by column (tree soft 0.95x, blobs 0.97x: the node tests read three lines, not one).
Near and far planes picked without a branch (packets: loaded from offsets set by the signs, city
vertices hard, soup, tree hard 0.98-1.01x; shafts: the planes less ``p`` indexed by the signs, tree
soft 0.91x, blobs soft 0.97x): where a packet's signs agree the branches are predicted, and the
shafts' indexing went through the stack.
A triangle's two halves' boxes (cut across the middle of its box's longest axis) tested after its
own box, before the predicate: on the tree they turn away 32% of the predicate calls (1.55 of 4.8
a ray), but tree hard 0.78x, tree soft 0.85x, soup 0.75x (in-process A/B, one thread): a missed
predicate call ends early, and costs less than two more box tests and a 48-byte record.

Exactness: the boxes are the casters' boxes padded by the caller (``_Casters`` pads by
``1e-6 * scene.scale``), far above the rounding of the float32 slab test, so traversal may add
candidates but never drops a caster the predicate could accept; the decision is always the
predicate's.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from . import parallel

wp.set_module_options({"enable_backward": False})

__all__ = ["BINS", "PACKET", "RAY_BLOCK", "WIDTH", "BvhNodes", "NodeRefs", "PrimBox", "SegmentBvh", "boxes_overlap",
           "empty_nodes", "bit_count", "leaf_range", "make_any_hit", "make_packet_any_hit", "make_shaft_any_hit",
           "overlap_mask", "morton_order", "incoherent", "put_ray", "spread3"]

#: SAH bins per axis.
BINS = 16
#: Children per node (4 traced 1.5-2x faster than 2 on the bench's soup and blobs, one run each;
#: with the entries tested in vectors 8 traced faster than 4 on the crowded rows, see above).
WIDTH = 8
#: Primitives per leaf (3 against 4, in-process A/B, one thread: tree soft 1.10-1.21x, blobs soft
#: 1.01-1.02x, hard packets and list rows 0.96-1.08x, noise; 2: soft 1.08-1.12x but hard 0.94-0.97x).
LEAF_SIZE = 3
#: Whether wide nodes are filled greedily (:func:`_collapse_greedy`) rather than two binary levels each.
GREEDY_COLLAPSE = True
#: Whether a leaf tests each primitive's own box before the predicate.
PRIM_BOXES = True
#: Whether a node's entries are slab-tested together in ``WIDTH``-wide vectors (:func:`_make_entry_mask`).
SIMD_ENTRIES = True
#: Deepest traversal stack; a ``w``-wide tree ``d`` levels deep needs at most ``(w - 1) d + 1`` slots.
STACK = 128
#: Binary levels split by SAH; below them nodes are halved by count (never reached on the bench's
#: scenes, 17-20 levels deep), so that a tree over up to 2**24 boxes fits the stack (at most 28 + 22
#: binary levels, 17 wide levels of the fixed 8-wide collapse: 120 slots).
SAH_DEPTH = 28
#: Largest leaf: leaf entries pack ``start * LEAF_PACK + count``.
LEAF_PACK = 16
_EMPTY = -(2**31)
#: Whether the build's splits are chosen by the vector snippet (:func:`_split_choice`) on the CPU.
NATIVE_SPLIT = True
#: Fewest primitives whose build levels are split over threads (below it a launch per chunk costs
#: more than it saves), and a node's fixed cost in the chunks' balance, in primitives.
BUILD_CHUNK = 4096
_NODE_COST = 24
_Stack = wp.types.vector(length=STACK, dtype=wp.int32)
# 1 / d where |d| < 1e-30: finite, so that no 0 * inf makes a NaN. Conservative: along such an axis
# the segment moves far less than the boxes' padding, so it meets a primitive only from well inside
# the padded slab, where both slab values are huge and of opposite signs.
_INV_ZERO = 1.0e30


NodeBoxes = wp.types.vector(length=6 * WIDTH, dtype=wp.float32)
NodeRefs = wp.types.vector(length=WIDTH, dtype=wp.int32)
#: A primitive's own box, ``lo.xyz, hi.xyz``: one record, so that a leaf's boxes are read from one
#: place (two arrays ``lo`` and ``hi`` cost a second cache line per primitive).
PrimBox = wp.types.vector(length=6, dtype=wp.float32)


@wp.struct
class BvhNodes:
    """Nodes of ``WIDTH`` entries, node 0 the root. ``box[node]``: the entries' boxes (padded,
    float32) as ``lo.x[WIDTH], lo.y[WIDTH], lo.z[WIDTH], hi.x[WIDTH], hi.y[WIDTH], hi.z[WIDTH]``,
    one contiguous load per visit; ``ref[node][k]``: ``>= 0`` an inner node, ``< 0`` a leaf
    ``-(start * LEAF_PACK + count) - 1`` over primitives in BVH order, ``_EMPTY`` an unused entry
    (its box inverted, ``lo = +inf, hi = -inf``, so that no test ever enters it)."""

    box: wp.array[NodeBoxes]
    ref: wp.array[NodeRefs]
    pbox: wp.array[PrimBox]  # each primitive's own box, in BVH order


def empty_nodes(device: str = "cpu") -> BvhNodes:
    """A :class:`BvhNodes` with no entries, for kernels that take one and do not walk it."""
    nodes = BvhNodes()
    nodes.pbox = wp.zeros(0, dtype=PrimBox, device=device)
    nodes.box = wp.zeros(0, dtype=NodeBoxes, device=device)
    nodes.ref = wp.zeros(0, dtype=NodeRefs, device=device)
    return nodes


@wp.func
def spread3(v: wp.uint64) -> wp.uint64:
    """The low 21 bits of ``v`` two zero bits apart."""
    v = v & wp.uint64(0x1FFFFF)
    v = (v | (v << wp.uint64(32))) & wp.uint64(0x1F00000000FFFF)
    v = (v | (v << wp.uint64(16))) & wp.uint64(0x1F0000FF0000FF)
    v = (v | (v << wp.uint64(8))) & wp.uint64(0x100F00F00F00F00F)
    v = (v | (v << wp.uint64(4))) & wp.uint64(0x10C30C30C30C30C3)
    return (v | (v << wp.uint64(2))) & wp.uint64(0x1249249249249249)


@wp.kernel(enable_backward=False)
def morton_codes_kernel(points: wp.array[wp.vec3], lo: wp.vec3, scale: wp.vec3, codes: wp.array[wp.int64]):
    i = wp.tid()
    q = wp.cw_mul(points[i] - lo, scale)
    x = wp.uint64(wp.clamp(q[0], 0.0, 2097151.0))
    y = wp.uint64(wp.clamp(q[1], 0.0, 2097151.0))
    z = wp.uint64(wp.clamp(q[2], 0.0, 2097151.0))
    codes[i] = wp.int64(spread3(x) | (spread3(y) << wp.uint64(1)) | (spread3(z) << wp.uint64(2)))


def morton_order(points: np.ndarray, device: str = "cpu") -> np.ndarray:
    """``(N,)`` permutation sorting ``points`` ``(N, 3)`` along a 3D Morton curve (21 bits per axis
    over their box; codes in a kernel, 5x faster than in NumPy here): neighbours in the order are
    neighbours in space."""
    pts = np.asarray(points, np.float32).reshape(-1, 3)
    if len(pts) < 2:
        return np.arange(len(pts))
    lo, hi = pts.min(axis=0).astype(np.float64), pts.max(axis=0).astype(np.float64)
    scale = np.where(hi > lo, 2097151.0 / np.where(hi > lo, hi - lo, 1.0), 0.0)
    codes = wp.empty(len(pts), dtype=wp.int64, device=device)
    wp.launch(morton_codes_kernel, dim=len(pts), inputs=[wp.array(pts, dtype=wp.vec3, device=device), wp.vec3(*lo),
              wp.vec3(*scale)], outputs=[codes], device=device)
    return np.argsort(codes.numpy(), kind="stable")


def incoherent(points: np.ndarray, *, sample: int = 1024, rel: float = 0.15) -> bool:
    """Whether consecutive ``points`` lie far apart: their mean step (over about ``sample`` pairs
    ``(k, k + 1)`` at a fixed stride through the set) is above ``rel`` of the diagonal of those
    pairs' box. Camera rows and mesh-order vertices step a few spacings; a shuffled set steps about
    0.4 of the diagonal (uniform in a cube)."""
    pts = np.asarray(points).reshape(-1, 3)
    n = len(pts)
    if n < 64:
        return False
    stride = max(1, (n - 1) // sample)
    a, b = pts[0:n - 1:stride], pts[1:n:stride]
    # one axis at a time, in float64 (1-D, contiguous): NumPy's reductions along an axis of the (3, K)
    # rows cost about 5x as much here, 4096 pairs by fancy indexing 0.1-0.2 ms of a 4-6 ms call
    # (city vertices hard); this takes about 20 us
    ax = [np.ascontiguousarray(a[:, i], np.float64) for i in range(3)]
    d = [np.ascontiguousarray(b[:, i], np.float64) - ax[i] for i in range(3)]
    diag = np.sqrt(sum((x.max() - x.min()) ** 2 for x in ax))
    return bool(np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).mean() > rel * diag)


_Bins = wp.types.vector(length=3 * BINS, dtype=wp.float32)
_BinCounts = wp.types.vector(length=3 * BINS, dtype=wp.int32)


@wp.func
def _half_area(lo: wp.vec3, hi: wp.vec3) -> float:
    e = wp.max(hi - lo, wp.vec3(0.0))
    return e[0] * e[1] + e[1] * e[2] + e[2] * e[0]


@wp.func
def _split_choice_scalar(lowers: wp.array[wp.vec3], uppers: wp.array[wp.vec3], b: int, e: int, sah: int) -> wp.vec4:
    """The binned-SAH split of the primitives at ``[b, e)``: ``(axis, bin, cmin[axis], scale[axis])``,
    the positions whose centroid bin on ``axis`` is past ``bin`` going right (``axis`` -1: no split;
    ``BINS`` bins of the centroids' extent on each axis, the cheapest of the three, first on ties).
    Warp's scalar code; :func:`_split_choice` is the same on the CPU in vectors."""
    cmin = wp.vec3(1.0e38)
    cmax = wp.vec3(-1.0e38)
    for i in range(b, e):
        c = 0.5 * (lowers[i] + uppers[i])
        cmin = wp.min(cmin, c)
        cmax = wp.max(cmax, c)
    ext = cmax - cmin
    scale = wp.vec3(0.0)
    for a in range(3):
        if ext[a] > 1.0e-30:  # (a smaller extent would overflow the scale: one bin, as a zero one)
            scale[a] = float(BINS) / ext[a]
    count = _BinCounts()
    blx = _Bins(1.0e38)
    bly = _Bins(1.0e38)
    blz = _Bins(1.0e38)
    bhx = _Bins(-1.0e38)
    bhy = _Bins(-1.0e38)
    bhz = _Bins(-1.0e38)
    for i in range(b, e):
        lo = lowers[i]
        hi = uppers[i]
        c = 0.5 * (lo + hi)
        for a in range(3):
            k = a * BINS + wp.min(int((c[a] - cmin[a]) * scale[a]), BINS - 1)
            count[k] += 1
            blx[k] = wp.min(blx[k], lo[0])
            bly[k] = wp.min(bly[k], lo[1])
            blz[k] = wp.min(blz[k], lo[2])
            bhx[k] = wp.max(bhx[k], hi[0])
            bhy[k] = wp.max(bhy[k], hi[1])
            bhz[k] = wp.max(bhz[k], hi[2])
    best_cost = float(1.0e38)
    best_axis = int(-1)
    best_bin = int(0)
    if sah != 0:
        for a in range(3):
            # areas of the right sides, swept from the last bin
            # (an empty bin leaves the swept box as it was: its area is carried, not recomputed; and
            # a split after an empty bin costs what the split after the last used bin before it
            # costs, which comes first and so wins the tie: it is skipped. The same choice, cheaper
            # in the small nodes of the deep levels)
            right_area = _Bins(0.0)
            rlo = wp.vec3(1.0e38)
            rhi = wp.vec3(-1.0e38)
            area = float(0.0)
            for j in range(BINS - 1, 0, -1):
                k = a * BINS + j
                if count[k] > 0:
                    rlo = wp.min(rlo, wp.vec3(blx[k], bly[k], blz[k]))
                    rhi = wp.max(rhi, wp.vec3(bhx[k], bhy[k], bhz[k]))
                    area = _half_area(rlo, rhi)
                right_area[j] = area
            llo = wp.vec3(1.0e38)
            lhi = wp.vec3(-1.0e38)
            n_left = int(0)
            for j in range(BINS - 1):  # split after bin j
                k = a * BINS + j
                if count[k] == 0:
                    continue
                llo = wp.min(llo, wp.vec3(blx[k], bly[k], blz[k]))
                lhi = wp.max(lhi, wp.vec3(bhx[k], bhy[k], bhz[k]))
                n_left += count[k]
                n_right = (e - b) - n_left
                if n_left > 0 and n_right > 0:
                    cost = _half_area(llo, lhi) * float(n_left) + right_area[j + 1] * float(n_right)
                    if cost < best_cost:
                        best_cost = cost
                        best_axis = a
                        best_bin = j
    if best_axis < 0:
        return wp.vec4(-1.0, 0.0, 0.0, 0.0)
    return wp.vec4(float(best_axis), float(best_bin), cmin[best_axis], scale[best_axis])


def _half_area_c(lo: str, hi: str, out: str) -> str:
    """C lines declaring ``out``, the half area of the box ``(lo, hi)`` (two ``f4``), as
    :func:`_half_area`'s operations in its order (an inverted box counts as flat); the split
    choice's two sweeps share it."""
    return (f"f4 d = {hi} - {lo}; f4 z = 0.0f; d = d >= z ? d : z; float u = d[0] * d[1]; float v = d[1] * d[2]; "
            f"float {out} = u + v; v = d[2] * d[0]; {out} = {out} + v;")


def _make_split_choice():
    """``split_choice(lowers, uppers, b, e, sah) -> vec4``: :func:`_split_choice_scalar`'s answer,
    each bin's box held as two 4-wide float vectors on the CPU (clang vector extensions: a
    primitive's bin updated by one min and one max per axis, where Warp's scalar code made six
    reads and writes at a computed index), the same floating-point operations in the same order
    (min and max pick as Warp's, ``a <= b ? a : b``; no contraction), so the same choice. CPU only:
    on CUDA the build launches the kernel of the scalar choice."""
    n = BINS
    snippet = f"""
#if defined(__CUDA_ARCH__)
    return wp::vec4(-1.0f, 0.0f, 0.0f, 0.0f);  // (not launched there: _build_binary takes the scalar kernel)
#else
#pragma clang fp contract(off)
    typedef float f4 __attribute__((ext_vector_type(4)));
    typedef int i4 __attribute__((ext_vector_type(4)));
    const float* L = (const float*)wp::address(lowers, 0);
    const float* H = (const float*)wp::address(uppers, 0);
    f4 big = 1.0e38f, cmin = big, cmax = -big;
    for (int i = b; i < e; ++i) {{
        f4 c = {{L[3 * i] + H[3 * i], L[3 * i + 1] + H[3 * i + 1], L[3 * i + 2] + H[3 * i + 2], 0.0f}};
        c = 0.5f * c;
        cmin = cmin <= c ? cmin : c;
        cmax = cmax >= c ? cmax : c;
    }}
    f4 ext = cmax - cmin;
    float scale[3];
    for (int a = 0; a < 3; ++a) scale[a] = ext[a] > 1.0e-30f ? {float(n)!r}f / ext[a] : 0.0f;
    f4 blo[3 * {n}], bhi[3 * {n}];
    int count[3 * {n}];
    for (int k = 0; k < 3 * {n}; ++k) {{ blo[k] = big; bhi[k] = -big; count[k] = 0; }}
    unsigned int used[3] = {{0u, 0u, 0u}};  // bit j: bin j of the axis holds a primitive
    for (int i = b; i < e; ++i) {{
        f4 lo = {{L[3 * i], L[3 * i + 1], L[3 * i + 2], 0.0f}};
        f4 hi = {{H[3 * i], H[3 * i + 1], H[3 * i + 2], 0.0f}};
        f4 c = 0.5f * (lo + hi);
        for (int a = 0; a < 3; ++a) {{
            int q = (int)((c[a] - cmin[a]) * scale[a]);
            int j = q < {n - 1} ? q : {n - 1};
            int k = a * {n} + j;
            used[a] |= 1u << j;
            count[k] += 1;
            f4 nlo = blo[k] <= lo ? blo[k] : lo, nhi = bhi[k] >= hi ? bhi[k] : hi;
            // stored whole: left to itself the compiler writes only the lanes that change (a masked
            // store), and the next primitive's load of the same bin then waits for it
            __asm__("" : "+x"(nlo), "+x"(nhi));
            blo[k] = nlo;
            bhi[k] = nhi;
        }}
    }}
    float best_cost = 1.0e38f;
    int best_axis = -1, best_bin = 0;
    if (sah != 0) {{
        for (int a = 0; a < 3; ++a) {{
            // the sweeps visit the used bins only, by their bits (an empty bin changes nothing: the
            // right side's area is carried over it, and a split after it is skipped); ra[j] at a used
            // bin j >= 1: the half area of the used bins from j up, as the sweep from the last made it
            float ra[{n}];
            f4 rlo = big, rhi = -big;
            unsigned int mr = used[a] & ~1u;
            while (mr) {{
                int j = 31 - __builtin_clz(mr);
                mr &= ~(1u << j);
                int k = a * {n} + j;
                rlo = rlo <= blo[k] ? rlo : blo[k];
                rhi = rhi >= bhi[k] ? rhi : bhi[k];
                {_half_area_c("rlo", "rhi", "area")}
                ra[j] = area;
            }}
            f4 llo = big, lhi = -big;
            int n_left = 0;
            unsigned int ml = used[a] & {(1 << (n - 1)) - 1}u;  // splits after bins 0 .. BINS - 2
            while (ml) {{
                int j = __builtin_ctz(ml);
                ml &= ml - 1u;
                int k = a * {n} + j;
                llo = llo <= blo[k] ? llo : blo[k];
                lhi = lhi >= bhi[k] ? lhi : bhi[k];
                n_left += count[k];
                int n_right = (e - b) - n_left;
                if (n_left > 0 && n_right > 0) {{
                    {_half_area_c("llo", "lhi", "la")}
                    float cl = la * (float)n_left;
                    // the right side past j: from the lowest used bin above j
                    float cr = ra[__builtin_ctz(used[a] & ~((2u << j) - 1u))] * (float)n_right;
                    float cost = cl + cr;
                    if (cost < best_cost) {{ best_cost = cost; best_axis = a; best_bin = j; }}
                }}
            }}
        }}
    }}
    if (best_axis < 0) return wp::vec4(-1.0f, 0.0f, 0.0f, 0.0f);
    return wp::vec4((float)best_axis, (float)best_bin, cmin[best_axis], scale[best_axis]);
#endif
"""

    @wp.func_native(snippet)
    def split_choice(lowers: wp.array[wp.vec3], uppers: wp.array[wp.vec3], b: int, e: int, sah: int) -> wp.vec4:
        ...

    return split_choice


_split_choice = _make_split_choice()


def _make_split_kernel(native: bool):
    """:func:`split_nodes_kernel`, its choice by :func:`_split_choice` (``native``) or by
    :func:`_split_choice_scalar`."""
    choose = _split_choice if native else _split_choice_scalar

    @wp.kernel(enable_backward=False, module="unique")
    def split_nodes(base: int, ranges: wp.array[wp.vec3i], lowers: wp.array[wp.vec3], uppers: wp.array[wp.vec3],
                    perm: wp.array[wp.int32], mid: wp.array[wp.int32]):
        f = base + wp.tid()
        b = ranges[f][0]
        e = ranges[f][1]
        choice = choose(lowers, uppers, b, e, ranges[f][2])
        best_axis = int(choice[0])
        best_bin = int(choice[1])
        if best_axis < 0:
            mid[f] = b + (e - b) // 2
            return
        # partition: positions whose centroid bin is past best_bin go right
        i = b
        j = e - 1
        while i <= j:
            c = 0.5 * (lowers[i] + uppers[i])
            if wp.min(int((c[best_axis] - choice[2]) * choice[3]), BINS - 1) > best_bin:
                t = perm[i]
                perm[i] = perm[j]
                perm[j] = t
                tl = lowers[i]
                lowers[i] = lowers[j]
                lowers[j] = tl
                th = uppers[i]
                uppers[i] = uppers[j]
                uppers[j] = th
                j -= 1
            else:
                i += 1
        mid[f] = i

    return split_nodes


#: One node per thread over its primitives ``perm[begin:end]`` (``ranges[f]``: begin, end, sah),
#: whose boxes ``lowers``, ``uppers`` lie at the same positions (moved with ``perm``, so that a node
#: reads its boxes in a row rather than from the scattered ``perm`` addresses): the split of
#: :func:`_split_choice` (a node whose centroids all fall in one bin, or whose ``sah`` is 0, is
#: halved by count), the range partitioned in place, the first right position in ``mid``. Nodes
#: from ``base`` (chunked launches).
split_nodes_kernel = _make_split_kernel(True)
_split_nodes_scalar_kernel = _make_split_kernel(False)


def _build_binary(lowers: np.ndarray, uppers: np.ndarray, leaf_size: int, device: str = "cpu",
                  threads: int | None = 1) -> dict:
    """Binary binned-SAH tree, nodes breadth first, one kernel launch per level over every node
    of that level (:func:`split_nodes_kernel`; the NumPy build it replaced took about 10x longer),
    a level of two or more nodes and ``BUILD_CHUNK`` primitives or more cut into chunks of about
    equal primitives over ``threads`` CPU threads (each node's work is its own: the same tree).
    Returns the primitive order and per node its range ``[begin, end)`` of that order, children
    (-1 for a leaf), parent and depth."""
    n = len(lowers)
    lo = wp.array(lowers.astype(np.float32), dtype=wp.vec3, device=device)
    hi = wp.array(uppers.astype(np.float32), dtype=wp.vec3, device=device)
    perm = wp.array(np.arange(n, dtype=np.int32), dtype=wp.int32, device=device)
    kernel = split_nodes_kernel if wp.get_device(device).is_cpu and NATIVE_SPLIT else _split_nodes_scalar_kernel
    # a level's nodes (disjoint, each over more than leaf_size primitives) written into one buffer
    # allocated once, their launch recorded once and replayed: a level's uploads, allocations and
    # argument packing had cost about 0.1 ms of the 0.4-1.4 ms a level takes (city, 20 levels)
    most = n // (leaf_size + 1) + 1
    ranges, mid = wp.empty(most, dtype=wp.vec3i, device=device), wp.empty(most, dtype=wp.int32, device=device)
    cpu = wp.get_device(device).is_cpu
    ranges_np = ranges.numpy() if cpu else np.empty((most, 3), np.int32)
    cmd = wp.launch(kernel, dim=1, inputs=[0, ranges, lo, hi, perm], outputs=[mid], device=device, record_cmd=True)
    begin, end, parent_all, depth_all = [np.array([0])], [np.array([n])], [np.array([-1])], [np.array([0])]
    children = []  # (parent ids, left ids); right ids follow the lefts
    fb, fe, fid, fdepth = np.array([0]), np.array([n]), np.array([0]), np.array([0])
    count = 1
    while len(fb):
        split = fe - fb > leaf_size
        sb, se, sid, sd = fb[split], fe[split], fid[split], fdepth[split]
        if not len(sb):
            break
        k = len(sb)
        ranges_np[:k, 0], ranges_np[:k, 1] = sb, se
        ranges_np[:k, 2] = sd < SAH_DEPTH  # past it, halve by count: the depth stays within the stack
        if not cpu:
            ranges.assign(ranges_np)
        if threads != 1 and k > 1 and n >= BUILD_CHUNK:
            parallel.launch_chunked(kernel, k, inputs=[ranges, lo, hi, perm], outputs=[mid], device=device,
                                    threads=threads, min_chunk=1, chunks_per_thread=2, cost=se - sb + _NODE_COST)
        else:
            cmd.set_dim(k)
            cmd.launch()
        mid_k = mid.numpy()[:k].astype(np.int64)
        ids = count + np.arange(2 * k)
        children.append((sid, ids[:k], ids[k:]))
        count += 2 * k
        fb, fe = np.concatenate([sb, mid_k]), np.concatenate([mid_k, se])
        fid, fdepth = ids, np.concatenate([sd + 1, sd + 1])
        begin.append(fb), end.append(fe), parent_all.append(np.concatenate([sid, sid])), depth_all.append(fdepth)
    left = np.full(count, -1)
    right = np.full(count, -1)
    for sid, lid, rid in children:
        left[sid], right[sid] = lid, rid
    return {"perm": perm.numpy().astype(np.int64), "begin": np.concatenate(begin), "end": np.concatenate(end),
            "left": left, "right": right, "parent": np.concatenate(parent_all), "depth": np.concatenate(depth_all)}


def _half_area_np(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    e = np.maximum(hi - lo, 0.0)
    return e[:, 0] * e[:, 1] + e[:, 1] * e[:, 2] + e[:, 2] * e[:, 0]


@wp.kernel(enable_backward=False)
def binary_boxes_kernel(left: wp.array[wp.int32], right: wp.array[wp.int32], begin: wp.array[wp.int32],
                        end: wp.array[wp.int32], order: wp.array[wp.int32], lowers: wp.array[wp.vec3d],
                        uppers: wp.array[wp.vec3d], lo: wp.array[wp.vec3d], hi: wp.array[wp.vec3d]):
    """One thread: every binary node's box, a leaf's from its primitives ``lowers[order[i]]`` (the
    caller's order), an inner node's from its children's. Nodes are numbered breadth first, so
    every child comes after its parent: one pass from the last node is bottom-up."""
    for x in range(left.shape[0] - 1, -1, -1):
        if left[x] >= 0:
            lo[x] = wp.min(lo[left[x]], lo[right[x]])
            hi[x] = wp.max(hi[left[x]], hi[right[x]])
        else:
            a = lowers[order[begin[x]]]
            b = uppers[order[begin[x]]]
            for i in range(begin[x] + 1, end[x]):
                a = wp.min(a, lowers[order[i]])
                b = wp.max(b, uppers[order[i]])
            lo[x] = a
            hi[x] = b


def _tree_arrays(tree: dict, device: str) -> list:
    """``left, right, begin, end, perm`` of the binary tree as int32 device arrays, made once."""
    if "_dev" not in tree:
        tree["_dev"] = [wp.array(tree[k].astype(np.int32), dtype=wp.int32, device=device)
                        for k in ("left", "right", "begin", "end", "perm")]
    return tree["_dev"]


def _binary_boxes(tree: dict, lowers, uppers, device: str = "cpu") -> tuple[wp.array, wp.array]:
    """Every binary node's box (``(nodes,)`` vec3d arrays ``lo, hi``) from the primitives' float64
    boxes ``(C, 3)`` (NumPy, or vec3d arrays already on ``device``) in the caller's order (``tree["perm"]`` maps BVH positions to them), bottom-up
    in one thread (:func:`binary_boxes_kernel`). Min and max are exact, so the values are those of
    NumPy's ``reduceat`` and a pass per level, which had cost 7-9 ms of the city's build (twice).
    Not kept: the leaves' gathers as a kernel over the call's threads (chunks of 4096 nodes), the
    inner nodes after them in one thread. In the build (1.1-2.7 ms a call there, against 0.4 ms
    called again on the same arrays: cold data and the tree's first upload, not split apart) it gave
    0.81-1.27x at two threads and 0.91-0.97x at one (city, tree; two locked in-process A/Bs);
    called again, 0.70-0.84x."""
    count = len(tree["left"])
    lo = wp.empty(count, dtype=wp.vec3d, device=device)
    hi = wp.empty(count, dtype=wp.vec3d, device=device)
    wp.launch(binary_boxes_kernel, dim=1, inputs=[*_tree_arrays(tree, device), _vec3d(lowers, device),
              _vec3d(uppers, device)], outputs=[lo, hi], device=device)
    return lo, hi


def _vec3d(boxes, device: str) -> wp.array:
    """``(C, 3)`` float64 corners as a vec3d array on ``device`` (as given where it is one already)."""
    return boxes if isinstance(boxes, wp.array) else wp.array(boxes, dtype=wp.vec3d, device=device)


@wp.kernel(enable_backward=False)
def collapse_greedy_kernel(left: wp.array[wp.int32], right: wp.array[wp.int32], area: wp.array[wp.float64],
                           width: int, kept: wp.array[wp.int32], level: wp.array[wp.int32],
                           entries: wp.array2d[wp.int32], count: wp.array[wp.int32]):
    """One thread: :func:`_collapse_greedy`'s wide nodes, breadth first (a queue of binary nodes,
    each made a wide node whose inner entries join the queue in entry order)."""
    kept[0] = 0
    level[0] = 1
    n = int(1)
    i = int(0)
    while i < n:
        x = kept[i]
        ents = NodeRefs()
        ents[0] = left[x]
        ents[1] = right[x]
        ne = int(2)
        while ne < width:
            best = int(-1)
            best_area = wp.float64(-1.0)
            for j in range(ne):  # the first of the largest on ties
                e = ents[j]
                if left[e] >= 0 and area[e] > best_area:
                    best = j
                    best_area = area[e]
            if best < 0:
                break
            e = ents[best]
            for j in range(ne - 1, best, -1):  # the tail moves one right; e's children take its place
                ents[j + 1] = ents[j]
            ents[best] = left[e]
            ents[best + 1] = right[e]
            ne += 1
        for j in range(width):
            if j < ne:
                entries[i, j] = ents[j]
                if left[ents[j]] >= 0:
                    kept[n] = ents[j]
                    level[n] = level[i] + 1
                    n += 1
            else:
                entries[i, j] = -1
        i += 1
    count[0] = n


def _collapse_greedy(tree: dict, width: int, area: np.ndarray, device: str = "cpu") -> dict:
    """``width``-wide nodes from the binary tree, each filled greedily: starting from a binary
    node's two children, the inner entry of largest ``area`` is replaced by its two children until
    ``width`` entries are held or all are leaves (as Embree's wide BVHs are collapsed). Fewer,
    fuller nodes than :func:`_collapse`, which leaves a slot empty wherever a leaf sits one level
    up. Same return as :func:`_collapse`, wide nodes breadth first, plus ``depth``, the most wide
    nodes on a path from the root. In one thread of a kernel (:func:`collapse_greedy_kernel`): the
    same queue in Python had cost 16-34 ms of the city's and the tree's builds."""
    left = tree["left"]
    if left[0] < 0:  # the root is a leaf
        return _collapse(tree, width) | {"depth": 1}
    if not 2 <= width <= WIDTH:
        raise ValueError(f"width must be in [2, {WIDTH}], got {width!r}")
    inner = int(np.count_nonzero(left >= 0))
    dev = _tree_arrays(tree, device)
    kept = wp.empty(inner, dtype=wp.int32, device=device)
    level = wp.empty(inner, dtype=wp.int32, device=device)
    entries = wp.empty((inner, width), dtype=wp.int32, device=device)
    count = wp.empty(1, dtype=wp.int32, device=device)
    wp.launch(collapse_greedy_kernel, dim=1, inputs=[dev[0], dev[1], wp.array(area, dtype=wp.float64, device=device),
              width], outputs=[kept, level, entries, count], device=device)
    n = int(count.numpy()[0])
    return {"kept": kept.numpy()[:n].astype(np.int64), "entries": entries.numpy()[:n].astype(np.int64),
            "depth": int(level.numpy()[:n].max())}


def _collapse(tree: dict, width: int) -> dict:
    """``width``-wide nodes from the binary tree (``width`` a power of two, ``2**j``): the inner
    binary nodes at depths divisible by ``j``, each holding its descendants ``j`` levels down (or
    a leaf met on the way). Returns per wide node ``width`` entries of binary node ids (-1 unused)
    and the binary nodes kept as wide nodes (root first)."""
    left, right, depth = tree["left"], tree["right"], tree["depth"]
    levels = int(width).bit_length() - 1
    kept = np.flatnonzero((left >= 0) & (depth % levels == 0))
    cols = [left[kept], right[kept]]
    for _ in range(levels - 1):
        nxt = []
        for child in cols:
            deep = (child >= 0) & (left[np.maximum(child, 0)] >= 0)
            nxt.append(np.where(deep, left[np.maximum(child, 0)], child))
            nxt.append(np.where(deep, right[np.maximum(child, 0)], -1))
        cols = nxt
    entries = np.stack(cols, 1)
    if not len(kept):  # the root is a leaf
        kept = np.array([0])
        entries = np.full((1, width), -1)
        entries[0, 0] = 0
    return {"kept": kept, "entries": entries}


class SegmentBvh:
    """A BVH over ``C`` boxes for segment queries.

    Args:
        lowers, uppers: ``(C, 3)`` box corners (already padded for rounding).
        leaf_size: most primitives per leaf (1 to 15).
        threads: CPU threads for the build's levels (None: all cores); the tree does not depend on it.

    Attributes:
        order: ``(C,)`` int64, the primitive of each BVH position: leaves index ``order``'s positions,
            so the caller stores its primitives permuted by ``order``.
        nodes: :class:`BvhNodes` for the kernels.
        depth: levels of the binary tree.
    """

    def __init__(self, lowers, uppers, *, leaf_size: int = LEAF_SIZE, device: str = "cpu", threads: int | None = 1):
        width = WIDTH
        if not (1 <= int(leaf_size) < LEAF_PACK):
            raise ValueError(f"leaf_size must be in [1, {LEAF_PACK - 1}], got {leaf_size!r}")
        lowers = np.asarray(lowers, np.float64).reshape(-1, 3)
        uppers = np.asarray(uppers, np.float64).reshape(-1, 3)
        if len(lowers) == 0 or lowers.shape != uppers.shape:
            raise ValueError("need at least one box, and as many lowers as uppers")
        self.width, self.leaf_size, self.device = width, int(leaf_size), device
        self._tree = _build_binary(lowers, uppers, self.leaf_size, device, threads)
        self.order = self._tree["perm"]
        self.depth = int(self._tree["depth"].max()) + 1
        self._wide = None
        lowers, uppers = _vec3d(lowers, device), _vec3d(uppers, device)  # wrapped once: both box passes read them
        boxes = _binary_boxes(self._tree, lowers, uppers, device)
        if GREEDY_COLLAPSE:
            wide = _collapse_greedy(self._tree, width, _half_area_np(boxes[0].numpy(), boxes[1].numpy()), device)
            if (width - 1) * wide["depth"] + 1 <= STACK:  # (a wide node pushes at most width - 1 more)
                self._wide = wide
        if self._wide is None:
            if (width - 1) * (self.depth // (width.bit_length() - 1) + 1) + 1 > STACK:  # log2(width) levels a wide one
                raise ValueError(f"BVH too deep ({self.depth} levels) for the traversal stack")
            self._wide = _collapse(self._tree, width)
        t, w = self._tree, self._wide
        wide_of = np.full(len(t["left"]), -1)
        wide_of[w["kept"]] = np.arange(len(w["kept"]))
        e = w["entries"]
        leaf = t["left"][np.maximum(e, 0)] < 0
        packed = -(t["begin"][np.maximum(e, 0)] * LEAF_PACK + (t["end"] - t["begin"])[np.maximum(e, 0)]) - 1
        ref = np.where(e < 0, _EMPTY, np.where(leaf, packed, wide_of[np.maximum(e, 0)]))
        self._ref = ref.reshape(-1).astype(np.int32)
        self.nodes = BvhNodes()
        self.nodes.ref = wp.array(self._ref.reshape(-1, WIDTH), dtype=NodeRefs, device=device)
        self.nodes.box = wp.empty(len(self._ref) // WIDTH, dtype=NodeBoxes, device=device)
        self.nodes.pbox = wp.empty(len(lowers), dtype=PrimBox, device=device)
        self._entries = wp.array(w["entries"].astype(np.int32), dtype=wp.int32, device=device)
        self._write_boxes(*boxes, lowers, uppers)

    @property
    def num_nodes(self) -> int:
        return len(self._wide["kept"])

    def refit(self, lowers, uppers) -> None:
        """New boxes ``(C, 3)`` (in the caller's primitive order), same topology: node boxes are
        recomputed bottom-up (:func:`_binary_boxes`)."""
        lowers = np.asarray(lowers, np.float64).reshape(-1, 3)
        uppers = np.asarray(uppers, np.float64).reshape(-1, 3)
        lowers, uppers = _vec3d(lowers, self.device), _vec3d(uppers, self.device)
        self._write_boxes(*_binary_boxes(self._tree, lowers, uppers, self.device), lowers, uppers)

    def _write_boxes(self, lo: wp.array, hi: wp.array, lowers: wp.array, uppers: wp.array) -> None:
        """The wide nodes' rows from the binary boxes ``lo, hi`` and the primitives' own boxes, in
        float32 (:func:`node_rows_kernel`; the same values as NumPy's rows, which cost 5-6 ms of
        the city's build)."""
        wp.launch(node_rows_kernel, dim=len(self.nodes.box), inputs=[self._entries, lo, hi], outputs=[self.nodes.box],
                  device=self.device)
        wp.launch(prim_boxes_kernel, dim=len(self.nodes.pbox), inputs=[_tree_arrays(self._tree, self.device)[4],
                  lowers, uppers], outputs=[self.nodes.pbox], device=self.device)


@wp.kernel(enable_backward=False)
def node_rows_kernel(entries: wp.array2d[wp.int32], lo: wp.array[wp.vec3d], hi: wp.array[wp.vec3d],
                     box: wp.array[NodeBoxes]):
    """A wide node's row (:class:`BvhNodes`) from its entries' binary boxes, rounded to float32; an
    unused entry's box inverted."""
    i = wp.tid()
    row = NodeBoxes()
    for k in range(wp.static(WIDTH)):
        e = entries[i, k]
        for a in range(3):
            row[a * WIDTH + k] = wp.inf
            row[(a + 3) * WIDTH + k] = -wp.inf
            if e >= 0:
                row[a * WIDTH + k] = wp.float32(lo[e][a])
                row[(a + 3) * WIDTH + k] = wp.float32(hi[e][a])
    box[i] = row


@wp.kernel(enable_backward=False)
def prim_boxes_kernel(order: wp.array[wp.int32], lowers: wp.array[wp.vec3d], uppers: wp.array[wp.vec3d],
                      pbox: wp.array[PrimBox]):
    """Each BVH position's primitive box, rounded to float32."""
    i = wp.tid()
    a = lowers[order[i]]
    b = uppers[order[i]]
    pbox[i] = PrimBox(wp.float32(a[0]), wp.float32(a[1]), wp.float32(a[2]), wp.float32(b[0]), wp.float32(b[1]),
                      wp.float32(b[2]))


@wp.func
def leaf_range(r: int) -> wp.vec2i:
    """``[begin, end)`` in BVH order of the leaf entry ``r < 0``."""
    packed = -(r + 1)
    start = packed // LEAF_PACK
    return wp.vec2i(start, start + packed % LEAF_PACK)


@wp.func
def boxes_overlap(alo: wp.vec3, ahi: wp.vec3, blo: wp.vec3, bhi: wp.vec3) -> bool:
    return (alo[0] <= bhi[0] and blo[0] <= ahi[0] and alo[1] <= bhi[1] and blo[1] <= ahi[1]
            and alo[2] <= bhi[2] and blo[2] <= ahi[2])


@wp.func
def slab_enter(lo: wp.vec3, hi: wp.vec3, p: wp.vec3, inv: wp.vec3, max_t: float) -> float:
    """Where ``p + t d`` (``inv = 1 / d`` per axis) enters the box within ``[0, max_t]``; -1 where
    it misses."""
    t0 = wp.cw_mul(lo - p, inv)
    t1 = wp.cw_mul(hi - p, inv)
    a = wp.min(t0, t1)
    b = wp.max(t0, t1)
    t_in = wp.max(wp.max(a[0], a[1]), wp.max(a[2], 0.0))
    t_out = wp.min(wp.min(b[0], b[1]), wp.min(b[2], max_t))
    if t_in > t_out:
        return -1.0
    return t_in


@wp.func
def inverse_direction(d: wp.vec3) -> wp.vec3:
    inv = wp.vec3(_INV_ZERO, _INV_ZERO, _INV_ZERO)
    for k in range(3):
        if wp.abs(d[k]) > 1.0e-30:
            inv[k] = 1.0 / d[k]
    return inv


# ``wp.max`` / ``wp.min`` are fmaxf / fminf, which must pass over a NaN: three instructions each.
# The slab values are never NaN (a finite point, a finite nonzero ``inv``, boxes finite or +-inf),
# so a plain compare-and-select, one maxss / minss, gives the same values: 1.03-1.14x on the
# walk (in-process A/B, one thread: soup, blobs, city vertices hard and soft, bits equal).
@wp.func
def _max_fast(a: float, b: float) -> float:
    return wp.where(a > b, a, b)


@wp.func
def _min_fast(a: float, b: float) -> float:
    return wp.where(a < b, a, b)


def _make_entry_mask(octant: int):
    """``mask(box, node, p, inv, max_t) -> int``: bit ``k`` set where the segment meets entry ``k``
    of ``node`` (the same slab values as the scalar test, so the same answers), its ``WIDTH``
    entries tested at once in ``WIDTH``-wide float vectors on the CPU (clang vector extensions: Warp's code
    generator writes scalar code, and the branch per entry kept the compiler from vectorising
    it); the scalar test where the code is compiled for CUDA. Near and far planes at the offsets
    of ``octant``, as in :func:`_make_octant_walk`."""
    w = WIDTH
    nx, ny, nz = (0 if octant & 1 else 3 * w), (w if octant & 2 else 4 * w), (2 * w if octant & 4 else 5 * w)
    fx, fy, fz = 3 * w - nx, 5 * w - ny, 7 * w - nz
    snippet = f"""
#if defined(__CUDA_ARCH__)
    const float* r = (const float*)wp::address(box, node);
    int m = 0;
    for (int k = 0; k < {w}; ++k) {{
        float a = (r[{nx} + k] - p[0]) * inv[0], b = (r[{ny} + k] - p[1]) * inv[1], c = (r[{nz} + k] - p[2]) * inv[2];
        float t_in = fmaxf(fmaxf(a, b), fmaxf(c, 0.0f));
        a = (r[{fx} + k] - p[0]) * inv[0]; b = (r[{fy} + k] - p[1]) * inv[1]; c = (r[{fz} + k] - p[2]) * inv[2];
        float t_out = fminf(fminf(a, b), fminf(c, max_t));
        m |= (t_in <= t_out) << k;
    }}
    return m;
#else
    typedef float fw __attribute__((ext_vector_type({w})));
    typedef int iw __attribute__((ext_vector_type({w})));
    const float* r = (const float*)wp::address(box, node);
    fw lx, ly, lz, hx, hy, hz;
    __builtin_memcpy(&lx, r + {nx}, {4 * w});
    __builtin_memcpy(&ly, r + {ny}, {4 * w});
    __builtin_memcpy(&lz, r + {nz}, {4 * w});
    __builtin_memcpy(&hx, r + {fx}, {4 * w});
    __builtin_memcpy(&hy, r + {fy}, {4 * w});
    __builtin_memcpy(&hz, r + {fz}, {4 * w});
    fw a = (lx - p[0]) * inv[0], b = (ly - p[1]) * inv[1], c = (lz - p[2]) * inv[2];
    fw zero = 0.0f;
    fw t_in = a > b ? a : b;
    fw t_c = c > zero ? c : zero;
    t_in = t_in > t_c ? t_in : t_c;
    a = (hx - p[0]) * inv[0]; b = (hy - p[1]) * inv[1]; c = (hz - p[2]) * inv[2];
    fw far = max_t;
    fw t_out = a < b ? a : b;
    fw t_f = c < far ? c : far;
    t_out = t_out < t_f ? t_out : t_f;
    iw hit = t_in <= t_out;
    return {" | ".join(f"(hit[{k}] & {1 << k})" for k in range(w))};
#endif
"""

    @wp.func_native(snippet)
    def mask(box: wp.array[NodeBoxes], node: int, p: wp.vec3, inv: wp.vec3, max_t: float) -> int:
        ...

    return mask


def _load_boxes(w: int) -> str:
    """C++ for the native snippets below: the ``w`` entries' six box planes of the node row at ``r``
    loaded into ``w``-wide float vectors ``lx .. hz`` (vector types ``fw`` and ``iw`` declared)."""
    return f"""    typedef float fw __attribute__((ext_vector_type({w})));
    typedef int iw __attribute__((ext_vector_type({w})));
    fw lx, ly, lz, hx, hy, hz;
    __builtin_memcpy(&lx, r, {4 * w});
    __builtin_memcpy(&ly, r + {w}, {4 * w});
    __builtin_memcpy(&lz, r + {2 * w}, {4 * w});
    __builtin_memcpy(&hx, r + {3 * w}, {4 * w});
    __builtin_memcpy(&hy, r + {4 * w}, {4 * w});
    __builtin_memcpy(&hz, r + {5 * w}, {4 * w});"""


def _make_overlap_mask():
    """``overlap_mask(box, node, lo, hi) -> int``: bit ``k`` set where entry ``k`` of ``node``
    overlaps the box ``[lo, hi]`` (closed, as :func:`boxes_overlap`; an unused entry's inverted box
    overlaps nothing), all entries at once in ``WIDTH``-wide vectors on the CPU."""
    w = WIDTH
    snippet = f"""
    const float* r = (const float*)wp::address(box, node);
#if defined(__CUDA_ARCH__)
    int m = 0;
    for (int k = 0; k < {w}; ++k)
        m |= (r[k] <= hi[0] && lo[0] <= r[{3 * w} + k] && r[{w} + k] <= hi[1] && lo[1] <= r[{4 * w} + k]
              && r[{2 * w} + k] <= hi[2] && lo[2] <= r[{5 * w} + k]) << k;
    return m;
#else
{_load_boxes(w)}
    iw hit = (lx <= hi[0]) & (hx >= lo[0]) & (ly <= hi[1]) & (hy >= lo[1]) & (lz <= hi[2]) & (hz >= lo[2]);
    return {" | ".join(f"(hit[{k}] & {1 << k})" for k in range(w))};
#endif
"""

    @wp.func_native(snippet)
    def overlap_mask(box: wp.array[NodeBoxes], node: int, lo: wp.vec3, hi: wp.vec3) -> int:
        ...

    return overlap_mask


#: :func:`_make_overlap_mask`'s function.
overlap_mask = _make_overlap_mask()


def _make_octant_walk(prim_test, translucent: bool, octant: int, simd: bool = False):
    """The walk of :func:`make_any_hit` for rays whose direction has the signs of ``octant`` (bit
    ``a`` set: ``d[a] >= 0``), so that each entry's near and far planes sit at constant offsets in
    the node's row: the compiler then reads them straight from the node, where offsets chosen per
    ray made it copy the row and keep 24 offsets per ray."""
    w = WIDTH
    nx, ny, nz = (0 if octant & 1 else 3 * w), (w if octant & 2 else 4 * w), (2 * w if octant & 4 else 5 * w)
    fx, fy, fz = 3 * w - nx, 5 * w - ny, 7 * w - nz
    # the same for a primitive's box, lo.xyz, hi.xyz
    px, py, pz = (0 if octant & 1 else 3), (1 if octant & 2 else 4), (2 if octant & 4 else 5)
    qx, qy, qz = 3 - px, 5 - py, 7 - pz
    vmax, vmin = _max_fast, _min_fast
    entry_mask = _make_entry_mask(octant)

    @wp.func
    def walk(nodes: BvhNodes, p: wp.vec3, s: wp.vec3, inv: wp.vec3, max_t: float, verts: wp.array[wp.vec3],
             normals: wp.array[wp.vec3], depth: wp.array[wp.int64]):
        met = bool(False)
        total = wp.int64(0)
        hit = int(-1)
        stack = _Stack()
        stack[0] = 0
        top = int(1)
        while top > 0:
            top -= 1
            node = stack[top]
            refs = nodes.ref[node]
            if wp.static(simd):
                hits = entry_mask(nodes.box, node, p, inv, max_t)
            else:
                b = nodes.box[node]
            for k in range(wp.static(WIDTH)):
                if wp.static(simd):
                    if (hits >> k) & 1 == 0:
                        continue
                else:
                    t_in = vmax(vmax((b[wp.static(nx) + k] - p[0]) * inv[0], (b[wp.static(ny) + k] - p[1]) * inv[1]),
                                  vmax((b[wp.static(nz) + k] - p[2]) * inv[2], 0.0))
                    t_out = vmin(vmin((b[wp.static(fx) + k] - p[0]) * inv[0], (b[wp.static(fy) + k] - p[1]) * inv[1]),
                                   vmin((b[wp.static(fz) + k] - p[2]) * inv[2], max_t))
                    if t_in > t_out:
                        continue
                r = refs[k]
                if r >= 0:
                    stack[top] = r
                    top += 1
                    continue
                span = leaf_range(r)
                for c in range(span[0], span[1]):
                    if wp.static(PRIM_BOXES):
                        pb = nodes.pbox[c]
                        c_in = vmax(vmax((pb[wp.static(px)] - p[0]) * inv[0], (pb[wp.static(py)] - p[1]) * inv[1]),
                                      vmax((pb[wp.static(pz)] - p[2]) * inv[2], 0.0))
                        c_out = vmin(vmin((pb[wp.static(qx)] - p[0]) * inv[0], (pb[wp.static(qy)] - p[1]) * inv[1]),
                                       vmin((pb[wp.static(qz)] - p[2]) * inv[2], max_t))
                        if c_in > c_out:
                            continue
                    if prim_test(p, s, c, verts, normals):
                        met = True
                        if wp.static(not translucent):
                            return met, total, c
                        if depth[c] < wp.int64(0) or total < wp.int64(0):
                            return met, wp.int64(-1), hit
                        total = total + depth[c]
        return met, total, hit

    return walk


def make_any_hit(prim_test, translucent: bool, simd: bool | None = None):
    """``query(nodes, p, s, d, max_t, verts, normals, depth) -> (met, total, hit)``: walk the BVH along
    ``p + t d``, ``t`` in ``[0, max_t]``, and test each primitive ``c`` of the leaves it reaches
    (whose own box it meets, when ``PRIM_BOXES``) with ``prim_test(p, s, c, verts, normals)``.
    Opaque: stops at the first blocking primitive. Translucent: sums the optical depths
    ``depth[c]`` of all blocking primitives (-1 once an opaque one is met). ``hit``: the blocking
    primitive an opaque query stopped at (for occluder caching), else -1.

    Each entry's slab test takes its near and far planes by the signs of ``d``, so it needs no
    min/max per axis: measured 1.3-1.4x faster than testing both planes (one run, bench soup and
    blobs). The walk is compiled once per octant of ``d`` (:func:`_make_octant_walk`), so that those
    planes sit at constant offsets. Children are not ordered: for any-hit queries ordering by entry
    distance paid nothing measurable."""
    simd = SIMD_ENTRIES if simd is None else bool(simd)
    w0, w1, w2, w3, w4, w5, w6, w7 = (_make_octant_walk(prim_test, translucent, o, simd) for o in range(8))

    @wp.func
    def query(nodes: BvhNodes, p: wp.vec3, s: wp.vec3, d: wp.vec3, max_t: float, verts: wp.array[wp.vec3],
              normals: wp.array[wp.vec3], depth: wp.array[wp.int64]):
        inv = inverse_direction(d)
        octant = wp.where(inv[0] >= 0.0, 1, 0) + wp.where(inv[1] >= 0.0, 2, 0) + wp.where(inv[2] >= 0.0, 4, 0)
        if octant < 4:
            if octant < 2:
                if octant == 0:
                    return w0(nodes, p, s, inv, max_t, verts, normals, depth)
                return w1(nodes, p, s, inv, max_t, verts, normals, depth)
            if octant == 2:
                return w2(nodes, p, s, inv, max_t, verts, normals, depth)
            return w3(nodes, p, s, inv, max_t, verts, normals, depth)
        if octant < 6:
            if octant == 4:
                return w4(nodes, p, s, inv, max_t, verts, normals, depth)
            return w5(nodes, p, s, inv, max_t, verts, normals, depth)
        if octant == 6:
            return w6(nodes, p, s, inv, max_t, verts, normals, depth)
        return w7(nodes, p, s, inv, max_t, verts, normals, depth)

    return query


#: Most segments in a packet or shaft (one bit each of a ``uint32``).
PACKET = 32
#: A packet's segments (:func:`make_packet_any_hit`) in a flat float32 array, ``RAY_BLOCK`` floats
#: from the packet's ``base`` on, by column: ``x[PACKET], y[PACKET], z[PACKET]`` (the starts), then
#: ``1 / d`` per axis, ``ix[PACKET], iy[PACKET], iz[PACKET]`` (:func:`put_ray` writes one), so that
#: a primitive box is tested against 8 segments at once from contiguous loads (:func:`_packet_prims`).
RAY_BLOCK = 6 * PACKET
NodeMasks = wp.types.vector(length=WIDTH, dtype=wp.uint32)
_MaskStack = wp.types.vector(length=STACK, dtype=wp.uint32)


@wp.func
def put_ray(rays: wp.array[wp.float32], base: int, j: int, p: wp.vec3, inv: wp.vec3):
    """Segment ``j`` of the packet at ``rays[base:base + RAY_BLOCK]``: its start ``p`` and ``1 / d``."""
    rays[base + j] = p[0]
    rays[base + PACKET + j] = p[1]
    rays[base + 2 * PACKET + j] = p[2]
    rays[base + 3 * PACKET + j] = inv[0]
    rays[base + 4 * PACKET + j] = inv[1]
    rays[base + 5 * PACKET + j] = inv[2]


def _make_packet_entries():
    w, n = WIDTH, PACKET
    snippet = f"""
    const float* r = (const float*)wp::address(box, node);
    const float* q = (const float*)wp::address(rays, base);
    wp::vec_t<{w}, wp::uint32> out;
#if defined(__CUDA_ARCH__)
    for (int k = 0; k < {w}; ++k) out.c[k] = 0;
    for (int j = 0; j < {n}; ++j) {{
        if (!((m >> j) & 1u)) continue;
        for (int k = 0; k < {w}; ++k) {{
            float t_in = 0.0f, t_out = max_t;
            for (int a = 0; a < 3; ++a) {{
                float lo = r[a * {w} + k], hi = r[(a + 3) * {w} + k], iv = q[(3 + a) * {n} + j];
                float nr = iv >= 0.0f ? lo : hi, f = iv >= 0.0f ? hi : lo;
                t_in = fmaxf(t_in, (nr - q[a * {n} + j]) * iv);
                t_out = fminf(t_out, (f - q[a * {n} + j]) * iv);
            }}
            if (t_in <= t_out) out.c[k] |= 1u << j;
        }}
    }}
#else
{_load_boxes(w)}
    iw child = 0;
    fw zero = 0.0f, far = max_t;
    unsigned int mm = m;
    while (mm) {{
        int j = __builtin_ctz(mm);
        mm &= mm - 1u;
        float px = q[j], py = q[{n} + j], pz = q[{2 * n} + j];
        float ix = q[{3 * n} + j], iy = q[{4 * n} + j], iz = q[{5 * n} + j];
        fw nx = ix >= 0.0f ? lx : hx, fx = ix >= 0.0f ? hx : lx;
        fw ny = iy >= 0.0f ? ly : hy, fy = iy >= 0.0f ? hy : ly;
        fw nz = iz >= 0.0f ? lz : hz, fz = iz >= 0.0f ? hz : lz;
        fw a = (nx - px) * ix, b = (ny - py) * iy, c = (nz - pz) * iz;
        fw t_in = a > b ? a : b;
        fw t_c = c > zero ? c : zero;
        t_in = t_in > t_c ? t_in : t_c;
        a = (fx - px) * ix; b = (fy - py) * iy; c = (fz - pz) * iz;
        fw t_out = a < b ? a : b;
        fw t_f = c < far ? c : far;
        t_out = t_out < t_f ? t_out : t_f;
        iw hit = t_in <= t_out;
        child |= hit & (int)(1u << j);
    }}
    for (int k = 0; k < {w}; ++k) out.c[k] = (wp::uint32)child[k];
#endif
    return out;
"""

    @wp.func_native(snippet)
    def packet_entries(box: wp.array[NodeBoxes], node: int, rays: wp.array[wp.float32], base: int, m: wp.uint32,
                       max_t: float) -> NodeMasks:
        ...

    return packet_entries


_packet_entries = _make_packet_entries()


def _make_packet_prims():
    """``packet_prims(pbox, c, rays, base, m, max_t) -> uint32``: the bits of ``m`` whose packet
    segments (``rays`` at ``base``, :data:`RAY_BLOCK`) meet the primitive box ``pbox[c]``, 8
    segments at a time in float vectors on the CPU (a group of 8 with no bit in ``m`` skipped), one
    at a time under CUDA. The values, and the order of their max / min, are :func:`_prim_met`'s, so
    the answers are its answers. Against :func:`_prim_met` per segment in the packet's loop (which
    branched on each): city vertices hard 1.07x, soup hard 1.14x, tree hard 1.05x (one thread,
    in-process A/B). The same test in shafts lost on tree and blobs soft (0.91x), not kept."""
    n = PACKET
    snippet = f"""
    const float* b = (const float*)wp::address(pbox, c);
    const float* q = (const float*)wp::address(rays, base);
#if defined(__CUDA_ARCH__)
    wp::uint32 out = 0;
    for (int j = 0; j < {n}; ++j) {{
        if (!((m >> j) & 1u)) continue;
        float ix = q[{3 * n} + j], iy = q[{4 * n} + j], iz = q[{5 * n} + j];
        float ax = (ix >= 0.0f ? b[0] : b[3]) - q[j], ay = (iy >= 0.0f ? b[1] : b[4]) - q[{n} + j];
        float az = (iz >= 0.0f ? b[2] : b[5]) - q[{2 * n} + j];
        float fx = (ix >= 0.0f ? b[3] : b[0]) - q[j], fy = (iy >= 0.0f ? b[4] : b[1]) - q[{n} + j];
        float fz = (iz >= 0.0f ? b[5] : b[2]) - q[{2 * n} + j];
        float t_in = fmaxf(fmaxf(ax * ix, ay * iy), fmaxf(az * iz, 0.0f));
        float t_out = fminf(fminf(fx * ix, fy * iy), fminf(fz * iz, max_t));
        if (t_in <= t_out) out |= 1u << j;
    }}
    return out;
#else
    typedef float f8 __attribute__((ext_vector_type(8)));
    typedef int i8 __attribute__((ext_vector_type(8)));
    f8 zero = 0.0f, far = max_t;
    f8 lx = b[0], ly = b[1], lz = b[2], hx = b[3], hy = b[4], hz = b[5];
    wp::uint32 out = 0;
    for (int h = 0; h < {n // 8}; ++h) {{
        if (!((m >> (8 * h)) & 0xFFu)) continue;
        f8 px, py, pz, ix, iy, iz;
        __builtin_memcpy(&px, q + 8 * h, 32);
        __builtin_memcpy(&py, q + {n} + 8 * h, 32);
        __builtin_memcpy(&pz, q + {2 * n} + 8 * h, 32);
        __builtin_memcpy(&ix, q + {3 * n} + 8 * h, 32);
        __builtin_memcpy(&iy, q + {4 * n} + 8 * h, 32);
        __builtin_memcpy(&iz, q + {5 * n} + 8 * h, 32);
        f8 u = ((ix >= zero ? lx : hx) - px) * ix, v = ((iy >= zero ? ly : hy) - py) * iy;
        f8 w = ((iz >= zero ? lz : hz) - pz) * iz;
        f8 t_in = u > v ? u : v;
        f8 t_c = w > zero ? w : zero;
        t_in = t_in > t_c ? t_in : t_c;
        u = ((ix >= zero ? hx : lx) - px) * ix; v = ((iy >= zero ? hy : ly) - py) * iy;
        w = ((iz >= zero ? hz : lz) - pz) * iz;
        f8 t_out = u < v ? u : v;
        f8 t_f = w < far ? w : far;
        t_out = t_out < t_f ? t_out : t_f;
        i8 hit = t_in <= t_out;
        wp::uint32 bits = (hit[0] & 1) | (hit[1] & 2) | (hit[2] & 4) | (hit[3] & 8) | (hit[4] & 16) | (hit[5] & 32)
                          | (hit[6] & 64) | (hit[7] & 128);
        out |= bits << (8 * h);
    }}
    return out & m;
#endif
"""

    @wp.func_native(snippet)
    def packet_prims(pbox: wp.array[PrimBox], c: int, rays: wp.array[wp.float32], base: int, m: wp.uint32,
                     max_t: float) -> wp.uint32:
        ...

    return packet_prims


_packet_prims = _make_packet_prims()


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return __ffs(x) - 1;
#else
    return __builtin_ctz(x);
#endif
""")
def lowest_bit(x: wp.uint32) -> int:
    """The index of the lowest set bit of ``x != 0``."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return __ffsll((long long)x) - 1;
#else
    return __builtin_ctzll(x);
#endif
""")
def lowest_bit64(x: wp.uint64) -> int:
    """The index of the lowest set bit of ``x != 0`` (one instruction; AFSM's and HPC's masks)."""
    ...


@wp.func
def _prim_met(pb: PrimBox, p: wp.vec3, ix: float, iy: float, iz: float, max_t: float) -> bool:
    """Whether ``p + t d`` (``1 / d`` per axis) meets the primitive box ``pb`` for some ``t`` in
    ``[0, max_t]``: the walk's test (near and far planes by the signs, compare-and-select)."""
    c_in = _max_fast(_max_fast((wp.where(ix >= 0.0, pb[0], pb[3]) - p[0]) * ix,
                               (wp.where(iy >= 0.0, pb[1], pb[4]) - p[1]) * iy),
                     _max_fast((wp.where(iz >= 0.0, pb[2], pb[5]) - p[2]) * iz, 0.0))
    c_out = _min_fast(_min_fast((wp.where(ix >= 0.0, pb[3], pb[0]) - p[0]) * ix,
                                (wp.where(iy >= 0.0, pb[4], pb[1]) - p[1]) * iy),
                      _min_fast((wp.where(iz >= 0.0, pb[5], pb[2]) - p[2]) * iz, max_t))
    return c_in <= c_out


def make_packet_any_hit(prim_test):
    """``packet(nodes, rays, base, count, s, max_t, verts, normals) -> uint32``: whether each of
    up to ``PACKET`` opaque segments ``j`` (start and ``1 / d`` in ``rays`` at ``base``, see
    :data:`RAY_BLOCK`; ``t`` in ``[0, max_t]``) towards ``s`` meets a primitive that ``prim_test(p, s, c,
    verts, normals)`` accepts, bit ``j``. The packet walks the tree once: a node is loaded once
    for all its segments, each of which is slab-tested against its entries
    (``_packet_entries``), and a child is taken with the segments that meet it; in a leaf each
    primitive's box is tested against its segments 8 at a time (``_packet_prims``), and only those
    that meet it call ``prim_test``. So every segment tests exactly the nodes and primitives its own
    walk would reach before its first hit (a blocked segment leaves the packet)."""

    @wp.func
    def packet(nodes: BvhNodes, rays: wp.array[wp.float32], base: int, count: int, s: wp.vec3, max_t: float,
               verts: wp.array[wp.vec3], normals: wp.array[wp.vec3]) -> wp.uint32:
        done = wp.uint32(0)
        sn = _Stack()
        sm = _MaskStack()
        sn[0] = 0
        sm[0] = ~wp.uint32(0) >> wp.uint32(32 - count)
        top = int(1)
        while top > 0:
            top -= 1
            node = sn[top]
            m = sm[top] & ~done
            if m == wp.uint32(0):
                continue
            child = _packet_entries(nodes.box, node, rays, base, m, max_t)
            refs = nodes.ref[node]
            for k in range(wp.static(WIDTH)):
                cm = child[k]
                if cm == wp.uint32(0):
                    continue
                r = refs[k]
                if r >= 0:
                    sn[top] = r
                    sm[top] = cm
                    top += 1
                    continue
                span = leaf_range(r)
                for c in range(span[0], span[1]):
                    left = cm & ~done
                    if left == wp.uint32(0):
                        break
                    left = _packet_prims(nodes.pbox, c, rays, base, left, max_t)
                    while left != wp.uint32(0):
                        j = lowest_bit(left)
                        left = left & (left - wp.uint32(1))
                        p = wp.vec3(rays[base + j], rays[base + PACKET + j], rays[base + 2 * PACKET + j])
                        if prim_test(p, s, c, verts, normals):
                            done = done | (wp.uint32(1) << wp.uint32(j))
        return done

    return packet


#: The length of a shaft's inverse directions (:func:`make_shaft_any_hit`): ``1 / d`` of segment
#: ``j`` at ``3 j .. 3 j + 2``, in a fixed-size array on the walking thread's stack (``wp.empty``),
#: not in a scratch array (one per receiver would cost 12 bytes a ray, 150 MB on the city's soft
#: row). ``_shaft_entries`` takes it as an array, so a node visit passes an array header (its data
#: pointer, shape and strides), not the floats: as a 384-byte
#: vector it was copied onto the stack at every node visit. Soft rows, new / old over three locked
#: in-process A/Bs (1 / 2 threads): blobs 0.96-1.08x / 0.99-1.03x, tree 1.01-1.03x / 1.04-1.06x,
#: city vertices 0.96-1.00x / 1.01-1.02x: within the runs' spread except the tree at two threads.
SHAFT_INV = 3 * PACKET


def _make_shaft_entries():
    """``shaft_entries(box, node, p, inv, m, max_t) -> NodeMasks``: as ``_packet_entries``, for
    segments sharing their start ``p`` (``inv``: :data:`SHAFT_INV` floats). Each entry's planes less ``p``
    are computed once a node for all segments: the same subtraction each segment's own slab test
    makes, so the same values, then multiplied by each segment's ``1 / d``."""
    w = WIDTH
    snippet = f"""
    const float* r = (const float*)wp::address(box, node);
    const float* iv3 = (const float*)wp::address(inv, 0);
    wp::vec_t<{w}, wp::uint32> out;
#if defined(__CUDA_ARCH__)
    for (int k = 0; k < {w}; ++k) out.c[k] = 0;
    for (int j = 0; j < 32; ++j) {{
        if (!((m >> j) & 1u)) continue;
        for (int k = 0; k < {w}; ++k) {{
            float t_in = 0.0f, t_out = max_t;
            for (int a = 0; a < 3; ++a) {{
                float lo = r[a * {w} + k], hi = r[(a + 3) * {w} + k], iv = iv3[3 * j + a];
                float n = iv >= 0.0f ? lo : hi, f = iv >= 0.0f ? hi : lo;
                t_in = fmaxf(t_in, (n - p[a]) * iv);
                t_out = fminf(t_out, (f - p[a]) * iv);
            }}
            if (t_in <= t_out) out.c[k] |= 1u << j;
        }}
    }}
#else
{_load_boxes(w)}
    fw dlx = lx - p[0], dly = ly - p[1], dlz = lz - p[2];
    fw dhx = hx - p[0], dhy = hy - p[1], dhz = hz - p[2];
    iw child = 0;
    fw zero = 0.0f, far = max_t;
    unsigned int mm = m;
    while (mm) {{
        int j = __builtin_ctz(mm);
        mm &= mm - 1u;
        float ix = iv3[3 * j], iy = iv3[3 * j + 1], iz = iv3[3 * j + 2];
        fw a = (ix >= 0.0f ? dlx : dhx) * ix, b = (iy >= 0.0f ? dly : dhy) * iy, c = (iz >= 0.0f ? dlz : dhz) * iz;
        fw t_in = a > b ? a : b;
        fw t_c = c > zero ? c : zero;
        t_in = t_in > t_c ? t_in : t_c;
        a = (ix >= 0.0f ? dhx : dlx) * ix; b = (iy >= 0.0f ? dhy : dly) * iy; c = (iz >= 0.0f ? dhz : dlz) * iz;
        fw t_out = a < b ? a : b;
        fw t_f = c < far ? c : far;
        t_out = t_out < t_f ? t_out : t_f;
        iw hit = t_in <= t_out;
        child |= hit & (int)(1u << j);
    }}
    for (int k = 0; k < {w}; ++k) out.c[k] = (wp::uint32)child[k];
#endif
    return out;
"""

    @wp.func_native(snippet)
    def shaft_entries(box: wp.array[NodeBoxes], node: int, p: wp.vec3, inv: wp.array[wp.float32], m: wp.uint32,
                      max_t: float) -> NodeMasks:
        ...

    return shaft_entries


_shaft_entries = _make_shaft_entries()


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return __popc(x);
#else
    return __builtin_popcount(x);
#endif
""")
def bit_count(x: wp.uint32) -> int:
    """The number of set bits of ``x``."""
    ...


def make_shaft_any_hit(prim_test):
    """``shaft(nodes, p, ends, first, count, done, verts, normals) -> (uint32, int)``: whether each of up
    to ``PACKET`` opaque segments from the common start ``p`` to ``ends[first + j]`` (``t`` in
    ``[0, 1]``) meets a primitive that ``prim_test(p, ends[first + j], c, verts, normals)``
    accepts, bit ``j``; segments whose bit is set in ``done`` are taken as blocked already and not
    walked; and the last primitive found blocking (-1: none). A receiver's soft samples: they share the start and span a narrow shaft, so they part
    ways late. Like :func:`make_packet_any_hit`, each node is loaded once for all segments that
    reach it, and every segment tests exactly the nodes and primitives its own walk would reach
    before its first hit; the inverse directions live in the thread (:data:`SHAFT_INV`)."""

    @wp.func
    def shaft(nodes: BvhNodes, p: wp.vec3, ends: wp.array[wp.vec3], first: int, count: int, cache: int,
              verts: wp.array[wp.vec3], normals: wp.array[wp.vec3]):
        hit = int(-1)
        done = wp.uint32(0)
        max_t = float(1.0)
        inv = wp.empty(shape=SHAFT_INV, dtype=wp.float32)
        for j in range(count):
            iv = inverse_direction(ends[first + j] - p)
            inv[3 * j] = iv[0]
            inv[3 * j + 1] = iv[1]
            inv[3 * j + 2] = iv[2]
            if cache >= 0:
                if _prim_met(nodes.pbox[cache], p, iv[0], iv[1], iv[2], max_t):
                    if prim_test(p, ends[first + j], cache, verts, normals):
                        done = done | (wp.uint32(1) << wp.uint32(j))
        cached = bit_count(done)
        sn = _Stack()
        sm = _MaskStack()
        sn[0] = 0
        sm[0] = (~wp.uint32(0) >> wp.uint32(32 - count)) & ~done
        top = int(1)
        while top > 0:
            top -= 1
            node = sn[top]
            m = sm[top] & ~done
            if m == wp.uint32(0):
                continue
            child = _shaft_entries(nodes.box, node, p, inv, m, max_t)
            refs = nodes.ref[node]
            for k in range(wp.static(WIDTH)):
                cm = child[k]
                if cm == wp.uint32(0):
                    continue
                r = refs[k]
                if r >= 0:
                    sn[top] = r
                    sm[top] = cm
                    top += 1
                    continue
                span = leaf_range(r)
                for c in range(span[0], span[1]):
                    pb = nodes.pbox[c]
                    left = cm & ~done
                    while left != wp.uint32(0):
                        j = lowest_bit(left)
                        left = left & (left - wp.uint32(1))
                        if not _prim_met(pb, p, inv[3 * j], inv[3 * j + 1], inv[3 * j + 2], max_t):
                            continue
                        if prim_test(p, ends[first + j], c, verts, normals):
                            done = done | (wp.uint32(1) << wp.uint32(j))
                            hit = c
        return done, hit, cached

    return shaft
