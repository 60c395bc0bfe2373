"""AFSM's entry point: light space, configuration, and the stages in order."""

from __future__ import annotations

import dataclasses
import functools
import time

import numpy as np
import warp as wp

from .. import parallel
from ..lights import DirectionalLight, Light, PointLight, SpotLight
from ..receivers import Receivers
from ..results import ShadowResult
from ..scene import Scene
from ..trees import build_kd_forest_kernel
from . import casters as _casters
from . import forest as _forest
from .casters import _bin_casters, _setup_casters
from .forest import _STACK, _build_forest, _opts
from .raster import _COUNTERS, _RASTERIZE, _new_state, accumulate_nodes_kernel, resolve_visibility_kernel



@dataclasses.dataclass(frozen=True)
class AfsmConfig:
    """Options of :func:`afsm`.

    Attributes:
        leaf_size: receivers per kd-tree leaf (a leaf may hold more at the depth cap).
        depth_cap: deepest kd-tree level; at most 60 (the traversal stack holds 64 nodes).
    """

    leaf_size: int = 32
    depth_cap: int = 40

    def __post_init__(self):
        if int(self.leaf_size) != self.leaf_size or self.leaf_size < 1:
            raise ValueError(f"leaf_size must be a positive integer, got {self.leaf_size!r}")
        if int(self.depth_cap) != self.depth_cap or not (1 <= self.depth_cap <= _STACK - 4):
            raise ValueError(f"depth_cap must be an integer in [1, {_STACK - 4}], got {self.depth_cap!r}")


# --- light space ----------------------------------------------------------------------------------


