"""Calibration files -> CameraParams -> DepthToPointCloud, against known geometry."""

from __future__ import annotations

import json

import numpy as np
import pytest

from colaflow.transforms.camera import CameraParams
from colaflow.transforms.camera_files import (
    CameraFileError,
    load_camera,
    read_extrinsic,
    read_intrinsics,
    read_rs_extrinsic,
    write_camera,
)
from colaflow.transforms.depth_to_pointcloud import DepthToPointCloud, unproject_depth

# The layout rs-enumerate-devices -c prints (librealsense tools/enumerate-devices): one block per
# stream and resolution, then every stream-to-stream extrinsic.
RS_LISTING = """Device info:
    Name                          : \tIntel RealSense D435

Intrinsic Parameters:

 Intrinsic of "Depth" / 424x240 / {Z16}
  Width:      \t424
  Height:     \t240
  PPX:        \t212.1
  PPY:        \t119.5
  Fx:         \t211.9
  Fy:         \t211.9
  Distortion: \tBrown Conrady
  Coeffs:     \t0  \t0  \t0  \t0  \t0
  FOV (deg):  \t90.03 x 59.03

 Intrinsic of "Depth" / 640x480 / {Z16}
  Width:      \t640
  Height:     \t480
  PPX:        \t321.713562011719
  PPY:        \t238.167907714844
  Fx:         \t383.804229736328
  Fy:         \t383.804229736328
  Distortion: \tBrown Conrady
  Coeffs:     \t0  \t0  \t0  \t0  \t0
  FOV (deg):  \t79.64 x 64.04

 Intrinsic of "Color" / 640x480 / {BGR8/RGB8}
  Width:      \t640
  Height:     \t480
  PPX:        \t318.2
  PPY:        \t242.9
  Fx:         \t615.1
  Fy:         \t615.3
  Distortion: \tInverse Brown Conrady
  Coeffs:     \t0.01  \t-0.02  \t0  \t0  \t0
  FOV (deg):  \t54.97 x 42.63


Extrinsic Parameters:
Extrinsic from "Depth"\t  To\t  "Color" :
 Rotation Matrix:
   0.99998      -0.0055     0.0012
   0.0055        0.99998   -0.0031
  -0.0012        0.0031     0.99999

 Translation Vector: 0.0147  0.0003  -0.0002

"""


def _down_camera(h: int = 4, w: int = 6, height: float = 1.0) -> CameraParams:
    """A camera at (0, 0, height) looking straight down: optical x = world x, y = -world y, z = -world z."""
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])
    pose[2, 3] = height
    return CameraParams.from_pinhole(2.0, 2.0, (w - 1) / 2, (h - 1) / 2, pose, height=h, width=w)


def test_written_camera_file_round_trips_and_unprojects_a_plane_to_known_points(tmp_path):
    params = _down_camera()
    path = write_camera(tmp_path / "cam.json", params, depth_scale=0.001)
    loaded, intr = load_camera(path)
    assert intr.depth_scale == 0.001 and (intr.width, intr.height) == (6, 4)
    np.testing.assert_allclose(loaded.intrinsics, params.intrinsics)
    np.testing.assert_allclose(loaded.cam_to_world, params.cam_to_world)
    pts = unproject_depth(np.full((4, 6), 1.0, np.float32), loaded).reshape(4, 6, 3)
    np.testing.assert_allclose(pts[..., 2], 0.0, atol=1e-6)  # a flat floor 1 m below
    # pixel (row 0, col 0) is 2.5 px left of and 1.5 px above the centre: x = -2.5/2, y = +1.5/2
    np.testing.assert_allclose(pts[0, 0], [-1.25, 0.75, 0.0], atol=1e-6)
    np.testing.assert_allclose(pts[3, 5], [1.25, -0.75, 0.0], atol=1e-6)


def test_rs_enumerate_devices_listing_picks_the_stream_and_resolution(tmp_path):
    path = tmp_path / "d435.txt"
    path.write_text(RS_LISTING)
    intr = read_intrinsics(path, stream="Depth", width=640, height=480)
    assert (intr.width, intr.height) == (640, 480)
    assert intr.fx == pytest.approx(383.804229736328) and intr.cx == pytest.approx(321.713562011719)
    assert intr.cy == pytest.approx(238.167907714844) and intr.distortion == [0, 0, 0, 0, 0]
    assert read_intrinsics(path, stream="Depth", width=424).fx == pytest.approx(211.9)
    color = read_intrinsics(path, stream="Color")
    assert color.fy == pytest.approx(615.3) and color.distortion[:2] == [0.01, -0.02]
    with pytest.raises(CameraFileError, match="Depth 424x240"):
        read_intrinsics(path, stream="Depth", width=1280, height=720)
    with pytest.raises(CameraFileError, match="distortion"):
        load_camera(path, tmp_path / "unused.json", stream="Color")
    d2c = read_rs_extrinsic(path, "Depth", "Color")
    np.testing.assert_allclose(d2c[:3, 3], [0.0147, 0.0003, -0.0002])
    np.testing.assert_allclose(d2c[0, :3], [0.99998, -0.0055, 0.0012])
    np.testing.assert_allclose(d2c[2, :3], [-0.0012, 0.0031, 0.99999])


