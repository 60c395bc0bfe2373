"""P4's structure: wedges rasterized conservatively into a cube of directions about the light,
stored at several resolutions, queried by the direction from the light's centre to a receiver.

Every segment from a receiver ``p`` to the light lies in the hull of ``p`` and the light's
bounding ball, which lies in ``C + ball(r_L)`` for the cone ``C`` of directions (from the light's
centre) of the cell that holds ``p``. So an edge goes into every cell whose cone, its planes
pushed out by ``r_L``, the edge's segment meets: conservative, whatever the cell's size, which is
why lists are long for large lights (P5's diagnosis): a cell lists edges at every distance.

Multiresolution: levels of ``2**l x 2**l`` cells a face, ``l = 0 .. log2(resolution)``. An edge
is stored at the finest level at which it covers at most ``per_level`` cells (at level 0 at the
latest), in each of those cells; a query concatenates the lists of its cell at every level.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .wedges import EdgeTable

__all__ = ["Hemicube", "build_hemicube", "cell_of"]

# face f: major axis f // 2, sign +1 for even f; (u, v) are the other two axes in order
_AXES = [(0, 1, 2), (0, 1, 2), (1, 2, 0), (1, 2, 0), (2, 0, 1), (2, 0, 1)]


@dataclasses.dataclass
class Hemicube:
    """Cells per level and their edge lists.

    Attributes:
        levels: number of levels (``log2(resolution) + 1``).
        start: per level, ``(6 * 4**l + 1,)`` CSR offsets into ``edges[l]``.
        edges: per level, edge ids.
        entries: stored (edge, cell) entries.
    """

    centre: np.ndarray
    radius: float
    levels: int
    start: list
    edges: list
    entries: int


def _face_axes(f: int) -> tuple[int, int, int, float]:
    k = f // 2
    others = [i for i in range(3) if i != k]
    return k, others[0], others[1], 1.0 if f % 2 == 0 else -1.0


def cell_of(directions: np.ndarray, level: int) -> np.ndarray:
    """Cell index (``face * n * n + row * n + col``, ``n = 2**level``) of each direction."""
    d = np.asarray(directions, np.float64)
    k = np.argmax(np.abs(d), axis=1)
    sgn = np.take_along_axis(d, k[:, None], 1)[:, 0]
    face = 2 * k + (sgn < 0)
    n = 1 << level
    out = np.zeros(len(d), np.int64)
    for f in range(6):
        sel = face == f
        if not sel.any():
            continue
        kk, i, j, s = _face_axes(f)
        major = np.abs(d[sel, kk])
        major = np.where(major > 0, major, 1.0)
        u = np.clip(((d[sel, i] / major) + 1.0) * 0.5 * n, 0, n - 1).astype(np.int64)
        v = np.clip(((d[sel, j] / major) + 1.0) * 0.5 * n, 0, n - 1).astype(np.int64)
        out[sel] = f * n * n + v * n + u
    return out


def _cell_planes(cells: np.ndarray, level: int) -> np.ndarray:
    """``(K, 5, 3)`` inward normals of each cell's cone (through the centre): four sides and the
    face's own half-space."""
    n = 1 << level
    f, rest = np.divmod(cells, n * n)
    v, u = np.divmod(rest, n)
    u0, u1 = u / n * 2.0 - 1.0, (u + 1) / n * 2.0 - 1.0
    v0, v1 = v / n * 2.0 - 1.0, (v + 1) / n * 2.0 - 1.0
    out = np.zeros((len(cells), 5, 3))
    for face in range(6):
        sel = f == face
        if not sel.any():
            continue
        k, i, j, s = _face_axes(face)
        # direction x with s * x_k > 0 and u = x_i / (s x_k) in [u0, u1]: x_i - u0 s x_k >= 0 ...
        rows = np.flatnonzero(sel)
        out[rows, 0, i], out[rows, 0, k] = 1.0, -u0[sel] * s
        out[rows, 1, i], out[rows, 1, k] = -1.0, u1[sel] * s
        out[rows, 2, j], out[rows, 2, k] = 1.0, -v0[sel] * s
        out[rows, 3, j], out[rows, 3, k] = -1.0, v1[sel] * s
        out[rows, 4, k] = s
    return out


