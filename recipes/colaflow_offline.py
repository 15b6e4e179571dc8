"""The main job: demonstrations -> two-stage offline training -> seeded evaluation.

    python recipes/colaflow_offline.py                     # default task and CPU budget
    python recipes/colaflow_offline.py method=dp3          # any method of the project
    python recipes/colaflow_offline.py +preset=paper       # the paper's full protocol
    python recipes/colaflow_offline.py -m hydra/launcher=submitit_local suite=quick method=colaflow_nowrist,dp3 seed=0,1,2

Reads like a script, top to bottom: collect (if the dataset is absent), build the windows and
normaliser, build the method, train every stage (resumes from ``out/checkpoint``), evaluate
``eval.episodes`` seeded episodes and write ``out/results.json`` with plots. A run whose
``out/results.json`` exists and matches the config is skipped (``skip_finished``), so a sweep
(``-m``, docs/benchmarks.md "Sweeps") resumes where it stopped.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.record.loggers.csv import CSVLogger

from colaflow import keys
from colaflow.data.dataset import DemoDataset, dataset_state
from colaflow.data.windows import WindowIndex, apply_frame_transforms, minmax_stats, split_episodes
from colaflow.device import place, resolve_device
from colaflow.modules.normalizer import MinMaxNormalizer
from colaflow.policies.base import ShapeMeta
from colaflow.policies.registry import build_method
from colaflow.training.trainer import TrainConfig, fit

RENDERED = (keys.POINT_CLOUD, keys.WRIST_IMAGE, keys.PIXELS)
RECIPES = str(Path(__file__).resolve().parent)


def ensure_demos(cfg: DictConfig) -> Path:
    """Collect the task's demonstrations unless a complete dataset is already there."""
    from collect_demos import collect  # recipes/ sits on sys.path when run as a script

    root = Path(cfg.data.dir)
    if dataset_state(root) != "complete" or cfg.data.overwrite:
        collect(cfg.task, cfg.data.episodes, root, overwrite=cfg.data.overwrite, max_attempts=cfg.data.max_attempts,
                seed0=cfg.data.seed0, episode_len=cfg.env.episode_len)
    return root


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
    missing = [k for k in obs_keys if k not in frames.keys()]
    if missing:
        raise KeyError(f"method {cfg.method.id!r} needs {missing}, which dataset {cfg.data.dir} lacks; "
                       "collect it with those modalities")
    frames, extra = apply_frame_transforms(frames.select(*obs_keys, keys.ACTION, keys.EPISODE),
                                           method.frame_transforms())
    obs_keys += extra
    train = WindowIndex(frames, obs_keys, cfg.env.n_obs_steps, shape_meta.horizon, episodes=train_eps)
    val = WindowIndex(frames, obs_keys, cfg.env.n_obs_steps, shape_meta.horizon, episodes=val_eps) if val_eps else None
    return method, train, val


def finished_run(cfg: DictConfig) -> dict | None:
    """The results of this exact run if ``out/results.json`` already holds them (``skip_finished``)."""
    from colaflow.eval.sweep import finished_results

    if not cfg.get("skip_finished", False):
        return None
    doc = finished_results(cfg.out, OmegaConf.to_container(cfg, resolve=True))
    if doc is not None:
        print(f"[{cfg.method.id} | {cfg.task} | seed {cfg.seed}] finished: {Path(cfg.out) / 'results.json'} "
              "matches this config; skipping (skip_finished=false redoes it)")
    return doc


def run(cfg: DictConfig) -> dict:
    done = finished_run(cfg)
    if done is not None:
        return done
    device = resolve_device(cfg.device)  # a bad device= fails here, before any work
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)  # initial weights; the trainer seeds its own streams
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    dataset = DemoDataset(ensure_demos(cfg))
    method, train_windows, val_windows = build(cfg, dataset)
    place(device, method, train_windows, val_windows)  # nothing moves on the CPU
    run_cfg = OmegaConf.to_container(cfg, resolve=True)
    meta = {"dataset": str(cfg.data.dir), "dataset_fingerprint": dataset.meta["fingerprint"],
            "modalities": [k for k in method.obs_keys if k in RENDERED], "obs_keys": list(method.obs_keys)}
    tcfg = TrainConfig(**{k: v for k, v in OmegaConf.to_container(cfg.train, resolve=True).items() if k != "resume"},
                       seed=cfg.seed)
    ckpt = out / "checkpoint"
    if not cfg.train.resume and ckpt.exists():
        raise FileExistsError(f"{ckpt} exists and train.resume=false; remove it or choose another out=")
    logger = CSVLogger(exp_name="train", log_dir=str(out / "logs"))
    t_train = time.perf_counter()
    summary = fit(method, train_windows, tcfg, ckpt, run_cfg, meta, val_windows=val_windows, logger=logger)
    train_s = time.perf_counter() - t_train
    print("training:", json.dumps({k: round(v, 6) for k, v in summary.items()}))

    from colaflow.eval.recipe import evaluate_checkpoint

    results = evaluate_checkpoint(ckpt, episodes=cfg.eval.episodes, seed0=cfg.eval.seed0, num_envs=cfg.eval.num_envs,
                                  out_dir=out, video_episodes=cfg.eval.video_episodes,
                                  latency_calls=cfg.eval.latency_calls, progress=cfg.eval.progress, device=cfg.device,
                                  extra={"train_summary": summary, "train_s": train_s})
    total = time.perf_counter() - t_start
    agg = results["aggregated"]
    print(f"[{cfg.method.id} | {cfg.task} | seed {cfg.seed}] success {agg['success_rate']:.2f} "
          f"({cfg.eval.episodes} episodes), latency median {agg['latency_ms_median']:.2f} ms "
          f"(p95 {agg['latency_ms_p95']:.2f}), smoothness {agg['smoothness_mean']:.4f}; "
          f"train {train_s:.0f} s, total {total:.0f} s -> {out}")
    return results


@hydra.main(version_base=None, config_path="configs", config_name="colaflow_offline")
def main(cfg: DictConfig) -> None:
    if RECIPES not in sys.path:  # a launcher's job process (submitit) starts without recipes/ on its path
        sys.path.insert(0, RECIPES)
    run(cfg)


if __name__ == "__main__":
    main()
