"""The exported chunk policy: loaded by torch alone in a fresh process, equal to the eager policy."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import colaflow
import envs
from colaflow import keys
from colaflow.deployable import EXPORT_VERSION
from colaflow.export import export_checkpoint
from colaflow.io.checkpoint import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]

RUNNER = """
import sys, torch
from colaflow.deployable import load_exported
policy = load_exported(sys.argv[1])
obs = torch.load(sys.argv[2], weights_only=True)
outs = []
for seed in (0, 1):
    torch.manual_seed(seed)
    outs.append(policy(obs))
torch.save(torch.stack(outs), sys.argv[3])
loaded = [m for m in ("colaflow.training", "colaflow.policies", "colaflow.runtime", "tensordict", "torchrl") if m in sys.modules]
print("LOADED", loaded)
"""


EXECUTOR_LOOP = """
import json, sys, torch
folder, steps = sys.argv[1], torch.load(sys.argv[2], weights_only=True)
spec = json.load(open(folder + "/policy.json"))
step = torch.export.load(folder + "/executor.pt2").module()
ex, names = spec["executor"], [i["key"] for i in spec["inputs"]]
batch = steps[0]["is_init"].shape[0]
chunks = torch.zeros(batch, *ex["state"]["chunks"])
ages = torch.full((batch, *ex["state"]["ages"]), -1)
torch.manual_seed(int(sys.argv[4]))
actions = []
for s in steps:
    with torch.no_grad():
        action, chunks, ages, held = step(*[s[k] for k in names], s["is_init"], chunks, ages)
    assert not held.any()
    actions.append(action)
