"""Hierarchical penumbra casting: soft shadows by casting each triangle into the receivers.

Laine & Aila, "Hierarchical Penumbra Casting", Eurographics 2005 (notes: research/afsm_hpc.md,
section 2). Ray casting asks, per receiver and light sample, which triangle blocks the segment;
HPC asks, per triangle, which (receiver, sample) pairs it blocks. There is no structure over the
triangles: they are streamed in chunks, and memory does not grow with their number.

Hierarchies.

- Receivers: a 3D kd-tree (splits at the highest differing bit of 30-bit Morton codes, tight boxes
  per node). It is cut into work units (disjoint subtrees), a few per thread: each unit takes every
  triangle of a chunk in turn, so no two threads ever write the same word (Warp's CPU atomics are
  plain read-modify-writes) and the result does not depend on the schedule.
- Light samples: three levels, the whole light, groups of 32 consecutive sample indices (one
  ``uint32`` word each; the samples are stratified and Morton-ordered, so a group covers a compact
  patch of the light), and single samples. Each group is bounded by an oriented box in the light's
  frame (8 corners, as thick as the float32 samples are off the light's plane).

Volumes of a triangle ``T`` and a set of light points on one side of its plane, at least
``level`` from it (a group's box clipped there; for one sample, the planes through it; all in
float64, positive inside):

- ``t``, the triangle's plane: the shadow lies on the side away from the points;
- per edge, the *penumbra* plane (the widest of the planes through the edge and a vertex of the
  clipped set: the union of the samples' shadow wedges) and the *umbra* plane (the narrowest:
  their intersection). In the plane across the edge the wedges are nested, so the extremes are at
  vertices of the convex set and found by one ratio per vertex.

A node box is OUT when it lies on the points' side of ``t`` or outside one penumbra plane, IN (all
those samples blocked for every receiver in it) when it lies beyond ``t`` and inside the three
umbra planes, every decision with a margin (``MARGIN_REL`` of the extent) far above the rounding
of the predicate. A group whose samples lie on both sides of ``t`` (a triangle whose plane
crosses the light) is cast as two sets, one per side; samples within ``NEAR_REL`` of the extent
from the plane (or closer than ``HpcConfig.low_fraction`` of their side's farthest) go down one
by one with their own hard shadow volumes, or receiver by receiver where even that cannot cull.

A second OUT test holds for any sample set, whatever side of ``t`` it is on: for a box wholly
farther from the light's plane than the triangle, project the triangle's vertices from the box's
corners onto the light's plane; if the 2D bounds miss the set's rectangle on the light, no segment
from the box to a sample meets the triangle (:func:`proj_out`). It is what culls triangles whose
plane passes through the light (a wall under a sky light), whose penumbra planes are loose.

Traversal per (unit, triangle): the whole light's volumes descend the receiver tree until nodes
hold ``HpcConfig.split_size`` receivers or fewer; a node whose receivers all lie outside them is
dropped, the others take each group's volumes from there; at a leaf the receivers outside the
group's volume are dropped, each sample's hard shadow volume is tested against the box of the
rest (or, with ``DIRECT_RECEIVERS`` or fewer left, skipped), and where it is partial the
predicate of ``geom.py`` decides the receivers one by one. The paper's optimisations: per-node blocked masks (one word per group)
end the descent where the path to a node already blocks every sample it carries
(``hpc/early terminations``); a node passes down which planes it is already inside; group and
sample volumes are built only when a traversal first needs them, once per unit and triangle;
triangles are sorted within each chunk by how much of the light they may cover (projected area
over squared distance to the light's centre, largest first) so that the big occluders fill the
masks early; after each chunk a node's mask takes the AND of its children's.

Bit storage. A node's mask holds the decisions made for the whole node. Per-receiver words exist
only for (leaf, group) pairs where some receiver was found blocked one by one: blocks of one word
per receiver of the leaf, allocated on demand from a pool that each work unit owns a stretch of.
A stretch that runs out flags its unit; the pool grows and the unit casts the chunk again (the
writes only set bits, so doing them twice changes nothing). Fully lit receivers take no storage,
umbrae live in node masks; ``hpc/bit storage bytes`` reports masks, slots and pool (the counters
include the work of re-cast chunks). Why this scheme: it keeps allocation inside the kernels
without atomics, and in soft shadows most receivers are lit or in an umbra. The result is then
expanded into the dense ``(N, ceil(M / 32))`` words every method returns; streaming callers that
cannot hold those should cut the receivers into batches.

Guarantee: exact. ``blocked_bits`` equal :func:`warpshadow.raycast.raycast` with the same samples
bit for bit: every bit set comes from the predicate or from a node strictly inside an umbra, and
every cull is strictly outside every sample's shadow, both with the margin.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterable

import numpy as np
import warp as wp

from . import parallel
from .geom import caster_table, seg_tri_blocked_point, to_f64
from .lights import DiskLight, Light, PointLight, RectLight
from .receivers import Receivers
from .results import ShadowResult
from .scene import Scene
from .trees import group_by_unit, split_nodes, work_units

wp.set_module_options({"enable_backward": False})

__all__ = ["HpcConfig", "hpc"]

#: Margin of every cull and whole-node decision, as a fraction of the extent of the receivers and
#: the light (and of their coordinates' size); the float64 volumes round at about 1e-15 of it.
MARGIN_REL = 1e-8
#: A leaf with at most this many receivers left inside a group's volume tests them directly
#: for each sample, without the sample's own volume.
DIRECT_RECEIVERS = 4
#: Light samples closer than this fraction of the extent to a triangle's plane get no volumes
#: (the planes through them and an edge would round at the margin's scale): the receivers decide.
NEAR_REL = 1e-6
#: Triangles whose normal (twice their area) is at most this fraction of their longest edge
#: squared get no volumes (their planes' directions would round): only the projection test culls
#: them, and the predicate decides.
SLIVER_REL = 1e-9
#: Words of per-receiver bits each work unit's stretch of the pool starts with at least (else a
#: quarter of its receivers' dense words), before it grows 4x at a time.
POOL_START_WORDS = 256
_STACK = 64
_Stack = wp.types.vector(length=_STACK, dtype=wp.int32)
_Known = wp.types.vector(length=_STACK, dtype=wp.uint32)
_Counts = wp.types.vector(length=8, dtype=wp.int64)
_COUNTERS = ("node visits", "volume tests", "bits set", "early terminations", "receiver tests",
             "triangles culled at unit roots", "triangle-unit pairs", "straddling groups")
_FAR = 1.0e300
_HAS_POS, _HAS_NEG, _HAS_NEAR = 1, 2, 4  # which sides of a triangle's plane hold samples


@dataclasses.dataclass(frozen=True)
class HpcConfig:
    """Options of :func:`hpc`.

    Attributes:
        leaf_size: receivers per kd-tree leaf (more only at the depth cap).
        depth_cap: deepest kd-tree level.
        split_size: a node of at most this many receivers takes the light's groups one by one;
            larger nodes are tested against the whole light's volume.
        chunk_size: triangles per streamed chunk.
        units_per_thread: work units per CPU thread (more balance the load, each unit tests
            every triangle of a chunk against its root).
        umbra: whole-node IN decisions from umbra volumes; ``False`` is the strict mode, where
            every blocked bit comes from the predicate (slower, same bits).
        low_fraction: samples of a group closer to the triangle's plane than this fraction of
            the farthest on their side go down one by one; the rest share a penumbra volume that
            they would otherwise widen towards the whole half-space behind the triangle. Default
            0: 0.1 and 0.25 were slower on the city (whose sky disk is cut by many facets' planes)
            and no faster on the Cornell box.
        The defaults: split_size 64 was the fastest of 16, 64 and 256 on the city (1.30 s against
        1.41 s for 256 at 256^2, M = 256, one thread); on the Cornell box 256 is faster (0.25 s
        against 0.28 s at 512^2); leaf_size 16 beat 8 on the city.
    """

    leaf_size: int = 16
    depth_cap: int = 40
    split_size: int = 64
    chunk_size: int = 4096
    units_per_thread: int = 8
    umbra: bool = True
    low_fraction: float = 0.0

    def __post_init__(self):
        for name in ("leaf_size", "split_size", "chunk_size", "units_per_thread"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if not (0.0 <= float(self.low_fraction) < 1.0):
            raise ValueError(f"low_fraction must be in [0, 1), got {self.low_fraction!r}")
        if int(self.depth_cap) != self.depth_cap or not (1 <= self.depth_cap <= _STACK - 4):
            raise ValueError(f"depth_cap must be an integer in [1, {_STACK - 4}], got {self.depth_cap!r}")


# --- device structures ----------------------------------------------------------------------------


@wp.struct
class Volume:
    """A shadow volume of one triangle and a set of light points (see the module docstring).
    ``kind`` 0: the points straddle the triangle's plane, nothing can be culled with it."""

    t: wp.vec4d
    p0: wp.vec4d
    p1: wp.vec4d
    p2: wp.vec4d
    u0: wp.vec4d
    u1: wp.vec4d
    u2: wp.vec4d
    kind: int


@wp.struct
class Tree:
    """The receivers' kd-tree; receivers in tree order; work units and their node ranges."""

    lower: wp.array[wp.vec3]
    upper: wp.array[wp.vec3]
    child: wp.array[wp.vec2i]  # -1 for a leaf
    span: wp.array[wp.vec2i]  # receiver range [begin, end)
    parent: wp.array[wp.int32]
    owner: wp.array[wp.int32]  # work unit of the node, -1 above the units
    positions: wp.array[wp.vec3]
    unit_root: wp.array[wp.int32]
    unit_nodes: wp.array[wp.vec2i]  # the unit's contiguous node range


@wp.struct
class LightSet:
    points: wp.array[wp.vec3]  # the samples, as the predicate takes them
    points64: wp.array[wp.vec3d]
    corners: wp.array[wp.vec3d]  # 8 per group, then 8 for the whole light
    groups: int
    count: int
    low: wp.float64  # HpcConfig.low_fraction
    near: wp.float64  # samples closer than this to a triangle's plane get no volume (NEAR_REL)
    origin: wp.vec3d  # the light's frame: its centre, and rows e1, e2, n (n off the light's plane)
    frame: wp.mat33d
    rects: wp.array[wp.vec4d]  # per group, then the whole light: umin, umax, vmin, vmax in the frame
    thick: wp.float64  # the samples' largest distance from the light's plane (float32 rounding)


@wp.struct
class Tris:
    verts: wp.array[wp.vec3]  # sorted vertices, 3 per triangle (the caster table's rows)
    nhat: wp.array[wp.vec3d]
    status: wp.array[wp.int32]  # 0 never blocks, 1 volumes, 2 sliver: predicate only
    sides: wp.array[wp.int32]  # which sides of the plane hold samples (_HAS_POS, _HAS_NEG, _HAS_NEAR)
    local: wp.array[wp.vec3d]  # the vertices in the light's frame
    hmax: wp.array[wp.float64]  # the triangle's largest height over the light's plane
    pos: wp.array[Volume]  # against the whole light's part on the side of the normal
    neg: wp.array[Volume]  # and on the other side
    count: int


@wp.struct
class Store:
    mask: wp.array2d[wp.uint32]  # (node, group): samples blocked for every receiver below
    slot: wp.array2d[wp.int32]  # (node, group): start of the leaf's block in its unit's stretch, or -1
    pool: wp.array[wp.uint32]
    offset: wp.array[wp.int32]  # per unit: its stretch of the pool
    capacity: wp.array[wp.int32]
    cursor: wp.array[wp.int32]
    overflow: wp.array[wp.int32]
    # per unit, the volumes of the triangle being cast, built on first use (stamp: its serial)
    gstamp: wp.array2d[wp.int32]  # (unit, group)
    gbits: wp.array2d[wp.vec3ui]  # (unit, group): samples beyond the upper side, the lower, near
    gvol: wp.array2d[Volume]  # (unit, 2 * group + side)
    sstamp: wp.array2d[wp.int32]  # (unit, sample)
    svol: wp.array2d[Volume]  # (unit, sample)


# --- volumes --------------------------------------------------------------------------------------


@wp.func
def _range(pl: wp.vec4d, lo: wp.vec3d, hi: wp.vec3d) -> wp.vec2d:
    """Least and greatest value of plane ``pl`` over the box ``[lo, hi]``."""
    half = wp.float64(0.5)
    c = (lo + hi) * half
    h = (hi - lo) * half
    v = pl[0] * c[0] + pl[1] * c[1] + pl[2] * c[2] + pl[3]
    r = wp.abs(pl[0]) * h[0] + wp.abs(pl[1]) * h[1] + wp.abs(pl[2]) * h[2]
    return wp.vec2d(v - r, v + r)


@wp.func
def _plane(n: wp.vec3d, p: wp.vec3d) -> wp.vec4d:
    return wp.vec4d(n[0], n[1], n[2], -wp.dot(n, p))


@wp.func
def _ratio(q: wp.vec3d, u: wp.vec3d, nl: wp.vec3d, r: wp.vec2d) -> wp.vec2d:
    x = wp.dot(q, u) / wp.dot(q, nl)
    return wp.vec2d(wp.min(r[0], x), wp.max(r[1], x))


@wp.func
def _edge_planes(p0: wp.vec3d, p1: wp.vec3d, w: wp.vec3d, nl: wp.vec3d, pts: wp.array[wp.vec3d], first: int,
                 a: wp.vec3d, level: wp.float64):
    """Penumbra and umbra planes through edge ``p0 p1`` (third vertex ``w``, unit normal ``nl``
    towards the points) over the points' part at least ``level`` beyond the triangle's plane (through
    ``a``) of the box with corners ``pts[first:first+8]``: its corners there, and where its edges
    cross that level. In the plane across the edge a point ``(x, y)`` (``x`` towards ``w``, ``y >= level``) gives the
    plane of normal ``u - (x / y) nl``; the largest ratio is the widest wedge behind the triangle,
    the smallest the narrowest, both at vertices of that convex part."""
    d = wp.normalize(p1 - p0)
    u = wp.normalize(wp.cross(nl, d))
    if wp.dot(u, w - p0) < wp.float64(0.0):
        u = -u
    r = wp.vec2d(wp.float64(_FAR), wp.float64(-_FAR))
    for k in range(8):
        pk = pts[first + k]
        yk = wp.dot(nl, pk - a)
        if yk >= level:
            r = _ratio(pk - p0, u, nl, r)
        for axis in range(3):
            k2 = k ^ (1 << axis)
            if k2 > k:
                pk2 = pts[first + k2]
                y2 = wp.dot(nl, pk2 - a)
                if (yk - level) * (y2 - level) < wp.float64(0.0):
                    q = pk + (pk2 - pk) * ((level - yk) / (y2 - yk))
                    r = _ratio(q - p0, u, nl, r)
    one = wp.float64(1.0)
    wide = (u - nl * r[1]) / wp.sqrt(one + r[1] * r[1])
    narrow = (u - nl * r[0]) / wp.sqrt(one + r[0] * r[0])
    return _plane(wide, p0), _plane(narrow, p0)


@wp.func
def build_side(a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, nhat: wp.vec3d, pts: wp.array[wp.vec3d], first: int,
               side: wp.float64, level: wp.float64) -> Volume:
    """The volume of triangle ``a b c`` (unit normal ``nhat``) and the part of the box with corners
    ``pts[first:first+8]`` at least ``level`` on the ``side`` of its plane; ``kind`` 0 when there is
    no such part."""
    vol = Volume()
    vol.kind = 0
    nl = nhat * side
    reach = wp.float64(-_FAR)
    for k in range(first, first + 8):
        reach = wp.max(reach, wp.dot(nl, pts[k] - a))
    if reach < level:
        return vol
    vol.t = _plane(nl, a)
    p0, u0 = _edge_planes(a, b, c, nl, pts, first, a, level)
    p1, u1 = _edge_planes(b, c, a, nl, pts, first, a, level)
    p2, u2 = _edge_planes(a, c, b, nl, pts, first, a, level)
    vol.p0 = p0
    vol.u0 = u0
    vol.p1 = p1
    vol.u1 = u1
    vol.p2 = p2
    vol.u2 = u2
    vol.kind = 1
    return vol


_OUT, _PARTIAL, _IN = 0, 1, 2


@wp.func
def _edge_step(pl: wp.vec4d, bit: int, lo: wp.vec3d, hi: wp.vec3d, inside: int, m: wp.float64) -> wp.vec2i:
    if (inside & bit) != 0:
        return wp.vec2i(_PARTIAL, inside)
    r = _range(pl, lo, hi)
    if r[1] < -m:
        return wp.vec2i(_OUT, inside)
    if r[0] > m:
        return wp.vec2i(_PARTIAL, inside | bit)
    return wp.vec2i(_PARTIAL, inside)


@wp.func
def classify(vol: Volume, lo: wp.vec3d, hi: wp.vec3d, inside: int, m: wp.float64, umbra: int) -> wp.vec2i:
    """(OUT, PARTIAL or IN; the planes the box is inside of: bit 0 the far side of ``t``, bits 1-3
    the penumbra planes). Planes set in ``inside`` on entry are not evaluated again."""
    if (inside & 1) == 0:
        r = _range(vol.t, lo, hi)
        if r[0] > m:
            return wp.vec2i(_OUT, inside)
        if r[1] < -m:
            inside = inside | 1
    s = _edge_step(vol.p0, 2, lo, hi, inside, m)
    if s[0] == _OUT:
        return s
    s = _edge_step(vol.p1, 4, lo, hi, s[1], m)
    if s[0] == _OUT:
        return s
    s = _edge_step(vol.p2, 8, lo, hi, s[1], m)
    if s[0] == _OUT:
        return s
    inside = s[1]
    if inside == 15 and umbra != 0:
        if _range(vol.u0, lo, hi)[0] > m and _range(vol.u1, lo, hi)[0] > m and _range(vol.u2, lo, hi)[0] > m:
            return wp.vec2i(_IN, inside)
    return wp.vec2i(_PARTIAL, inside)


@wp.func
def _popcount(x: wp.uint32) -> int:
    v = x - ((x >> wp.uint32(1)) & wp.uint32(0x55555555))
    v = (v & wp.uint32(0x33333333)) + ((v >> wp.uint32(2)) & wp.uint32(0x33333333))
    v = (v + (v >> wp.uint32(4))) & wp.uint32(0x0F0F0F0F)
    return int((v * wp.uint32(0x01010101)) >> wp.uint32(24))


@wp.func
def _full(light: LightSet, g: int) -> wp.uint32:
    k = wp.min(32, light.count - 32 * g)
    return ~wp.uint32(0) >> wp.uint32(32 - k)


@wp.func
def _box(tree: Tree, node: int):
    return to_f64(tree.lower[node]), to_f64(tree.upper[node])


@wp.func
def _set_mask(store: Store, node: int, g: int, bits: wp.uint32, counts: _Counts) -> _Counts:
    old = store.mask[node, g]
    store.mask[node, g] = old | bits
    counts[2] += wp.int64(_popcount(bits & ~old))
    return counts


# --- casting --------------------------------------------------------------------------------------


@wp.func
def test_receivers(u: int, leaf: int, g: int, j: int, cand: wp.uint64, tree: Tree, light: LightSet, tris: Tris, t: int,
                   store: Store, counts: _Counts) -> _Counts:
    """The predicate for sample ``j`` at the receivers of ``leaf`` not yet known blocked, of those
    in ``cand`` (bit ``k``: the leaf's ``k``-th receiver; receivers past the 64th are always in)."""
    span = tree.span[leaf]
    bit = wp.uint32(1) << wp.uint32(j - 32 * g)
    slot = store.slot[leaf, g]
    base = store.offset[u]
    l = light.points[j]
    v0 = tris.verts[3 * t]
    v1 = tris.verts[3 * t + 1]
    v2 = tris.verts[3 * t + 2]
    for i in range(span[0], span[1]):
        k = i - span[0]
        if k < 64:
            if (cand & (wp.uint64(1) << wp.uint64(k))) == wp.uint64(0):
                continue
        if slot >= 0:
            if (store.pool[base + slot + k] & bit) != wp.uint32(0):
                continue
        counts[4] += wp.int64(1)
        if seg_tri_blocked_point(tree.positions[i], l, v0, v1, v2):
            if slot < 0:
                need = span[1] - span[0]
                cur = store.cursor[u]
                if cur + need > store.capacity[u]:
                    store.overflow[u] = 1
                    return counts
                slot = cur
                store.cursor[u] = cur + need
                store.slot[leaf, g] = slot
            w = base + slot + k
            store.pool[w] = store.pool[w] | bit
            counts[2] += wp.int64(1)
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


@wp.func
def _hsv_edge(p0: wp.vec3d, p1: wp.vec3d, w: wp.vec3d, l: wp.vec3d) -> wp.vec4d:
    """The plane through edge ``p0 p1`` and the point ``l``, unit normal, positive towards ``w``."""
    n = wp.normalize(wp.cross(p1 - p0, l - p0))
    if wp.dot(n, w - p0) < wp.float64(0.0):
        n = -n
    return _plane(n, p0)


@wp.func
def sample_volume(u: int, serial: int, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, t: int, tris: Tris, light: LightSet,
                  store: Store, j: int) -> Volume:
    """Sample ``j``'s hard shadow volume (its umbra planes are its penumbra planes); ``kind`` 0
    (culls nothing) within ``light.near`` of the triangle's plane, where its edge planes would be
    ill-conditioned."""
    if store.sstamp[u, j] == serial:
        return store.svol[u, j]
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
    return vol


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
def proj_out(lo: wp.vec3d, hi: wp.vec3d, t: int, tris: Tris, light: LightSet, rect: wp.vec4d, m: wp.float64) -> bool:
    """Whether no segment from the box ``[lo, hi]`` to a sample inside ``rect`` meets the triangle,
    seen on the light's plane: for a box wholly farther from that plane than the triangle, the
    triangle seen from any point of the box covers a part of the plane inside the 2D bounds of its
    vertices projected from the box's corners (central projection keeps convex hulls, and nothing
    of the triangle reaches the plane through the corner parallel to the light's). False when the
    box is not that far."""
    top = tris.hmax[t] + m
    far = wp.float64(_FAR)
    umin = far
    umax = -far
    vmin = far
    vmax = -far
    for k in range(8):
        p = wp.vec3d(wp.where((k & 1) != 0, hi[0], lo[0]), wp.where((k & 2) != 0, hi[1], lo[1]),
                     wp.where((k & 4) != 0, hi[2], lo[2]))
        q = light.frame * (p - light.origin)
        if q[2] <= top:
            return False
        for i in range(3):
            x = tris.local[3 * t + i]
            d = q[2] - x[2]
            f = q[2] / d
            err = light.thick * wp.length(x - q) / d + m
            pu = q[0] + (x[0] - q[0]) * f
            pv = q[1] + (x[1] - q[1]) * f
            umin = wp.min(umin, pu - err)
            umax = wp.max(umax, pu + err)
            vmin = wp.min(vmin, pv - err)
            vmax = wp.max(vmax, pv + err)
    return umax < rect[0] or umin > rect[1] or vmax < rect[2] or vmin > rect[3]


@wp.func
def _point_out(pl: wp.vec4d, p: wp.vec3d, m: wp.float64) -> bool:
    return pl[0] * p[0] + pl[1] * p[1] + pl[2] * p[2] + pl[3] < -m


@wp.func
def _point_in(vol: Volume, p: wp.vec3d, m: wp.float64) -> bool:
    """Whether ``p`` may lie in ``vol``: beyond its triangle's plane and inside its penumbra planes,
    up to the margin."""
    return not (-vol.t[0] * p[0] - vol.t[1] * p[1] - vol.t[2] * p[2] - vol.t[3] < -m or _point_out(vol.p0, p, m)
                or _point_out(vol.p1, p, m) or _point_out(vol.p2, p, m))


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
              t: int, tree: Tree, light: LightSet, tris: Tris, store: Store, m: wp.float64, umbra: int,
              counts: _Counts) -> _Counts:
    """The samples ``todo`` of group ``g`` against ``leaf``, whose box their penumbra volume ``vol``
    cuts: the receivers outside ``vol`` are dropped first, then each sample's hard shadow volume is
    tested against the box of the rest, and where it is partial the predicate decides them."""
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
    count = wp.min(32, light.count - 32 * g)
    for s in range(count):
        bit = wp.uint32(1) << wp.uint32(s)
        if (todo & bit) == wp.uint32(0):
            continue
        j = 32 * g + s
        if direct:
            counts = test_receivers(u, leaf, g, j, cand, tree, light, tris, t, store, counts)
            continue
        sv = sample_volume(u, serial, a, b, c, t, tris, light, store, j)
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
def cast_sample(u: int, serial: int, node0: int, g: int, j: int, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, t: int, tree: Tree,
                light: LightSet, tris: Tris, store: Store, m: wp.float64, umbra: int, counts: _Counts) -> _Counts:
    """Sample ``j``'s hard shadow volume down the subtree of ``node0``."""
    vol = sample_volume(u, serial, a, b, c, t, tris, light, store, j)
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
        if decision == _PARTIAL:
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
              m: wp.float64, umbra: int, counts: _Counts) -> _Counts:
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
                               counts)
    return counts


