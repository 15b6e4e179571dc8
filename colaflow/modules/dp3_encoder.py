"""DP3's compact point-cloud encoder and its point + state observation encoder (Ze et al. 2024).

``DP3Encoder``: a shared per-point MLP 3 -> 64 -> 128 -> 256 (LayerNorm + ReLU after each
layer), max-pool over points, then a projection to ``out_channels`` (DP3 default 64) with a final
LayerNorm. ``PointStateEncoder`` adds DP3's state MLP (``agent_pos`` -> 64 -> 64, ReLU) and
concatenates both features; it accepts any point encoder exposing ``out_dim`` (also iDP3's).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn


def _check_points(point_cloud: Tensor) -> None:
    if point_cloud.dim() != 3 or point_cloud.shape[-1] != 3:
        raise ValueError(f"point_cloud must be [B, N, 3] xyz, got {tuple(point_cloud.shape)}")


class DP3Encoder(nn.Module):
    """DP3 point encoder: ``forward(point_cloud [B, N, 3]) -> [B, out_dim]``.

    Args:
        out_channels: feature size after the projection (DP3: 64).
        hidden: widths of the per-point MLP (DP3: 64, 128, 256).
        use_layernorm: LayerNorm after each hidden layer (DP3: True).
        final_norm: ``"layernorm"`` (DP3) or ``"none"`` after the projection.
    """

    def __init__(self, out_channels: int = 64, hidden: Sequence[int] = (64, 128, 256),
                 use_layernorm: bool = True, final_norm: str = "layernorm"):
        super().__init__()
        if final_norm not in ("layernorm", "none"):
            raise ValueError(f"final_norm must be 'layernorm' or 'none', got {final_norm!r}")
        layers: list[nn.Module] = []
        width = 3
        for h in hidden:
            layers += [nn.Linear(width, h), nn.LayerNorm(h) if use_layernorm else nn.Identity(), nn.ReLU()]
            width = h
        self.mlp = nn.Sequential(*layers)
        proj: list[nn.Module] = [nn.Linear(width, out_channels)]
        if final_norm == "layernorm":
            proj.append(nn.LayerNorm(out_channels))
        self.projection = nn.Sequential(*proj)
        self.out_dim = out_channels

    def forward(self, point_cloud: Tensor) -> Tensor:
        _check_points(point_cloud)
        return self.projection(self.mlp(point_cloud).amax(dim=1))


class StateMLP(nn.Sequential):
    """DP3's state MLP: Linear/ReLU layers, the last one linear (sizes (64, 64) by default)."""

    def __init__(self, state_dim: int, sizes: Sequence[int] = (64, 64)):
        if not sizes:
            raise ValueError("state MLP sizes must not be empty")
        layers: list[nn.Module] = []
        width = state_dim
        for i, h in enumerate(sizes):
            layers.append(nn.Linear(width, h))
            if i < len(sizes) - 1:
                layers.append(nn.ReLU())
            width = h
        super().__init__(*layers)
        self.out_dim = int(sizes[-1])


class PointStateEncoder(nn.Module):
    """Concatenate a point-cloud feature and DP3's state feature per observation step.

    ``forward(point_cloud [B, N, 3], agent_pos [B, S]) -> [B, point.out_dim + state_out]``.
    """

    def __init__(self, point_encoder: nn.Module, state_dim: int, state_mlp: Sequence[int] = (64, 64)):
        super().__init__()
        self.point_encoder = point_encoder
        self.state_mlp = StateMLP(state_dim, state_mlp)
        self.out_dim = int(point_encoder.out_dim) + self.state_mlp.out_dim

    def forward(self, point_cloud: Tensor, agent_pos: Tensor) -> Tensor:
        return torch.cat([self.point_encoder(point_cloud), self.state_mlp(agent_pos)], dim=-1)
