"""AFSM's caster set-up: the vector path (``caster_simd.setup_lanes`` inside
``casters.setup_casters_kernel``) against the scalar ``casters._setup_caster``, bit for bit.

The faces' frames here are axis-aligned (entries 0 and +-1, the light at the origin), so a
caster's face coordinates are its world coordinates permuted and negated, exactly: a test can then
place a vertex exactly on the near plane, or a caster whose grown box touches the root rectangle
exactly, and a comparison mutated from ``>=`` to ``>`` (or one rounding of difference) changes the
outcome. The tables hold a number of casters that is not a multiple of the vector's lanes, so the
last block goes to the scalar code.
"""

import numpy as np
import pytest
import warp as wp

import warpshadow as ws
from warpshadow.afsm import AfsmConfig
from warpshadow.afsm import casters as cs
from warpshadow.afsm.caster_simd import LANES, KidsRect, kids_overlap
from warpshadow.afsm.forest import _build_forest, _overlaps
from warpshadow.afsm.method import _faces


@wp.kernel(enable_backward=False, module="unique")
def _kids_overlap_kernel(node: wp.array[wp.int32], boxes: wp.array[wp.vec4], child: wp.array[wp.vec2i],
                         rect: wp.array[wp.vec4], kids_rect: wp.array[KidsRect], got: wp.array[wp.int32],
                         want: wp.array[wp.int32]):
    t = wp.tid()
    k = node[t]
    got[t] = kids_overlap(kids_rect, k, boxes[t])
    want[t] = int(_overlaps(rect[child[k][0]], boxes[t])) | (int(_overlaps(rect[child[k][1]], boxes[t])) << 1)


@wp.kernel(enable_backward=False, module="unique")
def _scalar_setup_kernel(
    verts: wp.array[wp.vec3], normals: wp.array[wp.vec3], frames: wp.array[wp.mat33d], origin: wp.vec3d, ortho: int,
    z_near: wp.float64, near_radius: wp.float64, face_scale: wp.float64, face_root: wp.array[wp.int32],
    rect: wp.array[wp.vec4], unit_of: wp.array[wp.int32], child: wp.array[wp.vec2i], status: wp.array2d[wp.int32],
    edges: wp.array3d[wp.vec4], box: wp.array2d[wp.vec4], near: wp.array[wp.int32], count: wp.array[wp.int32],
    slot_unit: wp.array[wp.int32], slot_start: wp.array[wp.int32], kids_rect: wp.array[KidsRect],
):
    """The reference: one caster a thread, all scalar, then its walks."""
    c = wp.tid()
    cs._setup_caster(c, verts, normals, frames, origin, ortho, z_near, near_radius, face_scale, face_root, rect,
                     status, edges, box, near)
    n_casters = normals.shape[0]
    for f in range(frames.shape[0]):
        st = status[f, c]
        if face_root[f] >= 0 and st != cs._SKIP:
            t = f * n_casters + c
            count[t] = cs._walk_units(face_root[f], st, box[f, c], unit_of, rect, child, kids_rect, cs.SLOTS * t,
                                      cs.SLOTS, slot_unit, slot_start)


def _tree(receivers, light, origin=(0.0, 0.0, 0.0)):
    """The light's faces and their trees over ``receivers``; ``origin``: where the faces' coordinates
    start (the light's position, here free: a test may move it to put vertices on a near plane)."""
    frames, ortho = _faces(light)
    assert np.all(np.isin(frames, (-1.0, 0.0, 1.0))), "the tests' ties need axis-aligned frames"
    origin = np.asarray(origin, np.float64)
    tree, forest = _build_forest(receivers, frames, ortho, origin, AfsmConfig(leaf_size=8), 1, "cpu", {})
    return frames, ortho, origin, tree, forest


