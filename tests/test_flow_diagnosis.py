"""The latent flow's diagnosis switches (objective, sampler, FiLM init, cloud normalisation, EMA warm-up,
wall-clock budget, learning-curve probe): known answers and real training on small real data."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from conftest import load_script
from torch import nn

import envs
from colaflow import keys
from colaflow.modules.consistency_flow import ConsistencyFlow
from colaflow.modules.film import FiLM
from colaflow.modules.pointcloud_encoder import PointCloudEncoder
from colaflow.modules.velocity_net import LatentVelocityNet
from colaflow.training.ema import ParamEMA


class _Oracle(nn.Module):
    """Returns ``cond`` as the velocity: the straight-path velocity when ``cond = x1 - x0``."""

    def forward(self, x, tau, cond, *interval):
        return cond  # MeanFlow also passes s - tau: a straight path's average velocity is its velocity


def _noise(shape, seed):
    return torch.randn(shape, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("objective", ConsistencyFlow.OBJECTIVES)
def test_straight_velocity_has_zero_loss_and_a_wrong_one_does_not(objective):
    x1 = torch.randn(64, 4, 3)
    x0 = _noise(x1.shape, 7)  # the loss draws x0 first from the generator, so this is its x0
    flow = ConsistencyFlow(_Oracle(), objective=objective, scale_input=False)
    exact = flow.loss(x1, x1 - x0, generator=torch.Generator().manual_seed(7))
    assert all(float(v) < 1e-10 for v in exact.values()), exact
    wrong = flow.loss(x1, torch.zeros_like(x1), generator=torch.Generator().manual_seed(7))
    main = {"flow_matching": "loss_fm", "meanflow": "loss_meanflow"}.get(objective, "loss_flow")
    assert float(wrong[main]) > 1e-5  # consistency: ~delta^2 |x1 - x0|^2, a weak signal


def test_euler_sampler_integrates_a_time_dependent_velocity():
    class TimeVel(nn.Module):
        def forward(self, x, tau, cond):
            return tau.reshape(-1, 1).expand_as(x).clone()

    x0 = torch.zeros(3, 2)
    euler = ConsistencyFlow(TimeVel(), scale_input=False, sampler="euler")
    # 4 Euler steps of dx/dtau = tau from 0: sum_i 0.25 * (i / 4) = 0.375 (the exact ODE gives 0.5)
    assert torch.allclose(euler.sample(x0, None, steps=4), torch.full_like(x0, 0.375))
    assert torch.allclose(euler.sample(x0, None, steps=1), torch.zeros_like(x0))  # f(0, x0) = x0 + v(0)


def test_flow_matching_learns_a_conditional_map_faster_than_one_segment_consistency():
    """Same net, optimiser, data and steps: the one-step error of flow matching is the lowest."""
    torch.manual_seed(0)
    w = torch.randn(8, 2 * 4)

    def data(n, gen):
        c = torch.randn(n, 8, generator=gen)
        return (c @ w).reshape(n, 2, 4), c

    errors = {}
    for objective in ("consistency", "flow_matching"):
        torch.manual_seed(1)
        net = LatentVelocityNet(4, 2, {"c": 8}, hidden_dim=64, n_blocks=2, time_dim=16)
        flow = ConsistencyFlow(net, objective=objective)
        opt = torch.optim.AdamW(flow.parameters(), lr=1e-3)
        gen = torch.Generator().manual_seed(2)
        for _ in range(300):
            x1, c = data(64, gen)
            loss = sum(flow.loss(x1, c, generator=gen).values())
            opt.zero_grad()
            loss.backward()
            opt.step()
        x1, c = data(256, torch.Generator().manual_seed(3))
        z = flow.sample(_noise(x1.shape, 4), c)
        errors[objective] = float((z - x1).square().mean())
    assert errors["flow_matching"] < 0.5 * errors["consistency"], errors


def test_film_zero_init_is_identity_and_default_init_is_not():
    h, c = torch.randn(5, 3, 16), torch.randn(5, 8)
    assert torch.equal(FiLM(8, 16)(h, c), h)
    assert not torch.allclose(FiLM(8, 16, zero_init=False)(h, c), h)


def test_cloud_normalisation_equals_encoding_the_normalised_cloud():
    lo, hi = torch.tensor([-0.5, 0.2, 0.0]), torch.tensor([0.5, 1.0, 0.4])
    torch.manual_seed(0)
    plain = PointCloudEncoder(2, 16, 8, 8)
    torch.manual_seed(0)
    scaled = PointCloudEncoder(2, 16, 8, 8, cloud_range=(lo, hi))
    groups, centers = torch.randn(3, 2, 4, 5, 3) * 0.02, lo + torch.rand(3, 2, 4, 3) * (hi - lo)
    s = 2 / (hi - lo)
    want = plain(groups * s, (centers - (lo + hi) / 2) * s)
    got = scaled(groups, centers)
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(got, want, strict=True))
    assert ((centers - (lo + hi) / 2) * s).abs().max() <= 1.0 + 1e-6


def test_ema_warmup_decay_follows_the_reference_schedule():
    p = nn.Parameter(torch.zeros(1))
    ema = ParamEMA([("p", p)], 0.95, power=0.75, max_decay=0.999)
    assert math.isclose(ema.decay_at(10), 1 - 11 ** -0.75)
    assert ema.decay_at(10 ** 6) == 0.999
    assert ParamEMA([("p", p)], 0.95).decay_at(10) == 0.95
    with torch.no_grad():
        p.fill_(1.0)
    ema.update(1)  # decay 1 - 2 ** -0.75 = 0.405: shadow moves 59.5 % of the way
    assert math.isclose(float(ema.shadow["p"]), 2 ** -0.75, rel_tol=1e-6)


def test_budget_and_probe_on_real_data(tiny_dataset, tmp_path):
    """A wall-clock budget ends the last stage early; the probe scores EMA weights in closed loop."""
    import functools

    from conftest import TASK, TINY_COLAFLOW

    import envs
    from colaflow.eval.curves import CurveProbe
    from colaflow.training.setup import build_run
    from colaflow.training.trainer import TrainConfig, fit

    cfg = {**TINY_COLAFLOW, "objective": "flow_matching", "normalize_point_cloud": True, "film_zero_init": False,
           "cond_input": True}
    torch.manual_seed(0)
    tr = build_run(cfg, tiny_dataset, n_obs_steps=2)
    method, windows = tr.method, tr.train
    env_fn = functools.partial(envs.make_env, TASK, n_obs_steps=2, modalities=("point_cloud",), episode_len=20)
    probe = CurveProbe(env_fn, [5], "any", windows, every_steps=2)
    run_cfg = {"task": TASK, "method": cfg, "seed": 0, "env": {"n_obs_steps": 2}}
    tcfg = TrainConfig(steps={"latent": 2, "flow": 10 ** 6}, batch_size=4, budget_s=3.0, ema_power=0.75,
                       lr_schedule="cosine", warmup_steps=1)
    try:
        summary = fit(method, windows, tcfg, tmp_path / "ckpt", run_cfg, {"modalities": ["point_cloud"]},
                      progress=False, probe=probe)
    finally:
        probe.close()
    assert 0 < summary["flow/steps_run"] < 10 ** 6
    assert summary["train_s"] >= 3.0
    steps = [p["step"] for p in probe.points]
    assert steps[:2] == [2, 4] and steps[-1] == summary["flow/steps_run"]
    assert all(0.0 <= p["success_rate"] <= 1.0 and p["episodes"] == 1 and p["val_chunk_mse"] > 0
               for p in probe.points)
    assert all(b["train_s"] > a["train_s"] for a, b in zip(probe.points, probe.points[1:], strict=False))


def test_default_and_paper_configs_compose_to_their_flows():
    """The main job's default carries the measured flow options, which are ``LatentFlowConfig()``'s defaults;
    the paper variant keeps the paper's (``latent_flow/paper.yaml``)."""
    from conftest import ROOT

    from colaflow.io.recorded import LEGACY_FLOW_DEFAULTS
    from colaflow.policies.colaflow import ColaFlowConfig
    from colaflow.training.config_schema import compose_method_config

    configs = ROOT / "recipes" / "configs"
    default = compose_method_config("colaflow_nowrist", configs)
    built = ColaFlowConfig()
    assert {k: default[k] for k in LEGACY_FLOW_DEFAULTS} == {k: getattr(built, k) for k in LEGACY_FLOW_DEFAULTS}
    assert default["cond_input"] is True
    paper = compose_method_config("colaflow_nowrist_paper", configs)
    assert (default["objective"], default["normalize_point_cloud"], default["film_zero_init"]) == (
        "flow_matching", True, False)
    assert {k: paper[k] for k in LEGACY_FLOW_DEFAULTS} == LEGACY_FLOW_DEFAULTS  # the paper's design
    assert default["wrist"] is False and paper["wrist"] is False
    assert compose_method_config("vqflow", configs)["objective"] == "flow_matching"  # VQ-Flow: same flow


