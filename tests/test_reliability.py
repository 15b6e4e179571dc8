"""Nothing lost, nothing silently wrong (docs/reliability.md): every promise checked on real files,
real datasets and checkpoints, and real recipe processes where a race, a lock or an exit is involved."""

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
from conftest import load_script
from tensordict import TensorDict

import envs
from colaflow import keys
from colaflow.data.dataset import DatasetError, DemoDataset, DemoWriter
from colaflow.errors import ConfigError, RunFolderError

ROOT = Path(__file__).resolve().parents[1]
TINY_METHOD = ["method.latent_dim=4", "method.enc_embed_dim=8", "method.enc_hidden_dim=8",
               "method.dec_hidden_dim=16", "method.local_dim=16", "method.center_dim=8", "method.pcd_channels=8",
               "method.pcd_blocks=1", "method.n_groups=8", "method.group_size=8", "method.vel_hidden_dim=16",
               "method.vel_blocks=1", "method.time_dim=8"]


def main_overrides(out: Path, data: Path, *extra: str) -> list[str]:
    """The main job at toy size: tiny CoLA-Flow, 2 steps per stage, one 10-step evaluation episode."""
    return [f"out={out}", f"data.dir={data}", "data.episodes=3", "train.steps.latent=2", "train.steps.flow=2",
            "train.batch_size=4", "train.checkpoint_every=1", "eval.episodes=1", "eval.num_envs=1",
            "eval.latency_calls=2", "eval.progress=false", "env.episode_len=10", *TINY_METHOD, *extra]


def main_cfg(out: Path, data: Path, *extra: str):
    from colaflow.training.config_schema import compose

    return compose("colaflow_offline", main_overrides(out, data, *extra), ROOT / "recipes" / "configs")


def recipe(script: str, *args: str, cwd: Path = ROOT, env: dict | None = None, **kw) -> subprocess.Popen:
    """A recipe as a real process, importing this checkout's colaflow."""
    full_env = {**os.environ, "PYTHONPATH": str(ROOT), "MUJOCO_GL": "egl"}
    full_env.pop("HYDRA_FULL_ERROR", None)
    full_env.update(env or {})
    return subprocess.Popen([sys.executable, str(ROOT / "recipes" / script), *args], cwd=cwd, env=full_env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


# --- 1. collection never overwrites an episode --------------------------------------------------
def _episodes(dataset: Path) -> list[TensorDict]:
    frames = DemoDataset(dataset).frames.to_tensordict()
    ep = frames.get(keys.EPISODE)
    return [frames[ep == e].exclude(keys.EPISODE) for e in torch.unique(ep)]


def test_collection_after_a_deleted_episode_never_overwrites_one(state_dataset, tmp_path):
    eps = _episodes(state_dataset)  # 4 real expert episodes
    root = tmp_path / "demo"
    w = DemoWriter(root, task="metaworld/door-open-v3", target_episodes=4)
    for i in range(3):
        w.add_episode(eps[i], attempt=i, seed=100 + i)
    shutil.rmtree(root / "episodes" / "ep_000001")  # a user deletes one episode of the unfinished dataset
    w = DemoWriter(root, task="metaworld/door-open-v3", target_episodes=4)  # the rerun resumes
    assert w.n_episodes == 2
    w.add_episode(eps[1], attempt=3, seed=103)
    assert w.n_episodes == 3, "the new episode overwrote an accepted one"
    w.add_episode(eps[3], attempt=4, seed=104)
    assert w.complete and sorted(p.name for p in (root / "episodes").iterdir()) == [
        "ep_000000", "ep_000002", "ep_000003", "ep_000004"]
    w.finalize()
    ds = DemoDataset(root)
    assert ds.meta["episode_seeds"] == [100, 102, 103, 104]
    assert torch.equal(torch.unique(ds.episode_ids()), torch.arange(4))  # ids are contiguous again
    want = torch.cat([eps[i].get(keys.ACTION) for i in (0, 2, 1, 3)])
    assert torch.equal(ds.frames.get(keys.ACTION), want)


# --- 2. a damaged dataset is refused, read-only -------------------------------------------------
def test_damaged_dataset_is_refused_naming_the_file_and_left_unchanged(state_dataset, tmp_path):
    trunc = tmp_path / "trunc"
    shutil.copytree(state_dataset, trunc)
    action = trunc / "data" / "td" / "action.memmap"
    with action.open("r+b") as f:
        f.truncate(1000)
    with pytest.raises(DatasetError, match="action.memmap holds 1000 bytes"):
        DemoDataset(trunc)
    assert action.stat().st_size == 1000  # not re-extended
    flipped = tmp_path / "flipped"
    shutil.copytree(state_dataset, flipped)
    pos = flipped / "data" / "td" / "agent_pos.memmap"
    raw = bytearray(pos.read_bytes())
    raw[100] ^= 0xFF
    pos.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match="agent_pos.memmap does not match its checksum"):
        DemoDataset(flipped)
    # an older dataset without the per-file checksums: the fingerprint still catches it
    meta = json.loads((flipped / "meta.json").read_text())
    del meta["files"]
    (flipped / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="does not match the fingerprint"):
        DemoDataset(flipped)
    # a healthy dataset opens read-only: writes stay in memory, the file keeps its bytes
    before = (state_dataset / "data" / "td" / "action.memmap").read_bytes()
    ds = DemoDataset(state_dataset)
    ds.frames.get(keys.ACTION)[0] += 5.0
    assert (state_dataset / "data" / "td" / "action.memmap").read_bytes() == before


