"""Exponential moving average of the parameters trained in a stage."""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn


class ParamEMA:
    """EMA over named parameters: ``ema = decay * ema + (1 - decay) * param`` after each step."""

    def __init__(self, named_params: Iterable[tuple[str, nn.Parameter]], decay: float):
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"ema decay must lie in [0, 1), got {decay}")
        self.decay = decay
        self.params = dict(named_params)
        self.shadow = {n: p.detach().clone() for n, p in self.params.items()}

    @torch.no_grad()
    def update(self) -> None:
        for n, p in self.params.items():
            self.shadow[n].lerp_(p.detach(), 1.0 - self.decay)

    @torch.no_grad()
    def copy_to_model(self) -> None:
        for n, p in self.params.items():
            p.copy_(self.shadow[n])

    def state_dict(self) -> dict[str, torch.Tensor]:
        return dict(self.shadow)

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        missing = set(self.shadow) - set(state)
        if missing:
            raise KeyError(f"EMA state lacks {sorted(missing)[:5]}...; the checkpoint is from another model")
        for n in self.shadow:
            self.shadow[n].copy_(state[n])
