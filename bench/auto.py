"""``method="auto"`` against the fastest exact method on every row: its pick, its time with the
pilot included, the fastest method's time and the ratio, as JSON lines, a table and a chart.

Rows, each with its soft light (``--samples``, default 256) and a hard light:

- ``cornell``, ``tree``, ``city``: the ``usd_scenes/`` stages (``bench/scenes.py``'s lights) at
  the camera's pixels, ``--size`` a side (default 256);
- ``city vertices``: the city at its vertex receivers (what ``warpshadow bake`` computes);
- ``blobs``: 80 small closed icospheres (25,600 triangles) over a ground under a large rect light;
- ``bunny``: Warp's bundled bunny (``warp/examples/assets/bunny.usd``) on a ground quad;
- ``soup``: 3,000 random triangles over a ground under a 0.8 x 0.8 rect light;
- ``--big``: a million triangles of closed spheres over 64k ground receivers at M = 64.

Dense rows take receivers on a ground grid (``--grid`` a side, default 128). Every timed call runs
on a fresh copy of the scene (nothing cached from an earlier call, SSV's content-keyed cache
cleared too: a one-shot call such as a bake), after a warm-up that loads every kernel (compile
time is not counted). ``--repeats`` rounds (default 2) each time auto (its pick cache cleared,
pilot included) and then every exact method (soft: raycast, HPC, SSV; hard: raycast, AFSM, HPC);
each side's fastest round is reported (load only adds time; interleaved rounds see the same
drift), and auto once more with its pick cached. Each row checks auto's bits against raycast's.

Run:  python bench/auto.py [--rows cornell city ... --size 256 --samples 256 --repeats 2 --big]
      [--out bench/out/auto.jsonl]   (chart: bench/out/auto.png)
"""

from __future__ import annotations

import argparse
import copy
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
from warpshadow.pilot import AutoConfig, clear_cache  # noqa: E402
from warpshadow.ssv import cache as ssv_cache  # noqa: E402

import scenes  # noqa: E402
from common import emitter, provenance  # noqa: E402

SOFT = ("raycast", "hpc", "ssv")
HARD = ("raycast", "afsm", "hpc")
ROWS = ("cornell", "tree", "city", "city vertices", "blobs", "bunny", "soup")


def _helpers():
    sys.path.insert(0, str(ROOT / "tests"))
    import helpers

    return helpers


def _ground_grid(half, n, y=0.0):
    """``n x n`` receivers on the ground ``y`` over ``[-half, half]^2``, just above it."""
    u = (np.arange(n) + 0.5) / n * 2 * half - half
    x, z = np.meshgrid(u, u)
    pos = np.stack([x.ravel(), np.full(x.size, y + 1e-4 * half), z.ravel()], 1)
    return ws.Receivers.from_points(pos, np.tile([0.0, 1.0, 0.0], (len(pos), 1)))


