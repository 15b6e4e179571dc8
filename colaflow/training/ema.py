"""Exponential moving average of the parameters trained in a stage."""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn


class ParamEMA:
    """EMA over named parameters: ``ema = d * ema + (1 - d) * param`` after each step.

    ``power=None``: a constant ``d = decay`` (the paper's "EMA 0.95"). With ``power`` the decay warms up
    as in the diffusion/flow policies' reference recipes (diffusers' ``EMAModel``):
    ``d_t = min(max_decay, 1 - (1 + t) ** -power)`` at update ``t`` (0.75: 0.83 at step 10, 0.994 at 1 000).
    """

    def __init__(self, named_params: Iterable[tuple[str, nn.Parameter]], decay: float,
                 power: float | None = None, max_decay: float = 0.9999):
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"ema decay must lie in [0, 1), got {decay}")
        if power is not None and power <= 0:
            raise ValueError(f"ema power must be > 0, got {power}")
        if not 0.0 <= max_decay < 1.0:
            raise ValueError(f"ema max_decay must lie in [0, 1), got {max_decay}")
        self.decay, self.power, self.max_decay = decay, power, max_decay
        self.params = dict(named_params)
        self.shadow = {n: p.detach().clone() for n, p in self.params.items()}

    def decay_at(self, step: int) -> float:
        """The decay applied by the update after optimiser step ``step`` (1-based)."""
        if self.power is None:
            return self.decay
        return min(self.max_decay, 1.0 - (1.0 + step) ** -self.power)

    @torch.no_grad()
    def update(self, step: int = 1) -> None:
        d = self.decay_at(step)
        for n, p in self.params.items():
            self.shadow[n].lerp_(p.detach(), 1.0 - d)

    @torch.no_grad()
    def swap(self) -> None:
        """Exchange the live and the EMA weights (call twice to restore)."""
        for n, p in self.params.items():
            tmp = p.detach().clone()
            p.copy_(self.shadow[n])
            self.shadow[n].copy_(tmp)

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
