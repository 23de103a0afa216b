"""An engine's view of one torch network: the Extractor's dense part and description head.

:class:`EngineNetwork` takes and returns torch tensors (CPU) so that the Extractor selects
the keypoints, or finishes the graph's selection, with the torch code. The graphs are
fixed-size (a batch of 1, run image by image): one set per network size, and per keypoint
selection (top-k, NMS radius) for an engine whose graphs select them (ONNX Runtime), opened on
the first frame of that size from the disk cache (exported there when missing) and kept for
the ``MAX_SIZES`` sizes used last. With ONNX Runtime the description head runs in torch on the
engine's levels (faster there, see runners.py).
"""
from __future__ import annotations

from collections import OrderedDict

import numpy as np
import torch

from ..backends import require_engine
from .cache import cached_graphs
from .export import DENSE_OUTPUTS, Selection
from .runners import RUNNERS, open_runner

MAX_SIZES = 4


class EngineNetwork:
    def __init__(self, engine: str, model: torch.nn.Module, *, weights: str = "",
                 weights_sha256: str | None = None, threads: int | None = None):
        require_engine(engine)
        self.engine = engine
        self._model = model
        self._weights = weights
        self._weights_sha256 = weights_sha256
        # The thread count torch was given (runtime.py: one thread on a small CPU when asked).
        self.threads = int(threads or torch.get_num_threads())
        self._runners: OrderedDict[tuple[int, int, Selection | None], object] = OrderedDict()
        self.exported: list[tuple[int, int]] = []  # sizes exported (not found in the cache)

    @property
    def descriptor_dim(self) -> int:
        return self._model.config.c_desc

    def _runner(self, net_size: tuple[int, int], selection: Selection | None):
        key = (int(net_size[0]), int(net_size[1]), selection)
        runner = self._runners.get(key)
        if runner is None:
            paths, exported = cached_graphs(self._model, key[:2], selection,
                                            weights=self._weights,
                                            weights_sha256=self._weights_sha256)
            if exported:
                self.exported.append(key[:2])
            runner = self._runners[key] = open_runner(self.engine, paths, self.threads)
            while len(self._runners) > MAX_SIZES:
                self._runners.popitem(last=False)
        self._runners.move_to_end(key)
        return runner

    @property
    def open_sizes(self) -> list[tuple[int, int]]:
        """The network sizes whose graphs are open, least recently used first."""
        return [key[:2] for key in self._runners]

    def release(self, net_size: tuple[int, int]) -> None:
        """Close the graphs of ``net_size`` (opened again from the disk cache when used)."""
        for key in [key for key in self._runners if key[:2] == tuple(net_size)]:
            del self._runners[key]

    def selection(self, net_size: tuple[int, int], max_keypoints: int, nms_radius: int
                  ) -> Selection | None:
        """What the dense graphs select for an extractor's settings (top-k at most the
        pixels), None where this engine leaves the selection to torch."""
        if not RUNNERS[self.engine].selects_keypoints:
            return None
        return Selection(min(int(max_keypoints), int(net_size[0]) * int(net_size[1])),
                         int(nms_radius))

    def prepare(self, net_size: tuple[int, int], max_keypoints: int = 1024,
                nms_radius: int = 2) -> None:
        """Export (or find in the cache) and open the graphs of one network size now."""
        self._runner(net_size, self.selection(net_size, max_keypoints, nms_radius))

    def dense(self, image: torch.Tensor | np.ndarray, max_keypoints: int, nms_radius: int
              ) -> tuple[torch.Tensor, list[torch.Tensor], tuple | None]:
        """(B, 3 or 1, H, W) float tensor in [0, 1], or a uint8 (H, W, 3) RGB or (H, W) gray
        numpy image at the network size -> logits (B, 1, H, W), the three levels and, where
        the graphs select the keypoints, (B, K) top scores (-inf past the survivors) and flat
        indices (else None)."""
        if isinstance(image, np.ndarray):
            batch, net_size = [image[None]], image.shape[:2]
        else:
            images = image.detach().to("cpu", torch.float32).numpy()
            batch, net_size = [images[b:b + 1] for b in range(len(images))], image.shape[-2:]
        selection = self.selection(net_size, max_keypoints, nms_radius)
        runner = self._runner(net_size, selection)
        results = [runner.dense(np.ascontiguousarray(one)) for one in batch]
        outputs = [torch.from_numpy(out) for out in (
            results[0] if len(results) == 1 else map(np.concatenate, zip(*results)))]
        logits, *levels = outputs[:len(DENSE_OUTPUTS)]
        return logits, levels, None if selection is None else tuple(outputs[len(DENSE_OUTPUTS):])

    def describe(self, levels: list[torch.Tensor], keypoints: torch.Tensor,
                 net_size: tuple[int, int], max_keypoints: int, nms_radius: int
                 ) -> torch.Tensor:
        """Unit-norm descriptors (B, N, D) at (B, N, 2) network-input pixel keypoints (with
        the graphs ``dense`` used for the same settings)."""
        batch, count = keypoints.shape[:2]
        if count == 0:
            return keypoints.new_zeros(batch, 0, self.descriptor_dim)
        runner = self._runner(net_size, self.selection(net_size, max_keypoints, nms_radius))
        if not runner.describes:  # the torch head was faster (see runners.py)
            return self._model.describe(levels, keypoints, net_size, backend="torch")
        arrays = [np.ascontiguousarray(level.numpy()) for level in levels]
        points = np.ascontiguousarray(keypoints.detach().to("cpu", torch.float32).numpy())
        return torch.from_numpy(runner.describe(arrays, points))


__all__ = ["MAX_SIZES", "EngineNetwork"]
