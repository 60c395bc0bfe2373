"""Occluder gradients of soft visibility: the silhouette boundary term (Li et al. 2018, edge sampling).

``V_i``, the unoccluded fraction of a planar light (rect or disk) of area ``A`` seen from receiver
``p_i``, is the area of the lit region ``U`` of the light over ``A``. Per light sample it is piecewise
constant, so its derivative with respect to an occluder vertex lives on the boundary of ``U``:
``dV/dθ = (1 / A) ∫_{∂U} (velocity . outward normal of U) ds``. The parts of ``∂U`` on the light's
own rim do not move with the occluders; the rest are projections (from ``p``) of occluder edges.

For an edge ``(a, b)`` the projected line is ``{y on the light plane: f(y) = 0}`` with
``f(y) = ((a - p) x (b - p)) . (y - p)``. A point ``y`` on it moves, along the in-plane normal
``n = g_par / |g_par|`` (``g = grad_y f = (a - p) x (b - p)``, ``g_par`` its part in the plane), at
``v_n = -(df/dθ) / |g_par|``, with ``df/da = (b - p) x (y - p)``, ``df/db = (y - p) x (a - p)``, and
``df/dp = -(df/da + df/db + g)`` (``f`` is translation invariant). Which side of ``y`` is lit is
decided by the shared predicate of ``geom.py``: the light points ``y ± eps n`` are tested by shadow
rays (the side away from the edge's faces first; a blocked one there means the edge is hidden and
the other is not tested). ``jump = lit(y - eps n) - lit(y + eps n)`` is then 1, -1 or 0 (both lit:
the edge blocks nothing there; both blocked: another occluder hides it, or the edge is interior),
and the sample adds ``jump * v_n * ds / A``.

Which edges. Each geometric edge once (vertices welded by exact position; the gradient of a welded
vertex is split evenly among its copies, so their sum is the derivative of moving them together),
gathered per receiver from a BVH over edge boxes with boxes covering the receiver's light pyramid.
An edge whose faces lie on both sides of the plane through ``p`` and the edge is no silhouette from
``p``: both sides of its projection are blocked by its own faces, so it is skipped (exactly what
the side test would find). The rest are clipped to the pyramid from ``p`` over the light's bounding
polygon and the light's plane (a disk is then clipped exactly to its circle), projected, and cut
into equal strata, ``edge_samples`` over a length of the light's size (its larger side, or its
diameter) and at least one per edge; each stratum's side test is at a point jittered from the seed,
and its share of the integral is its midpoint value times its length (the integrand is linear
along the line, so a stratum is exact wherever the lit/blocked status does not change inside it).

Guarantees and limits. Zero, exactly, for receivers whose light pyramid holds no silhouette edge
(fully lit) or where every projected silhouette is hidden or off the light (full umbra), and for
vertices on no silhouette. Errors come only from strata in which the boundary ends (a projected
edge passing under another occluder), ``O(stratum length)`` each, and ``O(eps)`` near vertices.
Opaque casters only (a semi-transparent one raises). Not counted: the boundary an occluder that
cuts through the light's own plane draws there (it is not a projected edge).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import time

import numpy as np
import warp as wp

from .geom import seg_tri_blocked_point
from .lights import DiskLight, Light, RectLight
from .receivers import Receivers
from .results import ShadowResult
from .scene import Scene

wp.set_module_options({"enable_backward": False})

__all__ = ["VisibilityGrad", "visibility_vjp"]

#: Slab boxes covering a receiver's light pyramid when gathering edges: on a 5,120-triangle sphere 16
#: gathered 0.58 s where 8 took 0.84 s and 3 took 1.34 s (bench/grad.py scene, one thread).
GATHER_SLABS = 16
#: Fixed number of gradient buffers (and receiver chunks), whatever the thread count, so that the
#: summation order, hence every bit of the result, does not depend on ``threads``.
GRAD_CHUNKS = 8
#: Side-test offset from the projected edge, relative to the light's size (and, floored, to its
#: distance from the origin, so float32 rounding of the test point stays far below it).
SIDE_EPS = 1.0e-5


@wp.struct
class PlanarLightF64:
    """A planar light for the boundary term: frame, size and bounding polygon count."""

    center: wp.vec3d
    normal: wp.vec3d
    radius: wp.float64  # disk radius; 0 for a rect (its polygon is exact)
    area: wp.float64
    eps: wp.float64
    size: wp.float64  # the larger side, or the diameter: edge_samples strata span this much
    count: int


@wp.func
def vec3_f64(v: wp.vec3) -> wp.vec3d:
    return wp.vec3d(wp.float64(v[0]), wp.float64(v[1]), wp.float64(v[2]))


@wp.func
def clip_half_space(ha: wp.float64, hb: wp.float64, t: wp.vec2d) -> wp.vec2d:
    """Part ``t`` of segment ``[0, 1]`` where the linear ``h`` (``ha`` at 0, ``hb`` at 1) is >= 0;
    an empty range comes back with ``t[0] > t[1]``."""
    zero = wp.float64(0.0)
    if ha < zero and hb < zero:
        return wp.vec2d(wp.float64(1.0), zero)
    if ha < zero:
        return wp.vec2d(wp.max(t[0], ha / (ha - hb)), t[1])
    if hb < zero:
        return wp.vec2d(t[0], wp.min(t[1], ha / (ha - hb)))
    return t


@wp.func
def edge_clip_pyramid(p: wp.vec3d, a: wp.vec3d, b: wp.vec3d, light: PlanarLightF64,
                      poly: wp.array[wp.vec3d]) -> wp.vec2d:
    """Range of ``a + t (b - a)`` inside the pyramid from ``p`` over ``poly`` and on ``p``'s side
    of the light's plane: the part of the edge that can block segments from ``p`` to the light."""
    s = wp.sign(wp.dot(light.normal, p - light.center))
    t = clip_half_space(s * wp.dot(light.normal, a - light.center), s * wp.dot(light.normal, b - light.center),
                        wp.vec2d(wp.float64(0.0), wp.float64(1.0)))
    for k in range(light.count):
        n = wp.cross(poly[k] - p, poly[(k + 1) % light.count] - p)
        n = n * wp.sign(wp.dot(n, light.center - p))  # inside positive
        t = clip_half_space(wp.dot(n, a - p), wp.dot(n, b - p), t)
    return t