# --- 3. the main job refuses a dataset of another run -------------------------------------------
def test_main_job_refuses_a_dataset_of_another_task_count_or_modality(tiny_dataset, state_dataset, tmp_path):
    run = load_script("recipes/colaflow_offline.py").run

    out = tmp_path / "run"
    with pytest.raises(DatasetError, match="demonstrations of 'metaworld/door-open-v3', but task='metaworld/reach-v3'"):
        run(main_cfg(out, tiny_dataset, "task=metaworld/reach-v3"))
    with pytest.raises(DatasetError, match="holds 3 episodes, but data.episodes=5"):
        run(main_cfg(out, tiny_dataset, "data.episodes=5"))
    with pytest.raises(ConfigError, match="data.episodes=-3 must be an integer >= 1"):
        run(main_cfg(out, tiny_dataset, "data.episodes=-3"))
    with pytest.raises(DatasetError, match=r"has no \['point_cloud'\]"):
        run(main_cfg(out, state_dataset, "data.episodes=4"))
    assert not (out / "checkpoint").exists()


# --- 4. resume compares the run config and the dataset ------------------------------------------
def test_rerun_with_other_settings_is_refused_naming_the_keys(tiny_dataset, tmp_path):
    run = load_script("recipes/colaflow_offline.py").run

    out = tmp_path / "run"
    first = run(main_cfg(out, tiny_dataset))
    assert (out / "results.json").exists() and first["n_episodes"] == 1
    stamp = (out / "checkpoint" / "model.safetensors").stat().st_mtime_ns
    with pytest.raises(Exception, match=r"train.batch_size: 4 -> 3.*start fresh") as err:
        run(main_cfg(out, tiny_dataset, "train.batch_size=3"))
    assert type(err.value).__name__ == "ResumeError"
    with pytest.raises(Exception, match="stage 'flow' finished with 2 steps, the run asks for 5"):
        run(main_cfg(out, tiny_dataset, "train.steps.flow=5"))
    assert (out / "checkpoint" / "model.safetensors").stat().st_mtime_ns == stamp  # nothing retrained


