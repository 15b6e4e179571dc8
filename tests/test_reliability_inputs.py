"""Faults just outside the promises of docs/reliability.md, on real files and processes: code hidden in a
dataset or an exported program, a half-imported LeRobot folder, NaN settings and NaN predictions, wrong
camera files, another task, environment variables in a checkpoint, a robot that fails, an older dataset
layout, another thread count, what a killed run leaves, and a read-only or full disk."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import TASK, load_script
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from colaflow import keys
from colaflow.data.dataset import DatasetError, DemoDataset, DemoWriter, file_manifest
from colaflow.errors import ConfigError
from colaflow.training.config_schema import check_command_line

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent


class RunsCommand:
    """Unpickling this runs ``touch <marker>``: the payload a hostile file would carry."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def recipe(script: str, *args: str, cwd: Path = ROOT, env: dict | None = None, prefix: tuple[str, ...] = ()):
    """A recipe as a real process (this checkout's colaflow and the tests folder importable), run to its end."""
    full = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{TESTS}", "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    full.pop("HYDRA_FULL_ERROR", None)
    full.update(env or {})
    return subprocess.run([*prefix, sys.executable, str(ROOT / "recipes" / script), *args], cwd=cwd, env=full,
                          capture_output=True, text=True, timeout=600)


def one_line(proc: subprocess.CompletedProcess, *, after_progress: bool = False) -> str:
    """The single stderr line of a recipe that refused its input (exit 2), checked to be one line; with
    ``after_progress`` the training progress bars may come before it (the error is the last line)."""
    err = proc.stderr.strip()
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-3000:])
    assert "Traceback" not in err, err
    if after_progress:
        lines = [line for line in err.replace("\r", "\n").splitlines() if "error: " in line]
        assert len(lines) == 1, err
        return lines[0][lines[0].index("error: "):]
    assert len(err.splitlines()) == 1 and err.startswith("error: "), err
    return err


# --- 1. nothing runs code from a file ------------------------------------------------------------
def _with_pickled_field(td_dir: Path, marker: Path) -> None:
    """Rewrite the memmap folder ``td_dir`` with an extra non-tensor field that runs a command when unpickled."""
    td = TensorDict.load_memmap(td_dir, allow_pickle=False).to_tensordict()
    td.set_non_tensor("note", RunsCommand(marker))
    shutil.rmtree(td_dir)
    td.memmap(td_dir)


def test_a_pickled_field_in_a_dataset_is_refused_and_runs_nothing(state_dataset, tmp_path):
    marker = tmp_path / "RAN"
    ds = tmp_path / "exploit"
    shutil.copytree(state_dataset, ds)
    _with_pickled_field(ds / "data" / "td", marker)
    meta = json.loads((ds / "meta.json").read_text())
    meta["files"] = file_manifest(ds / "data")  # a valid file list: checksums match the hostile folder
    (ds / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="holds a pickled field, which could run code"):
        DemoDataset(ds)
    assert not marker.exists(), "loading the dataset ran the command"
    # an unfinished dataset whose episode folder carries the payload: finalize refuses it too
    eps = DemoDataset(state_dataset).frames.to_tensordict()
    w = DemoWriter(tmp_path / "unfinished", task=TASK, target_episodes=1)
    w.add_episode(eps[eps.get(keys.EPISODE) == 0].exclude(keys.EPISODE), attempt=0, seed=0)
    _with_pickled_field(tmp_path / "unfinished" / "episodes" / "ep_000000" / "td", marker)
    with pytest.raises(DatasetError, match="holds a pickled field"):
        w.finalize()
    assert not marker.exists() and not (tmp_path / "unfinished" / "meta.json").exists()


def test_an_exported_program_that_would_unpickle_or_run_code_is_refused(tiny_checkpoint, tmp_path):
    import io
    import zipfile

    from colaflow.deployable import UnsafeProgramError, load_exported
    from colaflow.export import export_checkpoint

    good = export_checkpoint(tiny_checkpoint, tmp_path / "exported")
    assert load_exported(good).action_dim == 4  # a program colaflow.export wrote loads

    def hostile(name: str, edit) -> Path:
        """A copy of the export with one record of policy.pt2 replaced by ``edit(bytes)``."""
        folder = tmp_path / name
        folder.mkdir()
        shutil.copy(good / "policy.json", folder)
        with zipfile.ZipFile(good / "policy.pt2") as zin, zipfile.ZipFile(folder / "policy.pt2", "w") as zout:
            for info in zin.infolist():
                data = zin.read(info.filename)
                zout.writestr(info.filename, edit(info.filename, data))
        return folder

    marker = tmp_path / "RAN"
    payload = io.BytesIO()
    torch.save(RunsCommand(marker), payload)  # torch.export.load retries this without weights_only
    inputs = hostile("inputs", lambda n, d: payload.getvalue() if n.endswith("sample_inputs/model.pt") else d)
    with pytest.raises(UnsafeProgramError, match="sample_inputs/model.pt needs unrestricted unpickling"):
        load_exported(inputs)
    assert not marker.exists(), "loading the exported program ran the command"

    def guards(n: str, d: bytes) -> bytes:
        if not n.endswith("models/model.json"):
            return d
        doc = json.loads(d)
        doc["guards_code"] = [f"__import__('os').system('touch {marker}') == 0"]
        return json.dumps(doc).encode()

    with pytest.raises(UnsafeProgramError, match="guards_code"):
        load_exported(hostile("guards", guards))

    def shape(n: str, d: bytes) -> bytes:  # sympy.sympify evaluates a symbolic size with eval
        if not n.endswith("models/model.json"):
            return d
        text = d.decode()
        start = text.index('"expr_str": "') + len('"expr_str": "')
        return (text[:start] + f"__import__('os').system('touch {marker}')" + text[text.index('"', start):]).encode()

    with pytest.raises(UnsafeProgramError, match="shape expression"):
        load_exported(hostile("shape", shape))
    extra = hostile("aoti", lambda n, d: d)
    with zipfile.ZipFile(extra / "policy.pt2", "a") as z:
        z.writestr("policy/data/aotinductor/model/model.so", b"\x7fELF")
    with pytest.raises(UnsafeProgramError, match="data/aotinductor/model/model.so"):
        load_exported(extra)
    assert not marker.exists()
    # a checkpoint is read with safetensors only: a torch.save pickle in its place is refused, never unpickled
    from colaflow.io.checkpoint import CheckpointError, load_checkpoint

    ckpt = tmp_path / "pickled" / "checkpoint"
    shutil.copytree(tiny_checkpoint, ckpt)
    (ckpt / "model.safetensors").write_bytes(payload.getvalue())
    with pytest.raises(CheckpointError, match="model.safetensors is not a readable safetensors file"):
        load_checkpoint(ckpt)
    assert not marker.exists()


