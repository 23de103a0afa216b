"""`clidd-bag process IN... --out DIR`: many bags, one output bag each, in this process or on
Ray workers (one machine or a cluster).

The work per bag is :class:`~clidd_ros.tools.bag_process.BagProcessor`'s, the loop of the
single-bag command, scheduled here:

* **Inputs** (:func:`find_inputs`): bag folders, ``.mcap`` / ``.db3`` files, and folders searched
  recursively for both; the output of each is ``DIR/<its name>``, ``DIR/<its path below the
  searched folder>`` for what a search found (``fleet/day1/a.mcap`` -> ``DIR/day1/a``). No
  output may be, hold or lie inside an input.
* **Tasks**: a whole bag, or with ``chunk_frames`` K a range of K image frames of it
  (:class:`~clidd_ros.tools.bag_process.FrameRange`), queued longest input first, the chunks
  of an input together and in order (:func:`order_tasks`). A whole-bag task writes its
  output bag itself, where it runs (so a cluster needs inputs and outputs on shared storage);
  a chunk seeks to its first frame by log time and returns only the messages it made, and
  this process copies the input and writes the chunks in order into its output
  (:class:`ChunkedOutput`), matching the first frame of each chunk against the last one
  before it: the output equals the unchunked one, message for message.
* **Variant**: ``variant: auto`` is decided once per run, here (:func:`choose_variant`); the
  workers load the chosen variant, which the outputs record.
* **Engines**: ``local`` runs every task here, one after the other; ``ray`` runs them on
  ``workers`` Ray actors (:class:`FleetWorker`), each a process that loads the Extractor once
  and runs many tasks, pinned to ``threads`` torch threads and asking Ray for that many CPUs
  (one GPU each on CUDA). A worker that dies is replaced and its task run again, up to
  ``TASK_RETRIES`` times (:class:`RayEngine`).
* **Outputs** are written under a temporary name and renamed when complete
  (:class:`~clidd_ros.bagio.BagWriter`); an interrupted or failed input leaves none. Their
  metadata.yaml ``custom_data`` holds the sha256 of the input and of the settings (weights'
  sha256 and package version included), which ``resume`` compares before trusting an
  output (:func:`why_outdated`).
* **Faults**: any exception while planning, processing or writing an input fails that input
  alone, on both engines, with the reader's message for a bad bag; the others go on.
  :class:`FleetSummary` lists every input: its state, frames, keypoints and matches p50,
  seconds and worker (and why ``resume`` redid it), and is written to ``DIR/summary.json``.

Torch CPU results can depend on the thread count (the order of float reductions): outputs of
two runs are bit-identical when their processes ran the same number of torch threads (e.g.
``threads=1`` for both engines). Nothing here imports rclpy; ray is imported only by the ray
engine.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import socket
import sys
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from tqdm import tqdm

from .. import __version__
from ..bagio import BagError, BagReader, BagWriter
from ..bagio.messages import TYPES
from ..model.weights import load_manifest, sha256_of
from ..pipeline import (
    AUTO_VARIANT,
    ExtractorSettings,
    FeaturePipeline,
    FrameMatcher,
    Incompatible,
    MalformedInput,
    MatchSettings,
    decode_features,
)
from ..report import markdown_table
from ..runtime import SPIN_COUNT, tune_allocator
from ..vo import VOSettings
from .bag_process import (
    POINTCLOUD2,
    BagProcessor,
    FrameRange,
    RecordedBag,
    TopicStats,
    declare_topics,
    features_topic,
    matches_topic,
    output_custom_data,
)

BAG_FILE_SUFFIXES = (".mcap", ".db3")
INPUT_SHA256_KEY, SETTINGS_SHA256_KEY = "clidd_input_sha256", "clidd_settings_sha256"
WEIGHTS_SHA256_KEY, VERSION_KEY = "clidd_weights_sha256", "clidd_version"
SUMMARY_FILE = "summary.json"
# A task whose worker process died (killed, out of memory, or an input that crashes it) runs
# again this often, each time on a fresh worker; then only its input fails.
TASK_RETRIES = 1
PROGRESS_PERIOD_S = 0.25
WARNINGS_SHOWN = 3  # per input; the rest are counted


def _first_line(exc: BaseException) -> str:
    return (str(exc).strip() or "no details").splitlines()[0]


class FleetError(Exception):
    """Bad inputs or settings for a fleet run, found before anything is processed."""


class Interrupted(Exception):
    """The run was stopped (SIGINT / SIGTERM): the output in progress is dropped."""


# ---------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class Job:
    input: Path
    output: Path
    name: str  # the output's path below DIR


def find_inputs(paths: list[str | Path], out_dir: Path) -> tuple[list[Job], list[Path]]:
    """Jobs for ``paths`` (see the module docstring), in a stable order, and the hidden
    folders a search passed over (``.NAME.partial-*`` of killed runs). FleetError for a path
    that is not there, a file that is not a bag, a folder without bags, or two inputs that
    would write the same output."""
    out_dir = Path(out_dir)
    jobs, hidden = [], []
    for given in map(Path, paths):
        if not given.exists():
            raise FleetError(f"{given}: no such bag or folder")
        if given.is_file() and given.suffix not in BAG_FILE_SUFFIXES:
            raise FleetError(f"{given}: not a bag (expected a rosbag2 folder with "
                             "metadata.yaml, a .mcap or .db3 file, or a folder of them)")
        if given.is_file() or _is_bag_folder(given):
            jobs.append(_job(given, out_dir, Path(given.name)))
            continue
        found = _search(given, out_dir.resolve(), hidden)
        if not found:
            raise FleetError(f"{given}: no bags below this folder (looked for folders with "
                             "metadata.yaml and for .mcap / .db3 files)")
        jobs += [_job(bag, out_dir, bag.relative_to(given)) for bag in found]
    by_output: dict[Path, Job] = {}
    for job in jobs:
        if job.output in by_output:
            raise FleetError(f"{by_output[job.output].input} and {job.input} would both be "
                             f"written to {job.output}; give them separate runs or --out")
        by_output[job.output] = job
    _refuse_outputs_over_inputs(jobs, out_dir)
    return jobs, hidden


def _refuse_outputs_over_inputs(jobs: list[Job], out_dir: Path) -> None:
    """FleetError where an output would replace an input or a folder holding one, or lie
    inside an input bag (``process in --out in --overwrite``)."""
    inputs = {job.input.resolve(): job.input for job in jobs}
    holders = {folder: given for path, given in inputs.items() for folder in path.parents}
    for job in jobs:
        output = job.output.resolve()
        hit = holders.get(output) or next(
            (inputs[p] for p in (output, *output.parents) if p in inputs), None)
        if hit is not None:
            raise FleetError(f"--out {out_dir}: the output {job.output} would overwrite or "
                             f"lie inside the input {hit}; choose an --out outside the inputs")


def _is_bag_folder(path: Path) -> bool:
    return path.is_dir() and (path / "metadata.yaml").is_file()


def _job(bag: Path, out_dir: Path, relative: Path) -> Job:
    name = relative.with_suffix("") if relative.suffix in BAG_FILE_SUFFIXES else relative
    return Job(bag, out_dir / name, str(name))


def _search(folder: Path, out_dir: Path, hidden: list[Path]) -> list[Path]:
    found = []
    for root, dirs, files in os.walk(folder):
        root_path = Path(root)
        if _is_bag_folder(root_path):
            found.append(root_path)
            dirs.clear()
            continue
        for name in sorted(dirs):
            if name.startswith("."):
                hidden.append(root_path / name)
        # DIR may lie below an input folder: its outputs are not inputs
        dirs[:] = sorted(d for d in dirs if not d.startswith(".")
                         and (root_path / d).resolve() != out_dir)
        found += [root_path / f for f in sorted(files)
                  if Path(f).suffix in BAG_FILE_SUFFIXES and not f.startswith(".")]
    return sorted(found)


# ---------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class FleetSettings:
    """What every worker runs with."""

    extractor: ExtractorSettings
    matching: MatchSettings
    descriptor_encoding: str = "float32"
    topics: tuple[str, ...] | None = None  # None: every image topic
    vo: VOSettings | None = None
    threads: int | None = None  # torch threads per process; None: torch's default

    def weights_sha256(self) -> str | None:
        """sha256 of the weights file the workers load: a path's, or for the shipped weights
        the manifest's (which loading checks the file against); None for random weights or
        a file that is not there (loading fails then)."""
        weights = self.extractor.weights
        if weights == "random":
            return None
        if weights:
            return sha256_of(Path(weights)) if Path(weights).is_file() else None
        entry = load_manifest().get("variants", {}).get(self.extractor.variant)
        return entry["sha256"] if entry else None

    def digest(self) -> str:
        """sha256 of what decides an output's content: the settings, the weights' sha256 and
        the package version (the shipped weights and the code change between versions).
        Leaves out the engine, workers, chunking and threads (see the module docstring)."""
        described = {"extractor": dataclasses.asdict(self.extractor),
                     "matching": dataclasses.asdict(self.matching),
                     "descriptor_encoding": self.descriptor_encoding,
                     "topics": self.topics,
                     "vo": None if self.vo is None else dataclasses.asdict(self.vo),
                     "weights_sha256": self.weights_sha256(), "version": __version__}
        text = json.dumps(described, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()


def input_digest(path: Path) -> str:
    """sha256 over a bag's files (relative names and contents), or of a bag file."""
    if path.is_file():
        return sha256_of(path)
    digest = hashlib.sha256()
    for item in sorted(p for p in path.rglob("*") if p.is_file()):
        digest.update(str(item.relative_to(path)).encode() + b"\0")
        digest.update(sha256_of(item).encode())
    return digest.hexdigest()