def _dense(name, args):
    """(scene, receivers, soft light, hard light) of a dense row."""
    h = _helpers()
    ground = h.quad([(-4, 0, -4), (-4, 0, 4), (4, 0, 4), (4, 0, -4)])
    rng = np.random.default_rng(7)
    if name == "blobs":
        centers = np.stack([rng.uniform(-3, 3, 80), rng.uniform(0.6, 2.0, 80), rng.uniform(-3, 3, 80)], 1)
        parts = [h.icosphere(2, radius=0.25, center=tuple(c)) for c in centers]
        soft = ws.RectLight(center=(0.0, 5.0, 0.0), normal=(0, -1, 0), width=3.0, height=3.0)
    elif name == "soup":
        pts, idx = h.random_soup(rng, 3000, spread=2.0, size=0.2)
        parts = [(pts + np.array([0.0, 2.2, 0.0], np.float32), idx)]
        soft = ws.RectLight(center=(0.0, 5.0, 0.0), normal=(0, -1, 0), width=0.8, height=0.8)
    elif name == "bunny":
        from pxr import Usd, UsdGeom

        path = pathlib.Path(wp.__file__).parent / "examples" / "assets" / "bunny.usd"
        stage = Usd.Stage.Open(str(path))
        mesh = UsdGeom.Mesh(next(p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)))
        pts = np.asarray(mesh.GetPointsAttr().Get(), np.float64)
        idx = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), np.int32).reshape(-1, 3)
        pts = (pts - pts.mean(0)) / np.ptp(pts, 0).max() * 3.0
        pts[:, 1] -= pts[:, 1].min() - 0.05
        parts = [(pts.astype(np.float32), idx)]
        soft = ws.RectLight(center=(0.5, 5.0, 0.3), normal=(0, -1, 0), width=1.5, height=1.5)
    elif name == "million":
        per = h.icosphere(4, radius=0.12)  # 5,120 triangles
        k = 1_000_000 // len(per[1])
        g = int(np.ceil(np.sqrt(k)))
        centers = [((i % g) / g * 7 - 3.5, 1.0 + 0.3 * ((i * 7) % 5), (i // g) / g * 7 - 3.5) for i in range(k)]
        parts = [(per[0] + np.asarray(c, np.float32), per[1]) for c in centers]
        soft = ws.RectLight(center=(0.0, 5.0, 0.0), normal=(0, -1, 0), width=2.0, height=2.0)
    else:
        raise ValueError(name)
    scene = ws.Scene.from_arrays(*h.merge(ground, *parts))
    grid = 256 if name == "million" else args.grid
    hard = ws.PointLight(position=soft.center)
    return scene, _ground_grid(3.9, grid), soft, hard


def _rows(args):
    for name in args.rows:
        if name in scenes.NAMES:
            bs = scenes.load(name)
            rec = ws.receivers_from_camera(bs.scene, bs.camera, args.size, args.size)
            yield name, bs.scene, rec, bs.soft, bs.hard, args.samples
        elif name == "city vertices":
            bs = scenes.load("city")
            yield name, bs.scene, ws.receivers_from_vertices(bs.scene), bs.soft, bs.hard, args.samples
        else:
            scene, rec, soft, hard = _dense(name, args)
            yield name, scene, rec, soft, hard, 64 if name == "million" else args.samples


def _fresh(scene):
    """The scene with nothing cached: each timed call builds what it needs, as a first call does.
    SSV keeps its edge tables and BSPs by content beside the scene (``warpshadow.ssv.cache``): they
    are dropped too, or a method timed after auto (or auto after the methods) would find them built."""
    ssv_cache.clear()
    twin = copy.copy(scene)
    twin._device_cache = {}
    return twin


def _time(fn, repeats):
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def bench_row(name, scene, rec, light, kind, m, args, emit):
    methods = SOFT if kind == "soft" else HARD
    small = ws.Receivers.from_points(rec.positions[:64], rec.normals[:64])
    usable = []
    for method in methods:  # load every kernel once (compile is not counted), and see who takes the light
        try:
            ws.shadows(scene, small, light, method=method, samples=m, threads=args.threads)
            usable.append(method)
        except (ValueError, TypeError):
            pass
    # auto's own first use in the process (each candidate run once on a tiny case), not counted either
    ws.shadows(scene, small, light, method="auto", samples=m, threads=args.threads,
               config=AutoConfig(min_pilot=4, cache=False, budget=np.inf, setup_share=np.inf, min_seconds=0.0))
    # rounds of auto (pick cache cleared, pilot included) and then every method, each on a fresh
    # scene; each side's fastest round is kept (the machine's load only ever adds time, and it
    # drifts: interleaved rounds let both sides see the same drift)
    auto_times, times, ref, res, t_cached, overheads = [], {m: [] for m in usable}, None, None, None, []
    picks = []
    for rnd in range(max(1, args.repeats)):
        clear_cache()
        sc = _fresh(scene)
        t0 = time.perf_counter()
        out = ws.shadows(sc, rec, light, method="auto", samples=m, threads=args.threads)
        auto_times.append(time.perf_counter() - t0)
        overheads.append(out.choice["overhead"])
        res = out if res is None else res
        again = out
        picks.append(out.choice["method"])
        if rnd == 0:  # once with the pick cached and the pick's structures on the scene
            t0 = time.perf_counter()
            ws.shadows(sc, rec, light, method="auto", samples=m, threads=args.threads)
            t_cached = time.perf_counter() - t0
        for method in usable:
            sec, out = _time(lambda: ws.shadows(_fresh(scene), rec, light, method=method, samples=m,
                                                threads=args.threads), 1)
            times[method].append(sec)
            if method == "raycast":
                ref = out
    t_auto, t_after = auto_times[0], auto_times[-1]
    times = {k: float(min(v)) for k, v in times.items()}
    fastest = min(times, key=times.get)
    same = bool(np.array_equal(res.visibility, ref.visibility) and (
        res.blocked_bits is None or np.array_equal(res.blocked_bits, ref.blocked_bits)))
    ch = res.choice
    emit({"row": name, "kind": kind, "light": type(light).__name__, "samples": m if kind == "soft" else 1,
          "receivers": len(rec), "triangles": scene.num_triangles, "pick": ch["method"], "reason": ch["reason"],
          "auto_seconds": min(auto_times), "auto_first_seconds": t_auto, "auto_after_seconds": t_after,
          "auto_rounds": auto_times, "rounds": len(auto_times),
          "pick_after": again.choice["method"], "auto_cached_seconds": t_cached, "pilot_seconds": ch["pilot seconds"],
          "predicted_seconds": ch["predicted seconds"], "measured_seconds": ch["measured seconds"],
          "pilot_kept_seconds": ch["pilot seconds kept"], "overhead": ch["overhead"],
          "overhead_rounds": overheads, "picks": picks,
          "predictions": ch["predictions"], "method_seconds": times, "fastest": fastest,
          "fastest_seconds": times[fastest], "ratio": min(auto_times) / times[fastest],
          "notes": ch["notes"], "bits_equal_raycast": same})


def _table(rows):
    print("\n| row | light | M | receivers | triangles | pick | auto (with pilot) | pilot (of it kept) | overhead "
          "| fastest | its time | ratio | bits |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['row']} | {r['kind']} | {r['samples']} | {r['receivers']} | {r['triangles']} | {r['pick']} | "
              f"{r['auto_seconds']:.3f} s | {r['pilot_seconds']:.3f} s ({r['pilot_kept_seconds']:.3f} s) | "
              f"{r['overhead']:.0%} | {r['fastest']} | "
              f"{r['fastest_seconds']:.3f} s | {r['ratio']:.2f} | {'equal' if r['bits_equal_raycast'] else 'DIFFER'} |")


def _chart(rows, path):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed (pip install -e '.[bench]'); no chart", file=sys.stderr)
        return
    labels = [f"{r['row']} {r['kind']}" for r in rows]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(max(6, 0.8 * len(rows)), 4.5))
    ax.bar(x - 0.2, [r["auto_seconds"] for r in rows], 0.4, label="auto (pilot included)", color="tab:blue")
    ax.bar(x + 0.2, [r["fastest_seconds"] for r in rows], 0.4, label="fastest exact method", color="tab:gray")
    for i, r in enumerate(rows):
        ax.text(i - 0.2, r["auto_seconds"], f"{r['pick']}\n{r['ratio']:.2f}x", ha="center", va="bottom", fontsize=7)
        ax.text(i + 0.2, r["fastest_seconds"], r["fastest"], ha="center", va="bottom", fontsize=7)
    ax.set_xticks(x, labels, rotation=40, ha="right", fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("seconds")
    ax.set_title("method='auto' against the fastest exact method (goal: within 1.25x)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", nargs="+", default=list(ROWS))
    ap.add_argument("--kinds", nargs="+", default=["soft", "hard"])
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--grid", type=int, default=128)
    ap.add_argument("--samples", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=2, help="rounds of auto and every method (fastest kept)")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--big", action="store_true", help="also the million-triangle row (minutes)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "out" / "auto.jsonl"))
    args = ap.parse_args(argv)
    if args.big and "million" not in args.rows:
        args.rows.append("million")
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows = []
    with out.open("a") as f:
        emit = emitter(f, {**provenance("auto", args.repeats), "threads": args.threads}, rows, lambda r: (
            f"{r['row']:14s} {r['kind']:4s} pick {r['pick']:8s} auto {r['auto_seconds']:7.3f} s "
            f"(pilot {r['pilot_seconds']:.3f}) fastest {r['fastest']:8s} {r['fastest_seconds']:7.3f} s "
            f"ratio {r['ratio']:.2f} {'' if r['bits_equal_raycast'] else 'BITS DIFFER'}"))
        for name, scene, rec, soft, hard, m in _rows(args):
            for kind in args.kinds:
                bench_row(name, scene, rec, soft if kind == "soft" else hard, kind, m, args, emit)
    _table(rows)
    _chart(rows, out.with_suffix(".png"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
