"""Shared base of the chunk denoisers (DP, DP3, iDP3, Flow Policy, RDP): a network that turns base
noise into a normalised action chunk (or, for RDP, a latent of it) given one global condition
computed from the observation history.

``ChunkDenoiser`` holds the plumbing (observation checks, the chunk-policy TensorDict module);
``PointCloudDenoiser`` adds DP3's point + state condition (DP3, iDP3, Flow Policy, RDP);
``PointDiffusionMethod`` is the DDPM/DDIM denoiser on that condition (DP3, iDP3). The history
helpers slice the last ``n_obs_steps`` frames of an observation key (docs/architecture.md, "Keys").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import Tensor, nn

from colaflow import keys
from colaflow.modules.dp3_encoder import DP3Encoder, PointStateEncoder
from colaflow.modules.idp3_encoder import IDP3Encoder
from colaflow.modules.normalizer import MinMaxNormalizer
from colaflow.modules.unet1d import ConditionalUnet1D
from colaflow.objectives.diffusion_loss import DiffusionLoss
from colaflow.objectives.loss_module import loss_input
from colaflow.policies.base import PolicyMethod, ShapeMeta, check_positive
from colaflow.runtime.stages import ObservationCheck, base_noise


def obs_history(obs: TensorDictBase, key: str, n_obs_steps: int, frame_dims: int) -> Tensor:
    """The last ``n_obs_steps`` frames of ``obs[key]`` as ``[B, To, *frame]`` (``frame_dims`` trailing dims)."""
    if key not in obs.keys():
        raise KeyError(f"observation {key!r} is missing (present: {sorted(obs.keys())}); "
                       f"the env or dataset must provide it for this method")
    x = obs.get(key)
    if x.dim() != 2 + frame_dims:
        raise ValueError(f"{key!r} must be [B, To, ...] with {frame_dims} frame dim(s), got {tuple(x.shape)}; "
                         "observations need a leading batch and history dim")
    if x.shape[1] < n_obs_steps:
        raise ValueError(f"{key!r} holds {x.shape[1]} frames but the method needs n_obs_steps={n_obs_steps}")
    return x[:, x.shape[1] - n_obs_steps :]


def normalized_history(obs: TensorDictBase, key: str, n_obs_steps: int, frame_dims: int,
                       normalizer: MinMaxNormalizer | None) -> Tensor:
    """History of ``key`` as float, min-max normalised when ``normalizer`` is given."""
    x = obs_history(obs, key, n_obs_steps, frame_dims).float()
    return normalizer.normalize(key, x) if normalizer is not None else x


def point_state_condition(encoder: PointStateEncoder, obs: TensorDictBase, normalizer: MinMaxNormalizer,
                          n_obs_steps: int, normalize_point_cloud: bool) -> Tensor:
    """DP3's global condition: per-frame point + state features, concatenated over To -> ``[B, To * F]``."""
    pcd = normalized_history(obs, keys.POINT_CLOUD, n_obs_steps, 2, normalizer if normalize_point_cloud else None)
    pos = normalized_history(obs, keys.AGENT_POS, n_obs_steps, 1, normalizer)
    b = pcd.shape[0]
    feat = encoder(pcd.flatten(0, 1), pos.flatten(0, 1))
    return feat.reshape(b, n_obs_steps * encoder.out_dim)


def require_stats(normalizer: MinMaxNormalizer, needed: Sequence[str], method: str) -> None:
    missing = [k for k in needed if k not in normalizer.keys]
    if missing:
        raise ValueError(f"{method} needs normaliser statistics for {missing} (has {normalizer.keys}); "
                         "compute min/max of these keys over the dataset")


def build_point_encoder(kind: str, out_channels: int, idp3_h_dim: int = 128, idp3_layers: int = 4) -> nn.Module:
    """``dp3`` (compact MLP, DP3) or ``idp3`` (multi-stage, iDP3) point encoder."""
    if kind == "dp3":
        return DP3Encoder(out_channels=out_channels)
    if kind == "idp3":
        return IDP3Encoder(h_dim=idp3_h_dim, out_channels=out_channels, num_layers=idp3_layers)
    raise ValueError(f"unknown point encoder {kind!r}; choose 'dp3' or 'idp3'")


