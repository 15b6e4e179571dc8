"""Export a trained checkpoint's chunk policy as a deployable ``torch.export`` program.

    python recipes/export_policy.py checkpoint=DIR            # -> DIR/../exported/policy.pt2 + policy.json
    python recipes/export_policy.py checkpoint=DIR out=FOLDER

``policy.pt2`` maps observation tensors (any batch, ``n_obs_steps`` frames) to the unnormalised
action chunk, FPS grouping and normalisation included; ``executor.pt2`` is the whole executor the
checkpoint was trained for (temporal ensemble or one chunk open loop, its state as inputs and
outputs; ``executor.replan_interval=`` / ``executor.temporal_ensemble=`` replace it). ``colaflow.deployable`` runs both with torch
alone. Before writing, both are checked against the eager policy. See docs/deployment.md.
"""

from __future__ import annotations

from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

import envs
from colaflow.errors import report_user_errors
from colaflow.export import export_checkpoint
from colaflow.io.checkpoint import read_meta
from colaflow.resolvers import check_recipe_config


def run(cfg: DictConfig) -> Path:
    check_recipe_config(cfg)  # before any value is read: ${oc.env:X} would copy the environment into policy.json
    if not cfg.checkpoint:
        raise ValueError("checkpoint=DIR is required (a folder written by training)")
    torch.set_num_threads(int(cfg.threads))
    out = Path(cfg.out) if cfg.out else Path(cfg.checkpoint).resolve().parent / "exported"
    task = read_meta(cfg.checkpoint).get("task")
    # a checkpoint older than task specs takes its simulated task's action box (the recipes wire envs in)
    spec = envs.task_spec(task) if task and task in envs.list_tasks() else None
    executor = {k: cfg.executor[k] for k in cfg.executor if not OmegaConf.is_missing(cfg.executor, k)}
    export_checkpoint(cfg.checkpoint, out, task_spec=spec, **executor)
    print(f"exported {cfg.checkpoint} -> {out / 'policy.pt2'}, {out / 'executor.pt2'} (+ policy.json)")
    return out


@hydra.main(version_base=None, config_path="configs", config_name="export_policy")
@report_user_errors
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
