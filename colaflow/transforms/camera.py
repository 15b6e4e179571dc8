"""Pinhole camera parameters, shared by simulated (MuJoCo) and real RGB-D cameras.

`CameraParams` uses the OpenCV convention so that a real camera (e.g. a RealSense with its
factory intrinsics and a hand-eye calibrated extrinsic) plugs into `DepthToPointCloud` the same
way a MuJoCo camera does:

- pixel ``(u, v)`` = (column, row), integer coordinates at pixel centres, row 0 at the top;
- camera frame: x right, y down, z forward (depth is the z coordinate);
- ``cam_to_world`` maps camera-frame points to world-frame points (4x4 homogeneous).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

# MuJoCo cameras look along -z with y up; OpenCV cameras look along +z with y down.
_MJ_TO_CV = np.diag([1.0, -1.0, -1.0])


@dataclass
class CameraParams:
    """Intrinsics (3x3, OpenCV K), extrinsic ``cam_to_world`` (4x4) and image size of one camera."""

    intrinsics: np.ndarray
    cam_to_world: np.ndarray
    height: int
    width: int

    def __post_init__(self) -> None:
        self.intrinsics = np.asarray(self.intrinsics, dtype=np.float32)
        self.cam_to_world = np.asarray(self.cam_to_world, dtype=np.float32)
        if self.intrinsics.shape != (3, 3):
            raise ValueError(f"intrinsics must be 3x3, got shape {self.intrinsics.shape}")
        if self.cam_to_world.shape != (4, 4):
            raise ValueError(f"cam_to_world must be 4x4, got shape {self.cam_to_world.shape}")
        if self.height <= 0 or self.width <= 0:
            raise ValueError(f"image size must be positive, got height={self.height}, width={self.width}")

    @classmethod
    def from_pinhole(
        cls,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        cam_to_world: np.ndarray,
        height: int,
        width: int,
    ) -> CameraParams:
        """Build from a real RGB-D camera's intrinsics (pixels, OpenCV convention) and extrinsic.

        ``cam_to_world`` is the 4x4 pose of the optical frame (x right, y down, z forward) in the
        world, e.g. from a hand-eye calibration; ``fx, fy, cx, cy`` are the depth stream's
        intrinsics (``rs.intrinsics`` fields ``fx, fy, ppx, ppy`` for a RealSense).
        """
        k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        return cls(intrinsics=k, cam_to_world=np.asarray(cam_to_world), height=height, width=width)

    @property
    def position(self) -> np.ndarray:
        """Camera centre in the world frame, [3]."""
        return self.cam_to_world[:3, 3]

    def pixel_rays(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """World-frame directions of pixels, scaled so that one unit of depth is one step, [n, 3]."""
        k = self.intrinsics
        x = (np.asarray(cols, np.float64) - k[0, 2]) / k[0, 0]
        y = (np.asarray(rows, np.float64) - k[1, 2]) / k[1, 1]
        cam = np.stack([x, y, np.ones_like(x)], axis=-1)
        return cam @ self.cam_to_world[:3, :3].T.astype(np.float64)


def camera_names(model: mujoco.MjModel) -> list[str]:
    """Names of the cameras a MuJoCo model defines."""
    return [model.camera(i).name for i in range(model.ncam)]


def camera_id(model: mujoco.MjModel, camera: str) -> int:
    """Id of a named camera; ValueError listing the model's cameras if it does not exist."""
    cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cam_id < 0:
        raise ValueError(f"camera {camera!r} not in the model; its cameras are {camera_names(model)}")
    return cam_id


def mujoco_camera_params(
    model: mujoco.MjModel, data: mujoco.MjData, camera: str, height: int, width: int
) -> CameraParams:
    """Parameters of a named MuJoCo camera at its current pose (``data.cam_xpos``, ``cam_xmat``).

    Focal length ``f = H / (2 tan(fovy / 2))`` for both axes (square pixels), principal point at
    the image centre ``((W - 1) / 2, (H - 1) / 2)`` in pixel-centre coordinates. ``data`` must be
    forwarded (``mj_forward``/``mj_step``) for the pose to be current.
    """
    cam_id = camera_id(model, camera)
    if float(np.max(model.cam_sensorsize[cam_id])) > 0:
        raise ValueError(
            f"camera {camera!r} uses a physical sensor (sensorsize/focal); only fovy cameras are supported"
        )
    f = height / (2.0 * math.tan(math.radians(float(model.cam_fovy[cam_id])) / 2.0))
    cam_to_world = np.eye(4)
    cam_to_world[:3, :3] = data.cam_xmat[cam_id].reshape(3, 3) @ _MJ_TO_CV
    cam_to_world[:3, 3] = data.cam_xpos[cam_id]
    return CameraParams.from_pinhole(
        f, f, (width - 1) / 2.0, (height - 1) / 2.0, cam_to_world, height=height, width=width
    )
