"""The user docs (README.md, docs/*.md) stay true: no dated run narrative, every command in a
```bash block is checked against the real tool (or marked as a placeholder), the README's
variant table is what its generator prints, and the matches picture is drawn as documented."""
from __future__ import annotations

import ast
import contextlib
import importlib
import io
import os
import re
import shlex
import subprocess
import sys
from functools import cache
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
USER_DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md")),  # not docs/results/
             REPO / "config/presets/README.md"]
# Pages the benchmarks write: dated like every result, but about the package only.
BENCH_PAGES = sorted((REPO / "docs/bench").rglob("*.md"))

# Words of a lab notebook, not of a user guide: dated runs, issue numbers, rounds of work,
# sessions, which machine was lent. Dated results belong in docs/results/.
NARRATIVE = [
    (re.compile(r"\b20\d\d-\d\d-\d\d\b"), "a date"),
    (re.compile(r"\bissues? \d+", re.I), "an issue number"),
    (re.compile(r"\bissue [\"'`]", re.I), "an issue by name"),
    (re.compile(r"\b(this|that|earlier|later|previous|next|each|every) rounds?\b", re.I),
     "a round of work"),
    (re.compile(r"\brounds? of work\b", re.I), "a round of work"),
    (re.compile(r"\bthis session\b", re.I), "a session"),
    (re.compile(r"\blent\b", re.I), "a lent machine"),
    (re.compile(r"\bborrowed\b", re.I), "a lent machine"),
    (re.compile(r"\b(another|other|earlier|later|previous|next) sessions?\b", re.I), "a session"),
    (re.compile(r"\b(until|since|before|after) (today|yesterday)\b", re.I), "a dated change"),
    (re.compile(r"\bruns of \d", re.I), "a dated run"),
]

# Install and shell steps of other tools (a venv, pip, rsync, colcon; test/test_packaging.py
# runs the colcon install), and shell built-ins.
OTHER_TOOLS = {"python3", ".", "source", "pip", "rsync", "mkdir", "cd", "colcon", "export", "rm"}
# Where a colcon install puts config/ (the README's `ros2 run` line runs in the workspace).
INSTALLED_SHARE = "install/clidd_ros/share/clidd_ros/"
PLACEHOLDER = re.compile(r"<[^<>\s]+>")
# Commands cheap enough to run as written (reading and printing); every --help is already
# answered by the parser check.
CHEAP = [re.compile(p) for p in (r"^clidd-bag info \S+$", r"^python docs/variant_table\.py$")]


def fenced_commands(path: Path) -> list[tuple[int, str]]:
    """(line number, command) of every shell command in the page's ```bash / ```sh blocks:
    continuation lines joined, `&&` and `;` split apart, each with the line's comment."""
    commands, block, start, joined = [], None, 0, ""
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if block is None:
            if re.match(r"^```(bash|sh|shell)\s*$", line):
                block = []
            continue
        if line.startswith("```"):
            block = None
            continue
        if not joined:
            start = number
        if line.rstrip().endswith("\\"):
            joined += line.rstrip()[:-1] + " "
            continue
        joined += line
        if joined.strip() and not joined.lstrip().startswith("#"):
            code, _, comment = joined.partition(" #")
            for part in re.split(r"&&|;", code):
                if part.strip():
                    commands.append((start, f"{part.strip()}  #{comment}" if comment
                                     else part.strip()))
        joined = ""
    return commands


def all_commands() -> list[tuple[str, str]]:
    return [(f"{path.relative_to(REPO)}:{number}", command)
            for path in USER_DOCS for number, command in fenced_commands(path)]


@cache
def console_scripts() -> dict[str, str]:
    tree = ast.parse((REPO / "setup.py").read_text())
    for node in tree.body:
        if (isinstance(node, ast.Assign) and isinstance(node.targets[0], ast.Name)
                and node.targets[0].id == "SCRIPTS"):
            return ast.literal_eval(node.value)
    raise AssertionError("setup.py: no SCRIPTS")


@cache
def makefile_targets() -> set[str]:
    text = (REPO / "Makefile").read_text()
    return set(re.findall(r"^([a-z][\w-]*):", text, re.M))


