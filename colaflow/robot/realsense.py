"""Optional Intel RealSense RGB-D camera (``pip install 'colaflow[realsense]'``; pyrealsense2 is
imported only when a ``RealSenseCamera`` is opened).

``RealSenseCamera.read()`` returns an ``RGBDFrame``: depth in metres (raw z16 x the device's
depth scale; 0 where the camera has no depth), the colour image aligned to the depth stream,
the depth stream's factory intrinsics and a calibrated ``cam_to_world`` (``camera_files``), and
the capture time. ``frame_from_arrays`` holds the conversion itself, so it is tested on recorded
frames without a camera. Use it inside your ``Robot.observe`` (docs/deployment.md).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from colaflow.robot.interface import RGBDFrame
from colaflow.transforms.camera import CameraParams


def intrinsics_to_params(intr: Any, cam_to_world: np.ndarray) -> CameraParams:
    """``CameraParams`` from a ``pyrealsense2.intrinsics`` (fields ``width, height, fx, fy, ppx, ppy``)."""
    return CameraParams.from_pinhole(float(intr.fx), float(intr.fy), float(intr.ppx), float(intr.ppy),
                                     np.asarray(cam_to_world, dtype=np.float64), height=int(intr.height),
                                     width=int(intr.width))


def frame_from_arrays(depth_raw: np.ndarray, depth_scale: float, camera: CameraParams, timestamp: float,
                      color: np.ndarray | None = None, color_format: str = "rgb8") -> RGBDFrame:
    """One RealSense capture as an ``RGBDFrame``.

    Args:
        depth_raw: the z16 depth image [H, W] uint16 (0 = no depth).
        depth_scale: metres per depth unit (``depth_sensor.get_depth_scale()``, 0.001 on D400, 0.00025 on L515).
        camera: the depth stream's parameters (``intrinsics_to_params``).
        timestamp: capture time, seconds on the robot's clock.
        color: the colour image aligned to depth [H, W, 3] uint8, or None.
        color_format: ``rgb8`` or ``bgr8`` (the stream format); ``bgr8`` is flipped to RGB.
    """
    depth_raw = np.asarray(depth_raw)
    if depth_raw.dtype != np.uint16 or depth_raw.ndim != 2:
        raise ValueError(f"RealSense depth must be a z16 [H, W] uint16 image, got {depth_raw.shape} {depth_raw.dtype}")
    if not depth_scale > 0:
        raise ValueError(f"depth_scale must be positive metres per unit, got {depth_scale}")
    depth = depth_raw.astype(np.float32) * np.float32(depth_scale)
    rgb = None
    if color is not None:
        rgb = np.asarray(color)
        if rgb.shape != (*depth.shape, 3) or rgb.dtype != np.uint8:
            raise ValueError(f"colour must be aligned to depth, [{depth.shape[0]}, {depth.shape[1]}, 3] uint8, "
                             f"got {rgb.shape} {rgb.dtype}; align it with rs.align(rs.stream.depth)")
        if color_format == "bgr8":
            rgb = rgb[..., ::-1]
        elif color_format != "rgb8":
            raise ValueError(f"color_format must be rgb8 or bgr8, got {color_format!r}")
        rgb = np.ascontiguousarray(rgb)
    return RGBDFrame(depth=depth, camera=camera, timestamp=float(timestamp), rgb=rgb)


class RealSenseCamera:
    """A RealSense depth + colour stream pair (module docstring).

    Args:
        cam_to_world: the calibrated pose of the depth optical frame (``camera_files.load_camera``).
        width, height, fps: stream settings (the paper: 640x480 at 30 fps).
        serial: the device serial number (several cameras), or None for the only one.
        clock: the robot's clock; frames are stamped with it on arrival.
    """

    def __init__(self, cam_to_world: np.ndarray, *, width: int = 640, height: int = 480, fps: int = 30,
                 serial: str | None = None, clock=time.monotonic):
        try:
            import pyrealsense2 as rs
        except ImportError as err:
            raise ImportError("RealSenseCamera needs pyrealsense2: pip install 'colaflow[realsense]'") from err
        self._rs, self.clock = rs, clock
        cfg = rs.config()
        if serial:
            cfg.enable_device(serial)
        cfg.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        cfg.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        self.pipeline = rs.pipeline()
        profile = self.pipeline.start(cfg)
        self.depth_scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        self.align = rs.align(rs.stream.depth)
        intr = profile.get_stream(rs.stream.depth).as_video_stream_profile().get_intrinsics()
        self.camera = intrinsics_to_params(intr, cam_to_world)

    def read(self, timeout_ms: int = 1000) -> RGBDFrame:
        """The next aligned depth + colour frame."""
        frames = self.align.process(self.pipeline.wait_for_frames(timeout_ms))
        depth, color = frames.get_depth_frame(), frames.get_color_frame()
        return frame_from_arrays(np.asanyarray(depth.get_data()), self.depth_scale, self.camera, self.clock(),
                                 color=np.asanyarray(color.get_data()) if color else None)

    def close(self) -> None:
        self.pipeline.stop()
