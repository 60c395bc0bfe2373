"""Where HPC's time goes on the dense rows, per triangle, and A/B runs of its options, as JSON lines.

For each row of ``bench/hpc.py``'s dense rows (``--rows``, ``spheres200k:2`` for the first two
spheres of that row only) and each variant (``--variant name:key=value,...`` of ``HpcConfig``
fields; ``base`` is the defaults), HPC runs on ``--threads`` threads ``--repeats`` times after a
warm-up; the median CPU seconds (``time.process_time``: the machine is shared, wall time also counts
waits for a core) and the wall seconds are reported with the set-up, cast and resolve stages and the
counters per triangle cast (node visits, volume tests, leaf visits, sample volumes built, predicate
calls, receivers the receiver-by-receiver cast bounds one by one, groups cast to their receivers
directly, cluster volume tests), and each thread's busy seconds
(``busy max`` / ``busy min`` in ``timings``: the set-ups and
casts it ran; how evenly :mod:`warpshadow.hpc.schedule` spread them). ``--schedule 2``: what two
threads would take on idle cores, estimated from a single-thread run cut into two threads' work
units (each launch's thread CPU time; see :func:`schedule_estimate`); it models the barrier after
each chunk that HPC had before its queue, so on a quiet machine read the wall times instead. Embree's CPU
seconds on the same rays and the same threads come from one run per row,
so ``embree / hpc`` is a ratio within one run. Every HPC result's ``blocked_bits`` are compared
with ``raycast``'s (mismatching words).

Run:  python bench/hpc_stages.py --rows blobs bunny city spheres200k:2 --variant base \\
          --variant big_leaf:leaf_size=32 [--threads 1 2] [--out bench/out/hpc_stages.jsonl]
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np

import hpc as hb  # bench/hpc.py: the dense rows and the Embree runner
from common import embree_available, emitter, provenance

from warpshadow.hpc import HpcConfig, hpc
from warpshadow.raycast import raycast

PER_TRIANGLE = ("node visits", "volume tests", "leaf visits", "sample volumes built", "receiver tests",
                "cluster volume tests", "point receivers", "groups cast to their receivers directly")


def _variant(text):
    name, _, body = text.partition(":")
    fields = {}
    for item in filter(None, body.split(",")):
        key, _, value = item.partition("=")
        fields[key] = type(getattr(HpcConfig(), key))(float(value) if "." in value else int(value))
    return name, HpcConfig(**fields)


def _timed(fn, repeats):
    fn()
    runs = []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        runs.append((time.process_time() - c0, time.perf_counter() - t0, out))
    return float(np.median([r[0] for r in runs])), float(np.median([r[1] for r in runs])), runs[-1][2]


def schedule_estimate(scene, rec, light, m, config, threads):
    """What ``threads`` threads would take on idle cores, from one single-threaded run cut into the
    work units ``threads`` threads would have: each launch's CPU time (``time.thread_time``, which
    a loaded machine does not inflate the way it does wall time) recorded in queue order, the
    launches of each chunk's cast dealt to the first free thread as the queue does, the other
    kernels' launches (set-up, resolve: even chunks) divided by the threads, the host's work in
    between counted as serial. Returns (single-thread CPU seconds, estimated seconds, the kernels'
    share of the CPU time)."""
    import dataclasses

    import warp as wp

    launches, real = [], wp.launch

    def timed(kernel, *a, **kw):
        t0 = time.thread_time()
        real(kernel, *a, **kw)
        launches.append((kernel.key, time.thread_time() - t0))

    config = dataclasses.replace(config, units_per_thread=config.units_per_thread * threads)
    wp.launch = timed
    try:
        c0 = time.process_time()
        hpc(scene, rec, light, samples=m, config=config, threads=1)
        total = time.process_time() - c0
    finally:
        wp.launch = real
    cast, est, run = 0.0, 0.0, []
    for key, sec in launches + [("end", 0.0)]:
        if key.startswith("cast_kernel"):
            run.append(sec)
            continue
        if key != "end":  # the set-up and resolve kernels, cut into a few even chunks per thread
            est += sec / threads
            cast += sec
        if run:  # one chunk's cast: its units in queue order, each to the thread free first
            free = [0.0] * threads
            for sec_u in run:
                k = free.index(min(free))
                free[k] += sec_u
            est += max(free)
            cast += sum(run)
            run = []
    return total, total - cast + est, cast / total


def _embree_cpu(scene, rec, light, m, threads, batch):
    wall, blocked = hb._embree(scene, rec, light, m, threads, 1, batch)
    return hb._embree.last_cpu, wall, blocked


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", nargs="*", default=["blobs", "bunny", "city", "spheres200k:2"])
    parser.add_argument("--variant", action="append", default=None)
    parser.add_argument("--threads", type=int, nargs="*", default=[1])
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--no-embree", dest="embree", action="store_false")
    parser.add_argument("--schedule", type=int, default=0,
                        help="also estimate this many threads' time from one run's per-unit CPU times")
    parser.add_argument("--out", default=str(hb.ROOT / "bench" / "out" / "hpc_stages.jsonl"))
    args = parser.parse_args(argv)
    variants = [_variant(v) for v in (args.variant or ["base"])]
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows = []
    with out.open("a") as f:
        emit = emitter(f, provenance("hpc_stages", args.repeats), rows, lambda r: (
            f"{r['row']:14s} {r['variant']:12s} {r['threads']}t cpu {r['cpu_seconds']:7.3f} s wall "
            f"{r['seconds']:7.3f} s  embree cpu {r.get('embree_cpu_seconds', float('nan')):6.3f} s = "
            f"{r.get('embree_over_hpc', float('nan')):6.3f}x  us/tri {r['us_per_triangle']:7.1f}  "
            + " ".join(f"{k.split()[0]}/tri {v:.0f}" for k, v in r["per_triangle"].items())
            + f"  busy {r['timings'].get('busy max', 0):.3f}/{r['timings'].get('busy min', 0):.3f} s"
            + f"  mism {r['mismatches']}"))
        for name in args.rows:
            scene, rec, light, m = hb.dense_row(name)
            ref = raycast(scene, rec, light, samples=m, threads=max(args.threads)).blocked_bits
            hpc(scene.caster_table()[0][:256], rec, light, samples=m)  # module loads
            for threads in args.threads:
                emb = None
                if args.embree and embree_available():
                    emb = _embree_cpu(scene, rec, light, m, threads, 1 << 24)
                for vname, config in variants:
                    cpu, wall, res = _timed(lambda c=config, t=threads: hpc(scene, rec, light, samples=m, config=c,
                                                                           threads=t), args.repeats)
                    cast = max(1, res.counters["hpc/triangles"] - res.counters["hpc/triangles dropped at set-up"])
                    row = {"row": name, "variant": vname, "config": repr(config), "threads": threads,
                           "samples": m, "receivers": len(rec), "triangles": res.counters["hpc/triangles"],
                           "triangles cast": cast, "cpu_seconds": cpu, "seconds": wall,
                           "timings": res.timings, "counters": res.counters,
                           "us_per_triangle": 1e6 * res.timings["cast"] / cast,
                           "per_triangle": {k: res.counters.get(f"hpc/{k}", 0) / cast for k in PER_TRIANGLE},
                           "mismatches": int(np.count_nonzero(res.blocked_bits != ref))}
                    if emb:
                        row.update(embree_cpu_seconds=emb[0], embree_seconds=emb[1], embree_over_hpc=emb[0] / cpu)
                    if args.schedule > 1 and threads == 1:
                        one, est, share = schedule_estimate(scene, rec, light, m, config, args.schedule)
                        row.update(schedule_threads=args.schedule, schedule_one_thread_cpu=one,
                                   schedule_estimate=est, schedule_speedup=one / est, schedule_cast_share=share)
                        print(f"  {args.schedule} threads on idle cores, estimated: {one:.3f} s -> {est:.3f} s "
                              f"({one / est:.2f}x; kernel launches {100 * share:.0f}% of the CPU time)")
                    emit(row)
    print(f"appended to {out}")


if __name__ == "__main__":
    sys.exit(main())