@cache
def node_interface(executable: str) -> tuple[dict[str, list[str] | None], set[str]]:
    """From the node's --help: {parameter: its choices or None}, and its topic names."""
    result = subprocess.run([str(BIN / executable), "--help"], capture_output=True, text=True,
                            timeout=120, env=_env())
    assert result.returncode == 0, result.stderr
    params: dict[str, list[str] | None] = {}
    topics: set[str] = set()
    section, name = "", None
    for line in result.stdout.splitlines():
        if line in ("Topics:", ) or line.startswith("Parameters"):
            section = line
            continue
        if section == "Topics:" and re.match(r"^  (sub|pub)\s", line):
            for word in re.split(r"[\s,|]+", line.split(None, 1)[1].split("  ")[0]):
                if word and not word.startswith("<"):
                    topics.add(word.lstrip("/"))
        elif section.startswith("Parameters"):
            match = re.match(r"^  (\w+) \(default", line)
            if match:
                name = match.group(1)
                params[name] = None
            elif name and "One of: " in line:
                params[name] = line.split("One of: ", 1)[1].split(".", 1)[0].split(", ")
    return params, topics


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO), "PATH": f"{BIN}{os.pathsep}{os.environ['PATH']}",
            "RMW_IMPLEMENTATION": os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")}


def check_ros_args(executable: str, args: list[str]) -> list[str]:
    """Problems of a node command line: unknown -p names or values, unknown -r topics."""
    params, topics = node_interface(executable)
    if not args or args[0] in ("--help", "-h"):
        return []
    if not args or args[0] != "--ros-args":
        return [f"{executable} takes --ros-args, got {args[:1]}"]
    problems, tokens = [], iter(args[1:])
    for token in tokens:
        if token == "-p":
            name, _, value = next(tokens).partition(":=")
            if name not in params:
                problems.append(f"{executable} has no parameter {name!r}")
            elif params[name] and value.strip("'\"") not in params[name]:
                problems.append(f"{executable}: {name}:={value} is not one of {params[name]}")
        elif token == "-r":
            source = next(tokens).partition(":=")[0]
            if not source.startswith("__") and source.lstrip("/") not in topics:
                problems.append(f"{executable} has no topic {source!r} to remap")
        elif token == "--params-file":
            path = next(tokens).removeprefix(INSTALLED_SHARE)
            if not PLACEHOLDER.search(path) and not (REPO / path).is_file():
                problems.append(f"{executable}: no such parameter file {path}")
        elif token == "--log-level":
            next(tokens)
        else:
            problems.append(f"{executable}: unexpected ROS argument {token!r}")
    return problems


class _Parsed(Exception):
    pass


def check_argparse(target: str, argv: list[str]) -> list[str]:
    """Parse ``argv`` with the tool's own parser (its main, stopped once its arguments are
    parsed): a stale flag or subcommand is an error."""
    module_name, _, function = target.partition(":")
    main = getattr(importlib.import_module(module_name), function or "main")
    original = __import__("argparse").ArgumentParser.parse_args

    def parse_then_stop(self, *args, **kwargs):
        original(self, *args, **kwargs)
        raise _Parsed

    stderr = io.StringIO()
    with pytest.MonkeyPatch.context() as patch, contextlib.redirect_stderr(stderr), \
            contextlib.redirect_stdout(io.StringIO()):
        patch.setattr("argparse.ArgumentParser.parse_args", parse_then_stop)
        try:
            main(argv)
        except _Parsed:
            return []
        except SystemExit as exc:
            if exc.code in (0, None):
                return []  # --help
            return [f"{target} refuses {argv}: {stderr.getvalue().strip().splitlines()[-1:]}"]
    return [f"{target} did not parse its arguments before working"]