def test_an_exported_archive_is_vouched_for_record_by_record_whatever_the_torch_version(tmp_path):
    """Crafted ``.pt2`` archives that torch 2.14's loader happens not to unpickle, but another layout or loader
    would: a weight entry without ``use_pickle`` (a loader defaulting to pickle), a tensor record no config names
    (a loader reading weights from disk ``torch.load``s it), a pickle stream in a text record, another archive
    version. Each is refused naming the record; nothing runs. (A small program: the records are those of any.)"""
    import io
    import zipfile

    from colaflow.deployable import UnsafeProgramError, check_archive

    class Small(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.linear = torch.nn.Linear(3, 2)
            self.register_buffer("scale", torch.tensor([2.0, 3.0]))

        def forward(self, x):
            return self.linear(x) * self.scale

    good = tmp_path / "good.pt2"
    torch.export.save(torch.export.export(Small(), (torch.rand(2, 3),)), str(good))
    check_archive(good)
    marker = tmp_path / "RAN"
    payload = io.BytesIO()
    torch.save(RunsCommand(marker), payload)
    pickled = payload.getvalue()

    def crafted(name: str, edit, extra: dict[str, bytes] | None = None) -> Path:
        out = tmp_path / f"{name}.pt2"
        with zipfile.ZipFile(good) as zin, zipfile.ZipFile(out, "w") as zout:
            top = zin.namelist()[0].split("/", 1)[0]
            for info in zin.infolist():
                zout.writestr(info.filename, edit(info.filename.split("/", 1)[1], zin.read(info.filename)))
            for record, data in (extra or {}).items():
                zout.writestr(f"{top}/{record}", data)
        return out

    def no_use_pickle(n: str, d: bytes) -> bytes:
        if n == "data/weights/model_weights_config.json":
            doc = json.loads(d)
            del next(iter(doc["config"].values()))["use_pickle"]
            return json.dumps(doc).encode()
        return pickled if n == "data/weights/weight_0" else d

    cases = {
        "no_use_pickle": (crafted("no_use_pickle", no_use_pickle), "is not declared a raw tensor"),
        "undeclared": (crafted("undeclared", lambda n, d: d, {"data/weights/weight_999": pickled}),
                       "'data/weights/weight_999', which .* no payload config declares a raw tensor"),
        "text": (crafted("text", lambda n, d: pickled if n == ".data/serialization_id" else d),
                 r"\.data/serialization_id holds .*, not the short line"),
        "version": (crafted("version", lambda n, d: b"1" if n == "archive_version" else d),
                    "archive_version holds b'1', not the layout '0'"),
    }
    for name, (archive, match) in cases.items():
        with pytest.raises(UnsafeProgramError, match=match):
            check_archive(archive)
        assert not marker.exists(), name


# --- 2. a half-finished LeRobot import resumes ---------------------------------------------------
def test_a_lerobot_import_that_stopped_resumes_to_the_uninterrupted_fingerprint(tiny_dataset, tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    from colaflow.data.lerobot import (
        EPISODES_PATH,
        VIDEO_PATH,
        LeRobotFormatError,
        _read_video,
        _write_video,
        export_lerobot,
        import_lerobot,
    )

    src = export_lerobot(tiny_dataset, tmp_path / "lerobot", fps=80)
    key = "observation.images.wrist"
    video = src / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0)
    frames = _read_video(video)
    eps_file = src / EPISODES_PATH.format(chunk_index=0, file_index=0)
    eps = pq.read_table(eps_file).to_pydict()
    start, stop = int(eps["dataset_from_index"][2]), int(eps["dataset_to_index"][2])
    # the last episode's wrist frames move to a second video file, as LeRobot splits long recordings
    _write_video(video, frames[:start], 80, lossless=True)
    eps[f"videos/{key}/file_index"][2] = 1
    eps[f"videos/{key}/from_timestamp"][2] = 0.0
    eps[f"videos/{key}/to_timestamp"][2] = (stop - start) / 80
    import pyarrow as pa

    pq.write_table(pa.table(eps), eps_file)
    second = src / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=1)
    _write_video(second, frames[start:stop - 5], 80, lossless=True)  # a recording cut short
    out = tmp_path / "imported"
    with pytest.raises(LeRobotFormatError, match="episode 2 needs frames"):
        import_lerobot(src, out)
    assert sorted(p.name for p in (out / "episodes").iterdir()) == ["ep_000000", "ep_000001"]  # two finished
    _write_video(second, frames[start:stop], 80, lossless=True)  # the user restores the file and reruns
    resumed = DemoDataset(import_lerobot(src, out))
    straight = DemoDataset(import_lerobot(src, tmp_path / "straight"))
    assert resumed.meta["n_episodes"] == 3 and resumed.meta["episode_seeds"] == [0, 1, 2]
    assert resumed.meta["fingerprint"] == straight.meta["fingerprint"] == DemoDataset(tiny_dataset).meta["fingerprint"]
    assert resumed.meta["fields_fingerprint"] == straight.meta["fields_fingerprint"]


