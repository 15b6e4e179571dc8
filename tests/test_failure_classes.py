"""Per-episode grasp failure classes (colaflow/eval/failures.py, benchmarks/failure_modes.py) on real
MetaWorld pick-place episodes played by the scripted expert and by scripted ways of failing."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import load_script

from colaflow import keys
from colaflow.eval.failures import CLASSES, class_counts, classify_episode, markdown_table, record_episode

PICK = "metaworld/pick-place-v3"
TOOL = load_script("benchmarks/failure_modes.py")


@pytest.fixture(scope="module")
def scene():
    import envs

    env = envs.read_info(envs.make_env(PICK, modalities=(), episode_len=80), TOOL.INFO)
    yield env, envs.make_expert(PICK, env)
    env.close()


class Scripted:
    """The expert's action with its hand or gripper command replaced after a condition on the raw state."""

    def __init__(self, expert, edit):
        self.expert, self.edit, self.start = expert, edit, None

    def __call__(self, td):
        td = self.expert(td)
        obs = td[keys.STATE]
        if bool(td["is_init"].any()):
            self.start = obs[4:7].clone()
        td.set(keys.ACTION, self.edit(td[keys.ACTION].clone(), obs, self.start))
        return td


def _play(scene, edit=None, seed=0):
    env, expert = scene
    policy = expert if edit is None else Scripted(expert, edit)
    rec = record_episode(env, policy, seed, TOOL.INFO)
    return rec, TOOL.classify_metaworld(rec)


def _hold_still(a, obs, start):
    return torch.zeros_like(a)


def _open(a, obs, start):
    a[3] = -1.0
    return a


def _closed(a, obs, start):
    a[3] = 1.0
    return a


def _lifted(obs, start):
    return bool(obs[6] - start[2] > 0.05)


def _let_go_once_lifted(a, obs, start):
    if _lifted(obs, start):
        a[3] = -1.0
    return a


def _stop_once_lifted(a, obs, start):
    if _lifted(obs, start):
        a[:3] = 0.0
    return a


def test_the_scripted_expert_succeeds_and_a_still_hand_misses_the_approach(scene):
    rec, row = _play(scene)
    assert rec["success"] and row["class"] == "success" and row["first_grasp"] is not None
    assert rec["states"].shape == (rec["actions"].shape[0] + 1, 39) and set(rec["info"]) == set(TOOL.INFO)
    rec, row = _play(scene, _hold_still)
    assert row["class"] == "missed_approach" and row["first_near"] is None and row["closest_cm"] > 10
    assert rec["actions"].shape[0] == 80  # no success: the episode runs to its limit


def test_an_open_gripper_that_reaches_the_object_never_closes(scene):
    _, row = _play(scene, _open)
    assert row["class"] == "never_closed" and row["first_near"] is not None and row["first_close"] is None
    assert row["closest_cm"] < 7.0 and row["lift_cm"] < 2.0


def test_closing_on_the_way_dropping_and_stopping_short_of_the_goal(scene):
    _, row = _play(scene, _closed)
    assert row["class"] == "closed_too_early" and row["first_close"] == 0 < row["first_near"]
    _, row = _play(scene, _let_go_once_lifted)
    assert row["class"] == "dropped" and row["first_grasp"] is not None and not row["held_at_end"]
    _, row = _play(scene, _stop_once_lifted)
    assert row["class"] == "placed_wrong" and row["held_at_end"] and row["final_to_goal_cm"] > 5.0


def test_classify_episode_without_env_flags_reads_geometry():
    t = np.linspace(0, 1, 20)[:, None]
    obj = np.tile([0.0, 0.6, 0.02], (20, 1))
    hand = np.array([0.0, 0.6, 0.2]) * (1 - t) + obj * t  # reaches the object at the end
    cmd = np.where(t[:, 0] > 0.9, 1.0, -1.0)
    row = classify_episode(hand, obj, cmd, False)
    assert row["class"] == "never_closed" and row["grasp_from"] == "geometry" and row["first_close"] == 18
    lifted = obj.copy()
    lifted[10:, 2] += 0.1
    row = classify_episode(lifted + [0, 0, 0.01], lifted, np.ones(20), False)
    assert row["class"] == "placed_wrong" and row["first_grasp"] == 10
    with pytest.raises(ValueError, match="must be"):
        classify_episode(hand[:5], obj, cmd, False)


