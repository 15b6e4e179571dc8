"""Protective-stop monitor: end the episode when the commanded hand motion is too violent.

A real arm's safety controller stops the robot when a command exceeds its Cartesian limits; the
paper reports that Flow Policy's oscillations trigger such stops on its Franka (Sec. IV-D).
`ProtectiveStop` does the same for the delta-position action of the Sawyer scenes (MetaWorld,
`longhorizon/pick-place-3`): the commanded hand velocity of a step is `clip(a[:3], -1, 1) *
action_scale / dt`; acceleration and jerk are its first and second differences over `dt`
(the arm is at rest before the first step; `from_rest=False` judges acceleration and jerk only
from the second and third commands on, i.e. only the motion the commands imply among themselves,
as behind a controller that ramps the arm up to its first command). When the norm of any of the three exceeds its limit,
the step is marked `terminated` and `done` with `protective_stop` set, and the episode ends there.
The default limits are the Franka Panda's documented Cartesian limits (translation: 1.7 m/s,
13 m/s^2, 6500 m/s^3). Off unless asked for (`EnvConfig.protective_stop`). The evaluation counts
protective stops apart from other failures (docs/evaluation.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite
from torchrl.envs import Transform, TransformedEnv

from colaflow import keys
from envs.perturbation import spec_from

FRANKA_MAX_VELOCITY = 1.7  # m/s, Franka Panda Cartesian translation limits (libfranka docs)
FRANKA_MAX_ACCELERATION = 13.0  # m/s^2
FRANKA_MAX_JERK = 6500.0  # m/s^3
# The first (1-based) step at which each quantity follows from the commands alone: with
# ``from_rest=False`` nothing is judged before it (acceleration needs two commands, jerk three).
FIRST_STEP_WITHOUT_REST = {"velocity": 1, "acceleration": 2, "jerk": 3}


@dataclass(frozen=True)
class ProtectiveStopSpec:
    """Limits on the commanded hand motion (None: that quantity is not checked)."""

    max_velocity: float | None = FRANKA_MAX_VELOCITY
    max_acceleration: float | None = FRANKA_MAX_ACCELERATION
    max_jerk: float | None = FRANKA_MAX_JERK
    from_rest: bool = True  # the arm is at rest before the first command (False: the start is not judged)

    def __post_init__(self) -> None:
        for name in ("max_velocity", "max_acceleration", "max_jerk"):
            value = getattr(self, name)
            if value is not None and not float(value) > 0:
                raise ValueError(f"protective stop {name} must be a positive limit or None, got {value}")

    def limits(self) -> dict[str, float]:
        named = {"velocity": self.max_velocity, "acceleration": self.max_acceleration, "jerk": self.max_jerk}
        return {k: float(v) for k, v in named.items() if v is not None}


def commanded_kinematics(actions: np.ndarray, scale: float, dt: float, from_rest: bool = True) -> dict[str, np.ndarray]:
    """Norms of commanded velocity, acceleration and jerk per step of `actions` [T, >=3], starting at
    rest; with ``from_rest=False`` the first acceleration and first two jerks are undefined (NaN)."""
    v = np.clip(np.asarray(actions, dtype=np.float64)[:, :3], -1.0, 1.0) * (scale / dt)
    v = np.concatenate([np.zeros((2, 3)), v])
    a = np.diff(v, axis=0) / dt
    j = np.diff(a, axis=0) / dt
    out = {
        "velocity": np.linalg.norm(v[2:], axis=1),
        "acceleration": np.linalg.norm(a[1:], axis=1),
        "jerk": np.linalg.norm(j, axis=1),
    }
    if not from_rest:
        for name, first in FIRST_STEP_WITHOUT_REST.items():
            out[name][: first - 1] = np.nan
    return out


def first_violation(actions: np.ndarray, scale: float, dt: float, spec: ProtectiveStopSpec) -> dict[str, Any] | None:
    """The stop the monitor would record for `actions` executed in order ({step, quantity, value,
    limit}, 1-based step), or None: the offline twin of `ProtectiveStop` (same order of checks)."""
    k = commanded_kinematics(actions, scale, dt, from_rest=spec.from_rest)
    for t in range(len(actions)):
        for name, limit in spec.limits().items():
            value = float(k[name][t])
            if value > limit:  # NaN (not judged) compares False
                return {"step": t + 1, "quantity": name, "value": value, "limit": limit}
    return None


def breaking_steps(actions: np.ndarray, scale: float, dt: float, spec: ProtectiveStopSpec) -> np.ndarray:
    """The (0-based) steps of `actions` whose commanded motion breaks any limit of `spec`."""
    k = commanded_kinematics(actions, scale, dt, from_rest=spec.from_rest)
    broken = np.zeros(len(actions), dtype=bool)
    for name, limit in spec.limits().items():
        broken |= k[name] > limit  # NaN (not judged) compares False
    return np.flatnonzero(broken)


class ProtectiveStop(Transform):
    """Ends the episode at the first step whose commanded motion breaks a limit (module docstring)."""

    def __init__(self, scale: float, dt: float, spec: ProtectiveStopSpec) -> None:
        super().__init__(in_keys=[], out_keys=[keys.PROTECTIVE_STOP])
        if not (scale > 0 and dt > 0):
            raise ValueError(f"protective stop needs a positive action scale and dt, got {scale} and {dt}")
        self.scale, self.dt, self.spec = float(scale), float(dt), spec
        self._history = np.zeros((2, 3))  # the last two commanded velocities
        self._steps = 0
        self._record: dict[str, Any] | None = None

    @classmethod
    def for_env(cls, gym_env: Any, spec: ProtectiveStopSpec) -> ProtectiveStop:
        """A monitor reading the action scale and control step of a Sawyer env."""
        inner = getattr(gym_env, "unwrapped", gym_env)
        scale, dt = getattr(inner, "action_scale", None), getattr(inner, "dt", None)
        if not isinstance(scale, (int, float)) or not isinstance(dt, (int, float)):
            raise ValueError(
                f"the protective stop needs a delta-position arm (an `action_scale` in m per unit and a control "
                f"`dt`); {type(inner).__name__} has neither. Leave protective_stop unset for this task."
            )
        return cls(float(scale), float(dt), spec)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._history[:] = 0.0
        self._steps, self._record = 0, None
        tensordict_reset.set(keys.PROTECTIVE_STOP, torch.zeros(1, dtype=torch.bool))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(keys.ACTION).detach().cpu().numpy().reshape(-1)
        v = np.clip(action[:3].astype(np.float64), -1.0, 1.0) * (self.scale / self.dt)
        a = (v - self._history[1]) / self.dt
        a_prev = (self._history[1] - self._history[0]) / self.dt
        values = {"velocity": v, "acceleration": a, "jerk": (a - a_prev) / self.dt}
        self._history = np.stack([self._history[1], v])
        self._steps += 1
        stop = False
        if self._record is None:
            for name, limit in self.spec.limits().items():
                if not self.spec.from_rest and self._steps < FIRST_STEP_WITHOUT_REST[name]:
                    continue  # not implied by the commands alone yet
                value = float(np.linalg.norm(values[name]))
                if value > limit:
                    self._record = {"step": self._steps, "quantity": name, "value": value, "limit": limit}
                    stop = True
                    break
        next_tensordict.set(keys.PROTECTIVE_STOP, torch.tensor([stop]))
        if stop:
            for key in (keys.TERMINATED, keys.DONE):
                next_tensordict.set(key, torch.ones_like(next_tensordict.get(key)))
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[keys.PROTECTIVE_STOP] = Categorical(
            2, shape=(*observation_spec.shape, 1), dtype=torch.bool, device=observation_spec.device
        )
        return observation_spec

    def episode_info(self) -> dict[str, Any]:
        """{"protective_stop": {step, quantity, value, limit} of the stop, or None}."""
        return {"protective_stop": self._record}


def add_protective_stop(env: TransformedEnv, options: Mapping[str, Any] | bool) -> ProtectiveStop:
    """Append a `ProtectiveStop` (True: the Franka limits; a mapping: ProtectiveStopSpec fields)."""
    spec = ProtectiveStopSpec() if options is True else spec_from(options, ProtectiveStopSpec, "protective_stop")
    transform = ProtectiveStop.for_env(env.base_env._env, spec)
    env.append_transform(transform)
    return transform