def test_resume_with_a_grown_budget_trains_on_and_equals_an_uninterrupted_run(tiny_dataset, tmp_path):
    from conftest import TASK, TINY_COLAFLOW

    from colaflow.data.windows import WindowIndex, apply_frame_transforms, minmax_stats
    from colaflow.modules.normalizer import MinMaxNormalizer
    from colaflow.policies.base import ShapeMeta
    from colaflow.policies.registry import build_method
    from colaflow.training.resume import ResumeError, check_resume
    from colaflow.training.trainer import TrainConfig, TrainingInterrupted, fit

    frames = DemoDataset(tiny_dataset).frames
    fp = DemoDataset(tiny_dataset).meta["fingerprint"]

    def setup():
        torch.manual_seed(0)
        norm = MinMaxNormalizer(minmax_stats(frames, [keys.AGENT_POS, keys.ACTION, keys.POINT_CLOUD]))
        m = build_method(TINY_COLAFLOW, ShapeMeta(action_dim=4, agent_pos_dim=9, n_obs_steps=2), norm)
        f, extra = apply_frame_transforms(frames, m.frame_transforms())
        return m, WindowIndex(f, list(m.obs_keys) + extra, 2, 16)

    def run_cfg(flow_steps):
        return {"task": TASK, "method": TINY_COLAFLOW, "seed": 0, "env": {"n_obs_steps": 2},
                "train": {"steps": {"latent": 2, "flow": flow_steps}, "batch_size": 4}}

    def steps_of(train):
        return dict(train["steps"])

    meta = {"modalities": ["point_cloud"], "dataset_fingerprint": fp}
    ckpt = tmp_path / "resumed" / "checkpoint"
    m, w = setup()
    with pytest.raises(TrainingInterrupted):
        fit(m, w, TrainConfig(steps={"latent": 2, "flow": 3}, batch_size=4), ckpt, run_cfg(3), meta,
            progress=False, stop_after=3)
    note = check_resume(ckpt, run_cfg(5), fp, steps_of)
    assert "stage 'flow' step 1" in note and "budget 3 -> 5 steps" in note
    with pytest.raises(ResumeError, match="dataset fingerprint"):
        check_resume(ckpt, run_cfg(5), "0" * 16, steps_of)
    m, w = setup()
    fit(m, w, TrainConfig(steps={"latent": 2, "flow": 5}, batch_size=4), ckpt, run_cfg(5), meta, progress=False)
    m2, w2 = setup()
    fit(m2, w2, TrainConfig(steps={"latent": 2, "flow": 5}, batch_size=4), tmp_path / "straight", run_cfg(5), meta,
        progress=False)
    for (k, a), b in zip(m.state_dict().items(), m2.state_dict().values(), strict=True):
        assert torch.equal(a, b), k


# --- 5. one writer per run folder; foreign files are refused ------------------------------------
def test_second_run_on_the_same_out_fails_at_once_naming_the_holder(tiny_dataset, tmp_path):
    from colaflow.training.run_folder import LOCK, RunFolderLock

    out = tmp_path / "run"
    holder = recipe("colaflow_offline.py", *main_overrides(out, tiny_dataset, "train.steps.latent=100000",
                                                          "train.checkpoint_every=100000"))
    try:
        deadline = time.time() + 600
        while time.time() < deadline and holder.poll() is None:
            if (out / LOCK).exists() and (out / LOCK).read_text().strip() == str(holder.pid):
                break
            time.sleep(0.2)
        assert holder.poll() is None, holder.communicate()
        second = recipe("colaflow_offline.py", *main_overrides(out, tiny_dataset, "train.steps.latent=100000"))
        stdout, err = second.communicate(timeout=600)
        assert second.returncode == 2, err
        assert f"is in use by another run (pid {holder.pid})" in err and len(err.strip().splitlines()) == 1, err
        assert stdout == ""  # it stopped before any work: no dataset read, no training output
        assert holder.poll() is None and (out / LOCK).read_text().strip() == str(holder.pid)  # holder undisturbed
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait()
    with RunFolderLock(out):  # a killed holder leaves no stale lock
        assert (out / LOCK).read_text().strip() == str(os.getpid())


