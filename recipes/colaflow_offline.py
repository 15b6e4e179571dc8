"""The main job: demonstrations -> two-stage offline training -> seeded evaluation.

    python recipes/colaflow_offline.py                     # default task and CPU budget
    python recipes/colaflow_offline.py method=dp3          # any method of the project
    python recipes/colaflow_offline.py +preset=paper       # the paper's full protocol
    python recipes/colaflow_offline.py -m hydra/launcher=local suite=quick method=colaflow_nowrist,dp3 seed=0,1,2

Reads like a script, top to bottom: check every setting, lock the run folder, collect (if the
dataset is absent) and check the dataset is this run's, build the windows and normaliser, build
the method, train every stage (resumes from ``out/checkpoint`` when it is the same run), evaluate
``eval.episodes`` seeded episodes and write ``out/results.json`` with plots. A user error prints one
line and exits 2 (docs/reliability.md).

Any dataset trains (collected here, imported from LeRobot, recorded by ``recipes/deploy.py``):
``python recipes/colaflow_offline.py data.dir=DIR`` takes ``task`` and ``data.episodes`` from the
dataset unless given, and its shapes, action box, cameras, crop box and control rate from its meta
(``colaflow.task_spec``). Where the task has no simulator, the run is scored on the held-out episodes
instead (``colaflow.eval.heldout``: chunk error and action plots in ``out/results.json``).
A run whose ``out/results.json`` exists and matches the config is skipped (``skip_finished``), so a
sweep (``-m``, docs/usage.md, "Sweeps") resumes where it stopped.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf

import envs
from colaflow import keys
from colaflow.data.dataset import DemoDataset, check_dataset_for_run, dataset_state, load_demo_meta
from colaflow.data.windows import split_episodes
from colaflow.device import place, resolve_device
from colaflow.errors import ConfigError, RunFolderError, report_user_errors
from colaflow.eval.config import EvalConfig
from colaflow.loggers import close_logger, log_scalars, make_logger
from colaflow.resolvers import check_recipe_config
from colaflow.runtime.inference_config import ExecutorConfig
from colaflow.task_spec import TaskSpec, recorded_task_spec
from colaflow.training.config_schema import check_command_line
from colaflow.training.resume import check_resume
from colaflow.training.run_config import validate_run_config
from colaflow.training.run_folder import MARKER, RunFolderLock
from colaflow.training.setup import build_run, data_task_spec
from colaflow.training.train_state import trained_steps
from colaflow.training.trainer import TrainConfig, fit
from envs.collect import check_demos_crop, check_demos_noise, check_demos_points, collect


def run_task_spec(cfg: DictConfig) -> TaskSpec | None:
    """The spec of the run's task as far as the checks before any work need it: the one ``data.dir``'s dataset of
    this task records; None for a simulated task (its spec is the collected dataset's, or its task's: ``_run``);
    what the data shows for a dataset of another task that predates recorded specs. A task that is neither simulated
    nor the dataset's is a ``ConfigError``. Reads ``meta.json`` only (no env is built, so a finished run skips fast)."""
    root = Path(cfg.data.dir)
    meta = load_demo_meta(root) if dataset_state(root) == "complete" and not cfg.data.overwrite else None
    own = meta is not None and meta.get("task") == cfg.task
    if own and recorded_task_spec(meta) is not None:
        return recorded_task_spec(meta)
    try:
        envs.parse_task(cfg.task)
        return None
    except ValueError as err:
        if own:
            return data_task_spec(meta, DemoDataset(root).frames)
        held = f"; data.dir={root} holds demonstrations of {meta['task']!r} (leave task= out to train on them)" \
            if meta is not None else ""
        raise ConfigError(f"task={cfg.task!r}: {err}{held}") from None


def check_heldout_split(cfg: DictConfig, spec: TaskSpec) -> None:
    """A run without a simulator is scored on held-out episodes: refuse a split that holds none out."""
    n = load_demo_meta(cfg.data.dir)["n_episodes"]
    if not split_episodes(n, cfg.data.val_fraction, seed=cfg.seed)[1]:
        raise ConfigError(f"data.dir={cfg.data.dir} holds {n} episode(s) of {spec.name!r}, which has no simulator, and "
                          f"data.val_fraction={cfg.data.val_fraction} holds none out to score the run on; record at "
                          "least 2 episodes and set data.val_fraction > 0")


