"""Consistency flow matching (Consistency-FM) core, shared by every flow-based method.

A velocity network ``v(x, tau, cond)`` defines the flow function
``f(tau, x) = x + (1 - tau) * v(c_in(tau) * x, tau, cond)`` with
``c_in(tau) = 1 / sqrt(tau^2 + (1 - tau)^2)`` (paper eqs. 4-5). Training uses the
Consistency-FM objective with a stop-gradient on the later time (DESIGN.md §5); sampling
is one evaluation ``z = f(0, z0)`` by default, or ``steps`` Euler-consistency steps.

The data ``x`` may be any tensor ``[B, ...]`` (a latent trajectory ``[B, K, Dz]`` for
CoLA-Flow and VQ-Flow, a normalised action chunk ``[B, 16, A]`` for Flow Policy).
"""

from __future__ import annotations

from typing import Protocol

import torch
from torch import Tensor, nn


class VelocityNet(Protocol):
    def __call__(self, x: Tensor, tau: Tensor, cond: Tensor | dict[str, Tensor]) -> Tensor: ...


def c_in(tau: Tensor) -> Tensor:
    """Time-dependent input scale that keeps ``x_tau`` at unit scale for unit-variance data."""
    return torch.rsqrt(tau.square() + (1.0 - tau).square())


def _expand(tau: Tensor, x: Tensor) -> Tensor:
    return tau.reshape(tau.shape[0], *([1] * (x.dim() - 1)))


class ConsistencyFlow(nn.Module):
    """Wraps a velocity network into the consistency flow function, its loss and its sampler.

    Args:
        velocity: network called as ``velocity(x, tau, cond)`` returning a tensor shaped like ``x``.
        delta: time gap ``d`` between the two points of the consistency loss.
        alpha: weight of the velocity-consistency term.
        eps: smallest training time (avoids sampling exactly tau=1).
        scale_input: apply ``c_in(tau)`` to the network input (CoLA-Flow); Flow Policy feeds ``x`` as is.
    """

    def __init__(self, velocity: nn.Module, delta: float = 0.01, alpha: float = 1e-5, eps: float = 1e-3,
                 scale_input: bool = True):
        super().__init__()
        if not 0.0 < delta < 1.0:
            raise ValueError(f"delta must lie in (0, 1), got {delta}: it is the gap between the two loss times")
        if alpha < 0:
            raise ValueError(f"alpha must be >= 0, got {alpha}")
        self.velocity = velocity
        self.delta = delta
        self.alpha = alpha
        self.eps = eps
        self.scale_input = scale_input

    def velocity_at(self, tau: Tensor, x: Tensor, cond) -> Tensor:
        if not self.scale_input:
            return self.velocity(x, tau, cond)
        return self.velocity(_expand(c_in(tau), x) * x, tau, cond)

    def flow(self, tau: Tensor, x: Tensor, cond) -> tuple[Tensor, Tensor]:
        """Return ``(f(tau, x), v(tau, x))``."""
        v = self.velocity_at(tau, x, cond)
        return x + _expand(1.0 - tau, x) * v, v

    def loss(self, x1: Tensor, cond, generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """Consistency-FM loss on data ``x1`` (e.g. unit-scaled latents). Returns named terms."""
        b = x1.shape[0]
        x0 = torch.randn(x1.shape, device=x1.device, dtype=x1.dtype, generator=generator)
        tau = torch.rand(b, device=x1.device, dtype=x1.dtype, generator=generator) * (1.0 - self.eps)
        tau_next = (tau + self.delta).clamp(max=1.0)
        x_tau = _expand(tau, x1) * x1 + _expand(1.0 - tau, x1) * x0
        x_next = _expand(tau_next, x1) * x1 + _expand(1.0 - tau_next, x1) * x0
        f_tau, v_tau = self.flow(tau, x_tau, cond)
        with torch.no_grad():
            f_next, v_next = self.flow(tau_next, x_next, cond)
            at_end = _expand(tau + self.delta >= 1.0, x1)
            f_next = torch.where(at_end, x1, f_next)
        dims = tuple(range(1, x1.dim()))
        loss_f = (f_tau - f_next).square().mean(dims).mean()
        loss_v = (v_tau - v_next).square().mean(dims).mean()
        return {"loss_flow": loss_f, "loss_velocity": self.alpha * loss_v}

    @torch.no_grad()
    def sample(self, x0: Tensor, cond, steps: int = 1) -> Tensor:
        """Map base noise ``x0`` to data. ``steps=1`` is the paper's one-step ``f(0, x0)``.

        With ``steps > 1`` it follows the multistep consistency sampler: predict the end point
        at ``tau_i``, then re-noise it to ``tau_{i+1}`` with the same base noise.
        """
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        b = x0.shape[0]
        x = x0
        taus = torch.linspace(0.0, 1.0, steps + 1, device=x0.device, dtype=x0.dtype)
        for i in range(steps):
            tau = taus[i].expand(b)
            x1_hat, _ = self.flow(tau, x, cond)
            if i + 1 < steps:
                t_next = taus[i + 1]
                x = t_next * x1_hat + (1.0 - t_next) * x0
            else:
                x = x1_hat
        return x