def test_depth_pose_from_a_colour_hand_eye_calibration(tmp_path):
    (tmp_path / "d435.txt").write_text(RS_LISTING)
    # easy_handeye result: colour optical frame 0.5 m above the base, rotated half a turn about x
    (tmp_path / "handeye.yaml").write_text(
        "transformation:\n  x: 0.1\n  y: 0.2\n  z: 0.5\n  qx: 1.0\n  qy: 0.0\n  qz: 0.0\n  qw: 0.0\n")
    color_to_world = read_extrinsic(tmp_path / "handeye.yaml")
    np.testing.assert_allclose(color_to_world[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    d2c = read_rs_extrinsic(tmp_path / "d435.txt")
    params, _ = load_camera(tmp_path / "d435.txt", tmp_path / "handeye.yaml", width=640, height=480,
                            depth_to_extrinsic_frame=d2c)
    np.testing.assert_allclose(params.cam_to_world, color_to_world @ d2c, atol=1e-6)
    # the depth camera's centre is the colour camera's, moved by the depth->colour translation
    np.testing.assert_allclose(params.position, (color_to_world @ np.append(d2c[:3, 3], 1.0))[:3], atol=1e-6)


def test_ros_camera_info_in_both_layouts(tmp_path):
    calib = tmp_path / "calib.yaml"
    calib.write_text("image_width: 640\nimage_height: 480\ncamera_name: depth\n"
                     "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [380.0, 0.0, 320.5, 0.0, 381.0, 240.5, 0.0, 0.0, 1.0]\n"
                     "distortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n"
                     "  data: [0.0, 0.0, 0.0, 0.0, 0.0]\n")
    echoed = tmp_path / "info.yaml"
    echoed.write_text("height: 480\nwidth: 640\ndistortion_model: plumb_bob\nd: [0.0, 0.0, 0.0, 0.0, 0.0]\n"
                      "k: [380.0, 0.0, 320.5, 0.0, 381.0, 240.5, 0.0, 0.0, 1.0]\n")
    for path in (calib, echoed):
        intr = read_intrinsics(path)
        assert (intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height) == (380.0, 381.0, 320.5, 240.5, 640, 480)


def test_extrinsic_files_quaternion_and_matrix_agree_and_bad_ones_are_refused(tmp_path):
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)  # 90 degrees about z
    (tmp_path / "q.json").write_text(json.dumps({"translation": [1, 2, 3], "rotation": [0, 0, s, c]}))
    m = read_extrinsic(tmp_path / "q.json")
    np.testing.assert_allclose(m[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(m[:3, 3], [1, 2, 3])
    (tmp_path / "m.json").write_text(json.dumps({"cam_to_world": m.tolist()}))
    np.testing.assert_allclose(read_extrinsic(tmp_path / "m.json"), m)
    bad = m.copy()
    bad[:3, :3] *= 2
    (tmp_path / "bad.json").write_text(json.dumps({"cam_to_world": bad.tolist()}))
    with pytest.raises(CameraFileError, match="not orthonormal"):
        read_extrinsic(tmp_path / "bad.json")
    (tmp_path / "none.json").write_text(json.dumps({"hello": 1}))
    with pytest.raises(CameraFileError, match="unknown camera file format"):
        read_intrinsics(tmp_path / "none.json")


def test_camera_from_file_gives_the_same_cloud_as_the_simulated_camera(tmp_path):
    """A MuJoCo camera written to a file and read back crops and samples the same cloud."""
    import envs
    from envs.sim_robot import SimRobot

    robot = SimRobot("metaworld/door-open-v3", episode_len=5)
    try:
        obs = robot.reset(seed=2)
        frame = obs.rgbd["global"]
        path = write_camera(tmp_path / "corner2.json", frame.camera)
        params, _ = load_camera(path)
        lo, hi = robot.crop
        cloud = DepthToPointCloud(params, crop_min=lo, crop_max=hi, n_points=512).cloud(frame.depth)
        env = envs.make_env("metaworld/door-open-v3", modalities=("point_cloud",), seed=2)
        ref = env.reset().get("point_cloud")[-1].numpy()
        env.close()
    finally:
        robot.close()
    np.testing.assert_allclose(cloud, ref, atol=1e-5)
    # pixels without depth (RealSense writes 0) are dropped, not unprojected to the camera centre
    holes = frame.depth.copy()
    holes[::2] = 0.0
    sparse = DepthToPointCloud(params, crop_min=lo, crop_max=hi, n_points=512).cloud(holes)
    assert np.linalg.norm(sparse - params.position, axis=-1).min() > 0.05
