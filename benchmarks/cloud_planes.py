"""Does a flat surface eat the point cloud? Per MetaWorld task: the table top under the workspace and the
share of the cloud's points on the most populated horizontal slab.

    python benchmarks/cloud_planes.py [--tasks metaworld/hand-insert-v3 ...] [--seed 0] [--default-box]

For each task the env is reset with ``--seed`` and its point cloud (512 points after cropping and farthest
point sampling) is binned by height in 6 mm slabs between 0 and 0.3 m. A slab holding most of the points
is a surface the crop box kept (a raised table top): the object is then a handful of points. The table top
is ``envs.metaworld_env.table_top_z`` (vertical rays); the crop floor is the task's ``point_cloud_crop``
(``--default-box``: the suite's default box for every task, as before raised tables got their own).
Writes a Markdown table to stdout (docs/pointcloud.md, "Raised tables").
"""

from __future__ import annotations

import argparse

import mujoco
import torch

import envs
from colaflow import keys
from envs.config import EnvConfig
from envs.metaworld_env import DEFAULT_CROP, table_top_z


def task_row(task: str, seed: int, default_box: bool = False) -> dict:
    box = DEFAULT_CROP if default_box else envs.point_cloud_crop(task)
    config = EnvConfig(modalities=(keys.POINT_CLOUD,), crop_min=box[0], crop_max=box[1])
    env = envs.make_env(task, seed=seed, config=config)
    try:
        td = env.reset()
        inner = env.base_env._env.unwrapped
        mujoco.mj_forward(inner.model, inner.data)
        top = table_top_z(inner.model, inner.data)
    finally:
        env.close()
    z = td[keys.POINT_CLOUD][-1, :, 2]
    counts = torch.histc(z, bins=50, min=0.0, max=0.3)
    slab = int(counts.argmax())
    return {"task": task, "table_top": top, "floor": box[0][2],
            "slab_z": 0.006 * slab, "slab_share": float(counts[slab]) / len(z)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", nargs="*", default=None, help="default: every MetaWorld task")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--default-box", action="store_true", help="crop every task to the suite's default box")
    args = ap.parse_args()
    tasks = args.tasks or [t for t in envs.list_tasks() if t.startswith("metaworld/")]
    print("| task | table top (m) | crop floor (m) | fullest 6 mm slab (m) | points on it (%) |")
    print("|---|---:|---:|---:|---:|")
    for t in tasks:
        r = task_row(t, args.seed, args.default_box)
        print(f"| {r['task']} | {r['table_top']:.3f} | {r['floor']:.3f} | {r['slab_z']:.3f} | "
              f"{100 * r['slab_share']:.0f} |", flush=True)


if __name__ == "__main__":
    main()
