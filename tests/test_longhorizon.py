"""The long-horizon task `longhorizon/pick-place-3` on its real MuJoCo scene, and its expert."""

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

import envs
from colaflow import keys
from colaflow.eval import EvalConfig, evaluate
from colaflow.eval.results import build_results
from colaflow.eval.runner import step_limit
from envs.experts.multi_pick_place import parse
from envs.multi_pick_place import MIN_SEPARATION, N_OBJECTS

TASK = "longhorizon/pick-place-3"
CHUNK_STEPS = 8  # actions executed per chunk-policy call


def state_env(**overrides):
    return envs.make_env(TASK, config=envs.EnvConfig.state_only(**overrides))


def expert_rollout(seed, **overrides):
    env = state_env(**overrides)
    expert = envs.make_expert(TASK, env)
    env.set_seed(seed)
    with torch.no_grad():
        td = env.rollout(step_limit(env), expert)
    env.close()
    return td


def test_registered_with_its_own_episode_length():
    assert TASK in envs.list_tasks()
    assert envs.success_mode(TASK) == "any"
    assert envs.default_episode_len(TASK) == 750
    assert envs.default_episode_len("metaworld/reach-v3") == 200
    with pytest.raises(ValueError, match="longhorizon/pick-place-3"):
        envs.make_env("longhorizon/pick-place")


def test_specs_and_observation_keys_with_every_modality():
    env = envs.make_env(TASK, seed=0, n_obs_steps=2)
    check_env_specs(env)
    td = env.reset()
    assert td[keys.POINT_CLOUD].shape == (2, 512, 3)
    assert td[keys.WRIST_IMAGE].shape == td[keys.PIXELS].shape == (2, 3, 84, 84)
    assert td[keys.AGENT_POS].shape == (2, 9)
    assert td[keys.STATE].shape == (37,)
    # every object and pad is seen by the point cloud (world frame)
    cloud = td[keys.POINT_CLOUD][-1]
    o = parse(td[keys.STATE].double().numpy())
    for xyz in [*o["objects"], *o["pads"]]:
        assert int(((cloud - torch.tensor(xyz, dtype=torch.float32)).norm(dim=-1) < 0.04).sum()) >= 3
    env.close()


def test_layout_is_seeded_and_separated():
    env = state_env()
    first = []
    for seed in (0, 0, 1):
        env.set_seed(seed)
        first.append(parse(env.reset()[keys.STATE].double().numpy()))
    assert np.allclose(first[0]["objects"], first[1]["objects"]) and np.allclose(first[0]["pads"], first[1]["pads"])
    assert not np.allclose(first[0]["objects"], first[2]["objects"])
    xy = np.concatenate([first[2]["objects"][:, :2], first[2]["pads"][:, :2]])
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(2 * N_OBJECTS)
    assert d.min() >= MIN_SEPARATION
    assert not first[2]["placed"].any()
    env.close()


@pytest.mark.parametrize("seed", [0, 7])
def test_expert_places_all_objects_in_order_over_many_chunk_calls(seed):
    td = expert_rollout(seed)
    placed = td["next", keys.OBJECTS_PLACED].reshape(-1).numpy()
    assert bool(td["next", keys.SUCCESS][-1]) and placed[-1] == N_OBJECTS
    assert np.all(np.diff(placed) >= 0)  # none undone
    flags = td["next", keys.STATE][:, -N_OBJECTS:].numpy() > 0.5  # per-object placed flags
    first = [int(np.argmax(flags[:, i])) for i in range(N_OBJECTS)]
    assert 0 < first[0] < first[1] < first[2]  # in the task's order
    assert td.shape[0] >= 50 * CHUNK_STEPS  # an episode needs >= 50 chunk calls
    assert bool(td["next", keys.TERMINATED][-1])  # ends at success


def test_short_episode_is_a_failure_with_partial_progress():
    td = expert_rollout(0, episode_len=250)
    assert not bool(td["next", keys.SUCCESS].any())
    assert 1 <= int(td["next", keys.OBJECTS_PLACED][-1]) < N_OBJECTS


def test_evaluation_reports_objects_placed():
    result = evaluate(
        lambda: state_env(episode_len=250),
        policy_factory=lambda env: envs.make_expert(TASK, env),
        seeds=[0],
        config=EvalConfig(progress=False, latency_calls=2, latency_warmup=0, pcd_steps=1),
    )
    doc = build_results(result, method="expert", task=TASK, seed=None, checkpoint=None)
    ep = doc["per_episode"][0]
    assert ep["objects_placed"] == doc["aggregated"]["objects_placed_mean"] >= 1
    assert not ep["success"] and ep["protective_stop"] is None and ep["perturbation"] is None
    assert doc["aggregated"]["protective_stops"] == 0 and doc["aggregated"]["failures_other"] == 1
