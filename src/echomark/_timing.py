"""Stage timings for benchmarks: ``lap = stage_timer(timings)`` then ``lap("stage")`` after each stage."""

from __future__ import annotations

from time import perf_counter
from typing import Callable


def stage_timer(timings: dict | None) -> Callable[[str], None]:
    """A function that adds the seconds since its last call (or its creation) to ``timings[name]``;
    it does nothing when ``timings`` is None."""
    if timings is None:
        return lambda name: None
    clock = [perf_counter()]

    def lap(name: str) -> None:
        now = perf_counter()
        timings[name] = timings.get(name, 0.0) + now - clock[0]
        clock[0] = now

    return lap
