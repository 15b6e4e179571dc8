"""TorchRL transforms: MuJoCo camera rendering, depth -> point cloud, FPS grouping (docs/pointcloud.md);
`ObservationTransform` (observation.py) is the base of the two point-cloud transforms."""

from colaflow.transforms.camera import CameraParams, camera_names, mujoco_camera_params
from colaflow.transforms.depth_to_pointcloud import (
    DepthToPointCloud,
    crop_points,
    farthest_point_sample,
    focus_sample,
    focus_setting,
    unproject_depth,
)
from colaflow.transforms.fps_group import FPSGroup, fps_group, torch_farthest_point_sample
from colaflow.transforms.render import MujocoCameraRenderer, MujocoRender, gym_model_data

__all__ = [
    "CameraParams",
    "DepthToPointCloud",
    "FPSGroup",
    "MujocoCameraRenderer",
    "MujocoRender",
    "camera_names",
    "crop_points",
    "farthest_point_sample",
    "focus_sample",
    "focus_setting",
    "fps_group",
    "gym_model_data",
    "mujoco_camera_params",
    "torch_farthest_point_sample",
    "unproject_depth",
]
