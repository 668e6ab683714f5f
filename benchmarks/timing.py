"""Timing shared by the benchmarks that compare things side by side in one run."""

from __future__ import annotations

import statistics
import time
from typing import Callable, Sequence


def interleaved_medians(functions: Sequence[Callable[[], object]], repeats: int) -> list[float]:
    """Median seconds of each function, called in turn `repeats` times (after one warm-up each), so
    that a shared machine's load changes hit all of them alike."""
    for function in functions:
        function()
    times: list[list[float]] = [[] for _ in functions]
    for _ in range(repeats):
        for function, record in zip(functions, times):
            start = time.perf_counter()
            function()
            record.append(time.perf_counter() - start)
    return [statistics.median(record) for record in times]
