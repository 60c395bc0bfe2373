"""Our BVH: its structure, and raycast through it against the brute-force oracle on the hard cases."""

import numpy as np
import pytest

import warpshadow as ws
import warpshadow.bvh as bvh
import warpshadow.raycast as rc
from helpers import icosphere, merge, quad, random_soup
from warpshadow.raycast import raycast, raycast_oracle


def _walk(tree):
    """(entry box, primitives below it) for every used entry, by a plain Python walk of the arrays."""
    w = bvh.WIDTH
    box = tree.nodes.box.numpy().reshape(-1, 6, w)
    ref = tree.nodes.ref.numpy()
    out = []

    def below(node):
        prims = []
        for k in range(w):
            r = int(ref[node, k])
            if r == bvh._EMPTY:
                assert np.all(box[node, :3, k] == np.inf) and np.all(box[node, 3:, k] == -np.inf)
                continue
            if r >= 0:
                ps = below(r)
            else:
                packed = -(r + 1)
                ps = list(range(packed // bvh.LEAF_PACK, packed // bvh.LEAF_PACK + packed % bvh.LEAF_PACK))
                assert 1 <= len(ps) <= tree.leaf_size
            out.append((box[node, :3, k], box[node, 3:, k], ps))
            prims += ps
        return prims

    return below(0), out


@pytest.mark.parametrize("kind", ["uniform", "clustered", "identical", "tiny", "one"])
def test_every_primitive_in_one_leaf_and_boxes_hold_their_primitives(rng, kind):
    n = {"uniform": 500, "clustered": 400, "identical": 70, "tiny": 90, "one": 1}[kind]
    if kind == "uniform":
        lo = rng.uniform(-1, 1, (n, 3))
    elif kind == "tiny":  # centroid extents far below 1e-30 on one axis: binned as one bin, no overflow
        lo = rng.uniform(-1, 1, (n, 3)) * [1, 1e-36, 1]
    elif kind == "clustered":  # two far clusters, one of them flat: unbalanced SAH splits
        lo = np.concatenate([rng.uniform(-1, 1, (n // 2, 3)) * [1, 1e-4, 1], rng.uniform(99, 100, (n // 2, 3))])
    else:  # every centroid equal: no SAH split exists, the middle split must still end
        lo = np.zeros((n, 3))
    hi = lo + rng.uniform(0, 0.05, (n, 3)) * ([1, 1e-36, 1] if kind == "tiny" else 1)
    tree = bvh.SegmentBvh(lo, hi)
    assert np.array_equal(np.sort(tree.order), np.arange(n))
    prims, entries = _walk(tree)
    assert sorted(prims) == list(range(n))  # each BVH position exactly once
    plo, phi = lo[tree.order].astype(np.float32), hi[tree.order].astype(np.float32)
    assert np.array_equal(tree.nodes.pbox.numpy(), np.concatenate([plo, phi], 1))
    for elo, ehi, ps in entries:
        assert np.all(elo <= plo[ps].min(axis=0)) and np.all(ehi >= phi[ps].max(axis=0))


def test_sah_separates_far_clusters_at_the_root(rng):
    lo = np.concatenate([rng.uniform(0, 1, (64, 3)), rng.uniform(50, 51, (64, 3))])
    tree = bvh.SegmentBvh(lo, lo + 0.01)
    for _, _, ps in _walk(tree)[1]:  # the root's entries are already below the first split
        assert len({int(tree.order[p]) < 64 for p in ps}) == 1


def test_bad_input():
    with pytest.raises(ValueError, match="at least one box"):
        bvh.SegmentBvh(np.zeros((0, 3)), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="at least one box"):
        bvh.SegmentBvh(np.zeros((2, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="leaf_size"):
        bvh.SegmentBvh(np.zeros((2, 3)), np.ones((2, 3)), leaf_size=16)


def test_morton_order_is_a_spatial_permutation(rng):
    pts = rng.uniform(-3, 5, (2000, 3))
    order = bvh.morton_order(pts)
    assert np.array_equal(np.sort(order), np.arange(2000))
    step = np.linalg.norm(np.diff(pts[order], axis=0), axis=1).mean()
    assert step < 0.3 * np.linalg.norm(np.diff(pts, axis=0), axis=1).mean()  # neighbours in order are near
    assert len(bvh.morton_order(pts[:1])) == 1
    assert bvh.incoherent(pts) and not bvh.incoherent(pts[order])  # shuffled is, Morton-ordered is not
    g = np.stack(np.meshgrid(np.arange(50.0), np.arange(50.0), [0.0]), -1).reshape(-1, 3)
    assert not bvh.incoherent(g)  # rows of a grid (a camera's pixels) are coherent


LIGHTS = {
    "point": ws.PointLight(position=(0.2, 3.0, 0.1)),
    "directional": ws.DirectionalLight(direction=(0.0, -1.0, 0.0)),  # axis-aligned: zero direction components
    "rect": ws.RectLight(center=(0.0, 3.0, 0.0), normal=(0, -1, 0), u_axis=(1, 0, 0), width=1.0, height=1.0),
}


def _check(scene, rec, light, m=16):
    a = raycast(scene, rec, light, samples=m, seed=2, threads=1)
    b = raycast_oracle(scene, rec, light, samples=m, seed=2)
    assert np.array_equal(a.visibility, b.visibility)
    assert (a.blocked_bits is None) == (b.blocked_bits is None)
    if a.blocked_bits is not None:
        assert np.array_equal(a.blocked_bits, b.blocked_bits)
    return a


@pytest.mark.parametrize("light_name", list(LIGHTS))
def test_degenerate_triangles_equal_oracle(rng, light_name):
    pts, idx = random_soup(rng, 120, spread=1.0, size=0.3)
    pts[:, 1] += 1.2
    v = pts.reshape(-1, 3, 3)
    v[::4, 2] = v[::4, 1]  # repeated vertex
    v[1::4, 2] = 0.5 * (v[1::4, 0] + v[1::4, 1])  # collinear
    v[2::8, :] = v[2::8, :1]  # a point
    v[3::8, :, 1] = v[3::8, :1, 1]  # flat in y: seen edge-on by the axis-aligned light
    ground = quad([(-3, 0, -3), (-3, 0, 3), (3, 0, 3), (3, 0, -3)])
    scene = ws.Scene.from_arrays(*merge((v.reshape(-1, 3), idx), ground))
    rec = ws.Receivers.from_points(np.concatenate([rng.uniform(-1.5, 1.5, (300, 3)) + [0, 1.2, 0],
                                                   v.reshape(-1, 3)[::5]]))  # some receivers on the vertices
    vis = _check(scene, rec, LIGHTS[light_name]).visibility
    assert 0.05 < vis.mean() < 0.95


@pytest.mark.parametrize("light_name", list(LIGHTS))
def test_receivers_on_shared_edges_and_grazing_segments_equal_oracle(light_name):
    # a grid of quads on integer coordinates: segments from receivers straight up run along
    # shared edges and vertices of the tilted sheet above, and axis-aligned rays meet boxes at their faces
    k = 6
    g = np.arange(k + 1, dtype=np.float32) - k / 2
    x, z = np.meshgrid(g, g)
    sheet = np.stack([x.ravel(), 1.0 + 0.25 * x.ravel(), z.ravel()], 1).astype(np.float32)
    quads = [(i * (k + 1) + j, i * (k + 1) + j + 1, (i + 1) * (k + 1) + j + 1, (i + 1) * (k + 1) + j)
             for i in range(k) for j in range(k)]
    tris = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))], np.int32)
    floor = quad([(-4, 0, -4), (-4, 0, 4), (4, 0, 4), (4, 0, -4)])
    scene = ws.Scene.from_arrays(*merge((sheet, tris), floor))
    half = np.arange(-2 * k, 2 * k + 1, dtype=np.float32) / 4  # on edges, vertices and between
    rx, rz = np.meshgrid(half, half)
    on_floor = np.stack([rx.ravel(), np.full(rx.size, 0.25, np.float32), rz.ravel()], 1)
    on_sheet = sheet.copy()  # receivers exactly on the sheet's vertices: the open segment starts there
    rec = ws.Receivers.from_points(np.concatenate([on_floor, on_sheet]))
    vis = _check(scene, rec, LIGHTS[light_name]).visibility
    assert vis.min() == 0.0 and vis.max() == 1.0


def test_segments_parallel_to_axes_through_box_faces():
    # light and receivers on one axis-aligned line per receiver; casters whose boxes have a face on it
    tri = np.array([[0.5, 1.0, -1.0], [0.5, 1.0, 1.0], [1.5, 1.0, 0.0]], np.float32)
    scene = ws.Scene.from_arrays(np.concatenate([tri, tri + [0, 0.5, 0]]), np.arange(6).reshape(2, 3))
    xs = np.linspace(0.0, 2.0, 41, dtype=np.float32)
    rec = ws.Receivers.from_points(np.stack([xs, np.zeros_like(xs), np.zeros_like(xs)], 1))
    light = ws.DirectionalLight(direction=(0.0, -1.0, 0.0))
    vis = _check(scene, rec, light).visibility
    assert vis[xs < 0.5].min() == 1.0 and vis[(xs > 0.5) & (xs < 1.5)].max() == 0.0


@pytest.mark.parametrize("light_name", ["point", "rect"])
def test_incoherent_vertex_receivers_equal_oracle(rng, light_name):
    parts = [icosphere(1, 0.3, c) for c in rng.uniform(-1, 1, (6, 3)) + [0, 1.2, 0]]
    parts.append(quad([(-3, 0, -3), (-3, 0, 3), (3, 0, 3), (3, 0, -3)]))
    scene = ws.Scene.from_arrays(*merge(*parts))
    rec = ws.receivers_from_vertices(scene)
    shuffled = ws.Receivers.from_points(rec.positions[rng.permutation(len(rec))])
    vis = _check(scene, shuffled, LIGHTS[light_name]).visibility
    assert 0.0 < vis.mean() < 1.0


def test_morton_order_changes_no_bit(rng, monkeypatch):
    pts, idx = random_soup(rng, 200)
    scene = ws.Scene.from_arrays(pts, idx)
    rec = ws.Receivers.from_points(rng.uniform(-1.6, 1.6, (500, 3)))
    assert bvh.incoherent(rec.positions)  # so the Morton path is taken
    for light in (LIGHTS["point"], LIGHTS["rect"]):
        a = raycast(scene, rec, light, samples=40)
        monkeypatch.setattr(rc, "MORTON_ORDER", False)
        b = raycast(scene, rec, light, samples=40)
        monkeypatch.setattr(rc, "MORTON_ORDER", True)
        assert np.array_equal(a.visibility, b.visibility)
        assert (a.blocked_bits is None and b.blocked_bits is None) or np.array_equal(a.blocked_bits, b.blocked_bits)


@pytest.mark.parametrize("translucent", [False, True])
def test_refit_after_moving_vertices_equals_a_fresh_build(rng, translucent):
    pts, idx = random_soup(rng, 300, spread=1.0, size=0.2)
    opacity = rng.choice([0.3, 1.0], size=len(idx)).astype(np.float32) if translucent else None
    scene = ws.Scene.from_arrays(pts, idx, opacity=opacity)
    rec = ws.Receivers.from_points(rng.uniform(-1.6, 1.6, (400, 3)))
    light = LIGHTS["rect"]
    casters = rc._Casters(scene, "cpu", with_bvh=True)
    # a large motion: half the triangles swap places with the other half, so the old tree is poor but valid
    moved = pts.copy()
    moved[: len(pts) // 2] += [1.5, 0.3, -0.7]
    moved_scene = ws.Scene.from_arrays(moved, idx, opacity=opacity)
    casters.refit(moved_scene)
    moved_scene._device_cache[("raycast casters", "cpu", True)] = casters
    refitted = raycast(moved_scene, rec, light, samples=24)
    fresh = raycast(ws.Scene.from_arrays(moved, idx, opacity=opacity), rec, light, samples=24)
    assert np.array_equal(refitted.blocked_bits, fresh.blocked_bits)
    assert np.array_equal(refitted.visibility, fresh.visibility)
    assert not np.array_equal(refitted.visibility, raycast(scene, rec, light, samples=24).visibility)
    # and the refitted boxes still hold their primitives
    verts = moved_scene.caster_table()[0][casters.bvh.order].astype(np.float64)
    for elo, ehi, ps in _walk(casters.bvh)[1]:
        assert np.all(elo <= verts[ps].min(axis=(0, 1))) and np.all(ehi >= verts[ps].max(axis=(0, 1)))


def test_depth_guard_halves_by_count(rng, monkeypatch):
    # boxes at x = 2**-i: binned SAH peels a few off per level; past SAH_DEPTH nodes are halved
    x = 2.0 ** -np.arange(300.0)
    lo = np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1)
    deep = bvh.SegmentBvh(lo, lo + 1e-12).depth
    monkeypatch.setattr(bvh, "SAH_DEPTH", 3)
    tree = bvh.SegmentBvh(lo, lo + 1e-12)
    assert tree.depth <= 3 + int(np.ceil(np.log2(300 / 4))) + 2 < deep
    prims, entries = _walk(tree)
    assert sorted(prims) == list(range(300))


@pytest.mark.parametrize("greedy", [False, True])
@pytest.mark.parametrize("width", [2, 4, 8])
def test_collapse_to_any_width_reaches_every_binary_leaf_once(rng, width, greedy):
    # the wide nodes hold binary descendants log2(width) levels down: walking them from the root must
    # reach every binary leaf exactly once, each wide node's binary node must be an ancestor of its
    # entries, and entries must be leaves or kept (wide) nodes
    lo = rng.uniform(-1, 1, (700, 3))
    hi = lo + rng.uniform(0, 0.05, (700, 3))
    tree = bvh.SegmentBvh(lo, hi, leaf_size=3)
    t = tree._tree
    if greedy:  # fills each wide node by opening its largest inner entry first
        blo, bhi = bvh._binary_boxes(t, lo, hi)
        wide = bvh._collapse_greedy(t, width, bvh._half_area_np(blo.numpy(), bhi.numpy()))
    else:
        wide = bvh._collapse(t, width)
    kept, entries = wide["kept"], wide["entries"]
    assert kept[0] == 0 and entries.shape == (len(kept), width)
    wide_of = {int(b): i for i, b in enumerate(kept)}
    reached = []

    def walk(i):
        for e in entries[i]:
            if e < 0:
                continue
            a = int(e)
            while a != kept[i]:  # an entry lies below the binary node its wide node stands for
                a = int(t["parent"][a])
                assert a >= 0
            if t["left"][e] < 0:
                reached.append(int(e))
            else:
                walk(wide_of[int(e)])

    walk(0)
    leaves = np.flatnonzero(t["left"] < 0)
    assert sorted(reached) == sorted(leaves.tolist())
    if greedy and width > 2:  # a node holds fewer than width entries only where all are leaves
        for row in entries:
            used = row[row >= 0]
            assert len(used) == width or np.all(t["left"][used] < 0)



def _entry_mask_kernel():
    """``out[i, n]``: the vector entry mask (``bvh._make_entry_mask``, the octant of ``inv[i]``) of
    segment ``i`` against node ``n``."""
    import warp as wp

    m0, m1, m2, m3, m4, m5, m6, m7 = (bvh._make_entry_mask(o) for o in range(8))

    @wp.kernel(enable_backward=False, module="unique")
    def entry_mask_kernel(box: wp.array[bvh.NodeBoxes], p: wp.array[wp.vec3], inv: wp.array[wp.vec3], max_t: float,
                          out: wp.array2d[wp.int32]):
        i, n = wp.tid()
        q = inv[i]
        o = wp.where(q[0] >= 0.0, 1, 0) + wp.where(q[1] >= 0.0, 2, 0) + wp.where(q[2] >= 0.0, 4, 0)
        m = int(0)
        if o == 0:
            m = m0(box, n, p[i], q, max_t)
        elif o == 1:
            m = m1(box, n, p[i], q, max_t)
        elif o == 2:
            m = m2(box, n, p[i], q, max_t)
        elif o == 3:
            m = m3(box, n, p[i], q, max_t)
        elif o == 4:
            m = m4(box, n, p[i], q, max_t)
        elif o == 5:
            m = m5(box, n, p[i], q, max_t)
        elif o == 6:
            m = m6(box, n, p[i], q, max_t)
        else:
            m = m7(box, n, p[i], q, max_t)
        out[i, n] = m

    return entry_mask_kernel


def test_vector_entry_mask_equals_the_scalar_slab_test(rng):
    """The vector entry test (``WIDTH`` entries at once) gives, bit for bit, the scalar slab test's answer (float32, near and far
    planes by the direction's signs) for every octant, unused (inverted) entries, directions with a
    zero component (``inverse_direction``'s 1e30) and segments starting inside boxes."""
    import warp as wp

    lo = rng.uniform(-1, 1, (203, 3))  # 203 boxes: some nodes keep unused entries
    tree = bvh.SegmentBvh(lo, lo + rng.uniform(0, 0.3, (203, 3)))
    rows = tree.nodes.box.numpy().reshape(-1, 6, bvh.WIDTH)
    assert np.any(tree.nodes.ref.numpy() == bvh._EMPTY)
    n = 512
    p = rng.uniform(-1.2, 1.2, (n, 3)).astype(np.float32)
    d = rng.normal(size=(n, 3))
    d[::7, rng.integers(0, 3)] = 0.0
    d[::11] = d[::11] * [1, 0, 0]
    inv = np.where(np.abs(d) > 1e-30, 1.0 / np.where(d == 0, 1, d), 1e30).astype(np.float32)
    max_t = np.float32(1.5)
    out = wp.zeros((n, len(rows)), dtype=wp.int32)
    wp.launch(_entry_mask_kernel(), dim=(n, len(rows)), inputs=[tree.nodes.box, wp.array(p, dtype=wp.vec3),
              wp.array(inv, dtype=wp.vec3), float(max_t)], outputs=[out])
    pos = inv >= 0  # near plane: lo where the direction is non-negative
    near = np.where(pos[:, None, :, None], rows[None, :, :3], rows[None, :, 3:])  # (n, nodes, 3, w)
    far = np.where(pos[:, None, :, None], rows[None, :, 3:], rows[None, :, :3])
    with np.errstate(invalid="ignore", over="ignore"):
        a = (near - p[:, None, :, None]) * inv[:, None, :, None]
        b = (far - p[:, None, :, None]) * inv[:, None, :, None]
    t_in = np.maximum(a.max(axis=2), np.float32(0))
    t_out = np.minimum(b.min(axis=2), max_t)
    want = ((t_in <= t_out) * (1 << np.arange(bvh.WIDTH))).sum(axis=2)
    got = out.numpy()
    assert np.array_equal(got, want)
    assert 0 < np.count_nonzero(got) < got.size


def _packet_prims_kernel():
    import warp as wp

    @wp.kernel(enable_backward=False)
    def packet_prims_kernel(pbox: wp.array[bvh.PrimBox], rays: wp.array[wp.float32], masks: wp.array[wp.uint32],
                            max_t: float, got: wp.array2d[wp.uint32], want: wp.array2d[wp.uint32]):
        g, c = wp.tid()
        base = g * bvh.RAY_BLOCK
        m = masks[g]
        got[g, c] = bvh._packet_prims(pbox, c, rays, base, m, max_t)
        ref = wp.uint32(0)
        for j in range(bvh.PACKET):
            if (m >> wp.uint32(j)) & wp.uint32(1) != wp.uint32(0):
                p = wp.vec3(rays[base + j], rays[base + bvh.PACKET + j], rays[base + 2 * bvh.PACKET + j])
                ix = rays[base + 3 * bvh.PACKET + j]
                iy = rays[base + 4 * bvh.PACKET + j]
                iz = rays[base + 5 * bvh.PACKET + j]
                if bvh._prim_met(pbox[c], p, ix, iy, iz, max_t):
                    ref = ref | (wp.uint32(1) << wp.uint32(j))
        want[g, c] = ref

    return packet_prims_kernel


@pytest.mark.parametrize("max_t", [1.0, 1.0e30])
def test_packet_prim_mask_equals_the_scalar_box_test(rng, max_t):
    """A packet's primitive-box test, 8 segments at a time (``bvh._packet_prims``, segments by column in
    ``RAY_BLOCK``s), gives bit for bit the scalar test of each segment (``_prim_met``, what the walk
    and the shafts use): every lane of every group of 8, masks with empty groups, single bits and
    all bits, directions with zero components (``inverse_direction``'s 1e30), starts inside boxes."""
    import warp as wp

    groups, prims, n = 24, 40, bvh.PACKET
    lo = rng.uniform(-1, 1, (prims, 3))
    pbox = np.concatenate([lo, lo + rng.uniform(0, 0.6, (prims, 3))], 1).astype(np.float32)
    p = rng.uniform(-1.3, 1.3, (groups, n, 3))
    p[0, :8] = (pbox[:8, :3] + pbox[:8, 3:]) / 2  # starting inside boxes
    d = rng.normal(size=(groups, n, 3))
    d[:, ::5, rng.integers(0, 3)] = 0.0
    d[:, ::7] *= [0, 1, 0]
    inv = np.where(np.abs(d) > 1e-30, 1.0 / np.where(d == 0, 1, d), 1e30)
    block = np.concatenate([p.transpose(0, 2, 1), inv.transpose(0, 2, 1)], 1).astype(np.float32)  # (groups, 6, n)
    masks = rng.integers(0, 2**32, groups, dtype=np.uint64).astype(np.uint32)
    masks[:4] = [0, 0xFFFFFFFF, 0x00FF00FF, 0xFF000000]
    masks[4:8] = [1, 1 << 31, 1 << 8, 0x0000FF00]
    got = wp.zeros((groups, prims), dtype=wp.uint32)
    want = wp.zeros((groups, prims), dtype=wp.uint32)
    wp.launch(_packet_prims_kernel(), dim=(groups, prims), inputs=[wp.array(pbox, dtype=bvh.PrimBox),
              wp.array(block.reshape(-1), dtype=wp.float32), wp.array(masks, dtype=wp.uint32), float(max_t)],
              outputs=[got, want])
    g, w = got.numpy(), want.numpy()
    assert np.array_equal(g, w)
    assert np.all(g & ~masks[:, None] == 0)
    assert 0.1 < np.count_nonzero(w) / w.size < 0.9  # boxes both met and missed


def _binary_boxes_reference(t, lowers, uppers):
    """Every binary node's box by NumPy: leaves by ``reduceat`` over BVH order, inner nodes level by level."""
    lowers, uppers = lowers[t["perm"]], uppers[t["perm"]]
    lo, hi = np.empty((len(t["left"]), 3)), np.empty((len(t["left"]), 3))
    leaves = np.flatnonzero(t["left"] < 0)
    starts = t["begin"][leaves]
    srt = np.argsort(starts)
    lo[leaves[srt]] = np.minimum.reduceat(lowers, starts[srt], axis=0)
    hi[leaves[srt]] = np.maximum.reduceat(uppers, starts[srt], axis=0)
    inner = np.flatnonzero(t["left"] >= 0)
    for level in range(int(t["depth"][inner].max(initial=0)), -1, -1):
        k = inner[t["depth"][inner] == level]
        lo[k] = np.minimum(lo[t["left"][k]], lo[t["right"][k]])
        hi[k] = np.maximum(hi[t["right"][k]], hi[t["left"][k]])
    return lo, hi


def _collapse_greedy_reference(t, width, area):
    """The greedy collapse as a plain Python queue (the code the kernel replaced)."""
    left, right = t["left"].tolist(), t["right"].tolist()
    kept, rows, level, i = [0], [], [1], 0
    while i < len(kept):
        ents = [left[kept[i]], right[kept[i]]]
        while len(ents) < width:
            best, best_area = -1, -1.0
            for j, e in enumerate(ents):
                if left[e] >= 0 and area[e] > best_area:
                    best, best_area = j, area[e]
            if best < 0:
                break
            e = ents[best]
            ents[best:best + 1] = [left[e], right[e]]
        for e in ents:
            if left[e] >= 0:
                kept.append(e)
                level.append(level[i] + 1)
        rows.append(ents + [-1] * (width - len(ents)))
        i += 1
    return np.array(kept), np.array(rows), max(level)


@pytest.mark.parametrize("width", [2, 3, 5, 8])
@pytest.mark.parametrize("kind", ["uniform", "ties"])
def test_build_kernels_equal_their_numpy_references(rng, width, kind):
    # the one-thread kernels of the build (binary boxes bottom-up, the greedy collapse's queue) against
    # the NumPy and Python code they replaced, value for value; "ties": many equal areas, where the
    # first of the largest must be opened
    n = 900
    if kind == "uniform":
        lo = rng.uniform(-1, 1, (n, 3))
        hi = lo + rng.uniform(0, 0.05, (n, 3))
    else:
        lo = rng.integers(0, 6, (n, 3)).astype(np.float64)
        hi = lo + 1.0
    tree = bvh.SegmentBvh(lo, hi, leaf_size=2)
    t = tree._tree
    blo, bhi = bvh._binary_boxes(t, lo, hi)
    rlo, rhi = _binary_boxes_reference(t, lo, hi)
    assert np.array_equal(blo.numpy(), rlo) and np.array_equal(bhi.numpy(), rhi)
    area = bvh._half_area_np(rlo, rhi)
    wide = bvh._collapse_greedy(t, width, area)
    kept, rows, depth = _collapse_greedy_reference(t, width, area.tolist())
    assert np.array_equal(wide["kept"], kept) and np.array_equal(wide["entries"], rows) and wide["depth"] == depth
    # the node rows and primitive boxes: the float32 roundings of those boxes, unused entries inverted
    box = tree.nodes.box.numpy().reshape(-1, 6, bvh.WIDTH)
    e = tree._wide["entries"]
    assert np.array_equal(box[:, :3].transpose(0, 2, 1)[e >= 0], rlo[e[e >= 0]].astype(np.float32))
    assert np.array_equal(box[:, 3:].transpose(0, 2, 1)[e >= 0], rhi[e[e >= 0]].astype(np.float32))
    unused_lo, unused_hi = box[:, :3].transpose(0, 2, 1)[e < 0], box[:, 3:].transpose(0, 2, 1)[e < 0]
    assert np.all(unused_lo == np.inf) and np.all(unused_hi == -np.inf)
    pb = tree.nodes.pbox.numpy()
    assert np.array_equal(pb, np.concatenate([lo[tree.order], hi[tree.order]], 1).astype(np.float32))


def test_build_over_threads_gives_the_same_tree(rng, monkeypatch):
    # the levels cut into chunks over threads (BUILD_CHUNK lowered so that a small set is chunked)
    lo = rng.uniform(-1, 1, (3000, 3))
    hi = lo + rng.uniform(0, 0.05, (3000, 3))
    one = bvh.SegmentBvh(lo, hi, threads=1)
    monkeypatch.setattr(bvh, "BUILD_CHUNK", 64)
    two = bvh.SegmentBvh(lo, hi, threads=2)
    assert np.array_equal(one.order, two.order) and np.array_equal(one.nodes.ref.numpy(), two.nodes.ref.numpy())
    assert np.array_equal(one.nodes.box.numpy(), two.nodes.box.numpy())


def _root_split_reference(lo, hi):
    """The binned-SAH split of a whole set in float32 NumPy, every bin and axis tried in the kernel's
    order (the first of equal costs kept): the positions that go left, or None where no split exists."""
    lo, hi = lo.astype(np.float32), hi.astype(np.float32)
    c = np.float32(0.5) * (lo + hi)
    cmin = c.min(axis=0)
    ext = c.max(axis=0) - cmin
    scale = np.where(ext > 1e-30, np.float32(bvh.BINS) / np.where(ext > 1e-30, ext, 1), 0).astype(np.float32)
    bins = np.minimum(((c - cmin) * scale).astype(np.int32), bvh.BINS - 1)

    def half_area(lo_, hi_):
        e = np.maximum(hi_.max(axis=0) - lo_.min(axis=0), np.float32(0))
        return e[0] * e[1] + e[1] * e[2] + e[2] * e[0]

    best, left = np.float32(1e38), None
    for a in range(3):
        for j in range(bvh.BINS - 1):
            go = bins[:, a] <= j
            nl = int(go.sum())
            if 0 < nl < len(lo):
                cost = (half_area(lo[go], hi[go]) * np.float32(nl)
                        + half_area(lo[~go], hi[~go]) * np.float32(len(lo) - nl))
                if cost < best:
                    best, left = cost, go
    return left


@pytest.mark.parametrize("n", [5, 9, 17, 40])
def test_root_split_equals_a_numpy_binned_sah(rng, n):
    # small sets leave most bins empty, where the kernel skips them: the same split as trying every bin
    for _ in range(30):
        lo = rng.uniform(-1, 1, (n, 3)) * rng.uniform(0.01, 1, 3)
        if rng.uniform() < 0.5:  # clusters: runs of empty bins between them
            lo[: n // 2] += rng.uniform(2, 4, 3)
        hi = lo + rng.uniform(0, 0.3, (n, 3))
        t = bvh._build_binary(lo, hi, 1)
        go = _root_split_reference(lo, hi)
        if go is None:
            continue
        left = t["left"][0]
        assert sorted(t["perm"][t["begin"][left]:t["end"][left]].tolist()) == np.flatnonzero(go).tolist()


def test_every_node_splits_as_a_numpy_binned_sah(rng, monkeypatch):
    # the whole level loop (each level's ranges, depth flags and first right positions, the launch
    # replayed at each level's size) against the reference applied to every node's own primitives;
    # SAH_DEPTH lowered so that the deepest levels halve by count
    monkeypatch.setattr(bvh, "SAH_DEPTH", 4)
    for trial in range(6):
        n = int(rng.integers(60, 400))
        lo = rng.uniform(-1, 1, (n, 3)) * rng.uniform(0.01, 1, 3)
        if trial % 2:
            lo[: n // 3] += rng.uniform(2, 4, 3)
        hi = lo + rng.uniform(0, 0.3, (n, 3))
        t = bvh._build_binary(lo, hi, 3)
        inner = np.flatnonzero(t["left"] >= 0)
        assert t["depth"].max() > 5 and len(inner) == len(t["left"]) // 2
        for node in inner:
            b, e, left = t["begin"][node], t["end"][node], t["left"][node]
            prims = t["perm"][b:e]
            got = np.sort(t["perm"][t["begin"][left]:t["end"][left]])
            go = _root_split_reference(lo[prims], hi[prims]) if t["depth"][node] < bvh.SAH_DEPTH else None
            if go is None:  # halved by count
                assert t["end"][left] - b == (e - b) // 2
            else:
                assert np.array_equal(got, np.sort(prims[go])), (trial, node)


@pytest.mark.parametrize("kind", ["uniform", "clustered", "grid", "identical", "tiny", "signed zeros"])
def test_vector_split_choice_builds_the_scalar_tree(rng, kind, monkeypatch):
    # the build's splits chosen by the vector snippet against Warp's scalar code: the same tree
    n = 2000
    if kind == "uniform":
        lo = rng.uniform(-1, 1, (n, 3))
    elif kind == "clustered":
        lo = np.concatenate([rng.uniform(-1, 1, (n // 2, 3)) * [1, 1e-4, 1], rng.uniform(99, 100, (n // 2, 3))])
    elif kind == "grid":  # centroids on bin edges and equal costs: ties everywhere
        lo = rng.integers(0, 8, (n, 3)).astype(np.float64)
    elif kind == "identical":
        lo = np.zeros((n, 3))
    elif kind == "tiny":
        lo = rng.uniform(-1, 1, (n, 3)) * [1, 1e-36, 1]
    else:  # boxes at -0 and +0 on an axis: min and max must pick as Warp's does
        lo = rng.uniform(-1, 1, (n, 3)) * [1, 0, 1] * np.where(rng.uniform(size=(n, 1)) < 0.5, -1, 1)
    hi = lo + rng.uniform(0, 0.05, (n, 3)) * ([1, 0, 1] if kind in ("tiny", "signed zeros") else 1)
    vec = bvh._build_binary(lo, hi, 3)
    monkeypatch.setattr(bvh, "NATIVE_SPLIT", False)
    ref = bvh._build_binary(lo, hi, 3)
    for key in ("perm", "begin", "end", "left", "right"):
        assert np.array_equal(vec[key], ref[key]), key
