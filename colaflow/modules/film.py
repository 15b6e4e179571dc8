"""Feature-wise linear modulation (FiLM, Perez et al. 2018) and its hierarchical chain (paper §III-C).

``FiLM`` maps a condition vector to a per-channel scale and shift, ``h' = gamma * h + beta`` with
``gamma = 1 + delta``. With ``zero_init`` (the default) the last layer starts at zero, so a fresh layer is
the identity and conditioning starts as a no-op; without it the head keeps PyTorch's default init (as
DP3's conditional UNet does), so the condition, and the gradient to its encoder, act from the first step. ``HierarchicalFiLM`` applies one FiLM per condition in a fixed order;
CoLA-Flow uses (local geometry feature, center feature): local modulation first, then center-level.
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn


class FiLM(nn.Module):
    """``forward(h [..., *mid, C], cond [..., D]) -> gamma(cond) * h + beta(cond)``, channels last.

    The condition's leading dims must match ``h``'s leading dims; the scale and shift broadcast over
    any extra middle dims of ``h`` (e.g. the K latent tokens).

    Args:
        cond_dim: size of the condition vector.
        channels: number of channels ``C`` of the modulated activation.
        hidden: width of the MLP's hidden layer (``None``: a single linear layer).
        zero_init: start the head at zero (identity FiLM) instead of PyTorch's default init.
    """

    def __init__(self, cond_dim: int, channels: int, hidden: int | None = None, zero_init: bool = True):
        super().__init__()
        if cond_dim <= 0 or channels <= 0:
            raise ValueError(f"FiLM needs positive cond_dim and channels, got {cond_dim}, {channels}")
        self.channels = channels
        head = nn.Linear(hidden or cond_dim, 2 * channels)
        if zero_init:
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)
        layers: list[nn.Module] = [nn.Linear(cond_dim, hidden), nn.GELU()] if hidden else []
        self.mlp = nn.Sequential(*layers, head)

    def forward(self, h: Tensor, cond: Tensor) -> Tensor:
        extra = h.dim() - cond.dim()
        if extra < 0 or h.shape[: cond.dim() - 1] != cond.shape[:-1]:
            raise ValueError(
                f"FiLM: activation {tuple(h.shape)} and condition {tuple(cond.shape)} must share leading dims"
            )
        gamma, beta = self.scale_shift(cond, extra)
        return gamma * h + beta

    def scale_shift(self, cond: Tensor, extra: int = 0) -> tuple[Tensor, Tensor]:
        """``(gamma, beta)`` of ``cond``, shaped to broadcast over ``extra`` middle dims of the activation.

        Computed once, they modulate any number of activations under the same condition (a sampler's steps).
        """
        delta_gamma, beta = self.mlp(cond).chunk(2, dim=-1)
        shape = (*cond.shape[:-1], *([1] * extra), self.channels)
        return 1.0 + delta_gamma.reshape(shape), beta.reshape(shape)


class HierarchicalFiLM(nn.Module):
    """A chain of FiLM stages applied in order: ``h -> FiLM_1(h, c_1) -> FiLM_2(., c_2) -> ...``.

    With ``cond_dims=(F_l, F_c)`` this is the paper's two-stage geometric conditioning:
    ``h' = gamma_l * h + beta_l`` from ``MLP_l(f_l)``, then ``h'' = gamma_c * h' + beta_c`` from
    ``MLP_c(f_c)``. Identity at initialisation when ``zero_init``.
    """

    def __init__(self, cond_dims: Sequence[int], channels: int, hidden: int | None = None, zero_init: bool = True):
        super().__init__()
        if not cond_dims:
            raise ValueError("HierarchicalFiLM needs at least one condition size")
        self.stages = nn.ModuleList(FiLM(d, channels, hidden, zero_init) for d in cond_dims)

    def _staged(self, conds: Sequence[Tensor]) -> zip:
        """``(stage, condition)`` pairs in order; one condition per stage or ``ValueError``."""
        if len(conds) != len(self.stages):
            raise ValueError(f"HierarchicalFiLM expects {len(self.stages)} conditions, got {len(conds)}")
        return zip(self.stages, conds, strict=True)

    def forward(self, h: Tensor, *conds: Tensor) -> Tensor:
        for film, cond in self._staged(conds):
            h = film(h, cond)
        return h

    def scale_shifts(self, conds: Sequence[Tensor], extra: int = 0) -> list[tuple[Tensor, Tensor]]:
        """Every stage's ``(gamma, beta)`` (``FiLM.scale_shift``), for ``modulate``."""
        return [film.scale_shift(cond, extra) for film, cond in self._staged(conds)]

    @staticmethod
    def modulate(h: Tensor, scale_shifts: Sequence[tuple[Tensor, Tensor]]) -> Tensor:
        """The chain applied with precomputed ``scale_shifts``: the same values as ``forward``."""
        for gamma, beta in scale_shifts:
            h = gamma * h + beta
        return h
