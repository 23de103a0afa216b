"""An engine's view of one torch network: the Extractor's dense part and description head.

:class:`EngineNetwork` takes and returns torch tensors (CPU, float32) so that the Extractor's
keypoint selection stays the torch code. The graphs are fixed-size: one pair per network size,
opened on the first frame of that size from the disk cache (exported there when missing) and
kept for the ``MAX_SIZES`` sizes used last. With ONNX Runtime the description head runs in
torch on the engine's levels (faster there, see runners.py).
"""
from __future__ import annotations

from collections import OrderedDict

import numpy as np
import torch

from . import require_engine
from .cache import cached_graphs
from .runners import open_runner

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
        self._runners: OrderedDict[tuple[int, int], object] = OrderedDict()
        self.exported: list[tuple[int, int]] = []  # sizes exported (not found in the cache)

    @property
    def descriptor_dim(self) -> int:
        return self._model.config.c_desc

    def _runner(self, net_size: tuple[int, int]):
        net_size = (int(net_size[0]), int(net_size[1]))
        runner = self._runners.get(net_size)
        if runner is None:
            paths, exported = cached_graphs(self._model, net_size, weights=self._weights,
                                            weights_sha256=self._weights_sha256)
            if exported:
                self.exported.append(net_size)
            runner = self._runners[net_size] = open_runner(self.engine, paths, self.threads)
            while len(self._runners) > MAX_SIZES:
                self._runners.popitem(last=False)
        self._runners.move_to_end(net_size)
        return runner

    def prepare(self, net_size: tuple[int, int]) -> None:
        """Export (or find in the cache) and open the graphs of one network size now."""
        self._runner(net_size)

    def dense(self, images: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """(B, 3, H, W) float in [0, 1] -> logits (B, 1, H, W) and the three levels."""
        array = np.ascontiguousarray(images.detach().to("cpu", torch.float32).numpy())
        logits, *levels = (torch.from_numpy(out) for out in
                           self._runner(images.shape[-2:]).dense(array))
        return logits, levels

    def describe(self, levels: list[torch.Tensor], keypoints: torch.Tensor,
                 net_size: tuple[int, int]) -> torch.Tensor:
        """Unit-norm descriptors (B, N, D) at (B, N, 2) network-input pixel keypoints."""
        batch, count = keypoints.shape[:2]
        if count == 0:
            return keypoints.new_zeros(batch, 0, self.descriptor_dim)
        runner = self._runner(net_size)
        if not runner.describes:  # the torch head was faster (see runners.py)
            return self._model.describe(levels, keypoints, net_size, backend="torch")
        arrays = [np.ascontiguousarray(level.numpy()) for level in levels]
        points = np.ascontiguousarray(keypoints.detach().to("cpu", torch.float32).numpy())
        return torch.from_numpy(runner.describe(arrays, points))


__all__ = ["MAX_SIZES", "EngineNetwork"]
