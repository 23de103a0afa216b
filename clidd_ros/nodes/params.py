"""The nodes' parameter tables: :class:`Param` (declared with its range, choices and
read-only flag; checked on set), the tables several nodes share, ``--help`` text, and the
``--params-file`` check that runs before rcl."""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Param:
    """One declared parameter: default (which fixes the type), description and constraints.

    ``int_range``/``float_range`` become IntegerRange/FloatingPointRange in the descriptor, so
    rclpy rejects values outside them; ``choices`` are listed in the description and enforced
    by :func:`check_params` from the node's on-set callback (the core's own checks, e.g.
    ExtractorSettings.problem, cover the rest).
    """

    name: str
    default: Any
    description: str
    choices: tuple[str, ...] = ()
    int_range: tuple[int, int] | None = None
    float_range: tuple[float, float] | None = None
    read_only: bool = False

    def full_description(self) -> str:
        text = self.description
        if self.choices:
            text += f" One of: {', '.join(self.choices)}."
        if self.read_only:
            text += " Read-only: set it at start-up (--ros-args -p / --params-file)."
        return text

    def descriptor(self):
        from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

        descriptor = ParameterDescriptor(name=self.name, description=self.full_description(),
                                         read_only=self.read_only)
        if self.choices:
            descriptor.additional_constraints = f"one of {', '.join(self.choices)}"
        if self.int_range is not None:
            descriptor.integer_range = [IntegerRange(from_value=self.int_range[0],
                                                     to_value=self.int_range[1], step=1)]
        if self.float_range is not None:
            descriptor.floating_point_range = [FloatingPointRange(
                from_value=self.float_range[0], to_value=self.float_range[1], step=0.0)]
        return descriptor

    def problem(self, value) -> str | None:
        """Why ``value`` is not one of the choices, or None."""
        if self.choices and value not in self.choices:
            return f"{self.name}={value!r} is not one of {', '.join(self.choices)}"
        return None


def as_declared_type(default, value):
    """``value`` as the type ``default`` fixes, where that loses nothing: an integer (or a
    list of them) for a decimal parameter, so `-p target_fps:=30` works as 30.0 (rclpy types
    parameters strictly and would refuse it); None when nothing needs converting."""
    def whole(item) -> bool:
        return isinstance(item, int) and not isinstance(item, bool)

    if isinstance(default, float) and whole(value):
        return float(value)
    if isinstance(default, list | tuple) and default and isinstance(default[0], float) \
            and isinstance(value, list | tuple) and value and all(map(whole, value)):
        return [float(item) for item in value]
    return None


_NOUNS = {bool: ("a boolean", "booleans"), int: ("an integer", "integers"),
          float: ("a decimal number", "decimal numbers"), str: ("a string", "strings")}


def kind_of(value) -> str:
    """What a parameter value is, in words (for the type-mismatch message)."""
    if isinstance(value, list | tuple):
        return f"a list of {_NOUNS[type(value[0])][1]}" if value and type(value[0]) in _NOUNS \
            else "a list"
    return _NOUNS.get(type(value), (type(value).__name__,))[0]


def given_params(node) -> dict:
    """The values given to ``node`` (--ros-args -p, --params-file) by name: rclpy keeps them
    in this attribute and has no public getter."""
    return getattr(node, "_parameter_overrides", {})


def type_problem(param: Param, given) -> str | None:
    """Why ``given`` cannot be ``param``'s value for its type, or None (an empty list on
    either side has no element type: rclpy's own check decides)."""
    takes = (f"it takes {kind_of(param.default)} (its default: {param.name}:="
             f"{_yaml_scalar(param.default)})")
    if given is None:  # `[]` or `~`: rcl gives it no type
        return f"parameter {param.name}: an empty value has no type; {takes}"
    if _empty_list(given) or _empty_list(param.default) or \
            kind_of(given) == kind_of(param.default):
        return None
    return f"parameter {param.name}: {_yaml_scalar(given)} is {kind_of(given)}, {takes}"


