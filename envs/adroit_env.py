"""Adroit door / hammer / pen / relocate (`AdroitHand<Task>-v1`) as TorchRL envs, with added cameras.

The stock Adroit XMLs have no camera that frames the whole workspace for a point cloud (DP3 added
a `top` camera) and none on the hand. At load time the package's own XML is read with `MjSpec`,
two cameras are added, and the env is built on the compiled result (no modified copy of any
package file):

- `top`: fixed, above the table on the arm's side, tilted toward the objects; it sees the hand,
  the objects and targets of all four tasks;
- `wrist`: mounted on the `palm` body, just off the palm surface, looking out of the palm toward
  where the fingers close (the object under the hand).

Success is the env's own flag, judged at the final step (`envs.success_mode`), so episodes do not
end at success by default.
"""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import gymnasium_robotics  # noqa: F401  (registers AdroitHand*-v1)
import mujoco
import numpy as np
from gymnasium_robotics.envs.adroit_hand import (
    AdroitHandDoorEnv,
    AdroitHandHammerEnv,
    AdroitHandPenEnv,
    AdroitHandRelocateEnv,
)
from torchrl.envs import TransformedEnv

from envs.config import EnvConfig
from envs.stack import Scene, SuccessReader, build_env, gym_base

GYM_IDS = {
    "door": ("AdroitHandDoor-v1", AdroitHandDoorEnv),
    "hammer": ("AdroitHandHammer-v1", AdroitHandHammerEnv),
    "pen": ("AdroitHandPen-v1", AdroitHandPenEnv),
    "relocate": ("AdroitHandRelocate-v1", AdroitHandRelocateEnv),
}

GLOBAL_CAMERA = "top"
GLOBAL_CAMERA_POSE = {"pos": (0.0, -0.5, 1.2), "target": (0.0, -0.05, 0.15), "fovy": 55.0}
WRIST_CAMERA = "wrist"
GRASP_SITE = "S_grasp"  # the palm site the point cloud's focus samples around (EnvConfig.focus_points)
# In the palm body's frame: fingers point along +z, the palm surface faces -y.
WRIST_CAMERA_POSE = {"pos": (0.011, -0.03, 0.0), "target": (0.011, -0.25, 0.25), "up": (0.0, 0.0, 1.0), "fovy": 90.0}

# World-frame box (metres): the table top (z = 0) and everything below it are dropped, as is the
# background beyond the table's edges (x, y in [-0.45, 0.45]); the hand reaches over the table from
# y = -0.7. The forearm behind y = -0.55 is dropped too.
DEFAULT_CROP = ((-0.45, -0.55, 0.005), (0.45, 0.45, 0.8))
TASK_CROPS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {}


def look_at_quat(pos, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Quaternion of a MuJoCo camera at `pos` looking at `target` (cameras look along -z, y up)."""
    forward = np.asarray(target, float) - np.asarray(pos, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, forward)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.stack([right, cam_up, -forward], axis=1).reshape(-1))
    return quat


def add_cameras(spec: mujoco.MjSpec) -> mujoco.MjSpec:
    """Add the global `top` and palm-mounted `wrist` cameras to an Adroit model spec (in place)."""
    top = spec.worldbody.add_camera()
    top.name = GLOBAL_CAMERA
    top.pos = GLOBAL_CAMERA_POSE["pos"]
    top.quat = look_at_quat(GLOBAL_CAMERA_POSE["pos"], GLOBAL_CAMERA_POSE["target"])
    top.fovy = GLOBAL_CAMERA_POSE["fovy"]
    wrist = spec.body("palm").add_camera()
    wrist.name = WRIST_CAMERA
    wrist.pos = WRIST_CAMERA_POSE["pos"]
    wrist.quat = look_at_quat(WRIST_CAMERA_POSE["pos"], WRIST_CAMERA_POSE["target"], WRIST_CAMERA_POSE["up"])
    wrist.fovy = WRIST_CAMERA_POSE["fovy"]
    return spec


def _initialize_simulation(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
    # Replaces MujocoEnv._initialize_simulation: same model file, plus the cameras.
    model = add_cameras(mujoco.MjSpec.from_file(self.fullpath)).compile()
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
    return model, mujoco.MjData(model)


def with_cameras(cls: type) -> type:
    """Subclass of an Adroit env class whose model has the added cameras."""
    return type(f"{cls.__name__}WithCameras", (cls,), {"_initialize_simulation": _initialize_simulation})


def make_gym_env(name: str, config: EnvConfig) -> gym.Env:
    """`gym.make` of the registered `AdroitHand<Task>-v1` spec, built on the camera-augmented class."""
    gym_id, cls = GYM_IDS[name]
    spec = dataclasses.replace(gym.spec(gym_id), entry_point=with_cameras(cls))
    return gym.make(spec, max_episode_steps=config.episode_len, disable_env_checker=True)


def _hand_qpos_reader(inner):
    """Reads the actuated (arm + hand) joint positions, qpos[:n_hand] in the Adroit models."""
    model = inner.model
    qadr = model.jnt_qposadr[model.actuator_trnid[:, 0]]
    return (lambda: inner.data.qpos[qadr].copy()), len(qadr)


def gripper_reader(inner):
    """The palm's grasp site, where a focused cloud samples (`Scene.gripper`; a copy per call)."""
    sid = inner.model.site(GRASP_SITE).id
    return lambda: inner.data.site_xpos[sid].copy()


def make_adroit_env(name: str, *, seed: int | None, config: EnvConfig) -> TransformedEnv:
    """TorchRL env of Adroit task `name` (keys and transforms: `envs.make_env`)."""
    if config.terminate_on_success:
        raise ValueError("Adroit success is judged at the final step; terminate_on_success=True is not supported.")
    gym_env = make_gym_env(name, config)
    base = gym_base(gym_env, SuccessReader())
    inner = gym_env.unwrapped
    read_qpos, n_hand = _hand_qpos_reader(inner)
    crop_min, crop_max = TASK_CROPS.get(name, DEFAULT_CROP)
    scene = Scene(
        base_env=base,
        model_data=lambda: (inner.model, inner.data),
        agent_pos=read_qpos,
        agent_pos_dim=n_hand,
        pc_camera=GLOBAL_CAMERA,
        wrist_camera=WRIST_CAMERA,
        pixels_camera=GLOBAL_CAMERA,
        crop_min=crop_min,
        crop_max=crop_max,
        gripper=gripper_reader(inner),
    )
    return build_env(scene, config)
