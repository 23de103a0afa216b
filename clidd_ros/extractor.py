"""ROS-free feature extraction: image -> keypoints, scores, unit-norm descriptors.

Keypoint convention: (x, y) in input-image pixels, float32, where integer values are pixel
centres (OpenCV's convention). The network runs on the image resized so that H and W are
multiples of 32 (and the longer side at most ``max_image_size``); keypoints are mapped back.

Backends: ``torch`` (the reference), ``triton`` (fused description kernel, CUDA) and the CPU
engines ``onnxruntime`` and ``openvino`` (:mod:`clidd_ros.engines`), which run the same
network exported to ONNX, fixed-size graphs per network size, cached on disk. An engine's
dense graph converts a uint8 frame that is already at the network size (multiples of 32, no
``max_image_size`` cap below it) and, with ONNX Runtime, also selects the keypoints by the
torch rules (NMS, border, top-k; the threshold and the sub-pixel refinement stay torch code):
each was faster there (docs/bench/engine_graph.md). The stages of ``timings_ms`` then merge:
``backbone`` is the whole graph (that conversion, backbone, detection head and, with ONNX
Runtime, NMS + top-k), ``detect`` is 0, ``preprocess`` only checks such a frame (other images:
conversion and resize, as with torch), and ``postprocess`` is NMS + border + threshold + top-k
with OpenVINO as with torch, but only the threshold and the pixel coordinates with ONNX Runtime
(both: the sub-pixel refinement when asked). A gray image goes into the engine's gray graph as
one channel.

With ``triton``, the first description (normally the warm-up) first runs the fused kernels'
self-test (:func:`clidd_ros.kernels.triton_ops.self_test`: on a GPU it also tunes them for
``max_keypoints``); when it fails the extractor logs the reason once, keeps it in
``kernel_fallback`` (the node's /diagnostics) and describes with torch from then on.
"""
from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F

from .backends import ENGINES, resolve_backend
from .model import build_model, fuse_bn, get_config
from .model.postprocess import keypoints_from_top_k, select_keypoints
from .model.weights import (
    WeightsError,
    load_into,
    load_manifest,
    read_state_dict,
    sha256_of,
    shipped_state_dict,
)

if TYPE_CHECKING:
    from .engines.auto import BackendDecision

MIN_SIDE = 32
_LOG = logging.getLogger(__name__)


@dataclass
class Features:
    """Sparse features of one image."""

    keypoints: np.ndarray  # (N, 2) float32, x then y, input pixels
    scores: np.ndarray  # (N,) float32, detection logits
    descriptors: np.ndarray  # (N, D) float32, unit norm
    image_size: tuple[int, int]  # (height, width) of the input image
    timings_ms: dict[str, float] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.keypoints)


def resolve_device(device: str | torch.device) -> torch.device:
    if isinstance(device, torch.device):
        return device
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"device={device!r} requested but CUDA is not available on this "
                           "machine; use device='cpu' or 'auto'")
    if device != "cpu" and not device.startswith("cuda"):
        raise ValueError(f"device must be 'auto', 'cpu' or 'cuda[:N]', got {device!r}")
    return torch.device(device)


def image_to_tensor(image: np.ndarray, gray_channels: int = 3) -> torch.Tensor:
    """Validate an HxW (uint8/uint16/float32) or HxWx3 uint8 RGB image -> (1, 3, H, W) in [0, 1]
    (a gray image in all three channels; ``gray_channels=1``: (1, 1, H, W) for a gray one)."""
    scale = check_image(image)
    # One pass that reads the channels planar and writes a new float32 array (the input may be
    # a read-only view of a message buffer): the same values as converting, dividing and
    # transposing one after the other, 0.6 instead of 1.3 ms for 640x480 RGB (1 thread).
    planar = image[None, None] if image.ndim == 2 else image.transpose(2, 0, 1)[None]
    tensor = torch.from_numpy(np.divide(planar, np.float32(scale), dtype=np.float32))
    if scale == 1.0:
        tensor = torch.nan_to_num_(tensor).clamp_(0.0, 1.0)
    if image.ndim == 2 and gray_channels != 1:
        tensor = tensor.expand(1, gray_channels, *image.shape).contiguous()
    return tensor


