"""Exported graphs on disk, one folder per (variant, parameters sha256, network size, opset,
keypoint selection inside the dense graphs, if any: top-k and NMS radius, format version, and
the torch version and export code: :func:`clidd_ros.engines.export_code_sha256`).

The folder is ``$CLIDD_ENGINE_CACHE`` or else ``engines/`` in the user cache folder that
``variant: auto`` uses for its timings: ``$XDG_CACHE_HOME/clidd_ros/engines``, by default
``~/.cache/clidd_ros/engines``. Deleting it (or any folder in it) is always safe: what is
missing is exported again on the next start. A folder is used only when its sidecar names the
same parameters, selection and export code and every graph file still has the sha256 the sidecar
recorded, so a truncated or edited file is exported again (and a folder of an older format
version, whose name differs, is never read). Exports go to a hidden temporary folder that is
renamed into place, so two processes starting at once never read a half-written graph.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

from ..model.weights import sha256_of
from ..timing import user_cache_dir
from . import export_code_sha256
from .export import (
    GRAPHS,
    OPSET,
    SIDECAR_VERSION,
    Selection,
    export_onnx,
    graph_paths,
    parameters_sha256,
)

CACHE_ENV = "CLIDD_ENGINE_CACHE"
PREFIX = "clidd"


def cache_dir() -> Path:
    """``$CLIDD_ENGINE_CACHE``, else ``$XDG_CACHE_HOME/clidd_ros/engines`` (~/.cache/...)."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    return user_cache_dir() / "engines"


def cache_key(variant: str, params_sha256: str, net_size: tuple[int, int],
              selection: Selection | None, opset: int = OPSET) -> str:
    height, width = net_size
    inside = "" if selection is None else f"_k{selection.top_k}r{selection.nms_radius}"
    return (f"{variant}_{height}x{width}_{params_sha256[:16]}_op{opset}{inside}"
            f"_v{SIDECAR_VERSION}_x{export_code_sha256()[:12]}")


def _valid(paths: dict[str, Path], params_sha256: str, selection: Selection | None) -> bool:
    want = (None, None) if selection is None else (selection.top_k, selection.nms_radius)
    try:
        sidecar = json.loads(paths["sidecar"].read_text())
        inside = sidecar["dense_graph_includes"]
        return (sidecar.get("parameters_sha256") == params_sha256
                and sidecar.get("export_code_sha256") == export_code_sha256()
                and (inside["top_k"], inside["nms_radius"]) == want
                and all(sha256_of(paths[part]) == sidecar[part]["sha256"]
                        for part in GRAPHS))
    except (OSError, ValueError, KeyError, TypeError):
        return False


def cached_graphs(model, net_size: tuple[int, int], selection: Selection | None = None, *,
                  weights: str = "", weights_sha256: str | None = None,
                  root: str | Path | None = None) -> tuple[dict[str, Path], bool]:
    """Paths of the graphs of ``model`` at ``net_size`` with ``selection`` inside the dense
    graphs (or none), exported now only when the cache has no valid copy; returns (paths,
    exported_now)."""
    params = parameters_sha256(model)
    root = Path(root) if root else cache_dir()
    folder = root / cache_key(model.config.name, params, net_size, selection)
    paths = graph_paths(folder, PREFIX)
    if _valid(paths, params, selection):
        return paths, False
    root.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=root))
    try:
        export_onnx(model, net_size, staging, PREFIX, weights=weights,
                    weights_sha256=weights_sha256, selection=selection)
        # Valid now: another process's export came first, keep that one.
        if not _valid(paths, params, selection):
            shutil.rmtree(folder, ignore_errors=True)  # an invalid copy
            try:
                staging.rename(folder)
            except OSError:  # another process renamed its export into place meanwhile
                if not _valid(paths, params, selection):
                    raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return paths, True


__all__ = ["CACHE_ENV", "cache_dir", "cache_key", "cached_graphs"]
