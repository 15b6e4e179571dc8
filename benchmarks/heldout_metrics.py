"""Held-out metrics of a trained checkpoint on the episodes its run did not train on.

    python benchmarks/heldout_metrics.py outputs/trial1/checkpoint [--split train] [--data DIR]

Rebuilds the run's train/validation split (``data.val_fraction``, ``seed``) from its config and
reports ``method.validation_metrics`` per stage (CoLA-Flow: stage-1 reconstruction MSE of the
posterior mean, stage-2 one-step chunk MSE; normalised actions, padded steps excluded).
``--split train`` reports the same metrics on the training episodes: a small gap to the held-out
figure means the stage under-fits, a large one that it over-fits. ``--data`` reads the demonstrations
from another folder than the checkpoint's ``data.dir`` (a moved dataset).
"""

from __future__ import annotations

import argparse
import json

import torch

from colaflow.data.dataset import DemoDataset
from colaflow.io.checkpoint import load_checkpoint
from colaflow.training.setup import split_windows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("--split", choices=("val", "train"), default="val",
                   help="the episodes scored: held out (default) or trained on")
    p.add_argument("--data", default=None, help="the demonstrations (default: the checkpoint's data.dir)")
    args = p.parse_args()
    method, cfg, meta = load_checkpoint(args.checkpoint)
    if not hasattr(method, "validation_metrics"):
        raise SystemExit(f"method {meta['method']!r} reports no validation metrics")
    data_cfg = cfg.get("data") or {}
    data = args.data if args.data is not None else data_cfg.get("dir")
    if data is None:
        raise SystemExit(f"{args.checkpoint}: the checkpoint records no data.dir; pass the demonstrations with --data DIR")
    ds = DemoDataset(data)
    if ds.meta["fingerprint"] != meta.get("dataset_fingerprint"):
        raise SystemExit(f"the dataset at {data} is not the one this checkpoint was trained on (fingerprint differs)")
    train, val = split_windows(method, ds.frames, ds.meta["n_episodes"], data_cfg.get("val_fraction", 0.0),
                               cfg["seed"])
    windows = val if args.split == "val" else train
    if windows is None:
        raise SystemExit(f"{args.checkpoint}: its run held out no episodes (data.val_fraction=0), so there is no "
                         "held-out split to score; use --split train, or train with data.val_fraction > 0")
    out = {"checkpoint": args.checkpoint, "split": args.split, "episodes": windows.episodes, "windows": len(windows)}
    with torch.no_grad():
        for stage in method.stages:
            vals = [method.validation_metrics(stage, b)
                    for b in windows.batches(256, torch.Generator().manual_seed(0), drop_last=False)]
            for k in vals[0]:
                out[f"{stage}/{k}"] = sum(v[k] for v in vals) / len(vals)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
