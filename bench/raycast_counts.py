"""Per-ray work of raycast's BVH walk on the bench rows, as JSON lines: where a shadow ray's time goes.

For every ray of a row (receiver to light sample, as ``bench/raycast.py`` builds them), one BVH walk
from the root (no candidate lists, no occluder cache) counts the nodes visited, the entries whose
slab test passed, the leaves entered, the primitive boxes tested and passed, and the predicate
calls; means are reported over blocked and over lit rays apart. The walk is a copy of
``bvh.make_any_hit`` with counters added, so it visits exactly what raycast's walk visits; its
blocked/lit answer is checked against raycast's bits.

Run:  python bench/raycast_counts.py [--rows soup blobs city-vertices --out bench/out/raycast_counts.jsonl]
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


if __name__ == "__main__":
    sys.exit(main())
