"""Where a run's time and memory go: named steps, timed and summed, for ``report.json``'s ``profile``.

A run is one process whose steps follow one another, so one recorder per process serves: ``reset``
at the start of a run, ``step(name)`` around each piece of work that costs time (SIFT, matching,
each triangulation and bundle adjustment, keypoint adjustment, the held-out evidence, ...). Steps
nest: a triangulation inside the feature stage's physical-camera candidate is recorded as
``feature stage/physical cameras/triangulation``, and an outer step's time includes its inner
steps'. Repeated steps are summed (``calls`` says how many).
"""

from __future__ import annotations

import resource
import time
from collections.abc import Iterator
from contextlib import contextmanager

_stack: list[str] = []
_steps: dict[str, dict] = {}


def reset() -> None:
    """Forget every recorded step (a new run in this process)."""
    _stack.clear()
    _steps.clear()


def peak_rss_gib() -> float:
    """The process's peak resident memory so far (Linux: ru_maxrss in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


@contextmanager
def step(name: str) -> Iterator[None]:
    """Time the body as ``name`` inside the steps open around it."""
    _stack.append(name)
    key = "/".join(_stack)
    entry = _steps.setdefault(key, {"step": key, "calls": 0, "seconds": 0.0})  # in the order steps begin
    t0 = time.perf_counter()
    try:
        yield
    finally:
        _stack.pop()
        entry["calls"] += 1
        entry["seconds"] += time.perf_counter() - t0
        entry["peak_rss_gib"] = peak_rss_gib()  # the process's high-water mark when the step last ended


def recorded() -> list[dict]:
    """The steps that ended, in the order they first began (an outer step before its inner ones)."""
    return [dict(e) for e in _steps.values() if e["calls"]]
