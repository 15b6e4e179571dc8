"""``KeyedLoss``: TorchRL's ``LossModule`` convention for this project's objectives.

A loss reads its inputs from a TensorDict under the keys of its ``_AcceptedKeys`` dataclass
(renamable with ``set_keys``, as for any TorchRL loss) and returns a TensorDict of ``loss_*``
terms, already weighted, whose sum is the loss (docs/architecture.md, "Losses").
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.objectives import LossModule

from colaflow import keys
from colaflow.objectives.reductions import masked_mean


class KeyedLoss(LossModule):
    """A ``LossModule`` without a value estimator: subclasses declare ``_AcceptedKeys`` and ``loss_keys``."""

    loss_keys: tuple[str, ...] = ()

    def __init__(self) -> None:
        super().__init__()

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """No value estimator: nothing to forward."""

    @property
    def in_keys(self) -> list[str]:
        return [getattr(self.tensor_keys, f.name) for f in fields(self.tensor_keys)]

    @property
    def out_keys(self) -> list[str]:
        return list(self.loss_keys)


class ChunkReconstructionLoss(KeyedLoss):
    """Base of the action autoencoders' losses (``LatentActionLoss``, ``AutoencoderLoss``): the decoded
    chunk ``recon`` against its ``target`` ([B, L, A], normalised actions) over the real steps
    (``is_pad`` [B, L], optional); a subclass adds its own keys and terms."""

    @dataclass
    class _AcceptedKeys:
        recon: str = keys.ACTION_CHUNK_RECON
        target: str = keys.ACTION_CHUNK_NORM
        is_pad: str = keys.ACTION_IS_PAD

    default_keys = _AcceptedKeys

    def reconstruction(self, td: TensorDictBase, norm: str = "l2") -> Tensor:
        """Mean of the squared (``norm="l2"``) or absolute (``"l1"``) error over the real steps."""
        k = self.tensor_keys
        diff = td.get(k.recon) - td.get(k.target)
        return masked_mean(diff.abs() if norm == "l1" else diff.square(), td.get(k.is_pad, None))


def loss_input(target: Tensor, condition: Tensor | dict[str, Tensor],
               is_pad: Tensor | None = None) -> TensorDict:
    """The input of a generative loss: ``target`` [B, ...], ``condition`` (a tensor, or named features
    stored as a TensorDict) and, when given, ``action_is_pad`` [B, L]."""
    b = target.shape[0]
    cond = condition if isinstance(condition, Tensor) else TensorDict(dict(condition), batch_size=[b])
    td = TensorDict({keys.TARGET: target, keys.CONDITION: cond}, batch_size=[b])
    if is_pad is not None:
        td.set(keys.ACTION_IS_PAD, is_pad)
    return td
