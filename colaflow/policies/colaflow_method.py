"""CoLA-Flow Policy (paper §III): latent action VAE + consistency flow in latent space.

Stage ``"latent"``: the GRU latent action VAE (with the wrist-feature FiLM decoder) learns to encode
normalised 16-step chunks into K latent codes (recon + beta KL + lambda smoothness).
Stage ``"flow"``: the VAE (and wrist encoder) is frozen; the per-dimension mean/std of its posterior
means is fitted (``begin_stage``), and a consistency flow conditioned on the point-cloud features
(hierarchical FiLM: local, then center) and the state learns to generate the unit-scaled latents.
Inference: one flow evaluation -> latent trajectory -> decoder (+ wrist FiLM) -> unnormalised chunk.

``pcd_encoder="dp3"`` (the CoLA-DP3Enc ablation) replaces the geometry encoder by DP3's encoder on
the raw cloud: each frame gives one DP3 feature, the frames are concatenated and projected to
``local_dim``, and that single feature feeds BOTH FiLM stages (as ``f_l`` and ``f_c``, each through its
own FiLM MLP), so the velocity network is unchanged and only the encoder differs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torch import Tensor, nn

from colaflow import keys
from colaflow.modules.consistency_flow import ConsistencyFlow
from colaflow.modules.latent_vae import (
    LatentActionDecoder,
    LatentActionEncoder,
    LatentStandardizer,
    reparameterize,
)
from colaflow.modules.normalizer import MinMaxNormalizer
from colaflow.modules.pointcloud_encoder import PointCloudEncoder
from colaflow.modules.velocity_net import LatentVelocityNet
from colaflow.objectives.consistency_flow_loss import ConsistencyFlowLoss
from colaflow.objectives.latent_action_loss import LatentActionLoss
from colaflow.policies.base import PolicyMethod, ShapeMeta
from colaflow.policies.stages import (
    ConsistencyFlowSample,
    FiLMDecode,
    LatentEncode,
    Normalize,
    ObservationCheck,
    PointCloudEncode,
    Unnormalize,
    WristEncode,
    gather_conditions,
)

COND_KEYS = {"local": keys.LOCAL_FEATURE, "center": keys.CENTER_FEATURE, "state": keys.AGENT_POS_NORM}


@dataclass
class ColaFlowConfig:
    """Hyper-parameters of CoLA-Flow (DESIGN.md §5; paper values where it gives them, ours otherwise)."""

    # latent action VAE
    n_segments: int = 4  # K; segment length c = horizon / K (paper: 16 = 4 x 4)
    latent_dim: int = 16  # Dz per segment (ours)
    enc_embed_dim: int = 128
    enc_hidden_dim: int = 128  # GRU hidden size
    dec_hidden_dim: int = 256
    dec_layers: int = 2
    beta: float = 1e-3  # KL weight (ours)
    smooth_weight: float = 1e-2  # lambda, smoothness weight (ours)
    # wrist camera (decoder FiLM only)
    wrist: bool = True
    wrist_weights: str | None = "imagenet"  # "imagenet" (if cached locally), a local file, or None
    wrist_group_norm: bool = True
    wrist_feature_dim: int = 64
    # point cloud
    pcd_encoder: str = "geometry"  # "geometry" (ours, paper) | "dp3" (ablation)
    n_groups: int = 32  # FPS centers; 32 x 16 neighbours cover the 512-point cloud once (DESIGN's 64 doubles the cost)
    group_size: int = 16
    local_dim: int = 128
    center_dim: int = 64
    pcd_channels: int = 64
    pcd_blocks: int = 1
    # velocity network and consistency flow
    vel_hidden_dim: int = 256
    vel_blocks: int = 3
    time_dim: int = 64
    film_hidden: int | None = None
    delta: float = 0.01
    alpha: float = 1e-5
    sample_steps: int = 1
    # switches of the diagnosis (docs/architecture.md, "Flow objective and conditioning")
    objective: str = "consistency"  # consistency (paper) | consistency_2seg | flow_matching | consistency_fm
    fm_weight: float = 1.0  # flow-matching term of consistency_fm
    sampler: str = "consistency"  # how sample_steps > 1 are taken: euler | consistency
    normalize_point_cloud: bool = False  # map the cloud to [-1, 1] per axis (dataset bounds), as DP3 does
    film_zero_init: bool = True  # FiLM heads start as the identity
    cond_input: bool = False  # also project the conditions into the velocity net's token inputs
    local_center_aware: bool = False  # the local branch keeps where each group is (center embedding)
    latent_scale: str = "per_dim"  # flow targets: per_dim (unit variance per dim) | global (one std, unused dims stay small)
    latent_min_std: float = 1e-3  # floor of the fitted latent std
    seed: int | None = None  # noise seed of the chunk policy (None: global RNG)

    def validate(self, shape_meta: ShapeMeta) -> None:
        """Raise ``ValueError`` naming the first out-of-range value and why it is wrong."""
        positive = ("n_segments", "latent_dim", "enc_embed_dim", "enc_hidden_dim", "dec_hidden_dim", "dec_layers",
                    "wrist_feature_dim", "n_groups", "group_size", "local_dim", "center_dim", "pcd_channels",
                    "pcd_blocks", "vel_hidden_dim", "vel_blocks", "time_dim", "sample_steps")
        for name in positive:
            if int(getattr(self, name)) < 1:
                raise ValueError(f"colaflow: {name} must be >= 1, got {getattr(self, name)}")
        if shape_meta.horizon % self.n_segments:
            raise ValueError(
                f"colaflow: n_segments={self.n_segments} must divide the chunk horizon {shape_meta.horizon} "
                "(each latent code decodes c = horizon / K steps)"
            )
        if not 1 <= shape_meta.n_action_steps <= shape_meta.horizon:
            raise ValueError(f"colaflow: n_action_steps must be in [1, horizon={shape_meta.horizon}]")
        for name in ("beta", "smooth_weight", "alpha"):
            if getattr(self, name) < 0:
                raise ValueError(f"colaflow: {name} is a loss weight and must be >= 0, got {getattr(self, name)}")
        if not 0.0 < self.delta < 1.0:
            raise ValueError(f"colaflow: delta must lie in (0, 1) (gap between the two loss times), got {self.delta}")
        if self.latent_min_std <= 0:
            raise ValueError(f"colaflow: latent_min_std must be > 0 (it divides the latents), got {self.latent_min_std}")
        if self.pcd_encoder not in ("geometry", "dp3"):
            raise ValueError(f"colaflow: pcd_encoder must be 'geometry' or 'dp3', got {self.pcd_encoder!r}")
        if self.pcd_encoder == "geometry":
            if self.n_groups > shape_meta.n_points or self.group_size > shape_meta.n_points:
                raise ValueError(
                    f"colaflow: n_groups={self.n_groups} and group_size={self.group_size} cannot exceed the "
                    f"{shape_meta.n_points} points of the cloud"
                )
        if self.time_dim % 2:
            raise ValueError(f"colaflow: time_dim must be even (sin/cos pairs), got {self.time_dim}")
        if self.objective not in ConsistencyFlow.OBJECTIVES:
            raise ValueError(f"colaflow: objective must be one of {ConsistencyFlow.OBJECTIVES}, got {self.objective!r}")
        if self.latent_scale not in ("per_dim", "global"):
            raise ValueError(f"colaflow: latent_scale must be 'per_dim' or 'global', got {self.latent_scale!r}")
        if self.sampler not in ConsistencyFlow.SAMPLERS:
            raise ValueError(f"colaflow: sampler must be one of {ConsistencyFlow.SAMPLERS}, got {self.sampler!r}")

    @classmethod
    def from_dict(cls, cfg: Mapping[str, Any]) -> ColaFlowConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        opts = {k: v for k, v in cfg.items() if k not in ("name", "_target_")}
        unknown = sorted(set(opts) - names)
        if unknown:
            raise ValueError(f"colaflow: unknown option(s) {unknown}; valid options: {sorted(names)}")
        return cls(**opts)


class DP3Conditioner(nn.Module):
    """CoLA-DP3Enc: DP3 encoder per frame of ``point_cloud`` [..., To, N, 3] -> one feature ``f``, returned as (f, f)."""

    def __init__(self, n_obs_steps: int, out_dim: int):
        super().__init__()
        from colaflow.modules.dp3_encoder import DP3Encoder  # lazy: only the ablation needs it

        self.encoder = DP3Encoder()
        self.proj = nn.Linear(n_obs_steps * self.encoder.out_dim, out_dim)

    def forward(self, point_cloud: Tensor) -> tuple[Tensor, Tensor]:
        lead, (to, n) = point_cloud.shape[:-3], point_cloud.shape[-3:-1]
        f = self.encoder(point_cloud.reshape(-1, n, 3)).reshape(*lead, to * self.encoder.out_dim)
        f = self.proj(f)
        return f, f


def build_wrist_encoder(c) -> nn.Module | None:
    """The wrist ResNet-18 of a latent-flow config (``wrist``, ``wrist_weights``, ...), or None."""
    if not c.wrist:
        return None
    from colaflow.modules.resnet import ResNet18Encoder

    return ResNet18Encoder(c.wrist_weights, c.wrist_group_norm, c.wrist_feature_dim)


def build_latent_flow(c, sm: ShapeMeta, normalizer: MinMaxNormalizer | None = None) -> tuple[nn.Module, ConsistencyFlow]:
    """Point-cloud conditioner and the consistency flow over the K latent tokens.

    Shared by CoLA-Flow and VQ-Flow (same option names): the geometry-aware encoder feeds the
    local then center FiLM stages; with ``pcd_encoder: dp3`` the DP3 feature feeds both.
    ``normalize_point_cloud`` takes the cloud's bounds from ``normalizer`` (key ``point_cloud``).
    """
    cloud_range = None
    if c.normalize_point_cloud:
        if normalizer is None or keys.POINT_CLOUD not in normalizer.keys:
            raise ValueError("normalize_point_cloud needs the point cloud's statistics in the normaliser; "
                             "fit them on the dataset (the main recipe does) or set normalize_point_cloud=false")
        cloud_range = normalizer.stats(keys.POINT_CLOUD)
    if c.pcd_encoder == "geometry":
        pcd_encoder = PointCloudEncoder(sm.n_obs_steps, c.local_dim, c.center_dim, c.pcd_channels, c.pcd_blocks,
                                        cloud_range=cloud_range, center_aware=c.local_center_aware)
        center_dim = c.center_dim
    else:
        pcd_encoder = DP3Conditioner(sm.n_obs_steps, c.local_dim)
        center_dim = c.local_dim
    cond_dims = {"local": c.local_dim, "center": center_dim, "state": sm.n_obs_steps * sm.agent_pos_dim}
    velocity = LatentVelocityNet(c.latent_dim, c.n_segments, cond_dims, c.vel_hidden_dim, c.vel_blocks,
                                 c.time_dim, c.film_hidden, c.film_zero_init, c.cond_input)
    return pcd_encoder, ConsistencyFlow(velocity, delta=c.delta, alpha=c.alpha, objective=c.objective,
                                        fm_weight=c.fm_weight, sampler=c.sampler)


def latent_flow_obs_stages(method: PolicyMethod, wrist: bool = True, group: bool = True) -> list:
    """Observation stages of a latent-flow method (CoLA-Flow, VQ-Flow): check, state normalisation,
    grouping (FPSGroup, skipped when the batch already holds groups), point-cloud and wrist encoders."""
    from colaflow.transforms.fps_group import FPSGroup

    cfg = method.config
    wrist = wrist and method.wrist_encoder is not None
    obs_keys = [k for k in method.obs_keys if wrist or k != keys.WRIST_IMAGE]
    st: list = [
        ObservationCheck.from_shape_meta(method.shape_meta, obs_keys),
        Normalize(method.normalizer, [keys.AGENT_POS], [keys.AGENT_POS_NORM]),
    ]
    if cfg.pcd_encoder == "geometry":
        st += [FPSGroup(cfg.n_groups, cfg.group_size)] if group else []
        st.append(PointCloudEncode(method.pcd_encoder))
    else:
        st.append(PointCloudEncode(method.pcd_encoder, in_keys=[keys.POINT_CLOUD]))
    if wrist:
        st.append(WristEncode(method.wrist_encoder))
    return st


class ColaFlowMethod(PolicyMethod):
    """CoLA-Flow Policy as a ``PolicyMethod`` (see the module docstring)."""

    name = "colaflow"
    stages = ("latent", "flow")

    def __init__(self, shape_meta: ShapeMeta, normalizer: MinMaxNormalizer, config: ColaFlowConfig | None = None):
        super().__init__(shape_meta, normalizer)
        cfg = config or ColaFlowConfig()
        cfg.validate(shape_meta)
        self.config = cfg
        sm = shape_meta
        self.obs_keys = (keys.AGENT_POS, keys.POINT_CLOUD) + ((keys.WRIST_IMAGE,) if cfg.wrist else ())
        self.latent_shape = (cfg.n_segments, cfg.latent_dim)
        # latent action VAE (+ wrist encoder feeding the decoder's FiLM)
        self.encoder = LatentActionEncoder(sm.action_dim, sm.horizon, cfg.n_segments, cfg.latent_dim,
                                           cfg.enc_embed_dim, cfg.enc_hidden_dim)
        self.decoder = LatentActionDecoder(sm.action_dim, cfg.latent_dim, sm.horizon // cfg.n_segments,
                                           cfg.dec_hidden_dim, cfg.dec_layers,
                                           cond_dim=cfg.wrist_feature_dim if cfg.wrist else None)
        self.wrist_encoder = build_wrist_encoder(cfg)
        self.latent_loss = LatentActionLoss(cfg.beta, cfg.smooth_weight)
        # conditioning and flow
        self.pcd_encoder, self.flow = build_latent_flow(cfg, sm, normalizer)
        self.flow_loss = ConsistencyFlowLoss(self.flow)
        self.standardizer = LatentStandardizer(self.latent_shape, cfg.latent_min_std, cfg.latent_scale == "per_dim")
        self._frozen_vae = False

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any], shape_meta: ShapeMeta, normalizer: MinMaxNormalizer) -> ColaFlowMethod:
        return cls(shape_meta, normalizer, ColaFlowConfig.from_dict(cfg))

    # --- stages (TensorDict modules sharing this method's networks) ---------------------------
    def _vae_modules(self) -> list[nn.Module]:
        return [m for m in (self.encoder, self.decoder, self.wrist_encoder) if m is not None]

    def _obs_stages(self, wrist: bool = True, group: bool = True) -> list:
        return latent_flow_obs_stages(self, wrist, group)

    def frame_transforms(self) -> list:
        """FPSGroup once per dataset frame (exact, deterministic: the same groups as at inference)."""
        from colaflow.transforms.fps_group import FPSGroup

        return [FPSGroup(self.config.n_groups, self.config.group_size)] if self.config.pcd_encoder == "geometry" else []

    def chunk_policy(self, seed: int | None = None, steps: int | None = None) -> TensorDictSequential:
        """Raw observations -> ``action_chunk`` [..., 16, A] (and ``latent``), as a ``TensorDictSequential``.

        ``seed`` (default ``config.seed``) seeds the base noise; ``steps`` (default ``config.sample_steps``)
        is the number of flow evaluations. The stages share this method's networks.
        """
        cfg = self.config
        sampler = ConsistencyFlowSample(self.flow, self.latent_shape, COND_KEYS, self.standardizer,
                                        steps=steps or cfg.sample_steps, seed=cfg.seed if seed is None else seed)
        stages = [
            *self._obs_stages(),
            sampler,
            FiLMDecode(self.decoder, keys.WRIST_FEATURE if cfg.wrist else None),
            Unnormalize(self.normalizer, [keys.ACTION_CHUNK_NORM], [keys.ACTION_CHUNK], ["action"]),
        ]
        return TensorDictSequential(*stages, selected_out_keys=[keys.LATENT, keys.ACTION_CHUNK])

    def _cached_policy(self) -> tuple[TensorDictSequential, ConsistencyFlowSample]:
        # kept out of the module tree so the stages' shared networks are not saved twice
        if "_policy" not in self.__dict__:
            policy = self.chunk_policy()
            sampler = next(m for m in policy.module if isinstance(m, ConsistencyFlowSample))
            self.__dict__["_policy"] = (policy, sampler)
        return self.__dict__["_policy"]

    @torch.no_grad()
    def predict_chunk(self, obs: TensorDictBase, generator: torch.Generator | None = None) -> Tensor:
        """Unnormalised chunk [..., 16, A] for raw observations of batch size [B] or [].

        ``generator`` (optional) supplies the base noise of this call.
        """
        policy, sampler = self._cached_policy()
        with sampler.using(generator):
            return policy(obs).get(keys.ACTION_CHUNK)

    # --- training ---------------------------------------------------------------------------
    def _check_stage(self, stage: str) -> None:
        if stage not in self.stages:
            raise ValueError(f"colaflow has stages {self.stages}, got {stage!r}")

    def _prepare(self, batch: TensorDictBase, stage: str) -> TensorDictBase:
        """Checked batch with the normalised chunk and the stage's features (the frozen ones without grad)."""
        td = batch.copy()
        targets = (keys.ACTION_CHUNK,) + ((keys.ACTION_IS_PAD,) if keys.ACTION_IS_PAD in td.keys() else ())
        ObservationCheck.from_shape_meta(self.shape_meta, targets)(td)
        td.set(keys.ACTION_CHUNK_NORM, self.normalizer.normalize("action", td.get(keys.ACTION_CHUNK)))
        if stage == "latent":
            if self.wrist_encoder is not None:
                ObservationCheck.from_shape_meta(self.shape_meta, (keys.WRIST_IMAGE,))(td)
                td = WristEncode(self.wrist_encoder)(td)
            return td
        # flow: groups from the replay-buffer FPSGroup are used when the batch already has them
        grouped = keys.PCD_GROUPS in td.keys() and keys.PCD_CENTERS in td.keys()
        for st in self._obs_stages(wrist=False, group=not grouped):
            td = st(td)
        return td

    def compute_loss(self, stage: str, batch: TensorDictBase) -> dict[str, Tensor]:
        self._check_stage(stage)
        if stage == "latent":
            td = LatentEncode(self.encoder)(self._prepare(batch, stage))
            mean, std = td.get(keys.LATENT_MEAN), td.get(keys.LATENT_STD)
            z = reparameterize(mean, std)
            wrist = td.get(keys.WRIST_FEATURE) if self.wrist_encoder is not None else None
            pred = self.decoder(z, wrist)
            terms = self.latent_loss(pred, td.get(keys.ACTION_CHUNK_NORM), mean, std, td.get(keys.ACTION_IS_PAD, None))
        else:
            if not bool(self.standardizer.fitted):
                raise RuntimeError(
                    "colaflow: the flow stage needs the latent statistics; call begin_stage('flow', batches) first "
                    "(it freezes the VAE and fits them)"
                )
            td = self._prepare(batch, stage)
            with torch.no_grad():
                target = self.standardizer.scale(self.encoder(td.get(keys.ACTION_CHUNK_NORM))[0])
            terms = self.flow_loss(target, gather_conditions(td, COND_KEYS))
        return dict(terms.items())

    @torch.no_grad()
    def validation_metrics(self, stage: str, batch: TensorDictBase) -> dict[str, float]:
        """Held-out metrics on normalised actions (padded steps excluded).

        ``latent``: ``recon_mse`` of decoding the posterior mean. ``flow``: ``chunk_mse`` of the
        one-step sampled chunk against the demonstrated one (a multimodal task keeps this above 0).
        """
        self._check_stage(stage)
        target = self.normalizer.normalize("action", batch.get(keys.ACTION_CHUNK))
        keep = ~batch.get(keys.ACTION_IS_PAD) if keys.ACTION_IS_PAD in batch.keys() else torch.ones(target.shape[:-1], dtype=torch.bool)
        if stage == "latent":
            td = self._prepare(batch, stage)
            mean = self.encoder(td.get(keys.ACTION_CHUNK_NORM))[0]
            wrist = td.get(keys.WRIST_FEATURE) if self.wrist_encoder is not None else None
            pred = self.decoder(mean, wrist)
            return {"recon_mse": float((pred - target).square()[keep].mean())}
        obs = batch.exclude(keys.ACTION_CHUNK, keys.ACTION_IS_PAD)
        pred = self.normalizer.normalize("action", self.predict_chunk(obs, generator=torch.Generator().manual_seed(0)))
        return {"chunk_mse": float((pred - target).square()[keep].mean())}

    def stage_parameters(self, stage: str) -> Iterator[nn.Parameter]:
        self._check_stage(stage)
        mods = self._vae_modules() if stage == "latent" else [self.pcd_encoder, self.flow]
        for m in mods:
            yield from m.parameters()

    def begin_stage(self, stage: str, batches: Iterable[TensorDictBase]) -> None:
        """``"latent"``: unfreeze the VAE. ``"flow"``: freeze it and fit the latent statistics on ``batches``."""
        self._check_stage(stage)
        self._frozen_vae = stage == "flow"
        for m in self._vae_modules():
            m.requires_grad_(not self._frozen_vae)
        self.train(self.training)
        if stage == "flow":
            self.fit_latent_stats(batches)

    @torch.no_grad()
    def fit_latent_stats(self, batches: Iterable[TensorDictBase]) -> None:
        """Per-dimension mean/std of the posterior means of all chunks in ``batches`` (flow targets' scale)."""
        self.standardizer.fit_stream(
            self.encoder(self.normalizer.normalize("action", batch.get(keys.ACTION_CHUNK)))[0] for batch in batches
        )

    def train(self, mode: bool = True) -> ColaFlowMethod:
        super().train(mode)
        if getattr(self, "_frozen_vae", False):  # a frozen VAE stays in eval mode (e.g. BatchNorm in the wrist encoder)
            for m in self._vae_modules():
                m.eval()
        return self


__all__ = ["ColaFlowConfig", "ColaFlowMethod", "DP3Conditioner"]
