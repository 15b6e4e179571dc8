"""DP3 (Ze et al. 2024): 3D diffusion policy on raw action chunks.

Observation history (``point_cloud``, ``agent_pos``; To frames) -> per-frame point + state feature
(DP3's compact point MLP plus its state MLP) -> concatenated into a global condition -> conditional
1D UNet denoiser over the normalised chunk -> DDPM training (sample prediction) and 10-step DDIM
sampling. The network and its training are ``PointDiffusionMethod``'s (shared with iDP3).
"""

from __future__ import annotations

from dataclasses import dataclass

from colaflow.modules.normalizer import MinMaxNormalizer
from colaflow.policies.base import ShapeMeta
from colaflow.policies.chunk_denoiser import PointDiffusionConfig, PointDiffusionMethod


@dataclass(frozen=True)
class DP3Config(PointDiffusionConfig):
    """Options of ``dp3``; defaults are DP3's paper/code defaults (``encoder: idp3`` swaps in iDP3's encoder)."""


class DP3Method(PointDiffusionMethod):
    """DP3: point-cloud-conditioned diffusion over the raw action chunk (one stage)."""

    id = "dp3"
    config_class = DP3Config

    def __init__(self, shape_meta: ShapeMeta, normalizer: MinMaxNormalizer, config: DP3Config | None = None):
        super().__init__(shape_meta, normalizer, config or DP3Config())
