"""LeRobot v3 both ways: a project dataset -> LeRobot -> project dataset keeps every value; the
imported dataset feeds the training recipe's windows."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from colaflow import keys
from colaflow.data.dataset import DemoDataset
from colaflow.data.lerobot import LeRobotFormatError, export_lerobot, import_lerobot

ROOT = Path(__file__).resolve().parents[1]

pq = pytest.importorskip("pyarrow.parquet")


def test_round_trip_keeps_states_actions_clouds_and_images(tiny_dataset, tmp_path):
    src = DemoDataset(tiny_dataset)
    lr = export_lerobot(tiny_dataset, tmp_path / "lerobot", fps=80)
    info = json.loads((lr / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_frames"] == src.meta["n_frames"]
    assert info["total_episodes"] == src.meta["n_episodes"] == 3
    assert info["features"]["observation.state"]["shape"] == [9]
    assert info["features"]["observation.images.wrist"]["dtype"] == "video"
    data = pq.read_table(lr / "data/chunk-000/file-000.parquet")
    assert data.column("frame_index").to_pylist()[:3] == [0, 1, 2]
    eps = pq.read_table(lr / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert eps["length"] == src.meta["episode_lengths"]
    assert eps["dataset_to_index"][-1] == src.meta["n_frames"]
    tasks = pq.read_table(lr / "meta/tasks.parquet")
    assert tasks.schema.pandas_metadata["index_columns"] == ["task"]  # pandas reads the task as the index
    assert (lr / "videos/observation.images.wrist/chunk-000/file-000.mp4").stat().st_size > 0

    back = DemoDataset(import_lerobot(lr, tmp_path / "back"))
    assert back.meta["task"] == src.meta["task"] and back.meta["n_episodes"] == 3
    a, b = src.frames, back.frames
    for key in (keys.AGENT_POS, keys.ACTION, keys.POINT_CLOUD, keys.EPISODE):
        assert torch.equal(a.get(key), b.get(key)), key
    for key in (keys.WRIST_IMAGE, keys.PIXELS):  # lossless RGB video: every pixel survives
        assert torch.equal(a.get(key), b.get(key)), key


def test_imported_dataset_feeds_the_training_recipe(tiny_dataset, tmp_path):
    from colaflow.training.config_schema import compose_method_config
    from colaflow.training.setup import build_run

    lr = export_lerobot(tiny_dataset, tmp_path / "lerobot", fps=80, lossless=False)
    back = import_lerobot(lr, tmp_path / "back")
    method_cfg = compose_method_config("colaflow", ROOT / "recipes/configs")
    run = build_run(method_cfg, back, n_obs_steps=2, val_fraction=0.0)
    batch = run.train.get(torch.arange(4))
    assert batch.get(keys.WRIST_IMAGE).shape[-3:] == (3, 84, 84)
    assert batch.get(keys.ACTION_CHUNK).shape[-2:] == (16, 4)
    back = DemoDataset(back)
    # the lossy codec changes pixels a little, never the layout
    diff = (DemoDataset(tiny_dataset).frames.get(keys.WRIST_IMAGE).float() - back.frames.get(keys.WRIST_IMAGE).float())
    assert diff.abs().mean() < 6.0


def test_import_refuses_what_it_cannot_read(tmp_path):
    (tmp_path / "v2/meta").mkdir(parents=True)
    (tmp_path / "v2/meta/info.json").write_text(json.dumps({"codebase_version": "v2.1", "features": {}}))
    with pytest.raises(LeRobotFormatError, match="takes v3.x"):
        import_lerobot(tmp_path / "v2", tmp_path / "out")
    with pytest.raises(LeRobotFormatError, match="no meta/info.json"):
        import_lerobot(tmp_path, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_lerobot_depth_becomes_the_point_cloud_through_a_camera_file(tmp_path):
    """A LeRobot dataset with depth (no cloud) imports with a calibrated camera file: the clouds are
    the ones the env makes from the same depth."""
    import envs
    from colaflow.data.dataset import DemoWriter
    from colaflow.transforms.camera_files import write_camera
    from envs.sim_robot import SimRobot

    robot = SimRobot("metaworld/door-open-v3", episode_len=10)
    env = envs.make_env("metaworld/door-open-v3", modalities=("point_cloud",), seed=9)
    try:
        obs, ref = robot.reset(seed=9), env.reset()
        clouds, steps = [ref.get(keys.POINT_CLOUD)[-1]], []
        for t in range(3):
            a = torch.tensor([0.5, -0.3, 0.2, 0.1 * t])
            steps.append({keys.AGENT_POS: torch.from_numpy(obs.proprio), keys.ACTION: a,
                          keys.DEPTH: torch.from_numpy(obs.rgbd["global"].depth)})
            robot.act(a.numpy())
            obs = robot.observe()
            ref.set(keys.ACTION, a)
            ref = env.step(ref)["next"]
            clouds.append(ref.get(keys.POINT_CLOUD)[-1])
        camera = write_camera(tmp_path / "cam.json", obs.rgbd["global"].camera)
        crop = robot.crop
    finally:
        robot.close()
        env.close()
    episode = torch.stack([TensorDict(s, batch_size=[]) for s in steps])
    episode.set("next", TensorDict({keys.DONE: torch.zeros(3, 1, dtype=torch.bool)}, batch_size=[3]))
    writer = DemoWriter(tmp_path / "depth_ds", task="metaworld/door-open-v3", target_episodes=1)
    writer.add_episode(episode, attempt=0, seed=9)
    writer.finalize()
    lr = export_lerobot(tmp_path / "depth_ds", tmp_path / "lr")
    assert json.loads((lr / "meta/info.json").read_text())["features"]["observation.depth"]["shape"] == [128, 128]
    with pytest.raises(LeRobotFormatError, match="camera_file"):
        import_lerobot(lr, tmp_path / "no_camera")
    back = DemoDataset(import_lerobot(lr, tmp_path / "back", camera_file=camera, crop_min=crop[0], crop_max=crop[1]))
    got = back.frames.get(keys.POINT_CLOUD)
    assert got.shape == (3, 512, 3) and "depth" not in back.frames.keys()
    assert torch.allclose(got, torch.stack(clouds[:3]), atol=1e-5)


def test_export_writes_lerobot_statistics_per_episode_and_quantiles(tiny_dataset, tmp_path):
    import numpy as np

    src = DemoDataset(tiny_dataset)
    lr = export_lerobot(tiny_dataset, tmp_path / "lerobot", fps=80)
    stats = json.loads((lr / "meta/stats.json").read_text())
    eps = pq.read_table(lr / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    frames, lengths = src.frames, src.meta["episode_lengths"]
    state = frames.get(keys.AGENT_POS).numpy().astype(np.float64)
    bounds = np.cumsum([0, *lengths])
    for e in range(3):  # each episode's own statistics, as LeRobot's stats/<feature>/<stat> columns
        x = state[bounds[e]:bounds[e + 1]]
        assert np.allclose(eps["stats/observation.state/mean"][e], x.mean(0), atol=1e-6)
        assert np.allclose(eps["stats/observation.state/min"][e], x.min(0))
        assert eps["stats/observation.state/count"][e] == [lengths[e]]
        width = (x.max(0) - x.min(0)) / 5000 + 1e-9  # the histogram estimate is within a bin or two of the exact one
        for name, q in (("q01", 0.01), ("q50", 0.5), ("q99", 0.99)):
            got = np.asarray(eps[f"stats/observation.state/{name}"][e])
            assert (np.abs(got - np.quantile(x, q, axis=0)) <= 2 * width + np.abs(np.diff(np.sort(x, 0), axis=0)).max(0)).all()
    s = stats["observation.state"]
    assert set(s) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
    assert s["count"] == [src.meta["n_frames"]]
    assert np.allclose(s["mean"], state.mean(0), atol=1e-6) and np.allclose(s["std"], state.std(0), atol=1e-6)
    qs = np.asarray([s[k] for k in ("q01", "q10", "q50", "q90", "q99")])
    assert (np.diff(qs, axis=0) >= 0).all() and (qs[0] >= np.asarray(s["min"]) - 1e-9).all()
    # the dataset's quantiles are the envelope of the episodes' (LeRobot's aggregate_stats)
    assert np.allclose(s["q01"], np.min(eps["stats/observation.state/q01"], axis=0))
    assert np.allclose(s["q99"], np.max(eps["stats/observation.state/q99"], axis=0))
    wrist = stats["observation.images.wrist"]
    assert np.asarray(wrist["q50"]).shape == (3, 1, 1) and 0.0 <= np.asarray(wrist["min"]).min() <= 1.0
    img = frames.get(keys.WRIST_IMAGE).numpy()[bounds[0]:bounds[1]]
    assert np.allclose(np.asarray(eps["stats/observation.images.wrist/mean"][0]).reshape(3),
                       img.mean((0, 2, 3)) / 255.0, atol=1e-6)
    assert stats["observation.point_cloud"]["count"] == [src.meta["n_frames"]]
    assert np.asarray(stats["observation.point_cloud"]["q50"]).shape == (3,)


def _dataset_with_tasks_and_a_side_camera(tiny_dataset, root):
    from colaflow.data.dataset import DemoWriter

    frames = DemoDataset(tiny_dataset).frames
    episode = frames.get(keys.EPISODE)
    tasks = [["open the door"], ["open the door", "pull the handle"], ["push the door"]]
    writer = DemoWriter(root, task="open the door", target_episodes=3, info={"episode_tasks": tasks})
    for e in range(3):
        ep = frames[episode == e].select(keys.AGENT_POS, keys.ACTION, keys.WRIST_IMAGE).to_tensordict()
        ep.set("observation.images.side", ep.get(keys.WRIST_IMAGE).flip(-1))
        done = torch.zeros(ep.shape[0], 1, dtype=torch.bool)
        done[-1] = True
        ep.set("next", TensorDict({keys.DONE: done}, batch_size=ep.shape))
        writer.add_episode(ep, attempt=e, seed=e)
    writer.finalize()
    return root, tasks


def test_import_keeps_each_episodes_tasks_and_every_camera(tiny_dataset, tmp_path, capsys):
    src, tasks = _dataset_with_tasks_and_a_side_camera(tiny_dataset, tmp_path / "src")
    lr = export_lerobot(src, tmp_path / "lerobot", fps=80)
    assert pq.read_table(lr / "meta/episodes/chunk-000/file-000.parquet").column("tasks").to_pylist() == tasks
    table = pq.read_table(lr / "meta/tasks.parquet").to_pydict()
    assert table["task"] == ["open the door", "pull the handle", "push the door"]
    assert sorted(set(pq.read_table(lr / "data/chunk-000/file-000.parquet").column("task_index").to_pylist())) == [0, 2]
    capsys.readouterr()
    back = DemoDataset(import_lerobot(lr, tmp_path / "back"))
    said = capsys.readouterr().out.strip().splitlines()
    assert said == [f"{lr}: camera 'observation.images.side' is kept as 'observation.images.side', which no policy "
                    "reads; to train on it, import with key_map={'observation.images.side': 'wrist_image'} (or 'pixels')"]
    assert back.meta["episode_tasks"] == tasks and back.meta["task"] == "open the door"
    want = DemoDataset(src).frames
    assert torch.equal(back.frames.get("observation.images.side"), want.get("observation.images.side"))
    assert torch.equal(back.frames.get(keys.WRIST_IMAGE), want.get(keys.WRIST_IMAGE))
    mapped = DemoDataset(import_lerobot(lr, tmp_path / "mapped", key_map={"observation.images.side": keys.PIXELS}))
    assert torch.equal(mapped.frames.get(keys.PIXELS), want.get("observation.images.side"))
    assert "observation.images.side" not in mapped.frames.keys()
    again = export_lerobot(tmp_path / "back", tmp_path / "again", fps=80)  # the round trip keeps the tasks
    assert pq.read_table(again / "meta/episodes/chunk-000/file-000.parquet").column("tasks").to_pylist() == tasks
