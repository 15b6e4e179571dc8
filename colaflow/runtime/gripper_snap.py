"""Execute each gripper command at one of the two levels the demonstrations command (``executor.snap_gripper``).

A scripted expert commands its gripper at two levels (MetaWorld: open -1, closed 0.6 to 1) and its arm
continuously. A chunk policy predicts the gripper like any other dimension, and the temporal ensemble averages
the chunks covering a step, so around a grasp the executed command passes through values no demonstration
issued (a gripper half closed while the hand still approaches). ``GripperSnap`` maps each gripper dimension of
the executed action to the nearer of its two levels, the dataset's min and max of that dimension, switching at
their midpoint; the other dimensions pass unchanged. Under the ensemble the switch comes when the chunks'
mean crosses the midpoint. What it measures: docs/findings.md, "On grasp tasks the default closes early or does
not place; no switch tried fixes it".
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from colaflow import keys


class GripperSnap(nn.Module):
    """``action [..., A] -> action``: the dims in ``dims`` at ``low`` below their midpoint, else at ``high``.

    Args:
        action_dim: A; dims: the gripper dimensions (distinct, in [0, A)).
        low, high: per gripper dimension, its two levels (``low <= high``: the dataset's min and max; equal where
            the demonstrations hold the gripper at one level, which is then always executed).
    """

    def __init__(self, action_dim: int, dims: Sequence[int], low: Sequence[float], high: Sequence[float]):
        super().__init__()
        dims = [int(d) for d in dims]
        lo_t, hi_t = (torch.as_tensor(v, dtype=torch.float32).reshape(-1) for v in (low, high))
        if not dims or len(set(dims)) != len(dims) or min(dims) < 0 or max(dims) >= action_dim:
            raise ValueError(f"GripperSnap needs distinct gripper dims in [0, {action_dim}), got {dims}")
        if lo_t.shape != (len(dims),) or hi_t.shape != (len(dims),) or not bool(torch.isfinite(lo_t).all()) \
                or not bool(torch.isfinite(hi_t).all()) or bool((lo_t > hi_t).any()):
            raise ValueError(f"GripperSnap needs finite levels low <= high, one pair per gripper dim {dims}, got low "
                             f"{lo_t.tolist()} and high {hi_t.tolist()}")
        mask = torch.zeros(action_dim, dtype=torch.bool)
        mask[dims] = True
        full_lo, full_hi = torch.zeros(action_dim), torch.zeros(action_dim)
        full_lo[dims], full_hi[dims] = lo_t, hi_t
        self.dims = tuple(dims)
        self.register_buffer("mask", mask, persistent=False)
        self.register_buffer("low", full_lo, persistent=False)
        self.register_buffer("high", full_hi, persistent=False)

    def forward(self, action: Tensor) -> Tensor:
        low, high = self.low.to(action), self.high.to(action)
        snapped = torch.where(action < (low + high) / 2, low, high)
        return torch.where(self.mask.to(action.device), snapped, action)

    def spec(self) -> dict[str, Any]:
        """Its levels as plain lists (``policy.json``'s executor entry); ``from_spec`` reads them back."""
        return {"dims": list(self.dims), "low": self.low[list(self.dims)].tolist(),
                "high": self.high[list(self.dims)].tolist()}

    @classmethod
    def from_spec(cls, action_dim: int, spec: dict[str, Any]) -> GripperSnap:
        return cls(action_dim, spec["dims"], spec["low"], spec["high"])


def gripper_snap(method: Any, snap_gripper: bool) -> GripperSnap | None:
    """The snap of a trained method (``method.shape_meta.gripper_dims``, its action normaliser's min and max) when
    ``snap_gripper`` asks for it; None otherwise, and, said in one line, where the dataset names no gripper dims
    (Adroit's hand: nothing to snap)."""
    if not snap_gripper:
        return None
    sm = method.shape_meta
    if not sm.gripper_dims:
        print("executor.snap_gripper=true changes nothing: the dataset names no gripper action dims (its meta has no "
              "gripper_dims, e.g. Adroit's hand)", flush=True)
        return None
    lo, hi = (s.reshape(-1).float() for s in method.normalizer.stats(keys.ACTION))
    dims = list(sm.gripper_dims)
    return GripperSnap(sm.action_dim, dims, lo[dims], hi[dims])


def check_snap(snap: GripperSnap | None, snap_gripper: bool) -> None:
    """Refuse a snap handed to an executor whose settings do not ask for one (``snap_gripper=false``)."""
    if snap is not None and not snap_gripper:
        raise ValueError("a gripper snap was given for an executor with snap_gripper=false")
