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