def test_a_learning_curve_does_not_change_what_training_computes(tiny_dataset, tmp_path):
    """Probe episodes reseed the global RNGs; the trainer restores them, so the weights are identical."""
    import functools

    from conftest import TASK, TINY_COLAFLOW

    import envs
    from colaflow.eval.curves import CurveProbe
    from colaflow.training.setup import build_run
    from colaflow.training.trainer import TrainConfig, fit

    cfg = {**TINY_COLAFLOW, "objective": "flow_matching"}
    weights = []
    for i, with_probe in enumerate((False, True)):
        torch.manual_seed(0)
        tr = build_run(cfg, tiny_dataset, n_obs_steps=2)
        env_fn = functools.partial(envs.make_env, TASK, n_obs_steps=2, modalities=("point_cloud",), episode_len=10)
        probe = CurveProbe(env_fn, [3], "any", None, every_steps=2) if with_probe else None
        run_cfg = {"task": TASK, "method": cfg, "seed": 0, "env": {"n_obs_steps": 2}}
        try:
            fit(tr.method, tr.train, TrainConfig(steps={"latent": 2, "flow": 4}, batch_size=4), tmp_path / f"c{i}",
                run_cfg, {"modalities": ["point_cloud"]}, progress=False, probe=probe)
        finally:
            if probe is not None:
                probe.close()
        weights.append({k: v.clone() for k, v in tr.method.state_dict().items()})
    assert probe.points and all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])