def _segment_meets(a: np.ndarray, b: np.ndarray, planes: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """Whether segments ``a b`` meet the cones (inward normals ``planes``, apex ``centre``) with
    every plane pushed out by ``radius``."""
    t0, t1 = np.zeros(len(a)), np.ones(len(a))
    for k in range(planes.shape[1]):
        nrm = planes[:, k]
        length = np.linalg.norm(nrm, axis=1)
        fa = np.einsum("ij,ij->i", nrm, a - centre) + radius * length * (1 + 1e-9) + 1e-12
        fb = np.einsum("ij,ij->i", nrm, b - centre) + radius * length * (1 + 1e-9) + 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            t = fa / (fa - fb)
        enter = (fa < 0) & (fb >= 0)
        leave = (fa >= 0) & (fb < 0)
        out = (fa < 0) & (fb < 0)
        t0 = np.where(enter, np.maximum(t0, t), t0)
        t1 = np.where(leave, np.minimum(t1, t), t1)
        t1 = np.where(out, -1.0, t1)
    return t0 <= t1


def build_hemicube(table: EdgeTable, centre: np.ndarray, radius: float, *, resolution: int = 32,
                   per_level: int = 8) -> Hemicube:
    """The multiresolution cube for the edges of ``table`` about a light of bounding ball
    ``(centre, radius)``; ``resolution`` cells a face side at the finest level (a power of 2)."""
    if resolution < 1 or resolution & (resolution - 1):
        raise ValueError(f"resolution must be a power of 2, got {resolution!r}")
    levels = resolution.bit_length()
    centre = np.asarray(centre, np.float64)
    a_all, b_all = table.a.astype(np.float64), table.b.astype(np.float64)
    stored_edge = [[] for _ in range(levels)]
    stored_cell = [[] for _ in range(levels)]
    e = np.repeat(np.arange(len(table)), 6)
    c = np.tile(np.arange(6), len(table))
    pe = pc = np.zeros(0, np.int64)  # the previous level's (edge, cell) pairs
    for lvl in range(levels):
        hit = _segment_meets(a_all[e], b_all[e], _cell_planes(c, lvl), centre, radius)
        e, c = e[hit], c[hit]
        count = np.bincount(e, minlength=len(table))
        settle = count > per_level  # covers too many cells at this level
        if lvl == 0:
            top = settle[e]  # stays at level 0 however many faces it covers
            stored_edge[0].append(e[top])
            stored_cell[0].append(c[top])
            e, c = e[~top], c[~top]
        else:
            back = settle[pe]  # stored at the previous level, in its cells there
            stored_edge[lvl - 1].append(pe[back])
            stored_cell[lvl - 1].append(pc[back])
            keep = ~settle[e]
            e, c = e[keep], c[keep]
        if lvl == levels - 1:
            stored_edge[lvl].append(e)
            stored_cell[lvl].append(c)
            break
        pe, pc = e, c
        # children of every covered cell at the next level
        n = 1 << lvl
        f, rest = np.divmod(c, n * n)
        v, u = np.divmod(rest, n)
        kids = [(f * 4 * n * n + (2 * v + dv) * 2 * n + 2 * u + du) for dv in (0, 1) for du in (0, 1)]
        e = np.repeat(e, 4)
        c = np.stack(kids, 1).reshape(-1)
    start, edges = [], []
    entries = 0
    for lvl in range(levels):
        ee = np.concatenate(stored_edge[lvl]) if stored_edge[lvl] else np.zeros(0, np.int64)
        cc = np.concatenate(stored_cell[lvl]) if stored_cell[lvl] else np.zeros(0, np.int64)
        order = np.lexsort((ee, cc))
        cells = 6 * (1 << lvl) ** 2
        start.append(np.searchsorted(cc[order], np.arange(cells + 1)).astype(np.int32))
        edges.append(ee[order].astype(np.int32))
        entries += len(ee)
    return Hemicube(centre, float(radius), levels, start, edges, entries)
