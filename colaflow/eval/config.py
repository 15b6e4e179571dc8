"""``EvalConfig``: the settings of a seeded evaluation, beside training's ``TrainConfig``.

Built once from the recipes' ``eval:`` section (``recipes/configs/colaflow_offline.yaml``,
``recipes/configs/evaluate.yaml``, whose ``episodes``, ``seed0`` and ``threads`` sit at the top
level) with `EvalConfig.from_dict`, and passed whole to ``colaflow.eval.recipe.run_evaluation``
and ``colaflow.eval.runner.evaluate``. Field names are the yaml keys; the protocol is
docs/evaluation.md.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from colaflow.errors import ConfigError
from colaflow.eval.latency import DEFAULT_WARMUP


@dataclass(frozen=True)
class EvalConfig:
    """How a policy is evaluated (paper: 50 seeded episodes per task; docs/evaluation.md)."""

    # episodes: episode i plays seed seed0 + i, in num_envs worker processes (same per-episode
    # results as a serial run); success_mode any | final, None: the suite's rule (envs.success_mode)
    episodes: int = 50
    seed0: int = 0
    num_envs: int = 1
    # batch_episodes: K > 1 steps K consecutive episodes in lockstep with one policy call on the batch per
    # step (each worker too; the same per-episode results up to float rounding); 1 plays one at a time
    batch_episodes: int = 1
    success_mode: str | None = None
    # timing: torch threads of the rollouts and the latency measurement (None keeps the current
    # count), timed chunk-policy calls at batch 1 after latency_warmup untimed ones, env steps timed
    # for the point-cloud preprocessing
    threads: int | None = None
    latency_calls: int = 50
    latency_warmup: int = DEFAULT_WARMUP
    pcd_steps: int = 30
    # artefacts: videos of the first video_episodes episodes (from `pixels`, else a render of
    # video_camera; None: the suite's global camera), the action and smoothness plots, a progress bar
    video_episodes: int = 0
    video_camera: str | None = None
    video_size: tuple[int, int] = (256, 256)
    plots: bool = True
    progress: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "video_size", tuple(self.video_size))
        if self.episodes < 1:
            raise ValueError(
                f"episodes must be >= 1, got {self.episodes}; an evaluation needs at least one episode"
            )
        if self.num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {self.num_envs}")
        if self.batch_episodes < 1:
            raise ValueError(f"batch_episodes must be >= 1 (1: one episode at a time), got {self.batch_episodes}")
        if self.success_mode not in (None, "any", "final"):
            raise ValueError(f"success_mode must be 'any' or 'final', got {self.success_mode!r}")

    @property
    def seeds(self) -> list[int]:
        """The episode seeds: ``seed0, seed0 + 1, ..., seed0 + episodes - 1``."""
        return [self.seed0 + i for i in range(self.episodes)]

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None = None, **overrides: Any) -> EvalConfig:
        """An ``EvalConfig`` from a config section (a dict or an omegaconf ``DictConfig``) and
        ``overrides``; an unknown key or a bad value is a ``ConfigError`` (one line naming it)."""
        given = {**dict(values or {}), **overrides}
        known = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(given) - set(known))
        if unknown:
            raise ConfigError(f"eval: unknown setting(s) {', '.join(unknown)}; the settings are {', '.join(known)}")
        ints = ("episodes", "seed0", "num_envs", "batch_episodes", "threads", "latency_calls", "latency_warmup", "pcd_steps",
                "video_episodes")
        try:
            cast = {k: (int(v) if k in ints and v is not None else v) for k, v in given.items()}
            for k in ("plots", "progress"):
                if k in cast:
                    cast[k] = bool(cast[k])
            if cast.get("video_size") is not None:
                cast["video_size"] = tuple(int(s) for s in cast["video_size"])
            return cls(**cast)
        except (TypeError, ValueError) as err:
            raise ConfigError(f"eval: {err}") from None

    def replace(self, **changes: Any) -> EvalConfig:
        """A copy with ``changes``."""
        return dataclasses.replace(self, **changes)
