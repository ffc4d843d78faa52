"""Exponential moving average of a network's weights (the official runs use decay 0.9995)."""
from __future__ import annotations

import torch
from torch import nn


class EMA:
    """Shadow copy of every floating tensor of `net`'s state dict (fp32).

    The decay warms up as min(decay, (1 + n) / (10 + n)) after n updates, so a short run's
    average is not dominated by the random initial weights."""

    def __init__(self, net: nn.Module, decay: float = 0.9995) -> None:
        self.decay = float(decay)
        self.updates = 0
        self.shadow = {k: v.detach().float().clone() for k, v in net.state_dict().items()
                       if v.is_floating_point()}

    def current_decay(self) -> float:
        return min(self.decay, (1.0 + self.updates) / (10.0 + self.updates))

    @torch.no_grad()
    def update(self, net: nn.Module) -> None:
        d = self.current_decay()
        state = net.state_dict()
        for k, s in self.shadow.items():
            s.lerp_(state[k].detach().float(), 1.0 - d)
        self.updates += 1

    def state_dict(self) -> dict:
        return {"decay": self.decay, "updates": self.updates, "shadow": self.shadow}

    def load_state_dict(self, state: dict) -> None:
        self.decay = float(state["decay"])
        self.updates = int(state["updates"])
        for k, v in state["shadow"].items():
            if k in self.shadow:
                self.shadow[k].copy_(v)

    def weights(self, like: nn.Module) -> dict[str, torch.Tensor]:
        """A full state dict of `like` with the averaged tensors in place of the float ones."""
        return {k: (self.shadow[k] if k in self.shadow else v).detach().cpu()
                for k, v in like.state_dict().items()}
