"""Consistency-FM objective (docs/methods.md) as a TorchRL loss module.

A thin wrapper over ``ConsistencyFlow.loss`` so every flow method (CoLA-Flow and VQ-Flow on
latents, Flow Policy on raw chunks) trains with the same code and reports the same terms.
"""

from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDict, TensorDictBase

from colaflow import keys
from colaflow.modules.consistency_flow import ConsistencyFlow
from colaflow.objectives.loss_module import KeyedLoss


class ConsistencyFlowLoss(KeyedLoss):
    """TensorDict with ``target`` [B, ...] and ``condition`` -> ``loss_flow``, ``loss_velocity``.

    ``target`` is the data the flow must generate (e.g. unit-scaled latent trajectories);
    ``condition`` is whatever the velocity network takes: a tensor, or a TensorDict of named
    features (read as a dict). ``loss_velocity`` is already multiplied by the flow's ``alpha``.
    """

    @dataclass
    class _AcceptedKeys:
        target: str = keys.TARGET
        condition: str = keys.CONDITION

    default_keys = _AcceptedKeys
    loss_keys = ("loss_flow", "loss_velocity")

    def __init__(self, flow: ConsistencyFlow):
        super().__init__()
        self.flow = flow

    def forward(self, td: TensorDictBase) -> TensorDict:
        cond = td.get(self.tensor_keys.condition)
        if isinstance(cond, TensorDictBase):
            cond = dict(cond.items())
        return TensorDict(self.flow.loss(td.get(self.tensor_keys.target), cond), batch_size=[])
