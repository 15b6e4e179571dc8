"""Disturbed demonstrations (DART, Laskey et al. 2017): the expert's action is recorded, a disturbed one is executed.

A cloned policy drifts off the demonstrated states and was never shown how to come back. Here the env executes the
expert's action plus a noise vector that is held for ``hold`` steps (a learned chunk policy errs by a bias over its
executed chunk, not by white noise; the reactive experts then steer back), while the dataset keeps the expert's own
action for the state it is in: the label teaches the correction. The noise is ``std`` times half the action box,
drawn from a generator seeded per episode, so a resumed collection repeats an episode exactly.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from colaflow import keys

EXPERT_ACTION = "expert_action"  # [A] the expert's own action during a disturbed rollout (the dataset's label)
EXECUTED_ACTION = "executed_action"  # [A] in the dataset: the disturbed action the env ran (``action`` is the label)


class DisturbedExpert(TensorDictModuleBase):
    """Wraps an expert: ``action`` (what the env executes) = expert + held noise, clipped to the box;
    ``expert_action`` = the expert's own action (``to_frames`` stores it as the label)."""

    def __init__(self, expert: TensorDictModuleBase, low: torch.Tensor, high: torch.Tensor, std: float, hold: int):
        super().__init__()
        if std < 0 or hold < 1:
            raise ValueError(f"action noise needs std >= 0 and hold >= 1, got std={std}, hold={hold}")
        self.expert, self.std, self.hold = expert, float(std), int(hold)
        self.in_keys = list(expert.in_keys)
        self.out_keys = [keys.ACTION, EXPERT_ACTION]
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32).reshape(-1))
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32).reshape(-1))
        self._gen = torch.Generator()
        self._step = 0
        self._noise = torch.zeros_like(self.low)

    def reset(self, seed: int) -> None:
        """Start an episode: the noise sequence of ``seed``."""
        self._gen.manual_seed(int(seed))
        self._step = 0

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.expert(tensordict)
        action = tensordict.get(keys.ACTION)
        if self._step % self.hold == 0:
            draw = torch.randn(self.low.shape, generator=self._gen)
            self._noise = draw * self.std * (self.high - self.low) / 2
        self._step += 1
        executed = torch.minimum(torch.maximum(action + self._noise.to(action), self.low.to(action)),
                                 self.high.to(action))
        tensordict.set(EXPERT_ACTION, action)
        tensordict.set(keys.ACTION, executed)
        return tensordict


def disturb(expert: TensorDictModuleBase, action_spec, std: float, hold: int) -> TensorDictModuleBase:
    """``expert`` acting through a ``DisturbedExpert`` in the box of ``action_spec`` (an env's); itself when std is 0."""
    if std <= 0:
        return expert
    space = action_spec.space
    return DisturbedExpert(expert, space.low, space.high, std, hold)
