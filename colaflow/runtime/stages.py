"""The chunk policy's stages as TensorDict modules with explicit ``in_keys``/``out_keys``.

CoLA-Flow's chunk policy (docs/architecture.md "Pipeline") is the ``TensorDictSequential``

    ObservationCheck -> Normalize -> FPSGroup -> PointCloudEncode -> [WristEncode]
        -> ConsistencyFlowSample -> FiLMDecode -> Unnormalize

With ``candidates > 1`` the sampler and decoder run inside ``ChunkSelect`` (``chunk_select.py``), which keeps one
of several sampled chunks.

Every stage works on TensorDicts of any batch size (``[B]`` or ``[]``): observation keys carry
the batch dims first, then the ``n_obs_steps`` history dim. ``ObservationCheck`` is shared by all
methods. ``LatentEncode`` is used in training (action chunk -> posterior).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import Tensor, nn

from colaflow import keys
from colaflow.modules.consistency_flow import ConsistencyFlow
from colaflow.modules.latent_vae import LatentStandardizer
from colaflow.modules.normalizer import MinMaxNormalizer
from colaflow.runtime.inference_config import check_settings
from colaflow.runtime.row_noise import active_row_noise

# ---------------------------------------------------------------------------------------------
# Observation check


PROVIDERS: dict[str, str] = {
    keys.AGENT_POS: "the env's proprioception readout (envs.make_env) or the dataset, with the "
    "n_obs_steps history dim from the history transforms / window sampler",
    keys.POINT_CLOUD: "DepthToPointCloud (colaflow.transforms); add 'point_cloud' to EnvConfig.modalities",
    keys.WRIST_IMAGE: "the wrist-camera MujocoRender (colaflow.transforms); add 'wrist_image' to EnvConfig.modalities",
    keys.PIXELS: "the global-camera MujocoRender (colaflow.transforms); add 'pixels' to EnvConfig.modalities",
    keys.PCD_CENTERS: "FPSGroup (colaflow.transforms.fps_group)",
    keys.PCD_GROUPS: "FPSGroup (colaflow.transforms.fps_group)",
    keys.ACTION_CHUNK: "the window sampler's ActionChunkTransform (colaflow.data)",
    keys.ACTION_IS_PAD: "the window sampler's ActionChunkTransform (colaflow.data)",
}


class Shapes(Protocol):
    """The shapes an observation check reads, as a method's ``ShapeMeta`` (``colaflow.policies.base``) holds them."""

    n_obs_steps: int
    agent_pos_dim: int
    n_points: int
    wrist_size: int
    pixels_size: int
    horizon: int
    action_dim: int


@dataclass(frozen=True)
class ObsSpec:
    """Expected trailing shape (``None`` = any size) and dtype of one key, and what provides it."""

    shape: tuple[int | None, ...]
    dtype: torch.dtype | str  # a torch dtype, or "float" for any floating dtype
    provider: str = "the env or the dataset"


def obs_specs(shape_meta: Shapes, obs_keys: Sequence[str]) -> dict[str, ObsSpec]:
    """The specs of ``obs_keys`` for a method built for ``shape_meta`` (history dim first)."""
    to = shape_meta.n_obs_steps
    table = {
        keys.AGENT_POS: ((to, shape_meta.agent_pos_dim), "float"),
        keys.POINT_CLOUD: ((to, shape_meta.n_points, 3), "float"),
        keys.WRIST_IMAGE: ((to, 3, shape_meta.wrist_size, shape_meta.wrist_size), torch.uint8),
        keys.PIXELS: ((to, 3, shape_meta.pixels_size, shape_meta.pixels_size), torch.uint8),
        keys.ACTION_CHUNK: ((shape_meta.horizon, shape_meta.action_dim), "float"),
        keys.ACTION_IS_PAD: ((shape_meta.horizon,), torch.bool),
    }
    unknown = [k for k in obs_keys if k not in table]
    if unknown:
        raise ValueError(f"no observation spec for {unknown}; known keys: {sorted(table)}")
    return {k: ObsSpec(*table[k], PROVIDERS.get(k, "the env or the dataset")) for k in obs_keys}


