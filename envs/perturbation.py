"""Target perturbation: move the object to be grasped once per episode (docs/ablations.md).

The paper's recovery experiment (Sec. IV-E) displaces the target object by 30-60 % of the
gripper's maximum opening while the arm approaches it. `TargetPerturbation` does this in
simulation for any task whose target is a free-floating object of a Sawyer scene (MetaWorld's
pick/push tasks, `longhorizon/pick-place-3`): when the trigger fires (at a given step, or once the
gripper centre comes within a distance of the object) the object is shifted horizontally by a
magnitude drawn uniformly from `fraction_range x max_opening`, in a uniformly drawn direction.

It acts in the inverse pass, before the base env steps: the action that was chosen on the old
observation is executed on the moved object, and every observation of that step (state, point
cloud, images) already shows the new position. The draw depends on `seed` and on the episode's
initial state only, so an env seed gives the same perturbation whatever ran before it; the record
of the episode (step, displacement, magnitude, fraction) is `episode_info()["perturbation"]`.
"""

from __future__ import annotations

import dataclasses
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np
from tensordict import TensorDictBase
from torchrl.envs import Transform, TransformedEnv

from colaflow import keys

SAWYER_MAX_OPENING = 0.088
"""Metres between the Sawyer's finger pads with the gripper fully open (the `leftpad_geom` and
`rightpad_geom` centres are 0.094 m apart, each pad 3 mm thick; measured in MetaWorld's model)."""
DEFAULT_FRACTION = (0.3, 0.6)


class SawyerTarget:
    """The object a Sawyer task asks to grasp: its position, the gripper centre, a horizontal move.

    `longhorizon/pick-place-3`: the first object not yet placed (read at the trigger). MetaWorld:
    the body of the task's main object geom, which must hang on a free joint.
    """

    def __init__(self, gym_env: Any) -> None:
        inner = getattr(gym_env, "unwrapped", gym_env)
        if not hasattr(inner, "tcp_center") or not hasattr(inner, "_get_id_main_object"):
            raise ValueError(
                f"target perturbation needs a Sawyer scene (MetaWorld or longhorizon tasks); got "
                f"{type(inner).__name__}. Leave perturbation unset for this task."
            )
        self.inner = inner
        self.max_opening = SAWYER_MAX_OPENING
        self.body()  # fails now, with its message, if the task's target cannot move

    def body(self) -> int:
        """Id of the target's body (checked to hang on a free joint)."""
        m = self.inner.model
        name = type(self.inner).__name__
        try:
            geom = self.inner._get_id_main_object()
        except KeyError:  # MetaWorld's default main object is the geom `objGeom`
            raise ValueError(f"{name} has no target object, so it cannot be displaced; use a pick or push task") from None
        body = int(m.geom_bodyid[geom])
        adr = m.body_jntadr[body]
        if m.body_jntnum[body] != 1 or m.jnt_type[adr] != mujoco.mjtJoint.mjJNT_FREE:
            raise ValueError(
                f"{name}'s target body {m.body(body).name!r} has no free joint, so it cannot be displaced; "
                "use a pick or push task"
            )
        return body

    def position(self) -> np.ndarray:
        return self.inner.data.xpos[self.body()].copy()

    def gripper(self) -> np.ndarray:
        return np.asarray(self.inner.tcp_center, dtype=np.float64).copy()

    def move_xy(self, delta: np.ndarray) -> None:
        m, d = self.inner.model, self.inner.data
        joint = m.body_jntadr[self.body()]
        q, v = m.jnt_qposadr[joint], m.jnt_dofadr[joint]
        d.qpos[q : q + 2] += delta
        d.qvel[v : v + 6] = 0.0
        mujoco.mj_forward(m, d)


@dataclass(frozen=True)
class PerturbationSpec:
    """When and how far to move the target (see the module docstring).

    Args:
        at_step: fire before this step is executed (0-based), or
        within: fire once the gripper centre is within this distance (m) of the object;
            exactly one of the two is given.
        fraction: (low, high) of the magnitude as a fraction of the gripper's maximum opening.
        seed: seed of the draws (combined with the episode's initial state).
    """

    at_step: int | None = None
    within: float | None = 0.1
    fraction: tuple[float, float] = DEFAULT_FRACTION
    seed: int = 0

    def __post_init__(self) -> None:
        if (self.at_step is None) == (self.within is None):
            raise ValueError("give exactly one perturbation trigger: at_step=N or within=DISTANCE (m)")
        if self.at_step is not None and int(self.at_step) < 0:
            raise ValueError(f"perturbation at_step must be >= 0, got {self.at_step}")
        if self.within is not None and not self.within > 0:
            raise ValueError(f"perturbation within must be a positive distance in metres, got {self.within}")
        lo, hi = (float(f) for f in self.fraction)
        if not 0 <= lo <= hi:
            raise ValueError(f"perturbation fraction must be (low, high) with 0 <= low <= high, got {self.fraction}")
        object.__setattr__(self, "fraction", (lo, hi))


class TargetPerturbation(Transform):
    """Displaces the target object once per episode (module docstring); writes no keys."""

    def __init__(self, target: SawyerTarget, spec: PerturbationSpec) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.target = target
        self.spec = spec
        self._steps = 0
        self._record: dict[str, Any] | None = None
        self._rng = np.random.default_rng(spec.seed)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._steps, self._record = 0, None
        state = tensordict_reset.get(keys.STATE).detach().cpu().numpy().tobytes()
        self._rng = np.random.default_rng([int(self.spec.seed), zlib.crc32(state)])
        return tensordict_reset

    def _fires(self) -> bool:
        if self.spec.at_step is not None:
            return self._steps == int(self.spec.at_step)
        return bool(np.linalg.norm(self.target.gripper() - self.target.position()) <= self.spec.within)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._record is None and self._fires():
            lo, hi = self.spec.fraction
            fraction = float(self._rng.uniform(lo, hi))
            angle = float(self._rng.uniform(0.0, 2.0 * np.pi))
            magnitude = fraction * self.target.max_opening
            delta = magnitude * np.array([np.cos(angle), np.sin(angle)])
            before = self.target.position()
            self.target.move_xy(delta)
            self._record = {
                "step": self._steps,
                "fraction": fraction,
                "magnitude_m": magnitude,
                "delta_xy": delta.tolist(),
                "from": before.tolist(),
                "to": self.target.position().tolist(),
            }
        self._steps += 1
        return tensordict

    def episode_info(self) -> dict[str, Any]:
        """{"perturbation": the record of this episode, or None if the trigger never fired}."""
        return {"perturbation": self._record}


def spec_from(options: Mapping[str, Any], cls: type, what: str) -> Any:
    """`cls(**options)`, with one clear line for unknown option names."""
    if not isinstance(options, Mapping):
        raise ValueError(f"{what} takes a mapping of options ({cls.__name__} fields), got {options!r}")
    names = sorted(f.name for f in dataclasses.fields(cls))
    unknown = sorted(set(options) - set(names))
    if unknown:
        raise ValueError(f"unknown {what} option(s) {unknown}; valid: {names}")
    return cls(**dict(options))


def add_perturbation(env: TransformedEnv, options: Mapping[str, Any]) -> TargetPerturbation:
    """Append a `TargetPerturbation` with `options` (PerturbationSpec fields) to an env of `envs.make_env`."""
    spec = spec_from(options, PerturbationSpec, "perturbation")
    transform = TargetPerturbation(SawyerTarget(env.base_env._env), spec)
    env.append_transform(transform)
    return transform
