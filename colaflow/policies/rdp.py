"""Reactive Diffusion Policy (Xue et al. 2025), adapted as in the CoLA-Flow paper (wrist camera as
the fast modality instead of tactile/force, point cloud for the slow policy).

Stage ``latent`` trains RDP's asymmetric tokenizer on normalised action chunks:
- encoder: strided temporal Conv1d (kernel 5, stride 2) compressing the chunk 4x in time to
  ``n_latent_dims`` channels per latent step;
- latent: a continuous KL-VAE by default (1x1 conv to the mean/log-variance of ``n_embed``
  channels, KL weight 1e-6, 1x1 conv back), or residual VQ (``use_vq``: 4 quantizers of 16 codes,
  commitment weight 5), RDP's ``use_vq`` flag;
- fast decoder: a GRU over the chunk's steps reading the latent and, at every step, the fast
  modality (here the latest wrist-camera feature from a GroupNorm ResNet-18, projected to
  ``fast_dim``); without the wrist an MLP decoder (RDP's non-RNN decoder).
The reconstruction loss is L1 (RDP's ``encoder_loss``).

Stage ``main`` freezes the tokenizer, fits min-max statistics of the latents (RDP normalises its
``latent_action``) and trains the slow policy: a DP-style conditional 1D UNet (kernel 3 over the
latent steps) predicting the noise of the normalised latent sequence, conditioned on DP3's point +
state feature; inference is DDIM, then the latent is (quantised and) decoded with the wrist feature.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor, nn
from vector_quantize_pytorch import ResidualVQ

from colaflow import keys
from colaflow.modules.dp3_encoder import DP3Encoder, PointStateEncoder
from colaflow.modules.normalizer import MinMaxNormalizer
from colaflow.modules.resnet import ResNet18Encoder
from colaflow.modules.unet1d import ConditionalUnet1D
from colaflow.objectives.autoencoder_loss import AutoencoderLoss
from colaflow.objectives.diffusion_loss import DiffusionLoss
from colaflow.objectives.loss_module import loss_input
from colaflow.objectives.reductions import gaussian_kl
from colaflow.policies.base import ShapeMeta, check_positive
from colaflow.policies.chunk_denoiser import (
    GlobalCondDenoiser,
    PointCloudDenoiser,
    chunk_noise,
    obs_history,
    require_stats,
)

LATENT = "rdp_latent"  # key of the latent statistics in the latent normaliser


@dataclass(frozen=True)
class RDPConfig:
    """Options of ``rdp``; defaults follow RDP's code (``at`` + latent diffusion configs) for a 16-step chunk."""

    # slow-policy observation encoder (DP3's point + state encoder)
    encoder_out: int = 64
    state_mlp: tuple[int, ...] = (64, 64)
    normalize_point_cloud: bool = True
    # fast modality
    wrist: bool = True
    wrist_weights: str | None = None
    fast_dim: int = 16
    # asymmetric tokenizer
    n_latent_dims: int = 4
    conv_latent_dims: int = 32
    conv_layer_num: int = 1
    rnn_latent_dims: int = 32
    rnn_layer_num: int = 1
    mlp_hidden: int = 128
    use_vq: bool = False
    n_embed: int = 16
    vqvae_groups: int = 4
    kl_multiplier: float = 1e-6
    vq_loss_multiplier: float = 5.0
    # latent diffusion
    down_dims: tuple[int, ...] = (512, 1024, 2048)
    diffusion_step_embed_dim: int = 128
    kernel_size: int = 3
    n_groups: int = 8
    num_train_timesteps: int = 100
    prediction_type: str = "epsilon"
    num_inference_steps: int = 10

    def __post_init__(self) -> None:
        check_positive(self, "encoder_out", "state_mlp", "fast_dim", "n_latent_dims", "conv_latent_dims",
                       "conv_layer_num", "rnn_latent_dims", "rnn_layer_num", "mlp_hidden", "n_embed",
                       "vqvae_groups", "down_dims", "diffusion_step_embed_dim", "kernel_size", "n_groups",
                       "num_train_timesteps", "num_inference_steps")
        if self.kl_multiplier < 0 or self.vq_loss_multiplier < 0:
            raise ValueError("RDPConfig.kl_multiplier and vq_loss_multiplier must be >= 0")
        if self.wrist_weights not in (None, "imagenet") and not os.path.isfile(str(self.wrist_weights)):
            raise ValueError(f"wrist_weights {self.wrist_weights!r} is neither null, 'imagenet' nor a file")


class TemporalConvEncoder(nn.Sequential):
    """``[B, A, T] -> [B, n_latent_dims, T / 2**(conv_layer_num + 1)]``: stride-2 convolutions, kernel 5."""

    def __init__(self, action_dim: int, hidden: int, out_dim: int, n_layers: int):
        layers: list[nn.Module] = []
        width = action_dim
        for _ in range(n_layers):
            layers += [nn.Conv1d(width, hidden, 5, stride=2, padding=2), nn.ReLU()]
            width = hidden
        layers.append(nn.Conv1d(width, out_dim, 5, stride=2, padding=2))
        super().__init__(*layers)
        self.downsample = 2 ** (n_layers + 1)