def _fmt(shape: Sequence[int | None]) -> str:
    return "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"


class ObservationCheck(TensorDictModuleBase):
    """Fail early, with the fix in the message, on a missing key, a wrong shape/dtype or NaN/inf values.

    Raises ``KeyError`` (missing key: names it and what provides it) or ``ValueError`` (shape, dtype,
    non-finite values). Writes nothing.
    """

    def __init__(self, specs: Mapping[str, ObsSpec]):
        super().__init__()
        self.specs = dict(specs)
        self.in_keys = list(self.specs)
        self.out_keys = []

    @classmethod
    def from_shape_meta(cls, shape_meta: Shapes, obs_keys: Sequence[str]) -> ObservationCheck:
        return cls(obs_specs(shape_meta, obs_keys))

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        batch = tuple(td.batch_size)
        for key, spec in self.specs.items():
            x = td.get(key, None)
            if x is None:
                raise KeyError(f"observation {key!r} {_fmt(spec.shape)} is missing; it is provided by {spec.provider}")
            expected = (*batch, *spec.shape)
            ok = x.dim() == len(expected) and all(e is None or e == s for e, s in zip(expected, x.shape, strict=True))
            if not ok:
                raise ValueError(
                    f"observation {key!r}: expected shape {_fmt(expected)} (batch {list(batch)} + {_fmt(spec.shape)}), "
                    f"received {list(x.shape)}"
                )
            if spec.dtype == "float":
                if not x.is_floating_point():
                    raise ValueError(f"observation {key!r}: expected a floating dtype, received {x.dtype}")
                if not torch.isfinite(x).all():
                    bad = int((~torch.isfinite(x)).sum())
                    raise ValueError(f"observation {key!r} contains {bad} NaN/inf values; check {spec.provider}")
            elif x.dtype != spec.dtype:
                raise ValueError(f"observation {key!r}: expected dtype {spec.dtype}, received {x.dtype}")
        return td


# ---------------------------------------------------------------------------------------------
# Normalisation


class Normalize(TensorDictModuleBase):
    """Min-max normalise ``in_keys`` to [-1, 1] into ``out_keys`` (inputs are left untouched).

    ``stat_keys`` name the normaliser statistics of each key (default: the in key itself; the action
    chunk uses the ``"action"`` statistics).
    """

    def __init__(self, normalizer: MinMaxNormalizer, in_keys: Sequence[str], out_keys: Sequence[str],
                 stat_keys: Sequence[str] | None = None):
        super().__init__()
        if len(in_keys) != len(out_keys):
            raise ValueError("Normalize needs one out key per in key")
        self.normalizer = normalizer
        self.in_keys, self.out_keys = list(in_keys), list(out_keys)
        self.stat_keys = list(stat_keys or in_keys)

    def _apply(self, key: str, x: Tensor) -> Tensor:
        return self.normalizer.normalize(key, x)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        for src, dst, stat in zip(self.in_keys, self.out_keys, self.stat_keys, strict=True):
            td.set(dst, self._apply(stat, td.get(src)))
        return td


class Unnormalize(Normalize):
    """Inverse of ``Normalize``: e.g. ``action_chunk_norm`` -> ``action_chunk`` with the action statistics."""

    def _apply(self, key: str, x: Tensor) -> Tensor:
        return self.normalizer.unnormalize(key, x)


# ---------------------------------------------------------------------------------------------
# Encoders and decoder


class PointCloudEncode(TensorDictModule):
    """Point-cloud encoder stage: writes the local and center features used by the flow's FiLM.

    Default keys are for the geometry encoder (``pcd_groups``, ``pcd_centers`` from FPSGroup); an
    encoder of the raw cloud (DP3) uses ``in_keys=[point_cloud]``. The module returns ``(f_l, f_c)``.
    """

    def __init__(self, encoder: nn.Module, in_keys: Sequence[str] = (keys.PCD_GROUPS, keys.PCD_CENTERS),
                 out_keys: Sequence[str] = (keys.LOCAL_FEATURE, keys.CENTER_FEATURE)):
        super().__init__(encoder, in_keys=list(in_keys), out_keys=list(out_keys))


