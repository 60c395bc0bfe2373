"""Split-plane shadow volumes: seconds per stage of ``render_modes`` (the CLI's six work images),
as JSON lines: the shared preparation (depth, setup, guard) and each mode's stencil pass.

Run:  python bench/spsv_stages.py [--size 320 --scene tree --repeats 3 --out bench/out/spsv_stages.jsonl]
Each row is the median (per stage) of ``--repeats`` runs after one warm-up (kernels compiled), on whatever
else the machine was running.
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
from warpshadow.spsv.render import MODES, render_modes  # noqa: E402

import scenes  # noqa: E402
from common import emitter, provenance  # noqa: E402


def _run(b, light, size, threads):
    cam = b.camera
    h = cam.image_height(size)
    rec = ws.receivers_from_camera(b.scene, cam, size, h)
    t0 = time.perf_counter()
    imgs = render_modes(b.scene, cam, light, width=size, height=h, receivers=rec, threads=threads)
    total = time.perf_counter() - t0
    row = {"total": total}
    first = next(iter(imgs.values())).result.timings
    for k in ("depth", "setup", "guard"):
        row[k] = first.get(k, 0.0)
    for m, img in imgs.items():
        row[f"stencil {m}"] = img.result.timings["stencil"]
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=320)
    ap.add_argument("--scene", default="tree")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--label", default="", help="a name for the row (e.g. the commit measured)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "out" / "spsv_stages.jsonl"))
    args = ap.parse_args(argv)
    b = scenes.load(args.scene)
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    _run(b, b.hard, args.size, args.threads)  # warm-up: compile
    rows = [_run(b, b.hard, args.size, args.threads) for _ in range(args.repeats)]
    med = {k: float(np.median([r[k] for r in rows])) for k in rows[0]}
    med["per mode"] = med["total"] / len(MODES)
    with open(out, "a") as f:  # appended: rows of several checkouts compared in one run
        emitter(f, provenance("spsv_stages", args.repeats), [],
                lambda r: f"{args.label} " + " ".join(f"{k}={v:.3f}" for k, v in med.items()))(
            {"scene": args.scene, "size": args.size, "threads": args.threads, "label": args.label, **med})
    return 0


if __name__ == "__main__":
    sys.exit(main())