class GaussianLatent(nn.Module):
    """RDP's continuous latent: 1x1 conv to (mean, log-variance) of ``n_embed`` channels; 1x1 conv back."""

    def __init__(self, n_latent_dims: int, n_embed: int):
        super().__init__()
        self.quant = nn.Conv1d(n_latent_dims, 2 * n_embed, 1)
        self.post_quant = nn.Conv1d(n_embed, n_latent_dims, 1)

    def posterior(self, h: Tensor) -> tuple[Tensor, Tensor]:
        mean, logvar = self.quant(h).chunk(2, dim=1)
        return mean, logvar.clamp(-30.0, 20.0)


class FastDecoder(nn.Module):
    """GRU over the chunk's steps; input = [flattened latent, fast feature] at every step -> actions."""

    def __init__(self, latent_size: int, fast_dim: int, action_dim: int, hidden: int, n_layers: int, horizon: int):
        super().__init__()
        self.horizon = horizon
        self.rnn = nn.GRU(latent_size + fast_dim, hidden, n_layers, batch_first=True)
        self.fc = nn.Linear(hidden, action_dim)

    def forward(self, latent: Tensor, fast: Tensor) -> Tensor:
        x = torch.cat([latent, fast], dim=-1).unsqueeze(1).expand(-1, self.horizon, -1)
        return self.fc(self.rnn(x)[0])


class MLPDecoder(nn.Module):
    """RDP's non-RNN decoder: MLP from the flattened latent to the whole chunk."""

    def __init__(self, latent_size: int, action_dim: int, hidden: int, horizon: int):
        super().__init__()
        self.horizon, self.action_dim = horizon, action_dim
        self.net = nn.Sequential(nn.Linear(latent_size, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, horizon * action_dim))

    def forward(self, latent: Tensor, fast: Tensor | None = None) -> Tensor:
        return self.net(latent).reshape(-1, self.horizon, self.action_dim)


