"""Two-stage training, checkpoints and exact resume, on a real tiny demonstration dataset."""

from __future__ import annotations

import math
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
    method = build_method(method_cfg, sm, MinMaxNormalizer(minmax_stats(f, [keys.AGENT_POS, keys.ACTION, keys.POINT_CLOUD])))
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
    method = build_method(SMALL, sm, MinMaxNormalizer(minmax_stats(f, [keys.AGENT_POS, keys.ACTION, keys.POINT_CLOUD])))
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
    assert summary["latent/steps_run"] == 30 and summary["flow/steps_run"] == 2  # recorded without a budget too
    assert math.isclose(summary["latent/epochs_run"], 30 * 16 / len(train))  # what an equal-epoch comparison reads


def _frame_windows(dataset: Path, method):
    from colaflow.data.windows import apply_frame_transforms

    f, extra = apply_frame_transforms(DemoDataset(dataset).frames, method.frame_transforms())
    return WindowIndex(f, list(method.obs_keys) + extra, 2, 16)


def test_scene_shift_moves_cloud_and_agent_together(tiny_dataset):
    from colaflow.data.augment import SceneShift

    method = _setup(tiny_dataset)[0]
    batch = _frame_windows(tiny_dataset, method).get(torch.arange(0, 40, 5))
    before = batch.clone()
    out = SceneShift(0.05, [0, 3, 6])(batch, torch.Generator().manual_seed(3))
    again = SceneShift(0.05, [0, 3, 6])(batch, torch.Generator().manual_seed(3))
    assert (batch == before).all()  # the dataset's tensors are not written
    assert (out == again).all()  # the generator decides the offsets
    d_cloud = out[keys.POINT_CLOUD] - batch[keys.POINT_CLOUD]  # [B, To, N, 3]
    offset = d_cloud[:, 0, 0]  # one offset per sample
    torch.testing.assert_close(d_cloud, offset[:, None, None].expand_as(d_cloud))
    d_centers = out[keys.PCD_CENTERS] - batch[keys.PCD_CENTERS]
    torch.testing.assert_close(d_centers, offset[:, None, None].expand_as(d_centers))
    d_pos = (out[keys.AGENT_POS] - batch[keys.AGENT_POS]).reshape(8, 2, 3, 3)  # hand + two finger sites
    torch.testing.assert_close(d_pos, offset[:, None, None].expand_as(d_pos))
    assert offset[:, 2].abs().max() == 0 and offset[:, :2].abs().max() <= 0.05
    assert offset[:, :2].abs().max() > 0.01 and offset[:, 0].unique().numel() == 8  # a fresh shift per sample
    for key in (keys.PCD_GROUPS, keys.ACTION_CHUNK):  # offsets and actions are what the shift leaves alone
        assert torch.equal(out[key], batch[key])
    with pytest.raises(ValueError, match="agent_pos has 9 dims"):
        SceneShift(0.05, [0, 7])(batch, torch.Generator())


def test_resumed_run_with_scene_shift_equals_uninterrupted_run(tiny_dataset, tmp_path):
    from colaflow.data.augment import SceneShift

    cfg = TrainConfig(steps={"latent": 3, "flow": 6}, batch_size=8, checkpoint_every=3, seed=0)
    shift = SceneShift(0.05, [0, 3, 6])
    method, _, run_cfg = _setup(tiny_dataset)
    fit(method, _frame_windows(tiny_dataset, method), cfg, tmp_path / "a", run_cfg, {}, progress=False, augment=shift)
    method, _, run_cfg = _setup(tiny_dataset)
    with pytest.raises(TrainingInterrupted):
        fit(method, _frame_windows(tiny_dataset, method), cfg, tmp_path / "b", run_cfg, {}, progress=False,
            stop_after=7, augment=shift)
    method, _, run_cfg = _setup(tiny_dataset)
    fit(method, _frame_windows(tiny_dataset, method), cfg, tmp_path / "b", run_cfg, {}, progress=False, augment=shift)
    wa, wb = _weights(tmp_path / "a"), _weights(tmp_path / "b")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    method, _, run_cfg = _setup(tiny_dataset)  # the shift changes what the flow learns
    fit(method, _frame_windows(tiny_dataset, method), cfg, tmp_path / "c", run_cfg, {}, progress=False)
    wc = _weights(tmp_path / "c")
    assert any(not torch.equal(wa[k], wc[k]) for k in wa if k.startswith("flow."))


