"""Depth image -> world-frame point cloud -> workspace crop -> farthest point sampling (docs/pointcloud.md).

Optionally part of the cloud is sampled around a focus point (the gripper): ``focus_sample``.

The pure functions work on numpy arrays (torch tensors are accepted and read without copies);
`DepthToPointCloud` chains them as a TorchRL transform.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence

import fpsample
import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded

from colaflow.transforms.camera import CameraParams
from colaflow.transforms.observation import ObservationTransform

ArrayLike = np.ndarray | torch.Tensor


def _np(x: ArrayLike) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def unproject_depth(depth: ArrayLike, params: CameraParams) -> np.ndarray:
    """World-frame xyz of every pixel of a metric depth image [H, W] -> float32 [H*W, 3] (row-major).

    Depth is the distance along the camera's optical axis (what `mujoco.Renderer` and RGB-D
    cameras return), not the distance along the ray.
    """
    depth = _np(depth)
    if depth.shape != (params.height, params.width):
        raise ValueError(
            f"depth shape {depth.shape} does not match the camera's image size "
            f"({params.height}, {params.width})"
        )
    k = params.intrinsics
    cols = (np.arange(params.width, dtype=np.float32) - k[0, 2]) / k[0, 0]
    rows = (np.arange(params.height, dtype=np.float32) - k[1, 2]) / k[1, 1]
    d = depth.astype(np.float32, copy=False)
    cam = np.empty((params.height, params.width, 3), np.float32)
    cam[..., 0] = d * cols[None, :]
    cam[..., 1] = d * rows[:, None]
    cam[..., 2] = d
    rot, pos = params.cam_to_world[:3, :3], params.cam_to_world[:3, 3]
    return cam.reshape(-1, 3) @ rot.T + pos


def same_box(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]], atol: float = 1e-6) -> bool:
    """Whether two crop boxes ``(lo, hi)`` are the same to ``atol`` (a recorded box against an env's)."""
    return bool(np.allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), atol=atol))


def crop_points(points: ArrayLike, lo: Sequence[float], hi: Sequence[float]) -> np.ndarray:
    """Points inside the axis-aligned box ``lo <= p <= hi`` (bounds included), [M, 3]."""
    points = _np(points)
    lo_a, hi_a = np.asarray(lo, points.dtype), np.asarray(hi, points.dtype)
    if lo_a.shape != (3,) or hi_a.shape != (3,) or np.any(lo_a > hi_a):
        raise ValueError(f"crop box must be two xyz triples with lo <= hi, got lo={lo}, hi={hi}")
    mask = np.all((points >= lo_a) & (points <= hi_a), axis=-1)
    return points[mask]


def farthest_point_sample(points: ArrayLike, n: int, start_idx: int = 0, h: int = 5) -> np.ndarray:
    """``n`` points by farthest point sampling (fpsample's QuickFPS, bucket size ``2**h``), [n, 3].

    Deterministic for a fixed ``start_idx``. With fewer than ``n`` points, all points are kept and
    repeated cyclically up to ``n`` (the caller decides whether to warn); zero points -> ValueError.
    """
    points = _np(points)
    m = len(points)
    if m == 0:
        raise ValueError("farthest_point_sample got 0 points")
    if m <= n:
        return np.resize(points, (n, points.shape[-1])) if m < n else points.copy()
    h = max(0, min(h, int(math.log2(m))))
    idx = fpsample.bucket_fps_kdline_sampling(points, n, h=h, start_idx=start_idx)
    return points[idx.astype(np.int64)]


def focus_setting(points: int, radius: float) -> tuple[int, float | None]:
    """A cloud focus as compared between a dataset, a checkpoint and an env: (points, radius to 1 um),
    (0, None) for plain FPS, whose radius means nothing."""
    return (int(points), round(float(radius), 6)) if points else (0, None)


def focus_sample(points: ArrayLike, n: int, focus_xyz: ArrayLike, focus_points: int, radius: float,
                 h: int = 5) -> np.ndarray:
    """``n`` points of which up to ``focus_points`` lie within ``radius`` of ``focus_xyz``, [n, 3].

    The points in the ball are farthest-point sampled to ``focus_points`` (all kept when fewer), the
    rest of the ``n`` over the whole cloud as `farthest_point_sample` does: the cloud stays a cover of
    the scene and gains density where the gripper meets the object (docs/pointcloud.md, "Focus").
    Deterministic; the focus points come last.
    """
    points = _np(points)
    if not 0 <= focus_points <= n or radius <= 0:
        raise ValueError(f"focus_points must lie in [0, n={n}] and radius be > 0, got {focus_points}, {radius}")
    centre = np.asarray(_np(focus_xyz), points.dtype).reshape(3)
    ball = points[np.sum((points - centre) ** 2, axis=-1) <= radius * radius]
    k = min(focus_points, len(ball))
    if k == 0:
        return farthest_point_sample(points, n, start_idx=0, h=h)
    near = farthest_point_sample(ball, k, start_idx=0, h=h)
    if k == n:
        return near
    return np.concatenate([farthest_point_sample(points, n - k, start_idx=0, h=h), near])


