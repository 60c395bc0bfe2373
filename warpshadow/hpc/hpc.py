"""HPC's host side: the configuration, the streamed chunks, and :func:`hpc` itself."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterable

import numpy as np
import warp as wp

from .. import parallel
from ..geom import caster_table
from ..lights import Light
from ..receivers import Receivers
from ..results import ShadowResult
from ..scene import Scene
from ..trees import build_kd_forest_kernel
from .storage import _morton3, _Receivers, _Storage, push_down_kernel, resolve_kernel
from .schedule import run_streamed
from .traversal import _COUNTERS, _STACK, cast_kernel
from .volumes import MARGIN_REL, NEAR_REL, SLIVER_REL, Tris, Volume, _light_set, drop_missing_kernel, setup_kernel

__all__ = ["HpcConfig", "HpcSession", "hpc"]

@dataclasses.dataclass(frozen=True)
class HpcConfig:
    """Options of :func:`hpc`.

    Attributes:
        leaf_size: receivers per kd-tree leaf (more only at the depth cap).
        depth_cap: deepest kd-tree level.
        split_size: a node of at most this many receivers takes the light's groups one by one;
            larger nodes are tested against the whole light's volume.
        chunk_size: triangles per streamed chunk.
        chunks_in_flight: chunks read and set up but not yet cast by every work unit, at most
            (:mod:`.schedule`): a unit goes on to its next chunk while others finish theirs, and a
            free thread sets the next chunks up; memory holds this many chunks' set-ups (about
            0.6 KiB a triangle). Default 8: 4 / 8 / 16 took 5.58 / 5.08 / 4.99 s on two threads
            on the 200k spheres (one thread 9.7 s), where a unit under a sphere's shadow lags.
        units_per_thread: work units per CPU thread (more balance the load, each unit tests
            every cluster of a chunk against its root). Default 16. With the queue of
            :mod:`.schedule` (quiet machine, wall seconds, medians of 3, one run), 8 against 16
            took 0.097 / 0.109 s on the Cornell box, 0.617 / 0.680 on the city, 0.915 / 0.926 on
            the bunny and 1.81 / 1.83 on ``spheres200k:2`` on one thread, 0.067 / 0.073, 0.392 /
            0.451, 0.485 / 0.520 and 0.950 / 0.965 on two; but on the whole 200k spheres (a few
            spheres' shadows in a few units) two threads took 5.73 s with 8 against 5.29 with 16
            (4: 5.39; two repeats each) and the blobs were even (1.35 / 1.39 s), so 16 stays.
        umbra: whole-node IN decisions from umbra volumes; ``False`` is the strict mode, where
            every blocked bit comes from the predicate (slower, same bits).
        low_fraction: samples of a group closer to the triangle's plane than this fraction of
            the farthest on their side go down one by one; the rest share a penumbra volume that
            they would otherwise widen towards the whole half-space behind the triangle. Default
            0: 0.1 and 0.25 were slower on the city (whose sky disk is cut by many facets' planes)
            and no faster on the Cornell box.
        cluster_size: triangles per cluster (neighbours in Morton order of their centroids);
            1 turns clusters off: each triangle descends from the units' roots.
        cluster_split: a cluster descends to nodes of at most this many receivers, where its
            triangles go on one by one.
        small_edge: triangles whose longest edge times ``(d_l + d_r)`` is under ``small_edge``
            times the light's diameter times ``d_r`` (``d_l``, ``d_r``: centroid to the light's
            centre and to the receivers' box) cast sample by sample below nodes of
            ``small_split`` receivers; 0 (default) never: at 0.25 it took 2.3x the CPU time on a
            small version of the blobs row (M = 256) and 1.3x on one of the spheres (M = 64), one
            thread, same bits.
        small_split: see ``small_edge``.
        sample_cutoff: at a node where the whole light's volumes stop (``split_size``), a group
            with at most this many samples not yet blocked inside the triangle's projection from
            the node's box onto the light sends those samples down one by one, each with its
            own hard shadow volume, instead of the group's volumes; 0 never. Default 8: on the
            dense bench rows (one thread, CPU seconds, one run) 0 / 4 / 8 / 16 / 32 took 3.14 /
            2.73 / 2.69 / 2.60 / 2.92 s on the blobs, 1.08 / 0.94 / 0.98 / 0.97 / 2.07 on the bunny,
            0.72 / 0.69 / 0.68 / 0.68 / 2.30 on the city and 2.98 / 1.98 / 1.87 / 1.87 / 2.03 on
            ``spheres200k:2``.
        sample_direct: those samples go instead to the receivers below the node directly, the
            predicate at each (four receivers a vector, a leaf's samples at once), without their
            hard shadow volumes, where the node holds at most this many receivers; 0 never.
            Default 32 (``split_size``: every
            node where the whole light's volumes stop): against 0, one thread, wall, medians of
            5 alternated in one locked process, the blobs 1.48 -> 1.05 s, ``spheres200k:2`` 1.42 ->
            1.08 s; the bunny 0.415 -> 0.411 and the city 0.403 -> 0.403 (medians of 4).
        point_receivers: at such a node, the receiver-by-receiver cast (:func:`.traversal.cast_points`:
            each receiver's own projection of the triangle onto the light keeps the samples its
            segments can reach, the predicate decides those; no group or sample volumes) where the
            node holds at most this many receivers per sample its box can reach, and
            ``point_candidates`` holds too; 0 never. Lights of at most 8 groups (M <= 256) only.
        point_candidates: the cast above only where a receiver is estimated to keep at most this
            many samples (the samples the box reaches, times the share of the box's projection
            that the projection from its middle covers). Defaults 4 and 16: point_receivers 0.5 /
            1 / 2 / 4 / 8 / 16 alternated in locked runs (one thread, wall) took the bunny from 0.61 s
            (off) to 0.57 / 0.53 / 0.45 / 0.41-0.52 / 0.48 / 0.47, the blobs 1.61-1.99 (off) to
            1.79 / 1.68 / 1.65 / 1.67-1.91 / 2.07 / 2.28, and the city 0.51 (off) to 0.43 / 0.44 /
            0.44 at 4 / 8 / 16 (there about 3 receivers a triangle go one by one, at nodes whose
            groups' descents were dear: in a cycle-counter profile those descents fell 29k -> 14k
            cycles a triangle, for 7k in the new cast); point_candidates 2 / 8 / 32 were
            within noise of 16 on all three, and 1 kept 10% fewer receivers and was slower.
        The defaults: split_size 32 since the predicate at the leaves got cheaper (vector lanes,
        :mod:`.traversal`): 64 / 32 / 16 / 64 / 32 alternated in one locked run (one thread, wall,
        medians of 3) took 0.082 / 0.089 / 0.100 / 0.087 / 0.094 s on the Cornell box, 0.578 /
        0.511 / 0.498 / 0.555 / 0.502 on the city, 0.717 / 0.662 / 0.674 / 0.672 / 0.637 on the
        bunny, 2.01 / 1.95 / 1.71 / 1.96 / 1.86 on the blobs; two threads, 64 / 32 / 64 / 32: Cornell
        0.055 / 0.058 / 0.053 / 0.051, city 0.332 / 0.335 / 0.375 / 0.345, bunny 0.429 / 0.373 /
        0.443 / 0.408, blobs 1.05 / 1.11 / 1.18 / 1.12 (16 was 20% slower on the Cornell box). Before
        that, 64 was the fastest of 16, 64 and 256 on the city (1.30 s against 1.41 s for 256 at
        256^2, M = 256, one thread); on the Cornell box 256 is faster (0.25 s against 0.28 s at
        512^2); leaf_size 16 beat 8 on the city. On small versions of the dense
        bench rows (CPU seconds, one thread, a contended machine) leaf_size 8, split_size 256,
        cluster_split 64 and cluster_size 32 were all within 10% of the defaults or slower.
    """

    leaf_size: int = 16
    depth_cap: int = 40
    split_size: int = 32
    chunk_size: int = 4096
    units_per_thread: int = 16
    umbra: bool = True
    low_fraction: float = 0.0
    cluster_size: int = 16
    cluster_split: int = 256
    small_edge: float = 0.0
    small_split: int = 256
    sample_cutoff: int = 8
    sample_direct: int = 32
    chunks_in_flight: int = 8
    point_receivers: float = 4.0
    point_candidates: float = 16.0

    def __post_init__(self):
        for name in ("leaf_size", "split_size", "chunk_size", "units_per_thread", "cluster_size", "cluster_split",
                     "small_split", "chunks_in_flight"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        v = self.sample_direct
        if isinstance(v, bool) or int(v) != v or v < 0:
            raise ValueError(f"sample_direct must be an integer >= 0, got {v!r}")
        for name in ("small_edge", "point_receivers", "point_candidates"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (0.0 <= float(v) < float("inf")):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        v = self.sample_cutoff
        if isinstance(v, bool) or int(v) != v or not 0 <= v <= 32:
            raise ValueError(f"sample_cutoff must be an integer in [0, 32], got {v!r}")
        if not (0.0 <= float(self.low_fraction) < 1.0):
            raise ValueError(f"low_fraction must be in [0, 1), got {self.low_fraction!r}")
        if int(self.depth_cap) != self.depth_cap or not (1 <= self.depth_cap <= _STACK - 4):
            raise ValueError(f"depth_cap must be an integer in [1, {_STACK - 4}], got {self.depth_cap!r}")



class HpcSession:
    """Calls of :func:`hpc` that continue one another: the first call given a session builds the
    receivers' tree and bit storage and leaves them in it; each later call with the same session
    (the same receivers, light, samples, seed, config, threads and device, else ``ValueError``)
    casts its triangles into that storage, so its result is that of one call on every triangle
    the session's calls took (exact: a sample is blocked iff some triangle blocks it), and the
    masks the earlier triangles filled cull the later ones, as in one run. Why: ``method="auto"``
    pilots HPC on parts of the casters and then runs it on the rest; independent runs each built
    the tree and started with empty masks. Without a session :func:`hpc` is unchanged.

    Attributes:
        runs: calls made with it so far.
        triangles: triangles those calls cast (the next call's volume stamps start after them).
    """

    def __init__(self):
        self.runs = 0
        self.triangles = 0
        self._key = None
        self._positions = None
        self._rec = None
        self._storage = None

    def _check(self, key, positions: np.ndarray) -> bool:
        """Whether the tree and storage are here already for this call (``ValueError`` where the
        session belongs to another problem)."""
        if self._key is None:
            return False
        if key != self._key or not np.array_equal(positions, self._positions):
            raise ValueError("hpc: this HpcSession holds another problem's receivers (receivers, light, samples, "
                             "seed, config, threads and device must be those of its first call)")
        return True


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


def _column_bounds(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per column of ``(N, 3)`` ``a``: its least and greatest value (what ``a.min(axis=0)`` and
    ``a.max(axis=0)`` give). Why: NumPy's axis-0 reduction of an ``(N, 3)`` array walks it three
    floats at a time; for the Cornell box's 65k receivers the pair took 3.5 ms on the calling
    thread before any other thread had work, one column at a time 0.13 ms."""
    cols = [a[:, k] for k in range(a.shape[1])]
    return np.array([c.min() for c in cols], a.dtype), np.array([c.max() for c in cols], a.dtype)


def _occlusion_estimate(verts: np.ndarray, center: np.ndarray) -> np.ndarray:
    """The share of the light a triangle may cover: projected area over squared distance."""
    v = verts.astype(np.float64)
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    d = v.mean(axis=1) - center
    d2 = np.maximum((d * d).sum(axis=1), 1e-300)
    return np.abs((n * d).sum(axis=1)) / d2**1.5


def _clusters(verts: np.ndarray, local: np.ndarray, alive: np.ndarray, size: int, center: np.ndarray):
    """The triangles ``alive`` grouped by the Morton code of their centroids into runs of ``size``,
    the clusters with the largest estimated share of the light first (they fill the masks early);
    returns the order, each cluster's range of it, and its boxes (world, light frame)."""
    if not len(alive):
        return alive, np.zeros((0, 2), np.int64), np.zeros((0, 4, 3))
    v = verts[alive].astype(np.float64)
    cen = v.mean(axis=1)
    lo, hi = cen.min(axis=0), cen.max(axis=0)
    cells = np.clip((cen - lo) / np.where(hi > lo, hi - lo, 1.0) * 1024.0, 0, 1023).astype(np.int64)
    by_space = np.argsort(_morton3(cells), kind="stable")
    starts = np.arange(0, len(alive), size)
    est = np.maximum.reduceat(_occlusion_estimate(v, center)[by_space], starts)
    first = np.argsort(-est, kind="stable")
    counts = np.minimum(size, len(alive) - starts)[first]
    order = np.concatenate([by_space[s:s + size] for s in starts[first]]) if len(starts) else by_space
    ranges = np.stack([np.cumsum(counts) - counts, np.cumsum(counts)], 1)
    boxes = np.empty((len(starts), 4, 3))
    for pts, dst in ((v[order], 0), (local[alive][order], 2)):
        flat_lo = pts.min(axis=1)
        flat_hi = pts.max(axis=1)
        boxes[:, dst] = np.minimum.reduceat(flat_lo, ranges[:, 0], axis=0)
        boxes[:, dst + 1] = np.maximum.reduceat(flat_hi, ranges[:, 0], axis=0)
    return alive[order], ranges, boxes


def _prepare_chunk(part, lset, box, config, margin, small_len, center, device):
    """One chunk's per-triangle set-up (receiver-independent, one kernel), the triangles that cannot
    shadow the receivers' box dropped, the rest in clusters. Returns the ``Tris`` and the drop count."""
    c = len(part)
    tris = Tris()
    tris.verts = wp.array(np.ascontiguousarray(part.reshape(-1, 3)), dtype=wp.vec3, device=device)
    tris.nhat = wp.zeros(c, dtype=wp.vec3d, device=device)
    tris.status = wp.zeros(c, dtype=wp.int32, device=device)
    tris.sides = wp.zeros(c, dtype=wp.int32, device=device)
    tris.local = wp.zeros(3 * c, dtype=wp.vec3d, device=device)
    tris.hmax = wp.zeros(c, dtype=wp.float64, device=device)
    tris.pos = wp.empty(c, dtype=Volume, device=device)
    tris.neg = wp.empty(c, dtype=Volume, device=device)
    tris.small = wp.zeros(c, dtype=wp.int32, device=device)
    tris.count = c
    # one thread: the set-up of a chunk runs while the other threads cast (hpc/schedule.py)
    wp.launch(setup_kernel, dim=c, device=device, inputs=[0, tris.verts, lset, wp.float64(margin), wp.float64(SLIVER_REL)],
              outputs=[tris.nhat, tris.status, tris.sides, tris.pos, tris.neg, tris.local, tris.hmax])
    lo, hi = box
    wp.launch(drop_missing_kernel, dim=c, device=device,
              inputs=[0, tris, lset, wp.vec3d(*lo), wp.vec3d(*hi), wp.float64(margin), wp.float64(small_len)])
    alive = np.flatnonzero(tris.status.numpy())
    order, ranges, boxes = _clusters(part, tris.local.numpy().reshape(c, 3, 3), alive, config.cluster_size, center)
    tris.order = wp.array(order.astype(np.int32), dtype=wp.int32, device=device)
    tris.clusters = wp.array(ranges.astype(np.int32), dtype=wp.vec2i, device=device)
    tris.cbox = wp.array(boxes.reshape(-1, 3), dtype=wp.vec3d, device=device)
    return tris, c - len(alive)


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
    session: HpcSession | None = None,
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
        session: an :class:`HpcSession` whose earlier calls' triangles this call adds to (its
            result covers them all); ``None``: a call on its own.

    Returns:
        :class:`ShadowResult`; for area lights ``blocked_bits`` ``(N, ceil(M / 32))``, equal bit
        for bit to :func:`warpshadow.raycast.raycast` with the same samples. ``timings``: ``build``
        (bounds and the receiver tree), ``setup`` and ``cast`` (seconds summed over the chunks'
        set-ups and the units' casts, on whichever threads ran them: they overlap), ``busy max`` /
        ``busy min`` (the threads' seconds of tasks: how even the split was), ``resolve``.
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
    if session is not None and not isinstance(session, HpcSession):
        raise TypeError(f"session must be an HpcSession, got {type(session).__name__}")
    threads = parallel.default_threads() if threads is None else int(threads)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    # before any timed stage
    for kernel in (setup_kernel, cast_kernel, resolve_kernel, build_kd_forest_kernel, push_down_kernel):
        wp.load_module(kernel.module, device=device)
    timings["compile"] = time.perf_counter() - t0

    # only a point or spot light's frame looks toward the receivers (an area light's is its own):
    # the mean of 65k receivers is 1 ms on the calling thread before anything runs in parallel
    toward = receivers.positions.astype(np.float64).mean(axis=0) if len(receivers) and not light.is_area \
        else np.zeros(3)
    lset, pts = _light_set(light, samples, seed, config.low_fraction, toward, device)
    lset.cutoff = int(config.sample_cutoff)
    lset.direct = int(config.sample_direct)
    lset.point_keep = wp.float64(config.point_candidates)
    lset.point_per = wp.float64(config.point_receivers)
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
    lo32, hi32 = _column_bounds(pos)
    lo_all, hi_all = np.minimum(lo32, pts.min(axis=0)), np.maximum(hi32, pts.max(axis=0))
    extent = float(np.linalg.norm(hi_all - lo_all))
    size = float(np.maximum(np.abs(lo_all), np.abs(hi_all)).max())
    if isinstance(casters, Scene):
        extent = max(extent, casters.scale)
    margin = MARGIN_REL * (extent + size) if extent + size > 0 else 1e-30
    lset.near = wp.float64(margin * NEAR_REL / MARGIN_REL)
    box = lo32.astype(np.float64), hi32.astype(np.float64)  # the tree's root box
    center = pts.astype(np.float64).mean(axis=0)
    rect = lset.rects.numpy()[-1]
    small_len = config.small_edge * float(np.hypot(rect[1] - rect[0], rect[3] - rect[2]))
    timings["build"] = time.perf_counter() - t0
    counters["hpc/triangles dropped at set-up"] = 0
    state = {}
    key = (light, light.is_area, m, int(seed), config, threads, device, margin) if session is not None else None
    resumed = session is not None and session._check(key, pos)
    serial = session.triangles if resumed else 0  # volume stamps: after the session's earlier triangles

    def build():
        # on the calling thread, while the other threads set the first chunks up
        t1 = time.perf_counter()
        if resumed:
            rec, storage = session._rec, session._storage
        else:
            rec = _Receivers(pos, box, config, threads, device)
            storage = _Storage(rec, groups, m, device)
        state["rec"], state["storage"] = rec, storage
        state["counters"] = wp.zeros((rec.n_units, len(_COUNTERS)), dtype=wp.int64, device=device)
        state["units"] = wp.array(np.arange(rec.n_units, dtype=np.int32), dtype=wp.int32, device=device)
        timings["build"] += time.perf_counter() - t1
        return rec.unit_receivers

    offsets = {}  # chunk -> its first triangle's index, until it is set up

    def prepare(k, part):
        tris, dropped = _prepare_chunk(part, lset, box, config, margin, small_len, center, device)
        return tris, dropped, len(part), offsets.pop(k)

    def cast(u, k, job):
        tris, serial0 = job[0], job[3]  # serial numbers: the volumes' stamps per unit and triangle
        store = state["storage"].store
        wp.launch(cast_kernel, dim=1, device=device,
                  inputs=[u, state["units"], state["rec"].tree, lset, tris, store, wp.float64(margin),
                          int(config.umbra), int(config.split_size), int(config.small_split),
                          int(config.cluster_split) if config.cluster_size > 1 else 0, serial0 + 1],
                  outputs=[state["counters"]])
        return bool(store.overflow.numpy()[u])

    def grow():
        state["storage"].grow()

    done = 0

    def retire(k, job):
        nonlocal done
        counters["hpc/triangles dropped at set-up"] += job[1]
        done += job[2]
        if progress:
            progress(done, total)

    def parts():
        start = serial
        for k, part in enumerate(p for p in _chunks(casters, config.chunk_size) if len(p)):
            offsets[k] = start
            start += len(part)
            yield part

    run = run_streamed(parts(), prepare, cast, grow, build, threads=threads, window=config.chunks_in_flight,
                       retire=retire)
    rec, storage, unit_counters = state["rec"], state["storage"], state["counters"]
    timings["setup"], timings["cast"] = run["setup"], run["cast"]
    timings["busy max"], timings["busy min"] = max(run["busy"]), min(run["busy"])
    counters["hpc/triangles"] = done
    if session is not None:
        session._key, session._positions, session._rec, session._storage = key, pos.copy(), rec, storage
        session.runs += 1
        session.triangles = serial + done
        counters["hpc/session runs"] = session.runs

    t0 = time.perf_counter()
    # (a leaf's mask then holds its path's: still only blocked bits, so a later call of a session
    # casts on from there)
    storage.push_down(rec)
    parallel.launch_chunked(resolve_kernel, n, device=device, threads=threads, min_chunk=4096,
                            inputs=[rec.tree, lset, storage.store, rec.leaf_of, rec.ids], outputs=[bits, visibility])
    timings["resolve"] = time.perf_counter() - t0
    totals = unit_counters.numpy().sum(axis=0)
    counters.update({f"hpc/{name}": int(v) for name, v in zip(_COUNTERS, totals)})
    counters.update({"hpc/nodes": rec.n_nodes, "hpc/work units": rec.n_units,
                     "hpc/bit storage bytes": storage.nbytes(),
                     "hpc/pool words used": int(storage.store.cursor.numpy().sum()),
                     "hpc/dense bit bytes": 4 * n * groups, "hpc/pool grows": storage.grows,
                     "hpc/pool stretch grows": storage.stretch_grows})
    return finish()
