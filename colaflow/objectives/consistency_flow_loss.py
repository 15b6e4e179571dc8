"""Stage-2 objective: Consistency-FM loss (DESIGN.md §5) as a loss module returning named terms.

A thin wrapper over ``ConsistencyFlow.loss`` so every flow method (CoLA-Flow on latents, Flow Policy
on raw chunks, VQ-Flow on VQ latents) trains with the same code and reports the same terms.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import Tensor, nn

from colaflow.modules.consistency_flow import ConsistencyFlow


class ConsistencyFlowLoss(nn.Module):
    """``forward(x1 [B, ...], cond, generator=None) -> TensorDict(loss_flow, loss_velocity)``.

    ``x1`` is the data the flow must generate (e.g. unit-scaled latent trajectories), ``cond`` whatever
    the velocity network takes. ``loss_velocity`` is already multiplied by the flow's ``alpha``.
    """

    def __init__(self, flow: ConsistencyFlow):
        super().__init__()
        self.flow = flow

    def forward(self, x1: Tensor, cond, generator: torch.Generator | None = None) -> TensorDict:
        terms = self.flow.loss(x1, cond, generator=generator)
        return TensorDict(terms, batch_size=[])
