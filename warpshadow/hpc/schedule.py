"""HPC's schedule: chunk set-ups and (chunk, work unit) casts taken from one queue by every thread.

Why: a barrier after each chunk (every unit casts chunk ``k`` before any casts ``k + 1``) left one
thread idle while the other finished the chunk's heaviest unit, and the set-up of the next chunk
(NumPy and one kernel) ran on one thread while the other waited: two threads gave 1.46-1.90x on
the bench rows (1.60-1.92x now, the HPC section of docs/benchmark_history.md). Here a unit goes on to its next chunk as soon as it is done with one, and a free
thread sets up a chunk while the others cast; only ``window`` chunks are read and not yet cast by
every unit, so memory still does not grow with the number of triangles.

Each unit still takes its chunks in order and on one thread at a time, so it writes its own nodes
and pool stretch only (no atomics) and its work, counters included, does not depend on the
schedule. A unit whose pool stretch runs out stops; once no cast is running the pool grows and
the unit casts that chunk again (its writes only set bits).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable

import numpy as np

__all__ = ["run_streamed"]


class _Queue:
    """The shared state; every field is read and written under ``cond``."""

    def __init__(self, parts: Iterable, window: int):
        self.parts = iter(parts)
        self.exhausted = False
        self.read = 0  # chunks read from ``parts``
        self.retired = 0  # chunks cast by every unit (all below too: each unit takes them in order)
        self.window = window
        self.jobs: dict[int, object] = {}  # prepared chunks not yet retired
        self.left: dict[int, int] = {}  # per prepared chunk, units yet to cast it
        self.preparing = 0
        self.casting = 0
        self.built = False  # the units exist (``start``)
        self.error: BaseException | None = None
        self.to_retire: list[tuple[int, object]] = []

    def start(self, cost: np.ndarray):
        units = len(cost)
        self.units = units
        self.next = np.zeros(units, np.int64)  # each unit's next chunk
        self.busy = np.zeros(units, bool)
        self.stalled = np.zeros(units, bool)
        self.est = np.asarray(cost, np.float64).copy()  # the unit's last cast, seconds (the estimate at first)
        self.built = True

    def pick(self):
        """The next task: a chunk to read and set up while the window has room, else the cast of
        the unit furthest behind (the heaviest first among equals: they end together)."""
        if not self.exhausted and self.read - self.retired < self.window:
            try:
                part = next(self.parts)  # under the lock: the source is read once, in order
            except StopIteration:
                self.exhausted = True
            else:
                self.read += 1
                self.preparing += 1
                return ("prepare", self.read - 1, part)
        if not self.built:
            return None
        free = np.flatnonzero(~self.busy & ~self.stalled & (self.next < self.read))
        free = [u for u in free if int(self.next[u]) in self.jobs]
        if not free:
            return None
        u = min(free, key=lambda v: (self.next[v], -self.est[v]))
        self.busy[u] = True
        self.casting += 1
        k = int(self.next[u])
        return ("cast", u, k, self.jobs[k])

    def finished(self) -> bool:
        return (self.built and self.exhausted and self.preparing == 0 and self.casting == 0
                and bool((self.next == self.read).all()))


def run_streamed(parts: Iterable, prepare: Callable, cast: Callable, grow: Callable, build: Callable, *,
                 threads: int, window: int, retire: Callable | None = None) -> dict:
    """Stream ``parts`` through ``prepare`` and the work units' ``cast`` on ``threads`` threads.

    Args:
        parts: the chunks, read once and in order (under a lock, on any thread).
        prepare: ``prepare(k, part) -> job``, chunk ``k``'s set-up (any thread, several at once).
        cast: ``cast(u, k, job) -> bool``, unit ``u`` on chunk ``k``; ``True``: the unit ran out of
            storage, it is cast again on that chunk after ``grow``. Never two at once for one unit.
        grow: called with no ``cast`` running (set-ups may be), after some unit ran out.
        build: ``build() -> cost``, run first on the calling thread while the other threads set
            chunks up; ``cost`` ``(units,)`` estimates each unit's work before it has cast a chunk.
            No cast starts before it returns.
        threads: threads, the calling one included (1: all of it on the calling thread).
        window: chunks read and not yet cast by every unit, at most (memory holds that many jobs).
        retire: ``retire(k, job)`` on the calling thread once every unit has cast chunk ``k``,
            in chunk order.

    Returns:
        seconds: ``setup`` and ``cast`` (summed over the tasks), ``busy`` per thread (the calling
        thread first) and ``grows``.
    """
    if threads < 1 or window < 1:
        raise ValueError(f"threads and window must be >= 1, got {threads}, {window}")
    q = _Queue(parts, window)
    cond = threading.Condition()
    busy = [0.0] * threads
    totals = {"setup": 0.0, "cast": 0.0, "grows": 0}

    def run_task(task):
        kind = task[0]
        t0 = time.perf_counter()
        if kind == "prepare":
            job = prepare(task[1], task[2])
        else:
            u, k = task[1], task[2]
            out_of_room = cast(u, k, task[3])
        dt = time.perf_counter() - t0
        with cond:
            totals["setup" if kind == "prepare" else "cast"] += dt
            if kind == "prepare":
                q.preparing -= 1
                q.jobs[task[1]] = job
                q.left[task[1]] = q.units if q.built else None
            else:
                q.busy[u] = False
                q.casting -= 1
                q.est[u] = dt
                if out_of_room:
                    q.stalled[u] = True
                else:
                    q.next[u] += 1
                    q.left[k] -= 1
                    while q.retired in q.left and q.left[q.retired] == 0:
                        del q.left[q.retired]
                        q.to_retire.append((q.retired, q.jobs.pop(q.retired)))
                        q.retired += 1
            cond.notify_all()
        return dt

    def work(slot: int):
        try:
            loop(slot)
        except BaseException as exc:  # noqa: BLE001 - raised again on the calling thread
            with cond:
                q.error = q.error or exc
                cond.notify_all()

    def loop(slot: int):
        main = slot == 0
        while True:
            with cond:
                while True:
                    if q.error is not None:
                        return
                    if main and q.to_retire:
                        task, q.to_retire = ("retire", q.to_retire), []
                        break
                    task = q.pick()  # may read the source, which may raise
                    if task is not None:
                        break
                    if q.finished():
                        cond.notify_all()
                        return
                    if q.built and q.casting == 0 and q.stalled.any():
                        grow()  # no cast is running: the storage may move
                        totals["grows"] += 1
                        q.stalled[:] = False
                        continue
                    cond.wait()
            if task[0] == "retire":
                for k, job in task[1]:
                    if retire:
                        retire(k, job)
            else:
                busy[slot] += run_task(task)

    helpers = [threading.Thread(target=work, args=(i,), name=f"warpshadow-hpc-{i}", daemon=True)
               for i in range(1, threads)]
    for h in helpers:
        h.start()
    try:
        t0 = time.perf_counter()
        cost = np.asarray(build(), np.float64).reshape(-1)
        busy[0] += time.perf_counter() - t0
        if len(cost) < 1:
            raise ValueError("run_streamed: build() returned no work units")
        with cond:
            q.start(cost)
            for k in q.left:  # chunks set up before the units existed
                q.left[k] = q.units
            cond.notify_all()
        loop(0)
    except BaseException as exc:
        with cond:
            q.error = q.error or exc
            cond.notify_all()
    finally:
        for h in helpers:
            h.join()
    if q.error is not None:
        raise q.error
    for k, job in q.to_retire:
        if retire:
            retire(k, job)
    return {**totals, "busy": busy}
