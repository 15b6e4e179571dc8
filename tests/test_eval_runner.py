"""Evaluation runner on a real MetaWorld scene (reach-v3, short episodes, state only unless noted)."""

import numpy as np
import pytest
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import ExcludeTransform, TransformedEnv
from torchrl.modules.tensordict_module.actors import MultiStepActorWrapper

import envs
from colaflow import keys
from colaflow.eval import EvalConfig, evaluate
from colaflow.eval.runner import latency_target, needs_batch_dim
from colaflow.eval.video import write_video

TASK = "metaworld/reach-v3"
EPISODE_LEN = 40
QUIET = EvalConfig(progress=False)


def state_env():
    return envs.make_env(TASK, config=envs.EnvConfig.state_only(episode_len=EPISODE_LEN))


def expert_factory(env):
    return envs.make_expert(TASK, env)


class NoisyExpert(TensorDictModuleBase):
    """The scripted expert plus Gaussian noise drawn from torch's global RNG (a stochastic policy)."""

    def __init__(self, expert, scale=0.6):
        super().__init__()
        self.expert, self.scale = expert, scale
        self.in_keys, self.out_keys = expert.in_keys, expert.out_keys

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td = self.expert(td)
        noisy = td.get(keys.ACTION) + self.scale * torch.randn_like(td.get(keys.ACTION))
        td.set(keys.ACTION, noisy.clamp(-1, 1))
        return td


def noisy_factory(env):
    return NoisyExpert(envs.make_expert(TASK, env))


class ChunkModel(TensorDictModuleBase):
    """agent_pos [B, To, 9] -> action_chunk [B, 16, 4], with noise from its own generator (seeded once,
    like the baselines' samplers): a stand-in chunk policy."""

    in_keys = [keys.AGENT_POS]
    out_keys = [keys.ACTION_CHUNK]

    def __init__(self):
        super().__init__()
        self.generator = torch.Generator().manual_seed(123)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        pos = td.get(keys.AGENT_POS)[..., -1, :4]
        if pos.ndim != 2:
            raise AssertionError(f"chunk policy must see a batch dim, got {tuple(pos.shape)}")
        chunk = torch.tanh(pos[:, None, :] + 0.2 * torch.randn(pos.shape[0], 16, 4, generator=self.generator))
        td.set(keys.ACTION_CHUNK, chunk)
        return td


class WrongShape(TensorDictModuleBase):
    in_keys, out_keys = [keys.STATE], [keys.ACTION]

    def forward(self, td):
        td.set(keys.ACTION, torch.zeros(3))
        return td


def no_success_env():
    return TransformedEnv(state_env(), ExcludeTransform(keys.SUCCESS))


def test_expert_rollouts_record_success_actions_latency_and_smoothness():
    res = evaluate(
        state_env, policy_factory=expert_factory, seeds=[0, 1, 2], config=EvalConfig(progress=False, latency_calls=20)
    )
    assert [e.seed for e in res.episodes] == [0, 1, 2]
    for e in res.episodes:
        assert e.actions.shape == (e.steps, 4) and 1 <= e.steps <= EPISODE_LEN
        assert np.abs(e.actions).max() <= 1.0
        assert len(e.chunk_latency_ms) == e.steps  # no chunk policy: every policy call is timed
        assert 0.0 <= e.smoothness["smoothness"] <= 1.0
        # MetaWorld ends an episode at its first success step
        assert e.success == bool(e.success_steps) and (not e.success or e.success_steps == [e.steps])
    agg = res.aggregated()
    assert agg["success_rate"] == pytest.approx(np.mean([e.success for e in res.episodes]))
    assert agg["pc_success"] == pytest.approx(100 * agg["success_rate"])
    assert agg["smoothness_max"] == pytest.approx(max(e.smoothness["smoothness"] for e in res.episodes))
    assert res.latency["n_calls"] == 20 and res.latency["warmup"] == 10 and res.latency["batch_size"] == 1
    assert res.settings["control_dt"] == pytest.approx(0.0125) and res.settings["max_steps"] == EPISODE_LEN
    assert res.pcd_latency is None  # state-only env: no point-cloud transforms
    assert res.rollout_latency["n_calls"] == sum(e.steps for e in res.episodes) - 10
    # an episode is a function of its seed
    again = evaluate(state_env, policy_factory=expert_factory, seeds=[1], config=EvalConfig(progress=False, latency_calls=1))
    np.testing.assert_array_equal(again.episodes[0].actions, res.episodes[1].actions)


