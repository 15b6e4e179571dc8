"""Demonstration datasets: content, windows, SliceSampler, and crash safety with a real kill."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from torchrl.data.replay_buffers.samplers import SliceSampler

from colaflow import keys
from colaflow.data.dataset import DatasetError, DemoDataset, DemoWriter, load_demo_meta
from colaflow.data.windows import WindowIndex, split_episodes

ROOT = Path(__file__).resolve().parents[1]


def test_dataset_holds_successful_episodes_with_all_modalities(tiny_dataset):
    ds = DemoDataset(tiny_dataset)
    f = ds.frames
    assert ds.meta["n_episodes"] == 3 and f.shape[0] == ds.meta["n_frames"] == sum(ds.meta["episode_lengths"])
    assert f.get(keys.POINT_CLOUD).shape[1:] == (512, 3)
    assert f.get(keys.WRIST_IMAGE).shape[1:] == (3, 84, 84) and f.get(keys.WRIST_IMAGE).dtype == torch.uint8
    assert f.get(keys.PIXELS).shape[1:] == (3, 84, 84)
    assert f.get(keys.AGENT_POS).shape[1:] == (9,)
    assert f.get(keys.ACTION).shape[1:] == (4,)
    # only successful episodes: each one's last step reports success
    ep = f.get(keys.EPISODE)
    succ = f.get(("next", keys.SUCCESS)).flatten()
    for e in range(3):
        assert succ[ep == e].any()
    assert torch.equal(torch.unique(ep), torch.arange(3))
    # images are not blank
    assert f.get(keys.WRIST_IMAGE).float().std() > 5


def test_slice_sampler_reads_padded_windows(tiny_dataset):
    n_obs = 2
    sampler = SliceSampler(slice_len=n_obs + 16, traj_key=keys.EPISODE, strict_length=False)
    ds = DemoDataset(tiny_dataset, sampler=sampler, batch_size=4 * (n_obs + 16))
    batch = ds.sample()
    assert batch.get(keys.EPISODE).numel() == 4 * (n_obs + 16)
    # each window is one slice of consecutive frames of a single episode
    windows = batch.reshape(4, n_obs + 16)
    for w in range(4):
        ep = windows[w].get(keys.EPISODE)
        idx = windows[w].get("index").flatten()
        assert (ep == ep[0]).all()
        assert torch.equal(idx, torch.arange(idx[0], idx[0] + n_obs + 16))


def test_window_index_pads_start_and_end(tiny_dataset):
    ds = DemoDataset(tiny_dataset)
    f = ds.frames
    lengths = ds.meta["episode_lengths"]
    w = WindowIndex(f, [keys.AGENT_POS], n_obs_steps=3, horizon=16, episodes=[0])
    assert len(w) == lengths[0]
    first = w.get(torch.tensor([0]))
    pos = f.get(keys.AGENT_POS)
    # history before the start repeats the first frame
    assert torch.equal(first.get(keys.AGENT_POS)[0], pos[[0, 0, 0]])
    assert torch.equal(first.get(keys.ACTION_CHUNK)[0], f.get(keys.ACTION)[:16])
    last = w.get(torch.tensor([lengths[0] - 1]))
    pad = last.get(keys.ACTION_IS_PAD)[0]
    assert not pad[0] and pad[1:].all()
    assert torch.equal(last.get(keys.ACTION_CHUNK)[0, 5], f.get(keys.ACTION)[lengths[0] - 1])


def test_split_is_deterministic_and_disjoint():
    tr, va = split_episodes(30, 0.1, seed=0)
    assert split_episodes(30, 0.1, seed=0) == (tr, va)
    assert len(va) == 3 and not set(tr) & set(va) and sorted(tr + va) == list(range(30))


def test_existing_dataset_is_never_overwritten_unless_asked(state_dataset):
    meta = load_demo_meta(state_dataset)
    with pytest.raises(FileExistsError, match="overwrite=true"):
        DemoWriter(state_dataset, task=meta["task"], target_episodes=4)


def test_foreign_and_truncated_folders_are_refused(tmp_path, state_dataset):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("my files")
    with pytest.raises(DatasetError, match="not a colaflow dataset"):
        DemoWriter(foreign, task="metaworld/door-open-v3", target_episodes=2)
    assert (foreign / "notes.txt").read_text() == "my files"
    with pytest.raises(DatasetError, match="not a colaflow dataset"):
        DemoDataset(foreign)
    with pytest.raises(FileNotFoundError, match="collect_demos"):
        DemoDataset(tmp_path / "nothing")
    a_file = tmp_path / "a_file"  # data.dir= naming a file: the same one-line refusal, the file untouched
    a_file.write_text("my notes")
    with pytest.raises(DatasetError, match="not a colaflow dataset"):
        DemoWriter(a_file, task="metaworld/door-open-v3", target_episodes=2)
    assert a_file.read_text() == "my notes"
    # truncated: meta says more frames than the data holds

    trunc = tmp_path / "trunc"
    shutil.copytree(state_dataset, trunc)
    meta = json.loads((trunc / "meta.json").read_text())
    meta["n_frames"] += 10
    (trunc / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="truncated"):
        DemoDataset(trunc)


def _run_collect(out: Path, episodes: int) -> subprocess.Popen:
    cmd = [sys.executable, str(ROOT / "recipes" / "collect_demos.py"), "task=metaworld/door-open-v3",
           f"episodes={episodes}", f"out={out}", "modalities=[]", "progress=false"]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})  # this checkout's package, not an installed one


def test_killed_collection_resumes_without_loss_or_duplicates(tmp_path, state_dataset):
    out = tmp_path / "killed"
    proc = _run_collect(out, 4)
    deadline = time.time() + 240
    while time.time() < deadline:
        if len(list((out / "episodes").glob("ep_*"))) >= 2 or proc.poll() is not None:
            break
        time.sleep(0.05)
    assert proc.poll() is None, f"collection finished before the kill: {proc.stdout.read()}"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    with pytest.raises(DatasetError, match="unfinished dataset"):
        DemoDataset(out)
    proc = _run_collect(out, 4)
    log = proc.communicate(timeout=300)[0]
    assert proc.returncode == 0, log
    resumed = load_demo_meta(out)
    full = load_demo_meta(state_dataset)  # the same command, never interrupted
    assert resumed["n_episodes"] == 4
    assert resumed["episode_seeds"] == full["episode_seeds"]
    assert resumed["fingerprint"] == full["fingerprint"]


def test_a_second_collector_of_one_dataset_waits_then_reuses_it(tmp_path, state_dataset):
    """Two sweep runs on one task both find the dataset missing: the second waits for the first's
    lock and then reuses the complete dataset instead of writing episodes into it. This test plays
    the first collector (holds the lock, then puts a finished dataset in place and lets go)."""
    from colaflow.io.locks import release_lock, take_lock

    out = tmp_path / "shared"
    lock = tmp_path / ".shared.lock"
    fd = take_lock(lock, wait=False)
    assert isinstance(fd, int)
    second = _run_collect(out, 4)
    try:
        line = second.stdout.readline()  # its first line: it found the lock taken
        assert f"is being collected by another process (pid {os.getpid()}); waiting" in line, line
        assert second.poll() is None and not out.exists()  # waiting, nothing written
        shutil.copytree(state_dataset, out)  # the first collector finishes ...
    finally:
        release_lock(fd)  # ... and lets go
    log = second.communicate(timeout=300)[0]
    assert second.returncode == 0, log
    assert "is complete (4 episodes); nothing to do" in log and "collected" not in log
    meta = load_demo_meta(out)
    assert meta["n_episodes"] == 4 and meta["fingerprint"] == load_demo_meta(state_dataset)["fingerprint"]
    assert lock.read_text() == ""  # released by the second too: no pid left behind


def test_empty_dataset_or_split_is_a_clear_error(tiny_dataset):
    frames = DemoDataset(tiny_dataset).frames
    with pytest.raises(ValueError, match="no episodes selected"):
        WindowIndex(frames, [keys.AGENT_POS], 2, 16, episodes=[])
    with pytest.raises(ValueError, match="episode 7 is not in the dataset"):
        WindowIndex(frames, [keys.AGENT_POS], 2, 16, episodes=[7])
    with pytest.raises(ValueError, match="holds no episodes"):
        split_episodes(0, 0.1)
    with pytest.raises(KeyError, match="wrist_camera_typo"):
        WindowIndex(frames, ["wrist_camera_typo"], 2, 16)


def test_the_cloud_size_travels_from_collection_to_checkpoint_and_eval_env(tmp_path):
    """``env.n_points``: demos collected at 128 points train a policy whose env kwargs ask for 128 again,
    and a run or a collection asking for another size is refused before anything is replaced."""
    from conftest import TASK, train_tiny

    from colaflow import policy_env_kwargs
    from colaflow.data.dataset import DatasetExistsError
    from envs import make_env
    from envs.collect import check_demos_points, collect, demo_cloud_points

    root = tmp_path / "door128"
    meta = collect(TASK, 1, root, seed0=100000, modalities=("point_cloud",), n_points=128, progress=False)
    assert meta["env"]["n_points"] == 128
    assert DemoDataset(root).frames[keys.POINT_CLOUD].shape[-2:] == (128, 3)
    check_demos_points(root, meta, 128)
    # a dataset without clouds has no size; one whose meta predates the setting was collected at 512
    assert demo_cloud_points({"keys": ["action"]}) is None
    assert demo_cloud_points({"keys": [keys.POINT_CLOUD], "env": {}}) == 512
    with pytest.raises(DatasetError, match=r"clouds of 128 points, but env.n_points=512; recollect it"):
        check_demos_points(root, meta, None)  # EnvConfig's default
    with pytest.raises(DatasetExistsError, match=r"clouds of 128 points, not 512"):
        collect(TASK, 1, root, seed0=100000, modalities=("point_cloud",), n_points=512, progress=False)
    assert load_demo_meta(root)["n_frames"] == meta["n_frames"]  # the refused collection touched nothing

    kwargs = policy_env_kwargs(train_tiny(root, tmp_path / "run" / "checkpoint"))
    assert kwargs["n_points"] == 128
    env = make_env(**kwargs)
    try:
        assert env.reset()[keys.POINT_CLOUD].shape[-2:] == (128, 3)
    finally:
        env.close()


def test_the_cloud_focus_travels_from_collection_to_checkpoint_and_eval_env(tmp_path):
    """``env.focus_points``: demos whose clouds gather points around the gripper train a policy whose env
    kwargs ask for the same focus; a run, a collection or an env asking for another is refused."""
    from conftest import TASK, train_tiny

    import colaflow
    from colaflow import policy_env_kwargs
    from colaflow.data.dataset import DatasetExistsError
    from colaflow.io.checkpoint import CheckpointError
    from envs import make_env
    from envs.collect import check_demos_points, collect, demo_cloud_focus

    root = tmp_path / "focus"
    meta = collect(TASK, 1, root, seed0=100000, modalities=("point_cloud",), focus_points=64, focus_radius=0.08,
                   progress=False)
    assert demo_cloud_focus(meta) == (64, 0.08)
    assert demo_cloud_focus({"env": {"n_points": 512}}) == (0, None)  # a dataset from before the setting
    check_demos_points(root, meta, None, 64, 0.08)
    with pytest.raises(DatasetError, match=r"sampled with focus .*\(64, 0.08\), but the run asks env.focus_points=0"):
        check_demos_points(root, meta, None)
    with pytest.raises(DatasetExistsError, match=r"focus \(64, 0.08\) \(points, radius\), not \(64, 0.1\)"):
        collect(TASK, 1, root, seed0=100000, modalities=("point_cloud",), focus_points=64, progress=False)
    assert load_demo_meta(root)["n_frames"] == meta["n_frames"]

    ckpt = train_tiny(root, tmp_path / "run" / "checkpoint")
    kwargs = policy_env_kwargs(ckpt)
    assert (kwargs["focus_points"], kwargs["focus_radius"]) == (64, 0.08)
    env = make_env(**kwargs)
    plain = make_env(**{k: v for k, v in kwargs.items() if not k.startswith("focus")})
    try:
        colaflow.load_policy(ckpt, env=env)
        with pytest.raises(CheckpointError, match=r"focus \(points, radius\) \(64, 0.08\), but the env samples \(0, None\)"):
            colaflow.load_policy(ckpt, env=plain)
    finally:
        env.close()
        plain.close()


def test_a_dataset_cropped_to_another_box_is_refused(tiny_dataset):
    from envs import point_cloud_crop
    from envs.collect import check_demos_crop

    meta = load_demo_meta(tiny_dataset)
    assert meta["point_cloud_crop"] == [list(b) for b in point_cloud_crop("metaworld/door-open-v3")]
    check_demos_crop(tiny_dataset, meta, "metaworld/door-open-v3")  # the box it was collected with
    moved = {**meta, "point_cloud_crop": [[-0.6, 0.25, 0.05], [0.6, 0.965, 0.8]]}
    with pytest.raises(DatasetError, match=r"was cropped to the box .*recollect it"):
        check_demos_crop(tiny_dataset, moved, "metaworld/door-open-v3")
    # a dataset from before the box was recorded is judged by its clouds: door-open's table-level points
    # lie below the raised floor of hand-insert's box
    legacy = {k: v for k, v in meta.items() if k != "point_cloud_crop"}
    check_demos_crop(tiny_dataset, legacy, "metaworld/door-open-v3")
    with pytest.raises(DatasetError, match=r"predates the recorded crop box and \d+ % .*outside"):
        check_demos_crop(tiny_dataset, legacy, "metaworld/hand-insert-v3")


def test_disturbed_demonstrations_label_the_experts_action_at_the_states_the_noise_reached(tmp_path, state_dataset):
    """``action_noise``: the env runs expert + held noise, the dataset keeps the expert's own action at each visited
    state (DART): replaying the executed actions reproduces the episode, the expert re-run on its states gives the
    labels; the same seed draws the same noise; a dataset of other noise, or a resumed collection of other
    settings, is refused."""
    import numpy as np
    from conftest import TASK

    from colaflow.data.disturb import EXECUTED_ACTION
    from envs import make_env, make_expert
    from envs.collect import check_demos_noise, collect, demos_noise

    root = tmp_path / "noisy"
    meta = collect(TASK, 2, root, seed0=100000, modalities=(), action_noise=0.3, noise_hold=4, progress=False)
    assert demos_noise(meta) == (0.3, 4) and demos_noise(load_demo_meta(state_dataset)) == (0.0, 8)
    frames = DemoDataset(root).frames
    label, executed = frames[keys.ACTION], frames[EXECUTED_ACTION]
    ep0 = frames[keys.EPISODE] == 0
    noise = (executed - label)[ep0]
    assert noise.abs().max() > 0.05 and executed.abs().max() <= 1.0
    # held for 4 steps, then redrawn (episode 0's first steps are not clipped at the box)
    assert torch.allclose(noise[0], noise[3], atol=1e-6) and not torch.allclose(noise[3], noise[4], atol=1e-3)
    # the executed actions replay the episode; the expert on the states they reach gives the labels
    env, seed = make_env(TASK, n_obs_steps=1, modalities=()), meta["episode_seeds"][0]
    expert = make_expert(TASK, env)
    env.set_seed(seed)
    td = env.reset()
    for t in range(int(ep0.sum())):
        assert np.allclose(td[keys.STATE].reshape(-1).numpy(), frames[keys.STATE][ep0][t].numpy(), atol=1e-5)
        assert torch.allclose(expert(td.clone())[keys.ACTION].reshape(-1), label[ep0][t], atol=1e-5)
        td = env.step(td.set(keys.ACTION, executed[ep0][t]))["next"]
    env.close()
    # the same seed draws the same noise: a second collection is the same dataset
    again = collect(TASK, 2, tmp_path / "noisy2", seed0=100000, modalities=(), action_noise=0.3, noise_hold=4,
                    progress=False)
    assert again["fingerprint"] == meta["fingerprint"]
    with pytest.raises(DatasetError, match=r"action noise std=0.3 hold=4, but the run asks for std=0.0"):
        check_demos_noise(root, meta, 0.0, 8)
    check_demos_noise(state_dataset, load_demo_meta(state_dataset), 0.0, 3)  # no noise: the hold is moot
    # an unfinished dataset is resumed only with the settings it was started with
    part = tmp_path / "part"
    DemoWriter(part, task=TASK, target_episodes=2, info={"action_noise": {"std": 0.3, "hold": 4}})
    with pytest.raises(DatasetError, match=r"unfinished dataset collected with other settings \(action_noise"):
        collect(TASK, 2, part, seed0=100000, modalities=(), progress=False)
