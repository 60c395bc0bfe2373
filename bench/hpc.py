"""HPC against ``raycast`` and Embree on soft shadows: time, mismatches, memory, as JSON lines.

Scenes ``cornell.usda`` (its ``/World/CeilingLight``, a RectLight) and ``city.usda`` (its
``/World/SkyDisk``, a DiskLight), receivers at the camera's pixels at ``--sizes`` (default 256
and 512 pixels a side), light samples ``--samples`` (default 16, 64, 256, 1024; seed 0, the same
samples for every engine). Each configuration runs ``--repeats`` times after a warm-up (compile or
cache load, structures) and the median is reported, with 1 and 2 threads.

Mismatches are counted against ``raycast``, the exact reference: words of ``blocked_bits`` that
differ. Embree runs ``rtcOccluded`` through embreex on the same segments (receiver to sample,
``t`` in (0, 1)) in batches of at most ``--embree-batch`` rays (its time is the sum of the
batches' ``run`` calls; building the ray arrays is not counted); its triangle test is its own,
so grazing segments may differ, and its mismatches count receiver-sample pairs.

Memory as triangles grow: each scene's caster rows streamed ``k`` times (``--copies``, default 1,
2, 4, 8) through a generator at the smallest size and ``--memory-samples`` samples; the process's
RSS before and its peak during the call (sampled every 5 ms: it sees Warp's buffers), the peak of
Python-side allocations (``tracemalloc``, numpy included; Warp's own CPU buffers are not traced)
and HPC's bit storage bytes, with the time.

Dense rows (``--dense``, the scenes where HPC's cost per triangle shows; each with the same
samples for HPC, raycast and Embree, 1 and 2 threads, ``--dense-repeats`` timed runs after a
warm-up on a few triangles, peak RSS sampled during each HPC and Embree run):

- ``blobs``: 80 closed icospheres of 320 triangles (25,600) at random over a ground quad, a 3 x 3
  rect light 3 above the ground, 128 x 128 ground receivers, M = 256;
- ``bunny``: Warp's bundled ``bunny.usd`` (12,200 triangles) on a ground quad, a 1.5 x 1.5 rect light,
  camera receivers 160 x 120, M = 256;
- ``city``: ``city.usda`` and its sky disk, camera receivers 160 x 120, M = 256;
- ``cornell`` (not dense, for ``bench/hpc_stages.py``): ``cornell.usda``, camera receivers 256 x 256, M = 256;
- ``spheres200k`` / ``spheres1m``: 10 / 49 closed icospheres of 20,480 triangles (204,800 /
  1,003,520) on a grid over a ground quad, a 2 x 2 rect light 4 above, 256 x 256 ground receivers,
  M = 64 (``spheres200k:2``: the first 2 of those spheres only, a short version of the row). The
  million-triangle row takes minutes: ask for it by name.

Run:  python bench/hpc.py [--sizes 256 512 --samples 16 64 256 1024 --repeats 3 --out bench/out/hpc.jsonl]
      python bench/hpc.py --scenes --dense blobs bunny city spheres200k [spheres1m]
"""

from __future__ import annotations

import argparse
import concurrent.futures
import os
import pathlib
import sys
import threading
import time
import tracemalloc

ROOT = pathlib.Path(__file__).resolve().parents[1]
os.environ.setdefault("WARP_CACHE_PATH", str(ROOT / ".warp_cache"))

import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

wp.config.log_level = wp.LOG_ERROR
wp.config.quiet = True

import warpshadow as ws  # noqa: E402
from warpshadow.hpc import hpc  # noqa: E402
from warpshadow.raycast import raycast  # noqa: E402
from warpshadow.results import unpack_bits  # noqa: E402

from common import embree_available, emitter, median_time, provenance  # noqa: E402

SCENES = {"cornell": "/World/CeilingLight", "city": "/World/SkyDisk"}
THREADS = (1, 2)