def test_a_sweep_folder_gives_one_record_per_run_and_the_table(tiny_checkpoint, tmp_path):
    run = tmp_path / "sweep" / "colaflow_nowrist" / "metaworld" / "door-open-v3" / "seed0"
    run.mkdir(parents=True)
    (run / "checkpoint").symlink_to(tiny_checkpoint)
    (run / "results.json").write_text(json.dumps({"per_episode": [{"seed": 5, "success": False},
                                                                   {"seed": 6, "success": False}]}))
    out = tmp_path / "failures"
    settings = {"thresholds": {"grasp_dist": 0.07, "close_cmd": 0.3, "lift": 0.02}, "sample_steps": None,
                "episode_len": 12}
    table = TOOL.classify_sweep(tmp_path / "sweep", out, 2, settings)
    rec = json.loads((out / "colaflow_nowrist" / "metaworld" / "door-open-v3" / "seed0.json").read_text())
    assert [e["seed"] for e in rec["episodes"]] == [5, 6] and sum(rec["counts"].values()) == 2
    assert rec["agrees_with_results"] == 2 and len(rec["clipped_fraction"]) == 4
    assert all(e["steps"] == 12 for e in rec["episodes"])
    assert "| colaflow_nowrist | metaworld/door-open-v3 | 1 | 2 |" in table
    assert json.loads((out / "failures.json").read_text())["colaflow_nowrist"]["metaworld/door-open-v3"]["runs"] == 1
    mtime = (out / "colaflow_nowrist" / "metaworld" / "door-open-v3" / "seed0.json").stat().st_mtime_ns
    TOOL.classify_sweep(tmp_path / "sweep", out, 2, settings)  # same settings: the record is kept
    assert (out / "colaflow_nowrist" / "metaworld" / "door-open-v3" / "seed0.json").stat().st_mtime_ns == mtime


def test_markdown_table_sums_seeds_per_method_and_task():
    ep = [{"class": c} for c in ("success", "dropped", "dropped")]
    runs = [{"method": "m", "task": "t", "episodes": ep, "clipped_dims": [1, 0, 0, 2], "counted_actions": 10},
            {"method": "m", "task": "t", "episodes": ep[:1], "clipped_dims": [1, 0, 0, 0], "counted_actions": 10}]
    line = markdown_table(runs).splitlines()[2]
    assert line == "| m | t | 2 | 4 | 2 | 0 | 0 | 0 | 2 | 0 | 10.0 / 0.0 / 0.0 / 10.0 |"
    assert list(class_counts(ep)) == list(CLASSES)


def test_action_clip_counts_the_clipped_actions_per_dimension():
    from tensordict import TensorDict

    from colaflow.runtime.action_clip import ActionClip, clip_counts_per_dim

    clip = ActionClip([-1.0] * 4, [1.0] * 4, replan_interval=8)
    chunk = torch.zeros(2, 16, 4)
    chunk[0, :3, 3] = 1.5  # three executed actions clip the gripper
    chunk[1, 2, 0] = -2.0  # one the first coordinate
    chunk[1, 12, 1] = 3.0  # past the executed steps: not counted
    clip(TensorDict({keys.ACTION_CHUNK: chunk}, batch_size=[2]))
    assert clip_counts_per_dim(clip) == ([1, 0, 0, 3], 16) and clip.clipped == 4
    clip.reset_counts()
    assert clip_counts_per_dim(clip) == ([0, 0, 0, 0], 0)


def test_the_long_horizon_task_is_classified_by_its_first_object():
    """The expert places the first object on its pad (its placed flag, not the episode's success: two objects
    are left); a hand held still never comes near it."""
    import envs

    task = "longhorizon/pick-place-3"
    env = envs.read_info(envs.make_env(task, modalities=(), episode_len=260), TOOL.INFO)
    try:
        expert = envs.make_expert(task, env)
        rec = record_episode(env, expert, 0, TOOL.INFO)
        row = TOOL.classify_metaworld(rec, task=task)
        assert not rec["success"] and row["class"] == "success" and row["first_grasp"] is not None
        rec = record_episode(env, Scripted(expert, _hold_still), 0, TOOL.INFO)
        row = TOOL.classify_metaworld(rec, task=task)
        assert row["class"] == "missed_approach" and row["closest_cm"] > 7
    finally:
        env.close()
    with pytest.raises(SystemExit, match="has no state layout here"):
        TOOL.state_layout("adroit/pen")
