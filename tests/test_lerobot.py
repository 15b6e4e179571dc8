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
    from colaflow.policies.registry import compose_method_config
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
