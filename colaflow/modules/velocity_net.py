"""Velocity network ``v(x, tau, cond)`` over a short sequence of latent tokens (docs/architecture.md, "Flow defaults").

With a second time input (``interval_time``) the same nets predict MeanFlow's average velocity
``u(x, tau, s)`` from ``tau`` and ``interval = s - tau`` (``colaflow/modules/mean_flow.py``).

Used by ``ConsistencyFlow`` for CoLA-Flow's latent trajectory ``Z`` [B, K, Dz] and reusable for any
token latent (VQ-Flow). Each residual block mixes the K tokens with a 1D convolution, adds a
sinusoidal time embedding, then applies a chain of FiLM stages in the order of ``cond_dims``: for
CoLA-Flow ``{"local": f_l, "center": f_c, "state": s}`` — the paper's hierarchical geometric FiLM
(local first, then center), then the proprioceptive state. ``cond_input=True`` also adds a projection
of all conditions to every token's input embedding (a direct path that does not wait for the FiLM heads).
What depends on the condition alone (the FiLM scales and shifts, that projection) is computed once by
``prepare_condition`` and reused by every step of a multi-step sampler.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from colaflow.modules.film import HierarchicalFiLM


class SinusoidalTimeEmbedding(nn.Module):
    """``tau [B] -> [B, dim]`` sinusoidal features of ``scale * tau`` (tau in [0, 1])."""

    def __init__(self, dim: int, scale: float = 1000.0, max_period: float = 10000.0):
        super().__init__()
        if dim % 2:
            raise ValueError(f"time embedding dim must be even, got {dim}")
        half = dim // 2
        self.scale = scale
        self.register_buffer(
            "freqs", torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32) / half),
            persistent=False,
        )

    def forward(self, tau: Tensor) -> Tensor:
        args = self.scale * tau.to(self.freqs.dtype)[:, None] * self.freqs[None]
        return torch.cat([args.sin(), args.cos()], dim=-1)


def time_mlp(time_dim: int, hidden_dim: int) -> nn.Sequential:
    """Sinusoidal features of a time in [0, 1], then Linear-GELU-Linear to ``hidden_dim``."""
    return nn.Sequential(SinusoidalTimeEmbedding(time_dim), nn.Linear(time_dim, hidden_dim), nn.GELU(),
                         nn.Linear(hidden_dim, hidden_dim))


class TokenConv1d(nn.Module):
    """Same-padded 1D convolution over the token axis of ``[B, K, C]`` (channels last).

    Computed as one ``Linear`` on each token's zero-padded window ``[h_{k-r}, ..., h_{k+r}]``, which is
    the convolution itself and avoids the CPU convolution overhead at K = 4 tokens.
    """

    def __init__(self, channels: int, kernel_size: int = 3):
        super().__init__()
        if kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd (same padding), got {kernel_size}")
        self.kernel_size = kernel_size
        self.linear = nn.Linear(kernel_size * channels, channels)

    def forward(self, h: Tensor) -> Tensor:
        r, k = self.kernel_size // 2, h.shape[1]
        padded = F.pad(h, (0, 0, r, r))
        windows = torch.cat([padded[:, i : i + k] for i in range(self.kernel_size)], dim=-1)
        return self.linear(windows)


class _Block(nn.Module):
    def __init__(self, hidden: int, cond_dims: list[int], film_hidden: int | None, film_zero_init: bool = True):
        super().__init__()
        self.norm = nn.LayerNorm(hidden)
        self.mix = TokenConv1d(hidden, 3)  # across the K tokens
        self.time = nn.Linear(hidden, hidden)
        self.film = HierarchicalFiLM(cond_dims, hidden, film_hidden, film_zero_init)
        self.act = nn.GELU()
        self.out = nn.Linear(hidden, hidden)

    def forward(self, h: Tensor, t_emb: Tensor, films: list[tuple[Tensor, Tensor]]) -> Tensor:
        """``films``: this block's FiLM scales and shifts (``self.film.scale_shifts``)."""
        y = self.mix(self.norm(h))
        y = self.act(y + self.time(t_emb)[:, None])
        y = self.film.modulate(y, films)
        return h + self.out(self.act(y))


@dataclass(frozen=True)
class PreparedCondition:
    """What ``LatentVelocityNet`` computes from the condition alone, reused by every step of a sampler.

    ``token_bias``: the conditions' projection added to the token inputs ``[B, 1, H]`` (``cond_input``);
    ``films``: per block, each FiLM stage's ``(gamma, beta)``.
    """

    batch: int
    token_bias: Tensor | None
    films: tuple[list[tuple[Tensor, Tensor]], ...]


def ordered_conds(names: list[str], cond: Tensor | Mapping[str, Tensor], owner: str) -> list[Tensor]:
    """The conditions of ``cond`` in the order ``names`` (a plain tensor when there is one condition)."""
    if isinstance(cond, Tensor):
        if len(names) != 1:
            raise ValueError(f"pass a dict with conditions {names}, not a single tensor")
        return [cond]
    missing = [n for n in names if n not in cond]
    if missing:
        raise KeyError(f"{owner}: missing conditions {missing} (expects {names})")
    return [cond[n] for n in names]


