"""`EnvConfig`: what an env renders and how long its episodes run (one dataclass for every suite)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from colaflow import keys

RENDERED_KEYS: tuple[str, ...] = (keys.POINT_CLOUD, keys.WRIST_IMAGE, keys.PIXELS)
"""Observation keys that need a camera render; `observation` and `agent_pos` are always present."""

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class EnvConfig:
    """Settings of `envs.make_env`. `None` fields take the task's default (see `envs.registry`).

    Args:
        episode_len: step limit of an episode (StepCounter truncation). None: the task's default
            (`envs.registry.default_episode_len`: 200, docs/architecture.md "Environments"; 750 for
            `longhorizon/pick-place-3`).
        n_obs_steps: length of the leading history dim on observation keys.
        modalities: which of `point_cloud`, `wrist_image`, `pixels` to render; the rest are not
            rendered at all (speed). `()` gives a state-only env.
        pc_camera: camera whose depth image becomes the point cloud.
        wrist_camera: camera for `wrist_image`.
        pixels_camera: camera for `pixels` (the global RGB view).
        depth_size: (H, W) of the depth render behind the point cloud.
        image_size: (H, W) of `wrist_image` and `pixels`.
        crop_min, crop_max: world-frame workspace box the point cloud is cropped to.
        n_points: points kept after farthest point sampling.
        focus_points: how many of the ``n_points`` are sampled within ``focus_radius`` metres of the
            gripper (docs/pointcloud.md, "Focus"); 0 (default): every point by FPS over the whole crop.
        terminate_on_success: end the episode at the first success step (MetaWorld default True;
            Adroit False, since its success is judged at the final step).
        perturbation: None (off), or the fields of `envs.perturbation.PerturbationSpec` as a mapping
            (`{}` for the defaults): displace the target object once per episode.
        protective_stop: None/False (off), True (the Franka limits) or the fields of
            `envs.protective_stop.ProtectiveStopSpec`: end the episode on too violent a command.
    """

    episode_len: int | None = None
    n_obs_steps: int = 1
    modalities: tuple[str, ...] = RENDERED_KEYS
    pc_camera: str | None = None
    wrist_camera: str | None = None
    pixels_camera: str | None = None
    depth_size: tuple[int, int] = (128, 128)
    image_size: tuple[int, int] = (84, 84)
    crop_min: Vec3 | None = None
    crop_max: Vec3 | None = None
    n_points: int = 512
    focus_points: int = 0
    focus_radius: float = 0.1
    terminate_on_success: bool | None = None
    perturbation: Mapping[str, Any] | None = None
    protective_stop: Mapping[str, Any] | bool | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "modalities", tuple(self.modalities))
        unknown = [m for m in self.modalities if m not in RENDERED_KEYS]
        if unknown:
            raise ValueError(f"Unknown modalities {unknown}; choose from {list(RENDERED_KEYS)} (or () for state only).")
        for name in ("episode_len", "n_obs_steps", "n_points"):
            if getattr(self, name) is not None and int(getattr(self, name)) < 1:
                raise ValueError(f"EnvConfig.{name} must be >= 1, got {getattr(self, name)}.")
        if not 0 <= int(self.focus_points) <= int(self.n_points) or float(self.focus_radius) <= 0:
            raise ValueError(f"EnvConfig.focus_points must lie in [0, n_points={self.n_points}] and focus_radius be > 0 "
                             f"(metres), got {self.focus_points}, {self.focus_radius}.")
        object.__setattr__(self, "focus_points", int(self.focus_points))
        object.__setattr__(self, "focus_radius", float(self.focus_radius))
        for name in ("depth_size", "image_size"):
            size = tuple(getattr(self, name))
            if len(size) != 2 or min(size) < 1:
                raise ValueError(f"EnvConfig.{name} must be (H, W) with positive ints, got {size}.")
            object.__setattr__(self, name, (int(size[0]), int(size[1])))
        if (self.crop_min is None) != (self.crop_max is None):
            raise ValueError("Give both EnvConfig.crop_min and crop_max, or neither (task default).")
        if self.crop_min is not None and any(lo >= hi for lo, hi in zip(self.crop_min, self.crop_max, strict=True)):
            raise ValueError(f"crop_min {self.crop_min} must be below crop_max {self.crop_max} on every axis.")

    @classmethod
    def state_only(cls, **overrides: Any) -> EnvConfig:
        """A config that renders nothing: `observation`, `agent_pos`, `success` only (fast, for experts)."""
        return cls(modalities=(), **overrides)

    def replace(self, **overrides: Any) -> EnvConfig:
        """A copy with some fields changed; unknown field names raise a TypeError listing the valid ones."""
        names = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise TypeError(f"Unknown EnvConfig field(s) {unknown}; valid fields: {sorted(names)}.")
        return dataclasses.replace(self, **overrides)

    def wants(self, key: str) -> bool:
        """Whether `key` is rendered."""
        return key in self.modalities