class LastFrame(nn.Module):
    """Apply ``module`` to the newest frame of a history ``[..., To, ...]`` (``frame_dims`` trailing dims)."""

    def __init__(self, module: nn.Module, frame_dims: int = 3):
        super().__init__()
        self.module, self.frame_dims = module, frame_dims

    def forward(self, x: Tensor) -> Tensor:
        return self.module(x.select(x.dim() - self.frame_dims - 1, -1))


class WristEncode(TensorDictModule):
    """Wrist image history ``[..., To, 3, H, W]`` -> ``wrist_feature`` of the newest frame (decoder's FiLM)."""

    def __init__(self, image_encoder: nn.Module, in_key: str = keys.WRIST_IMAGE, out_key: str = keys.WRIST_FEATURE):
        super().__init__(LastFrame(image_encoder), in_keys=[in_key], out_keys=[out_key])


class Beside(TensorDictModuleBase):
    """``side`` (a ``TensorDictModule`` of one input and one output, e.g. ``WristEncode``) computed on a second
    thread while ``stages`` run on the calling one; its output is set once both are done.

    The branches read and write disjoint keys, so the result is the sequential one, bit for bit. Torch ops
    release the GIL, so with one intra-op thread the branches can use two cores (a call then takes about the
    longer branch); the side thread runs in the caller's grad mode.
    """

    def __init__(self, side: TensorDictModule, stages: Sequence[TensorDictModuleBase]):
        super().__init__()
        if len(side.in_keys) != 1 or len(side.out_keys) != 1:
            raise ValueError("Beside runs a side stage of one input key and one output key")
        self.side, self.stages = side, nn.ModuleList(stages)
        self.in_keys = list(dict.fromkeys([*side.in_keys, *(k for m in stages for k in m.in_keys)]))
        self.out_keys = list(dict.fromkeys([*side.out_keys, *(k for m in stages for k in m.out_keys)]))

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        import threading

        x, grad, result = td.get(self.side.in_keys[0]), torch.is_grad_enabled(), {}

        def run() -> None:
            try:
                with torch.set_grad_enabled(grad):
                    result["out"] = self.side.module(x)
            except BaseException as err:  # re-raised on the calling thread
                result["error"] = err

        worker = threading.Thread(target=run, name="colaflow-beside", daemon=True)
        worker.start()
        try:
            for stage in self.stages:
                td = stage(td)
        finally:
            worker.join()
        if "error" in result:
            raise result["error"]
        td.set(self.side.out_keys[0], result["out"])
        return td


class LatentEncode(TensorDictModule):
    """Training stage: normalised ``action_chunk_norm`` [..., 16, A] -> ``latent_mean``, ``latent_std`` [..., K, Dz]."""

    def __init__(self, encoder: nn.Module, in_key: str = keys.ACTION_CHUNK_NORM,
                 out_keys: Sequence[str] = (keys.LATENT_MEAN, keys.LATENT_STD)):
        super().__init__(encoder, in_keys=[in_key], out_keys=list(out_keys))


class FiLMDecode(TensorDictModule):
    """``latent`` [..., K, Dz] (+ ``wrist_feature``) -> normalised chunk ``action_chunk_norm`` [..., 16, A]."""

    def __init__(self, decoder: nn.Module, wrist_key: str | None = None, in_key: str = keys.LATENT,
                 out_key: str = keys.ACTION_CHUNK_NORM):
        in_keys = [in_key] + ([wrist_key] if wrist_key else [])
        super().__init__(decoder, in_keys=in_keys, out_keys=[out_key])


# ---------------------------------------------------------------------------------------------
# Sampling


