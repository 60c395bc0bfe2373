"""Shadow-ray throughput of warpshadow's ``raycast`` against Embree (embreex) and ``wp.Mesh``, as JSON lines.

Rows (``--rows``, default all):

- ``cornell``, ``tree``, ``city``: the stage's camera pixels as receivers (``--width`` x ``--height``),
  hard (the point light, or the area light's centre) and soft (``SOFT_SAMPLES`` samples of the area
  light, or of a disk at the point light).
- ``soup``: 20k small random triangles crowding the rays from a 256 x 256 ground grid to a point light.
- ``blobs``: 25.6k triangles of 80 small closed icospheres over a 128 x 128 ground grid, a disk light,
  ``SOFT_SAMPLES`` samples.
- ``city-vertices``: every vertex of ``city.usda`` as a receiver (incoherent, in mesh order), hard and soft.

Engines on the same rays (receiver to light sample): ``warpshadow`` (``raycast``: our BVH, candidate
lists, the shared predicate), ``wp.Mesh`` (Warp's ``mesh_query_ray_anyhit``, built-in BVH and
triangle test) and ``embree`` (``rtcOccluded`` through embreex, whose ``run`` takes one thread; two
threads split the rays over a thread pool). Each runs ``--repeats`` times after a warm-up (compile,
structures built once and cached by the scene) and the medians of wall and CPU time are reported
(on a shared machine a one-thread run's CPU time is the steadier figure); ``build_s`` is the
structure's build time apart, and ``cold_cpu_s`` the CPU time of a fresh scene's first call (the
build included; for Embree the scene made and the rays traced once, its BVH built on that trace),
the median of ``--cold-repeats`` such calls. Agreement: the fraction of rays decided the same as ``warpshadow``
(the other engines have their own triangle tests, so a few grazing rays may differ).

Run:  python bench/raycast.py [--rows soup blobs tree --threads 1 --repeats 5 --out bench/out/raycast.jsonl]
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
os.environ.setdefault("WARP_CACHE_PATH", str(ROOT / ".warp_cache"))

import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

wp.config.log_level = wp.LOG_ERROR
wp.config.quiet = True

import warpshadow as ws  # noqa: E402
from warpshadow import parallel  # noqa: E402
from warpshadow.raycast import raycast  # noqa: E402

import crowded  # noqa: E402
from common import embree_available, embree_tracer, emitter, provenance  # noqa: E402

SOFT_SAMPLES = 64
ROWS = ("cornell", "tree", "city", "soup", "blobs", "city-vertices")


@wp.kernel(enable_backward=False)
def mesh_anyhit_kernel(base: int, mesh: wp.uint64, origins: wp.array[wp.vec3], dirs: wp.array[wp.vec3],
                       tfar: wp.array[wp.float32], hit: wp.array[wp.int32]):
    i = base + wp.tid()
    d = dirs[i]
    length = wp.length(d)
    if length > 0.0 and wp.mesh_query_ray_anyhit(mesh, origins[i], d / length, tfar[i] * length):
        hit[i] = 1


def mesh_tracer(scene, origins, dirs, tfar, threads):
    """``wp.Mesh`` any-hit on the same rays (its BVH built on the main thread, its own triangle test)."""
    tris = scene.indices[scene.caster_ids()]
    mesh = wp.Mesh(points=wp.array(scene.points, dtype=wp.vec3), indices=wp.array(tris.reshape(-1), dtype=wp.int32))
    o, d = wp.array(origins, dtype=wp.vec3), wp.array(dirs, dtype=wp.vec3)
    tf = wp.array(np.minimum(tfar, 1e30), dtype=wp.float32)
    wp.load_module(mesh_anyhit_kernel.module, device="cpu")

    def trace():
        hit = wp.zeros(len(origins), dtype=wp.int32)
        parallel.launch_chunked(mesh_anyhit_kernel, len(origins), inputs=[mesh.id, o, d, tf], outputs=[hit],
                                threads=threads, min_chunk=4096)
        return hit.numpy() != 0

    return trace


def _stage_lights(scene):
    area = [lt for lt in scene.lights.values() if lt.is_area]
    point = [lt for lt in scene.lights.values() if isinstance(lt, ws.PointLight)]
    if area:
        soft = area[0]
        hard = point[0] if point else ws.PointLight(position=soft.center)
    else:
        hard = point[0]
        soft = ws.DiskLight(center=hard.position, normal=(0, -1, 0), radius=0.02 * scene.scale)
    return hard, soft


def cases(name, args):
    """[(row, mode, scene, receivers, light, samples)]"""
    if name == "soup":
        scene, rec, light = crowded.soup()
        return [("soup", "hard", scene, rec, light, 1)]
    if name == "blobs":
        scene, rec, light = crowded.blobs()
        return [("blobs", "soft", scene, rec, light, SOFT_SAMPLES)]
    stage = "city" if name == "city-vertices" else name
    scene = ws.load_usd(ROOT / "usd_scenes" / f"{stage}.usda")
    hard, soft = _stage_lights(scene)
    if name == "city-vertices":
        rec = ws.receivers_from_vertices(scene)
    else:
        rec = ws.receivers_from_camera(scene, next(iter(scene.cameras.values())), args.width, args.height)
    return [(name, "hard", scene, rec, hard, 1), (name, "soft", scene, rec, soft, SOFT_SAMPLES)]


def _rays(rec, light, samples):
    s = light.samples(samples) if light.is_area else light.hard_sample()
    origins = np.repeat(rec.positions, len(s), axis=0).astype(np.float32)
    if s[0, 3] == 0.0:  # towards a light at infinity
        dirs = np.tile(s[:, :3], (len(rec), 1)).astype(np.float32)
        return origins, dirs, np.full(len(origins), np.inf, np.float32)
    dirs = (np.tile(s[:, :3], (len(rec), 1)) - origins).astype(np.float32)
    return origins, dirs, np.ones(len(origins), np.float32)


def bench_case(row, mode, scene, rec, light, m, args, emit):
    origins, dirs, tfar = _rays(rec, light, m)
    rays = len(origins)
    base = {"row": row, "mode": mode, "rays": rays, "receivers": len(rec), "samples": m,
            "triangles": scene.num_triangles, "light": type(light).__name__}
    raycast(scene, rec, light, samples=m, threads=1)  # compiled (and the receivers' arrays touched)
    for threads in args.threads:
        # cold: a fresh scene's first call, BVH build included (CPU time of this process, median)
        colds = []
        for _ in range(args.cold_repeats):
            scene._device_cache.clear()
            c0 = time.process_time()
            first = raycast(scene, rec, light, samples=m, threads=threads)
            colds.append(time.process_time() - c0)
        cold = float(np.median(colds))
        build = first.timings["build"]
        ref = first.blocked().reshape(-1)
        sec, cpu, res = median_times(lambda t=threads: raycast(scene, rec, light, samples=m, threads=t), args.repeats)
        emit({**base, "engine": "warpshadow", "threads": threads, "seconds": sec, "cpu_seconds": cpu, "build_s": build,
              "cold_cpu_s": cold, "mrays_per_s": rays / sec / 1e6, "counters": res.counters})
        engines = [("wp.Mesh", mesh_tracer)] + ([("embree", embree_tracer)] if args.embree else [])
        for engine, make in engines:
            # cold: the structure made and the rays traced once (Embree builds its BVH on the first trace)
            colds = []
            for _ in range(args.cold_repeats):
                tb, c0 = time.perf_counter(), time.process_time()
                trace = make(scene, origins, dirs, tfar, threads)
                build_s = time.perf_counter() - tb
                trace()
                colds.append(time.process_time() - c0)
            cold = float(np.median(colds))
            sec, cpu, hit = median_times(trace, args.repeats)
            hit = np.asarray(hit)
            blocked = hit if hit.dtype == bool else hit != -1
            emit({**base, "engine": engine, "threads": threads, "seconds": sec, "cpu_seconds": cpu, "build_s": build_s,
                  "cold_cpu_s": cold, "mrays_per_s": rays / sec / 1e6, "agreement": float(np.mean(blocked == ref))})


def median_times(fn, repeats):
    """Median wall and CPU seconds (this process, all threads) of ``repeats`` calls after a warm-up,
    and the last result. On a shared machine a one-thread run's CPU time is the steadier figure."""
    fn()
    wall, cpu, out = [], [], None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall)), float(np.median(cpu)), out


