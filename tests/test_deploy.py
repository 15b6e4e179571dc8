"""recipes/deploy.py on the MuJoCo robot: fixed-rate chunk execution, latency, safety stops, recording."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import load_script
from omegaconf import OmegaConf

import colaflow
import envs
from colaflow import keys
from colaflow.data.dataset import DemoDataset
from colaflow.robot.control import EpisodeRecorder, LoopConfig, run_episode
from colaflow.robot.observation import ObservationBuilder
from envs.sim_robot import SimRobot

ROOT = Path(__file__).resolve().parents[1]
TASK = "metaworld/door-open-v3"


def _cfg(**overrides):
    cfg = OmegaConf.load(ROOT / "recipes/configs/deploy.yaml")
    del cfg["hydra"], cfg["defaults"]
    return OmegaConf.merge(cfg, OmegaConf.from_dotlist([f"{k}={v}" for k, v in overrides.items()]))


def _builder(robot: SimRobot) -> ObservationBuilder:
    return ObservationBuilder([keys.AGENT_POS, keys.POINT_CLOUD], 2, crop_min=robot.crop[0], crop_max=robot.crop[1])


def test_deploy_recipe_runs_a_checkpoint_on_the_sim_robot_and_records_a_trainable_dataset(tiny_checkpoint, tmp_path):
    cmd = [sys.executable, "recipes/deploy.py", f"checkpoint={tiny_checkpoint}", "robot=sim", f"task={TASK}",
           "episodes=2", "max_steps=12", "realtime=false", f"out={tmp_path}", "logger=tensorboard"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "deadline misses" in proc.stdout and "[deploy | sim | metaworld/door-open-v3]" in proc.stdout
    doc = json.loads((tmp_path / "deploy.json").read_text())
    assert [e["steps"] for e in doc["episodes"]] == [12, 12] and doc["steps"] == 24
    # the sim robot's episode ends at max_steps; a policy trained 2 steps does not open the door
    assert all(e["stop_reason"] == "done" and not e["success"] for e in doc["episodes"])
    assert doc["latency_ms_median"] > 0 and 0 <= doc["deadline_misses"] <= 24
    data = DemoDataset(tmp_path / "episodes")
    assert data.meta["n_episodes"] == 2 and data.meta["source"] == "deploy"
    spec = data.meta["task_spec"]  # the rate, box and step limit the loop ran with; a sim robot's task is simulated
    assert data.meta["control_hz"] == spec["control_hz"] == 80.0 and spec["episode_len"] == 12 and spec["simulated"]
    assert spec["crop"] == [list(b) for b in envs.point_cloud_crop(TASK)] and spec["agent_pos_xyz"] == [0, 3, 6]
    f = data.frames
    assert f.get(keys.POINT_CLOUD).shape == (24, 512, 3) and f.get(keys.ACTION).shape == (24, 4)
    assert f.get(keys.EPISODE).tolist() == [0] * 12 + [1] * 12
    assert (f.get(keys.ACTION).abs() <= 1).all()
    assert np.all(np.diff(f.get("timestamp")[:12].numpy()) > 0)
    assert list((tmp_path / "logs" / "deploy").glob("events.out.tfevents.*"))
    # the recorded episodes train like collected demonstrations
    from colaflow.training.config_schema import compose_method_config
    from colaflow.training.setup import build_run

    method_cfg = compose_method_config("colaflow_nowrist", ROOT / "recipes/configs")
    run = build_run(method_cfg, tmp_path / "episodes", n_obs_steps=2)
    assert len(run.train) == 24


def test_eager_loop_actions_equal_a_plain_env_rollout(tiny_checkpoint):
    """Through the robot interface the policy sees what envs.make_env gives: same actions, step for step."""
    import envs

    robot = SimRobot(TASK, episode_len=10)
    frames: list = []
    try:
        policy = colaflow.load_policy(tiny_checkpoint, seed=0)
        run_episode(robot, policy, _builder(robot), LoopConfig(max_steps=10, realtime=False), seed=7, frames=frames)
    finally:
        robot.close()
    env = envs.make_env(**colaflow.policy_env_kwargs(tiny_checkpoint), episode_len=10, seed=7)
    with torch.no_grad():
        ref = env.rollout(10, colaflow.load_policy(tiny_checkpoint, seed=0))
    env.close()
    got = torch.stack([f.get(keys.ACTION) for f in frames])
    assert got.shape == (10, 4)
    assert torch.allclose(got, ref.get(keys.ACTION).clamp(-1, 1), atol=1e-6)


class _CountingRobot(SimRobot):
    acted = 0

    def act(self, action):
        super().act(action)
        self.acted += 1


class _FrozenCamera(_CountingRobot):
    """The camera stops delivering after 5 actions: the same frame, with its old timestamp, comes back."""

    def observe(self):
        obs = super().observe()
        if self.acted == 5:
            self.stuck = obs.rgbd["global"]
        if self.acted > 5:
            obs.rgbd["global"] = self.stuck
        return obs


class _NanJoint(_CountingRobot):
    """A joint reading turns NaN after 4 actions."""

    def observe(self):
        obs = super().observe()
        if self.acted >= 4:
            obs.proprio[0] = np.nan
        return obs


# stale limit 1.5 periods: the frame of step 5 is 1 period old at step 6, 2 periods at step 7 (stop)
@pytest.mark.parametrize(("cls", "steps", "reason"), [(_FrozenCamera, 7, "stale observation"),
                                                      (_NanJoint, 4, "NaN/inf")])
def test_stale_or_non_finite_observations_stop_the_episode_and_keep_its_steps(tiny_checkpoint, tmp_path, cls, steps,
                                                                              reason):
    robot = cls(TASK, episode_len=30)
    frames: list = []
    try:
        report = run_episode(robot, colaflow.load_policy(tiny_checkpoint), _builder(robot),
                             LoopConfig(max_steps=30, realtime=False, stale_after_s=1.5 / 80), seed=0, frames=frames)
    finally:
        robot.close()
    assert report.stop_reason.startswith("safety:") and reason in report.stop_reason
    assert report.steps == steps == len(frames)
    rec = EpisodeRecorder(tmp_path / "ep", task=TASK, episodes=3)
    rec.add(frames, attempt=0, seed=0)
    assert DemoDataset(rec.finalize()).meta["n_frames"] == steps


def test_actions_are_clipped_into_the_configured_box_and_the_rate_is_held(tiny_checkpoint):
    robot = SimRobot(TASK, episode_len=20)
    frames: list = []
    try:
        cfg = LoopConfig(max_steps=16, realtime=True, control_hz=40.0, action_low=[-0.01] * 4, action_high=[0.01] * 4)
        t0 = __import__("time").perf_counter()
        report = run_episode(robot, colaflow.load_policy(tiny_checkpoint), _builder(robot), cfg, seed=1, frames=frames)
        wall = __import__("time").perf_counter() - t0
    finally:
        robot.close()
    acts = torch.stack([f.get(keys.ACTION) for f in frames])
    assert acts.abs().max() <= 0.01 + 1e-7 and report.clipped_steps > 0
    assert report.period_ms == pytest.approx(25.0)
    assert len(report.latency_ms) == 16
    # 16 steps at 40 Hz take at least 15 periods unless every step missed its deadline
    assert wall >= 15 * 0.025 or report.deadline_misses > 0


def test_deploy_refuses_bad_input(tiny_checkpoint):
    run = load_script("recipes/deploy.py").run

    with pytest.raises(ValueError, match="checkpoint=DIR is required"):
        run(_cfg())
    with pytest.raises(ValueError, match="robot=sim or robot=module.path:ClassName"):
        run(_cfg(checkpoint=str(tiny_checkpoint), robot="franka"))


class ArmStandIn(SimRobot):
    """A user's own robot class (``robot=module:Class``): the sim robot behind it, at its own rate."""

    def __init__(self, hz: float = 25.0):
        super().__init__(TASK, episode_len=6)
        self.control_hz = hz


