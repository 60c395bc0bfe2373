"""Every available method on every benchmark scene, over its quality knob: time, memory and error.

Scenes are ``bench/scenes.py``'s (``--scenes``, ``--copies`` for scaled variants), receivers the
camera's pixels at ``--sizes``. Each scene is shadowed twice:

- by its hard light: every method once (the exact ones have no knob), shadow maps over their
  resolution (``--resolutions``) at pyrender's bias, and over ``--biases`` at 2048; the reference
  is ``raycast``, exact;
- by its soft light: every soft method over the sample count ``M`` (``--samples``), hard methods
  once (the hard shadow of the light's centre); the reference is ``raycast`` at ``--ref-samples``
  samples (seed 1, so that its samples are not the ones measured), the converged answer.

Methods come from ``ws.available_methods()``, so each one that lands gets its rows; a method
that cannot take a light records why and is skipped. Each row: wall time (median of
``--repeats`` after a warm-up run; the warm-up's compile time apart), peak Python-side memory of
one more run (``tracemalloc``: numpy included, Warp's and GL's own buffers not), and error against
the reference over the receivers the light shines on (facing it, inside a spot's cone, in front
of an area light: elsewhere shading makes them dark, and shadow maps have no answer): the mismatch
rate (receivers whose visibility differs by more than 1e-6), the RMSE of visibility, and the RMSE
in the penumbra (receivers the reference sees partly lit; for hard shadows, receivers on the
shadow's boundary in the image). JSON lines with machine, versions,
commit and config; ``bench/plot.py`` draws them.

Run:  python bench/run.py [--quick] [--scenes cornell tree city --sizes 128 256 --repeats 3] [--stage my.usda]
      [--out bench/out/run.jsonl]
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import time
import tracemalloc

ROOT = pathlib.Path(__file__).resolve().parents[1]
os.environ.setdefault("WARP_CACHE_PATH", str(ROOT / ".warp_cache"))

import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

wp.config.log_level = wp.LOG_ERROR
wp.config.quiet = True

import warpshadow as ws  # noqa: E402

import scenes  # noqa: E402
from common import emitter, provenance  # noqa: E402

SOFT_METHODS = {"raycast", "hpc", "embree", "ssv"}  # take samples=M; the others give hard shadows


def _config(method, knob):
    if method == "shadowmap" and knob:
        from warpshadow.baselines.pyrender_sm import ShadowMapConfig

        return ShadowMapConfig(resolution=knob["resolution"], bias_scale=knob["bias_scale"])
    return None


def _knobs(method, kind, args):
    """The settings a method runs at: (label, knob dict) pairs."""
    if method == "shadowmap":
        if kind == "soft":  # pyrender has no area lights: a row that says so
            return [("2048^2", {"resolution": 2048, "bias_scale": 1.0})]
        out = [(f"{r}^2", {"resolution": r, "bias_scale": 1.0}) for r in args.resolutions]
        return out + [(f"2048^2 bias x{b:g}", {"resolution": 2048, "bias_scale": b}) for b in args.biases if b != 1.0]
    if kind == "soft" and method in SOFT_METHODS:
        return [(f"M={m}", {"samples": m}) for m in args.samples]
    return [("exact" if kind == "hard" else "hard shadow", {})]


def _boundary(rec, ref):
    """Receivers on the reference's shadow boundary in the image (a 4-neighbour differs)."""
    h, w = rec.shape
    img = np.full(h * w, np.nan)
    img[rec.pixel] = ref
    img = img.reshape(h, w)
    edge = np.zeros((h, w), bool)
    for dy, dx in ((0, 1), (1, 0)):
        a, b = img[: h - dy, : w - dx], img[dy:, dx:]
        diff = np.isfinite(a) & np.isfinite(b) & (a != b)
        edge[: h - dy, : w - dx] |= diff
        edge[dy:, dx:] |= diff
    return edge.reshape(-1)[rec.pixel]


def _emitted(rec, light):
    """Receivers the light shines on: facing it, inside a spot light's cone, in front of an area
    light. Elsewhere visibility does not reach the image (shading makes them dark), and a shadow map
    has no answer there, so errors are taken over these receivers only."""
    p = rec.positions.astype(np.float64)
    n = rec.normals.astype(np.float64)
    if isinstance(light, ws.DirectionalLight):
        return n @ -np.asarray(light.direction) > 0.0
    c = np.asarray(light.position if isinstance(light, ws.PointLight) else light.center, dtype=np.float64)
    to_light = c - p
    mask = np.sum(n * to_light, axis=1) > 0.0
    if isinstance(light, ws.SpotLight):
        cos = (-to_light @ np.asarray(light.direction)) / np.linalg.norm(to_light, axis=1)
        mask &= cos > np.cos(np.radians(light.cone_angle_deg))
    if getattr(light, "is_planar", False):
        mask &= (-to_light) @ np.asarray(light.normal) > 0.0
    return mask


