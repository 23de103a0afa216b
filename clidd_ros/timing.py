"""Deadline-bounded repeated timing and the timing caches, shared by `clidd-bench`,
`variant: auto` and `backend: auto`.

Latency statistics use numpy's default (linear) percentile; with n samples, p99 is close to
the maximum unless n >= 100, which the benchmark tables state next to the figure.
"""
from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path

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


def time_in_turn(calls: dict[str, Callable[[int], object]], rounds: int,
                 clock: Clock = time.perf_counter) -> dict[str, list[float]]:
    """Latencies (ms) of each call over ``rounds`` rounds of one call each, after one warm-up
    call each; the order is reversed every other round, so a change of load from other jobs
    hits every candidate alike. ``call(index)`` gets the round's index (e.g. to pick an image).
    """
    for call in calls.values():
        call(0)
    latencies: dict[str, list[float]] = {name: [] for name in calls}
    names = list(calls)
    for index in range(rounds):
        for name in names if index % 2 == 0 else names[::-1]:
            start = clock()
            calls[name](index)
            latencies[name].append((clock() - start) * 1e3)
    return latencies


def wait_until(predicate: Callable[[], object], timeout: float = 10.0,
               period: float = 0.01) -> bool:
    """Poll ``predicate`` every ``period`` s until it is true (True) or ``timeout`` s pass
    (False)."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(period)
    return True


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def user_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/clidd_ros``, by default ``~/.cache/clidd_ros``: timings and graphs."""
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "clidd_ros"


def read_json_cache(path: Path, version: int) -> dict:
    """A timing cache of ``version``; {} when absent, unreadable or of another version."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return {}  # absent or unreadable: time again (and rewrite it)
    return data if isinstance(data, dict) and data.get("version") == version else {}


def write_json_cache(path: Path, data: dict) -> None:
    """Write atomically (a temporary file renamed into place: concurrent readers never see
    half a file); a read-only home only costs timing again next start-up."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
        tmp.replace(path)
    except OSError:
        pass
