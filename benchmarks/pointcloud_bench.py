"""Per-frame cost of the observation pipeline on a MetaWorld scene (CPU, Mesa EGL).

Times depth render -> unprojection -> crop -> FPS for the global camera, and the two small RGB
renders (wrist and global), over ``--frames`` env steps with random actions; prints a markdown
table of medians (and p90). ``--focus-points K`` also times the focused sampling of the same
frames (``focus_sample``: K of the points within ``--focus-radius`` of the gripper's tcp centre).
Usage:

    .venv/bin/python benchmarks/pointcloud_bench.py --frames 200 [--focus-points 128]
"""

from __future__ import annotations

import argparse
import os
import platform
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import metaworld  # noqa: E402, F401  (registers Meta-World/MT1)
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from colaflow.transforms import (  # noqa: E402
    MujocoCameraRenderer,
    crop_points,
    farthest_point_sample,
    focus_sample,
    gym_model_data,
    unproject_depth,
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="assembly-v3")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--size", type=int, default=128, help="depth image side")
    ap.add_argument("--n-points", type=int, default=512)
    ap.add_argument("--rgb-size", type=int, default=84)
    ap.add_argument("--focus-points", type=int, default=0, help="also time focus_sample with this many focus points")
    ap.add_argument("--focus-radius", type=float, default=0.1)
    ap.add_argument("--crop-min", type=float, nargs=3, default=(-0.5, 0.35, 0.005))
    ap.add_argument("--crop-max", type=float, nargs=3, default=(0.5, 1.0, 0.5))
    args = ap.parse_args()
    torch.set_num_threads(1)

    env = gym.make("Meta-World/MT1", env_name=args.task, seed=0)
    env.reset(seed=0)
    model, data = gym_model_data(env)
    model.cam_pos[model.camera("corner2").id] = (0.6, 0.295, 0.8)  # DP3's corner2 placement
    mujoco.mj_forward(model, data)
    env.action_space.seed(0)

    s, rs = args.size, args.rgb_size
    times: dict[str, list[float]] = {
        k: [] for k in ("depth", "unproject", "crop", "fps", "total", "wrist", "rgb", "focus")
    }
    n_cropped = []
    with (
        MujocoCameraRenderer(model, data, "corner2", s, s) as depth_cam,
        MujocoCameraRenderer(model, data, "gripperPOV", rs, rs) as wrist_cam,
        MujocoCameraRenderer(model, data, "corner2", rs, rs) as rgb_cam,
    ):
        for i in range(args.frames + 5):  # 5 warm-up frames
            env.step(env.action_space.sample())
            t0 = time.perf_counter()
            depth = depth_cam.depth()
            params = depth_cam.camera_params()
            t1 = time.perf_counter()
            pts = unproject_depth(depth, params)
            t2 = time.perf_counter()
            pts = crop_points(pts, args.crop_min, args.crop_max)
            t3 = time.perf_counter()
            farthest_point_sample(pts, args.n_points)
            t4 = time.perf_counter()
            wrist_cam.rgb()
            t5 = time.perf_counter()
            rgb_cam.rgb()
            t6 = time.perf_counter()
            if args.focus_points:
                focus_sample(pts, args.n_points, env.unwrapped.tcp_center, args.focus_points, args.focus_radius)
            t7 = time.perf_counter()
            if i < 5:
                continue
            for k, v in zip(
                times, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0, t5 - t4, t6 - t5, t7 - t6), strict=True
            ):
                v_ms = v * 1e3
                times[k].append(v_ms)
            n_cropped.append(len(pts))
    env.close()

    labels = {
        "depth": f"depth render {s}x{s} (corner2)",
        "unproject": f"unproject {s * s} px",
        "crop": "workspace crop",
        "fps": f"FPS to {args.n_points} (fpsample)",
        "total": "**point cloud total**",
        "wrist": f"wrist RGB {rs}x{rs} (gripperPOV)",
        "rgb": f"global RGB {rs}x{rs} (corner2)",
    }
    if args.focus_points:
        labels["focus"] = f"FPS to {args.n_points}, {args.focus_points} within {args.focus_radius} m of the gripper (focus_sample)"
    print(f"task {args.task}, {args.frames} frames, points in crop: median {int(np.median(n_cropped))}")
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"torch threads {torch.get_num_threads()}, MUJOCO_GL={os.environ['MUJOCO_GL']}"
    )
    print("\n| stage | median ms | p90 ms |\n|---|---|---|")
    for k, label in labels.items():
        print(f"| {label} | {np.median(times[k]):.2f} | {np.percentile(times[k], 90):.2f} |")


if __name__ == "__main__":
    main()
