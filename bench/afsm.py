"""AFSM against ``raycast`` and Embree on hard shadows: time, mismatches, and growth, as JSON lines.

Receivers are the camera's pixels at square sizes (``--sizes``, default 256, 512 and 1024 pixels a
side; only pixels that see geometry become receivers). Lights: ``tree.usda``'s ``/World/Sun``
(directional) and ``/World/Lamp`` (point), and for ``city.usda`` a point light at the centre of its
``/World/SkyDisk``; ``soup`` (``bench/crowded.py``) is 20k small triangles crowding a ground grid of
``size x size`` receivers under a point light. Each configuration runs ``--repeats`` times after a
warm-up (compile or cache load, casters' structures), the engines' calls interleaved (one call of
each in turn, so that the Embree / AFSM ratio is taken over the same stretch of time: this shared
machine's one-thread speed swings by up to 2x within seconds), and the medians of wall and CPU time
are reported, with 1 and 2 threads, and ``probe_seconds``, the median time of a fixed pure-Python
loop over the same stretch (the machine's speed then: compare rows by it before blaming the code).

Mismatches are counted against ``raycast``, the exact reference: receivers whose visibility
differs. Embree runs ``rtcOccluded`` through embreex on the same rays (receiver to the light, or
towards a directional light with no far limit); it has its own triangle test, so grazing rays may
differ. Its two-thread figure splits the rays over a thread pool, as in ``bench/raycast.py``.

Growth: AFSM's time against receivers is the sizes above; against triangles, each scene's
triangles are copied ``k`` times (``--copies``, default 1, 2, 4), copy ``j`` moved by
``j * 1e-4 * scene.scale`` so that the copies stay in place, and receivers re-found on the copied
scene at ``--growth-size`` pixels a side.

Every AFSM row holds its counters and each stage's median time over the repeats (``result.timings``, wall
seconds), and the most mismatches of any repeat. Output: JSON lines appended to ``--out`` and
a printed table.

Run:  python bench/afsm.py [--sizes 256 512 1024 --repeats 5 --scenes tree city --out bench/out/afsm.jsonl]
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
from warpshadow.afsm import afsm  # noqa: E402
from warpshadow.raycast import raycast  # noqa: E402

import crowded  # noqa: E402
import scenes  # noqa: E402
from common import embree_available, embree_tracer, emitter, provenance  # noqa: E402

SCENES = ("tree", "city", "soup")
THREADS = (1, 2)


def _lights(name, scene):
    """[(label, hard light)] the benchmark shadows each scene with."""
    if name == "soup":
        return [("point", crowded.soup()[2])]
    if name == "city":
        return [("SkyDisk centre (point)", ws.PointLight(position=scene.lights["/World/SkyDisk"].center))]
    if name == "tree":
        return [("Sun (directional)", scene.lights["/World/Sun"]), ("Lamp (point)", scene.lights["/World/Lamp"])]
    out = []
    for path, light in scene.lights.items():
        if light.is_area:
            light = ws.PointLight(position=light.center)
        out.append((f"{path} ({type(light).__name__})", light))
    return out


def _copies(scene, k):
    """The scene's triangles ``k`` times (``bench/scenes.py``: copy ``j`` moved by ``j * 1e-4 * scale``)."""
    return scenes.copies(scene, k)


def _rays(rec, light):
    s = light.hard_sample()[0]
    origins = np.ascontiguousarray(rec.positions, dtype=np.float32)
    if s[3] == 0.0:  # towards a light at infinity
        dirs = np.tile(s[:3], (len(rec), 1)).astype(np.float32)
        tfar = np.full(len(rec), np.inf, np.float32)
    else:
        dirs = (s[:3][None, :] - origins).astype(np.float32)
        tfar = np.ones(len(rec), np.float32)
    return origins, dirs, tfar


def _mismatches(vis, ref):
    return int(np.count_nonzero(vis != ref))


def _afsm_row(results):
    """Counters of the last call and each stage's median over the timed calls (wall seconds)."""
    stages = results[-1].timings
    return {"counters": {k: int(v) for k, v in results[-1].counters.items()},
            "timings": {k: float(np.median([r.timings.get(k, np.nan) for r in results])) for k in stages}}


def _receivers(name, scene, size):
    if name == "soup":  # a ground grid, size x size
        return crowded.ground_grid(size, 2.5)
    camera = scene.cameras.get("/World/Camera") or next(iter(scene.cameras.values()))
    return ws.receivers_from_camera(scene, camera, size, size)