class RDPMethod(PointCloudDenoiser):
    """RDP: stage ``latent`` (asymmetric tokenizer), stage ``main`` (latent diffusion slow policy)."""

    id = "rdp"
    config_class = RDPConfig
    stages = ("latent", "main")

    def __init__(self, shape_meta: ShapeMeta, normalizer: MinMaxNormalizer, config: RDPConfig | None = None):
        super().__init__(shape_meta, normalizer, config or RDPConfig())
        c = self.config
        self.obs_keys = (keys.POINT_CLOUD, keys.AGENT_POS) + ((keys.WRIST_IMAGE,) if c.wrist else ())
        require_stats(normalizer, self.required_stats(), self.id)
        a, h = shape_meta.action_dim, shape_meta.horizon
        # --- asymmetric tokenizer (stage "latent") ---
        self.at_encoder = TemporalConvEncoder(a, c.conv_latent_dims, c.n_latent_dims, c.conv_layer_num)
        if h % self.at_encoder.downsample:
            raise ValueError(f"horizon {h} must be divisible by the tokenizer's {self.at_encoder.downsample}x "
                             "temporal compression; change conv_layer_num")
        self.latent_steps = h // self.at_encoder.downsample
        if c.use_vq:
            self.vq = ResidualVQ(dim=c.n_latent_dims, num_quantizers=c.vqvae_groups, codebook_size=c.n_embed)
            self.latent_dim = c.n_latent_dims  # diffusion runs on the latent before VQ (RDP's default)
        else:
            self.gauss = GaussianLatent(c.n_latent_dims, c.n_embed)
            self.latent_dim = c.n_embed
        latent_size = self.latent_steps * c.n_latent_dims
        if c.wrist:
            self.wrist_encoder = ResNet18Encoder(c.wrist_weights, group_norm=True, out_dim=c.fast_dim)
            self.decoder = FastDecoder(latent_size, c.fast_dim, a, c.rnn_latent_dims, c.rnn_layer_num, h)
        else:
            self.decoder = MLPDecoder(latent_size, a, c.mlp_hidden, h)
        self.tokenizer_loss = AutoencoderLoss(norm="l1", reg="vq" if c.use_vq else "kl",
                                              weight=c.vq_loss_multiplier if c.use_vq else c.kl_multiplier)
        # --- latent statistics, fitted by begin_stage("main") ---
        self.latent_normalizer = MinMaxNormalizer()
        self.latent_normalizer.set_stats(LATENT, -torch.ones(self.latent_dim), torch.ones(self.latent_dim))
        self.register_buffer("latent_fitted", torch.tensor(False))
        # --- slow policy (stage "main") ---
        self.obs_encoder = PointStateEncoder(DP3Encoder(c.encoder_out), shape_meta.agent_pos_dim, c.state_mlp)
        unet = ConditionalUnet1D(self.latent_dim, shape_meta.n_obs_steps * self.obs_encoder.out_dim,
                                 c.diffusion_step_embed_dim, c.down_dims, c.kernel_size, c.n_groups)
        self.diffusion = DiffusionLoss(GlobalCondDenoiser(unet), num_train_timesteps=c.num_train_timesteps,
                                       prediction_type=c.prediction_type, num_inference_steps=c.num_inference_steps)

    def statistics_names(self) -> tuple[str, ...]:
        return ("normalizer", "latent_normalizer", "latent_fitted")

    # --- parts -------------------------------------------------------------------------------
    def tokenizer_modules(self) -> list[nn.Module]:
        mods = [self.at_encoder, self.vq if self.config.use_vq else self.gauss, self.decoder]
        return mods + ([self.wrist_encoder] if self.config.wrist else [])

    def stage_parameters(self, stage: str) -> Iterator[nn.Parameter]:
        self.check_stage(stage)
        mods = self.tokenizer_modules() if stage == "latent" else [self.obs_encoder, self.diffusion]
        for m in mods:
            yield from m.parameters()

    def fast_feature(self, obs: TensorDictBase) -> Tensor | None:
        """Wrist feature of the latest frame (the fast modality), or None without the wrist."""
        if not self.config.wrist:
            return None
        return self.wrist_encoder(obs_history(obs, keys.WRIST_IMAGE, 1, 3)[:, -1])

    def encode(self, chunk: Tensor, sample: bool = True) -> tuple[Tensor, Tensor]:
        """Normalised chunk -> (diffusion latent [B, T', D], regulariser). KL-VAE: posterior sample
        (or mean) and the KL; VQ: the pre-quantisation latent and zero."""
        h = self.at_encoder(chunk.transpose(1, 2))  # [B, n_latent_dims, T']
        if self.config.use_vq:
            return h.transpose(1, 2), h.new_zeros(())
        mean, logvar = self.gauss.posterior(h)
        z = mean + torch.randn_like(mean) * (0.5 * logvar).exp() if sample else mean
        kl = gaussian_kl(mean, logvar=logvar).sum(dim=(1, 2)).mean()
        return z.transpose(1, 2), kl

    def decode(self, z: Tensor, fast: Tensor | None) -> tuple[Tensor, Tensor]:
        """Diffusion latent [B, T', D] -> (normalised chunk [B, H, A], VQ commitment loss or zero)."""
        if self.config.use_vq:
            q, _, commit = self.vq(z)
            latent, reg = q.flatten(1), commit.sum()
        else:
            latent, reg = self.gauss.post_quant(z.transpose(1, 2)).transpose(1, 2).flatten(1), z.new_zeros(())
        return self.decoder(latent, fast), reg

    # --- training -----------------------------------------------------------------------------
    def begin_stage(self, stage: str, batches: Iterable[TensorDictBase]) -> None:
        self.check_stage(stage)
        if stage != "main":
            return
        self.freeze(self.tokenizer_modules())  # eval mode: no VQ codebook updates in stage 'main'
        lo = hi = None
        with torch.no_grad():
            for batch in batches:
                z, _ = self.encode(self.normalized_chunk(batch), sample=False)  # posterior means: deterministic, draws no RNG
                z = z.reshape(-1, self.latent_dim)
                lo = z.amin(0) if lo is None else torch.minimum(lo, z.amin(0))
                hi = z.amax(0) if hi is None else torch.maximum(hi, z.amax(0))
        if lo is None:
            raise ValueError("begin_stage('main') got no batches to fit the latent statistics from")
        self.latent_normalizer.set_stats(LATENT, lo, hi)
        self.latent_fitted.fill_(True)

    def compute_loss(self, stage: str, batch: TensorDictBase) -> dict[str, Tensor]:
        self.check_stage(stage)
        self.check_batch(batch)
        chunk = self.normalized_chunk(batch)
        if stage == "latent":
            z, kl = self.encode(chunk)
            recon, commit = self.decode(z, self.fast_feature(batch))
            loss_td = TensorDict({keys.ACTION_CHUNK_RECON: recon, keys.ACTION_CHUNK_NORM: chunk,
                                  keys.LATENT_REG: commit if self.config.use_vq else kl}, batch_size=[])
            return dict(self.tokenizer_loss(loss_td.update(batch.select(keys.ACTION_IS_PAD, strict=False))).items())
        self._require_fitted()
        with torch.no_grad():
            z, _ = self.encode(chunk)
        z = self.latent_normalizer.normalize(LATENT, z)
        return dict(self.diffusion(loss_input(z, self.condition(batch))).items())

    def _require_fitted(self) -> None:
        if not bool(self.latent_fitted):
            raise RuntimeError("RDP's latent statistics are not fitted: run begin_stage('main', batches) "
                               "after the 'latent' stage (or load a checkpoint that has them)")

    # --- inference ----------------------------------------------------------------------------
    def sample_chunk(self, obs: TensorDictBase, generator: torch.Generator | None) -> Tensor:
        self._require_fitted()
        cond = self.condition(obs)
        noise = chunk_noise(self.shape_meta, cond, generator, (self.latent_steps, self.latent_dim))
        z = self.latent_normalizer.unnormalize(LATENT, self.diffusion.sample(noise, cond, generator))
        chunk, _ = self.decode(z, self.fast_feature(obs))
        return self.normalizer.unnormalize(keys.ACTION, chunk)