def test_a_lerobot_source_with_missing_rows_or_nan_states_is_refused_before_writing(state_dataset, tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    import pyarrow as pa

    from colaflow.data.lerobot import DATA_PATH, LeRobotFormatError, export_lerobot, import_lerobot

    src = export_lerobot(state_dataset, tmp_path / "lerobot", fps=80)
    data_file = src / DATA_PATH.format(chunk_index=0, file_index=0)
    table = pq.read_table(data_file)
    short = tmp_path / "short"
    shutil.copytree(src, short)
    pq.write_table(table.slice(0, table.num_rows - 3), short / DATA_PATH.format(chunk_index=0, file_index=0))
    with pytest.raises(LeRobotFormatError, match=rf"episode 3 spans .* no row with index {table.num_rows - 3}"):
        import_lerobot(short, tmp_path / "out_short")
    assert not (tmp_path / "out_short").exists()
    nan = tmp_path / "nan"
    shutil.copytree(src, nan)
    states = table.column("observation.state").to_pylist()
    states[7][2] = float("nan")
    t = table.set_column(table.column_names.index("observation.state"), "observation.state",
                         pa.array(states, type=table.schema.field("observation.state").type))
    pq.write_table(t, nan / DATA_PATH.format(chunk_index=0, file_index=0))
    with pytest.raises(LeRobotFormatError, match=r"observation.state holds NaN/inf .* data row 7"):
        import_lerobot(nan, tmp_path / "out_nan")
    assert not (tmp_path / "out_nan").exists()
    # a parquet field declared as a pickled Python extension type (pyarrow's old PyExtensionType): read as its
    # storage type, never unpickled
    import pickle

    marker = tmp_path / "RAN"
    pickled = tmp_path / "pickled"
    shutil.copytree(src, pickled)
    field = table.schema.field("action").with_metadata({b"ARROW:extension:name": b"arrow.py_extension_type",
                                                        b"ARROW:extension:metadata": pickle.dumps(RunsCommand(marker))})
    schema = table.schema.set(table.column_names.index("action"), field)
    pq.write_table(table.cast(schema), pickled / DATA_PATH.format(chunk_index=0, file_index=0))
    back = DemoDataset(import_lerobot(pickled, tmp_path / "out_pickled"))
    assert not marker.exists() and back.meta["fingerprint"] == DemoDataset(state_dataset).meta["fingerprint"]


# --- 3, 10. NaN, inf and negative settings stop before anything is written -----------------------
def test_non_finite_and_negative_settings_stop_the_main_job_before_any_work(tiny_dataset, tmp_path):
    from test_reliability import main_cfg, main_overrides

    run = load_script("recipes/colaflow_offline.py").run
    out = tmp_path / "run"
    for bad, msg in [("train.ema_power=nan", "train.ema_power=nan must be a finite number > 0"),
                     ("data.action_noise=nan", "data.action_noise=nan must be a finite number >= 0"),
                     ("train.lr=inf", "train.lr=inf must be a finite number > 0"),
                     ("train.weight_decay=nan", "train.weight_decay=nan"),
                     ("train.weight_decay=-1", r"train.weight_decay=-1(\.0)? must be a finite number >= 0"),  # a float key
                     ("train.steps.flow=nan", "train.steps.flow=nan: Value 'nan' of type 'float' could not be converted"),
                     ("train.curve.episodes=-1", "train.curve.episodes=-1 must be an integer >= 0"),
                     ("++method.latnt_dim=4", r"method.latnt_dim: method 'colaflow_nowrist' \(ColaFlowConfig\) has no key"),
                     ("logger=foo", "logger='foo' is not a logger")]:
        with pytest.raises(ConfigError, match=msg):  # the types at composition, the keys by the schema, then ranges
            check_command_line("colaflow_offline", main_overrides(out, tiny_dataset, bad))
            run(main_cfg(out, tiny_dataset, bad))
        assert not out.exists(), bad
    proc = recipe("colaflow_offline.py", *main_overrides(out, tiny_dataset, "++method.latnt_dim=4"))
    assert "latnt_dim" in one_line(proc) and not out.exists()


def test_bad_evaluate_options_are_one_line_before_anything_is_written(tiny_checkpoint, tmp_path):
    from omegaconf import OmegaConf

    run = load_script("recipes/evaluate.py").run
    base = OmegaConf.load(ROOT / "recipes/configs/evaluate.yaml")
    del base["hydra"]
    out = tmp_path / "eval"
    for bad, msg in [({"executor": {"replan_interval": 17}}, r"executor.replan_interval=17 must be an integer in \[1, 16\]"),
                     ({"sampling": {"sample_steps": 0}}, "sampling.sample_steps=0 must be an integer >= 1"),
                     ({"executor": {"temporal_ensemble": float("nan")}}, "executor.temporal_ensemble=nan must be a finite"),
                     ({"logger": "foo"}, "logger='foo' is not a logger")]:
        cfg = OmegaConf.merge(base, {"checkpoint": str(tiny_checkpoint), "out_dir": str(out), "episodes": 1, **bad})
        with pytest.raises(ConfigError, match=msg):
            run(cfg)
        assert not out.exists(), bad
    proc = recipe("evaluate.py", f"checkpoint={tiny_checkpoint}", f"out_dir={out}", "executor.temporal_ensemble=nan")
    assert "executor.temporal_ensemble=nan" in one_line(proc) and not out.exists()


# --- 4. a NaN prediction never leaves the policy nor reaches the next episode --------------------
def _step(policy, pos: torch.Tensor, first: bool) -> torch.Tensor:
    td = TensorDict({keys.AGENT_POS: pos, keys.IS_INIT: torch.tensor([[first]])}, batch_size=[1])
    return policy(td).get(keys.ACTION)[0]


def test_a_nan_chunk_in_the_temporal_ensemble_does_not_reach_the_next_episode():
    from colaflow.runtime.temporal_ensemble import TemporalEnsembleExecutor

    def chunk(pos):  # a policy that diverges when the state is absurd, else predicts a ramp from the state
        out = pos[..., -1:, :1].expand(*pos.shape[:-2], 16, 4) + torch.arange(16.0)[:, None] / 100
        return torch.where(pos.abs().amax((-1, -2))[..., None, None] > 1e20, torch.nan, out)

    def episode(policy, absurd_at: int | None) -> torch.Tensor:
        acts = []
        for t in range(20):
            pos = torch.full((1, 2, 4), 0.1 * t) if t != absurd_at else torch.full((1, 2, 4), 1e30)
            acts.append(_step(policy, pos, t == 0))
        return torch.stack(acts)

    policy = TemporalEnsembleExecutor(TensorDictModule(chunk, [keys.AGENT_POS], [keys.ACTION_CHUNK]), 16, 1, 0.0,
                                      zero_dims=(0, 1, 2))
    first = episode(policy, absurd_at=5)
    assert torch.isfinite(first).all() and policy.held == 1
    # the hold: 0 in the delta dims, the gripper at its last executed value
    assert torch.equal(first[5, :3], torch.zeros(3)) and first[5, 3] == first[4, 3]
    second = episode(policy, absurd_at=None)
    fresh = episode(TemporalEnsembleExecutor(TensorDictModule(chunk, [keys.AGENT_POS], [keys.ACTION_CHUNK]), 16, 1,
                                             0.0), absurd_at=None)
    assert torch.equal(second, fresh), "the first episode's NaN chunk reached the second"


def _nan_checkpoint(tiny_checkpoint: Path, out: Path, *, ensemble: bool) -> Path:
    """The tiny checkpoint with NaN in its action decoder's output layer (every prediction NaN); with ``ensemble``, run
    through ACT's temporal ensemble re-planning every step."""
    from safetensors.torch import load_file, save_file

    shutil.copytree(tiny_checkpoint, out)
    weights = load_file(str(out / "model.safetensors"))
    weights["decoder.out.weight"] = torch.full_like(weights["decoder.out.weight"], torch.nan)
    save_file(weights, str(out / "model.safetensors"))
    if ensemble:
        meta = json.loads((out / "meta.json").read_text())
        meta["executor"] = {"replan_interval": 1, "temporal_ensemble": 0.0}
        (out / "meta.json").write_text(json.dumps(meta))
    return out


def test_a_policy_with_nan_weights_holds_still_and_counts_it(tiny_checkpoint, tmp_path):
    import colaflow
    import envs
    from colaflow.runtime.action_clip import held_chunks

    ckpt = _nan_checkpoint(tiny_checkpoint, tmp_path / "nan" / "checkpoint", ensemble=False)
    for ensemble in (None, 0.0):
        env = envs.make_env(**colaflow.policy_env_kwargs(ckpt), episode_len=6)
        executor = {} if ensemble is None else {"temporal_ensemble": ensemble, "replan_interval": 1}
        policy = colaflow.load_policy(ckpt, **executor)
        with torch.no_grad():
            roll = env.rollout(6, policy)
        env.close()
        a = roll.get(keys.ACTION)
        assert torch.isfinite(a).all() and torch.equal(a, torch.zeros_like(a))  # zero delta, gripper at its start 0
        assert held_chunks(policy) >= 1


def test_an_evaluation_counts_the_held_chunks_per_episode_and_old_results_still_load(tiny_checkpoint, tmp_path):
    """A policy that predicts NaN "plays" its episodes on hold chunks: results.json says how many chunks and
    executed actions were held per episode and in total; a results.json written before these fields loads."""
    import envs
    from colaflow.eval.config import EvalConfig
    from colaflow.eval.recipe import evaluate_checkpoint
    from colaflow.eval.results import load_results
    from colaflow.eval.tables import summary_table

    ckpt = _nan_checkpoint(tiny_checkpoint, tmp_path / "nan" / "checkpoint", ensemble=True)
    doc = evaluate_checkpoint(ckpt, EvalConfig(episodes=2, latency_calls=2, progress=False, plots=False),
                              simulator=envs, out_dir=tmp_path / "eval", env_overrides={"episode_len": 10}, verbose=False)
    eps = load_results(tmp_path / "eval")["per_episode"]
    assert [(e["steps"], e["held_chunks"], e["held_actions"]) for e in eps] == [(10, 10, 10)] * 2  # a chunk a step
    a = doc["aggregated"]
    assert (a["held_chunks"], a["held_actions"], a["held_episodes"], a["held_successes"]) == (20, 20, 2, 0)
    assert re.search(r"non-finite chunks held +20 in 2 episodes, 0 of them successes\n", summary_table(doc))

    old = json.loads((tmp_path / "eval" / "results.json").read_text())
    for e in old["per_episode"]:
        del e["held_chunks"], e["held_actions"]
    for k in ("held_chunks", "held_actions", "held_episodes", "held_successes"):
        del old["aggregated"][k]
    (tmp_path / "eval" / "results.json").write_text(json.dumps(old))
    assert re.search(r"non-finite chunks held +n/a\n", summary_table(load_results(tmp_path / "eval")))


def test_the_exported_executor_holds_a_non_finite_chunk_like_the_eager_policy_and_flags_it(tiny_checkpoint, tmp_path):
    """``executor.pt2`` of a checkpoint predicting NaN, and of a finite one fed agent_pos=1e30 (finite, absurd) at one
    step: the eager policy's actions bit for bit (the hold: 0 in the delta dims, the rest at its last value),
    never NaN, and the held rows flagged in the program's outputs, as many as the eager stage counts."""
    import dataclasses

    import colaflow
    from colaflow.deployable import load_executor
    from colaflow.export import (
        eager_executor,
        example_inputs,
        executor_program,
        export_checkpoint,
        export_executor,
        global_rng_policy,
        input_specs,
    )
    from colaflow.io.checkpoint import load_checkpoint
    from colaflow.io.recorded import executor_of
    from colaflow.runtime.action_clip import held_chunks

    box, zero = {"low": [-1.0] * 4, "high": [1.0] * 4}, (0, 1, 2)  # door-open's box and delta dims
    nan = _nan_checkpoint(tiny_checkpoint, tmp_path / "nan" / "checkpoint", ensemble=False)
    for settings, every in (({}, 8), ({"temporal_ensemble": 0.0, "replan_interval": 1}, 1)):
        # NaN weights: the export's own equality check refuses such a checkpoint, so the program is traced directly
        method, _, meta = load_checkpoint(nan)
        executor = dataclasses.replace(executor_of(meta), **settings)
        specs = input_specs(global_rng_policy(method))
        program = export_executor(executor_program(method, executor, box, zero), specs).module()
        eager = colaflow.load_policy(nan, **settings)
        state = executor_program(method, executor, box, zero).initial_state(1)
        flags = []
        for t in range(10):
            obs = example_inputs(specs, batch=1, seed=t)
            with torch.no_grad():
                action, *state, held = program(*obs, torch.tensor([t == 0]), *state)
                td = TensorDict(dict(zip(specs, obs, strict=True)), batch_size=[1]).set(keys.IS_INIT,
                                                                                          torch.tensor([[t == 0]]))
                want = eager(td).get(keys.ACTION)
            assert torch.isfinite(action).all() and torch.equal(action, want), (settings, t)
            flags.append(bool(held))
        assert flags == [t % every == 0 for t in range(10)] and sum(flags) == held_chunks(eager) > 0

        if settings:
            continue  # the exported ensemble on an absurd state: test_deploy_ends_an_episode_with_a_nan_prediction...
        # a finite checkpoint, exported as a user exports it, run by the checked loader: 1e30 at a re-planning step
        folder = export_checkpoint(tiny_checkpoint, tmp_path / "exported")
        assert json.loads((folder / "policy.json").read_text())["executor"]["outputs"][-1] == "held"
        step = load_executor(folder)
        method, _, meta = load_checkpoint(tiny_checkpoint)
        twin = eager_executor(method, dataclasses.replace(executor_of(meta), **settings), box, zero)
        got, want, flags, absurd_at = [], [], [], 8
        for run in ("exported", "eager"):
            torch.manual_seed(0)
            for t in range(10):
                obs = list(example_inputs(specs, batch=1, seed=t))
                if t == absurd_at:
                    obs[0] = torch.full_like(obs[0], 1e30)
                with torch.no_grad():
                    if run == "exported":
                        got.append(step(dict(zip(specs, obs, strict=True)), torch.tensor([t == 0])))
                        flags.append(bool(step.last_held))
                    else:
                        td = TensorDict(dict(zip(specs, obs, strict=True)), batch_size=[1])
                        want.append(twin(td.set(keys.IS_INIT, torch.tensor([[t == 0]]))).get(keys.ACTION))
        assert torch.isfinite(torch.stack(got)).all() and torch.equal(torch.stack(got), torch.stack(want))
        assert [t for t, f in enumerate(flags) if f] == [absurd_at]
        assert step.held == 1 == held_chunks(twin)


class AbsurdStateRobot:
    """Deploy's sim robot whose proprioception reads 1e30 at step 3 of its first episode (finite, absurd)."""

    def __new__(cls, task: str = TASK, **kw):
        from envs.sim_robot import SimRobot

        class _Robot(SimRobot):
            episodes = 0

            def reset(self, seed=None):
                self.episodes += 1
                self.step_in_episode = 0
                return super().reset(seed)

            def observe(self):
                obs = super().observe()
                self.step_in_episode += 1
                if self.episodes == 1 and self.step_in_episode == 4:
                    obs.proprio[:] = 1e30
                return obs

            def stop(self):
                super().stop()
                if os.environ.get("STOP_LOG"):
                    with open(os.environ["STOP_LOG"], "a") as f:
                        f.write(f"stop in episode {self.episodes}\n")

        return _Robot(task, **kw)


@pytest.mark.parametrize("exported", [False, True], ids=["eager", "exported"])
def test_deploy_ends_an_episode_with_a_nan_prediction_safely_and_runs_the_next(tiny_checkpoint, tmp_path,
                                                                                  monkeypatch, exported):
    """Eager, and with the exported executor (its ``held`` flag, not a NaN action, stops the episode)."""
    from omegaconf import OmegaConf

    from colaflow.export import export_checkpoint

    ckpt = tmp_path / "ens" / "checkpoint"
    shutil.copytree(tiny_checkpoint, ckpt)
    meta = json.loads((ckpt / "meta.json").read_text())
    meta["executor"] = {"replan_interval": 1, "temporal_ensemble": 0.0}  # ACT's ensemble, a chunk every step
    (ckpt / "meta.json").write_text(json.dumps(meta))
    log = tmp_path / "stops.log"
    monkeypatch.setenv("STOP_LOG", str(log))
    cfg = OmegaConf.load(ROOT / "recipes/configs/deploy.yaml")
    del cfg["hydra"], cfg["defaults"]
    cfg = OmegaConf.merge(cfg, {"checkpoint": str(ckpt), "robot": "test_reliability_inputs:AbsurdStateRobot",
                                "episodes": 2, "max_steps": 8, "realtime": False, "out": str(tmp_path / "out"),
                                "logger": "none"})
    if exported:
        cfg.exported = str(export_checkpoint(ckpt, tmp_path / "exported"))
    cfg.robot_kwargs = {"episode_len": 8}
    doc = load_script("recipes/deploy.py").run(cfg)
    first, second = doc["episodes"]
    assert first["stop_reason"] == "safety: the policy predicted a non-finite chunk (replaced by the hold chunk)"
    assert first["steps"] == 3
    assert second["steps"] == 8 and second["stop_reason"] == "done", "the NaN of episode 0 stopped episode 1"
    assert log.read_text() == "stop in episode 1\n" and doc["ended"] == "complete"
    assert DemoDataset(tmp_path / "out" / "episodes").meta["episode_lengths"] == [3, 8]


# --- 5. camera files: one set of checks, whatever the file ---------------------------------------
def test_wrong_camera_parameters_are_refused_in_every_file_format(tmp_path):
    from colaflow.transforms.camera_files import CameraFileError, load_camera

    pose = np.eye(4)
    pose[:3, 3] = [0.5, 0.0, 1.2]
    good = {"format": "colaflow-camera", "version": 1, "width": 128, "height": 96, "fx": 100.0, "fy": 100.0,
            "cx": 63.5, "cy": 47.5, "cam_to_world": pose.tolist()}

    def camera(name: str, **change) -> Path:
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps({**good, **change}))
        return path

    params, _ = load_camera(camera("good"))
    assert np.allclose(params.cam_to_world, pose)
    scaled, nan_t = pose.copy(), pose.copy()
    scaled[:3, :3] *= 1.01
    transposed = pose.T.copy()  # row/column order swapped: the translation lands in the last row
    nan_t[1, 3] = math.nan
    for name, change, msg in [("scaled", {"cam_to_world": scaled.tolist()}, "rotation is not orthonormal"),
                              ("transposed", {"cam_to_world": transposed.tolist()}, "last row of cam_to_world"),
                              ("nan_t", {"cam_to_world": nan_t.tolist()}, "cam_to_world holds NaN/inf"),
                              ("fx0", {"fx": 0.0}, "fx=0.0 must be a positive finite focal length"),
                              ("fy_nan", {"fy": math.nan}, "fy=nan must be a positive finite focal length"),
                              ("cx_far", {"cx": 900.0}, r"cx=900.0 lies outside the 128x96 image")]:
        with pytest.raises(CameraFileError, match=msg):
            load_camera(camera(name, **change))
    ros = tmp_path / "ros.yaml"
    ros.write_text("image_width: 128\nimage_height: 96\ncamera_matrix: {rows: 3, cols: 3, data: [100, 0, 63.5, 0, "
                   "100, 47.5, 0, 0]}\n")
    extrinsic = tmp_path / "ext.json"
    extrinsic.write_text(json.dumps({"cam_to_world": pose.tolist()}))
    with pytest.raises(CameraFileError, match="must hold the 9 values of the 3x3 camera matrix .row-major., it holds 8"):
        load_camera(ros, extrinsic)
    ros.write_text("image_height: 96\ncamera_matrix: {data: [100, 0, 63.5, 0, 100, 47.5, 0, 0, 1]}\n")
    with pytest.raises(CameraFileError, match=r"lacks \['image_width'\]"):
        load_camera(ros, extrinsic)


