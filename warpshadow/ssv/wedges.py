"""The edge table, potential silhouette edges with respect to an area light, penumbra wedges.

Depth complexity ``D(x)``, for a point ``x`` of the light, is the number of casters the open
segment from the receiver ``p`` to ``x`` crosses. As ``x`` moves over the light, ``D`` changes
only where the segment sweeps over an edge ``e = (a, b)``, by ``J_e(p) = sum over the triangles
t of e of sign(n_e . (c_t - p))``, with ``n_e = (a - p) x (b - p)`` and ``c_t`` the third corner
of ``t`` (research/ssv.md, section 1.2): +-2 for a closed surface's silhouette, +-1 for an open
edge, any integer for a non-manifold one, 0 for an edge that is no silhouette from ``p``.

Two things break that picture, and both are taken care of here:

- a triangle that meets the light itself changes ``D`` where the sample passes through it, not
  at an edge: such *direct* triangles (any whose box meets the light's, grown by a margin) are
  left out of every edge's sum and tested against every sample by the shared predicate;
- an edge on which ``J`` is 0 from every point of the light is 0 from every receiver whose
  segments reach it too (the segment's two ends lie on opposite sides of each triangle's plane
  through the edge), so only *potential silhouettes* are kept: edges some triangle plane of
  which cuts the light, or whose ``J`` seen from the light's centre is not 0.

A penumbra wedge (the points from which the edge overlaps the light) is given by its front and
back planes (through the edge, touching the light's bounding polygon) where the edge's line
misses that polygon, and a side plane at each end (omitted where the edge points at the light);
a test checks that sampled wedge points lie on the right side of all four. The acceleration
structures do not use them: they bound wedges by the convex hull of two balls
(:func:`hull_of_balls_meets_segment`) or a dilated cone instead: conservative, so a loose bound
costs time, never a wrong answer; each receiver then clips each candidate edge exactly.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import warp as wp

from ..lights import Light

wp.set_module_options({"enable_backward": False})

__all__ = ["EdgeTable", "edge_table", "hull_meets", "hull_of_balls_meets_segment", "hull_quick", "hull_search",
           "light_bounds"]


@dataclasses.dataclass
class EdgeTable:
    """Potential silhouette edges with adjacency.

    Attributes:
        a, b: ``(E, 3)`` float32 end points, ``a`` the one of smaller weld id (a fixed order per
            edge, not a geometric one).
        tri_start: ``(E + 1,)`` CSR offsets into ``third``.
        third: ``(K, 3)`` float32 third corner of each adjacent (non-direct) triangle.
        sil_plane: ``(K, 4)`` float64 plane ``(m, -m . a)`` of each adjacent triangle with
            ``m = (b - a) x (c - a)`` unit: from ``p``, the triangle's sign in ``J`` is
            ``-sign(sil_plane . (p, 1))``.
        tri: ``(K,)`` int32 each adjacent triangle's row in the caster table (``Scene.caster_table``,
            the rows given to :func:`edge_table`).
        direct: ``(Dt, 3, 3)`` float32 the direct triangles, sorted vertices (the predicate's order).
        front_back: ``(E, 2, 4)`` the wedge's front and back planes (zero where the edge's line
            cuts the light's polygon), oriented with the light on their positive side.
        sides: ``(E, 2, 4)`` the side planes through ``a`` and ``b`` (zero where omitted),
            oriented with the wedge on their positive side. Both computed on first use (the
            structures bound wedges otherwise, see the module docstring).
        num_edges_total: edges in the mesh before the potential-silhouette test.
        corners: ``(K, 3)`` the light's bounding corners the wedges touch.
        unit: ``(E,)`` int32, for each edge of an *isolated* triangle (one whose three edges are
            all in the table with no other triangle on them: a soup's) that triangle's row in
            ``unit_tri``, else -1. A receiver may take such a triangle whole (its projection)
            instead of its three edges; ``unit_lead`` ``(E,)`` bool marks the triangle's edge
            of least id, where it is taken.
        unit_tri: ``(U, 3, 3)`` float32 the isolated triangles' corners.
    """

    a: np.ndarray
    b: np.ndarray
    tri_start: np.ndarray
    third: np.ndarray
    sil_plane: np.ndarray
    direct: np.ndarray
    num_edges_total: int
    tri: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int32))
    corners: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    unit: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int32))
    unit_lead: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, bool))
    unit_tri: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3, 3), np.float32))

    @functools.cached_property
    def front_back(self) -> np.ndarray:
        return _front_back(self.a.astype(np.float64), self.b.astype(np.float64), self.corners)

    @functools.cached_property
    def sides(self) -> np.ndarray:
        return _sides(self.a.astype(np.float64), self.b.astype(np.float64), self.corners)

    def __len__(self) -> int:
        return len(self.a)


def light_bounds(light: Light, margin: float) -> tuple[np.ndarray, float, np.ndarray | None]:
    """The light's bounding ball (centre, radius) grown by ``margin``, and its bounding polygon
    (``None`` for a light that is not planar)."""
    if light.is_planar:
        poly = light.polygon().astype(np.float64)
        c = poly.mean(axis=0)
        return c, float(np.linalg.norm(poly - c, axis=1).max()) + margin, poly
    if hasattr(light, "radius"):
        return np.asarray(light.center, np.float64), float(light.radius) + margin, None
    pos = np.asarray(light.hard_sample()[0, :3], np.float64)
    return pos, margin, None


def _planes_cut(planes: np.ndarray, corners: np.ndarray, margin: float) -> np.ndarray:
    """Whether each plane ``(K, 4)`` (unit normals) has corners on both sides, within ``margin``."""
    v = planes[:, :3] @ corners.T + planes[:, 3:4]
    return (_rows_max(v) > -margin) & (_rows_min(v) < margin)


def _rows_max(x: np.ndarray) -> np.ndarray:
    """``x.max(axis=1)`` for few columns, a column at a time (NumPy's reduction over a short
    axis costs several times more at a million rows; the same values)."""
    out = x[:, 0].copy()
    for k in range(1, x.shape[1]):
        np.maximum(out, x[:, k], out=out)
    return out


def _rows_min(x: np.ndarray) -> np.ndarray:
    out = x[:, 0].copy()
    for k in range(1, x.shape[1]):
        np.minimum(out, x[:, k], out=out)
    return out


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``np.cross`` of rows ``(K, 3)``, the same operations in the same order (so the same bits),
    without its copies and broadcasting."""
    out = np.empty(np.broadcast_shapes(u.shape, v.shape), np.result_type(u, v))
    out[:, 0] = u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1]
    out[:, 1] = u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2]
    out[:, 2] = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
    return out


