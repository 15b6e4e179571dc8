"""Temporal ensembling of overlapping chunks (ACT, Zhao et al. 2023): each executed action is the weighted
mean of every stored chunk's prediction for the current step (docs/evaluation.md, "Commands").

The chunk policy is queried every ``replan_interval`` steps (1 in ACT; 8 is the paper's schedule, where
each step is covered by two chunks) and at every reset (``is_init``). A chunk made ``a`` steps ago predicts
the current step with its entry ``a``; chunks older than the horizon drop out. The weight of a prediction
made ``a`` steps ago is ``exp(temporal_ensemble * a)``: 0 is the plain mean, ACT's ``k = 0.01`` leans towards
the older predictions, a negative coefficient towards the newest (``ExecutorConfig``). Where ``ChunkExecutor`` executes one chunk
open loop, this executor re-reads the scene each re-plan and smooths what it executes over the chunks.

State (stored chunks, their ages) is kept per batch row in the module and cleared row by row at
``is_init`` (ages and stored values: an expired NaN weighs 0, but 0 x NaN is NaN), so partial resets of a
batched env work and nothing of one episode reaches the next; an unbatched TensorDict is handled as a batch
of one. A chunk with a NaN or inf (a policy without an ``ActionClip`` stage, which replaces such chunks
first) drops the row's history and is replaced by the hold chunk of ``hold_actions`` (the row's last
executed action, 0 in ``zero_dims``), so no non-finite action leaves the executor.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from colaflow import keys
from colaflow.runtime.action_clip import hold_actions
from colaflow.runtime.gripper_snap import GripperSnap
from colaflow.runtime.inference_config import check_settings
from colaflow.runtime.stepwise import step_batched


class TemporalEnsembleExecutor(TensorDictModuleBase):
    """A TorchRL policy writing ``action`` as the weighted mean of the chunks that cover the current step.

    Args:
        chunk_policy: TensorDict module writing ``chunk_key`` [..., n_steps, A].
        n_steps: chunk length (16); replan_interval: steps between queries (1 to n_steps).
        temporal_ensemble: the weight of a prediction made ``a`` steps ago is ``exp(temporal_ensemble * a)`` (0: plain mean).
        action_key, chunk_key, init_key: the env's action key, the chunk key, InitTracker's key.
        zero_dims: action dimensions that are velocity/delta commands (``hold_actions``).
        snap: applied to each executed action (``GripperSnap``: the gripper at its demonstrated levels); None: none.

    ``held`` counts the non-finite chunks replaced by a hold chunk (module docstring).
    """

    def __init__(self, chunk_policy: TensorDictModuleBase, n_steps: int = 16, replan_interval: int = 1,
                 temporal_ensemble: float = 0.0, *, action_key: str = keys.ACTION, chunk_key: str = keys.ACTION_CHUNK,
                 init_key: str = keys.IS_INIT, zero_dims: tuple[int, ...] = (), snap: GripperSnap | None = None):
        super().__init__()
        if temporal_ensemble is None:
            raise ValueError("temporal_ensemble=None executes one chunk open loop: use ChunkExecutor (chunk_executor)")
        check_settings({"replan_interval": replan_interval, "temporal_ensemble": temporal_ensemble}, horizon=n_steps)
        self.actor = chunk_policy
        self._n_steps, self._replan = int(n_steps), int(replan_interval)
        self.temporal_ensemble = float(temporal_ensemble)
        self.slots = math.ceil(self._n_steps / self._replan)  # chunks that can cover one step
        self.action_key, self.chunk_key, self.init_key = action_key, chunk_key, init_key
        self.in_keys = list(dict.fromkeys([*chunk_policy.in_keys, init_key]))
        self.out_keys = [action_key, chunk_key]
        self._chunks: torch.Tensor | None = None  # [B, slots, n_steps, A], newest first
        self._ages: torch.Tensor | None = None  # [B, slots] steps since each chunk was made (-1: empty)
        self._last: torch.Tensor | None = None  # [B, A] last executed action (NaN: none in this episode)
        self.zero_dims = tuple(int(d) for d in zero_dims)
        self.snap = snap
        self.held = 0

    @property
    def chunk_policy(self) -> TensorDictModuleBase:
        """The wrapped chunk policy (observations -> chunk); compile or benchmark this one."""
        return self.actor

    @property
    def n_steps(self) -> int:
        return self._n_steps

    @property
    def replan_interval(self) -> int:
        return self._replan

    def reset(self) -> None:
        """Forget every stored chunk (the next call re-plans every row)."""
        self._chunks, self._ages, self._last = None, None, None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return step_batched(tensordict, self._step, init_key=self.init_key, out_keys=self.out_keys,
                            who="TemporalEnsembleExecutor")

    def _step(self, td: TensorDictBase) -> TensorDictBase:
        batch = td.batch_size[0]
        init = td.get(self.init_key).reshape(batch, -1).any(-1)
        if self._ages is None or self._ages.shape[0] != batch:
            self._chunks, self._ages, self._last = None, torch.full((batch, self.slots), -1, dtype=torch.long), None
        ages = self._ages
        ages[init] = -1  # a new episode forgets its row's chunks (their values too: 0 x NaN is NaN)
        if self._chunks is not None and bool(init.any()):
            self._chunks[init] = 0.0
        if self._last is not None:
            self._last[init] = torch.nan
        newest = ages[:, 0]
        replan = (newest < 0) | (newest >= self._replan)
        if bool(replan.any()):
            chunk = self.actor(td.clone(False)).get(self.chunk_key)
            if self._chunks is None:
                self._chunks = chunk.new_zeros((batch, self.slots, *chunk.shape[-2:]))
            bad = replan & ~torch.isfinite(chunk.reshape(batch, -1)).all(-1)
            if bool(bad.any()):  # drop the row's history, execute the hold chunk instead
                self.held += int(bad.sum())
                hold = hold_actions(self._last, chunk[:, 0], self.zero_dims)
                chunk = torch.where(bad[:, None, None], hold.unsqueeze(1).expand_as(chunk), chunk)
                ages[bad] = -1
                self._chunks[bad] = 0.0
            rows = replan.nonzero().squeeze(-1)
            self._chunks[rows] = torch.cat([chunk[rows].unsqueeze(1), self._chunks[rows, :-1]], dim=1)
            ages[rows] = torch.cat([torch.zeros_like(ages[rows, :1]), ages[rows, :-1]], dim=1)
        live = (ages >= 0) & (ages < self._n_steps)  # [B, slots]: chunks that cover this step
        index = ages.clamp(0, self._n_steps - 1)
        chunks = self._chunks
        picked = chunks.gather(2, index[..., None, None].expand(-1, -1, 1, chunks.shape[-1])).squeeze(2)
        weight = torch.where(live, torch.exp(self.temporal_ensemble * index.to(chunks.dtype)), torch.zeros((), dtype=chunks.dtype))
        action = (weight.unsqueeze(-1) * picked).sum(1) / weight.sum(1, keepdim=True)
        if self.snap is not None:
            action = self.snap(action)
        self._last = action.detach().clone()
        ages[ages >= 0] += 1
        td.set(self.action_key, action)
        td.set(self.chunk_key, chunks[:, 0])
        return td