# --- 6. another task needs an explicit flag ------------------------------------------------------
def test_evaluating_a_checkpoint_on_another_task_needs_an_explicit_flag(tiny_checkpoint, tmp_path):
    from colaflow.eval.config import EvalConfig
    from colaflow.eval.recipe import evaluate_checkpoint

    proc = recipe("evaluate.py", f"checkpoint={tiny_checkpoint}", "task=metaworld/reach-v3", "episodes=1",
                  f"out_dir={tmp_path / 'other'}")
    err = one_line(proc)
    assert "task='metaworld/reach-v3'" in err and "'metaworld/door-open-v3'" in err and "allow_task_mismatch" in err
    assert not (tmp_path / "other").exists()
    import envs

    doc = evaluate_checkpoint(tiny_checkpoint, EvalConfig(episodes=1, latency_calls=2, progress=False, plots=False),
                              simulator=envs, out_dir=tmp_path / "asked", task="metaworld/reach-v3", allow_task_mismatch=True,
                              env_overrides={"episode_len": 5}, verbose=False)
    assert doc["task"] == "metaworld/reach-v3"
    assert doc["task_mismatch"] == {"trained_on": TASK, "evaluated_on": "metaworld/reach-v3"}


# --- 8. a robot that fails mid-run: stop, keep what is finished, say so --------------------------
class FailingRobot:
    """Deploy's sim robot whose ``act`` (or ``observe``, with ``fail_in=observe``) raises at step 2 of
    episode ``fail_episode``; every ``stop()`` is appended to ``$STOP_LOG``."""

    def __new__(cls, task: str = TASK, fail_in: str = "act", fail_episode: int = 1, **kw):
        from envs.sim_robot import SimRobot

        class _Robot(SimRobot):
            episode = -1

            def reset(self, seed=None):
                self.episode += 1
                self.calls = 0
                return super().reset(seed)

            def _maybe_fail(self, name):
                if name == fail_in:
                    self.calls += 1
                    if self.episode == fail_episode and self.calls == 3:
                        raise RuntimeError("servo 3 over current")

            def observe(self):
                self._maybe_fail("observe")
                return super().observe()

            def act(self, action):
                self._maybe_fail("act")
                super().act(action)

            def stop(self):
                super().stop()
                with open(os.environ["STOP_LOG"], "a") as f:
                    f.write(f"stop in episode {self.episode}\n")

        return _Robot(task, **kw)


