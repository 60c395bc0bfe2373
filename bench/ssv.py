"""SSV against Embree shadow rays on rows it was not tuned for: time, fallbacks, bits, memory.

Rows (``bench/ssv_scenes.py``): ``blobs`` (80 small closed icospheres under a large RectLight),
``soup`` (3,000 random triangles), ``slivers`` (3,000 near-collinear triangles), ``bunny``
(Warp's bundled bunny on a ground) with ``--side``^2 ground receivers, ``city`` (its vertices,
as ``bake`` shadows them), and with ``--million`` the million-triangle scene of closed spheres at
M = 64 over 64k ground receivers at each ``--threads`` value, SSV and Embree each in a process of its
own for its peak RSS.

Per row, M (``--samples``) and thread count (``--threads``): SSV cold (its structure cache
cleared before every call: edge table and BSP built), SSV warm (the same receivers again: it
only integrates), and Embree's occlusion queries on the same segments (its scene build not
counted). Medians of ``--repeats`` after a warm-up. Mismatches: receivers whose ``blocked_bits``
differ from ``raycast``'s (Embree: receiver-sample pairs, its triangle test is its own). The
table's last column gives SSV's work a receiver (warm): candidate edges in its BSP leaf, those
inside its pyramid to the light, silhouettes, isolated triangles taken whole, sample boxes and
single samples tested.

On a shared, loaded machine ``--cpu-time --threads 1`` times by the process's CPU time instead of
the wall clock (both engines alike), which other processes disturb far less.

Run:  python bench/ssv.py [--side 128 --samples 64 256 --threads 1 2 --repeats 3] [--million [--rows]]
      [--cpu-time] [--config '{"leaf_edges": 8}'] [--out bench/out/ssv.jsonl]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
os.environ.setdefault("WARP_CACHE_PATH", str(ROOT / ".warp_cache"))

import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

wp.config.log_level = wp.LOG_ERROR
wp.config.quiet = True

from warpshadow.raycast import raycast  # noqa: E402
from warpshadow.results import unpack_bits  # noqa: E402
from warpshadow.ssv import cache, ssv  # noqa: E402

import ssv_scenes  # noqa: E402
from common import embree_available, emitter, provenance  # noqa: E402


def _median(fn, repeats, before=None):
    """Median seconds of ``fn()`` over ``repeats`` calls after a warm-up (``before()`` untimed
    before each), and the last result."""
    if before:
        before()
    fn()
    times, out = [], None
    for _ in range(repeats):
        if before:
            before()
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def _ssv_row(res, ref, n):
    c = res.counters
    return {"mismatches": int(np.any(res.blocked_bits != ref.blocked_bits, axis=1).sum()),
            "fallback_fraction": c["ssv/fallback receivers"] / max(n, 1),
            "timings": {k: float(v) for k, v in res.timings.items()}, "counters": {k: int(v) for k, v in c.items()}}


def bench_row(name, args, emit, embree):
    from hpc import _embree

    scene, rec, light = ssv_scenes.build(name, args.side)
    base = {"scene": name, "config": repr(args.config), "receivers": len(rec), "triangles": scene.num_triangles, "light": type(light).__name__,
            "clock": "cpu" if args.cpu_time else "wall"}
    for m in args.samples:
        ref = raycast(scene, rec, light, samples=m)
        for threads in args.threads:
            row = {**base, "samples": m, "threads": threads}

            def run():
                return ssv(scene, rec, light, samples=m, threads=threads, config=args.config)

            sec, res = _median(run, args.repeats, before=cache.clear)
            emit({**row, "engine": "ssv cold", "seconds": sec, **_ssv_row(res, ref, len(rec))})
            sec, res = _median(run, args.repeats)
            emit({**row, "engine": "ssv warm", "seconds": sec, **_ssv_row(res, ref, len(rec))})
            if embree:
                sec, blocked = _embree(scene, rec, light, m, threads, args.repeats, 1 << 22)
                emit({**row, "engine": "embree", "seconds": sec,
                      "mismatches": int(np.count_nonzero(blocked != unpack_bits(ref.blocked_bits, m)))})


def million_worker(engine: str, threads: int, side: int) -> dict:
    """One engine on the million-triangle row in this process: seconds, peak RSS, and the RSS
    the scene alone took (so both engines' own memory can be compared)."""
    from hpc import _embree

    scene, rec, light = ssv_scenes.build("million", side)
    scene.caster_table()
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    m = 64
    out = {"engine": engine, "samples": m, "threads": threads, "receivers": len(rec),
           "triangles": scene.num_triangles, "scene_rss_bytes": base_rss}
    if engine == "ssv":
        t0 = time.perf_counter()
        res = ssv(scene, rec, light, samples=m, threads=threads)
        out["seconds"] = time.perf_counter() - t0  # cold: edge table and BSP built
        t0 = time.perf_counter()
        ssv(scene, rec, light, samples=m, threads=threads)
        out["seconds_warm"] = time.perf_counter() - t0
        out.update(_ssv_row(res, res, len(rec)))
        bits = res.blocked_bits
    else:
        out["seconds"], blocked = _embree(scene, rec, light, m, threads, 1, 1 << 22)
        from warpshadow.results import pack_bits

        bits = pack_bits(blocked)
    out["peak_rss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    out["bits_digest"] = cache._digest(bits)
    return out


def bench_million(args, emit, embree):
    """The million-triangle row at each ``--threads`` value, each engine in a process of its own."""
    for threads in args.threads:
        rows = {}
        for engine in ("ssv", "embree") if embree else ("ssv",):
            cmd = [sys.executable, __file__, "--million-worker", engine, "--threads", str(threads),
                   "--side", str(args.million_side)] + (["--cpu-time"] if args.cpu_time else [])
            done = subprocess.run(cmd, capture_output=True, text=True, check=True, env={**os.environ})
            rows[engine] = json.loads(done.stdout.strip().splitlines()[-1])
        if "embree" in rows:
            rows["ssv"]["bits_equal_embree"] = rows["ssv"]["bits_digest"] == rows["embree"]["bits_digest"]
        for engine, r in rows.items():
            emit({"scene": "million", **r})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", nargs="*", default=["blobs", "soup", "slivers", "bunny", "city"],
                    choices=[n for n in ssv_scenes.NAMES if n != "million"])
    ap.add_argument("--side", type=int, default=128)
    ap.add_argument("--samples", type=int, nargs="+", default=[64, 256])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--million", action="store_true", help="also the million-triangle row (M = 64)")
    ap.add_argument("--million-side", type=int, default=256)
    ap.add_argument("--million-worker", choices=["ssv", "embree"], help=argparse.SUPPRESS)
    ap.add_argument("--out", default=str(ROOT / "bench" / "out" / "ssv.jsonl"))
    ap.add_argument("--no-embree", dest="embree", action="store_false")
    ap.add_argument("--config", default="{}", help='SsvConfig fields as JSON, e.g. \'{"leaf_edges": 8}\'')
    ap.add_argument("--cpu-time", action="store_true",
                    help="time by the process's CPU time (one thread only): steadier on a loaded machine")
    args = ap.parse_args(argv)
    from warpshadow.ssv import SsvConfig

    args.config = SsvConfig(**json.loads(args.config))
    if args.cpu_time:
        if args.threads != [1]:
            ap.error("--cpu-time counts the CPU time of all threads: use it with --threads 1")
        # every clock of this process (SSV's stages, Embree's helper in bench/hpc.py) reads CPU time
        time.perf_counter = time.process_time
    if args.million_worker:
        print(json.dumps(million_worker(args.million_worker, args.threads[-1], args.side)))
        return 0
    embree = args.embree and embree_available()
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows = []
    with open(out, "w") as f:
        emit = emitter(f, provenance("ssv", args.repeats), rows, lambda r: (
            f"{r['scene']:8s} M={r['samples']:<4d} {r['engine']:9s} {r['threads']}t {r['seconds']:8.3f} s"
            + (f"  mismatches {r['mismatches']}" if "mismatches" in r else "")
            + (f"  fallbacks {100 * r['fallback_fraction']:.2f}%" if "fallback_fraction" in r else "")
            + (f"  peak RSS {r['peak_rss_bytes'] / 2**30:.2f} GiB" if "peak_rss_bytes" in r else "")))
        for name in args.rows:
            bench_row(name, args, emit, embree)
        if args.million:
            bench_million(args, emit, embree)
    print("\n| scene | M | threads | SSV cold | SSV warm | Embree | Embree / SSV cold | Embree / SSV warm "
          "| a receiver: candidates, in pyramid, silhouettes, whole triangles, box tests, sample tests |")
    print("|---|---|---|---|---|---|---|---|---|")
    key, per = {}, {}
    for r in rows:
        if r["scene"] != "million":
            key.setdefault((r["scene"], r["samples"], r["threads"]), {})[r["engine"]] = r["seconds"]
            if r["engine"] == "ssv warm":
                c, n = r["counters"], max(r["receivers"], 1)
                per[(r["scene"], r["samples"], r["threads"])] = ", ".join(
                    f"{c.get('ssv/' + k, 0) / n:.1f}" for k in ("candidate wedges", "candidates in pyramid",
                                                               "silhouette edges", "whole triangles", "box tests",
                                                               "sample tests"))
    for (scene, m, t), e in key.items():
        em = e.get("embree", float("nan"))
        print(f"| {scene} | {m} | {t} | {e['ssv cold']:.3f} | {e['ssv warm']:.3f} | {em:.3f} | "
              f"{em / e['ssv cold']:.2f} | {em / e['ssv warm']:.2f} | {per.get((scene, m, t), '')} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
