"""GEO_RELIGHT_THREADS caps the library's threads."""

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