def test_chunk_executor_is_called_at_batch_one_and_replans_every_eight_steps():
    policy = MultiStepActorWrapper(ChunkModel(), n_steps=16, replan_interval=8)
    assert needs_batch_dim(policy) and isinstance(latency_target(policy), ChunkModel)
    res = evaluate(state_env, policy, seeds=[3, 4], config=EvalConfig(progress=False, latency_calls=5, latency_warmup=2))
    e = res.episodes[0]
    assert res.settings["policy_batched"] and res.settings["latency_target"] == "ChunkModel"
    assert len(e.chunk_latency_ms) == -(-e.steps // 8)  # one chunk call per 8 executed steps
    assert res.latency["n_calls"] == 5 and res.latency["warmup"] == 2
    # the policy's own generator is restarted per episode: seed 4 alone plays as it did after seed 3
    alone = evaluate(state_env, policy, seeds=[4], config=EvalConfig(progress=False, latency_calls=1))
    np.testing.assert_array_equal(alone.episodes[0].actions, res.episodes[1].actions)


def test_parallel_workers_reproduce_the_serial_episodes_of_a_stochastic_policy():
    seeds = [0, 1, 2]
    cfg = EvalConfig(progress=False, latency_calls=2)
    serial = evaluate(state_env, policy_factory=noisy_factory, seeds=seeds, config=cfg.replace(num_envs=1))
    parallel = evaluate(state_env, policy_factory=noisy_factory, seeds=seeds, config=cfg.replace(num_envs=2))
    assert [e.seed for e in parallel.episodes] == seeds
    assert [e.success for e in parallel.episodes] == [e.success for e in serial.episodes]
    for a, b in zip(serial.episodes, parallel.episodes, strict=True):
        np.testing.assert_array_equal(a.actions, b.actions)
    # noise is per seed, not shared: different seeds give different actions
    assert not np.array_equal(serial.episodes[0].actions[:5], serial.episodes[1].actions[:5])
    assert parallel.rollout_latency is None and parallel.settings["num_envs"] == 2


def test_point_cloud_preprocessing_is_timed_separately():
    def pc_env():
        return envs.make_env(TASK, config=envs.EnvConfig(modalities=("point_cloud",), episode_len=12))

    res = evaluate(
        pc_env, policy_factory=expert_factory, seeds=[0], config=EvalConfig(progress=False, latency_calls=2, pcd_steps=4)
    )
    assert res.pcd_latency["transforms"] == ["DepthToPointCloud"] and res.pcd_latency["n_calls"] == 4
    assert res.pcd_latency["median_ms"] > 0
    assert res.aggregated()["pcd_latency_ms_median"] == res.pcd_latency["median_ms"]


def test_video_frames_from_a_render_and_written_to_a_file(tmp_path):
    res = evaluate(
        state_env,
        policy_factory=expert_factory,
        seeds=[0, 1],
        config=EvalConfig(video_episodes=1, video_camera="corner2", video_size=(64, 64), progress=False, latency_calls=1),
    )
    first, second = res.episodes
    assert first.frames.shape == (first.steps + 1, 64, 64, 3) and first.frames.dtype == np.uint8
    assert second.frames is None
    assert first.frames.std() > 0  # a real image, not a blank buffer
    path = write_video(tmp_path / "ep0", first.frames, fps=80)
    assert path.exists() and path.stat().st_size > 1000
    gif = write_video(tmp_path / "ep0", first.frames[:5], fps=80, prefer_mp4=False)
    assert gif.suffix == ".gif" and gif.exists()


def test_video_without_pixels_or_camera_names_the_cameras():
    with pytest.raises(ValueError, match="corner2"):
        evaluate(state_env, policy_factory=expert_factory, seeds=[0], config=EvalConfig(video_episodes=1, progress=False))


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="at least one seed"):
        evaluate(state_env, policy_factory=expert_factory, seeds=[], config=QUIET)
    with pytest.raises(KeyError, match="never reports 'success'"):
        evaluate(no_success_env, policy_factory=expert_factory, seeds=[0], config=QUIET)
    with pytest.raises(ValueError, match=r"shape \(3,\), but the env expects \(4,\)"):
        evaluate(state_env, WrongShape(), seeds=[0], config=QUIET)
    with pytest.raises(ValueError, match="exactly one of policy"):
        evaluate(state_env, seeds=[0], config=QUIET)