def test_a_robot_that_raises_is_stopped_and_the_finished_episodes_are_kept(tiny_checkpoint, tmp_path, monkeypatch):
    from omegaconf import OmegaConf

    from colaflow.robot.control import RobotError

    log = tmp_path / "stops.log"
    out = tmp_path / "act"
    proc = recipe("deploy.py", f"checkpoint={tiny_checkpoint}", "robot=test_reliability_inputs:FailingRobot",
                  "episodes=3", "max_steps=6", "realtime=false", f"out={out}", "logger=none",
                  "+robot_kwargs.episode_len=6", env={"STOP_LOG": str(log)})
    err = one_line(proc)
    assert "robot.act() at step 2 raised RuntimeError: servo 3 over current (in episode 1 (seed 1))" in err, err
    assert log.read_text() == "stop in episode 1\n"
    doc = json.loads((out / "deploy.json").read_text())
    assert doc["ended"].startswith("error in episode 1 (seed 1): RobotError: robot.act() at step 2 raised")
    assert [e["steps"] for e in doc["episodes"]] == [6]
    data = DemoDataset(out / "episodes")  # finalised with the one finished episode
    assert data.meta["n_episodes"] == 1 and data.meta["episode_lengths"] == [6]
    # observe raising in the first episode: nothing finished, still stopped and reported
    monkeypatch.setenv("STOP_LOG", str(tmp_path / "stops2.log"))
    cfg = OmegaConf.load(ROOT / "recipes/configs/deploy.yaml")
    del cfg["hydra"], cfg["defaults"]
    cfg = OmegaConf.merge(cfg, {"checkpoint": str(tiny_checkpoint), "robot": "test_reliability_inputs:FailingRobot",
                                "episodes": 2, "max_steps": 6, "realtime": False, "out": str(tmp_path / "obs"),
                                "logger": "none"})
    cfg.robot_kwargs = {"fail_in": "observe", "fail_episode": 0, "episode_len": 6}
    with pytest.raises(RobotError, match=r"robot.observe\(\) at step 2 raised RuntimeError.*0 finished episode"):
        load_script("recipes/deploy.py").run(cfg)
    assert (tmp_path / "stops2.log").read_text() == "stop in episode 0\n"
    assert "robot.observe() at step 2" in json.loads((tmp_path / "obs" / "deploy.json").read_text())["ended"]


