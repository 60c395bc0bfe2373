"""Shadow-ray throughput of warpshadow's ``raycast`` against Embree (embreex), as JSON lines.

For each scene in ``usd_scenes/`` the receivers are the camera's pixels; the rays are the same for
both engines: receiver to light sample, hard (one sample: the point light, or the area light's
centre) and soft (64 samples of the area light). Each configuration runs ``--repeats`` times after
a warm-up and the median is reported, with 1 and 2 threads. Embree runs ``rtcOccluded`` through
embreex, whose ``run`` takes one thread; its two-thread figure splits the rays over a thread pool
(it scales only if embreex releases the GIL). Agreement is the fraction of rays on which the two
engines decide blocked or not the same way (Embree uses its own triangle test and its own ray
limits, so a few grazing rays may differ).

Run:  python bench/raycast.py [--width 512 --height 384 --repeats 5 --out bench/out/raycast.jsonl]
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

import warpshadow as ws  # noqa: E402
from warpshadow.raycast import raycast  # noqa: E402

from common import embree_tracer, median_time, provenance  # noqa: E402

SCENES = ("cornell", "tree", "city")
SOFT_SAMPLES = 64


def _lights(scene):
    """(hard light, soft light, note) for a scene: its point-like light or its area light's centre,
    and its area light (a disk at the point light for scenes without one)."""
    area = [lt for lt in scene.lights.values() if lt.is_area]
    point = [lt for lt in scene.lights.values() if isinstance(lt, ws.PointLight)]
    if area:
        soft, note = area[0], "scene area light"
        hard = point[0] if point else ws.PointLight(position=soft.center)
    else:
        hard = point[0]
        soft = ws.DiskLight(center=hard.position, normal=(0, -1, 0), radius=0.02 * scene.scale)
        note = "disk at the scene's point light, radius 2% of the scene scale"
    return hard, soft, note


def _rays(rec, light, samples):
    s = light.samples(samples) if light.is_area else light.hard_sample()
    origins = np.repeat(rec.positions, len(s), axis=0)
    targets = np.tile(s[:, :3], (len(rec), 1))
    dirs = (targets - origins).astype(np.float32)
    return origins.astype(np.float32), dirs, np.ones(len(origins), np.float32)


def bench_scene(name, args, emit):
    scene = ws.load_usd(ROOT / "usd_scenes" / f"{name}.usda")
    camera = next(iter(scene.cameras.values()))
    rec = ws.receivers_from_camera(scene, camera, args.width, args.height)
    hard, soft, note = _lights(scene)
    for mode, light in (("hard", hard), ("soft", soft)):
        m = SOFT_SAMPLES if mode == "soft" else 1
        origins, dirs, tfar = _rays(rec, light, m)
        rays = len(origins)
        ref = None
        for threads in (1, 2):
            sec, res = median_time(lambda t=threads: raycast(scene, rec, light, samples=m, threads=t), args.repeats)
            ref = res.blocked().reshape(-1)
            emit({"scene": name, "mode": mode, "engine": "warpshadow", "threads": threads, "rays": rays,
                  "receivers": len(rec), "samples": m, "seconds": sec, "mrays_per_s": rays / sec / 1e6,
                  "light": type(light).__name__, "light_note": note if mode == "soft" else "",
                  "triangles": scene.num_triangles})
        for threads in (1, 2):
            sec, hit = median_time(embree_tracer(scene, origins, dirs, tfar, threads), args.repeats)
            blocked = np.asarray(hit) != -1 if np.asarray(hit).dtype != bool else np.asarray(hit)
            emit({"scene": name, "mode": mode, "engine": "embree", "threads": threads, "rays": rays,
                  "receivers": len(rec), "samples": m, "seconds": sec, "mrays_per_s": rays / sec / 1e6,
                  "agreement": float(np.mean(blocked == ref)), "light": type(light).__name__,
                  "triangles": scene.num_triangles})


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--height", type=int, default=384)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--scenes", nargs="*", default=list(SCENES))
    parser.add_argument("--out", default=str(ROOT / "bench" / "out" / "raycast.jsonl"))
    args = parser.parse_args(argv)
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    common = {**provenance("raycast", args.repeats), "width": args.width, "height": args.height}
    with out.open("a") as f:
        def emit(row):
            row = {**common, **row}
            f.write(json.dumps(row) + "\n")
            f.flush()
            extra = f"  agreement {row['agreement']:.5f}" if "agreement" in row else ""
            print(f"{row['scene']:8s} {row['mode']:4s} {row['engine']:10s} {row['threads']} thr "
                  f"{row['mrays_per_s']:7.2f} Mrays/s  ({row['rays']} rays, {row['seconds']:.3f} s){extra}")

        for name in args.scenes:
            bench_scene(name, args, emit)
    print(f"appended to {out}")


if __name__ == "__main__":
    sys.exit(main())