def classify(command: str) -> tuple[str, list[str], bool]:
    """(kind, argv, placeholder): kind 'node' | 'tool' | 'script' | 'make' | 'other' |
    'external' (marked `# needs: ...`: a tool this environment lacks) | 'unchecked'.
    A placeholder (a `<...>` argument or `# placeholder`) is parsed but never run."""
    code, _, comment = command.partition("#")
    placeholder = bool(PLACEHOLDER.search(code)) or "placeholder" in comment
    try:
        argv = shlex.split(code)
    except ValueError:
        return "unchecked", [], placeholder
    while argv and re.match(r"^[A-Z_]+=", argv[0]):
        argv = argv[1:]  # VAR=value prefixes
    if argv[:3] == ["ros2", "run", "clidd_ros"]:
        return "node", argv[3:], placeholder
    if argv and argv[0] in ("extractor", "matcher", "vo", "clidd-extractor", "clidd-matcher",
                            "clidd-vo"):
        return "node", argv, placeholder
    if argv and argv[0] in console_scripts():
        return "tool", argv, placeholder
    if argv[:2] in (["python", "-m"], ["python3", "-m"]) and argv[2].startswith("clidd_ros."):
        return "tool", argv, placeholder
    if argv[:1] in (["python"], ["python3"], ["bash"]) and argv[1:2] and \
            argv[1].endswith((".py", ".sh")):
        return "script", argv, placeholder
    if argv[:1] == ["make"]:
        return "make", argv, placeholder
    if comment.strip().startswith("needs:"):
        return "external", argv, placeholder
    if argv and argv[0] in OTHER_TOOLS:
        return "other", argv, placeholder
    return ("external" if placeholder else "unchecked"), argv, placeholder


def test_user_docs_tell_no_dated_narrative():
    found = []
    for path in USER_DOCS:
        for number, line in enumerate(path.read_text().splitlines(), 1):
            found += [f"{path.relative_to(REPO)}:{number}: {what}: {line.strip()[:100]}"
                      for pattern, what in NARRATIVE if pattern.search(line)]
    assert not found, "dated narrative belongs in docs/results/:\n" + "\n".join(found)


def test_benchmark_pages_speak_of_the_package_only():
    found = []
    for path in BENCH_PAGES:
        for number, line in enumerate(path.read_text().splitlines(), 1):
            found += [f"{path.relative_to(REPO)}:{number}: {what}: {line.strip()[:100]}"
                      for pattern, what in NARRATIVE if what != "a date" and pattern.search(line)]
    assert not found, "benchmark pages name no issues, rounds or sessions:\n" + "\n".join(found)


def test_narrative_patterns_catch_a_lab_notebook():
    notebook = ["## Runs of 2026-12-22", "Issue 16's bars are not met",
                "before this round", "the machine lent to this session",
                "while another session's work ran", "the borrowed GPU machines"]
    for line in notebook:
        assert any(p.search(line) for p, _ in NARRATIVE), line


def test_the_command_checks_catch_stale_commands():
    assert check_argparse(console_scripts()["clidd-bag"],
                          ["play", "bags/planar_flight", "--wait-for-peers", "60"])
    assert not check_argparse(console_scripts()["clidd-bag"],
                              ["play", "bags/planar_flight", "--wait-for-subscribers", "60"])
    problems = check_ros_args("clidd-extractor", ["--ros-args", "-p", "warmup:=[1, 2]", "-r",
                                                  "img:=/x", "-p", "variant:=A49"])
    assert len(problems) == 3, problems
    assert classify("clidd-bag process <fleet>/ --out <features>/")[2]  # a placeholder
    assert classify("ros2 topic hz /features")[0] == "unchecked"  # neither run nor marked


def test_every_command_is_checked_or_marked_as_a_placeholder():
    problems, kinds = [], {}
    for where, command in all_commands():
        kind, argv, placeholder = classify(command)
        kinds[kind] = kinds.get(kind, 0) + 1
        if kind == "unchecked":
            problems.append(f"{where}: neither checked nor marked: {command}")
        elif kind == "make" and not {a for a in argv[1:] if "=" not in a} <= makefile_targets():
            problems.append(f"{where}: no make target {argv[1:]}")
        elif kind == "node":
            executable = argv[0] if argv[0].startswith("clidd-") else f"clidd-{argv[0]}"
            problems += [f"{where}: {p}" for p in check_ros_args(executable, argv[1:])]
        elif kind == "tool":
            if argv[0] in console_scripts():
                target, args = console_scripts()[argv[0]], argv[1:]
            else:
                target, args = argv[2] + ":main", argv[3:]
            problems += [f"{where}: {p}" for p in check_argparse(target, args)]
        elif kind == "script":
            script = REPO / argv[1]
            if not script.is_file():
                problems.append(f"{where}: no such script {argv[1]}")
            elif argv[0] == "bash" and subprocess.run(["bash", "-n", str(script)]).returncode:
                problems.append(f"{where}: {argv[1]} is not valid bash")
    assert not problems, "\n".join(problems)
    assert kinds.get("node") and kinds.get("tool")  # the parser found the pages' commands