def test_paper_preset_trains_150_epochs_at_one_learning_rate():
    """``+preset=paper`` replaces the default's step counts and per-stage learning rates: a ``{}`` in the
    preset would merge into them and silently keep the CPU budget (the bug this guards)."""
    from conftest import ROOT
    from omegaconf import OmegaConf

    from colaflow.training.config_schema import compose
    from colaflow.training.trainer import TrainConfig

    def train_cfg(overrides):
        train = OmegaConf.to_container(compose("colaflow_offline", overrides, ROOT / "recipes" / "configs").train,
                                       resolve=True)
        return TrainConfig.from_section(train)

    default, paper = train_cfg([]), train_cfg(["+preset=paper"])
    n_windows = 960  # 150 epochs of 960 windows at batch 96 = 1 500 steps
    assert default.stage_steps("latent", n_windows) == 4000
    for stage in ("latent", "flow", "main"):
        assert paper.stage_steps(stage, n_windows) == 1500
        assert (paper.stage_lr.get(stage) or paper.lr) == 1e-4
    assert (default.stage_lr.get("flow"), default.stage_lr.get("latent")) == (1e-3, 1e-3)
    assert (paper.ema_power, paper.ema_decay, paper.lr_schedule) == (None, 0.95, "constant")


def test_object_points_counts_the_cloud_near_the_object(tiny_dataset) -> None:
    tool = load_script("benchmarks/object_points.py")
    r = tool.object_points(tiny_dataset, [0.0, 0.08, 10.0])
    assert r["task"] == "metaworld/door-open-v3" and r["episodes"] == 3 and r["points"] == 512
    assert r["within"][0.0] == 0.0 and r["within"][10.0] == 512.0  # nothing at distance 0, all within 10 m
    assert 0.0 < r["within"][0.08] < 512.0  # the door handle (observation[4:7]) is seen, by part of the cloud
    assert len(r["object_std_cm"]) == 3
    assert "| metaworld/door-open-v3 | 3 | 512 |" in tool.table([r], [0.0, 0.08, 10.0])


