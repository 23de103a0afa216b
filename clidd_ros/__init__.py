"""clidd_ros: CLIDD local features for ROS 2.

The core (``Extractor``, ``match``, ``clidd_ros.model``, ``clidd_ros.kernels``) needs torch but
never rclpy; nodes and tools live in ``clidd_ros.nodes`` / ``clidd_ros.tools``. Names are
imported lazily so that ``import clidd_ros`` stays cheap.
"""
from __future__ import annotations

__version__ = "0.1.0"

_LAZY = {
    "Extractor": ("clidd_ros.extractor", "Extractor"),
    "Features": ("clidd_ros.extractor", "Features"),
    "match": ("clidd_ros.matching", "match"),
    "VARIANTS": ("clidd_ros.model.config", "VARIANTS"),
    "build_model": ("clidd_ros.model.network", "build_model"),
}


def __getattr__(name: str):
    if name not in _LAZY:
        raise AttributeError(f"module 'clidd_ros' has no attribute {name!r}")
    import importlib

    module, attr = _LAZY[name]
    return getattr(importlib.import_module(module), attr)


__all__ = list(_LAZY) + ["__version__"]
