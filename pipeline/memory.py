"""This process's peak resident memory, measured the same way everywhere (runner, batch, benchmarks).

On Linux the high-water mark is read from ``/proc/self/status`` (``VmHWM``), not from
``getrusage``: ``ru_maxrss`` survives ``execve``, so a process started by a large parent
(a benchmark driver that has just generated a 512³ phantom, a Dask worker) reports the
parent's peak as its own — a CT benchmark child read 2.29 GiB that way against its own
1.23 GiB. ``VmHWM`` belongs to the process's own address space, made new by ``execve``,
and can be reset (:func:`reset_peak`) to measure one block (the runner does, per stage);
:func:`process_peak_rss_mib` is the peak over the whole process all the same. Elsewhere
``ru_maxrss`` (kB on Linux, bytes on macOS) is the fallback.
"""

from __future__ import annotations

import contextlib
import resource
import sys

__all__ = ["peak_rss_mib", "process_peak_rss_mib", "reset_peak"]

#: the highest peak before the last reset (MiB)
_before_reset_mib = 0.0


def _vm_hwm_mib() -> float | None:
    with contextlib.suppress(OSError), open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0  # kB
    return None


def peak_rss_mib() -> float:
    """Peak resident memory of this process since it started or since :func:`reset_peak`.

    Returns
    -------
    float
        The high-water mark in MiB (``VmHWM`` on Linux, else ``ru_maxrss``).
    """
    hwm = _vm_hwm_mib()
    if hwm is not None:
        return hwm
    r = float(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
    return r / 1024.0**2 if sys.platform == "darwin" else r / 1024.0


def reset_peak() -> bool:
    """Reset the high-water mark to the current resident size (Linux).

    The peak before the reset is kept for :func:`process_peak_rss_mib`.

    Returns
    -------
    bool
        True when the mark was reset, False where it cannot be (no ``/proc/self/clear_refs``).
    """
    global _before_reset_mib
    _before_reset_mib = max(_before_reset_mib, peak_rss_mib())
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        return False
    return True


def process_peak_rss_mib() -> float:
    """Peak resident memory of this process since it started, across :func:`reset_peak` calls.

    Returns
    -------
    float
        The peak in MiB.
    """
    return max(_before_reset_mib, peak_rss_mib())