def test_feature_probe_recovers_a_linear_readout_and_not_noise(tiny_dataset, tiny_checkpoint) -> None:
    tool = load_script("benchmarks/feature_probe.py")
    g = torch.Generator().manual_seed(0)
    x = torch.randn(300, 6, generator=g)
    groups = torch.arange(300) // 10
    y = x[:, :3] @ torch.tensor([[1.0, 0.0, 0.5], [0.0, 2.0, 0.0], [0.3, 0.0, 1.0]])
    assert tool.ridge_heldout_rmse(x, y, groups, folds=5, lam=1e-6).max() < 1e-3  # a linear map is read back
    noise = torch.randn(300, 6, generator=g)
    rmse = tool.ridge_heldout_rmse(noise, y, groups, folds=5)
    assert (rmse > 0.9 * y.std(0)).all()  # features that do not carry y leave the spread
    # on a real checkpoint: windows of the first frames, one row per feature set, errors in cm
    obs, obj, episode = tool.early_windows(tool.DemoDataset(tiny_dataset), 2, 4)
    assert obs[keys.POINT_CLOUD].shape[:2] == (len(obj), 2) and len(torch.unique(episode)) == 3
    r = tool.probe(tiny_checkpoint, frames=4, folds=3, data=str(tiny_dataset))
    assert set(r["rmse_cm"]) == {"local + center", "local", "center", "agent state"} and r["windows"] == 12


def test_failure_modes_split_missed_grasps_from_lost_objects_and_outer_placements():
    summarize = load_script("benchmarks/failure_modes.py").summarize
    rows = [  # two successes near the middle, a missed grasp and a dropped object at the edges
        {"success": True, "lift_cm": 27.0, "closest_cm": 0.5, "object_start": [0.00, 0.55]},
        {"success": True, "lift_cm": 26.0, "closest_cm": 0.7, "object_start": [0.01, 0.56]},
        {"success": False, "lift_cm": 0.3, "closest_cm": 3.0, "object_start": [0.10, 0.55]},
        {"success": False, "lift_cm": 9.0, "closest_cm": 1.0, "object_start": [-0.10, 0.56]},
    ]
    s = summarize(rows, lift_cm=2.0)
    assert (s["failed_not_lifted"], s["failed_lifted"]) == (1, 1)
    assert (s["success"], s["success_inner_half"], s["success_outer_half"]) == (0.5, 1.0, 0.0)
    assert s["closest_cm_success"] == 0.6 and s["closest_cm_failure"] == 2.0


def test_failure_modes_trace_plays_the_expert_and_the_policy_on_one_seed(tiny_checkpoint):
    import colaflow

    tool = load_script("benchmarks/failure_modes.py")
    kwargs = {k: v for k, v in colaflow.policy_env_kwargs(tiny_checkpoint).items() if k != "task"}
    kwargs["episode_len"] = 40
    states, actions, ok = tool.rollout(None, "metaworld/door-open-v3", 3, kwargs)
    assert states.shape[0] == actions.shape[0] + 1 == 41 and actions.shape[1] == 4
    again, _, _ = tool.rollout(None, "metaworld/door-open-v3", 3, kwargs)
    assert np.array_equal(states, again)  # a seeded episode: the expert's trace is reproducible
    assert states[-1, 2] != states[0, 2]  # the hand moved
    lines = tool.trace(states, actions, (5, 8))
    assert len(lines) == 3 and lines[0].startswith("t   5  hand z") and f"{actions[5, 2]:+.2f}" in lines[0]
    p_states, p_actions, _ = tool.rollout(str(tiny_checkpoint), "metaworld/door-open-v3", 3, kwargs, sample_steps=2)
    assert p_actions.shape == actions.shape and np.isfinite(p_actions).all() and np.abs(p_actions).max() <= 1.0


