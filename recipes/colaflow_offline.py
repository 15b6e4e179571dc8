"""The main job: demonstrations -> two-stage offline training -> seeded evaluation.

    python recipes/colaflow_offline.py                     # default task and CPU budget
    python recipes/colaflow_offline.py method=dp3          # any method of the project
    python recipes/colaflow_offline.py +preset=paper       # the paper's full protocol

Reads like a script, top to bottom: check every setting, lock the run folder, collect (if the
dataset is absent) and check the dataset is this run's, build the windows and normaliser, build
the method, train every stage (resumes from ``out/checkpoint`` when it is the same run), evaluate
``eval.episodes`` seeded episodes and write ``out/results.json`` with plots. A user error prints one
line and exits 2 (docs/reliability.md).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.record.loggers.csv import CSVLogger

from colaflow import keys
from colaflow.data.dataset import DemoDataset, check_dataset_for_run, dataset_state, load_demo_meta
from colaflow.data.windows import WindowIndex, apply_frame_transforms, minmax_stats, split_episodes
from colaflow.errors import RunFolderError, report_user_errors
from colaflow.modules.normalizer import MinMaxNormalizer
from colaflow.policies.base import ShapeMeta
from colaflow.policies.registry import build_method
from colaflow.training.resume import check_resume
from colaflow.training.run_config import validate_run_config
from colaflow.training.run_folder import RunFolderLock
from colaflow.training.trainer import TrainConfig, fit

RENDERED = (keys.POINT_CLOUD, keys.WRIST_IMAGE, keys.PIXELS)


def ensure_demos(cfg: DictConfig) -> Path:
    """Collect the task's demonstrations unless a complete dataset is already there; a dataset that
    is there must be of this run's task and episode count (checked before anything is loaded)."""
    from collect_demos import collect  # recipes/ sits on sys.path when run as a script

    root = Path(cfg.data.dir)
    if dataset_state(root) != "complete" or cfg.data.overwrite:
        collect(cfg.task, cfg.data.episodes, root, overwrite=cfg.data.overwrite, max_attempts=cfg.data.max_attempts,
                seed0=cfg.data.seed0, episode_len=cfg.env.episode_len)
    check_dataset_for_run(root, load_demo_meta(root), task=cfg.task, episodes=cfg.data.episodes)
    return root


def action_bounds(task: str) -> dict[str, list[float]]:
    """The task's action box, recorded in the checkpoint so a policy loaded without an env clips to it."""
    import envs

    env = envs.make_env(task, modalities=())
    try:
        space = env.action_spec.space
        return {"low": space.low.reshape(-1).tolist(), "high": space.high.reshape(-1).tolist()}
    finally:
        env.close()


def build(cfg: DictConfig, dataset: DemoDataset):
    """Windows, normaliser and method for this run."""
    frames = dataset.frames
    n_eps = dataset.meta["n_episodes"]
    train_eps, val_eps = split_episodes(n_eps, cfg.data.val_fraction, seed=cfg.seed)
    method_cls_cfg = OmegaConf.to_container(cfg.method, resolve=True)
    a = frames.get(keys.ACTION)
    shape_meta = ShapeMeta(
        action_dim=a.shape[-1],
        agent_pos_dim=frames.get(keys.AGENT_POS).shape[-1],
        n_points=frames.get(keys.POINT_CLOUD).shape[-2] if keys.POINT_CLOUD in frames.keys() else 512,
        n_obs_steps=cfg.env.n_obs_steps,
    )
    stat_keys = [k for k in (keys.AGENT_POS, keys.ACTION, keys.POINT_CLOUD) if k in frames.keys()]  # DP3-family normalise the cloud
    normalizer = MinMaxNormalizer(minmax_stats(frames, stat_keys))
    method = build_method(method_cls_cfg, shape_meta, normalizer)
    obs_keys = list(method.obs_keys)
    check_dataset_for_run(cfg.data.dir, dataset.meta, task=cfg.task, episodes=cfg.data.episodes, obs_keys=obs_keys)
    frames, extra = apply_frame_transforms(frames.select(*obs_keys, keys.ACTION, keys.EPISODE),
                                           method.frame_transforms())
    obs_keys += extra
    train = WindowIndex(frames, obs_keys, cfg.env.n_obs_steps, shape_meta.horizon, episodes=train_eps)
    val = WindowIndex(frames, obs_keys, cfg.env.n_obs_steps, shape_meta.horizon, episodes=val_eps) if val_eps else None
    return method, train, val


