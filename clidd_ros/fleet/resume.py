"""What every worker runs with (:class:`FleetSettings`), and what an output records of it and
of its input, so that ``resume`` trusts only outputs made from this very input with these
settings, weights and package version (:func:`why_outdated`)."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import yaml

from .. import __version__
from ..bagtools.process import output_custom_data
from ..model.weights import load_manifest, sha256_of
from ..pipeline import ExtractorSettings, MatchSettings
from ..vo import VOSettings
from .inputs import Job

INPUT_SHA256_KEY, SETTINGS_SHA256_KEY = "clidd_input_sha256", "clidd_settings_sha256"
WEIGHTS_SHA256_KEY, VERSION_KEY = "clidd_weights_sha256", "clidd_version"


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
        """sha256 of what decides an output's content: the settings (the matcher's as it
        matches this variant: ``method: auto`` follows the manifest), the weights' sha256 and
        the package version (the shipped weights and the code change between versions).
        Leaves out the engine, workers, chunking and threads (see :mod:`clidd_ros.fleet`)."""
        matching = self.matching.resolved(self.extractor.variant)
        described = {"extractor": dataclasses.asdict(self.extractor),
                     "matching": dataclasses.asdict(matching),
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
    """None when the output exists (so it was complete: see :mod:`clidd_ros.fleet`) and was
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
