"""Shadow volumes of any triangle soup (side quads of the silhouette edges, light and dark caps),
caster decomposition into compact pieces (:func:`pieces`) and split planes (:func:`split_planes`).

Every caster triangle is taken facing the light (flipped where it faces away), and bounds its own
volume: the triangle itself (the light cap, normal towards the light), the three quads extruded
from its edges away from the light, and the triangle moved to infinity (the dark cap, reversed).
A point's winding number in that volume is 1 exactly when the segment from it to the light
crosses the triangle, so summed over all triangles it counts the crossings, and it is not zero
exactly when the point is in shadow: for closed, open and non-manifold meshes alike.

Quads of an edge shared by triangles that traverse it in opposite directions cancel. Edges are
keyed by their vertices' positions (exact float32 coordinates, so separate prims that touch share
them too) and given a multiplicity: the sum over their triangles of +1 or -1 by direction. Only
edges of non-zero multiplicity are extruded, once, with that multiplicity as the stencil weight:
these are the silhouette edges (and the boundary edges of open meshes). For a closed mesh every
silhouette edge has multiplicity 2 (its front and its back triangle both face the light once
flipped) and the volume counts each crossed object twice.

Homogeneous coordinates: vertices at infinity have ``w = 0``, their ``xyz`` the direction away from
the light (for a directional light, its direction; the dark cap then collapses to one point and
is left out).

One light for volumes and predicate. The light is taken as the shared predicate takes it
(:func:`light_point`: the float32 sample of :meth:`Light.hard_sample`, not the float64 position),
and which side of a caster it lies on is the predicate's own float64 value
(:func:`light_facing`: the caster's vertices sorted as in :func:`warpshadow.geom.caster_table`,
the same operations in the same order). A caster whose plane holds the light exactly blocks
nothing (the predicate's open segment) and gets no volume. A caster whose plane passes *nearly*
through the light (:func:`degenerate_casters`: a vertex at the light, an edge pointing at it, the
light a rounding away from the plane) has ill-conditioned side planes, or a side the rounding
decides; render leaves it out of the volumes and asks the predicate itself about it.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..lights import DirectionalLight, Light, PointLight

__all__ = ["DEGENERATE_SIN", "Volumes", "degenerate_casters", "light_facing", "light_point", "pieces", "shadow_volumes",
           "split_planes"]

#: Below this sine of the angle between a caster's plane (or one of its edges) and the direction
#: to the light, the caster's volume is ill-conditioned (see :func:`degenerate_casters`).
DEGENERATE_SIN = 1e-6


@dataclasses.dataclass
class Volumes:
    """The shadow volumes of a set of casters, as oriented polygons (outward normals).

    Attributes:
        quads: ``(Q, 4, 4)`` float64 homogeneous corners of the side quads, ``a, b`` finite and
            then their images at infinity.
        weights: ``(Q,)`` int32 multiplicity of each quad (> 0).
        light_cap: ``(C, 3, 4)`` the casters facing the light, in place.
        dark_cap: ``(C, 3, 4)`` the same at infinity, reversed (empty for a directional light).
        edges: ``(Q, 2)`` float32 endpoints' positions of the silhouette edges, as ``(Q, 2, 3)``.
        directional: whether the light is at infinity.
        quad_group: ``(Q,)`` int32 volume (caster piece) of each quad.
        cap_group: ``(C,)`` int32 volume of each light-cap triangle (and of its dark cap).
    """

    quads: np.ndarray
    weights: np.ndarray
    light_cap: np.ndarray
    dark_cap: np.ndarray
    edges: np.ndarray
    directional: bool
    quad_group: np.ndarray | None = None
    cap_group: np.ndarray | None = None

    @property
    def num_silhouette_edges(self) -> int:
        return len(self.weights)


def _homogeneous(p: np.ndarray, w: float) -> np.ndarray:
    return np.concatenate([p, np.full(p.shape[:-1] + (1,), w)], axis=-1)


def light_point(light: Light) -> np.ndarray:
    """``(4,)`` float64 homogeneous light as the shared predicate sees it: the float32 position
    with ``w = 1``, or the float32 direction towards the light with ``w = 0``."""
    if not isinstance(light, (PointLight, DirectionalLight)):
        raise ValueError(f"shadow volumes take point, spot and directional lights, not {type(light).__name__}")
    return np.asarray(light.hard_sample()[0], np.float32).astype(np.float64)


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    # the component order and operations of wp.cross, so numpy and the kernels round alike
    return np.stack([u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1], u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2],
                     u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]], axis=1)


def _dot(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    # left to right, as wp.dot (np.einsum may sum in another order and round differently)
    return u[:, 0] * v[:, 0] + u[:, 1] * v[:, 1] + u[:, 2] * v[:, 2]


def _sorted(tris: np.ndarray) -> np.ndarray:
    """The predicate's operands: ``(T, 3, 3)`` float32 vertices sorted as ``caster_table`` sorts them."""
    from ..geom import caster_table

    tris = np.asarray(tris, np.float32).reshape(-1, 3, 3)
    return caster_table(tris.reshape(-1, 3), np.arange(3 * len(tris), dtype=np.int32).reshape(-1, 3))[0]


