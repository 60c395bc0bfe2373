"""Split-plane shadow volumes: the render, its modes, split planes and the exactness guard.

A render (``render(scene, camera, light, width=..., mode=...)``):

1. Depth pre-pass: the scene's triangles rasterized at the pixel centres (``LESS``); each pixel's
   receiver is its pixel ray's point on the triangle seen, moved off it by the receiver offset
   (:mod:`warpshadow.receivers`). The depth buffer holds the receivers' depths and the low-res
   buffer each 8x8 tile's zmin and zmax of them.
2. Volumes: the casters are cut into compact pieces (``SpsvConfig.piece_size`` triangles of one
   prim, in Morton order); each piece is one closed volume (:func:`shadow_volumes`), with its
   scissor rectangle and depth bounds (the volume inside the scene's bounds), its split plane and
   its near-plane test.
3. Stencil pass: every volume polygon binned to tiles; per (polygon, tile) the mode of the
   volume in that tile, tile culling, then per pixel the stencil update (see ``MODES``).
4. Exactness guard: a receiver within ``delta_rel * scene.scale`` of a volume polygon (where
   float rounding could put it on the wrong side), hidden from the eye by a light cap, or at or
   behind the near plane (the receiver offset can put it there), is decided by the shared
   predicate instead (a shadow ray; counted as ``spsv/fallback pixels``). Casters nearly edge-on
   to the light (:func:`~.volumes.degenerate_casters`) get no volume; the predicate decides them
   for every receiver (``spsv/degenerate casters``). Everywhere else the stencil decides, and the
   stencil is exact there: both methods count the same crossings of the same segment, with the
   same light (the predicate's float32 sample, :func:`~.volumes.light_point`).

``render_modes`` runs steps 1, 2, the binning and step 4 once and a stencil pass per mode.

Modes (counts are kept apart from cycles, see :mod:`.hwmodel`; the model's rows are the clipped
polygons, a side quad being one primitive with one setup, and its bytes are 4 of depth and 1 of
stencil read per pixel processed, 1 written per update, 8 of low-res depth per tile touched):

- ``zpass``: side quads only, ``+1`` entering / ``-1`` leaving in front of the receiver; tile
  culling by zmax (the hierarchical Z of 2005 hardware). Wrong where the near plane or the eye
  lies inside a volume: shown, not hidden.
- ``zfail``: side quads and both caps, counted behind the receiver; no tile culling (2005
  hardware kept no zmin).
- ``zpass+bounds``, ``zfail+bounds``: the same with each volume's scissor rectangle and depth
  bounds (tiles outside them culled, fragments whose stored depth is outside the bounds
  rejected).
- ``split``: per volume and tile, Z-pass where the tile's zmax lies in front of the split plane,
  Z-fail where its zmin lies behind it, Z-pass where the plane crosses the tile's depth range
  (``SpsvConfig.straddle``); scissor, depth bounds, zmax culling for
  Z-pass tiles and zmin culling for Z-fail tiles (the paper's proposed hardware), caps culled in
  Z-pass tiles, and a cap whose tiles all run Z-pass for its volume not drawn at all (decided
  before drawing from the split plane and the low-res buffer: a driver-side step the cycle model
  does not charge). **Z-pass is never used for a volume whose piece may touch the pyramid from the
  light to the near rectangle** (a bounding-sphere test, conservative): such a volume is drawn
  Z-fail on every tile (the per-caster fallback), so the near plane or an eye in shadow can
  never make ``split`` wrong.
- ``oracle``: like ``split`` but each (volume, tile) takes whichever of the two modes processes
  fewer pixels there (then fewer stencil updates), known with hindsight from both passes: a
  lower bound for the benchmark, not a method.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from ..camera import Camera
from ..lights import DirectionalLight, Light, PointLight
from ..receivers import Receivers, receiver_offset
from ..results import ShadowResult
from ..scene import Scene
from . import raster
from .hwmodel import HwParams, Report, model, store_depth_bounds, work_array
from .raster import (MAXV, CULL_BOUNDS, CULL_NONE, CULL_SCISSOR, CULL_UNTOUCHED, CULL_ZFAIL, CULL_ZPASS, KIND_DARK_CAP,
                     KIND_LIGHT_CAP, KIND_QUAD, SKIP, ZFAIL, ZPASS, StencilSetup, View, clip_planes, depth_prepass,
                     frame_from_samples, setup_polygons, window_plane)
from .volumes import degenerate_casters, light_point, pieces, shadow_volumes, split_planes

__all__ = ["MODES", "WORK_RAMP", "SpsvConfig", "SpsvImage", "false_colour", "pieces", "render", "render_modes", "spsv"]

MODES = ("zpass", "zfail", "zpass+bounds", "zfail+bounds", "split", "oracle")
#: Near plane when the camera has none, as a fraction of ``Scene.scale``.
NEAR_REL = 1e-4
#: Receivers within this fraction of the near distance of the near plane (or behind it) are not
#: rasterized (their pixels sample the pixel centre as background) and go to the predicate.
BEHIND_REL = 1e-9


@dataclasses.dataclass(frozen=True)
class SpsvConfig:
    """Knobs of split-plane shadow volumes (none changes a shadow, only the work).

    Attributes:
        plane: split-plane construction. ``"p1"``: through the light and the piece's centre (the
            volume's axis), facing the eye as much as a plane holding the axis can. ``"back"`` (the
            default): that plane turned about the light (for a directional light: moved) until it
            touches the piece's bounding sphere from behind, so receivers on the piece itself and
            in front of its volume fall in front of it, receivers behind the volume behind it.
            ``"p2"``: constant eye depth through the piece's centre. ``"p1"`` and ``"back"`` fall
            back to ``"p2"`` where they are nearly edge-on to the eye.
        piece_size: triangles per caster piece (caster decomposition); ``None``: one volume per prim.
        straddle: tiles whose depth range the split plane crosses: ``"zpass"`` (the default),
            ``"zfail"``, or ``"centre"`` (the tile's mid-depth against the plane at its centre).
        delta_rel: the exactness guard's distance, as a fraction of ``Scene.scale``; below the
            receiver offset (1e-5), far above float64 rounding.
    """

    plane: str = "back"
    piece_size: int | None = 256
    straddle: str = "zpass"
    delta_rel: float = 1e-7

    def __post_init__(self):
        if self.plane not in ("back", "p1", "p2"):
            raise ValueError(f"plane must be 'back', 'p1' or 'p2', got {self.plane!r}")
        if self.piece_size is not None and (not isinstance(self.piece_size, int) or self.piece_size < 1):
            raise ValueError(f"piece_size must be a positive integer or None, got {self.piece_size!r}")
        if self.straddle not in ("centre", "zfail", "zpass"):
            raise ValueError(f"straddle must be 'centre', 'zfail' or 'zpass', got {self.straddle!r}")
        if not (0.0 < float(self.delta_rel) < 1e-5):
            raise ValueError(f"delta_rel must be in (0, 1e-5), got {self.delta_rel!r}")


@dataclasses.dataclass
class SpsvImage:
    """One SPSV render.

    Attributes:
        mode: the mode rendered.
        shadow: ``(H, W)`` float32: 1 lit, 0 in shadow, NaN where no receiver.
        receivers: the receivers at the pixels.
        result: the same visibility as a :class:`ShadowResult` over ``receivers``.
        stencil: ``(H, W)`` int32 stencil counts (wrap-around arithmetic; an 8-bit buffer holds them
            mod 256).
        work: ``(H, W)`` int32 fragments each pixel's stencil unit processed (Figure 4.3).
        report: exact counts and modelled cycles (:class:`Report`); ``report.counts`` also holds
            the tiles culled by reason, the (volume, tile) mode histogram and the guard's counts.
        tile_work: ``(tiles, 2)`` per tile, pixels processed and stencil updates.
        group_tile: per (volume, tile) touched: ``key`` (``volume * tiles + tile``), ``pixels``,
            ``updates``, ``zfail`` (the mode used), and for ``oracle`` ``costs``, both modes'
            pixels and updates there (:func:`oracle_costs`).
        near: the projection's near distance [scene units] (Z-pass counts from that plane).
    """

    mode: str
    shadow: np.ndarray
    receivers: Receivers
    result: ShadowResult
    stencil: np.ndarray
    work: np.ndarray
    report: Report
    tile_work: np.ndarray
    group_tile: dict = dataclasses.field(default_factory=dict, repr=False)
    near: float = 0.0


def _near(camera: Camera, view_tan: tuple[float, float], scale: float, depths: np.ndarray | None) -> float:
    """The projection's near plane: the camera's near distance at the image corner (nothing nearer
    is seen), or a small fraction of the scene, never beyond half the nearest receiver."""
    tw, th = view_tan
    n = camera.near / np.sqrt(1.0 + tw * tw + th * th) if camera.near > 0 else NEAR_REL * scale
    floor = _near_floor(camera)
    if depths is not None and np.any(depths > floor):
        n = min(n, 0.5 * float(depths[depths > floor].min()))
    return float(n) if n > floor else floor


def _near_floor(camera: Camera) -> float:
    # not so near that depth loses the eye's position (an empty scene has no size)
    return 1e-9 * max(1.0, float(np.abs(camera.position).max()))


def _view(camera: Camera, width: int, height: int, scale: float, points: np.ndarray | None) -> View:
    """The projection for receivers ``points``: the near plane in front of them, and a guard band
    wide enough for every receiver's projection (offset receivers can project outside the image)."""
    probe = View(camera, width, height, 1.0)
    if points is None or not len(points):
        return View(camera, width, height, _near(camera, (probe.tan_w, probe.tan_h), scale, None))
    p = points.astype(np.float64)
    depths = (p - probe.eye) @ camera.basis()[2]
    view = View(camera, width, height, _near(camera, (probe.tan_w, probe.tan_h), scale, depths))
    front = depths > view.near * (1.0 + BEHIND_REL)
    if np.any(front):
        xy = view.window(p[front])
        ndc = max(float(np.abs(2.0 * xy[:, 0] / width - 1.0).max()), float(np.abs(1.0 - 2.0 * xy[:, 1] / height).max()))
        if 2.0 * ndc > view.guard:
            view = dataclasses.replace(view, guard=2.0 * ndc)
    return view


def _scene_polygons(scene: Scene, view: View):
    p = scene.points.astype(np.float64)[scene.indices]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    plane = np.concatenate([n, -np.einsum("ij,ij->i", n, p[:, 0])[:, None]], 1)
    homog = np.concatenate([p, np.ones((len(p), 3, 1))], -1)
    # a triangle seen from behind is a surface too: orient every one towards the eye
    eye = np.r_[view.eye, 1.0]
    back = plane @ eye < 0
    homog[back] = homog[back][:, ::-1]
    plane[back] *= -1
    return setup_polygons(view, homog, np.full(len(p), 3), plane, np.full(len(p), KIND_LIGHT_CAP),
                          np.ones(len(p), np.int32), np.arange(len(p), dtype=np.int32))


def _prepass_receivers(scene: Scene, view: View, threads) -> tuple[Receivers, int]:
    polys = _scene_polygons(scene, view)
    _, tri, pixels = depth_prepass(view, polys, threads=threads)
    seen = np.flatnonzero(tri >= 0)
    t = tri[seen]
    p = scene.points.astype(np.float64)[scene.indices[t]]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    d = view.pixel_rays()[seen]
    e = view.eye
    hit = e + (np.einsum("ij,ij->i", n, p[:, 0] - e) / np.einsum("ij,ij->i", n, d))[:, None] * d
    nrm = n / np.linalg.norm(n, axis=1, keepdims=True)
    nrm[np.einsum("ij,ij->i", nrm, d) > 0] *= -1.0
    pos = (hit + receiver_offset(scene) * nrm).astype(np.float32)
    rec = Receivers(positions=pos, normals=nrm.astype(np.float32), pixel=seen.astype(np.int32),
                    shape=(view.height, view.width), triangle=t.astype(np.int32), camera=view.camera)
    return rec, pixels


def _volume_polygons(vol):
    """Homogeneous polygons, planes, kinds, weights, groups of the volumes."""
    q = vol.quads  # (Q, 4, 4): v, u, u_inf, v_inf
    v, u = q[:, 0, :3], q[:, 1, :3]
    d = q[:, 2, :3]  # direction of u_inf
    nq = np.cross(u - v, d)  # the quad's plane contains v, u and u + d (v_inf, u_inf likewise)
    plane_q = np.concatenate([nq, -np.einsum("ij,ij->i", nq, v)[:, None]], 1)
    parts = [(q, np.full(len(q), 4), plane_q, np.full(len(q), KIND_QUAD), vol.weights, vol.quad_group)]
    if len(vol.light_cap):
        c = vol.light_cap[..., :3]
        nc = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
        plane_c = np.concatenate([nc, -np.einsum("ij,ij->i", nc, c[:, 0])[:, None]], 1)
        one = np.ones(len(c), np.int32)
        parts.append((np.concatenate([vol.light_cap, np.zeros((len(c), 1, 4))], 1), np.full(len(c), 3), plane_c,
                      np.full(len(c), KIND_LIGHT_CAP), one, vol.cap_group))
        if len(vol.dark_cap):
            parts.append((np.concatenate([vol.dark_cap, np.zeros((len(c), 1, 4))], 1), np.full(len(c), 3),
                          np.zeros((len(c), 4)), np.full(len(c), KIND_DARK_CAP), one, vol.cap_group))
    return [np.concatenate([p[k] for p in parts]) for k in range(6)]


def _segment_hits(points: np.ndarray, light: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """``(N, T)`` whether the segment from each point to the homogeneous light meets each triangle
    (float64, closed: for conservative bounds only)."""
    a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
    n = np.cross(b - a, c - a)
    if light[3] == 0.0:
        dirv = np.broadcast_to(light[:3], points.shape)
        dn = dirv @ n.T
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.einsum("tj,tj->t", n, a)[None, :] - points @ n.T
            t = t / dn
        ok = t >= 0
    else:
        dirv = light[None, :3] - points
        dn = np.einsum("nj,tj->nt", dirv, n)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (np.einsum("tj,tj->t", n, a)[None, :] - points @ n.T) / dn
        ok = (t >= 0) & (t <= 1)
    def side(p, q):
        return np.einsum("ntj,tj->nt", np.cross(q - p, x - p), n)

    with np.errstate(invalid="ignore"):  # a segment parallel to a plane gives NaN, never a hit
        x = points[:, None, :] + t[..., None] * (dirv[:, None, :] if dirv.ndim == 2 else dirv)
        s0, s1, s2 = side(a, b), side(b, c), side(c, a)
    return ok & (((s0 >= 0) & (s1 >= 0) & (s2 >= 0)) | ((s0 <= 0) & (s1 <= 0) & (s2 <= 0)))


def _scissor_bounds(view: View, scene: Scene, polys_homog, count, groups: np.ndarray, tris: np.ndarray,
                    tri_group: np.ndarray, light: np.ndarray, n_groups: int) -> tuple[np.ndarray, np.ndarray]:
    """Per volume, the window rectangle and depth range of (volume inside the scene's bounds),
    grown outward: receivers lie in those bounds (grown by the receiver offset). That region is
    bounded, so the hull of its corners holds it: the volume's polygons cut by the box, and the
    box's corners inside the volume. Where a corner lies behind the near plane, no bounds."""
    lo, hi = scene.bounds
    grow = 4.0 * receiver_offset(scene) + 1e-6 * scene.scale
    lo, hi = np.asarray(lo, np.float64) - grow, np.asarray(hi, np.float64) + grow
    planes = [(1, 0, 0, -lo[0]), (0, 1, 0, -lo[1]), (0, 0, 1, -lo[2]),
              (-1, 0, 0, hi[0]), (0, -1, 0, hi[1]), (0, 0, -1, hi[2])]
    poly, cnt = clip_planes(polys_homog, np.asarray(count, np.int64).copy(), planes)
    valid = np.arange(MAXV)[None, :] < cnt[:, None]
    rows, cols = np.nonzero(valid)
    pts = poly[rows, cols, :3] / poly[rows, cols, 3:4]  # inside the box, so finite
    g = groups[rows]
    # the bounds hold only where (volume in the box) lies wholly in front of the near plane
    behind = np.zeros(n_groups, bool)
    eyez = (pts - view.eye) @ view.camera.basis()[2]
    behind[g[eyez <= view.near * (1.0 + 1e-9)]] = True
    front = eyez > view.near * (1.0 + 1e-9)
    wxy = view.window(np.where(front[:, None], pts, view.eye + view.camera.basis()[2]))
    wz = view.depth(np.where(front[:, None], pts, view.eye + view.camera.basis()[2]))
    box = np.tile([np.inf, np.inf, -np.inf, -np.inf], (n_groups, 1))
    zr = np.tile([np.inf, -np.inf], (n_groups, 1))
    np.minimum.at(box[:, 0], g, wxy[:, 0])
    np.minimum.at(box[:, 1], g, wxy[:, 1])
    np.maximum.at(box[:, 2], g, wxy[:, 0])
    np.maximum.at(box[:, 3], g, wxy[:, 1])
    np.minimum.at(zr[:, 0], g, wz)
    np.maximum.at(zr[:, 1], g, wz)
    # box corners inside a volume bound it too
    corners = np.array([[(lo, hi)[i >> k & 1][k] for k in range(3)] for i in range(8)], np.float64)
    if len(tris):
        hits = _segment_hits(corners, light, tris.astype(np.float64))  # (8, T)
        inside = np.zeros((8, n_groups), bool)
        for k in range(8):
            inside[k, np.unique(tri_group[hits[k]])] = True
        if inside.any():
            eyez = (corners - view.eye) @ view.camera.basis()[2]
            front = eyez > view.near * (1.0 + 1e-9)
            wxy = view.window(np.where(front[:, None], corners, view.eye + view.camera.basis()[2]))
            wz = view.depth(np.where(front[:, None], corners, view.eye + view.camera.basis()[2]))
            for k in range(8):
                gs = np.flatnonzero(inside[k])
                if not front[k]:
                    behind[gs] = True
                    continue
                box[gs, 0] = np.minimum(box[gs, 0], wxy[k, 0])
                box[gs, 1] = np.minimum(box[gs, 1], wxy[k, 1])
                box[gs, 2] = np.maximum(box[gs, 2], wxy[k, 0])
                box[gs, 3] = np.maximum(box[gs, 3], wxy[k, 1])
                zr[gs, 0] = np.minimum(zr[gs, 0], wz[k])
                zr[gs, 1] = np.maximum(zr[gs, 1], wz[k])
    box[behind] = (-np.inf, -np.inf, np.inf, np.inf)
    zr[behind] = (-np.inf, np.inf)
    box += (-1.0, -1.0, 1.0, 1.0)
    zr += (-1e-9, 1e-9)
    return box, zr


def _near_safe(view: View, light: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Per piece: whether its bounding box ``lo, hi`` is separated from the hull of the light and
    the near rectangle (by a face of either): then no point of the near rectangle is in its shadow
    and Z-pass counts from zero."""
    r, u, f = view.camera.basis()
    n = view.near
    c0 = view.eye + n * f
    rect = np.array([c0 + n * (sx * view.tan_w * r + sy * view.tan_h * u)
                     for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    faces = []
    grow = 1e-9 * (np.abs(lo).max(initial=0.0) + np.abs(hi).max(initial=0.0) + 1.0)
    lo, hi = lo - grow, hi + grow
    if light[3] != 0.0:
        lpos = light[:3]
        inner = (rect.sum(0) + lpos) / 5.0
        for i in range(4):
            faces.append((np.cross(rect[i] - lpos, rect[(i + 1) % 4] - lpos), lpos))
        faces.append((f, c0))
        hull = np.vstack([rect, lpos])
        ext_lo, ext_hi = hull.min(0), hull.max(0)
    else:
        w = light[:3] / np.linalg.norm(light[:3])
        inner = c0 + n * w
        for i in range(4):
            faces.append((np.cross(rect[(i + 1) % 4] - rect[i], w), rect[i]))
        if abs(f @ w) > 1e-12:
            faces.append((f, c0))
        ext_lo = np.where(w < 0, -np.inf, rect.min(0))
        ext_hi = np.where(w > 0, np.inf, rect.max(0))
    safe = np.any((lo > ext_hi) | (hi < ext_lo), axis=1)  # a face of the box separates them
    for normal, point in faces:
        if not np.any(normal):
            continue
        if normal @ (inner - point) > 0:
            normal = -normal  # outward
        if normal @ (inner - point) == 0.0:
            continue
        nearest = np.minimum(normal * lo, normal * hi).sum(1) - normal @ point
        safe |= nearest > 0.0  # the box lies wholly outside this face of the hull
    return safe


def _check(scene: Scene, light: Light, mode: str):
    if not isinstance(scene, Scene):
        raise TypeError(f"scene must be warpshadow.Scene, got {type(scene).__name__}")
    if not isinstance(light, (PointLight, DirectionalLight)):
        raise ValueError(f"spsv takes point, spot and directional lights, not {type(light).__name__}; "
                         "area lights: method='hpc' or 'raycast'")
    if scene.opacity is not None and np.any((scene.opacity > 0) & (scene.opacity < 1)):
        raise ValueError("spsv counts opaque casters only; this scene has semi-transparent ones: use method='raycast'")
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")


def render(scene: Scene, camera: Camera, light: Light, *, width: int, height: int | None = None, mode: str = "split",
           hw: HwParams | None = None, config: SpsvConfig | None = None, receivers: Receivers | None = None,
           cull: bool = True, depth_test: bool = True, threads: int | None = None) -> SpsvImage:
    """Render the shadows of ``light`` seen by ``camera`` with shadow volumes in ``mode``.

    Args:
        width, height: image size (``height`` from the camera's aspect by default).
        mode: one of ``MODES`` (see the module docstring).
        hw: the cycle model's parameters.
        config: :class:`SpsvConfig`.
        receivers: camera receivers to use instead of the depth pre-pass's own (their pixels and
            points; as :func:`receivers_from_camera` gives them).
        cull: tile culling against the low-res buffer (off: the same stencil, more pixels).
        depth_test: off, every fragment counts (a diagnostic: closed volumes the near plane does
            not cut then sum to 0 at every pixel); the shadows are then meaningless.
        threads: CPU threads.

    Returns:
        :class:`SpsvImage`.
    """
    _check(scene, light, mode)
    prep = _prepare(scene, camera, light, width, height, hw, config, receivers, threads)
    return _draw(prep, mode, cull=cull, depth_test=depth_test, threads=threads)


def render_modes(scene: Scene, camera: Camera, light: Light, *, width: int, height: int | None = None,
                 modes: tuple[str, ...] = MODES, hw: HwParams | None = None, config: SpsvConfig | None = None,
                 receivers: Receivers | None = None, threads: int | None = None) -> dict[str, SpsvImage]:
    """:func:`render` in several modes at once: the depth pass, volumes, polygons, binning and the
    exactness guard are shared, each mode costs one stencil pass (the oracle three). Every image
    equals what :func:`render` gives for its mode."""
    for m in modes:
        _check(scene, light, m)
    prep = _prepare(scene, camera, light, width, height, hw, config, receivers, threads)
    return {m: _draw(prep, m, cull=True, depth_test=True, threads=threads) for m in modes}


@dataclasses.dataclass
class _Prepared:
    """What every mode of one render shares."""

    scene: Scene
    light: Light
    config: SpsvConfig
    hw: HwParams
    receivers: Receivers
    view: View
    frame: object
    counters: dict
    timings: dict
    lp: np.ndarray
    n_groups: int
    degenerate: np.ndarray
    silhouette_edges: int
    polys: object
    setup: StencilSetup
    centre: np.ndarray
    radius: np.ndarray
    safe: np.ndarray
    blocked_guard: np.ndarray  # per receiver: the predicate's answer where the guard asked it
    fallback: np.ndarray  # receivers the guard's shadow rays decide
    hidden: int


def _prepare(scene, camera, light, width, height, hw, config, receivers, threads) -> _Prepared:
    if not isinstance(camera, Camera):
        raise TypeError(f"camera must be warpshadow.Camera, got {type(camera).__name__}")
    if hw is not None and not isinstance(hw, HwParams):
        raise TypeError(f"hw must be HwParams, got {type(hw).__name__}")
    config = config or SpsvConfig()
    hw = hw or HwParams()
    width = int(width)
    height = camera.image_height(width) if height is None else int(height)
    if width < 1 or height < 1:
        raise ValueError(f"image size must be at least 1x1, got {width}x{height}")
    timings = {}
    t0 = time.perf_counter()
    counters = {}
    if receivers is None:
        pre_view = _view(camera, width, height, scene.scale, None)
        receivers, counters["depth pixels"] = _prepass_receivers(scene, pre_view, threads)
    elif receivers.pixel is None or receivers.shape != (height, width):
        raise ValueError(f"receivers must come from a {width}x{height} camera image")
    view = _view(camera, width, height, scene.scale, receivers.positions)
    # a receiver the offset moved to (or behind) the near plane cannot be rasterized: the predicate decides it
    behind = (receivers.positions.astype(np.float64) - view.eye) @ camera.basis()[2] <= view.near * (1.0 + BEHIND_REL)
    front = np.flatnonzero(~behind)
    frame = frame_from_samples(view, receivers.pixel[front], receivers.positions[front])
    # the low-resolution buffer as the hardware's depth format stores it (rounded outward)
    frame = dataclasses.replace(frame, tile_z=store_depth_bounds(frame.tile_z, hw.depth_bits))
    timings["depth"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    ids = scene.caster_ids()
    tris = scene.points[scene.indices[ids]]
    lp = light_point(light)  # the predicate's light (float32), so volumes and shadow rays see one light
    degenerate = degenerate_casters(tris, lp)
    tris, ids = tris[~degenerate], ids[~degenerate]
    groups = pieces(tris, scene.tri_prim[ids], config.piece_size)
    vol = shadow_volumes(tris, light, groups)
    n_groups = int(groups.max()) + 1 if len(groups) else 0
    homog, count, plane, kind, weight, pgroup = _volume_polygons(vol)
    polys = setup_polygons(view, homog, count, plane, kind, weight, pgroup)
    scissor, bounds = _scissor_bounds(view, scene, homog, count, pgroup, tris, groups, lp, n_groups)
    vmin = np.full((n_groups, 3), np.inf)
    vmax = np.full((n_groups, 3), -np.inf)
    t64 = tris.astype(np.float64).reshape(-1, 3)
    g3 = np.repeat(groups, 3)
    for k in range(3):
        np.minimum.at(vmin[:, k], g3, t64[:, k])
        np.maximum.at(vmax[:, k], g3, t64[:, k])
    centre = 0.5 * (vmin + vmax)
    radius = np.zeros(len(centre))
    np.maximum.at(radius, g3, np.linalg.norm(t64 - centre[g3], axis=1))
    safe = _near_safe(view, lp, vmin, vmax) if n_groups else np.zeros(0, bool)
    # every polygon binned once; a mode that draws fewer (Z-pass: no caps) skips the others' pairs
    setup = StencilSetup(frame, polys, scissor, bounds)
    timings["setup"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    flag = setup.ambiguous(config.delta_rel * scene.scale, threads=threads)[receivers.pixel]
    blocked = np.zeros(len(receivers), bool)
    fallback = np.flatnonzero((flag != 0) | behind)
    if len(fallback):
        from ..raycast import raycast

        sub = Receivers.from_points(receivers.positions[fallback])
        blocked[fallback] = raycast(scene, sub, light, samples=1, threads=threads).visibility < 1.0
    if degenerate.any() and len(receivers):
        # casters nearly edge-on to the light have no volume: the predicate decides them directly,
        # and a receiver is in shadow if the volumes or any of them block it
        from ..raycast import raycast

        edge_on = scene.points[scene.indices[scene.caster_ids()[degenerate]]].reshape(-1, 3)
        few = Scene.from_arrays(edge_on, np.arange(len(edge_on), dtype=np.int32).reshape(-1, 3))
        blocked |= raycast(few, receivers, light, samples=1, threads=threads).visibility < 1.0
    timings["guard"] = time.perf_counter() - t0
    return _Prepared(scene, light, config, hw, receivers, view, frame, counters, timings, lp, n_groups, degenerate,
                     vol.num_silhouette_edges, polys, setup, centre, radius, safe, blocked, fallback,
                     int(np.count_nonzero(flag & 2)))


def _draw(prep: _Prepared, mode: str, *, cull: bool, depth_test: bool, threads) -> SpsvImage:
    """One mode's stencil pass over the prepared polygons, its shadows and its report."""
    frame, view, config, polys, setup = prep.frame, prep.view, prep.config, prep.polys, prep.setup
    timings = dict(prep.timings)
    t0 = time.perf_counter()
    pgroup_pair = polys.group[setup.pair_poly] if len(polys) else np.zeros(0, np.int32)
    tile = setup.pair_tile
    extra = {}
    hz = cull and mode in ("zpass", "zpass+bounds", "split", "oracle")
    use_bounds = mode in ("zpass+bounds", "zfail+bounds", "split", "oracle")
    if mode in ("zpass", "zpass+bounds"):
        pair_mode = np.full(len(tile), ZPASS, np.int32)
        used = polys.kind == KIND_QUAD  # Z-pass draws no caps
    elif mode in ("zfail", "zfail+bounds"):
        pair_mode = np.full(len(tile), ZFAIL, np.int32)
        used = np.ones(len(polys), bool)
    else:
        if mode == "split":
            planes = split_planes(view.eye, view.camera.basis()[2], prep.lp, prep.centre, prep.radius, config.plane)
            pair_mode = split_modes(frame, view, planes, prep.safe, pgroup_pair, tile, config.straddle)
        else:
            extra = oracle_costs(setup, pgroup_pair, tile, threads)
            pair_mode = oracle_modes(extra, prep.safe, pgroup_pair, tile, len(frame.tile_box))
        # Z-pass needs no caps: a cap under Z-pass tiles only (of its volume) is left out
        zfail_pairs = np.bincount(setup.pair_poly, weights=pair_mode == ZFAIL, minlength=len(polys))
        used = (polys.kind == KIND_QUAD) | (zfail_pairs > 0)
    live = used[setup.pair_poly] if len(polys) else np.zeros(0, bool)
    pair_mode = np.where(live, pair_mode, SKIP).astype(np.int32)
    res = setup.run(pair_mode, hz=hz, bounds=use_bounds, depth_test=depth_test, threads=threads)
    timings["stencil"] = time.perf_counter() - t0

    receivers = prep.receivers
    stencil_rec = res.stencil[receivers.pixel]
    blocked = stencil_rec != 0
    fallback = prep.fallback
    blocked[fallback] = prep.blocked_guard[fallback]
    if prep.degenerate.any():
        blocked |= prep.blocked_guard

    work = per_polygon_work(res, len(polys))[used]  # the model's rows: the polygons this mode draws
    rep = model(work, prep.hw)
    c = rep.counts
    codes = res.code
    for name, code in (("culled_scissor", CULL_SCISSOR), ("culled_bounds", CULL_BOUNDS), ("culled_zpass", CULL_ZPASS),
                       ("culled_zfail", CULL_ZFAIL)):
        c[name] = int(np.count_nonzero(codes == code))
    touched = codes != CULL_UNTOUCHED
    key = pgroup_pair.astype(np.int64) * len(frame.tile_box) + tile
    vt, first = np.unique(key[touched], return_index=True)
    c["volume_tiles_zpass"] = int(np.count_nonzero(pair_mode[touched][first] == ZPASS))
    c["volume_tiles_zfail"] = len(vt) - c["volume_tiles_zpass"]
    c["volumes"] = prep.n_groups
    c["volumes_near_unsafe"] = int(np.count_nonzero(~prep.safe))
    c["silhouette_edges"] = prep.silhouette_edges
    c["fallback_pixels"] = len(fallback)
    c["degenerate_casters"] = int(np.count_nonzero(prep.degenerate))
    c["hidden_receivers"] = prep.hidden
    c["stencil_wrap8"] = int(np.count_nonzero((stencil_rec != 0) & (stencil_rec % 256 == 0)))
    tiles_n = len(frame.tile_box)
    tile_work = np.stack([np.bincount(tile, weights=res.pixels, minlength=tiles_n),
                          np.bincount(tile, weights=res.updates, minlength=tiles_n)], 1).astype(np.int64)
    gt = {}
    if np.any(live):
        u, inv = np.unique(key[live], return_inverse=True)
        done = (res.code == CULL_NONE)[live]
        gt = {"key": u,
              "pixels": np.bincount(inv, weights=res.pixels[live] * done, minlength=len(u)).astype(np.int64),
              "updates": np.bincount(inv, weights=res.updates[live] * done, minlength=len(u)).astype(np.int64),
              "zfail": np.bincount(inv, weights=pair_mode[live], minlength=len(u)) > 0}
    gt["costs"] = extra or None

    vis = (~blocked).astype(np.float32)
    h, w = view.height, view.width
    shadow = np.full(h * w, np.nan, np.float32)
    shadow[receivers.pixel] = vis
    counters = dict(prep.counters)
    counters.update({"spsv/fallback pixels": len(fallback), "spsv/stencil updates": c["stencil_updates"],
                     "spsv/pixels processed": c["pixels"], "spsv/volumes": prep.n_groups,
                     "spsv/degenerate casters": c["degenerate_casters"]})
    result = ShadowResult("spsv", vis, None, 1, timings=timings, counters=counters, config=config)
    # copies: a pass can be shared by several modes' images
    return SpsvImage(mode, shadow.reshape(h, w), receivers, result, res.stencil.reshape(h, w).copy(),
                     res.work.reshape(h, w).copy(), rep, tile_work, gt, view.near)


def per_polygon_work(res, n_polys: int) -> np.ndarray:
    """The hardware model's rows: one per polygon, its work summed over its tiles."""
    work = work_array(n_polys)
    p = res.pair_poly
    touched = res.code != CULL_UNTOUCHED

    def total(values):
        return np.bincount(p, weights=values, minlength=n_polys).astype(np.int64)

    work["tiles"] = total(touched)
    work["culled_scissor"] = total(res.code == CULL_SCISSOR)
    work["culled_bounds"] = total(res.code == CULL_BOUNDS)
    work["culled_zpass"] = total(res.code == CULL_ZPASS)
    work["culled_zfail"] = total(res.code == CULL_ZFAIL)
    processed = res.code == CULL_NONE
    work["quads"] = total(np.where(processed, res.quads, 0))
    work["pixels"] = total(np.where(processed, res.pixels, 0))
    work["depth_pass"] = total(np.where(processed, res.passes, 0))
    work["depth_fail"] = work["pixels"] - work["depth_pass"]
    work["stencil_updates"] = total(np.where(processed, res.updates, 0))
    # depth read (4 B) and stencil read (1 B) per pixel, a stencil write per update, low-res per tile
    work["bytes"] = 5 * work["pixels"] + work["stencil_updates"] + 8 * work["tiles"]
    return work


def split_modes(frame, view: View, planes: np.ndarray, safe: np.ndarray, group: np.ndarray, tile: np.ndarray,
                straddle: str) -> np.ndarray:
    """Per (polygon, tile) pair: the mode the split plane of its volume picks in that tile."""
    if not len(tile):
        return np.zeros(0, np.int32)
    abc = window_plane(view, planes)[group]
    box = frame.tile_box[tile]
    corners = ((0, 1), (2, 1), (0, 3), (2, 3))
    with np.errstate(invalid="ignore"):  # a tile no sample lands in has an infinite box; nothing there draws
        zs = np.stack([abc[:, 0] * box[:, i] + abc[:, 1] * box[:, j] + abc[:, 2] for i, j in corners], 1)
    smin, smax = zs.min(1), zs.max(1)
    zmin, zmax = frame.tile_z[tile, 0], frame.tile_z[tile, 1]
    mode = np.full(len(tile), ZFAIL, np.int32)
    mode[smin > zmax] = ZPASS
    straddles = ~(smin > zmax) & ~(smax < zmin) & np.isfinite(smin) & np.isfinite(smax)
    if straddle == "centre":
        cx, cy = 0.5 * (box[:, 0] + box[:, 2]), 0.5 * (box[:, 1] + box[:, 3])
        sc = abc[:, 0] * cx + abc[:, 1] * cy + abc[:, 2]
        mode[straddles & (0.5 * (zmin + zmax) < sc)] = ZPASS
    elif straddle == "zpass":
        mode[straddles] = ZPASS
    mode[~safe[group]] = ZFAIL
    return mode


def oracle_costs(setup: StencilSetup, group: np.ndarray, tile: np.ndarray, threads) -> dict:
    """Per (volume, tile): pixels processed and stencil updates of Z-pass and of Z-fail there, each
    with tile culling, scissor and depth bounds. Keys ``group * tiles + tile``, sorted."""
    key = group.astype(np.int64) * len(setup.frame.tile_box) + tile
    u, inv = np.unique(key, return_inverse=True)
    out = {"key": u}
    quad = setup.polys.kind[setup.pair_poly] == KIND_QUAD if len(tile) else np.zeros(0, bool)
    for m, name in ((ZPASS, "zpass"), (ZFAIL, "zfail")):
        # Z-pass with tile culling culls every cap pair before any pixel, so leaving the caps
        # undrawn (as mode zpass+bounds does, whose pass this then is) changes no cost
        modes = np.where(quad, m, SKIP) if m == ZPASS and not raster._REFERENCE else np.full(len(tile), m)
        r = setup.run(modes.astype(np.int32), hz=True, bounds=True, threads=threads)
        done = r.code == CULL_NONE
        out[f"{name}_pixels"] = np.bincount(inv, weights=r.pixels * done, minlength=len(u)).astype(np.int64)
        out[f"{name}_updates"] = np.bincount(inv, weights=r.updates * done, minlength=len(u)).astype(np.int64)
    return out


def oracle_modes(costs: dict, safe: np.ndarray, group: np.ndarray, tile: np.ndarray, tiles: int) -> np.ndarray:
    """Per pair: the mode that processes fewer pixels (then updates fewer) in its (volume, tile)."""
    if not len(tile):
        return np.zeros(0, np.int32)
    zp = (costs["zpass_pixels"] < costs["zfail_pixels"]) | (
        (costs["zpass_pixels"] == costs["zfail_pixels"]) & (costs["zpass_updates"] < costs["zfail_updates"]))
    key = group.astype(np.int64) * tiles + tile
    at = np.clip(np.searchsorted(costs["key"], key), 0, max(len(costs["key"]) - 1, 0))
    known = costs["key"][at] == key
    mode = np.where(known & zp[at], ZPASS, ZFAIL).astype(np.int32)
    mode[~safe[group]] = ZFAIL
    return mode


def spsv(scene: Scene, receivers: Receivers, light: Light, *, config: SpsvConfig | None = None, mode: str = "split",
         threads: int | None = None) -> ShadowResult:
    """:func:`render` for camera receivers, as a :class:`ShadowResult` (``method="spsv"``)."""
    _check(scene, light, mode)
    if receivers.camera is None or receivers.pixel is None or receivers.shape is None:
        raise ValueError("spsv renders from a camera: give it receivers from receivers_from_camera "
                         "(these have no camera); other receivers: method='raycast' or 'afsm'")
    h, w = receivers.shape
    img = render(scene, receivers.camera, light, width=w, height=h, mode=mode, config=config, receivers=receivers,
                 threads=threads)
    return img.result


#: False-colour ramp for per-pixel work: black (none), blue, cyan, green, yellow, red, white (most).
WORK_RAMP = np.array([[0, 0, 0], [0, 0, 160], [0, 160, 255], [0, 200, 0], [255, 230, 0], [230, 0, 0], [255, 255, 255]],
                 np.float64) / 255.0


def false_colour(work: np.ndarray, vmax: float | None = None) -> np.ndarray:
    """``(H, W, 3)`` float RGB in [0, 1] of per-pixel counts ``work`` (0 black, ``vmax`` white;
    default: the image's maximum), as in the thesis' Figure 4.3."""
    work = np.asarray(work, np.float64)
    top = float(work.max(initial=0.0)) if vmax is None else float(vmax)
    x = np.clip(work / top, 0.0, 1.0) * (len(WORK_RAMP) - 1) if top > 0 else np.zeros_like(work)
    lo = np.minimum(np.floor(x).astype(int), len(WORK_RAMP) - 2)
    f = (x - lo)[..., None]
    return WORK_RAMP[lo] * (1.0 - f) + WORK_RAMP[lo + 1] * f