def declare_params(node, params: Sequence[Param]) -> dict[str, Any]:
    """Declare every parameter (overrides from --ros-args apply) and return the values.

    An integer given for a decimal parameter is taken as the decimal (:func:`as_declared_type`);
    a value of another type raises ValueError naming the parameter, what was given and what it
    takes. A start-up value outside the choices raises ValueError: the node refuses to start
    instead of running with a setting it would reject at run time. A parameter already
    declared (a managed node configured before) keeps its current value.
    """
    given = given_params(node)
    values = {}
    for param in params:
        if node.has_parameter(param.name):
            values[param.name] = node.get_parameter(param.name).value
            continue
        converted = None
        if param.name in given:
            value = given[param.name].value
            converted = as_declared_type(param.default, value)
            problem = type_problem(param, value) if converted is None else None
            if problem:
                raise ValueError(problem)
        if converted is None:
            declared = node.declare_parameter(param.name, param.default, param.descriptor())
        else:
            declared = node.declare_parameter(param.name, converted, param.descriptor(),
                                              ignore_override=True)
        values[param.name] = declared.value
    problems = [p.problem(values[p.name]) for p in params]
    problems = [text for text in problems if text]
    if problems:
        raise ValueError("; ".join(problems))
    return values


def _empty_list(value) -> bool:
    return isinstance(value, list | tuple) and not value


def params_as_declared(params: Sequence[Param], changes: list) -> list:
    """A pre-set callback's work: the changes with integers for decimal parameters made
    decimals, so `ros2 param set NODE threshold 1` behaves as at start-up."""
    from rclpy.parameter import Parameter

    by_name = {p.name: p for p in params}
    out = []
    for change in changes:
        spec = by_name.get(change.name)
        converted = as_declared_type(spec.default, change.value) if spec else None
        out.append(change if converted is None else Parameter(change.name, value=converted))
    return out


# Parameters every rclpy node has besides its table.
RCLPY_PARAMS = ("use_sim_time", "start_type_description_service")


def unknown_params(node, params: Sequence[Param]) -> list[str]:
    """One line per parameter given to ``node`` (-p or --params-file) that is none of its
    own, with the nearest name it has: rclpy ignores such a value without a word, so a
    misspelt `max_keypoint:=512` would leave the default running."""
    import difflib

    known = [p.name for p in (*params, *MANAGED_PARAMS)] + list(RCLPY_PARAMS)
    lines = []
    for name in sorted(given_params(node)):
        if name in known or name.startswith("qos_overrides."):
            continue
        near = difflib.get_close_matches(name, known, n=1)
        lines.append(f"parameter {name} is not one of this node's and is ignored"
                     + (f" (did you mean {near[0]}?)" if near else ""))
    return lines


def check_params(params: Sequence[Param], changes) -> str | None:
    """The reason to reject a list of rclpy Parameters (a value outside the choices), or None."""
    by_name = {p.name: p for p in params}
    for change in changes:
        spec = by_name.get(change.name)
        reason = spec.problem(change.value) if spec is not None else None
        if reason:
            return reason
    return None


def _yaml_scalar(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if math.isinf(value):
            return "-.inf" if value < 0 else ".inf"
        return repr(value)
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_yaml_scalar(item) for item in value) + "]"
    return str(value)


def usage(prog: str, summary: str, params: Sequence[Param], topics: Sequence[str]) -> str:
    lines = [f"usage: {prog} [--help] [--ros-args ...]", "", summary, "", "Topics:"]
    lines += [f"  {topic}" for topic in topics]
    lines += ["", "Parameters (--ros-args -p NAME:=VALUE, or --params-file FILE):"]
    for param in params:
        lines.append(f"  {param.name} (default {_yaml_scalar(param.default)})")
        lines.append(f"      {param.full_description()}")
    lines += ["", "Standard ROS arguments work: --ros-args -r image:=/camera/image_raw "
              "-r __ns:=/robot -p variant:=N64 --params-file config.yaml",
              "Exit status: 0 after SIGINT/SIGTERM or shutdown, 2 when the node cannot start "
              "(bad parameter or --params-file, missing weights, unavailable device)."]
    return "\n".join(lines)

