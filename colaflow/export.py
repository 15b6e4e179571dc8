"""A deployable chunk policy: ``torch.export`` of observation tensors -> unnormalised action chunk.

``policy.pt2`` holds every stage of the chunk policy after the observation check:
normalisation, FPS grouping (the exact torch FPS, which picks the same points as the ``fpsample``
path the eager policy uses at batch 1), the encoders, the sampler and the unnormalisation. Its
base noise is drawn from torch's global RNG (``torch.manual_seed`` fixes it), so eager and
exported outputs are equal for the same seed. The observation check (shapes, dtypes, NaN/inf)
is data-dependent Python, so it is left to the loader (``colaflow.deployable``), which checks
each input against the specs saved beside the program. ``executor.pt2`` is the whole executor the
checkpoint was trained for (``colaflow.executor_program``: temporal ensemble or one chunk open loop,
the hold of a non-finite chunk and action clipping as ``load_policy``'s ``ActionClip``, the state as explicit
inputs and outputs, a ``held`` flag per row) around the same chunk policy. Both take any batch size.

Files (``write_exported``)::

    OUT/policy.pt2     torch.export program (``torch.export.load``), inputs in ``spec["inputs"]`` order
    OUT/executor.pt2   (*observations, is_init, chunks, ages) -> (action, chunks, ages, held); ``spec["executor"]``
    OUT/policy.json    input names/shapes/dtypes, action dim, horizon, executor and sampling settings, method, task

See docs/deployment.md.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torch import nn

from colaflow import keys
from colaflow.deployable import EXPORT_FORMAT, EXPORT_VERSION
from colaflow.executor_program import ExecutorProgram, executor_slots, executor_spec
from colaflow.runtime.gripper_snap import gripper_snap
from colaflow.runtime.inference_config import ExecutorConfig, check_inference, sampling_of, split_settings
from colaflow.runtime.stages import Beside, ObservationCheck, ObsSpec
from colaflow.task_spec import TaskSpec, recorded_task_spec


class ChunkProgram(nn.Module):
    """The chunk policy with positional tensor inputs (batch dim first) and the chunk as output."""

    def __init__(self, chunk_policy: TensorDictModuleBase, input_keys: Sequence[str]):
        super().__init__()
        stages = []
        for m in chunk_policy.module:
            if isinstance(m, Beside):  # one graph: the side stage in sequence (a traced graph has no threads)
                stages += [*m.stages, m.side]
            elif not isinstance(m, ObservationCheck):
                stages.append(m)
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


TRACE_BATCH = 2
"""Batch size of the tracing inputs: the programs take any batch >= 1 (batch 1 would be specialised)."""


def _batch_dims(n: int) -> list[dict[int, Any]]:
    batch = torch.export.Dim("batch", min=1)
    return [{0: batch} for _ in range(n)]


def export_chunk_policy(chunk_policy: TensorDictModuleBase, example: Sequence[torch.Tensor] | None = None):
    """``(ExportedProgram, specs)`` of a chunk policy whose samplers use the global RNG (``global_rng_policy``);
    the program takes any batch size."""
    specs = input_specs(chunk_policy)
    program = ChunkProgram(chunk_policy, list(specs)).eval()
    example = tuple(example) if example is not None else example_inputs(specs, batch=TRACE_BATCH)
    with torch.no_grad():  # FPSGroup traces its torch FPS while exporting (fpsample is outside the graph)
        exported = torch.export.export(program, example, dynamic_shapes=(tuple(_batch_dims(len(example))),),
                                       strict=False)
    return exported, specs


def executor_program(method, executor: ExecutorConfig, bounds: dict | None,
                     zero_dims: Sequence[int] = ()) -> ExecutorProgram:
    """The method's whole executor (``colaflow.executor_program``) over its global-RNG chunk policy; ``zero_dims``:
    the action dims its hold after a non-finite chunk keeps at 0 (``TaskSpec.delta_dims``)."""
    policy = global_rng_policy(method)
    specs = input_specs(policy)
    low, high = (None, None) if bounds is None else (bounds["low"], bounds["high"])
    sm = method.shape_meta
    return ExecutorProgram(ChunkProgram(policy, list(specs)), len(specs), executor, sm.horizon, sm.action_dim,
                           low, high, zero_dims, snap=gripper_snap(method, executor.snap_gripper)).eval()


def export_executor(program: ExecutorProgram, specs: dict[str, ObsSpec]):
    """``torch.export`` of an ``ExecutorProgram`` (any batch size; the state is explicit inputs and outputs)."""
    obs = example_inputs(specs, batch=TRACE_BATCH)
    chunks, ages = program.initial_state(TRACE_BATCH)
    example = (*obs, torch.ones(TRACE_BATCH, dtype=torch.bool), chunks, ages)
    with torch.no_grad():
        return torch.export.export(program, example, dynamic_shapes=(tuple(_batch_dims(len(example))),), strict=False)


def executor_inputs(specs: dict[str, ObsSpec], steps: int, seed: int, batch: int):
    """Per-step ``(observations, is_init)`` for checking an executor: random observations, every row starting
    an episode at step 0 and again at step ``steps // 2 + 1`` (all rows, so every executor re-plans all rows)."""
    out = []
    for t in range(steps):
        restart = t == 0 or t == steps // 2 + 1
        out.append((example_inputs(specs, batch=batch, seed=seed + t), torch.full((batch,), restart)))
    return out


