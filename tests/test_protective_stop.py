"""Protective-stop monitor (envs/protective_stop.py) on the real long-horizon scene."""

import numpy as np
import pytest
import torch

import envs
from colaflow import keys
from colaflow.eval import EvalConfig, evaluate
from colaflow.eval.results import build_results
from envs.multi_pick_place import ACTION_SCALE
from envs.protective_stop import (
    FRANKA_MAX_ACCELERATION,
    ProtectiveStopSpec,
    breaking_steps,
    commanded_kinematics,
    first_violation,
)

TASK = "longhorizon/pick-place-3"


def env_fn(protective_stop=True, episode_len=60):
    return envs.make_env(TASK, config=envs.EnvConfig.state_only(protective_stop=protective_stop,
                                                                episode_len=episode_len))


class Alternating:
    """Hand command +a, -a, +a, ... along x (an oscillating policy)."""

    def __init__(self, amplitude):
        self.amplitude, self.sign = amplitude, 1.0

    def __call__(self, td):
        if bool(td.get("is_init").any()):
            self.sign = 1.0
        td.set(keys.ACTION, torch.tensor([self.sign * self.amplitude, 0.0, 0.0, -1.0]))
        self.sign = -self.sign
        return td


def smooth(td):
    """A slow sine sweep of the hand, starting from rest (period 2 s)."""
    t = float(td.get("step_count").reshape(-1)[0]) * 0.0125
    td.set(keys.ACTION, torch.tensor([0.5 * np.sin(np.pi * t), 0.3 * np.sin(0.5 * np.pi * t), 0.0, -1.0],
                                     dtype=torch.float32))
    return td


def test_alternating_command_is_stopped_and_counted_apart_from_failures():
    # amplitude 0.25: 0.12 m/s, so the start from rest (9.6 m/s^2) is within the limit and only the
    # reversal (19.2 m/s^2) is not
    result = evaluate(lambda: env_fn(), policy_factory=lambda env: Alternating(0.25), seeds=[0, 1],
                      config=EvalConfig(progress=False, latency_calls=2, latency_warmup=0, pcd_steps=1))
    for ep in result.episodes:
        stop = ep.info["protective_stop"]
        assert stop is not None and ep.steps == stop["step"] == 2 and not ep.success
        assert stop["quantity"] == "acceleration" and stop["value"] > FRANKA_MAX_ACCELERATION
    agg = result.aggregated()
    assert agg["protective_stops"] == 2 and agg["failures_other"] == 0
    doc = build_results(result, method="alternating", task=TASK, seed=None, checkpoint=None)
    assert doc["per_episode"][0]["protective_stop"]["limit"] == FRANKA_MAX_ACCELERATION


def test_smooth_motion_runs_to_the_step_limit():
    env = env_fn(episode_len=160)
    env.set_seed(0)
    with torch.no_grad():
        td = env.rollout(160, smooth)
    assert td.shape[0] == 160 and not bool(td["next", keys.PROTECTIVE_STOP].any())
    assert bool(td["next", keys.TRUNCATED][-1]) and not bool(td["next", keys.TERMINATED].any())
    # the same quantities, computed offline, are below every limit (the monitor is not merely silent)
    k = commanded_kinematics(td[keys.ACTION].numpy(), scale=ACTION_SCALE, dt=env.base_env._env.dt)
    assert k["acceleration"].max() < FRANKA_MAX_ACCELERATION and k["velocity"].max() > 0.1


def test_the_expert_never_trips_the_monitor():
    env = env_fn(episode_len=750)
    expert = envs.make_expert(TASK, env)
    env.set_seed(3)
    with torch.no_grad():
        td = env.rollout(750, expert)
    assert bool(td["next", keys.SUCCESS][-1]) and not bool(td["next", keys.PROTECTIVE_STOP].any())


def test_limits_are_configurable_and_checked():
    env = env_fn(protective_stop={"max_acceleration": None, "max_jerk": None, "max_velocity": 0.2})
    env.set_seed(0)
    with torch.no_grad():
        td = env.rollout(20, lambda td: td.set(keys.ACTION, torch.tensor([0.5, 0.0, 0.0, -1.0])))
    assert td.shape[0] == 1 and bool(td["next", keys.PROTECTIVE_STOP][-1])  # 0.24 m/s > 0.2
    with pytest.raises(ValueError, match="unknown protective_stop option"):
        env_fn(protective_stop={"max_speed": 1.0})
    with pytest.raises(ValueError, match="positive limit"):
        env_fn(protective_stop={"max_jerk": -1.0})
    with pytest.raises(ValueError, match="delta-position arm"):
        envs.make_env("adroit/door", modalities=(), protective_stop=True)


def test_a_fast_start_is_stopped_from_rest_and_not_when_only_the_commands_are_judged():
    # a constant 0.7 along z: 0.34 m/s reached in one step from rest (27 m/s^2), then no change at all
    def fast_start(td):
        return td.set(keys.ACTION, torch.tensor([0.0, 0.0, 0.7, -1.0]))

    for options, steps in ((True, 1), ({"from_rest": False}, 20)):
        env = env_fn(protective_stop=options, episode_len=20)
        env.set_seed(0)
        with torch.no_grad():
            td = env.rollout(20, fast_start)
        assert td.shape[0] == steps and bool(td["next", keys.PROTECTIVE_STOP].any()) == (steps == 1)
    # without the rest assumption an oscillation is still stopped at its first reversal
    result = evaluate(lambda: env_fn(protective_stop={"from_rest": False}), policy_factory=lambda env: Alternating(0.25),
                      seeds=[0], config=EvalConfig(progress=False, latency_calls=2, latency_warmup=0, pcd_steps=1))
    assert result.episodes[0].info["protective_stop"]["step"] == 2
    # the offline twin records what the monitor records
    dt = env.base_env._env.dt
    const = np.tile([0.0, 0.0, 0.7, -1.0], (20, 1))
    stop = first_violation(const, ACTION_SCALE, dt, ProtectiveStopSpec())
    assert stop["step"] == 1 and stop["quantity"] == "acceleration" and stop["value"] == pytest.approx(26.88, abs=0.01)
    assert first_violation(const, ACTION_SCALE, dt, ProtectiveStopSpec(from_rest=False)) is None
    alternating = np.array([[0.25 * (-1) ** t, 0.0, 0.0, -1.0] for t in range(10)])
    assert first_violation(alternating, ACTION_SCALE, dt, ProtectiveStopSpec(from_rest=False))["step"] == 2
    # every step that breaks a limit: the fast start from rest only; every reversal of the oscillation
    assert breaking_steps(const, ACTION_SCALE, dt, ProtectiveStopSpec()).tolist() == [0]
    assert breaking_steps(const, ACTION_SCALE, dt, ProtectiveStopSpec(from_rest=False)).tolist() == []
    assert breaking_steps(alternating, ACTION_SCALE, dt, ProtectiveStopSpec(from_rest=False)).tolist() == list(range(1, 10))
