"""A fleet run from start to end (:func:`run_fleet`): the variant chosen once, the tasks
planned, run on an engine and folded into each input's row and output."""
from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable
from pathlib import Path

from tqdm import tqdm

from ..bagio import BagError, BagReader
from ..bagio.messages import TYPES
from ..bagtools.process import POINTCLOUD2
from ..pipeline import AUTO_VARIANT, ExtractorSettings, FeaturePipeline, MalformedInput
from ..vo import VOSettings
from .chunks import ChunkedOutput
from .engines import LocalEngine, RayEngine
from .errors import FleetError, Interrupted, describe_error
from .inputs import Job
from .resume import FleetSettings, why_outdated
from .summary import FleetSummary, InputRow
from .tasks import Task, TaskResult, order_tasks, plan_tasks

WARNINGS_SHOWN = 3  # per input; the rest are counted


def choose_variant(jobs: list[Job], settings: FleetSettings) -> tuple[FleetSettings, str | None]:
    """``variant: auto`` decided once for the whole run, here (with ``threads`` torch threads
    when set), at the size of the first image of the first input that has a usable one: the
    settings with the chosen variant, which every worker then loads, and the choice in
    words. Other settings come back as they are, with None."""
    if settings.extractor.variant != AUTO_VARIANT:
        return settings, None
    if settings.threads:
        import torch

        torch.set_num_threads(settings.threads)
    pipeline = FeaturePipeline(settings.extractor, features_cls=TYPES[POINTCLOUD2])
    for job in jobs:
        try:
            with BagReader(job.input) as reader:
                images = reader.messages(reader.connections_for(
                    reader.select_image_topics(settings.topics)))
                conn, _, raw = next(images)
                frame = pipeline.process(reader.deserialize(raw, conn.msgtype))
        except (BagError, MalformedInput, StopIteration):
            continue  # that input fails on its own later, or has no image to time with
        extractor = dataclasses.replace(settings.extractor, variant=frame.variant)
        height, width = frame.image.shape[:2]
        return (dataclasses.replace(settings, extractor=extractor),
                f"{frame.variant}, chosen at {width}x{height} ({frame.decision.reason})")
    return settings, None



def check_options(jobs: list[Job], extractor: ExtractorSettings, vo: VOSettings | None,
                  chunk_frames: int | None, workers: int | None, overwrite: bool,
                  resume: bool) -> None:
    """FleetError for options that cannot work together, before anything runs."""
    if chunk_frames is not None and chunk_frames < 1:
        raise FleetError(f"--chunk-frames must be >= 1, got {chunk_frames}")
    if workers is not None and workers < 1:
        raise FleetError(f"--workers must be >= 1, got {workers}")
    if chunk_frames and vo is not None:
        raise FleetError("--vo cannot be chunked: each pose chains every frame before it; "
                         "drop --chunk-frames")
    if resume and extractor.weights == "random":
        raise FleetError("--resume cannot trust outputs of --weights random (every run draws "
                         "new weights); save one draw (torch.save of a state dict) and pass "
                         "its path")
    existing = [job.output for job in jobs if job.output.exists()]
    if existing and not (overwrite or resume):
        shown = ", ".join(map(str, existing[:3])) + (" ..." if len(existing) > 3 else "")
        raise FleetError(f"{len(existing)} outputs exist already ({shown}); pass --resume to "
                         "skip the up-to-date ones or --overwrite to replace them")