def fleet_custom_data(job: Job, settings: FleetSettings, settings_digest: str) -> dict:
    weights = settings.weights_sha256()
    return {**output_custom_data(job.input, settings.extractor),
            INPUT_SHA256_KEY: input_digest(job.input), SETTINGS_SHA256_KEY: settings_digest,
            VERSION_KEY: __version__, **({WEIGHTS_SHA256_KEY: weights} if weights else {})}


def why_outdated(job: Job, settings: FleetSettings, settings_digest: str) -> str | None:
    """None when the output exists (so it was complete: see the module docstring) and was
    made from this very input with these settings, weights and package version; else why
    not, for the summary."""
    metadata = job.output / "metadata.yaml"
    if not metadata.is_file():
        return "there is no complete output"
    try:
        info = yaml.safe_load(metadata.read_text())["rosbag2_bagfile_information"]
        custom = info.get("custom_data") or {}
    except (OSError, yaml.YAMLError, KeyError, TypeError):
        return "its metadata.yaml is not one of a processed bag"
    if custom.get(SETTINGS_SHA256_KEY) != settings_digest:
        made_with, weights = custom.get(WEIGHTS_SHA256_KEY), settings.weights_sha256()
        if made_with != weights:
            return (f"it was made with other weights (sha256 {str(made_with)[:12]}, these "
                    f"are {str(weights)[:12]})")
        if custom.get(VERSION_KEY) != __version__:
            return (f"it was made by clidd_ros {custom.get(VERSION_KEY, 'unknown')}, this is "
                    f"{__version__}")
        return "it was made with other settings"
    if custom.get(INPUT_SHA256_KEY) != input_digest(job.input):
        return "its input changed"
    return None


