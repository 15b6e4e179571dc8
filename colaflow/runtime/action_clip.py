"""The chunk policy's last stage: keep every action inside the env's action box and finite, and count.

A learned policy can predict actions outside the action spec (a [-1, 1] box); MetaWorld clips
them silently, a real arm would not. ``ActionClip`` clamps ``action_chunk`` to the spec's bounds
(unbounded dimensions pass through) and counts how many actions needed it, so the evaluation
reports the clipped fraction (docs/reliability.md, docs/evaluation.md). A chunk with a NaN or inf
anywhere (NaN weights, an absurd observation) is replaced whole by a hold chunk (``hold_actions``)
and counted (``held``), so no non-finite action ever leaves the policy. ``load_policy`` appends it
to every loaded chunk policy; a hand-composed pipeline appends it the same way
(``with_action_clip``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential

from colaflow import keys


def hold_actions(last: torch.Tensor | None, like: torch.Tensor, zero_dims: Sequence[int]) -> torch.Tensor:
    """The action that holds the robot still, per row, shaped like ``like`` ``[..., A]``.

    ``zero_dims`` are velocity or delta commands (MetaWorld's end-effector dx, dy, dz): 0 holds still,
    while repeating the last delta would keep moving. Every other dimension is an absolute target (a
    gripper effort, Adroit's joint targets): its last safe value holds it, while 0 would move it. ``last``
    (the last finite action executed per row, NaN where unknown) gives those values; where it is
    unknown (an episode's first chunk) the dimension falls back to 0.
    """
    hold = torch.zeros_like(like) if last is None else torch.nan_to_num(last.to(like), nan=0.0).expand_as(like).clone()
    if len(zero_dims):
        hold[..., list(zero_dims)] = 0.0
    return hold


class ActionClip(TensorDictModuleBase):
    """Clamp ``key`` ``[..., T, A]`` to ``[low, high]`` per action dimension, in place in the TensorDict.

    Args:
        low, high: bounds of one action ``[A]`` (``-inf``/``inf`` where unbounded).
        key: the chunk key (``action_chunk``); the plain action key ``[..., A]`` works with ``replan_interval=None``
            (each action a chunk of one).
        replan_interval: count only the first ``replan_interval`` actions of each chunk (the ones executed before
            the next chunk is predicted, ``ExecutorConfig``); ``None`` counts every action.
        zero_dims: action dimensions that are velocity/delta commands (``hold_actions``).
        init_key: the episode-start flag (``is_init``): a row that starts an episode forgets its last action.

    ``clipped``/``counted`` accumulate over calls: actions with at least one coordinate out of the box
    (or not finite) and actions seen; ``clipped_dims`` [A] the actions out of the box (or not finite) per
    coordinate. ``held`` counts chunks (rows) that held a non-finite value: each is replaced whole by the
    hold chunk of ``hold_actions`` (clamped into the box), every one of its actions the same hold action,
    since no entry of a chunk whose prediction diverged can be trusted. The hold uses the row's last
    executed action (entry ``replan_interval - 1`` of its previous chunk, the first entry without
    ``replan_interval``); ``held_actions`` counts their counted (executed) actions. ``reset_counts()`` restarts the
    counts (the evaluation does so at every episode). ``row_clipped``/``row_counted``/``row_held`` [B] keep the
    clipped, seen and held counts per row of a batch of B chunks (a call on another batch size starts them anew),
    so episodes played in lockstep are counted apart.
    """

    def __init__(self, low: Sequence[float] | torch.Tensor, high: Sequence[float] | torch.Tensor, *,
                 key: str = keys.ACTION_CHUNK, replan_interval: int | None = None, zero_dims: Sequence[int] = (),
                 init_key: str = keys.IS_INIT):
        super().__init__()
        low_t = torch.as_tensor(low, dtype=torch.float32).reshape(-1)
        high_t = torch.as_tensor(high, dtype=torch.float32).reshape(-1)
        if low_t.shape != high_t.shape or bool((low_t > high_t).any()):
            raise ValueError(f"ActionClip needs low <= high of one shape, got {low_t.tolist()} and {high_t.tolist()}")
        self.register_buffer("low", low_t, persistent=False)
        self.register_buffer("high", high_t, persistent=False)
        self.in_keys, self.out_keys = [key], [key]
        self.replan_interval = replan_interval
        self.zero_dims = tuple(int(d) for d in zero_dims)
        self.init_key = init_key
        self.clipped = 0
        self.counted = 0
        self.clipped_dims = torch.zeros(low_t.shape[0], dtype=torch.long)
        self.held = 0
        self.held_actions = 0
        self.row_clipped: torch.Tensor | None = None  # [B] per batch row, as clipped / counted / held
        self.row_counted: torch.Tensor | None = None
        self.row_held: torch.Tensor | None = None
        self.row_held_actions: torch.Tensor | None = None
        self._last: torch.Tensor | None = None  # [..., A] last executed action per row (NaN: none yet)

    @classmethod
    def from_spec(cls, spec: Any, **kwargs: Any) -> ActionClip:
        """From a TorchRL action spec: a ``Bounded`` spec's box, no bounds for any other spec."""
        space = getattr(spec, "space", None)
        n = int(spec.shape[-1])
        low = getattr(space, "low", None)
        high = getattr(space, "high", None)
        low = torch.full((n,), -torch.inf) if low is None else torch.as_tensor(low, dtype=torch.float32).reshape(-1)[-n:]
        high = torch.full((n,), torch.inf) if high is None else torch.as_tensor(high, dtype=torch.float32).reshape(-1)[-n:]
        return cls(low, high, **kwargs)

    @classmethod
    def from_bounds(cls, bounds: Mapping[str, Sequence[float]], **kwargs: Any) -> ActionClip:
        """From ``{"low": [...], "high": [...]}`` (as a checkpoint's ``meta.json`` records them)."""
        return cls(bounds["low"], bounds["high"], **kwargs)

    @property
    def bounded(self) -> bool:
        return bool(torch.isfinite(self.low).any() or torch.isfinite(self.high).any())

    def reset_counts(self) -> None:
        self.clipped, self.counted, self.held, self.held_actions = 0, 0, 0, 0
        self.clipped_dims = torch.zeros_like(self.clipped_dims)
        self.row_clipped, self.row_counted, self.row_held, self.row_held_actions = None, None, None, None

    def reset(self) -> None:
        """Forget the last executed actions (every row starts an episode)."""
        self._last = None

    def _last_actions(self, td: TensorDictBase, like: torch.Tensor) -> torch.Tensor:
        """The rows' last executed actions ``[..., A]``, NaN for a row that starts an episode now."""
        last = self._last
        if last is None or last.shape != like.shape:
            return torch.full_like(like, torch.nan)
        init = td.get(self.init_key, None)
        if init is not None and init.numel() == like[..., 0].numel():
            last = torch.where(init.reshape(like.shape[:-1] + (1,)).to(torch.bool), torch.nan, last)
        return last.to(like)

    def _count_rows(self, outside: torch.Tensor, held: torch.Tensor) -> None:
        """Add the call's clipped and seen actions and held chunks per batch row (``outside`` [..., T], ``held``
        [...], batch dims flattened)."""
        rows = outside.reshape(-1, outside.shape[-1]).cpu()
        if self.row_clipped is None or self.row_clipped.shape[0] != rows.shape[0]:
            self.row_clipped = torch.zeros(rows.shape[0], dtype=torch.long)
            self.row_counted = torch.zeros(rows.shape[0], dtype=torch.long)
            self.row_held = torch.zeros(rows.shape[0], dtype=torch.long)
            self.row_held_actions = torch.zeros(rows.shape[0], dtype=torch.long)
        self.row_clipped += rows.sum(-1)
        self.row_counted += rows.shape[-1]
        self.row_held += held.reshape(-1).cpu().long()
        self.row_held_actions += held.reshape(-1).cpu().long() * rows.shape[-1]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        key = self.in_keys[0]
        plain = key == keys.ACTION  # [..., A]: each action is a chunk of one
        x = td.get(key).unsqueeze(-2) if plain else td.get(key)
        low, high = self.low.to(x), self.high.to(x)
        bad = ~torch.isfinite(x)  # [..., T, A]
        per_dim = (x < low) | (x > high) | bad  # [..., T, A]: the coordinate needs clipping
        if self.replan_interval is not None:
            per_dim = per_dim[..., : self.replan_interval, :]
        outside = per_dim.any(-1)  # [..., T]: the action needs clipping
        self.clipped += int(outside.sum())
        self.counted += outside.numel()
        self.clipped_dims += per_dim.reshape(-1, per_dim.shape[-1]).sum(0).cpu()
        rows = bad.any(-1).any(-1)  # [...]: the chunk held a non-finite value somewhere
        self._count_rows(outside, rows)
        out = torch.maximum(torch.minimum(x, high), low)
        if bool(rows.any()):
            self.held += int(rows.sum())
            self.held_actions += int(rows.sum()) * per_dim.shape[-2]
            hold = hold_actions(self._last_actions(td, x[..., 0, :]), x[..., 0, :], self.zero_dims)
            hold = torch.maximum(torch.minimum(hold, high), low).unsqueeze(-2).expand_as(out)
            out = torch.where(rows[..., None, None], hold, out)
        self._last = out[..., min(self.replan_interval or 1, out.shape[-2]) - 1, :].detach().clone()
        td.set(key, out.squeeze(-2) if plain else out)
        return td


def with_action_clip(chunk_policy: TensorDictModuleBase, clip: ActionClip) -> TensorDictSequential:
    """``chunk_policy`` with ``clip`` as its last stage (a sequence stays one flat sequence)."""
    if isinstance(chunk_policy, TensorDictSequential):
        selected = getattr(chunk_policy, "selected_out_keys", None)
        return TensorDictSequential(*chunk_policy.module, clip, selected_out_keys=selected)
    return TensorDictSequential(chunk_policy, clip)


def clip_counts(policy: Any) -> tuple[int, int] | None:
    """``(clipped, counted)`` summed over the ``ActionClip`` stages of ``policy``; None without one."""
    if not isinstance(policy, torch.nn.Module):
        return None
    stages = [m for m in policy.modules() if isinstance(m, ActionClip)]
    if not stages:
        return None
    return sum(m.clipped for m in stages), sum(m.counted for m in stages)


def clip_counts_per_row(policy: Any) -> tuple[torch.Tensor, ...] | None:
    """``(clipped, counted, held chunks, held actions)``, each ``[B]`` per batch row, summed over the
    ``ActionClip`` stages of ``policy`` (empty before any call); None without a stage."""
    if not isinstance(policy, torch.nn.Module):
        return None
    stages = [m for m in policy.modules() if isinstance(m, ActionClip)]
    if not stages:
        return None
    seen = [m for m in stages if m.row_clipped is not None]
    if not seen:
        return tuple(torch.zeros(0, dtype=torch.long) for _ in range(4))
    names = ("row_clipped", "row_counted", "row_held", "row_held_actions")
    return tuple(sum(getattr(m, n) for m in seen) for n in names)


def clip_counts_per_dim(policy: Any) -> tuple[list[int], int] | None:
    """``(clipped per action coordinate, counted)`` summed over the ``ActionClip`` stages of ``policy``;
    None without one."""
    if not isinstance(policy, torch.nn.Module):
        return None
    stages = [m for m in policy.modules() if isinstance(m, ActionClip)]
    if not stages:
        return None
    return sum(m.clipped_dims for m in stages).tolist(), sum(m.counted for m in stages)


def reset_clip_counts(policy: Any) -> None:
    """Restart the counts of every ``ActionClip`` stage of ``policy``."""
    if isinstance(policy, torch.nn.Module):
        for m in policy.modules():
            if isinstance(m, ActionClip):
                m.reset_counts()


def hold_counters(policy: Any) -> list[Any]:
    """The modules of ``policy`` that replace non-finite chunks and count them in ``held`` (its ``ActionClip``
    stages and a ``TemporalEnsembleExecutor``); a policy that is no module but counts ``held`` itself (the exported
    executor) is its own counter."""
    if not isinstance(policy, torch.nn.Module):
        return [policy] if isinstance(getattr(policy, "held", None), int) else []
    return [m for m in policy.modules() if isinstance(getattr(m, "held", None), int)]


def held_actions(policy: Any) -> int | None:
    """Executed actions of the chunks that ``policy``'s ``ActionClip`` stages replaced by a hold chunk; None without one."""
    if not isinstance(policy, torch.nn.Module):
        return None
    stages = [m for m in policy.modules() if isinstance(m, ActionClip)]
    return sum(m.held_actions for m in stages) if stages else None


def held_chunks(policy: Any) -> int | None:
    """Non-finite chunks that ``policy`` replaced by a hold chunk (``hold_counters``); None when it cannot."""
    counters = hold_counters(policy)
    return sum(m.held for m in counters) if counters else None
