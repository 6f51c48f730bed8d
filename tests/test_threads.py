"""GEO_RELIGHT_THREADS caps the library's threads."""

import platform

import numpy as np
import pytest

from geo_relight import threads


def test_env_caps_threads(monkeypatch):
    monkeypatch.setenv(threads.ENV, "3")
    assert threads.n_threads() == 3
    assert threads.n_threads(cap=2) == 2
    monkeypatch.delenv(threads.ENV)
    assert threads.n_threads() == threads.available_cpus() >= 1


@pytest.mark.parametrize("bad", ["0", "-2", "two"])
def test_bad_env_is_a_clear_error(monkeypatch, bad):
    monkeypatch.setenv(threads.ENV, bad)
    with pytest.raises(ValueError, match="GEO_RELIGHT_THREADS must be an integer >= 1"):
        threads.n_threads()


def test_background_runs_beside_the_caller_and_defers_on_one_thread(monkeypatch):
    import threading

    monkeypatch.setenv(threads.ENV, "2")
    main = threading.current_thread().name
    job = threads.background(lambda a, b=0: (threading.current_thread().name, a + b), 1, b=2)
    name, value = job.result()
    assert value == 3 and name != main and name.startswith("geo_relight-worker")

    def boom():
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        threads.background(boom).result()
    monkeypatch.setenv(threads.ENV, "1")
    calls = []
    job = threads.background(lambda: calls.append(threading.current_thread().name) or len(calls))
    assert calls == []  # deferred: nothing runs until the result is asked for
    assert job.result() == 1 and job.result() == 1 and calls == [main]


def test_prefetch_imports_imports_beside_the_caller(monkeypatch):
    import sys

    monkeypatch.setenv(threads.ENV, "2")
    monkeypatch.delitem(sys.modules, "colorsys", raising=False)
    job = threads.prefetch_imports("colorsys", "geo_relight_no_such_module", "json")
    assert job.result() is None  # a missing module is left to the code that needs it: no error here
    assert "colorsys" in sys.modules
    monkeypatch.setenv(threads.ENV, "1")
    monkeypatch.delitem(sys.modules, "colorsys")
    assert threads.prefetch_imports("colorsys") is None and "colorsys" not in sys.modules  # one thread: nothing


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_trim_heap_returns_freed_pages():
    # 2000 buffers of 64 kB come from the heap (under the mmap threshold); freed, they stay resident
    # until trimmed (measured 149 -> 27 MB), because the last one pins the top of the heap
    def rss_mb():
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024

    bufs = [np.ones(8000) for _ in range(2000)]
    keep = bufs[-1]
    del bufs
    before = rss_mb()
    assert threads.trim_heap() is True
    assert rss_mb() < before - 60
    assert keep.sum() == 8000  # what is live is untouched