def test_bad_deploy_inputs_are_one_line_with_nothing_written(tiny_checkpoint, tmp_path):
    from omegaconf import OmegaConf

    from colaflow.io.checkpoint import CheckpointError

    damaged = tmp_path / "damaged" / "checkpoint"
    shutil.copytree(tiny_checkpoint, damaged)
    (damaged / "model.safetensors").write_bytes((tiny_checkpoint / "model.safetensors").read_bytes()[:300])
    out = tmp_path / "out"
    proc = recipe("deploy.py", f"checkpoint={damaged}", "episodes=1", "max_steps=4", "realtime=false", f"out={out}")
    assert "model.safetensors is not a readable safetensors file" in one_line(proc) and not out.exists()
    run = load_script("recipes/deploy.py").run
    cfg = OmegaConf.load(ROOT / "recipes/configs/deploy.yaml")
    del cfg["hydra"], cfg["defaults"]
    for bad, err, msg in [({"checkpoint": str(damaged)}, CheckpointError, "not a readable safetensors"),
                          ({"episodes": 0}, ConfigError, "episodes=0 must be an integer >= 1"),
                          ({"action_low": [1.0] * 4, "action_high": [-1.0] * 4}, ConfigError, "needs low <= high")]:
        with pytest.raises(err, match=msg):
            run(OmegaConf.merge(cfg, {"checkpoint": str(tiny_checkpoint), "out": str(out), "max_steps": 4,
                                      "realtime": False, **bad}))
        assert not out.exists(), bad


