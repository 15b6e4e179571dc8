"""The contract every method (CoLA-Flow, its ablations and the baselines) implements.

A method is an ``nn.Module`` that owns its normaliser and its networks, trains in one or more
named stages, and exposes a chunk policy: a TensorDict module mapping raw observations (with a
leading ``n_obs_steps`` time dim on each observation key) to an unnormalised ``action_chunk``.
The trainer, the checkpoint format, the executor and the evaluation runner only see this
contract, so swapping a method is a config change.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass

from tensordict import TensorDictBase
from torch import Tensor, nn

from colaflow.modules.normalizer import MinMaxNormalizer


@dataclass(frozen=True)
class ShapeMeta:
    """Shapes a method is built for; read from the dataset and checked at load time."""

    action_dim: int
    agent_pos_dim: int
    n_points: int = 512
    wrist_size: int = 84
    pixels_size: int = 84
    n_obs_steps: int = 2
    horizon: int = 16  # predicted chunk length
    n_action_steps: int = 8  # executed before replanning


class PolicyMethod(nn.Module):
    """Base class of every method. Subclasses set ``name``, ``stages`` and ``obs_keys``."""

    name: str = "base"
    stages: tuple[str, ...] = ("main",)
    obs_keys: tuple[str, ...] = ()

    def __init__(self, shape_meta: ShapeMeta, normalizer: MinMaxNormalizer):
        super().__init__()
        self.shape_meta = shape_meta
        self.normalizer = normalizer

    # --- training -------------------------------------------------------------------------
    def compute_loss(self, stage: str, batch: TensorDictBase) -> dict[str, Tensor]:
        """Named loss terms for one batch (keys start with ``loss_``; the trainer sums them).

        ``batch`` has batch size [B] and raw (unnormalised) values: observation keys with a time
        dim ``[B, n_obs_steps, ...]``, ``action_chunk`` [B, horizon, A], ``action_is_pad`` [B, horizon].
        """
        raise NotImplementedError

    def stage_parameters(self, stage: str) -> Iterator[nn.Parameter]:
        """Parameters trained in ``stage`` (others are frozen during it)."""
        return self.parameters()

    def frame_transforms(self) -> list:
        """Deterministic per-frame transforms run once over the dataset before training (e.g. FPSGroup).

        Their ``out_keys`` join the observation keys of training batches, so the per-step work is
        done once instead of every step; the chunk policy runs the same transforms at inference.
        """
        return []

    def begin_stage(self, stage: str, batches: Iterable[TensorDictBase]) -> None:  # noqa: B027
        """Hook run before a stage trains, e.g. to freeze an encoder and fit latent statistics."""

    # --- inference ------------------------------------------------------------------------
    def predict_chunk(self, obs: TensorDictBase, generator=None) -> Tensor:
        """Unnormalised action chunk [B, horizon, A] for observations of batch size [B]."""
        raise NotImplementedError
