"""CPU inference engines behind ``Extractor(backend=...)``: ONNX Runtime and OpenVINO.

The torch network stays the reference (and the training path); an engine backend runs the
same deployment-form network, exported to ONNX by :mod:`clidd_ros.engines.export`: the dense
part (image -> detection logits and the three feature levels; a uint8 frame converted inside;
with ONNX Runtime also the keypoint selection, NMS + border + top-k) and the description head
(levels + keypoints -> unit-norm descriptors). What the graph does not select, and the
threshold and the optional sub-pixel refinement, stays torch code on the engine's logits, and
the graph's selection follows the same rules, so keypoints follow the torch rules exactly.
Graphs are exported once per (variant, weights, network size, selection, torch version and
export code) into the user's cache folder (:mod:`clidd_ros.engines.cache`).

This module only names the engines and says whether they are installed: it imports neither
torch nor an engine, so ``clidd_ros.kernels`` can resolve backends with it. The engine
packages are an optional extra (``pip install .[engines]``); without them every other
backend works as before and asking for an engine is a clear error.
"""
from __future__ import annotations

import functools
import hashlib
import importlib.util
from importlib import metadata
from pathlib import Path

ENGINES = ("onnxruntime", "openvino")
INSTALL_HINT = "pip install .[engines]"
_PACKAGE = Path(__file__).resolve().parents[1]
# The code traced into the graphs: the export wrappers, the network, the description head.
EXPORT_SOURCES = ("engines/export.py", "model/network.py", "model/postprocess.py",
                  "kernels/torch_ops.py")


class EngineUnavailable(RuntimeError):
    """An engine backend was asked for but cannot run here (package missing, not a CPU)."""


def engine_installed(name: str) -> bool:
    """True when the engine's Python package can be imported (checked without importing it)."""
    return importlib.util.find_spec(name) is not None


def installed_engines() -> tuple[str, ...]:
    return tuple(name for name in ENGINES if engine_installed(name))


@functools.cache
def export_code_sha256() -> str:
    """sha256 of what decides an exported graph besides the weights: the torch version (its
    tracer and ONNX exporter) and the source of the code traced into the graphs. Part of the
    engine cache's folder names, so that another torch or an edited export never serves an
    older graph."""
    try:
        torch_version = metadata.version("torch")
    except metadata.PackageNotFoundError:
        torch_version = "none"
    digest = hashlib.sha256(f"torch {torch_version}".encode())
    for name in EXPORT_SOURCES:
        digest.update(name.encode())
        digest.update((_PACKAGE / name).read_bytes())
    return digest.hexdigest()


def require_engine(name: str, device_type: str = "cpu") -> None:
    """Raise EngineUnavailable, saying what to do, when ``name`` cannot run on this device."""
    if name not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {name!r}")
    if device_type != "cpu":
        raise EngineUnavailable(f"backend={name!r} runs on the CPU; the device is "
                                f"{device_type!r} (use device='cpu', or backend 'torch' / "
                                "'triton' on a GPU)")
    if not engine_installed(name):
        raise EngineUnavailable(f"backend={name!r} needs the {name!r} Python package, which is "
                                f"not installed: {INSTALL_HINT} (from the clidd_ros source "
                                f"folder) or pip install {name}")


__all__ = ["ENGINES", "EXPORT_SOURCES", "INSTALL_HINT", "EngineUnavailable",
           "engine_installed", "export_code_sha256", "installed_engines", "require_engine"]
