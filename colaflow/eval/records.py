"""What an evaluation produces, as data: one record per seeded episode and the run's result.

Kept apart from the runner (which fills them) and from ``results`` (which writes them as
results.json, docs/evaluation.md), so neither imports the other.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tensordict import TensorDictBase


@dataclass
class EpisodeRecord:
    """What one seeded episode produced. ``actions`` are the executed actions in env units."""

    seed: int
    success: bool
    steps: int
    actions: np.ndarray  # [steps, A]
    chunk_latency_ms: list[float]  # every chunk-policy call of the episode, as timed in the rollout
    smoothness: dict[str, float] | None  # see colaflow.eval.metrics.smoothness; None below 4 steps
    success_steps: list[int] = field(default_factory=list)  # steps (1-based) whose success flag was set
    objects_placed: int | None = None  # final `objects_placed` of a multi-object task, else None
    info: dict[str, Any] = field(default_factory=dict)  # episode_info() of the env's transforms
    frames: np.ndarray | None = None  # [steps + 1, H, W, 3] uint8 when recorded
    observations: list[TensorDictBase] | None = None  # recorded chunk-policy inputs (first episode)
    clipped_actions: int | None = None  # actions the policy's ActionClip stage had to clip (None: no such stage)
    counted_actions: int | None = None  # actions that stage saw (the executed part of each chunk)
    held_chunks: int | None = None  # non-finite chunks replaced by the hold chunk (None: the policy cannot)
    held_actions: int | None = None  # executed actions of those chunks (None: no ActionClip stage)


@dataclass
class EvalResult:
    """Per-episode records, latency figures and the settings of one evaluation."""

    episodes: list[EpisodeRecord]
    latency: dict[str, Any] | None  # measure_latency on recorded observations (the reported figure)
    pcd_latency: dict[str, Any] | None  # point-cloud preprocessing per step; None without a point cloud
    rollout_latency: dict[str, Any] | None  # in-rollout chunk-call times after warm-up (serial runs only)
    eval_s: float
    settings: dict[str, Any]

    @property
    def success_rate(self) -> float:
        return float(np.mean([e.success for e in self.episodes]))

    def aggregated(self) -> dict[str, Any]:
        """The ``aggregated`` block of results.json (docs/evaluation.md lists every field)."""
        scores = [e.smoothness for e in self.episodes if e.smoothness is not None]

        def mean_of(name: str) -> float | None:
            return float(np.mean([s[name] for s in scores])) if scores else None

        smooth = [s["smoothness"] for s in scores]
        counted = [e for e in self.episodes if e.counted_actions]
        clip_fraction = (sum(e.clipped_actions for e in counted) / sum(e.counted_actions for e in counted)
                         if counted else None)
        held = [e for e in self.episodes if e.held_chunks is not None]
        placed = [e.objects_placed for e in self.episodes if e.objects_placed is not None]
        stopped = [e.info.get("protective_stop") is not None for e in self.episodes]
        lat, pcd, roll = self.latency or {}, self.pcd_latency or {}, self.rollout_latency or {}
        return {
            "pc_success": 100.0 * self.success_rate,
            "success_rate": self.success_rate,
            "latency_ms_median": lat.get("median_ms"),
            "latency_ms_p95": lat.get("p95_ms"),
            "smoothness_mean": float(np.mean(smooth)) if smooth else None,
            "smoothness_max": float(np.max(smooth)) if smooth else None,
            "eval_s": self.eval_s,
            "smoothness_std": float(np.std(smooth)) if smooth else None,
            "s_jerk_mean": mean_of("s_jerk"),
            "s_freq_mean": mean_of("s_freq"),
            "jerk_phys_mean": mean_of("jerk_phys"),
            "steps_mean": float(np.mean([e.steps for e in self.episodes])),
            "objects_placed_mean": float(np.mean(placed)) if placed else None,
            "protective_stops": int(sum(stopped)),
            "failures_other": int(sum(not e.success and not s for e, s in zip(self.episodes, stopped, strict=True))),
            "perturbed_episodes": int(sum(e.info.get("perturbation") is not None for e in self.episodes)),
            "latency_ms_mean": lat.get("mean_ms"),
            "pcd_latency_ms_median": pcd.get("median_ms"),
            "pcd_latency_ms_p95": pcd.get("p95_ms"),
            "rollout_latency_ms_median": roll.get("median_ms"),
            "rollout_latency_ms_p95": roll.get("p95_ms"),
            "action_clip_fraction": clip_fraction,
            "held_chunks": int(sum(e.held_chunks for e in held)) if held else None,
            "held_actions": (int(sum(e.held_actions for e in held if e.held_actions is not None))
                             if any(e.held_actions is not None for e in held) else None),
            "held_episodes": int(sum(e.held_chunks > 0 for e in held)) if held else None,
            "held_successes": int(sum(e.held_chunks > 0 and e.success for e in held)) if held else None,
        }
