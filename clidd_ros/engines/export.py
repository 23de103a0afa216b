"""The deployment-form network as ONNX: a dense graph and a description-head graph + a JSON.

Files written by :func:`export_onnx` for a prefix P (``clidd-export onnx`` and the engine
cache both use it):

* ``P.dense.onnx``: ``image`` (1, 3, H, W) float32 RGB in [0, 1] -> ``logits`` (1, 1, H, W)
  detection logits, ``level1`` (1, C1, H/2, W/2), ``level2`` (1, C2, H/8, W/8), ``level3``
  (1, C3, H/32, W/32) and, exported with a :class:`Selection` of K keypoints, the keypoint
  selection of :func:`clidd_ros.model.postprocess.select_keypoints`: NMS by max-pool
  equality, the 4-pixel border and top-k, as ``top_scores`` (1, K) float32, best first, -inf
  past the pixels that survived, and ``top_indices`` (1, K) int64, flat indices y * W + x (the
  score threshold and the sub-pixel refinement stay outside). All shapes are fixed at export:
  H and W (multiples of 32) and a batch of 1 (a dynamic batch axis cost every frame 0.6 ms in
  OpenVINO and 1.2 ms in ONNX Runtime, 6 ms in OpenVINO with the selection inside: A48,
  640x480, 1 thread); a batch runs image by image.
* ``P.dense_gray.onnx``: the same for a gray ``image`` (1, 1, H, W): the first convolution's
  weights summed over its three input channels, which is what the RGB graph computes for a
  gray image copied into all three channels, with a third of that convolution's work and no
  three-channel copy of the frame (A48 at 640x480 in OpenVINO, 1 thread, loaded 2-core CPU:
  dense part 7.4 vs 8.7 ms, whole call 11.6 vs 14.5 ms).
* ``P.dense_rgb8.onnx`` and ``P.dense_gray8.onnx``: the same as ``dense`` and
  ``dense_gray`` for a uint8 image as a camera delivers it, RGB (1, H, W, 3) or gray
  (1, H, W), converted inside (cast, / 255, to NCHW: what
  :func:`clidd_ros.extractor.image_to_tensor` computes), for frames already at the network size.
* ``P.describe.onnx``: the three levels + ``keypoints`` (B, N, 2) float32, x then y in
  network-input pixels, integer = pixel centre -> ``descriptors`` (B, N, D), unit L2 norm.
  B and N are dynamic; sampling is GridSample (bilinear, zeros, align_corners=False), so the
  graph needs opset >= 16.
* ``P.json``: variant and architecture, network size, input layout and normalisation, input
  and output names and shapes, the keypoint convention and the post-processing the torch path
  applies to the logits (NMS, border, threshold, top-k), which of it the dense graphs already
  do (``dense_graph_includes``), the weights' source and sha256, the sha256 of the exported
  parameters and of the graph files, the torch version and the sha256 of the export code
  (``export_code_sha256``: torch version and the traced source).

What went into the dense graphs, measured side by side in ``benchmarks/engine_graph.py``
(docs/bench/engine_graph.md: 640x480, 1024 keypoints, 1 thread, loaded 2-core CPU, three runs;
ms per frame saved): the uint8 -> float conversion of an RGB frame (ONNX Runtime 0.4-1.0,
OpenVINO 0.8-1.8) and of a gray one (OpenVINO 0.2-0.6, ONNX Runtime -0.1 to +0.7), and, for
ONNX Runtime only, the keypoint selection (0.8-2.2; in OpenVINO it cost 0.1-1.1, so there it
stays torch code: runners.py). NMS alone as a bool mask output was not kept: it saved ONNX
Runtime about what the whole selection saves, and cost OpenVINO 0.5-1.1.

The graphs are traced from the BatchNorm-folded torch modules (torch's TorchScript-based ONNX
exporter, ``dynamo=False``: it needs neither onnx nor onnxscript), so they compute exactly what
``Extractor(backend="torch")`` computes, up to float rounding.
"""
from __future__ import annotations

import copy
import hashlib
import json
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..kernels.torch_ops import describe_torch
from ..model.network import CLIDD
from ..model.postprocess import BORDER
from ..model.weights import sha256_of
from . import export_code_sha256

OPSET = 17
DENSE_INPUTS = ("image",)
DENSE_OUTPUTS = ("logits", "level1", "level2", "level3")
TOP_K_OUTPUTS = ("top_scores", "top_indices")
DESCRIBE_INPUTS = ("level1", "level2", "level3", "keypoints")
DESCRIBE_OUTPUTS = ("descriptors",)
DENSE_GRAPHS = ("dense", "dense_gray", "dense_rgb8", "dense_gray8")
GRAPHS = (*DENSE_GRAPHS, "describe")
SIDECAR_FORMAT = "clidd_ros-onnx"
SIDECAR_VERSION = 2  # 2: uint8 input graphs, batch 1, optional keypoint selection inside
# One chunk of keypoints whatever N: the chunk loop of describe_torch is Python, a traced graph
# would keep the example's chunk count (and silently drop keypoints past the first chunk).
_ONE_CHUNK = 2**31 - 1


