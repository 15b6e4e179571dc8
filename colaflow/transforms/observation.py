"""``ObservationTransform``: the TorchRL plumbing the point-cloud transforms share.

A transform that maps one observation entry the same way on every step, on reset, and when called
directly (``forward``: replay-buffer sampling, robot observations), through its ``_call``; its input
is ``in_keys[0]``, missing only if ``missing_tolerance`` is set (then the TensorDict passes through).
"""

from __future__ import annotations

from tensordict import TensorDictBase
from torch import Tensor
from torchrl.envs import Transform


class ObservationTransform(Transform):
    """``forward`` and ``_reset`` go through ``_call``; `observation_input` reads ``in_keys[0]``."""

    def observation_input(self, next_tensordict: TensorDictBase, hint: str = "") -> Tensor | None:
        """``in_keys[0]`` of ``next_tensordict``; None when it is absent and ``missing_tolerance`` is
        set, else a ``KeyError`` naming it (``hint`` appended)."""
        value = next_tensordict.get(self.in_keys[0], None)
        if value is None and not self.missing_tolerance:
            raise KeyError(f"{type(self).__name__}: {self.in_keys[0]!r} not in the tensordict{hint}")
        return value

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)
