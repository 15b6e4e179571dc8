"""A trained checkpoint as a drop-in TorchRL policy: env.rollout, a collector over a batched env."""

from __future__ import annotations

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import SerialEnv

import colaflow
import envs
from colaflow import keys
from colaflow.io.checkpoint import CheckpointError


def test_load_policy_works_with_env_rollout(tiny_checkpoint):
    kwargs = colaflow.policy_env_kwargs(tiny_checkpoint)
    assert kwargs["n_obs_steps"] == 2 and kwargs["modalities"] == ("point_cloud",)
    env = envs.make_env(**kwargs, episode_len=20)
    policy = colaflow.load_policy(tiny_checkpoint, env=env)
    env.set_seed(0)
    with torch.no_grad():
        td = env.rollout(20, policy)
    assert td.shape == (20,)
    a = td.get(keys.ACTION)
    assert a.shape == (20, 4) and torch.isfinite(a).all()
    # actions come from 16-step chunks executed 8 at a time: 3 chunks for 20 steps
    assert len({tuple(r.flatten().tolist()) for r in td.get(keys.ACTION_CHUNK)}) == 3
    env.close()


def test_load_policy_works_with_a_collector_over_a_batched_env(tiny_checkpoint):
    kwargs = colaflow.policy_env_kwargs(tiny_checkpoint)
    env = SerialEnv(2, lambda: envs.make_env(**kwargs, episode_len=12))
    policy = colaflow.load_policy(tiny_checkpoint)
    collector = Collector(env, policy, frames_per_batch=24, total_frames=24)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.get(keys.ACTION).shape[-1] == 4 and batch.numel() == 24
    assert torch.isfinite(batch.get(keys.ACTION)).all()


def test_load_policy_refuses_a_checkpoint_for_another_action_size(tiny_checkpoint):
    env = envs.make_env("adroit/door", modalities=(), episode_len=5)
    with pytest.raises(CheckpointError, match="4-dim actions but the env takes"):
        colaflow.load_policy(tiny_checkpoint, env=env)
    env.close()


def test_sample_steps_reaches_the_flow_sampler(tiny_checkpoint):
    from colaflow.policies.stages import ConsistencyFlowSample

    policy = colaflow.load_policy(tiny_checkpoint, sample_steps=3)
    samplers = [m for m in policy.chunk_policy.module if isinstance(m, ConsistencyFlowSample)]
    assert len(samplers) == 1 and samplers[0].steps == 3


def reset_observation(checkpoint):
    """A seeded reset of the checkpoint's env (its task, frames and modalities)."""
    env = envs.make_env(**colaflow.policy_env_kwargs(checkpoint), episode_len=4)
    env.set_seed(0)
    obs = env.reset()
    env.close()
    return obs


def chunk_of(checkpoint, obs, **options):
    """The chunk the loaded policy's chunk stage predicts for ``obs`` (``options``: ``load_policy``'s)."""
    policy = colaflow.load_policy(checkpoint, **options)
    with torch.no_grad():
        return policy.chunk_policy(obs.unsqueeze(0).copy()).get(keys.ACTION_CHUNK)


def test_sampler_reaches_the_flow_and_only_changes_multi_step_chunks(tiny_checkpoint):
    obs = reset_observation(tiny_checkpoint)

    def chunk(**options):
        return chunk_of(tiny_checkpoint, obs, seed=3, **options)

    # one step is f(0, z0) for both samplers; with 3 steps Euler integrates the velocity instead of re-noising
    assert torch.equal(chunk(sample_steps=1, sampler="euler"), chunk(sample_steps=1, sampler="consistency"))
    euler, renoise = chunk(sample_steps=3, sampler="euler"), chunk(sample_steps=3, sampler="consistency")
    assert torch.isfinite(euler).all() and not torch.allclose(euler, renoise)
    with pytest.raises(ValueError, match="sampler='heun' must be one of"):
        colaflow.load_policy(tiny_checkpoint, sampler="heun")
    with pytest.raises(ValueError, match="sample_steps=0 must be >= 1"):
        colaflow.load_policy(tiny_checkpoint, sample_steps=0)


def test_noise_scale_zero_makes_the_chunk_a_function_of_the_observation(tiny_checkpoint):
    obs = reset_observation(tiny_checkpoint)

    def chunks(**options):
        return [chunk_of(tiny_checkpoint, obs, seed=seed, **options) for seed in (1, 2)]

    a, b = chunks()
    assert not torch.allclose(a, b)  # the paper's sampler: another noise seed, another chunk
    a, b = chunks(noise_scale=0.0)
    assert torch.equal(a, b)
    with pytest.raises(ValueError, match="noise_scale must be >= 0"):
        colaflow.load_policy(tiny_checkpoint, noise_scale=-1.0)


def test_an_env_cropping_its_cloud_otherwise_than_training_is_refused(tiny_checkpoint, tmp_path):
    import json
    import shutil

    kwargs = colaflow.policy_env_kwargs(tiny_checkpoint)
    meta = json.loads((tiny_checkpoint / "meta.json").read_text())
    lo, hi = meta["point_cloud_crop"]  # recorded from the dataset at training
    raised = envs.make_env(**kwargs, crop_min=(lo[0], lo[1], 0.2), crop_max=tuple(hi))
    with pytest.raises(CheckpointError, match="trained on clouds cropped to"):
        colaflow.load_policy(tiny_checkpoint, env=raised)
    # a checkpoint from before the box was recorded is judged by its cloud statistics
    old = tmp_path / "old"
    shutil.copytree(tiny_checkpoint, old)
    (old / "meta.json").write_text(json.dumps({k: v for k, v in meta.items() if k != "point_cloud_crop"}))
    with pytest.raises(CheckpointError, match="trained on clouds spanning"):
        colaflow.load_policy(old, env=raised)
    raised.close()
    same = envs.make_env(**kwargs)
    colaflow.load_policy(old, env=same)  # the box it was trained in
    same.close()


def test_a_checkpoint_executes_the_actions_per_chunk_it_was_trained_with(tiny_dataset, tmp_path):
    """``env.n_action_steps`` reaches the checkpoint (``build_run``) and the policy replans at that interval;
    ``replan_every`` overrides it at load time."""
    from conftest import TASK, TINY_COLAFLOW

    from colaflow.training.setup import build_run
    from colaflow.training.trainer import TrainConfig, fit

    torch.manual_seed(0)
    run = build_run(TINY_COLAFLOW, tiny_dataset, n_obs_steps=2, n_action_steps=4)
    ckpt = tmp_path / "checkpoint"
    fit(run.method, run.train, TrainConfig(steps={s: 1 for s in run.method.stages}, batch_size=4), ckpt,
        {"task": TASK, "method": TINY_COLAFLOW, "seed": 0, "env": {"n_obs_steps": 2, "n_action_steps": 4}}, run.meta,
        progress=False)
    assert colaflow.load_policy(ckpt).replan_interval == 4
    assert colaflow.load_policy(ckpt, replan_every=16).replan_interval == 16
    with pytest.raises(ValueError, match="replan_every=0 must be between 1 and the chunk's 16 actions"):
        colaflow.load_policy(ckpt, replan_every=0)