def test_out_with_foreign_files_is_refused_and_left_alone(tiny_dataset, tmp_path):
    run = load_script("recipes/colaflow_offline.py").run

    out = tmp_path / "mine"
    out.mkdir()
    (out / "results.json").write_text('{"my": "own results"}')
    with pytest.raises(RunFolderError, match=r"holds files colaflow did not write \(results.json\)"):
        run(main_cfg(out, tiny_dataset))
    assert sorted(p.name for p in out.iterdir()) == ["results.json"]
    assert (out / "results.json").read_text() == '{"my": "own results"}'


# --- 6, 8, 10. settings checked first; one line per user error ----------------------------------
def test_a_task_name_that_is_a_path_leaves_nothing_behind(tmp_path):
    cwd = tmp_path / "a" / "b" / "c" / "d" / "e"
    cwd.mkdir(parents=True)
    proc = recipe("colaflow_offline.py", "task=../../../../x", cwd=cwd)
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 2, err
    assert err.strip().splitlines() == [err.strip()] and "task='../../../../x'" in err and "Traceback" not in err
    made = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*"))
    assert made == ["a", "a/b", "a/b/c", "a/b/c/d", "a/b/c/d/e"], made


def test_bad_settings_stop_the_main_job_before_any_work(tiny_dataset, tmp_path):
    run = load_script("recipes/colaflow_offline.py").run

    out = tmp_path / "run"
    for bad, msg in [("eval.episodes=0", "eval.episodes=0 must be an integer >= 1"),
                     ("eval.video_episodes=3", "exceeds eval.episodes=1"),
                     ("data.val_fraction=1.5", "data.val_fraction=1.5"),
                     ("train.lr=-1", "train.lr=-1"),
                     ("method.variant_of=nosuch", "unknown method 'nosuch'"),
                     ("threads=0", "threads=0")]:
        with pytest.raises(ConfigError, match=msg):
            run(main_cfg(out, tiny_dataset, bad))
        assert not out.exists(), bad


def test_user_errors_print_one_line_and_bugs_keep_tracebacks(tmp_path):
    proc = recipe("colaflow_offline.py", f"out={tmp_path / 'r'}", "eval.episodes=0")
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 2
    assert err.strip().splitlines() == [
        "error: eval.episodes=0 must be an integer >= 1: an evaluation needs at least one episode"], err
    proc = recipe("evaluate.py", f"checkpoint={tmp_path / 'none'}")
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 2 and len(err.strip().splitlines()) == 1 and "not a colaflow checkpoint" in err, err
    proc = recipe("colaflow_offline.py", f"out={tmp_path / 'r'}", "eval.episodes=0", env={"HYDRA_FULL_ERROR": "1"})
    _, err = proc.communicate(timeout=600)
    assert proc.returncode != 0 and "Traceback" in err and "ConfigError" in err


# --- 7. actions inside the action spec ----------------------------------------------------------
def _wide_checkpoint(tiny_checkpoint: Path, out: Path) -> Path:
    """The tiny checkpoint with its action range stretched x4, so its raw actions leave [-1, 1]."""
    from colaflow.io.checkpoint import load_checkpoint, read_config, save_checkpoint

    method, cfg, meta = load_checkpoint(tiny_checkpoint)
    lo, hi = method.normalizer.stats(keys.ACTION)
    method.normalizer.set_stats(keys.ACTION, 4 * lo - 1, 4 * hi + 1)
    keep = {k: v for k, v in meta.items() if k in ("modalities", "progress")}
    keep["action_spec"] = {"low": [-1.0] * 4, "high": [1.0] * 4}
    return save_checkpoint(out, method, read_config(tiny_checkpoint), keep)


