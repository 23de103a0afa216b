"""The inputs of a fleet run: bag folders, ``.mcap`` / ``.db3`` files and folders searched for
both, each with the output it is written to (:func:`find_inputs`)."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from .errors import FleetError

BAG_FILE_SUFFIXES = (".mcap", ".db3")


@dataclass(frozen=True)
class Job:
    input: Path
    output: Path
    name: str  # the output's path below DIR


def find_inputs(paths: list[str | Path], out_dir: Path) -> tuple[list[Job], list[Path]]:
    """Jobs for ``paths`` (see :mod:`clidd_ros.fleet`), in a stable order, and the hidden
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