def remove_stale_partials(output: Path) -> int:
    """Delete the temporary folders a killed attempt at ``output`` left (BagWriter's
    ``.NAME.partial-*``); how many there were."""
    stale = list(output.parent.glob(f".{output.name}.partial-*"))
    for folder in stale:
        shutil.rmtree(folder, ignore_errors=True)
    return len(stale)


# ---------------------------------------------------------------------------- tasks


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


def describe_error(exc: Exception) -> str:
    """An input's failure in one line: our errors' messages name the problem; any other
    exception is named by its type too."""
    if isinstance(exc, (BagError, ValueError, RuntimeError)):
        return str(exc)
    return f"{type(exc).__name__}: {exc}"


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


class FleetWorker:
    """One process's worker: loads the Extractor once (:meth:`load`, or the first task) and
    runs tasks. As a Ray actor every call runs on the actor's main thread, the model's load
    included (README, "One thread for torch")."""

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


# ---------------------------------------------------------------------------- chunked outputs


class ChunkedOutput:
    """Writes the output of one chunked input from its chunks' results, as they arrive in any
    order, in chunk order. This process copies the input itself, reading it once from start
    to end, and writes after each image the messages its chunk made for it: a chunk's part
    of the output is its frames and every other message logged before the next chunk's first
    frame (the first chunk's also what comes before frame 0). Each chunk matched its frames
    among themselves; the first features message of a topic in a chunk is matched here
    against that topic's last one before the chunk, and the matches message goes right after
    it, where the unchunked loop writes it."""

    def __init__(self, task: Task, settings: FleetSettings, settings_digest: str):
        self.job, self.chunks = task.job, task.chunks
        self.settings, self.settings_digest = settings, settings_digest
        self.topics: dict[str, TopicStats] = {}
        self.workers: list[str] = []
        self.seconds = 0.0
        self.stale_partials = 0
        self._waiting: dict[int, TaskResult] = {}
        self._next = 0
        self._reader: BagReader | None = None
        self._input: Iterator | None = None  # the input's messages, copied up to here
        self._held = None  # the message read last: the first frame of the next chunk
        self._bag: BagWriter | None = None
        self._image_topics: set[str] = set()  # those processed
        self._copies: dict = {}  # input connection id -> its copy
        self._connections: dict[str, object] = {}  # features / matches topic -> connection
        self._matcher = FrameMatcher(settings.matching, matches_cls=TYPES[POINTCLOUD2])
        self._last_features: dict[str, bytes] = {}  # topic -> its last features message

    def add(self, chunk: int, result: TaskResult) -> bool:
        """Take one chunk's result; True once the output is complete and in place."""
        self._waiting[chunk] = result
        self.workers.append(result.worker)
        self.seconds += result.seconds
        while self._next in self._waiting:
            self._write(self._waiting.pop(self._next))
            self._next += 1
        if self._next < self.chunks:
            return False
        self._bag.commit()
        self._reader.close()
        return True

    def abort(self) -> None:
        if self._bag is not None:
            self._bag.abort()
        if self._reader is not None:
            self._reader.close()

    def _open(self) -> None:
        self.stale_partials = remove_stale_partials(self.job.output)
        self._reader = BagReader(self.job.input)
        topics = self._reader.select_image_topics(self.settings.topics)
        self._bag = BagWriter(self.job.output, overwrite=True, custom_data=fleet_custom_data(
            self.job, self.settings, self.settings_digest))
        self._image_topics = set(topics)
        self._copies, outputs = declare_topics(self._reader, self._bag, topics)
        for topic, (features, matches) in outputs.items():
            self._connections[features_topic(topic)] = features
            self._connections[matches_topic(topic)] = matches
        self._input = self._reader.messages()

    def _write(self, result: TaskResult) -> None:
        """Copy the input up to the next chunk's first frame, with this chunk's messages."""
        if self._bag is None:
            self._open()
        last_chunk = self._next == self.chunks - 1
        frames, new = result.frames, result.recorded.messages
        ends = [position for _, _, position in frames[1:]] + [len(new)]
        matched_across: set[str] = set()
        done = 0  # frames of this chunk copied
        while (item := self._held or next(self._input, None)) is not None:
            self._held = None
            conn, timestamp, raw = item
            if conn.topic in self._image_topics and done == len(frames) and not last_chunk:
                self._held = item
                break
            self._bag.write(self._copies[conn.id], timestamp, raw)
            if conn.topic not in self._image_topics:
                continue
            if done == len(frames) or frames[done][:2] != (conn.topic, timestamp):
                raise BagError(f"{self.job.input}: chunk {self._next} processed other frames "
                               "than this process reads there; process it without "
                               "--chunk-frames")
            for topic, stamp, data in new[frames[done][2]:ends[done]]:
                self._bag.write(self._connections[topic], stamp, data)
                if topic == features_topic(conn.topic):
                    if conn.topic not in matched_across:
                        matched_across.add(conn.topic)
                        self._match_across(conn.topic, data, stamp, result)
                    self._last_features[conn.topic] = data
            done += 1
        if done != len(frames):
            raise BagError(f"{self.job.input}: chunk {self._next} processed {len(frames)} "
                           f"frames, this process read {done} there")
        for topic, stats in result.topics.items():
            self.topics.setdefault(topic, TopicStats()).add(stats)

    def _match_across(self, topic: str, data: bytes, timestamp: int,
                      result: TaskResult) -> None:
        previous = self._last_features.get(topic)
        if previous is None:
            return
        matched = self._matcher.match(self._decode(previous), self._decode(data))
        if isinstance(matched, Incompatible):
            if matched.warn:
                result.warnings.append(f"warning: {topic}: {matched.reason}")
            return
        self._bag.write_message(self._connections[matches_topic(topic)], timestamp,
                                matched.message)
        result.topics[topic].match_counts.append(len(matched.idx0))

    def _decode(self, data: bytes):
        # a writable copy: the descriptors become torch tensors, which want writable memory
        return decode_features(self._bag.typestore.deserialize_cdr(bytearray(data),
                                                                   POINTCLOUD2))


