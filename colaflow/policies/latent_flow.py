"""Shared base of the latent-flow methods (CoLA-Flow, VQ-Flow): an action autoencoder, then a
consistency flow generating its (unit-scaled) latents from point-cloud and state features.

Stage ``latent`` trains the autoencoder (the subclass's ``vae_modules``, wrist encoder included).
Stage ``flow`` freezes it, fits the per-dimension mean/std of the latent targets of all training
chunks (``LatentStandardizer``) and trains the point-cloud conditioner and the flow. The chunk
policy is ``ObservationCheck -> Normalize -> FPSGroup -> PointCloudEncode [-> WristEncode] ->
ConsistencyFlowSample [-> latent_post_stages] -> FiLMDecode -> Unnormalize`` (docs/architecture.md,
"Pipeline"). Both methods read the conditioning and flow options of ``LatentFlowConfig``.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torch import Tensor, nn

from colaflow import keys
from colaflow.modules.consistency_flow import ConsistencyFlow
from colaflow.modules.latent_vae import LatentStandardizer
from colaflow.modules.mean_flow import MeanFlowObjective
from colaflow.modules.normalizer import MinMaxNormalizer
from colaflow.modules.pointcloud_encoder import PointCloudEncoder
from colaflow.modules.velocity_net import LatentVelocityNet
from colaflow.objectives.consistency_flow_loss import ConsistencyFlowLoss
from colaflow.objectives.dispersive_loss import DispersiveLoss
from colaflow.objectives.loss_module import loss_input
from colaflow.policies.base import PolicyMethod, ShapeMeta
from colaflow.runtime.chunk_select import ChunkSelect
from colaflow.runtime.inference_config import SAMPLING_SETTINGS, SamplingConfig, check_settings
from colaflow.runtime.stages import (
    Beside,
    ConsistencyFlowSample,
    FiLMDecode,
    Normalize,
    ObservationCheck,
    PointCloudEncode,
    Unnormalize,
    WristEncode,
    gather_conditions,
)

COND_KEYS = {"local": keys.LOCAL_FEATURE, "center": keys.CENTER_FEATURE, "state": keys.AGENT_POS_NORM}
DISPERSED = ("local", "center")  # the learned condition embeddings the dispersive loss spreads (state is data)


@dataclass
class LatentFlowConfig(SamplingConfig):
    """Options shared by the latent-flow methods: latent shape, decoder, wrist, conditioning, flow and sampling
    (``SamplingConfig``'s fields). The defaults are the shipped default method's; four of them depart from the
    paper's design, which ``latent_flow/paper.yaml`` restores (docs/architecture.md, "Flow defaults")."""

    n_segments: int = 4  # K; segment length c = horizon / K (paper: 16 = 4 x 4)
    latent_dim: int = 16  # Dz per segment (ours)
    dec_hidden_dim: int = 256
    dec_layers: int = 2
    # wrist camera (decoder FiLM only)
    wrist: bool = True
    wrist_weights: str | None = "imagenet"  # "imagenet" (if cached locally), a local file, or None
    wrist_group_norm: bool = True
    wrist_feature_dim: int = 64
    wrist_channels_last: bool = True  # NHWC convolutions (faster on CPUs); false: NCHW, equal to float rounding
    wrist_thread: bool = False  # inference: the wrist encoder on a second thread beside the cloud and the flow
    # point cloud
    pcd_encoder: str = "geometry"  # "geometry" (ours, paper) | "dp3" (ablation)
    n_groups: int = 32  # FPS centers; 32 x 16 neighbours cover the 512-point cloud once (docs/architecture.md)
    group_size: int = 16
    local_dim: int = 128
    center_dim: int = 64
    pcd_channels: int = 64
    pcd_blocks: int = 1
    normalize_point_cloud: bool = True  # map the cloud to [-1, 1] per axis (dataset bounds), as DP3 does (paper: metres)
    # velocity network (residual token-conv + two-stage FiLM) and flow
    vel_hidden_dim: int = 256  # width
    vel_blocks: int = 3  # residual blocks
    time_dim: int = 64
    film_hidden: int | None = None
    film_zero_init: bool = False  # FiLM heads start at zero, not as the identity (paper: not stated)
    cond_input: bool = True  # also project the conditions into the velocity net's token inputs (paper: no)
    objective: str = "flow_matching"  # flow_matching | consistency (paper) | consistency_2seg | consistency_fm | meanflow
    fm_weight: float = 1.0  # flow-matching term of consistency_fm
    delta: float = 0.01
    alpha: float = 1e-5
    latent_min_std: float = 1e-3  # floor of the fitted per-dimension latent std
    # meanflow (Geng et al. 2025; colaflow/modules/mean_flow.py), the paper's values
    meanflow_fm_fraction: float = 0.75  # share of (tau, s) pairs with s = tau (plain flow matching), in [0, 1]
    meanflow_power: float = 1.0  # p of the adaptive loss weight 1 / (||err||^2 + c)^p, >= 0 (0: plain MSE)
    meanflow_c: float = 1e-3  # c of that weight, > 0
    meanflow_time_mu: float = -0.4  # logit-normal times: location
    meanflow_time_sigma: float = 1.0  # logit-normal times: scale, > 0
    # MP1's dispersive loss on the flow's point-cloud condition embeddings (local, center); 0: off
    dispersive_weight: float = 0.0  # lambda, >= 0
    dispersive_temperature: float = 0.5  # tau, > 0
    # gripper switches of the action autoencoder (docs/methods.md); the gripper's action dims come from the
    # dataset (ShapeMeta.gripper_dims); where it names none (Adroit) both are a no-op
    gripper_weight: float = 1.0  # >= 0: weight of each gripper entry's reconstruction error (1: as an arm entry)
    gripper_head: bool = False  # decode the gripper by a binary head (BCE, weighted by gripper_weight), emit -1 / +1
    seed: int | None = None  # noise seed of the chunk policy (None: global RNG)

    def mean_flow(self) -> MeanFlowObjective:
        """MeanFlow's settings (``meanflow_*``), checked."""
        return MeanFlowObjective(self.meanflow_fm_fraction, self.meanflow_power, self.meanflow_c,
                                 self.meanflow_time_mu, self.meanflow_time_sigma)

    def validate_flow(self, name: str) -> None:
        """Raise ``ValueError`` for an unknown objective or a sampling setting out of range (``check_settings``;
        ``name``: the method)."""
        if self.objective not in ConsistencyFlow.OBJECTIVES:
            raise ValueError(f"{name}: objective must be one of {ConsistencyFlow.OBJECTIVES}, got {self.objective!r}")
        try:
            self.mean_flow()
        except ValueError as e:
            raise ValueError(f"{name}: {e}") from None
        if not self.dispersive_weight >= 0:
            raise ValueError(f"{name}: dispersive_weight must be >= 0 (0: off), got {self.dispersive_weight}")
        if not self.dispersive_temperature > 0:
            raise ValueError(f"{name}: dispersive_temperature must be > 0, got {self.dispersive_temperature}")
        check_settings({k: getattr(self, k) for k in SAMPLING_SETTINGS}, prefix=f"{name}: ")
        if not self.gripper_weight >= 0:
            raise ValueError(f"{name}: gripper_weight must be >= 0 (a loss weight), got {self.gripper_weight}")
        if not isinstance(self.gripper_head, bool):
            raise ValueError(f"{name}: gripper_head must be true or false, got {self.gripper_head!r}")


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

    return ResNet18Encoder(c.wrist_weights, c.wrist_group_norm, c.wrist_feature_dim,
                           channels_last=getattr(c, "wrist_channels_last", False))


def gripper_options(c, sm: ShapeMeta, name: str) -> tuple[tuple[int, ...], dict]:
    """(the decoder's binary dims, the reconstruction loss's gripper kwargs) of the gripper switches.

    At their defaults both are empty, so the autoencoder is built exactly as without the switches. Asked
    for on a dataset that names no gripper dims (``sm.gripper_dims`` empty: Adroit's hand, or a dataset
    collected without the entry on a task whose suite has none) they are a no-op, said in one line.
    """
    asked = c.gripper_weight != 1.0 or c.gripper_head
    if not asked:
        return (), {}
    if not sm.gripper_dims:
        print(f"{name}: gripper_weight={c.gripper_weight} gripper_head={c.gripper_head} change nothing: the dataset "
              "names no gripper action dims (its meta has no gripper_dims, e.g. Adroit's hand)", flush=True)
        return (), {}
    dims = tuple(sm.gripper_dims)
    return (dims if c.gripper_head else ()), {"gripper_dims": dims, "gripper_weight": float(c.gripper_weight),
                                              "gripper_head": bool(c.gripper_head)}


def gripper_targets(td: TensorDictBase, logits: Tensor | None, dims: tuple[int, ...]) -> TensorDictBase:
    """Add the gripper head's ``gripper_logits`` and its target ``gripper_closed`` (the demo's normalised
    command above the middle of the demos' range: for MetaWorld's two-level commands, closed) to ``td``."""
    if logits is not None:
        td.set(keys.GRIPPER_LOGITS, logits)
        td.set(keys.GRIPPER_CLOSED, td.get(keys.ACTION_CHUNK_NORM)[..., list(dims)] > 0)
    return td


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
                                        cloud_range=cloud_range)
        center_dim = c.center_dim
    else:
        pcd_encoder = DP3Conditioner(sm.n_obs_steps, c.local_dim)
        center_dim = c.local_dim
    cond_dims = {"local": c.local_dim, "center": center_dim, "state": sm.n_obs_steps * sm.agent_pos_dim}
    mean_flow = c.objective == "meanflow"  # the net gets a second time input, s - tau
    velocity = LatentVelocityNet(c.latent_dim, c.n_segments, cond_dims, c.vel_hidden_dim, c.vel_blocks,
                                 c.time_dim, c.film_hidden, c.film_zero_init, c.cond_input, interval_time=mean_flow)
    return pcd_encoder, ConsistencyFlow(velocity, delta=c.delta, alpha=c.alpha, objective=c.objective,
                                        fm_weight=c.fm_weight, sampler=c.sampler,
                                        mean_flow=c.mean_flow() if mean_flow else None)


