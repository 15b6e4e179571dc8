"""Seeded evaluation: success, latency and smoothness of a checkpoint (or an expert) -> results.json.

    python recipes/evaluate.py checkpoint=DIR episodes=50
    python recipes/evaluate.py checkpoint=DIR eval.num_envs=2 eval.video_episodes=3
    python recipes/evaluate.py checkpoint=DIR sampling.noise_scale=0   # latent-flow methods: deterministic sampling
    python recipes/evaluate.py checkpoint=DIR executor.replan_interval=1 executor.temporal_ensemble=0  # ACT's temporal ensemble (the main job's default)
    python recipes/evaluate.py checkpoint=DIR executor.replan_interval=8 executor.temporal_ensemble=null  # the paper's: 8 actions of one chunk
    python recipes/evaluate.py checkpoint=DIR executor.replan_interval=4  # re-plan every 4 steps
    python recipes/evaluate.py checkpoint=DIR sampling.sample_steps=10 sampling.sampler=euler  # latent-flow methods: 10 Euler steps
    python recipes/evaluate.py checkpoint=DIR sampling.sample_steps=4 sampling.sampler=euler sampling.candidates=16  # keep the chunk continuing the last
    python recipes/evaluate.py checkpoint=DIR sampling.sample_steps=4 sampling.sampler=euler sampling.candidates=16 sampling.select=mode  # the samples' medoid
    python recipes/evaluate.py policy=expert task=metaworld/door-open-v3 episodes=20
    python recipes/evaluate.py checkpoint=DIR task=OTHER allow_task_mismatch=true   # on another task, recorded

Writes results.json (schema in docs/evaluation.md), actions.npz, plots and videos into
``out_dir`` and prints a one-line summary and a small table. The ``executor.`` and ``sampling.`` settings
replace the checkpoint's (``colaflow.load_policy``'s keywords of the same names); those left ``???`` keep it.
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

import envs
from colaflow.errors import ConfigError, report_user_errors
from colaflow.eval.config import EvalConfig
from colaflow.eval.recipe import evaluate_checkpoint, evaluate_expert
from colaflow.loggers import close_logger, log_scalars, make_logger
from colaflow.resolvers import check_recipe_config
from colaflow.runtime.inference_config import check_settings
from colaflow.training.config_schema import check_command_line
from colaflow.training.run_config import check_int, check_logger
from colaflow.training.train_state import trained_steps


def check_task(task: str) -> str:
    """A simulated task's name (``envs.list_tasks()``); anything else, paths included, is a ``ConfigError``."""
    try:
        envs.parse_task(str(task))
    except ValueError as err:
        raise ConfigError(f"task={task!r}: {err}") from None
    return task


def check_options(cfg: DictConfig) -> None:
    """Every setting of this recipe checked before anything is loaded or written (one line each)."""
    check_int(cfg.episodes, "episodes", 1, hint=": an evaluation needs at least one episode")
    check_int(cfg.seed0, "seed0", 0)
    check_int(cfg.threads, "threads", 1)
    check_logger(cfg.logger)
    for group in ("executor", "sampling"):  # the inference settings' ranges, checked where they are used too
        given = {k: cfg[group][k] for k in cfg[group] if not OmegaConf.is_missing(cfg[group], k)}
        try:
            check_settings(given, prefix=f"{group}.")
        except ValueError as err:
            raise ConfigError(str(err)) from None


def run(cfg: DictConfig) -> dict:
    check_recipe_config(cfg)  # before any value is read: ${oc.env:X} would copy the environment into results.json
    check_options(cfg)
    torch.set_num_threads(int(cfg.threads))
    eval_cfg = EvalConfig.from_dict(cfg.eval, episodes=cfg.episodes, seed0=cfg.seed0, threads=cfg.threads)
    env_overrides = {k: v for k, v in OmegaConf.to_container(cfg.env, resolve=True).items() if v is not None}
    if cfg.task is not None:
        check_task(cfg.task)
    if cfg.policy == "expert":
        if not cfg.task:
            raise ConfigError("policy=expert needs task=..., e.g. task=metaworld/door-open-v3")
        out = cfg.out_dir or Path("outputs/eval/expert") / cfg.task
        return log_results(cfg, out, evaluate_expert(
            cfg.task, eval_cfg, simulator=envs, out_dir=out, env_overrides=env_overrides,
            config=plain_config(cfg),
        ))
    if cfg.policy != "checkpoint":
        raise ConfigError(
            f"policy={cfg.policy!r}: choose policy=checkpoint (with checkpoint=DIR) or policy=expert"
        )
    if not cfg.checkpoint:
        raise ConfigError(
            "checkpoint=DIR is required (a folder written by training), or use policy=expert task=..."
        )
    out = cfg.out_dir or Path(cfg.checkpoint).resolve().parent / "eval"
    return log_results(cfg, out, evaluate_checkpoint(cfg.checkpoint, eval_cfg, simulator=envs, out_dir=out, task=cfg.task,
                                                     env_overrides=env_overrides, device=cfg.device,
                                                     settings=given_settings(cfg),
                                                     allow_task_mismatch=bool(cfg.allow_task_mismatch)),
                       step=trained_steps(cfg.checkpoint))


def given_settings(cfg: DictConfig) -> dict:
    """The ``executor.`` and ``sampling.`` settings the command line gave (those left ``???`` keep the checkpoint's)."""
    return {k: cfg[group][k] for group in ("executor", "sampling") for k in cfg[group]
            if not OmegaConf.is_missing(cfg[group], k)}


def plain_config(cfg: DictConfig) -> dict:
    """The resolved config without the inference settings left to the checkpoint (``???``)."""
    out = OmegaConf.to_container(cfg, resolve=True)
    for group in ("executor", "sampling"):
        out[group] = {k: v for k, v in out[group].items() if not OmegaConf.is_missing(cfg[group], k)}
    return out


def log_results(cfg: DictConfig, out: str | Path, results: dict, step: int = 0) -> dict:
    """Aggregated metrics to the chosen logger (``logger=csv|tensorboard|wandb``, under ``out/logs``), at ``step``
    (a checkpoint's trained steps, so they sit at the training step they belong to)."""
    logger = make_logger(cfg.logger, Path(out) / "logs", "eval", config=plain_config(cfg))
    log_scalars(logger, results["aggregated"], step=step, prefix="eval/")
    close_logger(logger)
    return results


@hydra.main(version_base=None, config_path="configs", config_name="evaluate")
@report_user_errors
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    report_user_errors(check_command_line)("evaluate", sys.argv[1:])  # a bad key: one line, exit 2
    main()
