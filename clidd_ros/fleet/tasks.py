"""A fleet run's units of work: a whole bag or a range of its frames (:class:`Task`), planned
per input (:func:`plan_tasks`) and queued longest input first (:func:`order_tasks`), with
what a task brings back (:class:`TaskResult`) and the frames done so far
(:class:`ProgressBoard`)."""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from ..bagio import BagReader
from ..bagtools.process import FrameRange, RecordedBag, TopicStats
from .inputs import Job
from .resume import FleetSettings

PROGRESS_PERIOD_S = 0.25  # how often a worker reports its frames and the Ray engine polls


@dataclass(frozen=True)
class Task:
    job: Job
    frames: FrameRange = FrameRange()
    chunk: int = 0  # index among the chunks of the job
    chunks: int = 1  # 1: the whole bag, the task writes the output itself

    @property
    def key(self) -> str:
        return f"{self.job.name}#{self.chunk}"


@dataclass
class TaskResult:
    worker: str
    seconds: float = 0.0
    topics: dict[str, TopicStats] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    error: str | None = None
    stale_partials: int = 0
    recorded: RecordedBag | None = None  # chunks only: the new messages
    frames: list[tuple[str, int, int]] = field(default_factory=list)  # see RangeOutput



class ProgressBoard:
    """Frames done per task, for the one progress bar. Set, not added, so that a task run
    again after its worker died counts from 0 again rather than twice."""

    def __init__(self, on_change: Callable[[int], None] | None = None):
        self._done: dict[str, int] = {}
        self._on_change = on_change

    def report(self, key: str, frames: int) -> None:
        self._done[key] = frames
        if self._on_change is not None:
            self._on_change(self.total())

    def total(self) -> int:
        return sum(self._done.values())



def plan_tasks(job: Job, settings: FleetSettings,
               chunk_frames: int | None) -> tuple[list[Task], int]:
    """The tasks of one input and its image frame count (from the bag's metadata)."""
    with BagReader(job.input) as reader:
        topics = reader.select_image_topics(settings.topics)
        frames = sum(reader.topics()[t].count for t in topics)
        if not chunk_frames or frames <= chunk_frames:
            return [Task(job)], frames
        starts = []  # (log time, frames before it at that time) of each chunk's first frame
        previous, same_time = None, 0
        for index, (_, timestamp, _) in enumerate(reader.messages(
                reader.connections_for(topics))):
            same_time = same_time + 1 if timestamp == previous else 0
            previous = timestamp
            if index % chunk_frames == 0:
                starts.append((timestamp, same_time))
    count = len(starts)
    return [Task(job, FrameRange(k * chunk_frames, None if k == count - 1
                                 else (k + 1) * chunk_frames, *starts[k]), k, count)
            for k in range(count)], frames



def order_tasks(tasks: list[Task], job_frames: dict[Job, int]) -> list[Task]:
    """Longest inputs first (they decide when the last worker finishes), equal ones in their
    given order, and the chunks of an input together and in order: each output is complete
    as early as it can be, so an interruption loses as little as it can."""
    rank = {job: k for k, job in enumerate(sorted(job_frames, key=lambda j: -job_frames[j]))}
    return sorted(tasks, key=lambda t: (rank[t.job], t.chunk))
