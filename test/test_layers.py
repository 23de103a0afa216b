"""The house's floors: no module imports from a floor above its own.

Read from the source with ``ast`` (nothing is imported or run), so a function-level import
counts as much as one at the top of a file. ``LAYERS`` lists the floors from the bottom up,
each with the module prefixes that live on it; a module's floor is that of its longest
matching prefix, and a module may import from its own floor and any floor below. A new room
goes into this table where it belongs; a module the table does not place fails the test.
"""
from __future__ import annotations

import ast
import functools
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("msg_adapters", "clidd_ros")

# Bottom to top. A prefix covers the module of that name and every module below it.
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("wire (ROS messages <-> numpy, no torch)", ("msg_adapters",)),
    ("settings, registries and data formats", (
        "clidd_ros.runtime", "clidd_ros.timing", "clidd_ros.backends", "clidd_ros.weights",
        "clidd_ros.model.config", "clidd_ros.render", "clidd_ros.bagio", "clidd_ros.report")),
    ("description-head kernels", ("clidd_ros.kernels",)),
    ("the network", ("clidd_ros.model",)),
    ("CPU engines", ("clidd_ros.engines",)),
    ("extraction, matching, odometry", (
        "clidd_ros.extractor", "clidd_ros.matching", "clidd_ros.rig",
        "clidd_ros.variant_select", "clidd_ros.vo", "clidd_ros.stereo_vo")),
    ("the per-frame pipeline", ("clidd_ros.pipeline",)),
    ("training data and teachers", (
        "clidd_ros.training.data", "clidd_ros.training.teacher", "clidd_ros.training.losses",
        "clidd_ros.training.parallax")),
    ("evaluation", ("clidd_ros.evaluation",)),
    ("training and shipping", ("clidd_ros.training",)),
    ("bag jobs and fleets of them", ("clidd_ros.bagtools", "clidd_ros.fleet")),
    ("ROS nodes and the rclpy side of the tools", ("clidd_ros.nodes", "clidd_ros.rosio")),
    ("benchmarks", ("clidd_ros.benchmarks",)),
    ("command lines", ("clidd_ros.tools",)),
)
# The package's own __init__ (lazy names only) sits on the lowest clidd_ros floor; as a
# prefix it would cover every module and hide the unplaced ones.
ROOTS = {"clidd_ros": 1}
NODES = [name for name, _ in LAYERS].index("ROS nodes and the rclpy side of the tools")
CORE = range(1, NODES)  # the floors between the wire and the nodes: never rclpy


def modules() -> dict[str, tuple[Path, bool]]:
    """Dotted name -> (file, is a package __init__) for every module of PACKAGES."""
    found = {}
    for package in PACKAGES:
        for path in sorted((REPO / package).rglob("*.py")):
            parts = list(path.relative_to(REPO).with_suffix("").parts)
            is_package = parts[-1] == "__init__"
            found[".".join(parts[:-1] if is_package else parts)] = (path, is_package)
    return found


MODULES = modules()


def imported(name: str, path: Path, is_package: bool) -> set[str]:
    """Everything ``name`` imports, anywhere in the file: absolute dotted names."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_package else name.split(".")[:-1]
                base = base[:len(base) - node.level + 1]
                target = ".".join([*base, *([node.module] if node.module else [])])
            else:
                target = node.module
            names.add(target)
            names.update(f"{target}.{alias.name}" for alias in node.names)
    return names


def own_module(name: str) -> str | None:
    """The longest module of the package that ``name`` is or lies in (None: external)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def layer(module: str) -> int | None:
    if module in ROOTS:
        return ROOTS[module]
    matches = [(len(prefix), index) for index, (_, prefixes) in enumerate(LAYERS)
               for prefix in prefixes if module == prefix or module.startswith(prefix + ".")]
    return max(matches)[1] if matches else None


@functools.cache
def edges() -> list[tuple[str, str]]:
    """(importer, imported module) for every import between two modules of the package."""
    found = set()
    for name, (path, is_package) in MODULES.items():
        for target in imported(name, path, is_package):
            module = own_module(target)
            if module is not None and module != name:
                found.add((name, module))
    return sorted(found)


def external_imports(name: str) -> set[str]:
    path, is_package = MODULES[name]
    return {target.split(".")[0] for target in imported(name, path, is_package)
            if own_module(target) is None}


def test_every_module_has_a_floor():
    unplaced = [name for name in MODULES if layer(name) is None]
    assert not unplaced, (f"modules on no floor: {unplaced}; place each in LAYERS of "
                          "test/test_layers.py, on the lowest floor whose rooms it imports")


def test_every_floor_entry_names_modules():
    stale = [prefix for _, prefixes in LAYERS for prefix in prefixes
             if not any(name == prefix or name.startswith(prefix + ".") for name in MODULES)]
    assert not stale, f"LAYERS entries that match no module (renamed or removed?): {stale}"


def test_no_import_reaches_a_higher_floor():
    upward = [f"{importer} ({LAYERS[layer(importer)][0]}) imports {module} "
              f"({LAYERS[layer(module)][0]})"
              for importer, module in edges()
              if None not in (layer(importer), layer(module)) and layer(module) > layer(importer)]
    assert not upward, "imports from a higher floor:\n" + "\n".join(upward)


def test_the_engines_and_kernels_floors_stay_apart():
    """kernels resolve backends through the registry below both, never through engines."""
    assert ("clidd_ros.kernels", "clidd_ros.backends") in edges()
    assert not [edge for edge in edges() if edge[0].startswith("clidd_ros.kernels")
                and edge[1].startswith("clidd_ros.engines")]


def test_msg_adapters_import_no_torch():
    heavy = [name for name in MODULES if name.startswith("msg_adapters")
             and external_imports(name) & {"torch", "triton"}]
    assert not heavy, f"msg_adapters modules importing torch: {heavy}"


def test_the_core_imports_no_rclpy():
    ros = [name for name in MODULES if layer(name) in CORE and "rclpy" in external_imports(name)]
    assert not ros, (f"core modules importing rclpy: {ros}; rclpy belongs at or above the "
                     f"{LAYERS[NODES][0]} floor")
