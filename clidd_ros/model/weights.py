"""Loading weights: shipped files (hash-checked against the manifest) or official releases.

Every file is read with ``torch.load(..., weights_only=True)``, so a pickle carrying code is
refused; shipped files are also checked against the sha256 in ``clidd_ros/weights/manifest.json``.
Every failure is a :class:`WeightsError` with a one-line message that says what is wrong with
the file (a directory, not a PyTorch checkpoint, objects other than tensors, another variant's
checkpoint), never torch's own advice to load it with ``weights_only=False``.
"""
from __future__ import annotations

import hashlib
import json
import pickle
import zipfile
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


# What torch.save writes: a zip archive with a data.pkl, or (before torch 1.6, or with
# _use_new_zipfile_serialization=False) a pickle that starts with torch's magic number.
_LEGACY_MAGIC = b"\x80\x02\x8a\nl\xfc\x9cF\xf9 j\xa8P\x19"


def is_torch_checkpoint(path: Path) -> bool:
    """Whether ``path`` has the layout of a file written by ``torch.save`` (not its content)."""
    try:
        with open(path, "rb") as handle:
            if handle.read(len(_LEGACY_MAGIC)) == _LEGACY_MAGIC:
                return True
        with zipfile.ZipFile(path) as archive:
            return any(name.endswith("/data.pkl") or name == "data.pkl"
                       for name in archive.namelist())
    except (OSError, zipfile.BadZipFile):
        return False


def _unreadable(path: Path, exc: Exception) -> WeightsError:
    """The one-line reason ``torch.load(path, weights_only=True)`` failed with ``exc``."""
    if not is_torch_checkpoint(path):
        return WeightsError(f"weights {path} is not a PyTorch checkpoint (a file written by "
                            "torch.save, e.g. A48.pt); damaged, or another kind of file")
    if isinstance(exc, pickle.UnpicklingError) and "weights_only" in str(exc):
        return WeightsError(f"weights {path} holds Python objects, not only tensors: refused "
                            "(weights are read tensors-only, so no code in a file ever runs)")
    first_line = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
    return WeightsError(f"weights {path} is a damaged PyTorch checkpoint: {first_line}")


def read_state_dict(path: str | Path,
                    expected_sha256: str | None = None) -> dict[str, torch.Tensor]:
    """A plain state dict from ``path``, as float32 tensors; clear errors for every failure."""
    path = Path(path)
    if path.is_dir():
        raise WeightsError(f"weights {path} is a directory; give the weights file (.pt) in it")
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
        raise _unreadable(path, exc) from exc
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


def _shapes(state: dict[str, torch.Tensor]) -> dict[str, tuple[int, ...]]:
    return {name: tuple(tensor.shape) for name, tensor in state.items()}


def checkpoint_variant(state: dict[str, torch.Tensor]) -> str | None:
    """The variant whose network has exactly the parameter names and shapes of ``state``
    (None when none has)."""
    from .config import VARIANTS
    from .network import build_model

    shapes = _shapes(state)
    for name, config in VARIANTS.items():
        with torch.device("meta"):  # shapes only: nothing allocated or initialised
            expected = build_model(config).state_dict()
        if _shapes(expected) == shapes:
            return name
    return None


def load_into(model: torch.nn.Module, state: dict[str, torch.Tensor], source: str) -> None:
    """Strict load; a WeightsError in one line when ``state`` does not fit: the variant the
    file is a checkpoint of, else how many names are missing, unexpected or of other shapes."""
    name = model.config.name
    want, have = _shapes(model.state_dict()), _shapes(state)
    if want != have:
        other = checkpoint_variant(state)
        if other is not None and other != name:
            article = "an" if other[0] in "AEFHILMNORSX" else "a"  # as the letter is said
            raise WeightsError(f"{source}: this is {article} {other} checkpoint, not {name}; "
                               f"set variant:={other}")
        missing = sorted(want.keys() - have.keys())
        unexpected = sorted(have.keys() - want.keys())
        reshaped = sorted(key for key in want.keys() & have.keys() if want[key] != have[key])
        parts = [f"{len(missing)} missing (first {missing[0]})" if missing else "",
                 f"{len(unexpected)} unexpected (first {unexpected[0]})" if unexpected else "",
                 (f"{len(reshaped)} of another shape (first {reshaped[0]}: file "
                  f"{list(have[reshaped[0]])}, {name} {list(want[reshaped[0]])})")
                 if reshaped else ""]
        raise WeightsError(f"{source} does not fit {name}: parameters "
                           + ", ".join(part for part in parts if part))
    model.load_state_dict(state, strict=True)
