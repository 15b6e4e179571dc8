"""Reductions shared by the losses: the mean over the real (non-padded) steps of a chunk."""

from __future__ import annotations

from torch import Tensor


def masked_mean(err: Tensor, is_pad: Tensor | None = None) -> Tensor:
    """Mean of ``err [B, L, ...]`` over the steps with ``is_pad [B, L]`` False (all steps if None).

    Every trailing entry of a real step counts once, so the value is the mean over real entries.
    """
    if is_pad is None:
        return err.mean()
    is_pad = is_pad.bool().reshape(err.shape[0], -1)
    if is_pad.shape != err.shape[:2]:
        raise ValueError(f"action_is_pad shape {tuple(is_pad.shape)} must equal the chunk's [B, L] {tuple(err.shape[:2])}")
    weight = (~is_pad).to(err.dtype).reshape(*is_pad.shape, *([1] * (err.dim() - 2))).expand_as(err)
    return (err * weight).sum() / weight.sum().clamp(min=1.0)
