"""Flow Policy (Zhang et al. 2025): consistency flow matching on raw action chunks, DP3 conditioning.

DP3's point + state encoder gives the global condition; DP3's conditional 1D UNet is the velocity
network (its step embedding reads ``99 * tau``, as Flow Policy's code does); the shared
``ConsistencyFlow`` trains it with the Consistency-FM loss (``delta = 0.01``, ``alpha = 1e-5``) and
samples the normalised chunk in one step, ``x1 = x0 + v(x0, 0)``.

Differences from Flow Policy's code, kept on purpose (see docs/methods.md): one time segment
instead of two (the shared flow has no multi-segment mode), and the stop-gradient on the later time
of the consistency pair that the Consistency-FM reference uses (Flow Policy's copy lacks it).
Like Flow Policy, and unlike CoLA-Flow, the network input is not scaled by ``c_in(tau)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import Tensor

from colaflow import keys
from colaflow.modules.consistency_flow import ConsistencyFlow
from colaflow.modules.dp3_encoder import DP3Encoder, PointStateEncoder
from colaflow.modules.normalizer import MinMaxNormalizer
from colaflow.modules.unet1d import ConditionalUnet1D
from colaflow.objectives.consistency_flow_loss import ConsistencyFlowLoss
from colaflow.objectives.loss_module import loss_input
from colaflow.policies.base import ShapeMeta, check_positive
from colaflow.policies.chunk_denoiser import (
    GlobalCondDenoiser,
    PointCloudDenoiser,
    chunk_noise,
    require_stats,
)


@dataclass(frozen=True)
class FlowPolicyConfig:
    """Options of ``flowpolicy``; defaults are Flow Policy's paper/code defaults."""

    encoder_out: int = 64
    state_mlp: tuple[int, ...] = (64, 64)
    normalize_point_cloud: bool = True
    down_dims: tuple[int, ...] = (512, 1024, 2048)
    diffusion_step_embed_dim: int = 128
    kernel_size: int = 5
    n_groups: int = 8
    delta: float = 1e-2
    alpha: float = 1e-5
    eps: float = 1e-2
    time_scale: float = 99.0
    scale_input: bool = False
    num_inference_steps: int = 1

    def __post_init__(self) -> None:
        check_positive(self, "encoder_out", "state_mlp", "down_dims", "diffusion_step_embed_dim", "kernel_size",
                       "n_groups", "num_inference_steps")
        if self.time_scale <= 0:
            raise ValueError(f"FlowPolicyConfig.time_scale must be > 0, got {self.time_scale}")


class FlowPolicyMethod(PointCloudDenoiser):
    """Flow Policy: one-step consistency flow over the normalised raw action chunk (one stage)."""

    id = "flowpolicy"
    config_class = FlowPolicyConfig
    stages = ("main",)
    obs_keys = (keys.POINT_CLOUD, keys.AGENT_POS)

    def __init__(self, shape_meta: ShapeMeta, normalizer: MinMaxNormalizer, config: FlowPolicyConfig | None = None):
        super().__init__(shape_meta, normalizer, config or FlowPolicyConfig())
        config = self.config
        require_stats(normalizer, self.required_stats(), self.id)
        self.obs_encoder = PointStateEncoder(DP3Encoder(config.encoder_out), shape_meta.agent_pos_dim,
                                             config.state_mlp)
        unet = ConditionalUnet1D(
            shape_meta.action_dim, shape_meta.n_obs_steps * self.obs_encoder.out_dim,
            config.diffusion_step_embed_dim, config.down_dims, config.kernel_size, config.n_groups,
        )
        self.flow = ConsistencyFlow(GlobalCondDenoiser(unet, config.time_scale), delta=config.delta,
                                    alpha=config.alpha, eps=config.eps, scale_input=config.scale_input)
        self.flow_loss = ConsistencyFlowLoss(self.flow)

    def compute_loss(self, stage: str, batch: TensorDictBase) -> dict[str, Tensor]:
        self.check_stage(stage)
        self.check_batch(batch)
        return dict(self.flow_loss(loss_input(self.normalized_chunk(batch), self.condition(batch))).items())

    def sample_chunk(self, obs: TensorDictBase, generator: torch.Generator | None) -> Tensor:
        cond = self.condition(obs)
        x1 = self.flow.sample(chunk_noise(self.shape_meta, cond, generator), cond, self.config.num_inference_steps)
        return self.normalizer.unnormalize(keys.ACTION, x1)