@wp.func
def project_to_light(p: wp.vec3d, x: wp.vec3d, light: PlanarLightF64) -> wp.vec3d:
    """Central projection of ``x`` from ``p`` onto the light's plane (``x`` inside the pyramid)."""
    dp = wp.dot(light.normal, p - light.center)
    dx = wp.dot(light.normal, x - light.center)
    return p + (x - p) * (dp / (dp - dx))


@wp.func
def clip_to_disk(y0: wp.vec3d, y1: wp.vec3d, light: PlanarLightF64) -> wp.vec2d:
    """Range of ``y0 + t (y1 - y0)``, ``t`` in [0, 1], inside the disk (all of it for a rect)."""
    if light.radius <= wp.float64(0.0):
        return wp.vec2d(wp.float64(0.0), wp.float64(1.0))
    d = y1 - y0
    e = y0 - light.center
    qa = wp.dot(d, d)
    qb = wp.dot(d, e)
    qc = wp.dot(e, e) - light.radius * light.radius
    disc = qb * qb - qa * qc
    if disc <= wp.float64(0.0) or qa <= wp.float64(0.0):
        return wp.vec2d(wp.float64(1.0), wp.float64(0.0))
    r = wp.sqrt(disc)
    return wp.vec2d(wp.max(wp.float64(0.0), (-qb - r) / qa), wp.min(wp.float64(1.0), (-qb + r) / qa))


@wp.func
def segment_blocked(p: wp.vec3, l: wp.vec3, bvh: wp.uint64, verts: wp.array[wp.vec3]) -> bool:
    """The shared predicate over the casters' BVH: whether any caster meets the open segment (p, l)."""
    query = wp.bvh_query_ray(bvh, p, l - p)
    c = int(0)
    while wp.bvh_query_next(query, c, 1.0):
        if seg_tri_blocked_point(p, l, verts[3 * c], verts[3 * c + 1], verts[3 * c + 2]):
            return True
    return False


