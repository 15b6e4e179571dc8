"""A deployable chunk policy: ``torch.export`` of observation tensors -> unnormalised action chunk.

The exported program holds every stage of the chunk policy after the observation check:
normalisation, FPS grouping (the exact torch FPS, which picks the same points as the ``fpsample``
path the eager policy uses at batch 1), the encoders, the sampler and the unnormalisation. Its
base noise is drawn from torch's global RNG (``torch.manual_seed`` fixes it), so eager and
exported outputs are equal for the same seed. The observation check (shapes, dtypes, NaN/inf)
is data-dependent Python, so it is left to the loader (``colaflow.deployable``), which checks
each input against the specs saved beside the program.

Files (``write_exported``)::

    OUT/policy.pt2     torch.export program (``torch.export.load``), inputs in ``spec["inputs"]`` order
    OUT/policy.json    input names/shapes/dtypes, action dim, horizon, replan interval, method, task

See docs/deployment.md.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torch import nn

from colaflow import keys
from colaflow.deployable import EXPORT_FORMAT, EXPORT_VERSION
from colaflow.policies.stages import ObservationCheck, ObsSpec


class ChunkProgram(nn.Module):
    """The chunk policy with positional tensor inputs (batch dim first) and the chunk as output."""

    def __init__(self, chunk_policy: TensorDictModuleBase, input_keys: Sequence[str]):
        super().__init__()
        stages = [m for m in chunk_policy.module if not isinstance(m, ObservationCheck)]
        self.stages = nn.ModuleList(stages)
        self.input_keys = list(input_keys)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        td = TensorDict(dict(zip(self.input_keys, inputs, strict=True)), batch_size=inputs[0].shape[:1])
        for stage in self.stages:
            td = stage(td)
        return td.get(keys.ACTION_CHUNK)


def input_specs(chunk_policy: TensorDictModuleBase) -> dict[str, ObsSpec]:
    """The observation specs of a chunk policy (from its ``ObservationCheck`` stage)."""
    checks = [m for m in chunk_policy.module if isinstance(m, ObservationCheck)]
    if not checks:
        raise ValueError("the chunk policy has no ObservationCheck stage, so its inputs are unknown")
    return checks[0].specs


def example_inputs(specs: dict[str, ObsSpec], batch: int = 1, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Random inputs matching ``specs`` (used to trace; the program does not depend on the values)."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for spec in specs.values():
        shape = (batch, *spec.shape)
        if spec.dtype == torch.uint8:
            out.append(torch.randint(0, 256, shape, generator=g, dtype=torch.uint8))
        else:
            out.append(torch.rand(shape, generator=g))
    return tuple(out)


def export_chunk_policy(chunk_policy: TensorDictModuleBase, example: Sequence[torch.Tensor] | None = None):
    """``(ExportedProgram, specs)`` of a chunk policy whose samplers use the global RNG (``global_rng_policy``)."""
    specs = input_specs(chunk_policy)
    program = ChunkProgram(chunk_policy, list(specs)).eval()
    example = tuple(example) if example is not None else example_inputs(specs)
    with torch.no_grad():  # FPSGroup traces its torch FPS while exporting (fpsample is outside the graph)
        exported = torch.export.export(program, example, strict=False)
    return exported, specs


def global_rng_policy(method) -> TensorDictModuleBase:
    """``method.chunk_policy()`` with every sampler on torch's global RNG (a seeded generator cannot be exported).

    A chunk policy that chooses among candidates by the chunk being executed (``candidates > 1``) reads the
    executor's cache, which the exported graph's inputs do not hold, so it is refused.
    """
    if getattr(method.config, "candidates", 1) > 1:
        raise ValueError(f"{method.id}: candidates={method.config.candidates} keeps the sampled chunk that continues the "
                         "executed one, which an exported graph cannot see; export with candidates=1 "
                         "(method.config.candidates = 1) and choose among samples in the caller")
    policy = method.chunk_policy(seed=None)
    for m in policy.modules():
        if hasattr(m, "manual_seed") and m is not policy:
            m.manual_seed(None)
    return policy


def check_equal(method, exported, specs: dict[str, ObsSpec], seed: int = 0, tol: float = 1e-5) -> float:
    """Max abs difference of eager and exported chunks on fixed inputs and noise; raises above ``tol``."""
    inputs = example_inputs(specs, seed=seed + 1)
    eager = global_rng_policy(method)
    td = TensorDict(dict(zip(specs, inputs, strict=True)), batch_size=[1])
    with torch.no_grad():
        torch.manual_seed(seed)
        want = eager(td).get(keys.ACTION_CHUNK)
        torch.manual_seed(seed)
        got = exported.module()(*inputs)
    diff = float((want - got).abs().max())
    if not diff <= tol:
        raise RuntimeError(f"exported chunk differs from the eager one by {diff:.3g} (> {tol}); not written")
    return diff


def write_exported(method, out_dir: str | Path, *, meta: dict[str, Any] | None = None,
                   example: Sequence[torch.Tensor] | None = None) -> Path:
    """Export the method's chunk policy (``global_rng_policy``) to ``out_dir`` (``policy.pt2`` + ``policy.json``)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    exported, specs = export_chunk_policy(global_rng_policy(method), example)
    sm = method.shape_meta
    spec = {
        "format": EXPORT_FORMAT,
        "version": EXPORT_VERSION,
        "inputs": [{"key": k, "shape": [None if s is None else int(s) for s in v.shape],
                    "dtype": "uint8" if v.dtype == torch.uint8 else "float32"} for k, v in specs.items()],
        "output": {"key": keys.ACTION_CHUNK, "shape": [sm.horizon, sm.action_dim]},
        "action_dim": sm.action_dim,
        "horizon": sm.horizon,
        "n_action_steps": sm.n_action_steps,
        "temporal_ensemble": sm.temporal_ensemble,
        "n_obs_steps": sm.n_obs_steps,
        "torch": torch.__version__,
        **(meta or {}),
    }
    spec["check_max_abs_diff"] = check_equal(method, exported, specs)
    torch.export.save(exported, str(out / "policy.pt2"))
    (out / "policy.json").write_text(json.dumps(spec, indent=2, sort_keys=True))
    return out


def export_checkpoint(checkpoint_dir: str | Path, out_dir: str | Path) -> Path:
    """Export a trained checkpoint's chunk policy (method, task and modalities go into ``policy.json``)."""
    from colaflow.io.checkpoint import load_checkpoint

    method, _, meta = load_checkpoint(checkpoint_dir)
    return write_exported(method, out_dir, meta={"method": meta["method"], "task": meta.get("task"),
                                                 "modalities": meta.get("modalities", []),
                                                 "checkpoint": str(Path(checkpoint_dir).resolve())})