def _probe():
    """Seconds of a fixed pure-Python loop: the machine's speed at this moment. On this shared
    machine one thread's speed swings by up to 2x within seconds (the loop alike), so a stage that
    looks slower in one row than in another may be the machine, not the code."""
    t0 = time.perf_counter()
    s = 0
    for i in range(100_000):
        s += i
    return time.perf_counter() - t0


def _interleaved(fns, repeats):
    """Each of ``fns`` (name -> callable) called once to warm up, then ``repeats`` rounds calling
    each in turn, so that every engine's median is taken over the same stretch of time (the ratios
    between engines then hold when the machine's speed drifts); per name the median wall and CPU
    seconds and every timed call's result, and the median machine probe (:func:`_probe`)."""
    warm = {name: fn() for name, fn in fns.items()}
    wall = {name: [] for name in fns}
    cpu = {name: [] for name in fns}
    outs = {name: [] for name in fns}
    probes = []
    for _ in range(repeats):
        probes.append(_probe())
        for name, fn in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            outs[name].append(fn())
            wall[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
    return ({name: (float(np.median(wall[name])), float(np.median(cpu[name])), outs[name] or [warm[name]])
             for name in fns}, float(np.median(probes)))


def bench_light(name, scene, label, light, size, args, emit, *, kind, copies=1):
    """Rows for one scene, light and receiver size: raycast (the reference), AFSM, Embree, their
    calls interleaved per thread count (:func:`_interleaved`)."""
    rec = _receivers(name, scene, size)
    base = {"scene": name, "light": label, "kind": kind, "size": size, "receivers": len(rec),
            "triangles": scene.num_triangles, "copies": copies}
    ref = raycast(scene, rec, light, threads=THREADS[-1]).visibility
    origins, dirs, tfar = _rays(rec, light)
    for threads in THREADS:
        fns = {"raycast": lambda t=threads: raycast(scene, rec, light, threads=t),
               "afsm": lambda t=threads: afsm(scene, rec, light, threads=t)}
        if kind == "compare" and args.embree:
            fns["embree"] = embree_tracer(scene, origins, dirs, tfar, threads)
        times, probe = _interleaved(fns, args.repeats)
        for engine, (sec, cpu, runs) in times.items():
            if engine == "raycast":
                row = {"mismatches": max(_mismatches(r.visibility, ref) for r in runs)}
            elif engine == "afsm":
                row = {"mismatches": max(_mismatches(r.visibility, ref) for r in runs), **_afsm_row(runs)}
            else:
                hit = np.asarray(runs[-1])
                blocked = hit if hit.dtype == bool else hit != -1
                row = {"mismatches": int(np.count_nonzero(blocked != (ref < 1.0)))}
            emit({**base, "engine": engine, "threads": threads, "seconds": sec, "cpu_seconds": cpu,
                  "probe_seconds": probe, "mreceivers_per_s": len(rec) / sec / 1e6 if sec > 0 else float("nan"),
                  **row})


def _table(rows, field="seconds"):
    """The printed summary: one line per (kind, scene, light, size, copies), engines side by side,
    times ``field`` (wall or CPU seconds), and Embree's time over AFSM's per thread count."""
    keys = []
    cells = {}
    for r in rows:
        key = (r["kind"], r["scene"], r["light"], r["size"], r["copies"])
        if key not in cells:
            keys.append(key)
            cells[key] = {"receivers": r["receivers"], "triangles": r["triangles"]}
        cells[key][(r["engine"], r["threads"])] = r
    cols = [(e, t) for e in ("afsm", "raycast", "embree") for t in THREADS]
    head = (f"{'kind':12s} {'scene':6s} {'light':24s} {'size':>5s} {'receivers':>9s} {'triangles':>9s} "
            + " ".join(f"{e[:6] + ' ' + str(t) + 't':>10s}" for e, t in cols)
            + f" {'afsm mism':>9s} {'emb mism':>8s} {'pts tested':>11s}"
            + "".join(f" {'emb/afsm ' + str(t) + 't':>11s}" for t in THREADS))
    lines = [head, "-" * len(head)]
    for key in keys:
        c = cells[key]
        kind, scene, light, size, copies = key
        times = " ".join(f"{c[col][field] * 1e3:8.1f}ms" if col in c else f"{'-':>10s}" for col in cols)
        ratios = "".join(f" {c[('embree', t)][field] / c[('afsm', t)][field]:10.2f}x"
                         if ("embree", t) in c and ("afsm", t) in c else f" {'-':>11s}" for t in THREADS)
        am = max((c[(e, t)]["mismatches"] for e, t in cols if e == "afsm" and (e, t) in c), default=None)
        em = max((c[(e, t)]["mismatches"] for e, t in cols if e == "embree" and (e, t) in c), default=None)
        tested = c.get(("afsm", THREADS[0]), {}).get("counters", {}).get("afsm/points tested")
        label = kind if copies == 1 else f"{kind} x{copies}"
        lines.append(f"{label:12s} {scene:6s} {light:24s} {size:5d} {c['receivers']:9d} {c['triangles']:9d} {times}"
                     f" {am if am is not None else '-':>9} {em if em is not None else '-':>8}"
                     f" {tested if tested is not None else '-':>11}{ratios}")
    return "\n".join(lines)


def _growth(rows):
    """AFSM's and raycast's one-thread time per receiver count and per copy count."""
    lines = []
    for kind, var, what in (("compare", "size", "receivers"), ("triangles", "copies", "triangles")):
        groups = {}
        for r in rows:
            if r["kind"] == kind and r["engine"] in ("afsm", "raycast") and r["threads"] == THREADS[0]:
                groups.setdefault((r["scene"], r["light"], r["engine"]), []).append(r)
        for (scene, light, engine), rs in groups.items():
            if len(rs) < 2:
                continue
            rs.sort(key=lambda r: r[var])
            b = rs[0]
            steps = ", ".join(f"{r[what]} {r['seconds'] * 1e3:.1f} ms ({r[what] / b[what]:.2f}x, "
                              f"{r['seconds'] / b['seconds']:.2f}x time)" for r in rs)
            lines.append(f"{what:9s} {scene:6s} {light:24s} {engine:7s}: {steps}")
    return "\n".join(lines)


def _stages(rows):
    """AFSM's stage timings and main counters, one thread."""
    lines = []
    for r in rows:
        if r["engine"] == "afsm" and r["threads"] == THREADS[0]:
            t = ", ".join(f"{k} {v * 1e3:.1f}" for k, v in r["timings"].items())
            c = ", ".join(f"{k.removeprefix('afsm/')} {v}" for k, v in r["counters"].items())
            lines.append(f"{r['kind']:9s} x{r['copies']} {r['scene']:6s} {r['light']:24s} {r['size']:5d}: "
                         f"ms: {t}\n    {c}")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="*", default=[256, 512, 1024], help="square image sizes")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--scenes", nargs="*", default=list(SCENES))
    parser.add_argument("--copies", type=int, nargs="*", default=[1, 2, 4], help="triangle-growth copy counts")
    parser.add_argument("--growth-size", type=int, default=512, help="image size of the triangle-growth runs")
    parser.add_argument("--no-embree", dest="embree", action="store_false", help="skip Embree")
    parser.add_argument("--out", default=str(ROOT / "bench" / "out" / "afsm.jsonl"))
    args = parser.parse_args(argv)
    args.embree = args.embree and embree_available()
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    common = provenance("afsm", args.repeats)
    rows = []
    with out.open("a") as f:
        emit = emitter(f, common, rows, lambda r: (
            f"{r['kind']:9s} {r['scene']:6s} {r['light']:24s} {r['size']:5d} x{r['copies']} {r['engine']:8s} "
            f"{r['threads']} thr {r['seconds'] * 1e3:9.1f} ms  ({r['receivers']} receivers, {r['triangles']} "
            f"triangles)  mismatches {r['mismatches']}"))

        for name in args.scenes:
            scene = crowded.soup()[0] if name == "soup" else ws.load_usd(ROOT / "usd_scenes" / f"{name}.usda")
            for label, light in _lights(name, scene):
                for size in args.sizes:
                    bench_light(name, scene, label, light, size, args, emit, kind="compare")
                for k in args.copies:
                    bench_light(name, _copies(scene, k), label, light, args.growth_size, args, emit,
                                kind="triangles", copies=k)
    print()
    print("wall time:")
    print(_table(rows))
    print("CPU time (all threads of the process; with one thread the steadier figure on a shared machine):")
    print(_table(rows, "cpu_seconds"))
    print()
    print("AFSM and raycast time (one thread) against receivers and triangles:")
    print(_growth(rows))
    print()
    print("AFSM stages and counters (one thread):")
    print(_stages(rows))
    print(f"appended to {out}")


if __name__ == "__main__":
    sys.exit(main())