@wp.func
def side_jump(p: wp.vec3, y: wp.vec3d, n: wp.vec3d, faces_plus: bool, light: PlanarLightF64,
              bvh: wp.uint64, verts: wp.array[wp.vec3]) -> wp.float64:
    """``lit(y - eps n) - lit(y + eps n)``; the side away from the edge's faces is tested first, and
    if it is blocked the edge is hidden there and the other side is not traced."""
    plus = wp.vec3(y + n * light.eps)
    minus = wp.vec3(y - n * light.eps)
    away = minus
    toward = plus
    if not faces_plus:
        away = plus
        toward = minus
    if segment_blocked(p, away, bvh, verts):
        return wp.float64(0.0)
    if not segment_blocked(p, toward, bvh, verts):
        return wp.float64(0.0)
    if faces_plus:
        return wp.float64(1.0)  # minus (away) lit, plus blocked
    return wp.float64(-1.0)


@wp.func
def faces_side(p: wp.vec3d, g: wp.vec3d, e: int, third_start: wp.array[wp.int32], thirds: wp.array[wp.int32],
               wpoints: wp.array[wp.vec3d]) -> int:
    """Side (+1 / -1) of the plane ``g . (x - p) = 0`` through ``p`` and edge ``e`` on which all the
    edge's faces lie, or 0 when they lie on both sides (no silhouette from ``p``)."""
    side = int(0)
    for k in range(third_start[e], third_start[e + 1]):
        h = wp.dot(g, wpoints[thirds[k]] - p)
        sk = int(0)
        if h > wp.float64(0.0):
            sk = 1
        elif h < wp.float64(0.0):
            sk = -1
        if sk != 0:
            if side == 0:
                side = sk
            elif side != sk:
                return 0
    if side == 0:
        return 1  # faces edge-on from p: measure zero, let the side test decide
    return side


@wp.func
def slab_box(p: wp.vec3d, dmin: wp.vec3d, dmax: wp.vec3d, slab: int):
    """Box holding the part of the pyramid ``p + t (q - p)`` (``q`` on the polygon) with ``t`` in
    slab ``slab`` of ``GATHER_SLABS``, padded for rounding (edge boxes are padded too)."""
    t0 = wp.float64(slab) / wp.float64(GATHER_SLABS)
    t1 = wp.float64(slab + 1) / wp.float64(GATHER_SLABS)
    pad = wp.float64(1.0e-6) * (wp.length(dmax - dmin) + wp.length(p))
    padv = wp.vec3d(pad, pad, pad)
    lo = p + wp.min(dmin * t0, dmin * t1) - padv
    hi = p + wp.max(dmax * t0, dmax * t1) + padv
    return lo, hi


@wp.func
def boxes_overlap(alo: wp.vec3, ahi: wp.vec3, blo: wp.vec3, bhi: wp.vec3) -> bool:
    """Inclusive overlap in float32, as the BVH query tests it: an edge this finds in an earlier
    slab's box was returned by that slab's query."""
    for k in range(3):
        if ahi[k] < blo[k] or alo[k] > bhi[k]:
            return False
    return True


