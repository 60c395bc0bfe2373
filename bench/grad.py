"""Occluder gradients of soft shadows: their cost against the visibility's, as JSON lines.

Scenes: a smooth occluder (an icosphere, ``--subdivisions`` 2 and 4: 320 and 5,120 triangles)
over a ground, under a 1.2 x 1.2 RectLight, receivers on a ``--size`` square grid of the ground
(normals up); and ``cornell.usda`` (its RectLight) with receivers at its camera's pixels. For each,
with 1 and 2 threads, medians of ``--repeats`` runs after a warm-up of:

- ``visibility``: ``ws.shadows`` with ``raycast`` and with ``ssv`` at ``--samples`` light samples;
- ``gradient``: ``visibility_vjp(..., method=None)``, the boundary term alone, with all receivers
  weighted 1 (``--edge-samples`` strata per projected silhouette edge);
- ``shading``: forward and backward of ``DirectLighting(geometry_grad=True)`` on a tape, given the
  visibility.

Where ``mitsuba`` is installed (``pip install -e '.[mitsuba]'``), the icosphere scenes are also
rendered by Mitsuba 3's ``prb_projective`` (projective-sampling visibility gradients,
``llvm_ad_rgb``): a wide pinhole camera below the occluder looking down sees only the ground,
so the image's sum is ``albedo / pi`` times the summed irradiance of its pixels' ground points;
its derivative in the occluder's translation is compared with ours from ``DirectLighting``
(the same points: the pixels' centres) and its time with ours.

Run:  python bench/grad.py [--size 64 --samples 256 --repeats 3 --out bench/out/grad.jsonl]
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
from warpshadow.shading import DirectLighting  # noqa: E402

from common import emitter, median_time, provenance  # noqa: E402

THREADS = (1, 2)
LIGHT = ws.RectLight(center=(0.3, 0.2, 3.0), normal=(0, 0, -1), u_axis=(1, 0, 0), width=1.2, height=1.2)
SPHERE_CENTER, SPHERE_RADIUS, GROUND = np.array([0.0, 0.0, 1.3]), 0.8, 3.0
#: The Mitsuba comparison: albedo of the ground, and a pinhole camera at height CAMERA_Z (below the
#: occluder), its field of view the ground square of half-side CAMERA_HALF.
ALBEDO, CAMERA_Z, CAMERA_HALF = 0.5, 0.45, 2.4


def _sphere_scene(subdivisions: int, size: int):
    sys.path.insert(0, str(ROOT / "tests"))
    from helpers import icosphere

    pts, idx = icosphere(subdivisions, radius=SPHERE_RADIUS, center=tuple(SPHERE_CENTER))
    xs = (np.arange(size) + 0.5) / size * 2 * GROUND - GROUND
    xy = np.stack(np.meshgrid(xs, xs), -1).reshape(-1, 2)
    rec = ws.Receivers.from_points(np.column_stack([xy, np.zeros(len(xy))]), np.tile([0.0, 0.0, 1.0], (len(xy), 1)))
    return ws.Scene.from_arrays(pts, idx), rec, LIGHT


def _shade_grad(scene, rec, light, res, threads, edge_samples):
    shade = DirectLighting(rec, light, res, requires_grad=True, scene=scene, geometry_grad=True,
                           edge_samples=edge_samples, threads=threads)
    tape = wp.Tape()
    with tape:
        shade.evaluate()
    tape.backward(grads={shade.irradiance: wp.ones(len(rec), dtype=wp.vec3)})
    return shade


def bench_scene(name, scene, rec, light, args, emit):
    for threads in THREADS:
        row = {"scene": name, "triangles": scene.num_triangles, "receivers": len(rec), "samples": args.samples,
               "edge_samples": args.edge_samples, "threads": threads}
        for method in ("raycast", "ssv"):
            t, res = median_time(lambda: ws.shadows(scene, rec, light, method=method, samples=args.samples,
                                                    threads=threads), args.repeats)
            row[f"{method} s"] = t
        row["penumbra receivers"] = int(np.count_nonzero((res.visibility > 0) & (res.visibility < 1)))
        ones = np.ones(len(rec))
        t, g = median_time(lambda: ws.visibility_vjp(scene, rec, light, ones, method=None, threads=threads,
                                                     edge_samples=args.edge_samples), args.repeats)
        row["gradient s"] = t
        row["gradient / raycast"] = t / row["raycast s"]
        row["gradient / ssv"] = t / row["ssv s"]
        row["silhouette edges"] = g.counters["grad/silhouette edges"]
        row["boundary samples"] = g.counters["grad/boundary samples"]
        t, _ = median_time(lambda: _shade_grad(scene, rec, light, res, threads, args.edge_samples),
                           args.repeats)
        row["shading fwd+bwd s"] = t
        emit(row)


def _mitsuba_gradient(sub: int, size: int, spp: int, repeats: int) -> dict:
    """In a child process (a failing LLVM backend aborts it): Mitsuba 3's ``prb_projective``
    derivative of the ground image's red sum in the occluder's translation, and its median time."""
    import drjit as dr
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    scene, _, light = _sphere_scene(sub, 4)
    pts, idx = scene.points, scene.indices
    tf = mi.ScalarTransform4f
    mesh = mi.Mesh("sphere", len(pts), len(idx), has_vertex_normals=False)
    mp = mi.traverse(mesh)
    mp["vertex_positions"] = dr.ravel(mi.Point3f(pts[:, 0], pts[:, 1], pts[:, 2]))
    mp["faces"] = dr.ravel(mi.Vector3u(idx[:, 0], idx[:, 1], idx[:, 2]))
    mp.update()
    half = CAMERA_HALF
    cx, cy, cz = light.center
    mscene = mi.load_dict({
        "type": "scene",
        # between the ground and the occluder it sees only the ground; parallel to the ground, its
        # pixel centres land on a uniform grid there (prb_projective takes perspective cameras only)
        "sensor": {"type": "perspective", "fov": float(np.degrees(2.0 * np.arctan(half / CAMERA_Z))),
                   "to_world": tf().look_at(origin=[0, 0, CAMERA_Z], target=[0, 0, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "box"},
                            "pixel_format": "rgb"}},
        "ground": {"type": "rectangle", "to_world": tf().scale([GROUND, GROUND, 1]),
                   "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": ALBEDO}}},
        "sphere": mesh,
        "light": {"type": "rectangle", "to_world": tf().translate([cx, cy, cz]) @ tf().rotate([1, 0, 0], 180)
                  @ tf().scale([light.width / 2, light.height / 2, 1]),
                  "emitter": {"type": "area", "radiance": {"type": "rgb", "value": light.intensity}}}})
    params = mi.traverse(mscene)
    base = mi.Point3f(pts[:, 0], pts[:, 1], pts[:, 2])
    integrator = mi.load_dict({"type": "prb_projective", "max_depth": 2})  # direct lighting only

    def run():
        t = mi.Vector3f(0.0, 0.0, 0.0)
        dr.enable_grad(t)
        params["sphere.vertex_positions"] = dr.ravel(base + t)
        params.update()
        img = mi.render(mscene, params, spp=spp, seed=1, integrator=integrator)
        dr.backward(dr.sum(img[:, :, 0].array))  # .array: Dr.Jit 0.4 and 1.x alike
        return [float(dr.grad(t)[k][0]) for k in range(3)]

    t, g = median_time(run, repeats)
    return {"mitsuba s": t, "mitsuba grad": g}


def _mitsuba_rows(args, emit):
    """Mitsuba's gradient against ours on the same ground points (the pixels' centres)."""
    import importlib.util
    import json
    import subprocess

    if importlib.util.find_spec("mitsuba") is None:
        print("mitsuba is not installed (pip install -e '.[mitsuba]'); skipping the comparison", file=sys.stderr)
        return
    for sub in args.mitsuba_subdivisions:
        scene, _, light = _sphere_scene(sub, 4)
        xs = (np.arange(args.size) + 0.5) / args.size * 2 * CAMERA_HALF - CAMERA_HALF
        xy = np.stack(np.meshgrid(xs, xs), -1).reshape(-1, 2)
        rec = ws.Receivers.from_points(np.column_stack([xy, np.zeros(len(xy))]),
                                       np.tile([0.0, 0.0, 1.0], (len(xy), 1)))
        res = ws.shadows(scene, rec, light, method="raycast", samples=args.samples)

        def ours():
            shade = DirectLighting(rec, light, res, requires_grad=True, scene=scene, geometry_grad=True,
                                   edge_samples=args.edge_samples, threads=2)
            tape = wp.Tape()
            with tape:
                shade.evaluate()
            adj = np.zeros((len(rec), 3), np.float32)
            adj[:, 0] = ALBEDO / np.pi  # the image is albedo / pi times the irradiance
            tape.backward(grads={shade.irradiance: wp.array(adj, dtype=wp.vec3)})
            return shade.points.grad.numpy().astype(np.float64).sum(axis=0)

        t_w, g_w = median_time(ours, args.repeats)
        for spp in args.mitsuba_spp:
            row = {"scene": f"sphere{sub} vs mitsuba", "triangles": scene.num_triangles, "receivers": len(rec),
                   "samples": args.samples, "edge_samples": args.edge_samples, "threads": 2, "mitsuba spp": spp,
                   "warpshadow grad": g_w.tolist(), "warpshadow fwd+bwd s": t_w}
            code = (f"import sys, json; sys.path.insert(0, {str(ROOT / 'bench')!r}); import grad; "
                    f"print('ROW', json.dumps(grad._mitsuba_gradient({sub}, {args.size}, {spp}, {args.repeats})))")
            proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
            found = [ln.split("ROW ", 1)[1] for ln in proc.stdout.splitlines() if "ROW " in ln]  # after colour codes
            if proc.returncode == 0 and found:
                row.update(json.loads(found[-1]))
                g_m = np.asarray(row["mitsuba grad"])
                row["relative difference"] = float(np.linalg.norm(g_m - g_w) / np.linalg.norm(g_w))
            else:  # e.g. Dr.Jit's LLVM backend aborting: say why, keep our side
                tail = [ln for ln in (proc.stderr + proc.stdout).splitlines() if "ERROR" in ln or "Error" in ln]
                row["mitsuba error"] = (tail[0] if tail else f"exit code {proc.returncode}")[:200]
            emit(row)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="occluder gradients of soft shadows: cost and Mitsuba comparison")
    ap.add_argument("--size", type=int, default=64, help="receivers per side (sphere scenes), pixels (Cornell)")
    ap.add_argument("--samples", type=int, default=256)
    ap.add_argument("--edge-samples", type=int, default=16)
    ap.add_argument("--subdivisions", type=int, nargs="+", default=[2, 4])
    ap.add_argument("--mitsuba-spp", type=int, nargs="+", default=[64, 256])
    ap.add_argument("--mitsuba-subdivisions", type=int, nargs="+", default=[2])
    ap.add_argument("--no-cornell", action="store_true")
    ap.add_argument("--no-mitsuba", action="store_true")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "bench" / "out" / "grad.jsonl"))
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows: list = []
    with open(out, "w") as f:
        emit = emitter(f, provenance("grad", args.repeats), rows, lambda r: "  ".join(
            f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in r.items()
            if k not in ("bench", "machine", "cores", "warp", "commit", "repeats", "time")))
        for sub in args.subdivisions:
            bench_scene(f"sphere{sub}", *_sphere_scene(sub, args.size), args, emit)
        if not args.no_cornell:
            scene = ws.load_usd(ROOT / "usd_scenes" / "cornell.usda")
            cam = next(iter(scene.cameras.values()))
            rec = ws.receivers_from_camera(scene, cam, args.size, args.size)
            light = next(v for v in scene.lights.values() if isinstance(v, ws.RectLight))
            bench_scene("cornell", scene, rec, light, args, emit)
        if not args.no_mitsuba:
            _mitsuba_rows(args, emit)
    print(f"wrote {len(rows)} rows to {out}", time.strftime("%H:%M:%S"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