def _both(scene, frames, ortho, origin, tree, forest):
    """Each path's status, box and edges (where bounded, as bits), unit counts and kept units, and
    the scalar path's near flags (the vector path reports only their count, asserted equal here)."""
    vec, n_near, walk, unit_of = cs._setup_casters(scene, frames, ortho, origin, tree, forest, "cpu", 1)
    table = scene.device_casters("cpu")
    shape = (len(frames), table.count)
    n = shape[0] * shape[1]
    ref = {"status": wp.zeros(shape, dtype=wp.int32), "edges": wp.zeros((*shape, 4), dtype=wp.vec4),
           "box": wp.zeros(shape, dtype=wp.vec4), "near": wp.zeros(table.count, dtype=wp.int32),
           "count": wp.zeros(n, dtype=wp.int32), "slot_unit": wp.zeros(cs.SLOTS * n, dtype=wp.int32),
           "slot_start": wp.zeros(cs.SLOTS * n, dtype=wp.int32)}
    wp.launch(_scalar_setup_kernel, dim=table.count,
              inputs=[table.verts, table.normals, wp.array(frames, dtype=wp.mat33d), wp.vec3d(*origin), int(ortho),
                      cs.NEAR_REL * scene.scale, 2.0 * cs.NEAR_REL * scene.scale, scene.scale if ortho else 1.0,
                      wp.array(forest["face_root"], dtype=wp.int32), tree.rect, unit_of, tree.child],
              outputs=[ref["status"], ref["edges"], ref["box"], ref["near"], ref["count"], ref["slot_unit"],
                       ref["slot_start"], walk["kids_rect"]])
    near = np.zeros(table.count, np.int32)  # _setup_casters reports the near count only: recount by status
    out = []
    for st, edges, box, cnt, su, ss, nr in (
            (vec.status, vec.edges, vec.box, walk["count"], walk["slot_unit"], walk["slot_start"], None),
            (ref["status"], ref["edges"], ref["box"], ref["count"], ref["slot_unit"], ref["slot_start"], ref["near"])):
        st = st.numpy().copy()
        cnt = cnt.numpy().copy()
        kept = np.minimum(cnt, cs.SLOTS)[:, None] > np.arange(cs.SLOTS)[None]
        b = st == cs._BOUNDED
        out.append({"status": st, "box": box.numpy()[b].view(np.uint32).copy(),
                    "edges": edges.numpy()[b].view(np.uint32).copy(), "count": cnt,
                    "slot_unit": np.where(kept, su.numpy().reshape(-1, cs.SLOTS), -1),
                    "slot_start": np.where(kept, ss.numpy().reshape(-1, cs.SLOTS), -1)})
        if nr is not None:
            near = nr.numpy()
    assert n_near == int(near.sum())  # the near-light casters the vector path hands to the scalar one
    return out[0], out[1], near


def _assert_equal(got, want):
    for key in want:
        assert np.array_equal(got[key], want[key]), (
            f"{key}: the vector set-up differs from the scalar one at {np.count_nonzero(got[key] != want[key])} entries")


def _soup(tris):
    tris = np.asarray(tris, np.float32).reshape(-1, 3, 3)
    assert len(tris) % LANES != 0  # a scalar tail
    return ws.Scene.from_arrays(tris.reshape(-1, 3), np.arange(3 * len(tris), dtype=np.int32).reshape(-1, 3))


def test_vector_setup_equals_the_scalar_one_for_a_point_light(rng):
    """Every cube face: random casters of every size around the light, casters across the near plane
    (left to the scalar code), near the light, wholly behind it, slivers, repeated vertices (a
    zero-length edge), zero normals, and vertices exactly on a face's near plane. A tie there only
    decides which path projects the caster (a ``>`` for the ``>=`` makes it look clipped and sends
    it to the scalar code, with the same bits; a caster wholly on the plane inside the face is
    near the light), so no mutant of that test can be caught by its output."""
    rec = rng.normal(size=(3000, 3))
    rec *= rng.uniform(0.5, 2.0, (len(rec), 1)) / np.linalg.norm(rec, axis=1, keepdims=True)
    light = ws.PointLight(position=(0.0, 0.0, 0.0))
    n = 1500
    centre = rng.normal(size=(n, 1, 3)) * rng.choice([0.3, 1.0, 3.0], (n, 1, 1))
    tris = centre + rng.normal(size=(n, 3, 3)) * rng.choice([1e-3, 0.05, 0.5], (n, 1, 1))
    k = np.arange(n)
    tris[k % 9 == 1, 1] = tris[k % 9 == 1, 0]  # a repeated vertex
    tris[k % 9 == 2, 2] = 0.5 * (tris[k % 9 == 2, 0] + tris[k % 9 == 2, 1])  # (nearly) collinear: slivers
    tris[k % 9 == 3] = tris[k % 9 == 3, :1]  # all three the same: a zero normal
    tris[k % 9 == 4] *= 1e-4  # at the light: near
    on = np.flatnonzero(k % 9 == 5)  # face 0 (depth axis +z): one or two vertices at world z = 0, ...
    tris[on, :, 2] = np.abs(tris[on, :, 2]) + 0.3  # ... the others in front
    tris[on, 0, 2] = 0.0
    tris[on[::2], 1, 2] = 0.0
    tris = tris.astype(np.float32)
    scene = _soup(tris)
    # the faces start at z = -z_near: a vertex at z = 0 lies exactly on face 0's near plane
    frames, ortho, origin, tree, forest = _tree(rec.astype(np.float32), light, (0.0, 0.0, -cs.NEAR_REL * scene.scale))
    assert np.float64(0.0) - origin[2] == cs.NEAR_REL * scene.scale
    got, want, near = _both(scene, frames, ortho, origin, tree, forest)
    _assert_equal(got, want)
    st = want["status"]
    assert np.count_nonzero(st == cs._BOUNDED) > n // 2 and np.count_nonzero(near) > n // 20
    assert np.count_nonzero(st == cs._UNBOUNDED) > 0
    assert np.count_nonzero(want["count"] > cs.SLOTS) > 0  # walked again by the binning