def _make_boundary_kernel(shaded: bool):
    """The per-receiver boundary integral. ``shaded``: the integrand carries the irradiance
    geometry term ``max(0, n_p . w) max(0, n_l . -w) / r^2`` (for ``DirectLighting``)."""

    @wp.func
    def integrand(p: wp.vec3d, np_: wp.vec3d, y: wp.vec3d, light: PlanarLightF64) -> wp.float64:
        if wp.static(not shaded):
            return wp.float64(1.0)
        d = y - p
        r2 = wp.dot(d, d)
        w = d / wp.sqrt(r2)
        return wp.max(wp.dot(np_, w), wp.float64(0.0)) * wp.max(-wp.dot(light.normal, w), wp.float64(0.0)) / r2

    @wp.func
    def edge_term(p: wp.vec3d, pf: wp.vec3, np_: wp.vec3d, a: wp.vec3d, b: wp.vec3d, side: int, light: PlanarLightF64,
                  poly: wp.array[wp.vec3d], bvh: wp.uint64, verts: wp.array[wp.vec3], samples: int, state: wp.uint32):
        """(dI/da, dI/db, dI/dp, boundary samples) of this edge's share of the integral, unweighted."""
        zero3 = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
        ga = zero3
        gb = zero3
        gp = zero3
        hits = int(0)
        t = edge_clip_pyramid(p, a, b, light, poly)
        if t[0] >= t[1]:
            return ga, gb, gp, hits
        y0 = project_to_light(p, a + (b - a) * t[0], light)
        y1 = project_to_light(p, a + (b - a) * t[1], light)
        r = clip_to_disk(y0, y1, light)
        g = wp.cross(a - p, b - p)
        gpar = g - light.normal * wp.dot(g, light.normal)
        glen = wp.length(gpar)
        if r[0] >= r[1] or glen <= wp.float64(0.0):
            return ga, gb, gp, hits
        n = gpar / glen
        ya = y0 + (y1 - y0) * r[0]
        # strata in proportion to the projected length (edge_samples over a light-sized length,
        # at least one): only strata where the boundary ends carry error, and their size bounds it
        strata = wp.min(samples, int(wp.ceil(wp.float64(samples) * wp.length(y1 - y0) * (r[1] - r[0]) / light.size)))
        strata = wp.max(strata, 1)
        step = (y1 - y0) * ((r[1] - r[0]) / wp.float64(strata))
        ds = wp.length(step) / glen
        for k in range(strata):
            u = wp.float64(wp.randf(state))
            jump = side_jump(pf, ya + step * (wp.float64(k) + u), n, side > 0, light, bvh, verts)
            if jump != wp.float64(0.0):
                ym = ya + step * (wp.float64(k) + wp.float64(0.5))
                c = jump * ds * integrand(p, np_, ym, light)
                da = wp.cross(b - p, ym - p)
                db = wp.cross(ym - p, a - p)
                ga -= c * da
                gb -= c * db
                gp += c * (da + db + g)
                hits += 1
        return ga, gb, gp, hits

    @wp.kernel(enable_backward=False, module="unique")
    def boundary_vjp_kernel(
        base: int, chunk: int, tri_bvh: wp.uint64, verts: wp.array[wp.vec3], edge_bvh: wp.uint64,
        edge_lo: wp.array[wp.vec3], edge_hi: wp.array[wp.vec3], edges: wp.array[wp.vec2i],
        third_start: wp.array[wp.int32], thirds: wp.array[wp.int32], wpoints: wp.array[wp.vec3d],
        receivers: wp.array[wp.vec3], normals: wp.array[wp.vec3], weights: wp.array[wp.float64],
        light: PlanarLightF64, poly: wp.array[wp.vec3d], seed: int, samples: int,
        grad_points: wp.array2d[wp.vec3d], grad_receivers: wp.array[wp.vec3d], counts: wp.array2d[wp.int32],
    ):
        i = base + wp.tid()
        if weights[i] == wp.float64(0.0):
            return
        pf = receivers[i]
        p = vec3_f64(pf)
        np_ = vec3_f64(normals[i])
        if wp.dot(light.normal, p - light.center) == wp.float64(0.0):
            return
        dmin = poly[0] - p
        dmax = dmin
        for k in range(1, light.count):
            dmin = wp.min(dmin, poly[k] - p)
            dmax = wp.max(dmax, poly[k] - p)
        state = wp.rand_init(seed, i)
        gp = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
        n_edges = int(0)
        n_hits = int(0)
        for slab in range(GATHER_SLABS):
            lo, hi = slab_box(p, dmin, dmax, slab)
            query = wp.bvh_query_aabb(edge_bvh, wp.vec3(lo), wp.vec3(hi))
            e = int(0)
            while wp.bvh_query_next(query, e):
                ia = edges[e][0]
                ib = edges[e][1]
                a = wpoints[ia]
                b = wpoints[ib]
                # the silhouette test first: it is the cheaper, and rejects most candidates
                side = faces_side(p, wp.cross(a - p, b - p), e, third_start, thirds, wpoints)
                if side == 0:
                    continue
                seen = bool(False)
                for earlier in range(slab):  # each edge once: in the first slab whose box it meets
                    elo, ehi = slab_box(p, dmin, dmax, earlier)
                    if boxes_overlap(edge_lo[e], edge_hi[e], wp.vec3(elo), wp.vec3(ehi)):
                        seen = True
                if seen:
                    continue
                n_edges += 1
                jitter = wp.rand_init(wp.int32(state), e)
                ga, gb, ge, hits = edge_term(p, pf, np_, a, b, side, light, poly, tri_bvh, verts, samples, jitter)
                if hits > 0:
                    w = weights[i]
                    wp.atomic_add(grad_points, chunk, ia, w * ga)
                    wp.atomic_add(grad_points, chunk, ib, w * gb)
                    gp += w * ge
                    n_hits += hits
        grad_receivers[i] = gp
        counts[i, 0] = n_edges
        counts[i, 1] = n_hits

    return boundary_vjp_kernel