def _compact_ids(ids: np.ndarray) -> np.ndarray:
    """``np.unique(ids, return_inverse=True)[1]``: each id's rank among the distinct ids, by a
    table over the ids' range where that is small (weld ids are), else by sorting."""
    ids = np.asarray(ids).reshape(-1)
    if not len(ids):
        return np.zeros(0, np.int64)
    lo, hi = int(ids.min()), int(ids.max())
    if hi - lo > 4 * len(ids) + 1024:
        return np.unique(ids, return_inverse=True)[1].reshape(-1)
    used = np.zeros(hi - lo + 1, bool)
    used[ids - lo] = True
    rank = np.cumsum(used) - 1
    return rank[ids - lo]


def _stable_order(key: np.ndarray, top: int) -> np.ndarray:
    """``np.argsort(key, kind="stable")`` of int64 ``key`` in ``[0, top]``: Warp's radix sort
    (stable, so the same permutation) over the key's bits only."""
    n = len(key)
    if n < 4096:
        return np.argsort(key, kind="stable")
    keys = wp.empty(2 * n, dtype=wp.int64)
    vals = wp.empty(2 * n, dtype=wp.int32)
    keys.numpy()[:n] = key
    vals.numpy()[:n] = np.arange(n, dtype=np.int32)
    wp.utils.radix_sort_pairs(keys, vals, n, end_bit=max(int(top).bit_length(), 1))
    return vals.numpy()[:n].astype(np.int64)