def eager_executor(method, executor: ExecutorConfig, bounds: dict | None, zero_dims: Sequence[int] = ()):
    """The eager executor ``load_policy`` builds (``chunk_executor`` over the chunk policy ending in an ``ActionClip``
    to ``bounds``, unbounded when None), over the global-RNG chunk policy the programs are traced from."""
    from colaflow.runtime.action_clip import ActionClip, with_action_clip
    from colaflow.runtime.executor import chunk_executor

    n, horizon = method.shape_meta.action_dim, method.shape_meta.horizon
    box = bounds if bounds is not None else {"low": [-math.inf] * n, "high": [math.inf] * n}
    clip = ActionClip.from_bounds(box, replan_interval=int(executor.replan_interval), zero_dims=zero_dims)
    return chunk_executor(with_action_clip(global_rng_policy(method), clip), horizon, executor,
                          zero_dims=tuple(zero_dims), snap=gripper_snap(method, executor.snap_gripper))


def check_executor_equal(method, exported, specs: dict[str, ObsSpec], executor: ExecutorConfig,
                         bounds: dict | None, seed: int = 0, tol: float = 1e-5, zero_dims: Sequence[int] = ()) -> float:
    """Max abs difference of the eager executor's actions (``eager_executor``, as ``load_policy`` builds it) and the
    exported executor's, at batch 1 and 2 for ``horizon + 4`` steps; both must replace as many non-finite chunks."""
    from colaflow.runtime.action_clip import held_chunks

    program = exported.module()
    n, horizon = method.shape_meta.action_dim, method.shape_meta.horizon
    slots = executor_slots(executor, horizon)
    diff = 0.0
    for batch in (1, 2):
        eager = eager_executor(method, executor, bounds, zero_dims)
        held = 0
        chunks = torch.zeros(batch, slots, horizon, n)
        ages = torch.full((batch, slots), -1, dtype=torch.long)
        torch.manual_seed(seed)
        state = torch.get_rng_state()
        with torch.no_grad():
            for obs, is_init in executor_inputs(specs, horizon + 4, seed + 1, batch):
                td = TensorDict(dict(zip(specs, obs, strict=True)), batch_size=[batch])
                td.set(keys.IS_INIT, is_init.unsqueeze(-1))
                torch.set_rng_state(state)
                want = eager(td).get(keys.ACTION)
                after_eager = torch.get_rng_state()
                torch.set_rng_state(state)
                got, chunks, ages, flags = program(*obs, is_init, chunks, ages)
                state = torch.get_rng_state()
                if not torch.equal(state, after_eager):
                    raise RuntimeError("the exported executor draws noise at other steps than the eager one; not written")
                held += int(flags.sum())
                if held != held_chunks(eager):
                    raise RuntimeError(f"the exported executor held {held} chunks, the eager one {held_chunks(eager)}; "
                                       "not written")
                diff = max(diff, float((want - got).abs().max()))
    if not diff <= tol:
        raise RuntimeError(f"exported executor's actions differ from the eager ones by {diff:.3g} (> {tol}); not written")
    return diff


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
    """Max abs difference of eager and exported chunks on fixed inputs and noise, at batch 1 and 3; raises above
    ``tol``."""
    eager = global_rng_policy(method)
    program = exported.module()
    diff = 0.0
    for batch in (1, 3):
        inputs = example_inputs(specs, batch=batch, seed=seed + 1)
        td = TensorDict(dict(zip(specs, inputs, strict=True)), batch_size=[batch])
        with torch.no_grad():
            torch.manual_seed(seed)
            want = eager(td).get(keys.ACTION_CHUNK)
            torch.manual_seed(seed)
            got = program(*inputs)
        diff = max(diff, float((want - got).abs().max()))
    if not diff <= tol:
        raise RuntimeError(f"exported chunk differs from the eager one by {diff:.3g} (> {tol}); not written")
    return diff