def dataset_defaults(cfg: DictConfig, overrides: list[str]) -> DictConfig:
    """With ``data.dir=`` given and a complete dataset there, ``task`` and ``data.episodes`` not given on the
    command line are the dataset's own (its task name and its episode count)."""
    given = {o.lstrip("+~").split("=", 1)[0] for o in overrides}
    if "data.dir" not in given or dataset_state(cfg.data.dir) != "complete":
        return cfg
    meta = load_demo_meta(cfg.data.dir)
    if "task" not in given:
        cfg.task = meta["task"]
    if "data.episodes" not in given:
        cfg.data.episodes = int(meta["n_episodes"])
    return cfg


def ensure_demos(cfg: DictConfig, simulated: bool) -> Path:
    """Collect the task's demonstrations unless a complete dataset is already there; a dataset that
    is there must be of this run's task and episode count (checked before anything is loaded)."""
    root = Path(cfg.data.dir)
    if dataset_state(root) != "complete" or cfg.data.overwrite:
        collect(cfg.task, cfg.data.episodes, root, overwrite=cfg.data.overwrite, max_attempts=cfg.data.max_attempts,
                seed0=cfg.data.seed0, episode_len=cfg.env.episode_len, n_points=cfg.env.n_points,
                focus_points=cfg.env.focus_points, focus_radius=cfg.env.focus_radius, action_noise=cfg.data.action_noise, noise_hold=cfg.data.noise_hold)
    meta = load_demo_meta(root)
    check_dataset_for_run(root, meta, task=cfg.task, episodes=cfg.data.episodes)
    if simulated:  # the box the env crops to now; without a simulator the dataset's own box is the task's
        check_demos_crop(root, meta, cfg.task)
    check_demos_points(root, meta, cfg.env.n_points, cfg.env.focus_points, cfg.env.focus_radius)
    check_demos_noise(root, meta, cfg.data.action_noise, cfg.data.noise_hold)
    return root


def make_probe(cfg: DictConfig, modalities, val_windows):
    """The learning-curve probe of ``train.curve`` (None when off): fixed seeds, EMA weights, last stage."""
    c = cfg.train.get("curve")
    if c is None or not c.episodes or not (c.every_steps or c.every_s):
        return None
    import functools

    from colaflow.eval.curves import CurveProbe

    env_fn = functools.partial(envs.make_env, cfg.task, n_obs_steps=cfg.env.n_obs_steps,
                               modalities=tuple(modalities), n_points=cfg.env.n_points,
                               focus_points=cfg.env.focus_points, focus_radius=cfg.env.focus_radius)
    return CurveProbe(env_fn, [int(c.seed0) + i for i in range(int(c.episodes))], envs.success_mode(cfg.task),
                      val_windows, int(c.every_steps), float(c.every_s), ExecutorConfig(**cfg.executor))


def make_augment(cfg: DictConfig, obs_keys, spec: TaskSpec | None = None):
    """The training-batch augmentation of ``train.augment`` (None when off), with one line saying why
    where the task (its ``spec``; None: the simulated task's) or the method rules it out."""
    shift = float(cfg.train.get("augment", {}).get("scene_shift", 0.0) or 0.0)
    if shift <= 0:
        return None
    from colaflow.data.augment import SceneShift

    xyz = envs.agent_pos_xyz(cfg.task) if spec is None else (list(spec.agent_pos_xyz) if spec.agent_pos_xyz else None)
    if xyz is None:
        print(f"train.augment.scene_shift={shift}: off for {cfg.task}, whose actions are joint targets "
              "(a shifted scene would need other actions)" + ("" if spec is None or spec.simulated else
                                                              "; its spec records no hand xyz in agent_pos"))
        return None
    if keys.PIXELS in obs_keys:
        print(f"train.augment.scene_shift={shift}: off for {cfg.method.id}, which reads the global camera image "
              "(an image cannot be shifted with the scene)")
        return None
    return SceneShift(shift, xyz)