@wp.func
def cast_group(u: int, serial: int, node0: int, g: int, known0: wp.uint32, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, t: int,
               tree: Tree, light: LightSet, tris: Tris, store: Store, m: wp.float64, umbra: int,
               counts: _Counts) -> _Counts:
    """Group ``g`` down the subtree of ``node0`` (``known0``: samples blocked on the path to it). Its
    samples are split by the side of the triangle's plane they lie on, each side with its own
    penumbra volume; samples within the margin of the plane go down one by one."""
    lo, hi = _box(tree, node0)
    counts[1] += wp.int64(1)
    if proj_out(lo, hi, t, tris, light, light.rects[g], m):
        return counts
    sides = group_sides(u, serial, g, a, b, c, t, tris, light, store)
    pos = sides[0] & ~known0
    neg = sides[1] & ~known0
    near = sides[2] & ~known0
    if pos != wp.uint32(0) and neg != wp.uint32(0):
        counts[7] += wp.int64(1)
    for s in range(wp.min(32, light.count - 32 * g)):
        if (near & (wp.uint32(1) << wp.uint32(s))) != wp.uint32(0):
            counts = cast_sample(u, serial, node0, g, 32 * g + s, a, b, c, t, tree, light, tris, store, m, umbra,
                                 counts)
    if pos != wp.uint32(0):
        counts = cast_side(u, serial, node0, g, pos, known0, store.gvol[u, 2 * g], a, b, c, t, tree, light, tris,
                           store, m, umbra, counts)
    if neg != wp.uint32(0):
        counts = cast_side(u, serial, node0, g, neg, known0, store.gvol[u, 2 * g + 1], a, b, c, t, tree, light,
                           tris, store, m, umbra, counts)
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
def cast_triangle(u: int, serial: int, root: int, t: int, tree: Tree, light: LightSet, tris: Tris, store: Store, m: wp.float64,
                  umbra: int, split: int, counts: _Counts) -> _Counts:
    """Triangle ``t`` into unit ``u``: the whole light's volumes (one per side of the triangle's
    plane that holds samples) down to nodes of ``split`` receivers, then the groups."""
    a = to_f64(tris.verts[3 * t])
    b = to_f64(tris.verts[3 * t + 1])
    c = to_f64(tris.verts[3 * t + 2])
    sides = tris.sides[t]
    vp = tris.pos[t]
    vn = tris.neg[t]
    cull = tris.status[t] == 1 and (sides & _HAS_NEAR) == 0
    counts[6] += wp.int64(1)
    stack = _Stack()
    planes = _Stack()
    stack[0] = root
    planes[0] = 0
    top = int(1)
    while top > 0:
        top -= 1
        node = stack[top]
        inside = planes[top]
        counts[0] += wp.int64(1)
        lo, hi = _box(tree, node)
        counts[1] += wp.int64(1)
        if proj_out(lo, hi, t, tris, light, light.rects[light.groups], m):
            if node == root:
                counts[5] += wp.int64(1)
            continue
        if cull:
            rp = wp.vec2i(_OUT, 0)
            rn = wp.vec2i(_OUT, 0)
            if (sides & _HAS_POS) != 0:
                counts[1] += wp.int64(1)
                rp = classify(vp, lo, hi, inside & 15, m, umbra)
            if (sides & _HAS_NEG) != 0:
                counts[1] += wp.int64(1)
                rn = classify(vn, lo, hi, inside >> 4, m, umbra)
            if rp[0] == _OUT and rn[0] == _OUT:
                if node == root:
                    counts[5] += wp.int64(1)
                continue
            if (rp[0] == _IN and (sides & _HAS_NEG) == 0) or (rn[0] == _IN and (sides & _HAS_POS) == 0):
                for g in range(light.groups):
                    counts = _set_mask(store, node, g, _full(light, g), counts)
                continue
            inside = rp[1] | (rn[1] << 4)
            kids = tree.child[node]
            span = tree.span[node]
            if kids[0] >= 0 and span[1] - span[0] > split:
                stack[top] = kids[0]
                planes[top] = inside
                stack[top + 1] = kids[1]
                planes[top + 1] = inside
                top += 2
                continue
            counts[1] += wp.int64(span[1] - span[0])
            if not _any_inside(node, tree, vp, vn, sides, m):  # no receiver in the whole light's volumes
                continue
        for g in range(light.groups):
            known = _path_known(node, root, g, tree, store)
            if known == _full(light, g):
                counts[3] += wp.int64(1)
                continue
            counts = cast_group(u, serial, node, g, known, a, b, c, t, tree, light, tris, store, m, umbra, counts)
    return counts


