"""Trajectory-level latent action VAE (paper §III-A, Fig. 2; docs/methods.md).

Encoder: a normalised action chunk ``A`` [..., L, A_dim] is split into K segments of c = L / K steps;
each segment is embedded by a small temporal Conv1d, a GRU runs over the K segment embeddings
(``h_k = GRU(x_k, h_{k-1})``), and ``z_k ~ N(mu(h_k), sigma(h_k))``. The recurrence makes each code
depend on the previous segments, giving a coherent latent trajectory ``Z`` [..., K, Dz].

Decoder: one MLP shared by all segments, ``A^(k) = f(z_k | v)``, whose hidden layers are modulated by
FiLM from an execution-time feature ``v`` (the wrist-camera feature); without ``v`` the FiLM layers are
absent (identity), so the decoder reads the latent only. With ``binary_dims`` (the gripper switch
``gripper_head``) those action dims leave the continuous regression: a separate linear head gives one
open/closed logit per step and dim, and the decoded chunk holds exactly -1 or +1 there (the demos' open
and closed commands in normalised units), so a saturating gripper command is not regressed with the arm.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import Tensor, nn

from colaflow.modules.film import FiLM


class LatentActionEncoder(nn.Module):
    """``forward(chunk [..., L, A]) -> (mean, std)``, each [..., K, latent_dim].

    Args:
        action_dim: action size A.
        horizon: chunk length L (must be a multiple of ``n_segments``).
        n_segments: number of segments K; each spans ``c = horizon // n_segments`` steps.
        latent_dim: size Dz of each latent code.
        embed_dim: width of the segment embedding (temporal Conv1d output).
        hidden_dim: GRU hidden size.
    """

    LOG_STD_RANGE = (-10.0, 2.0)

    def __init__(self, action_dim: int, horizon: int = 16, n_segments: int = 4, latent_dim: int = 16,
                 embed_dim: int = 128, hidden_dim: int = 128):
        super().__init__()
        if horizon % n_segments:
            raise ValueError(f"horizon {horizon} must split into n_segments={n_segments} equal segments")
        self.action_dim, self.horizon, self.n_segments = action_dim, horizon, n_segments
        self.segment_len = horizon // n_segments
        self.latent_dim = latent_dim
        # temporal conv inside a segment, then a conv whose kernel spans the segment -> one embedding
        self.embed = nn.Sequential(
            nn.Conv1d(action_dim, embed_dim, kernel_size=3, padding=1),
            nn.GELU(),
            nn.Conv1d(embed_dim, embed_dim, kernel_size=self.segment_len),
            nn.GELU(),
        )
        self.gru = nn.GRU(embed_dim, hidden_dim, batch_first=True)
        self.head = nn.Linear(hidden_dim, 2 * latent_dim)

    def forward(self, chunk: Tensor) -> tuple[Tensor, Tensor]:
        if chunk.dim() < 2 or tuple(chunk.shape[-2:]) != (self.horizon, self.action_dim):
            raise ValueError(
                f"action chunk must be [..., {self.horizon}, {self.action_dim}], got {tuple(chunk.shape)}"
            )
        lead = chunk.shape[:-2]
        k, c = self.n_segments, self.segment_len
        seg = chunk.reshape(-1, k, c, self.action_dim)
        b = seg.shape[0]
        x = self.embed(seg.reshape(b * k, c, self.action_dim).transpose(1, 2)).reshape(b, k, -1)
        h, _ = self.gru(x)  # [B, K, hidden]
        mean, log_std = self.head(h).chunk(2, dim=-1)
        std = log_std.clamp(*self.LOG_STD_RANGE).exp()
        return mean.reshape(*lead, k, self.latent_dim), std.reshape(*lead, k, self.latent_dim)


class LatentActionDecoder(nn.Module):
    """``forward(z [..., K, Dz], cond [..., F] | None) -> chunk [..., K * c, A]`` (normalised actions).

    Args:
        action_dim: action size A; segment_len: steps c decoded per latent code.
        latent_dim: Dz; hidden_dim: MLP width; n_hidden: number of hidden layers (each FiLM-modulated).
        cond_dim: size of the conditioning feature ``v`` (``None``: no conditioning, identity FiLM).
        binary_dims: action dims decoded by the binary head as exactly -1 / +1 (``()``: none, every dim regressed).
    """

    def __init__(self, action_dim: int, latent_dim: int = 16, segment_len: int = 4, hidden_dim: int = 256,
                 n_hidden: int = 2, cond_dim: int | None = None, binary_dims: tuple[int, ...] = ()):
        super().__init__()
        if n_hidden < 1:
            raise ValueError(f"n_hidden must be >= 1, got {n_hidden}")
        self.action_dim, self.latent_dim, self.segment_len = action_dim, latent_dim, segment_len
        self.cond_dim = cond_dim
        self.binary_dims = tuple(int(d) for d in binary_dims)
        if any(not 0 <= d < action_dim for d in self.binary_dims) or len(set(self.binary_dims)) != len(self.binary_dims):
            raise ValueError(f"binary_dims {list(self.binary_dims)} must be distinct action dims in [0, {action_dim})")
        self.regressed_dims = tuple(d for d in range(action_dim) if d not in self.binary_dims)
        dims = [latent_dim] + [hidden_dim] * n_hidden
        self.layers = nn.ModuleList(nn.Linear(i, o) for i, o in zip(dims[:-1], dims[1:], strict=True))
        self.films = nn.ModuleList(FiLM(cond_dim, hidden_dim) for _ in range(n_hidden)) if cond_dim else None
        self.act = nn.GELU()
        self.out = nn.Linear(hidden_dim, segment_len * len(self.regressed_dims))
        self.binary_out = nn.Linear(hidden_dim, segment_len * len(self.binary_dims)) if self.binary_dims else None
        if self.binary_dims:  # where each action dim sits in [regressed dims, binary dims]
            order = self.regressed_dims + self.binary_dims
            self.register_buffer("dim_order", torch.tensor([order.index(d) for d in range(action_dim)]), persistent=False)

    def decode(self, z: Tensor, cond: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        """``(chunk [..., L, A], logits [..., L, len(binary_dims)] | None)``: the chunk holds -1 / +1 (no
        gradient) at the binary dims, whose logits (closed > 0) the training loss reads."""
        if z.dim() < 2 or z.shape[-1] != self.latent_dim:
            raise ValueError(f"latent must be [..., K, {self.latent_dim}], got {tuple(z.shape)}")
        if (cond is None) != (self.films is None):
            need = "needs a conditioning feature" if cond is None else "was built without conditioning (cond_dim=None)"
            raise ValueError(f"LatentActionDecoder {need}")
        h = z
        for i, layer in enumerate(self.layers):
            h = self.act(layer(h))
            if self.films is not None:
                h = self.films[i](h, cond)
        length = z.shape[-2] * self.segment_len
        out = self.out(h).reshape(*z.shape[:-2], length, len(self.regressed_dims))  # [..., K * c, A_regressed]
        if self.binary_out is None:
            return out, None
        logits = self.binary_out(h).reshape(*z.shape[:-2], length, len(self.binary_dims))
        binary = torch.where(logits.detach() > 0, 1.0, -1.0).to(out.dtype)
        return torch.cat([out, binary], dim=-1).index_select(-1, self.dim_order), logits

    def forward(self, z: Tensor, cond: Tensor | None = None) -> Tensor:
        return self.decode(z, cond)[0]


def reparameterize(mean: Tensor, std: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Sample ``z = mean + std * eps`` with ``eps ~ N(0, I)`` (differentiable in mean and std)."""
    eps = torch.randn(mean.shape, dtype=mean.dtype, device=mean.device, generator=generator)
    return mean + std * eps