def check_image(image: np.ndarray) -> float:
    """Raise ValueError unless ``image`` is one the Extractor takes; returns the value that
    maps it to [0, 1] (255 for uint8, 65535 for uint16, 1 for float32)."""
    if not isinstance(image, np.ndarray):
        raise ValueError(f"image must be a numpy array, got {type(image).__name__}")
    if image.ndim == 2:
        scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0,
                 np.dtype(np.float32): 1.0}.get(image.dtype)
        if scale is None:
            raise ValueError(f"a gray image must be uint8, uint16 or float32, got {image.dtype}")
    elif image.ndim == 3 and image.shape[2] == 3:
        if image.dtype != np.uint8:
            raise ValueError(f"an RGB image must be uint8, got {image.dtype}")
        scale = 255.0
    else:
        raise ValueError(f"image must be HxW or HxWx3 (RGB), got shape {image.shape}")
    height, width = image.shape[:2]
    if height < MIN_SIDE or width < MIN_SIDE:
        raise ValueError(f"image is {width}x{height} px; both sides must be at least {MIN_SIDE}")
    return scale


def network_size(height: int, width: int, max_image_size: int | None) -> tuple[int, int]:
    """(H, W) the network runs at: scaled to the size cap, rounded down to multiples of 32."""
    scale = 1.0
    if max_image_size:
        scale = min(1.0, max_image_size / max(height, width))
    net_h = int(height * scale) // 32 * 32
    net_w = int(width * scale) // 32 * 32
    if net_h < MIN_SIDE or net_w < MIN_SIDE:
        raise ValueError(f"image {width}x{height} with max_image_size={max_image_size} leaves "
                         f"less than {MIN_SIDE} px for the network")
    return net_h, net_w


