"""Fixed-seed behaviour fingerprint of every method: per-step training losses and one chunk.

    PYTHONPATH=. nice -n 19 .venv/bin/python benchmarks/behaviour_fingerprint.py DATASET OUT.json [--steps 3]
    .venv/bin/python benchmarks/behaviour_fingerprint.py --compare BEFORE.json AFTER.json

For each method config in ``recipes/configs/method/`` (with tiny widths, as the tests use), builds
the method on a real demonstration dataset, trains ``--steps`` steps per stage at batch 4 (seed 0,
every step logged), then writes the chunk the chunk policy (seed 0) predicts for two fixed
training observations. The gripper's action dims come from the dataset's meta, as in a training run.
Two runs of the same code give the same JSON, so comparing the file from
before and after a refactor shows whether behaviour changed (``--compare A.json B.json``).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import torch

import envs
from colaflow import keys
from colaflow.data.dataset import DemoDataset
from colaflow.data.windows import WindowIndex, apply_frame_transforms, minmax_stats
from colaflow.modules.normalizer import MinMaxNormalizer
from colaflow.policies.base import ShapeMeta
from colaflow.policies.registry import build_method
from colaflow.training.config_schema import compose_method_config
from colaflow.training.setup import gripper_dims_of
from colaflow.training.trainer import TrainConfig, fit

CONFIGS = Path(__file__).resolve().parents[1] / "recipes" / "configs" / "method"
UNET_TINY = {"down_dims": [16, 32], "diffusion_step_embed_dim": 16}
LATENT_TINY = {"latent_dim": 4, "dec_hidden_dim": 16, "local_dim": 16, "center_dim": 8, "pcd_channels": 16,
               "pcd_blocks": 1, "n_groups": 16, "group_size": 8, "vel_hidden_dim": 16, "vel_blocks": 1,
               "time_dim": 8}
TINY = {
    "colaflow": {**LATENT_TINY, "enc_embed_dim": 16, "enc_hidden_dim": 16, "wrist_weights": None},
    "colaflow_nowrist": {**LATENT_TINY, "enc_embed_dim": 16, "enc_hidden_dim": 16},
    "colaflow_paper": {**LATENT_TINY, "enc_embed_dim": 16, "enc_hidden_dim": 16, "wrist_weights": None},
    "colaflow_nowrist_paper": {**LATENT_TINY, "enc_embed_dim": 16, "enc_hidden_dim": 16},
    "colaflow_dp3enc": {**LATENT_TINY, "enc_embed_dim": 16, "enc_hidden_dim": 16, "wrist": False},
    "vqflow": {**LATENT_TINY, "enc_hidden_dim": 16, "codebook_size": 16},
    "dp": UNET_TINY,
    "dp3": UNET_TINY,
    "idp3": {**UNET_TINY, "idp3_h_dim": 16},
    "flowpolicy": UNET_TINY,
    "mp1": UNET_TINY,
    "rdp": {**UNET_TINY, "fast_dim": 8},
    "rdp_vq": {**UNET_TINY, "fast_dim": 8},
}
OBS = [keys.AGENT_POS, keys.POINT_CLOUD, keys.WRIST_IMAGE, keys.PIXELS]


class StepLog:
    """A logger keeping every ``log_scalar`` call (the trainer logs each step with ``log_every=1``)."""

    def __init__(self) -> None:
        self.rows: list[tuple[str, float, int]] = []

    def log_scalar(self, name: str, value: float, step: int) -> None:
        self.rows.append((name, float(value), int(step)))


def fingerprint(cfg_id: str, frames, steps: int, gripper_dims: tuple[int, ...] = ()) -> dict:
    cfg = {**compose_method_config(cfg_id, CONFIGS.parent), **TINY[cfg_id]}
    torch.manual_seed(0)
    sm = ShapeMeta(action_dim=frames.get(keys.ACTION).shape[-1], agent_pos_dim=frames.get(keys.AGENT_POS).shape[-1],
                   n_obs_steps=2, gripper_dims=gripper_dims)
    normalizer = MinMaxNormalizer(minmax_stats(frames, [keys.AGENT_POS, keys.ACTION, keys.POINT_CLOUD]))
    method = build_method(cfg, sm, normalizer)
    obs_keys = list(method.obs_keys)
    tf_frames, extra = apply_frame_transforms(frames.select(*obs_keys, keys.ACTION, keys.EPISODE),
                                              method.frame_transforms())
    windows = WindowIndex(tf_frames, obs_keys + extra, 2, sm.horizon)
    log = StepLog()
    tcfg = TrainConfig(steps={s: steps for s in method.stages}, batch_size=4, log_every=1, seed=0)
    with tempfile.TemporaryDirectory() as tmp:
        summary = fit(method, windows, tcfg, Path(tmp) / "ckpt", {"task": "fingerprint", "method": cfg, "seed": 0},
                      {}, logger=log, progress=False)
    per_step = [(n, v, s) for n, v, s in log.rows if "/loss_" in n]
    raw = WindowIndex(frames, OBS, 2, sm.horizon).get(torch.tensor([3, 40]))
    chunk = method.chunk_policy(seed=0)(raw.select(*obs_keys)).get(keys.ACTION_CHUNK)
    return {"stages": list(method.stages), "losses": per_step,
            "final": {k: v for k, v in summary.items() if "/loss_" in k},
            "chunk_sum": float(chunk.double().sum()), "chunk": chunk.flatten().tolist()}


def compare(a: Path, b: Path) -> int:
    """Print each method's first loss, last loss and chunk sums; exit 1 on any difference (stage names aside)."""
    fa, fb = json.loads(a.read_text()), json.loads(b.read_text())

    def values(rows: list) -> list:  # (term, value, step): a renamed stage keeps its numbers
        return [(n.split("/", 1)[1], v, s) for n, v, s in rows]

    bad = 0
    for m in fa:
        after = fb.get(m, {})
        same = values(fa[m]["losses"]) == values(after.get("losses", [])) and fa[m]["chunk"] == after.get("chunk")
        bad += not same
        print(f"{m:18s} steps {len(fa[m]['losses']):3d}  first {fa[m]['losses'][0][1]:.9g}  "
              f"last {fa[m]['losses'][-1][1]:.9g}  chunk_sum {fa[m]['chunk_sum']:.9g} | "
              f"after chunk_sum {after.get('chunk_sum', float('nan')):.9g}  {'identical' if same else 'DIFFERENT'}"
              + (f" (stages {fa[m]['stages']} -> {after.get('stages')})" if fa[m]["stages"] != after.get("stages") else ""))
    return int(bad > 0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path, help="dataset folder (or, with --compare, the 'before' JSON)")
    ap.add_argument("out", type=Path, help="JSON to write (or, with --compare, the 'after' JSON)")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--methods", nargs="*", default=list(TINY))
    ap.add_argument("--compare", action="store_true")
    args = ap.parse_args()
    if args.compare:
        return compare(args.data, args.out)
    torch.set_num_threads(1)
    dataset = DemoDataset(args.data)
    frames, grip = dataset.frames, gripper_dims_of(dataset.meta, envs.fill_task_spec(dataset.meta))  # as a run reads them
    result = {m: fingerprint(m, frames, args.steps, grip) for m in args.methods}
    args.out.write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out} ({len(result)} methods)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