QOS_PARAMS = (
    Param("qos_depth", 1, "Subscription history depth (keep last N). The default 1 with "
          "best_effort is ROS's sensor-data QoS.", int_range=(1, 1000), read_only=True),
    Param("qos_reliability", "best_effort", "Subscription reliability (a reliable "
          "subscription does not receive from best-effort publishers).",
          choices=("best_effort", "reliable"), read_only=True),
)

DIAGNOSTICS_PARAMS = (
    Param("diagnostics_period", 1.0, "Seconds between /diagnostics messages.",
          float_range=(0.1, 60.0), read_only=True),
)

MANAGED_PARAMS = (
    Param("managed", False, "Run as a lifecycle (managed) node: start unconfigured and wait "
          "for configure / activate on ~/change_state (docs/lifecycle.md); false = "
          "configure and activate at start-up.", read_only=True),
)

def _params_files(args: Sequence[str]) -> list[str]:
    """The files named by ``--params-file`` among the ROS arguments."""
    ros_args = list(args[args.index("--ros-args"):]) if "--ros-args" in args else []
    return [name for flag, name in zip(ros_args, ros_args[1:]) if flag == "--params-file"]


def params_file_problem(args: Sequence[str]) -> str | None:
    """Why a ``--params-file`` among the ROS arguments cannot be read or is not YAML, or None.
    Checked before rcl, which logs its own error line and then only fails to initialise."""
    from pathlib import Path

    import yaml

    for name in _params_files(args):
        path = Path(name)
        if not path.exists():
            return f"--params-file {name}: no such file"
        if path.is_dir():
            return f"--params-file {name}: is a directory, not a parameters file"
        try:
            with path.open("rb") as handle:
                document = yaml.safe_load(handle)
        except OSError as exc:
            return f"--params-file {name}: cannot be read ({exc.strerror})"
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            where = f" at line {mark.line + 1}" if mark is not None else ""
            what = getattr(exc, "problem", None) or str(exc).splitlines()[0]
            return f"--params-file {name}: not valid YAML{where} ({what})"
        if not _holds_ros_parameters(document):
            return (f"--params-file {name}: holds no ros__parameters (a parameters file maps "
                    "a node name or /** to ros__parameters: and the parameters below it)")
    return None


def params_file_sections(document, prefix: str = "") -> list[str]:
    """The node names (patterns) a parameters file gives ros__parameters to, as written:
    ``/ns/node``, or nested keys ``ns: node:`` joined with '/'."""
    if not isinstance(document, dict):
        return []
    names = []
    for key, value in document.items():
        if key == "ros__parameters":
            names.append(prefix or "/")
        else:
            names += params_file_sections(value, f"{prefix}/{str(key).strip('/')}")
    return names


def section_applies(section: str, node_name: str) -> bool:
    """Whether rcl gives the parameters of ``section`` (a node name, where ``*`` stands for
    one name and ``**`` for any number of them, none too) to the node ``node_name`` (its
    fully qualified name, /namespace/name)."""
    def match(pattern: list[str], name: list[str]) -> bool:
        if not pattern:
            return not name
        if pattern[0] == "**":
            return any(match(pattern[1:], name[skip:]) for skip in range(len(name) + 1))
        return bool(name) and pattern[0] in ("*", name[0]) and match(pattern[1:], name[1:])

    return match([t for t in section.split("/") if t], [t for t in node_name.split("/") if t])


def params_files_not_applied(args: Sequence[str], node_name: str) -> list[str]:
    """One line per ``--params-file`` none of whose sections is the node ``node_name``: rcl
    then sets none of its values without a word (a file keyed `extractor:`, or
    `clidd_extractor:` once a namespace is added)."""
    from pathlib import Path

    import yaml

    lines = []
    for name in _params_files(args):
        sections = params_file_sections(yaml.safe_load(Path(name).read_text()))
        if sections and not any(section_applies(s, node_name) for s in sections):
            lines.append(f"--params-file {name}: none of its sections ({', '.join(sections)}) "
                         f"is this node, {node_name}, so none of its values are set; name the "
                         f"section {node_name} or /**")
    return lines


def _holds_ros_parameters(document) -> bool:
    # node names may nest under namespaces (/ns: node: ros__parameters:)
    return isinstance(document, dict) and any(
        key == "ros__parameters" or _holds_ros_parameters(value)
        for key, value in document.items())
