"""The deployment-form network as ONNX: a dense graph and a description-head graph + a JSON.

Files written by :func:`export_onnx` for a prefix P (``clidd-export onnx`` and the engine
cache both use it):

* ``P.dense.onnx``: ``image`` (B, 3, H, W) float32 RGB in [0, 1] -> ``logits`` (B, 1, H, W)
  detection logits, ``level1`` (B, C1, H/2, W/2), ``level2`` (B, C2, H/8, W/8), ``level3``
  (B, C3, H/32, W/32). H and W are fixed at export (multiples of 32), B is dynamic.
* ``P.dense_gray.onnx``: the same for a gray ``image`` (B, 1, H, W): the first convolution's
  weights summed over its three input channels, which is what the RGB graph computes for a
  gray image copied into all three channels, with a third of that convolution's work and no
  three-channel copy of the frame (A48 at 640x480 in OpenVINO, 1 thread, loaded 2-core CPU:
  dense part 7.4 vs 8.7 ms, whole call 11.6 vs 14.5 ms; a uint8 input cast inside the graph
  gained nothing over the float32 one, 7.0 vs 6.9 ms, so the input stays float32).
* ``P.describe.onnx``: the three levels + ``keypoints`` (B, N, 2) float32, x then y in
  network-input pixels, integer = pixel centre -> ``descriptors`` (B, N, D), unit L2 norm.
  B and N are dynamic; sampling is GridSample (bilinear, zeros, align_corners=False), so the
  graph needs opset >= 16.
* ``P.json``: variant and architecture, network size, input layout and normalisation, input
  and output names and shapes, the keypoint convention and the post-processing the torch path
  applies to the logits (NMS, border, top-k), the weights' source and sha256, the sha256 of
  the exported parameters and of both graph files.

The graphs are traced from the BatchNorm-folded torch modules (torch's TorchScript-based ONNX
exporter, ``dynamo=False``: it needs neither onnx nor onnxscript), so they compute exactly what
``Extractor(backend="torch")`` computes, up to float rounding.
"""
from __future__ import annotations

import copy
import hashlib
import json
import warnings
from dataclasses import asdict
from pathlib import Path

import torch
import torch.nn as nn

from ..kernels.torch_ops import describe_torch
from ..model.network import CLIDD
from ..model.postprocess import BORDER
from ..model.weights import sha256_of

OPSET = 17
DENSE_INPUTS = ("image",)
DENSE_OUTPUTS = ("logits", "level1", "level2", "level3")
DESCRIBE_INPUTS = ("level1", "level2", "level3", "keypoints")
DESCRIBE_OUTPUTS = ("descriptors",)
GRAPHS = ("dense", "dense_gray", "describe")
SIDECAR_FORMAT = "clidd_ros-onnx"
SIDECAR_VERSION = 1
# One chunk of keypoints whatever N: the chunk loop of describe_torch is Python, a traced graph
# would keep the example's chunk count (and silently drop keypoints past the first chunk).
_ONE_CHUNK = 2**31 - 1


class DenseGraph(nn.Module):
    """Backbone + detection head: image -> (logits, level1, level2, level3); ``channels=1``:
    for a gray image, the first convolution folded over its input channels."""

    def __init__(self, model: CLIDD, channels: int = 3):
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

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, ...]:
        levels = self.model.backbone(image)
        return (self.model.detect(levels), *levels)


class DescribeGraph(nn.Module):
    """Description head at a fixed network size: (level1..3, keypoints) -> descriptors."""

    def __init__(self, model: CLIDD, net_size: tuple[int, int]):
        super().__init__()
        self.model = model
        self.net_size = (int(net_size[0]), int(net_size[1]))

    def forward(self, level1, level2, level3, keypoints) -> torch.Tensor:
        cfg = self.model.config
        return describe_torch(
            [level1, level2, level3], keypoints, self.net_size,
            self.model.dcn.weight.flatten(1), self.model.dcn.bias,
            self.model.post_conv.weight.flatten(1, 2).view(cfg.c_desc, cfg.c_sum, cfg.m),
            self.model.post_conv.bias, max_offset=cfg.max_offset, chunk_size=_ONE_CHUNK)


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
            "describe": folder / f"{prefix}.describe.onnx",
            "sidecar": folder / f"{prefix}.json"}


def _export(module: nn.Module, args: tuple, path: Path, inputs, outputs, dynamic, opset):
    with warnings.catch_warnings():
        # Tracing warns for every Python-level branch on a shape; each one is constant at a
        # fixed network size (B and N never decide a branch for N > 0).
        warnings.simplefilter("ignore")
        torch.onnx.export(module, args, str(path), dynamo=False, opset_version=opset,
                          input_names=list(inputs), output_names=list(outputs),
                          dynamic_axes=dynamic, do_constant_folding=True)


