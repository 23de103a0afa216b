"""``backend: auto`` on the CPU: the fastest of torch and the installed engines, per network size
and input kind.

The Extractor asks :func:`decide` on the first frame of each network size and input kind (uint8
gray or RGB, at the network size or resized, a float batch: each goes into another engine
graph, so each is timed and decided apart). It times every
candidate (``torch``, then each installed engine) on that frame itself, with the extractor's
own network and settings: one untimed warm-up call per candidate (an engine opens its graphs
there, exporting them into the engine cache when missing), then rounds of one call per
candidate, interleaved so that load from other processes falls on all of them alike, for
``ROUNDS`` rounds or until ``TIME_LIMIT_S`` has passed (at least ``MIN_ROUNDS``). The fastest
median wins; torch keeps a tie within ``TIE_MARGIN`` (it is the reference).

An engine that fails there (its graphs do not export, compile or open, or a call raises) is
dropped with one warning and the choice is made among the others; torch failing is the frame's
failure. The failure is cached like a timing, so a restart does not try that engine again until
the key changes (another engine or torch version, other export code) or the cache file is
deleted (after a transient failure, e.g. a full disk while exporting).

The timings are cached per machine, variant, network size, input kind, keypoint settings,
threads, package versions and export code in ``backend_timings.json`` beside ``variant:
auto``'s cache, so a restart decides without timing (the chosen engine's graphs still come from
the engine cache).

``$CLIDD_CPU_BACKEND`` (torch, onnxruntime or openvino) pins what auto means on the CPU without
timing: for a fleet of identical machines, or to keep a process on the reference path. A pinned
engine that is not installed is an error when the Extractor is built, not on each frame.
Without an engine installed auto is torch, with a warning naming ``pip install .[engines]``.
"""
from __future__ import annotations

import logging
import math
import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from importlib import metadata
from pathlib import Path

from ..backends import (
    ENGINES,
    INSTALL_HINT,
    EngineUnavailable,
    engine_installed,
    installed_engines,
)
from ..timing import Clock, percentile, read_json_cache, user_cache_dir, write_json_cache
from . import export_code_sha256

PIN_ENV = "CLIDD_CPU_BACKEND"
CACHE_ENV = "CLIDD_BACKEND_CACHE"
CACHE_VERSION = 2  # 2: failed engines recorded as {"error": reason}
ROUNDS = 10
MIN_ROUNDS = 3
TIME_LIMIT_S = 5.0
TIE_MARGIN = 0.02  # an engine must be 2 % faster than torch to replace the reference

log = logging.getLogger("clidd_ros.backend")


@dataclass
class BackendTiming:
    """One candidate's latency on the deciding frame; ``error``: why it was dropped instead."""

    backend: str
    p50_ms: float
    p90_ms: float
    runs: int
    cached: bool = False
    error: str = ""

    @classmethod
    def failed(cls, backend: str, error: str, cached: bool = False) -> BackendTiming:
        return cls(backend, math.nan, math.nan, 0, cached, error)


@dataclass
class BackendDecision:
    """What ``backend: auto`` chose for one network size and input kind, and from what."""

    backend: str
    net_size: tuple[int, int]
    reason: str
    table: list[BackendTiming] = field(default_factory=list)
    key: str = ""
    elapsed_s: float = 0.0
    input_kind: str = ""

    @property
    def label(self) -> str:
        """``WxH`` and the input kind: what the decision is for."""
        height, width = self.net_size
        return f"{width}x{height}" + (f" {self.input_kind}" if self.input_kind else "")

    def table_lines(self) -> list[str]:
        lines = [f"backend auto at {self.label}: {self.reason}"]
        if self.table:
            lines.append(f"  {'backend':<12}{'p50 ms':>9}{'p90 ms':>9}{'runs':>6}  source")
            for row in self.table:
                source = "cache" if row.cached else "timed"
                if row.error:
                    lines.append(f"  {row.backend:<12}{'-':>9}{'-':>9}{0:>6}  {source}  "
                                 f"dropped: {row.error}")
                    continue
                mark = "  <- chosen" if row.backend == self.backend else ""
                lines.append(f"  {row.backend:<12}{row.p50_ms:>9.2f}{row.p90_ms:>9.2f}"
                             f"{row.runs:>6}  {source}{mark}")
        return lines

    def as_dict(self) -> dict:
        return asdict(self)


def pinned() -> str | None:
    """The backend ``$CLIDD_CPU_BACKEND`` pins auto to on the CPU: ValueError when it is not a
    backend, EngineUnavailable when it names an engine that is not installed."""
    value = os.environ.get(PIN_ENV, "").strip()
    if not value:
        return None
    if value not in ("torch", *ENGINES):
        raise ValueError(f"${PIN_ENV} must be torch, onnxruntime or openvino, got {value!r}")
    if value != "torch" and not engine_installed(value):
        raise EngineUnavailable(f"${PIN_ENV}={value} pins backend auto to {value}, which is not "
                                f"installed: {INSTALL_HINT} (or pip install {value}), or unset "
                                f"${PIN_ENV}")
    return value


def candidates() -> tuple[str, ...]:
    return ("torch", *installed_engines())


