"""iDP3's multi-stage point encoder (Ze et al. 2024, "Generalizable Humanoid Manipulation with 3D
Diffusion Policies").

A 1x1 conv lifts xyz to ``h_dim``; each of ``num_layers`` stages applies a 1x1 conv, then
concatenates every point's feature with the stage's max-pooled global feature and fuses them
with another 1x1 conv. The outputs of all stages are concatenated, projected to
``out_channels`` and max-pooled over points. iDP3 defaults: ``h_dim=128, out_channels=128,
num_layers=4``, ReLU; no LayerNorm inside (iDP3's config flag is unused by this encoder).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class IDP3Encoder(nn.Module):
    """``forward(point_cloud [B, N, 3]) -> [B, out_dim]``."""

    def __init__(self, h_dim: int = 128, out_channels: int = 128, num_layers: int = 4):
        super().__init__()
        if num_layers < 1:
            raise ValueError(f"num_layers must be >= 1, got {num_layers}")
        self.conv_in = nn.Conv1d(3, h_dim, 1)
        self.local = nn.ModuleList(nn.Conv1d(h_dim, h_dim, 1) for _ in range(num_layers))
        self.fuse = nn.ModuleList(nn.Conv1d(2 * h_dim, h_dim, 1) for _ in range(num_layers))
        self.conv_out = nn.Conv1d(h_dim * num_layers, out_channels, 1)
        self.act = nn.ReLU()
        self.out_dim = out_channels

    def forward(self, point_cloud: Tensor) -> Tensor:
        if point_cloud.dim() != 3 or point_cloud.shape[-1] != 3:
            raise ValueError(f"point_cloud must be [B, N, 3] xyz, got {tuple(point_cloud.shape)}")
        y = self.act(self.conv_in(point_cloud.transpose(1, 2)))
        stages = []
        for local, fuse in zip(self.local, self.fuse, strict=True):
            y = self.act(local(y))
            pooled = y.amax(dim=-1, keepdim=True).expand_as(y)
            y = self.act(fuse(torch.cat([y, pooled], dim=1)))
            stages.append(y)
        return self.conv_out(torch.cat(stages, dim=1)).amax(dim=-1)