def train_config(train: dict, seed: int) -> TrainConfig:
    return TrainConfig(**{k: v for k, v in train.items() if k != "resume"}, seed=seed)


def check_checkpoint(cfg: DictConfig, ckpt: Path, run_cfg: dict, fingerprint: str, stages: tuple[str, ...],
                     n_windows: int) -> None:
    """Before training: a checkpoint in ``out=`` is resumed only if it is this run (same settings and
    dataset; a stage not yet finished may change its budget), else the run stops naming the differences."""
    if not ckpt.exists() and not ckpt.with_name(ckpt.name + ".old").exists():
        return
    if not cfg.train.resume:
        raise RunFolderError(f"{ckpt} exists and train.resume=false; remove it or choose another out=")
    note = check_resume(ckpt, run_cfg, fingerprint,
                        lambda train: {s: train_config(dict(train), cfg.seed).stage_steps(s, n_windows) for s in stages})
    if note:
        print(note)


def run(cfg: DictConfig) -> dict:
    validate_run_config(OmegaConf.to_container(cfg, resolve=True))  # before any folder is made
    with RunFolderLock(cfg.out):
        return _run(cfg)


def _run(cfg: DictConfig) -> dict:
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)  # initial weights; the trainer seeds its own streams
    out = Path(cfg.out)
    t_start = time.perf_counter()
    dataset = DemoDataset(ensure_demos(cfg))
    method, train_windows, val_windows = build(cfg, dataset)
    run_cfg = OmegaConf.to_container(cfg, resolve=True)
    meta = {"dataset": str(cfg.data.dir), "dataset_fingerprint": dataset.meta["fingerprint"],
            "modalities": [k for k in method.obs_keys if k in RENDERED], "obs_keys": list(method.obs_keys),
            "action_spec": action_bounds(cfg.task)}
    tcfg = train_config(OmegaConf.to_container(cfg.train, resolve=True), cfg.seed)
    ckpt = out / "checkpoint"
    check_checkpoint(cfg, ckpt, run_cfg, dataset.meta["fingerprint"], tuple(method.stages), len(train_windows))
    logger = CSVLogger(exp_name="train", log_dir=str(out / "logs"))
    t_train = time.perf_counter()
    summary = fit(method, train_windows, tcfg, ckpt, run_cfg, meta, val_windows=val_windows, logger=logger)
    train_s = time.perf_counter() - t_train
    print("training:", json.dumps({k: round(v, 6) for k, v in summary.items()}))

    from colaflow.eval.recipe import evaluate_checkpoint

    results = evaluate_checkpoint(ckpt, episodes=cfg.eval.episodes, seed0=cfg.eval.seed0, num_envs=cfg.eval.num_envs,
                                  out_dir=out, video_episodes=cfg.eval.video_episodes,
                                  latency_calls=cfg.eval.latency_calls, progress=cfg.eval.progress,
                                  extra={"train_summary": summary, "train_s": train_s})
    total = time.perf_counter() - t_start
    agg = results["aggregated"]
    print(f"[{cfg.method.id} | {cfg.task} | seed {cfg.seed}] success {agg['success_rate']:.2f} "
          f"({cfg.eval.episodes} episodes), latency median {agg['latency_ms_median']:.2f} ms "
          f"(p95 {agg['latency_ms_p95']:.2f}), smoothness {agg['smoothness_mean']:.4f}; "
          f"train {train_s:.0f} s, total {total:.0f} s -> {out}")
    return results


@hydra.main(version_base=None, config_path="configs", config_name="colaflow_offline")
@report_user_errors
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