# ---------------------------------------------------------------------------- engines


class LocalEngine:
    """Every task in this process, one after the other."""

    name = "local"

    def __init__(self, settings: FleetSettings, on_progress: Callable[[int], None],
                 stop: Callable[[], bool]):
        self.worker = FleetWorker(settings, "local", stop)
        self.board = ProgressBoard(on_progress)
        self.workers = 1
        self.threads = settings.threads

    def start(self) -> None:
        error, _, _ = self.worker.load()
        if error:
            raise FleetError(error)

    def run(self, tasks: list[Task]) -> Iterator[tuple[Task, TaskResult]]:
        for task in tasks:
            yield task, self.worker.run(task, self.board)

    def close(self) -> None:
        """Nothing to release: the worker is this process."""


def ray_available() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


class RayEngine:
    """Tasks on ``workers`` Ray actors, one task in flight per actor.

    ``address`` (or RAY_ADDRESS) joins a running cluster; without either, and unless this
    process is connected to Ray already (tests), a local instance is started sized to the
    machine and shut down by :meth:`close`. ``workers`` defaults to the cluster's GPUs on
    CUDA, else to its CPUs divided by ``settings.threads`` (default 1 thread each, or the
    CPUs divided by ``workers`` when that is given); on CUDA each worker takes a whole GPU,
    so more workers than GPUs are refused.

    A worker whose process dies is replaced by a fresh one in its slot, and the task it ran
    goes back to the front of the queue, up to ``task_retries`` times per task; after that
    the task's input fails alone. Ray itself restarts nothing (``max_restarts=0``): its
    restart budget counts over an actor's life, so one input that kills its worker would
    use it up and fail every task after it. ``worker_class`` is the actor's class (tests
    pass one that crashes on purpose).
    """

    name = "ray"

    def __init__(self, settings: FleetSettings, workers: int | None, address: str | None,
                 on_progress: Callable[[int], None], stop: Callable[[], bool],
                 task_retries: int = TASK_RETRIES, worker_class: type | None = None):
        self.settings, self.requested_workers, self.address = settings, workers, address
        self.on_progress, self.stop = on_progress, stop
        self.task_retries = task_retries
        self.worker_class = worker_class or RayFleetWorker
        self.actors: list = []
        self.board = None
        self.pids: list[int] = []  # of the workers as first started (tests kill one)
        self.names: list[str] = []  # per slot, of its latest worker
        self._started_ray = False
        self._new_actor: Callable[[str], object] | None = None
        self._replacements = 0

    def start(self) -> None:
        if not ray_available():
            raise FleetError("--engine ray needs the ray package: pip install '.[fleet]' "
                             "(or pip install 'ray>=2.40')")
        if self.settings.extractor.weights == "random":
            raise FleetError("--weights random draws new weights in every worker process, so "
                             "outputs would differ between workers; save one draw "
                             "(torch.save of a state dict) and pass its path")
        import ray

        address = self.address or os.environ.get("RAY_ADDRESS")
        if not ray.is_initialized():
            if address:
                ray.init(address=address, log_to_driver=False)
            else:
                ray.init(num_cpus=len(os.sched_getaffinity(0)), include_dashboard=False,
                         log_to_driver=False)
                self._started_ray = True
        resources = ray.cluster_resources()
        cpus, gpus = float(resources.get("CPU", 1)), int(resources.get("GPU", 0))
        device = self.settings.extractor.device
        on_gpu = device.startswith("cuda") or (device == "auto" and gpus > 0)
        if on_gpu and not gpus:
            raise FleetError(f"device {device!r}: the Ray cluster has no GPU")
        threads, workers = self.settings.threads, self.requested_workers
        if on_gpu and workers is not None and workers > gpus:
            # each GPU worker asks Ray for a whole GPU: the others would wait forever
            raise FleetError(f"--workers {workers} on CUDA: the Ray cluster has {gpus} GPU"
                             f"{'s' if gpus > 1 else ''} and each worker takes one; pass "
                             f"--workers {gpus} or fewer")
        if workers is None:
            threads = threads or 1
            workers = gpus if on_gpu else max(1, int(cpus // threads))
        threads = threads or max(1, int(cpus // workers))
        self.workers, self.threads = workers, threads
        if workers * threads > cpus and not on_gpu:
            print(f"warning: {workers} workers x {threads} torch threads on {cpus:g} CPUs: "
                  "the cores are oversubscribed", file=sys.stderr)
        settings = dataclasses.replace(self.settings, threads=threads)
        board = ray.remote(num_cpus=0)(ProgressBoard).remote()
        actor_class = ray.remote(
            num_cpus=min(threads, cpus / workers), num_gpus=1 if on_gpu else 0,
            max_restarts=0, max_task_retries=0,  # run() replaces dead workers itself
            runtime_env={"env_vars": {"OMP_NUM_THREADS": str(threads),
                                      "GOMP_SPINCOUNT": os.environ.get("GOMP_SPINCOUNT",
                                                                       SPIN_COUNT)}},
        )(self.worker_class)
        self.board = board
        self._new_actor = lambda name: actor_class.remote(settings, name)
        self.actors = [self._new_actor(f"w{i}") for i in range(workers)]
        loaded = ray.get([actor.load.remote() for actor in self.actors])
        errors = [error for error, _, _ in loaded if error]
        if errors:
            raise FleetError(errors[0])
        self.names = [name for _, name, _ in loaded]
        self.pids = [pid for _, _, pid in loaded]

    def run(self, tasks: list[Task]) -> Iterator[tuple[Task, TaskResult]]:
        import ray

        pending, idle, in_flight = deque(tasks), list(range(len(self.actors))), {}
        deaths: dict[str, int] = {}  # task key -> workers that died running it
        while pending or in_flight:
            while idle and pending:
                worker, task = idle.pop(), pending.popleft()
                in_flight[self.actors[worker].run.remote(task, self.board)] = (task, worker)
            done, _ = ray.wait(list(in_flight), num_returns=1, timeout=PROGRESS_PERIOD_S)
            if self.stop():
                raise Interrupted
            self.on_progress(ray.get(self.board.total.remote()))
            for ref in done:
                task, worker = in_flight.pop(ref)
                idle.append(worker)
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayActorError as exc:  # the worker process died
                    dead = self.names[worker]
                    self._replace(worker)
                    deaths[task.key] = deaths.get(task.key, 0) + 1
                    if deaths[task.key] <= self.task_retries:
                        pending.appendleft(task)
                        continue
                    result = TaskResult(dead, error=(
                        f"its worker process died {deaths[task.key]} times while processing "
                        f"it, each time a fresh one (last {dead}: {_first_line(exc)})"))
                except ray.exceptions.RayError as exc:  # an error outside the task's own
                    cause = getattr(exc, "cause", None) or exc
                    result = TaskResult(self.names[worker], error=(
                        f"worker {self.names[worker]} failed: {type(cause).__name__}: "
                        f"{_first_line(cause)}"))
                else:
                    self.names[worker] = result.worker
                yield task, result

    def _replace(self, slot: int) -> None:
        """A fresh worker in ``slot``, whose worker died; it loads the model on its first
        task."""
        import ray

        ray.kill(self.actors[slot], no_restart=True)
        self._replacements += 1
        self.names[slot] = f"w{slot}.{self._replacements}"
        self.actors[slot] = self._new_actor(self.names[slot])

    def close(self) -> None:
        if self.board is None and not self._started_ray:
            return  # start() stopped before it used Ray
        import ray

        for actor in [*self.actors, *([self.board] if self.board else [])]:
            ray.kill(actor, no_restart=True)
        self.actors, self.board = [], None
        if self._started_ray:
            ray.shutdown()


# ---------------------------------------------------------------------------- the run


@dataclass
class InputRow:
    """One input of the run, as the table and summary.json show it."""

    name: str
    input: str
    output: str
    state: str = "not processed"  # ok | frames skipped | failed | up to date | interrupted
    frames: int = 0  # features messages written, all image topics
    skipped_frames: int = 0
    keypoints_p50: float | None = None
    matches_p50: float | None = None
    seconds: float = 0.0
    worker: str = ""
    error: str | None = None
    redone: str | None = None  # --resume: why the output that was there is made again
    stale_partials_removed: int = 0
    topics: dict[str, dict] = field(default_factory=dict)

    def finish(self, topics: dict[str, TopicStats], seconds: float, workers: list[str],
               stale_partials: int) -> None:
        self.frames = sum(s.frames for s in topics.values())
        self.skipped_frames = sum(s.skipped for s in topics.values())
        self.state = "frames skipped" if self.skipped_frames else "ok"
        keypoints = [n for s in topics.values() for n in s.keypoint_counts]
        matches = [n for s in topics.values() for n in s.match_counts]
        self.keypoints_p50 = float(np.median(keypoints)) if keypoints else None
        self.matches_p50 = float(np.median(matches)) if matches else None
        self.seconds = seconds
        self.worker = ",".join(dict.fromkeys(workers))
        self.stale_partials_removed = stale_partials
        self.topics = {t: {"frames": s.frames, "skipped": s.skipped,
                           "matches_messages": s.match_messages, "odometry": s.odometry,
                           "odometry_failures": s.odometry_failures}
                       for t, s in topics.items()}

    def fail(self, error: str, worker: str = "") -> None:
        self.state, self.error, self.worker = "failed", error, worker


@dataclass
class FleetSummary:
    out_dir: Path
    engine: str
    workers: int
    threads: int | None
    rows: list[InputRow]
    seconds: float = 0.0
    interrupted: bool = False
    startup_seconds: float = 0.0  # the variant choice, Ray and every worker's model load
    variant_choice: str | None = None  # variant auto: what was chosen for the run, and why

    @property
    def problems(self) -> list[InputRow]:
        return [r for r in self.rows if r.state in ("failed", "frames skipped")]

    @property
    def frames(self) -> int:
        return sum(r.frames for r in self.rows)

    def table(self) -> str:
        return markdown_table([dataclasses.asdict(r) for r in self.rows], [
            ("input", "name", ""), ("state", "state", ""), ("frames", "frames", "d"),
            ("keypoints p50", "keypoints_p50", ".0f"), ("matches p50", "matches_p50", ".0f"),
            ("seconds", "seconds", ".1f"), ("worker", "worker", "")])

    def lines(self) -> list[str]:
        rate = self.frames / self.seconds if self.seconds > 0 else 0.0
        threads = self.threads or "default"
        lines = [self.table(), "",
                 f"{len(self.rows)} inputs, {self.frames} frames in {self.seconds:.1f} s "
                 f"({rate:.1f} frames/s; engine {self.engine}, workers {self.workers} x "
                 f"torch threads {threads}, start-up {self.startup_seconds:.1f} s); "
                 f"summary in {self.out_dir / SUMMARY_FILE}"]
        if self.variant_choice:
            lines.append(f"variant {AUTO_VARIANT}: {self.variant_choice}")
        for row in self.rows:
            if row.redone:
                lines.append(f"redone: {row.input}: {row.redone}")
        for row in self.problems:
            reason = row.error or f"{row.skipped_frames} frames skipped (warnings above)"
            lines.append(f"{row.state}: {row.input}: {reason}")
        return lines

    def write_json(self) -> Path:
        path = self.out_dir / SUMMARY_FILE
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({
            "engine": self.engine, "workers": self.workers, "threads": self.threads,
            "seconds": self.seconds, "startup_seconds": self.startup_seconds,
            "frames": self.frames, "interrupted": self.interrupted,
            "variant_choice": self.variant_choice,
            "failed": [r.input for r in self.rows if r.state == "failed"],
            "frames_skipped": [r.input for r in self.rows if r.state == "frames skipped"],
            "inputs": [dataclasses.asdict(r) for r in self.rows]}, indent=2) + "\n")
        return path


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


def order_tasks(tasks: list[Task], job_frames: dict[Job, int]) -> list[Task]:
    """Longest inputs first (they decide when the last worker finishes), equal ones in their
    given order, and the chunks of an input together and in order: each output is complete
    as early as it can be, so an interruption loses as little as it can."""
    rank = {job: k for k, job in enumerate(sorted(job_frames, key=lambda j: -job_frames[j]))}
    return sorted(tasks, key=lambda t: (rank[t.job], t.chunk))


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
    """Process ``jobs`` (see the module docstring; :func:`check_options` first), replacing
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