def weld(points: np.ndarray) -> np.ndarray:
    """``(V,)`` ids of ``points`` ``(V, 3)`` float32, equal exactly where the positions are."""
    pts = np.ascontiguousarray(points, np.float32)
    return np.unique(pts.view(np.dtype((np.void, 12))).reshape(-1), return_inverse=True)[1].reshape(-1)


def edge_table(tris: np.ndarray, light: Light, scale: float, *, vertex_ids: np.ndarray | None = None) -> EdgeTable:
    """The potential silhouette edges of triangles ``tris`` ``(T, 3, 3)`` for an area ``light``.

    Corners are welded by position: ``vertex_ids`` ``(T, 3)``, ids equal exactly where the
    corners' float32 positions are (:func:`weld` of a mesh's points, taken through its index
    buffer: cheaper than welding all ``3 T`` corners, which is what happens without it)."""
    tris = np.asarray(tris, np.float32)
    margin = 1e-6 * max(scale, 1e-30)
    centre, radius, poly = light_bounds(light, margin)
    corners = poly if poly is not None else centre + radius * np.array(
        [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)
    lo, hi = corners.min(0) - margin, corners.max(0) + margin
    direct = np.all(_rows_max(tris) >= lo, axis=1) & np.all(_rows_min(tris) <= hi, axis=1)
    t0 = tris[:, 0].astype(np.float64)
    n = _cross(tris[:, 1].astype(np.float64) - t0, tris[:, 2].astype(np.float64) - t0)
    length = np.linalg.norm(n, axis=1)
    keep = ~direct & (length > 0)  # zero-area triangles block nothing
    direct_tris = np.sort(tris[direct].view([("x", np.float32), ("y", np.float32), ("z", np.float32)]), axis=1)
    direct_tris = direct_tris.view(np.float32).reshape(-1, 3, 3)
    rows_kept = np.flatnonzero(keep)
    tris, t0, n, length = tris[keep], t0[keep], n[keep], length[keep]
    unit = n / length[:, None]
    plane = np.concatenate([unit, -np.einsum("ij,ij->i", unit, t0)[:, None]], 1)
    del t0, n, unit, length  # the million-triangle row's peak memory is this function's

    flat = tris.reshape(-1, 3)
    if vertex_ids is None:
        vid = weld(flat).reshape(-1, 3)
    else:
        vid = _compact_ids(np.asarray(vertex_ids)[keep]).reshape(-1, 3)
    vid = vid.astype(np.int32)
    ea = vid.reshape(-1)
    eb = np.roll(vid, -1, axis=1).reshape(-1)
    lo_id, hi_id = np.minimum(ea, eb), np.maximum(ea, eb)
    width = int(vid.max(initial=0)) + 1
    order = _stable_order(lo_id.astype(np.int64) * width + hi_id, width * width - 1)
    lo_o, hi_o = lo_id[order], hi_id[order]
    new_edge = np.r_[True, (lo_o[1:] != lo_o[:-1]) | (hi_o[1:] != hi_o[:-1])] if len(order) else np.zeros(0, bool)
    first = np.flatnonzero(new_edge)
    counts = np.diff(np.r_[first, len(order)])
    tri_o = (order // 3).astype(np.int32)  # each adjacency row's triangle
    # a triangle's sign in J seen from the light's centre: its own plane's side there, flipped
    # where its winding runs the edge from the larger id to the smaller (research/ssv.md 1.2)
    forward = np.where(ea[order] == lo_o, 1, -1).astype(np.int8)
    del ea, eb, lo_id, hi_id
    start = np.r_[0, np.cumsum(counts)]

    # potential silhouettes: some adjacent plane cuts the light, or J seen from its centre is not 0
    cut = _planes_cut(plane, corners, margin)[tri_o]  # per triangle, then per adjacency
    any_cut = np.add.reduceat(cut.astype(np.int32), start[:-1]) > 0 if len(order) else np.zeros(0, bool)
    at_centre = plane[:, :3] @ centre + plane[:, 3]  # per triangle
    sigma = -forward * np.sign(at_centre[tri_o]).astype(np.int8)
    j_centre = np.add.reduceat(sigma.astype(np.int32), start[:-1]) if len(order) else np.zeros(0)
    del cut, sigma, forward
    live = any_cut | (j_centre != 0)
    sel = np.flatnonzero(live)
    per = counts[sel]
    # the adjacency rows of the kept edges, in order: start of each edge's run plus 0 .. per - 1
    rows = np.repeat(start[sel] - (np.cumsum(per) - per), per) + np.arange(int(per.sum()))
    pts = np.zeros((int(vid.max(initial=-1)) + 1, 3), np.float32)
    pts[vid.reshape(-1)] = flat
    e_lo = pts[lo_o[first[sel]]]
    e_hi = pts[hi_o[first[sel]]]
    opp = np.roll(vid, -2, axis=1).reshape(-1)  # the third corner of each directed edge
    third = pts[opp[order[rows]]]
    a64, b64 = e_lo.astype(np.float64), e_hi.astype(np.float64)
    ea64 = np.repeat(a64, per, axis=0)
    m = _cross(np.repeat(b64, per, axis=0) - ea64, third.astype(np.float64) - ea64)
    m /= np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-300)
    sil = np.concatenate([m, -np.einsum("ij,ij->i", m, ea64)[:, None]], 1)
    unit, lead, unit_tri = _isolated(tri_o[rows], per, tris)
    return EdgeTable(a=e_lo, b=e_hi, tri_start=np.r_[0, np.cumsum(per)].astype(np.int32),
                     third=third, sil_plane=sil, direct=direct_tris, num_edges_total=len(first),
                     tri=rows_kept[tri_o[rows]].astype(np.int32), corners=corners, unit=unit, unit_lead=lead,
                     unit_tri=unit_tri)


def _isolated(adj_tri: np.ndarray, per: np.ndarray, tris: np.ndarray):
    """``(unit, unit_lead, unit_tri)`` of :class:`EdgeTable` from each kept edge's adjacent
    triangles ``adj_tri`` (CSR by ``per``) among ``tris``."""
    e = len(per)
    unit = np.full(e, -1, np.int32)
    lead = np.zeros(e, bool)
    single = np.flatnonzero(per == 1)
    if not len(single):
        return unit, lead, np.zeros((0, 3, 3), np.float32)
    first = np.r_[0, np.cumsum(per)[:-1]]
    t = adj_tri[first[single]]
    whole = np.bincount(t, minlength=len(tris)) == 3  # all three edges kept, each on this triangle only
    rank = np.cumsum(whole) - 1
    on = whole[t]
    unit[single[on]] = rank[t[on]]
    least = np.full(int(whole.sum()), e, np.int64)
    np.minimum.at(least, rank[t[on]], single[on])
    lead[least] = True
    return unit, lead, np.ascontiguousarray(tris[whole], np.float32)



def _sides(a: np.ndarray, b: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Side planes: at ``a``, normal ``m`` with ``m . (b - a) >= 0`` and every light corner on
    ``m . (x - a) <= 0``; then a wedge point ``x + t (q - x)`` (``q`` on the edge, ``t >= 1``) has
    ``m . (p - a) = (1 - t) m . (x - a) + t m . (q - a) >= 0``. The normal is the edge direction
    tilted away from the light just enough (or not at all); none when the edge points at it."""
    out = np.zeros((len(a), 2, 4))
    if not len(a):
        return out
    for slot, (p, q) in enumerate(((a, b), (b, a))):
        d = q - p
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
        rel = corners[None, :, :] - p[:, None, :]  # (E, K, 3)
        along = np.einsum("ekj,ej->ek", rel, d)
        # the corner most ahead along d, and its part across d: tilt d against it
        k = np.argmax(along, axis=1)
        worst = np.take_along_axis(rel, k[:, None, None], 1)[:, 0]
        w_along = np.take_along_axis(along, k[:, None], 1)[:, 0]
        across = worst - w_along[:, None] * d
        la = np.linalg.norm(across, axis=1)
        u = np.divide(across, la[:, None], out=np.zeros_like(across), where=la[:, None] > 0)
        # m = d cos - u sin with tan = along / across puts that corner on the plane
        ang = np.where(w_along > 0, np.arctan2(w_along, np.maximum(la, 1e-300)), 0.0)
        m = d * np.cos(ang)[:, None] - u * np.sin(ang)[:, None]
        m -= 1e-9 * d  # rounding: keep the corners strictly behind
        ok = (np.einsum("ej,ej->e", m, d) > 1e-9) & np.all(np.einsum("ekj,ej->ek", rel, m) <= 1e-12, axis=1)
        out[:, slot, :3] = np.where(ok[:, None], m, 0.0)
        out[:, slot, 3] = np.where(ok, -np.einsum("ej,ej->e", m, p), 0.0)
    return out


def _front_back(a: np.ndarray, b: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """The two planes through each edge's line that touch the light's corners (all corners on one
    side of each); zero where the line cuts the corners' hull (no such pair)."""
    out = np.zeros((len(a), 2, 4))
    if not len(a):
        return out
    d = b - a
    # planes through the line and each corner, oriented so the normal's side holds the corner set's
    # centre; the extreme two in angle about the line bound every corner
    planes = np.cross(d[:, None, :], corners[None, :, :] - a[:, None, :])  # (E, K, 3)
    norm = np.linalg.norm(planes, axis=2, keepdims=True)
    planes = np.divide(planes, norm, out=np.zeros_like(planes), where=norm > 0)
    off = -np.einsum("ekj,ej->ek", planes, a)
    vals = np.einsum("ekj,lj->ekl", planes, corners) + off[..., None]  # corner l against plane k
    tol = 1e-9 * (np.abs(corners).max() + np.abs(a).max(axis=1, keepdims=True) + 1.0)
    tol = tol[..., None]
    above = np.all(vals >= -tol, axis=2)
    support = (above | np.all(vals <= tol, axis=2)) & (norm[..., 0] > 0)  # every corner on one side
    k0 = np.argmax(support, axis=1)
    p0 = np.take_along_axis(planes, k0[:, None, None], 1)  # (E, 1, 3)
    other = support & (np.abs(np.abs(np.einsum("ekj,ekj->ek", planes, np.broadcast_to(p0, planes.shape))) - 1.0) > 1e-12)
    k1 = np.argmax(other, axis=1)
    ok = support.any(axis=1) & other.any(axis=1)
    for slot, k in enumerate((k0, k1)):
        sgn = np.where(np.take_along_axis(above, k[:, None], 1)[:, 0], 1.0, -1.0)  # corners on the + side
        out[:, slot, :3] = np.where(ok[:, None], sgn[:, None] * np.take_along_axis(planes, k[:, None, None], 1)[:, 0], 0.0)
        out[:, slot, 3] = np.where(ok, sgn * np.take_along_axis(off, k[:, None], 1)[:, 0], 0.0)
    return out


@wp.func
def _gap(a: wp.vec3d, d: wp.vec3d, dd: wp.float64, c1: wp.vec3d, r1: wp.float64, c2: wp.vec3d, r2: wp.float64,
         t: wp.float64) -> wp.float64:
    c = c1 + t * (c2 - c1)
    s = wp.clamp(wp.dot(c - a, d) / dd, wp.float64(0.0), wp.float64(1.0))
    return wp.length(a + s * d - c) - (r1 + t * (r2 - r1))


@wp.func
def _segment_distance(p1: wp.vec3d, d1: wp.vec3d, p2: wp.vec3d, d2: wp.vec3d) -> wp.float64:
    """Distance between segments ``p1 + s d1`` and ``p2 + t d2``, ``s, t`` in [0, 1] (Ericson,
    Real-Time Collision Detection, 5.1.9)."""
    zero = wp.float64(0.0)
    one = wp.float64(1.0)
    r = p1 - p2
    a = wp.dot(d1, d1)
    e = wp.dot(d2, d2)
    f = wp.dot(d2, r)
    s = zero
    t = zero
    if a <= wp.float64(1.0e-300) and e <= wp.float64(1.0e-300):
        return wp.length(r)
    if a <= wp.float64(1.0e-300):
        t = wp.clamp(f / e, zero, one)
    else:
        c = wp.dot(d1, r)
        if e <= wp.float64(1.0e-300):
            s = wp.clamp(-c / a, zero, one)
        else:
            b = wp.dot(d1, d2)
            den = a * e - b * b
            if den > zero:
                s = wp.clamp((b * f - c * e) / den, zero, one)
            t = (b * s + f) / e
            if t < zero:
                t = zero
                s = wp.clamp(-c / a, zero, one)
            elif t > one:
                t = one
                s = wp.clamp((b - c) / a, zero, one)
    return wp.length(p1 + s * d1 - p2 - t * d2)


@wp.func
def hull_meets(a: wp.vec3d, d: wp.vec3d, c1: wp.vec3d, r1: wp.float64, c2: wp.vec3d, r2: wp.float64,
               iterations: int) -> bool:
    """Conservatively, whether the segment ``a, a + d`` meets the hull of balls ``(c1, r1)`` and
    ``(c2, r2)`` (see :func:`hull_of_balls_meets_segment`): :func:`hull_quick`, and where that
    cannot tell, :func:`hull_search`."""
    quick = hull_quick(a, d, c1, r1, c2, r2)
    if quick != 2:
        return quick == 1
    return hull_search(a, d, c1, r1, c2, r2, iterations)


@wp.func
def hull_quick(a: wp.vec3d, d: wp.vec3d, c1: wp.vec3d, r1: wp.float64, c2: wp.vec3d, r2: wp.float64) -> int:
    """The cheap part of :func:`hull_meets`: 0 misses, 1 meets, 2 cannot tell. The hull lies
    between the capsules of radius ``min(r1, r2)`` and ``max(r1, r2)`` about the centres'
    segment: a segment farther than the larger radius from it misses, one nearer than the smaller
    meets (both with a relative margin for rounding), and one that meets either ball meets; only
    the rest are searched (:func:`hull_search`)."""
    dist = _segment_distance(a, d, c1, c2 - c1)
    slack = wp.float64(1.0e-9) * (wp.length(d) + wp.length(c2 - c1) + r1 + r2) + wp.float64(1.0e-12)
    if dist > wp.max(r1, r2) + slack:
        return 0
    if dist <= wp.min(r1, r2):
        return 1
    dd = wp.max(wp.dot(d, d), wp.float64(1.0e-300))
    if wp.min(_gap(a, d, dd, c1, r1, c2, r2, wp.float64(0.0)), _gap(a, d, dd, c1, r1, c2, r2, wp.float64(1.0))) <= 0.0:
        return 1  # it meets one of the balls
    return 2


@wp.func
def hull_search(a: wp.vec3d, d: wp.vec3d, c1: wp.vec3d, r1: wp.float64, c2: wp.vec3d, r2: wp.float64,
                iterations: int) -> bool:
    """:func:`hull_meets` where :func:`hull_quick` cannot tell: a golden-section search of the
    convex gap over ``t``, less its bracket's error. It returns true at the first iterate whose gap
    is <= 0, which is the answer the full search gives (tests/test_ssv.py checks it against the
    full search)."""
    dd = wp.max(wp.dot(d, d), wp.float64(1.0e-300))
    phi = wp.float64(0.6180339887498949)
    lo = wp.float64(0.0)
    hi = wp.float64(1.0)
    x1 = hi - phi * (hi - lo)
    x2 = lo + phi * (hi - lo)
    f1 = _gap(a, d, dd, c1, r1, c2, r2, x1)
    f2 = _gap(a, d, dd, c1, r1, c2, r2, x2)
    # min(f1, f2) never grows from one step to the next (the step keeps the smaller of the two) and
    # the final test is min(f1, f2, ends) <= slack with slack > 0: once an iterate's gap is <= 0
    # the answer is settled (true), so the search stops there, with the answer it would have given
    if wp.min(f1, f2) <= wp.float64(0.0):
        return True
    for _ in range(iterations):
        if f1 < f2:  # the minimum lies in [lo, x2]
            hi = x2
            x2 = x1
            f2 = f1
            x1 = hi - phi * (hi - lo)
            f1 = _gap(a, d, dd, c1, r1, c2, r2, x1)
            if f1 <= wp.float64(0.0):
                return True
        else:
            lo = x1
            x1 = x2
            f1 = f2
            x2 = lo + phi * (hi - lo)
            f2 = _gap(a, d, dd, c1, r1, c2, r2, x2)
            if f2 <= wp.float64(0.0):
                return True
    best = wp.min(wp.min(f1, f2), wp.min(_gap(a, d, dd, c1, r1, c2, r2, wp.float64(0.0)),
                                         _gap(a, d, dd, c1, r1, c2, r2, wp.float64(1.0))))
    # the gap is Lipschitz in t with constant |c2 - c1| + |r2 - r1|: the bracket's width bounds the error
    slack = (wp.length(c2 - c1) + wp.abs(r2 - r1)) * (hi - lo) + wp.float64(1.0e-12)
    return best <= slack


@wp.kernel
def _hull_kernel(base: int, a: wp.array[wp.vec3d], b: wp.array[wp.vec3d], c1: wp.array[wp.vec3d],
                 r1: wp.array[wp.float64], c2: wp.vec3d, r2: wp.float64, iterations: int, out: wp.array[wp.int32]):
    i = base + wp.tid()
    out[i] = int(hull_meets(a[i], b[i] - a[i], c1[i], r1[i], c2, r2, iterations))


def hull_of_balls_meets_segment(a: np.ndarray, b: np.ndarray, c1: np.ndarray, r1: np.ndarray, c2: np.ndarray,
                                r2: float, iterations: int = 30, threads: int | None = None) -> np.ndarray:
    """Conservatively, whether segments ``a b`` ``(K, 3)`` meet the convex hull of the balls
    ``(c1, r1)`` (per row) and ``(c2, r2)``: the hull is the union over ``t`` of the balls about
    ``lerp(c1, c2, t)`` of radius ``lerp(r1, r2, t)``, and ``dist(lerp, segment) - lerp(r)`` is
    convex in ``t``: a golden-section search finds its minimum, less the search's slack."""
    from ..parallel import launch_chunked

    k = len(a)
    if k == 0:
        return np.zeros(0, bool)
    out = wp.zeros(k, dtype=wp.int32)
    arrays = [wp.array(np.ascontiguousarray(v, np.float64), dtype=wp.vec3d) for v in (a, b, c1)]
    launch_chunked(_hull_kernel, k, inputs=[*arrays, wp.array(np.ascontiguousarray(r1, np.float64), dtype=wp.float64),
                                            wp.vec3d(*np.asarray(c2, np.float64)), float(r2), int(iterations)],
                   outputs=[out], threads=threads, min_chunk=4096)
    return out.numpy().astype(bool)