class GlobalCondDenoiser(nn.Module):
    """Adapts ``ConditionalUnet1D`` to the ``model(x, t, cond)`` call of the losses; ``t`` is scaled by
    ``time_scale`` (1 for diffusion steps; Flow Policy feeds ``99 * tau``). ``interval`` (MeanFlow's
    ``s - tau``, for a UNet built with ``interval_embedding``) is scaled the same way."""

    def __init__(self, unet: ConditionalUnet1D, time_scale: float = 1.0):
        super().__init__()
        self.unet = unet
        self.time_scale = time_scale

    def forward(self, x: Tensor, t: Tensor, cond: Tensor, interval: Tensor | None = None) -> Tensor:
        scale = self.time_scale if self.time_scale != 1.0 else None
        if interval is not None and scale is not None:
            interval = interval * scale
        return self.unet(x, t * scale if scale is not None else t, cond, interval)


def chunk_noise(shape_meta: ShapeMeta, like: Tensor, generator: torch.Generator | None,
                shape: tuple[int, ...] | None = None) -> Tensor:
    """Base noise ``[B, horizon, action_dim]`` (or ``[B, *shape]``) on ``like``'s device."""
    tail = shape if shape is not None else (shape_meta.horizon, shape_meta.action_dim)
    return base_noise((like.shape[0], *tail), generator, like.device, like.dtype)


class ChunkDenoiser(PolicyMethod):
    """Shared plumbing of the chunk denoisers: observation checks, the chunk-policy TensorDict module and
    batch handling. Subclasses implement ``sample_chunk(obs [B], generator) -> [B, horizon, A]``."""

    def sample_chunk(self, obs: TensorDictBase, generator: torch.Generator | None) -> Tensor:
        raise NotImplementedError

    def check_batch(self, batch: TensorDictBase) -> None:
        """Training batch: the observation keys and ``action_chunk`` with the right shapes and dtypes."""
        ObservationCheck.from_shape_meta(self.shape_meta, (*self.obs_keys, keys.ACTION_CHUNK))(batch)

    @torch.no_grad()
    def predict_chunk(self, obs: TensorDictBase, generator: torch.Generator | None = None) -> Tensor:
        """Unnormalised chunk ``[*batch, horizon, A]`` for raw observations of batch size ``[B]`` or ``[]``."""
        ObservationCheck.from_shape_meta(self.shape_meta, self.obs_keys)(obs)
        return self.predict_checked(obs, generator)

    def predict_checked(self, obs: TensorDictBase, generator: torch.Generator | None) -> Tensor:
        """``predict_chunk`` without the observation check (the chunk policy runs it as its own stage)."""
        batch = tuple(obs.batch_size)
        flat = obs.reshape(-1) if len(batch) != 1 else obs
        chunk = self.sample_chunk(flat, generator)
        return chunk.reshape(*batch, *chunk.shape[1:])

    def normalized_chunk(self, batch: TensorDictBase) -> Tensor:
        return self.normalizer.normalize(keys.ACTION, batch.get(keys.ACTION_CHUNK).float())

    def chunk_policy(self, seed: int | None = None, sample_steps: int | None = None) -> TensorDictSequential:
        """Raw observations -> ``action_chunk`` as ``ObservationCheck -> ChunkSample`` (shares this method's
        networks). ``seed`` seeds the base noise sequence (``None``: torch's global RNG). The sampler's
        step count is part of the config (``num_inference_steps``), so ``sample_steps`` must stay ``None``."""
        if sample_steps is not None:
            raise ValueError(
                f"method {self.id!r} has no sample_steps option (its sampler's step count is part of "
                "its config); leave sample_steps unset"
            )
        check = ObservationCheck.from_shape_meta(self.shape_meta, self.obs_keys)
        return TensorDictSequential(check, ChunkSample(self, seed), selected_out_keys=[keys.ACTION_CHUNK])


