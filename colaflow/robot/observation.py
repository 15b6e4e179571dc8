"""Robot observations -> the policy's TensorDict, through the same crop/FPS path as simulation.

``ObservationBuilder`` turns one ``RobotObservation`` into the keys a checkpoint reads
(``agent_pos``, ``point_cloud``, ``wrist_image``, ``pixels``), each with the ``n_obs_steps``
history dim that ``envs.make_env`` gives (the first frame of an episode repeated, like TorchRL's
``CatFrames(padding="same")``), and ``is_init`` for the chunk executor. The point cloud is made by
``DepthToPointCloud.cloud`` (unproject with the frame's calibrated camera, workspace crop,
farthest point sampling), exactly as in the simulated envs; images are resized to the policy's
size with antialiasing when the camera gives another size.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict

from colaflow import keys
from colaflow.robot.interface import RobotObservation
from colaflow.transforms.depth_to_pointcloud import DepthToPointCloud
from colaflow.transforms.image import resize_uint8


class ObservationError(RuntimeError):
    """An observation the policy must not act on (missing sensor, NaN/inf values); the loop stops."""


def to_chw(image: np.ndarray, size: int) -> torch.Tensor:
    """[H, W, 3] uint8 -> [3, size, size] uint8 (antialiased bilinear resize when the size differs)."""
    x = torch.as_tensor(np.ascontiguousarray(image))
    if x.dtype != torch.uint8 or x.dim() != 3 or x.shape[-1] != 3:
        raise ObservationError(f"an RGB image must be [H, W, 3] uint8, got {tuple(x.shape)} {x.dtype}")
    return resize_uint8(x.permute(2, 0, 1), size)


class ObservationBuilder:
    """Per-step policy input from robot observations (module docstring).

    Args:
        obs_keys: keys the policy reads (a checkpoint's ``meta["obs_keys"]`` or modalities + agent_pos).
        n_obs_steps: history length.
        crop_min, crop_max: world-frame workspace box of the point cloud (metres).
        n_points: points per cloud; image_size: side of ``wrist_image``/``pixels``.
        focus_points, focus_radius: points of the cloud sampled around ``RobotObservation.gripper_xyz``
            (a checkpoint's ``point_cloud_focus``; docs/pointcloud.md "Focus"); 0: plain FPS.
        camera: which ``RobotObservation.rgbd`` entry gives the point cloud and ``pixels``.
    """

    def __init__(self, obs_keys: Sequence[str], n_obs_steps: int, *, crop_min: Sequence[float] | None = None,
                 crop_max: Sequence[float] | None = None, n_points: int = 512, image_size: int = 84,
                 camera: str = "global", focus_points: int = 0, focus_radius: float = 0.1):
        self.obs_keys = [k for k in obs_keys if k in (keys.AGENT_POS, keys.POINT_CLOUD, keys.WRIST_IMAGE, keys.PIXELS)]
        if keys.AGENT_POS not in self.obs_keys:
            self.obs_keys.insert(0, keys.AGENT_POS)
        self.n_obs_steps, self.image_size, self.camera = int(n_obs_steps), int(image_size), camera
        self.to_cloud = None
        if keys.POINT_CLOUD in self.obs_keys:
            if crop_min is None:
                raise ValueError("the policy reads a point cloud: give the workspace crop box (crop_min, crop_max)")
            self.to_cloud = DepthToPointCloud(lambda: None, crop_min=crop_min, crop_max=crop_max, n_points=n_points,
                                              focus=lambda: self._gripper, focus_points=focus_points,
                                              focus_radius=focus_radius)
        self._gripper: np.ndarray | None = None
        self._history: deque[dict[str, torch.Tensor]] = deque(maxlen=self.n_obs_steps)

    def reset(self) -> None:
        """Start a new episode: the next frame fills the whole history and sets ``is_init``."""
        self._history.clear()

    def frame(self, obs: RobotObservation) -> dict[str, torch.Tensor]:
        """This step's tensors without history (what a dataset frame stores)."""
        pos = np.asarray(obs.proprio, dtype=np.float32).reshape(-1)
        if not np.isfinite(pos).all():
            raise ObservationError(f"proprioception contains NaN/inf: {pos.tolist()}")
        out = {keys.AGENT_POS: torch.from_numpy(pos.copy())}
        rgbd = obs.rgbd.get(self.camera)
        if (self.to_cloud is not None or keys.PIXELS in self.obs_keys) and rgbd is None:
            raise ObservationError(f"the policy needs the RGB-D camera {self.camera!r}; the robot gave {list(obs.rgbd)}")
        if self.to_cloud is not None:
            if self.to_cloud.focus_points:
                gripper = None if obs.gripper_xyz is None else np.asarray(obs.gripper_xyz, np.float32).reshape(3)
                if gripper is None or not np.isfinite(gripper).all():
                    raise ObservationError("the policy's clouds are sampled around the gripper (focus_points="
                                           f"{self.to_cloud.focus_points}); the robot gave gripper_xyz="
                                           f"{obs.gripper_xyz}: report the tool centre in the cameras' world frame")
                self._gripper = gripper
            try:
                cloud = self.to_cloud.cloud(rgbd.depth, rgbd.camera)
            except ValueError as err:  # no valid depth inside the crop box
                raise ObservationError(str(err)) from err
            out[keys.POINT_CLOUD] = torch.from_numpy(np.ascontiguousarray(cloud, dtype=np.float32))
        if keys.WRIST_IMAGE in self.obs_keys:
            if obs.wrist_rgb is None:
                raise ObservationError("the policy needs the wrist RGB image; the robot gave none")
            out[keys.WRIST_IMAGE] = to_chw(obs.wrist_rgb, self.image_size)
        if keys.PIXELS in self.obs_keys:
            if rgbd.rgb is None:
                raise ObservationError(f"the policy needs the colour image of camera {self.camera!r}")
            out[keys.PIXELS] = to_chw(rgbd.rgb, self.image_size)
        return out

    def push(self, frame: dict[str, torch.Tensor]) -> TensorDict:
        """Add this step's frame; the policy's TensorDict (batch size []): history keys and ``is_init`` [1]."""
        first = not self._history
        if first:
            self._history.extend([frame] * self.n_obs_steps)
        else:
            self._history.append(frame)
        td = TensorDict({k: torch.stack([f[k] for f in self._history]) for k in frame}, batch_size=[])
        td.set(keys.IS_INIT, torch.tensor([first]))
        return td

    def __call__(self, obs: RobotObservation) -> TensorDict:
        """``push(frame(obs))``."""
        return self.push(self.frame(obs))