def test_learning_curves_merge_methods_from_several_sweep_folders(tmp_path, monkeypatch, capsys):
    """Two sweep folders (e.g. a re-run method beside the baselines' sweep) give one figure per task with
    a line per method, and a table row per method with its seeds' probe points and final success."""
    import json
    import sys

    script = load_script("benchmarks/learning_curves.py")

    def write(root, method, seed, final, curve):
        run = root / method / "metaworld" / "hammer-v3" / f"seed{seed}"
        run.mkdir(parents=True)
        doc = {"method": method, "task": "metaworld/hammer-v3", "aggregated": {"success_rate": final}, "train_s": 500.0,
               "learning_curve": [{"step": s, "train_s": t, "success_rate": r, "val_chunk_mse": 0.1} for s, t, r in curve]}
        (run / "results.json").write_text(json.dumps(doc))

    write(tmp_path / "a", "colaflow_nowrist", 0, 0.88, [(700, 280.0, 0.9), (1500, 538.0, 0.9)])
    write(tmp_path / "a", "colaflow_nowrist", 1, 0.94, [(703, 280.0, 0.8), (1500, 498.0, 0.9)])
    write(tmp_path / "b", "dp3", 0, 0.60, [(160, 280.0, 0.3), (330, 560.0, 0.6)])
    monkeypatch.setattr(sys, "argv", ["learning_curves.py", str(tmp_path / "a"), str(tmp_path / "b"),
                                      "--out", str(tmp_path / "fig")])
    script.main()
    table = (tmp_path / "fig" / "curves.md").read_text()
    assert "| metaworld/hammer-v3 | colaflow_nowrist | 2 | 700:0.90 1500:0.90; 703:0.80 1500:0.90 | 0.88, 0.94 | 500, 500 |" in table
    assert "| metaworld/hammer-v3 | dp3 | 1 | 160:0.30 330:0.60 | 0.60 | 500 |" in table
    assert (tmp_path / "fig" / "curves_metaworld_hammer-v3.png").stat().st_size > 10_000


def test_learning_curves_name_each_ablation_sweep_of_one_method(tmp_path, monkeypatch):
    """``NAME=PATH`` roots give one line per ablation sweep although every run has the same method id;
    a path with ``=`` in a folder name below the first part stays a path."""
    import json
    import sys
    from pathlib import Path

    script = load_script("benchmarks/learning_curves.py")
    assert script.named_root("no_norm=/x/y") == ("no_norm", Path("/x/y"))
    assert script.named_root("/x/a=b/y") == (None, Path("/x/a=b/y"))
    for sweep, final in (("default", 0.80), ("no_norm", 0.68)):
        run = tmp_path / sweep / "colaflow_nowrist" / "metaworld" / "assembly-v3" / "seed0"
        run.mkdir(parents=True)
        doc = {"method": "colaflow_nowrist", "task": "metaworld/assembly-v3", "aggregated": {"success_rate": final},
               "train_s": 300.0, "learning_curve": [{"step": 250, "train_s": 150.0, "success_rate": final,
                                                    "val_chunk_mse": 0.03}]}
        (run / "results.json").write_text(json.dumps(doc))
    monkeypatch.setattr(sys, "argv", ["learning_curves.py", f"base={tmp_path / 'default' / 'colaflow_nowrist'}",
                                      f"paper_norm={tmp_path / 'no_norm' / 'colaflow_nowrist'}", "--out", str(tmp_path / "fig")])
    script.main()
    table = (tmp_path / "fig" / "curves.md").read_text()
    assert "| metaworld/assembly-v3 | base | 1 | 250:0.80 | 0.80 | 300 |" in table
    assert "| metaworld/assembly-v3 | paper_norm | 1 | 250:0.68 | 0.68 | 300 |" in table
    monkeypatch.setattr(sys, "argv", ["learning_curves.py", str(tmp_path / "nowhere")])
    with pytest.raises(SystemExit, match="no results.json under"):
        script.main()


