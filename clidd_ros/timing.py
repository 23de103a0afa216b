"""Deadline-bounded repeated timing, shared by `clidd-bench` and `variant: auto`.

Latency statistics use numpy's default (linear) percentile; with n samples, p99 is close to
the maximum unless n >= 100, which the benchmark tables state next to the figure.
"""
from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

Clock = Callable[[], float]  # seconds, monotonic


def time_calls(call: Callable[[], object], max_runs: int, *, deadline: float | None = None,
               clock: Clock = time.perf_counter, min_runs: int = 1,
               on_result: Callable[[object], None] | None = None,
               stop: Callable[[list[float]], bool] | None = None) -> list[float]:
    """Latencies (ms) of up to ``max_runs`` calls of ``call`` after one untimed warm-up call.

    With a ``deadline`` (in ``clock`` seconds) a call is not started when the previous one
    (the warm-up for the first) says it would end past the deadline, except that ``min_runs``
    calls are always made. ``on_result`` receives each timed call's return value; ``stop``
    gets the latencies so far after each call and ends the timing when it returns True.
    """
    start = clock()
    call()
    estimate = clock() - start
    latencies: list[float] = []
    while len(latencies) < max_runs:
        if (deadline is not None and len(latencies) >= min_runs
                and clock() + estimate > deadline):
            break
        start = clock()
        result = call()
        estimate = clock() - start
        latencies.append(estimate * 1e3)
        if on_result is not None:
            on_result(result)
        if stop is not None and stop(latencies):
            break
    return latencies


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")
