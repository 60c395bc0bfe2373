"""What the benchmark scripts share: Embree shadow rays on the same rays, medians, provenance."""

from __future__ import annotations

import concurrent.futures
import os
import pathlib
import platform
import subprocess
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]


def embree_tracer(scene, origins, dirs, tfar, threads):
    """A function tracing ``origins + t * dirs``, ``t`` in (0, ``tfar``), through Embree's
    ``rtcOccluded`` (embreex): it returns -1 where a ray is not occluded. Two threads split the rays
    over a thread pool, which helps only where embreex releases the GIL."""
    import embreex.mesh_construction as mc
    import embreex.rtcore_scene as rtcs

    es = rtcs.EmbreeScene()
    mc.TriangleMesh(es, scene.points[scene.indices[scene.caster_ids()]].astype(np.float32))

    def run(lo_hi):
        lo, hi = lo_hi
        return es.run(origins[lo:hi], dirs[lo:hi], dists=tfar[lo:hi], query="OCCLUDED")

    n = len(origins)
    parts = [(n * k // (4 * threads), n * (k + 1) // (4 * threads)) for k in range(4 * threads)]

    def trace():
        if threads == 1:
            return run((0, n))
        with concurrent.futures.ThreadPoolExecutor(threads) as pool:
            return np.concatenate(list(pool.map(run, parts)))

    return trace


def median_time(fn, repeats):
    """Median seconds of ``repeats`` calls after one warm-up (compile or cache load, structures),
    and the last call's result."""
    fn()
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def commit():
    """The checkout's short commit hash, or None."""
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def embree_available() -> bool:
    """Whether embreex imports; says how to get it when it does not."""
    try:
        import embreex  # noqa: F401
    except ImportError:
        print("embreex is not installed (pip install -e '.[bench]'); skipping Embree", file=sys.stderr)
        return False
    return True


def provenance(bench: str, repeats: int) -> dict:
    """The fields every JSON line of a benchmark carries: what ran, where, on which commit."""
    import warp as wp

    return {"bench": bench, "machine": platform.processor() or platform.machine(), "cores": os.cpu_count(),
            "warp": wp.__version__, "commit": commit(), "repeats": repeats,
            "time": time.strftime("%Y-%m-%dT%H:%M:%S")}


def emitter(f, common: dict, rows: list, line):
    """``emit(row)``: the row with ``common`` fields appended to ``rows`` and to the open JSON-lines
    file ``f``, and ``line(row)`` printed."""
    import json

    def emit(row):
        row = {**common, **row}
        rows.append(row)
        f.write(json.dumps(row) + "\n")
        f.flush()
        print(line(row), flush=True)

    return emit