def test_latent_oracle_replays_the_demonstrations_and_reports_the_blur_per_action_dimension(
        tiny_dataset, tiny_checkpoint, tmp_path, capsys):
    """The raw replay reproduces the expert's success (the env is replayable from a demonstration's seed);
    the per-dimension errors are those of the chunks the latent replay encodes."""
    import json

    tool = load_script("benchmarks/latent_oracle.py")
    out = tool.main([str(tiny_checkpoint), "--episodes", "2", "--data", str(tiny_dataset), "--out",
                     str(tmp_path / "oracle.json")])
    assert out["episodes"] == 2 and out["raw_replay_success"] == 1.0
    assert out["latent_replay_success"] in (0.0, 0.5, 1.0)
    assert json.loads((tmp_path / "oracle.json").read_text()) == out
    # one chunk by hand: its error bounds the reported peak, and the dims are the action's 4
    method, _, _ = tool.load_checkpoint(tiny_checkpoint)
    method.eval()
    ds = tool.DemoDataset(tiny_dataset)
    first = ds.frames.get(keys.ACTION)[ds.frames.get(keys.EPISODE) == 0][:16]
    norm = method.normalizer.normalize(keys.ACTION, first[None])
    with torch.no_grad():
        err = (method.decoder(method.encoder(norm)[0], None) - norm).abs().amax(dim=(0, 1))
    per_dim = out["recon_per_dim"]
    assert len(per_dim["mse"]) == len(per_dim["max_abs"]) == 4
    assert all(p >= e - 1e-6 for p, e in zip(per_dim["max_abs"], err.tolist(), strict=True))
    assert all(0 < m <= p * p + 1e-9 for m, p in zip(per_dim["mse"], per_dim["max_abs"], strict=True))
    closed = tool.main([str(tiny_checkpoint), "--episodes", "1", "--data", str(tiny_dataset), "--closed-loop"])
    assert closed["closed_loop_raw_success"] == 1.0 and closed["closed_loop_latent_success"] in (0.0, 1.0)
    with pytest.raises(SystemExit, match="pass the demonstrations with --data DIR"):
        tool.main([str(tiny_checkpoint)])  # the tiny run records no data.dir
    with pytest.raises(SystemExit) as missing:
        tool.main([str(tiny_checkpoint), "--data", str(tmp_path / "moved")])
    assert missing.value.code == 2 and capsys.readouterr().err.startswith(f"error: no dataset at {tmp_path / 'moved'}")


def test_the_closed_loop_oracle_reads_the_experts_chunk_from_the_state_the_executed_actions_reach(tiny_dataset):
    """Driven by the demonstration's own first 8 actions, the shadow env's expert continues with exactly the
    demonstration's next 16 (the env is replayable and the expert deterministic); replanning with the expert's
    chunks, 8 actions at a time, therefore reproduces the demonstration and succeeds within its length."""
    import envs

    tool = load_script("benchmarks/latent_oracle.py")
    ds = tool.DemoDataset(tiny_dataset)
    demo = ds.frames.get(keys.ACTION)[ds.frames.get(keys.EPISODE) == 0]
    seed = ds.meta["episode_seeds"][0]
    task = ds.meta["task"]
    env = envs.make_env(task, n_obs_steps=1, modalities=())
    shadow = envs.make_env(task, n_obs_steps=1, modalities=(), episode_len=len(demo) + 16)
    expert = envs.make_expert(task, shadow)
    chunk = tool.expert_chunk(shadow, expert, seed, list(demo[:8]), 16)
    torch.testing.assert_close(chunk, demo[8:24], atol=1e-5, rtol=0)
    off = tool.expert_chunk(shadow, expert, seed, [-demo[0]] * 8, 16)  # pushed the other way: off the demonstration
    assert not torch.allclose(off, demo[8:24], atol=1e-3)
    assert tool.closed_loop_replay(env, shadow, expert, seed, envs.success_mode(task), len(demo))
    env.close()
    shadow.close()


