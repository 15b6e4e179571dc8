"""Shared fixtures: small real datasets recorded from real MuJoCo scenes (cached per session)."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path
from types import ModuleType

import pytest
import torch
from tensordict.nn import TensorDictModule

from colaflow import keys

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("MUJOCO_GL", "egl")
torch.set_num_threads(1)

TASK = "metaworld/door-open-v3"


class CountingChunkPolicy(TensorDictModule):
    """A chunk policy for executor tests: chunk [.., 16, A] from ``agent_pos``, action[0] = index in the chunk
    / 100, action[1] = call number / 100 (so an executed action says which chunk and entry it came from)."""

    def __init__(self, action_dim: int = 4):
        self.calls = 0

        def chunk(pos):
            self.calls += 1
            a = torch.zeros(*pos.shape[:-2], 16, action_dim)
            a[..., 0] = torch.arange(16) / 100
            a[..., 1] = self.calls / 100
            return a

        super().__init__(chunk, in_keys=[keys.AGENT_POS], out_keys=[keys.ACTION_CHUNK])


def load_script(relpath: str) -> ModuleType:
    """A script of the repo (``recipes/evaluate.py``, ``benchmarks/...``) as a module, without adding its
    folder to ``sys.path`` (its ``__main__`` block does not run)."""
    path = ROOT / relpath
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """3 successful expert episodes of door-open with every modality (point cloud, wrist, pixels)."""
    from envs.collect import collect

    out = tmp_path_factory.mktemp("data") / "door"
    collect(TASK, 3, out, seed0=100000, progress=False)
    return out


@pytest.fixture(scope="session")
def state_dataset(tmp_path_factory) -> Path:
    """4 successful expert episodes of door-open, state only (fast)."""
    from envs.collect import collect

    out = tmp_path_factory.mktemp("data") / "door_state"
    collect(TASK, 4, out, seed0=100000, modalities=(), progress=False)
    return out


TINY_COLAFLOW = {"id": "colaflow_nowrist", "variant_of": "colaflow", "wrist": False, "latent_dim": 4, "enc_embed_dim": 16,
                 "enc_hidden_dim": 16, "dec_hidden_dim": 32, "local_dim": 32, "center_dim": 16, "pcd_channels": 16,
                 "pcd_blocks": 1, "n_groups": 16, "group_size": 8, "vel_hidden_dim": 32, "vel_blocks": 1,
                 "time_dim": 16}


def train_tiny(dataset: Path, ckpt: Path, method_cfg: dict = TINY_COLAFLOW, steps: int = 2) -> Path:
    """Train a tiny method for a few steps per stage on a real dataset, built as the main recipe builds
    its runs (``colaflow.training.setup.build_run``), recording the paper's executor (8 actions of each chunk,
    one chunk open loop); returns its checkpoint folder."""
    from colaflow.training.setup import build_run
    from colaflow.training.trainer import TrainConfig, fit

    torch.manual_seed(0)
    run = build_run(method_cfg, dataset, n_obs_steps=2)
    run_cfg = {"task": TASK, "method": method_cfg, "seed": 0, "env": {"n_obs_steps": 2},
               "executor": {"replan_interval": 8, "temporal_ensemble": None}}  # the paper's executor: 8 of 16, one chunk
    cfg = TrainConfig(steps={s: steps for s in run.method.stages}, batch_size=4, seed=0)
    fit(run.method, run.train, cfg, ckpt, run_cfg, run.meta, progress=False)
    return ckpt


@pytest.fixture(scope="session")
def tiny_checkpoint(tiny_dataset, tmp_path_factory) -> Path:
    """A CoLA-Flow (no wrist) checkpoint trained for 2 steps per stage on `tiny_dataset`."""
    return train_tiny(tiny_dataset, tmp_path_factory.mktemp("ckpt") / "run" / "checkpoint")