class LatentFlowMethod(PolicyMethod):
    """Two stages, ``latent`` then ``flow`` (see the module docstring).

    A subclass builds its autoencoder in ``build_autoencoder`` (run first, so the networks draw
    their initial weights in one order) and says which latent the flow learns (``latent_targets``).
    """

    stages = ("latent", "flow")
    config: LatentFlowConfig

    def __init__(self, shape_meta: ShapeMeta, normalizer: MinMaxNormalizer, config: LatentFlowConfig):
        super().__init__(shape_meta, normalizer, config)
        c = config
        self.obs_keys = (keys.AGENT_POS, keys.POINT_CLOUD) + ((keys.WRIST_IMAGE,) if c.wrist else ())
        self.latent_shape = (c.n_segments, c.latent_dim)
        self.build_autoencoder()
        self.wrist_encoder = build_wrist_encoder(c)
        self.pcd_encoder, self.flow = build_latent_flow(c, shape_meta, normalizer)
        self.flow_loss = ConsistencyFlowLoss(self.flow)
        self.dispersive_loss = (DispersiveLoss(c.dispersive_weight, c.dispersive_temperature, DISPERSED)
                                if c.dispersive_weight > 0 else None)
        self.standardizer = LatentStandardizer(self.latent_shape, c.latent_min_std)

    # --- what a subclass provides -------------------------------------------------------------
    def build_autoencoder(self) -> None:
        """Create the autoencoder's networks (``self.encoder``, ``self.decoder``, ...)."""
        raise NotImplementedError

    def autoencoder_modules(self) -> list[nn.Module]:
        """The networks of stage ``latent`` other than the wrist encoder."""
        raise NotImplementedError

    def latent_targets(self, chunk_norm: Tensor) -> Tensor:
        """Normalised chunk [B, L, A] -> the latent [B, K, Dz] the flow learns to generate."""
        raise NotImplementedError

    def latent_post_stages(self) -> list:
        """Chunk-policy stages between the flow sample and the decoder (e.g. VQ-Flow's codebook snap)."""
        return []

    # --- stages -------------------------------------------------------------------------------
    def vae_modules(self) -> list[nn.Module]:
        return [m for m in (*self.autoencoder_modules(), self.wrist_encoder) if m is not None]

    def _obs_stages(self, wrist: bool = True, group: bool = True) -> list:
        """Observation stages: check, state normalisation, grouping (FPSGroup, skipped when the batch
        already holds groups), point-cloud and wrist encoders."""
        from colaflow.transforms.fps_group import FPSGroup

        c = self.config
        wrist = wrist and self.wrist_encoder is not None
        obs_keys = [k for k in self.obs_keys if wrist or k != keys.WRIST_IMAGE]
        st: list = [
            ObservationCheck.from_shape_meta(self.shape_meta, obs_keys),
            Normalize(self.normalizer, [keys.AGENT_POS], [keys.AGENT_POS_NORM]),
        ]
        if c.pcd_encoder == "geometry":
            st += [FPSGroup(c.n_groups, c.group_size)] if group else []
            st.append(PointCloudEncode(self.pcd_encoder, in_keys=(keys.PCD_GROUPS, keys.PCD_CENTERS)))
        else:
            st.append(PointCloudEncode(self.pcd_encoder, in_keys=[keys.POINT_CLOUD]))
        if wrist:
            st.append(WristEncode(self.wrist_encoder))
        return st

    def chunk_policy(self, seed: int | None = None, sample_steps: int | None = None) -> TensorDictSequential:
        """Raw observations -> ``action_chunk`` [..., 16, A] (and ``latent``), as a ``TensorDictSequential``.

        ``seed`` (default ``config.seed``) seeds the base noise; ``sample_steps`` (default ``config.sample_steps``)
        is the number of flow evaluations. With ``config.candidates > 1`` the sampler and decoder run in a
        ``ChunkSelect`` stage (``config.select``). The stages share this method's networks.
        """
        c = self.config
        sampler = ConsistencyFlowSample(self.flow, self.latent_shape, COND_KEYS, self.standardizer,
                                        sample_steps=sample_steps or c.sample_steps,
                                        seed=c.seed if seed is None else seed,
                                        noise_scale=c.noise_scale)
        decode = FiLMDecode(self.decoder, keys.WRIST_FEATURE if c.wrist else None)
        generate = [sampler, *self.latent_post_stages(), decode]
        if c.candidates > 1:
            generate = [ChunkSelect(TensorDictSequential(*generate), c.candidates, self.normalizer,
                                    c.coherence_decay, *ChunkSelect.SELECTS[c.select])]
        stages = [*self._obs_stages(), *generate]
        if c.wrist_thread and self.wrist_encoder is not None:  # the same stages, the wrist encoder beside
            wrist_at = next(i for i, m in enumerate(stages) if isinstance(m, WristEncode))
            wrist = stages.pop(wrist_at)
            rest = stages[2:-1] if c.candidates == 1 else stages[2:wrist_at]  # after the check and normalisation
            stages = [*stages[:2], Beside(wrist, rest), *stages[2 + len(rest):]]
        stages.append(Unnormalize(self.normalizer, [keys.ACTION_CHUNK_NORM], [keys.ACTION_CHUNK], [keys.ACTION]))
        return TensorDictSequential(*stages, selected_out_keys=[keys.LATENT, keys.ACTION_CHUNK])

    def _cached_policy(self) -> tuple[TensorDictSequential, ConsistencyFlowSample]:
        # kept out of the module tree so the stages' shared networks are not saved twice
        if "_policy" not in self.__dict__:
            policy = self.chunk_policy()
            sampler = next(m for m in policy.modules() if isinstance(m, ConsistencyFlowSample))
            self.__dict__["_policy"] = (policy, sampler)
        return self.__dict__["_policy"]

    @torch.no_grad()
    def predict_chunk(self, obs: TensorDictBase, generator: torch.Generator | None = None) -> Tensor:
        """Unnormalised chunk [..., 16, A] for raw observations of batch size [B] or [] (not modified).

        ``generator`` (optional) supplies the base noise of this call.
        """
        policy, sampler = self._cached_policy()
        with sampler.using(generator):
            return policy(obs.copy()).get(keys.ACTION_CHUNK)

    def statistics_names(self) -> tuple[str, ...]:
        return ("normalizer", "standardizer")

    # --- training -----------------------------------------------------------------------------
    def normalized_chunk(self, batch: TensorDictBase) -> Tensor:
        return self.normalizer.normalize(keys.ACTION, batch.get(keys.ACTION_CHUNK).float())

    def _prepare(self, batch: TensorDictBase, stage: str) -> TensorDictBase:
        """Checked batch with the normalised chunk and the stage's features (the frozen ones without grad)."""
        td = batch.copy()
        targets = (keys.ACTION_CHUNK,) + ((keys.ACTION_IS_PAD,) if keys.ACTION_IS_PAD in td.keys() else ())
        ObservationCheck.from_shape_meta(self.shape_meta, targets)(td)
        td.set(keys.ACTION_CHUNK_NORM, self.normalized_chunk(td))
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

    def flow_loss_terms(self, batch: TensorDictBase) -> dict[str, Tensor]:
        """Consistency-FM terms of stage ``flow``: the frozen autoencoder's unit-scaled latents are the targets."""
        if not bool(self.standardizer.fitted):
            raise RuntimeError(
                f"{self.id}: the flow stage needs the latent statistics; call begin_stage('flow', batches) first "
                "(it freezes the autoencoder and fits them), or load a checkpoint that has them"
            )
        td = self._prepare(batch, "flow")
        with torch.no_grad():
            target = self.standardizer.scale(self.latent_targets(td.get(keys.ACTION_CHUNK_NORM)))
        inputs = loss_input(target, gather_conditions(td, COND_KEYS))
        terms = dict(self.flow_loss(inputs).items())
        if self.dispersive_loss is not None:
            terms.update(self.dispersive_loss(inputs).items())
        return terms

    def stage_parameters(self, stage: str) -> Iterator[nn.Parameter]:
        self.check_stage(stage)
        mods = self.vae_modules() if stage == "latent" else [self.pcd_encoder, self.flow]
        for m in mods:
            yield from m.parameters()

    def begin_stage(self, stage: str, batches: Iterable[TensorDictBase]) -> None:
        """``latent``: the autoencoder trains. ``flow``: freeze it and fit the latent statistics on ``batches``."""
        self.check_stage(stage)
        self.freeze(self.vae_modules() if stage == "flow" else [])
        if stage == "flow":
            self.fit_latent_stats(batches)

    @torch.no_grad()
    def fit_latent_stats(self, batches: Iterable[TensorDictBase]) -> None:
        """Per-dimension mean/std of the latent targets of all chunks in ``batches`` (the flow targets' scale)."""
        self.standardizer.fit_stream(self.latent_targets(self.normalized_chunk(batch)) for batch in batches)


__all__ = ["COND_KEYS", "DP3Conditioner", "LatentFlowConfig", "LatentFlowMethod", "build_latent_flow",
           "build_wrist_encoder", "gripper_options", "gripper_targets"]