def test_sampler_steps_reevaluates_each_run_once_with_euler_steps_and_tabulates_them(tiny_checkpoint, tmp_path):
    import shutil

    from colaflow.eval.config import EvalConfig
    from colaflow.eval.recipe import evaluate_checkpoint

    tool = load_script("benchmarks/sampler_steps.py")
    run = tmp_path / "sweep" / "colaflow_nowrist" / "metaworld" / "door-open-v3" / "seed0"
    shutil.copytree(tiny_checkpoint, run / "checkpoint")
    own = evaluate_checkpoint(run / "checkpoint", EvalConfig(episodes=1, latency_calls=3, progress=False, plots=False),
                              simulator=envs, out_dir=run, verbose=False)
    assert [r for r, _ in tool.latent_flow_runs([tmp_path / "sweep"])] == [run]  # eval_* folders and runs without checkpoints are not runs
    text = tool.main([str(tmp_path / "sweep"), "--steps", "1", "3", "--out", str(tmp_path / "t.md")])
    euler = json.loads((run / "eval_euler3" / "results.json").read_text())
    assert euler["method"] == "colaflow_nowrist+euler3" and euler["config"]["method"]["sampler"] == "euler"
    assert euler["settings"]["seeds"] == own["settings"]["seeds"]  # the run's own episodes
    one = f"{own['aggregated']['pc_success']:.0f} % / {own['aggregated']['smoothness_mean']:.4f}"
    assert f"| metaworld/door-open-v3 | colaflow_nowrist | 0 | {one}" in text  # 1 step: the run's own evaluation
    assert "3 steps vs 1 step:" in text and (tmp_path / "t.md").read_text().strip() == text.strip()
    assert f"| metaworld/door-open-v3 | colaflow_nowrist | 1 | {own['aggregated']['pc_success']:.1f} % |" in text  # per task
    stamp = (run / "eval_euler3" / "results.json").stat().st_mtime_ns
    tool.main([str(tmp_path / "sweep"), "--steps", "1", "3"])
    assert (run / "eval_euler3" / "results.json").stat().st_mtime_ns == stamp  # finished evaluation reused
    with pytest.raises(SystemExit, match="include 1"):
        tool.main([str(tmp_path / "sweep"), "--steps", "2", "3"])
    text = tool.main([str(tmp_path / "sweep"), "--steps", "1", "3", "--noise-scales", "0.5"])
    cold = json.loads((run / "eval_euler3_noise0.5" / "results.json").read_text())
    assert cold["config"]["method"]["noise_scale"] == 0.5 and cold["config"]["method"]["sample_steps"] == 3
    assert cold["settings"]["seeds"] == own["settings"]["seeds"]
    assert not (run / "eval_euler1_noise0.5").exists()  # one step from scaled noise is not a sampler variant
    assert (run / "eval_euler3" / "results.json").stat().st_mtime_ns == stamp
    assert "3 steps, noise 0.5 vs 1 step:" in text and "3 steps vs 1 step:" in text
    with pytest.raises(SystemExit, match=">= 0"):
        tool.main([str(tmp_path / "sweep"), "--steps", "1", "3", "--noise-scales", "-1"])
    text = tool.main([str(tmp_path / "sweep"), "--steps", "1", "3", "--candidates", "4"])
    chosen = json.loads((run / "eval_euler3_select4" / "results.json").read_text())
    assert chosen["method"] == "colaflow_nowrist+euler3+select4" and chosen["config"]["method"]["candidates"] == 4
    assert chosen["settings"]["seeds"] == own["settings"]["seeds"]
    assert (run / "eval_euler3" / "results.json").stat().st_mtime_ns == stamp
    assert "3 steps, select 4 vs 1 step:" in text and "3 steps vs 1 step:" in text
    with pytest.raises(SystemExit, match="counts >= 1"):
        tool.main([str(tmp_path / "sweep"), "--steps", "1", "3", "--candidates", "0"])


def test_heldout_metrics_scores_the_training_episodes_and_refuses_a_missing_held_out_split(
        tiny_dataset, tiny_checkpoint, capsys, monkeypatch) -> None:
    tool = load_script("benchmarks/heldout_metrics.py")
    argv = ["heldout_metrics.py", str(tiny_checkpoint), "--data", str(tiny_dataset)]
    monkeypatch.setattr("sys.argv", [*argv, "--split", "train"])
    tool.main()
    train = json.loads(capsys.readouterr().out)
    # the tiny run held nothing out: its training split is all 3 demos, each stage scored on them
    assert train["split"] == "train" and train["episodes"] == [0, 1, 2] and train["windows"] > 0
    assert all(math.isfinite(train[k]) and train[k] > 0 for k in ("latent/recon_mse", "flow/chunk_mse"))
    monkeypatch.setattr("sys.argv", [*argv, "--split", "val"])
    with pytest.raises(SystemExit, match="held out no episodes"):
        tool.main()
    monkeypatch.setattr("sys.argv", argv[:2])
    with pytest.raises(SystemExit, match="records no data.dir"):
        tool.main()