def _summary(rows, key):
    lines = [f"{'row':14s} {'mode':4s} {'thr':>3s} {'rays':>9s} {'warpshadow':>11s} {'wp.Mesh':>9s} {'embree':>9s}"
             f" {'ws/embree':>9s} {'ws/wp.Mesh':>10s}"]
    cells = {}
    for r in rows:
        cells.setdefault((r["row"], r["mode"], r["threads"], r["rays"]), {})[r["engine"]] = r[key]
    for (row, mode, thr, rays), c in cells.items():
        ws_s, mesh_s, emb_s = c.get("warpshadow"), c.get("wp.Mesh"), c.get("embree")
        fmt = lambda v: f"{v * 1e3:7.1f}ms" if v else f"{'-':>9s}"  # noqa: E731
        ratio = lambda v: v / ws_s if v else float("nan")  # noqa: E731
        lines.append(f"{row:14s} {mode:4s} {thr:3d} {rays:9d} {fmt(ws_s):>11s} {fmt(mesh_s)} {fmt(emb_s)}"
                     f" {ratio(emb_s):9.2f}x {ratio(mesh_s):9.2f}x")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--height", type=int, default=384)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, nargs="*", default=[1])
    parser.add_argument("--cold-repeats", type=int, default=3, help="fresh-scene first calls timed (median)")
    parser.add_argument("--rows", "--scenes", nargs="*", default=list(ROWS), choices=ROWS)
    parser.add_argument("--no-embree", dest="embree", action="store_false")
    parser.add_argument("--out", default=str(ROOT / "bench" / "out" / "raycast.jsonl"))
    args = parser.parse_args(argv)
    args.embree = args.embree and embree_available()
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    common = {**provenance("raycast", args.repeats), "width": args.width, "height": args.height}
    rows = []
    with out.open("a") as f:
        emit = emitter(f, common, rows, lambda r: (
            f"{r['row']:14s} {r['mode']:4s} {r['engine']:10s} {r['threads']} thr {r['mrays_per_s']:7.2f} Mrays/s "
            f"({r['rays']} rays, {r['seconds'] * 1e3:.1f} ms, build {r['build_s'] * 1e3:.1f} ms)"
            + (f" agreement {r['agreement']:.5f}" if "agreement" in r else "")))
        for name in args.rows:
            for case in cases(name, args):
                bench_case(*case, args, emit)
    print()
    print("ratios are time of the other engine / time of warpshadow (> 1: warpshadow faster)")
    print("wall seconds:")
    print(_summary(rows, "seconds"))
    print("CPU seconds (with one thread the steadier figure on a shared machine):")
    print(_summary(rows, "cpu_seconds"))
    print("cold CPU seconds (a fresh scene's first call: warpshadow's BVH build, Embree's, wp.Mesh's included):")
    print(_summary(rows, "cold_cpu_s"))
    print(f"appended to {out}")


if __name__ == "__main__":
    sys.exit(main())
