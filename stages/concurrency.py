"""Run independent per-surface work on all cores.

VTK filters and SimpleITK release the GIL while they compute, so threads give
a real speed-up for per-part loops (two windowed-sinc smoothings of 1.3 M faces:
1.43 s serial, 0.86 s threaded on this 2-core machine). Libraries with global
state must be called under their lock below; fast-simplification (global C++ state, the
decimation's largest cost) can instead run in forked worker processes, in parallel
(:func:`simplify_processes`).
"""

from __future__ import annotations

import multiprocessing
import os
import threading
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Any, TypeVar

import numpy as np

__all__ = [
    "FAST_SIMPLIFICATION_LOCK",
    "PYMESHLAB_LOCK",
    "in_background",
    "kdtree_workers",
    "map_threads",
    "simplify",
    "simplify_processes",
    "thread_budget",
]

#: pymeshlab (MeshLab's plugin manager) is not thread-safe: hold this around its calls, and
#: prefer the main thread (calls from worker threads corrupted the heap here even one at a time).
PYMESHLAB_LOCK = threading.Lock()
#: fast-simplification keeps its mesh in global C++ vectors (it derives from
#: sp4cerat's Fast-Quadric-Mesh-Simplification): two calls at once corrupt the heap.
FAST_SIMPLIFICATION_LOCK = threading.Lock()

T = TypeVar("T")
R = TypeVar("R")


def thread_budget() -> int:
    """Cores this run may use: ``$HEADMODEL_THREADS`` (set by cohort runs), else all.

    Returns
    -------
    int
        At least 1.
    """
    env = os.environ.get("HEADMODEL_THREADS")
    return max(1, int(env) if env else (os.cpu_count() or 1))


#: a KD-tree query splits into threads only from this many points: scipy starts Python threads per
#: query, which below ~10 k points cost more than they save (2 000 points: 2.8 ms on one thread, 4.1 on
#: two; 50 000: 69 against 39 ms), and the template fit makes ~500 queries of a few thousand
#: (fit_template on the bundled phantom, three runs each, alternated: 6.63-6.76 s against 6.65-7.70)
KDTREE_PARALLEL_MIN_POINTS = 20_000


def kdtree_workers(n_points: int) -> int:
    """``workers`` for a ``cKDTree.query`` of ``n_points`` points: the thread budget, for large queries.

    Parameters
    ----------
    n_points : int
        The number of query points.

    Returns
    -------
    int
        :func:`thread_budget` from :data:`KDTREE_PARALLEL_MIN_POINTS` points on, else 1.
    """
    return thread_budget() if n_points >= KDTREE_PARALLEL_MIN_POINTS else 1


def in_background(fn: Callable[..., R], *args: Any) -> Callable[[], R]:
    """Start ``fn(*args)`` on a thread and return a function that waits for its result.

    The thread is started when the budget has two cores; with one core ``fn`` runs when the result is
    asked for.

    Parameters
    ----------
    fn : callable
        The work.
    *args
        Its positional arguments.

    Returns
    -------
    callable () -> object
        Returns ``fn``'s result, re-raising its exception.

    Examples
    --------
    >>> result = in_background(sum, [1, 2, 3])
    >>> result()
    6
    """
    if thread_budget() < 2:
        return lambda: fn(*args)
    ex = ThreadPoolExecutor(max_workers=1)
    fut = ex.submit(fn, *args)
    ex.shutdown(wait=False)  # the thread ends with its one task
    return fut.result


def map_threads(fn: Callable[[T], R], items: Iterable[T], workers: int | None = None) -> list[R]:
    """``[fn(x) for x in items]`` on a thread pool, in order; the first exception is re-raised.

    ``$HEADMODEL_THREADS`` caps the number of threads (1: run serially).

    Parameters
    ----------
    fn : callable (T) -> R
        The work per item (a VTK filter or SimpleITK call, which release the GIL).
    items : iterable of T
        The items.
    workers : int, optional
        Threads to use; default the number of items, at most :func:`thread_budget`.

    Returns
    -------
    list of R
        The results, in the items' order.

    Examples
    --------
    >>> map_threads(len, ["skin", "mandible"])
    [4, 8]
    """
    items = list(items)
    n = workers or min(len(items), thread_budget())
    if n <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(max_workers=n) as ex:
        return list(ex.map(fn, items))


_SIMPLIFY_POOL: Any = None  # a multiprocessing pool while simplify_processes() is active


@contextmanager
def simplify_processes(jobs: int) -> Iterator[None]:
    """Within this block :func:`simplify` runs in up to ``jobs`` worker processes.

    The number of processes is capped by the thread budget, so several surfaces decimate at once.
    The workers are forked here, from the calling (main) thread, before any worker thread starts,
    and only ever run fast-simplification. Without ``fork`` (Windows, macOS' default), with a
    budget of one, or inside another such block, calls stay in this process, one at a time under the lock.

    Parameters
    ----------
    jobs : int
        The number of worker processes wanted.

    Yields
    ------
    None
    """
    global _SIMPLIFY_POOL
    n = min(jobs, thread_budget())
    if n < 2 or _SIMPLIFY_POOL is not None or "fork" not in multiprocessing.get_all_start_methods():
        yield
        return
    pool = multiprocessing.get_context("fork").Pool(n)
    _SIMPLIFY_POOL = pool
    try:
        yield
    finally:
        _SIMPLIFY_POOL = None
        pool.terminate()
        pool.join()


def simplify(points: np.ndarray, faces: np.ndarray, **kwargs: Any) -> tuple[np.ndarray, np.ndarray]:
    """``fast_simplification.simplify``, in a worker process or under the lock.

    In a worker process when :func:`simplify_processes` is active, else here under
    :data:`FAST_SIMPLIFICATION_LOCK`.

    Parameters
    ----------
    points : (N, 3) float64 ndarray
        Vertex positions (mm); writable and contiguous.
    faces : (M, 3) int ndarray
        Triangle vertex indices; writable and contiguous.
    **kwargs
        ``fast_simplification.simplify``'s keywords (``target_reduction``, ``agg``, ...).

    Returns
    -------
    points : (N', 3) float64 ndarray
        The simplified vertices.
    faces : (M', 3) int ndarray
        The simplified triangles.
    """
    pool = _SIMPLIFY_POOL
    if pool is not None:
        return pool.apply(_simplify_here, (points, faces), kwargs)
    with FAST_SIMPLIFICATION_LOCK:
        return _simplify_here(points, faces, **kwargs)


def _simplify_here(points: np.ndarray, faces: np.ndarray, **kwargs: Any) -> tuple[np.ndarray, np.ndarray]:
    # module level, so a worker can be handed it (fast_simplification.simplify is a local wrapper)
    import fast_simplification

    return fast_simplification.simplify(points, faces, **kwargs)
