"""A tile-based software rasterizer for shadow volumes: projection, clipping, depth and stencil.

Conventions (one place, every pass obeys them):

- Projection: pinhole camera, square pixels, near plane at eye depth ``n``, far plane at infinity.
  Clip coordinates ``(X, Y, Z, W)`` of a homogeneous point ``(p, h)`` are ``X = e_r / tan_w``,
  ``Y = e_u / tan_h``, ``Z = e_f - n h``, ``W = e_f`` (``e`` the point in the camera's frame), so
  window depth ``Z / W = 1 - n h / e_f`` is 0 on the near plane and exactly 1 at infinity.
- Clipping in homogeneous space against the near plane ``Z >= 0`` and a guard band
  ``|X|, |Y| <= g W`` (``g = 2``, or wider where a receiver projects farther out: nothing
  outside it reaches a sample). An edge is always cut from its
  lexicographically smaller end, so two polygons sharing an edge get bit-identical new vertices.
- Window coordinates: pixel ``(row, col)`` spans ``[col, col + 1) x [row, row + 1)``, rows down.
- Watertight coverage: every edge function is evaluated from the edge's lexicographically smaller
  end (so the two polygons sharing an edge get exactly opposite values) and a sample exactly on
  an edge goes to the side a perturbation ``(+eps, +eps**2)`` of the sample falls on. A sample is
  thus covered by exactly one of two polygons that share an edge.
- Tiles of 8x8 pixels. Work is binned per (polygon, tile) pair by the polygon's screen bounds;
  one thread takes one tile and every pair in it, so no two threads touch one pixel.
- Samples: every pixel has one sample position. For the stencil pass it is the projection of
  the pixel's receiver (so the test is about the receiver itself, not a point near it), or the
  pixel centre where there is none (background, window depth 1). The receiver offset can move a
  projection several pixels from its pixel (grazing views), so a sample belongs to the tile its
  *projection* lands in (tiles on the image border reach out to the samples beyond it), and the
  tile's low-resolution depth bounds are those of the samples it holds: every polygon that can
  cover a sample is binned to the tile that tests it, and the tiles counted are the
  rasterizer's own 8x8 tiles of the window.
- Depth test of a shadow-volume fragment (``LESS``): the fragment passes when the polygon's plane
  separates the eye from the receiver (the crossing lies strictly between them). It is the sign
  of one float64 plane evaluation, not a comparison of two rounded depths. Dark caps lie at
  infinity and never pass; on background pixels every finite polygon passes.
- Shortcuts of the stencil pass, none of which changes a result: a tile whose samples' box lies
  inside a polygon by a proven rounding margin takes every sample without edge tests
  (``_tile_inside``); a tile's samples are read sorted by y, so a polygon's rows are one run; per
  one-pixel band of them the polygon's x-extent (``_band_span``) rejects samples beyond it; and a
  sample's edge tests start from the edge that rejected the previous sample. ``_REFERENCE = True``
  turns them off (and the sharing of passes in :class:`StencilSetup`), for the tests.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import warp as wp

from ..camera import Camera

wp.set_module_options({"enable_backward": False})

__all__ = ["TILE", "Frame", "PassResult", "Polygons", "StencilSetup", "View", "bin_pairs", "depth_prepass",
           "frame_from_samples", "setup_polygons", "window_plane"]

#: Tile edge [pixels].
TILE = 8
#: Guard band half-width in normalized device coordinates.
GUARD = 2.0
#: Most vertices of one polygon after clipping (a quad gains at most one per clip plane).
MAXV = 10
#: Margin [window depth] by which tile culling must clear the low-resolution bounds.
Z_MARGIN = 1e-9
#: Private: ``True`` runs every stencil pass as before its shortcuts (each sample of a tile through
#: the per-sample float64 tests, no pass shared between modes), the path they are tested against.
_REFERENCE = False

KIND_QUAD, KIND_LIGHT_CAP, KIND_DARK_CAP = 0, 1, 2
CULL_NONE, CULL_UNTOUCHED, CULL_SCISSOR, CULL_BOUNDS, CULL_ZPASS, CULL_ZFAIL = 0, 1, 2, 3, 4, 5
#: Per-pair modes; ``SKIP``: a polygon the mode does not draw (its pair counts as untouched).
ZPASS, ZFAIL, SKIP = 0, 1, 2


@dataclasses.dataclass(frozen=True)
class View:
    """A camera's projection onto a ``width x height`` image with near plane ``near`` and a guard
    band ``|X|, |Y| <= guard W`` (polygons are clipped to it; every sample must lie inside it)."""

    camera: Camera
    width: int
    height: int
    near: float
    guard: float = GUARD

    @property
    def tan_h(self) -> float:
        return math.tan(math.radians(self.camera.fov_y_deg) * 0.5)

    @property
    def tan_w(self) -> float:
        return self.tan_h * self.width / self.height

    @property
    def focal_px(self) -> float:
        """Pixels per unit of ``e_r / e_f``."""
        return 0.5 * self.height / self.tan_h

    @property
    def eye(self) -> np.ndarray:
        return np.asarray(self.camera.position, dtype=np.float64)

    def matrix(self) -> np.ndarray:
        """``(4, 4)`` float64 from homogeneous world points to clip coordinates."""
        r, u, f = self.camera.basis()
        e = self.eye
        return np.array([[*(r / self.tan_w), -(r @ e) / self.tan_w],
                         [*(u / self.tan_h), -(u @ e) / self.tan_h],
                         [*f, -(f @ e) - self.near],
                         [*f, -(f @ e)]])

    def depth(self, points: np.ndarray) -> np.ndarray:
        """Window depth of finite points ``(N, 3)``."""
        f = self.camera.basis()[2]
        return 1.0 - self.near / ((np.asarray(points, np.float64) - self.eye) @ f)

    def window(self, points: np.ndarray) -> np.ndarray:
        """``(N, 2)`` window coordinates of finite points."""
        c = _homog(np.asarray(points, np.float64), 1.0) @ self.matrix().T
        return np.stack([(c[:, 0] / c[:, 3] + 1.0) * 0.5 * self.width,
                         (1.0 - c[:, 1] / c[:, 3]) * 0.5 * self.height], axis=1)

    def pixel_rays(self) -> np.ndarray:
        """``(H*W, 3)`` float64 unit directions through the pixel centres (as :meth:`Camera.rays`)."""
        r, u, f = self.camera.basis()
        cols = (np.arange(self.width) + 0.5) / self.width * 2.0 - 1.0
        rows = 1.0 - (np.arange(self.height) + 0.5) / self.height * 2.0
        x = np.tile(cols * self.tan_w, self.height)
        y = np.repeat(rows * self.tan_h, self.width)
        d = f[None, :] + x[:, None] * r[None, :] + y[:, None] * u[None, :]
        return d / np.linalg.norm(d, axis=1, keepdims=True)


def _homog(p: np.ndarray, w: float) -> np.ndarray:
    return np.concatenate([p, np.full(p.shape[:-1] + (1,), w)], axis=-1)


def _lex_greater(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    neq = a != b
    first = np.argmax(neq, axis=-1)[..., None]
    return neq.any(axis=-1) & (np.take_along_axis(a, first, -1)[..., 0] > np.take_along_axis(b, first, -1)[..., 0])


def _compact(values: np.ndarray, keep: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Move the kept slots of each row to its front."""
    pos = np.cumsum(keep, axis=1) - 1
    out = np.zeros((len(values), width) + values.shape[2:], values.dtype)
    rows, cols = np.nonzero(keep)
    out[rows, pos[rows, cols]] = values[rows, cols]
    return out, keep.sum(axis=1)