def cache_file() -> Path:
    """``$CLIDD_BACKEND_CACHE``, else ``backend_timings.json`` in the user cache folder."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    return user_cache_dir() / "backend_timings.json"


def _version(package: str) -> str:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return "none"


def cache_key(variant: str, net_size: tuple[int, int], input_kind: str, max_keypoints: int,
              nms_radius: int, subpixel: bool, threads: int) -> str:
    height, width = net_size
    hardware = f"{platform.processor() or platform.machine()} x{os.cpu_count()}"
    versions = ",".join(f"{name}{_version(name)}" for name in ("torch", *ENGINES))
    return (f"{platform.node() or 'host'}/{hardware}/{variant}/{height}x{width}/{input_kind}/"
            f"kp{max_keypoints}/nms{nms_radius}/sub{int(subpixel)}/t{threads}/{versions}/"
            f"export{export_code_sha256()[:12]}")


def choose(table: Sequence[BackendTiming]) -> tuple[str, str]:
    """(backend, reason): the fastest median of the rows without an error; torch unless an
    engine beats it by TIE_MARGIN."""
    working = [row for row in table if not row.error]
    by_name = {row.backend: row for row in working}
    fastest = min(working, key=lambda row: row.p50_ms)
    torch_row = by_name.get("torch")
    if torch_row is not None and fastest.p50_ms > torch_row.p50_ms * (1 - TIE_MARGIN):
        fastest = torch_row
    others = ", ".join(f"{row.backend} {row.p50_ms:.2f}" for row in working
                       if row is not fastest)
    reason = f"chose {fastest.backend} (p50 {fastest.p50_ms:.2f} ms" + (
        f"; {others} ms)" if others else ")")
    dropped = ", ".join(row.backend for row in table if row.error)
    return fastest.backend, reason + (f"; dropped {dropped} (failed)" if dropped else "")


def _one_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0]}" if lines else type(exc).__name__


def time_interleaved(calls: dict[str, Callable[[], object]], *, rounds: int = ROUNDS,
                     min_rounds: int = MIN_ROUNDS, time_limit_s: float = TIME_LIMIT_S,
                     clock: Clock = time.perf_counter) -> list[BackendTiming]:
    """One warm-up call each, then rounds of one timed call per backend (see module doc).

    An engine whose call raises is dropped from the rounds and its row holds the error; torch
    raising is raised (it is the reference: the frame itself is at fault)."""
    errors: dict[str, str] = {}

    def run(name: str, call: Callable[[], object]) -> bool:
        try:
            call()
        except Exception as exc:  # whatever an engine raises: export, compile, open or run
            if name == "torch":
                raise
            errors[name] = _one_line(exc)
            log.warning("backend auto: %s dropped, it failed: %s", name, errors[name])
            return False
        return True

    for name, call in calls.items():
        run(name, call)
    latencies: dict[str, list[float]] = {name: [] for name in calls}
    deadline = clock() + time_limit_s
    for done in range(rounds):
        if done >= min_rounds and clock() > deadline:
            break
        for name, call in calls.items():
            if name in errors:
                continue
            start = clock()
            if run(name, call):
                latencies[name].append((clock() - start) * 1e3)
    return [BackendTiming.failed(name, errors[name]) if name in errors else
            BackendTiming(name, percentile(times, 50), percentile(times, 90), len(times))
            for name, times in latencies.items()]


def _row_from_cache(name: str, row: object) -> BackendTiming | None:
    """A cached row, None when it is missing or damaged."""
    if not isinstance(row, dict):
        return None
    try:
        if "error" in row:
            return BackendTiming.failed(name, str(row["error"]), cached=True)
        return BackendTiming(name, float(row["p50_ms"]), float(row["p90_ms"]), int(row["runs"]),
                             cached=True)
    except (KeyError, TypeError, ValueError):
        return None


def _row_to_cache(row: BackendTiming) -> dict:
    if row.error:
        return {"error": row.error}
    return {"p50_ms": row.p50_ms, "p90_ms": row.p90_ms, "runs": row.runs}


def decide(net_size: tuple[int, int], key: str, make_call: Callable[[str], Callable[[], object]],
           *, input_kind: str = "", use_cache: bool = True, cache_path: Path | None = None,
           clock: Clock = time.perf_counter) -> BackendDecision:
    """The backend for ``net_size`` and ``input_kind``: pinned, torch without engines, else
    cached or timed (``key``: the cache key, :func:`cache_key`).

    ``make_call(backend)`` returns one extraction of the frame with that backend.
    """
    started = clock()
    fixed = pinned()
    if fixed is not None:
        return BackendDecision(fixed, net_size, f"{fixed}, pinned by ${PIN_ENV}", key=key,
                               input_kind=input_kind)
    names = candidates()
    if len(names) == 1:
        reason = (f"torch: no CPU engine (onnxruntime, openvino) is installed; {INSTALL_HINT} "
                  "for the faster ones")
        log.warning("backend auto: %s", reason)
        return BackendDecision("torch", net_size, reason, key=key, input_kind=input_kind)
    path = cache_path or cache_file()
    cache = read_json_cache(path, CACHE_VERSION) if use_cache else {}
    entries = cache.get("entries", {})
    entry = entries.get(key)
    cached = ([_row_from_cache(name, entry.get(name)) for name in names]
              if isinstance(entry, dict) else [None])
    if all(row is not None for row in cached):
        for row in cached:
            if row.error:
                log.warning("backend auto: %s dropped, it failed on this machine before (%s; "
                            "cached in %s)", row.backend, row.error, path)
        backend, reason = choose(cached)
        return BackendDecision(backend, net_size, reason, cached, key, clock() - started,
                               input_kind)
    table = time_interleaved({name: make_call(name) for name in names})
    backend, reason = choose(table)
    if use_cache:
        entries = {**entries, key: {row.backend: _row_to_cache(row) for row in table}}
        write_json_cache(path, {"version": CACHE_VERSION, "entries": entries})
    return BackendDecision(backend, net_size, reason, table, key, clock() - started, input_kind)


__all__ = ["PIN_ENV", "BackendDecision", "BackendTiming", "cache_file", "cache_key",
           "candidates", "choose", "decide", "pinned", "time_interleaved"]
