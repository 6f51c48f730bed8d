"""How many threads the library's own parallel parts may use.

``GEO_RELIGHT_THREADS`` (an integer >= 1) limits them; the default is the CPUs
this process may run on (``os.sched_getaffinity``, which respects taskset,
cgroups' cpusets and Dask's worker pinning). Batch runs with several workers
per machine set it per worker so that workers times threads does not exceed
the cores.

:func:`pool` is the process-wide thread pool of that size (recreated after
``fork``); :func:`in_parallel` and :func:`imap` spread independent pieces of
one step over it (NumPy, SciPy's sparse kernels, OpenCV and Open3D release
the GIL in their C loops). Called from a pool thread they run serially, so a
task on the pool (the intrinsic stage's light fit) can use them without
waiting on its own pool. :func:`background` runs a whole step that the next
ones do not need on a thread of its own (the refinement's structure image
beside its depth fill, the lighting stage's segmentation beside the intrinsic
solve); :func:`prefetch_imports` imports heavy modules there
while the command reads its inputs.
"""

from __future__ import annotations

import os
import threading
from collections import deque
from concurrent.futures import ThreadPoolExecutor

__all__ = ["ENV", "available_cpus", "n_threads", "pool", "in_parallel", "imap", "background", "prefetch_imports",
           "trim_heap"]

#: Environment variable that caps the library's threads.
ENV = "GEO_RELIGHT_THREADS"


def available_cpus() -> int:
    """CPUs this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def n_threads(cap: int | None = None) -> int:
    """Threads for one parallel step: ``GEO_RELIGHT_THREADS`` if set, else the available CPUs, at most ``cap``.

    Raises
    ------
    ValueError
        If ``GEO_RELIGHT_THREADS`` is set but not an integer >= 1.
    """
    raw = os.environ.get(ENV, "").strip()
    if raw:
        try:
            n = int(raw)
        except ValueError:
            n = 0
        if n < 1:
            raise ValueError(f"{ENV} must be an integer >= 1, got {raw!r}")
    else:
        n = available_cpus()
    return max(1, min(n, cap) if cap else n)


_PREFIX = "geo_relight-worker"
_POOL: ThreadPoolExecutor | None = None
_BACKGROUND: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def pool() -> ThreadPoolExecutor:
    """The process-wide thread pool (:func:`n_threads` workers, created on first use)."""
    global _POOL
    with _POOL_LOCK:  # the pipeline may run on several threads at once (e.g. a threaded Dask scheduler)
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=n_threads(), thread_name_prefix=_PREFIX)
        return _POOL


def _forget_pool() -> None:
    # a forked child (multiprocessing, Dask workers) has no threads behind the parent's pool
    global _POOL, _POOL_LOCK, _BACKGROUND
    _POOL, _POOL_LOCK, _BACKGROUND = None, threading.Lock(), None


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def _serial() -> bool:
    return n_threads() == 1 or threading.current_thread().name.startswith(_PREFIX)


def in_parallel(fn, items) -> None:
    """Run ``fn(item)`` for every item, the first on this thread, the rest on the pool; re-raises errors."""
    items = list(items)
    if not items:
        return
    if _serial():
        for it in items:
            fn(it)
        return
    futures = [pool().submit(fn, it) for it in items[1:]]
    try:
        fn(items[0])
    finally:
        for fut in futures:
            fut.result()


def imap(fn, items, ahead: int | None = None):
    """``fn(item)`` for every item, yielded in order, up to ``ahead`` (default: the threads) computed at once.

    For steps whose pieces are large arrays (one per side window, say):
    memory holds at most ``ahead + 1`` results, unlike a full ``map``.
    """
    items = list(items)
    if _serial():
        for it in items:
            yield fn(it)
        return
    ahead = n_threads() if ahead is None else max(1, int(ahead))
    queue: deque = deque()
    nxt = 0
    try:
        while nxt < len(items) or queue:
            while nxt < len(items) and len(queue) < ahead:
                queue.append(pool().submit(fn, items[nxt]))
                nxt += 1
            yield queue.popleft().result()
    finally:
        for fut in queue:
            fut.cancel()


class _Deferred:
    """A call made when its result is asked for (:func:`background` on one thread)."""

    def __init__(self, fn, args, kwargs):
        self._call = (fn, args, kwargs)
        self._done = False
        self._value = None

    def result(self):
        if not self._done:
            fn, args, kwargs = self._call
            self._value, self._done, self._call = fn(*args, **kwargs), True, None
        return self._value


def background(fn, *args, **kwargs):
    """Start ``fn(*args, **kwargs)`` on a thread of its own, beside the pool; ``.result()`` waits for it.

    For a whole step that the next ones do not need (the refinement's
    structure image while the depth is filled): the pool's workers stay free
    for :func:`in_parallel`, and the step's own parallel pieces run serially on
    its thread. With one thread (``GEO_RELIGHT_THREADS=1``) or from a worker
    thread the call is deferred to ``.result()``, i.e. runs where it used to.
    Errors are raised by ``.result()``.
    """
    global _BACKGROUND
    if _serial():
        return _Deferred(fn, args, kwargs)
    with _POOL_LOCK:
        if _BACKGROUND is None:
            # as many as the pool: pipelines that run on several threads at once do not queue behind each other
            _BACKGROUND = ThreadPoolExecutor(max_workers=n_threads(), thread_name_prefix=_PREFIX + "-background")
        return _BACKGROUND.submit(fn, *args, **kwargs)


def _import_all(names) -> None:
    import importlib

    for name in names:
        try:
            importlib.import_module(name)
        except ImportError:  # the code that needs it raises its own error, where it is needed
            continue


def prefetch_imports(*names: str):
    """Import ``names`` (in order) on a background thread; a later ``import`` waits for it, never twice.

    A command that will need a heavy extension module (the ``relight`` CLI:
    SciPy's sparse solvers) starts its import while the main thread reads
    its inputs: loading extension libraries releases the GIL. Python's
    per-module import lock makes the main thread's own ``import`` of a
    module being imported wait for it. With one thread (``GEO_RELIGHT_THREADS=1``)
    nothing is started. Returns the :func:`background` future (or None).
    """
    if not names or _serial():
        return None
    return background(_import_all, names)


def trim_heap() -> bool:
    """Return the C heap's free pages to the system (glibc ``malloc_trim(0)``); False where there is none.

    Freed NumPy and SciPy buffers stay in the C allocator's heap, so the
    process's resident memory holds at its high-water mark; a step started on
    another thread (:func:`background`) allocates from that thread's own malloc
    arena and cannot reuse those pages, so its memory adds to that mark.
    :func:`geo_relight.scene.run_pipeline` trims before it starts the lighting
    stage's segmentation beside the intrinsic solve, which keeps the peak at
    what is live (measured in ``docs/notes/speed.md``). Written with ctypes
    because no library wraps it; a no-op (False) off glibc.
    """
    import ctypes

    try:
        return bool(ctypes.CDLL(None).malloc_trim(0))
    except (OSError, AttributeError):
        return False