def test_loaded_policy_keeps_actions_inside_the_spec_and_eval_reports_clipping(tiny_checkpoint, tmp_path):
    from torchrl.collectors import Collector
    from torchrl.envs import SerialEnv

    import colaflow
    import envs
    from colaflow.eval.config import EvalConfig
    from colaflow.eval.recipe import evaluate_checkpoint
    from colaflow.io.checkpoint import load_checkpoint

    ckpt = _wide_checkpoint(tiny_checkpoint, tmp_path / "wide" / "checkpoint")
    kwargs = colaflow.policy_env_kwargs(ckpt)
    env = SerialEnv(2, lambda: envs.make_env(**kwargs, episode_len=12))
    policy = colaflow.load_policy(ckpt)  # no env: the bounds come from the checkpoint's meta.json
    collector = Collector(env, policy, frames_per_batch=24, total_frames=24)
    batch = next(iter(collector))
    collector.shutdown()
    method = load_checkpoint(ckpt)[0]
    raw = method.predict_chunk(batch[:, 0].select(*method.obs_keys))  # the same observations, unclipped
    assert raw.abs().max() > 1.0, "the test checkpoint must predict actions outside the box"
    a = batch.get(keys.ACTION)
    assert a.min() >= -1.0 and a.max() <= 1.0
    doc = evaluate_checkpoint(ckpt, EvalConfig(episodes=1, latency_calls=2, progress=False, plots=False),
                              simulator=envs, out_dir=tmp_path / "eval", env_overrides={"episode_len": 10}, verbose=False)
    ep = doc["per_episode"][0]
    assert ep["counted_actions"] == 16  # 2 chunks x the 8 executed actions
    assert 0 < ep["clipped_actions"] <= 16
    assert doc["aggregated"]["action_clip_fraction"] == pytest.approx(ep["clipped_actions"] / 16)


# --- 9, 11, 12. checkpoint reading --------------------------------------------------------------
def test_damaged_or_mismatched_checkpoint_files_are_checkpoint_errors(tiny_checkpoint, tmp_path):
    import colaflow
    import envs
    from colaflow.io.checkpoint import CheckpointError, load_checkpoint

    def copy(name):
        dst = tmp_path / name / "checkpoint"
        shutil.copytree(tiny_checkpoint, dst)
        return dst

    short = copy("short")
    (short / "model.safetensors").write_bytes((tiny_checkpoint / "model.safetensors").read_bytes()[:300])
    with pytest.raises(CheckpointError, match=r"short/checkpoint/model.safetensors is not a readable safetensors"):
        load_checkpoint(short)
    noise = copy("noise")
    (noise / "model.safetensors").write_bytes(os.urandom(4096))
    with pytest.raises(CheckpointError, match=r"noise/checkpoint/model.safetensors is not a readable safetensors"):
        load_checkpoint(noise)
    edited = copy("edited")
    meta = json.loads((edited / "meta.json").read_text())
    meta["shape_meta"]["action_dim"] = 7
    (edited / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="model.safetensors does not fit the method that meta.json describes"):
        load_checkpoint(edited)
    env = envs.make_env("metaworld/door-open-v3", modalities=(), episode_len=5)
    with pytest.raises(CheckpointError, match="7-dim actions but the env takes 4"):
        colaflow.load_policy(edited, env=env)
    env.close()


def test_reading_a_checkpoint_changes_nothing_and_the_writer_recovers(tiny_checkpoint, tmp_path):
    from colaflow.io.checkpoint import load_checkpoint, read_config, read_meta, save_checkpoint
    from colaflow.training.train_state import load_train_state

    ckpt = tmp_path / "run" / "checkpoint"
    old = tmp_path / "run" / "checkpoint.old"
    shutil.copytree(tiny_checkpoint, old)  # a write interrupted between its two renames
    listing = sorted(p.name for p in (tmp_path / "run").iterdir())
    assert read_meta(ckpt)["method"] == "colaflow_nowrist"
    method, cfg, meta = load_checkpoint(ckpt)
    assert load_train_state(ckpt) is not None
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == listing == ["checkpoint.old"]
    save_checkpoint(ckpt, method, read_config(ckpt), {"modalities": meta["modalities"]})  # the writer recovers
    assert ckpt.exists() and not old.exists()


