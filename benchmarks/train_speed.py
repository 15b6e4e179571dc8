"""Training speed per stage in full precision and with bf16 autocast (``train.amp=true``), interleaved in one process.

    python benchmarks/train_speed.py DATA_DIR [--method colaflow_nowrist] [--steps 40] [--rounds 3] [--threads 1]
        [--out FILE.md]

Each round trains the method as the main job builds it (``colaflow.training.setup.build_run`` on the dataset at
``DATA_DIR``, two observation frames, the main job's ``train:`` section) for ``--steps`` optimiser steps per stage,
once in full precision and once with bf16 autocast of the forward and loss (``TrainConfig.amp``), the order
alternating by round, each into a fresh temporary folder; the trainer's summary gives each stage's samples per
second. The table gives, per stage, the median over rounds of each precision and their ratio. Why: the flow
stage's cost is the point-cloud encoder's linear layers (docs/findings.md, "On grasp tasks the default closes
early or does not place; no switch tried fixes it"), which a CPU with bf16 instructions runs faster; whether bf16
changes what is learnt is a question for seed-paired runs, not for this benchmark.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import shlex
import statistics
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "recipes" / "configs"


def train_section() -> dict:
    """The main job's ``train:`` section as the recipe composes it."""
    from omegaconf import OmegaConf

    from colaflow.training.config_schema import compose

    return OmegaConf.to_container(compose("colaflow_offline", [], CONFIGS).train, resolve=True)


def stage_speeds(data: Path, method_cfg: dict, train: dict, steps: int, amp: bool, seed: int = 0) -> dict[str, float]:
    """Samples per second of each stage of one short training run (``steps`` per stage, the rest of the ``train:``
    section ``train``) on ``data``."""
    import json

    import envs
    from colaflow.training.setup import build_run
    from colaflow.training.trainer import TrainConfig, fit

    spec = envs.fill_task_spec(json.loads((data / "meta.json").read_text()))  # as the main job fills an older dataset's
    run = build_run(method_cfg, data, n_obs_steps=2, task_spec=spec)
    cfg = dataclasses.replace(TrainConfig.from_section(train, seed=seed), amp=amp,
                              steps={s: steps for s in run.method.stages}, budget_s=None, checkpoint_every=10 ** 9,
                              log_every=10 ** 9)
    with tempfile.TemporaryDirectory() as tmp:
        summary = fit(run.method, run.train, cfg, Path(tmp) / "checkpoint", {"method": method_cfg, "seed": seed},
                      run.meta, progress=False)
    return {s: float(summary[f"{s}/samples_per_s"]) for s in run.method.stages}


def table(rounds: list[dict[bool, dict[str, float]]], batch: int) -> str:
    stages = list(rounds[0][False])
    lines = ["| stage | full precision: s / step | bf16 autocast: s / step | bf16 / full |", "|---|---:|---:|---:|"]
    for s in stages:
        full = statistics.median(batch / r[False][s] for r in rounds)
        bf16 = statistics.median(batch / r[True][s] for r in rounds)
        lines.append(f"| {s} | {full:.4f} | {bf16:.4f} | {bf16 / full:.2f}x |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> str:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("data", type=Path, help="a dataset folder (recipes/collect_demos.py)")
    p.add_argument("--method", default="colaflow_nowrist", help="a method config id (recipes/configs/method/)")
    p.add_argument("--steps", type=int, default=40, help="optimiser steps per stage and run")
    p.add_argument("--rounds", type=int, default=3, help="runs of each precision, interleaved")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=None, help="also write the table (and its command) to this file")
    a = p.parse_args(argv)
    if a.steps < 1 or a.rounds < 1 or a.threads < 1:
        raise SystemExit("--steps, --rounds and --threads must be >= 1")
    if not (a.data / "meta.json").is_file():
        raise SystemExit(f"{a.data} is not a dataset folder (no meta.json); collect one with recipes/collect_demos.py")
    os.environ.setdefault("MUJOCO_GL", "egl")
    torch.set_num_threads(a.threads)
    from colaflow.training.config_schema import compose_method_config

    method_cfg = compose_method_config(a.method, CONFIGS)
    train = train_section()
    batch = int(train["batch_size"])
    rounds = []
    for r in range(a.rounds):
        speeds = {}
        for amp in ((False, True) if r % 2 == 0 else (True, False)):
            speeds[amp] = stage_speeds(a.data, method_cfg, train, a.steps, amp)
            print(f"round {r} {'bf16' if amp else 'full'}: " + ", ".join(f"{s} {v:.0f} samples/s"
                                                                     for s, v in speeds[amp].items()), flush=True)
        rounds.append(speeds)
    text = (f"{a.method} on {a.data.name}, batch {batch}, {a.steps} steps per stage, {a.rounds} interleaved rounds, "
            f"{a.threads} thread(s), {platform.processor() or platform.machine()}, load {os.getloadavg()[0]:.1f}\n\n"
            + table(rounds, batch) + "\n\n`python benchmarks/train_speed.py "
            + shlex.join(sys.argv[1:] if argv is None else argv) + "`\n")
    if a.out is not None:
        a.out.write_text(text)
    print(text)
    return text


if __name__ == "__main__":
    main()
