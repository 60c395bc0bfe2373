"""Per-ray work of raycast's BVH walk on the bench rows, as JSON lines: where a shadow ray's time goes.

For every ray of a row (receiver to light sample, as ``bench/raycast.py`` builds them), one BVH walk
from the root (no candidate lists, no occluder cache) counts the nodes visited, the entries whose
slab test passed, the leaves entered, the primitive boxes tested and passed, and the predicate
calls; means are reported over blocked and over lit rays apart. The walk is a copy of
``bvh.make_any_hit`` with counters added, so it visits exactly what raycast's walk visits; its
blocked/lit answer is checked against raycast's bits.

With ``--packets``, the hard rows' groups of ``raycast.HARD_GROUP`` receivers also walk as raycast's
packets do when lists are off (``bvh.make_packet_any_hit``, after the zero-budget gather that finds
groups meeting no caster), in three receiver orders: as given, 3D Morton (``bvh.morton_order``) and
by direction from the light (an octahedral map of the direction, 2D Morton, then distance). Per ray:
packet node visits (one per node a packet loads), ray-node tests (rays active at a visit), leaves,
primitive-box calls (one per primitive a packet tests) and their 8-ray vector groups, ray-primitive
tests and predicate calls. The order changes only the per-packet figures: every ray tests what its
own walk would. Measured on the city's vertices (hard; 7.25 ray-node tests, 4.5 ray-primitive tests
and 2.72 predicate calls a ray in every order): the light-direction order cut packet node visits
0.76 -> 0.65 and box calls 2.08 -> 1.66 a ray against the given (mesh) order, Morton 0.88 and 2.39;
but raycast's call in that order moved 1.01x (in-process A/B, 15 repeats): not kept. On the soup
Morton is the best of the three (0.92 and 1.51, given 1.38 and 2.75).

Run:  python bench/raycast_counts.py [--rows soup blobs city-vertices --packets --out bench/out/raycast_counts.jsonl]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
os.environ.setdefault("WARP_CACHE_PATH", str(ROOT / ".warp_cache"))

import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

wp.config.log_level = wp.LOG_ERROR
wp.config.quiet = True

from warpshadow import bvh  # noqa: E402
from warpshadow.geom import seg_tri_blocked_dir, seg_tri_blocked_point  # noqa: E402
from warpshadow import raycast as rc  # noqa: E402
from warpshadow.raycast import _Casters, raycast  # noqa: E402

import raycast as bench_raycast  # noqa: E402
from common import provenance  # noqa: E402

NCOUNT = 6  # nodes, entries passed, leaves, prim boxes tested, prim boxes passed, predicate calls
Counts = wp.types.vector(length=NCOUNT, dtype=wp.int32)


@wp.kernel(enable_backward=False)
def count_walk_kernel(nodes: bvh.BvhNodes, verts: wp.array[wp.vec3], origins: wp.array[wp.vec3],
                      ends: wp.array[wp.vec3], directional: int, counts: wp.array[Counts], hit: wp.array[wp.int32]):
    i = wp.tid()
    p = origins[i]
    s = ends[i]
    d = s - p
    max_t = float(1.0)
    if directional != 0:
        d = s
        max_t = 1.0e30
    inv = bvh.inverse_direction(d)
    w = wp.static(bvh.WIDTH)
    nx = wp.where(inv[0] >= 0.0, 0, 3 * w)
    ny = wp.where(inv[1] >= 0.0, w, 4 * w)
    nz = wp.where(inv[2] >= 0.0, 2 * w, 5 * w)
    fx = 3 * w - nx
    fy = 5 * w - ny
    fz = 7 * w - nz
    c = Counts()
    stack = bvh._Stack()
    stack[0] = 0
    top = int(1)
    found = int(0)
    while top > 0 and found == 0:
        top -= 1
        node = stack[top]
        c[0] += 1
        b = nodes.box[node]
        refs = nodes.ref[node]
        for k in range(wp.static(bvh.WIDTH)):
            if found != 0:
                continue
            t_in = wp.max(wp.max((b[nx + k] - p[0]) * inv[0], (b[ny + k] - p[1]) * inv[1]),
                          wp.max((b[nz + k] - p[2]) * inv[2], 0.0))
            t_out = wp.min(wp.min((b[fx + k] - p[0]) * inv[0], (b[fy + k] - p[1]) * inv[1]),
                           wp.min((b[fz + k] - p[2]) * inv[2], max_t))
            if t_in > t_out:
                continue
            c[1] += 1
            r = refs[k]
            if r >= 0:
                stack[top] = r
                top += 1
                continue
            c[2] += 1
            span = bvh.leaf_range(r)
            for q in range(span[0], span[1]):
                if found != 0:
                    continue
                c[3] += 1
                pb = nodes.pbox[q]
                if bvh.slab_enter(wp.vec3(pb[0], pb[1], pb[2]), wp.vec3(pb[3], pb[4], pb[5]), p, inv, max_t) < 0.0:
                    continue
                c[4] += 1
                c[5] += 1
                blocked = bool(False)
                if directional != 0:
                    blocked = seg_tri_blocked_dir(p, s, verts[3 * q], verts[3 * q + 1], verts[3 * q + 2])
                else:
                    blocked = seg_tri_blocked_point(p, s, verts[3 * q], verts[3 * q + 1], verts[3 * q + 2])
                if blocked:
                    found = 1
    counts[i] = c
    hit[i] = found


NAMES = ("nodes", "entries passed", "leaves", "prim boxes", "prim boxes passed", "predicate calls")


PNAMES = ("empty groups", "packet node visits", "ray-node tests", "leaves", "prim box calls", "prim 8-ray groups",
          "ray-prim tests", "predicate calls")
PacketCounts = wp.types.vector(length=len(PNAMES), dtype=wp.int32)


@wp.func
def _blocks_point(p: wp.vec3, s: wp.vec3, c: int, verts: wp.array[wp.vec3]) -> bool:
    return seg_tri_blocked_point(p, s, verts[3 * c], verts[3 * c + 1], verts[3 * c + 2])


@wp.kernel(enable_backward=False)
def count_packet_kernel(nodes: bvh.BvhNodes, verts: wp.array[wp.vec3], receivers: wp.array[wp.vec3], s: wp.vec3,
                        light: rc.AreaLightBounds, poly: wp.array[wp.vec3], rays: wp.array[wp.float32],
                        counts: wp.array[PacketCounts], hit: wp.array[wp.int32]):
    g = wp.tid()
    first = g * rc.HARD_GROUP
    last = wp.min(first + rc.HARD_GROUP, receivers.shape[0])
    c = PacketCounts()
    lo = receivers[first]
    hi = lo
    for i in range(first + 1, last):
        lo = wp.min(lo, receivers[i])
        hi = wp.max(hi, receivers[i])
    cand = rc._gather(nodes, lo, hi, light.lower - lo, light.upper - hi, rc.HARD_SLABS, 0, lo, verts, light, poly)
    if cand[rc.MAX_CANDIDATES] == 0:  # the group meets no caster
        c[0] = 1
        counts[g] = c
        return
    base = g * bvh.RAY_BLOCK
    for i in range(first, last):
        bvh.put_ray(rays, base, i - first, receivers[i], bvh.inverse_direction(s - receivers[i]))
    done = wp.uint32(0)
    sn = bvh._Stack()
    sm = bvh._MaskStack()
    sn[0] = 0
    sm[0] = ~wp.uint32(0) >> wp.uint32(32 - (last - first))
    top = int(1)
    while top > 0:  # bvh.make_packet_any_hit's walk, counted
        top -= 1
        node = sn[top]
        m = sm[top] & ~done
        if m == wp.uint32(0):
            continue
        c[1] += 1
        c[2] += bvh.bit_count(m)
        child = bvh._packet_entries(nodes.box, node, rays, base, m, 1.0)
        refs = nodes.ref[node]
        for k in range(wp.static(bvh.WIDTH)):
            cm = child[k]
            if cm == wp.uint32(0):
                continue
            r = refs[k]
            if r >= 0:
                sn[top] = r
                sm[top] = cm
                top += 1
                continue
            c[3] += 1
            span = bvh.leaf_range(r)
            for q in range(span[0], span[1]):
                left = cm & ~done
                if left == wp.uint32(0):
                    break
                c[4] += 1
                for h in range(wp.static(bvh.PACKET // 8)):
                    if (left >> wp.uint32(8 * h)) & wp.uint32(255) != wp.uint32(0):
                        c[5] += 1
                c[6] += bvh.bit_count(left)
                left = bvh._packet_prims(nodes.pbox, q, rays, base, left, 1.0)
                while left != wp.uint32(0):
                    j = bvh.lowest_bit(left)
                    left = left & (left - wp.uint32(1))
                    c[7] += 1
                    p = wp.vec3(rays[base + j], rays[base + bvh.PACKET + j], rays[base + 2 * bvh.PACKET + j])
                    if _blocks_point(p, s, q, verts):
                        done = done | (wp.uint32(1) << wp.uint32(j))
    counts[g] = c
    for i in range(first, last):
        hit[i] = wp.int32((done >> wp.uint32(i - first)) & wp.uint32(1))


def light_order(points, light_pos):
    """Receivers by their direction from a point light (octahedral map, 2D Morton), then distance."""
    d = np.asarray(points, np.float64) - np.asarray(light_pos, np.float64)
    r = np.linalg.norm(d, axis=1)
    o = d / np.maximum(np.abs(d).sum(axis=1, keepdims=True), 1e-300)
    u, v = o[:, 0].copy(), o[:, 1].copy()
    back = o[:, 2] < 0  # the lower half folded over the diagonals
    u[back] = (1 - np.abs(o[back, 1])) * np.sign(o[back, 0])
    v[back] = (1 - np.abs(o[back, 0])) * np.sign(o[back, 1])
    q = np.clip(((np.stack([u, v], 1) + 1) * 0.5 * 2097151).astype(np.uint64), 0, 2097151)
    code = _spread_np(q[:, 0]) | (_spread_np(q[:, 1]) << np.uint64(1))
    return np.lexsort((r, code))


def _spread_np(v):
    v = v & np.uint64(0x1FFFFF)
    for shift, mask in ((32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F),
                        (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249)):
        v = (v | (v << np.uint64(shift))) & np.uint64(mask)
    return v


def count_packets(row, mode, scene, rec, light, m):
    """Per-ray packet counts of a hard row to a point light in three receiver orders (None otherwise)."""
    pts, directional, soft = rc._light_samples(light, m, 0)
    if soft or directional or scene.opacity is not None:
        return None
    geo = _Casters(scene, "cpu", with_bvh=True)
    bounds, poly = rc._light_bounds(light, pts, scene.scale, "cpu")
    ref = raycast(scene, rec, light, threads=1).blocked().reshape(-1)
    out = {"row": row, "mode": mode, "rays": len(rec), "packets": {}}
    for name, order in (("given", np.arange(len(rec))), ("morton", bvh.morton_order(rec.positions)),
                        ("light", light_order(rec.positions, pts[0]))):
        pos = rec.positions[order]
        groups = -(-len(pos) // rc.HARD_GROUP)
        counts = wp.zeros(groups, dtype=PacketCounts)
        hit = wp.zeros(len(pos), dtype=wp.int32)
        wp.launch(count_packet_kernel, dim=groups, inputs=[geo.bvh.nodes, geo.verts, wp.array(pos, dtype=wp.vec3),
                  wp.vec3(*pts[0]), bounds, poly, wp.zeros(groups * bvh.RAY_BLOCK, dtype=wp.float32)],
                  outputs=[counts, hit])
        c = counts.numpy().sum(axis=0).astype(np.float64)
        out["packets"][name] = {"agrees with raycast": bool(np.array_equal(hit.numpy() != 0, ref[order])),
                                **{k: float(c[i] / (groups if i == 0 else len(pos))) for i, k in enumerate(PNAMES)}}
    return out


def count_row(row, mode, scene, rec, light, m):
    geo = _Casters(scene, "cpu", with_bvh=True)
    s = light.samples(m) if light.is_area else light.hard_sample()
    directional = int(s[0, 3] == 0.0)
    origins = np.repeat(rec.positions, len(s), axis=0).astype(np.float32)
    ends = np.tile(s[:, :3], (len(rec), 1)).astype(np.float32)
    counts = wp.zeros(len(origins), dtype=Counts)
    hit = wp.zeros(len(origins), dtype=wp.int32)
    wp.launch(count_walk_kernel, dim=len(origins), inputs=[geo.bvh.nodes, geo.verts, wp.array(origins, dtype=wp.vec3),
              wp.array(ends, dtype=wp.vec3), directional], outputs=[counts, hit])
    c, h = counts.numpy().astype(np.float64), hit.numpy() != 0
    ref = raycast(scene, rec, light, samples=m, threads=1).blocked().reshape(-1)
    out = {"row": row, "mode": mode, "rays": len(origins), "triangles": scene.num_triangles,
           "bvh nodes": geo.bvh.num_nodes, "bvh depth": geo.bvh.depth, "blocked fraction": float(h.mean()),
           "agrees with raycast": bool(np.array_equal(h, ref))}
    for part, sel in (("blocked", h), ("lit", ~h)):
        if sel.any():
            out[part] = {name: float(c[sel, k].mean()) for k, name in enumerate(NAMES)}
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", nargs="*", default=list(bench_raycast.ROWS), choices=bench_raycast.ROWS)
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--height", type=int, default=384)
    parser.add_argument("--packets", action="store_true", help="hard rows: packet counts in three receiver orders")
    parser.add_argument("--out", default=str(ROOT / "bench" / "out" / "raycast_counts.jsonl"))
    args = parser.parse_args(argv)
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    common = provenance("raycast_counts", 1)
    with out.open("a") as f:
        for name in args.rows:
            for case in bench_raycast.cases(name, args):
                r = count_row(*case)
                f.write(json.dumps({**common, **r}) + "\n")
                print(json.dumps(r))
                p = count_packets(*case) if args.packets else None
                if p is not None:
                    f.write(json.dumps({**common, **p}) + "\n")
                    print(json.dumps(p))


if __name__ == "__main__":
    sys.exit(main())
