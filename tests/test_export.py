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
loaded = [m for m in ("colaflow.training", "colaflow.policies", "tensordict", "torchrl") if m in sys.modules]
print("LOADED", loaded)
"""


@pytest.fixture(scope="module")
def exported(tiny_checkpoint, tmp_path_factory) -> Path:
    return export_checkpoint(tiny_checkpoint, tmp_path_factory.mktemp("exported"))


def test_exported_policy_equals_eager_on_a_real_observation_in_a_fresh_process(tiny_checkpoint, exported, tmp_path):
    spec = json.loads((exported / "policy.json").read_text())
    assert [i["key"] for i in spec["inputs"]] == [keys.AGENT_POS, keys.POINT_CLOUD]
    assert spec["horizon"] == 16 and spec["n_action_steps"] == 8 and spec["action_dim"] == 4
    assert spec["temporal_ensemble"] is None  # trained without: the deployed executor runs one chunk open loop
    assert spec["check_max_abs_diff"] == 0.0
    env = envs.make_env(**colaflow.policy_env_kwargs(tiny_checkpoint), seed=3)
    td = env.reset().unsqueeze(0)
    env.close()
    obs = {k: td.get(k).clone() for k in (keys.AGENT_POS, keys.POINT_CLOUD)}
    torch.save(obs, tmp_path / "obs.pt")
    proc = subprocess.run([sys.executable, "-c", RUNNER, str(exported), str(tmp_path / "obs.pt"), str(tmp_path / "out.pt")],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "LOADED []" in proc.stdout  # neither training code, policies, TensorDict nor TorchRL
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
