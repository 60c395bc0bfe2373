"""The ``warpshadow`` command: ``info`` about a USD stage, ``render`` its shadows to EXR + PNG, ``bake``
visibility and irradiance into a new layer over it.

Every error a user can cause (a bad path, an unknown prim, a method that does not exist, an
output that cannot be written) ends the command with exit status 2 and one line on stderr naming
what was given, no traceback, and nothing written.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

import numpy as np

from .scene import SceneError

__all__ = ["main"]

#: Methods whose work is shadow rays, so that rays per second say what was done.
RAY_METHODS = ("raycast", "raycast_oracle", "embree")


class UsageError(Exception):
    """A mistake in the command line; reported as one line."""


def _progress_bar(label: str):
    """``callback(done, total)`` drawing a tqdm bar on stderr (only on a terminal)."""
    from tqdm import tqdm

    state = {}

    def update(done: int, total: int) -> None:
        bar = state.get("bar")
        if bar is None:
            bar = state["bar"] = tqdm(total=total, desc=label, unit="receiver", unit_scale=True, leave=False,
                                      disable=None, file=sys.stderr, mininterval=0.2)
        bar.update(done - bar.n)
        if done >= total:
            bar.close()

    return update


def _load(path: str):
    from .usd import load_usd

    return load_usd(path)


def _pick(kind: str, items: dict, name: str | None):
    if not items:
        raise UsageError(f"the stage has no {kind}s" + (" (add one: --sky or --sun)" if kind == "light" else ""))
    if name is None:
        return next(iter(items.items()))
    if name not in items:
        raise UsageError(f"no {kind} {name!r} in the stage; it has: {', '.join(items)}")
    return name, items[name]


def _framing_camera(scene, aspect: float = 4.0 / 3.0, fov_y_deg: float = 45.0):
    """A camera from above and in front that frames every vertex of the scene: the distance is
    the least at which each vertex projects inside the view, both ways, with a 5% border."""
    from .camera import Camera

    pts = scene.points.astype(np.float64)
    lo, hi = scene.bounds
    centre = (lo + hi) / 2
    up = np.array([0.0, 0.0, 1.0]) if scene.up_axis == "Z" else np.array([0.0, 1.0, 0.0])
    side = np.array([0.0, -1.0, 0.0]) if scene.up_axis == "Z" else np.array([0.0, 0.0, 1.0])
    back = 0.8 * side + 0.6 * up  # from the target towards the eye
    right = np.cross(up, back)
    right /= np.linalg.norm(right)
    cam_up = np.cross(back, right)
    q = pts - centre
    x, y = q @ right, q @ cam_up
    centre = centre + right * (x.max() + x.min()) / 2 + cam_up * (y.max() + y.min()) / 2  # centre the view
    q = pts - centre
    ty = np.tan(np.radians(fov_y_deg) / 2) / 1.05
    tx = ty * aspect
    depth = q @ back  # towards the eye
    dist = float(np.max(np.maximum(np.abs(q @ right) / tx, np.abs(q @ cam_up) / ty) + depth))
    dist = max(dist, 1e-6 * max(float(np.linalg.norm(hi - lo)), 1.0))
    return Camera(position=centre + dist * back, target=centre, up=up, fov_y_deg=fov_y_deg, aspect=aspect)


def _check_folder(folder: str) -> None:
    """Refuse an output folder that cannot be made or written, before any work."""
    path = pathlib.Path(folder)
    if path.exists() and not path.is_dir():
        raise UsageError(f"--out {folder}: is a file, not a folder")
    parent = path.absolute()
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise UsageError(f"--out {folder}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UsageError(f"--out {folder}: no permission to write in {parent}")


def _sun_arg(text: str, up_axis: str):
    from .bake import sun_light

    parts = text.split(",")
    try:
        values = [float(x) for x in parts]
    except ValueError:
        values = []
    if len(values) not in (2, 3) or not all(np.isfinite(values)):
        raise UsageError(f"--sun must be AZIMUTH,ELEVATION[,ANGLE] in degrees, got {text!r}")
    try:
        return sun_light(*values, up_axis=up_axis)
    except ValueError as exc:
        raise UsageError(f"--sun {text}: {exc}") from None


def _added_lights(args, up_axis: str) -> dict:
    """``{name: Light}`` from ``--sky`` and ``--sun``."""
    from .bake import sky_light

    added = {}
    if args.sky is not None:
        if not (np.isfinite(args.sky) and args.sky > 0):
            raise UsageError(f"--sky intensity must be a positive number, got {args.sky!r}")
        added["Sky"] = sky_light(args.sky)
    if args.sun is not None:
        added["Sun"] = _sun_arg(args.sun, up_axis)
    return added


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
    from . import receivers_from_camera
    from .io.exr import write_visibility

    _check_positive(args)
    _check_folder(args.out)
    scene = _load(args.stage)
    added = _added_lights(args, scene.up_axis)
    if len(added) > 1:
        raise UsageError("render draws one light: give --sky or --sun, not both")
    if added and args.light:
        raise UsageError(f"--light {args.light} and --{next(iter(added)).lower()}: give one light")
    if added:
        name, light = next(iter(added.items()))
        light_path = f"/WarpshadowLights/{name}"
    else:
        light_path, light = _pick("light", scene.lights, args.light)
    if scene.cameras or args.camera:
        cam_path, camera = _pick("camera", scene.cameras, args.camera)
    else:
        aspect = args.width / args.height if args.height else 4.0 / 3.0
        cam_path, camera = "(framing)", _framing_camera(scene, aspect)
    height = args.height if args.height is not None else camera.image_height(args.width)
    start = time.perf_counter()
    rec = receivers_from_camera(scene, camera, args.width, height)
    result, visibility = _linked_shadows(args, scene, rec, light_path, light, linked=not added)
    elapsed = time.perf_counter() - start
    stem = args.name or f"{light_path.strip('/').replace('/', '_') or 'light'}_{args.method}"
    attributes = {"warpshadow:light": light_path, "warpshadow:camera": cam_path, "warpshadow:method": result.method,
                  "warpshadow:samples": str(result.num_samples), "warpshadow:stage": str(args.stage)}
    exr, png = write_visibility(args.out, stem, rec.image(visibility), attributes=attributes)
    if args.method == "spsv":
        for path in _spsv_work_images(scene, camera, light, rec, args, stem):
            print(f"wrote {path}")
    print(f"wrote {exr} and {png}")
    if len(rec) and not np.any(result.visibility > 0):
        print(f"warpshadow: warning: no receiver sees {light_path}; is the light inside geometry?", file=sys.stderr)
    print(_render_summary(result, rec, elapsed, visibility))
    return 0


def _linked_shadows(args, scene, rec, light_path, light, *, linked: bool):
    """``(result, visibility)`` with the stage light's shadow and light links applied, as the bake
    applies them (:func:`warpshadow.bake.light_values`): pixels the light does not light are 0."""
    from .bake import light_values
    from .usd import LightLinks, light_links

    links = light_links(args.stage, scene, light_path) if linked else LightLinks(casters=None, receivers=None)
    result, visibility, _ = light_values(scene, rec, light, links, scene.tri_prim[rec.triangle], method=args.method,
                                         samples=args.samples, seed=args.seed, threads=args.threads,
                                         progress=_progress_bar(args.method))
    return result, visibility


def _render_summary(result, rec, elapsed: float, visibility) -> str:
    """What was done and how fast: shadow rays per second of tracing only for the ray casters."""
    compiled = result.timings.get("compile", 0.0)
    first = f" (of which {compiled:.2f} s compiling kernels, once)" if compiled >= 0.5 else ""
    mean = float(np.mean(visibility)) if len(rec) else 1.0
    line = (f"{result.method}: {elapsed:.2f} s{first}, {len(rec)} receivers, {result.num_samples} samples, "
            f"mean visibility {mean:.4f}")
    rays = next((v for k, v in result.counters.items() if k.endswith("/shadow rays")), None)
    trace = result.timings.get("trace")
    if result.method in RAY_METHODS and rays and trace:
        line += f"; {rays:,} shadow rays in {trace:.4g} s of tracing, {rays / trace / 1e6:.4g} M rays/s"
    return line


def _check_positive(args) -> None:
    for name in ("samples", "width", "height", "threads", "texels"):
        value = getattr(args, name, None)
        if value is not None and value < 1:
            raise UsageError(f"--{name} must be at least 1, got {value}")


def _spsv_work_images(scene, camera, light, rec, args, stem):
    """False-colour PNGs of each shadow-volume mode's per-pixel stencil work, on one scale."""
    from .io.exr import write_png
    from .spsv.render import false_colour, render_modes

    h, w = rec.shape
    # one shared setup (depth, volumes, binning, guard), then a stencil pass per mode
    images = render_modes(scene, camera, light, width=w, height=h, receivers=rec, threads=args.threads)
    top = max(float(img.work.max(initial=0)) for img in images.values())
    paths = []
    for m, img in images.items():
        c = img.report.counts
        paths.append(write_png(pathlib.Path(args.out) / f"{stem}_work_{m.replace('+', '_')}.png",
                               false_colour(img.work, top or 1.0)))
        print(f"spsv {m}: {c['stencil_updates']} stencil updates, {c['pixels']} pixels processed, "
              f"{img.report.cycles:.0f} modelled cycles")
    return paths