def check_tokens(x: Tensor, n_tokens: int, latent_dim: int) -> None:
    """Raise ``ValueError`` unless ``x`` is ``[B, n_tokens, latent_dim]``."""
    if x.dim() != 3 or tuple(x.shape[1:]) != (n_tokens, latent_dim):
        raise ValueError(f"x must be [B, {n_tokens}, {latent_dim}], got {tuple(x.shape)}")


class LatentVelocityNet(nn.Module):
    """``forward(x [B, K, Dz], tau [B], cond, interval=None) -> [B, K, Dz]``.

    ``cond`` is a dict with one ``[B, d]`` tensor per entry of ``cond_dims`` (a plain tensor is
    accepted when there is a single condition), or what ``prepare_condition`` made of one. FiLM stages run in ``cond_dims`` order. With
    ``interval_time`` the net has a second time input, ``interval = s - tau`` (MeanFlow's average
    velocity over ``[tau, s]``; ``None`` means 0, the instantaneous velocity), embedded like ``tau``
    and added to its embedding.

    Args:
        latent_dim: Dz; n_tokens: K.
        cond_dims: ordered ``{name: size}`` of the conditioning features.
        hidden_dim: token width; n_blocks: residual blocks; time_dim: sinusoidal embedding size.
        film_hidden: hidden width of each FiLM MLP (``None``: linear FiLM).
        film_zero_init: FiLM heads start at zero (identity) or at PyTorch's default init.
        cond_input: also add a linear projection of the concatenated conditions to the token inputs.
        interval_time: a second time input (built last, so the other weights draw the same values).
    """

    def __init__(self, latent_dim: int, n_tokens: int, cond_dims: Mapping[str, int], hidden_dim: int = 256,
                 n_blocks: int = 3, time_dim: int = 64, film_hidden: int | None = None,
                 film_zero_init: bool = True, cond_input: bool = False, interval_time: bool = False):
        super().__init__()
        if not cond_dims:
            raise ValueError("LatentVelocityNet needs at least one conditioning feature in cond_dims")
        self.latent_dim, self.n_tokens = latent_dim, n_tokens
        self.cond_names = list(cond_dims)
        self.inp = nn.Linear(latent_dim, hidden_dim)
        self.pos = nn.Parameter(torch.zeros(n_tokens, hidden_dim))
        nn.init.normal_(self.pos, std=0.02)
        self.time = time_mlp(time_dim, hidden_dim)
        dims = [int(cond_dims[n]) for n in self.cond_names]
        self.blocks = nn.ModuleList(_Block(hidden_dim, dims, film_hidden, film_zero_init) for _ in range(n_blocks))
        self.cond_in = nn.Linear(sum(dims), hidden_dim) if cond_input else None
        self.out = nn.Sequential(nn.LayerNorm(hidden_dim), nn.Linear(hidden_dim, latent_dim))
        self.interval = time_mlp(time_dim, hidden_dim) if interval_time else None

    def prepare_condition(self, cond: Tensor | Mapping[str, Tensor]) -> PreparedCondition:
        """The FiLM scales and shifts and the token-input projection of ``cond`` (the same values ``forward``
        computes from it), so that a sampler's steps under one condition compute them once."""
        conds = ordered_conds(self.cond_names, cond, "LatentVelocityNet")
        bias = None if self.cond_in is None else self.cond_in(torch.cat(conds, dim=-1))[:, None]
        films = tuple(block.film.scale_shifts(conds, extra=1) for block in self.blocks)
        return PreparedCondition(conds[0].shape[0], bias, films)

    def forward(self, x: Tensor, tau: Tensor, cond: Tensor | Mapping[str, Tensor] | PreparedCondition,
                interval: Tensor | None = None) -> Tensor:
        check_tokens(x, self.n_tokens, self.latent_dim)
        prepared = cond if isinstance(cond, PreparedCondition) else self.prepare_condition(cond)
        if prepared.batch != x.shape[0]:
            raise ValueError(f"LatentVelocityNet: the condition holds {prepared.batch} rows, x {x.shape[0]}")
        h = self.inp(x) + self.pos
        if prepared.token_bias is not None:
            h = h + prepared.token_bias
        tau = tau.expand(x.shape[0]) if tau.dim() == 0 else tau
        t_emb = self.time(tau)
        if self.interval is not None:
            t_emb = t_emb + self.interval(torch.zeros_like(tau) if interval is None else interval.expand_as(tau))
        elif interval is not None:
            raise ValueError("LatentVelocityNet: an interval was given but the net has no second time input; "
                             "build it with interval_time=True")
        for block, films in zip(self.blocks, prepared.films, strict=True):
            h = block(h, t_emb, films)
        return self.out(h)

