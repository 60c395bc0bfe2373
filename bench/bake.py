"""The city bake with a lightmap, here and on local Dask clusters of 1 and 2 workers: time per stage and
what travelled, as JSON lines.

Stage: ``usd_scenes/city.usda`` under a layer (written to the output folder) that gives its ground
plane planar ``st`` (the city has none of its own), baked with ``--texels`` (default 256),
``--samples`` (default 64) and ``--method`` (default auto): 17,793 vertex receivers and 65,536
texels under the disk light. Engines: ``local`` (this process, all cores), ``dask1`` (``local:1``, one worker process using
all cores) and ``dask2`` (``local:2``, two worker processes, cores / 2 threads each); each at the
default item size and at ``--small-items`` rays, and ``local`` once more with every light and frame
one item (the bake as it was before work items). Every configuration bakes once to warm up, then
``--repeats`` rounds run each configuration in turn (so contention hits all alike) and the median
is reported (cluster start-up is its own row), with the stage seconds of the median run, the
items' own seconds, items, workers, bytes moved and each worker process's peak memory;
``identical`` says whether every run's files equal the local bake's, byte for byte.

Run:  python bench/bake.py [--texels 256 --samples 64 --method auto --repeats 3 --out bench/out/bake.jsonl]
"""

from __future__ import annotations

import argparse
import logging
import os
import pathlib
import resource
import sys
import time
import warnings

ROOT = pathlib.Path(__file__).resolve().parents[1]
os.environ.setdefault("WARP_CACHE_PATH", str(ROOT / ".warp_cache"))

import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

wp.config.log_level = wp.LOG_ERROR
wp.config.quiet = True

from warpshadow.bake import bake  # noqa: E402
from warpshadow.parallel import default_threads  # noqa: E402
from warpshadow.workitems import ITEM_RAYS  # noqa: E402

from common import emitter, provenance  # noqa: E402

WHOLE = 1 << 60  # item rays that make every (light, frame, target) one item


def city_with_uv(folder: pathlib.Path) -> pathlib.Path:
    """city.usda under a layer giving /World/Ground planar st over its 80 x 80 extent."""
    from pxr import Sdf, Usd, UsdGeom

    path = folder / "city_uv.usda"
    path.unlink(missing_ok=True)
    layer = Sdf.Layer.CreateNew(str(path))
    layer.subLayerPaths.append(str(ROOT / "usd_scenes" / "city.usda"))
    stage = Usd.Stage.Open(layer)
    ground = stage.GetPrimAtPath("/World/Ground")
    pts = np.asarray(UsdGeom.Mesh(ground).GetPointsAttr().Get())
    st = np.stack([(pts[:, 0] + 40) / 80, (pts[:, 2] + 40) / 80], -1)
    UsdGeom.PrimvarsAPI(ground).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                              UsdGeom.Tokens.vertex).Set(st.tolist())
    layer.Save()
    return path


def files(out: pathlib.Path) -> dict:
    found = {out.name: out.read_bytes()}
    folder = out.parent / f"{out.stem}_lightmaps"
    found.update({p.name: p.read_bytes() for p in sorted(folder.iterdir())} if folder.exists() else {})
    return found


def _peak_rss() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB


def one_bake(src, folder, args, config, clusters):
    """One bake of ``config = (engine, workers, item rays)``: seconds, summary, the files."""
    engine, n, rays = config
    client, threads = (clusters[n][1], max(1, default_threads() // n)) if n else (None, None)
    out = folder / f"{engine}_{rays}" / "city.usda"
    t0 = time.perf_counter()
    summary = bake(src, out, texels=args.texels, samples=args.samples, method=args.method, item_rays=rays,
                   threads=threads, client=client)
    return time.perf_counter() - t0, summary, files(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--texels", type=int, default=256)
    ap.add_argument("--samples", type=int, default=64)
    ap.add_argument("--small-items", type=int, default=1 << 19, help="rays per item of the small-item rows")
    ap.add_argument("--method", default="auto")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "bench" / "out" / "bake.jsonl"))
    args = ap.parse_args(argv)
    import distributed

    logging.getLogger("distributed").setLevel(logging.ERROR)  # the in-process scheduler's INFO lines

    out = pathlib.Path(args.out)
    folder = out.parent / "bake"
    folder.mkdir(parents=True, exist_ok=True)
    src = city_with_uv(folder)
    rows = []
    with open(out, "w") as f:
        emit = emitter(f, {**provenance("bake", args.repeats), "texels": args.texels, "samples": args.samples,
                           "method": args.method},
                       rows, lambda r: (
                           f"{r['engine']:6s} items {r.get('items', '-'):>4} rays/item {r.get('item_rays', 0):>10d} "
                           f"{r['seconds']:7.2f} s  " + ("identical" if r.get("identical", True) else "DIFFERENT")
                           + "  " + ", ".join(f"{k} {v:.2f}" for k, v in r.get("stages", {}).items())))
        configs = [("local", None, ITEM_RAYS), ("local", None, args.small_items), ("local", None, WHOLE)]
        configs += [(f"dask{n}", n, rays) for n in (1, 2) for rays in (ITEM_RAYS, args.small_items)]
        clusters = {}
        try:
            for n in (1, 2):
                t0 = time.perf_counter()
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", UserWarning)  # "port 8787 in use" by the other cluster
                    cluster = distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                                       dashboard_address=None, silence_logs=logging.ERROR)
                clusters[n] = (cluster, distributed.Client(cluster))
                emit({"engine": f"dask{n} start", "workers": n, "seconds": time.perf_counter() - t0})
            reference = one_bake(src, folder, args, configs[0], clusters)[2]
            for config in configs:  # warm-up: kernels loaded and structures built in every process
                one_bake(src, folder, args, config, clusters)
            runs = {config: [] for config in configs}
            for _ in range(args.repeats):  # rounds over every configuration: contention hits all alike
                for config in configs:
                    runs[config].append(one_bake(src, folder, args, config, clusters))
            for (engine, n, rays), done in runs.items():
                done.sort(key=lambda r: r[0])
                seconds, summary, got = done[len(done) // 2]
                threads = max(1, default_threads() // n) if n else default_threads()
                row = {"engine": engine, "workers": summary["workers"], "threads_per_item": threads,
                       "item_rays": int(min(rays, 2**62)), "items": summary["items"], "seconds": seconds,
                       "stages": summary["seconds"], "identical": all(r[2] == reference for r in done),
                       "item_seconds": sum(v["seconds"] for v in summary["lights"].values()),
                       "methods": {k: v["method"] for k, v in summary["lights"].items()}}
                if n:
                    row["bytes_moved"] = summary["bytes moved"]
                    row["worker_peak_rss"] = sorted(clusters[n][1].run(_peak_rss).values())
                row["client_peak_rss"] = _peak_rss()
                emit(row)
        finally:
            for cluster, client in clusters.values():
                client.close()
                cluster.close()
    return 0 if all(r.get("identical", True) is not False for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
