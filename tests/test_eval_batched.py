"""Episodes in lockstep (``eval.batch_episodes``) against the serial run, on real door-open scenes with tiny trained
checkpoints: a flow method whose noise comes from its own generator (CoLA-Flow) and DP3 (torch's global RNG), both
under the temporal ensemble (a chunk call every step)."""

import functools

import numpy as np
import pytest
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

import envs
from colaflow import keys
from colaflow.api import load_policy, policy_env_kwargs
from colaflow.eval import EvalConfig, evaluate
from colaflow.runtime.executor import chunk_executor
from colaflow.runtime.inference_config import ExecutorConfig

ATOL = 1e-5  # actions of a row against its serial episode: float rounding of batched kernels only (measured:
# below 1e-6 for both methods; a row drawing another episode's noise differs by 1e-3 and more)
EPISODE_LEN = 10
QUIET = EvalConfig(progress=False, latency_calls=2, latency_warmup=1, pcd_steps=2)
SEEDS = [3, 4, 5, 6]


@pytest.fixture(scope="module")
def dp3_checkpoint(tiny_dataset, tmp_path_factory):
    from conftest import train_tiny

    cfg = {"id": "dp3", "down_dims": [16, 32], "diffusion_step_embed_dim": 16}
    return train_tiny(tiny_dataset, tmp_path_factory.mktemp("dp3") / "run" / "checkpoint", cfg)


def _policy(ckpt, env, **settings):
    return load_policy(ckpt, env=env, replan_interval=1, temporal_ensemble=0.01, **settings)


def _env_fn(ckpt, **overrides):
    kwargs = policy_env_kwargs(ckpt)
    return functools.partial(envs.make_env, kwargs.pop("task"), **kwargs, episode_len=EPISODE_LEN, **overrides)


def _same_per_seed(serial, batched):
    assert [e.seed for e in batched.episodes] == [e.seed for e in serial.episodes] == SEEDS
    for a, b in zip(serial.episodes, batched.episodes, strict=True):
        assert (a.success, a.steps, a.success_steps) == (b.success, b.steps, b.success_steps)
        assert (a.clipped_actions, a.counted_actions, a.held_chunks, a.held_actions) == (
            b.clipped_actions, b.counted_actions, b.held_chunks, b.held_actions)
        np.testing.assert_allclose(b.actions, a.actions, atol=ATOL, rtol=0)
        assert (a.smoothness is None) == (b.smoothness is None)
        if a.smoothness is not None:
            assert b.smoothness == pytest.approx(a.smoothness, rel=1e-3, abs=1e-6)


@pytest.mark.parametrize("which", ["colaflow", "dp3"])
def test_batched_episodes_equal_their_serial_runs_per_seed(which, tiny_checkpoint, dp3_checkpoint):
    """CoLA-Flow in batches of 2 ([3, 4], then [5, 6] on the executors' state of that batch size); DP3 in batches
    of 3 ([3, 4, 5], then [6] alone) with a protective stop that ends seeds 4 to 6 at their first step while seed 3
    plays on: each stops where its serial run stops, and the rows still playing are unaffected."""
    ckpt = tiny_checkpoint if which == "colaflow" else dp3_checkpoint
    stop = {"max_velocity": 0.3, "max_acceleration": None, "max_jerk": None, "from_rest": False}
    env_fn = _env_fn(ckpt) if which == "colaflow" else _env_fn(ckpt, protective_stop=stop)
    k = 2 if which == "colaflow" else 3
    factory = functools.partial(_policy, ckpt)
    serial = evaluate(env_fn, policy_factory=factory, seeds=SEEDS, config=QUIET)
    batched = evaluate(env_fn, policy_factory=factory, seeds=SEEDS, config=QUIET.replace(batch_episodes=k))
    _same_per_seed(serial, batched)
    assert len(serial.episodes[0].chunk_latency_ms) == EPISODE_LEN  # the ensemble re-plans every step
    assert batched.settings["batch_episodes"] == k and serial.settings["batch_episodes"] == 1
    assert batched.rollout_latency is None and serial.rollout_latency is not None
    assert batched.latency["batch_size"] == 1 and batched.latency["n_calls"] == 2
    # the noise matters: another seed's first action differs by far more than the tolerance
    assert np.abs(serial.episodes[0].actions[0] - serial.episodes[1].actions[0]).max() > 10 * ATOL
    if which == "dp3":
        steps = [e.steps for e in serial.episodes]
        assert steps[0] == EPISODE_LEN and max(steps[1:]) < EPISODE_LEN, steps
        assert [e.info.get("protective_stop") is None for e in batched.episodes] == [s == EPISODE_LEN for s in steps]


class GlobalNoiseChunks(TensorDictModuleBase):
    """A chunk policy drawing its noise from torch's global RNG directly (not through base_noise)."""

    in_keys, out_keys = [keys.AGENT_POS], [keys.ACTION_CHUNK]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        pos = td.get(keys.AGENT_POS)[..., -1, :4]
        td.set(keys.ACTION_CHUNK, torch.tanh(pos[:, None] + torch.randn(pos.shape[0], 16, 4)))
        return td


def test_a_policy_drawing_outside_the_row_streams_or_without_a_batch_dim_is_refused():
    env_fn = functools.partial(envs.make_env, "metaworld/reach-v3",
                               config=envs.EnvConfig.state_only(episode_len=EPISODE_LEN))

    def own_noise(env):
        return chunk_executor(GlobalNoiseChunks(), 16, ExecutorConfig(replan_interval=1, temporal_ensemble=0.0))

    with pytest.raises(RuntimeError, match="drew random numbers outside colaflow's base_noise"):
        evaluate(env_fn, policy_factory=own_noise, seeds=[0, 1], config=QUIET.replace(batch_episodes=2))
    expert = functools.partial(envs.make_expert, "metaworld/reach-v3")
    with pytest.raises(ValueError, match="takes one unbatched episode"):
        evaluate(env_fn, policy_factory=expert, seeds=[0, 1], config=QUIET.replace(batch_episodes=2))
    with pytest.raises(ValueError, match="batch_episodes must be >= 1"):
        EvalConfig(batch_episodes=0)
