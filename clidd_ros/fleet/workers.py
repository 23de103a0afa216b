"""A fleet worker: one process that loads the Extractor once and runs tasks, here or as a Ray
actor."""
from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable

from ..bagio import BagReader, BagWriter
from ..bagtools.process import BagProcessor
from ..runtime import tune_allocator
from .errors import Interrupted, describe_error
from .resume import FleetSettings, fleet_custom_data, remove_stale_partials
from .tasks import PROGRESS_PERIOD_S, ProgressBoard, Task, TaskResult


class FleetWorker:
    """One process's worker: loads the Extractor once (:meth:`load`, or the first task) and
    runs tasks. As a Ray actor every call runs on the actor's main thread, the model's load
    included (docs/nodes.md, "One thread for torch")."""

    def __init__(self, settings: FleetSettings, name: str,
                 stop: Callable[[], bool] = lambda: False):
        tune_allocator()  # as in every clidd-bag process: feature maps reused from the heap
        self.settings = settings
        self.settings_digest = settings.digest()
        self.name = f"{name}@{socket.gethostname()}"
        self.stop = stop
        self._processor: BagProcessor | None = None

    def load(self) -> tuple[str | None, str, int]:
        """(the settings error, or None), this worker's name and pid."""
        try:
            self._ready()
        except (ValueError, RuntimeError) as exc:  # bad settings, WeightsError, no CUDA
            return str(exc), self.name, os.getpid()
        return None, self.name, os.getpid()

    def _ready(self) -> BagProcessor:
        if self._processor is None:
            if self.settings.threads:
                import torch

                torch.set_num_threads(self.settings.threads)
            s = self.settings
            self._processor = BagProcessor(s.extractor, s.matching, s.descriptor_encoding, s.vo)
        return self._processor

    def run(self, task: Task, board) -> TaskResult:
        """``board``: the ProgressBoard (a Ray actor's handle on Ray) for the frames done."""
        start = time.perf_counter()
        result = TaskResult(self.name)
        try:
            self._run(task, result, board)
        except Interrupted:
            raise
        except Exception as exc:  # e.g. OSError (disk full): this input fails, the run goes on
            result.error = describe_error(exc)
        result.seconds = time.perf_counter() - start
        return result

    def _run(self, task: Task, result: TaskResult, board) -> None:
        processor = self._ready()
        frames_done = 0
        last_report = time.monotonic()

        def on_frame() -> None:
            nonlocal frames_done, last_report
            frames_done += 1
            if time.monotonic() - last_report >= PROGRESS_PERIOD_S:
                self._report(board, task.key, frames_done)
                last_report = time.monotonic()

        self._report(board, task.key, 0)
        with BagReader(task.job.input) as reader:
            topics = reader.select_image_topics(self.settings.topics)
            if task.chunks > 1:
                done = processor.run_range(reader, topics, task.frames, on_frame, self.stop,
                                           result.warnings.append)
                result.recorded, result.frames = done.recorded, done.frames
            else:
                result.stale_partials = remove_stale_partials(task.job.output)
                custom = fleet_custom_data(task.job, self.settings, self.settings_digest)
                with BagWriter(task.job.output, overwrite=True, custom_data=custom) as bag:
                    done = processor.run(reader, bag, topics, on_frame, self.stop,
                                         result.warnings.append)
                    if done.interrupted:
                        raise Interrupted  # drops the half-written bag
        if done.interrupted:
            raise Interrupted
        result.topics = done.topics
        self._report(board, task.key, frames_done)

    def _report(self, board: ProgressBoard, key: str, frames: int) -> None:
        board.report(key, frames)


class RayFleetWorker(FleetWorker):
    """:class:`FleetWorker` as a Ray actor: progress goes to a ProgressBoard actor."""

    def _report(self, board, key: str, frames: int) -> None:
        board.report.remote(key, frames)
