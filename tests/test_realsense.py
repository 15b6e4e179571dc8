"""The RealSense adapter's frame conversion on recorded z16 frames (made here from a MuJoCo render)."""

from __future__ import annotations

import sys
from types import SimpleNamespace

import numpy as np
import pytest

from colaflow.robot.realsense import RealSenseCamera, frame_from_arrays, intrinsics_to_params
from colaflow.transforms.depth_to_pointcloud import DepthToPointCloud, crop_points, unproject_depth


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A 'recorded' RealSense capture: z16 depth at 1 mm per unit with holes, BGR colour, intrinsics."""
    from envs.sim_robot import SimRobot

    robot = SimRobot("metaworld/door-open-v3", episode_len=5, rgb=True)
    try:
        frame = robot.reset(seed=4).rgbd["global"]
        crop = robot.crop
    finally:
        robot.close()
    k = frame.camera.intrinsics
    units = np.round(frame.depth / 0.001)
    raw = np.where(units <= np.iinfo(np.uint16).max, units, 0).astype(np.uint16)  # beyond z16's 65.5 m: no reading
    raw[10:20, 30:60] = 0  # a patch the camera could not see
    path = tmp_path_factory.mktemp("rs") / "capture.npz"
    np.savez(path, depth=raw, color_bgr=frame.rgb[..., ::-1], fx=k[0, 0], fy=k[1, 1], ppx=k[0, 2], ppy=k[1, 2],
             width=frame.camera.width, height=frame.camera.height, pose=frame.camera.cam_to_world)
    return path, frame, crop


def test_recorded_z16_frame_converts_to_metres_rgb_and_the_simulated_cloud(recording):
    path, truth, (lo, hi) = recording
    rec = np.load(path)
    intr = SimpleNamespace(**{k: rec[k].item() for k in ("fx", "fy", "ppx", "ppy", "width", "height")})
    camera = intrinsics_to_params(intr, rec["pose"])
    frame = frame_from_arrays(rec["depth"], 0.001, camera, timestamp=12.5, color=rec["color_bgr"], color_format="bgr8")
    assert frame.depth.dtype == np.float32 and frame.timestamp == 12.5
    seen = rec["depth"] > 0
    np.testing.assert_allclose(frame.depth[seen], truth.depth[seen], atol=0.0005 + 1e-6)  # half a unit of 1 mm
    assert (frame.depth[~seen] == 0).all()
    np.testing.assert_array_equal(frame.rgb, truth.rgb)  # BGR flipped back
    np.testing.assert_allclose(camera.intrinsics, truth.camera.intrinsics, rtol=1e-6)
    cloud = DepthToPointCloud(camera, crop_min=lo, crop_max=hi, n_points=512).cloud(frame.depth)
    # same crop/FPS path: every real-camera point lies on the simulated surface (1 mm depth steps)
    surface = crop_points(unproject_depth(truth.depth, truth.camera), lo, hi)
    d = np.sqrt(((cloud[:, None] - surface[None]) ** 2).sum(-1).min(1))
    assert cloud.shape == (512, 3) and d.max() < 0.01 and np.median(d) < 0.002


def test_bad_frames_are_refused_with_the_fix(recording):
    path, truth, _ = recording
    rec = np.load(path)
    with pytest.raises(ValueError, match="z16"):
        frame_from_arrays(rec["depth"].astype(np.float32), 0.001, truth.camera, 0.0)
    with pytest.raises(ValueError, match="align it"):
        frame_from_arrays(rec["depth"], 0.001, truth.camera, 0.0, color=rec["color_bgr"][:-1])


def test_pyrealsense2_is_imported_only_when_a_camera_opens(monkeypatch):
    assert "pyrealsense2" not in sys.modules
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # as if not installed
    with pytest.raises(ImportError, match=r"colaflow\[realsense\]"):
        RealSenseCamera(np.eye(4))
