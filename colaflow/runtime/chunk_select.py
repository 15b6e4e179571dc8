"""Choosing one of several sampled chunks per re-plan (the latent-flow chunk policy's ``candidates > 1``).

``ChunkSelect`` wraps the sampler -> decoder stages; docs/findings.md, "One flow step returns the conditional mean", has
what each criterion does on the benchmark tasks.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor

from colaflow import keys
from colaflow.modules.normalizer import MinMaxNormalizer


class ChunkSelect(TensorDictModuleBase):
    """Sample ``candidates`` chunks per observation and keep one by backward coherence and/or mode seeking.

    The two criteria of Bidirectional Decoding (Liu et al., 2024), with the model's own samples in place of
    its weak-model negatives. Each candidate decoded by ``generate`` (sampler -> [latent stages] -> decoder, run
    on the observation repeated ``candidates`` times, so each gets its own base noise) is scored, in normalised
    action units (every action dimension spans [-1, 1]), by

    - *coherence*: when the policy re-plans, the chunk being executed still holds ``H - c`` unexecuted actions
      (``c``: the executor's ``counter``); the weighted mean distance ``sum_t decay^t ||a_t - a_prev_{c+t}|| /
      sum_t decay^t`` over those steps, so consecutive chunks stay in one mode instead of switching at every
      re-plan;
    - *mode*: the mean distance per step to the other candidates (the medoid of the samples scores lowest), a
      sample of the distribution's dominant mode rather than the mean of its modes;

    and the candidate of lowest ``coherence_weight * coherence + mode_weight * mode`` is kept
    (docs/findings.md, "One flow step returns the conditional mean").

    The previous chunk is the unnormalised ``action_chunk`` that TorchRL's ``MultiStepActorWrapper`` (the
    ``ChunkExecutor``) caches in the TensorDict it passes to the policy, with its ``counter``. At an episode's
    first step (``is_init``) or without a cached chunk (a single call) the coherence term is absent: the mode
    term decides, or, with ``mode_weight=0``, candidate 0 is kept.

    Args:
        generate: module writing ``latent`` and ``action_chunk_norm`` from the conditions.
        candidates: chunks sampled per observation (>= 2).
        normalizer: the action statistics (the cached chunk is unnormalised).
        decay: coherence weight ratio of consecutive overlapping steps (1: all equal; below 1 the nearest count most).
        coherence_weight, mode_weight: weights of the two terms (>= 0, not both 0); ``SELECTS`` names the three
            choices a method config offers (``select``).
    """

    SELECTS = {"coherence": (1.0, 0.0), "mode": (0.0, 1.0), "both": (1.0, 1.0)}  # (coherence_weight, mode_weight)

    def __init__(self, generate: TensorDictModuleBase, candidates: int, normalizer: MinMaxNormalizer,
                 decay: float = 0.9, coherence_weight: float = 1.0, mode_weight: float = 0.0, *,
                 chunk_key: str = keys.ACTION_CHUNK, counter_key: str = keys.CHUNK_COUNTER,
                 init_key: str = keys.IS_INIT):
        super().__init__()
        if int(candidates) != candidates or candidates < 2:
            raise ValueError(f"candidates must be a whole number >= 2 (chunks to choose from), got {candidates}")
        if not 0.0 < decay <= 1.0:
            raise ValueError(f"decay must lie in (0, 1] (weight ratio of consecutive steps), got {decay}")
        if not (coherence_weight >= 0 and mode_weight >= 0 and coherence_weight + mode_weight > 0):
            raise ValueError(f"coherence_weight={coherence_weight} and mode_weight={mode_weight} must be >= 0 and not "
                             "both 0 (nothing would choose among the candidates)")
        self.generate, self.candidates, self.normalizer, self.decay = generate, int(candidates), normalizer, decay
        self.coherence_weight, self.mode_weight = float(coherence_weight), float(mode_weight)
        self.chunk_key, self.counter_key, self.init_key = chunk_key, counter_key, init_key
        self.in_keys = list(generate.in_keys)
        self.out_keys = [keys.LATENT, keys.ACTION_CHUNK_NORM]

    def previous(self, td: TensorDictBase, b: int) -> tuple[Tensor, Tensor] | None:
        """The cached chunk, normalised, [b, H, A] and the actions taken from it [b]; None when absent."""
        names = td.keys()
        if self.chunk_key not in names or self.counter_key not in names:
            return None
        cached = td.get(self.chunk_key)
        prev = self.normalizer.normalize(keys.ACTION, cached.reshape(b, *cached.shape[-2:]))
        taken = td.get(self.counter_key).reshape(b).long()
        if self.init_key in names:  # a new episode: the cache belongs to the last one
            taken = taken.masked_fill(td.get(self.init_key).reshape(b), prev.shape[1])
        return prev, taken

    def coherence(self, cand: Tensor, prev: Tensor, taken: Tensor) -> Tensor:
        """``[b, N]`` weighted mean distance of candidates ``[b, N, H, A]`` to the unexecuted rest of ``prev``
        (0 where nothing is left unexecuted)."""
        h = cand.shape[2]
        t = torch.arange(h, device=cand.device)
        src = taken[:, None] + t[None, :]  # [b, H]: the previous chunk's step under step t
        valid = src < h  # steps the previous chunk still covers
        rest = prev.gather(1, src.clamp(max=h - 1)[..., None].expand(-1, -1, prev.shape[-1]))  # [b, H, A]
        w = self.decay ** t.to(cand.dtype) * valid.to(cand.dtype)  # [b, H]
        dist = (cand - rest[:, None]).norm(dim=-1)  # [b, N, H]
        return (dist * w[:, None]).sum(-1) / w.sum(-1, keepdim=True).clamp(min=1e-12)

    @staticmethod
    def mode(cand: Tensor) -> Tensor:
        """``[b, N]`` mean distance per step of each candidate ``[b, N, H, A]`` to the others."""
        n = cand.shape[1]
        dist = (cand[:, :, None] - cand[:, None]).norm(dim=-1).mean(-1)  # [b, N, N]
        return dist.sum(-1) / (n - 1)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        lead = td.batch_size
        b, n = math.prod(lead), self.candidates
        flat = td.select(*self.in_keys).reshape(b)
        out = self.generate(flat.repeat_interleave(n, dim=0))
        chunks = out.get(keys.ACTION_CHUNK_NORM).reshape(b, n, *out.get(keys.ACTION_CHUNK_NORM).shape[1:])
        latents = out.get(keys.LATENT).reshape(b, n, *out.get(keys.LATENT).shape[1:])
        score = torch.zeros(b, n, dtype=chunks.dtype, device=chunks.device)
        if self.mode_weight > 0:
            score = score + self.mode_weight * self.mode(chunks)
        prev = self.previous(td, b) if self.coherence_weight > 0 else None
        if prev is not None:
            score = score + self.coherence_weight * self.coherence(chunks, prev[0].to(chunks), prev[1].to(chunks.device))
        pick = score.argmin(1)  # all zero (no criterion applies): candidate 0
        rows = torch.arange(b, device=chunks.device)
        td.set(keys.LATENT, latents[rows, pick].reshape(*lead, *latents.shape[2:]))
        td.set(keys.ACTION_CHUNK_NORM, chunks[rows, pick].reshape(*lead, *chunks.shape[2:]))
        return td

