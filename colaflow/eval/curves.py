"""Learning curves: evaluate a method's current (EMA) weights at fixed points during training.

A ``CurveProbe`` is called by the trainer (``colaflow.training.trainer.fit``) during the method's last
stage, every ``every_steps`` optimiser steps and/or every ``every_s`` seconds of training time (the
probe's own time is not counted). Each point records the step, the training seconds so far, the
held-out chunk MSE (``validation_metrics`` of the stage) and the closed-loop success over a fixed set
of seeded episodes (the same seeds at every point, disjoint from the final evaluation's by default).
The points go to ``results.json`` (``learning_curve``) and ``recipes/report.py`` plots them.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torchrl.envs import EnvBase

from colaflow.data.windows import WindowIndex
from colaflow.eval.runner import EpisodeRunner, latency_target
from colaflow.policies.base import PolicyMethod
from colaflow.runtime.executor import chunk_executor
from colaflow.runtime.gripper_snap import gripper_snap
from colaflow.runtime.inference_config import ExecutorConfig


@dataclass
class CurveProbe:
    """Closed-loop success and held-out chunk MSE of the method's weights at the moment of the call.

    Args:
        env_fn: builds one unbatched env of the task (with the run's observation history).
        seeds: the probe's episode seeds (fixed across points).
        success_mode: ``"any"`` or ``"final"`` (the task's rule).
        val_windows: held-out windows for the chunk MSE (None: no MSE).
        every_steps / every_s: probe period in optimiser steps / training seconds (0: off).
        executor: how the probe executes the chunks (the run's ``executor`` settings).
    """

    env_fn: Callable[[], EnvBase]
    seeds: list[int]
    success_mode: str = "any"
    val_windows: WindowIndex | None = None
    every_steps: int = 0
    every_s: float = 0.0
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)
    points: list[dict[str, Any]] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.every_steps < 0 or self.every_s < 0:
            raise ValueError(f"curve periods must be >= 0, got every_steps={self.every_steps}, every_s={self.every_s}")
        if not self.seeds and (self.every_steps or self.every_s):
            raise ValueError("a learning curve needs at least one probe episode (train.curve.episodes >= 1)")
        self._runner: EpisodeRunner | None = None
        self._next_s = self.every_s

    @property
    def enabled(self) -> bool:
        return bool(self.seeds) and (self.every_steps > 0 or self.every_s > 0)

    def due(self, step: int, train_s: float) -> bool:
        """Whether a point is due after optimiser step ``step`` at ``train_s`` training seconds."""
        if self.every_steps and step % self.every_steps == 0:
            return True
        return bool(self.every_s) and train_s >= self._next_s

    @torch.no_grad()
    def __call__(self, method: PolicyMethod, stage: str, step: int, global_step: int, train_s: float) -> dict:
        """Evaluate ``method`` as it is now (the trainer swaps the EMA weights in) and record a point."""
        t0 = time.perf_counter()
        while self.every_s and self._next_s <= train_s:
            self._next_s += self.every_s
        was_training = method.training
        method.eval()
        point: dict[str, Any] = {"stage": stage, "step": step, "global_step": global_step, "train_s": train_s}
        if self.val_windows is not None and len(self.val_windows):
            vals = [method.validation_metrics(stage, b)
                    for b in self.val_windows.batches(256, torch.Generator().manual_seed(0), drop_last=False)]
            for k in vals[0]:
                point[f"val_{k}"] = float(np.mean([v[k] for v in vals]))
        policy = chunk_executor(method.chunk_policy(seed=0), method.shape_meta.horizon, self.executor,
                                snap=gripper_snap(method, self.executor.snap_gripper))
        if self._runner is None:
            self._runner = EpisodeRunner(self.env_fn, policy, success_mode=self.success_mode)
        else:
            self._runner.policy, self._runner.target = policy, latency_target(policy)
        wins = [self._runner.run(s).success for s in self.seeds]
        point["success_rate"] = float(np.mean(wins))
        point["episodes"] = len(wins)
        point["probe_s"] = time.perf_counter() - t0
        method.train(was_training)
        self.points.append(point)
        return point

    def close(self) -> None:
        if self._runner is not None:
            self._runner.close()
            self._runner = None
