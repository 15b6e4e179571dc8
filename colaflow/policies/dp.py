"""Diffusion Policy (Chi et al. 2023), CNN variant, on the global RGB camera.

Each of the To frames of ``pixels`` is cropped (random 76x76 crop of the 84x84 image in training,
the centre crop at inference, as DP's image policy does), encoded by a GroupNorm ResNet-18 with
its ``fc`` removed (512-d; random init like DP unless weights are given) and concatenated with the
normalised ``agent_pos``; the per-frame features are concatenated into the global condition of a
conditional 1D UNet that predicts the noise (epsilon) of the normalised chunk. Training is DDPM
with 100 steps; inference is 10-step DDIM (DP's code defaults to 100 DDPM steps).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import Tensor

from colaflow import keys
from colaflow.modules.normalizer import MinMaxNormalizer
from colaflow.modules.resnet import ResNet18Encoder
from colaflow.modules.unet1d import ConditionalUnet1D
from colaflow.objectives.diffusion_loss import DiffusionLoss
from colaflow.objectives.loss_module import loss_input
from colaflow.policies.base import ShapeMeta, check_positive
from colaflow.policies.chunk_denoiser import (
    ChunkDenoiser,
    GlobalCondDenoiser,
    chunk_noise,
    normalized_history,
    obs_history,
    require_stats,
)


def crop_images(images: Tensor, size: int, random: bool, generator: torch.Generator | None = None) -> Tensor:
    """Crop ``images [M, C, H, W]`` to ``size x size``: an independent random window per image, or the centre."""
    m, _, h, w = images.shape
    if size > min(h, w):
        raise ValueError(f"crop size {size} exceeds the image size {h}x{w}")
    if size == h == w:
        return images
    if not random:
        top, left = (h - size) // 2, (w - size) // 2
        return images[..., top : top + size, left : left + size]
    top = torch.randint(0, h - size + 1, (m,), generator=generator, device=images.device)
    left = torch.randint(0, w - size + 1, (m,), generator=generator, device=images.device)
    offs = torch.arange(size, device=images.device)
    rows = (top[:, None] + offs)[:, None, :, None]
    cols = (left[:, None] + offs)[:, None, None, :]
    batch = torch.arange(m, device=images.device)[:, None, None, None]
    chan = torch.arange(images.shape[1], device=images.device)[None, :, None, None]
    return images[batch, chan, rows, cols]


@dataclass(frozen=True)
class DiffusionPolicyConfig:
    """Options of ``dp``; defaults are Diffusion Policy's image (CNN) policy defaults for 84x84 input."""

    image_key: str = keys.PIXELS
    crop_size: int = 76
    resnet_weights: str | None = None
    group_norm: bool = True
    down_dims: tuple[int, ...] = (512, 1024, 2048)
    diffusion_step_embed_dim: int = 128
    kernel_size: int = 5
    n_groups: int = 8
    cond_predict_scale: bool = True
    num_train_timesteps: int = 100
    prediction_type: str = "epsilon"
    num_inference_steps: int = 10

    def __post_init__(self) -> None:
        check_positive(self, "crop_size", "down_dims", "diffusion_step_embed_dim", "kernel_size", "n_groups",
                       "num_train_timesteps", "num_inference_steps")
        if self.image_key not in (keys.PIXELS, keys.WRIST_IMAGE):
            raise ValueError(f"DiffusionPolicyConfig.image_key must be {keys.PIXELS!r} or {keys.WRIST_IMAGE!r}, "
                             f"got {self.image_key!r}")
        if self.resnet_weights not in (None, "imagenet") and not os.path.isfile(str(self.resnet_weights)):
            raise ValueError(f"resnet_weights {self.resnet_weights!r} is neither null, 'imagenet' nor a file")


class DiffusionPolicyMethod(ChunkDenoiser):
    """2D Diffusion Policy: RGB + state conditioned diffusion over the raw action chunk (one stage)."""

    id = "dp"
    config_class = DiffusionPolicyConfig
    stages = ("main",)

    def __init__(self, shape_meta: ShapeMeta, normalizer: MinMaxNormalizer,
                 config: DiffusionPolicyConfig | None = None):
        config = config or DiffusionPolicyConfig()
        super().__init__(shape_meta, normalizer, config)
        self.obs_keys = (config.image_key, keys.AGENT_POS)
        require_stats(normalizer, [keys.AGENT_POS, keys.ACTION], self.id)
        image_size = shape_meta.pixels_size if config.image_key == keys.PIXELS else shape_meta.wrist_size
        if config.crop_size > image_size:
            raise ValueError(f"crop_size {config.crop_size} exceeds the {image_size}px {config.image_key!r} images")
        self.image_encoder = ResNet18Encoder(config.resnet_weights, group_norm=config.group_norm)
        frame_dim = self.image_encoder.out_dim + shape_meta.agent_pos_dim
        unet = ConditionalUnet1D(
            shape_meta.action_dim, shape_meta.n_obs_steps * frame_dim, config.diffusion_step_embed_dim,
            config.down_dims, config.kernel_size, config.n_groups, config.cond_predict_scale,
        )
        self.diffusion = DiffusionLoss(
            GlobalCondDenoiser(unet), num_train_timesteps=config.num_train_timesteps,
            prediction_type=config.prediction_type, num_inference_steps=config.num_inference_steps,
        )

    def condition(self, obs: TensorDictBase, random_crop: bool) -> Tensor:
        to = self.shape_meta.n_obs_steps
        images = obs_history(obs, self.config.image_key, to, 3)
        if images.dtype != torch.uint8:
            raise ValueError(f"{self.config.image_key!r} must be uint8 RGB, got {images.dtype}")
        b = images.shape[0]
        crops = crop_images(images.flatten(0, 1), self.config.crop_size, random_crop)
        feat = self.image_encoder(crops).reshape(b, to, -1)
        pos = normalized_history(obs, keys.AGENT_POS, to, 1, self.normalizer)
        return torch.cat([feat, pos], dim=-1).reshape(b, -1)

    def compute_loss(self, stage: str, batch: TensorDictBase) -> dict[str, Tensor]:
        self.check_stage(stage)
        self.check_batch(batch)
        cond = self.condition(batch, random_crop=True)
        x0 = self.normalized_chunk(batch)
        return dict(self.diffusion(loss_input(x0, cond, batch.get(keys.ACTION_IS_PAD, None))).items())

    def sample_chunk(self, obs: TensorDictBase, generator: torch.Generator | None) -> Tensor:
        cond = self.condition(obs, random_crop=False)
        noise = chunk_noise(self.shape_meta, cond, generator)
        return self.normalizer.unnormalize(keys.ACTION, self.diffusion.sample(noise, cond, generator))