def test_vector_setup_keeps_a_box_that_touches_the_root_rectangle(rng):
    """Casters whose grown box ends exactly on the root rectangle's upper x or y edge (``>=`` in
    the overlap test: kept) and one float32 step beyond it (skipped), in a perspective face at
    depth 1 (the projection is then exact). Their coordinates stay within the rectangle's reach, so
    the outside-the-pyramid test (whose margin grows with that reach) lets them through to the
    overlap test."""
    n = 4000
    face = np.stack([rng.uniform(-0.6, 0.2, n), rng.uniform(-0.6, 0.2, n), np.ones(n)], 1) * rng.uniform(1.0, 1.5, (n, 1))
    light = ws.PointLight(position=(0.0, 0.0, 0.0))
    f = 0  # depth axis +z
    frames, ortho, origin, tree, forest = _tree((face @ _faces(light)[0][f]).astype(np.float32), light)
    assert forest["face_root"][f] >= 0 and np.count_nonzero(forest["face_root"] >= 0) == 1
    m, r = frames[f], tree.rect.numpy()[forest["face_root"][f]]
    anchor = np.float32(-0.55)
    grow = 1e-05 * (1.0 + abs(np.float64(anchor)))  # the caster's largest coordinate is the anchor's
    assert grow <= 1e-05 * (1.0 + np.abs(r).max())
    tris, tied = [], []
    for side in (1, 3):
        edge = r[side]
        for beyond in (False, True):
            t = np.float32(np.float64(edge) + grow)
            for _ in range(64):  # the float32 whose grown lower bound rounds onto the edge
                g = np.float32(np.float64(t) - grow)
                if g == edge:
                    break
                t = np.nextafter(t, np.float32(np.inf if g < edge else -np.inf))
            assert np.float32(np.float64(t) - grow) == edge
            if beyond:
                t = np.nextafter(t, np.float32(np.inf))
            mid = np.float32(0.5 * (r[2] + r[3]) if side == 1 else 0.5 * (r[0] + r[1]))
            pts = [(t, mid), (t + np.float32(0.2), mid - np.float32(0.1)), (t + np.float32(0.2), anchor)]
            if side == 3:
                pts = [(y, x) for x, y in pts]
            tris.append([m.T @ np.array([x, y, 1.0]) for x, y in pts])  # face -> world, exact (axis-aligned)
            tied.append(not beyond)
    tris += [tris[0]] * (LANES + 1)  # a full block and a scalar tail
    scene = _soup(tris)
    got, want, _ = _both(scene, frames, ortho, origin, tree, forest)
    _assert_equal(got, want)
    st = want["status"][f, :4]
    assert list(st == cs._BOUNDED) == tied, st