def _basis(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([1.0, 0.0, 0.0]) if abs(w[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(helper, w)
    u /= np.linalg.norm(u)
    return u, np.cross(w, u)


def _faces(light: Light) -> tuple[np.ndarray, bool]:
    """``(F, 3, 3)`` frames (u, v, w) of the image planes, and whether they are orthographic. Kept
    per axis (read-only): the frames' NumPy passes were 0.2-0.35 ms of a call at 512^2."""
    ortho = isinstance(light, DirectionalLight)
    axis = light.direction if isinstance(light, (DirectionalLight, SpotLight)) else (0.0, 0.0, 1.0)
    # keyed by the axis' bytes: 0.0 == -0.0 as numbers, and a zero's sign reaches the frames
    return _frames(np.ascontiguousarray(axis, dtype=np.float64).tobytes(), ortho), ortho


@functools.lru_cache(maxsize=64)
def _frames(axis: bytes, ortho: bool) -> np.ndarray:
    frames = _frames_of(np.frombuffer(axis, dtype=np.float64).copy(), ortho)
    frames.flags.writeable = False
    return frames


def _frames_of(a: np.ndarray, ortho: bool) -> np.ndarray:
    """:func:`_faces`' frames about the axis ``a`` (the light's direction, or +z), computed."""
    if ortho:
        return np.asarray([[*_basis(a), a]])
    b, c = _basis(a)
    frames = []
    for w, u in ((a, b), (b, c), (c, a)):
        for sign in (1.0, -1.0):
            ws = sign * w
            frames.append([u, np.cross(ws, u), ws])
    return np.asarray(frames)


def _active_faces(frames: np.ndarray, forest: dict) -> np.ndarray:
    """The frames of the faces that hold receivers, with ``forest``'s ``face_root`` and its units'
    faces renumbered to match: the casters' set-up, binning and buffers then cover only those faces
    (a light above a scene sees its receivers through one or two of the six)."""
    active = np.flatnonzero(forest["face_root"] >= 0)
    if len(active) in (0, len(frames)):
        return frames
    index = np.full(len(frames), -1, np.int32)
    index[active] = np.arange(len(active), dtype=np.int32)
    units = forest["units"].copy()
    units[:, 1] = index[units[:, 1]]
    forest["units"], forest["face_root"] = units, forest["face_root"][active]
    return frames[active]


def afsm(
    scene: Scene,
    receivers: Receivers,
    light: Light,
    *,
    config: AfsmConfig | None = None,
    threads: int | None = None,
    device: str = "cpu",
    progress=None,
) -> ShadowResult:
    """Exact hard shadows of a point, spot or directional light at ``receivers``.

    Args:
        scene: the casters.
        receivers: ``N`` receiver points, gathered first (the tree is built over all of them).
        light: :class:`PointLight`, :class:`SpotLight` (shadows in every direction; the cone
            limits emission, not visibility) or :class:`DirectionalLight`; an area light gives the
            hard shadow of its centre, as every hard-shadow method does.
        config: :class:`AfsmConfig`.
        threads: CPU threads, default all cores; results do not depend on it.
        device: Warp device.
        progress: optional ``callback(done, total)`` over work units.

    Returns:
        :class:`ShadowResult`: ``visibility`` ``(N,)`` float32 (0 or 1; the transmittance where
        casters are semi-transparent), equal bit for bit to :func:`warpshadow.raycast.raycast`.
    """
    from ..select import check_light

    check_light("afsm", light)  # a dome or a soft sun has no centre: refused, naming raycast
    if light.is_area:  # a hard-shadow method: an area light shines from its centre (DESIGN.md)
        light = PointLight(position=light.center, intensity=light.intensity, color=light.color, shadow=light.shadow)
    if not isinstance(light, (PointLight, DirectionalLight)):
        raise ValueError(f"afsm takes point, spot, directional and area lights, not {type(light).__name__}")
    if not isinstance(receivers, Receivers):
        raise TypeError(f"receivers must be warpshadow.Receivers, got {type(receivers).__name__}")
    config = config or AfsmConfig()
    threads = parallel.default_threads() if threads is None else int(threads)
    timings, counters = {}, {}
    sample = light.hard_sample()[0]
    directional, translucent = bool(sample[3] == 0.0), scene.opacity is not None
    kernel = _RASTERIZE[(directional, translucent)]
    t0 = time.perf_counter()
    for module in (kernel.module, resolve_visibility_kernel.module, _forest.project_receivers_kernel.module,
                   _casters.setup_casters_kernel.module, build_kd_forest_kernel.module):  # on this thread, first
        wp.load_module(module, device=device)
    timings["compile"] = time.perf_counter() - t0

    n = len(receivers)
    visibility = wp.ones(n, dtype=wp.float32, device=device)
    frames, ortho = _faces(light)
    n_faces = len(frames)
    origin = np.zeros(3) if ortho else sample[:3].astype(np.float64)
    if n == 0 or not len(scene.caster_ids()):
        return ShadowResult("afsm", visibility.numpy(), None, 1, timings, {"afsm/receivers": n}, config)
    tree, forest = _build_forest(receivers.positions, frames, ortho, origin, config, threads, device, timings)
    frames = _active_faces(frames, forest)
    units = forest["units"]
    t0 = time.perf_counter()
    casters, n_near, unit_counts, unit_of = _setup_casters(scene, frames, ortho, origin, tree, forest, device, threads)
    timings["caster setup"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    unit_start, unit_casters, start_node, pairs = _bin_casters(casters, tree, units, forest["face_root"], unit_counts,
                                                               unit_of, device, threads)
    timings["binning"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    n_tree, n_nodes = tree.positions.shape[0], tree.parent.shape[0]
    state = _new_state(n_nodes, n_tree, device)
    unit_counters = wp.zeros((len(units), len(_COUNTERS)), dtype=wp.int64, device=device)
    # chunks of about equal work (a unit's casters), queued heaviest first: the threads end together
    cost = np.diff(unit_start.numpy()).astype(np.float64) + 1.0 if threads > 1 else None
    parallel.launch_chunked(kernel, len(units), **_opts(device, threads), min_chunk=1, progress=progress, cost=cost,
                            inputs=[wp.array(units, dtype=wp.vec2i, device=device), unit_start, unit_casters, start_node,
                                    tree, casters, wp.vec3(*sample[:3]), float(scene.scale), state],
                            outputs=[unit_counters])
    timings["rasterize"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    leaves = forest["leaves"]
    wp.launch(accumulate_nodes_kernel, dim=1, device=device, inputs=[n_nodes, tree.parent, int(translucent)],
              outputs=[state.node_covered, state.node_depth])
    parallel.launch_chunked(resolve_visibility_kernel, leaves.shape[0], **_opts(device, threads, n_tree),
                            inputs=[tree, state, leaves, forest["ids"], int(translucent)], outputs=[visibility],
                            min_chunk=256)
    timings["resolve"] = time.perf_counter() - t0
    totals = unit_counters.numpy().sum(axis=0)
    counters = {f"afsm/{name}": int(v) for name, v in zip(_COUNTERS, totals)}
    counters.update({"afsm/receivers": n, "afsm/nodes": n_nodes, "afsm/work units": len(units),
                     "afsm/unit caster pairs": pairs, "afsm/casters": casters.normals.shape[0],
                     "afsm/near-light triangles": n_near, "afsm/faces": n_faces})
    return ShadowResult("afsm", visibility.numpy(), None, 1, timings, counters, config)
