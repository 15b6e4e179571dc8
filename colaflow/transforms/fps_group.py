"""Point-cloud grouping for patch encoders: FPS centers + k nearest neighbours as offsets (docs/pointcloud.md).

Pure torch and vectorised over any leading batch dims, so the same transform runs inside an env,
on replay-buffer samples, and as a module of a `TensorDictSequential` policy.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded

from colaflow.transforms.observation import ObservationTransform


def torch_farthest_point_sample(points: torch.Tensor, n: int, start_idx: int = 0) -> torch.Tensor:
    """Indices [B, n] of ``n`` farthest points of each cloud in ``points`` [B, N, 3].

    Exact FPS with a loop over the ``n`` picks (each vectorised over batch and points); deterministic.
    """
    b, num, _ = points.shape
    if n > num:
        raise ValueError(f"cannot pick {n} centers from {num} points")
    idx = torch.empty(b, n, dtype=torch.long, device=points.device)
    min_dist = torch.full((b, num), float("inf"), dtype=points.dtype, device=points.device)
    cur = torch.full((b,), start_idx, dtype=torch.long, device=points.device)
    rows = torch.arange(b, device=points.device)
    for i in range(n):
        idx[:, i] = cur
        d = ((points - points[rows, cur].unsqueeze(1)) ** 2).sum(-1)
        min_dist = torch.minimum(min_dist, d)
        cur = min_dist.argmax(-1)
    return idx


FPSAMPLE_MAX_BATCH = 16
"""Up to this many clouds on the CPU, FPS runs in ``fpsample`` (C++, ~10x faster than the torch loop
at batch 1); larger batches use the vectorised torch loop. Both are exact FPS from point 0 and pick
the same indices, so training (batched) and inference (batch 1) see the same groups."""


def farthest_point_indices(points: torch.Tensor, n: int) -> torch.Tensor:
    """Exact FPS indices [B, n] from point 0, by ``fpsample`` for small CPU batches, else in torch."""
    tracing = torch.compiler.is_compiling() or torch.compiler.is_exporting()  # fpsample is outside a graph
    if not tracing and points.device.type == "cpu" and points.shape[0] <= FPSAMPLE_MAX_BATCH and n <= points.shape[1]:
        import fpsample

        pts = points.detach().float().numpy()
        idx = [fpsample.fps_sampling(pts[i], n, start_idx=0).astype("int64") for i in range(pts.shape[0])]
        return torch.from_numpy(np.stack(idx))
    return torch_farthest_point_sample(points, n)


def fps_group(points: torch.Tensor, n_groups: int = 64, k: int = 16) -> tuple[torch.Tensor, torch.Tensor]:
    """``points`` [..., N, 3] -> centers [..., G, 3] and neighbour offsets [..., G, k, 3].

    Neighbours are the ``k`` nearest input points of each center (the center itself first), sorted
    by distance; ``offsets + centers[..., None, :]`` recovers them.
    """
    if points.shape[-1] != 3 or points.dim() < 2:
        raise ValueError(f"points must be [..., N, 3], got shape {tuple(points.shape)}")
    lead, num = points.shape[:-2], points.shape[-2]
    if k > num:
        raise ValueError(f"k={k} neighbours needs at least {k} points, got {num}")
    flat = points.reshape(-1, num, 3)
    rows = torch.arange(flat.shape[0], device=points.device)[:, None]
    centers = flat[rows, farthest_point_indices(flat, n_groups)]  # [B, G, 3]
    # exact distances: the matmul shortcut loses ~1e-4 m to cancellation near zero and can misrank
    dist = torch.cdist(centers, flat, compute_mode="donot_use_mm_for_euclid_dist")
    knn = dist.topk(k, dim=-1, largest=False, sorted=True).indices  # [B, G, k]
    neighbours = flat[rows[:, :, None], knn]  # [B, G, k, 3]
    offsets = neighbours - centers.unsqueeze(-2)
    return centers.reshape(*lead, n_groups, 3), offsets.reshape(*lead, n_groups, k, 3)


class FPSGroup(ObservationTransform):
    """``point_cloud`` [..., N, 3] -> ``pcd_centers`` [..., G, 3], ``pcd_groups`` [..., G, k, 3] offsets."""

    def __init__(
        self,
        n_groups: int = 64,
        k: int = 16,
        in_key: str = "point_cloud",
        out_keys: tuple[str, str] = ("pcd_centers", "pcd_groups"),
    ) -> None:
        super().__init__(in_keys=[in_key], out_keys=list(out_keys))
        if n_groups <= 0 or k <= 0:
            raise ValueError(f"n_groups and k must be positive, got {n_groups}, {k}")
        self.n_groups, self.k = int(n_groups), int(k)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        points = self.observation_input(next_tensordict)
        if points is None:
            return next_tensordict
        centers, groups = fps_group(points, self.n_groups, self.k)
        next_tensordict.set(self.out_keys[0], centers)
        next_tensordict.set(self.out_keys[1], groups)
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        spec = observation_spec[self.in_keys[0]]
        lead, device = spec.shape[:-2], spec.device
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*lead, self.n_groups, 3), dtype=spec.dtype, device=device
        )
        observation_spec[self.out_keys[1]] = Unbounded(
            shape=(*lead, self.n_groups, self.k, 3), dtype=spec.dtype, device=device
        )
        return observation_spec