# --- 7. no config copies the environment into a file -------------------------------------------
def test_an_environment_variable_in_a_launch_is_refused_and_never_copied_into_a_file(tiny_checkpoint, tmp_path,
                                                                                      monkeypatch):
    """``out=.../${oc.env:VAR}/run`` on a real multirun: the run refuses it in one line before making anything, so the
    variable's value is in no file or folder name; the sweep's launch yaml keeps the text, and the report reads the
    expected runs and their command without the variable set (nothing resolves it)."""
    from colaflow.eval.sweep import expected_runs

    secret = "colaflow-test-secret-value"
    (tmp_path / "no_demos").write_text("not a dataset")
    sweep = tmp_path / "sweep"
    proc = recipe("colaflow_offline.py", "-m", "task=adroit/door", "train.steps.flow=3", f"sweep.dir={sweep}",
                  f"data.dir={tmp_path / 'no_demos'}", "seed=0", f"out={tmp_path}/${{oc.env:COLAFLOW_TEST_DIR}}/run",
                  cwd=tmp_path, env={"COLAFLOW_TEST_DIR": secret})
    out = proc.stdout + proc.stderr
    assert "out='" in out and "calls the resolver 'oc.env', which reads outside the config" in out, out[-3000:]
    assert secret not in out
    for path in tmp_path.rglob("*"):
        assert secret not in str(path)
        assert not path.is_file() or secret.encode() not in path.read_bytes(), path
    monkeypatch.delenv("COLAFLOW_TEST_DIR", raising=False)
    assert expected_runs(sweep) == [("colaflow_nowrist", "adroit/door", 0)]
    commands = load_script("recipes/report.py").launch_commands(sweep)
    assert "${oc.env:COLAFLOW_TEST_DIR}" in commands[("colaflow_nowrist", "adroit/door", 0)]

    from omegaconf import OmegaConf

    # deploy (in-process): refused before reading the checkpoint or writing out/
    cfg = OmegaConf.load(ROOT / "recipes/configs/deploy.yaml")
    del cfg["hydra"], cfg["defaults"]
    cfg = OmegaConf.merge(cfg, {"checkpoint": str(tiny_checkpoint), "robot": "sim", "logger": "none",
                                "out": str(tmp_path / "${oc.env:HOME}")})
    with pytest.raises(ConfigError, match=r"the run config: out='.*\$\{oc.env:HOME\}' calls the resolver 'oc.env'"):
        load_script("recipes/deploy.py").run(cfg)
    assert not any(p.name == Path.home().name for p in tmp_path.iterdir())


# --- 9. the older dataset layout is checked whole ------------------------------------------------
def test_a_dataset_without_a_file_list_is_checked_on_every_field(tiny_dataset, tmp_path):
    ds = tmp_path / "older"
    shutil.copytree(tiny_dataset, ds)
    meta = json.loads((ds / "meta.json").read_text())
    del meta["files"]  # the layout written before the per-file checksums
    (ds / "meta.json").write_text(json.dumps(meta))
    assert DemoDataset(ds).meta["n_episodes"] == 3  # unchanged, it loads
    cloud = ds / "data" / "td" / "point_cloud.memmap"
    raw = bytearray(cloud.read_bytes())
    raw[4000:4004] = np.float32(0.5).tobytes()  # one coordinate of one point moved
    cloud.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match="does not match fields_fingerprint .* point clouds"):
        DemoDataset(ds)


def test_a_run_resumed_on_a_changed_dataset_of_the_oldest_layout_is_refused(tiny_dataset, tiny_checkpoint, tmp_path):
    """A dataset with neither file list nor fields_fingerprint loads (nothing recorded its clouds), but its every
    field is hashed: the checkpoint trained on it records that hash, and a resume on changed clouds is refused."""
    from colaflow.io.checkpoint import read_config, read_meta
    from colaflow.training.resume import ResumeError, check_resume

    ds = tmp_path / "oldest"
    shutil.copytree(tiny_dataset, ds)
    meta = json.loads((ds / "meta.json").read_text())
    del meta["files"], meta["fields_fingerprint"]  # the layout written before either
    (ds / "meta.json").write_text(json.dumps(meta))
    done = read_meta(tiny_checkpoint)["progress"]["done_steps"]

    def resume(dataset: DemoDataset):
        return check_resume(tiny_checkpoint, read_config(tiny_checkpoint), dataset.meta["fingerprint"],
                            lambda train: {s: int(n) for s, n in done.items()},
                            dataset_fields_fingerprint=dataset.fields_fingerprint)

    same = DemoDataset(ds)
    assert same.fields_fingerprint == read_meta(tiny_checkpoint)["dataset_fields_fingerprint"]
    resume(same)  # the same data: resumes
    cloud = ds / "data" / "td" / "point_cloud.memmap"
    raw = bytearray(cloud.read_bytes())
    raw[4000:4004] = np.float32(0.5).tobytes()  # one coordinate of one point moved
    cloud.write_bytes(bytes(raw))
    changed = DemoDataset(ds)  # still loads: this layout recorded nothing of its clouds
    assert changed.meta["fingerprint"] == same.meta["fingerprint"]  # episodes, actions and agent_pos unchanged
    with pytest.raises(ResumeError, match=r"dataset fields fingerprint \(point clouds, images, every field\)"):
        resume(changed)


