"""LeRobot v3 both ways: a project dataset -> LeRobot -> project dataset keeps every value; the
imported dataset feeds the training recipe's windows."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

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
    from colaflow_offline import build

    lr = export_lerobot(tiny_dataset, tmp_path / "lerobot", fps=80, lossless=False)
    back = DemoDataset(import_lerobot(lr, tmp_path / "back"))
    cfg = OmegaConf.load(ROOT / "recipes/configs/colaflow_offline.yaml")
    cfg.method = OmegaConf.load(ROOT / "recipes/configs/method/colaflow.yaml")  # reads the wrist image too
    cfg.data.dir = str(tmp_path / "back")
    method, train, _ = build(cfg, back)
    batch = train.get(torch.arange(4))
    assert batch.get(keys.WRIST_IMAGE).shape[-3:] == (3, 84, 84)
    assert batch.get(keys.ACTION_CHUNK).shape[-2:] == (16, 4)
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
