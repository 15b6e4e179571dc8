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

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import Tensor, nn

from colaflow import keys
from colaflow.modules.latent_vae import LatentActionDecoder, LatentActionEncoder, reparameterize
from colaflow.modules.normalizer import MinMaxNormalizer
from colaflow.objectives.latent_action_loss import LatentActionLoss
from colaflow.policies.base import ShapeMeta
from colaflow.policies.latent_flow import LatentFlowConfig, LatentFlowMethod, gripper_options, gripper_targets
from colaflow.runtime.stages import LatentEncode


@dataclass
class ColaFlowConfig(LatentFlowConfig):
    """Hyper-parameters of CoLA-Flow: the shared latent-flow options plus the GRU VAE's (docs/methods.md;
    paper values where it gives them, ours otherwise)."""

    enc_embed_dim: int = 128
    enc_hidden_dim: int = 128  # GRU hidden size
    beta: float = 1e-3  # KL weight (ours)
    smooth_weight: float = 1e-2  # lambda, smoothness weight (ours)

    def validate(self, shape_meta: ShapeMeta) -> None:
        """Raise ``ValueError`` naming the first out-of-range value and why it is wrong."""
        positive = ("n_segments", "latent_dim", "enc_embed_dim", "enc_hidden_dim", "dec_hidden_dim", "dec_layers",
                    "wrist_feature_dim", "n_groups", "group_size", "local_dim", "center_dim", "pcd_channels",
                    "pcd_blocks", "vel_hidden_dim", "vel_blocks", "time_dim")
        for name in positive:
            if int(getattr(self, name)) < 1:
                raise ValueError(f"colaflow: {name} must be >= 1, got {getattr(self, name)}")
        if shape_meta.horizon % self.n_segments:
            raise ValueError(
                f"colaflow: n_segments={self.n_segments} must divide the chunk horizon {shape_meta.horizon} "
                "(each latent code decodes c = horizon / K steps)"
            )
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
        self.validate_flow("colaflow")


class ColaFlowMethod(LatentFlowMethod):
    """CoLA-Flow Policy (see the module docstring): stage ``latent`` trains the GRU VAE (recon + beta KL +
    lambda smoothness), stage ``flow`` the consistency flow over its standardised posterior means."""

    id = "colaflow"
    config_class = ColaFlowConfig

    def __init__(self, shape_meta: ShapeMeta, normalizer: MinMaxNormalizer, config: ColaFlowConfig | None = None):
        config = config or ColaFlowConfig()
        config.validate(shape_meta)
        super().__init__(shape_meta, normalizer, config)

    def build_autoencoder(self) -> None:
        c, sm = self.config, self.shape_meta
        self.encoder = LatentActionEncoder(sm.action_dim, sm.horizon, c.n_segments, c.latent_dim,
                                           c.enc_embed_dim, c.enc_hidden_dim)
        binary_dims, gripper = gripper_options(c, sm, self.id)
        self.decoder = LatentActionDecoder(sm.action_dim, c.latent_dim, sm.horizon // c.n_segments,
                                           c.dec_hidden_dim, c.dec_layers,
                                           cond_dim=c.wrist_feature_dim if c.wrist else None, binary_dims=binary_dims)
        self.latent_loss = LatentActionLoss(c.beta, c.smooth_weight, **gripper)

    def autoencoder_modules(self) -> list[nn.Module]:
        return [self.encoder, self.decoder]

    def latent_targets(self, chunk_norm: Tensor) -> Tensor:
        """The posterior means of the chunk's K latent codes."""
        return self.encoder(chunk_norm)[0]

    def frame_transforms(self) -> list:
        """FPSGroup once per dataset frame (exact, deterministic: the same groups as at inference)."""
        from colaflow.transforms.fps_group import FPSGroup

        return [FPSGroup(self.config.n_groups, self.config.group_size)] if self.config.pcd_encoder == "geometry" else []

    def compute_loss(self, stage: str, batch: TensorDictBase) -> dict[str, Tensor]:
        self.check_stage(stage)
        if stage == "flow":
            return self.flow_loss_terms(batch)
        td = LatentEncode(self.encoder)(self._prepare(batch, stage))
        mean, std = td.get(keys.LATENT_MEAN), td.get(keys.LATENT_STD)
        z = reparameterize(mean, std)
        wrist = td.get(keys.WRIST_FEATURE) if self.wrist_encoder is not None else None
        recon, logits = self.decoder.decode(z, wrist)
        td.set(keys.ACTION_CHUNK_RECON, recon)
        return dict(self.latent_loss(gripper_targets(td, logits, self.decoder.binary_dims)).items())

    @torch.no_grad()
    def validation_metrics(self, stage: str, batch: TensorDictBase) -> dict[str, float]:
        """Held-out metrics on normalised actions (padded steps excluded).

        ``latent``: ``recon_mse`` of decoding the posterior mean. ``flow``: ``chunk_mse`` of the
        one-step sampled chunk against the demonstrated one (a multimodal task keeps this above 0). With the
        gripper head, ``gripper_acc``: the fraction of real steps whose -1 / +1 matches the demo's side.
        """
        self.check_stage(stage)
        target = self.normalizer.normalize("action", batch.get(keys.ACTION_CHUNK))
        keep = ~batch.get(keys.ACTION_IS_PAD) if keys.ACTION_IS_PAD in batch.keys() else torch.ones(target.shape[:-1], dtype=torch.bool)
        if stage == "latent":
            td = self._prepare(batch, stage)
            mean = self.encoder(td.get(keys.ACTION_CHUNK_NORM))[0]
            wrist = td.get(keys.WRIST_FEATURE) if self.wrist_encoder is not None else None
            pred = self.decoder(mean, wrist)
            out = {"recon_mse": float((pred - target).square()[keep].mean())}
            if self.decoder.binary_dims:  # the head's -1 / +1 against the demo's side
                dims = list(self.decoder.binary_dims)
                out["gripper_acc"] = float(((pred[..., dims] > 0) == (target[..., dims] > 0))[keep].float().mean())
            return out
        obs = batch.exclude(keys.ACTION_CHUNK, keys.ACTION_IS_PAD)
        pred = self.normalizer.normalize("action", self.predict_chunk(obs, generator=torch.Generator().manual_seed(0)))
        return {"chunk_mse": float((pred - target).square()[keep].mean())}


__all__ = ["ColaFlowConfig", "ColaFlowMethod"]