def test_checkpoint_config_refers_to_its_own_keys_and_never_reads_the_environment(tiny_checkpoint, tmp_path,
                                                                                   monkeypatch):
    from colaflow.eval.config import EvalConfig
    from colaflow.eval.recipe import evaluate_checkpoint
    from colaflow.io.checkpoint import CheckpointError

    ckpt = tmp_path / "run" / "checkpoint"
    shutil.copytree(tiny_checkpoint, ckpt)
    text = (ckpt / "config.yaml").read_text()
    assert "\nseed: 0\n" in text
    (ckpt / "config.yaml").write_text(text.replace("\nseed: 0\n", "\nseed: 0\nnote: seed ${seed} of ${task}\n"))
    doc = evaluate_checkpoint(ckpt, EvalConfig(episodes=1, latency_calls=2, progress=False, plots=False),
                              simulator=envs, out_dir=tmp_path / "eval", env_overrides={"episode_len": 5}, verbose=False)
    written = (tmp_path / "eval" / "results.json").read_text()
    assert "${" not in written and doc["config"]["note"] == "seed 0 of metaworld/door-open-v3"
    # a resolver that reads the environment is refused, even with the variable set: nothing is copied or written
    monkeypatch.setenv("COLAFLOW_TEST_TOKEN", "secret-value")
    (ckpt / "config.yaml").write_text(text.replace("\nseed: 0\n", "\nseed: 0\nnote: ${oc.env:COLAFLOW_TEST_TOKEN}\n"))
    with pytest.raises(CheckpointError, match=r"note='\$\{oc.env:COLAFLOW_TEST_TOKEN\}' calls the resolver 'oc.env'"):
        evaluate_checkpoint(ckpt, EvalConfig(episodes=1, progress=False), simulator=envs, out_dir=tmp_path / "eval2", verbose=False)
    assert not (tmp_path / "eval2").exists()
    (ckpt / "config.yaml").write_text(text.replace("\nseed: 0\n", "\nseed: ${nosuch}\n"))
    with pytest.raises(CheckpointError, match="config.yaml cannot be read or resolved"):
        evaluate_checkpoint(ckpt, EvalConfig(episodes=1, progress=False), simulator=envs, out_dir=tmp_path / "eval3", verbose=False)


# --- 13. each final loss is logged once ---------------------------------------------------------
def test_each_stage_final_loss_is_logged_once(tiny_dataset, tmp_path):
    from conftest import TASK, TINY_COLAFLOW
    from torchrl.record.loggers.csv import CSVLogger

    from colaflow.data.windows import WindowIndex, apply_frame_transforms, minmax_stats
    from colaflow.modules.normalizer import MinMaxNormalizer
    from colaflow.policies.base import ShapeMeta
    from colaflow.policies.registry import build_method
    from colaflow.training.trainer import TrainConfig, fit

    frames = DemoDataset(tiny_dataset).frames
    m = build_method(TINY_COLAFLOW, ShapeMeta(action_dim=4, agent_pos_dim=9, n_obs_steps=2),
                     MinMaxNormalizer(minmax_stats(frames, [keys.AGENT_POS, keys.ACTION, keys.POINT_CLOUD])))
    f, extra = apply_frame_transforms(frames, m.frame_transforms())
    logger = CSVLogger(exp_name="train", log_dir=str(tmp_path / "logs"))
    fit(m, WindowIndex(f, list(m.obs_keys) + extra, 2, 16), TrainConfig(steps={"latent": 3, "flow": 3}, batch_size=4,
        log_every=2), tmp_path / "ckpt", {"task": TASK, "method": TINY_COLAFLOW, "seed": 0}, {}, logger=logger,
        progress=False)
    files = sorted((tmp_path / "logs" / "train" / "scalars").rglob("*.csv"))
    assert any("loss" in p.name for p in files)
    for p in files:
        steps = [line.split(",")[0] for line in p.read_text().splitlines() if line]
        assert len(steps) == len(set(steps)), f"{p.name} logs a step twice: {steps}"
    loss = (tmp_path / "logs" / "train" / "scalars" / "latent").glob("loss*.csv")
    assert [line.split(",")[0] for line in next(loss).read_text().splitlines()] == ["2", "3"]