def run_fleet(jobs: list[Job], out_dir: Path, settings: FleetSettings, engine: str = "local",
              workers: int | None = None, ray_address: str | None = None,
              chunk_frames: int | None = None, resume: bool = False, progress: bool = True,
              stop: Callable[[], bool] = lambda: False,
              engine_ready: Callable[[object], None] = lambda engine: None,
              ray_worker_class: type | None = None) -> FleetSummary:
    """Process ``jobs`` (see :mod:`clidd_ros.fleet`; :func:`check_options` first), replacing
    outputs that exist unless ``resume`` finds them up to date. FleetError for bad settings,
    before any output is written. ``engine_ready(engine)`` is called once the workers are up;
    ``ray_worker_class``: see :class:`RayEngine`."""
    start = time.perf_counter()
    settings, variant_choice = choose_variant(jobs, settings)
    settings_digest = settings.digest()
    rows = {job: InputRow(job.name, str(job.input), str(job.output)) for job in jobs}
    tasks, job_frames = [], {}
    for job in jobs:
        try:
            if resume:
                outdated = why_outdated(job, settings, settings_digest)
                if outdated is None:
                    rows[job].state = "up to date"
                    continue
                if job.output.exists():
                    rows[job].redone = outdated
            planned, job_frames[job] = plan_tasks(job, settings, chunk_frames)
        except Exception as exc:  # fails this input only, as on the workers
            rows[job].fail(describe_error(exc))
            continue
        tasks += planned
    tasks = order_tasks(tasks, job_frames)
    show = _ProgressBar(sum(job_frames.values()), progress)
    runner = (RayEngine(settings, workers, ray_address, show, stop,
                        worker_class=ray_worker_class) if engine == "ray"
              else LocalEngine(settings, show, stop))
    summary = FleetSummary(Path(out_dir), engine, 1, settings.threads, list(rows.values()),
                           variant_choice=variant_choice)
    chunked: dict[Job, ChunkedOutput] = {}
    try:
        runner.start()
        summary.workers, summary.threads = runner.workers, runner.threads
        summary.startup_seconds = time.perf_counter() - start
        if runner.threads and any(t.chunks > 1 for t in tasks):
            import torch

            # ChunkedOutput matches here: as many threads as the workers, the same floats
            torch.set_num_threads(runner.threads)
        engine_ready(runner)
        for task, result in runner.run(tasks):
            try:
                _take(task, result, rows[task.job], chunked, settings, settings_digest,
                      show.bar)
            except Exception as exc:  # writing a chunked output here (OSError, BagError)
                _fail(task.job, rows[task.job], chunked, describe_error(exc), result.worker)
    except Interrupted:
        summary.interrupted = True
        for row in rows.values():
            if row.state == "not processed":
                row.state = "interrupted"
    finally:
        for output in chunked.values():
            output.abort()
        runner.close()
        show.bar.close()
    summary.seconds = time.perf_counter() - start
    summary.write_json()
    return summary


class _ProgressBar:
    """The one bar over the frames of every input, set to the frames done so far."""

    def __init__(self, total: int, enabled: bool):
        self.bar = tqdm(total=total, unit="frame", disable=not enabled, file=sys.stderr,
                        desc="process")

    def __call__(self, done: int) -> None:
        self.bar.n = done
        self.bar.refresh()


def _take(task: Task, result: TaskResult, row: InputRow, chunked: dict[Job, ChunkedOutput],
          settings: FleetSettings, settings_digest: str, bar) -> None:
    """Fold one finished task into its input's row (and its chunked output)."""
    shown = result.warnings[:WARNINGS_SHOWN]
    for text in shown:
        bar.write(f"{task.job.name}: {text}", file=sys.stderr)
    if len(result.warnings) > len(shown):
        bar.write(f"{task.job.name}: {len(result.warnings) - len(shown)} more warnings",
                  file=sys.stderr)
    if row.state == "failed":
        return  # an earlier chunk failed: its output is gone already
    if result.error is not None:
        _fail(task.job, row, chunked, result.error, result.worker)
        return
    if task.chunks == 1:
        row.finish(result.topics, result.seconds, [result.worker], result.stale_partials)
        return
    output = chunked.setdefault(task.job, ChunkedOutput(task, settings, settings_digest))
    if output.add(task.chunk, result):
        chunked.pop(task.job)
        row.finish(output.topics, output.seconds, output.workers, output.stale_partials)


def _fail(job: Job, row: InputRow, chunked: dict[Job, ChunkedOutput], error: str,
          worker: str) -> None:
    row.fail(error, worker)
    output = chunked.pop(job, None)
    if output is not None:
        output.abort()  # the chunks written so far
