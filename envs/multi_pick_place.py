"""Long-horizon multi-object pick-and-place on MetaWorld's Sawyer (docs/ablations.md).

Task `longhorizon/pick-place-3`: three objects lie on the table, each with its own target pad;
the arm must pick each object and put it down on its pad, in the fixed order 0, 1, 2 (cylinder,
square block, long block). Object `i` and its pad share a footprint shape (round, square,
rectangular) and a colour, so the assignment can be read from the point cloud's geometry as well
as from RGB. Object and pad positions are drawn per seed (uniform over the table, pairwise at
least `MIN_SEPARATION` apart). An object counts as *placed* when its centre is within
`PLACE_TOLERANCE` of its pad (horizontally), it rests on the table and the gripper does not hold
it; success is all objects placed, and `objects_placed` (0..3) is the progress metric.

The arm, gripper, mocap end-effector control (4-d action: hand dx, dy, dz, gripper) and cameras
are MetaWorld's own (`SawyerXYZEnv` on the package's `sawyer_pick_place_v3.xml`); the objects and
pads are added to that model with `MjSpec` at load time (no package file is copied or changed).
The hand moves at most `ACTION_SCALE` metres per step (MetaWorld: 1 cm), which keeps the expert
at a careful pace: an episode needs more than 50 calls of an 8-action chunk policy (the expert's
episode lengths: docs/experts.md, `## Long horizon`).

Seeding: `reset(seed=s)` reseeds the env's generator (gymnasium convention); unseeded resets
continue that stream, so `env.set_seed(s); env.reset()` is reproducible.
"""

from __future__ import annotations

from functools import cached_property
from typing import Any

import mujoco
import numpy as np
import torch
from gymnasium.envs.mujoco import MujocoEnv
from gymnasium.spaces import Box
from metaworld.asset_path_utils import full_V3_path_for
from metaworld.sawyer_xyz_env import SawyerXYZEnv
from tensordict import TensorDictBase
from torchrl.data import Bounded, Categorical
from torchrl.envs import TransformedEnv
from torchrl.envs.gym_like import BaseInfoDictReader

from colaflow import keys
from envs.config import EnvConfig
from envs.metaworld_env import DEFAULT_CROP, _place_point_cloud_camera, sawyer_scene
from envs.stack import build_env, gym_base

OBJECTS_PLACED = keys.OBJECTS_PLACED  # the progress metric: objects resting on their own pads

N_OBJECTS = 3
ACTION_SCALE = 0.006  # metres of hand motion per unit action per step
EPISODE_LEN = 750  # default step limit (~1.4 x the expert's mean episode, docs/experts.md)
TABLE_LOW = np.array([-0.25, 0.45])  # x, y range of object and pad centres (metres)
TABLE_HIGH = np.array([0.25, 0.8])
MIN_SEPARATION = 0.1  # between any two object / pad centres
PLACE_TOLERANCE = 0.025  # horizontal distance object centre - pad centre
HALF_HEIGHT = 0.02  # every object is 4 cm tall; its body origin is its centre
PAD_HEIGHT = 0.004  # pads are visual-only slabs of 8 mm, tall enough to survive the point-cloud crop
# (geom type, size) per object: a cylinder, a square block and a long block (long along x, so the
# gripper, closing along y, holds every object across 4 cm).
SHAPES: tuple[tuple[str, tuple[float, ...]], ...] = (
    ("cylinder", (0.02, HALF_HEIGHT)),
    ("box", (0.02, 0.02, HALF_HEIGHT)),
    ("box", (0.04, 0.02, HALF_HEIGHT)),
)
COLOURS = ((0.85, 0.15, 0.15), (0.15, 0.7, 0.2), (0.15, 0.3, 0.9))
OBJECT_MASS = 0.75  # kg, as MetaWorld's pick-place puck
OBJECT_INERTIA = 8.8e-4  # kg m^2 about each axis, as the puck
PAD_MARGIN = 0.012  # a pad is its object's footprint grown by this much


def object_name(i: int) -> str:
    return f"obj{i}"


