"""Where a fleet run's tasks run: every one in this process (:class:`LocalEngine`) or on Ray
actors (:class:`RayEngine`)."""
from __future__ import annotations

import dataclasses
import os
import sys
from collections import deque
from collections.abc import Callable, Iterator

from ..runtime import SPIN_COUNT
from .errors import FleetError, Interrupted, first_line
from .resume import FleetSettings
from .tasks import PROGRESS_PERIOD_S, ProgressBoard, Task, TaskResult
from .workers import FleetWorker, RayFleetWorker

# A task whose worker process died (killed, out of memory, or an input that crashes it) runs
# again this often, each time on a fresh worker; then only its input fails.
TASK_RETRIES = 1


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
                        f"it, each time a fresh one (last {dead}: {first_line(exc)})"))
                except ray.exceptions.RayError as exc:  # an error outside the task's own
                    cause = getattr(exc, "cause", None) or exc
                    result = TaskResult(self.names[worker], error=(
                        f"worker {self.names[worker]} failed: {type(cause).__name__}: "
                        f"{first_line(cause)}"))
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
