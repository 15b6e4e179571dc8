"""Terms shared by the losses: the mean over the real (non-padded) steps of a chunk, and the
Gaussian KL of the action VAEs (CoLA-Flow's latent VAE, RDP's KL-VAE tokenizer)."""

from __future__ import annotations

import torch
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


def gaussian_kl(mean: Tensor, std: Tensor | None = None, *, logvar: Tensor | None = None) -> Tensor:
    """Element-wise ``KL(N(mean, var) || N(0, 1)) = 0.5 (mean^2 + var - 1 - log var)``.

    The variance is given as ``std`` (CoLA-Flow's posterior) or as ``logvar`` (RDP's), exactly one;
    each form is computed from its own parameter as written, so neither is rounded through the other.
    """
    if (std is None) == (logvar is None):
        raise ValueError("gaussian_kl: give exactly one of std= or logvar=")
    if logvar is not None:
        return 0.5 * (mean.square() + logvar.exp() - 1.0 - logvar)
    return 0.5 * (mean.square() + std.square() - 1.0) - torch.log(std)
