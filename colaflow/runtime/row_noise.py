"""One noise stream per batch row, so a batch of seeded episodes samples as each episode would alone.

A serial evaluation seeds every noise source of the policy with the episode's seed before the episode
(``colaflow.eval.runner.seed_everything``: torch's global RNG and each generator the policy holds), and
each chunk call draws its base noise from that source at batch 1. Played in lockstep (``eval.batch_episodes``),
K episodes share one policy call; inside ``with row_noise(seeds):`` `base_noise` (the draw every sampler of
``colaflow.policies`` goes through) draws the rows of episode ``i`` from a generator of its own, seeded with
``seeds[i]``, one per source (the global RNG, each policy generator), so row ``i`` gets the numbers the serial
episode of ``seeds[i]`` gets. A draw of ``m * K`` rows gives each episode ``m`` consecutive rows (candidates
repeated per observation, ``ChunkSelect``); a draw of any other row count cannot be split per episode and raises.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from contextvars import ContextVar

import torch
from torch import Tensor


class RowNoise:
    """Per-episode generators for each noise source, made on first use (``seeds``: one per batch row)."""

    def __init__(self, seeds: Sequence[int]):
        self.seeds = [int(s) for s in seeds]
        if not self.seeds:
            raise ValueError("row_noise needs at least one seed (one per batch row)")
        self._streams: list[tuple[torch.Generator | None, str, list[torch.Generator]]] = []

    def _generators(self, source: torch.Generator | None, device: torch.device) -> list[torch.Generator]:
        dev = source.device if source is not None else torch.device(device)
        for src, where, gens in self._streams:
            if src is source and where == str(dev):
                return gens
        gens = [torch.Generator(device=dev).manual_seed(s) for s in self.seeds]
        self._streams.append((source, str(dev), gens))
        return gens

    def randn(self, shape: Sequence[int], source: torch.Generator | None, device: torch.device,
              dtype: torch.dtype | None = None) -> Tensor:
        """Standard normal ``shape``, rows ``[i * m, (i + 1) * m)`` from episode ``i``'s stream of ``source``."""
        k, n = len(self.seeds), int(shape[0])
        if n % k:
            raise RuntimeError(
                f"a noise draw of {n} rows cannot be split over the {k} episodes of the batch; batched evaluation "
                "needs every chunk call to cover all of its episodes (use eval.batch_episodes=1 for this policy)"
            )
        tail = tuple(int(s) for s in shape[1:])
        gens = self._generators(source, device)
        dev = gens[0].device
        parts = [torch.randn((n // k, *tail), generator=g, device=dev, dtype=dtype) for g in gens]
        return torch.cat(parts).to(device)


_ACTIVE: ContextVar[RowNoise | None] = ContextVar("row_noise", default=None)


def active_row_noise() -> RowNoise | None:
    """The `RowNoise` of the enclosing ``with row_noise(...)`` block, None outside one."""
    return _ACTIVE.get()


@contextlib.contextmanager
def row_noise(seeds: Sequence[int]) -> Iterator[RowNoise]:
    """Inside the block, `base_noise` draws batch row ``i`` from streams seeded with ``seeds[i]``."""
    token = _ACTIVE.set(RowNoise(seeds))
    try:
        yield _ACTIVE.get()
    finally:
        _ACTIVE.reset(token)
