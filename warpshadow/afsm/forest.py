"""AFSM's receivers in the light's image planes: projection, Morton keys, the kd-trees (built by
``trees.build_kd_forest``) and their bounds, all in kernels.

On the CPU with packed keys the build is: ``np.sort`` of the keys (``trees.sort_keys``), the
forest (one thread), then :func:`gather_leaves_kernel`, which reads each receiver's points into
tree order and grows its leaf's bounds in the same pass, then the inner bounds. Tried for the
build and dropped (bits equal; city 1024^2 = 744k receivers, one locked process, ms):

- a sort of the keys by bins: each chunk's keys counted per bin of the key range (4096), written
  to their bins with their points (sequential reads), each bin sorted on its own (American flag
  sort in C) and its points read from within the bin. In Warp kernels: range 1.65 + count 2.15 +
  scatter 4.94 + bin sorts 28 ms, against ``np.sort`` 4.4 + gather 6 (Warp's generated loops ran
  about 15x slower than the same loop in C, and a 256-bin digit costs 10-15 ns a key at the
  bins' 200 keys);
- the gather's loop in C (5.5 -> 5.6: it waits on memory, not on code), its points on 2 MiB
  pages (7.1 -> 6.4 with the positions copied there first), or in one 32-byte record a receiver
  (an interleaving pass 1.5 + gather 5.7 against 5.9);
- at two threads, the keys cut at a sample's median into two buckets (counted, written to their
  buckets in a C kernel, each bucket sorted by ``np.sort`` on its own thread): 5.6 -> 7.3 in the
  full call (city), 2.4 -> 2.6 (tree sun 1024^2); halves sorted on two threads then merged in a
  C kernel: the merge alone took 1.6-2.2 ms;
- a leaf's scalar bounds in C, and 64 leaves a thread: 3.07 -> 3.12;
- the forest's binary search without branches, in C: 4.40 -> 4.27, 3.93 -> 5.00 (soup).
- at two threads (2^17 receivers and more), the forest on a helper while this thread gathers the
  first receivers (blocks of 64 x ``BLOCK`` until the forest is done), then only bounds for the
  leaves already gathered: the build 4.30 -> 4.92 (city 512^2), 11.8 -> 13.0 (city 1024^2),
  5.3 -> 5.9 and 14.3 -> 17.3 (soup) against the forest first.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import warp as wp

from .. import parallel
from ..trees import build_kd_forest, sort_keys
from .simd import leaf_bounds_lanes, project_lanes

wp.set_module_options({"enable_backward": False})

#: Relative margin of every culling and whole-node decision (image-plane units: 1 across a cube
#: face, scene units for a directional light); the projection rounds at about 1e-7.
EPS = 1e-5
_STACK = 64
_Stack = wp.types.vector(length=_STACK, dtype=wp.int32)
#: Receivers per thread of the per-receiver kernels: Warp's CPU launch copies a kernel's arguments
#: for every thread (about 10 ns with ten arrays), as much as a projection costs.
BLOCK = 256
#: Work units to cut the trees into (at least, and per thread): with casters binned to units a unit
#: costs only its own casters, so units may be many (more balance across threads). 64 and 256 were
#: within the noise of each other on tree, city and soup at 512 x 512 (one-thread CPU time, two runs).
UNITS, UNITS_PER_THREAD = 256, 128
#: Receivers below which the kernels of even work over them (projection, receiver box, gather,
#: leaf bounds, resolve) run on one thread (``_opts``): two threads, the last commit alternated in
#: one process, medians of 9: tree 512^2 (103k receivers) project 1.28x / 0.91x, build 1.14x /
#: 1.14x, resolve 1.36x / 1.08x (sun / lamp), wall 1.04-1.05x; at 2^18 the city's 186k receivers
#: lost (project and resolve 0.85-0.87x).
ONE_THREAD_BELOW = 1 << 17
#: Low key bits that carry the receiver's index (below 2^21 receivers; more are argsorted).
_INDEX_BITS = 21


@wp.struct
class Tree:
    """The kd-trees of all faces, nodes in one array; receivers in tree order."""

    rect: wp.array[wp.vec4]  # xmin, xmax, ymin, ymax in the image plane
    lower: wp.array[wp.vec3]  # 3D box of the node's receivers
    upper: wp.array[wp.vec3]
    child: wp.array[wp.vec2i]  # left, right; -1 for a leaf
    span: wp.array[wp.vec2i]  # receiver range [begin, end)
    parent: wp.array[wp.int32]
    positions: wp.array[wp.vec3]
    xy: wp.array[wp.vec2]  # each receiver's image-plane point, the one its leaf's rect bounds


@wp.func
def _overlaps(r: wp.vec4, b: wp.vec4) -> bool:
    return r[1] >= b[0] and b[1] >= r[0] and r[3] >= b[2] and b[3] >= r[2]


@wp.func
def _spread_bits(v: wp.uint64) -> wp.uint64:
    v = (v | (v << wp.uint64(8))) & wp.uint64(0x00FF00FF)
    v = (v | (v << wp.uint64(4))) & wp.uint64(0x0F0F0F0F)
    v = (v | (v << wp.uint64(2))) & wp.uint64(0x33333333)
    return (v | (v << wp.uint64(1))) & wp.uint64(0x55555555)


@wp.func
def _image_point(q: wp.vec3d, m: wp.mat33d, ortho: int) -> wp.vec2d:
    """The image-plane point of ``q`` (relative to the light for a cube face) in the face ``m``."""
    if ortho != 0:
        return wp.vec2d(wp.dot(m[0], q), wp.dot(m[1], q))
    inv = wp.float64(1.0) / wp.dot(m[2], q)
    return wp.vec2d(wp.dot(m[0], q) * inv, wp.dot(m[1], q) * inv)


@wp.func
def _project_receiver(
    i: int, positions: wp.array[wp.vec3], origin: wp.vec3d, frames: wp.array[wp.mat33d], ortho: int,
    lo: wp.vec2d, inv_span: wp.vec2d, shift: wp.uint64, key: wp.array[wp.uint64], xy: wp.array[wp.vec2],
):
    """Receiver ``i``'s face (the cube face its direction from the light leaves through: the
    largest depth, ties to the first face) and a sort key: the face in the high bits, the Morton
    code of the quantized image-plane coordinates below, and with ``shift > 0`` the receiver's
    index in the low ``shift`` bits (one sort of the keys then gives the order, no argsort). A
    receiver at the light gets the largest key (no face). Its image-plane point is kept in
    float32 (``xy``, in the receivers' order) for the gather to move into tree order: read there,
    not made again (a division and the face's frame per receiver)."""
    p = positions[i]
    q = wp.vec3d(wp.float64(p[0]), wp.float64(p[1]), wp.float64(p[2]))
    face = int(0)
    if ortho == 0:
        q = q - origin
        # the faces' depth axes are +-a, +-b, +-c (``_faces``): three dot products give all six
        # depths exactly (negation is exact); selects, not branches, pick the first largest
        best = wp.float64(0.0)
        for k in range(3):
            d = wp.dot(frames[2 * k][2], q)
            up = d > best
            best = wp.where(up, d, best)
            face = wp.where(up, 2 * k, face)
            down = -d > best
            best = wp.where(down, -d, best)
            face = wp.where(down, 2 * k + 1, face)
        if best <= wp.float64(0.0):
            key[i] = wp.uint64(0xFFFFFFFFFFFFFFFF)
            return
    c = _image_point(q, frames[face], ortho)  # the depth there is ``best``, to the bit
    xy[i] = wp.vec2(wp.float32(c[0]), wp.float32(c[1]))
    x = c[0]
    y = c[1]
    qx = wp.clamp((x - lo[0]) * inv_span[0] * wp.float64(65535.0), wp.float64(0.0), wp.float64(65535.0))
    qy = wp.clamp((y - lo[1]) * inv_span[1] * wp.float64(65535.0), wp.float64(0.0), wp.float64(65535.0))
    code = _spread_bits(wp.uint64(wp.int32(qx))) | (_spread_bits(wp.uint64(wp.int32(qy))) << wp.uint64(1))
    key[i] = (((wp.uint64(face) << wp.uint64(32)) | code) << shift) | wp.uint64(i)


@wp.kernel(enable_backward=False)
def project_receivers_kernel(
    base: int, positions: wp.array[wp.vec3], origin: wp.vec3d, frames: wp.array[wp.mat33d], ortho: int,
    lo: wp.vec2d, inv_span: wp.vec2d, shift: wp.uint64, key: wp.array[wp.uint64], xy: wp.array[wp.vec2],
):
    """:func:`_project_receiver` for a block of ``BLOCK`` receivers per thread: runs of
    ``simd.PROJECT_LANES`` in float64 vectors (:func:`.simd.project_lanes`, the same bits), the
    rest (and all of them under CUDA) one by one."""
    start = (base + wp.tid()) * BLOCK
    end = wp.min(start + BLOCK, positions.shape[0])
    done = project_lanes(positions, origin, frames, ortho, lo, inv_span, shift, key, xy, start, end)
    for i in range(done, end):
        _project_receiver(i, positions, origin, frames, ortho, lo, inv_span, shift, key, xy)


@wp.kernel(enable_backward=False)
def block_bounds_kernel(base: int, positions: wp.array[wp.vec3], lower: wp.array[wp.vec3], upper: wp.array[wp.vec3]):
    """The box of each block of ``BLOCK`` receivers."""
    b = base + wp.tid()
    lo = positions[b * BLOCK]
    hi = lo
    for i in range(b * BLOCK, wp.min((b + 1) * BLOCK, positions.shape[0])):
        lo = wp.min(lo, positions[i])
        hi = wp.max(hi, positions[i])
    lower[b] = lo
    upper[b] = hi


#: Receivers ahead that the gather asks the memory for (their points are read in Morton order).
_AHEAD = 32


@wp.func_native("""
#if !defined(__CUDA_ARCH__)
    __builtin_prefetch(wp::address(xy, i));
    __builtin_prefetch(wp::address(positions, i));
#endif
    return 0;
""")
def _prefetch(xy: wp.array[wp.vec2], positions: wp.array[wp.vec3], i: int) -> int:
    """A hint to the CPU's caches: receiver ``i``'s point and position will be read soon."""
    ...


@wp.kernel(enable_backward=False)
def gather_receivers_kernel(
    base: int, keys: wp.array[wp.uint64], shift: wp.uint64, order: wp.array[wp.int32], positions: wp.array[wp.vec3],
    xy: wp.array[wp.vec2], ids: wp.array[wp.int32], tree_xy: wp.array[wp.vec2], tree_pos: wp.array[wp.vec3],
):
    """The receivers in tree order (the index in a packed key's low bits, or ``order`` when
    unpacked) with their image-plane points as the projection made them; a block of ``BLOCK``
    per thread."""
    start = (base + wp.tid()) * BLOCK
    end = wp.min(start + BLOCK, ids.shape[0])
    mask = (wp.uint64(1) << shift) - wp.uint64(1)
    for j in range(start, end):
        i = int(0)
        if order.shape[0] > 0:
            i = order[j]
        else:
            i = int(keys[j] & mask)
        ahead = j + _AHEAD
        if ahead < end:
            k = int(0)
            if order.shape[0] > 0:
                k = order[ahead]
            else:
                k = int(keys[ahead] & mask)
            _prefetch(xy, positions, k)
        ids[j] = i
        tree_xy[j] = xy[i]
        tree_pos[j] = positions[i]


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return 0;  // the caller's loop
#else
    for (int j = 0; j < n_nodes; ++j) {
        int k = n_nodes - 1 - j;
        const wp::vec2i kids = wp::index(child, k);
        if (kids[0] >= 0) {
            const wp::vec4 a = wp::index(rect, kids[0]);
            const wp::vec4 b = wp::index(rect, kids[1]);
            wp::index(rect, k) = wp::vec4(wp::min(a[0], b[0]), wp::max(a[1], b[1]), wp::min(a[2], b[2]), wp::max(a[3], b[3]));
            wp::index(lower, k) = wp::min(wp::index(lower, kids[0]), wp::index(lower, kids[1]));
            wp::index(upper, k) = wp::max(wp::index(upper, kids[0]), wp::index(upper, kids[1]));
        }
    }
    return 1;
#endif
""")
def _inner_bounds_native(n_nodes: int, child: wp.array[wp.vec2i], rect: wp.array[wp.vec4], lower: wp.array[wp.vec3],
                         upper: wp.array[wp.vec3]) -> int:
    """:func:`inner_bounds_kernel`'s loop in C on the CPU, the same ``wp::min`` and ``wp::max`` in
    the same order (Warp's generated loop: 0.4 ms at the city's 92k nodes, one thread); 0 under CUDA."""
    ...


@wp.kernel(enable_backward=False)
def inner_bounds_kernel(n_nodes: int, child: wp.array[wp.vec2i], rect: wp.array[wp.vec4], lower: wp.array[wp.vec3],
                        upper: wp.array[wp.vec3]):
    """One thread: inner nodes' bounds from their children's, last node first (preorder numbers
    children after their parent)."""
    if _inner_bounds_native(n_nodes, child, rect, lower, upper) != 0:
        return
    for j in range(n_nodes):
        k = n_nodes - 1 - j
        kids = child[k]
        if kids[0] >= 0:
            a = rect[kids[0]]
            b = rect[kids[1]]
            rect[k] = wp.vec4(wp.min(a[0], b[0]), wp.max(a[1], b[1]), wp.min(a[2], b[2]), wp.max(a[3], b[3]))
            lower[k] = wp.min(lower[kids[0]], lower[kids[1]])
            upper[k] = wp.max(upper[kids[0]], upper[kids[1]])


@wp.kernel(enable_backward=False)
def leaf_bounds_kernel(
    base: int, leaves: wp.array[wp.int32], span: wp.array[wp.vec2i], xy: wp.array[wp.vec2],
    positions: wp.array[wp.vec3], rect: wp.array[wp.vec4], lower: wp.array[wp.vec3], upper: wp.array[wp.vec3],
):
    """Bounds of each leaf's receivers (in tree order): 8 at a time in vectors
    (:func:`.simd.leaf_bounds_lanes`, the same bits), else one by one."""
    node = leaves[base + wp.tid()]
    r = span[node]
    if leaf_bounds_lanes(xy, positions, r[0], r[1], node, rect, lower, upper) != 0:
        return
    a = xy[r[0]]
    box = wp.vec4(a[0], a[0], a[1], a[1])
    lo = positions[r[0]]
    hi = lo
    for i in range(r[0], r[1]):
        a = xy[i]
        box = wp.vec4(wp.min(box[0], a[0]), wp.max(box[1], a[0]), wp.min(box[2], a[1]), wp.max(box[3], a[1]))
        lo = wp.min(lo, positions[i])
        hi = wp.max(hi, positions[i])
    rect[node] = box
    lower[node] = lo
    upper[node] = hi


#: Leaves per thread of :func:`gather_leaves_kernel` (a thread of Warp's CPU launch copies the
#: kernel's arguments, about 10 ns with ten arrays; a leaf holds about 16 receivers).
LEAF_BLOCK = 64


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return 0;
#else
    const wp::uint64 mask = (wp::uint64(1) << shift) - wp::uint64(1);
    if (l0 >= l1) return 1;
    const int last = wp::index(span, wp::index(leaves, l1 - 1))[1];  // the block's receivers end here
    for (int l = l0; l < l1; ++l) {
        const int node = wp::index(leaves, l);
        const wp::vec2i r = wp::index(span, node);
        wp::vec4 box;
        wp::vec3 lo, hi;
        for (int j = r[0]; j < r[1]; ++j) {
            if (j + AHEAD < last) {
                const int k = (int)(wp::index(keys, j + AHEAD) & mask);
                __builtin_prefetch(wp::address(xy, k));
                __builtin_prefetch(wp::address(positions, k));
            }
            const int i = (int)(wp::index(keys, j) & mask);
            const wp::vec2 a = wp::index(xy, i);
            const wp::vec3 p = wp::index(positions, i);
            wp::index(ids, j) = i;
            wp::index(tree_xy, j) = a;
            wp::index(tree_pos, j) = p;
            if (j == r[0]) {  // the scalar loop's start: its first receiver, then every one from it
                box = wp::vec4(a[0], a[0], a[1], a[1]);
                lo = p;
                hi = p;
            }
            box = wp::vec4(wp::min(box[0], a[0]), wp::max(box[1], a[0]), wp::min(box[2], a[1]), wp::max(box[3], a[1]));
            lo = wp::min(lo, p);
            hi = wp::max(hi, p);
        }
        wp::index(rect, node) = box;
        wp::index(lower, node) = lo;
        wp::index(upper, node) = hi;
    }
    return 1;
#endif
""".replace("AHEAD", str(_AHEAD)))
def _gather_leaves(leaves: wp.array[wp.int32], span: wp.array[wp.vec2i], l0: int, l1: int, keys: wp.array[wp.uint64],
                   shift: wp.uint64, positions: wp.array[wp.vec3], xy: wp.array[wp.vec2], ids: wp.array[wp.int32],
                   tree_xy: wp.array[wp.vec2], tree_pos: wp.array[wp.vec3], rect: wp.array[wp.vec4],
                   lower: wp.array[wp.vec3], upper: wp.array[wp.vec3]) -> int:
    """The gather (:func:`gather_receivers_kernel`, packed keys) and the leaves' bounds
    (:func:`leaf_bounds_kernel`) in one pass over leaves ``l0 .. l1 - 1`` (consecutive in tree
    order), in C: each point is read once, at random, and its leaf's bounds grown while it is at
    hand, with the scalar loop's ``wp::min`` and ``wp::max`` in its order (its bits, which the
    vector bounds equal). The bounds had read every point again; city 1024^2, one thread, one
    process: gather 6.1 + leaf bounds 3.4 ms -> 6.3 ms. Returns 0 (nothing done) under CUDA."""
    ...


@wp.kernel(enable_backward=False)
def gather_leaves_kernel(
    base: int, leaves: wp.array[wp.int32], span: wp.array[wp.vec2i], keys: wp.array[wp.uint64], shift: wp.uint64,
    positions: wp.array[wp.vec3], xy: wp.array[wp.vec2], ids: wp.array[wp.int32], tree_xy: wp.array[wp.vec2],
    tree_pos: wp.array[wp.vec3], rect: wp.array[wp.vec4], lower: wp.array[wp.vec3], upper: wp.array[wp.vec3],
):
    """:func:`_gather_leaves` over a block of ``LEAF_BLOCK`` leaves a thread (CPU only)."""
    b = base + wp.tid()
    _gather_leaves(leaves, span, b * LEAF_BLOCK, wp.min((b + 1) * LEAF_BLOCK, leaves.shape[0]), keys, shift, positions,
                   xy, ids, tree_xy, tree_pos, rect, lower, upper)


_scratch = threading.local()
#: The largest buffer :func:`_reused` keeps (a larger one is made fresh for the call), so what a
#: thread keeps stays bounded: the caster buffers grow with faces x casters (about 0.6 KiB per
#: caster over six faces; the edges reach the cap at about 87k casters), the receivers' with N
#: (the largest, the tree-order positions, reach it at 2.8M receivers).
REUSE_MAX_BYTES = 32 << 20


def _reused(name: str, n: int, dtype, device: str, shape: tuple | None = None) -> wp.array:
    """An uninitialised ``(n,)`` array (``shape`` if given, of ``n`` elements) for one call's use
    only, on the CPU a view of a buffer this thread keeps between calls (grown as needed). A fresh
    array's pages are faulted in when the kernels first write them, about 0.7 us a 4 KiB page and
    serial in the kernel: the 48 bytes a receiver of these buffers cost 8-10 ms of the one-thread
    build at 1M receivers (soup, build 41 -> 31 ms with glibc told to keep freed memory). The view
    itself is kept too and handed back while ``n`` and ``shape`` repeat (a slice and a reshape are
    4-8 us of Python each, about 30 a call). Nothing made here may leave :func:`afsm`."""
    if not wp.get_device(device).is_cpu or n * wp.types.type_size_in_bytes(dtype) > REUSE_MAX_BYTES:
        buf = wp.empty(n, dtype=dtype, device=device)
        return buf if shape is None else buf.reshape(shape)
    buffers = getattr(_scratch, "buffers", None)
    if buffers is None:
        buffers = _scratch.buffers = {}
    kept = buffers.get(name)
    if kept is not None and kept[1] == (n, shape) and kept[0].dtype == dtype:
        return kept[2]
    buf = None if kept is None else kept[0]
    if buf is None or buf.dtype != dtype or buf.shape[0] < n:
        buf = wp.empty(max(n, 1), dtype=dtype, device=device)
    view = buf[:n] if shape is None else buf[:n].reshape(shape)
    buffers[name] = (buf, (n, shape), view)
    return view


def _opts(device: str, threads: int, receivers: int | None = None) -> dict:
    """``parallel.launch_chunked``'s device, threads and chunks per thread: one chunk on one thread (a
    launch packs its arguments, 0.1-0.3 ms with the trees' structs), else four (balance; 1 and 2 were
    within the noise of 4 at two threads on city, tree and soup 512^2 once the caller took chunks too).
    Measured again with one chunk a thread for the kernels of even work (projection, receiver box,
    gather, leaf bounds, resolve) and four for the others, two threads, wall medians of 9 in one
    process: tree sun 512^2 17.7 -> 17.1 ms, city 512^2 19.0 -> 17.9, but city 1024^2 41.8 -> 42.4
    (a late helper then leaves its chunk to the end); not kept.
    With ``receivers`` (a kernel whose work is even over that many receivers) below
    ``ONE_THREAD_BELOW``, one thread: such a kernel then takes well under a millisecond, less than
    a helper's round trip (waking it, the chunks' launches and the wait cost 0.1-1 ms a launch)."""
    if receivers is not None and receivers < ONE_THREAD_BELOW:
        threads = 1
    return {"device": device, "threads": threads, "chunks_per_thread": 1 if threads == 1 else 4}


def _receiver_box(pos: wp.array, device: str, threads: int) -> np.ndarray:
    """``(2, 3)`` the receivers' box: per block in a kernel, then over the blocks (NumPy's
    ``min(axis=0)`` over an ``(N, 3)`` array took 16 ms at 413k receivers)."""
    n_blocks = -(-pos.shape[0] // BLOCK)
    lower = wp.empty(n_blocks, dtype=wp.vec3, device=device)
    upper = wp.empty(n_blocks, dtype=wp.vec3, device=device)
    parallel.launch_chunked(block_bounds_kernel, n_blocks, **_opts(device, threads, pos.shape[0]), min_chunk=64,
                            inputs=[pos],
                            outputs=[lower, upper])
    return np.stack([lower.numpy().min(axis=0), upper.numpy().max(axis=0)])


def _build_forest(positions: np.ndarray, frames: np.ndarray, ortho: bool, origin: np.ndarray, config,
                  threads: int, device: str, timings: dict) -> tuple[Tree, dict]:
    """Project the receivers and build every face's kd-tree (``trees.build_kd_forest``; on the CPU
    with packed keys the gather and the leaves' bounds then in one pass, :func:`gather_leaves_kernel`); returns
    the tree and its ``ids`` (Warp: the receiver of each tree position), ``leaves`` (Warp),
    ``units`` ``(U, 2)`` (subtree root, face) and ``face_root`` ``(F,)`` (-1: no receivers)."""
    t0 = time.perf_counter()
    n = len(positions)
    # on the CPU the kernels read the caller's float32 array in place (a copy was 2-4 ms at 1M, serial)
    pos = wp.array(np.ascontiguousarray(positions, dtype=np.float32), dtype=wp.vec3, device=device,
                   copy=not wp.get_device(device).is_cpu)
    if ortho:  # quantize over the extent of the receivers' box (corners projected); cube faces span [-1, 1]
        box = _receiver_box(pos, device, threads)
        corners = np.stack(np.meshgrid(*zip(*box), indexing="ij"), -1)
        uv = corners.reshape(-1, 3).astype(np.float64) @ frames[0, :2].T
        lo, hi = uv.min(axis=0), uv.max(axis=0)
    else:
        lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    shift = _INDEX_BITS if n < (1 << _INDEX_BITS) else 0  # keys hold 35 bits: 21 more for the index
    key = _reused("key", n, wp.uint64, device)
    xy = _reused("projected", n, wp.vec2, device)
    frames_wp = wp.array(frames, dtype=wp.mat33d, device=device)
    parallel.launch_chunked(project_receivers_kernel, -(-n // BLOCK), **_opts(device, threads, n), min_chunk=64,
                            inputs=[pos, wp.vec3d(*origin), frames_wp, int(ortho), wp.vec2d(*lo),
                                    wp.vec2d(*(1.0 / np.where(hi > lo, hi - lo, 1.0))), wp.uint64(shift)],
                            outputs=[key, xy])
    timings["project"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    keys = key.numpy()
    if shift:
        # in place, on the Warp array's memory: the order among equal keys changes no result
        sort_keys(keys, threads=threads)
        if not wp.get_device(device).is_cpu:  # off the CPU, numpy() is a host copy: send the order back
            key = wp.array(keys, dtype=wp.uint64, device=device)
        order = wp.zeros(0, dtype=wp.int32, device=device)
    else:
        perm = np.argsort(keys)
        keys = key = wp.array(keys[perm], dtype=wp.uint64, device=device)
        keys = keys.numpy()
        order = wp.array(perm.astype(np.int32), dtype=wp.int32, device=device)
    # receivers at the light (the largest key) are in no tree
    face_keys = (np.arange(len(frames) + 1, dtype=np.uint64) << np.uint64(32)) << np.uint64(shift)
    tree_start = np.searchsorted(keys, face_keys)
    n_tree = int(tree_start[-1])
    forest_args = (key, shift, tree_start, config.leaf_size, config.depth_cap, max(UNITS, UNITS_PER_THREAD * threads),
                   device)
    ids = _reused("ids", n_tree, wp.int32, device)
    tree_xy = _reused("xy", n_tree, wp.vec2, device)
    tree_pos = _reused("positions", n_tree, wp.vec3, device)

    def gather():
        parallel.launch_chunked(gather_receivers_kernel, -(-n_tree // BLOCK), **_opts(device, threads, n_tree),
                                min_chunk=64,
                                inputs=[key, wp.uint64(shift), order, pos, xy],
                                outputs=[ids, tree_xy, tree_pos])

    if shift and wp.get_device(device).is_cpu:
        # the forest first, then the gather and the leaves' bounds in one pass over the leaves (the
        # bounds had read every point again in tree order, 3.1 ms of the city's build at 1024^2)
        forest = build_kd_forest(*forest_args)
        tree = _new_tree(forest, tree_xy, tree_pos, device)
        leaves = forest["leaves"]
        parallel.launch_chunked(gather_leaves_kernel, -(-leaves.shape[0] // LEAF_BLOCK),
                                **_opts(device, threads, n_tree), min_chunk=16,
                                inputs=[leaves, tree.span, key, wp.uint64(shift), pos, xy],
                                outputs=[ids, tree_xy, tree_pos, tree.rect, tree.lower, tree.upper])
        _inner_bounds(tree, device)
    else:
        if threads > 1 and wp.get_device(device).is_cpu:
            # the forest's kernels run on one thread (4-6 ms at 1M receivers) and need only the keys,
            # as the gather does: a helper builds it while this thread takes the gather's chunks, and
            # then takes those left (its share of the gather is queued behind the forest)
            future = parallel.helper_pool(threads).submit(build_kd_forest, *forest_args)
            gather()
            forest = future.result()
        else:
            forest = build_kd_forest(*forest_args)
            gather()
        tree = _node_bounds(forest, tree_xy, tree_pos, device, threads)
    timings["build"] = time.perf_counter() - t0
    return tree, {"ids": ids, "leaves": forest["leaves"], "units": forest["units"], "face_root": forest["root"]}


def _new_tree(forest: dict, xy: wp.array, positions: wp.array, device: str) -> Tree:
    """The :class:`Tree` over ``forest``'s nodes, its bounds' buffers unset."""
    n_nodes = forest["span"].shape[0]
    tree = Tree()
    tree.rect = _reused("node rect", n_nodes, wp.vec4, device)  # every node's is written by the bounds
    tree.lower = _reused("node lower", n_nodes, wp.vec3, device)
    tree.upper = _reused("node upper", n_nodes, wp.vec3, device)
    tree.child, tree.span, tree.parent = forest["child"], forest["span"], forest["parent"]
    tree.positions, tree.xy = positions, xy
    return tree


def _inner_bounds(tree: Tree, device: str) -> None:
    """The inner nodes' bounds from their children's, in one thread (children follow parents)."""
    wp.launch(inner_bounds_kernel, dim=1, device=device, inputs=[tree.rect.shape[0], tree.child],
              outputs=[tree.rect, tree.lower, tree.upper])


def _node_bounds(forest: dict, xy: wp.array, positions: wp.array, device: str, threads: int) -> Tree:
    """Leaf bounds in a kernel over the leaves, inner nodes from their children in one thread."""
    tree = _new_tree(forest, xy, positions, device)
    leaves = forest["leaves"]
    parallel.launch_chunked(leaf_bounds_kernel, leaves.shape[0], **_opts(device, threads, positions.shape[0]),
                            min_chunk=1024,
                            inputs=[leaves, tree.span, xy, positions],
                            outputs=[tree.rect, tree.lower, tree.upper])
    _inner_bounds(tree, device)
    return tree


