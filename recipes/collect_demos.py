"""Collect successful expert demonstrations into a TorchRL memmap dataset.

    python recipes/collect_demos.py task=metaworld/assembly-v3 episodes=30 out=DIR

Resumable: rerun the same command after a crash and it continues where it stopped. An existing
complete dataset is kept unless ``overwrite=true``.
"""

from __future__ import annotations

from pathlib import Path

import hydra
from omegaconf import DictConfig

from colaflow.errors import report_user_errors
from colaflow.loggers import close_logger, log_scalars, make_logger
from colaflow.resolvers import check_recipe_config
from envs.collect import collect


@hydra.main(version_base=None, config_path="configs", config_name="collect_demos")
@report_user_errors
def main(cfg: DictConfig) -> None:
    check_recipe_config(cfg)  # before any value is read: ${oc.env:X} would copy the environment into the dataset
    meta = collect(cfg.task, cfg.episodes, cfg.out, overwrite=cfg.overwrite, max_attempts=cfg.max_attempts,
                   seed0=cfg.seed0, episode_len=cfg.episode_len, modalities=list(cfg.modalities),
                   n_points=cfg.n_points, focus_points=cfg.focus_points, focus_radius=cfg.focus_radius,
                   action_noise=cfg.action_noise, noise_hold=cfg.noise_hold,
                   progress=cfg.progress)
    if cfg.logger != "none":  # the dataset folder holds the dataset only: logs go beside it
        logger = make_logger(cfg.logger, Path(f"{cfg.out}_logs"), "collect")
        log_scalars(logger, {k: meta[k] for k in ("n_episodes", "n_frames", "attempts")}, prefix="collect/")
        close_logger(logger)


if __name__ == "__main__":
    main()
