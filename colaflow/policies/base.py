"""The contract every method (CoLA-Flow, its ablations and the baselines) implements.

A method is an ``nn.Module`` built from one config dataclass (``config_class``, via
``from_config``); it owns its normaliser and its networks, trains in the named ``stages`` (each
trains ``stage_parameters(stage)``, after ``begin_stage`` froze what the stage keeps fixed), reports
held-out ``validation_metrics`` and exposes a chunk policy (``chunk_policy(seed, sample_steps)``): a
TensorDict module mapping raw observations (a leading ``n_obs_steps`` time dim on each observation
key) to an unnormalised ``action_chunk``. The trainer, the checkpoint format, the executor and the
evaluation runner only see this contract, so swapping a method is a config change
(docs/architecture.md, "Methods"; docs/adding_a_method.md walks through adding one).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor, nn

from colaflow.modules.normalizer import MinMaxNormalizer

C = TypeVar("C")
# Keys of a method config that are bookkeeping, not options: ``id`` names the config (results,
# folders; the registry id, or a variant's own), ``variant_of`` the registry id a variant reuses.
CONFIG_META_KEYS = ("id", "variant_of", "paper", "_target_")


@dataclass(frozen=True)
class ShapeMeta:
    """Shapes a method is built for; read from the dataset and checked at load time."""

    action_dim: int
    agent_pos_dim: int
    n_points: int = 512
    wrist_size: int = 84
    pixels_size: int = 84
    n_obs_steps: int = 2
    horizon: int = 16  # predicted chunk length (how the chunks are executed: ExecutorConfig)
    hand_xyz: int | None = None  # start of the end effector's world xyz in agent_pos (None: joint angles, Adroit)
    gripper_dims: tuple[int, ...] = ()  # action dims that command a gripper (dataset meta; (): none, e.g. Adroit)

    def __post_init__(self) -> None:
        dims = tuple(int(d) for d in self.gripper_dims)  # a checkpoint's JSON gives a list
        if any(not 0 <= d < self.action_dim for d in dims) or len(set(dims)) != len(dims):
            raise ValueError(f"gripper_dims {list(dims)} must be distinct action dims in [0, {self.action_dim})")
        object.__setattr__(self, "gripper_dims", dims)


def config_from_dict(cls: type[C], cfg: Mapping[str, Any]) -> C:
    """Build the config dataclass ``cls`` from a method config (drops ``CONFIG_META_KEYS``).

    Unknown options raise a ``ValueError`` listing the valid ones; list values become tuples.
    """
    opts = {k: v for k, v in cfg.items() if k not in CONFIG_META_KEYS}
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(opts) - names)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown option(s) {unknown}; valid options: {sorted(names)}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in opts.items()})


def check_positive(obj: object, *fields: str) -> None:
    """Raise ``ValueError`` unless every named field of ``obj`` is a positive int (or a tuple of them)."""
    for f in fields:
        vals = getattr(obj, f)
        for v in vals if isinstance(vals, tuple) else (vals,):
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{type(obj).__name__}.{f} must be positive integers, got {vals!r}")


class PolicyMethod(nn.Module):
    """Base class of every method. Subclasses set ``id``, ``config_class``, ``stages`` and ``obs_keys``."""

    id: ClassVar[str] = "base"  # registry id (recipes/configs/method/<id>.yaml)
    config_class: ClassVar[type]
    stages: tuple[str, ...] = ("main",)
    obs_keys: tuple[str, ...] = ()

    def __init__(self, shape_meta: ShapeMeta, normalizer: MinMaxNormalizer, config: Any = None):
        super().__init__()
        self.shape_meta = shape_meta
        self.normalizer = normalizer
        self.config = config
        self.__dict__["_frozen"] = []  # modules frozen by begin_stage; outside the module tree

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any], shape_meta: ShapeMeta, normalizer: MinMaxNormalizer) -> PolicyMethod:
        """Build the method from a method config (its options plus ``CONFIG_META_KEYS``)."""
        return cls(shape_meta, normalizer, config_from_dict(cls.config_class, cfg))

    # --- training -------------------------------------------------------------------------
    def check_stage(self, stage: str) -> None:
        if stage not in self.stages:
            raise ValueError(f"{self.id} trains in stages {self.stages}, not {stage!r}")

    def compute_loss(self, stage: str, batch: TensorDictBase) -> dict[str, Tensor]:
        """Named loss terms for one batch (keys start with ``loss_``; the trainer sums them).

        ``batch`` has batch size [B] and raw (unnormalised) values: observation keys with a time
        dim ``[B, n_obs_steps, ...]``, ``action_chunk`` [B, horizon, A], ``action_is_pad`` [B, horizon].
        """
        raise NotImplementedError

    def stage_parameters(self, stage: str) -> Iterator[nn.Parameter]:
        """Parameters trained in ``stage`` (others are frozen during it)."""
        self.check_stage(stage)
        return self.parameters()

    def frame_transforms(self) -> list:
        """Deterministic per-frame transforms run once over the dataset before training (e.g. FPSGroup).

        Their ``out_keys`` join the observation keys of training batches, so the per-step work is
        done once instead of every step; the chunk policy runs the same transforms at inference.
        """
        return []

    def begin_stage(self, stage: str, batches: Iterable[TensorDictBase]) -> None:
        """Hook run before a stage trains, e.g. to freeze an encoder and fit latent statistics."""
        self.check_stage(stage)

    def freeze(self, modules: Iterable[nn.Module]) -> None:
        """Freeze ``modules`` (no grad, eval mode, kept in eval by ``train()``); an empty list unfreezes."""
        for m in self.__dict__["_frozen"]:
            m.requires_grad_(True)
        self.__dict__["_frozen"] = [m for m in modules if m is not None]
        for m in self.__dict__["_frozen"]:
            m.requires_grad_(False)
        self.train(self.training)

    def train(self, mode: bool = True) -> PolicyMethod:
        """A frozen module stays in eval mode (no BatchNorm or VQ codebook updates while frozen)."""
        super().train(mode)
        for m in self.__dict__.get("_frozen", []):
            m.eval()
        return self

    def statistics_names(self) -> tuple[str, ...]:
        """Submodules and buffers holding fitted statistics (saved alone too, ``stats.safetensors``)."""
        return ("normalizer",)

    def validation_metrics(self, stage: str, batch: TensorDictBase) -> dict[str, float]:
        """Held-out metrics of ``stage`` on one batch (the trainer averages them); none by default."""
        self.check_stage(stage)
        return {}

    # --- inference ------------------------------------------------------------------------
    def chunk_policy(self, seed: int | None = None, sample_steps: int | None = None) -> TensorDictModuleBase:
        """Raw observations -> ``action_chunk`` as a TensorDict module sharing this method's networks.

        ``seed`` seeds the base noise (``None``: the method's default); ``sample_steps`` is the sampler's
        number of network evaluations, for methods that have that option (others raise ``ValueError``).
        """
        raise NotImplementedError

    def predict_chunk(self, obs: TensorDictBase, generator=None) -> Tensor:
        """Unnormalised action chunk [B, horizon, A] for observations of batch size [B]."""
        raise NotImplementedError
