"""Training windows: an observation history and the action chunk that follows it.

For every frame ``t`` of every episode, a window holds the ``n_obs_steps`` observations ending
at ``t`` (before the episode start, the first frame repeats) and the ``horizon`` actions from ``t``
(past the episode end, the last action repeats and ``action_is_pad`` marks it) — the padding of
Diffusion Policy / DP3 training. TorchRL's ``SliceSampler`` can read the same dataset (it pads
only at the end); this index also pads the start, so the first action of every episode is a
training target.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import torch
from tensordict import TensorDict, TensorDictBase

from colaflow import keys


class WindowIndex:
    """Precomputed window indices over the frames of selected episodes, sampled by a seeded generator.

    Args:
        frames: all frames (batch size [F]) with an ``episode`` key; loaded into memory once.
        obs_keys: observation keys to stack into a history (``[B, To, ...]``).
        n_obs_steps: history length ``To``.
        horizon: action chunk length.
        episodes: episode ids to use (e.g. the training split); all by default.
    """

    def __init__(
        self,
        frames: TensorDictBase,
        obs_keys: Sequence[str],
        n_obs_steps: int,
        horizon: int,
        episodes: Sequence[int] | None = None,
    ):
        if n_obs_steps < 1 or horizon < 1:
            raise ValueError(f"n_obs_steps and horizon must be >= 1, got {n_obs_steps} and {horizon}")
        missing = [k for k in (*obs_keys, keys.ACTION, keys.EPISODE) if k not in frames.keys()]
        if missing:
            raise KeyError(f"dataset lacks keys {missing}; it holds {sorted(frames.keys())}")
        self.obs_keys = list(obs_keys)
        self.n_obs_steps = n_obs_steps
        self.horizon = horizon
        self.frames = frames.select(*self.obs_keys, keys.ACTION, keys.EPISODE).to_tensordict()
        ep = self.frames.get(keys.EPISODE)
        wanted = torch.unique(ep) if episodes is None else torch.as_tensor(list(episodes), dtype=torch.int64)
        self.episodes = [int(e) for e in wanted.tolist()]  # the episodes the windows are cut from
        obs_idx, act_idx, pad = [], [], []
        for e in self.episodes:
            where = torch.nonzero(ep == e).flatten()
            if where.numel() == 0:
                raise ValueError(f"episode {e} is not in the dataset")
            start, length = int(where[0]), int(where.numel())
            t = torch.arange(length)
            o = (t[:, None] + torch.arange(-n_obs_steps + 1, 1)[None]).clamp(min=0)
            a = t[:, None] + torch.arange(horizon)[None]
            pad.append(a >= length)
            obs_idx.append(start + o)
            act_idx.append(start + a.clamp(max=length - 1))
        if not obs_idx:
            raise ValueError("no episodes selected: the dataset (or its split) is empty")
        self.obs_idx = torch.cat(obs_idx)
        self.act_idx = torch.cat(act_idx)
        self.pad = torch.cat(pad)

    def __len__(self) -> int:
        return self.obs_idx.shape[0]

    def to(self, device: torch.device | str) -> WindowIndex:
        """Move the frames and indices to ``device`` (once, e.g. a GPU before training); returns self."""
        self.frames = self.frames.to(device)
        self.obs_idx, self.act_idx, self.pad = (t.to(device) for t in (self.obs_idx, self.act_idx, self.pad))
        return self

    def get(self, index: torch.Tensor) -> TensorDict:
        """Windows at ``index`` as a batch: obs keys ``[B, To, ...]``, ``action_chunk``, ``action_is_pad``."""
        index = index.to(self.obs_idx.device)
        out = TensorDict({}, batch_size=[index.numel()])
        oi = self.obs_idx[index]
        for k in self.obs_keys:
            v = self.frames.get(k)
            out.set(k, v[oi.flatten()].reshape(*oi.shape, *v.shape[1:]))
        out.set(keys.ACTION_CHUNK, self.frames.get(keys.ACTION)[self.act_idx[index]])
        out.set(keys.ACTION_IS_PAD, self.pad[index])
        return out

    def batches(self, batch_size: int, generator: torch.Generator, drop_last: bool = True) -> Iterator[TensorDict]:
        """One shuffled epoch of batches."""
        perm = torch.randperm(len(self), generator=generator)
        stop = len(self) - batch_size + 1 if drop_last and len(self) >= batch_size else len(self)
        for i in range(0, max(stop, 1), batch_size):
            idx = perm[i : i + batch_size]
            if idx.numel():
                yield self.get(idx)


def apply_frame_transforms(frames: TensorDictBase, transforms, chunk: int = 256) -> tuple[TensorDict, list[str]]:
    """Run per-frame transforms over all frames (in chunks, in memory); returns frames and the new keys."""
    frames = frames.to_tensordict()
    new_keys: list[str] = []
    for t in transforms:
        parts = [t(frames[i : i + chunk].clone()) for i in range(0, frames.shape[0], chunk)]
        frames = torch.cat(parts, 0)
        new_keys += [k for k in t.out_keys if k not in new_keys]
    return frames, new_keys


def episode_starts(episode: torch.Tensor) -> torch.Tensor:
    """Frame index where each episode begins, for a frame-ordered ``episode`` id column [N]."""
    return torch.cat([torch.zeros(1, dtype=torch.long), torch.nonzero(episode[1:] != episode[:-1])[:, 0] + 1])


def split_episodes(n_episodes: int, val_fraction: float, seed: int = 0) -> tuple[list[int], list[int]]:
    """Deterministic train/validation split of episode ids (at least one validation episode if >1)."""
    if n_episodes < 1:
        raise ValueError("the dataset holds no episodes")
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must lie in [0, 1), got {val_fraction}")
    perm = torch.randperm(n_episodes, generator=torch.Generator().manual_seed(seed)).tolist()
    n_val = max(1, round(n_episodes * val_fraction)) if n_episodes > 1 and val_fraction > 0 else 0
    return sorted(perm[n_val:]), sorted(perm[:n_val])


def minmax_stats(frames: TensorDictBase, key_list: Sequence[str]) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """Per-dimension min and max of each key over all frames (last dim is the feature dim)."""
    out = {}
    for k in key_list:
        v = frames.get(k).float()
        v = v.reshape(-1, v.shape[-1])
        out[k] = (v.min(0).values, v.max(0).values)
    return out
