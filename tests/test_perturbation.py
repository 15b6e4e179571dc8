"""Target perturbation (envs/perturbation.py) on real MuJoCo scenes: MetaWorld pick-place and the
long-horizon task."""

import numpy as np
import pytest
import torch

import envs
from colaflow import keys
from colaflow.eval import EvalConfig, evaluate
from envs.perturbation import SAWYER_MAX_OPENING

PICK = "metaworld/pick-place-v3"
LONG = "longhorizon/pick-place-3"


def hold(td):
    """An action that keeps the hand still and the gripper open."""
    td.set(keys.ACTION, torch.tensor([0.0, 0.0, 0.0, -1.0]))
    return td


def run(task, perturbation, seed=0, steps=6, policy=hold):
    env = envs.make_env(task, seed=seed, config=envs.EnvConfig.state_only(perturbation=perturbation))
    env.set_seed(seed)
    with torch.no_grad():
        td = env.rollout(steps, policy)
    (transform,) = [t for t in env.transform if hasattr(t, "spec") and hasattr(t, "target")]
    record = transform.episode_info()["perturbation"]
    env.close()
    return td, record


@pytest.mark.parametrize("fraction", [(0.3, 0.6), (0.5, 0.5)])
def test_step_trigger_moves_the_object_horizontally_by_a_magnitude_in_range(fraction):
    td, rec = run(PICK, {"at_step": 3, "within": None, "fraction": fraction, "seed": 4})
    obj = td[keys.STATE][:, 4:7].numpy()  # MetaWorld: the object's position
    nxt = td["next", keys.STATE][:, 4:7].numpy()
    assert rec is not None and rec["step"] == 3
    lo, hi = fraction
    assert lo * SAWYER_MAX_OPENING - 1e-9 <= rec["magnitude_m"] <= hi * SAWYER_MAX_OPENING + 1e-9
    # the observation after the perturbed step shows the move; nothing moved before it
    assert np.allclose(nxt[:3], obj[:3], atol=1e-3)
    moved = nxt[3] - obj[3]
    assert abs(np.linalg.norm(moved[:2]) - rec["magnitude_m"]) < 2e-3
    assert abs(moved[2]) < 2e-3
    assert np.allclose(moved[:2], rec["delta_xy"], atol=2e-3)


def test_draw_is_seeded_per_episode():
    opts = {"at_step": 0, "within": None}
    a = run(PICK, {**opts, "seed": 1}, seed=3, steps=2)[1]
    b = run(PICK, {**opts, "seed": 1}, seed=3, steps=2)[1]
    c = run(PICK, {**opts, "seed": 2}, seed=3, steps=2)[1]
    assert a == b and a["delta_xy"] != c["delta_xy"]


def test_distance_trigger_on_the_long_task_and_the_expert_recovers():
    env_fn = lambda: envs.make_env(LONG, config=envs.EnvConfig.state_only(perturbation={"within": 0.1, "seed": 0}))  # noqa: E731
    result = evaluate(env_fn, policy_factory=lambda env: envs.make_expert(LONG, env), seeds=[0],
                      config=EvalConfig(progress=False, latency_calls=2, latency_warmup=0, pcd_steps=1))
    ep = result.episodes[0]
    rec = ep.info["perturbation"]
    assert rec is not None and rec["step"] > 10  # fired on the approach, not at once
    start = np.asarray(rec["from"])
    assert 0.3 * SAWYER_MAX_OPENING <= np.linalg.norm(np.asarray(rec["to"])[:2] - start[:2]) <= 0.6 * SAWYER_MAX_OPENING
    assert ep.success and ep.objects_placed == 3
    assert result.aggregated()["perturbed_episodes"] == 1


def test_bad_options_and_tasks_get_one_clear_error():
    with pytest.raises(ValueError, match="unknown perturbation option"):
        envs.make_env(PICK, modalities=(), perturbation={"distance": 0.1})
    with pytest.raises(ValueError, match="exactly one perturbation trigger"):
        envs.make_env(PICK, modalities=(), perturbation={"at_step": 3})
    with pytest.raises(ValueError, match="cannot be displaced"):
        envs.make_env("metaworld/door-open-v3", modalities=(), perturbation={})
    with pytest.raises(ValueError, match="Sawyer scene"):
        envs.make_env("adroit/door", modalities=(), perturbation={})


def test_max_opening_is_the_open_sawyer_pad_gap():
    env = envs.make_env(PICK, seed=0, modalities=())
    env.set_seed(0)
    with torch.no_grad():
        env.rollout(15, hold)  # fully open
    inner = env.base_env._env.unwrapped
    left, right = inner.data.geom("leftpad_geom"), inner.data.geom("rightpad_geom")
    gap = np.linalg.norm(left.xpos - right.xpos) - inner.model.geom("leftpad_geom").size[1] * 2
    assert abs(gap - SAWYER_MAX_OPENING) < 2e-3
    env.close()