@dataclass(frozen=True)
class Selection:
    """Keypoint selection inside the dense graphs: the ``top_k`` highest logits among the
    pixels that equal the max of their (2r+1)^2 window (r = ``nms_radius``, 0: no NMS) and
    lie at least BORDER pixels from the edge: select_keypoints without threshold and sub-pixel."""

    top_k: int
    nms_radius: int = 2

    def __post_init__(self):
        if self.top_k < 1 or self.nms_radius < 0:
            raise ValueError(f"the selection in the graph needs top_k >= 1 and nms_radius >= 0, "
                             f"got top_k={self.top_k}, nms_radius={self.nms_radius}")


class DenseGraph(nn.Module):
    """Backbone + detection head: image -> (logits, level1, level2, level3), with a
    ``selection`` then (top_scores, top_indices). ``channels=1``: for a gray image, the first
    convolution folded over its input channels; ``uint8``: the image is uint8, (B, H, W, 3) RGB
    or (B, H, W) gray, converted inside as image_to_tensor does."""

    def __init__(self, model: CLIDD, net_size: tuple[int, int], channels: int = 3, *,
                 uint8: bool = False, selection: Selection | None = None):
        super().__init__()
        if channels == 1:
            model = copy.deepcopy(model)
            first = model.block1[0].layer[0]
            folded = nn.Conv2d(1, first.out_channels, first.kernel_size, first.stride,
                               first.padding, bias=first.bias is not None)
            with torch.no_grad():
                folded.weight.copy_(first.weight.sum(dim=1, keepdim=True))
                if first.bias is not None:
                    folded.bias.copy_(first.bias)
            model.block1[0].layer[0] = folded
        elif channels != 3:
            raise ValueError(f"channels must be 1 or 3, got {channels}")
        self.model = model
        self.channels = channels
        self.uint8 = uint8
        self.selection = selection
        height, width = check_net_size(net_size)
        inside = torch.zeros(1, 1, height, width, dtype=torch.bool)
        inside[..., BORDER:height - BORDER, BORDER:width - BORDER] = True
        self.register_buffer("inside_border", inside, persistent=False)

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, ...]:
        if self.uint8:
            planar = image[:, None] if self.channels == 1 else image.permute(0, 3, 1, 2)
            image = planar.to(torch.float32) / 255.0
        levels = self.model.backbone(image)
        logits = self.model.detect(levels)
        if self.selection is None:
            return (logits, *levels)
        keep = self.inside_border
        if self.selection.nms_radius > 0:
            keep = keep & (logits == separable_window_max(logits, self.selection.nms_radius))
        candidates = torch.where(keep, logits, torch.tensor(float("-inf")))
        top_scores, top_indices = candidates.flatten(1).topk(self.selection.top_k, dim=1)
        return (logits, *levels, top_scores, top_indices)


def separable_window_max(logits: torch.Tensor, radius: int) -> torch.Tensor:
    """postprocess.window_max as two one-dimensional MaxPools, a row then a column pass
    (padding never wins a max): in OpenVINO 1.9 instead of 4.7 ms over the plain A48 graph
    at 640x480 for one 5x5 MaxPool (as fast in ONNX Runtime)."""
    size = 2 * radius + 1
    rows = F.max_pool2d(logits, (1, size), stride=1, padding=(0, radius))
    return F.max_pool2d(rows, (size, 1), stride=1, padding=(radius, 0))


class DescribeGraph(nn.Module):
    """Description head at a fixed network size: (level1..3, keypoints) -> descriptors."""

    def __init__(self, model: CLIDD, net_size: tuple[int, int]):
        super().__init__()
        self.model = model
        self.net_size = (int(net_size[0]), int(net_size[1]))

    def forward(self, level1, level2, level3, keypoints) -> torch.Tensor:
        return describe_torch([level1, level2, level3], keypoints, self.net_size,
                              self.model.head_weights(), max_offset=self.model.config.max_offset,
                              chunk_size=_ONE_CHUNK)