def _errors(vis, ref, penumbra, mask):
    d = (vis.astype(np.float64) - ref)[mask]
    pen = penumbra[mask]
    return {"mismatch_rate": float(np.mean(np.abs(d) > 1e-6)) if len(d) else 0.0,
            "rmse": float(np.sqrt(np.mean(d * d))) if len(d) else 0.0,
            "penumbra_rmse": float(np.sqrt(np.mean(d[pen] ** 2))) if pen.any() else 0.0,
            "penumbra_receivers": int(pen.sum()), "lit_receivers": int(mask.sum())}


def _run(method, bs, rec, light, knob, args):
    samples = knob.get("samples", 1)
    cfg = _config(method, knob)

    def call():
        return ws.shadows(bs.scene, rec, light, method=method, samples=samples, seed=0, config=cfg,
                          threads=args.threads)

    first = call()
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        res = call()
        times.append(time.perf_counter() - t0)
    tracemalloc.start()
    call()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return res, float(np.median(times)), float(first.timings.get("compile", 0.0)), peak


def bench_scene(bs, size, args, emit):
    rec = ws.receivers_from_camera(bs.scene, bs.camera, size, size)
    methods = [m for m in ws.available_methods() if m != "auto"]
    for kind, light in (("hard", bs.hard), ("soft", bs.soft)):
        if kind == "hard":
            ref = ws.shadows(bs.scene, rec, light, method="raycast", threads=args.threads).visibility
            penumbra = _boundary(rec, ref)
        else:
            ref = ws.shadows(bs.scene, rec, light, method="raycast", samples=args.ref_samples, seed=1,
                             threads=args.threads).visibility
            penumbra = (ref > 0.0) & (ref < 1.0)
        mask = _emitted(rec, light)
        base = {"scene": bs.name, "copies": bs.copies, "triangles": bs.scene.num_triangles, "size": size,
                "receivers": len(rec), "kind": kind, "light": type(light).__name__,
                "reference": "raycast" if kind == "hard" else f"raycast M={args.ref_samples} seed 1"}
        for method in methods:
            for label, knob in _knobs(method, kind, args):
                row = {**base, "method": method, "knob": label, **knob}
                try:
                    res, sec, compile_s, peak = _run(method, bs, rec, light, knob, args)
                except (ValueError, ImportError, RuntimeError) as exc:
                    emit({**row, "skipped": " ".join(str(exc).split())})
                    continue
                emit({**row, "seconds": sec, "compile_seconds": compile_s, "peak_python_bytes": peak,
                      **_errors(res.visibility, ref, penumbra, mask)})


def _versions():
    """Installed versions of the packages the methods run on."""
    from importlib import metadata

    out = {}
    for name in ("warp-lang", "numpy", "usd-core", "embreex", "pyrender", "PyOpenGL"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", nargs="*", default=list(scenes.NAMES))
    parser.add_argument("--sizes", type=int, nargs="*", default=[128, 256])
    parser.add_argument("--copies", type=int, nargs="*", default=[2], help="scaled variants, at the first size")
    parser.add_argument("--samples", type=int, nargs="*", default=[4, 16, 64, 256])
    parser.add_argument("--ref-samples", type=int, default=1024)
    parser.add_argument("--resolutions", type=int, nargs="*", default=[256, 512, 1024, 2048, 4096, 8192])
    parser.add_argument("--biases", type=float, nargs="*", default=[0.1, 1.0, 10.0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--stage", action="append", default=[], help="also a USD stage of your own (repeatable)")
    parser.add_argument("--quick", action="store_true",
                        help="64^2, M = 4 and 16 (reference 64), shadow maps 256^2 and 1024^2, one repeat")
    parser.add_argument("--out", default=str(ROOT / "bench" / "out" / "run.jsonl"))
    args = parser.parse_args(argv)
    if args.quick:
        args.sizes, args.samples, args.ref_samples, args.repeats = [64], [4, 16], 64, 1
        args.resolutions, args.biases = [256, 1024], [1.0, 10.0]
    if args.stage and "--scenes" not in (argv if argv is not None else sys.argv[1:]):
        args.scenes = []  # only the given stages unless scenes are named too
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    common = {**provenance("run", args.repeats), "numpy": np.__version__, "warpshadow": ws.__version__,
              "threads": args.threads, "versions": _versions()}
    rows = []
    with out.open("a") as f:
        emit = emitter(f, common, rows, lambda r: (
            f"{r['scene']:10s} {r['size']:4d} {r['kind']:4s} {r['method']:9s} {r['knob']:18s} "
            + (f"skipped: {r['skipped'][:60]}" if "skipped" in r else
               f"{r['seconds'] * 1e3:9.1f} ms  rmse {r['rmse']:.5f}  penumbra {r['penumbra_rmse']:.5f}  "
               f"mismatch {r['mismatch_rate']:.4f}")))
        for name in args.scenes:
            bs = scenes.load(name)
            for size in args.sizes:
                bench_scene(bs, size, args, emit)
            for k in args.copies:
                bench_scene(scenes.load(name, k), args.sizes[0], args, emit)
        for path in args.stage:
            bs = scenes.from_stage(path)
            for size in args.sizes:
                bench_scene(bs, size, args, emit)
    print(f"appended {len(rows)} rows to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