def train_config(train: dict, seed: int) -> TrainConfig:
    """The trainer's settings from the ``train`` config (``resume`` and ``curve`` are the recipe's)."""
    return TrainConfig.from_section(train, seed)


def check_checkpoint(cfg: DictConfig, ckpt: Path, run_cfg: dict, fingerprint: str, stages: tuple[str, ...],
                     n_windows: int, fields_fingerprint: str | None = None) -> None:
    """Before training: a checkpoint in ``out=`` is resumed only if it is this run (same settings and
    dataset; a stage not yet finished may change its budget), else the run stops naming the differences."""
    if not ckpt.exists() and not ckpt.with_name(ckpt.name + ".old").exists():
        return
    if not cfg.train.resume:
        raise RunFolderError(f"{ckpt} exists and train.resume=false; remove it or choose another out=")
    note = check_resume(ckpt, run_cfg, fingerprint,
                        lambda train: {s: train_config(dict(train), cfg.seed).stage_steps(s, n_windows) for s in stages},
                        dataset_fields_fingerprint=fields_fingerprint)
    if note:
        print(note)


def finished_run(cfg: DictConfig) -> dict | None:
    """The results of this exact run if ``out/results.json`` already holds them (``skip_finished``)."""
    from colaflow.eval.sweep import finished_results

    if not cfg.get("skip_finished", False) or not (Path(cfg.out) / MARKER).exists():
        return None  # only a run folder this project made can hold a finished run (foreign files are refused)
    try:
        doc = finished_results(cfg.out, OmegaConf.to_container(cfg, resolve=True))
    except FileExistsError:
        if (Path(cfg.out) / "checkpoint").exists():
            return None  # another configuration: the resume check names what differs and what to do
        raise
    if doc is not None:
        print(f"[{cfg.method.id} | {cfg.task} | seed {cfg.seed}] finished: {Path(cfg.out) / 'results.json'} "
              "matches this config; skipping (skip_finished=false redoes it)")
    return doc


def run(cfg: DictConfig) -> dict:
    check_recipe_config(cfg)  # before any value is read: ${oc.env:X} would copy the environment into the run's files
    spec = run_task_spec(cfg)  # reads data.dir's meta.json; nothing is written
    validate_run_config(OmegaConf.to_container(cfg, resolve=True), spec)  # before any folder is made
    if spec is not None and not spec.simulated:
        check_heldout_split(cfg, spec)
    eval_cfg = EvalConfig.from_dict(cfg.eval)
    done = finished_run(cfg)
    if done is not None:
        return done
    device = resolve_device(cfg.device)  # a bad device= fails here, before any work
    with RunFolderLock(cfg.out):
        return _run(cfg, device, eval_cfg, spec)