def base_noise(shape: Sequence[int], generator: torch.Generator | None, device: torch.device,
               dtype: torch.dtype | None = None) -> Tensor:
    """Standard normal noise of ``shape`` from ``generator``, or from torch's global RNG when it is None.

    The global draw passes no ``generator`` argument (the same numbers), since ``torch.export`` cannot trace
    ``randn(..., generator=None)`` with a symbolic batch size inside ``torch.cond`` (the exported executor).
    Inside ``row_noise(seeds)`` (batched evaluation) each batch row draws from its episode's own stream.
    """
    rows = active_row_noise()
    if rows is not None:
        return rows.randn(shape, generator, device, dtype)
    if generator is None:
        return torch.randn(tuple(shape), device=device, dtype=dtype)
    return torch.randn(tuple(shape), generator=generator, device=device, dtype=dtype)


def gather_conditions(td: TensorDictBase, cond_keys: Mapping[str, str]) -> dict[str, Tensor]:
    """``{name: td[key]}`` with the batch dims flattened to one and the feature dims flattened to one."""
    nb = td.batch_dims
    b = math.prod(td.batch_size)
    return {name: td.get(key).reshape(b, *td.get(key).shape[nb:]).flatten(1) for name, key in cond_keys.items()}


class ConsistencyFlowSample(TensorDictModuleBase):
    """Conditions -> ``latent`` [..., K, Dz] by the consistency flow (one step ``f(0, z0)`` by default).

    Base noise ``z0 ~ N(0, I)`` comes from a ``torch.Generator`` seeded with ``seed`` (the sequence of
    chunks is reproducible); ``seed=None`` uses torch's global RNG. The sampled unit-scale latent is
    mapped back to the encoder's latent scale by ``standardizer`` (fitted before flow training).

    Args:
        flow: the ``ConsistencyFlow``; latent_shape: ``(K, Dz)``.
        cond_keys: ordered ``{condition name of the velocity net: TensorDict key}``.
        sample_steps: number of flow evaluations (1 = the paper's one-step sampler; ``SamplingConfig``).
        noise_scale: the base noise is ``noise_scale * N(0, I)``; 1 samples the learned distribution (the
            paper), 0 maps the noise's mean, a deterministic chunk per observation
            (docs/findings.md, "One flow step returns the conditional mean").
    """

    def __init__(self, flow: ConsistencyFlow, latent_shape: Sequence[int], cond_keys: Mapping[str, str],
                 standardizer: LatentStandardizer | None = None, sample_steps: int = 1, seed: int | None = None,
                 out_key: str = keys.LATENT, noise_scale: float = 1.0):
        super().__init__()
        check_settings({"sample_steps": sample_steps, "noise_scale": noise_scale})
        self.noise_scale = float(noise_scale)
        self.flow, self.standardizer = flow, standardizer
        self.latent_shape = tuple(int(s) for s in latent_shape)
        self.cond_keys = dict(cond_keys)
        self.sample_steps = int(sample_steps)
        self.in_keys, self.out_keys = list(self.cond_keys.values()), [out_key]
        self._generator: torch.Generator | None = None
        self._override: torch.Generator | None = None
        self.manual_seed(seed)

    def manual_seed(self, seed: int | None) -> None:
        """Restart the noise sequence from ``seed`` (``None``: use the global RNG)."""
        self.seed = seed
        self._generator = None

    def _gen(self, device: torch.device) -> torch.Generator | None:
        if self._override is not None:
            return self._override
        if self.seed is None:
            return None
        if self._generator is None or self._generator.device != device:
            self._generator = torch.Generator(device=device).manual_seed(self.seed)
        return self._generator

    @contextlib.contextmanager
    def using(self, generator: torch.Generator | None) -> Iterator[None]:
        """Draw the noise from ``generator`` inside the block (no-op for ``None``)."""
        prev, self._override = self._override, generator
        try:
            yield
        finally:
            self._override = prev

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        cond = gather_conditions(td, self.cond_keys)
        ref = next(iter(cond.values()))
        b = ref.shape[0]
        gen = self._gen(ref.device)
        noise_device = gen.device if gen is not None else ref.device
        z0 = base_noise((b, *self.latent_shape), gen, noise_device).to(ref) * self.noise_scale
        z = self.flow.sample(z0, cond, steps=self.sample_steps)
        if self.standardizer is not None:
            z = self.standardizer.unscale(z)
        td.set(self.out_keys[0], z.reshape(*td.batch_size, *self.latent_shape))
        return td
