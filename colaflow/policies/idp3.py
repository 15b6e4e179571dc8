"""iDP3 (Ze et al. 2024, humanoid): DP3's diffusion policy with iDP3's multi-stage point encoder.

The same network and training as DP3 (``PointDiffusionMethod``) with iDP3's defaults: the
multi-stage encoder (128-d), UNet widths (256, 512, 1024) and 50 DDPM training steps.
"""

from __future__ import annotations

from dataclasses import dataclass

from colaflow.modules.normalizer import MinMaxNormalizer
from colaflow.policies.base import ShapeMeta
from colaflow.policies.chunk_denoiser import PointDiffusionConfig, PointDiffusionMethod


@dataclass(frozen=True)
class IDP3Config(PointDiffusionConfig):
    """Options of ``idp3``; defaults are iDP3's paper/code defaults."""

    encoder: str = "idp3"
    encoder_out: int = 128
    down_dims: tuple[int, ...] = (256, 512, 1024)
    num_train_timesteps: int = 50


class IDP3Method(PointDiffusionMethod):
    """iDP3: point-cloud-conditioned diffusion over the raw action chunk (one stage)."""

    id = "idp3"
    config_class = IDP3Config

    def __init__(self, shape_meta: ShapeMeta, normalizer: MinMaxNormalizer, config: IDP3Config | None = None):
        super().__init__(shape_meta, normalizer, config or IDP3Config())
