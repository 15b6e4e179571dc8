"""Scripted expert of `longhorizon/pick-place-3` (envs/multi_pick_place.py) on the privileged state.

Stateless, like MetaWorld's scripted policies: each step it reads the 37-d `observation` (hand,
gripper opening, object poses, pad positions, placed flags), takes the first object not yet
placed and decides from the geometry alone what to do with it: rise to the carry height, fly
above it, descend, close, lift, fly above its pad, lower it onto the pad, open. Being stateless
it recovers by itself when an object slips or is moved (a target perturbation): the next step
simply sees where the object now is.

Its only memory is the previous hand command: `RateLimitedExpert` bounds the change of the
commanded hand velocity per step so that the commanded acceleration stays at 80 % of the Franka's
Cartesian limit (`envs.protective_stop`); demonstrations are then smooth, as a teleoperated
real-robot demonstration would be, and the expert never trips the protective-stop monitor.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from colaflow import keys
from envs.multi_pick_place import ACTION_SCALE, HALF_HEIGHT, N_OBJECTS
from envs.protective_stop import FRANKA_MAX_ACCELERATION

GAIN = 20.0  # P gain, error (m) -> action: 12 % of the remaining error per step at ACTION_SCALE
CARRY_Z = 0.15  # hand height when flying between objects and pads
GRASP_DZ = 0.03  # hand above the object's centre when grasping (MetaWorld's pick-place: 0.03)
XY_TOL = 0.01  # hand over its target horizontally
CLOSED = 0.73  # gripper opening below which the fingers have closed (MetaWorld's threshold)
REST_Z = HALF_HEIGHT + 0.006  # an object's centre below this height rests on the table
MAX_ACCELERATION = 0.8 * FRANKA_MAX_ACCELERATION  # m/s^2, bound on the commanded hand acceleration
IS_INIT = "is_init"  # InitTracker's flag: True on the first observation of an episode


def parse(obs: np.ndarray) -> dict[str, np.ndarray]:
    """Named slices of the task's observation (layout: `SawyerMultiPickPlaceEnv`)."""
    n = N_OBJECTS
    return {
        "hand": obs[:3],
        "grip": obs[3],
        "objects": obs[4 : 4 + 7 * n].reshape(n, 7)[:, :3],
        "pads": obs[4 + 7 * n : 4 + 10 * n].reshape(n, 3),
        "placed": obs[4 + 10 * n : 4 + 11 * n] > 0.5,
    }


def _move(hand: np.ndarray, target: np.ndarray, grab: float) -> np.ndarray:
    return np.concatenate([np.clip(GAIN * (target - hand), -1.0, 1.0), [grab]])


def expert_action(obs: np.ndarray) -> np.ndarray:
    """One action [dx, dy, dz, grab] (grab +1 closes, -1 opens) for the task's state `obs`."""
    o = parse(np.asarray(obs, dtype=np.float64))
    hand, grip = o["hand"], float(o["grip"])
    left = np.flatnonzero(~o["placed"])
    if left.size == 0:  # all placed: open and rise out of the way
        return _move(hand, np.array([hand[0], hand[1], CARRY_Z]), -1.0)
    i = int(left[0])
    obj, pad = o["objects"][i], o["pads"][i]
    hand_to_obj = np.linalg.norm(hand[:2] - obj[:2])
    obj_to_pad = np.linalg.norm(obj[:2] - pad[:2])
    resting = obj[2] < REST_Z
    at_grasp = hand_to_obj < 2 * XY_TOL and hand[2] - obj[2] < GRASP_DZ + 0.01
    holding = (at_grasp and grip < CLOSED) or (not resting and hand_to_obj < 0.02)

    if resting and obj_to_pad < 2 * XY_TOL:  # on its pad, still touched by the fingers: let go, rise
        return _move(hand, np.array([hand[0], hand[1], CARRY_Z]), -1.0)
    if holding:
        offset = hand[:2] - obj[:2]  # keep the object where it sits between the fingers
        if obj_to_pad < XY_TOL:  # over the pad: lower it (released above, once it rests)
            return _move(hand, np.array([*(pad[:2] + offset), HALF_HEIGHT + GRASP_DZ]), 1.0)
        if hand[2] < CARRY_Z - 0.02 and obj_to_pad > 3 * XY_TOL:  # lift straight up first
            return _move(hand, np.array([hand[0], hand[1], CARRY_Z]), 1.0)
        return _move(hand, np.array([*(pad[:2] + offset), CARRY_Z]), 1.0)
    if hand_to_obj > XY_TOL:  # fly above the object, rising first when low
        if hand[2] < CARRY_Z - 0.02 and hand_to_obj > 3 * XY_TOL:
            return _move(hand, np.array([hand[0], hand[1], CARRY_Z]), -1.0)
        return _move(hand, np.array([obj[0], obj[1], CARRY_Z]), -1.0)
    if hand[2] - obj[2] > GRASP_DZ + 0.005:  # descend with the gripper open
        return _move(hand, obj + np.array([0.0, 0.0, GRASP_DZ]), -1.0)
    return _move(hand, obj + np.array([0.0, 0.0, GRASP_DZ]), 1.0)  # close; `holding` lifts next


class RateLimitedExpert(TensorDictModuleBase):
    """`expert_action` with the change of its hand command per step bounded by `max_change` (norm).

    Reads `observation` and `is_init` (a new episode starts from a resting command), writes
    `action`. One env per expert: it keeps the previous command, so a batch of states is refused.
    """

    def __init__(self, max_change: float) -> None:
        super().__init__()
        self.in_keys = [keys.STATE, IS_INIT]
        self.out_keys = [keys.ACTION]
        self.max_change = float(max_change)
        self._prev = np.zeros(3)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(keys.STATE)
        flat = obs.detach().cpu().reshape(-1, obs.shape[-1]).numpy().astype(np.float64)
        if flat.shape[0] != 1:
            raise ValueError(
                f"the long-horizon expert remembers its last command, so it acts in one env at a time; got a "
                f"batch of {flat.shape[0]} states. Build one expert per env."
            )
        is_init = tensordict.get(IS_INIT, None)
        if is_init is not None and bool(is_init.any()):
            self._prev = np.zeros(3)
        action = expert_action(flat[0])
        change = action[:3] - self._prev
        norm = float(np.linalg.norm(change))
        if norm > self.max_change:
            change *= self.max_change / norm
        action[:3] = self._prev + change
        self._prev = action[:3].copy()
        out = torch.from_numpy(np.clip(action, -1.0, 1.0).astype(np.float32))
        tensordict.set(keys.ACTION, out.reshape(*obs.shape[:-1], 4).to(obs.device))
        return tensordict


def max_command_change(dt: float, scale: float = ACTION_SCALE) -> float:
    """Largest change of the hand command (action units) per step that keeps `MAX_ACCELERATION`."""
    return MAX_ACCELERATION * dt * dt / scale


def make_multi_pick_place_expert(dt: float) -> RateLimitedExpert:
    """The scripted expert as a TensorDict module for an env with control step `dt` (seconds)."""
    return RateLimitedExpert(max_command_change(dt))
