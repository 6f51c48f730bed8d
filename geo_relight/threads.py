"""How many threads the library's own parallel parts may use.

``GEO_RELIGHT_THREADS`` (an integer >= 1) limits them; the default is the CPUs
this process may run on (``os.sched_getaffinity``, which respects taskset,
cgroups' cpusets and Dask's worker pinning). Batch runs with several workers
per machine set it per worker so that workers times threads does not exceed
the cores.
"""

from __future__ import annotations

import os

__all__ = ["ENV", "available_cpus", "n_threads"]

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