def test_kids_overlap_equals_two_overlap_tests(rng):
    """A node's two children tested against a box from one record (``caster_simd.kids_overlap`` on
    ``casters.kids_rect_kernel``'s records) gives the two scalar ``_overlaps`` tests' answers, on
    random boxes and on ties: a box whose edge is exactly a child's opposite edge (they touch: the
    closed test says overlap), or one float32 step beyond it."""
    rec = rng.normal(size=(3000, 3))
    rec *= rng.uniform(0.5, 2.0, (len(rec), 1)) / np.linalg.norm(rec, axis=1, keepdims=True)
    light = ws.PointLight(position=(0.0, 0.0, 0.0))
    frames, ortho, origin, tree, forest = _tree(rec.astype(np.float32), light)
    scene = _soup(rng.normal(size=(9, 3, 3)))
    _, _, walk, _ = cs._setup_casters(scene, frames, ortho, origin, tree, forest, "cpu", 1)
    child, rect = tree.child.numpy(), tree.rect.numpy()
    inner = np.flatnonzero(child[:, 0] >= 0)
    trials = 20000
    node = rng.choice(inner, trials).astype(np.int32)
    r = rect[child[node, rng.integers(0, 2, trials)]]  # one child's rectangle, for ties
    lo = rng.uniform(-1.2, 1.0, (trials, 2)).astype(np.float32)
    size = (rng.uniform(0, 0.4, (trials, 2)) * (rng.random((trials, 1)) < 0.9)).astype(np.float32)
    boxes = np.stack([lo[:, 0], lo[:, 0] + size[:, 0], lo[:, 1], lo[:, 1] + size[:, 1]], 1)
    side = rng.integers(0, 4, trials)
    tie = np.arange(trials) % 3 == 0
    step = np.arange(trials) % 6 == 3  # one float32 step beyond the tie
    for s, (mine, theirs) in enumerate(((0, 1), (1, 0), (2, 3), (3, 2))):
        t = tie & (side == s)
        v = r[t, theirs]
        v = np.where(step[t], np.nextafter(v, np.float32(np.inf if s in (0, 2) else -np.inf)), v)
        boxes[t, mine] = v
        other = 1 - mine % 2 + 2 * (mine // 2)  # keep the box non-empty: move its other edge along
        boxes[t, other] = np.maximum(boxes[t, other], v) if mine in (0, 2) else np.minimum(boxes[t, other], v)
        across = slice(2, 4) if s < 2 else slice(0, 2)  # across the touching edges: within the child
        boxes[t, across] = r[t, across]
    got = wp.zeros(trials, dtype=wp.int32)
    want = wp.zeros(trials, dtype=wp.int32)
    wp.launch(_kids_overlap_kernel, dim=trials, inputs=[wp.array(node), wp.array(boxes, dtype=wp.vec4), tree.child,
                                                          tree.rect, walk["kids_rect"]], outputs=[got, want])
    got, want = got.numpy(), want.numpy()
    assert np.array_equal(got, want), f"{np.count_nonzero(got != want)} of {trials} differ"
    assert all(np.count_nonzero(want == m) > trials // 100 for m in range(4)), np.bincount(want)
    touching = tie & ~step
    assert np.count_nonzero(want[touching] != 0) > np.count_nonzero(touching) // 2


def test_every_start_node_overlaps_its_casters_box(rng):
    """The rasterizer does not test a start node's rectangle against the caster's box
    (``raster._classify``): the binning hands a bounded caster only units whose rectangle its box
    overlaps, and ``_start_node`` descends only into children that overlap it. Checked for every
    pair of a scene of casters of every size, with the same scalar overlap test."""
    rec = rng.normal(size=(4000, 3))
    rec *= rng.uniform(0.5, 2.0, (len(rec), 1)) / np.linalg.norm(rec, axis=1, keepdims=True)
    light = ws.PointLight(position=(0.0, 0.0, 0.0))
    n = 1201
    centre = rng.normal(size=(n, 1, 3)) * rng.choice([0.5, 1.0, 3.0], (n, 1, 1))
    scene = _soup(centre + rng.normal(size=(n, 3, 3)) * rng.choice([1e-3, 0.05, 0.5], (n, 1, 1)))
    frames, ortho, origin, tree, forest = _tree(rec.astype(np.float32), light)
    casters, _, walk, unit_of = cs._setup_casters(scene, frames, ortho, origin, tree, forest, "cpu", 1)
    units = forest["units"]
    unit_start, unit_casters, start_node, pairs = cs._bin_casters(casters, tree, units, forest["face_root"], walk,
                                                                  unit_of, "cpu", 1)
    face = np.repeat(units[:, 1], np.diff(unit_start.numpy()))
    c, start = unit_casters.numpy()[:pairs], start_node.numpy()[:pairs]
    bounded = casters.status.numpy()[face, c] == cs._BOUNDED
    r, b = tree.rect.numpy()[start[bounded]], casters.box.numpy()[face[bounded], c[bounded]]
    overlap = (r[:, 1] >= b[:, 0]) & (b[:, 1] >= r[:, 0]) & (r[:, 3] >= b[:, 2]) & (b[:, 3] >= r[:, 2])
    assert np.count_nonzero(bounded) > pairs // 2 and np.all(overlap), np.count_nonzero(~overlap)
    assert np.count_nonzero(unit_of.numpy()[start] < 0) > pairs // 50  # some start below their unit's root
