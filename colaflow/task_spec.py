"""What the library needs to know of a task, recorded beside the data instead of read from a simulator.

A ``TaskSpec`` holds the action box, where the hand's world xyz sits in ``agent_pos``, the gripper's action
dims, the cameras, the point cloud's crop box, the control rate, the episode length, the success rule and
whether a simulated task of that name exists. It is written into a dataset's ``meta.json`` when the dataset is made
(collection, LeRobot import, deploy recording) and copied into each checkpoint's ``meta.json``, so
training, evaluation and ``colaflow.load_policy`` read it there. The benchmark package (``envs``)
builds the spec of its own tasks (``envs.task_spec``); this module knows nothing of it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import torch

from colaflow.errors import ColaflowError

META_KEY = "task_spec"
"""The key of the spec in a dataset's and a checkpoint's ``meta.json``."""
CAMERA_ROLES = ("point_cloud", "wrist_image", "pixels")
"""What each camera of ``TaskSpec.cameras`` is used for (``pixels``: the global view, also the video's)."""
Box = tuple[tuple[float, ...], tuple[float, ...]]


class TaskSpecError(ColaflowError, ValueError):
    """A task spec (in a ``meta.json`` or built by hand) that cannot be used; the message says why."""


@dataclass(frozen=True)
class TaskSpec:
    """A task as the library sees it (module docstring).

    Args:
        name: the task's name (a simulated task's, ``metaworld/door-open-v3``, or a dataset's own).
        action_low, action_high: the action box; every action a loaded policy returns is clipped into it.
        control_hz: actions per second (MetaWorld: 80); None where the data does not say.
        episode_len: step limit of an episode; None where unknown.
        agent_pos_xyz: start index of each world-frame xyz triple in ``agent_pos`` (the hand's first) where
            actions are end-effector deltas; None where they are joint targets or the layout is unknown.
        cameras: camera name per role of ``CAMERA_ROLES``; roles without a camera are absent.
        crop: ``(crop_min, crop_max)``, the world-frame box point clouds are cropped to; None without clouds.
        success_mode: ``any`` (success at any step) or ``final`` (at the last step); None where unknown.
        action_names: a title per action dimension (plots); None: ``action[i]``.
        gripper_dims: the action dimensions that command a gripper (none where unknown).
        simulated: whether a simulated task of this name exists, so a policy can be evaluated closed loop.
    """

    name: str
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    control_hz: float | None = None
    episode_len: int | None = None
    agent_pos_xyz: tuple[int, ...] | None = None
    cameras: Mapping[str, str] = field(default_factory=dict)
    crop: Box | None = None
    success_mode: str | None = None
    action_names: tuple[str, ...] | None = None
    gripper_dims: tuple[int, ...] = ()
    simulated: bool = False

    def __post_init__(self) -> None:
        def fix(name: str, value: Any) -> None:
            object.__setattr__(self, name, value)

        if not isinstance(self.name, str) or not self.name:
            raise TaskSpecError(f"task spec name {self.name!r} must be a non-empty string")
        low, high = tuple(float(x) for x in self.action_low), tuple(float(x) for x in self.action_high)
        if not low or len(low) != len(high) or any(math.isnan(v) for v in low + high) or any(
                lo > hi for lo, hi in zip(low, high, strict=True)):
            raise TaskSpecError(f"task spec {self.name!r}: action box low={list(low)} high={list(high)} must have one "
                                "bound pair per action dimension with low <= high")
        fix("action_low", low)
        fix("action_high", high)
        if self.control_hz is not None:
            hz = float(self.control_hz)
            if not math.isfinite(hz) or hz <= 0:
                raise TaskSpecError(f"task spec {self.name!r}: control_hz={self.control_hz!r} must be a positive number")
            fix("control_hz", hz)
        if self.episode_len is not None:
            if int(self.episode_len) < 1:
                raise TaskSpecError(f"task spec {self.name!r}: episode_len={self.episode_len!r} must be >= 1")
            fix("episode_len", int(self.episode_len))
        if self.agent_pos_xyz is not None:
            fix("agent_pos_xyz", tuple(int(i) for i in self.agent_pos_xyz))
        unknown = sorted(set(self.cameras) - set(CAMERA_ROLES))
        if unknown:
            raise TaskSpecError(f"task spec {self.name!r}: camera roles {unknown} are unknown; use {list(CAMERA_ROLES)}")
        fix("cameras", {str(k): str(v) for k, v in self.cameras.items()})
        if self.crop is not None:
            lo, hi = (tuple(float(x) for x in b) for b in self.crop)
            if len(lo) != 3 or len(hi) != 3 or any(a >= b for a, b in zip(lo, hi, strict=True)):
                raise TaskSpecError(f"task spec {self.name!r}: crop {self.crop!r} must be (crop_min, crop_max) xyz "
                                    "with min < max on every axis")
            fix("crop", (lo, hi))
        if self.success_mode not in (None, "any", "final"):
            raise TaskSpecError(f"task spec {self.name!r}: success_mode={self.success_mode!r} must be 'any', 'final' "
                                "or null")
        if self.action_names is not None:
            names = tuple(str(n) for n in self.action_names)
            if len(names) != len(low):
                raise TaskSpecError(f"task spec {self.name!r}: {len(names)} action names for {len(low)} action dims")
            fix("action_names", names)
        dims = tuple(int(d) for d in self.gripper_dims)
        if any(not 0 <= d < len(low) for d in dims):
            raise TaskSpecError(f"task spec {self.name!r}: gripper_dims {list(dims)} must index the {len(low)} action dims")
        fix("gripper_dims", dims)
        fix("simulated", bool(self.simulated))

    @property
    def action_dim(self) -> int:
        return len(self.action_low)

    @property
    def delta_dims(self) -> tuple[int, ...]:
        """The action dims that are end-effector deltas, where 0 holds the robot still (the hold after a non-finite
        prediction, ``colaflow.runtime.action_clip.hold_actions``): every dim but the gripper's where
        ``agent_pos_xyz`` says actions are deltas; none for joint targets or an unknown layout (those hold their
        last value)."""
        if self.agent_pos_xyz is None:
            return ()
        return tuple(d for d in range(self.action_dim) if d not in self.gripper_dims)

    @property
    def hand_xyz(self) -> int | None:
        """Start of the hand's world xyz in ``agent_pos`` (the first triple of ``agent_pos_xyz``), or None."""
        return self.agent_pos_xyz[0] if self.agent_pos_xyz else None

    @property
    def action_bounds(self) -> dict[str, list[float]]:
        """``{"low": [...], "high": [...]}``, as ``ActionClip.from_bounds`` reads it."""
        return {"low": list(self.action_low), "high": list(self.action_high)}

    def replace(self, **changes: Any) -> TaskSpec:
        """A copy with some fields changed (checked again)."""
        return TaskSpec(**{**self._fields(), **changes})

    def _fields(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def to_dict(self) -> dict[str, Any]:
        """The JSON form stored under ``meta["task_spec"]``."""
        d = asdict(self)
        d["cameras"] = dict(self.cameras)
        for k in ("action_low", "action_high", "agent_pos_xyz", "action_names", "gripper_dims"):
            if d[k] is not None:
                d[k] = list(d[k])
        if self.crop is not None:
            d["crop"] = [list(b) for b in self.crop]
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "task_spec") -> TaskSpec:
        """The spec of its JSON form; an unknown or missing field is a ``TaskSpecError`` naming ``source``."""
        if not isinstance(d, Mapping):
            raise TaskSpecError(f"{source} is not a mapping (got {type(d).__name__})")
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        missing = [k for k in ("name", "action_low", "action_high") if k not in d]
        if unknown or missing:
            raise TaskSpecError(f"{source} has unknown fields {unknown} or lacks {missing}; valid fields: {sorted(names)}")
        try:
            return cls(**dict(d))
        except (TypeError, ValueError) as err:
            raise TaskSpecError(f"{source}: {err}") from None


def recorded_task_spec(meta: Mapping[str, Any], source: str = "meta.json") -> TaskSpec | None:
    """The spec a dataset's or checkpoint's ``meta`` records, or None for one written before specs were."""
    rec = meta.get(META_KEY)
    return None if rec is None else TaskSpec.from_dict(rec, source=f"{source} {META_KEY}")


def observed_task_spec(name: str, actions: torch.Tensor, *, control_hz: float | None = None,
                       episode_len: int | None = None, crop: Box | None = None,
                       cameras: Mapping[str, str] | None = None) -> TaskSpec:
    """The spec of a task known only from its data (no simulator): the action box is the range of the
    recorded ``actions`` [N, A] (so a loaded policy never leaves what it was shown), the rest as given."""
    a = torch.as_tensor(actions).reshape(-1, actions.shape[-1]).double()
    if a.shape[0] == 0:
        raise TaskSpecError(f"task {name!r}: no actions to take the action box from")
    return TaskSpec(name=name, action_low=tuple(a.min(0).values.tolist()), action_high=tuple(a.max(0).values.tolist()),
                    control_hz=control_hz, episode_len=episode_len, crop=crop, cameras=dict(cameras or {}))
