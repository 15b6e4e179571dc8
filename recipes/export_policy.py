"""Export a trained checkpoint's chunk policy as a deployable ``torch.export`` program.

    python recipes/export_policy.py checkpoint=DIR            # -> DIR/../exported/policy.pt2 + policy.json
    python recipes/export_policy.py checkpoint=DIR out=FOLDER

The program maps observation tensors (batch 1, ``n_obs_steps`` frames) to the unnormalised
action chunk, FPS grouping and normalisation included; ``colaflow.deployable.load_exported``
runs it with torch alone. Before writing, the exported program is checked against the eager
policy on the checkpoint's own task observation. See docs/deployment.md.
"""

from __future__ import annotations

from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig

from colaflow.export import export_checkpoint


def run(cfg: DictConfig) -> Path:
    if not cfg.checkpoint:
        raise ValueError("checkpoint=DIR is required (a folder written by training)")
    torch.set_num_threads(int(cfg.threads))
    out = Path(cfg.out) if cfg.out else Path(cfg.checkpoint).resolve().parent / "exported"
    export_checkpoint(cfg.checkpoint, out)
    print(f"exported {cfg.checkpoint} -> {out / 'policy.pt2'} (+ policy.json)")
    return out


@hydra.main(version_base=None, config_path="configs", config_name="export_policy")
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
