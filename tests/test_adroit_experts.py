"""Adroit heuristic experts (envs/experts/adroit.py) on the real gymnasium-robotics scenes."""

from __future__ import annotations

import gymnasium as gym
import gymnasium_robotics
import numpy as np
import pytest

from envs.experts.adroit import TASKS, make_adroit_expert

gym.register_envs(gymnasium_robotics)

GYM_IDS = {"door": "AdroitHandDoor-v1", "hammer": "AdroitHandHammer-v1",
           "relocate": "AdroitHandRelocate-v1", "pen": "AdroitHandPen-v1"}


def rollout(env: gym.Env, policy, seed: int) -> tuple[list[bool], np.ndarray]:
    """Success flags and actions of one episode (the env's own 200-step limit)."""
    obs, _ = env.reset(seed=seed)
    flags, actions, done = [], [], False
    while not done:
        action = policy(obs)
        actions.append(action)
        obs, _, terminated, truncated, info = env.step(action)
        flags.append(bool(info["success"]))
        done = terminated or truncated
    return flags, np.stack(actions)


@pytest.mark.parametrize("task", ["door", "hammer", "relocate"])
def test_expert_succeeds_at_final_step(task: str) -> None:
    env = gym.make(GYM_IDS[task])
    policy = make_adroit_expert(task, env)
    for seed in range(3):
        flags, actions = rollout(env, policy, seed)  # no reset() call: the expert detects the new episode
        assert len(flags) == 200
        assert not flags[0], f"{task} seed {seed} should not start solved"
        assert flags[-1], f"{task} seed {seed}: not successful at the final step"
        assert actions.dtype == np.float32 and actions.shape == (200, env.action_space.shape[0])
        assert np.all(np.abs(actions) <= 1.0)
    env.close()


def test_expert_is_deterministic_and_restarts_on_reset() -> None:
    env = gym.make(GYM_IDS["door"])
    policy = make_adroit_expert("door", env)
    _, first = rollout(env, policy, seed=7)
    _, again = rollout(env, policy, seed=7)  # same expert object, restarted by the env reset
    fresh_flags, fresh = rollout(env, make_adroit_expert("door", env), seed=7)
    np.testing.assert_array_equal(first, again)
    np.testing.assert_array_equal(first, fresh)
    assert fresh_flags[-1]
    env.close()


def test_pen_expert_plans_on_a_copy_and_succeeds_at_the_final_step() -> None:
    # A 90-step episode (the expert reads the limit from the env's spec): 10 resting steps, then the
    # 80-step planned window. Seed 1 is one that the planner solves; its prediction must be what happens.
    env = gym.make(GYM_IDS["pen"], max_episode_steps=90)
    policy = make_adroit_expert("pen", env)
    obs, _ = env.reset(seed=1)
    flags, done, t = [], False, 0
    while not done:
        before = env.unwrapped.data.qpos.copy()
        action = policy(obs)  # plans on a scratch MjData: the env's own state must be untouched
        np.testing.assert_array_equal(env.unwrapped.data.qpos, before)
        assert action.dtype == np.float32 and action.shape == env.action_space.shape
        assert np.all(np.abs(action) <= 1.0)
        obs, _, terminated, truncated, info = env.step(action)
        flags.append(bool(info["success"]))
        done, t = terminated or truncated, t + 1
    assert len(flags) == 90 and not any(flags[:10]), "the pen should not be solved while the hand rests"
    assert policy.predicted[1], "the planner should have found a plan predicted to succeed"
    assert flags[-1], "pen seed 1: predicted success, but not successful at the final step"
    env.close()


def test_unknown_task_and_wrong_env_raise() -> None:
    env = gym.make(GYM_IDS["door"])
    with pytest.raises(ValueError, match="door"):
        make_adroit_expert("drawer", env)
    with pytest.raises(TypeError, match="AdroitHand"):
        make_adroit_expert("door", gym.make("CartPole-v1"))
    with pytest.raises(ValueError, match="S_handle"):
        make_adroit_expert("door", gym.make(GYM_IDS["relocate"]))  # relocate's model has no door
    env.close()
    assert set(TASKS) == set(GYM_IDS)