def export_onnx(model: CLIDD, net_size: tuple[int, int], folder: str | Path, prefix: str, *,
                weights: str = "", weights_sha256: str | None = None,
                opset: int = OPSET) -> dict:
    """Write both graphs and the sidecar for the BatchNorm-folded ``model``; returns the
    sidecar's content. ``weights``/``weights_sha256`` only describe the source in the JSON."""
    if opset < 16:
        raise ValueError(f"opset must be >= 16 (GridSample), got {opset}")
    height, width = check_net_size(net_size)
    cfg = model.config
    paths = graph_paths(folder, prefix)
    paths["dense"].parent.mkdir(parents=True, exist_ok=True)
    model = model.to("cpu").eval()
    batch = {0: "batch"}
    with torch.inference_mode(False), torch.no_grad():
        image = torch.rand(1, 3, height, width, generator=torch.Generator().manual_seed(0))
        dense = DenseGraph(model)
        dense_axes = {name: batch for name in DENSE_INPUTS + DENSE_OUTPUTS}
        _export(dense, (image,), paths["dense"], DENSE_INPUTS, DENSE_OUTPUTS, dense_axes, opset)
        _export(DenseGraph(model, channels=1), (image[:, :1],), paths["dense_gray"],
                DENSE_INPUTS, DENSE_OUTPUTS, dense_axes, opset)
        levels = dense(image)[1:]
        keypoints = torch.tensor([[[4.0, 4.0], [width / 2, height / 3], [width - 5.0, 7.0]]])
        points = {0: "batch", 1: "keypoints"}
        _export(DescribeGraph(model, (height, width)), (*levels, keypoints), paths["describe"],
                DESCRIBE_INPUTS, DESCRIBE_OUTPUTS,
                {"level1": batch, "level2": batch, "level3": batch, "keypoints": points,
                 "descriptors": points}, opset)
    shapes = {"logits": ["batch", 1, height, width]}
    for index, (channels, stride) in enumerate(zip(cfg.channels, (2, 8, 32)), start=1):
        shapes[f"level{index}"] = ["batch", channels, height // stride, width // stride]
    sidecar = {
        "format": SIDECAR_FORMAT, "version": SIDECAR_VERSION,
        "variant": cfg.name, "config": asdict(cfg), "descriptor_dim": cfg.c_desc,
        "network_size": {"height": height, "width": width},
        "weights": weights, "weights_sha256": weights_sha256,
        "parameters_sha256": parameters_sha256(model),
        "opset": opset, "exported_with": f"torch {torch.__version__}",
        **{part: {
            "file": paths[part].name, "sha256": sha256_of(paths[part]),
            "inputs": {"image": {"shape": ["batch", channels, height, width],
                                 "dtype": "float32"}},
            "outputs": {name: {"shape": shapes[name], "dtype": "float32"}
                        for name in DENSE_OUTPUTS},
        } for part, channels in (("dense", 3), ("dense_gray", 1))},
        "describe": {
            "file": paths["describe"].name, "sha256": sha256_of(paths["describe"]),
            "inputs": {**{f"level{i}": {"shape": shapes[f"level{i}"], "dtype": "float32"}
                          for i in (1, 2, 3)},
                       "keypoints": {"shape": ["batch", "keypoints", 2], "dtype": "float32"}},
            "outputs": {"descriptors": {"shape": ["batch", "keypoints", cfg.c_desc],
                                        "dtype": "float32", "norm": "unit L2"}},
        },
        "input": ("NCHW float32 in [0, 1] (uint8 / 255, uint16 / 65535), resized (bilinear, "
                  "antialiased) to the network size: RGB into 'dense', a gray image into "
                  "'dense_gray' (or copied into the three channels of 'dense': the same "
                  "result)"),
        "keypoints": ("x then y, network-input pixels, an integer is a pixel centre; to input "
                      "pixels: (k + 0.5) * input_size / network_size - 0.5"),
        "postprocess": {
            "nms": "keep pixels equal to the max of their (2r+1)^2 window, r = 2 by default "
                   "(0 = no NMS)",
            "border_px": BORDER,
            "top_k": "the max_keypoints highest logits among the kept pixels (1024 by default)",
            "score": "logit; > 0 means more likely a keypoint than not",
        },
    }
    paths["sidecar"].write_text(json.dumps(sidecar, indent=2) + "\n")
    return sidecar


def check_onnx(paths: dict[str, Path]) -> None:
    """onnx.checker (full check, shape inference included) on both graphs; needs ``onnx``."""
    try:
        import onnx
    except ImportError as exc:
        from . import INSTALL_HINT
        raise RuntimeError(f"checking the graphs needs the 'onnx' package: {INSTALL_HINT}"
                           ) from exc
    for part in GRAPHS:
        onnx.checker.check_model(onnx.load(str(paths[part])), full_check=True)


__all__ = ["DENSE_INPUTS", "DENSE_OUTPUTS", "DESCRIBE_INPUTS", "DESCRIBE_OUTPUTS", "GRAPHS",
           "OPSET", "DenseGraph", "DescribeGraph", "check_net_size", "check_onnx", "export_onnx",
           "graph_paths", "parameters_sha256"]