def parameters_sha256(model: nn.Module) -> str:
    """sha256 over the architecture and every parameter/buffer (float32 bytes, sorted names):
    what decides the exported graphs, whatever file the weights came from."""
    digest = hashlib.sha256(repr(getattr(model, "config", "")).encode())
    for name, tensor in sorted(model.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
    return digest.hexdigest()


def check_net_size(net_size: tuple[int, int]) -> tuple[int, int]:
    height, width = (int(v) for v in net_size)
    if height % 32 or width % 32 or height < 32 or width < 32:
        raise ValueError(f"the network size must be multiples of 32 (>= 32), got "
                         f"{width}x{height} (width x height)")
    return height, width


def graph_paths(folder: str | Path, prefix: str) -> dict[str, Path]:
    folder = Path(folder)
    return {"dense": folder / f"{prefix}.dense.onnx",
            "dense_gray": folder / f"{prefix}.dense_gray.onnx",
            "dense_rgb8": folder / f"{prefix}.dense_rgb8.onnx",
            "dense_gray8": folder / f"{prefix}.dense_gray8.onnx",
            "describe": folder / f"{prefix}.describe.onnx",
            "sidecar": folder / f"{prefix}.json"}


def trace_to_onnx(module: nn.Module, args: tuple, path: Path, inputs, outputs, dynamic=None,
                  opset: int = OPSET) -> None:
    """Trace ``module`` on ``args`` into an ONNX file (fixed shapes but the ``dynamic`` axes)."""
    with warnings.catch_warnings():
        # Tracing warns for every Python-level branch on a shape; each one is constant at a
        # fixed network size (B and N never decide a branch for N > 0).
        warnings.simplefilter("ignore")
        torch.onnx.export(module, args, str(path), dynamo=False, opset_version=opset,
                          input_names=list(inputs), output_names=list(outputs),
                          dynamic_axes=dynamic, do_constant_folding=True)


def export_onnx(model: CLIDD, net_size: tuple[int, int], folder: str | Path, prefix: str, *,
                weights: str = "", weights_sha256: str | None = None,
                opset: int = OPSET, selection: Selection | None = None) -> dict:
    """Write the graphs and the sidecar for the BatchNorm-folded ``model``; returns the
    sidecar's content. ``weights``/``weights_sha256`` only describe the source in the JSON;
    ``selection``: the dense graphs also select the keypoints (top_scores, top_indices)."""
    if opset < 16:
        raise ValueError(f"opset must be >= 16 (GridSample), got {opset}")
    height, width = check_net_size(net_size)
    if selection is not None and selection.top_k > height * width:
        raise ValueError(f"top_k {selection.top_k} is more than the {height * width} pixels of "
                         f"the network size {width}x{height}")
    cfg = model.config
    paths = graph_paths(folder, prefix)
    paths["dense"].parent.mkdir(parents=True, exist_ok=True)
    model = model.to("cpu").eval()
    dense_outputs = DENSE_OUTPUTS + (TOP_K_OUTPUTS if selection is not None else ())
    with torch.inference_mode(False), torch.no_grad():
        image = torch.rand(1, 3, height, width, generator=torch.Generator().manual_seed(0))
        image8 = (image * 255).to(torch.uint8)
        examples = {"dense": image, "dense_gray": image[:, :1],
                    "dense_rgb8": image8.permute(0, 2, 3, 1).contiguous(),
                    "dense_gray8": image8[:, 0]}
        for part, example in examples.items():
            graph = DenseGraph(model, (height, width),
                               channels=1 if part.startswith("dense_gray") else 3,
                               uint8=part.endswith("8"), selection=selection)
            # Batch 1, all shapes fixed: a dynamic batch axis made every frame slower.
            trace_to_onnx(graph, (example,), paths[part], DENSE_INPUTS, dense_outputs,
                          opset=opset)
        levels = DenseGraph(model, (height, width))(image)[1:]
        keypoints = torch.tensor([[[4.0, 4.0], [width / 2, height / 3], [width - 5.0, 7.0]]])
        batch, points = {0: "batch"}, {0: "batch", 1: "keypoints"}
        trace_to_onnx(DescribeGraph(model, (height, width)), (*levels, keypoints),
                      paths["describe"], DESCRIBE_INPUTS, DESCRIBE_OUTPUTS,
                      {"level1": batch, "level2": batch, "level3": batch, "keypoints": points,
                       "descriptors": points}, opset)
    def level_shapes(batch):
        return {f"level{index}": [batch, channels, height // stride, width // stride]
                for index, (channels, stride) in enumerate(zip(cfg.channels, (2, 8, 32)),
                                                           start=1)}

    outputs = {name: {"shape": shape, "dtype": "float32"} for name, shape in
               {"logits": [1, 1, height, width], **level_shapes(1)}.items()}
    if selection is not None:
        outputs["top_scores"] = {"shape": [1, selection.top_k], "dtype": "float32"}
        outputs["top_indices"] = {"shape": [1, selection.top_k], "dtype": "int64"}
    inputs = {"dense": {"shape": [1, 3, height, width], "dtype": "float32",
                        "layout": "NCHW", "range": "[0, 1]"},
              "dense_gray": {"shape": [1, 1, height, width], "dtype": "float32",
                             "layout": "NCHW", "range": "[0, 1]"},
              "dense_rgb8": {"shape": [1, height, width, 3], "dtype": "uint8",
                             "layout": "NHWC", "range": "[0, 255]"},
              "dense_gray8": {"shape": [1, height, width], "dtype": "uint8",
                              "layout": "NHW", "range": "[0, 255]"}}
    sidecar = {
        "format": SIDECAR_FORMAT, "version": SIDECAR_VERSION,
        "variant": cfg.name, "config": asdict(cfg), "descriptor_dim": cfg.c_desc,
        "network_size": {"height": height, "width": width},
        "weights": weights, "weights_sha256": weights_sha256,
        "parameters_sha256": parameters_sha256(model),
        "opset": opset, "exported_with": f"torch {torch.__version__}",
        "export_code_sha256": export_code_sha256(),
        **{part: {"file": paths[part].name, "sha256": sha256_of(paths[part]),
                  "inputs": {"image": inputs[part]}, "outputs": outputs}
           for part in DENSE_GRAPHS},
        "describe": {
            "file": paths["describe"].name, "sha256": sha256_of(paths["describe"]),
            "inputs": {**{name: {"shape": shape, "dtype": "float32"}
                          for name, shape in level_shapes("batch").items()},
                       "keypoints": {"shape": ["batch", "keypoints", 2], "dtype": "float32"}},
            "outputs": {"descriptors": {"shape": ["batch", "keypoints", cfg.c_desc],
                                        "dtype": "float32", "norm": "unit L2"}},
        },
        "input": ("float32 in [0, 1] (uint8 / 255, uint16 / 65535), resized (bilinear, "
                  "antialiased) to the network size: RGB into 'dense', a gray image into "
                  "'dense_gray' (or copied into the three channels of 'dense': the same "
                  "result); a uint8 frame already at the network size as it is into "
                  "'dense_rgb8' (RGB) or 'dense_gray8' (gray)"),
        "keypoints": ("x then y, network-input pixels, an integer is a pixel centre; to input "
                      "pixels: (k + 0.5) * input_size / network_size - 0.5"),
        # What the dense graphs do beyond the network, so a consumer knows what is left to it.
        "dense_graph_includes": {
            "input_conversion": ("dense_rgb8 and dense_gray8 only: uint8 NHWC / NHW -> "
                                 "float32 NCHW / 255"),
            "nms_radius": None if selection is None else selection.nms_radius,
            "border_px": None if selection is None else BORDER,
            "top_k": None if selection is None else selection.top_k,
            "score_threshold": False, "subpixel": False,
        },
        "postprocess": {
            "nms": "keep pixels equal to the max of their (2r+1)^2 window, r = 2 by default "
                   "(0 = no NMS)",
            "border_px": BORDER,
            "score_threshold": "optional: keep only logits > threshold (none by default)",
            "top_k": "the max_keypoints highest logits among the kept pixels (1024 by default)",
            "from_the_graph": ("with top_k inside: keep the top_scores > the threshold (> -inf "
                               "without one); pixel (x, y) = (i % W, i // W) of each top_indices "
                               "i; NMS, border and top-k are done"),
            "subpixel": ("the extractor's default, with which the shipped weights are "
                         "measured: shift each kept pixel (x, y) by sum(w * (dx, dy)) over the "
                         "offsets dx, dy in [-r, r], r = max(nms_radius, 1), w = softmax of the "
                         "logits at (x + dx, y + dy) (clamped into the image); describe at the "
                         "shifted positions"),
            "score": "logit; > 0 means more likely a keypoint than not",
        },
    }
    paths["sidecar"].write_text(json.dumps(sidecar, indent=2) + "\n")
    return sidecar


def check_onnx(paths: dict[str, Path]) -> None:
    """onnx.checker (full check, shape inference included) on every graph; needs ``onnx``."""
    try:
        import onnx
    except ImportError as exc:
        from ..backends import INSTALL_HINT
        raise RuntimeError(f"checking the graphs needs the 'onnx' package: {INSTALL_HINT}"
                           ) from exc
    for part in GRAPHS:
        onnx.checker.check_model(onnx.load(str(paths[part])), full_check=True)


__all__ = ["DENSE_GRAPHS", "DENSE_INPUTS", "DENSE_OUTPUTS", "DESCRIBE_INPUTS",
           "DESCRIBE_OUTPUTS", "GRAPHS", "OPSET", "TOP_K_OUTPUTS", "DenseGraph", "DescribeGraph",
           "Selection", "check_net_size", "check_onnx", "export_onnx", "graph_paths",
           "parameters_sha256", "separable_window_max", "trace_to_onnx"]
