"""Exported graphs on disk, one folder per (variant, parameters sha256, network size, opset).

The folder is ``$CLIDD_ENGINE_CACHE`` or else ``engines/`` in the user cache folder that
``variant: auto`` uses for its timings: ``$XDG_CACHE_HOME/clidd_ros/engines``, by default
``~/.cache/clidd_ros/engines``. Deleting it (or any folder in it) is always safe: what is
missing is exported again on the next start. A folder is used only when its sidecar names the
same parameters and both graph files still have the sha256 the sidecar recorded, so a
truncated or edited file is exported again. Exports go to a hidden temporary folder that is
renamed into place, so two processes starting at once never read a half-written graph.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

from ..model.weights import sha256_of
from .export import GRAPHS, OPSET, SIDECAR_VERSION, export_onnx, graph_paths, parameters_sha256

CACHE_ENV = "CLIDD_ENGINE_CACHE"
PREFIX = "clidd"


def cache_dir() -> Path:
    """``$CLIDD_ENGINE_CACHE``, else ``$XDG_CACHE_HOME/clidd_ros/engines`` (~/.cache/...)."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "clidd_ros" / "engines"


def cache_key(variant: str, params_sha256: str, net_size: tuple[int, int],
              opset: int = OPSET) -> str:
    height, width = net_size
    return f"{variant}_{height}x{width}_{params_sha256[:16]}_op{opset}_v{SIDECAR_VERSION}"


def _valid(paths: dict[str, Path], params_sha256: str) -> bool:
    try:
        sidecar = json.loads(paths["sidecar"].read_text())
        return (sidecar.get("parameters_sha256") == params_sha256
                and all(sha256_of(paths[part]) == sidecar[part]["sha256"]
                        for part in GRAPHS))
    except (OSError, ValueError, KeyError, TypeError):
        return False


def cached_graphs(model, net_size: tuple[int, int], *, weights: str = "",
                  weights_sha256: str | None = None, root: str | Path | None = None
                  ) -> tuple[dict[str, Path], bool]:
    """Paths of the graphs of ``model`` at ``net_size``, exported now only when the cache
    has no valid copy; returns (paths, exported_now)."""
    params = parameters_sha256(model)
    root = Path(root) if root else cache_dir()
    folder = root / cache_key(model.config.name, params, net_size)
    paths = graph_paths(folder, PREFIX)
    if _valid(paths, params):
        return paths, False
    root.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=root))
    try:
        export_onnx(model, net_size, staging, PREFIX, weights=weights,
                    weights_sha256=weights_sha256)
        if not _valid(paths, params):  # else another process's export came first: keep it
            shutil.rmtree(folder, ignore_errors=True)  # an invalid copy
            try:
                staging.rename(folder)
            except OSError:  # another process renamed its export into place meanwhile
                if not _valid(paths, params):
                    raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return paths, True


__all__ = ["CACHE_ENV", "cache_dir", "cache_key", "cached_graphs"]
