"""recipes/evaluate.py and recipes/report.py end to end, and the evaluation of a real (tiny) checkpoint."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import load_script
from omegaconf import OmegaConf

import envs
from colaflow.io.checkpoint import load_checkpoint
from colaflow.runtime.gripper_snap import GripperSnap, gripper_snap

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def _cfg(**overrides):
    cfg = OmegaConf.load(ROOT / "recipes/configs/evaluate.yaml")
    del cfg["hydra"]
    return OmegaConf.merge(cfg, OmegaConf.from_dotlist([f"{k}={v}" for k, v in overrides.items()]))


def test_evaluate_recipe_writes_results_plots_video_and_report(tmp_path):
    out = tmp_path / "expert"
    cmd = [
        PY,
        "recipes/evaluate.py",
        "policy=expert",
        "task=metaworld/reach-v3",
        "episodes=2",
        "env.episode_len=30",
        f"out_dir={out}",
        "eval.video_episodes=1",
        "eval.video_size=[64,64]",
        "eval.latency_calls=5",
        "eval.progress=false",
    ]
    proc = subprocess.run(
        cmd,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "PYTHONWARNINGS": "ignore", "PYTHONPATH": str(ROOT)},  # this checkout's package
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (
        "expert on metaworld/reach-v3 (seed None): success" in proc.stdout
        and "latency median / p95" in proc.stdout
    )
    doc = json.loads((out / "results.json").read_text())
    assert doc["schema_version"] == 1 and doc["method"] == "expert" and doc["n_episodes"] == 2
    assert [e["seed"] for e in doc["per_episode"]] == [0, 1]  # seed0 + i
    assert doc["settings"]["threads"] == 1 and doc["config"]["eval"]["episodes"] == 2
    assert doc["latency"]["n_calls"] == 5
    names = {p.name for p in out.iterdir()}
    assert {"results.json", "actions.npz", "actions_seed0.png", "smoothness_hist.png"} <= names
    assert "video_seed0.mp4" in names and "video_seed1.mp4" not in names

    report_main = load_script("recipes/report.py").main

    other = dict(
        doc, method="dp3", aggregated=dict(doc["aggregated"], pc_success=25.0, latency_ms_median=50.0)
    )
    (tmp_path / "dp3").mkdir()
    (tmp_path / "dp3" / "results.json").write_text(json.dumps(other))
    table = report_main([str(out / "results.json"), str(tmp_path / "dp3"), "--out", str(tmp_path / "rep")])
    assert "Success in MetaWorld (%)" in table and "| dp3 | 25.0 |" in table
    assert (tmp_path / "rep" / "report.png").exists()
    assert table in (tmp_path / "rep" / "report.md").read_text()


def test_evaluate_recipe_rejects_bad_input():
    run = load_script("recipes/evaluate.py").run

    with pytest.raises(ValueError, match="at least one episode"):
        run(_cfg(policy="expert", task="metaworld/reach-v3", episodes=0))
    with pytest.raises(ValueError, match="policy=expert needs task"):
        run(_cfg(policy="expert"))
    with pytest.raises(ValueError, match="checkpoint=DIR is required"):
        run(_cfg())
    with pytest.raises(ValueError, match="choose policy=checkpoint"):
        run(_cfg(policy="random"))


TINY = {
    "id": "colaflow_nowrist",
    "variant_of": "colaflow",
    "wrist": False,
    "latent_dim": 4,
    "enc_embed_dim": 8,
    "enc_hidden_dim": 8,
    "dec_hidden_dim": 16,
    "local_dim": 16,
    "center_dim": 8,
    "pcd_channels": 8,
    "pcd_blocks": 1,
    "n_groups": 8,
    "group_size": 8,
    "vel_hidden_dim": 16,
    "vel_blocks": 1,
    "time_dim": 8,
}


def test_a_trained_checkpoint_is_evaluated_through_its_chunk_executor(tiny_dataset, tmp_path):
    from colaflow import keys
    from colaflow.data.dataset import DemoDataset
    from colaflow.data.windows import WindowIndex, minmax_stats
    from colaflow.eval.config import EvalConfig
    from colaflow.eval.recipe import evaluate_checkpoint
    from colaflow.modules.normalizer import MinMaxNormalizer
    from colaflow.policies.base import ShapeMeta
    from colaflow.policies.registry import build_method
    from colaflow.training.trainer import TrainConfig, fit

    frames = DemoDataset(tiny_dataset).frames
    normalizer = MinMaxNormalizer(minmax_stats(frames, [keys.AGENT_POS, keys.ACTION, keys.POINT_CLOUD]))
    method = build_method(TINY, ShapeMeta(action_dim=4, agent_pos_dim=9, n_obs_steps=2, gripper_dims=(3,)), normalizer)
    windows = WindowIndex(frames, list(method.obs_keys), 2, 16)
    run_cfg = {"task": "metaworld/door-open-v3", "method": TINY, "seed": 0, "env": {"n_obs_steps": 2},
               "executor": {"replan_interval": 8, "temporal_ensemble": None}}  # the paper's executor: 8 of 16
    ckpt = tmp_path / "run" / "checkpoint"
    fit(
        method,
        windows,
        TrainConfig(steps={"latent": 2, "flow": 2}, batch_size=4, seed=0),
        ckpt,
        run_cfg,
        {"modalities": ["point_cloud"]},
        progress=False,
    )
    doc = evaluate_checkpoint(
        ckpt,
        EvalConfig(episodes=2, latency_calls=3, pcd_steps=3, progress=False),
        simulator=envs,
        env_overrides={"episode_len": 16},
        verbose=False,
        extra={"train_s": 1.5},
    )
    assert (
        doc["method"] == "colaflow_nowrist" and doc["task"] == "metaworld/door-open-v3" and doc["seed"] == 0
    )
    assert doc["train_s"] == 1.5 and Path(doc["checkpoint"]) == ckpt
    assert (tmp_path / "run" / "eval" / "results.json").exists()  # default: eval/ beside the checkpoint
    assert doc["settings"]["policy_batched"] is True  # called at batch [1], like a batched env
    assert doc["latency"]["n_calls"] == 3 and doc["latency"]["median_ms"] > 0
    assert doc["pcd_latency"]["transforms"] == ["DepthToPointCloud"]
    for e in doc["per_episode"]:
        assert e["steps"] == 16 and len(e["chunk_latency_ms"]) == 2  # replans every 8 steps

    def variant(name: str, episodes: int, **settings) -> dict:
        """The same checkpoint evaluated with one evaluation option, into its own folder."""
        cfg = EvalConfig(episodes=episodes, latency_calls=3, pcd_steps=3, progress=False, plots=False)
        return evaluate_checkpoint(ckpt, cfg, simulator=envs, out_dir=tmp_path / name, env_overrides={"episode_len": 16},
                                   verbose=False, settings=settings)

    # deterministic sampling: labelled apart from its own sampling, the option recorded
    det = variant("noise0", 2, noise_scale=0.0)
    assert det["method"] == "colaflow_nowrist+noise0" and det["config"]["method"]["noise_scale"] == 0.0
    assert (tmp_path / "noise0" / "results.json").exists()
    # three Euler steps of the flow: labelled apart and recorded
    euler = variant("euler3", 1, sample_steps=3, sampler="euler")
    assert euler["method"] == "colaflow_nowrist+euler3"
    assert euler["config"]["method"]["sample_steps"] == 3 and euler["config"]["method"]["sampler"] == "euler"
    # executing 4 actions per chunk: twice the chunk calls, labelled and recorded where the run config holds it
    short = variant("replan4", 1, replan_interval=4)
    assert short["method"] == "colaflow_nowrist+replan4" and short["config"]["executor"]["replan_interval"] == 4
    assert len(short["per_episode"][0]["chunk_latency_ms"]) == 4
    # the temporal ensemble, re-planning every step: one chunk call per step, labelled and recorded
    ens = variant("ens", 1, replan_interval=1, temporal_ensemble=0.0)
    assert ens["method"] == "colaflow_nowrist+replan1+ens0" and ens["config"]["executor"]["temporal_ensemble"] == 0.0
    assert len(ens["per_episode"][0]["chunk_latency_ms"]) == 16
    # temporal_ensemble=None: one chunk open loop (a checkpoint trained with the ensemble runs the paper's executor)
    off = variant("noens", 1, replan_interval=8, temporal_ensemble=None)
    assert off["method"] == "colaflow_nowrist+replan8+noens" and off["config"]["executor"]["temporal_ensemble"] is None
    assert len(off["per_episode"][0]["chunk_latency_ms"]) == 2
    # the gripper at its demonstrated levels: labelled and recorded; every executed gripper value is one of them
    snap = variant("snap", 1, snap_gripper=True)
    assert snap["method"] == "colaflow_nowrist+snap" and snap["config"]["executor"]["snap_gripper"] is True
    levels = GripperSnap.spec(gripper_snap(load_checkpoint(ckpt)[0], True))
    executed = np.load(tmp_path / "snap" / "actions.npz")["seed_0"][:, 3]
    assert set(np.round(executed, 5)) <= set(np.round(levels["low"] + levels["high"], 5))
    with pytest.raises(ValueError, match="temporal_ensemble=inf must be a finite number"):
        evaluate_checkpoint(ckpt, EvalConfig(episodes=1, progress=False), simulator=envs, out_dir=tmp_path / "ens_inf",
                            verbose=False, settings={"temporal_ensemble": float("inf")})
    assert not (tmp_path / "ens_inf").exists()
    with pytest.raises(ValueError, match=r"replan_interval=17 must be an integer in \[1, 16\]"):
        evaluate_checkpoint(ckpt, EvalConfig(episodes=1, progress=False), simulator=envs, out_dir=tmp_path / "replan17",
                            verbose=False, settings={"replan_interval": 17})
    assert not (tmp_path / "replan17").exists()
    with pytest.raises(ValueError, match=r"unknown inference setting\(s\) \['steps'\]"):
        evaluate_checkpoint(ckpt, EvalConfig(episodes=1, progress=False), simulator=envs, out_dir=tmp_path / "typo",
                            verbose=False, settings={"steps": 4})
    assert not (tmp_path / "typo").exists()