def test_recipe_applies_scene_shift_only_where_the_actions_allow_it(capsys):
    from conftest import load_script
    from omegaconf import OmegaConf

    from colaflow.data.augment import SceneShift
    from colaflow.errors import ConfigError
    from colaflow.training.run_config import validate_run_config

    make_augment = load_script("recipes/colaflow_offline.py").make_augment

    def cfg(task, shift, method="colaflow_nowrist"):
        return OmegaConf.create({"task": task, "method": {"id": method}, "train": {"augment": {"scene_shift": shift}}})

    pcd_keys = [keys.POINT_CLOUD, keys.AGENT_POS]
    assert make_augment(cfg("metaworld/hammer-v3", 0.0), pcd_keys) is None
    shift = make_augment(cfg("metaworld/hammer-v3", 0.04), pcd_keys)
    assert isinstance(shift, SceneShift) and shift.max_shift == 0.04 and shift.agent_pos_xyz == [0, 3, 6]
    assert make_augment(cfg("adroit/door", 0.04), pcd_keys) is None
    assert "off for adroit/door, whose actions are joint targets" in capsys.readouterr().out
    assert make_augment(cfg("metaworld/hammer-v3", 0.04, "dp"), [keys.PIXELS, keys.AGENT_POS]) is None
    assert "off for dp, which reads the global camera image" in capsys.readouterr().out
    root = OmegaConf.to_container(OmegaConf.load(Path(__file__).resolve().parents[1] / "recipes/configs/colaflow_offline.yaml"))
    root.pop("defaults"), root.pop("hydra")
    root.update(method={"id": "colaflow_nowrist", "variant_of": "colaflow"}, out="outputs/x")
    root["train"]["augment"]["scene_shift"] = -0.1
    with pytest.raises(ConfigError, match=r"train.augment.scene_shift=-0.1 must be a number of metres in \[0, 0.5\)"):
        validate_run_config(root)
    root["train"]["augment"]["scene_shift"] = 0.0
    validate_run_config(root)
    root["env"]["n_points"] = 0
    with pytest.raises(ConfigError, match=r"env.n_points=0 must be an integer >= 1 \(points per cloud"):
        validate_run_config(root)
    root["env"]["n_points"] = 512
    root["env"]["focus_points"] = 600
    with pytest.raises(ConfigError, match=r"env.focus_points=600 must be at most env.n_points=512"):
        validate_run_config(root)
    root["env"]["focus_points"], root["env"]["focus_radius"] = 128, 0
    with pytest.raises(ConfigError, match=r"env.focus_radius=0 must be a positive number of metres"):
        validate_run_config(root)
    root["env"]["focus_points"], root["env"]["focus_radius"] = 0, 0.1
    root["executor"]["replan_interval"] = 17
    with pytest.raises(ConfigError, match=r"executor.replan_interval=17 must be an integer in \[1, 16\]"):
        validate_run_config(root)
    root["executor"]["replan_interval"] = 8
    root["executor"]["temporal_ensemble"] = "act"
    with pytest.raises(ConfigError, match=r"executor.temporal_ensemble='act' must be a finite number \(ACT's weight"):
        validate_run_config(root)
    root["executor"]["temporal_ensemble"] = 0.01
    validate_run_config(root)
    root["env"]["n_action_steps"] = 8  # the old name, added with +env.n_action_steps=8
    with pytest.raises(ConfigError, match=r"^env.n_action_steps is now executor.replan_interval$"):
        validate_run_config(root)
    del root["env"]["n_action_steps"]
    root["method"] = {**root["method"], "candidates": 16}  # coherence needs one chunk executed open loop
    with pytest.raises(ConfigError, match=r"method.select='coherence' keeps the candidate continuing the chunk"):
        validate_run_config(root)
    root["method"]["select"] = "mode"
    validate_run_config(root)
    root["method"]["select"], root["executor"]["temporal_ensemble"] = "both", None
    validate_run_config(root)
