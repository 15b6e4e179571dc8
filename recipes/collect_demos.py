"""Collect successful expert demonstrations into a TorchRL memmap dataset.

    python recipes/collect_demos.py task=metaworld/assembly-v3 episodes=30 out=DIR

Resumable: rerun the same command after a crash and it continues where it stopped. An existing
complete dataset is kept unless ``overwrite=true``.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from envs.collect import collect


@hydra.main(version_base=None, config_path="configs", config_name="collect_demos")
def main(cfg: DictConfig) -> None:
    collect(cfg.task, cfg.episodes, cfg.out, overwrite=cfg.overwrite, max_attempts=cfg.max_attempts,
            seed0=cfg.seed0, episode_len=cfg.episode_len, modalities=list(cfg.modalities), progress=cfg.progress)


if __name__ == "__main__":
    main()
