"""One inference-settings object: each setting's range in one place, and checkpoints written with the old
names (``env.n_action_steps``, ``shape_meta.temporal_ensemble``, partial method configs) still load the same."""

from __future__ import annotations

import json
import shutil

import pytest
import torch
import yaml

import colaflow
import envs
from colaflow import keys
from colaflow.io.recorded import LEGACY_FLOW_DEFAULTS, upgrade_run_config
from colaflow.modules.consistency_flow import ConsistencyFlow
from colaflow.runtime.chunk_select import ChunkSelect
from colaflow.runtime.inference_config import (
    SAMPLERS,
    SELECTS,
    ExecutorConfig,
    SamplingConfig,
    check_inference,
    check_settings,
)
from colaflow.runtime.temporal_ensemble import TemporalEnsembleExecutor


@pytest.mark.parametrize("values, message", [
    ({"replan_interval": 0}, r"^replan_interval=0 must be an integer in \[1, 16\] \(actions of each chunk"),
    ({"replan_interval": 2.5}, r"^replan_interval=2.5 must be an integer in \[1, 16\]"),
    ({"replan_interval": True}, r"^replan_interval=True must be an integer"),
    ({"temporal_ensemble": float("nan")}, r"^temporal_ensemble=nan must be a finite number \(ACT's weight"),
    ({"temporal_ensemble": "act"}, r"^temporal_ensemble='act' must be a finite number"),
    ({"sample_steps": 0}, r"^sample_steps=0 must be an integer >= 1 \(flow evaluations per chunk\)$"),
    ({"sampler": "heun"}, r"^sampler='heun' must be one of consistency, euler$"),
    ({"noise_scale": -0.5}, r"^noise_scale=-0.5 must be a number >= 0"),
    ({"candidates": 0}, r"^candidates=0 must be an integer >= 1"),
    ({"select": "best"}, r"^select='best' must be one of coherence, mode, both$"),
    ({"coherence_decay": 0.0}, r"^coherence_decay=0.0 must be a number in \(0, 1\]$"),
])
def test_every_setting_is_checked_in_one_place_with_its_range(values, message):
    with pytest.raises(ValueError, match=message):
        check_settings(values)
    check_settings({"replan_interval": 16, "temporal_ensemble": None, "sample_steps": 4, "sampler": "euler",
                    "noise_scale": 0, "candidates": 16, "select": "mode", "coherence_decay": 1.0})


def test_the_names_agree_with_the_stages_that_use_them():
    assert set(SAMPLERS) == set(ConsistencyFlow.SAMPLERS) and tuple(ChunkSelect.SELECTS) == SELECTS
    check_inference(ExecutorConfig(), SamplingConfig())  # the shipped defaults are valid together
    with pytest.raises(ValueError, match=r"^executor.replan_interval=17 must be an integer in \[1, 16\]"):
        check_inference(ExecutorConfig(replan_interval=17), executor_prefix="executor.")
    with pytest.raises(ValueError, match=r"method.select='both' keeps the candidate continuing the chunk being "
                                         r"executed.*set method.select=mode, or executor.temporal_ensemble=null"):
        check_inference(ExecutorConfig(), SamplingConfig(candidates=4, select="both"), executor_prefix="executor.",
                        sampling_prefix="method.")
    check_inference(ExecutorConfig(temporal_ensemble=None), SamplingConfig(candidates=4, select="both"))


def test_old_records_read_in_todays_names_with_the_defaults_of_their_day():
    old = {"task": "t", "env": {"n_obs_steps": 2, "n_action_steps": 4}, "method": {"id": "colaflow_nowrist",
                                                                                   "variant_of": "colaflow", "wrist": False}}
    new = upgrade_run_config(old)
    assert new["executor"] == {"replan_interval": 4, "temporal_ensemble": None, "snap_gripper": False}  # no snap then
    assert "n_action_steps" not in new["env"]
    assert {k: new["method"][k] for k in LEGACY_FLOW_DEFAULTS} == LEGACY_FLOW_DEFAULTS  # the paper's, then the default
    assert new["method"]["latent_dim"] == 16 and new["method"]["wrist"] is False
    assert upgrade_run_config({"method": {"id": "dp3"}})["executor"] == {"replan_interval": 8, "temporal_ensemble": None,
                                                                        "snap_gripper": False}
    dp3 = upgrade_run_config({"method": {"id": "dp3"}})["method"]
    assert dp3["normalize_point_cloud"] is True  # DP3's own default: the latent flow's history is not DP3's
    assert upgrade_run_config(new) == new  # today's records are left as they are