_KERNELS = {shaded: _make_boundary_kernel(shaded) for shaded in (False, True)}


class _Edges:
    """A scene's casters prepared for the boundary term, built once per scene and device: vertices
    welded by exact position, each geometric edge once with the third vertices of its faces, a BVH
    over the edges' boxes and one over the casters' (the predicate's sorted table)."""

    def __init__(self, scene: Scene, device: str):
        ids = scene.caster_ids()
        if scene.opacity is not None and np.any(scene.opacity[ids] < 1.0):
            raise ValueError("visibility gradients need opaque casters: this scene has semi-transparent "
                             "triangles (0 < opacity < 1)")
        tri = scene.indices[ids].astype(np.int64)
        n_points = len(scene.points)
        self.weld = np.full(n_points, -1, np.int64)
        self.count = len(tri)
        if not len(tri):
            return
        used = np.unique(tri)
        uniq, inv = np.unique(scene.points[used], axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        self.weld[used] = inv
        self.copies = np.bincount(inv, minlength=len(uniq))
        wpts = uniq.astype(np.float64)
        wt = self.weld[tri]
        area = np.cross(wpts[wt[:, 1]] - wpts[wt[:, 0]], wpts[wt[:, 2]] - wpts[wt[:, 0]])
        keep = (wt[:, 0] != wt[:, 1]) & (wt[:, 1] != wt[:, 2]) & (wt[:, 0] != wt[:, 2]) & np.any(area != 0, axis=1)
        wt = wt[keep]  # degenerate triangles block nothing under the predicate
        a, b, c = wt.ravel(), wt[:, [1, 2, 0]].ravel(), wt[:, [2, 0, 1]].ravel()
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        order = np.argsort(lo * len(uniq) + hi, kind="stable")
        key = (lo * len(uniq) + hi)[order]
        _, start = np.unique(key, return_index=True)
        self.edges = np.stack([lo[order][start], hi[order][start]], axis=1).astype(np.int32)
        self.third_start = np.append(start, len(key)).astype(np.int32)
        thirds = c[order].astype(np.int32)
        pad = 1e-6 * scene.scale
        ends = wpts[self.edges]
        kw = dict(device=device)
        self.edge_lo = wp.array((ends.min(axis=1) - pad).astype(np.float32), dtype=wp.vec3, **kw)
        self.edge_hi = wp.array((ends.max(axis=1) + pad).astype(np.float32), dtype=wp.vec3, **kw)
        self.edge_bvh = wp.Bvh(self.edge_lo, self.edge_hi)
        corners = scene.caster_table()[0].astype(np.float64)
        self.tri_lo = wp.array((corners.min(axis=1) - pad).astype(np.float32), dtype=wp.vec3, **kw)
        self.tri_hi = wp.array((corners.max(axis=1) + pad).astype(np.float32), dtype=wp.vec3, **kw)
        self.tri_bvh = wp.Bvh(self.tri_lo, self.tri_hi)
        self.verts = scene.device_casters(device).verts
        self.arrays = [wp.array(self.edges, dtype=wp.vec2i, **kw), wp.array(self.third_start, dtype=wp.int32, **kw),
                       wp.array(thirds, dtype=wp.int32, **kw), wp.array(wpts, dtype=wp.vec3d, **kw)]
        self.n_welded = len(uniq)

    def unweld(self, grad_welded: np.ndarray) -> np.ndarray:
        """``(V, 3)`` per scene point: each welded vertex's gradient split evenly among its copies."""
        out = np.zeros((len(self.weld), 3))
        used = self.weld >= 0
        out[used] = grad_welded[self.weld[used]] / self.copies[self.weld[used], None]
        return out


def _light_struct(light: Light) -> tuple[PlanarLightF64, np.ndarray]:
    """The light's plane, size and polygon: a rect's exact corners, or the polygon bounding a disk."""
    s = PlanarLightF64()
    c = np.asarray(light.center, np.float64)
    nrm = np.asarray(light.normal, np.float64)
    if isinstance(light, RectLight):
        u = np.asarray(light.u_axis, np.float64)
        v = np.cross(nrm, u)
        hu, hv = 0.5 * light.width * u, 0.5 * light.height * v
        poly = np.array([c - hu - hv, c + hu - hv, c + hu + hv, c - hu + hv])
        s.radius, extent = wp.float64(0.0), max(light.width, light.height)
    elif isinstance(light, DiskLight):
        poly = light.polygon(16).astype(np.float64)
        s.radius, extent = wp.float64(light.radius), 2.0 * light.radius
    else:
        raise ValueError(f"visibility gradients take a rect or disk light, got {type(light).__name__}")
    s.center, s.normal = wp.vec3d(*c), wp.vec3d(*nrm)
    s.area = wp.float64(light.area)
    s.eps = wp.float64(max(SIDE_EPS * extent, 1e-6 * float(np.abs(c).max())))
    s.size = wp.float64(extent)
    s.count = len(poly)
    return s, poly


def boundary_term(scene: Scene, receivers: Receivers, light: Light, weights, *, shaded: bool = False,
                  edge_samples: int = 16, seed: int = 0, threads: int | None = None, device: str = "cpu"):
    """``sum_i weights[i] * d/dθ ∫_{U_i} h_i dA`` over the light, as gradients with respect to the
    scene's points and the receivers' positions; ``h_i = 1``, or with ``shaded`` the irradiance
    geometry term at receiver ``i`` (its normal from ``receivers.normals``).

    Returns ``(points (V, 3), receivers (N, 3))`` float64, a counters dict and a timings dict."""
    from .parallel import default_threads

    if int(edge_samples) != edge_samples or edge_samples < 1:
        raise ValueError(f"edge_samples must be a positive integer, got {edge_samples!r}")
    n = len(receivers)
    w = np.asarray(weights, np.float64).reshape(-1)
    if w.shape != (n,) or not np.all(np.isfinite(w)):
        raise ValueError(f"grad_visibility must be ({n},) finite values, got shape {np.shape(weights)}")
    lstruct, poly = _light_struct(light)
    kernel = _KERNELS[bool(shaded)]
    timings = {}
    t0 = time.perf_counter()
    wp.load_module(kernel.module, device=device)
    timings["compile"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    geo = scene.device_cache(("grad edges", device), lambda: _Edges(scene, device))
    timings["build"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    g_points, g_rec, counts = np.zeros((len(scene.points), 3)), np.zeros((n, 3)), np.zeros((n, 2), np.int32)
    if geo.count and n and np.any(w != 0):
        kw = dict(device=device)
        grad = wp.zeros((GRAD_CHUNKS, geo.n_welded), dtype=wp.vec3d, **kw)
        grad_rec = wp.zeros(n, dtype=wp.vec3d, **kw)
        cnt = wp.zeros((n, 2), dtype=wp.int32, **kw)
        inputs = [geo.tri_bvh.id, geo.verts, geo.edge_bvh.id, geo.edge_lo, geo.edge_hi, *geo.arrays,
                  wp.array(receivers.positions, dtype=wp.vec3, **kw), wp.array(receivers.normals, dtype=wp.vec3, **kw),
                  wp.array(w, dtype=wp.float64, **kw), lstruct, wp.array(poly, dtype=wp.vec3d, **kw),
                  int(seed), int(edge_samples)]
        bounds = [n * k // GRAD_CHUNKS for k in range(GRAD_CHUNKS + 1)]

        def run(k):
            if bounds[k + 1] > bounds[k]:
                wp.launch(kernel, dim=bounds[k + 1] - bounds[k], inputs=[bounds[k], k, *inputs],
                          outputs=[grad, grad_rec, cnt], device=device)

        threads = default_threads() if threads is None else int(threads)
        if threads <= 1 or not wp.get_device(device).is_cpu:
            for k in range(GRAD_CHUNKS):
                run(k)
        else:
            with concurrent.futures.ThreadPoolExecutor(min(threads, GRAD_CHUNKS)) as pool:
                list(pool.map(run, range(GRAD_CHUNKS)))
        g_points = geo.unweld(grad.numpy().sum(axis=0))
        g_rec, counts = grad_rec.numpy(), cnt.numpy()
    timings["boundary"] = time.perf_counter() - t0
    counters = {"grad/silhouette edges": int(counts[:, 0].sum()), "grad/boundary samples": int(counts[:, 1].sum()),
                "grad/edges": 0 if not geo.count else len(geo.edges)}
    return g_points, g_rec, counters, timings


@dataclasses.dataclass
class VisibilityGrad:
    """What :func:`visibility_vjp` returns.

    Attributes:
        points: ``(V, 3)`` float64 gradient of ``sum_i grad_visibility[i] V_i`` with respect to
            ``scene.points`` [1 / scene units]; zero for points of no caster.
        receivers: ``(N, 3)`` float64 gradient with respect to the receivers' positions.
        light_center: ``(3,)`` float64 gradient with respect to a rigid translation of the light
            (the light, moved by ``d``, sees what the light sees with everything else moved by ``-d``).
        visibility: ``(N,)`` float32 ``V_i`` estimated with the method's ``samples`` light samples,
            or ``None`` with ``method=None``.
        result: the method's :class:`ShadowResult` (``None`` with ``method=None``).
        timings: seconds per stage (``"visibility"`` is the method's); counters: ``"grad/..."``.
    """

    points: np.ndarray
    receivers: np.ndarray
    light_center: np.ndarray
    visibility: np.ndarray | None
    result: ShadowResult | None
    timings: dict
    counters: dict


def visibility_vjp(scene: Scene, receivers: Receivers, light: Light, grad_visibility, *, samples: int = 64,
                   seed: int = 0, method: str | None = "ssv", edge_samples: int = 16, threads: int | None = None,
                   device: str = "cpu") -> VisibilityGrad:
    """Vector-Jacobian product of soft visibility with respect to the occluders' vertices.

    ``V_i`` is the unoccluded fraction of the light's area seen from receiver ``i`` (the continuous
    quantity the ``samples`` light samples estimate). The gradient is the boundary integral of the
    module docstring, exact but for the strata of the projected edges where the boundary ends.

    Args:
        scene: opaque casters (a semi-transparent caster raises ``ValueError``).
        receivers: ``N`` receiver points.
        light: a :class:`RectLight` or :class:`DiskLight`.
        grad_visibility: ``(N,)`` weights ``dL/dV_i``.
        samples: light samples ``M`` for the returned visibility.
        seed: the light samples' seed; it also jitters the side tests along the edges.
        method: the exact soft method that computes the returned visibility (``shadows`` names), or
            ``None`` for the gradient alone; the gradient does not depend on it.
        edge_samples: strata per light-sized length of a projected silhouette edge (at least one
            per edge, at most ``edge_samples``); each costs one or two shadow rays.
        threads: CPU threads, default all cores; the result does not depend on it.
        device: Warp device.

    Returns:
        :class:`VisibilityGrad`.
    """
    from .select import shadows

    if not isinstance(scene, Scene):
        raise TypeError(f"scene must be warpshadow.Scene, got {type(scene).__name__}")
    if not isinstance(receivers, Receivers):
        raise TypeError(f"receivers must be warpshadow.Receivers, got {type(receivers).__name__}")
    if not isinstance(light, (RectLight, DiskLight)):
        raise ValueError(f"visibility gradients take a rect or disk light, got {type(light).__name__}")
    weights = np.asarray(grad_visibility, np.float64).reshape(-1) / light.area if np.size(grad_visibility) \
        else np.zeros(0)
    g_points, g_rec, counters, timings = boundary_term(scene, receivers, light, weights, edge_samples=edge_samples,
                                                       seed=seed, threads=threads, device=device)
    result = None
    if method is not None:
        t0 = time.perf_counter()
        result = shadows(scene, receivers, light, method=method, samples=samples, seed=seed, threads=threads)
        timings["visibility"] = time.perf_counter() - t0
    return VisibilityGrad(points=g_points, receivers=g_rec, light_center=-(g_points.sum(axis=0) + g_rec.sum(axis=0)),
                          visibility=None if result is None else result.visibility, result=result,
                          timings=timings, counters=counters)
