"""A cycle-counted model of the tile pipeline split-plane shadow volumes propose.

The rasterizer reports exact work per triangle (``WORK_FIELDS``): tiles it touched, tiles culled
and why, quads and pixels sent to the fine stage and the depth/stencil units, depth tests that
passed and failed, stencil updates, bytes moved. This module turns that work into modelled
cycles. Counts and cycles are kept apart: counts are facts of the scene and mode, cycles depend on
the model and its :class:`HwParams`.

Stages and their cost for one triangle (research/spsv.md, section 6; rates from the open ATTILA
simulator's defaults, latencies likewise, none of them measured here):

- setup: ``setup_cyc_per_tri``;
- coarse traversal: ``tiles / coarse_tiles_per_cyc``;
- tile culling: ``tiles * cull_cyc_per_tile`` (scissor, depth bounds and the split-plane mode
  choice are one cull step per tile and nothing per pixel);
- fine rasterization: ``quads / fine_quads_per_cyc``;
- depth/stencil: ``pixels / zs_px_per_cyc``;
- memory: ``bytes / mem_bytes_per_cyc``.

The low-resolution depth buffer (each 8x8 tile's zmin and zmax) is stored as hardware stores
it: ``depth_bits`` fixed-point bits of window depth, zmin rounded down and zmax up
(:func:`store_depth_bounds`), so tile culling stays conservative. The format changes which tiles
are culled (and the split plane's choices), never a stencil count.

Pipelined (the default), a triangle costs its bottleneck stage, and the total is the sum over
triangles plus the pipeline's fill latency (``setup_lat + hz_lat + zs_lat``, once). Unpipelined,
every stage's cost adds up (a bracket from above). A rate of ``inf`` makes a stage free.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = ["DEPTH_FORMATS", "HwParams", "Report", "WORK_FIELDS", "model", "store_depth_bounds", "work_array"]

#: The exact work per triangle the rasterizer reports, in this order.
WORK_FIELDS = ("tiles", "culled_scissor", "culled_bounds", "culled_zpass", "culled_zfail", "quads", "pixels",
               "depth_pass", "depth_fail", "stencil_updates", "bytes")
STAGES = ("setup", "coarse", "cull", "fine", "depth_stencil", "memory")
#: Low-resolution depth formats: fixed-point bits (D16, D24), or ``None`` for exact float64 bounds.
DEPTH_FORMATS = (16, 24, None)


@dataclasses.dataclass(frozen=True)
class HwParams:
    """Stage rates (per cycle) and latencies (cycles).

    Attributes:
        setup_cyc_per_tri: cycles of triangle setup per triangle (ATTILA: 1 triangle a cycle).
        setup_lat: setup latency (ATTILA: 10).
        coarse_tiles_per_cyc: 8x8 tiles the coarse rasterizer walks per cycle.
        cull_cyc_per_tile: cycles per tile of culling (scissor, depth bounds, split plane, HZ).
        hz_lat: low-resolution depth access latency (ATTILA HZ: 5).
        fine_quads_per_cyc: 2x2 quads the fine rasterizer emits per cycle (ATTILA: 2 stamps).
        zs_px_per_cyc: pixels the depth/stencil units take per cycle (ATTILA: 2 units x 1 stamp
            of 4 pixels).
        zs_lat: depth/stencil ALU latency (ATTILA: 2).
        mem_bytes_per_cyc: memory bandwidth in bytes per cycle.
        pipelined: bottleneck per triangle (True) or every stage added (False).
        depth_bits: the low-resolution depth buffer's format, 16 or 24 bits of fixed-point
            window depth (default 24, as D24S8), bounds rounded outward; ``None``: exact float64
            bounds (an ideal, no hardware).
    """

    setup_cyc_per_tri: float = 1.0
    setup_lat: float = 10.0
    coarse_tiles_per_cyc: float = 1.0
    cull_cyc_per_tile: float = 1.0
    hz_lat: float = 5.0
    fine_quads_per_cyc: float = 2.0
    zs_px_per_cyc: float = 8.0
    zs_lat: float = 2.0
    mem_bytes_per_cyc: float = 32.0
    pipelined: bool = True
    depth_bits: int | None = 24

    def __post_init__(self):
        if self.depth_bits not in DEPTH_FORMATS or isinstance(self.depth_bits, bool):
            raise ValueError(f"depth_bits must be one of {DEPTH_FORMATS}, got {self.depth_bits!r}")
        for f in dataclasses.fields(self):
            if f.name in ("pipelined", "depth_bits"):
                continue
            v = float(getattr(self, f.name))
            rate = f.name.endswith("_per_cyc")
            if math.isnan(v) or v < 0.0 or (rate and v == 0.0) or (not rate and math.isinf(v)):
                kind = "a positive rate (inf: free)" if rate else "a finite number >= 0"
                raise ValueError(f"{f.name} must be {kind}, got {getattr(self, f.name)!r}")


@dataclasses.dataclass
class Report:
    """Exact counts and modelled cycles of one render.

    Attributes:
        counts: totals of ``WORK_FIELDS`` and ``triangles``.
        stage_cycles: each stage's cycles summed over triangles (what it alone would take).
        cycles: the modelled total.
        bottleneck: per stage, the triangles it was the bottleneck of (pipelined model).
    """

    counts: dict
    stage_cycles: dict
    cycles: float
    bottleneck: dict


def store_depth_bounds(tile_z: np.ndarray, bits: int | None) -> np.ndarray:
    """``(T, 2)`` tile depth bounds ``tile_z`` (zmin, zmax of window depths in [0, 1]) as a
    ``bits``-bit fixed-point buffer stores them: zmin rounded down and zmax up to a multiple of
    ``1 / (2**bits - 1)``, so every stored range holds the true one (``inf`` of empty tiles kept)."""
    z = np.asarray(tile_z, np.float64)
    if bits is None:
        return z.copy()
    q = float(2**int(bits) - 1)
    lo, hi = z[:, 0], z[:, 1]
    with np.errstate(invalid="ignore"):
        slo = np.floor(np.clip(lo, 0.0, 1.0) * q) / q
        shi = np.ceil(np.clip(hi, 0.0, 1.0) * q) / q
        # the product and quotient round: step once more where that landed inside the range
        slo = np.where(slo > lo, slo - 1.0 / q, slo)
        shi = np.where(shi < hi, shi + 1.0 / q, shi)
    return np.stack([np.where(np.isfinite(lo), slo, lo), np.where(np.isfinite(hi), shi, hi)], 1)


def work_array(n: int) -> np.ndarray:
    """An all-zero structured array of per-triangle work, ``n`` rows."""
    return np.zeros(n, dtype=[(name, np.int64) for name in WORK_FIELDS])


def _div(work: np.ndarray, rate: float) -> np.ndarray:
    return np.zeros(work.shape, np.float64) if math.isinf(rate) else work.astype(np.float64) / rate


def model(work: np.ndarray, hw: HwParams | None = None) -> Report:
    """Cycles of the per-triangle ``work`` (see :func:`work_array`) under ``hw``."""
    hw = hw or HwParams()
    work = np.asarray(work)
    if work.dtype.names is None or any(name not in work.dtype.names for name in WORK_FIELDS):
        raise ValueError(f"work must be a structured array with fields {WORK_FIELDS}")
    for name in WORK_FIELDS:
        if np.any(work[name] < 0):
            raise ValueError(f"work field {name!r} has negative counts")
    n = len(work)
    per = np.stack([
        np.full(n, float(hw.setup_cyc_per_tri)),
        _div(work["tiles"], hw.coarse_tiles_per_cyc),
        work["tiles"].astype(np.float64) * hw.cull_cyc_per_tile,
        _div(work["quads"], hw.fine_quads_per_cyc),
        _div(work["pixels"], hw.zs_px_per_cyc),
        _div(work["bytes"], hw.mem_bytes_per_cyc),
    ])  # (stages, triangles)
    latency = float(hw.setup_lat + hw.hz_lat + hw.zs_lat) if n else 0.0
    if hw.pipelined:
        cycles = float(per.max(axis=0).sum()) + latency
        winner = per.argmax(axis=0) if n else np.zeros(0, np.int64)
        bottleneck = {s: int(np.count_nonzero(winner == k)) for k, s in enumerate(STAGES)}
    else:
        cycles = float(per.sum()) + latency
        bottleneck = {s: 0 for s in STAGES}
    counts = {name: int(work[name].sum()) for name in WORK_FIELDS}
    counts["triangles"] = n
    return Report(counts, {s: float(per[k].sum()) for k, s in enumerate(STAGES)}, cycles, bottleneck)