def test_a_user_robots_recording_records_its_rate_box_and_the_checkpoints_hand(tiny_checkpoint, tmp_path):
    run = load_script("recipes/deploy.py").run

    run(_cfg(checkpoint=str(tiny_checkpoint), robot="test_deploy:ArmStandIn", **{"robot_kwargs.hz": 20.0},
             max_steps=6, realtime="false", out=str(tmp_path), logger="none", action_low=[-0.5] * 4))
    spec = DemoDataset(tmp_path / "episodes").meta["task_spec"]
    assert not spec["simulated"] and spec["control_hz"] == 20.0 and spec["episode_len"] == 6
    assert spec["action_low"] == [-0.5] * 4 and spec["action_high"] == [1.0] * 4
    assert spec["cameras"] == {"point_cloud": "global"} and spec["agent_pos_xyz"] == [0, 3, 6]  # the checkpoint's
    assert spec["crop"] == [list(b) for b in envs.point_cloud_crop(TASK)]  # the robot's own box


def test_a_focused_cloud_on_the_robot_equals_the_envs_and_needs_the_gripper():
    """``focus_points``: the robot's ObservationBuilder samples around ``gripper_xyz`` as envs.make_env samples
    around the gripper (same cloud for the same state); a robot that reports no gripper is one clear error."""
    import dataclasses

    import envs
    from colaflow.robot.observation import ObservationError

    robot = SimRobot(TASK, episode_len=10)
    env = envs.make_env(TASK, seed=3, n_obs_steps=1, modalities=("point_cloud",), focus_points=128)
    try:
        builder = ObservationBuilder([keys.AGENT_POS, keys.POINT_CLOUD], 1, crop_min=robot.crop[0],
                                     crop_max=robot.crop[1], focus_points=128, focus_radius=0.1)
        obs = robot.reset(seed=3)
        got = builder.frame(obs)[keys.POINT_CLOUD]
        ref = env.reset()[keys.POINT_CLOUD][-1]
        plain = ObservationBuilder([keys.AGENT_POS, keys.POINT_CLOUD], 1, crop_min=robot.crop[0],
                                   crop_max=robot.crop[1]).frame(obs)[keys.POINT_CLOUD]
        assert torch.allclose(got, ref, atol=1e-5)
        assert not torch.allclose(got, plain, atol=1e-3)
        with pytest.raises(ObservationError, match="sampled around the gripper .*gripper_xyz=None"):
            builder.frame(dataclasses.replace(obs, gripper_xyz=None))
    finally:
        robot.close()
        env.close()


def test_the_deployment_walkthrough_block_is_runnable_as_written():
    """benchmarks/deployment_walkthrough.py runs docs/deployment.md's whole-path block: every line is a python
    command, each recipe exists and gets test-sized settings, and the block goes from training to the export."""
    walk = load_script("benchmarks/deployment_walkthrough.py")
    lines = walk.doc_commands()
    runs = [walk.runnable(line) for line in lines]
    recipes = [Path(a[1]) for a in runs if a[1].endswith(".py")]
    assert all(r.exists() for r in recipes) and [r.name for r in recipes][0] == "colaflow_offline.py"
    assert {"colaflow_offline.py", "deploy.py", "export_policy.py"} <= {r.name for r in recipes}
    assert any("import_lerobot" in line for line in lines) and any("exported=" in line for line in lines)
    assert runs[0][2:4] == ["task=metaworld/door-open-v3", "out=outputs/door"] and "train.steps.flow=20" in runs[0]
