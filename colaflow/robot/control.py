"""The fixed-rate control loop: a chunk-executing policy on a ``Robot``, with safety stops and recording.

Each control period: observe, stop if any reading is older than ``stale_after_s`` on the robot's
clock (or has not advanced since the previous step), build the policy input
(``ObservationBuilder``: NaN/inf stops the loop), run the policy (a ``ChunkExecutor``: a new chunk
every ``replan_interval`` steps), stop on a non-finite action or when the policy (its ``ActionClip``, or
the exported executor's ``held`` flag) replaced a non-finite chunk by its hold chunk, clip the action into the configured box, send it,
then sleep to the next tick. Every stop calls ``robot.stop()`` (hold still) before the episode
ends; so does a robot call or a policy that raises, whose error then ends the run (``RobotError``
for the robot's). Per-step latency (observation read to
action sent) and deadline misses (a step longer than the period) are measured and logged.
Every step is recorded; ``EpisodeRecorder`` writes the episodes as a dataset that
``recipes/colaflow_offline.py data.dir=...`` trains on. See docs/deployment.md.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from colaflow import keys
from colaflow.data.dataset import DemoWriter
from colaflow.errors import ColaflowError
from colaflow.robot.interface import Robot, RobotObservation
from colaflow.robot.observation import ObservationBuilder, ObservationError
from colaflow.runtime.action_clip import hold_counters


class SafetyStop(RuntimeError):
    """The loop stopped before acting on bad input (stale or non-finite observation, non-finite action)."""


class RobotError(ColaflowError, RuntimeError):
    """A call of the robot (``reset``, ``observe``, ``act``) raised; ``robot.stop()`` was called first.
    ``where`` says which call, in which step; the original error is the ``__cause__``."""

    def __init__(self, message: str, where: str):
        super().__init__(message)
        self.where = where


def _robot_call(robot: Robot, name: str, step: int, *args: Any) -> Any:
    """``robot.<name>(*args)``; an exception becomes a ``RobotError`` naming the call and the step."""
    try:
        return getattr(robot, name)(*args)
    except Exception as err:
        where = f"robot.{name}() at step {step}"
        raise RobotError(f"{where} raised {type(err).__name__}: {err}", where) from err


def stop_robot(robot: Robot) -> str | None:
    """``robot.stop()``; returns what went wrong if the stop itself raised (never raises: it runs while
    another error is handled)."""
    try:
        robot.stop()
    except Exception as err:  # the robot's own failure; the caller reports it with the first one
        return f"robot.stop() raised {type(err).__name__}: {err}"
    return None


@dataclass
class LoopConfig:
    """Settings of ``run_episode``.

    Args:
        control_hz: loop rate (default: the robot's ``control_hz``).
        max_steps: step limit of an episode.
        realtime: sleep to hold the rate (a real arm); ``False`` runs steps back to back (simulation
            tests), latency and deadline misses are still measured against the period.
        stale_after_s: stop when the oldest reading of an observation is older than this on the
            robot's clock (default: two control periods).
        action_low, action_high: the action box (default: the robot's); actions are clipped into it.
        stop_on_success: end the episode at the first step the robot reports success.
    """

    control_hz: float | None = None
    max_steps: int = 200
    realtime: bool = True
    stale_after_s: float | None = None
    action_low: Sequence[float] | None = None
    action_high: Sequence[float] | None = None
    stop_on_success: bool = True


@dataclass
class EpisodeReport:
    """What one episode did: steps, success, stop reason, per-step latency (ms) and deadline misses."""

    seed: int | None
    steps: int
    success: bool
    stop_reason: str  # "success", "done", "max_steps" or "safety: ..."
    latency_ms: list[float] = field(default_factory=list)
    deadline_misses: int = 0
    clipped_steps: int = 0
    period_ms: float = 0.0

    def summary(self) -> dict[str, Any]:
        lat = np.asarray(self.latency_ms) if self.latency_ms else np.zeros(1)
        return {"seed": self.seed, "steps": self.steps, "success": self.success, "stop_reason": self.stop_reason,
                "latency_ms_median": float(np.median(lat)), "latency_ms_p95": float(np.percentile(lat, 95)),
                "latency_ms_max": float(lat.max()), "deadline_misses": self.deadline_misses,
                "clipped_steps": self.clipped_steps, "period_ms": self.period_ms}


def check_fresh(obs: RobotObservation, now: float, stale_after_s: float, previous: float | None) -> None:
    """SafetyStop if a reading is older than ``stale_after_s`` or the observation did not advance."""
    age = now - obs.oldest_timestamp()
    if age > stale_after_s:
        raise SafetyStop(f"stale observation: oldest reading is {age * 1e3:.1f} ms old (limit {stale_after_s * 1e3:.1f} ms)")
    if previous is not None and obs.timestamp <= previous:
        raise SafetyStop(f"observation did not advance: timestamp {obs.timestamp:.4f} s after {previous:.4f} s")


def run_episode(robot: Robot, policy: Callable[[TensorDictBase], TensorDictBase], builder: ObservationBuilder,
                cfg: LoopConfig, *, seed: int | None = None, on_step: Callable[[dict[str, Any]], None] | None = None,
                frames: list[TensorDict] | None = None) -> EpisodeReport:
    """Run one episode (module docstring). ``frames`` (if given) receives one dataset frame per step;
    ``on_step`` receives each step's ``{step, latency_ms, deadline_miss, clipped}``."""
    hz = float(cfg.control_hz or robot.control_hz)
    period = 1.0 / hz
    stale = cfg.stale_after_s if cfg.stale_after_s is not None else 2.0 * period
    low = np.asarray(cfg.action_low if cfg.action_low is not None else robot.action_low, dtype=np.float32)
    high = np.asarray(cfg.action_high if cfg.action_high is not None else robot.action_high, dtype=np.float32)
    if np.any(low > high):
        raise ValueError(f"action limits need low <= high, got low={low.tolist()}, high={high.tolist()}")
    report = EpisodeReport(seed=seed, steps=0, success=False, stop_reason="max_steps", period_ms=period * 1e3)
    builder.reset()
    try:
        _run_steps(robot, policy, builder, cfg, report, period, stale, low, high, seed, on_step, frames)
    except BaseException:  # the robot, the policy or Ctrl-C: hold still first, then let the caller report it
        stop_robot(robot)
        raise
    if frames:
        frames[-1].set(("next", keys.SUCCESS), torch.tensor([report.success]))
        frames[-1].set(("next", keys.DONE), torch.tensor([True]))
    return report


def _run_steps(robot: Robot, policy: Callable[[TensorDictBase], TensorDictBase], builder: ObservationBuilder,
               cfg: LoopConfig, report: EpisodeReport, period: float, stale: float, low: np.ndarray, high: np.ndarray,
               seed: int | None, on_step: Callable[[dict[str, Any]], None] | None, frames: list[TensorDict] | None) -> None:
    """The steps of ``run_episode`` (module docstring); a safety stop ends them with ``robot.stop()``."""
    obs = _robot_call(robot, "reset", 0, seed)
    counters = hold_counters(policy)
    previous: float | None = None
    tick = time.perf_counter()
    try:
        for step in range(cfg.max_steps):
            t0 = time.perf_counter()
            if step > 0:
                obs = _robot_call(robot, "observe", step)
            check_fresh(obs, robot.clock(), stale, previous)
            previous = obs.timestamp
            if obs.success and cfg.stop_on_success:
                report.success, report.stop_reason = True, "success"
                break
            try:
                frame = builder.frame(obs)
                td = builder.push(frame)
            except ObservationError as err:
                raise SafetyStop(f"observation refused: {err}") from err
            held = sum(m.held for m in counters)
            with torch.no_grad():
                td = policy(td)
            if sum(m.held for m in counters) > held:
                raise SafetyStop("the policy predicted a non-finite chunk (replaced by the hold chunk)")
            action = td.get(keys.ACTION).detach().cpu().numpy().astype(np.float32).reshape(-1)
            if action.shape != low.shape:
                raise SafetyStop(f"policy gave a {action.shape[0]}-dim action, the robot takes {low.shape[0]}")
            if not np.isfinite(action).all():
                raise SafetyStop(f"policy gave a non-finite action {action.tolist()}")
            safe = np.clip(action, low, high)
            clipped = bool(np.any(safe != action))
            _robot_call(robot, "act", step, safe)
            latency = time.perf_counter() - t0
            miss = latency > period
            report.steps += 1
            report.latency_ms.append(latency * 1e3)
            report.deadline_misses += int(miss)
            report.clipped_steps += int(clipped)
            if frames is not None:
                frames.append(_dataset_frame(frame, safe, obs.timestamp, latency))
            if on_step is not None:
                on_step({"step": step, "latency_ms": latency * 1e3, "deadline_miss": int(miss), "clipped": int(clipped)})
            if robot.done():
                report.stop_reason = "done"
                break
            tick += period
            if cfg.realtime:
                wait = tick - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
                else:
                    tick = time.perf_counter()  # behind: re-anchor instead of bursting to catch up
        else:
            obs = _robot_call(robot, "observe", cfg.max_steps)
            report.success = bool(obs.success)
    except SafetyStop as err:
        report.stop_reason = f"safety: {err}"
        failed = stop_robot(robot)
        if failed:
            report.stop_reason += f"; {failed}"


def _dataset_frame(frame: dict[str, torch.Tensor], action: np.ndarray, timestamp: float, latency: float) -> TensorDict:
    td = TensorDict({**frame, keys.ACTION: torch.from_numpy(action.copy()),
                     "timestamp": torch.tensor(timestamp, dtype=torch.float64),
                     "latency_ms": torch.tensor(latency * 1e3, dtype=torch.float32)}, batch_size=[])
    td.set("next", TensorDict({keys.SUCCESS: torch.tensor([False]), keys.DONE: torch.tensor([False])}, batch_size=[]))
    return td


class EpisodeRecorder:
    """Writes every deployed episode (also the stopped ones) into a project dataset (``DemoWriter``).

    The dataset reads like collected demonstrations (``agent_pos``, ``point_cloud``,
    ``wrist_image``, ``action``, ``episode``; plus ``timestamp`` and ``latency_ms``), so
    ``recipes/colaflow_offline.py data.dir=ROOT`` trains on it.
    """

    def __init__(self, root: str | Path, *, task: str, episodes: int, info: dict[str, Any] | None = None,
                 overwrite: bool = False):
        self.writer = DemoWriter(root, task=task, target_episodes=episodes, overwrite=overwrite,
                                 info={"source": "deploy", **(info or {})})
        self.root = Path(root)

    def add(self, frames: list[TensorDict], *, attempt: int, seed: int | None) -> None:
        if frames:
            self.writer.add_episode(torch.stack(frames), attempt=attempt, seed=-1 if seed is None else int(seed))

    def finalize(self) -> Path | None:
        """Commit the dataset with the episodes recorded (``None`` if none was)."""
        if self.writer.n_episodes == 0:
            return None
        self.writer.target = min(self.writer.target, self.writer.n_episodes)
        return self.writer.finalize()
