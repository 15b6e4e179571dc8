"""Stage-1 objective of CoLA-Flow's latent action VAE (paper §III-A; DESIGN.md §5).

``loss = recon + beta * KL + lambda * smooth`` where

- ``recon``: MSE between decoded and target chunks in normalised action space, averaged over the
  valid (non-padded) steps and the action dims;
- ``KL``: ``KL(N(mu, sigma^2) || N(0, I))`` averaged over all latent entries (B, K, Dz), so beta does
  not depend on the latent size;
- ``smooth``: mean squared second difference of the decoded chunk along time (the whole decoded
  chunk: padded steps carry no target, so smoothing them is harmless).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import Tensor, nn


def gaussian_kl(mean: Tensor, std: Tensor) -> Tensor:
    """Element-wise ``KL(N(mean, std^2) || N(0, 1))``."""
    return 0.5 * (mean.square() + std.square() - 1.0) - torch.log(std)


def masked_mse(pred: Tensor, target: Tensor, is_pad: Tensor | None = None) -> Tensor:
    """MSE over [B, L, A] counting only steps with ``is_pad`` False (all steps if ``is_pad`` is None)."""
    err = (pred - target).square()
    if is_pad is None:
        return err.mean()
    if is_pad.shape != pred.shape[:-1]:
        raise ValueError(f"action_is_pad shape {tuple(is_pad.shape)} must equal chunk shape {tuple(pred.shape[:-1])}")
    valid = (~is_pad).to(err.dtype).unsqueeze(-1)
    return (err * valid).sum() / (valid.sum() * err.shape[-1]).clamp(min=1.0)


def second_difference(x: Tensor, dim: int = -2) -> Tensor:
    """``x[t+1] - 2 x[t] + x[t-1]`` along ``dim`` (time)."""
    n = x.shape[dim]
    return x.narrow(dim, 2, n - 2) - 2.0 * x.narrow(dim, 1, n - 2) + x.narrow(dim, 0, n - 2)


class LatentActionLoss(nn.Module):
    """``forward(pred, target, mean, std, is_pad=None) -> TensorDict(loss_recon, loss_kl, loss_smooth)``.

    ``pred``/``target`` [B, L, A] normalised chunks, ``mean``/``std`` [B, K, Dz] posterior parameters,
    ``is_pad`` [B, L] bool. The returned terms are already weighted (their sum is the loss).

    Args:
        beta: KL weight; smooth_weight: lambda, the smoothness weight.
    """

    def __init__(self, beta: float = 1e-3, smooth_weight: float = 1e-2):
        super().__init__()
        if beta < 0 or smooth_weight < 0:
            raise ValueError(f"beta and smooth_weight must be >= 0, got {beta}, {smooth_weight}")
        self.beta, self.smooth_weight = beta, smooth_weight

    def forward(self, pred: Tensor, target: Tensor, mean: Tensor, std: Tensor,
                is_pad: Tensor | None = None) -> TensorDict:
        if pred.shape != target.shape:
            raise ValueError(f"decoded chunk {tuple(pred.shape)} and target {tuple(target.shape)} differ in shape")
        recon = masked_mse(pred, target, is_pad)
        kl = gaussian_kl(mean, std).mean()
        smooth = second_difference(pred).square().mean() if pred.shape[-2] > 2 else pred.new_zeros(())
        return TensorDict(
            loss_recon=recon, loss_kl=self.beta * kl, loss_smooth=self.smooth_weight * smooth, batch_size=[]
        )