def _embree(scene, rec, light, m, threads, repeats, batch):
    """Median seconds of Embree's occlusion queries over all segments, and the blocked pairs; the
    last pass's CPU seconds in those queries are left in ``_embree.last_cpu``."""
    import embreex.mesh_construction as mc
    import embreex.rtcore_scene as rtcs

    es = rtcs.EmbreeScene()
    mc.TriangleMesh(es, scene.points[scene.indices[scene.caster_ids()]].astype(np.float32))
    pts = light.samples(m)[:, :3]
    per = max(1, batch // m)
    n = len(rec)

    cpu = [0.0]  # CPU seconds of the last pass's run calls (a shared machine's wall time counts waits)

    def one_pass():
        spent, blocked = 0.0, []
        cpu[0] = 0.0
        for lo in range(0, n, per):
            p = rec.positions[lo:lo + per]
            origins = np.repeat(p, m, axis=0).astype(np.float32)
            dirs = (np.tile(pts, (len(p), 1)) - origins).astype(np.float32)
            tfar = np.ones(len(origins), np.float32)
            parts = [(len(origins) * k // (4 * threads), len(origins) * (k + 1) // (4 * threads))
                     for k in range(4 * threads)]

            def run(lo_hi, o=origins, d=dirs, f=tfar):
                a, b = lo_hi
                return es.run(o[a:b], d[a:b], dists=f[a:b], query="OCCLUDED")

            t0, c0 = time.perf_counter(), time.process_time()
            if threads == 1:
                hit = run((0, len(origins)))
            else:
                with concurrent.futures.ThreadPoolExecutor(threads) as pool:
                    hit = np.concatenate(list(pool.map(run, parts)))
            spent += time.perf_counter() - t0
            cpu[0] += time.process_time() - c0
            hit = np.asarray(hit)
            blocked.append(hit if hit.dtype == bool else hit != -1)
        return spent, np.concatenate(blocked).reshape(n, m)

    one_pass()
    runs = [one_pass() for _ in range(repeats)]
    _embree.last_cpu = cpu[0]
    return float(np.median([r[0] for r in runs])), runs[-1][1]


def _hpc_row(res):
    return {"counters": {k: int(v) for k, v in res.counters.items()},
            "timings": {k: float(v) for k, v in res.timings.items()}}


def bench_config(name, scene, light, size, m, args, emit):
    camera = scene.cameras["/World/Camera"]
    rec = ws.receivers_from_camera(scene, camera, size, size)
    base = {"kind": "compare", "scene": name, "size": size, "samples": m, "receivers": len(rec),
            "triangles": scene.num_triangles, "light": type(light).__name__}
    ref = None
    for engine in ["raycast", "hpc"] + (["embree"] if args.embree else []):
        for threads in THREADS:
            if engine == "raycast":
                sec, res = median_time(lambda t=threads: raycast(scene, rec, light, samples=m, threads=t),
                                       args.repeats)
                if ref is None:
                    ref = res.blocked_bits
                row = {"mismatches": int(np.count_nonzero(res.blocked_bits != ref))}
            elif engine == "hpc":
                sec, res = median_time(lambda t=threads: hpc(scene, rec, light, samples=m, threads=t), args.repeats)
                row = {"mismatches": int(np.count_nonzero(res.blocked_bits != ref)), **_hpc_row(res)}
            else:
                sec, blocked = _embree(scene, rec, light, m, threads, args.repeats, args.embree_batch)
                mine = unpack_bits(ref, m)
                row = {"mismatches": int(np.count_nonzero(blocked != mine))}
            emit({**base, "engine": engine, "threads": threads, "seconds": sec,
                  "mrays_per_s": len(rec) * m / sec / 1e6 if sec > 0 else float("nan"), **row})


def bench_memory(name, scene, light, args, emit):
    size = min(args.sizes)
    rec = ws.receivers_from_camera(scene, scene.cameras["/World/Camera"], size, size)
    rows = scene.caster_table()[0]
    m = args.memory_samples

    def stream(k):
        for _ in range(k):
            for i in range(0, len(rows), 4096):
                yield rows[i:i + 4096]

    hpc(stream(1), rec, light, samples=m)
    first = None
    for k in args.copies:
        tracemalloc.start()
        t0 = time.perf_counter()
        res, rss_before, rss_peak = peak_rss(lambda k=k: hpc(stream(k), rec, light, samples=m))
        sec = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        if first is None:
            first = res.blocked_bits
        emit({"kind": "memory", "scene": name, "size": size, "samples": m, "receivers": len(rec),
              "triangles": k * scene.num_triangles, "copies": k, "light": type(light).__name__, "engine": "hpc",
              "threads": THREADS[-1], "seconds": sec, "python_peak_bytes": peak, "rss_before": rss_before,
              "rss_peak": rss_peak,
              "bit_storage_bytes": res.counters["hpc/bit storage bytes"],
              "mismatches": int(np.count_nonzero(res.blocked_bits != first))})


# --- dense rows ---------------------------------------------------------------------------------------

def icosphere(subdivisions, radius, center):
    """A closed, outward-wound icosphere of ``20 * 4**subdivisions`` triangles (vectorised midpoints)."""
    t = (1 + 5**0.5) / 2
    v = np.array([(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t), (0, 1, -t),
                  (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)], float)
    f = np.array([(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
                  (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5),
                  (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)])
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(subdivisions):
        edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        mid = v[uniq[:, 0]] + v[uniq[:, 1]]
        v = np.concatenate([v, mid / np.linalg.norm(mid, axis=1, keepdims=True)])
        ab, bc, ca = len(v) - len(uniq) + inv.reshape(3, -1)
        a, b, c = f.T
        f = np.concatenate([np.stack(x, 1) for x in ((a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca))])
    return (v * radius + np.asarray(center)).astype(np.float32), f.astype(np.int32)


def _merge(parts):
    pts, idx, off = [], [], 0
    for p, i in parts:
        pts.append(p)
        idx.append(i + off)
        off += len(p)
    return np.concatenate(pts), np.concatenate(idx)


def _ground_quad(half, y=0.0):
    p = np.array([(-half, y, -half), (-half, y, half), (half, y, half), (half, y, -half)], np.float32)
    return p, np.array([[0, 1, 2], [0, 2, 3]], np.int32)


def _ground_receivers(half, y, n):
    g = (np.arange(n) + 0.5) / n * 2 * half - half
    x, z = np.meshgrid(g, g, indexing="ij")
    return ws.Receivers.from_points(np.stack([x, np.full_like(x, y), z], -1).reshape(-1, 3))


def _spheres(count, keep=None):
    side = int(np.ceil(np.sqrt(count)))
    r = 1.6 / side
    centres = [((i % side + 0.5) / side * 4 - 2, 1.0 + 0.3 * ((7 * i) % 3), (i // side + 0.5) / side * 4 - 2)
               for i in range(count)]
    parts = [icosphere(5, r, c) for c in centres[:keep]]
    scene = ws.Scene.from_arrays(*_merge(parts + [_ground_quad(4.0)]))
    light = ws.RectLight(center=(0.0, 4.0, 0.0), normal=(0.0, -1.0, 0.0), width=2.0, height=2.0)
    return scene, _ground_receivers(3.0, 0.001, 256), light, 64


def dense_row(name):
    """(scene, receivers, light, M) of a dense row (see the module docstring)."""
    if name == "blobs":
        rng = np.random.default_rng(0)
        c = np.c_[rng.uniform(-2, 2, 80), rng.uniform(0.4, 1.4, 80), rng.uniform(-2, 2, 80)]
        scene = ws.Scene.from_arrays(*_merge([icosphere(2, 0.15, x) for x in c] + [_ground_quad(4.0)]))
        light = ws.RectLight(center=(0.0, 3.0, 0.0), normal=(0.0, -1.0, 0.0), width=3.0, height=3.0)
        return scene, _ground_receivers(3.0, 0.001, 128), light, 256
    if name == "bunny":
        import warp.examples

        bunny = ws.load_usd(pathlib.Path(warp.examples.get_asset_directory()) / "bunny.usd")
        scene = ws.Scene.from_arrays(*_merge([(bunny.points, bunny.indices), _ground_quad(4.0)]))
        camera = ws.Camera(position=(0.0, 2.2, 4.0), target=(0.0, 0.6, 0.0), fov_y_deg=45.0)
        light = ws.RectLight(center=(0.8, 3.0, 0.6), normal=(0.0, -1.0, 0.0), width=1.5, height=1.5)
        return scene, ws.receivers_from_camera(scene, camera, 160, 120), light, 256
    if name == "cornell":  # not dense: the few large triangles HPC wins on, to check the dense levers there
        scene = ws.load_usd(ROOT / "usd_scenes" / "cornell.usda")
        rec = ws.receivers_from_camera(scene, scene.cameras["/World/Camera"], 256, 256)
        return scene, rec, scene.lights["/World/CeilingLight"], 256
    if name == "city":
        scene = ws.load_usd(ROOT / "usd_scenes" / "city.usda")
        rec = ws.receivers_from_camera(scene, scene.cameras["/World/Camera"], 160, 120)
        return scene, rec, scene.lights["/World/SkyDisk"], 256
    base, _, keep = name.partition(":")  # "spheres200k:2": the first 2 spheres of that row only
    if base in ("spheres200k", "spheres1m"):
        return _spheres(10 if base == "spheres200k" else 49, int(keep) if keep else None)
    raise ValueError(f"no dense row {name!r}")


def peak_rss(fn):
    """``fn()``, the RSS before it and the peak RSS during it (bytes, /proc sampled every 5 ms)."""
    page = os.sysconf("SC_PAGE_SIZE")

    def rss():
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * page

    before, peak, stop = rss(), [0], threading.Event()

    def watch():
        while not stop.is_set():
            peak[0] = max(peak[0], rss())
            time.sleep(0.005)

    w = threading.Thread(target=watch, daemon=True)
    w.start()
    try:
        out = fn()
    finally:
        stop.set()
        w.join()
    return out, before, max(peak[0], rss())


def bench_dense(name, args, emit):
    scene, rec, light, m = dense_row(name)
    base = {"kind": "dense", "scene": name, "size": 0, "samples": m, "receivers": len(rec),
            "triangles": scene.num_triangles, "light": type(light).__name__}
    rows = scene.caster_table()[0]
    hpc(rows[:256], rec, light, samples=m)  # module loads, outside the timed runs
    t0 = time.perf_counter()
    ref = raycast(scene, rec, light, samples=m, threads=max(args.dense_threads))
    emit({**base, "engine": "raycast", "threads": max(args.dense_threads), "seconds": time.perf_counter() - t0,
          "mismatches": 0})
    for threads in args.dense_threads:
        runs = []
        for _ in range(args.dense_repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            res, before, peak = peak_rss(lambda t=threads: hpc(scene, rec, light, samples=m, threads=t))
            runs.append((time.perf_counter() - t0, before, peak, res, time.process_time() - c0))
        sec = float(np.median([r[0] for r in runs]))
        res = runs[-1][3]
        # CPU seconds too: on a shared machine wall time also counts the waits for a core
        emit({**base, "engine": "hpc", "threads": threads, "seconds": sec,
              "cpu_seconds": float(np.median([r[4] for r in runs])), "rss_before": runs[-1][1],
              "rss_peak": max(r[2] for r in runs),
              "mismatches": int(np.count_nonzero(res.blocked_bits != ref.blocked_bits)), **_hpc_row(res)})
        if args.embree:
            def embree_run(t=threads):
                return _embree(scene, rec, light, m, t, args.dense_repeats, args.embree_batch)

            (sec, blocked), before, peak = peak_rss(embree_run)
            emit({**base, "engine": "embree", "threads": threads, "seconds": sec, "rss_before": before,
                  "rss_peak": peak, "mismatches": int(np.count_nonzero(blocked != unpack_bits(ref.blocked_bits, m)))})


def _table(rows):
    cells, keys = {}, []
    for r in rows:
        if r["kind"] != "compare":
            continue
        key = (r["scene"], r["size"], r["samples"])
        if key not in cells:
            keys.append(key)
            cells[key] = {"receivers": r["receivers"]}
        cells[key][(r["engine"], r["threads"])] = r
    cols = [(e, t) for e in ("hpc", "raycast", "embree") for t in THREADS]
    head = (f"{'scene':8s} {'size':>5s} {'M':>5s} {'receivers':>9s} "
            + " ".join(f"{e[:6] + ' ' + str(t) + 't':>10s}" for e, t in cols)
            + f" {'hpc/emb 1t':>10s} {'hpc/emb 2t':>10s} {'hpc mism':>8s} {'emb mism':>8s}")
    lines = [head, "-" * len(head)]
    for key in keys:
        c = cells[key]
        times = " ".join(f"{c[col]['seconds']:9.3f}s" if col in c else f"{'-':>10s}" for col in cols)
        ratios = " ".join(f"{c[('embree', t)]['seconds'] / c[('hpc', t)]['seconds']:9.2f}x"
                          if ("embree", t) in c else f"{'-':>10s}" for t in THREADS)
        hm = max(c[("hpc", t)]["mismatches"] for t in THREADS)
        em = max((c[("embree", t)]["mismatches"] for t in THREADS if ("embree", t) in c), default="-")
        lines.append(f"{key[0]:8s} {key[1]:5d} {key[2]:5d} {c['receivers']:9d} {times} {ratios} {hm:>8} {em:>8}")
    dense = {}
    for r in rows:
        if r["kind"] == "dense":
            dense.setdefault(r["scene"], {})[(r["engine"], r["threads"])] = r
    for name, c in dense.items():
        h = [c.get(("hpc", t)) for t in THREADS]
        e = [c.get(("embree", t)) for t in THREADS]
        if not any(h):
            continue
        first = next(x for x in h if x)
        cells = []
        for t, hh, ee in zip(THREADS, h, e):
            if hh:
                vs = f" embree {ee['seconds']:.3f}s = {ee['seconds'] / hh['seconds']:.2f}x" if ee else ""
                cells.append(f"{t}t hpc {hh['seconds']:.3f}s{vs}")
        peak = max(x["rss_peak"] for x in h if x) / 2**20
        head = f"dense {name:12s} M={first['samples']:<4d} {first['triangles']:8d} tris {first['receivers']:6d} rec: "
        lines.append(head + "  ".join(cells) + f"  hpc peak RSS {peak:.0f} MiB, mismatches {first['mismatches']}")
    lines.append("hpc/emb: Embree's time over HPC's (above 1: HPC is faster).")
    mem = [r for r in rows if r["kind"] == "memory"]
    for r in mem:
        lines.append(f"memory {r['scene']:8s} x{r['copies']:<3d} {r['triangles']:8d} triangles: {r['seconds']:.3f} s, "
                     f"RSS peak {r['rss_peak'] / 2**20:.1f} MiB (+{(r['rss_peak'] - r['rss_before']) / 2**20:.1f}), "
                     f"python peak {r['python_peak_bytes'] / 2**20:.2f} MiB, bit storage "
                     f"{r['bit_storage_bytes'] / 2**20:.2f} MiB, mismatches {r['mismatches']}")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="*", default=[256, 512])
    parser.add_argument("--samples", type=int, nargs="*", default=[16, 64, 256, 1024])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--scenes", nargs="*", default=list(SCENES))
    parser.add_argument("--dense", nargs="*", default=[], help="dense rows: blobs bunny city spheres200k spheres1m")
    parser.add_argument("--dense-repeats", type=int, default=1)
    parser.add_argument("--dense-threads", type=int, nargs="*", default=list(THREADS))
    parser.add_argument("--copies", type=int, nargs="*", default=[1, 2, 4, 8])
    parser.add_argument("--memory-samples", type=int, default=64)
    parser.add_argument("--embree-batch", type=int, default=1 << 24, help="most rays per Embree call")
    parser.add_argument("--no-embree", dest="embree", action="store_false")
    parser.add_argument("--out", default=str(ROOT / "bench" / "out" / "hpc.jsonl"))
    args = parser.parse_args(argv)
    args.embree = args.embree and embree_available()
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    common = provenance("hpc", args.repeats)
    rows = []
    with out.open("a") as f:
        emit = emitter(f, common, rows, lambda r: (
            f"{r['kind']:8s} {r['scene']:8s} {r['size']:4d} M={r['samples']:<5d} {r['engine']:8s} {r['threads']} thr "
            f"{r['seconds']:8.3f} s  ({r['receivers']} receivers, {r['triangles']} triangles)  "
            f"mismatches {r['mismatches']}"))

        for name in args.scenes:
            scene = ws.load_usd(ROOT / "usd_scenes" / f"{name}.usda")
            light = scene.lights[SCENES[name]]
            for size in args.sizes:
                for m in args.samples:
                    bench_config(name, scene, light, size, m, args, emit)
            bench_memory(name, scene, light, args, emit)
        for name in args.dense:
            bench_dense(name, args, emit)
    print()
    print(_table(rows))
    print(f"appended to {out}")


if __name__ == "__main__":
    sys.exit(main())
