"""Min-max normalisation to [-1, 1] from dataset statistics, as a TensorDict stage."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from torch import Tensor, nn


class MinMaxNormalizer(nn.Module):
    """Maps each key to [-1, 1] with per-dimension min/max (last dim); inverts with ``unnormalize``.

    Statistics are buffers, so they travel in the checkpoint's safetensors. Dimensions whose range
    is below ``eps`` (constant in the data) map to 0 and unnormalise back to their constant.
    """

    def __init__(self, stats: Mapping[str, tuple[Tensor, Tensor]] | None = None, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.keys: list[str] = []
        for key, (lo, hi) in (stats or {}).items():
            self.set_stats(key, lo, hi)

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Tensor], keys: list[str], prefix: str = "normalizer.") -> MinMaxNormalizer:
        """A normaliser holding the statistics of ``keys`` found in a saved ``state`` under ``prefix``."""
        norm = cls()
        for key in keys:
            norm.set_stats(key, state[prefix + cls._name(key, "min")], state[prefix + cls._name(key, "max")])
        return norm

    @staticmethod
    def _name(key: str, which: str) -> str:
        return f"{key}__{which}"

    def set_stats(self, key: str, lo: Tensor, hi: Tensor) -> None:
        lo = torch.as_tensor(lo, dtype=torch.float32).flatten()
        hi = torch.as_tensor(hi, dtype=torch.float32).flatten()
        if lo.shape != hi.shape:
            raise ValueError(f"min and max of {key!r} differ in shape: {tuple(lo.shape)} vs {tuple(hi.shape)}")
        if not (torch.isfinite(lo).all() and torch.isfinite(hi).all()):
            raise ValueError(f"statistics of {key!r} are not finite; the dataset holds NaN or inf values")
        if (hi < lo).any():
            raise ValueError(f"statistics of {key!r} have max < min")
        for which, val in (("min", lo), ("max", hi)):
            name = self._name(key, which)
            if hasattr(self, name):
                getattr(self, name).copy_(val)
            else:
                self.register_buffer(name, val)
        if key not in self.keys:
            self.keys.append(key)

    def stats(self, key: str) -> tuple[Tensor, Tensor]:
        if key not in self.keys:
            raise KeyError(f"no normalisation statistics for {key!r}; known keys: {self.keys}")
        return getattr(self, self._name(key, "min")), getattr(self, self._name(key, "max"))

    def _scale(self, key: str) -> tuple[Tensor, Tensor, Tensor]:
        lo, hi = self.stats(key)
        rng = hi - lo
        ok = rng > self.eps
        return lo, torch.where(ok, rng, torch.ones_like(rng)), ok

    def normalize(self, key: str, x: Tensor) -> Tensor:
        lo, rng, ok = self._scale(key)
        y = (x - lo) / rng * 2.0 - 1.0
        return torch.where(ok, y, torch.zeros_like(y))

    def unnormalize(self, key: str, y: Tensor) -> Tensor:
        lo, rng, ok = self._scale(key)
        x = (y + 1.0) / 2.0 * rng + lo
        return torch.where(ok, x, lo.expand_as(x))

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        """Normalise every key that has statistics and is present (in place on the TensorDict)."""
        for key in self.keys:
            if key in td.keys():
                td.set(key, self.normalize(key, td.get(key)))
        return td
