"""The fleet's own failures: bad inputs or settings found before a run, a stopped run, and
an input's failure in one line."""
from __future__ import annotations

from ..bagio import BagError


def first_line(exc: BaseException) -> str:
    return (str(exc).strip() or "no details").splitlines()[0]


class FleetError(Exception):
    """Bad inputs or settings for a fleet run, found before anything is processed."""


class Interrupted(Exception):
    """The run was stopped (SIGINT / SIGTERM): the output in progress is dropped."""


def describe_error(exc: Exception) -> str:
    """An input's failure in one line: our errors' messages name the problem; any other
    exception is named by its type too."""
    if isinstance(exc, (BagError, ValueError, RuntimeError)):
        return str(exc)
    return f"{type(exc).__name__}: {exc}"
