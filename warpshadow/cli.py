"""The ``warpshadow`` command: ``info`` about a USD stage and ``render`` its shadows to EXR + PNG.

Errors a user can cause (a bad path, an unknown prim, a method that does not exist) end the
command with exit status 2 and one line on stderr, no traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
import time

import numpy as np

from .scene import SceneError

__all__ = ["main"]


class UsageError(Exception):
    """A mistake in the command line; reported as one line."""


def _progress_printer(label: str, stream=sys.stderr):
    """A one-line progress bar, drawn only on a terminal and only for runs longer than a second."""
    start = time.perf_counter()
    state = {"last": -1.0}

    def update(done: int, total: int) -> None:
        now = time.perf_counter() - start
        if not stream.isatty() or (now < 1.0 and done < total) or now - state["last"] < 0.1 and done < total:
            return
        state["last"] = now
        frac = done / max(total, 1)
        bar = "#" * int(30 * frac)
        eta = now / frac - now if frac > 0 else float("nan")
        stream.write(f"\r{label} [{bar:<30}] {100 * frac:5.1f}%  {now:6.1f}s  eta {eta:5.1f}s")
        if done >= total:
            stream.write("\n")
        stream.flush()

    return update


def _load(path: str):
    from .usd import load_usd

    return load_usd(path)


def _pick(kind: str, items: dict, name: str | None):
    if not items:
        raise UsageError(f"the stage has no {kind}s")
    if name is None:
        return next(iter(items.items()))
    if name not in items:
        raise UsageError(f"no {kind} {name!r} in the stage; it has: {', '.join(items)}")
    return name, items[name]


def _framing_camera(scene):
    """A camera that sees the whole scene from above and in front, for stages without one."""
    from .camera import Camera

    lo, hi = scene.bounds
    centre, radius = (lo + hi) / 2, max(float(np.linalg.norm(hi - lo)) / 2, 1e-6)
    up = np.array([0.0, 0.0, 1.0]) if scene.up_axis == "Z" else np.array([0.0, 1.0, 0.0])
    side = np.array([0.0, -1.0, 0.0]) if scene.up_axis == "Z" else np.array([0.0, 0.0, 1.0])
    position = centre + radius * 2.4 * (0.8 * side + 0.6 * up)
    return Camera(position=position, target=centre, up=up, fov_y_deg=45.0)


def cmd_info(args) -> int:
    scene = _load(args.stage)
    info = scene.summary()
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"{args.stage}: {info['prims']} prims, {info['triangles']} triangles, {info['vertices']} vertices")
    lo, hi = info["bounds"]
    print(f"  bounds {np.round(lo, 4).tolist()} .. {np.round(hi, 4).tolist()}, "
          f"metersPerUnit {info['meters_per_unit']}, upAxis {info['up_axis']}")
    for path, light in scene.lights.items():
        shadow = "" if light.shadow else " (shadows disabled)"
        print(f"  light  {path}: {type(light).__name__}, intensity {light.intensity:g}{shadow}")
    for path in scene.cameras:
        print(f"  camera {path}")
    if info["translucent triangles"]:
        print(f"  {info['translucent triangles']} semi-transparent triangles")
    return 0


def cmd_render(args) -> int:
    from . import receivers_from_camera, shadows
    from .io.exr import write_visibility

    scene = _load(args.stage)
    light_path, light = _pick("light", scene.lights, args.light)
    if scene.cameras or args.camera:
        cam_path, camera = _pick("camera", scene.cameras, args.camera)
    else:
        cam_path, camera = "(framing)", _framing_camera(scene)
    height = args.height if args.height is not None else camera.image_height(args.width)
    if args.width < 1 or height < 1:
        raise UsageError("--width and --height must be positive")
    start = time.perf_counter()
    rec = receivers_from_camera(scene, camera, args.width, height)
    result = shadows(scene, rec, light, method=args.method, samples=args.samples, seed=args.seed,
                     threads=args.threads, progress=_progress_printer(f"{args.method}"))
    elapsed = time.perf_counter() - start
    stem = args.name or f"{light_path.strip('/').replace('/', '_') or 'light'}_{args.method}"
    attributes = {"warpshadow:light": light_path, "warpshadow:camera": cam_path, "warpshadow:method": result.method,
                  "warpshadow:samples": str(result.num_samples), "warpshadow:stage": str(args.stage)}
    exr, png = write_visibility(args.out, stem, rec.image(result.visibility), attributes=attributes)
    if args.method == "spsv":
        for path in _spsv_work_images(scene, camera, light, rec, args, stem):
            print(f"wrote {path}")
    rays = len(rec) * result.num_samples
    work = sum(seconds for stage, seconds in result.timings.items() if stage != "compile")
    rate = rays / work if work > 0 else math.nan
    print(f"wrote {exr} and {png}")
    if len(rec) and not np.any(result.visibility > 0):
        print(f"warpshadow: warning: no receiver sees {light_path}; is the light inside geometry?", file=sys.stderr)
    compiled = result.timings.get("compile", 0.0)
    first = f" (of which {compiled:.2f} s compiling kernels, once)" if compiled >= 0.5 else ""
    print(f"{result.method}: {elapsed:.2f} s{first}, {len(rec)} receivers, {result.num_samples} samples, "
          f"{rate / 1e6:.2f} M rays/s, mean visibility {float(np.mean(result.visibility)) if len(rec) else 1:.4f}")
    return 0


def _spsv_work_images(scene, camera, light, rec, args, stem):
    """False-colour PNGs of each shadow-volume mode's per-pixel stencil work, on one scale."""
    from .io.exr import write_png
    from .spsv import MODES, render
    from .spsv.render import false_colour

    h, w = rec.shape
    images = {m: render(scene, camera, light, width=w, height=h, mode=m, receivers=rec, threads=args.threads)
              for m in MODES}
    top = max(float(img.work.max(initial=0)) for img in images.values())
    paths = []
    for m, img in images.items():
        c = img.report.counts
        paths.append(write_png(pathlib.Path(args.out) / f"{stem}_work_{m.replace('+', '_')}.png",
                               false_colour(img.work, top or 1.0)))
        print(f"spsv {m}: {c['stencil_updates']} stencil updates, {c['pixels']} pixels processed, "
              f"{img.report.cycles:.0f} modelled cycles")
    return paths


