"""Bakes on a Dask cluster: the work items of a bake on ``distributed`` workers, the same files byte for byte.

``bake(stage, out, client=client)`` (or ``warpshadow bake ... --dask local:N | --dask ADDRESS``)
runs the bake's work items (:mod:`warpshadow.workitems`: one ``(light, frame, block of
receivers)`` each) on the workers of a ``distributed.Client`` and writes what the local bake
writes. Only this module imports dask, and only when a bake is given a client.

How a bake runs on the cluster:

- The client (the process that calls :func:`~warpshadow.bake.bake`) reads the stage, makes the
  receivers and cuts the items as the local bake does.
- Each frame's :class:`Scene` (triangles, lights; no device caches) travels once to every worker,
  scattered with ``broadcast=True`` (a worker that lacks it later, the scheduler having dropped a
  replica, fetches it from another worker). A worker keeps one working copy per scattered scene,
  so its structures (raycast's caster table and BVH) are built once per worker and frame and
  kept between items. A frame's scene is released when its last item is in; at most
  :data:`FRAMES_IN_FLIGHT` frames are on the workers at once.
- An item carries its receivers (24 bytes each) and returns visibility and irradiance (16 bytes
  each). A worker process runs one item at a time (a lock: Warp launches on one scene are not run
  from two threads here), with ``threads`` CPU threads inside it; run ``dask worker --nthreads 1``
  (more task threads gain nothing).
- The client collects results as they complete (progress per light and frame: items done of
  items), puts them back together by receiver index and writes the files, as the local bake does.

Faults: a worker that dies while running an item has the item rerun elsewhere by the scheduler
(``distributed.scheduler.allowed-failures`` times, default 3, then :class:`ClusterError`); the
scene survives on the other workers it was broadcast to. Nothing is written until every item is
in, so a failed bake leaves nothing on disk. An unreachable scheduler, one with no workers, or
workers whose warpshadow, Warp or NumPy differ from the client's (their bits could differ) are a
:class:`ClusterError` before anything runs.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import pickle
import re
import threading
import time
import uuid
import warnings
import weakref

__all__ = ["FRAMES_IN_FLIGHT", "ClusterError", "DaskRunner", "connect"]

#: Frames whose scenes may be on the workers at once: enough to keep them busy across a frame
#: boundary, few enough that a long animation does not pile every frame into worker memory.
FRAMES_IN_FLIGHT = 3

#: Tries at broadcasting a frame's scene while the cluster's membership changes under it.
SCATTER_TRIES = 6


class ClusterError(ConnectionError):
    """The cluster cannot run the bake: unreachable, no workers, mismatched workers, items lost."""


def _require():
    try:
        import distributed
    except ImportError as exc:
        raise ImportError("bakes on a cluster need dask.distributed: pip install 'warpshadow[dask]'") from exc
    return distributed


@contextlib.contextmanager
def connect(spec: str, *, timeout: float = 10.0, threads: int | None = None):
    """A ``distributed.Client`` for ``spec``, closed (and its local cluster stopped) on exit.

    Args:
        spec: ``"local:N"`` starts a ``LocalCluster`` of ``N`` worker processes, one task thread
            each; anything else is a scheduler address (``tcp://host:8786``).
        timeout: seconds to wait for the scheduler and its first worker.
        threads: CPU threads per item; ``None``: cores / N for a local cluster, else the worker's.

    Yields:
        ``(client, threads)``, the threads to pass to :func:`~warpshadow.bake.bake`.

    Raises:
        ValueError: a malformed ``local:N``.
        ClusterError: the scheduler cannot be reached or has no workers.
    """
    distributed = _require()
    m = re.fullmatch(r"local:(\d+)", spec.strip())
    if spec.strip().startswith("local") and (m is None or int(m[1]) < 1):
        raise ValueError(f"--dask must be local:N with N >= 1 workers, or a scheduler address; got {spec!r}")
    if m:
        from .parallel import default_threads

        n = int(m[1])
        with warnings.catch_warnings():
            # with no dashboard the scheduler still serves health checks, on another port where
            # 8787 is taken, and says so: not the user's concern
            warnings.filterwarnings("ignore", message="Port .* is already in use")
            cluster = distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                               dashboard_address=None, silence_logs=logging.ERROR)
        try:
            with distributed.Client(cluster) as client:
                yield client, threads if threads is not None else max(1, default_threads() // n)
        finally:
            cluster.close()
        return
    try:
        client = distributed.Client(spec, timeout=timeout)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ClusterError(f"cannot reach the Dask scheduler at {spec}: {' '.join(str(exc).split())}") from None
    try:
        try:
            client.wait_for_workers(1, timeout=timeout)
        except TimeoutError:
            raise ClusterError(f"the Dask scheduler at {spec} has no workers (waited {timeout:g} s)") from None
        yield client, threads
    finally:
        client.close()


def _code_digest() -> str:
    """What must match between client and workers for identical bits: this package's sources and
    the Warp and NumPy versions."""
    import numpy
    import warp

    h = hashlib.sha256(f"warp {warp.config.version} numpy {numpy.__version__}".encode())
    root = os.path.dirname(os.path.abspath(__file__))
    for folder, dirs, files in os.walk(root):
        dirs[:] = sorted(d for d in dirs if d != "__pycache__")
        for name in sorted(f for f in files if f.endswith(".py")):
            path = os.path.join(folder, name)
            h.update(os.path.relpath(path, root).encode())
            with open(path, "rb") as fh:
                h.update(fh.read())
    return h.hexdigest()


def _worker_info() -> dict:
    from .parallel import default_threads

    return {"digest": _code_digest(), "pid": os.getpid(), "cores": default_threads()}


_prepared = threading.Lock()
_item_lock = threading.Lock()
_ready = False


def _prepare_worker() -> None:
    """Initialise Warp once per worker process without its banner or the no-CUDA warning (which
    its native library writes straight to file descriptor 2); the kernel cache is found through
    ``WARP_CACHE_PATH``, which worker processes inherit."""
    global _ready
    with _prepared:
        if _ready:
            return
        import warp as wp

        wp.config.quiet = True
        wp.config.log_level = wp.LOG_ERROR
        saved = os.dup(2)
        try:
            with open(os.devnull, "w") as null:
                os.dup2(null.fileno(), 2)
                wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        _ready = True


# the scene each scattered one is worked on as, per worker process (see _live_scene)
_live: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _live_scene(scattered):
    """The copy of a scattered scene whose device caches this worker fills and keeps between items.

    The scattered object itself stays as it came: the scheduler may drop replicas (its active
    memory manager) and have another worker fetch it from this one, and a scene holding Warp
    arrays does not pickle. The copy shares its NumPy arrays and goes when the scattered one does.
    """
    with _item_lock:
        live = _live.get(scattered)
        if live is None:
            live = _live[scattered] = _portable(scattered)
        return live


def run_item(scene, light, positions, normals, options: dict) -> dict:
    """One work item on a worker: :func:`warpshadow.workitems.bake_item`, plus who ran it."""
    from .workitems import bake_item

    _prepare_worker()
    live = _live_scene(scene)
    with _item_lock:
        r = bake_item(live, light, positions, normals, **options)
    try:
        from distributed import get_worker

        r["worker"] = get_worker().address
    except (ImportError, ValueError):
        r["worker"] = f"pid {os.getpid()}"
    return r


def _portable(scene):
    """The scene without its device caches (Warp arrays and BVHs do not pickle; workers build their own)."""
    import dataclasses

    return dataclasses.replace(scene, _device_cache={})


#: Seconds without any work item finishing after which the bake gives up with a ClusterError
#: (an item takes seconds; a cluster that finishes none for this long is stuck).
STALL_SECONDS = float(os.environ.get("WARPSHADOW_DASK_STALL_SECONDS", 600))


class DaskRunner:
    """Runs a bake's items on a ``distributed.Client`` (the methods of
    :class:`warpshadow.workitems.LocalRunner`); items are submitted as each frame is read and
    collected as they complete.

    Raises:
        ClusterError: no workers, or workers whose code differs from the client's.
    """

    def __init__(self, client, options: dict):
        distributed = _require()
        if not isinstance(client, distributed.Client):
            raise TypeError(f"client must be a distributed.Client, got {type(client).__name__}")
        self._client, self._options = client, dict(options)
        workers = client.nthreads()
        if not workers:
            raise ClusterError("the Dask cluster has no workers")
        try:
            infos = client.run(_worker_info)
        except Exception as exc:  # a worker that cannot import warpshadow fails here, with its reason
            raise ClusterError(f"the Dask workers cannot run warpshadow: {' '.join(str(exc).split())}") from None
        mine = _code_digest()
        odd = sorted(addr for addr, info in infos.items() if info["digest"] != mine)
        if odd:
            raise ClusterError(f"Dask workers {', '.join(odd)} run a different warpshadow, Warp or NumPy than "
                               "this client; install the same versions so their bits match")
        self._as_completed = distributed.as_completed()
        self._token = uuid.uuid4().hex[:8]
        self._futures: dict = {}  # future key -> (entry number, label, frame, key, indices, future)
        self._done: dict = {}  # entry number -> (key, indices, result)
        self._labels: dict = {}  # label -> [update, done, total]
        self._scenes: dict = {}  # frame -> its scattered scenes (shadow links make more than one), while items are out
        self._pending: dict = {}  # frame -> items out
        self._frame = 0
        self._count = 0
        self.times = {"scatter": 0.0, "submit": 0.0}  # client seconds in each
        self.moved = {"scenes": 0, "to workers": 0, "from workers": 0}
        self._workers_used: set = set()

    def scene(self, scene):
        portable = _portable(scene)
        t = time.perf_counter()
        future = self._scatter(portable)
        self.times["scatter"] += time.perf_counter() - t
        self.moved["scenes"] += len(self._client.nthreads()) * len(pickle.dumps(portable, protocol=5))
        self._scenes.setdefault(self._frame, []).append(future)
        return future

    def submit(self, label: str, scene, light, entries, progress=None) -> None:
        if label not in self._labels:
            self._labels[label] = [progress(label) if progress is not None else None, 0, 0]
        self._labels[label][2] += len(entries)
        t = time.perf_counter()
        for key, idx, rec in entries:
            pos, nrm = rec.positions[idx], rec.normals[idx]
            future = self._client.submit(run_item, scene, light, pos, nrm, self._options, pure=False,
                                         key=f"warpshadow-item-{self._token}-{self._count}")
            self._futures[future.key] = (self._count, label, self._frame, key, idx, future)
            self._as_completed.add(future)
            self.moved["to workers"] += pos.nbytes + nrm.nbytes
            self._pending[self._frame] = self._pending.get(self._frame, 0) + 1
            self._count += 1
        self.times["submit"] += time.perf_counter() - t

    def frame_done(self) -> None:
        self._frame += 1
        if self._pending.get(self._frame - 1, 0) == 0:
            self._scenes.pop(self._frame - 1, None)
        while len(self._pending) >= FRAMES_IN_FLIGHT:
            self._collect_one()

    def results(self) -> list:
        while self._futures:
            self._collect_one()
        return [self._done[k] for k in sorted(self._done)]

    def summary(self) -> dict:
        return {"items": self._count, "workers": len(self._workers_used), "bytes moved": dict(self.moved)}

    def _collect_one(self) -> None:
        distributed = _require()
        pending = [entry[-1] for entry in self._futures.values()]
        done, _ = distributed.wait(pending, timeout=STALL_SECONDS, return_when="FIRST_COMPLETED")
        if not done:  # a cluster that has stopped making progress fails, it does not wait forever
            self._cancel()
            raise ClusterError(f"no work item finished in {STALL_SECONDS:g} s ({len(pending)} still out); "
                               "the Dask cluster is stuck or has lost its workers")
        future = next(self._as_completed)
        number, label, frame, key, idx, _ = self._futures.pop(future.key)
        try:
            r = future.result()
        except distributed.KilledWorker as exc:
            self._cancel()
            raise ClusterError(f"a work item of {label} killed every worker that ran it: {exc}") from None
        except BaseException:
            self._cancel()
            raise
        self._done[number] = (key, idx, r)
        self._workers_used.add(r.pop("worker"))
        self.moved["from workers"] += r["visibility"].nbytes + r["irradiance"].nbytes
        state = self._labels[label]
        state[1] += 1
        if state[0] is not None:
            state[0](state[1], state[2])
        self._pending[frame] -= 1
        if self._pending[frame] == 0:
            del self._pending[frame]
            if frame < self._frame:  # every item of the frame is in: free its scene on the workers
                self._scenes.pop(frame, None)

    def _scatter(self, data):
        """Broadcast ``data``, tried again while workers come and go (a scatter to a worker that has
        just died fails: its connection closes, or the scheduler drops it halfway)."""
        for attempt in range(SCATTER_TRIES):
            try:
                return self._client.scatter(data, broadcast=True, hash=False)
            except (OSError, KeyError) as exc:
                last = exc
                time.sleep(0.5 * (attempt + 1))
        self._cancel()
        raise ClusterError(f"could not send the scene to the Dask workers: {' '.join(str(last).split())}")

    def _cancel(self) -> None:
        self._client.cancel([entry[-1] for entry in self._futures.values()])
        self._futures.clear()
        self._scenes.clear()
