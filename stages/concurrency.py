"""Run independent per-surface work on all cores.

VTK filters and SimpleITK release the GIL while they compute, so threads give
a real speed-up for per-part loops (two windowed-sinc smoothings of 1.3 M faces:
1.43 s serial, 0.86 s threaded on this 2-core machine). Libraries with global
state must be called under their lock below.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

__all__ = ["FAST_SIMPLIFICATION_LOCK", "PYMESHLAB_LOCK", "map_threads"]

#: pymeshlab (MeshLab's plugin manager) is not thread-safe: hold this around its calls, and
#: prefer the main thread (calls from worker threads corrupted the heap here even one at a time).
PYMESHLAB_LOCK = threading.Lock()
#: fast-simplification keeps its mesh in global C++ vectors (it derives from
#: sp4cerat's Fast-Quadric-Mesh-Simplification): two calls at once corrupt the heap.
FAST_SIMPLIFICATION_LOCK = threading.Lock()

T = TypeVar("T")
R = TypeVar("R")


def map_threads(fn: Callable[[T], R], items: Iterable[T], workers: int | None = None) -> list[R]:
    """``[fn(x) for x in items]`` on a thread pool, in order; the first exception is re-raised.

    ``$HEADMODEL_THREADS`` caps the number of threads (1: run serially).
    """
    items = list(items)
    env = os.environ.get("HEADMODEL_THREADS")
    n = workers or min(len(items), int(env) if env else (os.cpu_count() or 1))
    if n <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(max_workers=n) as ex:
        return list(ex.map(fn, items))
