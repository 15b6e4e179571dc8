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
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.record.loggers.csv import CSVLogger

from colaflow.data.dataset import dataset_state
from colaflow.device import place, resolve_device
from colaflow.training.setup import build_run
from colaflow.training.trainer import TrainConfig, fit
from envs.collect import collect


def ensure_demos(cfg: DictConfig) -> Path:
    """Collect the task's demonstrations unless a complete dataset is already there."""
    root = Path(cfg.data.dir)
    if dataset_state(root) != "complete" or cfg.data.overwrite:
        collect(cfg.task, cfg.data.episodes, root, overwrite=cfg.data.overwrite, max_attempts=cfg.data.max_attempts,
                seed0=cfg.data.seed0, episode_len=cfg.env.episode_len)
    return root


def make_probe(cfg: DictConfig, modalities, val_windows):
    """The learning-curve probe of ``train.curve`` (None when off): fixed seeds, EMA weights, last stage."""
    c = cfg.train.get("curve")
    if c is None or not c.episodes or not (c.every_steps or c.every_s):
        return None
    import functools

    import envs
    from colaflow.eval.curves import CurveProbe

    env_fn = functools.partial(envs.make_env, cfg.task, n_obs_steps=cfg.env.n_obs_steps,
                               modalities=tuple(modalities))
    return CurveProbe(env_fn, [int(c.seed0) + i for i in range(int(c.episodes))], envs.success_mode(cfg.task),
                      val_windows, int(c.every_steps), float(c.every_s))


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
    run_cfg = OmegaConf.to_container(cfg, resolve=True)
    tr = build_run(run_cfg["method"], ensure_demos(cfg), n_obs_steps=cfg.env.n_obs_steps,
                   val_fraction=cfg.data.val_fraction, seed=cfg.seed)
    place(device, tr.method, tr.train, tr.val)  # nothing moves on the CPU
    tcfg = TrainConfig(**{k: v for k, v in OmegaConf.to_container(cfg.train, resolve=True).items()
                          if k not in ("resume", "curve")}, seed=cfg.seed)
    probe = make_probe(cfg, tr.meta["modalities"], tr.val)
    ckpt = out / "checkpoint"
    if not cfg.train.resume and ckpt.exists():
        raise FileExistsError(f"{ckpt} exists and train.resume=false; remove it or choose another out=")
    logger = CSVLogger(exp_name="train", log_dir=str(out / "logs"))
    t_train = time.perf_counter()
    try:
        summary = fit(tr.method, tr.train, tcfg, ckpt, run_cfg, tr.meta, val_windows=tr.val, logger=logger,
                      probe=probe)
    finally:
        if probe is not None:
            probe.close()
    train_s = time.perf_counter() - t_train
    curve = probe.points if probe is not None else []
    print("training:", json.dumps({k: round(v, 6) for k, v in summary.items()}))

    from colaflow.eval.recipe import evaluate_checkpoint

    results = evaluate_checkpoint(ckpt, episodes=cfg.eval.episodes, seed0=cfg.eval.seed0, num_envs=cfg.eval.num_envs,
                                  out_dir=out, video_episodes=cfg.eval.video_episodes,
                                  latency_calls=cfg.eval.latency_calls, progress=cfg.eval.progress, device=cfg.device,
                                  extra={"train_summary": summary, "train_s": train_s, "learning_curve": curve})
    total = time.perf_counter() - t_start
    agg = results["aggregated"]
    print(f"[{cfg.method.id} | {cfg.task} | seed {cfg.seed}] success {agg['success_rate']:.2f} "
          f"({cfg.eval.episodes} episodes), latency median {agg['latency_ms_median']:.2f} ms "
          f"(p95 {agg['latency_ms_p95']:.2f}), smoothness {agg['smoothness_mean']:.4f}; "
          f"train {train_s:.0f} s, total {total:.0f} s -> {out}")
    return results


@hydra.main(version_base=None, config_path="configs", config_name="colaflow_offline")
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
