"""Loading weights: shipped files (hash-checked against the manifest) or official releases.

Every file is read with ``torch.load(..., weights_only=True)``, so a pickle carrying code is
refused; shipped files are also checked against the sha256 in ``clidd_ros/weights/manifest.json``.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
MANIFEST = WEIGHTS_DIR / "manifest.json"
EXTENSION = ".pt"


class WeightsError(RuntimeError):
    """A weights file is missing, corrupt, tampered with or of the wrong layout."""


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def load_manifest() -> dict:
    if not MANIFEST.is_file():
        return {"variants": {}}
    return json.loads(MANIFEST.read_text())


def shipped_path(variant: str) -> Path:
    return WEIGHTS_DIR / f"{variant}{EXTENSION}"


def read_state_dict(path: str | Path,
                    expected_sha256: str | None = None) -> dict[str, torch.Tensor]:
    """A plain state dict from ``path``, as float32 tensors; clear errors for every failure."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"weights file not found: {path}")
    if expected_sha256 is not None:
        actual = sha256_of(path)
        if actual != expected_sha256:
            raise WeightsError(f"sha256 mismatch for {path}: manifest says {expected_sha256}, "
                               f"file has {actual}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for truncated / hostile files
        raise WeightsError(f"cannot load {path} as a weights-only state dict: {exc}") from exc
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise WeightsError(f"{path} does not hold a state dict of tensors")
    return {k: v.float() if v.is_floating_point() else v for k, v in state.items()}


def shipped_state_dict(variant: str) -> dict[str, torch.Tensor]:
    """The shipped weights of ``variant``, verified against the manifest's sha256."""
    path = shipped_path(variant)
    entry = load_manifest().get("variants", {}).get(variant)
    if entry is None or not path.is_file():
        raise WeightsError(
            f"no shipped weights for variant {variant}: looked for {path} and its entry in "
            f"{MANIFEST}; pass weights=PATH or weights='random'")
    return read_state_dict(path, expected_sha256=entry["sha256"])


def load_into(model: torch.nn.Module, state: dict[str, torch.Tensor], source: str) -> None:
    """Strict load with an error that names the mismatching keys and shapes."""
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise WeightsError(f"{source} does not fit {model.config.name}: {exc}") from exc
