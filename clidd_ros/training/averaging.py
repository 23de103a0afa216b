"""An exponential moving average of a network's weights over training (Polyak averaging).

Started from the weights a run begins with, the average of a fine-tune also stays nearer the
file it started from (decay ** iterations of it remains), which tends to hold up better on
scenes unlike the training pairs than the last step's weights do.
"""
from __future__ import annotations

import torch


def check_decay(decay: float) -> None:
    """ValueError unless ``decay`` is in (0, 1)."""
    if not 0.0 < decay < 1.0:
        raise ValueError(f"the average's decay must be in (0, 1), got {decay}")


class WeightAverage:
    """``decay`` * average + (1 - decay) * weights after every step, parameters and floating
    buffers alike (batch-norm statistics); integer buffers follow the network."""

    def __init__(self, model: torch.nn.Module, decay: float):
        check_decay(decay)
        self.decay = decay
        self.state = {name: value.detach().clone() for name, value in model.state_dict().items()}

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        for name, value in model.state_dict().items():
            average = self.state[name]
            if average.is_floating_point():
                average.lerp_(value, 1.0 - self.decay)
            else:
                average.copy_(value)

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Continue the average saved in a checkpoint (the same network's names and shapes)."""
        if state.keys() != self.state.keys():
            raise ValueError("the checkpoint's weight average is not of this network")
        for name, value in state.items():
            self.state[name].copy_(value)
