"""The task spec: the library reads what it needs of a task from dataset and checkpoint meta, never from
``envs``; any dataset (a LeRobot one of a task without a simulator included) trains through the main recipe,
is scored on its held-out episodes, loads without an env and exports; collection records the control rate."""

from __future__ import annotations

import ast
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import TINY_COLAFLOW

import envs
from colaflow import keys
from colaflow.data.dataset import DatasetError, DemoDataset
from colaflow.data.windows import WindowIndex, split_episodes
from colaflow.errors import ConfigError
from colaflow.io.checkpoint import CheckpointError
from colaflow.task_spec import TaskSpec, TaskSpecError

ROOT = Path(__file__).resolve().parents[1]
TASK = "metaworld/door-open-v3"


def _envs_imports(path: Path) -> list[str]:
    """Every place a file imports ``envs``: import statements anywhere (module level, functions, branches)
    and ``importlib.import_module("envs...")`` / ``__import__("envs...")`` with a literal name."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            fn = node.func
            called = fn.attr if isinstance(fn, ast.Attribute) else getattr(fn, "id", "")
            if called in ("import_module", "__import__") and isinstance(node.args[0].value, str):
                names = [node.args[0].value]
        found += [f"{path.relative_to(ROOT)}:{node.lineno} {n}" for n in names if n.split(".")[0] == "envs"]
    return found


def test_the_library_imports_nothing_from_the_benchmark_package():
    files = sorted((ROOT / "colaflow").rglob("*.py"))
    assert len(files) > 50
    assert [hit for f in files for hit in _envs_imports(f)] == []
    # the walk does see imports inside functions: the recipes wire envs in, some of them in a function
    assert any(" envs" in hit for hit in _envs_imports(ROOT / "recipes" / "deploy.py"))


def test_task_spec_round_trips_and_refuses_what_it_cannot_use():
    spec = envs.task_spec("adroit/door")
    assert spec.control_hz == 100.0 and spec.success_mode == "final" and spec.hand_xyz is None
    assert spec.cameras == {"point_cloud": "top", "wrist_image": "wrist", "pixels": "top"}
    assert TaskSpec.from_dict(json.loads(json.dumps(spec.to_dict()))) == spec
    with pytest.raises(TaskSpecError, match="unknown fields \\['control_rate'\\]"):
        TaskSpec.from_dict({**spec.to_dict(), "control_rate": 3})
    with pytest.raises(TaskSpecError, match="low <= high"):
        TaskSpec(name="x", action_low=(1.0,), action_high=(0.0,))
    with pytest.raises(TaskSpecError, match="control_hz=0"):
        TaskSpec(name="x", action_low=(0.0,), action_high=(1.0,), control_hz=0)


def test_collection_records_the_task_spec_and_the_control_rate_the_lerobot_export_uses(state_dataset, tmp_path):
    from colaflow.data.lerobot import export_lerobot

    meta = DemoDataset(state_dataset).meta
    env = envs.make_env(TASK, modalities=())
    inner = env.base_env._env.unwrapped
    assert (inner.frame_skip, inner.model.opt.timestep) == (5, 0.0025)  # MetaWorld: 1 / (5 x 2.5 ms)
    env.close()
    assert meta["control_hz"] == 80.0
    spec = TaskSpec.from_dict(meta["task_spec"])
    assert spec.name == TASK and spec.simulated and spec.control_hz == 80.0 and spec.episode_len == 200
    assert spec.agent_pos_xyz == (0, 3, 6) and spec.hand_xyz == 0 and spec.success_mode == "any"
    assert spec.action_low == (-1.0,) * 4 and spec.action_high == (1.0,) * 4
    assert spec.crop == envs.point_cloud_crop(TASK) and spec.cameras["point_cloud"] == "corner2"
    lr = export_lerobot(state_dataset, tmp_path / "lr")  # no fps given: the recorded control rate
    info = json.loads((lr / "meta/info.json").read_text())
    assert info["fps"] == 80
    import pyarrow.parquet as pq

    stamps = pq.read_table(lr / "data/chunk-000/file-000.parquet").column("timestamp").to_pylist()
    assert stamps[1] == pytest.approx(1 / 80)


def test_a_dataset_and_a_checkpoint_from_before_task_specs_get_one_from_their_task(tiny_dataset, tiny_checkpoint,
                                                                                  tmp_path):
    import colaflow
    from colaflow.runtime.action_clip import ActionClip
    from colaflow.training.config_schema import compose_method_config
    from colaflow.training.setup import build_run

    old = tmp_path / "old_data"
    shutil.copytree(tiny_dataset, old)
    meta = json.loads((old / "meta.json").read_text())
    recorded = meta.pop("task_spec")
    del meta["control_hz"]
    (old / "meta.json").write_text(json.dumps(meta))
    cfg = compose_method_config("colaflow_nowrist", ROOT / "recipes/configs")
    with pytest.raises(DatasetError, match="records no task spec"):
        build_run(cfg, old, n_obs_steps=2)
    filled = envs.fill_task_spec(meta)  # what the recipe does, once, by task name
    assert filled.to_dict() == recorded
    run = build_run(cfg, old, n_obs_steps=2, task_spec=filled)
    assert run.method.shape_meta.hand_xyz == 0 and run.meta["task_spec"] == recorded
    assert run.meta["action_spec"] == {"low": [-1.0] * 4, "high": [1.0] * 4}

    ckpt = tmp_path / "old_ckpt"
    shutil.copytree(tiny_checkpoint, ckpt)
    cmeta = json.loads((ckpt / "meta.json").read_text())
    assert cmeta["task_spec"]["name"] == TASK and cmeta["action_spec"] == {"low": [-1.0] * 4, "high": [1.0] * 4}
    del cmeta["task_spec"], cmeta["action_spec"]
    (ckpt / "meta.json").write_text(json.dumps(cmeta))
    with pytest.raises(CheckpointError, match="records no action bounds"):
        colaflow.load_policy(ckpt)
    wide = TaskSpec(name=TASK, action_low=(-2.0,) * 4, action_high=(2.0,) * 4)
    (clip,) = [m for m in colaflow.load_policy(ckpt, task_spec=wide).modules() if isinstance(m, ActionClip)]
    assert clip.low.tolist() == [-2.0] * 4 and clip.high.tolist() == [2.0] * 4


def _config(**changes):
    from omegaconf import OmegaConf

    root = OmegaConf.to_container(OmegaConf.load(ROOT / "recipes/configs/colaflow_offline.yaml"))
    root.pop("defaults"), root.pop("hydra")
    root.update(method={"id": "colaflow_nowrist", "variant_of": "colaflow"}, out="outputs/x")
    for dotted, value in changes.items():
        node = root
        *parents, leaf = dotted.split(".")
        for p in parents:
            node = node[p]
        node[leaf] = value
    return root


def test_a_run_without_a_simulator_is_checked_for_what_held_out_scoring_needs():
    from colaflow.training.run_config import check_task, validate_run_config

    spec = TaskSpec(name="pick the cube", action_low=(-1.0,), action_high=(1.0,))
    validate_run_config(_config(task="pick the cube", **{"eval.episodes": 0}), spec)
    validate_run_config(_config(task="pick the cube"), spec)  # eval.episodes is not played
    with pytest.raises(ConfigError, match="eval.episodes=0 must be an integer >= 1"):  # a simulated task plays them
        validate_run_config(_config(**{"eval.episodes": 0}), envs.task_spec(TASK))
    with pytest.raises(ConfigError, match="train.curve.episodes=2: task 'pick the cube' has no simulator"):
        validate_run_config(_config(task="pick the cube", **{"train.curve.episodes": 2}), spec)
    with pytest.raises(ConfigError, match="data.val_fraction=0.0: task 'pick the cube' has no simulator"):
        validate_run_config(_config(task="pick the cube", **{"data.val_fraction": 0.0}), spec)
    with pytest.raises(ConfigError, match="neither a simulated task nor the task of data.dir's dataset"):
        validate_run_config(_config(task="pick the ball"), spec)
    for bad in ("../x", "a/../b", "/abs", "a//b", " lead", "tab\there"):
        with pytest.raises(ConfigError, match="is not a task name"):
            check_task(bad)
    assert check_task("lerobot/pusht") == "lerobot/pusht"


def _lerobot_written(project_dataset: Path, out: Path) -> Path:
    """A LeRobot v3 dataset of a task that no simulator here knows, as LeRobot itself writes one: this project's
    exporter (checked bit-exact against LeRobot's reader), without the ``colaflow`` entry LeRobot never writes."""
    from colaflow.data.lerobot import export_lerobot

    lr = export_lerobot(project_dataset, out, task="pick the cube", lossless=False)
    info = json.loads((lr / "meta/info.json").read_text())
    del info["colaflow"]
    (lr / "meta/info.json").write_text(json.dumps(info))
    return lr


def test_a_lerobot_dataset_without_a_simulator_trains_scores_held_out_loads_and_exports(tiny_dataset, tmp_path):
    import colaflow
    from colaflow.data.lerobot import import_lerobot
    from colaflow.export import export_checkpoint
    from colaflow.io.checkpoint import load_checkpoint

    data = import_lerobot(_lerobot_written(tiny_dataset, tmp_path / "lr"), tmp_path / "imported")
    meta = DemoDataset(data).meta
    actions = DemoDataset(data).frames.get(keys.ACTION)
    spec = TaskSpec.from_dict(meta["task_spec"])
    assert meta["task"] == "pick the cube" and not spec.simulated and spec.control_hz == 80.0
    assert list(spec.action_low) == actions.min(0).values.tolist() and list(spec.action_high) == actions.max(0).values.tolist()
    assert spec.cameras == {"wrist_image": "observation.images.wrist", "pixels": "observation.images.global"}

    out = tmp_path / "run"
    tiny = [f"++method.{k}={v}" for k, v in TINY_COLAFLOW.items() if k not in ("id", "variant_of")]
    cmd = [sys.executable, "recipes/colaflow_offline.py", f"data.dir={data}", f"out={out}", "train.steps.latent=2",
           "train.steps.flow=2", "train.batch_size=4", "eval.progress=false", "logger=none", *tiny]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "PYTHONPATH": str(ROOT), "MUJOCO_GL": "egl"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "held-out chunk MSE" in proc.stdout and "no simulator" in proc.stdout
    doc = json.loads((out / "results.json").read_text())
    _, val_eps = split_episodes(3, 0.1, seed=0)
    assert doc["evaluation"] == "heldout" and doc["task"] == "pick the cube" and doc["config"]["task"] == "pick the cube"
    assert doc["config"]["data"]["episodes"] == 3 and doc["heldout"]["episodes"] == val_eps
    assert doc["heldout"]["plots"] == [f"heldout_actions_ep{val_eps[0]}.png"]
    assert (out / doc["heldout"]["plots"][0]).stat().st_size > 0
    ckpt = out / "checkpoint"
    assert json.loads((ckpt / "meta.json").read_text())["task_spec"] == meta["task_spec"]

    # the reported chunk error, recomputed: the seeded chunk of every held-out window against the demonstration
    method = load_checkpoint(ckpt)[0]
    windows = WindowIndex(DemoDataset(data).frames, list(method.obs_keys), 2, 16, episodes=val_eps)
    batch = windows.get(torch.arange(len(windows)))
    with torch.no_grad():
        chunk = method.chunk_policy(seed=0)(batch.select(*method.obs_keys)).get(keys.ACTION_CHUNK)
    low, high = torch.tensor(spec.action_low), torch.tensor(spec.action_high)
    err = (chunk.clamp(low, high) - batch.get(keys.ACTION_CHUNK)).square()[~batch.get(keys.ACTION_IS_PAD)].mean()
    assert doc["aggregated"]["n_windows"] == len(windows) == meta["episode_lengths"][val_eps[0]]
    assert doc["aggregated"]["chunk_mse"] == pytest.approx(float(err), rel=1e-5) and float(err) > 0

    policy = colaflow.load_policy(ckpt, seed=0)  # no env: the bounds are the dataset's
    td = DemoDataset(data).frames[:1].select(keys.AGENT_POS, keys.POINT_CLOUD).to_tensordict()
    td = td.apply(lambda v: torch.cat([v, v]).unsqueeze(0))[0]  # one observation with its 2-step history
    td.set("is_init", torch.tensor([True]))
    a = policy(td.clone()).get(keys.ACTION)
    assert a.shape == (4,) and ((a >= low) & (a <= high)).all()
    exported = export_checkpoint(ckpt, tmp_path / "exported")
    pj = json.loads((exported / "policy.json").read_text())
    assert pj["task"] == "pick the cube" and pj["check_max_abs_diff"] <= 1e-5 and (exported / "policy.pt2").exists()