class _HelpFormatter(argparse.HelpFormatter):
    """Every option's default in its help: the value, or the help's own words for it."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "(default" in text or action.default is argparse.SUPPRESS or not action.option_strings \
                or action.default is None or isinstance(action, argparse._HelpAction):
            return text
        return f"{text} (default: {action.default})"


def build_parser() -> argparse.ArgumentParser:
    from .select import available_methods

    methods = available_methods()
    fmt = _HelpFormatter
    parser = argparse.ArgumentParser(prog="warpshadow", formatter_class=fmt,
                                     description="Exact and physically-based shadows of USD stages. Commands: "
                                                 "info, render, bake; 'warpshadow COMMAND --help' for each.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="{info,render,bake}")
    info = sub.add_parser("info", formatter_class=fmt, help="meshes, triangles, lights, cameras and bounds of a stage",
                          description="Meshes, triangles, lights, cameras and bounds of a USD stage.")
    info.add_argument("stage", help="a .usd/.usda/.usdc/.usdz stage")
    info.add_argument("--json", action="store_true", help="print the summary as JSON (default: text)")
    info.set_defaults(func=cmd_info)

    render = sub.add_parser("render", formatter_class=fmt, help="shadow visibility at a camera's pixels, EXR + PNG",
                            description="Shadow visibility of one light at a camera's pixels, as EXR + PNG.")
    render.add_argument("stage", help="a .usd/.usda/.usdc/.usdz stage")
    render.add_argument("--out", required=True, help="output folder, created if missing (required)")
    render.add_argument("--camera", help="camera prim path (default: the stage's first camera, else a camera "
                                         "framing the whole geometry)")
    render.add_argument("--light", help="light prim path (default: the stage's first light)")
    _light_options(render, "the light drawn instead of the stage's")
    render.add_argument("--method", default="raycast", choices=methods, help="shadow method")
    _common_options(render)
    render.add_argument("--width", type=int, default=512, help="image width [pixels]")
    render.add_argument("--height", type=int, default=None, help="image height [pixels] (default: from the "
                                                                 "camera's aspect)")
    render.add_argument("--name", help="output file stem (default: <light>_<method>)")
    render.set_defaults(func=cmd_render)

    bake = sub.add_parser("bake", formatter_class=fmt, help="per-vertex visibility and irradiance into a new layer",
                          description="Per-vertex visibility and irradiance of every light, written into a new "
                                      "layer that sublayers the untouched stage.")
    bake.add_argument("stage", help="a .usd/.usda/.usdc/.usdz stage")
    bake.add_argument("--out", required=True,
                      help="the baked layer (.usda/.usd/.usdc); it sublayers the stage (required)")
    bake.add_argument("--light", action="append",
                      help="light prim path, repeatable (default: every light, and those --sky and --sun add)")
    _light_options(bake, "added to the stage's lights and authored into the baked layer")
    bake.add_argument("--method", default="auto", choices=[m for m in methods if m != "spsv"], help="shadow method")
    _common_options(bake)
    bake.add_argument("--frames", help="A:B, bake every time code from A to B as time samples (default: one bake "
                                       "at the default time)")
    bake.add_argument("--texels", type=int, default=None,
                      help="N: also an N x N EXR lightmap of meshes with st (default: none)")
    bake.add_argument("--dask", metavar="local:N|ADDRESS",
                      help="run the work items on a Dask cluster: local:N starts N worker processes here, "
                           "an address (tcp://host:8786) uses a running scheduler (default: this process)")
    bake.add_argument("--dask-timeout", type=float, default=10.0, help="seconds to wait for the scheduler")
    bake.add_argument("--item-rays", type=int, default=None,
                      help="shadow rays (receivers x samples) per work item (default 4194304)")
    bake.set_defaults(func=cmd_bake)
    return parser


def _light_options(parser, what: str) -> None:
    parser.add_argument("--sky", type=float, nargs="?", const=1.0, default=None, metavar="INTENSITY",
                        help=f"a uniform white dome of radiance INTENSITY (1 if omitted), {what} (default: none)")
    parser.add_argument("--sun", metavar="AZ,EL[,ANGLE]",
                        help="a distant light, degrees: elevation above the horizon, azimuth counter-clockwise "
                             "about the stage's up axis from +X, angular diameter (0.53 if omitted; 0 is hard); "
                             f"{what}; write --sun=-30,45 for a negative azimuth (default: none)")


def _common_options(parser) -> None:
    parser.add_argument("--samples", type=int, default=64, help="light samples M for soft lights (area, dome, sun)")
    parser.add_argument("--seed", type=int, default=0, help="light sample set")
    parser.add_argument("--threads", type=int, default=None, help="CPU threads (default: all cores)")


def cmd_bake(args) -> int:
    from .bake import bake, check_output

    _check_positive(args)
    frames = None
    if args.frames:
        try:
            a, b = (int(x) for x in args.frames.split(":"))
        except ValueError:
            raise UsageError(f"--frames must be A:B with integers, got {args.frames!r}") from None
        frames = (a, b)
    check_output(pathlib.Path(args.out), pathlib.Path(args.stage))  # before any work; names the path given
    up = _load(args.stage).up_axis if args.sun is not None else "Y"
    kwargs = dict(lights=args.light, add_lights=_added_lights(args, up), method=args.method, samples=args.samples,
                  seed=args.seed, frames=frames, texels=args.texels, threads=args.threads, progress=_progress_bar,
                  item_rays=args.item_rays)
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
    except (SceneError, UsageError, ValueError, ImportError, GLContextError) as exc:
        print(f"warpshadow: error: {' '.join(str(exc).split())}", file=sys.stderr)  # one line
        return 2
    except OSError as exc:  # a file the user named could not be read or written: name it
        what = exc.filename or ""
        print(f"warpshadow: error: {what}{': ' if what else ''}{exc.strerror or exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
