"""SSV against ``raycast``, Embree and HPC on soft shadows: time and mismatches, as JSON lines.

Scenes: ``cornell.usda`` (its RectLight), ``city.usda`` (its DiskLight) and a dense smooth occluder
(an icosphere of 20,480 triangles over a ground, under a 1.5 x 1.5 RectLight); receivers at the
camera's pixels, ``--size`` a side (default 256); light samples ``--samples`` (default 16, 64,
256, 1024, seed 0, the same for every engine); SSV with the BSP and with the hemicube. Each
configuration runs ``--repeats`` times after a warm-up and the median is reported, with 1 and 2
threads. SSV's time includes building its structure (edge table, BSP or hemicube) every call.
Mismatches: receivers whose ``blocked_bits`` differ from raycast's (Embree: receiver-sample pairs,
its triangle test is its own).

Run:  python bench/ssv.py [--size 256 --samples 16 64 256 1024 --repeats 1 --out bench/out/ssv.jsonl]
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys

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
from warpshadow.ssv import SsvConfig, ssv  # noqa: E402

from common import embree_available, emitter, median_time, provenance  # noqa: E402

THREADS = (1, 2)


def _sphere_scene():
    sys.path.insert(0, str(ROOT / "tests"))
    from helpers import icosphere, merge, quad

    ground = quad([(-4, 0, -4), (-4, 0, 4), (4, 0, 4), (4, 0, -4)])
    pts, idx = merge(ground, icosphere(5, radius=1.0, center=(0.0, 1.3, 0.0)))
    cam = ws.Camera(position=(1.5, 5.5, 5.0), target=(0.0, 0.6, 0.0), fov_y_deg=50.0)
    light = ws.RectLight(center=(0.3, 4.0, 0.2), normal=(0, -1, 0), width=1.5, height=1.5)
    return ws.Scene.from_arrays(pts, idx), cam, light


def _cases():
    for name, path in (("cornell", "/World/CeilingLight"), ("city", "/World/SkyDisk")):
        scene = ws.load_usd(ROOT / "usd_scenes" / f"{name}.usda")
        yield name, scene, scene.cameras["/World/Camera"], scene.lights[path]
    yield ("sphere", *_sphere_scene())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--samples", type=int, nargs="+", default=[16, 64, 256, 1024])
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--out", default=str(ROOT / "bench" / "out" / "ssv.jsonl"))
    ap.add_argument("--no-embree", dest="embree", action="store_false")
    args = ap.parse_args(argv)
    embree = args.embree and embree_available()
    if embree:
        from hpc import _embree
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows = []
    with open(out, "w") as f:
        emit = emitter(f, provenance("ssv", args.repeats), rows, lambda r: (
            f"{r['scene']:8s} M={r['samples']:<5d} {r['engine']:13s} {r['threads']}t {r['seconds']:8.3f} s  "
            f"mismatches {r['mismatches']}" + (f"  fallbacks {r['fallback']}" if "fallback" in r else "")))
        for name, scene, cam, light in _cases():
            rec = ws.receivers_from_camera(scene, cam, args.size, args.size)
            base = {"scene": name, "size": args.size, "receivers": len(rec), "triangles": scene.num_triangles,
                    "light": type(light).__name__}
            for m in args.samples:
                ref = raycast(scene, rec, light, samples=m)
                for threads in THREADS:
                    row = {**base, "samples": m, "threads": threads}
                    sec, _ = median_time(lambda: raycast(scene, rec, light, samples=m, threads=threads), args.repeats)
                    emit({**row, "engine": "raycast", "seconds": sec, "mismatches": 0})
                    sec, res = median_time(lambda: hpc(scene, rec, light, samples=m, threads=threads), args.repeats)
                    emit({**row, "engine": "hpc", "seconds": sec,
                          "mismatches": int(np.any(res.blocked_bits != ref.blocked_bits, axis=1).sum())})
                    for structure in ("bsp", "hemicube"):
                        cfg = SsvConfig(structure=structure)
                        sec, res = median_time(lambda: ssv(scene, rec, light, samples=m, config=cfg, threads=threads),
                                               args.repeats)
                        emit({**row, "engine": f"ssv {structure}", "seconds": sec,
                              "mismatches": int(np.any(res.blocked_bits != ref.blocked_bits, axis=1).sum()),
                              "fallback": res.counters["ssv/fallback receivers"],
                              "timings": {k: float(v) for k, v in res.timings.items()},
                              "counters": {k: int(v) for k, v in res.counters.items()}})
                    if embree:
                        sec, blocked = _embree(scene, rec, light, m, threads, args.repeats, 1 << 22)
                        emit({**row, "engine": "embree", "seconds": sec,
                              "mismatches": int(np.count_nonzero(blocked != unpack_bits(ref.blocked_bits, m)))})
    print("\n| scene | M | threads | raycast | HPC | SSV (BSP) | SSV (hemicube) | Embree | Embree / SSV (BSP) |")
    print("|---|---|---|---|---|---|---|---|---|")
    key = {}
    for r in rows:
        key.setdefault((r["scene"], r["samples"], r["threads"]), {})[r["engine"]] = r["seconds"]
    for (scene, m, t), e in key.items():
        ratio = e.get("embree", float("nan")) / e["ssv bsp"]
        print(f"| {scene} | {m} | {t} | {e['raycast']:.3f} | {e['hpc']:.3f} | {e['ssv bsp']:.3f} | "
              f"{e['ssv hemicube']:.3f} | {e.get('embree', float('nan')):.3f} | {ratio:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
