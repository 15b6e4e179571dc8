"""Geometry-aware dual-branch point-cloud encoder (paper §III-C, Fig. 3).

Input: the output of ``FPSGroup`` for each observation frame, ``pcd_groups`` [..., To, G, k, 3]
(neighbour offsets relative to their center) and ``pcd_centers`` [..., To, G, 3].

- Local branch ``f_l``: a residual point-wise (kernel-size-1) Conv1d backbone over each group's k
  offsets, max+mean pooled inside the group, then max+mean pooled over the G groups. Offsets make it translation
  invariant; kernel-size-1 convolutions and pooling make it independent of neighbour order.
- Center branch ``f_c``: a light point-wise MLP over the G center coordinates, max-pooled to a
  compact global context vector.

With ``cloud_range=(lo, hi)`` (the dataset's per-axis bounds of the cloud) the centers are mapped to
[-1, 1] and the offsets scaled by the same per-axis factor before encoding, as DP3 and Flow Policy
normalise their clouds; without it the world-frame metres go in as they are (the original encoder).

Each of the To frames is encoded with shared weights; the per-frame features are concatenated and
projected, giving ``f_l`` [..., local_dim] and ``f_c`` [..., center_dim].
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class PointwiseResBlock(nn.Module):
    """Residual block of two point-wise convolutions (kernel size 1), channels last: ``relu(x + W2 relu(W1 x))``.

    A kernel-size-1 ``Conv1d`` over points is the same map as ``nn.Linear`` on channels-last points;
    ``nn.Linear`` is used because it is several times faster on CPU at these sizes. Normalisation is
    applied after pooling (per group), not per point, which halves the encoder's CPU time.
    """

    def __init__(self, channels: int):
        super().__init__()
        self.body = nn.Sequential(nn.Linear(channels, channels), nn.ReLU(), nn.Linear(channels, channels))
        self.act = nn.ReLU()

    def forward(self, x: Tensor) -> Tensor:
        return self.act(x + self.body(x))


class LocalGroupEncoder(nn.Module):
    """``offsets [M, G, k, 3] -> [M, out_dim]``: residual point-wise conv per group, max+mean over k, then over G.

    The branch is translation invariant: it says what shapes the scene holds, not where.
    """

    def __init__(self, out_dim: int = 128, channels: int = 64, n_blocks: int = 1):
        super().__init__()
        self.stem = nn.Sequential(nn.Linear(3, channels), nn.ReLU())
        self.blocks = nn.Sequential(*[PointwiseResBlock(channels) for _ in range(n_blocks)])
        self.group_proj = nn.Sequential(nn.LayerNorm(2 * channels), nn.Linear(2 * channels, out_dim), nn.ReLU())
        self.out = nn.Sequential(nn.Linear(2 * out_dim, out_dim), nn.LayerNorm(out_dim))

    def forward(self, offsets: Tensor) -> Tensor:
        x = self.blocks(self.stem(offsets))  # [M, G, k, C]
        x = self.group_proj(torch.cat([x.amax(-2), x.mean(-2)], dim=-1))  # max+mean over the k points
        return self.out(torch.cat([x.amax(-2), x.mean(-2)], dim=-1))  # max+mean over the G groups


class CenterEncoder(nn.Module):
    """``centers [M, G, in_dim] -> [M, out_dim]``: point-wise MLP over each center's coordinates, max-pooled over G."""

    def __init__(self, out_dim: int = 64, hidden: int = 64, in_dim: int = 3):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, out_dim))
        self.norm = nn.LayerNorm(out_dim)

    def forward(self, centers: Tensor) -> Tensor:
        return self.norm(self.mlp(centers).amax(1))


class PointCloudEncoder(nn.Module):
    """``forward(groups [..., To, G, k, 3], centers [..., To, G, 3]) -> (f_l, f_c)``.

    ``f_l`` is ``[..., local_dim]``, ``f_c`` ``[..., center_dim]``.

    Args:
        n_obs_steps: number of history frames To (features of all frames are concatenated, then projected).
        local_dim, center_dim: output sizes of the two branches.
        channels: width of the local residual point-wise backbone; n_blocks: its residual blocks.
        center_hidden: hidden width of the center MLP.
        cloud_range: optional per-axis ``(lo [3], hi [3])`` bounds; maps the cloud to [-1, 1] per axis.
    """

    def __init__(self, n_obs_steps: int, local_dim: int = 128, center_dim: int = 64, channels: int = 64,
                 n_blocks: int = 1, center_hidden: int = 64, cloud_range: tuple[Tensor, Tensor] | None = None):
        super().__init__()
        if n_obs_steps < 1:
            raise ValueError(f"n_obs_steps must be >= 1, got {n_obs_steps}")
        self.n_obs_steps = n_obs_steps
        self.local_dim, self.center_dim = local_dim, center_dim
        self.local = LocalGroupEncoder(local_dim, channels, n_blocks)
        self.center = CenterEncoder(center_dim, center_hidden, 3)
        self.local_proj = nn.Linear(n_obs_steps * local_dim, local_dim) if n_obs_steps > 1 else nn.Identity()
        self.center_proj = nn.Linear(n_obs_steps * center_dim, center_dim) if n_obs_steps > 1 else nn.Identity()
        self.normalize = cloud_range is not None
        if self.normalize:
            lo, hi = (torch.as_tensor(b, dtype=torch.float32).reshape(3) for b in cloud_range)
            self.register_buffer("cloud_mid", (lo + hi) / 2)
            self.register_buffer("cloud_scale", 2.0 / (hi - lo).clamp(min=1e-6))

    def forward(self, groups: Tensor, centers: Tensor) -> tuple[Tensor, Tensor]:
        if groups.dim() < 4 or groups.shape[-1] != 3 or centers.shape[-1] != 3:
            raise ValueError(
                f"expected groups [..., To, G, k, 3] and centers [..., To, G, 3], got {tuple(groups.shape)}, "
                f"{tuple(centers.shape)}"
            )
        lead = groups.shape[:-4]
        to, g, k = groups.shape[-4:-1]
        if to != self.n_obs_steps or centers.shape[-3:-1] != (to, g):
            raise ValueError(
                f"expected {self.n_obs_steps} frames of G groups: groups {tuple(groups.shape)}, "
                f"centers {tuple(centers.shape)}"
            )
        if self.normalize:
            groups, centers = groups * self.cloud_scale, (centers - self.cloud_mid) * self.cloud_scale
        f_l = self.local(groups.reshape(-1, g, k, 3))  # [M*To, local_dim]
        f_c = self.center(centers.reshape(-1, g, centers.shape[-1]))
        f_l = self.local_proj(f_l.reshape(*lead, to * self.local_dim))
        f_c = self.center_proj(f_c.reshape(*lead, to * self.center_dim))
        return f_l, f_c