@wp.kernel(enable_backward=False)
def cast_kernel(base: int, unit_list: wp.array[wp.int32], tree: Tree, light: LightSet, tris: Tris, store: Store,
                m: wp.float64, umbra: int, split: int, serial0: int, counters: wp.array2d[wp.int64]):
    """Every triangle of the chunk, in order, into one work unit; then each node of the unit takes
    the AND of its children's masks."""
    u = unit_list[base + wp.tid()]
    root = tree.unit_root[u]
    counts = _Counts()
    for t in range(tris.count):
        if store.overflow[u] != 0:
            break
        if tris.status[t] != 0:
            counts = cast_triangle(u, serial0 + t, root, t, tree, light, tris, store, m, umbra, split, counts)
    r = tree.unit_nodes[u]
    for k in range(r[1] - 1, r[0] - 1, -1):
        kids = tree.child[k]
        if kids[0] >= 0:
            for g in range(light.groups):
                store.mask[k, g] = store.mask[k, g] | (store.mask[kids[0], g] & store.mask[kids[1], g])
    for k in range(8):
        counters[u, k] = counters[u, k] + counts[k]


@wp.kernel(enable_backward=False)
def setup_kernel(base: int, verts: wp.array[wp.vec3], light: LightSet, m: wp.float64, sliver: wp.float64,
                 nhat: wp.array[wp.vec3d], status: wp.array[wp.int32], sides: wp.array[wp.int32],
                 pos: wp.array[Volume], neg: wp.array[Volume], local: wp.array[wp.vec3d], hmax: wp.array[wp.float64]):
    """Per triangle: its unit normal, whether it can block at all, on which sides of its plane the
    samples lie, and its volumes against the whole light."""
    t = base + wp.tid()
    a = to_f64(verts[3 * t])
    b = to_f64(verts[3 * t + 1])
    c = to_f64(verts[3 * t + 2])
    la = light.frame * (a - light.origin)
    lb = light.frame * (b - light.origin)
    lc = light.frame * (c - light.origin)
    local[3 * t] = la
    local[3 * t + 1] = lb
    local[3 * t + 2] = lc
    hmax[t] = wp.max(wp.max(la[2], lb[2]), lc[2])
    n = wp.cross(b - a, c - a)  # the predicate's normal: exactly zero means it never blocks
    ln = wp.length(n)
    empty = Volume()
    empty.kind = 0
    pos[t] = empty
    neg[t] = empty
    sides[t] = 0
    if ln == wp.float64(0.0):
        status[t] = 0
        return
    e = wp.max(wp.max(wp.length(b - a), wp.length(c - b)), wp.length(c - a))
    nh = n / ln
    nhat[t] = nh
    if ln <= sliver * e * e:
        status[t] = 2
        return
    status[t] = 1
    flags = int(0)
    for j in range(light.count):
        v = wp.dot(nh, light.points64[j] - a)
        if v > light.near:
            flags = flags | _HAS_POS
        elif v < -light.near:
            flags = flags | _HAS_NEG
        else:
            flags = flags | _HAS_NEAR
    sides[t] = flags
    first = 8 * light.groups
    if (flags & _HAS_POS) != 0:
        pos[t] = build_side(a, b, c, nh, light.corners, first, wp.float64(1.0), light.near)
    if (flags & _HAS_NEG) != 0:
        neg[t] = build_side(a, b, c, nh, light.corners, first, wp.float64(-1.0), light.near)


