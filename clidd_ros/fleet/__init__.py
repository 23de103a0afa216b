"""`clidd-bag process IN... --out DIR`: many bags, one output bag each, in this process or on
Ray workers (one machine or a cluster).

The work per bag is :class:`~clidd_ros.bagtools.process.BagProcessor`'s, the loop of the
single-bag command, scheduled here:

* **Inputs** (:func:`.inputs.find_inputs`): bag folders, ``.mcap`` / ``.db3`` files, and folders
  searched recursively for both; the output of each is ``DIR/<its name>``, ``DIR/<its path below
  the searched folder>`` for what a search found (``fleet/day1/a.mcap`` -> ``DIR/day1/a``). No
  output may be, hold or lie inside an input.
* **Tasks**: a whole bag, or with ``chunk_frames`` K a range of K image frames of it
  (:class:`~clidd_ros.bagtools.process.FrameRange`), queued longest input first, the chunks of
  an input together and in order (:func:`.tasks.order_tasks`). A whole-bag task writes its
  output bag itself, where it runs (so a cluster needs inputs and outputs on shared storage); a
  chunk seeks to its first frame by log time and returns only the messages it made, and this
  process copies the input and writes the chunks in order into its output
  (:class:`.chunks.ChunkedOutput`), matching the first frame of each chunk against the last one
  before it: the output equals the unchunked one, message for message.
* **Variant**: ``variant: auto`` is decided once per run, here (:func:`.run.choose_variant`);
  the workers load the chosen variant, which the outputs record.
* **Engines**: ``local`` runs every task here, one after the other; ``ray`` runs them on
  ``workers`` Ray actors (:class:`.workers.FleetWorker`), each a process that loads the
  Extractor once and runs many tasks, pinned to ``threads`` torch threads and asking Ray for
  that many CPUs (one GPU each on CUDA). A worker that dies is replaced and its task run again,
  up to ``TASK_RETRIES`` times (:class:`.engines.RayEngine`).
* **Outputs** are written under a temporary name and renamed when complete
  (:class:`~clidd_ros.bagio.BagWriter`); an interrupted or failed input leaves none. Their
  metadata.yaml ``custom_data`` holds the sha256 of the input and of the settings (weights'
  sha256 and package version included), which ``resume`` compares before trusting an output
  (:func:`.resume.why_outdated`).
* **Faults**: any exception while planning, processing or writing an input fails that input
  alone, on both engines, with the reader's message for a bad bag; the others go on.
  :class:`.summary.FleetSummary` lists every input: its state, frames, keypoints and matches
  p50, seconds and worker (and why ``resume`` redid it), and is written to ``DIR/summary.json``.

Torch CPU results can depend on the thread count (the order of float reductions): outputs of two
runs are bit-identical when their processes ran the same number of torch threads (e.g.
``threads=1`` for both engines). Nothing here imports rclpy; ray is imported only by the ray
engine.

The modules, in the order they import each other: :mod:`.errors`, :mod:`.inputs`, :mod:`.resume`
(settings and digests), :mod:`.tasks`, :mod:`.workers`, :mod:`.chunks`, :mod:`.engines`,
:mod:`.summary`, :mod:`.run`. The names a command line needs are here.
"""
from .engines import ray_available
from .errors import FleetError, Interrupted
from .inputs import Job, find_inputs
from .resume import FleetSettings
from .run import check_options, run_fleet
from .summary import FleetSummary, InputRow

__all__ = ["FleetError", "FleetSettings", "FleetSummary", "InputRow", "Interrupted", "Job",
           "check_options", "find_inputs", "ray_available", "run_fleet"]
