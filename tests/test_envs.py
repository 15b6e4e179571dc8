"""Benchmark env factory: specs of all 55 tasks, keys/shapes, seeding, errors, experts (real MuJoCo scenes)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

import envs
from colaflow import keys
from envs.config import EnvConfig

torch.set_num_threads(1)

SMALL_PC = {"modalities": ("point_cloud",), "depth_size": (48, 48), "n_points": 64}


def _in_box(points: torch.Tensor, lo, hi) -> bool:
    return bool(((points >= torch.tensor(lo) - 1e-5) & (points <= torch.tensor(hi) + 1e-5)).all())


def test_list_tasks_and_success_mode():
    tasks = envs.list_tasks()
    assert len(tasks) == 55 and len(set(tasks)) == 55
    assert tasks[-1] == "longhorizon/pick-place-3"
    assert sum(t.startswith("metaworld/") and t.endswith("-v3") for t in tasks) == 50
    assert [t for t in tasks if t.startswith("adroit/")] == [
        "adroit/door",
        "adroit/hammer",
        "adroit/pen",
        "adroit/relocate",
    ]
    assert "metaworld/peg-insert-side-v3" in tasks
    assert envs.success_mode("metaworld/reach-v3") == "any"
    assert envs.success_mode("adroit/pen") == "final"
    assert envs.success_mode("longhorizon/pick-place-3") == "any"


@pytest.mark.parametrize(
    ("task", "suggestion"),
    [("metaworld/reach-v2", "metaworld/reach-v3"), ("door", "adroit/door"), ("metaworld/pick-plce-v3", "pick-place")],
)
def test_unknown_task_lists_close_matches(task, suggestion):
    with pytest.raises(ValueError, match="Unknown task") as err:
        envs.make_env(task)
    assert suggestion in str(err.value)


def test_config_errors():
    with pytest.raises(TypeError, match="episode_len"):
        EnvConfig().replace(episode_length=3)
    with pytest.raises(ValueError, match="modalities"):
        EnvConfig(modalities=("depth",))
    with pytest.raises(ValueError, match="crop_min"):
        EnvConfig(crop_min=(0, 0, 0), crop_max=(1, -1, 1))


def test_unknown_camera_lists_model_cameras():
    with pytest.raises(ValueError, match="gripperPOV"):
        envs.make_env("metaworld/reach-v3", modalities=("wrist_image",), wrist_camera="no_such_cam")
    with pytest.raises(ValueError, match="top"):
        envs.make_env("adroit/pen", modalities=("point_cloud",), pc_camera="no_such_cam")


@pytest.mark.parametrize("task", envs.list_tasks())
def test_specs_all_tasks(task):
    env = envs.make_env(task, seed=0, n_obs_steps=2, **SMALL_PC)
    try:
        check_env_specs(env, seed=0)
        td = env.rollout(2)
        assert td["next", keys.POINT_CLOUD].shape == (2, 2, 64, 3)
        assert td["next", keys.SUCCESS].dtype == torch.bool and td["next", keys.SUCCESS].shape == (2, 1)
        assert keys.DEPTH not in td.keys(True)  # dropped after DepthToPointCloud
        assert keys.PIXELS not in td.keys() and keys.WRIST_IMAGE not in td.keys()  # not requested
        expected = 9 if not task.startswith("adroit/") else {"door": 28, "hammer": 26, "pen": 24, "relocate": 30}[
            task.split("/")[1]
        ]
        assert td[keys.AGENT_POS].shape == (2, 2, expected)
        if task.startswith("metaworld/"):
            # The workspace box holds the task's object and goal in x, y (in z they may rest on or sink into the table).
            from envs.metaworld_env import DEFAULT_CROP

            lo, hi = torch.tensor(DEFAULT_CROP[0]), torch.tensor(DEFAULT_CROP[1])
            obs = td[keys.STATE][0]
            for p in (obs[4:7], obs[-3:]):
                assert ((p[:2] >= lo[:2]) & (p[:2] <= hi[:2])).all() and -0.05 <= p[2] <= hi[2], (task, p)
    finally:
        env.close()


def test_raised_tables_are_cropped_away_and_leave_points_on_the_object():
    import mujoco

    from envs.metaworld_env import DEFAULT_CROP, RAISED_TABLES, TABLE_MARGIN, make_gym_env, table_top_z

    for name in ("hand-insert-v3", "door-open-v3"):
        gym_env = make_gym_env(name, None, EnvConfig().replace(episode_len=200))
        inner = gym_env.unwrapped
        mujoco.mj_forward(inner.model, inner.data)
        top = table_top_z(inner.model, inner.data)
        assert top == pytest.approx(RAISED_TABLES.get(name, 0.0), abs=1e-3), name
        assert envs.point_cloud_crop(f"metaworld/{name}")[0][2] == pytest.approx(max(DEFAULT_CROP[0][2], top + TABLE_MARGIN))
        gym_env.close()
    env = envs.make_env("metaworld/hand-insert-v3", seed=0, config=EnvConfig(modalities=(keys.POINT_CLOUD,)))
    try:
        td = env.reset()
    finally:
        env.close()
    cloud, obj = td[keys.POINT_CLOUD][-1], td[keys.STATE][4:7]
    on_table = ((cloud[:, 2] - 0.05).abs() < 0.006).float().mean()
    assert on_table < 0.1, f"{100 * float(on_table):.0f} % of the points still lie on the raised table top"
    assert ((cloud - obj).norm(dim=-1) < 0.04).sum() >= 8  # on the object (4.4 of 512 with the table kept)


@pytest.fixture(scope="module")
def pick_place():
    env = envs.make_env("metaworld/pick-place-v3", config=EnvConfig.state_only())
    yield env
    env.close()


def test_metaworld_all_modalities_and_history():
    from envs.metaworld_env import DEFAULT_CROP

    env = envs.make_env("metaworld/pick-place-v3", seed=3, n_obs_steps=2)
    try:
        td = env.rollout(3, policy=envs.make_expert("metaworld/pick-place-v3", env))
    finally:
        env.close()
    shapes = {
        keys.STATE: ((39,), torch.float32),
        keys.AGENT_POS: ((2, 9), torch.float32),
        keys.POINT_CLOUD: ((2, 512, 3), torch.float32),
        keys.WRIST_IMAGE: ((2, 3, 84, 84), torch.uint8),
        keys.PIXELS: ((2, 3, 84, 84), torch.uint8),
        keys.SUCCESS: ((1,), torch.bool),
    }
    for key, (shape, dtype) in shapes.items():
        assert td["next", key].shape == (3, *shape), key
        assert td["next", key].dtype == dtype, key
    assert td["action"].dtype == torch.float32 and td["action"].shape == (3, 4)
    # History: frame -2 of a step is frame -1 of the step before; the reset frame is repeated.
    for key in (keys.AGENT_POS, keys.POINT_CLOUD, keys.PIXELS):
        assert torch.equal(td[key][0, 0], td[key][0, 1])
        assert torch.equal(td["next", key][0, 0], td[key][0, 1])
        assert torch.equal(td["next", key][1, 0], td["next", key][0, 1])
    # agent_pos = tcp (obs[:3]) then the two finger sites, a few cm either side of it.
    pos = td["next", keys.AGENT_POS][-1, -1]
    assert torch.allclose(pos[:3], td["next", keys.STATE][-1, :3], atol=1e-5)
    fingers = pos[3:].reshape(2, 3)
    assert 0.01 < (fingers[0] - fingers[1]).norm() < 0.15
    # The point cloud is in the world frame, inside the crop box, and has points on the puck.
    cloud = td["next", keys.POINT_CLOUD][-1, -1]
    assert _in_box(cloud, *DEFAULT_CROP)
    puck = td["next", keys.STATE][-1, 4:7]
    assert (cloud - puck).norm(dim=-1).min() < 0.03
    assert (cloud - pos[:3]).norm(dim=-1).min() < 0.05  # and on the gripper
    assert td["next", keys.PIXELS].float().std() > 10 and td["next", keys.WRIST_IMAGE].float().std() > 10


def test_metaworld_seeding(pick_place):
    env = pick_place

    def initial(seed):
        env.set_seed(seed)
        return env.reset()[keys.STATE]

    a, b, c = initial(11), initial(11), initial(12)
    assert torch.equal(a, b)
    assert (a[4:7] - c[4:7]).abs().max() > 1e-3  # object position
    assert (a[-3:] - c[-3:]).abs().max() > 1e-3  # goal position
    other = envs.make_env("metaworld/pick-place-v3", seed=11, config=EnvConfig.state_only())
    try:
        assert torch.equal(other.reset()[keys.STATE], a)  # a fresh instance agrees
    finally:
        other.close()
    # Later (unseeded) resets continue the seeded stream: different episodes, reproducible.
    env.set_seed(11)
    env.reset()
    second = env.reset()[keys.STATE]
    env.set_seed(11)
    env.reset()
    assert torch.equal(env.reset()[keys.STATE], second) and not torch.equal(second, a)


def test_adroit_seeding_and_cameras():
    env = envs.make_env("adroit/relocate", modalities=("point_cloud", "wrist_image"), image_size=(32, 32))
    try:
        env.set_seed(5)
        a = env.reset()
        env.set_seed(5)
        b = env.reset()
        env.set_seed(6)
        c = env.reset()
        assert torch.equal(a[keys.STATE], b[keys.STATE]) and torch.equal(a[keys.POINT_CLOUD], b[keys.POINT_CLOUD])
        assert not torch.equal(a[keys.STATE], c[keys.STATE])
        model = env.base_env._env.unwrapped.model
        names = [model.camera(i).name for i in range(model.ncam)]
        assert "top" in names and "wrist" in names
        assert model.body(model.cam_bodyid[names.index("wrist")]).name == "palm"
        from envs.adroit_env import DEFAULT_CROP

        data = env.base_env._env.unwrapped.data  # the scene of the last reset, c
        cloud = c[keys.POINT_CLOUD][-1]
        assert _in_box(cloud, *DEFAULT_CROP)
        ball = torch.as_tensor(data.body("Object").xpos, dtype=torch.float32)
        palm = torch.as_tensor(data.body("palm").xpos, dtype=torch.float32)
        assert (cloud - ball).norm(dim=-1).min() < 0.04  # the ball on the table
        assert (cloud - palm).norm(dim=-1).min() < 0.06  # the hand
        assert a[keys.WRIST_IMAGE].shape == (1, 3, 32, 32) and a[keys.WRIST_IMAGE].float().std() > 5
    finally:
        env.close()


def test_episode_len_truncates():
    env = envs.make_env("adroit/door", seed=0, config=EnvConfig.state_only(episode_len=7))
    try:
        td = env.rollout(50)
        assert td.shape == (7,)
        assert td["next", "truncated"][-1].item() and not td["next", "terminated"][-1].item()
        assert not td["next", "done"][:-1].any()
    finally:
        env.close()


def test_history_restarts_after_reset():
    env = envs.make_env("adroit/pen", seed=0, n_obs_steps=3, config=EnvConfig.state_only(episode_len=3))
    try:
        td = env.rollout(5, break_when_any_done=False)
    finally:
        env.close()
    pos = td[keys.AGENT_POS]
    assert pos.shape == (5, 3, 24)
    # Step 3 starts a new episode: all three frames are its reset frame, unlike step 2's.
    assert torch.equal(pos[3, 0], pos[3, 2]) and torch.equal(pos[3, 1], pos[3, 2])
    assert not torch.equal(pos[2, 0], pos[2, 2])
    assert torch.equal(pos[2], td["next", keys.AGENT_POS][1])  # [f0, f1, f2]


@pytest.mark.parametrize("task", ["metaworld/reach-v3", "metaworld/pick-place-v3", "metaworld/drawer-open-v3"])
def test_metaworld_expert_succeeds(task, pick_place):
    env = pick_place if task == "metaworld/pick-place-v3" else envs.make_env(task, config=EnvConfig.state_only())
    try:
        expert = envs.make_expert(task, env)
        for seed in (0, 1):
            env.set_seed(seed)
            td = env.rollout(200, policy=expert)
            assert td["next", keys.SUCCESS].any(), (task, seed)
            # terminate_on_success: the episode ends at the first success step.
            assert td["next", "terminated"][-1].item() and td["next", keys.SUCCESS][-1].item()
            assert td["action"].dtype == torch.float32 and td["action"].abs().max() <= 1.0
    finally:
        if env is not pick_place:
            env.close()


def test_random_actions_rarely_succeed(pick_place):
    # The success flag is read from the env, not constant: random actions do not solve pick-place.
    pick_place.set_seed(0)
    td = pick_place.rollout(30)
    assert td.shape == (30,) and not td["next", keys.SUCCESS].any()


def test_expert_batched_tensordict(pick_place):
    expert = envs.make_expert("metaworld/pick-place-v3", pick_place)
    pick_place.set_seed(0)
    obs = pick_place.reset()[keys.STATE]
    from tensordict import TensorDict

    out = expert(TensorDict({keys.STATE: obs.expand(3, 39).clone()}, batch_size=[3]))
    single = expert(TensorDict({keys.STATE: obs}, batch_size=[]))
    assert out[keys.ACTION].shape == (3, 4)
    np.testing.assert_allclose(out[keys.ACTION][1].numpy(), single[keys.ACTION].numpy())


def test_adroit_expert_wiring():
    # make_expert hands the env's own gym env to the heuristic controller (envs/experts/adroit.py).
    env = envs.make_env("adroit/door", seed=0, config=EnvConfig.state_only(episode_len=20))
    try:
        expert = envs.make_expert("adroit/door", env)
        td = env.rollout(20, policy=expert)
    finally:
        env.close()
    assert td["action"].shape == (20, 28) and td["action"].dtype == torch.float32
    assert td["action"].abs().max() <= 1.0 and td["action"].std(0).max() > 1e-3  # it acts on the state
    assert (td["next", keys.AGENT_POS][-1, -1] - td[keys.AGENT_POS][0, -1]).abs().max() > 1e-3


def test_expert_success_under_action_noise_writes_its_own_section(tmp_path):
    """`recipes/expert_success.py --action-noise`: the expert acts through the disturbance (its episodes change),
    and the rows go to a section of their own beside the undisturbed one, which is kept."""
    from conftest import load_script

    script = load_script("recipes/expert_success.py")
    doc = tmp_path / "experts.md"
    task = "metaworld/door-open-v3"
    script.main(["--tasks", task, "--episodes", "2", "--seed0", "100000", "--doc", str(doc),
                 "--json", str(tmp_path / "plain.json")])
    script.main(["--tasks", task, "--episodes", "2", "--seed0", "100000", "--doc", str(doc), "--action-noise", "0.3",
                 "--noise-hold", "4", "--json", str(tmp_path / "noisy.json")])
    text = doc.read_text()
    assert text.count("## MetaWorld\n") == 1 and text.count("## MetaWorld, action noise 0.3 held 4 steps\n") == 1
    assert "--action-noise 0.3" in text.split("## MetaWorld, action noise")[1]
    plain, noisy = (json.loads((tmp_path / f"{n}.json").read_text())[0] for n in ("plain", "noisy"))
    assert plain["mean_steps_success"] != noisy["mean_steps_success"]
    script.main(["--tasks", task, "--episodes", "1", "--seed0", "100000", "--doc", str(doc)])  # replaces its own only
    assert doc.read_text().count("## MetaWorld, action noise 0.3 held 4 steps\n") == 1
    assert "1 seeded episodes" in doc.read_text().split("## MetaWorld, action")[0]
