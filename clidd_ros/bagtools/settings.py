"""The settings of a bag run (`clidd-bag process`): a ROS 2 parameters file read as the nodes
read it, with the command line's values over it."""
from __future__ import annotations

import math
from pathlib import Path

import yaml

from ..pipeline import DESCRIPTOR_ENCODINGS, ExtractorSettings, MatchSettings


def read_params_file(path: str) -> dict:
    """Parameter values from a ROS 2 params YAML: the ros__parameters of every node entry."""
    try:
        data = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(f"--params-file {path}: cannot read it ({exc})") from exc
    if not isinstance(data, dict):
        raise ValueError(f"--params-file {path}: expected a mapping of node names")
    values = {}
    for entry in data.values():
        if isinstance(entry, dict) and isinstance(entry.get("ros__parameters"), dict):
            values.update(entry["ros__parameters"])
    if not values:
        raise ValueError(f"--params-file {path}: no '<node>: ros__parameters:' section")
    return values


def process_settings(flags: dict, params_file: str | None = None,
                     descriptor_encoding: str | None = None
                     ) -> tuple[ExtractorSettings, MatchSettings, str]:
    """The extractor and matcher settings and the descriptor encoding of a bag run: the
    ``params_file``'s values (as the nodes read it), then ``flags`` (settings field -> value,
    None: not given) over them. ValueError naming the value that is wrong."""
    values = read_params_file(params_file) if params_file else {}
    values.update({name: value for name, value in flags.items() if value is not None})
    if values.get("score_threshold") is not None and not math.isfinite(
            float(values["score_threshold"])):
        values["score_threshold"] = float("-inf")
    encoding = descriptor_encoding or values.get("descriptor_encoding", "float32")
    if encoding not in DESCRIPTOR_ENCODINGS:
        raise ValueError(f"--descriptor-encoding {encoding!r}: expected one of "
                         f"{', '.join(DESCRIPTOR_ENCODINGS)}")
    extractor = ExtractorSettings.from_mapping(values)
    matching = MatchSettings().updated(values)
    for problem in (extractor.problem(), matching.problem()):
        if problem:
            raise ValueError(problem)
    return extractor, matching, encoding