def build_parser() -> argparse.ArgumentParser:
    from .select import available_methods

    parser = argparse.ArgumentParser(prog="warpshadow", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    info = sub.add_parser("info", help="meshes, triangles, lights, cameras and bounds of a USD stage")
    info.add_argument("stage")
    info.add_argument("--json", action="store_true", help="print the summary as JSON")
    info.set_defaults(func=cmd_info)
    render = sub.add_parser("render", help="shadow visibility at the camera's pixels, as EXR + PNG")
    render.add_argument("stage")
    render.add_argument("--camera", help="camera prim path (default: the stage's first camera)")
    render.add_argument("--light", help="light prim path (default: the stage's first light)")
    render.add_argument("--method", default="raycast", choices=available_methods())
    render.add_argument("--samples", type=int, default=64, help="light samples for area lights")
    render.add_argument("--seed", type=int, default=0)
    render.add_argument("--width", type=int, default=512)
    render.add_argument("--height", type=int, default=None, help="default: from the camera's aspect")
    render.add_argument("--threads", type=int, default=None, help="CPU threads (default: all cores)")
    render.add_argument("--name", help="output file stem (default: <light>_<method>)")
    render.add_argument("--out", required=True, help="output folder")
    render.set_defaults(func=cmd_render)
    bake = sub.add_parser("bake", help="per-vertex visibility and irradiance into a new layer over the stage")
    bake.add_argument("stage")
    bake.add_argument("--out", required=True, help="the baked layer (.usda/.usd/.usdc); it sublayers the stage")
    bake.add_argument("--light", action="append", help="light prim path (repeatable; default: every light)")
    bake.add_argument("--method", default="auto", choices=[m for m in available_methods() if m not in ("spsv",)])
    bake.add_argument("--samples", type=int, default=64, help="light samples for area lights")
    bake.add_argument("--seed", type=int, default=0)
    bake.add_argument("--frames", help="A:B, bake every time code from A to B as time samples")
    bake.add_argument("--texels", type=int, default=None, help="N: also an N x N EXR lightmap of meshes with st")
    bake.add_argument("--threads", type=int, default=None, help="CPU threads (default: all cores)")
    bake.add_argument("--dask", metavar="local:N|ADDRESS",
                      help="run the work items on a Dask cluster: local:N starts N worker processes here, "
                           "an address (tcp://host:8786) uses a running scheduler")
    bake.add_argument("--dask-timeout", type=float, default=10.0, help="seconds to wait for the scheduler")
    bake.add_argument("--item-rays", type=int, default=None,
                      help="shadow rays (receivers x samples) per work item (default 4194304)")
    bake.set_defaults(func=cmd_bake)
    return parser


def cmd_bake(args) -> int:
    from .bake import bake

    if args.samples < 1:
        raise UsageError("--samples must be at least 1")
    frames = None
    if args.frames:
        try:
            a, b = (int(x) for x in args.frames.split(":"))
        except ValueError:
            raise UsageError(f"--frames must be A:B with integers, got {args.frames!r}") from None
        frames = (a, b)
    kwargs = dict(lights=args.light, method=args.method, samples=args.samples, seed=args.seed, frames=frames,
                  texels=args.texels, threads=args.threads, progress=_progress_printer, item_rays=args.item_rays)
    summary = bake(args.stage, args.out, **kwargs) if not args.dask else _bake_on_dask(args, kwargs)
    for path, info in summary["lights"].items():
        print(f"{path}: {info['method']}, {info['seconds']:.2f} s" + (f" ({info['choice']})" if info["choice"] else ""))
    written = ", ".join(f"{n} {k}" for k, n in sorted(summary["written"].items()))
    stages = ", ".join(f"{k} {v:.2f} s" for k, v in summary["seconds"].items())
    print(f"wrote {args.out}: {summary['frames']} frame(s), {summary['receivers']} vertex receivers; "
          f"primvars on {written}; {stages}")
    if args.dask:
        moved = ", ".join(f"{k} {v / 1e6:.1f} MB" for k, v in summary["bytes moved"].items())
        print(f"{summary['items']} work items on {summary['workers']} Dask worker(s); moved {moved}")
    return 0


def _bake_on_dask(args, kwargs) -> dict:
    """The bake on a Dask cluster; a cluster that cannot run it is one line, like any usage error."""
    from .bake import bake
    from .distributed import ClusterError, connect

    try:
        with connect(args.dask, timeout=args.dask_timeout, threads=args.threads) as (client, threads):
            return bake(args.stage, args.out, client=client, **{**kwargs, "threads": threads})
    except ClusterError as exc:
        raise UsageError(str(exc)) from None


def _init_warp_quietly() -> None:
    """Initialise Warp without its banner, and without the CUDA-driver warning its native library
    writes straight to file descriptor 2 on machines with no GPU: stderr is for our messages."""
    import os

    import warp as wp

    wp.config.log_level = wp.LOG_ERROR
    wp.config.quiet = True
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            wp.init()
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def main(argv: list[str] | None = None) -> int:
    from .baselines.pyrender_sm import GLContextError

    _init_warp_quietly()
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (SceneError, UsageError, ValueError, FileNotFoundError, ImportError, GLContextError) as exc:
        print(f"warpshadow: error: {' '.join(str(exc).split())}", file=sys.stderr)  # one line
        return 2


if __name__ == "__main__":
    sys.exit(main())
