"""Consistency flow matching (Consistency-FM) core, shared by every flow-based method.

A velocity network ``v(x, tau, cond)`` defines the flow function
``f(tau, x) = x + (1 - tau) * v(c_in(tau) * x, tau, cond)`` with
``c_in(tau) = 1 / sqrt(tau^2 + (1 - tau)^2)`` (paper eqs. 4-5). Training uses the
objective chosen by ``objective`` (docs/architecture.md, "Flow objective"):

- ``"consistency"``: the paper's Consistency-FM, one segment, stop-gradient on the later time;
- ``"consistency_2seg"``: Consistency-FM with two time segments (as the Consistency-FM and Flow Policy
  reference codes train), each with its own boundary at the segment end;
- ``"flow_matching"``: conditional flow matching, ``v(tau, x_tau) -> x1 - x0``;
- ``"consistency_fm"``: ``"consistency"`` plus the flow-matching term (``fm_weight``), which anchors every
  time to the data instead of only the last ``delta`` of the path.
- ``"meanflow"``: MeanFlow (``colaflow/modules/mean_flow.py``): the network, given a second time input
  (``interval = s - tau``), predicts the average velocity ``u(x, tau, s)`` over ``[tau, s]``, trained on
  the MeanFlow identity's target; one step ``x0 + u(x0, 0, 1)`` jumps to a sample instead of the mean.
  ``c_in(tau)`` scales the input as for the other objectives; MeanFlow draws its own logit-normal
  ``(tau, s)`` pairs.

Every other objective trains the same flow function, so sampling is the same: one evaluation
``z = f(0, z0)`` by default; with ``steps > 1`` either Euler steps (``sampler="euler"``) or the
multistep consistency sampler (``sampler="consistency"``), the condition's part of the velocity net computed
once for all steps (``prepare``). MeanFlow samples with its own jumps
``x <- x + (s - tau) u(x, tau, s)`` (``sampler`` does not apply).

The data ``x`` may be any tensor ``[B, ...]`` (a latent trajectory ``[B, K, Dz]`` for
CoLA-Flow and VQ-Flow, a normalised action chunk ``[B, 16, A]`` for Flow Policy).
"""

from __future__ import annotations

from typing import Protocol

import torch
from torch import Tensor, nn

from colaflow.modules.mean_flow import MeanFlowObjective


class VelocityNet(Protocol):
    def __call__(self, x: Tensor, tau: Tensor, cond: Tensor | dict[str, Tensor],
                 interval: Tensor | None = None) -> Tensor: ...


def c_in(tau: Tensor) -> Tensor:
    """Time-dependent input scale that keeps ``x_tau`` at unit scale for unit-variance data."""
    return torch.rsqrt(tau.square() + (1.0 - tau).square())


def _expand(tau: Tensor, x: Tensor) -> Tensor:
    return tau.reshape(tau.shape[0], *([1] * (x.dim() - 1)))


def _interp(tau: Tensor, x0: Tensor, x1: Tensor) -> Tensor:
    """The straight path ``x_tau = tau * x1 + (1 - tau) * x0``."""
    t = _expand(tau, x1)
    return t * x1 + (1.0 - t) * x0


