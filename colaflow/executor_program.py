"""The chunk executor as a plain torch module with explicit state, so ``torch.export`` carries it.

The eager executors (``ChunkExecutor``, ``TemporalEnsembleExecutor``) keep their state in Python; a robot
computer with torch alone needs it in the program. ``ExecutorProgram`` runs one control step for a batch::

    action, chunks, ages, held = program(*observations, is_init, chunks, ages)

- ``is_init`` [B] bool: the row starts an episode (its stored chunks are forgotten);
- ``chunks`` [B, S, H, A]: the ``S`` newest (clipped) chunks, newest first; ``ages`` [B, S] long: steps since
  each was made, -1 for an empty slot (the initial state: any ``chunks``, ``ages`` all -1).

A row re-plans at an episode start and every ``replan_interval`` steps (``ExecutorConfig``). When any row re-plans, the chunk policy
runs on the whole batch inside ``torch.cond`` (a step without a re-plan does not run it and draws no noise),
exactly as ``TemporalEnsembleExecutor`` does, and the re-planning rows keep their new chunk. The executed
action is the mean of the chunks covering the step, a prediction made ``a`` steps ago weighing
``exp(temporal_ensemble * a)``; with ``S = 1`` it is the newest chunk's entry (``ChunkExecutor``:
one chunk open loop). Each new chunk passes ``load_policy``'s last stage (``ActionClip``) as the eager policy
does: a chunk with a NaN or inf anywhere is replaced whole by the hold chunk (``hold_actions``: 0 in
``zero_dims``, elsewhere the row's last executed action, entry ``replan_interval - 1`` of its previous chunk, 0
at an episode start), then clipped to the action box. ``held`` [B] bool flags the rows replaced at this step,
so the caller sees it (the deploy loop stops the episode); no non-finite action leaves the program. An
episode start forgets the row's chunk values as well as their ages (0 x NaN is NaN), and only live chunks
enter the mean. With ``snap`` (``GripperSnap``, ``executor.snap_gripper``) the executed action's gripper dimensions
are then put at their demonstrated levels, as the eager executors do.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from colaflow.runtime.gripper_snap import GripperSnap, check_snap
from colaflow.runtime.inference_config import ExecutorConfig, check_inference


def executor_slots(executor: ExecutorConfig, horizon: int) -> int:
    """Chunks kept per row: all that can cover one step (temporal ensemble), else the one being executed."""
    return 1 if executor.temporal_ensemble is None else math.ceil(horizon / int(executor.replan_interval))


def executor_spec(executor: ExecutorConfig, horizon: int, action_dim: int) -> dict:
    """The executor's entry of ``policy.json``: its settings by their names, its kind and its state's shapes."""
    slots = executor_slots(executor, horizon)
    return {**dataclasses.asdict(executor), "kind": "chunk" if executor.temporal_ensemble is None else "temporal_ensemble",
            "horizon": int(horizon), "slots": slots, "state": {"chunks": [slots, int(horizon), action_dim], "ages": [slots]}}


class ExecutorProgram(nn.Module):
    """One executor step over a chunk module (positional observations [B, ...] -> chunk [B, H, A]).

    Args:
        chunk: the chunk module (``colaflow.export.ChunkProgram``); n_inputs: how many observations it takes.
        executor: ``ExecutorConfig`` (checked); horizon: the chunk length H; action_dim: A.
        low, high: the action box the chunks are clipped to (None: unbounded).
        zero_dims: action dimensions that are velocity/delta commands, held at 0 (``hold_actions``).
        snap: applied to each executed action (``GripperSnap``); None: none.
    """

    def __init__(self, chunk: nn.Module, n_inputs: int, executor: ExecutorConfig, horizon: int, action_dim: int,
                 low: Tensor | None = None, high: Tensor | None = None, zero_dims: Sequence[int] = (),
                 snap: GripperSnap | None = None):
        super().__init__()
        check_inference(executor, horizon=horizon)
        check_snap(snap, executor.snap_gripper)
        self.snap = snap
        self.chunk, self.n_inputs, self.executor, self.action_dim = chunk, int(n_inputs), executor, int(action_dim)
        self.horizon, self.replan_interval = int(horizon), int(executor.replan_interval)
        self.slots = executor_slots(executor, horizon)
        self.temporal_ensemble = 0.0 if executor.temporal_ensemble is None else float(executor.temporal_ensemble)
        self.clip = low is not None
        if self.clip:
            self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32).reshape(-1))
            self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32).reshape(-1))
        zero = torch.zeros(self.action_dim, dtype=torch.bool)
        zero[list(int(d) for d in zero_dims)] = True
        self.register_buffer("zero_dims", zero)

    def initial_state(self, batch: int) -> tuple[Tensor, Tensor]:
        """``(chunks, ages)`` of a batch with no stored chunk."""
        return (torch.zeros(batch, self.slots, self.horizon, self.action_dim),
                torch.full((batch, self.slots), -1, dtype=torch.long))

    def _new_chunk(self, chunks: Tensor, *obs: Tensor) -> Tensor:
        return self.chunk(*obs).reshape(chunks[:, 0].shape)  # the same symbolic shape as the other branch

    def _clipped(self, x: Tensor) -> Tensor:
        return torch.maximum(torch.minimum(x, self.high), self.low) if self.clip else x

    def _no_chunk(self, chunks: Tensor, *obs: Tensor) -> Tensor:
        return chunks[:, 0].clone()

    def forward(self, *args: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        obs, (is_init, chunks, ages) = args[: self.n_inputs], args[self.n_inputs:]
        h, r = self.horizon, self.replan_interval
        ages = torch.where(is_init.reshape(-1, 1), -1, ages)
        chunks = torch.where(is_init.reshape(-1, 1, 1, 1), 0.0, chunks)  # the values too: 0 x NaN is NaN
        newest = ages[:, 0]
        replan = (newest < 0) | (newest >= r)
        new = torch.cond(replan.any(), self._new_chunk, self._no_chunk, (chunks, *obs))
        held = replan & ~torch.isfinite(new).flatten(1).all(-1)  # ActionClip's rule: checked before clipping
        last = torch.where((newest >= 0)[:, None], chunks[:, 0, min(r, h) - 1], 0.0)  # the last executed action
        hold = self._clipped(torch.where(self.zero_dims, 0.0, last))
        new = self._clipped(torch.where(held[:, None, None], hold.unsqueeze(1).expand_as(new), new))
        chunks = torch.where(replan[:, None, None, None], torch.cat([new.unsqueeze(1), chunks[:, :-1]], 1), chunks)
        shifted = torch.cat([torch.zeros_like(ages[:, :1]), ages[:, :-1]], 1)
        ages = torch.where(replan[:, None], shifted, ages)
        live = (ages >= 0) & (ages < h)
        index = ages.clamp(0, h - 1)
        picked = chunks.gather(2, index[..., None, None].expand(-1, -1, 1, chunks.shape[-1])).squeeze(2)
        picked = torch.where(live[..., None], picked, 0.0)  # a dead slot adds nothing, whatever it holds
        weight = torch.where(live, torch.exp(self.temporal_ensemble * index.to(chunks.dtype)), torch.zeros((), dtype=chunks.dtype))
        action = (weight.unsqueeze(-1) * picked).sum(1) / weight.sum(1, keepdim=True)
        if self.snap is not None:
            action = self.snap(action)
        ages = torch.where(ages >= 0, ages + 1, ages)
        return action, chunks, ages, held