def clip(poly: np.ndarray, count: np.ndarray, plane: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Clip convex polygons ``(P, V, 4)`` with ``count`` vertices to ``plane . x >= 0``."""
    p, v, _ = poly.shape
    valid = np.arange(v)[None, :] < count[:, None]
    cut = np.flatnonzero(np.any(valid & (poly @ plane < 0.0), axis=1))
    out = np.zeros((p, v + 1, 4))
    out[:, :v] = poly
    count = count.copy()
    if len(cut):
        out[cut], count[cut] = _clip_rows(poly[cut], count[cut], plane)
    return out, count


def _clip_rows(poly: np.ndarray, count: np.ndarray, plane: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p, v, _ = poly.shape
    idx = np.arange(v)[None, :]
    valid = idx < count[:, None]
    nxt = (idx + 1) % np.maximum(count[:, None], 1)
    a = poly
    b = np.take_along_axis(poly, nxt[:, :, None], axis=1)
    da, db = a @ plane, b @ plane
    ina, inb = da >= 0.0, db >= 0.0
    cross = valid & (ina != inb)
    swap = _lex_greater(a, b)
    p0, p1 = np.where(swap[..., None], b, a), np.where(swap[..., None], a, b)
    d0, d1 = np.where(swap, db, da), np.where(swap, da, db)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(cross, d0 / (d0 - d1), 0.0)
    x = p0 + t[..., None] * (p1 - p0)
    keep_a = valid & ina
    # slot i emits a (if inside) then the crossing point: interleave into 2v slots
    both = np.stack([a, x], axis=2).reshape(p, 2 * v, 4)
    keep = np.stack([keep_a, cross], axis=2).reshape(p, 2 * v)
    return _compact(both, keep, v + 1)


@dataclasses.dataclass
class Polygons:
    """Clipped, projected polygons ready for the kernels (see the module docstring).

    Attributes:
        count: ``(P,)`` vertices per polygon.
        xy: ``(P, MAXV, 2)`` window coordinates.
        z: ``(P, MAXV)`` window depths.
        edges: ``(P, MAXV, 4)`` every edge as ``(px, py, qx, qy)``, smaller end first.
        esig: ``(P, MAXV)`` +-1: the interior is where ``esig * edge function > 0``.
        plane: ``(P, 4)`` world plane (zero for dark caps).
        eyeside: ``(P,)`` sign of the plane at the eye.
        sign: ``(P,)`` stencil increment: +weight front-facing, -weight back-facing.
        kind: ``(P,)`` quad, light cap or dark cap.
        zabc: ``(P, 3)`` window depth ``a x + b y + c`` over the window.
        zrange: ``(P, 2)`` min and max vertex depth.
        bbox: ``(P, 4)`` ``x0, y0, x1, y1``.
        group: ``(P,)`` volume (or triangle id, for scene triangles).
        source: ``(P,)`` index of the input polygon.
    """

    count: np.ndarray
    xy: np.ndarray
    z: np.ndarray
    edges: np.ndarray
    esig: np.ndarray
    plane: np.ndarray
    eyeside: np.ndarray
    sign: np.ndarray
    kind: np.ndarray
    zabc: np.ndarray
    zrange: np.ndarray
    bbox: np.ndarray
    group: np.ndarray
    source: np.ndarray

    def __len__(self) -> int:
        return len(self.count)

    def take(self, sel: np.ndarray) -> Polygons:
        return Polygons(**{f.name: getattr(self, f.name)[sel] for f in dataclasses.fields(self)})

    @staticmethod
    def concat(parts: list[Polygons]) -> Polygons:
        return Polygons(**{f.name: np.concatenate([getattr(p, f.name) for p in parts])
                           for f in dataclasses.fields(Polygons)})


def clip_planes(poly: np.ndarray, count: np.ndarray, planes) -> tuple[np.ndarray, np.ndarray]:
    """Clip polygons ``(P, V, 4)`` (padded to ``MAXV`` corners) to every plane of ``planes``, in turn."""
    out = np.zeros((len(poly), MAXV, 4))
    out[:, :poly.shape[1]] = poly
    for plane in planes:
        out, count = clip(out, count, np.asarray(plane, np.float64))
        out = out[:, :MAXV]
    return out, count


def clip_to_view(view: View, homog: np.ndarray, count: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Clip world polygons ``(P, V, 4)`` to the view (near plane, guard band); returns clip
    coordinates and counts."""
    return clip_planes(homog @ view.matrix().T, count,
                       ((0, 0, 1, 0), (-1, 0, 0, view.guard), (1, 0, 0, view.guard), (0, -1, 0, view.guard),
                        (0, 1, 0, view.guard)))


def window_plane(view: View, planes: np.ndarray) -> np.ndarray:
    """``(G, 3)`` coefficients ``a, b, c``: window depth ``a x + b y + c`` of world ``planes``
    ``(G, 4)`` at window position ``(x, y)`` (``nan`` where a plane holds the eye's view axis)."""
    a, b, cc, d = np.linalg.inv(view.matrix()).T @ np.asarray(planes, np.float64).reshape(-1, 4).T
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.stack([-a * (2.0 / view.width) / cc, b * (2.0 / view.height) / cc, -(-a + b + d) / cc], 1)


def setup_polygons(view: View, homog: np.ndarray, count: np.ndarray, plane: np.ndarray, kind: np.ndarray,
                   weight: np.ndarray, group: np.ndarray) -> Polygons:
    """Clip, project and set up polygons ``(P, V, 4)`` (homogeneous world corners, ``count`` each).

    ``plane`` ``(P, 4)`` is each polygon's world plane oriented along its outward normal (its
    corners run counter-clockwise seen from that side); ``weight`` its stencil weight.
    """
    n_in = len(homog)
    c, count = clip_to_view(view, homog, np.asarray(count, np.int64).copy())
    with np.errstate(divide="ignore", invalid="ignore"):
        w = c[..., 3]
        xy = np.stack([(c[..., 0] / w + 1.0) * 0.5 * view.width, (1.0 - c[..., 1] / w) * 0.5 * view.height], -1)
        z = c[..., 2] / w
    idx = np.arange(MAXV)[None, :]
    valid = idx < count[:, None]
    xy = np.where(valid[..., None], xy, 0.0)
    z = np.where(valid, z, 0.0)
    # drop a vertex equal to the next one (directional far corners, clipped duplicates)
    nxt = (idx + 1) % np.maximum(count[:, None], 1)
    same = np.all(xy == np.take_along_axis(xy, nxt[..., None], 1), axis=-1)
    keep = valid & ~same
    xyz, count = _compact(np.concatenate([xy, z[..., None]], -1), keep, MAXV)
    xy, z = xyz[..., :2], xyz[..., 2]
    valid = idx < count[:, None]
    nxt = (idx + 1) % np.maximum(count[:, None], 1)
    q = np.take_along_axis(xy, nxt[..., None], 1)
    area = 0.5 * np.sum(np.where(valid, xy[..., 0] * q[..., 1] - q[..., 0] * xy[..., 1], 0.0), axis=1)
    eye = _homog(view.eye, 1.0)
    plane = np.asarray(plane, np.float64)
    eyeval = plane @ eye
    kind = np.asarray(kind, np.int32)
    live = (count >= 3) & (area != 0.0) & np.all(np.isfinite(xy), axis=(1, 2))
    live &= (eyeval != 0.0) | (kind == KIND_DARK_CAP)
    sel = np.flatnonzero(live)
    xy, z, count, area, q, valid = xy[sel], z[sel], count[sel], area[sel], q[sel], valid[sel]
    swap = _lex_greater(xy, q)
    lo, hi = np.where(swap[..., None], q, xy), np.where(swap[..., None], xy, q)
    edges = np.concatenate([lo, hi], -1)
    edges[~valid] = 0.0
    esig = np.where(valid, np.sign(area)[:, None] * np.where(swap, -1.0, 1.0), 0.0)
    # window y runs down, so a polygon facing the eye has negative area
    front = area < 0.0
    sign = np.where(front, 1, -1) * np.asarray(weight, np.int64)[sel]
    za, zb, zc = window_plane(view, plane[sel]).T
    zmin = np.where(valid, z, np.inf).min(1)
    zmax = np.where(valid, z, -np.inf).max(1)
    dark = kind[sel] == KIND_DARK_CAP
    flat = dark | ~np.isfinite(za) | ~np.isfinite(zb) | ~np.isfinite(zc)
    zabc = np.where(flat[:, None], np.stack([np.zeros_like(zmin), np.zeros_like(zmin), 0.5 * (zmin + zmax)], 1),
                    np.stack([za, zb, zc], 1))
    zabc[dark] = (0.0, 0.0, 1.0)
    bx = np.where(valid, xy[..., 0], np.inf).min(1), np.where(valid, xy[..., 1], np.inf).min(1)
    tx = np.where(valid, xy[..., 0], -np.inf).max(1), np.where(valid, xy[..., 1], -np.inf).max(1)
    return Polygons(
        count=count.astype(np.int32), xy=xy, z=z, edges=edges, esig=esig,
        plane=np.where(dark[:, None], 0.0, plane[sel]), eyeside=np.sign(eyeval[sel]),
        sign=sign.astype(np.int32), kind=kind[sel], zabc=zabc, zrange=np.stack([zmin, zmax], 1),
        bbox=np.stack([bx[0], bx[1], tx[0], tx[1]], 1), group=np.asarray(group, np.int32)[sel],
        source=np.arange(n_in, dtype=np.int32)[sel])


@dataclasses.dataclass
class Frame:
    """Per-pixel samples and the low-resolution depth buffer.

    Attributes:
        xy: ``(H*W, 2)`` sample positions.
        point: ``(H*W, 3)`` the receiver at each pixel (zero on background).
        depth: ``(H*W,)`` window depth of the receiver (1 on background).
        background: ``(H*W,)`` whether the pixel has no receiver.
        tile_box: ``(T, 4)`` bounds of each tile's samples (``inf, inf, -inf, -inf`` if none).
        tile_z: ``(T, 2)`` zmin and zmax of each tile's depths (the low-resolution buffer).
        tile_start: ``(T + 1,)`` tile ``t`` holds samples ``tile_sample[tile_start[t]:tile_start[t + 1]]``.
        tile_sample: ``(H*W,)`` pixels by the tile their sample lands in (then by pixel).
        extent: ``(4,)`` bounds of every sample and of the tile grid: where binning must reach.
    """

    view: View
    xy: np.ndarray
    point: np.ndarray
    depth: np.ndarray
    background: np.ndarray
    tile_box: np.ndarray
    tile_z: np.ndarray
    tile_start: np.ndarray
    tile_sample: np.ndarray
    extent: np.ndarray

    @property
    def tiles_x(self) -> int:
        return -(-self.view.width // TILE)

    @property
    def tiles_y(self) -> int:
        return -(-self.view.height // TILE)


def sample_tiles(view: View, xy: np.ndarray) -> np.ndarray:
    """``(N,)`` the tile each sample position ``(N, 2)`` lands in (clamped to the border tiles)."""
    tx, ty = -(-view.width // TILE), -(-view.height // TILE)
    cx = np.clip(np.floor(xy[:, 0] / TILE), 0, tx - 1).astype(np.int64)
    cy = np.clip(np.floor(xy[:, 1] / TILE), 0, ty - 1).astype(np.int64)
    return cy * tx + cx


def _per_tile(values: np.ndarray, tile: np.ndarray, tiles: int, fill: float, reduce) -> np.ndarray:
    out = np.full(tiles, fill)
    reduce.at(out, tile, values)
    return out


def frame_from_samples(view: View, pixel: np.ndarray, points: np.ndarray) -> Frame:
    """The frame of receivers ``points`` ``(N, 3)`` at flat pixels ``pixel``."""
    n = view.width * view.height
    cols = np.tile(np.arange(view.width) + 0.5, view.height)
    rows = np.repeat(np.arange(view.height) + 0.5, view.width)
    xy = np.stack([cols, rows], 1)
    point = np.zeros((n, 3))
    depth = np.ones(n)
    background = np.ones(n, bool)
    pts = np.asarray(points, np.float32).astype(np.float64)
    if len(pts):
        xy[pixel] = view.window(pts)
        point[pixel] = pts
        depth[pixel] = view.depth(pts)
        background[pixel] = False
    if not np.all(np.isfinite(xy)):
        raise ValueError("receivers must project to finite window positions (in front of the camera)")
    tiles_x, tiles_y = -(-view.width // TILE), -(-view.height // TILE)
    nt = tiles_x * tiles_y
    tile = sample_tiles(view, xy)
    order = np.lexsort((np.arange(n), tile))
    start = np.searchsorted(tile[order], np.arange(nt + 1)).astype(np.int32)
    box = np.stack([_per_tile(xy[:, 0], tile, nt, np.inf, np.minimum),
                    _per_tile(xy[:, 1], tile, nt, np.inf, np.minimum),
                    _per_tile(xy[:, 0], tile, nt, -np.inf, np.maximum),
                    _per_tile(xy[:, 1], tile, nt, -np.inf, np.maximum)], 1)
    tz = np.stack([_per_tile(depth, tile, nt, np.inf, np.minimum), _per_tile(depth, tile, nt, -np.inf, np.maximum)], 1)
    extent = np.array([min(0.0, xy[:, 0].min()), min(0.0, xy[:, 1].min()), max(tiles_x * TILE, xy[:, 0].max()),
                       max(tiles_y * TILE, xy[:, 1].max())])
    return Frame(view, xy, point, depth, background, box, tz, start, order.astype(np.int32), extent)


def bin_pairs(polys: Polygons, tiles_x: int, tiles_y: int, *, dilate: float = 0.0,
              extent: np.ndarray | None = None, threads: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(polygon, tile) pairs, sorted by tile (then polygon): per tile row a polygon reaches, the
    tiles its x-extent within that row's band reaches (a long thin polygon across the window gets
    a few tiles a row, not its whole bounding box). A tile is its 8x8 cell of the window, grown
    by ``dilate`` pixels; the border tiles reach out to ``extent`` (``x0, y0, x1, y1``, the bounds
    of samples that land beyond the grid and belong to them; default the grid itself).

    Returns ``pair_poly`` ``(K,)`` and ``tile_start`` ``(tiles + 1,)``."""
    ex = np.array([0.0, 0.0, tiles_x * TILE, tiles_y * TILE]) if extent is None else np.asarray(extent, np.float64)
    n = len(polys)
    if not n:
        return np.zeros(0, np.int32), np.zeros(tiles_x * tiles_y + 1, np.int32)
    args = [_wp(polys.xy.reshape(-1, 2), wp.vec2d), _wp(polys.count, wp.int32), _wp(polys.bbox, wp.vec4d), tiles_x,
            tiles_y, float(dilate), wp.vec4d(*ex)]
    counts = wp.zeros(n, dtype=wp.int32, device="cpu")
    _launch_polys(bin_count_kernel, n, args, [counts], threads)
    per = counts.numpy().astype(np.int64)
    offset = np.concatenate([[0], np.cumsum(per)])
    k = int(offset[-1])
    pair_poly = wp.zeros(max(k, 1), dtype=wp.int32, device="cpu")
    pair_tile = wp.zeros(max(k, 1), dtype=wp.int32, device="cpu")
    _launch_polys(bin_fill_kernel, n, args + [_wp(offset[:-1].astype(np.int64), wp.int64)], [pair_poly, pair_tile],
                  threads)
    tile = pair_tile.numpy()[:k]
    order = np.argsort(tile, kind="stable")  # pairs come in polygon order: stable keeps it per tile
    start = np.searchsorted(tile[order], np.arange(tiles_x * tiles_y + 1)).astype(np.int32)
    return pair_poly.numpy()[:k][order], start


def _launch_polys(kernel, n: int, inputs: list, outputs: list, threads: int | None):
    from ..parallel import launch_chunked

    launch_chunked(kernel, n, inputs=inputs, outputs=outputs, threads=threads, min_chunk=1024, chunks_per_thread=4)


# ---------------------------------------------------------------------------------------------
# kernels


@wp.struct
class PolyArrays:
    """:class:`Polygons` on the device (edges and signs ``MAXV`` slots a polygon)."""

    count: wp.array[wp.int32]
    edges: wp.array[wp.vec4d]
    esig: wp.array[wp.float64]
    plane: wp.array[wp.vec4d]
    eyeside: wp.array[wp.float64]
    sign: wp.array[wp.int32]
    kind: wp.array[wp.int32]
    zabc: wp.array[wp.vec3d]
    zrange: wp.array[wp.vec2d]
    bbox: wp.array[wp.vec4d]
    group: wp.array[wp.int32]


@wp.struct
class SampleArrays:
    """A :class:`Frame`'s per-pixel samples on the device, and its tiles' bounds."""

    xy: wp.array[wp.vec2d]
    point: wp.array[wp.vec3d]
    depth: wp.array[wp.float64]
    eye_depth: wp.array[wp.float64]
    background: wp.array[wp.int32]
    tile_box: wp.array[wp.vec4d]
    tile_z: wp.array[wp.vec2d]
    tile_start: wp.array[wp.int32]
    tile_sample: wp.array[wp.int32]
    # each tile's samples again, sorted by window y (then pixel), with their positions alongside:
    # a polygon's rows of samples are one contiguous run, read without an indirection
    ysort_sample: wp.array[wp.int32]
    ysort_xy: wp.array[wp.vec2d]


@wp.func
def _covers(edges: wp.array[wp.vec4d], esig: wp.array[wp.float64], v0: int, nv: int, x: wp.float64,
            y: wp.float64, slack: wp.float64) -> bool:
    """Watertight coverage of sample ``(x, y)``; with ``slack > 0``, coverage of the polygon grown
    by ``slack`` pixels (no tie rule needed)."""
    zero = wp.float64(0.0)
    for i in range(nv):
        e = edges[v0 + i]
        f = (e[2] - e[0]) * (y - e[1]) - (e[3] - e[1]) * (x - e[0])
        s = esig[v0 + i]
        if slack > zero:
            length = wp.sqrt((e[2] - e[0]) * (e[2] - e[0]) + (e[3] - e[1]) * (e[3] - e[1]))
            if s * f < -slack * length:
                return False
        else:
            if f == zero:
                f = -(e[3] - e[1])
                if f == zero:
                    f = e[2] - e[0]
            if s * f <= zero:
                return False
    return True


@wp.func
def _uncovering_edge(edges: wp.array[wp.vec4d], esig: wp.array[wp.float64], v0: int, nv: int, x: wp.float64,
                     y: wp.float64, first: int) -> int:
    """:func:`_covers` with no slack, the edges tried from ``first`` on (the one that failed the
    last sample usually fails the next): -1 where the sample is covered, else an edge it is
    outside of. Each edge's test is :func:`_covers`' own, so the answer is the same in any order."""
    zero = wp.float64(0.0)
    i = first
    for _n in range(nv):
        e = edges[v0 + i]
        f = (e[2] - e[0]) * (y - e[1]) - (e[3] - e[1]) * (x - e[0])
        if f == zero:
            f = -(e[3] - e[1])
            if f == zero:
                f = e[2] - e[0]
        if esig[v0 + i] * f <= zero:
            return i
        i += 1
        if i == nv:
            i = 0
    return -1


@wp.func
def _band_span(edges: wp.array[wp.vec4d], v0: int, nv: int, lo: wp.float64, hi: wp.float64) -> wp.vec2d:
    """The x-extent of a convex polygon within the band ``lo <= y <= hi``, its edges clipped to the
    band, widened by a relative margin (1e-7, far above the rounding of the clipping and of the
    edge functions, as in :func:`_band_columns`): a sample of the band outside it is one
    :func:`_covers` does not cover. Empty (``x0 > x1``) where the polygon misses the band."""
    xmin = wp.float64(1.0e300)
    xmax = wp.float64(-1.0e300)
    big = wp.float64(0.0)
    zero = wp.float64(0.0)
    one = wp.float64(1.0)
    for i in range(nv):
        e = edges[v0 + i]
        if wp.max(e[1], e[3]) < lo or wp.min(e[1], e[3]) > hi:
            continue
        t0 = zero
        t1 = one
        dy = e[3] - e[1]
        if dy != zero:
            ta = (lo - e[1]) / dy
            tb = (hi - e[1]) / dy
            t0 = wp.clamp(wp.min(ta, tb), zero, one)
            t1 = wp.clamp(wp.max(ta, tb), zero, one)
        x0 = e[0] + t0 * (e[2] - e[0])
        x1 = e[0] + t1 * (e[2] - e[0])
        xmin = wp.min(xmin, wp.min(x0, x1))
        xmax = wp.max(xmax, wp.max(x0, x1))
        big = wp.max(big, wp.max(wp.abs(e[0]), wp.abs(e[2])))
    pad = wp.float64(1.0e-7) * (one + big)
    return wp.vec2d(xmin - pad, xmax + pad)


@wp.func
def _tile_outside(edges: wp.array[wp.vec4d], esig: wp.array[wp.float64], v0: int, nv: int, box: wp.vec4d) -> bool:
    """Whether the rectangle ``box`` lies entirely outside one edge (with a relative margin)."""
    for i in range(nv):
        e = edges[v0 + i]
        s = esig[v0 + i]
        dx = e[2] - e[0]
        dy = e[3] - e[1]
        margin = wp.float64(1.0e-9) * (wp.abs(dx) + wp.abs(dy)) * (wp.abs(box[2]) + wp.abs(box[3]) + wp.float64(1.0))
        out = True
        for k in range(4):
            x = box[0]
            y = box[1]
            if k == 1 or k == 3:
                x = box[2]
            if k >= 2:
                y = box[3]
            f = dx * (y - e[1]) - dy * (x - e[0])
            if s * f >= -margin:
                out = False
        if out:
            return True
    return False


@wp.func
def _tile_inside(edges: wp.array[wp.vec4d], esig: wp.array[wp.float64], v0: int, nv: int, box: wp.vec4d) -> bool:
    """Whether every point of the rectangle ``box`` is one that :func:`_covers` (no slack) covers.

    Per edge, the computed edge function ``g`` (the rounded ``dx``, ``dy`` of :func:`_covers`, so
    ``g`` is affine in ``(x, y)`` before rounding) must exceed ``margin`` at the four corners. The
    rounding of one evaluation is below ``4 u (|dx| + |dy|) (|x| + |y| + |e0| + |e1|)``
    (``u = 2**-53``, an FMA or not), far below ``margin``; the exact ``g`` at a point of the box is
    at least its least corner value, so ``_covers``' rounded value there is strictly positive:
    the sample is covered, and no tie rule applies."""
    big = wp.max(wp.max(wp.abs(box[0]), wp.abs(box[1])), wp.max(wp.abs(box[2]), wp.abs(box[3])))
    for i in range(nv):
        e = edges[v0 + i]
        s = esig[v0 + i]
        dx = e[2] - e[0]
        dy = e[3] - e[1]
        margin = wp.float64(1.0e-9) * (wp.abs(dx) + wp.abs(dy)) * (
            wp.float64(2.0) * big + wp.abs(e[0]) + wp.abs(e[1]) + wp.float64(1.0))
        for k in range(4):
            x = box[0]
            y = box[1]
            if k == 1 or k == 3:
                x = box[2]
            if k >= 2:
                y = box[3]
            f = dx * (y - e[1]) - dy * (x - e[0])
            if s * f <= margin:
                return False
    return True


@wp.func
def _tile_pixel(t: int, q: int, tiles_x: int, width: int, height: int) -> int:
    """Flat index of pixel ``q`` (row-major, 0..63) of tile ``t``, or -1 outside the image."""
    px = (t % tiles_x) * TILE + q % TILE
    py = (t // tiles_x) * TILE + q // TILE
    if px >= width or py >= height:
        return -1
    return py * width + px


@wp.func
def _sample_quad(s: wp.vec2d, t: int, tiles_x: int) -> int:
    """The 2x2 quad (0..15) of tile ``t`` that sample position ``s`` lands in (clamped to the tile)."""
    qx = wp.clamp(int(wp.floor(s[0])) - (t % tiles_x) * TILE, 0, TILE - 1) // 2
    qy = wp.clamp(int(wp.floor(s[1])) - (t // tiles_x) * TILE, 0, TILE - 1) // 2
    return qy * (TILE // 2) + qx


@wp.func
def _tile_zrange(abc: wp.vec3d, zr: wp.vec2d, box: wp.vec4d) -> wp.vec2d:
    z0 = abc[0] * box[0] + abc[1] * box[1] + abc[2]
    z1 = abc[0] * box[2] + abc[1] * box[1] + abc[2]
    z2 = abc[0] * box[0] + abc[1] * box[3] + abc[2]
    z3 = abc[0] * box[2] + abc[1] * box[3] + abc[2]
    lo = wp.max(wp.min(wp.min(z0, z1), wp.min(z2, z3)), zr[0])
    hi = wp.min(wp.max(wp.max(z0, z1), wp.max(z2, z3)), zr[1])
    return wp.vec2d(lo, hi)


@wp.func
def _band_columns(xy: wp.array[wp.vec2d], v0: int, nv: int, lo: wp.float64, hi: wp.float64, dilate: wp.float64,
                  tiles_x: int) -> wp.vec2i:
    """The tile columns a convex polygon's x-extent within the band ``lo <= y <= hi`` reaches
    (its edges clipped to the band; a relative margin so rounding can only widen it); ``(1, 0)``
    where it misses the band."""
    xmin = wp.float64(1.0e300)
    xmax = wp.float64(-1.0e300)
    zero = wp.float64(0.0)
    one = wp.float64(1.0)
    for i in range(nv):
        a = xy[v0 + i]
        b = xy[v0 + (i + 1) % nv]
        if wp.max(a[1], b[1]) < lo or wp.min(a[1], b[1]) > hi:
            continue
        t0 = zero
        t1 = one
        dy = b[1] - a[1]
        if dy != zero:
            ta = (lo - a[1]) / dy
            tb = (hi - a[1]) / dy
            t0 = wp.clamp(wp.min(ta, tb), zero, one)
            t1 = wp.clamp(wp.max(ta, tb), zero, one)
        x0 = a[0] + t0 * (b[0] - a[0])
        x1 = a[0] + t1 * (b[0] - a[0])
        xmin = wp.min(xmin, wp.min(x0, x1))
        xmax = wp.max(xmax, wp.max(x0, x1))
    if xmin > xmax:
        return wp.vec2i(1, 0)
    pad = wp.float64(1.0e-7) * (one + wp.max(wp.abs(xmin), wp.abs(xmax))) + dilate
    size = wp.float64(TILE)
    c0 = wp.clamp(int(wp.floor((xmin - pad) / size)), 0, tiles_x - 1)
    c1 = wp.clamp(int(wp.floor((xmax + pad) / size)), 0, tiles_x - 1)
    return wp.vec2i(c0, c1)


@wp.func
def _band_rows(bbox: wp.vec4d, tiles_y: int, dilate: wp.float64, ex: wp.vec4d) -> wp.vec2i:
    """The tile rows a polygon's bounds reach (``(1, 0)`` where they miss the samples' extent)."""
    if bbox[2] + dilate < ex[0] or bbox[3] + dilate < ex[1] or bbox[0] - dilate > ex[2] or bbox[1] - dilate > ex[3]:
        return wp.vec2i(1, 0)
    size = wp.float64(TILE)
    r0 = wp.clamp(int(wp.floor((bbox[1] - dilate) / size)), 0, tiles_y - 1)
    r1 = wp.clamp(int(wp.floor((bbox[3] + dilate) / size)), 0, tiles_y - 1)
    return wp.vec2i(r0, r1)


@wp.func
def _band(row: int, tiles_y: int, dilate: wp.float64, ex: wp.vec4d) -> wp.vec2d:
    """Row ``row``'s band of window y, grown by ``dilate``; the border rows reach the extent."""
    size = wp.float64(TILE)
    lo = wp.float64(row) * size
    hi = wp.float64(row + 1) * size
    if row == 0:
        lo = wp.min(ex[1], wp.float64(0.0))
    if row == tiles_y - 1:
        hi = wp.max(ex[3], wp.float64(tiles_y) * size)
    return wp.vec2d(lo - dilate, hi + dilate)


@wp.kernel
def bin_count_kernel(base: int, xy: wp.array[wp.vec2d], count: wp.array[wp.int32], bbox: wp.array[wp.vec4d],
                     tiles_x: int, tiles_y: int, dilate: wp.float64, ex: wp.vec4d, out: wp.array[wp.int32]):
    p = base + wp.tid()
    rows = _band_rows(bbox[p], tiles_y, dilate, ex)
    n = int(0)
    for r in range(rows[0], rows[1] + 1):
        band = _band(r, tiles_y, dilate, ex)
        c = _band_columns(xy, p * MAXV, count[p], band[0], band[1], dilate, tiles_x)
        if c[1] >= c[0]:
            n += c[1] - c[0] + 1
    out[p] = n


@wp.kernel
def bin_fill_kernel(base: int, xy: wp.array[wp.vec2d], count: wp.array[wp.int32], bbox: wp.array[wp.vec4d],
                    tiles_x: int, tiles_y: int, dilate: wp.float64, ex: wp.vec4d, offset: wp.array[wp.int64],
                    pair_poly: wp.array[wp.int32], pair_tile: wp.array[wp.int32]):
    p = base + wp.tid()
    rows = _band_rows(bbox[p], tiles_y, dilate, ex)
    k = offset[p]
    for r in range(rows[0], rows[1] + 1):
        band = _band(r, tiles_y, dilate, ex)
        c = _band_columns(xy, p * MAXV, count[p], band[0], band[1], dilate, tiles_x)
        for col in range(c[0], c[1] + 1):
            pair_poly[k] = p
            pair_tile[k] = r * tiles_x + col
            k += wp.int64(1)


@wp.kernel
def stencil_kernel(
    base: int,
    tiles: wp.array[wp.int32],
    tile_start: wp.array[wp.int32],
    pair_poly: wp.array[wp.int32],
    pair_mode: wp.array[wp.int32],
    P: PolyArrays,
    scissor: wp.array[wp.vec4d],
    bounds: wp.array[wp.vec2d],
    S: SampleArrays,
    width: int,
    height: int,
    tiles_x: int,
    hz: int,
    use_bounds: int,
    depth_test: int,
    shortcut: int,
    stencil: wp.array[wp.int32],
    work: wp.array[wp.int32],
    p_code: wp.array[wp.int32],
    p_quads: wp.array[wp.int32],
    p_pixels: wp.array[wp.int32],
    p_pass: wp.array[wp.int32],
    p_upd: wp.array[wp.int32],
):
    t = tiles[base + wp.tid()]
    box = S.tile_box[t]
    tz = S.tile_z[t]
    eps = wp.float64(Z_MARGIN)
    for k in range(tile_start[t], tile_start[t + 1]):
        p = pair_poly[k]
        v0 = p * MAXV
        nv = P.count[p]
        b = P.bbox[p]
        if pair_mode[k] == SKIP:
            p_code[k] = CULL_UNTOUCHED
            continue
        outside = b[2] < box[0] or b[0] > box[2] or b[3] < box[1] or b[1] > box[3]
        if outside or _tile_outside(P.edges, P.esig, v0, nv, box):
            p_code[k] = CULL_UNTOUCHED
            continue
        g = P.group[p]
        if use_bounds != 0:
            sc = scissor[g]
            if sc[2] < box[0] or sc[0] > box[2] or sc[3] < box[1] or sc[1] > box[3]:
                p_code[k] = CULL_SCISSOR
                continue
            bd = bounds[g]
            if tz[1] < bd[0] or tz[0] > bd[1]:
                p_code[k] = CULL_BOUNDS
                continue
        mode = pair_mode[k]
        kd = P.kind[p]
        if hz != 0:
            zr = _tile_zrange(P.zabc[p], P.zrange[p], box)
            if mode == ZPASS and (kd != KIND_QUAD or zr[0] - eps > tz[1]):
                p_code[k] = CULL_ZPASS
                continue
            if mode == ZFAIL and zr[1] + eps < tz[0]:
                p_code[k] = CULL_ZFAIL
                continue
        pl = P.plane[p]
        side_eye = P.eyeside[p]
        sg = P.sign[p]
        bd = bounds[g]
        quads = int(0)
        pixels = int(0)
        npass = int(0)
        upd = int(0)
        # a tile whose samples' box lies inside the polygon's bounds and, by a proven margin, inside
        # every edge: every sample is covered, as the per-sample tests would find (see _tile_inside)
        inside = False
        if shortcut != 0 and box[0] >= b[0] and box[2] <= b[2] and box[1] >= b[1] and box[3] <= b[3]:
            inside = _tile_inside(P.edges, P.esig, v0, nv, box)
        j0 = S.tile_start[t]
        j1 = S.tile_start[t + 1]
        if shortcut != 0 and not inside:
            # the samples whose y is in the bounds form one run of the y-sorted list: find its start
            hi = j1
            while j0 < hi:
                mid = (j0 + hi) // 2
                if S.ysort_xy[mid][1] < b[1]:
                    j0 = mid + 1
                else:
                    hi = mid
        first = int(0)
        band_hi = wp.float64(-1.0e300)
        span = wp.vec2d(wp.float64(1.0), wp.float64(0.0))
        for j in range(j0, j1):
            i = int(0)
            s = wp.vec2d()
            if shortcut != 0:
                s = S.ysort_xy[j]
                if not inside:
                    if s[1] > b[3]:
                        break
                    if s[0] < b[0] or s[0] > b[2]:
                        continue
                    if s[1] > band_hi:
                        # a new band of one pixel's height from this sample down: where in x it can be covered
                        band_hi = s[1] + wp.float64(1.0)
                        span = _band_span(P.edges, v0, nv, s[1], band_hi)
                    if s[0] < span[0] or s[0] > span[1]:
                        continue
                    miss = _uncovering_edge(P.edges, P.esig, v0, nv, s[0], s[1], first)
                    if miss >= 0:
                        first = miss
                        continue
                i = S.ysort_sample[j]
            else:
                i = S.tile_sample[j]
                s = S.xy[i]
                # outside the polygon's bounds is outside the polygon (a sample on its boundary is inside them)
                if s[0] < b[0] or s[0] > b[2] or s[1] < b[1] or s[1] > b[3]:
                    continue
                if not _covers(P.edges, P.esig, v0, nv, s[0], s[1], wp.float64(0.0)):
                    continue
            pixels += 1
            quads = quads | (1 << _sample_quad(s, t, tiles_x))
            work[i] = work[i] + 1
            passed = True
            if kd == KIND_DARK_CAP:
                passed = False
            elif S.background[i] == 0:
                x = S.point[i]
                v = pl[0] * x[0] + pl[1] * x[1] + pl[2] * x[2] + pl[3]
                passed = v != wp.float64(0.0) and (v > wp.float64(0.0)) != (side_eye > wp.float64(0.0))
            if depth_test == 0:
                stencil[i] = stencil[i] + sg
                upd += 1
                continue
            if passed:
                npass += 1
            if use_bounds != 0 and (S.depth[i] < bd[0] or S.depth[i] > bd[1]):
                continue
            if mode == ZPASS:
                if passed:
                    stencil[i] = stencil[i] + sg
                    upd += 1
            elif not passed:
                stencil[i] = stencil[i] - sg
                upd += 1
        nq = int(0)
        for bit in range(16):
            if (quads >> bit) & 1 != 0:
                nq += 1
        p_code[k] = CULL_NONE
        p_quads[k] = nq
        p_pixels[k] = pixels
        p_pass[k] = npass
        p_upd[k] = upd


@wp.kernel
def ambiguity_kernel(
    base: int,
    tiles: wp.array[wp.int32],
    tile_start: wp.array[wp.int32],
    pair_poly: wp.array[wp.int32],
    P: PolyArrays,
    S: SampleArrays,
    width: int,
    height: int,
    tiles_x: int,
    delta: wp.float64,
    focal: wp.float64,
    flag: wp.array[wp.int32],
):
    t = tiles[base + wp.tid()]
    zero = wp.float64(0.0)
    for k in range(tile_start[t], tile_start[t + 1]):
        p = pair_poly[k]
        kd = P.kind[p]
        if kd == KIND_DARK_CAP:
            continue
        v0 = p * MAXV
        nv = P.count[p]
        pl = P.plane[p]
        norm = wp.sqrt(pl[0] * pl[0] + pl[1] * pl[1] + pl[2] * pl[2])
        for j in range(S.tile_start[t], S.tile_start[t + 1]):
            i = S.tile_sample[j]
            if S.background[i] != 0:
                continue
            x = S.point[i]
            s = S.xy[i]
            v = pl[0] * x[0] + pl[1] * x[1] + pl[2] * x[2] + pl[3]
            if wp.abs(v) < delta * norm:
                slack = wp.float64(4.0) * delta * focal / S.eye_depth[i] + wp.float64(1.0e-6)
                if _covers(P.edges, P.esig, v0, nv, s[0], s[1], slack):
                    flag[i] = flag[i] | 1
            if kd == KIND_LIGHT_CAP and v != zero and (v > zero) != (P.eyeside[p] > zero):
                if _covers(P.edges, P.esig, v0, nv, s[0], s[1], zero):
                    flag[i] = flag[i] | 2


@wp.kernel
def depth_kernel(
    base: int,
    tiles: wp.array[wp.int32],
    tile_start: wp.array[wp.int32],
    pair_poly: wp.array[wp.int32],
    P: PolyArrays,
    width: int,
    height: int,
    tiles_x: int,
    depth: wp.array[wp.float64],
    tri: wp.array[wp.int32],
    p_pixels: wp.array[wp.int32],
):
    t = tiles[base + wp.tid()]
    half = wp.float64(0.5)
    for k in range(tile_start[t], tile_start[t + 1]):
        p = pair_poly[k]
        v0 = p * MAXV
        nv = P.count[p]
        abc = P.zabc[p]
        pixels = int(0)
        for q in range(TILE * TILE):
            i = _tile_pixel(t, q, tiles_x, width, height)
            if i < 0:
                continue
            x = wp.float64(i % width) + half
            y = wp.float64(i // width) + half
            if not _covers(P.edges, P.esig, v0, nv, x, y, wp.float64(0.0)):
                continue
            pixels += 1
            z = abc[0] * x + abc[1] * y + abc[2]
            if z < depth[i]:
                depth[i] = z
                tri[i] = P.group[p]
        p_pixels[k] = pixels


# ---------------------------------------------------------------------------------------------
# launches


def _wp(a, dtype):
    return wp.array(np.ascontiguousarray(a), dtype=dtype, device="cpu")


_DEVICE_FIELDS = (("count", wp.int32, ()), ("edges", wp.vec4d, (4,)), ("esig", wp.float64, ()),
                  ("plane", wp.vec4d, (4,)), ("eyeside", wp.float64, ()), ("sign", wp.int32, ()),
                  ("kind", wp.int32, ()), ("zabc", wp.vec3d, (3,)), ("zrange", wp.vec2d, (2,)),
                  ("bbox", wp.vec4d, (4,)), ("group", wp.int32, ()))


def _device_polygons(polys: Polygons) -> PolyArrays:
    """The polygons' arrays as one Warp struct (a zero row where there are none)."""
    out = PolyArrays()
    for name, dtype, tail in _DEVICE_FIELDS:
        a = getattr(polys, name).reshape((-1, *tail))
        if not len(a):
            a = np.zeros((1, *tail), np.int32 if dtype == wp.int32 else np.float64)
        setattr(out, name, _wp(a.astype(np.int32) if dtype == wp.int32 else a, dtype))
    return out


def _device_samples(frame: Frame) -> SampleArrays:
    out = SampleArrays()
    f = frame
    out.xy, out.point, out.depth = _wp(f.xy, wp.vec2d), _wp(f.point, wp.vec3d), _wp(f.depth, wp.float64)
    out.eye_depth = _wp(np.where(f.background, 1.0, (f.point - f.view.eye) @ f.view.camera.basis()[2]), wp.float64)
    out.background = _wp(f.background.astype(np.int32), wp.int32)
    out.tile_box, out.tile_z = _wp(f.tile_box, wp.vec4d), _wp(f.tile_z, wp.vec2d)
    out.tile_start, out.tile_sample = _wp(f.tile_start, wp.int32), _wp(f.tile_sample, wp.int32)
    tile = np.repeat(np.arange(len(f.tile_start) - 1), np.diff(f.tile_start))
    by_y = f.tile_sample[np.lexsort((f.tile_sample, f.xy[f.tile_sample, 1], tile))]
    out.ysort_sample, out.ysort_xy = _wp(by_y.astype(np.int32), wp.int32), _wp(f.xy[by_y], wp.vec2d)
    return out


def _active_tiles(tile_start: np.ndarray) -> np.ndarray:
    return np.flatnonzero(np.diff(tile_start) > 0).astype(np.int32)


def _launch(kernel, tiles: np.ndarray, inputs: list, outputs: list, threads: int | None):
    from ..parallel import launch_chunked

    launch_chunked(kernel, len(tiles), inputs=[_wp(tiles, wp.int32), *inputs], outputs=outputs, threads=threads,
                   min_chunk=4, chunks_per_thread=8)


def depth_prepass(view: View, polys: Polygons, *, threads: int | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """Nearest polygon at every pixel centre (``LESS``; equal depths keep the lower id).

    Returns window depth ``(H*W,)`` (``inf`` where nothing is seen), the ``group`` of the
    polygon seen (-1 where none) and the pixels rasterized."""
    n = view.width * view.height
    tiles_x, tiles_y = -(-view.width // TILE), -(-view.height // TILE)
    order = np.lexsort((polys.group,))
    polys = polys.take(order)
    pair_poly, start = bin_pairs(polys, tiles_x, tiles_y)
    depth = wp.array(np.full(n, np.inf), dtype=wp.float64, device="cpu")
    tri = wp.array(np.full(n, -1, np.int32), dtype=wp.int32, device="cpu")
    pix = wp.zeros(max(1, len(pair_poly)), dtype=wp.int32, device="cpu")
    if len(pair_poly):
        _launch(depth_kernel, _active_tiles(start),
                [_wp(start, wp.int32), _wp(pair_poly, wp.int32), _device_polygons(polys), view.width, view.height,
                 tiles_x], [depth, tri, pix], threads)
    return depth.numpy(), tri.numpy(), int(pix.numpy()[:len(pair_poly)].sum())


@dataclasses.dataclass
class PassResult:
    """One stencil pass: per-pixel stencil and work, per-pair outcome."""

    stencil: np.ndarray
    work: np.ndarray
    pair_poly: np.ndarray
    pair_tile: np.ndarray
    code: np.ndarray
    quads: np.ndarray
    pixels: np.ndarray
    passes: np.ndarray
    updates: np.ndarray


class StencilSetup:
    """Polygons binned against one frame, ready for any number of stencil passes."""

    def __init__(self, frame: Frame, polys: Polygons, scissor: np.ndarray, bounds: np.ndarray):
        self.frame, self.polys = frame, polys
        self.pair_poly, self.tile_start = bin_pairs(polys, frame.tiles_x, frame.tiles_y, extent=frame.extent)
        self.pair_tile = np.repeat(np.arange(len(self.tile_start) - 1), np.diff(self.tile_start)).astype(np.int32)
        self.dev = _device_polygons(polys)
        self.scissor = _wp(scissor if len(scissor) else np.zeros((1, 4)), wp.vec4d)
        self.bounds = _wp(bounds if len(bounds) else np.zeros((1, 2)), wp.vec2d)
        self.samples = _device_samples(frame)
        self.tiles = _active_tiles(self.tile_start)
        # passes run so far, by their inputs: the modes of one render share some (the oracle's
        # Z-pass costs are the zpass+bounds pass)
        self._passes: dict = {}

    def run(self, pair_mode: np.ndarray, *, hz: bool, bounds: bool, depth_test: bool = True,
            threads: int | None = None) -> PassResult:
        """One stencil pass; a pass this setup already ran (same modes and switches) is not run
        again: its result is returned (do not modify it)."""
        pair_mode = np.asarray(pair_mode, np.int32)
        if _REFERENCE:
            return self._run(pair_mode, hz=hz, bounds=bounds, depth_test=depth_test, threads=threads)
        key = (pair_mode.tobytes(), bool(hz), bool(bounds), bool(depth_test))
        if key not in self._passes:
            self._passes[key] = self._run(pair_mode, hz=hz, bounds=bounds, depth_test=depth_test, threads=threads)
        return self._passes[key]

    def _run(self, pair_mode: np.ndarray, *, hz: bool, bounds: bool, depth_test: bool, threads: int | None):
        f = self.frame
        n = f.view.width * f.view.height
        k = max(1, len(self.pair_poly))
        stencil = wp.zeros(n, dtype=wp.int32, device="cpu")
        work = wp.zeros(n, dtype=wp.int32, device="cpu")
        outs = [wp.zeros(k, dtype=wp.int32, device="cpu") for _ in range(5)]
        if len(self.pair_poly):
            _launch(stencil_kernel, self.tiles,
                    [_wp(self.tile_start, wp.int32), _wp(self.pair_poly, wp.int32),
                     _wp(np.asarray(pair_mode, np.int32), wp.int32), self.dev, self.scissor, self.bounds,
                     self.samples, f.view.width, f.view.height, f.tiles_x, int(hz), int(bounds), int(depth_test),
                     int(not _REFERENCE)],
                    [stencil, work, *outs], threads)
        m = len(self.pair_poly)
        code, quads, pixels, passes, updates = (o.numpy()[:m] for o in outs)
        return PassResult(stencil.numpy(), work.numpy(), self.pair_poly, self.pair_tile, code, quads, pixels,
                          passes, updates)

    def ambiguous(self, delta: float, *, threads: int | None = None) -> np.ndarray:
        """Per pixel: 1 where the receiver lies within ``delta`` of a volume polygon's plane near
        the polygon, 2 where a light cap lies in front of it (hidden from the eye); 0 elsewhere."""
        f = self.frame
        n = f.view.width * f.view.height
        flag = wp.zeros(n, dtype=wp.int32, device="cpu")
        # the binning is grown by the most slack the kernel grows polygons by
        eye = self.samples.eye_depth.numpy()[~f.background]
        slack = 4.0 * delta * f.view.focal_px / eye.min() + 1e-6 if len(eye) else 0.0
        pair_poly, start = bin_pairs(self.polys, f.tiles_x, f.tiles_y, dilate=slack + 1.0, extent=f.extent)
        if len(pair_poly):
            _launch(ambiguity_kernel, _active_tiles(start),
                    [_wp(start, wp.int32), _wp(pair_poly, wp.int32), self.dev, self.samples, f.view.width,
                     f.view.height, f.tiles_x, float(delta), float(f.view.focal_px)], [flag], threads)
        return flag.numpy()