def _run(cfg: DictConfig, device, eval_cfg: EvalConfig, spec: TaskSpec | None) -> dict:
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)  # initial weights; the trainer seeds its own streams
    out = Path(cfg.out)
    t_start = time.perf_counter()
    run_cfg = OmegaConf.to_container(cfg, resolve=True)
    root = ensure_demos(cfg, spec is None or spec.simulated)
    # the spec the dataset records (collected now: its own), else its simulated task's, else (run_task_spec) its data's
    spec = envs.fill_task_spec(load_demo_meta(root)) or spec
    tr = build_run(run_cfg["method"], root, n_obs_steps=cfg.env.n_obs_steps,
                   val_fraction=cfg.data.val_fraction, seed=cfg.seed, task_spec=spec)
    tcfg = train_config(OmegaConf.to_container(cfg.train, resolve=True), cfg.seed)
    place(device, tr.method, tr.train, tr.val)  # nothing moves on the CPU
    ckpt = out / "checkpoint"
    check_checkpoint(cfg, ckpt, run_cfg, tr.meta["dataset_fingerprint"], tuple(tr.method.stages), len(tr.train),
                     tr.meta["dataset_fields_fingerprint"])
    probe = make_probe(cfg, tr.meta["modalities"], tr.val)
    logger = make_logger(cfg.logger, out / "logs", "train", config=run_cfg)  # logger=csv|tensorboard|wandb
    t_train = time.perf_counter()
    try:
        summary = fit(tr.method, tr.train, tcfg, ckpt, run_cfg, tr.meta, val_windows=tr.val, logger=logger,
                      probe=probe, augment=make_augment(cfg, tr.method.obs_keys, spec))
    except BaseException:
        close_logger(logger)
        raise
    finally:
        if probe is not None:
            probe.close()
    train_s = time.perf_counter() - t_train
    curve = probe.points if probe is not None else []
    print("training:", json.dumps({k: round(v, 6) for k, v in summary.items()}))
    extra = {"train_summary": summary, "train_s": train_s, "learning_curve": curve}
    if not spec.simulated:
        return heldout(cfg, ckpt, root, spec, extra, logger, t_start)

    from colaflow.eval.recipe import evaluate_checkpoint

    results = evaluate_checkpoint(ckpt, eval_cfg, simulator=envs, out_dir=out, device=cfg.device, extra=extra)
    total = time.perf_counter() - t_start
    agg = results["aggregated"]
    log_scalars(logger, agg, step=trained_steps(ckpt), prefix="eval/")  # right of the training curves
    close_logger(logger)
    print(f"[{cfg.method.id} | {cfg.task} | seed {cfg.seed}] success {agg['success_rate']:.2f} "
          f"({cfg.eval.episodes} episodes), latency median {agg['latency_ms_median']:.2f} ms "
          f"(p95 {agg['latency_ms_p95']:.2f}), smoothness {agg['smoothness_mean']:.4f}; "
          f"train {train_s:.0f} s, total {total:.0f} s -> {out}")
    return results


def heldout(cfg: DictConfig, ckpt: Path, root: Path, spec: TaskSpec, extra: dict, logger, t_start: float) -> dict:
    """The evaluation of a run whose task has no simulator: chunk error and action plots on the held-out
    episodes (``colaflow.eval.heldout``), in ``out/results.json``."""
    from colaflow.eval.heldout import evaluate_heldout

    _, val_eps = split_episodes(load_demo_meta(root)["n_episodes"], cfg.data.val_fraction, seed=cfg.seed)
    results = evaluate_heldout(ckpt, root, val_eps, spec, out_dir=cfg.out, seed=cfg.seed, extra=extra,
                               device=cfg.device)
    agg = results["aggregated"]
    log_scalars(logger, agg, step=0, prefix="heldout/")
    close_logger(logger)
    print(f"[{cfg.method.id} | {cfg.task} | seed {cfg.seed}] held-out chunk MSE {agg['chunk_mse']:.6f} "
          f"({len(val_eps)} episodes, no simulator for closed-loop evaluation); train {extra['train_s']:.0f} s, "
          f"total {time.perf_counter() - t_start:.0f} s -> {cfg.out}")
    return results


SWEEP_OUT = "${sweep.dir}/${method.id}/${task}/seed${seed}"


def out_in_sweep(cfg: DictConfig, multirun: bool, overrides: list[str]) -> DictConfig:
    """In a multirun, a run writes under ``sweep.dir`` (beside its hydra subfolder) unless the command line
    sets ``out=``: with the plain run's ``outputs/<method>/<task>/seed<s>`` two sweeps of one method (an
    ablation and its control) would share run folders (docs/usage.md, "Sweeps")."""
    if multirun and not any(o.lstrip("+~").split("=", 1)[0] == "out" for o in overrides):
        cfg.out = SWEEP_OUT
    return cfg


@hydra.main(version_base=None, config_path="configs", config_name="colaflow_offline")
@report_user_errors
def main(cfg: DictConfig) -> None:
    hc = HydraConfig.get()
    overrides = list(hc.overrides.task)
    run(out_in_sweep(dataset_defaults(cfg, overrides), hc.mode == RunMode.MULTIRUN, overrides))


if __name__ == "__main__":
    report_user_errors(check_command_line)("colaflow_offline", sys.argv[1:])  # a bad key: one line, exit 2
    main()