class ChunkSample(TensorDictModuleBase):
    """TensorDict stage writing ``action_chunk`` from a baseline's ``predict_chunk``."""

    def __init__(self, method: ChunkDenoiser, seed: int | None = None):
        super().__init__()
        self.method = method
        self.in_keys, self.out_keys = list(method.obs_keys), [keys.ACTION_CHUNK]
        self.generator = torch.Generator().manual_seed(seed) if seed is not None else None

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        with torch.no_grad():
            td.set(keys.ACTION_CHUNK, self.method.predict_checked(td, self.generator))
        return td


class PointCloudDenoiser(ChunkDenoiser):
    """A chunk denoiser conditioned on DP3's point + state feature of the history (``self.obs_encoder``,
    a ``PointStateEncoder``; ``config.normalize_point_cloud`` says whether the cloud is min-max scaled)."""

    obs_encoder: PointStateEncoder

    def required_stats(self) -> list[str]:
        return [keys.AGENT_POS, keys.ACTION] + ([keys.POINT_CLOUD] if self.config.normalize_point_cloud else [])

    def condition(self, obs: TensorDictBase) -> Tensor:
        return point_state_condition(self.obs_encoder, obs, self.normalizer, self.shape_meta.n_obs_steps,
                                     self.config.normalize_point_cloud)


@dataclass(frozen=True)
class PointDiffusionConfig:
    """Options of the point-cloud diffusion policies (DP3, iDP3); defaults are DP3's paper/code defaults."""

    encoder: str = "dp3"
    encoder_out: int = 64
    state_mlp: tuple[int, ...] = (64, 64)
    idp3_h_dim: int = 128
    idp3_layers: int = 4
    normalize_point_cloud: bool = True
    down_dims: tuple[int, ...] = (512, 1024, 2048)
    diffusion_step_embed_dim: int = 128
    kernel_size: int = 5
    n_groups: int = 8
    num_train_timesteps: int = 100
    prediction_type: str = "sample"
    num_inference_steps: int = 10

    def __post_init__(self) -> None:
        if self.encoder not in ("dp3", "idp3"):
            raise ValueError(f"{type(self).__name__}.encoder must be 'dp3' or 'idp3', got {self.encoder!r}")
        check_positive(self, "encoder_out", "state_mlp", "idp3_h_dim", "idp3_layers", "down_dims",
                       "diffusion_step_embed_dim", "kernel_size", "n_groups", "num_train_timesteps",
                       "num_inference_steps")


class PointDiffusionMethod(PointCloudDenoiser):
    """Point-cloud-conditioned diffusion over the raw action chunk (one stage): DP3 and iDP3."""

    stages = ("main",)
    obs_keys = (keys.POINT_CLOUD, keys.AGENT_POS)

    def __init__(self, shape_meta: ShapeMeta, normalizer: MinMaxNormalizer, config: PointDiffusionConfig):
        super().__init__(shape_meta, normalizer, config)
        require_stats(normalizer, self.required_stats(), self.id)
        point = build_point_encoder(config.encoder, config.encoder_out, config.idp3_h_dim, config.idp3_layers)
        self.obs_encoder = PointStateEncoder(point, shape_meta.agent_pos_dim, config.state_mlp)
        unet = ConditionalUnet1D(
            shape_meta.action_dim, shape_meta.n_obs_steps * self.obs_encoder.out_dim,
            config.diffusion_step_embed_dim, config.down_dims, config.kernel_size, config.n_groups,
        )
        self.diffusion = DiffusionLoss(
            GlobalCondDenoiser(unet), num_train_timesteps=config.num_train_timesteps,
            prediction_type=config.prediction_type, num_inference_steps=config.num_inference_steps,
        )

    def compute_loss(self, stage: str, batch: TensorDictBase) -> dict[str, Tensor]:
        self.check_stage(stage)
        self.check_batch(batch)
        x0 = self.normalized_chunk(batch)
        return dict(self.diffusion(loss_input(x0, self.condition(batch), batch.get(keys.ACTION_IS_PAD, None))).items())

    def sample_chunk(self, obs: TensorDictBase, generator: torch.Generator | None) -> Tensor:
        cond = self.condition(obs)
        noise = chunk_noise(self.shape_meta, cond, generator)
        return self.normalizer.unnormalize(keys.ACTION, self.diffusion.sample(noise, cond, generator))