def _geom_type(name: str) -> mujoco.mjtGeom:
    return {"cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER, "box": mujoco.mjtGeom.mjGEOM_BOX}[name]


def add_objects(spec: mujoco.MjSpec) -> mujoco.MjSpec:
    """Replace the pick-place model's single puck and goal site by the task's objects and pads."""
    spec.detach_body(spec.body("obj"))
    spec.site("goal").rgba = (0.0, 0.0, 0.0, 0.0)  # kept (MetaWorld code may look it up), hidden
    for i, ((kind, size), rgb) in enumerate(zip(SHAPES, COLOURS, strict=True)):
        body = spec.worldbody.add_body(name=object_name(i), pos=(0.0, 0.6, HALF_HEIGHT))
        body.add_freejoint(name=f"{object_name(i)}joint")
        body.explicitinertial = True  # the scene's compiler does not infer inertia from geoms
        body.mass, body.inertia, body.ipos = OBJECT_MASS, [OBJECT_INERTIA] * 3, [0.0, 0.0, 0.0]
        body.add_geom(
            name=f"{object_name(i)}Geom", type=_geom_type(kind), size=list(size) + [0.0] * (3 - len(size)),
            rgba=(*rgb, 1.0), friction=(1.0, 0.1, 0.002), condim=4,
            solref=(0.01, 1.0), solimp=(0.99, 0.99, 0.01, 0.5, 2.0),
        )
        pad_size = [s + PAD_MARGIN for s in size[:-1]] + [PAD_HEIGHT]
        # a static body, moved per episode through model.body_pos (MetaWorld moves every mocap body)
        pad = spec.worldbody.add_body(name=f"pad{i}", pos=(0.0, 0.6, PAD_HEIGHT))
        pad.add_geom(
            name=f"pad{i}Geom", type=_geom_type(kind), size=pad_size + [0.0] * (3 - len(pad_size)),
            rgba=(*(0.5 + 0.5 * np.asarray(rgb)), 1.0), contype=0, conaffinity=0, group=0,
        )
    return spec


class SawyerMultiPickPlaceEnv(SawyerXYZEnv):
    """The gymnasium env of the task (module docstring). Observation (float64, 37)::

        [hand xyz (3), gripper opening in [0, 1] (1), per object xyz + quat (3 x 7),
         per pad xyz (3 x 3), per object placed flag (3)]
    """

    def __init__(self, *, terminate_on_success: bool = True, max_path_length: int = EPISODE_LEN,
                 width: int = 480, height: int = 480) -> None:
        self.terminate_on_success = bool(terminate_on_success)
        self.pad_pos = np.zeros((N_OBJECTS, 3))
        super().__init__(hand_low=(-0.5, 0.40, 0.05), hand_high=(0.5, 1.0, 0.5), action_scale=ACTION_SCALE,
                         width=width, height=height)
        self.max_path_length = int(max_path_length)
        self.hand_init_pos = np.array([0.0, 0.6, 0.2])
        self._partially_observable = False
        self._set_task_called = True  # no MetaWorld task object: the layout is drawn in reset_model
        self._obj_qpos = [self.model.jnt_qposadr[self.model.joint(f"{object_name(i)}joint").id] for i in range(N_OBJECTS)]
        self._obj_geoms = [self.model.geom(f"{object_name(i)}Geom").id for i in range(N_OBJECTS)]
        self._pad_bodies = [self.model.body(f"pad{i}").id for i in range(N_OBJECTS)]
        _place_point_cloud_camera(self.model)
        self.observation_space = self.sawyer_observation_space

    # --- model ------------------------------------------------------------------------------
    @property
    def model_name(self) -> str:
        return full_V3_path_for("sawyer_xyz/sawyer_pick_place_v3.xml")

    def _initialize_simulation(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        spec = add_objects(mujoco.MjSpec.from_file(self.fullpath))
        model = spec.compile()
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        return model, mujoco.MjData(model)

    @cached_property
    def sawyer_observation_space(self) -> Box:
        return Box(-np.inf, np.inf, shape=(4 + 7 * N_OBJECTS + 3 * N_OBJECTS + N_OBJECTS,), dtype=np.float64)

    # --- state ------------------------------------------------------------------------------
    def object_pos(self, i: int) -> np.ndarray:
        return self.data.xpos[self.model.body(object_name(i)).id].copy()

    def set_object_xy(self, i: int, xy: np.ndarray) -> None:
        """Move object `i` horizontally (its velocity is zeroed), e.g. for a target perturbation."""
        adr = self._obj_qpos[i]
        self.data.qpos[adr : adr + 2] = xy
        dof = self.model.jnt_dofadr[self.model.joint(f"{object_name(i)}joint").id]
        self.data.qvel[dof : dof + 6] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def gripper_opening(self) -> float:
        right, left = self.data.body("rightclaw").xpos, self.data.body("leftclaw").xpos
        return float(np.clip(np.linalg.norm(right - left) / 0.1, 0.0, 1.0))

    def placed(self) -> np.ndarray:
        """[N_OBJECTS] bool: on its pad, resting on the table, not held by the gripper."""
        out = np.zeros(N_OBJECTS, dtype=bool)
        for i in range(N_OBJECTS):
            p = self.object_pos(i)
            on_pad = np.linalg.norm(p[:2] - self.pad_pos[i, :2]) <= PLACE_TOLERANCE
            resting = p[2] <= HALF_HEIGHT + 0.005
            out[i] = on_pad and resting and not self.touching_object(self._obj_geoms[i])
        return out

    def current_object(self) -> int | None:
        """The first object not yet placed (the one the task asks for next), None when all are."""
        left = np.flatnonzero(~self.placed())
        return int(left[0]) if left.size else None

    def _get_pos_objects(self) -> np.ndarray:
        return np.concatenate([self.object_pos(i) for i in range(N_OBJECTS)])

    def _get_quat_objects(self) -> np.ndarray:
        return np.concatenate([self.data.xquat[self.model.body(object_name(i)).id] for i in range(N_OBJECTS)])

    def _get_id_main_object(self) -> int:
        current = self.current_object()
        return self._obj_geoms[0 if current is None else current]

    def _get_curr_obs_combined_no_goal(self) -> np.ndarray:
        pos, quat = self._get_pos_objects().reshape(-1, 3), self._get_quat_objects().reshape(-1, 4)
        objs = np.concatenate([np.concatenate([p, q]) for p, q in zip(pos, quat, strict=True)])
        return np.concatenate([self.get_endeff_pos(), [self.gripper_opening()], objs])

    def _get_obs(self) -> np.ndarray:
        return np.concatenate([
            self._get_curr_obs_combined_no_goal(), self.pad_pos.reshape(-1), self.placed().astype(np.float64)
        ])

    @property
    def _target_site_config(self) -> list[tuple[str, np.ndarray]]:
        return []

    # --- episode ----------------------------------------------------------------------------
    def sample_layout(self) -> tuple[np.ndarray, np.ndarray]:
        """Object and pad centres (x, y), [N, 2] each, pairwise >= MIN_SEPARATION apart."""
        for _ in range(1000):
            xy = self.np_random.uniform(TABLE_LOW, TABLE_HIGH, size=(2 * N_OBJECTS, 2))
            d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(2 * N_OBJECTS)
            if d.min() >= MIN_SEPARATION:
                return xy[:N_OBJECTS], xy[N_OBJECTS:]
        raise RuntimeError("could not draw a layout with the required separation")  # pragma: no cover

    def reset_model(self) -> np.ndarray:
        self._reset_hand()
        objects, pads = self.sample_layout()
        for i in range(N_OBJECTS):
            adr = self._obj_qpos[i]
            self.data.qpos[adr : adr + 7] = [*objects[i], HALF_HEIGHT, 1.0, 0.0, 0.0, 0.0]
            self.pad_pos[i] = [*pads[i], PAD_HEIGHT]
            self.model.body_pos[self._pad_bodies[i]] = self.pad_pos[i]
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
        self.obj_init_pos = self.object_pos(0)
        return self._get_obs()

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        self.curr_path_length = 0
        obs, info = MujocoEnv.reset(self, seed=seed)
        return obs, {**info, "success": False, OBJECTS_PLACED: 0}

    def step(self, action: np.ndarray):
        action = np.asarray(action, dtype=np.float64)
        if self.curr_path_length >= self.max_path_length:
            raise ValueError("You must reset the env manually once truncate==True")
        self.set_xyz_action(action[:3])
        grip = float(np.clip(action[-1], -1.0, 1.0))
        self.do_simulation([grip, -grip], n_frames=self.frame_skip)
        self.curr_path_length += 1
        mujoco.mj_forward(self.model, self.data)
        obs = self._get_obs()
        n_placed = int(obs[-N_OBJECTS:].sum())
        success = n_placed == N_OBJECTS
        terminated = success and self.terminate_on_success
        truncated = self.curr_path_length >= self.max_path_length
        return obs, float(n_placed), terminated, truncated, {"success": success, OBJECTS_PLACED: n_placed}


class PlacedReader(BaseInfoDictReader):
    """Writes `success` [1] bool and `objects_placed` [1] int64 from the env's info dict."""

    def __call__(self, info_dict: dict[str, Any], tensordict: TensorDictBase) -> TensorDictBase:
        info = info_dict or {}
        tensordict.set(keys.SUCCESS, torch.tensor([bool(info.get("success", False))]))
        tensordict.set(OBJECTS_PLACED, torch.tensor([int(info.get(OBJECTS_PLACED, 0))], dtype=torch.int64))
        return tensordict

    @property
    def info_spec(self) -> dict[str, Any]:
        return {
            keys.SUCCESS: Categorical(2, shape=(1,), dtype=torch.bool),
            OBJECTS_PLACED: Bounded(0, N_OBJECTS, shape=(1,), dtype=torch.int64),
        }


def make_multi_pick_place_env(name: str, *, seed: int | None, config: EnvConfig) -> TransformedEnv:
    """TorchRL env of `longhorizon/<name>` (keys and transforms: `envs.make_env`)."""
    terminate = True if config.terminate_on_success is None else config.terminate_on_success
    gym_env = SawyerMultiPickPlaceEnv(terminate_on_success=terminate, max_path_length=config.episode_len)
    base = gym_base(gym_env, PlacedReader(), unbounded_observation=True)
    return build_env(sawyer_scene(base, gym_env, DEFAULT_CROP), config)