# --- 11. another thread count; what a killed run leaves -----------------------------------------
def test_resuming_unfinished_training_with_another_thread_count_is_refused(tiny_dataset, tmp_path):
    from conftest import TINY_COLAFLOW

    from colaflow.training.resume import ResumeError, check_resume
    from colaflow.training.setup import build_run
    from colaflow.training.trainer import TrainConfig, TrainingInterrupted, fit

    run = build_run(TINY_COLAFLOW, tiny_dataset, n_obs_steps=2)
    cfg = {"task": TASK, "method": TINY_COLAFLOW, "seed": 0, "threads": 1, "env": {"n_obs_steps": 2},
           "train": {"steps": {"latent": 2, "flow": 2}, "batch_size": 4}}
    ckpt = tmp_path / "run" / "checkpoint"
    fp = run.meta["dataset_fingerprint"]

    def steps(train):
        return dict(train["steps"])

    with pytest.raises(TrainingInterrupted):
        fit(run.method, run.train, TrainConfig(steps={"latent": 2, "flow": 2}, batch_size=4), ckpt, cfg, run.meta,
            progress=False, stop_after=1)
    assert "resuming" in check_resume(ckpt, cfg, fp, steps)
    with pytest.raises(ResumeError, match="trained with threads=1, the run asks for threads=2"):
        check_resume(ckpt, {**cfg, "threads": 2}, fp, steps)
    fit(run.method, run.train, TrainConfig(steps={"latent": 2, "flow": 2}, batch_size=4), ckpt, cfg, run.meta,
        progress=False)
    assert "training is complete" in check_resume(ckpt, {**cfg, "threads": 2}, fp, steps)  # evaluating only


def _killed_while_writing(target: Path) -> Path:
    """Start a real process writing the folder ``target`` atomically, SIGKILL it mid-write; its temporary
    folder (``.<name>.<random>.tmp`` beside ``target``) is left behind."""
    code = ("import sys, time; from pathlib import Path; from colaflow.data.files import write_dir_atomic\n"
            "def fill(tmp):\n    (tmp / 'weights.bin').write_bytes(bytes(1 << 20)); print('filling', flush=True); "
            "time.sleep(600)\n"
            "write_dir_atomic(Path(sys.argv[1]), fill)\n")
    proc = subprocess.Popen([sys.executable, "-c", code, str(target)], env={**os.environ, "PYTHONPATH": str(ROOT)},
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "filling"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    left = [p for p in target.parent.iterdir() if p.name.startswith(f".{target.name}.") and p.name.endswith(".tmp")]
    assert len(left) == 1 and (left[0] / "weights.bin").stat().st_size == 1 << 20
    return left[0]


def test_what_a_killed_run_left_is_removed_on_the_next_start(state_dataset, tmp_path):
    from colaflow.training.run_folder import MARKER, RunFolderLock

    out = tmp_path / "run"
    out.mkdir()
    (out / MARKER).write_text("{}")
    orphan = _killed_while_writing(out / "checkpoint")
    holder = RunFolderLock(out).acquire()  # the next run on this out=
    try:
        assert not orphan.exists() and holder.removed == [orphan.name]
    finally:
        holder.release()
    # a dataset whose finalize was killed while writing data/: the resumed writer removes the half-written copy
    eps = DemoDataset(state_dataset).frames.to_tensordict()
    root = tmp_path / "demo"
    w = DemoWriter(root, task=TASK, target_episodes=2)
    w.add_episode(eps[eps.get(keys.EPISODE) == 0].exclude(keys.EPISODE), attempt=0, seed=0)
    orphan = _killed_while_writing(root / "data")
    w = DemoWriter(root, task=TASK, target_episodes=2)
    assert not orphan.exists() and w.n_episodes == 1
    assert sorted(p.name for p in root.iterdir()) == ["episodes", "progress.json"]


# --- 10. a read-only or full disk: one line, nothing half-written --------------------------------
def _mounted(kind: str, mount: Path, listing: Path) -> tuple[str, ...]:
    """A command prefix running the process in its own mount namespace with a ``kind`` tmpfs at ``mount``
    (``ro``: read-only; ``full``: 16 KiB), writing what the process left there into ``listing``. Where the
    machine allows no private mount: ``ro`` falls back to a folder without write permission (not for root,
    whom permissions do not stop), ``full`` skips."""
    mount.mkdir(parents=True, exist_ok=True)
    opts = "ro,size=64k" if kind == "ro" else "size=16k"
    script = (f'mount -t tmpfs -o {opts} tmpfs "{mount}" && {{ "$0" "$@"; rc=$?; '
              f'(cd "{mount}" && find . | sort) > "{listing}"; exit $rc; }}')
    prefix = ("unshare", "-Urm", "sh", "-c", script)
    probe = subprocess.run([*prefix, "true"], capture_output=True, text=True) if shutil.which("unshare") else None
    if probe is None or probe.returncode != 0:
        if kind == "ro" and os.geteuid() != 0:
            mount.chmod(0o555)
            return ()
        pytest.skip(f"this machine cannot mount a private tmpfs ({probe.stderr.strip() if probe else 'no unshare'})")
    return prefix


def test_a_full_disk_is_one_line_and_leaves_no_half_written_file(tiny_dataset, tmp_path):
    from test_reliability import main_overrides

    full, listing = tmp_path / "full", tmp_path / "listing.txt"
    prefix = _mounted("full", full, listing)
    proc = recipe("collect_demos.py", f"task={TASK}", "episodes=1", f"out={full}/demo", "modalities=[]",
                  "progress=false", prefix=prefix)
    assert "cannot write episode ep_000000" in one_line(proc) and "MiB free" in proc.stderr
    # what is left is a valid unfinished dataset that a rerun with room resumes
    assert listing.read_text().split() == [".", "./.demo.lock", "./demo", "./demo/episodes", "./demo/progress.json"]
    # the checkpoint of the main job (its dataset elsewhere): safetensors' own error becomes the one line
    proc = recipe("colaflow_offline.py", *main_overrides(full / "run", tiny_dataset, "logger=none"), prefix=prefix)
    err = one_line(proc, after_progress=True)
    assert err.startswith("error: cannot write the checkpoint into") and "No space left on device" in err
    assert listing.read_text().split() == [".", "./run", "./run/.colaflow-run", "./run/.colaflow-run.lock"]


def test_a_read_only_disk_is_one_line(tmp_path):
    ro = tmp_path / "ro"
    prefix = _mounted("ro", ro, tmp_path / "listing.txt")
    why = "Read-only file system" if prefix else "Permission denied"
    proc = recipe("collect_demos.py", f"task={TASK}", "episodes=1", f"out={ro}/demo", "modalities=[]",
                  "progress=false", prefix=prefix)
    assert why in one_line(proc) and f"cannot write {ro}/.demo.lock" in proc.stderr
    proc = recipe("colaflow_offline.py", f"out={ro}/run", prefix=prefix)
    assert why in one_line(proc) and f"cannot write {ro}/run" in proc.stderr