def test_cheap_commands_run_as_written():
    ran = []
    for where, command in all_commands():
        code = command.partition("#")[0].strip()
        kind, argv, placeholder = classify(command)
        if placeholder or kind not in ("tool", "node", "script") or \
                not any(p.search(code) for p in CHEAP):
            continue
        if argv[:2] == ["clidd-bag", "info"] and not (REPO / argv[2]).exists():
            continue  # a bag the page records first
        executable = [sys.executable] if argv[0] in ("python", "python3") else []
        result = subprocess.run(executable + (argv[1:] if executable else argv),
                                cwd=REPO, capture_output=True, text=True, timeout=60,
                                env=_env())
        assert result.returncode == 0, f"{where}: {code}\n{result.stderr[-2000:]}"
        ran.append(code)
    assert any("clidd-bag info" in code for code in ran), ran


def test_readme_variant_table_is_the_generators():
    sys.path.insert(0, str(REPO / "docs"))
    try:
        import variant_table
    finally:
        sys.path.remove(str(REPO / "docs"))
    readme = (REPO / "README.md").read_text()
    assert variant_table.readme_table(readme) == variant_table.generate(), \
        "README.md's variant table is stale: run python docs/variant_table.py --write"


def test_draw_matches_colours_inliers_and_outliers_side_by_side():
    from clidd_ros.pipeline import INLIER_BGR, OUTLIER_BGR, draw_matches

    image0 = np.full((120, 160), 128, np.uint8)
    image1 = np.full((100, 150, 3), 128, np.uint8)
    points0 = np.array([[20.0, 60.0], [20.0, 100.0]])
    points1 = np.array([[120.0, 60.0], [120.0, 95.0]])
    canvas = draw_matches(image0, image1, points0, points1,
                          inliers=np.array([True, False]))
    assert canvas.shape == (120, 310, 3) and canvas.dtype == np.uint8
    # on each line, between the frames: its colour (anti-aliased: the line's middle row)
    assert np.abs(canvas[60, 100].astype(int) - INLIER_BGR).max() < 20
    assert np.abs(canvas[97:100, 100].astype(int) - OUTLIER_BGR).max(axis=1).min() < 40
    assert (canvas[70:90, 200:300] == 128).all()  # the frames as they are where nothing is drawn


def test_draw_matches_finds_outliers_by_the_epipolar_geometry():
    from clidd_ros.pipeline import match_inliers

    rng = np.random.default_rng(0)
    world = rng.uniform([-2, -2, 4], [2, 2, 8], (60, 3))  # a 3-D scene, not a plane
    focal, centre = 300.0, np.array([160.0, 120.0])
    points0 = world[:, :2] / world[:, 2:] * focal + centre
    moved = world - np.array([0.5, 0.1, 0.2])
    points1 = moved[:, :2] / moved[:, 2:] * focal + centre
    points1[:5] += rng.uniform(30, 60, (5, 2))  # five wrong matches
    inliers = match_inliers(points0, points1)
    assert not inliers[:5].any() and inliers[5:].mean() > 0.95
    assert match_inliers(points0[:7], points1[:7]) is None  # too few to fit


@pytest.mark.parametrize("page", ["docs/training.md", "docs/realval.md"])
def test_shipped_tables_are_the_manifests(page):
    from clidd_ros.model.weights import WEIGHTS_DIR
    from clidd_ros.training.shipping import load_manifest, shipped_table

    begin, end = "<!-- shipped table: generated by `clidd-train record --table` -->\n", \
        "<!-- end of shipped table -->"
    text = (REPO / page).read_text()
    assert begin in text and end in text, f"{page}: no generated shipped table"
    assert text.split(begin, 1)[1].split(end, 1)[0] == shipped_table(load_manifest(WEIGHTS_DIR)), \
        f"{page}'s shipped table is stale: run python docs/variant_table.py --write"


def test_links_between_pages_resolve():
    broken = []
    for page in [*USER_DOCS, *sorted((REPO / "docs/results").glob("*.md"))]:
        for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
            path = target.split("#", 1)[0]
            if path and not re.match(r"^[a-z]+://", path) and \
                    not (page.parent / path).exists():
                broken.append(f"{page.relative_to(REPO)}: {target}")
    assert not broken, "\n".join(broken)