class Extractor:
    """CLIDD keypoints and descriptors for numpy images.

    ``weights``: None = the shipped weights of ``variant``; a path = our own or an official
    release file (plain state dict, loaded with weights_only=True); "random" = random init.
    ``backend``: auto, torch, triton, onnxruntime or openvino (CPU engines: ``device`` auto
    then means the CPU; a missing engine package is an EngineUnavailable error naming
    ``pip install .[engines]``). auto is triton on CUDA when installed; on the CPU it is the
    fastest of torch and the installed engines, timed on the first frame of each network size
    and input kind (:mod:`clidd_ros.engines.auto`; ``backend`` says torch until then,
    ``backend_decisions`` holds each choice and its table by (height, width, input kind)); an
    engine that fails there is dropped with a warning, and the engines not chosen are closed.
    """

    def __init__(
        self,
        variant: str = "A48",
        weights: str | Path | None = None,
        device: str = "auto",
        backend: str = "auto",
        max_keypoints: int = 1024,
        nms_radius: int = 2,
        score_threshold: float | None = None,
        max_image_size: int | None = None,
        subpixel: bool = True,
        fuse: bool = True,
        **ablation,
    ):
        if max_keypoints < 1:
            raise ValueError(f"max_keypoints must be >= 1, got {max_keypoints}")
        if nms_radius < 0:
            raise ValueError(f"nms_radius must be >= 0, got {nms_radius}")
        if max_image_size is not None and max_image_size < MIN_SIDE:
            raise ValueError(f"max_image_size must be >= {MIN_SIDE}, got {max_image_size}")
        self.config = get_config(variant, **ablation)
        self.variant = self.config.name
        self.device = resolve_device("cpu" if backend in ENGINES and device == "auto"
                                     else device)
        self.backend = resolve_backend(backend, self.device)
        # backend auto on the CPU: torch until the first frame of each network size and input
        # kind picks the fastest of torch and the installed engines (engines/auto.py).
        self._auto_cpu = backend == "auto" and self.device.type == "cpu"
        if self._auto_cpu:
            from .engines import auto

            auto.pinned()  # a bad or not installed $CLIDD_CPU_BACKEND fails here, not per frame
        self.backend_decisions: dict[tuple[int, int, str], BackendDecision] = {}
        self.max_keypoints = int(max_keypoints)
        self.nms_radius = int(nms_radius)
        self.score_threshold = score_threshold
        self.max_image_size = max_image_size
        self.subpixel = subpixel
        self._fuse = fuse
        self.weights_source = "random" if weights == "random" else str(weights or "shipped")
        # Why the fused kernels are not used (their self-test failed), None while they are.
        self.kernel_fallback: str | None = None
        self._kernel_tested = False
        self._engine = None  # the EngineNetwork of the current backend (None for torch/triton)
        self._engines: dict[str, object] = {}  # engines.network.EngineNetwork per engine
        network = build_model(self.config)
        if weights is None:
            load_into(network, shipped_state_dict(self.variant), f"shipped {self.variant} weights")
        elif weights != "random":
            load_into(network, read_state_dict(weights), str(weights))
        self._set_network(network)

    def _set_network(self, network: torch.nn.Module) -> None:
        network = network.eval()
        self.model = (fuse_bn(network) if self._fuse else network).to(self.device)
        self._engines.clear()
        if self._auto_cpu:  # new weights: the choices are made again
            self.backend_decisions.clear()
            self._use("torch")
        else:
            self._use(self.backend)

    def _use(self, backend: str) -> None:
        """Make ``backend`` the current one (an engine's network built on first use)."""
        if backend in ENGINES and backend not in self._engines:
            from .engines.network import EngineNetwork
            self._engines[backend] = EngineNetwork(backend, self.model,
                                                   weights=self.weights_source,
                                                   weights_sha256=self.weights_sha256())
        self.backend = backend
        self._engine = self._engines.get(backend)

    def _backend_for(self, net_size: tuple[int, int], input_kind: str,
                     call: Callable[[], object]) -> None:
        """backend auto on the CPU: use the backend chosen for ``net_size`` and ``input_kind``,
        choosing it now (timing ``call``, one extraction of this frame) on the first such
        frame, then closing what the engines not chosen opened for it."""
        decision = self.backend_decisions.get((*net_size, input_kind))
        if decision is None:
            from .engines import auto

            def with_backend(backend: str) -> Callable[[], object]:
                def run():
                    self._use(backend)
                    return call()
                return run

            key = auto.cache_key(self.variant, net_size, input_kind, self.max_keypoints,
                                 self.nms_radius, self.subpixel, torch.get_num_threads())
            try:
                decision = auto.decide(net_size, key, with_backend, input_kind=input_kind)
                # current before it is recorded: /diagnostics reads both from another thread
                self._use(decision.backend)
                self.backend_decisions[(*net_size, input_kind)] = decision
            finally:  # what the candidates opened goes, unless chosen (now or before)
                self._release_unchosen(net_size)
        self._use(decision.backend)

    def _release_unchosen(self, net_size: tuple[int, int]) -> None:
        """Close the graphs of ``net_size`` in engines not chosen for it, and drop engines
        chosen for no size: timing candidates must not keep their graphs and sessions."""
        chosen = {decision.backend for decision in self.backend_decisions.values()}
        chosen_here = {decision.backend for key, decision in self.backend_decisions.items()
                       if key[:2] == tuple(net_size)}
        for name, engine in list(self._engines.items()):
            if name not in chosen_here:
                engine.release(net_size)
            if name not in chosen:
                del self._engines[name]
        self._engine = self._engines.get(self.backend)

    def warm_up(self, side: int = 64) -> None:
        """One extraction of a blank side x side image, so that a caller's first frame pays
        no lazy set-up; ``backend: auto`` makes no choice at this size."""
        blank = np.zeros((side, side), np.uint8)
        if self._auto_cpu:
            self._use("torch")
            self._extract(blank, time.perf_counter(), choose_backend=False)
        else:
            self(blank)

    def weights_sha256(self) -> str | None:
        """sha256 of the weights file (None for random weights), for the engine's sidecar."""
        if self.weights_source == "random":
            return None
        if self.weights_source == "shipped":
            return load_manifest()["variants"][self.variant]["sha256"]
        return sha256_of(Path(self.weights_source))

    def load_official(self, path: str | Path) -> None:
        """Load an authors' release file (A48.pth ... U128.pth) into this extractor."""
        network = build_model(self.config)
        load_into(network, read_state_dict(path), str(path))
        self.weights_source = str(path)
        self._set_network(network)

    @property
    def backend_auto(self) -> bool:
        """Whether ``backend`` is chosen per network size (auto on the CPU)."""
        return self._auto_cpu

    @property
    def descriptor_dim(self) -> int:
        return self.config.c_desc

    @torch.inference_mode()
    def extract_tensor(self, images: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor,
                                                                  torch.Tensor]]:
        """Batched entry point: (B, 3, H, W) float in [0, 1], H and W multiples of 32.

        Returns per image (keypoints (N, 2), scores (N,), descriptors (N, D)) in the batch's
        pixel coordinates, on the extractor's device.
        """
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (B, 3, H, W), got {tuple(images.shape)}")
        height, width = images.shape[-2:]
        if height % 32 or width % 32 or height < MIN_SIDE or width < MIN_SIDE:
            raise ValueError(f"H and W must be multiples of 32 (>= 32), got {height}x{width}")
        images = images.to(self.device, torch.float32)
        if self._auto_cpu:
            self._backend_for((int(height), int(width)), f"tensor{len(images)}",
                              lambda: self._extract_batch(images))
        return self._extract_batch(images)

    def _extract_batch(self, images: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor,
                                                                   torch.Tensor]]:
        height, width = images.shape[-2:]
        logits, levels, top = self._dense(images)
        selected = self._select(logits, top)
        counts = [len(k) for k, _ in selected]
        n_max = max(counts) if counts else 0
        padded = images.new_zeros(len(selected), n_max, 2)
        for b, (kps, _) in enumerate(selected):
            padded[b, :len(kps)] = kps
        descriptors = self._describe(levels, padded, (height, width))
        return [(kps, scores, descriptors[b, :len(kps)])
                for b, (kps, scores) in enumerate(selected)]

    def __call__(self, image: np.ndarray) -> Features:
        """Features of one image: HxW gray (uint8, uint16, float32 in [0, 1]) or HxWx3 RGB.

        ``timings_ms`` has the stages and ``total``, the wall time of the whole call (freeing
        the intermediate maps included), so callers can tell their own cost from ours.
        """
        start = time.perf_counter()
        features = self._extract(image, start)
        features.timings_ms["total"] = _lap(start, self.device)
        return features

    def network_tensor(self, image: np.ndarray, gray_channels: int = 3) -> torch.Tensor:
        """``image`` as the network's (1, C, h, w) float input on this extractor's device:
        [0, 1] scaling, then the antialiased resize to the network size (ValueError for an
        image it refuses)."""
        tensor = image_to_tensor(image, gray_channels=gray_channels).to(self.device)
        height, width = tensor.shape[-2:]
        net_h, net_w = network_size(height, width, self.max_image_size)
        if (net_h, net_w) != (height, width):
            tensor = F.interpolate(tensor, size=(net_h, net_w), mode="bilinear",
                                   align_corners=False, antialias=True)
        return tensor

    @torch.inference_mode()
    def _extract(self, image: np.ndarray, start: float, choose_backend: bool = True
                 ) -> Features:
        timings = {}
        check_image(image)
        height, width = image.shape[:2]
        net_h, net_w = network_size(height, width, self.max_image_size)
        if self._auto_cpu and choose_backend:
            kind = f"{image.dtype}{'x3' if image.ndim == 3 else ''}" + (
                "" if (net_h, net_w) == (height, width) else "-resized")
            self._backend_for((net_h, net_w), kind, lambda: self._extract(
                image, time.perf_counter(), choose_backend=False))
        if (self._engine is not None and image.dtype == np.uint8
                and (net_h, net_w) == (height, width)):
            network_input = image  # the engine's dense_rgb8 / dense_gray8 graph converts it
        else:
            # An engine has a graph for gray images (dense_gray): no three-channel copy for it.
            network_input = self.network_tensor(image, 3 if self._engine is None else 1)
        timings["preprocess"] = _lap(start, self.device)
        logits, levels, top = self._dense(network_input, timings)
        t = time.perf_counter()
        (keypoints, scores), = self._select(logits, top)
        timings["postprocess"] = _lap(t, self.device)
        t = time.perf_counter()
        descriptors = self._describe(levels, keypoints[None], (net_h, net_w))[0]
        timings["describe"] = _lap(t, self.device)
        # Network pixel centres -> input pixel centres.
        scale = keypoints.new_tensor([width / net_w, height / net_h])
        keypoints = (keypoints + 0.5) * scale - 0.5
        return Features(
            keypoints=keypoints.float().cpu().numpy().reshape(-1, 2),
            scores=scores.float().cpu().numpy().reshape(-1),
            descriptors=descriptors.float().cpu().numpy().reshape(-1, self.descriptor_dim),
            image_size=(int(height), int(width)),
            timings_ms=timings,
        )

    def _dense(self, images: torch.Tensor | np.ndarray,
               timings: dict[str, float] | None = None
               ) -> tuple[torch.Tensor, list[torch.Tensor], tuple | None]:
        """Logits, the three levels and an engine graph's keypoint selection (top scores and
        indices; None without); with ``timings``, the backbone and detect stages. A numpy
        image: uint8 RGB or gray at the network size, for an engine."""
        start = time.perf_counter()
        if self._engine is not None:
            dense = self._engine.dense(images, self.max_keypoints, self.nms_radius)
            if timings is not None:
                timings["backbone"] = _lap(start, self.device)
                timings["detect"] = 0.0  # inside the engine's dense graph
            return dense
        levels = self.model.backbone(images)
        if timings is not None:
            timings["backbone"] = _lap(start, self.device)
            start = time.perf_counter()
        logits = self.model.detect(levels)
        if timings is not None:
            timings["detect"] = _lap(start, self.device)
        return logits, levels, None

    def _select(self, logits: torch.Tensor, top: tuple | None
                ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per image (keypoints, scores): by select_keypoints, or finished from the graph's."""
        if top is None:
            return select_keypoints(logits, self.max_keypoints, self.nms_radius,
                                    self.score_threshold, subpixel=self.subpixel)
        return keypoints_from_top_k(logits, *top, self.nms_radius, self.score_threshold,
                                    self.subpixel)

    def _describe(self, levels: list[torch.Tensor], keypoints: torch.Tensor,
                  net_size: tuple[int, int]) -> torch.Tensor:
        if self._engine is not None:
            return self._engine.describe(levels, keypoints, net_size, self.max_keypoints,
                                         self.nms_radius)
        if self.backend == "triton" and not self._kernel_tested:
            self._self_test_kernel()
        return self.model.describe(levels, keypoints, net_size, backend=self.backend)

    def _self_test_kernel(self) -> None:
        """Before the fused kernels first serve: their self-test, and torch if it fails."""
        from .kernels.triton_ops import self_test
        self._kernel_tested = True
        reason = self_test(
            lambda backend, levels, keypoints, size: self.model.describe(
                levels, keypoints, size, backend=backend),
            self.config.channels, self.device, self.max_keypoints)
        if reason is not None:
            self.kernel_fallback = f"{reason}; describing with torch instead"
            _LOG.warning("clidd_ros: backend triton on %s: %s", self.device,
                         self.kernel_fallback)
            self._use("torch")


def _lap(start: float, device: torch.device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return (time.perf_counter() - start) * 1e3


__all__ = ["Extractor", "Features", "WeightsError", "check_image", "image_to_tensor",
           "network_size", "resolve_device"]