class DepthToPointCloud(ObservationTransform):
    """``depth`` [..., H, W] -> ``point_cloud`` [..., N, 3] f32, world frame, cropped, FPS-sampled.

    Args:
        camera_params: the depth camera's `CameraParams`, or a callable returning the current ones
            (called on every frame, for moving cameras; e.g. ``MujocoRender.camera_params``).
        crop_min, crop_max: world-frame workspace box (xyz); ``None`` keeps every point.
        n_points: points per cloud (N).
        drop_depth: remove the depth key (and its spec) after use.
        in_key, out_key: tensordict keys.
        fps_h: fpsample bucket height (``2**h`` points per bucket).
        focus: callable returning the world-frame point to sample densely around (the gripper), read
            on every frame; with ``focus_points`` > 0 that many of the N points come from the ball of
            ``focus_radius`` metres around it (`focus_sample`). ``focus_points=0``: plain FPS.

    Fewer than N points in the box: points are repeated up to N and a warning is raised once per
    instance; no point in the box: ValueError naming the box.
    """

    def __init__(
        self,
        camera_params: CameraParams | Callable[[], CameraParams],
        crop_min: Sequence[float] | None = None,
        crop_max: Sequence[float] | None = None,
        n_points: int = 512,
        drop_depth: bool = True,
        in_key: str = "depth",
        out_key: str = "point_cloud",
        fps_h: int = 5,
        focus: Callable[[], ArrayLike] | None = None,
        focus_points: int = 0,
        focus_radius: float = 0.1,
    ) -> None:
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        if (crop_min is None) != (crop_max is None):
            raise ValueError("give both crop_min and crop_max, or neither")
        if n_points <= 0:
            raise ValueError(f"n_points must be positive, got {n_points}")
        self.camera_params = camera_params
        self.crop_min = None if crop_min is None else tuple(float(v) for v in crop_min)
        self.crop_max = None if crop_max is None else tuple(float(v) for v in crop_max)
        if self.crop_min is not None:
            crop_points(np.zeros((0, 3), np.float32), self.crop_min, self.crop_max)  # validates the box
        self.n_points = int(n_points)
        if not 0 <= focus_points <= self.n_points or focus_radius <= 0:
            raise ValueError(f"focus_points must lie in [0, n_points={self.n_points}] and focus_radius be > 0 "
                             f"(metres), got {focus_points}, {focus_radius}")
        if focus_points and focus is None:
            raise ValueError(f"focus_points={focus_points} needs a focus callable (the gripper's position)")
        self.focus, self.focus_points, self.focus_radius = focus, int(focus_points), float(focus_radius)
        self.drop_depth = drop_depth
        self.fps_h = fps_h
        self._warned_pad = False

    def _params(self) -> CameraParams:
        p = self.camera_params
        return p if isinstance(p, CameraParams) else p()

    def cloud(self, depth: ArrayLike, params: CameraParams | None = None) -> np.ndarray:
        """One depth image [H, W] -> float32 [N, 3] (unproject, crop, FPS).

        Pixels without depth (0, as RealSense marks them, or NaN/inf) are dropped before the crop.
        """
        depth = _np(depth)
        points = unproject_depth(depth, params or self._params())
        valid = np.isfinite(depth) & (depth > 0)
        if not valid.all():
            points = points[valid.reshape(-1)]
        if self.crop_min is not None:
            points = crop_points(points, self.crop_min, self.crop_max)
        if len(points) == 0:
            raise ValueError(
                f"no depth point inside the crop box min={self.crop_min}, max={self.crop_max}; "
                "check the box (world frame, metres) against the camera's view"
            )
        if len(points) < self.n_points and not self._warned_pad:
            warnings.warn(
                f"only {len(points)} points inside the crop box min={self.crop_min}, max={self.crop_max}, "
                f"fewer than n_points={self.n_points}: padding by repeating points (warned once)",
                stacklevel=2,
            )
            self._warned_pad = True
        if self.focus_points:
            return focus_sample(points, self.n_points, self.focus(), self.focus_points, self.focus_radius, h=self.fps_h)
        return farthest_point_sample(points, self.n_points, start_idx=0, h=self.fps_h)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        in_key, out_key = self.in_keys[0], self.out_keys[0]
        depth = self.observation_input(next_tensordict, "; render depth first")
        if depth is None:
            return next_tensordict
        params = self._params()
        lead = depth.shape[:-2]
        flat = depth.reshape(-1, *depth.shape[-2:])
        clouds = np.stack([self.cloud(d, params) for d in flat])
        out = torch.from_numpy(clouds).reshape(*lead, self.n_points, 3).to(depth.device)
        next_tensordict.set(out_key, out)
        if self.drop_depth:
            del next_tensordict[in_key]
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        in_key, out_key = self.in_keys[0], self.out_keys[0]
        if in_key not in observation_spec.keys(True):
            raise KeyError(
                f"{type(self).__name__}: no {in_key!r} in the observation spec; render depth first"
            )
        depth_spec = observation_spec[in_key]
        lead = depth_spec.shape[:-2]
        observation_spec[out_key] = Unbounded(
            shape=(*lead, self.n_points, 3), dtype=torch.float32, device=depth_spec.device
        )
        if self.drop_depth:
            del observation_spec[in_key]
        return observation_spec