class LatentStandardizer(nn.Module):
    """Mean/std of the frozen encoder's posterior means; flow targets are ``(z - mean) / std``.

    Every dimension is scaled to unit variance (the paper's per-dimension standardised latents).
    ``mean`` and ``std`` are buffers of shape ``latent_shape`` (e.g. [K, Dz]), so they are saved
    in the state dict with the model; ``fitted`` records whether ``fit`` ran.
    """

    def __init__(self, latent_shape: tuple[int, ...], min_std: float = 1e-3):
        super().__init__()
        if min_std <= 0:
            raise ValueError(f"min_std must be > 0, got {min_std}")
        self.min_std = min_std
        self.register_buffer("mean", torch.zeros(latent_shape))
        self.register_buffer("std", torch.ones(latent_shape))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    @torch.no_grad()
    def fit(self, total: Tensor, total_sq: Tensor, count: int) -> None:
        """Set the statistics from running sums over ``count`` samples (``sum z``, ``sum z^2``)."""
        if count < 2:
            raise ValueError(f"need at least 2 latent samples to fit their statistics, got {count}")
        mean = total / count
        var = (total_sq / count - mean.square()).clamp(min=0.0) * count / (count - 1)
        self.mean.copy_(mean)
        self.std.copy_(var.sqrt().clamp(min=self.min_std))
        self.fitted.fill_(True)

    @torch.no_grad()
    def fit_stream(self, latents: Iterable[Tensor]) -> None:
        """Fit from an iterable of latent batches ``[B, *latent_shape]`` (accumulated in float64)."""
        total = total_sq = None
        count = 0
        for z in latents:
            z = z.double().reshape(-1, *self.mean.shape)
            total = z.sum(0) if total is None else total + z.sum(0)
            total_sq = z.square().sum(0) if total_sq is None else total_sq + z.square().sum(0)
            count += z.shape[0]
        if total is None:
            raise ValueError("fitting the latent statistics needs training batches; got none")
        self.fit(total.float(), total_sq.float(), count)

    def scale(self, z: Tensor) -> Tensor:
        return (z - self.mean) / self.std

    def unscale(self, x: Tensor) -> Tensor:
        return x * self.std + self.mean
