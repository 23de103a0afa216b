"""The backends behind ``Extractor(backend=...)``: their names, and whether one can run here.

``torch`` is the reference; ``triton`` runs the fused description head
(:mod:`clidd_ros.kernels`) on a GPU; the CPU engines (``onnxruntime``, ``openvino``,
:mod:`clidd_ros.engines`) run the whole network. This module sits below both kernels and
engines so that either can ask it: at import time it loads neither torch, triton nor an
engine (an engine's package is found without importing it). The engine packages are an
optional extra (``pip install .[engines]``); without them every other backend works and
asking for an engine is a clear error.
"""
from __future__ import annotations

import importlib.util
import os
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

ENGINES = ("onnxruntime", "openvino")
BACKENDS = ("auto", "torch", "triton", *ENGINES)
INSTALL_HINT = "pip install .[engines]"


class EngineUnavailable(RuntimeError):
    """An engine backend was asked for but cannot run here (package missing, not a CPU)."""


def engine_installed(name: str) -> bool:
    """True when the engine's Python package can be imported (checked without importing it)."""
    return importlib.util.find_spec(name) is not None


def installed_engines() -> tuple[str, ...]:
    return tuple(name for name in ENGINES if engine_installed(name))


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


def triton_available() -> bool:
    try:
        import triton  # noqa: F401
    except ImportError:
        return False
    return True


def interpreter_mode() -> bool:
    """True under TRITON_INTERPRET=1, where Triton kernels run on CPU tensors (tests only)."""
    return os.environ.get("TRITON_INTERPRET", "0") == "1"


def resolve_backend(backend: str, device: torch.device) -> str:
    """Pick the concrete backend for a device; a clear error when the request cannot be met."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "torch":
        return "torch"
    if backend in ENGINES:
        require_engine(backend, device.type)  # EngineUnavailable says how to install it
        return backend
    usable = triton_available() and (device.type == "cuda" or interpreter_mode())
    if backend == "triton" and not usable:
        reason = "triton is not installed" if not triton_available() else (
            f"the device is {device.type!r}; the Triton kernel needs CUDA "
            "(or TRITON_INTERPRET=1 for tests)")
        raise RuntimeError(f"backend='triton' is unavailable: {reason}")
    if backend == "auto":
        return "triton" if usable and device.type == "cuda" else "torch"
    return "triton"