class ConsistencyFlow(nn.Module):
    """Wraps a velocity network into the consistency flow function, its loss and its sampler.

    Args:
        velocity: network called as ``velocity(x, tau, cond)`` returning a tensor shaped like ``x``.
        delta: time gap ``d`` between the two points of the consistency loss.
        alpha: weight of the velocity-consistency term.
        eps: smallest training time (avoids sampling exactly tau=1).
        scale_input: apply ``c_in(tau)`` to the network input (CoLA-Flow); Flow Policy feeds ``x`` as is.
        objective: one of ``OBJECTIVES`` (module docstring).
        fm_weight: weight of the flow-matching term of ``"consistency_fm"``.
        sampler: ``"euler"`` or ``"consistency"``: how ``steps > 1`` are taken (one step is the same for both).
        mean_flow: MeanFlow's settings for ``objective="meanflow"`` (default: the paper's); the velocity
            network must then take a fourth argument, ``interval = s - tau``.
    """

    OBJECTIVES = ("consistency", "consistency_2seg", "flow_matching", "consistency_fm", "meanflow")
    SAMPLERS = ("euler", "consistency")

    def __init__(self, velocity: nn.Module, delta: float = 0.01, alpha: float = 1e-5, eps: float = 1e-3,
                 scale_input: bool = True, objective: str = "consistency", fm_weight: float = 1.0,
                 sampler: str = "consistency", mean_flow: MeanFlowObjective | None = None):
        super().__init__()
        if objective not in self.OBJECTIVES:
            raise ValueError(f"objective must be one of {self.OBJECTIVES}, got {objective!r}")
        if sampler not in self.SAMPLERS:
            raise ValueError(f"sampler must be one of {self.SAMPLERS}, got {sampler!r}")
        if fm_weight < 0:
            raise ValueError(f"fm_weight must be >= 0, got {fm_weight}")
        self.objective, self.fm_weight, self.sampler = objective, fm_weight, sampler
        self.mean_flow = (mean_flow or MeanFlowObjective()) if objective == "meanflow" else None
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

    def average_velocity(self, x: Tensor, tau: Tensor, s: Tensor, cond) -> Tensor:
        """MeanFlow's ``u(x, tau, s)``: the network at ``(c_in(tau) x, tau)`` with ``interval = s - tau``."""
        scaled = _expand(c_in(tau), x) * x if self.scale_input else x
        return self.velocity(scaled, tau, cond, s - tau)

    def flow(self, tau: Tensor, x: Tensor, cond) -> tuple[Tensor, Tensor]:
        """Return ``(f(tau, x), v(tau, x))`` (MeanFlow: ``v`` is the average velocity over ``[tau, 1]``)."""
        if self.mean_flow is not None:
            v = self.average_velocity(x, tau, torch.ones_like(tau), cond)
        else:
            v = self.velocity_at(tau, x, cond)
        return x + _expand(1.0 - tau, x) * v, v

    def sample_tau(self, b: int, like: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """``b`` training times drawn uniformly in ``[0, 1 - eps)`` (dtype and device of ``like``)."""
        u = torch.rand(b, device=like.device, dtype=like.dtype, generator=generator)
        return u * (1.0 - self.eps)

    def loss(self, x1: Tensor, cond, generator: torch.Generator | None = None, null_cond=None,
             guided: Tensor | None = None) -> dict[str, Tensor]:
        """The training loss on data ``x1`` (e.g. unit-scaled latents) under ``objective``; named terms.

        ``null_cond`` and ``guided`` (MeanFlow's guidance only): the null condition of every row and the rows
        trained with their own condition (``MeanFlowObjective.loss``).
        """
        if self.mean_flow is not None:
            u_null = None if null_cond is None else (lambda x, tau, s: self.average_velocity(x, tau, s, null_cond))
            return self.mean_flow.loss(lambda x, tau, s: self.average_velocity(x, tau, s, cond), x1, generator,
                                       u_null, guided)
        b = x1.shape[0]
        x0 = torch.randn(x1.shape, device=x1.device, dtype=x1.dtype, generator=generator)
        tau = self.sample_tau(b, x1, generator)
        dims = tuple(range(1, x1.dim()))
        if self.objective == "flow_matching":
            v = self.velocity_at(tau, _interp(tau, x0, x1), cond)
            return {"loss_fm": (v - (x1 - x0)).square().mean(dims).mean()}
        n_seg = 2 if self.objective == "consistency_2seg" else 1
        seg_end = torch.floor(tau * n_seg + 1.0) / n_seg  # end of tau's segment: 1 (one segment) or 0.5 / 1
        tau_next = torch.minimum(tau + self.delta, seg_end)
        x_tau = _interp(tau, x0, x1)
        v_tau = self.velocity_at(tau, x_tau, cond)
        f_tau = x_tau + _expand(seg_end - tau, x1) * v_tau
        with torch.no_grad():
            x_next = _interp(tau_next, x0, x1)
            v_next = self.velocity_at(tau_next, x_next, cond)
            f_next = x_next + _expand(seg_end - tau_next, x1) * v_next
            at_end = _expand(tau + self.delta >= seg_end, x1)  # boundary: f(T_i, x_{T_i}) = x_{T_i}
            f_next = torch.where(at_end, x_next, f_next)
        terms = {
            "loss_flow": (f_tau - f_next).square().mean(dims).mean(),
            "loss_velocity": self.alpha * (v_tau - v_next).square().mean(dims).mean(),
        }
        if self.objective == "consistency_fm":
            terms["loss_fm"] = self.fm_weight * (v_tau - (x1 - x0)).square().mean(dims).mean()
        return terms

    def prepare(self, cond):
        """``cond`` as the velocity net reuses it across steps (``prepare_condition``; as is for a net without one)."""
        prepare = getattr(self.velocity, "prepare_condition", None)
        return cond if prepare is None else prepare(cond)

    @torch.no_grad()
    def sample(self, x0: Tensor, cond, steps: int = 1) -> Tensor:
        """Map base noise ``x0`` to data. ``steps=1`` is the paper's one-step ``f(0, x0)`` (MeanFlow: ``x0 + u(x0, 0, 1)``).

        With ``steps > 1``: ``sampler="euler"`` integrates the velocity with Euler steps
        ``x <- x + (tau_{i+1} - tau_i) v(tau_i, x)`` (the ODE the flow defines); ``"consistency"`` predicts
        the end point at ``tau_i`` and re-noises it to ``tau_{i+1}`` with the same base noise.
        """
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        cond = self.prepare(cond)
        if self.mean_flow is not None:
            return self.mean_flow.sample(lambda x, tau, s: self.average_velocity(x, tau, s, cond), x0, steps)
        b = x0.shape[0]
        x = x0
        taus = torch.linspace(0.0, 1.0, steps + 1, device=x0.device, dtype=x0.dtype)
        for i in range(steps):
            tau = taus[i].expand(b)
            x1_hat, v = self.flow(tau, x, cond)
            if i + 1 < steps and self.sampler == "euler":
                x = x + (taus[i + 1] - taus[i]) * v
            elif i + 1 < steps:
                t_next = taus[i + 1]
                x = t_next * x1_hat + (1.0 - t_next) * x0
            else:
                x = x1_hat
        return x