def write_exported(method, out_dir: str | Path, *, meta: dict[str, Any] | None = None,
                   example: Sequence[torch.Tensor] | None = None, executor: ExecutorConfig | None = None,
                   bounds: dict | None = None, zero_dims: Sequence[int] = ()) -> Path:
    """Export the method's chunk policy (``global_rng_policy``) and its whole executor to ``out_dir``
    (``policy.pt2``, ``executor.pt2`` + ``policy.json``).

    ``executor``: how the chunks are executed (default ``ExecutorConfig()``); ``bounds`` (``{"low", "high"}``): the
    action box the executor clips chunks to (None: unbounded); ``zero_dims``: the action dims its hold after a
    non-finite chunk keeps at 0 (``TaskSpec.delta_dims``; the others hold their last value). ``policy.json`` records the executor by its
    settings' names and the sampling settings the program was traced with (latent-flow methods; None otherwise).
    """
    out = Path(out_dir)
    sm = method.shape_meta
    executor = executor or ExecutorConfig()
    sampling = sampling_of(method.config)
    exported, specs = export_chunk_policy(global_rng_policy(method), example)
    unexported = executor_program(method, executor, bounds, zero_dims)
    program = export_executor(unexported, specs)
    out.mkdir(parents=True, exist_ok=True)
    spec = {
        "format": EXPORT_FORMAT,
        "version": EXPORT_VERSION,
        "inputs": [{"key": k, "shape": [None if s is None else int(s) for s in v.shape],
                    "dtype": "uint8" if v.dtype == torch.uint8 else "float32"} for k, v in specs.items()],
        "output": {"key": keys.ACTION_CHUNK, "shape": [sm.horizon, sm.action_dim]},
        "action_dim": sm.action_dim,
        "horizon": sm.horizon,
        "sampling": None if sampling is None else dataclasses.asdict(sampling),
        "n_obs_steps": sm.n_obs_steps,
        "torch": torch.__version__,
        **(meta or {}),
    }
    spec["max_batch"] = None  # any batch size
    spec["executor"] = {**executor_spec(executor, sm.horizon, sm.action_dim), "action_bounds": bounds,
                        "zero_dims": [int(d) for d in zero_dims],
                        "gripper_levels": None if unexported.snap is None else unexported.snap.spec(),
                        "inputs": [i["key"] for i in spec["inputs"]] + ["is_init", "chunks", "ages"],
                        "outputs": ["action", "chunks", "ages", "held"]}
    spec["check_max_abs_diff"] = check_equal(method, exported, specs)
    spec["executor"]["check_max_abs_diff"] = check_executor_equal(method, program, specs, executor, bounds,
                                                                  zero_dims=zero_dims)
    torch.export.save(exported, str(out / "policy.pt2"))
    torch.export.save(program, str(out / "executor.pt2"))
    (out / "policy.json").write_text(json.dumps(spec, indent=2, sort_keys=True))
    return out


def checkpoint_action_bounds(meta: dict, task_spec: TaskSpec | None = None) -> dict | None:
    """The action box an exported policy clips its chunks to: the checkpoint's recorded task spec's, else its
    recorded ``action_spec`` (older checkpoints), else ``task_spec``'s (the caller's, for the oldest); None when
    none is known (unbounded)."""
    spec = recorded_task_spec(meta)
    if spec is not None:
        return spec.action_bounds
    if "action_spec" in meta:
        return {"low": list(meta["action_spec"]["low"]), "high": list(meta["action_spec"]["high"])}
    return task_spec.action_bounds if task_spec is not None else None


def export_checkpoint(checkpoint_dir: str | Path, out_dir: str | Path, *, task_spec: TaskSpec | None = None,
                      **settings: Any) -> Path:
    """Export a trained checkpoint's chunk policy and the executor it was trained for (method, task and
    modalities go into ``policy.json``); ``settings`` (``replan_interval``, ``temporal_ensemble``, ``snap_gripper``) replace the
    executor's as in ``load_policy``. Chunks are clipped to the checkpoint's action box (``checkpoint_action_bounds``)
    and a non-finite one held with its task spec's ``delta_dims`` at 0, as ``load_policy`` does."""
    from colaflow.io.checkpoint import load_checkpoint
    from colaflow.io.recorded import executor_of

    executor_given, sampling_given = split_settings(settings)
    if sampling_given:
        raise ValueError(f"{'/'.join(sampling_given)}: an export traces the checkpoint's own sampling; only the "
                         "executor's replan_interval, temporal_ensemble and snap_gripper may be replaced")
    method, _, meta = load_checkpoint(checkpoint_dir)
    executor = dataclasses.replace(executor_of(meta), **executor_given)
    check_inference(executor, horizon=method.shape_meta.horizon)
    spec = recorded_task_spec(meta) or task_spec
    return write_exported(method, out_dir, executor=executor, bounds=checkpoint_action_bounds(meta, task_spec),
                          zero_dims=spec.delta_dims if spec is not None else (),
                          meta={"method": meta["method"], "task": meta.get("task"),
                                "modalities": meta.get("modalities", []),
                                "checkpoint": str(Path(checkpoint_dir).resolve())})
