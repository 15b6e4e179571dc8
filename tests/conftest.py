"""Shared fixtures: small real datasets recorded from real MuJoCo scenes (cached per session)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))  # recipes are scripts; tests import their functions
os.environ.setdefault("MUJOCO_GL", "egl")
torch.set_num_threads(1)

TASK = "metaworld/door-open-v3"


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """3 successful expert episodes of door-open with every modality (point cloud, wrist, pixels)."""
    from collect_demos import collect

    out = tmp_path_factory.mktemp("data") / "door"
    collect(TASK, 3, out, seed0=100000, progress=False)
    return out


@pytest.fixture(scope="session")
def state_dataset(tmp_path_factory) -> Path:
    """4 successful expert episodes of door-open, state only (fast)."""
    from collect_demos import collect

    out = tmp_path_factory.mktemp("data") / "door_state"
    collect(TASK, 4, out, seed0=100000, modalities=(), progress=False)
    return out


TINY_COLAFLOW = {"id": "colaflow_nowrist", "variant_of": "colaflow", "wrist": False, "latent_dim": 4, "enc_embed_dim": 16,
                 "enc_hidden_dim": 16, "dec_hidden_dim": 32, "local_dim": 32, "center_dim": 16, "pcd_channels": 16,
                 "pcd_blocks": 1, "n_groups": 16, "group_size": 8, "vel_hidden_dim": 32, "vel_blocks": 1,
                 "time_dim": 16}


def train_tiny(dataset: Path, ckpt: Path, method_cfg: dict = TINY_COLAFLOW, steps: int = 2) -> Path:
    """Train a tiny method for a few steps per stage on a real dataset; returns its checkpoint folder."""
    from colaflow import keys
    from colaflow.data.dataset import DemoDataset
    from colaflow.data.windows import WindowIndex, apply_frame_transforms, minmax_stats
    from colaflow.modules.normalizer import MinMaxNormalizer
    from colaflow.policies.base import ShapeMeta
    from colaflow.policies.registry import build_method
    from colaflow.training.trainer import TrainConfig, fit

    torch.manual_seed(0)
    frames = DemoDataset(dataset).frames
    normalizer = MinMaxNormalizer(minmax_stats(frames, [keys.AGENT_POS, keys.ACTION]))
    method = build_method(method_cfg, ShapeMeta(action_dim=4, agent_pos_dim=9, n_obs_steps=2), normalizer)
    frames, extra = apply_frame_transforms(frames, method.frame_transforms())
    windows = WindowIndex(frames, list(method.obs_keys) + extra, 2, 16)
    run_cfg = {"task": TASK, "method": method_cfg, "seed": 0, "env": {"n_obs_steps": 2}}
    meta = {"modalities": [k for k in method.obs_keys if k in (keys.POINT_CLOUD, keys.WRIST_IMAGE, keys.PIXELS)]}
    cfg = TrainConfig(steps={s: steps for s in method.stages}, batch_size=4, seed=0)
    fit(method, windows, cfg, ckpt, run_cfg, meta, progress=False)
    return ckpt


@pytest.fixture(scope="session")
def tiny_checkpoint(tiny_dataset, tmp_path_factory) -> Path:
    """A CoLA-Flow (no wrist) checkpoint trained for 2 steps per stage on `tiny_dataset`."""
    return train_tiny(tiny_dataset, tmp_path_factory.mktemp("ckpt") / "run" / "checkpoint")
