"""DDPM training objective and DDIM sampler for the diffusion baselines (DP, DP3, iDP3, RDP).

Training noises clean data with diffusers' ``DDPMScheduler.add_noise`` at a uniformly drawn
step and regresses the denoiser's output onto the noise (``prediction_type="epsilon"``,
Diffusion Policy, RDP) or onto the clean sample (``"sample"``, DP3, iDP3). Inference runs
diffusers' ``DDIMScheduler`` with the same betas for ``num_inference_steps`` steps (10 here, as
in DP3's evaluation), clipping the predicted clean sample to [-1, 1].
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from diffusers import DDIMScheduler, DDPMScheduler
from tensordict import TensorDict, TensorDictBase
from torch import Tensor, nn

from colaflow import keys
from colaflow.objectives.loss_module import KeyedLoss
from colaflow.objectives.reductions import masked_mean

Denoiser = Callable[[Tensor, Tensor, Tensor], Tensor]
PREDICTION_TYPES = ("epsilon", "sample")


class DiffusionLoss(KeyedLoss):
    """Wraps a denoiser ``model(x_t, t, cond) -> Tensor like x_t`` into a loss and a sampler.

    Keys: ``target`` (clean data ``x0 [B, T, C]``), ``condition`` (the denoiser's condition),
    ``is_pad`` ([B, T] bool, optional: padded steps leave the mean) -> ``loss_diffusion``.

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

    @dataclass
    class _AcceptedKeys:
        target: str = keys.TARGET
        condition: str = keys.CONDITION
        is_pad: str = keys.ACTION_IS_PAD

    default_keys = _AcceptedKeys
    loss_keys = ("loss_diffusion",)

    def forward(self, td: TensorDictBase) -> TensorDict:
        """``TensorDict(loss_diffusion)``: the denoiser's error on noised ``target`` at a uniform step."""
        k = self.tensor_keys
        x0, cond = td.get(k.target), td.get(k.condition)
        b = x0.shape[0]
        noise = torch.randn(x0.shape, device=x0.device, dtype=x0.dtype)
        steps = torch.randint(0, self.num_train_timesteps, (b,), device=x0.device)
        noisy = self.train_scheduler.add_noise(x0, noise, steps)
        pred = self.model(noisy, steps, cond)
        target = noise if self.prediction_type == "epsilon" else x0
        return TensorDict({"loss_diffusion": masked_mean((pred - target).square(), td.get(k.is_pad, None))},
                          batch_size=[])

    @torch.no_grad()
    def sample(self, noise: Tensor, cond: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Deterministic DDIM (eta = 0) from base noise ``noise [B, T, C]`` to a clean sample."""
        sched = self.inference_scheduler
        x = noise
        for t in sched.timesteps:
            out = self.model(x, t.to(x.device), cond)
            x = sched.step(out, int(t), x, generator=generator).prev_sample
        return x
