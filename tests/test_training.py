"""Two-stage training, checkpoints and exact resume, on a real tiny demonstration dataset."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from colaflow import keys
from colaflow.data.dataset import DemoDataset
from colaflow.data.windows import WindowIndex, minmax_stats
from colaflow.io.checkpoint import CheckpointError, check_compatible, load_checkpoint, read_meta
from colaflow.modules.normalizer import MinMaxNormalizer
from colaflow.policies.base import ShapeMeta
from colaflow.policies.registry import build_method
from colaflow.training.trainer import TrainConfig, TrainingInterrupted, fit

SMALL = {"id": "colaflow_nowrist", "variant_of": "colaflow", "wrist": False, "latent_dim": 4, "enc_embed_dim": 16,
         "enc_hidden_dim": 16, "dec_hidden_dim": 32, "local_dim": 32, "center_dim": 16, "pcd_channels": 16,
         "pcd_blocks": 1, "n_groups": 16, "group_size": 8, "vel_hidden_dim": 32, "vel_blocks": 1, "time_dim": 16}


def _setup(dataset: Path, method_cfg: dict = SMALL):
    torch.manual_seed(0)  # as the recipe does: the seed fixes the initial weights
    ds = DemoDataset(dataset)
    f = ds.frames
    sm = ShapeMeta(action_dim=4, agent_pos_dim=9, n_obs_steps=2)
    method = build_method(method_cfg, sm, MinMaxNormalizer(minmax_stats(f, [keys.AGENT_POS, keys.ACTION])))
    windows = WindowIndex(f, list(method.obs_keys), 2, 16)
    run_cfg = {"task": "metaworld/door-open-v3", "method": method_cfg, "seed": 0, "env": {"n_obs_steps": 2}}
    return method, windows, run_cfg


def _weights(ckpt: Path) -> dict[str, torch.Tensor]:
    return load_file(str(ckpt / "model.safetensors"))


@pytest.mark.parametrize("stop_after", [4, 9])  # killed in stage 1, and in stage 2
def test_resumed_run_equals_uninterrupted_run(tiny_dataset, tmp_path, stop_after):
    cfg = TrainConfig(steps={"latent": 6, "flow": 6}, batch_size=8, checkpoint_every=3, seed=0)
    method, windows, run_cfg = _setup(tiny_dataset)
    fit(method, windows, cfg, tmp_path / "a", run_cfg, {}, progress=False)

    method, windows, run_cfg = _setup(tiny_dataset)
    with pytest.raises(TrainingInterrupted):
        fit(method, windows, cfg, tmp_path / "b", run_cfg, {}, progress=False, stop_after=stop_after)
    method, windows, run_cfg = _setup(tiny_dataset)  # a fresh process would rebuild everything
    fit(method, windows, cfg, tmp_path / "b", run_cfg, {}, progress=False)

    wa, wb = _weights(tmp_path / "a"), _weights(tmp_path / "b")
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k
    # training moved the weights (the comparison above is not between two untouched inits)
    fresh = _setup(tiny_dataset)[0].state_dict()
    assert any(not torch.equal(fresh[k], wa[k]) for k in wa if k in fresh)


def test_checkpoint_roundtrip_and_refusals(tiny_dataset, tmp_path):
    method, windows, run_cfg = _setup(tiny_dataset)
    cfg = TrainConfig(steps={"latent": 2, "flow": 2}, batch_size=4, seed=0)
    fit(method, windows, cfg, tmp_path / "c", run_cfg, {}, progress=False)
    loaded, cfg_loaded, meta = load_checkpoint(tmp_path / "c")
    assert meta["method"] == "colaflow_nowrist" and cfg_loaded["task"] == "metaworld/door-open-v3"
    obs = windows.get(torch.arange(2)).exclude(keys.ACTION_CHUNK, keys.ACTION_IS_PAD)
    torch.manual_seed(0)
    a = method.predict_chunk(obs.clone())
    torch.manual_seed(0)
    b = loaded.predict_chunk(obs.clone())
    assert torch.allclose(a, b) and a.shape == (2, 16, 4)
    with pytest.raises(CheckpointError, match="method"):
        check_compatible(meta, method="dp3")
    with pytest.raises(CheckpointError, match="task"):
        check_compatible(meta, task="metaworld/reach-v3")
    with pytest.raises(CheckpointError, match="4-dim actions but the env takes 30"):
        check_compatible(meta, action_dim=30)
    (tmp_path / "notckpt").mkdir()
    with pytest.raises(CheckpointError, match="not a colaflow checkpoint"):
        read_meta(tmp_path / "notckpt")
    # no pickles anywhere in a checkpoint
    files = [p.suffix for p in (tmp_path / "c").rglob("*") if p.is_file()]
    assert set(files) <= {".safetensors", ".json", ".yaml"}


def test_bad_train_config_names_the_value():
    with pytest.raises(ValueError, match="train.lr"):
        TrainConfig(lr=-1.0)
    with pytest.raises(ValueError, match="train.ema_decay"):
        TrainConfig(ema_decay=1.5)


def test_held_out_metrics_are_reported(tiny_dataset, tmp_path):
    from colaflow.data.windows import apply_frame_transforms

    torch.manual_seed(0)
    f = DemoDataset(tiny_dataset).frames
    sm = ShapeMeta(action_dim=4, agent_pos_dim=9, n_obs_steps=2)
    method = build_method(SMALL, sm, MinMaxNormalizer(minmax_stats(f, [keys.AGENT_POS, keys.ACTION])))
    f, extra = apply_frame_transforms(f, method.frame_transforms())
    obs_keys = list(method.obs_keys) + extra
    train = WindowIndex(f, obs_keys, 2, 16, episodes=[0, 1])
    val = WindowIndex(f, obs_keys, 2, 16, episodes=[2])
    run_cfg = {"task": "metaworld/door-open-v3", "method": SMALL, "seed": 0, "env": {"n_obs_steps": 2}}
    summary = fit(method, train, TrainConfig(steps={"latent": 30, "flow": 2}, batch_size=16, lr=3e-3), tmp_path / "v",
                  run_cfg, {}, val_windows=val, progress=False)
    assert 0.0 < summary["latent/val_recon_mse"] < 1.0  # normalised actions in [-1, 1]
    assert summary["flow/val_chunk_mse"] > 0.0
    assert summary["latent/samples_per_s"] > 0
