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

The engines' names and whether one is installed are in :mod:`clidd_ros.backends`; this module
holds what decides an exported graph besides the weights (:func:`export_code_sha256`).
"""
from __future__ import annotations

import functools
import hashlib
from importlib import metadata
from pathlib import Path

_PACKAGE = Path(__file__).resolve().parents[1]
# The code traced into the graphs: the export wrappers, the network, the description head.
EXPORT_SOURCES = ("engines/export.py", "model/network.py", "model/postprocess.py",
                  "kernels/torch_ops.py")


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


__all__ = ["EXPORT_SOURCES", "export_code_sha256"]