def _as_old_checkpoint(ckpt, dest, method_keys):
    """``ckpt`` rewritten as the version before the executor had one name wrote it: the executor in
    ``shape_meta`` and ``env``, the method config holding only ``method_keys``."""
    shutil.copytree(ckpt, dest)
    meta = json.loads((dest / "meta.json").read_text())
    executor = meta.pop("executor")
    meta["shape_meta"].update(n_action_steps=executor["replan_interval"], temporal_ensemble=executor["temporal_ensemble"])
    (dest / "meta.json").write_text(json.dumps(meta))
    cfg = yaml.safe_load((dest / "config.yaml").read_text())
    executor = cfg.pop("executor")
    cfg["env"].update(n_action_steps=executor["replan_interval"], temporal_ensemble=executor["temporal_ensemble"])
    cfg["method"] = {k: v for k, v in cfg["method"].items() if k in method_keys}
    (dest / "config.yaml").write_text(yaml.safe_dump(cfg))
    return dest


def test_a_checkpoint_with_the_old_names_loads_and_acts_the_same(tiny_checkpoint, tmp_path):
    from conftest import TINY_COLAFLOW

    from colaflow.io.checkpoint import read_config

    flow = ("objective", "normalize_point_cloud", "film_zero_init", "cond_input")  # the old recipe recorded them
    old = _as_old_checkpoint(tiny_checkpoint, tmp_path / "old", {*TINY_COLAFLOW, *flow})
    assert "executor" not in json.loads((old / "meta.json").read_text())
    assert read_config(old)["executor"] == {"replan_interval": 8, "temporal_ensemble": None, "snap_gripper": False}
    assert read_config(old)["method"] == read_config(tiny_checkpoint)["method"]
    kwargs = colaflow.policy_env_kwargs(old)
    actions = []
    for ckpt in (tiny_checkpoint, old):
        env = envs.make_env(**kwargs, episode_len=12)
        policy = colaflow.load_policy(ckpt, env=env, seed=0)
        assert policy.replan_interval == 8 and not isinstance(policy, TemporalEnsembleExecutor)
        env.set_seed(0)
        with torch.no_grad():
            actions.append(env.rollout(12, policy).get(keys.ACTION))
        env.close()
    assert torch.equal(actions[0], actions[1])
    ens = colaflow.load_policy(old, replan_interval=1, temporal_ensemble=0.0)
    assert isinstance(ens, TemporalEnsembleExecutor)
    # an old export's spec (version 1) names the executor the old way; the loader reads it
    from colaflow.deployable import load_exported
    from colaflow.export import export_checkpoint

    exported = export_checkpoint(old, tmp_path / "exported")
    spec = json.loads((exported / "policy.json").read_text())
    assert (spec["executor"]["replan_interval"], spec["executor"]["temporal_ensemble"]) == (8, None)
    v1 = {k: v for k, v in spec.items() if k not in ("executor", "sampling")}
    (exported / "policy.json").write_text(json.dumps({**v1, "version": 1, "n_action_steps": 8, "temporal_ensemble": None}))
    program = load_exported(exported)
    assert (program.replan_interval, program.temporal_ensemble) == (8, None)


def test_a_retired_switch_is_named_in_the_config_and_in_an_old_checkpoint(tiny_checkpoint, tmp_path):
    from colaflow.errors import ConfigError
    from colaflow.io.checkpoint import CheckpointError, read_config
    from colaflow.training.config_schema import check_command_line

    with pytest.raises(ConfigError, match=r"^method.local_frames: retired, a switch that lost"):
        check_command_line("colaflow_offline", ["++method.local_frames=last"])
    old = _as_old_checkpoint(tiny_checkpoint, tmp_path / "old", set(yaml.safe_load(
        (tiny_checkpoint / "config.yaml").read_text())["method"]))
    cfg = yaml.safe_load((old / "config.yaml").read_text())
    cfg["method"].update(local_frames="all", tau_dist="uniform")  # retired, at their old defaults: dropped
    (old / "config.yaml").write_text(yaml.safe_dump(cfg))
    assert "local_frames" not in read_config(old)["method"]
    colaflow.load_policy(old)
    cfg["method"]["local_frames"] = "last"  # a model this version cannot build
    (old / "config.yaml").write_text(yaml.safe_dump(cfg))
    with pytest.raises(CheckpointError, match=r"trained with method option\(s\) \{'local_frames': 'last'\}, retired"):
        colaflow.load_policy(old)


def test_a_record_from_before_the_channels_last_default_keeps_the_nchw_wrist_layout():
    """The wrist encoder's layout default changed (same weights, float rounding): a run config without the key,
    written before, keeps the layout it was trained with; today's composed default is channels-last."""
    from conftest import ROOT

    from colaflow.training.config_schema import compose_method_config

    old = upgrade_run_config({"task": "metaworld/door-open-v3", "method": {"id": "colaflow", "wrist": True}})
    assert old["method"]["wrist_channels_last"] is False
    nowrist = {"id": "colaflow_nowrist", "variant_of": "colaflow", "wrist": False}  # the layout is unused: today's
    assert upgrade_run_config({"task": "t", "method": nowrist})["method"]["wrist_channels_last"] is True
    assert compose_method_config("colaflow", ROOT / "recipes" / "configs")["wrist_channels_last"] is True