def light_facing(tris: np.ndarray, light: np.ndarray) -> np.ndarray:
    """``(T,)`` float64 the predicate's value of the light on each caster's plane (``n . (l - a)``
    over the sorted vertices, or ``n . t`` for a light at infinity): its sign says which side of
    the sorted triangle the light lies on, and exactly zero means the caster blocks nothing."""
    v = _sorted(tris).astype(np.float64)
    a, b, c = v[:, 0], v[:, 1], v[:, 2]
    n = _cross(b - a, c - a)
    if light[3] == 0.0:
        return _dot(n, np.broadcast_to(light[:3], n.shape))
    return _dot(n, light[None, :3] - a)


def degenerate_casters(tris: np.ndarray, light: np.ndarray, *, sin_tol: float = DEGENERATE_SIN) -> np.ndarray:
    """``(T,)`` bool: casters that block something under the predicate (non-zero facing) but whose
    plane or one of whose edges the light sees at a sine below ``sin_tol`` (a vertex at the light
    included). Their side planes are then ill-conditioned, or the predicate's side of the light a
    rounding, so no volume built from them can be trusted to agree; render leaves them to the
    predicate itself (they are few: casters nearly edge-on to the light)."""
    v = _sorted(tris).astype(np.float64)
    facing = light_facing(tris, light)
    n = _cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    nn = np.linalg.norm(n, axis=1)
    point = light[3] != 0.0
    to_light = [(light[None, :3] - v[:, k]) if point else np.broadcast_to(light[:3], n.shape) for k in range(3)]
    dist = np.stack([np.linalg.norm(d, axis=1) for d in to_light], 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        elevation = np.abs(facing) / (nn * dist.max(axis=1))
        edge_sin = []
        for i, j in ((0, 1), (1, 2), (0, 2)):
            if point:
                e = np.linalg.norm(_cross(v[:, i] - light[None, :3], v[:, j] - light[None, :3]), axis=1)
                edge_sin.append(e / (dist[:, i] * dist[:, j]))
            else:
                e = v[:, j] - v[:, i]
                edge_sin.append(np.linalg.norm(_cross(e, to_light[0]), axis=1) /
                                (np.linalg.norm(e, axis=1) * dist[:, 0]))
    low = ~(elevation >= sin_tol) | ~(np.min(edge_sin, axis=0) >= sin_tol)  # NaN (a vertex at the light) is low
    return (facing != 0.0) & low


def shadow_volumes(tris: np.ndarray, light: Light, groups: np.ndarray | None = None) -> Volumes:
    """The volumes of triangles ``tris`` ``(T, 3, 3)`` for a point, spot or directional light.

    Args:
        groups: ``(T,)`` int volume of each triangle (caster pieces, see :func:`pieces`): edges
            cancel only within a group, so every group is a closed volume of its own and the
            counts add up over groups. Default: one group.

    Returns:
        :class:`Volumes`.
    """
    if not isinstance(light, (PointLight, DirectionalLight)):
        raise ValueError(f"shadow volumes take point, spot and directional lights, not {type(light).__name__}")
    tris = np.asarray(tris, dtype=np.float32)
    if tris.ndim != 3 or tris.shape[1:] != (3, 3):
        raise ValueError(f"tris must be (T, 3, 3), got {tris.shape}")
    groups = np.zeros(len(tris), np.int64) if groups is None else np.asarray(groups, dtype=np.int64).reshape(-1)
    if len(groups) != len(tris):
        raise ValueError(f"groups must have one entry per triangle ({len(tris)}), got {len(groups)}")
    directional = isinstance(light, DirectionalLight)
    lp = light_point(light)
    # the predicate's side of the light, on the predicate's (sorted) form of each caster
    facing = light_facing(tris, lp)
    keep = facing != 0.0
    tris = _sorted(tris)[keep]
    facing, groups = facing[keep], groups[keep]
    flip = facing < 0.0
    tris[flip] = tris[flip][:, ::-1]  # now every triangle faces the light, counter-clockwise seen from it
    t = tris.astype(np.float64)

    # vertex ids by exact position; directed edges a -> b of every triangle
    flat = tris.reshape(-1, 3)
    _, vid = np.unique(flat.view(np.dtype((np.void, flat.dtype.itemsize * 3))), return_inverse=True)
    vid = vid.reshape(-1, 3)
    a = vid.reshape(-1)
    b = np.roll(vid, -1, axis=1).reshape(-1)
    pa = flat
    pb = np.roll(tris, -1, axis=1).reshape(-1, 3)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    sign = np.where(a < b, 1, -1)
    nv = int(vid.max(initial=0)) + 1
    key = (np.repeat(groups, 3) * nv + lo.astype(np.int64)) * nv + hi
    order = np.argsort(key, kind="stable")
    ukey, first, inv = np.unique(key[order], return_index=True, return_inverse=True)
    mult = np.zeros(len(ukey), np.int64)
    np.add.at(mult, inv, sign[order])
    live = np.flatnonzero(mult != 0)
    rep = order[first[live]]  # one directed edge of each silhouette edge
    m = mult[live]
    # the edge as the volume's light cap traverses it when the multiplicity is positive: lo -> hi
    e0 = np.where((m > 0)[:, None] == (a[rep] < b[rep])[:, None], pa[rep], pb[rep]).astype(np.float64)
    e1 = np.where((m > 0)[:, None] == (a[rep] < b[rep])[:, None], pb[rep], pa[rep]).astype(np.float64)

    def away(p):
        if directional:
            return np.broadcast_to(-lp[:3], p.shape)
        return p - lp[:3]

    # a cap edge u -> v is matched by the quad (v, u, u_inf, v_inf)
    quads = np.stack([_homogeneous(e1, 1.0), _homogeneous(e0, 1.0), _homogeneous(away(e0), 0.0),
                      _homogeneous(away(e1), 0.0)], axis=1)
    light_cap = _homogeneous(t, 1.0)
    dark_cap = np.zeros((0, 3, 4)) if directional else _homogeneous(away(t[:, ::-1]), 0.0)
    edges = np.stack([e0, e1], axis=1).astype(np.float32)
    return Volumes(quads, np.abs(m).astype(np.int32), light_cap, dark_cap, edges, directional,
                   quad_group=np.repeat(groups, 3)[rep].astype(np.int32), cap_group=groups.astype(np.int32))


def _morton(p: np.ndarray) -> np.ndarray:
    lo, hi = p.min(0), p.max(0)
    q = ((p - lo) / np.maximum(hi - lo, 1e-30) * 1023).astype(np.uint64)
    code = np.zeros(len(p), np.uint64)
    for bit in range(10):
        for axis in range(3):
            code |= ((q[:, axis] >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit + axis)
    return code


def pieces(tris: np.ndarray, prim: np.ndarray, size: int | None) -> np.ndarray:
    """Caster decomposition: ``(T,)`` piece id of each triangle, runs of ``size`` triangles of one
    prim in Morton order of their centroids (whole prims for ``None``)."""
    prim = np.asarray(prim, np.int64)
    if size is None or len(tris) == 0:
        return np.unique(prim, return_inverse=True)[1].astype(np.int32)
    order = np.lexsort((_morton(tris.mean(axis=1).astype(np.float64)), prim))
    sp = prim[order]
    first = np.r_[0, np.flatnonzero(np.diff(sp)) + 1]
    rank = np.arange(len(sp)) - np.repeat(first, np.diff(np.r_[first, len(sp)]))
    new = (rank % size == 0).astype(np.int64)
    ids = np.empty(len(tris), np.int32)
    ids[order] = np.cumsum(new) - 1
    return ids


def split_planes(eye: np.ndarray, forward: np.ndarray, light: np.ndarray, centre: np.ndarray, radius: np.ndarray,
                 kind: str) -> np.ndarray:
    """``(G, 4)`` world split planes of pieces with bounding spheres ``centre, radius``, seen from
    ``eye`` looking along ``forward``; ``light`` is the light's homogeneous position, ``(p, 1)``, or
    ``(-direction, 0)`` for a directional light. ``kind``: ``"p1"``, ``"back"`` or ``"p2"`` (see
    :class:`~warpshadow.spsv.render.SpsvConfig`)."""
    f = np.asarray(forward, np.float64)
    p2 = np.concatenate([np.broadcast_to(f, centre.shape), -(centre @ f)[:, None]], 1)
    if kind == "p2":
        return p2
    point = light[3] != 0.0
    axis = centre - light[None, :3] if point else np.broadcast_to(-light[:3], centre.shape)
    dist = np.linalg.norm(axis, axis=1)
    axis = axis / np.maximum(dist, 1e-300)[:, None]
    v = centre - np.asarray(eye, np.float64)
    v = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-300)
    nrm = v - np.einsum("ij,ij->i", v, axis)[:, None] * axis  # away from the eye, across the axis
    length = np.linalg.norm(nrm, axis=1)
    ok = length > 0.05
    nrm = nrm / np.maximum(length, 1e-300)[:, None]
    if kind == "p1":
        return np.where(ok[:, None], np.concatenate([nrm, -np.einsum("ij,ij->i", nrm, centre)[:, None]], 1), p2)
    # "back": the same plane turned about the light (moved, for a directional light) until it
    # touches the piece's bounding sphere from behind
    if point:
        sin = np.clip(radius / np.maximum(dist, 1e-300), 0.0, 1.0)
        ok &= sin < 0.99
        m = np.sqrt(1.0 - sin * sin)[:, None] * nrm - sin[:, None] * axis
        w = -np.einsum("ij,j->i", m, light[:3])
    else:
        m = nrm
        w = -np.einsum("ij,ij->i", m, centre + radius[:, None] * nrm)
    return np.where(ok[:, None], np.concatenate([m, w[:, None]], 1), p2)