@wp.kernel(enable_backward=False)
def resolve_kernel(base: int, tree: Tree, light: LightSet, store: Store, leaf_of: wp.array[wp.int32],
                   ids: wp.array[wp.int32], bits: wp.array2d[wp.uint32], visibility: wp.array[wp.float32]):
    """Per receiver: its leaf's mask (holding its path's, see ``_Storage.push_down``) OR its own block;
    the dense words and the visible fraction."""
    i = base + wp.tid()
    leaf = leaf_of[i]
    first = tree.span[leaf][0]
    blocked = int(0)
    for g in range(light.groups):
        word = store.mask[leaf, g]  # pushed down: the leaf's path's masks
        slot = store.slot[leaf, g]
        if slot >= 0:
            word = word | store.pool[store.offset[tree.owner[leaf]] + slot + i - first]
        bits[ids[i], g] = word
        blocked += _popcount(word)
    visibility[ids[i]] = wp.float32(light.count - blocked) / wp.float32(light.count)  # as raycast


# --- host -----------------------------------------------------------------------------------------


def _light_set(light: Light, samples: int, seed: int, low: float, toward: np.ndarray,
               device: str) -> tuple[LightSet, np.ndarray]:
    """The samples, their groups' boxes and rectangles in the light's frame (for a point light,
    a frame whose normal points ``toward`` the receivers)."""
    if isinstance(light, PointLight):  # spot lights too: the cone limits emission, not visibility
        pts = light.sample_points(1, seed).astype(np.float32)
    elif isinstance(light, (RectLight, DiskLight)):
        pts = light.sample_points(samples, seed).astype(np.float32)
    else:
        raise ValueError(f"hpc takes point, spot, rect and disk lights, not {type(light).__name__} "
                         "(use method='raycast'; 'afsm' for a directional light)")
    m = len(pts)
    groups = -(-m // 32)
    p64 = pts.astype(np.float64)
    if isinstance(light, PointLight):
        center = p64[0]
        n = toward - center
        n = n / np.linalg.norm(n) if np.linalg.norm(n) > 0 else np.array([0.0, 0.0, 1.0])
    else:
        n = np.asarray(light.normal, dtype=np.float64)
        center = np.asarray(light.center, dtype=np.float64)
    e1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    frame = np.stack([e1, np.cross(n, e1), n])
    local = (p64 - center) @ frame.T
    pick = np.array([[(k >> 0) & 1, (k >> 1) & 1, (k >> 2) & 1] for k in range(8)])
    corners, rects = [], []
    tiny = 1e-12 * (1.0 + np.abs(local).max())
    for lo_i, hi_i in [(32 * g, min(m, 32 * g + 32)) for g in range(groups)] + [(0, m)]:
        lo = local[lo_i:hi_i].min(axis=0) - tiny
        hi = local[lo_i:hi_i].max(axis=0) + tiny
        corners.append(center + np.where(pick, hi, lo) @ frame)
        rects.append([lo[0], hi[0], lo[1], hi[1]])
    ls = LightSet()
    ls.points = wp.array(pts, dtype=wp.vec3, device=device)
    ls.points64 = wp.array(p64, dtype=wp.vec3d, device=device)
    ls.corners = wp.array(np.concatenate(corners), dtype=wp.vec3d, device=device)
    ls.groups, ls.count = groups, m
    ls.low = wp.float64(low)
    ls.near = wp.float64(0.0)  # set with the margin, once the extent is known
    ls.origin = wp.vec3d(*center)
    ls.frame = wp.mat33d(*frame.ravel())
    ls.rects = wp.array(np.asarray(rects), dtype=wp.vec4d, device=device)
    ls.thick = wp.float64(float(np.abs(local[:, 2]).max()) + tiny)
    return ls, pts


def _morton3(q: np.ndarray) -> np.ndarray:
    """30-bit Morton codes of ``(N, 3)`` integer cells in ``[0, 1024)``."""

    def spread(v):  # 10 bits to every third of 30
        v = v.astype(np.uint64) & np.uint64(0x3FF)
        v = (v | (v << np.uint64(16))) & np.uint64(0x30000FF)
        v = (v | (v << np.uint64(8))) & np.uint64(0x300F00F)
        v = (v | (v << np.uint64(4))) & np.uint64(0x30C30C3)
        return (v | (v << np.uint64(2))) & np.uint64(0x9249249)

    return (spread(q[:, 0]) << np.uint64(2)) | (spread(q[:, 1]) << np.uint64(1)) | spread(q[:, 2])


class _Receivers:
    """The kd-tree over the receivers, its work units, and per-tree-order receiver ids and leaves."""

    def __init__(self, positions: np.ndarray, config: HpcConfig, threads: int, device: str):
        n = len(positions)
        p = positions.astype(np.float64)
        lo, hi = p.min(axis=0), p.max(axis=0)
        cells = np.clip((p - lo) / np.where(hi > lo, hi - lo, 1.0) * 1024.0, 0, 1023).astype(np.int64)
        keys = _morton3(cells)
        order = np.argsort(keys, kind="stable")
        keys = keys[order]
        nodes = split_nodes(keys, np.array([[0, n]]), config.leaf_size, config.depth_cap)
        units = work_units(nodes, np.zeros(n, np.int64), max(1, config.units_per_thread * threads))
        nodes, units = group_by_unit(nodes, units)
        begin, end, left, right = nodes["begin"], nodes["end"], nodes["left"], nodes["right"]
        sorted_pos = positions[order].astype(np.float32)
        n_nodes = len(begin)
        lower = np.zeros((n_nodes, 3), np.float32)
        upper = np.zeros((n_nodes, 3), np.float32)
        leaves = np.flatnonzero(left < 0)
        lb = begin[leaves]
        srt = np.argsort(lb)
        lower[leaves[srt]] = np.minimum.reduceat(sorted_pos, lb[srt], axis=0)
        upper[leaves[srt]] = np.maximum.reduceat(sorted_pos, lb[srt], axis=0)
        depth = nodes["depth"]
        inner = np.flatnonzero(left >= 0)
        for level in range(int(depth.max(initial=0)), -1, -1):
            k = inner[depth[inner] == level]
            lower[k] = np.minimum(lower[left[k]], lower[right[k]])
            upper[k] = np.maximum(upper[left[k]], upper[right[k]])
        leaf_of = np.repeat(leaves[srt], (end - begin)[leaves[srt]]).astype(np.int32)  # leaves tile [0, n) in order
        owner = np.full(n_nodes, -1, np.int64)
        owner[units[:, 0]] = np.arange(len(units))
        for level in range(1, int(depth.max(initial=0)) + 1):
            k = np.flatnonzero((depth == level) & (owner < 0))
            owner[k] = owner[nodes["parent"][k]]
        first = np.full(len(units), n_nodes, np.int64)
        last = np.zeros(len(units), np.int64)
        mine = owner >= 0
        np.minimum.at(first, owner[mine], np.flatnonzero(mine))
        np.maximum.at(last, owner[mine], np.flatnonzero(mine) + 1)
        self.n_nodes, self.n_units = n_nodes, len(units)
        self.depth, self.parent = depth, nodes["parent"]
        self.unit_receivers = end[units[:, 0]] - begin[units[:, 0]]
        arr = lambda a, dt: wp.array(np.ascontiguousarray(a), dtype=dt, device=device)  # noqa: E731
        tree = Tree()
        tree.lower, tree.upper = arr(lower, wp.vec3), arr(upper, wp.vec3)
        tree.child = arr(np.stack([left, right], 1).astype(np.int32), wp.vec2i)
        tree.span = arr(np.stack([begin, end], 1).astype(np.int32), wp.vec2i)
        tree.parent = arr(nodes["parent"].astype(np.int32), wp.int32)
        tree.owner = arr(owner.astype(np.int32), wp.int32)
        tree.positions = arr(sorted_pos, wp.vec3)
        tree.unit_root = arr(units[:, 0].astype(np.int32), wp.int32)
        tree.unit_nodes = arr(np.stack([first, last], 1).astype(np.int32), wp.vec2i)
        self.tree = tree
        self.leaf_of = arr(leaf_of, wp.int32)
        self.ids = arr(order.astype(np.int32), wp.int32)


class _Storage:
    """Node masks and the on-demand pool of per-receiver blocks (see the module docstring)."""

    def __init__(self, rec: _Receivers, groups: int, samples: int, device: str):
        self.device = device
        self.groups = groups
        self.store = Store()
        u = rec.n_units
        self.store.gstamp = wp.zeros((u, groups), dtype=wp.int32, device=device)
        self.store.gbits = wp.zeros((u, groups), dtype=wp.vec3ui, device=device)
        self.store.gvol = wp.empty((u, 2 * groups), dtype=Volume, device=device)
        self.store.sstamp = wp.zeros((u, samples), dtype=wp.int32, device=device)
        self.store.svol = wp.empty((u, samples), dtype=Volume, device=device)
        self.store.mask = wp.zeros((rec.n_nodes, groups), dtype=wp.uint32, device=device)
        self.store.slot = wp.full((rec.n_nodes, groups), -1, dtype=wp.int32, device=device)
        self.capacity = np.maximum(POOL_START_WORDS, rec.unit_receivers * groups // 4).astype(np.int64)
        self.store.cursor = wp.zeros(rec.n_units, dtype=wp.int32, device=device)
        self.store.overflow = wp.zeros(rec.n_units, dtype=wp.int32, device=device)
        self.grows = 0
        self._place(None)

    def _place(self, old: np.ndarray | None):
        offset = np.concatenate([[0], np.cumsum(self.capacity)[:-1]])
        if offset[-1] + self.capacity[-1] >= 2**31:
            raise MemoryError("hpc: per-receiver bit storage needs more than 2**31 words")
        pool = np.zeros(int(self.capacity.sum()), np.uint32)
        if old is not None:
            used = self.store.cursor.numpy()
            for u, (o_new, o_old) in enumerate(zip(offset, self._offset)):
                pool[o_new:o_new + used[u]] = old[o_old:o_old + used[u]]
        self._offset = offset
        self.store.pool = wp.array(pool, dtype=wp.uint32, device=self.device)
        self.store.offset = wp.array(offset.astype(np.int32), dtype=wp.int32, device=self.device)
        self.store.capacity = wp.array(self.capacity.astype(np.int32), dtype=wp.int32, device=self.device)

    def grow(self) -> np.ndarray:
        """Units whose stretch ran out, after growing their stretches 4x; empty when none did."""
        flags = self.store.overflow.numpy()
        full = np.flatnonzero(flags)
        if len(full):
            self.capacity[full] *= 4
            self._place(self.store.pool.numpy())
            self.store.overflow.zero_()
            self.grows += 1
        return full.astype(np.int32)

    def push_down(self, rec: _Receivers):
        """Every node's mask ORed into its descendants', so that a leaf's mask holds its path's."""
        mask = self.store.mask.numpy()
        for level in range(1, int(rec.depth.max(initial=0)) + 1):
            k = np.flatnonzero(rec.depth == level)
            mask[k] |= mask[rec.parent[k]]
        self.store.mask = wp.array(mask, dtype=wp.uint32, device=self.device)

    def nbytes(self) -> int:
        """Bytes of visibility bits: node masks, block slots and the pool."""
        return 4 * (self.store.mask.size + self.store.slot.size + self.store.pool.size)


def _chunks(source, chunk_size: int) -> Iterable[np.ndarray]:
    """Caster-table rows ``(k, 3, 3)`` float32, sorted as the predicate takes them."""
    if isinstance(source, Scene):
        verts = source.caster_table()[0]
        for i in range(0, len(verts), chunk_size):
            yield verts[i:i + chunk_size]
        return
    if isinstance(source, np.ndarray):
        source = [source]
    for part in source:
        tri = np.asarray(part, dtype=np.float32)
        if tri.ndim != 3 or tri.shape[1:] != (3, 3):
            raise ValueError(f"hpc: triangle chunks must be (k, 3, 3) arrays of vertices, got shape {tri.shape}")
        if not np.isfinite(tri).all():
            raise ValueError("hpc: a triangle chunk holds NaN or infinite vertices")
        for i in range(0, len(tri), chunk_size):
            piece = tri[i:i + chunk_size].reshape(-1, 3)
            yield caster_table(piece, np.arange(len(piece), dtype=np.int64).reshape(-1, 3))[0]


def _occlusion_order(verts: np.ndarray, center: np.ndarray) -> np.ndarray:
    """Largest estimated share of the light first: projected area over squared distance."""
    v = verts.astype(np.float64)
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    d = v.mean(axis=1) - center
    d2 = np.maximum((d * d).sum(axis=1), 1e-300)
    est = np.abs((n * d).sum(axis=1)) / d2**1.5
    return np.argsort(-est, kind="stable")


def hpc(
    casters,
    receivers: Receivers,
    light: Light,
    *,
    samples: int = 64,
    seed: int = 0,
    config: HpcConfig | None = None,
    threads: int | None = None,
    device: str = "cpu",
    progress=None,
) -> ShadowResult:
    """Soft shadows of a rect or disk light (hard ones of a point or spot light) by casting each
    triangle into the receivers.

    Args:
        casters: a :class:`Scene` (opacity 0 or 1 only), or the triangles streamed: an iterable of ``(k, 3, 3)``
            vertex arrays (or one such array), read once, chunk by chunk; memory does not grow with
            their number.
        receivers: ``N`` receiver points, all gathered first (the tree is built over them).
        light: :class:`RectLight` or :class:`DiskLight` (``samples`` samples, the same as every
            soft method's for the same seed), or :class:`PointLight` / :class:`SpotLight` (one).
        samples: light samples ``M`` for area lights.
        seed: sample set, see :meth:`Light.samples`.
        config: :class:`HpcConfig`.
        threads: CPU threads, default all cores; results do not depend on it.
        device: Warp device.
        progress: optional ``callback(done, total)`` over triangles (``total`` is ``None`` when
            the triangles are streamed from an iterator of unknown length).

    Returns:
        :class:`ShadowResult`; for area lights ``blocked_bits`` ``(N, ceil(M / 32))``, equal bit
        for bit to :func:`warpshadow.raycast.raycast` with the same samples.
    """
    if not isinstance(receivers, Receivers):
        raise TypeError(f"receivers must be warpshadow.Receivers, got {type(receivers).__name__}")
    if not isinstance(light, Light):
        raise TypeError(f"light must be a warpshadow light, got {type(light).__name__}")
    if isinstance(casters, Scene) and casters.opacity is not None:
        partial = (casters.opacity > 0.0) & (casters.opacity < 1.0)
        if partial.any():
            raise ValueError(f"hpc gives binary visibility only; {int(partial.sum())} casters of this scene are "
                             "semi-transparent (use method='raycast' or 'afsm')")
    config = config or HpcConfig()
    if not isinstance(config, HpcConfig):
        raise TypeError(f"config must be an HpcConfig, got {type(config).__name__}")
    threads = parallel.default_threads() if threads is None else int(threads)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    wp.load_module(cast_kernel.module, device=device)
    timings["compile"] = time.perf_counter() - t0

    toward = receivers.positions.astype(np.float64).mean(axis=0) if len(receivers) else np.zeros(3)
    lset, pts = _light_set(light, samples, seed, config.low_fraction, toward, device)
    m, groups = lset.count, lset.groups
    n = len(receivers)
    bits = wp.zeros((n, groups), dtype=wp.uint32, device=device)
    visibility = wp.ones(n, dtype=wp.float32, device=device)
    counters = {f"hpc/{name}": 0 for name in _COUNTERS}
    counters.update({"hpc/receivers": n, "hpc/samples": m, "hpc/triangles": 0})
    total = len(casters.caster_ids()) if isinstance(casters, Scene) else (
        len(casters) if isinstance(casters, np.ndarray) else None)
    soft = light.is_area

    def finish():
        return ShadowResult("hpc", visibility.numpy(), bits.numpy() if soft else None, m, timings, counters, config)

    if n == 0:
        for part in _chunks(casters, config.chunk_size):  # still validated, and read once
            counters["hpc/triangles"] += len(part)
        return finish()

    t0 = time.perf_counter()
    pos = receivers.positions
    extent = float(np.linalg.norm(np.ptp(np.vstack([pos, pts]), axis=0)))
    size = float(np.abs(np.vstack([pos, pts])).max())
    if isinstance(casters, Scene):
        extent = max(extent, casters.scale)
    margin = MARGIN_REL * (extent + size) if extent + size > 0 else 1e-30
    lset.near = wp.float64(margin * NEAR_REL / MARGIN_REL)
    rec = _Receivers(pos, config, threads, device)
    storage = _Storage(rec, groups, m, device)
    timings["build"] = time.perf_counter() - t0

    unit_counters = wp.zeros((rec.n_units, len(_COUNTERS)), dtype=wp.int64, device=device)
    all_units = wp.array(np.arange(rec.n_units, dtype=np.int32), dtype=wp.int32, device=device)
    center = pts.astype(np.float64).mean(axis=0)
    timings["setup"], timings["cast"] = 0.0, 0.0
    done = 0
    for part in _chunks(casters, config.chunk_size):
        c = len(part)
        if c == 0:
            continue
        t0 = time.perf_counter()
        part = part[_occlusion_order(part, center)]
        tris = Tris()
        tris.verts = wp.array(np.ascontiguousarray(part.reshape(-1, 3)), dtype=wp.vec3, device=device)
        tris.nhat = wp.zeros(c, dtype=wp.vec3d, device=device)
        tris.status = wp.zeros(c, dtype=wp.int32, device=device)
        tris.sides = wp.zeros(c, dtype=wp.int32, device=device)
        tris.local = wp.zeros(3 * c, dtype=wp.vec3d, device=device)
        tris.hmax = wp.zeros(c, dtype=wp.float64, device=device)
        tris.pos = wp.empty(c, dtype=Volume, device=device)
        tris.neg = wp.empty(c, dtype=Volume, device=device)
        tris.count = c
        parallel.launch_chunked(setup_kernel, c, device=device, threads=threads, min_chunk=1024,
                                inputs=[tris.verts, lset, wp.float64(margin), wp.float64(SLIVER_REL)],
                                outputs=[tris.nhat, tris.status, tris.sides, tris.pos, tris.neg, tris.local, tris.hmax])
        timings["setup"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        units = all_units
        while True:
            parallel.launch_chunked(cast_kernel, units.shape[0], device=device, threads=threads, min_chunk=1,
                                    chunks_per_thread=units.shape[0],  # one unit per launch: units' work is uneven
                                    inputs=[units, rec.tree, lset, tris, storage.store, wp.float64(margin),
                                            int(config.umbra), int(config.split_size), done + 1],
                                    outputs=[unit_counters])
            again = storage.grow()
            if not len(again):
                break
            units = wp.array(again, dtype=wp.int32, device=device)
        timings["cast"] += time.perf_counter() - t0
        done += c
        if progress:
            progress(done, total)
    counters["hpc/triangles"] = done

    t0 = time.perf_counter()
    storage.push_down(rec)
    parallel.launch_chunked(resolve_kernel, n, device=device, threads=threads, min_chunk=4096,
                            inputs=[rec.tree, lset, storage.store, rec.leaf_of, rec.ids], outputs=[bits, visibility])
    timings["resolve"] = time.perf_counter() - t0
    totals = unit_counters.numpy().sum(axis=0)
    counters.update({f"hpc/{name}": int(v) for name, v in zip(_COUNTERS, totals)})
    counters.update({"hpc/nodes": rec.n_nodes, "hpc/work units": rec.n_units,
                     "hpc/bit storage bytes": storage.nbytes(),
                     "hpc/pool words used": int(storage.store.cursor.numpy().sum()),
                     "hpc/dense bit bytes": 4 * n * groups, "hpc/pool grows": storage.grows})
    return finish()
