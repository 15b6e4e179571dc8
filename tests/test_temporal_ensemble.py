"""TemporalEnsembleExecutor on a real MetaWorld env: which chunks it averages, with which weights, and resets."""

from __future__ import annotations

import functools
import math

import pytest
import torch
from conftest import CountingChunkPolicy
from tensordict import TensorDict
from torchrl.envs import SerialEnv

import envs
from colaflow.runtime.temporal_ensemble import TemporalEnsembleExecutor

torch.set_num_threads(1)
TASK, A, S, TO = "metaworld/reach-v3", 4, 9, 2


def state_env(episode_len=40):
    return envs.make_env(TASK, seed=0, n_obs_steps=TO, config=envs.EnvConfig.state_only(episode_len=episode_len))


def expected(made: list[int], t: int, coeff: float = 0.0) -> tuple[float, float]:
    """(index, call) x 100 of the weighted mean at step ``t`` of the chunks made at steps ``made`` (call i + 1)."""
    live = [(i + 1, t - s) for i, s in enumerate(made) if 0 <= t - s < 16]
    w = [math.exp(coeff * a) for _, a in live]
    return (sum(wi * a for wi, (_, a) in zip(w, live, strict=True)) / sum(w),
            sum(wi * c for wi, (c, _) in zip(w, live, strict=True)) / sum(w))


@pytest.mark.parametrize("coeff", [0.0, 0.5, -0.3])
def test_every_step_replans_and_executes_the_weighted_mean_of_the_chunks_covering_it(coeff):
    pol = CountingChunkPolicy()
    ex = TemporalEnsembleExecutor(pol, replan_interval=1, temporal_ensemble=coeff)
    assert ex.chunk_policy is pol and ex.replan_interval == 1 and ex.n_steps == 16
    env = state_env()
    r = env.rollout(20, policy=ex)  # unbatched env
    env.close()
    assert r.batch_size == (20,) and pol.calls == 20
    want = torch.tensor([expected(list(range(20)), t, coeff) for t in range(20)]) / 100
    torch.testing.assert_close(r["action"][:, :2], want)  # from step 16 on the oldest chunks have dropped out


def test_the_papers_schedule_blends_the_two_chunks_that_cover_each_step():
    pol = CountingChunkPolicy()
    env = state_env()
    r = env.rollout(24, policy=TemporalEnsembleExecutor(pol, replan_interval=8))
    env.close()
    assert pol.calls == 3  # steps 0, 8, 16
    idx, call = r["action"][:, 0] * 100, r["action"][:, 1] * 100
    t = torch.arange(24).float()
    torch.testing.assert_close(idx, torch.cat([t[:8], t[8:16] - 4, t[16:] - 12]))  # mean of entries t-s
    torch.testing.assert_close(call, torch.tensor([1.0] * 8 + [1.5] * 8 + [2.5] * 8))


def test_a_reset_forgets_the_rows_chunks_and_other_rows_keep_theirs():
    pol = CountingChunkPolicy()
    ex = TemporalEnsembleExecutor(pol, replan_interval=1)
    benv = SerialEnv(2, [functools.partial(state_env, 12), state_env])  # env 0 resets after 12 steps
    r = benv.rollout(16, policy=ex, break_when_any_done=False)
    benv.close()
    assert r.batch_size == (2, 16) and pol.calls == 16  # one call per step for both rows
    call = r["action"][..., 1] * 100
    assert call[0, 12].item() == pytest.approx(13.0)  # a new episode: only the chunk made now
    assert call[0, 14].item() == pytest.approx(expected([12, 13, 14], 14)[1] + 12)  # calls 13-15
    assert call[1, 14].item() == pytest.approx(expected(list(range(15)), 14)[1])  # calls 1-15: 8
    with pytest.raises(KeyError, match="InitTracker"):
        ex(TensorDict(agent_pos=torch.zeros(TO, S)))


def test_bad_options_are_named():
    with pytest.raises(ValueError, match=r"replan_interval=17 must be an integer in \[1, 16\]"):
        TemporalEnsembleExecutor(CountingChunkPolicy(), replan_interval=17)
    with pytest.raises(ValueError, match="temporal_ensemble=nan must be a finite number"):
        TemporalEnsembleExecutor(CountingChunkPolicy(), temporal_ensemble=float("nan"))
