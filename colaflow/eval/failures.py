"""How a grasp-and-place episode failed, from its rollout's arrays: one class per episode.

``classify_episode`` reads plain arrays aligned with the steps (the state after each action): the hand's
and the object's world positions, the executed gripper command, and, where the env reports them, its
``grasp_success`` and ``near_object`` flags (MetaWorld's info). The classes, first match wins:

- ``success``: the env's success.
- ``missed_approach``: the hand never came near the object (within ``grasp_dist``, or the env's
  ``near_object``).
- ``dropped``: the object was grasped (the env's ``grasp_success``; without it: lifted by ``lift``
  while the hand was near and the gripper closed) and not held at the end.
- ``placed_wrong``: grasped and still held at the end, but not at the goal.
- ``closed_too_early``: never grasped; the gripper first closed before the hand had come near.
- ``never_closed``: never grasped; the gripper never closed, or first closed only once the hand had
  come near (closed too late, or closed on nothing); ``first_close`` tells the two apart.

``record_episode`` plays one seeded episode of a TorchRL policy as the evaluation does and returns
those arrays' sources (raw states, actions, info flags, the clipped actions per dimension);
``benchmarks/failure_modes.py`` maps a suite's state layout onto ``classify_episode``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torchrl.envs.utils import step_mdp

from colaflow import keys
from colaflow.eval.runner import seed_everything
from colaflow.runtime.action_clip import clip_counts_per_dim, reset_clip_counts

CLASSES = ("success", "missed_approach", "closed_too_early", "never_closed", "dropped", "placed_wrong")
LABELS = {"success": "success", "missed_approach": "missed approach", "closed_too_early": "closed too early",
          "never_closed": "never closed / closed too late", "dropped": "dropped", "placed_wrong": "placed wrong"}


@dataclass(frozen=True)
class GraspThresholds:
    """What counts as near, closed and lifted."""

    grasp_dist: float = 0.07  # m, hand to object centre: MetaWorld's pick-place expert closes within it
    close_cmd: float = 0.3  # a gripper command above it closes (experts: 0 or -1 open, 0.6 to 1 closed)
    lift: float = 0.02  # m the object must rise above its start to count as lifted


def _flags(x: np.ndarray | None, n: int) -> np.ndarray | None:
    if x is None:
        return None
    x = np.asarray(x).reshape(-1)
    if len(x) != n:
        raise ValueError(f"a flag array holds {len(x)} steps, the positions {n}")
    return x > 0.5


def _first(mask: np.ndarray) -> int | None:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if len(idx) else None


def classify_episode(hand: np.ndarray, obj: np.ndarray, grip_cmd: np.ndarray, success: bool, *,
                     obj_start: np.ndarray | None = None, goal: np.ndarray | None = None,
                     grasp: np.ndarray | None = None, near: np.ndarray | None = None,
                     thresholds: GraspThresholds = GraspThresholds()) -> dict[str, Any]:
    """The class of one episode and its evidence (see the module docstring).

    Args:
        hand, obj: [T, 3] world positions after each of the T actions.
        grip_cmd: [T] the executed gripper command of each action.
        success: the episode's success.
        obj_start: [3] the object at reset (default ``obj[0]``); goal: [3], for the final distance.
        grasp, near: [T] the env's ``grasp_success`` / ``near_object`` flags, or None where it has none.
    """
    hand, obj = np.asarray(hand, dtype=np.float64), np.asarray(obj, dtype=np.float64)
    cmd = np.asarray(grip_cmd, dtype=np.float64).reshape(-1)
    n = len(cmd)
    if n == 0 or hand.shape != (n, 3) or obj.shape != (n, 3):
        raise ValueError(f"hand {hand.shape} and object {obj.shape} must be [T, 3] for the T={n} gripper commands")
    th = thresholds
    start = obj[0] if obj_start is None else np.asarray(obj_start, dtype=np.float64)
    dist = np.linalg.norm(hand - obj, axis=-1)
    near_f = dist <= th.grasp_dist
    info_near = _flags(near, n)
    if info_near is not None:
        near_f = near_f | info_near
    closed = cmd > th.close_cmd
    lifted = obj[:, 2] - start[2] > th.lift
    info_grasp = _flags(grasp, n)
    held = info_grasp if info_grasp is not None else lifted & closed & near_f
    first_near, first_close, first_grasp = _first(near_f), _first(closed), _first(held)
    if success:
        cls = "success"
    elif first_near is None:
        cls = "missed_approach"
    elif first_grasp is not None:
        cls = "placed_wrong" if bool(held[-1]) else "dropped"
    elif first_close is not None and first_close < first_near:
        cls = "closed_too_early"
    else:
        cls = "never_closed"
    return {"class": cls, "success": bool(success), "steps": n, "first_near": first_near, "first_close": first_close,
            "first_grasp": first_grasp, "held_at_end": bool(held[-1]),
            "closest_cm": 100 * float(dist.min()), "lift_cm": 100 * float((obj[:, 2] - start[2]).max()),
            "final_to_goal_cm": None if goal is None else 100 * float(np.linalg.norm(obj[-1] - np.asarray(goal))),
            "grasp_from": "env" if info_grasp is not None else "geometry",
            "near_from": "env+distance" if info_near is not None else "distance"}


def record_episode(env, policy, seed: int, info_names: Sequence[str] = ()) -> dict[str, Any]:
    """One seeded episode of ``policy`` in ``env`` as the evaluation plays it (``EpisodeRunner``'s seeding):
    raw ``observation`` states [T + 1, D], executed actions [T, A], the ``info_names`` flags [T] the env
    writes (see ``envs.read_info``), success at any step, and the policy's clipped chunk actions per action
    dimension with the number counted (``ActionClip``; None without one)."""
    seed_everything(seed, policy)
    reset_clip_counts(policy)
    env.set_seed(seed)
    states, actions, flags, success = [], [], {name: [] for name in info_names}, False
    with torch.no_grad():
        td = env.reset()
        states.append(td.get(keys.STATE).numpy().reshape(-1).copy())
        while True:
            td = env.step(policy(td))
            nxt = td.get("next")
            states.append(nxt.get(keys.STATE).numpy().reshape(-1).copy())
            actions.append(td.get(keys.ACTION).numpy().reshape(-1).copy())
            for name in info_names:
                flags[name].append(float(nxt.get(name).reshape(-1)[0]))
            success = success or bool(nxt.get(keys.SUCCESS).any())
            if bool(nxt.get(keys.DONE).any()):
                break
            td = step_mdp(td, keep_other=True)
    clip = clip_counts_per_dim(policy)
    return {"states": np.stack(states), "actions": np.stack(actions), "success": success,
            "info": {k: np.asarray(v) for k, v in flags.items()},
            "clipped_dims": None if clip is None else clip[0], "counted_actions": None if clip is None else clip[1]}


def class_counts(episodes: Iterable[Mapping[str, Any]]) -> dict[str, int]:
    """Episodes per class, every class listed."""
    counts = dict.fromkeys(CLASSES, 0)
    for e in episodes:
        counts[e["class"]] += 1
    return counts


def markdown_table(runs: Sequence[Mapping[str, Any]]) -> str:
    """Counts per class per method and task (seeds summed), with the clipped fraction per action dim.

    ``runs``: records with ``method``, ``task``, ``episodes`` (classified) and optionally ``clipped_dims`` /
    ``counted_actions``."""
    groups: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for r in runs:
        groups.setdefault((r["method"], r["task"]), []).append(r)
    head = ["method", "task", "runs", "episodes"] + [LABELS[c] for c in CLASSES] + ["clipped % per dim"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for (method, task), rs in sorted(groups.items()):
        counts = class_counts(e for r in rs for e in r["episodes"])
        clipped = [r for r in rs if r.get("clipped_dims") is not None and r.get("counted_actions")]
        if clipped:
            total = np.sum([r["clipped_dims"] for r in clipped], axis=0) / sum(r["counted_actions"] for r in clipped)
            clip = " / ".join(f"{100 * v:.1f}" for v in total)
        else:
            clip = "-"
        n = sum(counts.values())
        lines.append("| " + " | ".join([method, task, str(len(rs)), str(n)] + [str(counts[c]) for c in CLASSES] + [clip])
                     + " |")
    return "\n".join(lines) + "\n"


__all__ = ["CLASSES", "LABELS", "GraspThresholds", "class_counts", "classify_episode", "markdown_table",
           "record_episode"]
