"""DDPM training objective and DDIM sampler for the diffusion baselines (DP, DP3, iDP3, RDP).

Training noises clean data with diffusers' ``DDPMScheduler.add_noise`` at a uniformly drawn
step and regresses the denoiser's output onto the noise (``prediction_type="epsilon"``,
Diffusion Policy, RDP) or onto the clean sample (``"sample"``, DP3, iDP3). Inference runs
diffusers' ``DDIMScheduler`` with the same betas for ``num_inference_steps`` steps (10 here, as
in DP3's evaluation), clipping the predicted clean sample to [-1, 1].
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from diffusers import DDIMScheduler, DDPMScheduler
from tensordict import TensorDict
from torch import Tensor, nn

Denoiser = Callable[[Tensor, Tensor, Tensor], Tensor]
PREDICTION_TYPES = ("epsilon", "sample")


class DiffusionLoss(nn.Module):
    """Wraps a denoiser ``model(x_t, t, cond) -> Tensor like x_t`` into a loss and a sampler.

    Args:
        model: the denoiser (e.g. ``ConditionalUnet1D`` called with ``global_cond=cond``).
        num_train_timesteps, beta_start, beta_end, beta_schedule, clip_sample: scheduler settings
            (DP/DP3/RDP: 100, 1e-4, 0.02, ``squaredcos_cap_v2``, True; iDP3 uses 50 steps).
        prediction_type: ``"epsilon"`` or ``"sample"``.
        num_inference_steps: DDIM steps at inference.
    """

    def __init__(self, model: nn.Module, num_train_timesteps: int = 100, beta_start: float = 1e-4,
                 beta_end: float = 0.02, beta_schedule: str = "squaredcos_cap_v2",
                 prediction_type: str = "epsilon", clip_sample: bool = True, num_inference_steps: int = 10):
        super().__init__()
        if prediction_type not in PREDICTION_TYPES:
            raise ValueError(f"prediction_type must be one of {PREDICTION_TYPES}, got {prediction_type!r}")
        if not 1 <= num_inference_steps <= num_train_timesteps:
            raise ValueError(f"num_inference_steps must lie in [1, num_train_timesteps={num_train_timesteps}], "
                             f"got {num_inference_steps}")
        self.model = model
        common = dict(num_train_timesteps=num_train_timesteps, beta_start=beta_start, beta_end=beta_end,
                      beta_schedule=beta_schedule, clip_sample=clip_sample, prediction_type=prediction_type)
        self.train_scheduler = DDPMScheduler(variance_type="fixed_small", **common)
        self.inference_scheduler = DDIMScheduler(set_alpha_to_one=True, steps_offset=0, **common)
        self.inference_scheduler.set_timesteps(num_inference_steps)
        self.prediction_type = prediction_type
        self.num_train_timesteps = num_train_timesteps
        self.num_inference_steps = num_inference_steps

    def forward(self, x0: Tensor, cond: Tensor, mask: Tensor | None = None,
                generator: torch.Generator | None = None) -> TensorDict:
        """``TensorDict(loss_diffusion)`` on clean data ``x0 [B, T, C]``; ``mask [B, T]`` (True = valid
        step) drops padded steps from the mean."""
        b = x0.shape[0]
        noise = torch.randn(x0.shape, generator=generator, device=x0.device, dtype=x0.dtype)
        steps = torch.randint(0, self.num_train_timesteps, (b,), generator=generator, device=x0.device)
        noisy = self.train_scheduler.add_noise(x0, noise, steps)
        pred = self.model(noisy, steps, cond)
        target = noise if self.prediction_type == "epsilon" else x0
        err = (pred - target).square()
        if mask is None:
            loss = err.mean()
        else:
            weight = mask.to(err.dtype).unsqueeze(-1).expand_as(err)
            loss = (err * weight).sum() / weight.sum().clamp(min=1.0)
        return TensorDict({"loss_diffusion": loss}, batch_size=[])

    @torch.no_grad()
    def sample(self, noise: Tensor, cond: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Deterministic DDIM (eta = 0) from base noise ``noise [B, T, C]`` to a clean sample."""
        sched = self.inference_scheduler
        x = noise
        for t in sched.timesteps:
            out = self.model(x, t.to(x.device), cond)
            x = sched.step(out, int(t), x, generator=generator).prev_sample
        return x
