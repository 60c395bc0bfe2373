"""Lights only ray casting takes: a dome (sky visibility), a soft sun, a cylinder; raycast against
Embree on the same segments, as JSON lines.

Receivers are the vertices of each stage (what ``warpshadow bake`` computes): Warp's bundled
``bunny.usd`` and ``rocks.usd`` (skipped if Warp's assets are absent) and ``usd_scenes/city.usda``.
Lights: a uniform dome, a sun of 2 degrees (azimuth 30, elevation 50), a cylinder light 1 unit
above the scene's box. Each configuration runs ``--repeats`` times after a warm-up, medians, with
the same thread count for both engines. Agreement: the fraction of (receiver, sample) bits equal.

Run:  python bench/environment.py [--samples 64 --repeats 3 --threads 1 --out bench/out/environment.jsonl]
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
os.environ.setdefault("WARP_CACHE_PATH", str(ROOT / ".warp_cache"))

import numpy as np  # noqa: E402

import warpshadow as ws  # noqa: E402
from warpshadow.bake import sun_light  # noqa: E402

from common import emitter, median_time, provenance  # noqa: E402


def _stages() -> list[tuple[str, pathlib.Path]]:
    out = []
    try:
        import warp.examples

        assets = pathlib.Path(warp.examples.get_asset_directory())
        out += [(n, assets / f"{n}.usd") for n in ("bunny", "rocks") if (assets / f"{n}.usd").is_file()]
    except (ImportError, AttributeError):
        pass
    return out + [("city", ROOT / "usd_scenes" / "city.usda")]


def _lights(scene) -> list[tuple[str, ws.Light]]:
    lo, hi = scene.bounds
    up = 2 if scene.up_axis == "Z" else 1
    centre = (lo + hi) / 2
    centre[up] = hi[up] + 1.0
    axis = np.eye(3)[0]
    size = float(np.linalg.norm(hi - lo))
    return [("dome", ws.DomeLight()), ("sun 2 deg", sun_light(30, 50, 2.0, up_axis=scene.up_axis)),
            ("cylinder", ws.CylinderLight(center=centre, axis=axis, radius=0.02 * size, length=0.3 * size))]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default=str(ROOT / "bench" / "out" / "environment.jsonl"))
    args = parser.parse_args(argv)
    pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    common = provenance("environment", args.repeats)
    rows = []
    with open(args.out, "a") as f:
        emit = emitter(f, common, rows, lambda r: (
            f"{r['scene']:>7} {r['light']:>10}: raycast {r['raycast_s']:.3f} s, embree {r['embree_s']:.3f} s, "
            f"ratio {r['raycast_s'] / r['embree_s']:.2f}, agreement {r['agreement']:.6f}"))
        for name, path in _stages():
            scene = ws.load_usd(path)
            rec = ws.receivers_from_vertices(scene)
            for label, light in _lights(scene):
                def run(method, light=light):
                    return ws.shadows(scene, rec, light, method=method, samples=args.samples, threads=args.threads)

                t_ray, ray = median_time(lambda: run("raycast"), args.repeats)
                t_emb, emb = median_time(lambda: run("embree"), args.repeats)
                emit({"scene": name, "light": label, "receivers": len(rec), "samples": args.samples,
                      "threads": args.threads, "triangles": scene.num_triangles, "raycast_s": t_ray,
                      "embree_s": t_emb, "rays": len(rec) * args.samples,
                      "agreement": float(np.mean(np.unpackbits(ray.blocked_bits.view(np.uint8))
                                                 == np.unpackbits(emb.blocked_bits.view(np.uint8))))})
    return 0


if __name__ == "__main__":
    sys.exit(main())
