"""Record successful expert episodes into a ``DemoWriter`` (bounded retries, resumable)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torch import Tensor
from tqdm.auto import tqdm

from colaflow import keys
from colaflow.data.dataset import DatasetError, DemoWriter
from colaflow.data.disturb import EXECUTED_ACTION, EXPERT_ACTION, DisturbedExpert

FRAME_KEYS = (keys.STATE, keys.AGENT_POS, keys.POINT_CLOUD, keys.WRIST_IMAGE, keys.PIXELS, keys.ACTION)
NEXT_KEYS = (keys.REWARD, keys.DONE, keys.TERMINATED, keys.TRUNCATED, keys.SUCCESS)


def success_from_flags(flags: Sequence[bool] | Tensor, mode: str) -> bool:
    """The success rule of an episode (docs/evaluation.md): its per-step success flags judged at any
    step (``"any"``, MetaWorld) or at the final step (``"final"``, Adroit)."""
    if mode == "any":
        return bool(any(bool(f) for f in flags))
    if mode == "final":
        return bool(flags[-1])
    raise ValueError(f"success mode must be 'any' or 'final', got {mode!r}")


def episode_success(rollout: TensorDictBase, mode: str) -> bool:
    """Episode success of a rollout from its per-step ``success`` flags (``success_from_flags``)."""
    return success_from_flags(rollout.get(("next", keys.SUCCESS)).reshape(rollout.shape[0], -1).any(-1), mode)


def to_frames(rollout: TensorDictBase, history_keys: Sequence[str]) -> TensorDictBase:
    """Keep the dataset keys of a rollout, dropping the env's length-1 history dim. A disturbed rollout
    (``DisturbedExpert``) stores the expert's action as ``action`` and the one the env ran as ``executed_action``."""
    out = rollout.select(*[k for k in FRAME_KEYS if k in rollout.keys()])
    if EXPERT_ACTION in rollout.keys():
        out.set(EXECUTED_ACTION, rollout.get(keys.ACTION))
        out.set(keys.ACTION, rollout.get(EXPERT_ACTION))
    for k in history_keys:
        if k in out.keys():
            v = out.get(k)
            if v.shape[1] != 1:
                raise ValueError(f"collect with n_obs_steps=1; {k!r} has history length {v.shape[1]}")
            out.set(k, v.squeeze(1))
    nxt = rollout.get("next").select(*[k for k in NEXT_KEYS if k in rollout.get("next").keys()])
    out.set("next", nxt)
    return out


def collect_demos(
    env,
    expert,
    writer: DemoWriter,
    *,
    seed0: int,
    max_steps: int,
    success_mode: str,
    max_attempts: int,
    history_keys: Sequence[str] = (keys.AGENT_POS, keys.POINT_CLOUD, keys.WRIST_IMAGE, keys.PIXELS),
    progress: bool = True,
) -> dict[str, int]:
    """Roll the expert out from seeds ``seed0 + attempt`` until ``writer`` is complete.

    Only successful episodes are kept; at most ``max_attempts`` attempts are made in total
    (counted across resumed runs). Returns ``{accepted, attempts}``.
    """
    bar = tqdm(total=writer.target, initial=writer.n_episodes, desc="demos", disable=not progress)
    while not writer.complete:
        attempt = writer.attempts
        if attempt >= max_attempts:
            bar.close()
            raise DatasetError(
                f"expert reached only {writer.n_episodes} successful episodes in {attempt} attempts "
                f"(max_attempts={max_attempts}); raise max_attempts or check the expert"
            )
        seed = seed0 + attempt
        env.set_seed(seed)
        if isinstance(expert, DisturbedExpert):
            expert.reset(seed)
        with torch.no_grad():
            rollout = env.rollout(max_steps, policy=expert, break_when_any_done=True)
        if episode_success(rollout, success_mode):
            writer.add_episode(to_frames(rollout, history_keys), attempt=attempt, seed=seed)
            bar.update(1)
        else:
            writer.record_attempt(attempt)
        bar.set_postfix(attempts=writer.attempts)
    bar.close()
    return {"accepted": writer.n_episodes, "attempts": writer.attempts}
