"""Chunked kernel launches over CPU threads.

Warp runs a CPU launch as one serial loop. Its native calls release the GIL, so launching disjoint
slices of the work from a thread pool runs them on several cores (research/ecosystem.md, section A:
about 1.9x on two cores, identical results). Kernels launched here take the index of their first
element as their first argument, ``base``, and handle element ``base + wp.tid()``; each element's
result depends on nothing but its inputs, so chunking cannot change a bit.

Rules that keep this safe: the kernel's module is loaded on the calling thread before any chunk
runs, and no Warp object (mesh, BVH) is built inside a chunk.
"""

from __future__ import annotations

import concurrent.futures
import os
import threading
from collections.abc import Callable

import numpy as np
import warp as wp

__all__ = ["default_threads", "helper_pool", "launch_chunked"]

_pools: dict[int, concurrent.futures.ThreadPoolExecutor] = {}
_pools_lock = threading.Lock()


def default_threads() -> int:
    """Cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def _pool(threads: int) -> concurrent.futures.ThreadPoolExecutor:
    with _pools_lock:
        if threads not in _pools:
            _pools[threads] = concurrent.futures.ThreadPoolExecutor(threads, thread_name_prefix="warpshadow")
        return _pools[threads]


_helpers: dict[int, concurrent.futures.ThreadPoolExecutor] = {}


def helper_pool(threads: int) -> concurrent.futures.ThreadPoolExecutor:
    """The ``threads - 1`` kept threads that work beside the calling one (:func:`launch_chunked`
    without ``progress``; other work a caller runs beside its own launches, such as AFSM's forest
    build, queues on them too, so that no more than ``threads`` threads run)."""
    with _pools_lock:
        if threads not in _helpers:
            _helpers[threads] = concurrent.futures.ThreadPoolExecutor(max(1, threads - 1),
                                                                      thread_name_prefix="warpshadow-helper")
        return _helpers[threads]


def chunk_ranges(n: int, threads: int, *, min_chunk: int = 256, chunks_per_thread: int = 4,
                 cost=None) -> list[tuple[int, int]]:
    """Split ``[0, n)`` into contiguous ranges: a few per thread, none smaller than ``min_chunk``;
    with ``cost`` (``(n,)`` estimated work per element, >= 0) the ranges hold about equal work
    instead of equal counts."""
    if n <= 0:
        return []
    count = max(1, min(threads * chunks_per_thread, n // max(1, min_chunk)))
    if cost is None:
        bounds = [n * i // count for i in range(count + 1)]
    else:
        cum = np.cumsum(np.maximum(np.asarray(cost, dtype=np.float64).reshape(n), 0.0) + 1e-12)
        cuts = np.searchsorted(cum, cum[-1] * np.arange(1, count) / count, side="right")
        bounds = [0, *sorted(set(int(c) for c in np.clip(cuts, 1, n - 1))), n] if n > 1 else [0, n]
    return [(bounds[i], bounds[i + 1]) for i in range(len(bounds) - 1) if bounds[i + 1] > bounds[i]]


def launch_chunked(
    kernel: wp.Kernel,
    n: int,
    *,
    inputs: list,
    outputs: list | None = None,
    device: str = "cpu",
    threads: int | None = None,
    min_chunk: int = 256,
    chunks_per_thread: int = 4,
    progress: Callable[[int, int], None] | None = None,
    cost=None,
    replay: bool = False,
) -> None:
    """Launch ``kernel`` over ``n`` elements as chunks ``(base, base + size)``.

    Args:
        kernel: a kernel whose first argument is ``base: int``.
        n: number of elements.
        inputs: the kernel's inputs after ``base``.
        outputs: the kernel's outputs.
        device: Warp device; off the CPU the whole range is one launch.
        threads: worker threads, default all cores; 1 runs the chunks on the calling thread; more, the
            calling thread and ``threads - 1`` helpers (:func:`helper_pool`) without ``progress``, the
            pool's ``threads`` threads with it.
        min_chunk: smallest chunk worth a launch.
        chunks_per_thread: chunks to cut per thread (more balance uneven work, each costs a launch).
        progress: called as ``progress(done, n)`` on the calling thread after each chunk.
        cost: optional ``(n,)`` estimated work per element: chunks are cut to equal estimated work
            and queued heaviest first, so that the threads, each taking the next chunk from the
            queue when it is done, end together (longest-processing-time-first scheduling).
        replay: without ``progress``, over several threads, each thread records one launch and
            replays it with only the chunk's ``base`` and size changed, so the arguments are packed
            once a thread, not once a chunk (about 24 -> 9 us a launch of a 9-argument kernel). SSV's
            integration, 16 chunks a thread, takes it (city vertices 1.10-1.17x at two threads);
            AFSM's even kernels measured it as noise (0.94-1.07x), so it is not the default.
    """
    outputs = outputs or []
    threads = default_threads() if threads is None else int(threads)
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    if not wp.get_device(device).is_cpu:
        wp.launch(kernel, dim=n, inputs=[0, *inputs], outputs=outputs, device=device)
        if progress:
            progress(n, n)
        return
    wp.load_module(kernel.module, device=device)
    ranges = chunk_ranges(n, threads, min_chunk=min_chunk, chunks_per_thread=chunks_per_thread, cost=cost)
    if cost is not None and len(ranges) > 1:
        c = np.asarray(cost, dtype=np.float64).reshape(n)
        ranges.sort(key=lambda r: -float(c[r[0]:r[1]].sum()))

    def run(lo_hi):
        lo, hi = lo_hi
        wp.launch(kernel, dim=hi - lo, inputs=[lo, *inputs], outputs=outputs, device=device)
        return hi - lo

    done = 0
    if threads == 1 or len(ranges) <= 1:
        for r in ranges:
            done += run(r)
            if progress:
                progress(done, n)
        return
    if progress is None:
        # the calling thread takes chunks too: it and up to ``threads - 1`` helpers each take the next
        # chunk from one queue until none is left (handing every chunk to the pool cost each launch a
        # wake-up of every pool thread and of the caller at the end: a 2-3 ms AFSM kernel gained only
        # 1.3-1.4x from the second core that way). Helpers that had not started when the queue ran
        # dry (queued behind other work, or a busy pool) are cancelled, not waited for.
        queue = iter(ranges)
        lock = threading.Lock()
        workers = min(threads, len(ranges))
        cmds = [wp.launch(kernel, dim=1, inputs=[0, *inputs], outputs=outputs, device=device, record_cmd=True)
                for _ in range(workers)] if replay else [None] * workers

        def work(cmd):
            while True:
                with lock:
                    r = next(queue, None)
                if r is None:
                    return
                if cmd is None:
                    run(r)
                else:
                    cmd.set_param_at_index_from_ctype(0, r[0])
                    cmd.set_dim(r[1] - r[0])
                    cmd.launch()

        helpers = [helper_pool(threads).submit(work, cmd) for cmd in cmds[1:]]
        try:
            work(cmds[0])
        finally:
            for f in helpers:
                if not f.cancel():
                    f.result()
        return
    # with progress, reported on the calling thread after each chunk: the pool's threads take the
    # chunks and the calling thread reports them
    for size in _pool(threads).map(run, ranges):
        done += size
        if progress:
            progress(done, n)
