"""Foundation: package.xml agrees with setup.py; colcon and pip layouts both install the
executables where `ros2 run` and users look for them."""
from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
ROS_EXECUTABLES = ("extractor", "matcher", "vo")
USER_COMMANDS = ("clidd-bag", "clidd-bench", "clidd-train", "clidd-eval", "clidd-extractor",
                 "clidd-matcher", "clidd-vo")
COPY_IGNORE = shutil.ignore_patterns(".venv", ".git", "runs", "cache", "build", "install", "log",
                                     "__pycache__", "*.egg-info", ".pytest_cache", ".ruff_cache",
                                     ".hypothesis", "bench_output", "demo_output")


def readme_copy_step() -> tuple[Path, Path]:
    """(the folder the README's colcon section copies into the workspace, and where to, below
    the home folder), reading its `mkdir -p` and `cp -r` (or `rsync`) as the shell does: cp -r
    into a folder that exists copies under the source's own name. The README's commands run from the
    repository root."""
    section = (REPO / "README.md").read_text().split("(colcon)\n", 1)[1]
    block = section.split("```bash\n", 1)[1].split("```", 1)[0]
    made: set[str] = set()
    for line in block.splitlines():
        for command in (c.split() for c in line.split("#", 1)[0].split("&&")):
            if command[:2] == ["mkdir", "-p"]:
                made.update(arg.removeprefix("~/").rstrip("/") for arg in command[2:])
            elif command[:2] == ["cp", "-r"]:
                source, target = command[2], command[3].removeprefix("~/").rstrip("/")
                if target in made:
                    target = f"{target}/{Path(source).name}"
                return (REPO / source).resolve(), Path(target)
            elif command[:1] == ["rsync"]:
                # rsync -a [--exclude X]... SOURCE/ TARGET/: the source's contents into TARGET
                paths = [arg for before, arg in zip(command, command[1:], strict=False)
                         if not arg.startswith("-") and before != "--exclude"]
                source, target = paths[0], paths[1].removeprefix("~/").rstrip("/")
                assert source.endswith("/"), "rsync without a trailing / nests the folder"
                return (REPO / source).resolve(), Path(target)
    raise AssertionError("the README's colcon section copies nothing into a workspace")


def _setup_constants() -> dict[str, object]:
    tree = ast.parse((REPO / "setup.py").read_text())
    constants = {}
    for node in tree.body:
        if isinstance(node, ast.Assign) and isinstance(node.targets[0], ast.Name):
            try:
                constants[node.targets[0].id] = ast.literal_eval(node.value)
            except ValueError:
                continue
    return constants


def test_package_xml_agrees_with_setup_py():
    root = ET.parse(REPO / "package.xml").getroot()
    assert root.attrib["format"] == "3"
    setup = _setup_constants()
    assert root.findtext("name") == setup["PACKAGE"] == "clidd_ros"
    assert root.findtext("version") == setup["VERSION"]
    assert " ".join(root.findtext("description").split()) == setup["DESCRIPTION"]
    assert root.findtext("license") == "BSD-3-Clause"
    assert root.find("export/build_type").text == "ament_python"
    depends = {e.text for e in root.iter("exec_depend")}
    assert {"rclpy", "sensor_msgs", "std_msgs", "geometry_msgs", "nav_msgs",
            "diagnostic_msgs", "python3-numpy", "python3-opencv", "python3-torch"} <= depends
    assert {e.text for e in root.iter("test_depend")} >= {"python3-pytest"}
    import clidd_ros

    assert clidd_ros.__version__ == setup["VERSION"]


def test_readme_copies_the_ros_package_into_the_workspace():
    source, target = readme_copy_step()
    assert (source / "package.xml").is_file(), f"the README copies {source}, not the package"
    assert target == Path("ws/src/clidd_ros")


def test_setup_declares_every_documented_command():
    declared = set(_setup_constants()["SCRIPTS"])
    assert set(ROS_EXECUTABLES) | set(USER_COMMANDS) <= declared


@pytest.mark.parametrize("command", ROS_EXECUTABLES + USER_COMMANDS)
def test_pip_installed_command_answers_help(command):
    executable = BIN / command
    assert executable.is_file(), f"{executable} missing: is the package pip-installed?"
    result = subprocess.run([str(executable), "--help"], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    assert "usage" in (result.stdout + result.stderr).lower()


def test_bench_help_imports_no_benchmark():
    """`clidd-bench --help` lists the benchmarks without importing them (they import torch);
    a subcommand imports its own module only."""
    probe = ("import sys\nfrom clidd_ros.tools.bench_cli import MODULES, SUBCOMMANDS, "
             "build_parser\n"
             "parser = build_parser()\n"
             "for argv in ([], ['adapters']):\n"
             "    parser.parse_args(argv)\n"
             "    print(sorted(n for n in SUBCOMMANDS\n"
             "                 if f'clidd_ros.benchmarks.{MODULES.get(n, n)}' in sys.modules))\n")
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                            cwd=REPO, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines() == ["[]", "['adapters']"]


@pytest.mark.slow
def test_colcon_build_installs_ros2_run_layout(tmp_path):
    colcon = BIN / "colcon"
    if not colcon.is_file():
        pytest.skip("colcon is not installed in this environment")
    source, target = readme_copy_step()  # with tmp_path as the home folder
    shutil.copytree(source, tmp_path / target, ignore=COPY_IGNORE)
    workspace = tmp_path / target.parent.parent
    env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ['PATH']}"}
    build = subprocess.run([str(colcon), "build", "--packages-select", "clidd_ros"],
                           cwd=workspace, capture_output=True, text=True, timeout=600, env=env)
    assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-3000:]
    prefix = workspace / "install" / "clidd_ros"
    for name in ROS_EXECUTABLES:
        executable = prefix / "lib" / "clidd_ros" / name
        assert executable.is_file() and os.access(executable, os.X_OK), executable
    assert (prefix / "share/ament_index/resource_index/packages/clidd_ros").is_file()
    assert (prefix / "share/clidd_ros/package.xml").is_file()
    assert (prefix / "share/clidd_ros/config/extractor.yaml").is_file()
    # What `ros2 run clidd_ros extractor` does: resolve the prefix through the ament index,
    # then execute lib/clidd_ros/extractor.
    env["AMENT_PREFIX_PATH"] = str(prefix)
    lookup = subprocess.run(
        [sys.executable, "-c", "from ament_index_python.packages import get_package_prefix;"
         "print(get_package_prefix('clidd_ros'))"],
        capture_output=True, text=True, env=env, timeout=60)
    assert lookup.returncode == 0, lookup.stderr
    assert Path(lookup.stdout.strip()) == prefix
    site = next((prefix / "lib").glob("python3*/site-packages"))
    assert (site / "clidd_ros" / "fastdds.xml").is_file()  # the nodes' Fast DDS profile
    env["PYTHONPATH"] = f"{site}{os.pathsep}{env.get('PYTHONPATH', '')}"
    run = subprocess.run([str(Path(lookup.stdout.strip()) / "lib/clidd_ros/extractor"),
                          "--help"], capture_output=True, text=True, env=env, timeout=120)
    assert run.returncode == 0, run.stderr
    assert "usage" in run.stdout.lower()