torch.save(torch.stack(actions), sys.argv[3])
print("LOADED", sorted(m for m in sys.modules if m.split(".")[0] in ("colaflow", "tensordict", "torchrl", "envs")))
"""


@pytest.fixture(scope="module")
def exported(tiny_checkpoint, tmp_path_factory) -> Path:
    return export_checkpoint(tiny_checkpoint, tmp_path_factory.mktemp("exported"))


def test_exported_policy_equals_eager_on_a_real_observation_in_a_fresh_process(tiny_checkpoint, exported, tmp_path):
    spec = json.loads((exported / "policy.json").read_text())
    assert [i["key"] for i in spec["inputs"]] == [keys.AGENT_POS, keys.POINT_CLOUD]
    assert spec["horizon"] == 16 and spec["action_dim"] == 4 and spec["version"] == EXPORT_VERSION == 3
    # the checkpoint's executor (the paper's: 8 of 16, one chunk open loop) and the sampling the program was traced with
    assert (spec["executor"]["replan_interval"], spec["executor"]["temporal_ensemble"]) == (8, None)
    assert spec["sampling"]["sample_steps"] == 1 and spec["sampling"]["noise_scale"] == 1.0
    assert spec["check_max_abs_diff"] == 0.0
    env = envs.make_env(**colaflow.policy_env_kwargs(tiny_checkpoint), seed=3)
    td = env.reset().unsqueeze(0)
    env.close()
    obs = {k: td.get(k).clone() for k in (keys.AGENT_POS, keys.POINT_CLOUD)}
    torch.save(obs, tmp_path / "obs.pt")
    proc = subprocess.run([sys.executable, "-c", RUNNER, str(exported), str(tmp_path / "obs.pt"), str(tmp_path / "out.pt")],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "LOADED []" in proc.stdout  # neither training code, policies, the runtime, TensorDict nor TorchRL
    got = torch.load(tmp_path / "out.pt", weights_only=True)

    method, _, _ = load_checkpoint(tiny_checkpoint)
    eager = method.chunk_policy(seed=None)  # global-RNG noise, like the program
    want = []
    with torch.no_grad():
        for seed in (0, 1):
            torch.manual_seed(seed)
            want.append(eager(td.select(*obs).clone()).get(keys.ACTION_CHUNK))
    want = torch.stack(want)
    assert got.shape == (2, 1, 16, 4)
    assert torch.equal(got, want)
    assert not torch.equal(got[0], got[1])  # the noise seed matters: the comparison is not vacuous


def test_exported_policy_refuses_bad_observations(exported):
    from colaflow.deployable import load_exported

    policy = load_exported(exported)
    good = {keys.AGENT_POS: torch.zeros(1, 2, 9), keys.POINT_CLOUD: torch.rand(1, 2, 512, 3)}
    assert policy(good).shape == (1, 16, 4)
    with pytest.raises(KeyError, match="needs observation 'point_cloud'"):
        policy({keys.AGENT_POS: good[keys.AGENT_POS]})
    with pytest.raises(ValueError, match=r"expected \[B, 2, 512, 3\]"):
        policy({**good, keys.POINT_CLOUD: torch.rand(1, 2, 100, 3)})
    bad = good[keys.AGENT_POS].clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN/inf"):
        policy({**good, keys.AGENT_POS: bad})
    with pytest.raises(FileNotFoundError, match="not an exported policy"):
        load_exported(exported.parent)


def test_deploy_loop_with_the_exported_program_acts_like_the_eager_policy(tiny_checkpoint, exported):
    from conftest import load_script
    from omegaconf import OmegaConf

    from colaflow.io.checkpoint import read_meta
    from colaflow.robot.control import LoopConfig, run_episode
    from colaflow.robot.observation import ObservationBuilder
    from envs.sim_robot import SimRobot

    meta = read_meta(tiny_checkpoint)
    make_policy = load_script("recipes/deploy.py").make_policy
    policies = {"eager": colaflow.load_policy(tiny_checkpoint),
                "exported": make_policy(OmegaConf.create({"checkpoint": str(tiny_checkpoint), "exported": str(exported)}),
                                        meta)}
    actions = {}
    robot = SimRobot("metaworld/door-open-v3", episode_len=12)
    try:
        for name, policy in policies.items():
            frames: list = []
            builder = ObservationBuilder([keys.AGENT_POS, keys.POINT_CLOUD], 2, crop_min=robot.crop[0],
                                         crop_max=robot.crop[1])
            torch.manual_seed(5)
            run_episode(robot, policy, builder, LoopConfig(max_steps=12, realtime=False), seed=3, frames=frames)
            actions[name] = torch.stack([f.get(keys.ACTION) for f in frames])
    finally:
        robot.close()
    assert actions["eager"].shape == (12, 4)
    assert torch.equal(actions["eager"], actions["exported"])


def test_a_policy_choosing_among_candidates_is_refused_not_exported_without_its_choice(tiny_checkpoint, tmp_path):
    from colaflow.export import write_exported

    method, _, _ = load_checkpoint(tiny_checkpoint)
    method.config.candidates = 4
    with pytest.raises(ValueError, match="candidates=4 keeps the sampled chunk that continues"):
        write_exported(method, tmp_path / "out")
    assert not (tmp_path / "out" / "policy.pt2").exists()


def _rollout_two_envs(policy, checkpoint, steps: int, reset_row1_at: int, seed: int):
    """Step two real door-open envs as a batch of 2 with ``policy`` (eager), resetting env 1 alone at step
    ``reset_row1_at``; per step the observations and ``is_init`` it read, and the actions."""
    names = [keys.AGENT_POS, keys.POINT_CLOUD]
    pair = [envs.make_env(**colaflow.policy_env_kwargs(checkpoint), seed=s) for s in (3, 4)]
    try:
        tds = [e.reset() for e in pair]
        torch.manual_seed(seed)
        record, actions = [], []
        for t in range(steps):
            if t == reset_row1_at:
                tds[1] = pair[1].reset()
            td = torch.stack([d.select(*names, keys.IS_INIT) for d in tds])
            record.append({**{k: td.get(k).clone() for k in names}, "is_init": td.get(keys.IS_INIT).reshape(2).clone()})
            with torch.no_grad():
                action = policy(td.clone()).get(keys.ACTION)
            actions.append(action)
            tds = [e.step(tds[i].set(keys.ACTION, action[i])).get("next") for i, e in enumerate(pair)]
    finally:
        for e in pair:
            e.close()
    return record, torch.stack(actions)


@pytest.mark.parametrize("executor", [{}, {"temporal_ensemble": 0.0, "replan_interval": 1},
                                      {"temporal_ensemble": 0.0, "replan_interval": 1, "snap_gripper": True}],
                         ids=["checkpoint", "ensemble", "snapped gripper"])
def test_exported_executor_in_a_torch_only_process_acts_like_the_eager_policy(tiny_checkpoint, exported, tmp_path,
                                                                               executor):
    """The whole executor (one chunk open loop, as the tiny checkpoint was trained; the main job's temporal
    ensemble re-planning every step) stepped over a batch of two real MetaWorld rollouts, one reset mid-way."""
    folder = exported if not executor else export_checkpoint(tiny_checkpoint, tmp_path / "exported", **executor)
    spec = json.loads((folder / "policy.json").read_text())["executor"]
    assert spec["kind"] == ("temporal_ensemble" if executor else "chunk") and spec["check_max_abs_diff"] == 0.0
    assert spec["action_bounds"] == {"low": [-1.0] * 4, "high": [1.0] * 4}  # the task's box, as load_policy clips
    assert (spec["gripper_levels"] is not None) == bool(executor.get("snap_gripper"))
    eager = colaflow.load_policy(tiny_checkpoint, **executor)
    # one chunk open loop re-plans only at resets and every 8 steps: reset row 1 where both rows re-plan
    record, want = _rollout_two_envs(eager, tiny_checkpoint, steps=14, reset_row1_at=8 if not executor else 5, seed=7)
    assert bool(record[0]["is_init"].all()) and record[8 if not executor else 5]["is_init"].tolist() == [False, True]
    torch.save(record, tmp_path / "steps.pt")
    proc = subprocess.run([sys.executable, "-c", EXECUTOR_LOOP, str(folder), str(tmp_path / "steps.pt"),
                           str(tmp_path / "actions.pt"), "7"], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "LOADED []" in proc.stdout  # torch alone: no colaflow, TensorDict, TorchRL or envs module
    got = torch.load(tmp_path / "actions.pt", weights_only=True)
    assert got.shape == (14, 2, 4)
    assert torch.equal(got, want)
    assert not torch.equal(want[:, 0], want[:, 1])  # the rows see their own scenes: the batch is not one row twice


def test_exported_programs_take_a_batch(exported):
    from colaflow.deployable import load_executor, load_exported

    obs = {keys.AGENT_POS: torch.rand(3, 2, 9), keys.POINT_CLOUD: torch.rand(3, 2, 512, 3)}
    torch.manual_seed(0)
    chunks = load_exported(exported)(obs)
    assert chunks.shape == (3, 16, 4)
    executor = load_executor(exported)
    torch.manual_seed(0)
    first = executor(obs, torch.ones(3, dtype=torch.bool))
    assert torch.equal(first, chunks[:, 0].clamp(-1, 1))  # a new chunk's first action, clipped to the box
    second = executor(obs)  # no re-plan at step 2 of 8: the chunk's next entry, no noise drawn
    assert torch.equal(second, chunks[:, 1].clamp(-1, 1))
