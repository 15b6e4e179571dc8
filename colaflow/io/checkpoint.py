"""Checkpoint folders: safetensors weights, resolved config and metadata (docs/architecture.md, "Checkpoints").

::

    CKPT/config.yaml          resolved run config (task, method, env, data, train, seed)
    CKPT/model.safetensors    EMA weights of the whole method (normaliser and latent stats included)
    CKPT/stats.safetensors    normaliser and latent statistics alone, for inspection and reuse
    CKPT/meta.json            versions, method id, task, shape meta, dataset fingerprint, progress
    CKPT/train_state/         written by colaflow.training.train_state, for resuming

Loading a policy needs only this module (no training code). Nothing is unpickled on load: tensors
come from safetensors, the rest from JSON/YAML; ``config.yaml`` is resolved with its own ``${key}``
references only (no resolver that reads the environment or anything else outside the file). Reading
never changes the folder (an interrupted
write's ``.old`` copy is read in place; the writer recovers it), and a damaged or mismatched file is
a ``CheckpointError`` naming the file (docs/reliability.md).
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import re
from collections.abc import Callable, Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
import yaml
from omegaconf import DictConfig, ListConfig, OmegaConf
from safetensors.torch import load_file, save_file

from colaflow.data.files import existing_dir, write_dir_atomic
from colaflow.errors import ColaflowError, StorageError
from colaflow.io.recorded import (
    built_method_config,
    complete_run_config,
    method_config,
    retired_settings,
    shape_meta_of,
    upgrade_run_config,
)
from colaflow.modules.normalizer import MinMaxNormalizer
from colaflow.policies.base import PolicyMethod
from colaflow.policies.registry import build_method, registry_id
from colaflow.resolvers import check_resolvers as check_resolvers_in
from colaflow.version import __version__

CHECKPOINT_FORMAT = "colaflow-checkpoint"
CHECKPOINT_VERSION = 1


class CheckpointError(ColaflowError, ValueError):
    """A checkpoint that cannot be used as asked; the message says why."""


DAMAGED = "the checkpoint is damaged or was edited: train again, or copy the checkpoint folder again"


def tensors(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Detached, contiguous CPU copies (what safetensors stores)."""
    return {k: v.detach().cpu().contiguous().clone() for k, v in sd.items()}


@contextlib.contextmanager
def storage_errors(where: Path) -> Iterator[None]:
    """Turn safetensors' own error for a full or read-only disk (``os error 28``) into a ``StorageError``
    naming ``where`` (the recipes report it in one line; the atomic write removes the half-written folder)."""
    try:
        yield
    except Exception as err:
        code = re.search(r"os error (\d+)", str(err))
        if isinstance(err, OSError) or code is None:
            raise
        raise StorageError(f"cannot write the checkpoint into {where.parent}: {os.strerror(int(code.group(1)))}; "
                           "free space or choose a writable out=, then rerun (the previous checkpoint is kept)",
                           int(code.group(1))) from None


def save_tensors(sd: dict[str, torch.Tensor], path: Path) -> None:
    """``save_file`` that also writes an empty dict (safetensors needs one entry: ``empty``)."""
    save_file(tensors(sd) or {"empty": torch.zeros(0)}, str(path))


def _load_file(path: Path) -> dict[str, torch.Tensor]:
    """``load_file`` with a ``CheckpointError`` naming the file (missing, truncated, not safetensors)."""
    if not path.exists():
        raise CheckpointError(f"{path} is missing; {DAMAGED}")
    try:
        return load_file(str(path))
    except Exception as err:  # safetensors raises its own error type for a bad header or a short file
        raise CheckpointError(f"{path} is not a readable safetensors file ({err}); {DAMAGED}") from err


def load_tensors(path: Path) -> dict[str, torch.Tensor]:
    """``load_file`` without the placeholder of an empty dict (errors name the file)."""
    return {k: v for k, v in _load_file(path).items() if k != "empty"}


def versions() -> dict[str, str]:
    import mujoco
    import tensordict
    import torchrl

    return {
        "colaflow": __version__,
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "mujoco": mujoco.__version__,
        "python": platform.python_version(),
    }


def save_checkpoint(
    path: str | Path,
    method: PolicyMethod,
    cfg: dict[str, Any],
    meta: dict[str, Any],
    weights: dict[str, torch.Tensor] | None = None,
    extra: Callable[[Path], None] | None = None,
) -> Path:
    """Write a checkpoint folder atomically. ``weights`` defaults to ``method.state_dict()``.

    ``config.yaml`` records ``cfg`` with the method section as built (every option of ``method.config``) and the
    executor (``cfg["executor"]``, default ``ExecutorConfig()``), which ``meta.json`` records too.
    ``extra(tmp)`` may write more files into the folder before it is swapped in (the trainer's
    resume state).
    """
    weights = tensors(weights if weights is not None else method.state_dict())
    names = method.statistics_names()
    stats = {k: v for k, v in weights.items() if k in names or k.startswith(tuple(f"{n}." for n in names))}
    cfg = complete_run_config({**cfg, "method": built_method_config(method_config(cfg["method"]), method.config)})
    method_cfg = cfg["method"]
    full_meta = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "method": method_cfg["id"],
        "method_name": registry_id(method_cfg),
        "task": cfg.get("task"),
        "shape_meta": asdict(method.shape_meta),
        "executor": dict(cfg["executor"]),
        "normalizer_keys": list(method.normalizer.keys),
        "versions": versions(),
        **meta,
    }

    def fill(tmp: Path) -> None:
        (tmp / "config.yaml").write_text(OmegaConf.to_yaml(OmegaConf.create(cfg)))
        with storage_errors(tmp):
            save_file(weights, str(tmp / "model.safetensors"))
            save_tensors(stats, tmp / "stats.safetensors")
        (tmp / "meta.json").write_text(json.dumps(full_meta, indent=2, sort_keys=True))
        if extra is not None:
            extra(tmp)

    write_dir_atomic(path, fill)
    return Path(path)


def read_meta(path: str | Path) -> dict[str, Any]:
    """``meta.json`` of a checkpoint folder, checked for format and version (reads only)."""
    path = existing_dir(path)
    if not (path / "meta.json").exists():
        raise CheckpointError(
            f"{path} is not a colaflow checkpoint (no meta.json); point checkpoint= at a folder written by training"
        )
    try:
        meta = json.loads((path / "meta.json").read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointError(f"{path / 'meta.json'} is not valid JSON ({err}); {DAMAGED}") from err
    if not isinstance(meta, dict):
        raise CheckpointError(f"{path / 'meta.json'} does not hold a JSON object; {DAMAGED}")
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} has format {meta.get('format')!r}, expected {CHECKPOINT_FORMAT!r}")
    if meta.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path} is checkpoint version {meta.get('version')}; this colaflow reads {CHECKPOINT_VERSION}")
    missing = [k for k in ("method", "method_name", "shape_meta", "normalizer_keys") if k not in meta]
    if missing:
        raise CheckpointError(f"{path / 'meta.json'} lacks {missing}; {DAMAGED}")
    return meta


def _decode_interpolated(node: DictConfig | ListConfig, resolved: Any) -> Any:
    """Interpolated leaves resolve to strings (``${oc.env:SEED}`` -> '3'): parse those as YAML
    scalars, as the value would have been read had it been written in the file."""
    items = node.items() if isinstance(node, DictConfig) else enumerate(node)
    for key, _ in items:
        child = node._get_node(key)
        value = resolved[key]
        if isinstance(child, (DictConfig, ListConfig)) and not OmegaConf.is_interpolation(node, key):
            _decode_interpolated(child, value)
        elif OmegaConf.is_interpolation(node, key) and isinstance(value, str):
            try:
                parsed = yaml.safe_load(value)
            except yaml.YAMLError:
                continue
            if parsed is None or isinstance(parsed, (bool, int, float)):
                resolved[key] = parsed
    return resolved


def check_resolvers(raw: Any, file: Path) -> None:
    """Refuse any interpolation in ``raw`` (the unresolved config) that calls a resolver outside
    ``colaflow.resolvers.SAFE_RESOLVERS``: a config read from a file never copies the environment into
    results or logs."""
    check_resolvers_in(raw, str(file), error=CheckpointError,
                       fix="a checkpoint's config may only refer to its own keys; write the value itself into config.yaml")


def read_config(path: str | Path) -> dict[str, Any]:
    """The run config a checkpoint was trained with, as a plain dict with every interpolation resolved, in
    today's names (``colaflow.io.recorded.upgrade_run_config``).

    A file edited by hand may hold ``${...}`` interpolations; references to its own keys (``${seed}``)
    and ``SAFE_RESOLVERS`` are resolved here, once, so no caller sees or stores an unresolved value.
    A resolver that reads outside the file (``${oc.env:VAR}``) is refused before anything resolves it
    (``check_resolvers``), and an interpolation that cannot be resolved is a ``CheckpointError`` naming the file.
    """
    file = existing_dir(path) / "config.yaml"
    if not file.exists():
        raise CheckpointError(f"{file} is missing; {DAMAGED}")
    try:
        node = OmegaConf.load(file)
    except Exception as err:  # YAML syntax
        raise CheckpointError(f"{file} cannot be read ({err}); fix the edited value or {DAMAGED}") from err
    check_resolvers(OmegaConf.to_container(node, resolve=False), file)
    try:
        resolved = OmegaConf.to_container(node, resolve=True, throw_on_missing=True)
    except Exception as err:  # a reference to a missing key, a missing value
        raise CheckpointError(f"{file} cannot be read or resolved ({err}); fix the edited value or {DAMAGED}") from err
    if not isinstance(resolved, dict):
        raise CheckpointError(f"{file} does not hold a mapping; {DAMAGED}")
    return upgrade_run_config(_decode_interpolated(node, resolved))


def check_compatible(meta: dict[str, Any], *, method: str | None = None, task: str | None = None,
                     action_dim: int | None = None) -> None:
    """Refuse a checkpoint made for another method, task or action size."""
    if method is not None and meta["method"] != method and meta["method_name"] != method:
        raise CheckpointError(f"checkpoint is for method {meta['method']!r}, not {method!r}")
    if task is not None and meta.get("task") != task:
        raise CheckpointError(f"checkpoint was trained on task {meta.get('task')!r}, not {task!r}")
    if action_dim is not None and meta["shape_meta"]["action_dim"] != action_dim:
        raise CheckpointError(
            f"checkpoint predicts {meta['shape_meta']['action_dim']}-dim actions but the env takes {action_dim}"
        )


def load_checkpoint(path: str | Path) -> tuple[PolicyMethod, dict[str, Any], dict[str, Any]]:
    """``(method, cfg, meta)``: the method rebuilt from ``config.yaml`` + ``meta.json`` with
    ``model.safetensors`` loaded, in eval mode.

    The weights' shapes are compared with the method that ``meta.json`` describes before they are
    loaded, so an edited or mixed-up file is a ``CheckpointError`` naming it, not a torch error.
    """
    path = existing_dir(path)
    meta = read_meta(path)
    cfg = read_config(path)
    file = path / "model.safetensors"
    weights = _load_file(file)
    retired = retired_settings(cfg["method"])
    if retired:
        raise CheckpointError(f"{path} was trained with method option(s) {retired}, retired since (they lost; "
                              "docs/findings.md): this version cannot build that model; load it with the colaflow "
                              f"version that trained it ({meta.get('versions', {}).get('colaflow', 'see meta.json')})")
    try:
        normalizer = MinMaxNormalizer.from_state_dict(weights, meta["normalizer_keys"])
        method = build_method(cfg["method"], shape_meta_of(meta), normalizer)
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(
            f"{path} describes a method that cannot be built from {file.name} ({err}); check meta.json and "
            f"config.yaml, or {DAMAGED}"
        ) from err
    expected = method.state_dict()
    wrong = [f"{k} {list(v.shape)} (meta.json/config.yaml need {list(expected[k].shape)})"
             for k, v in weights.items() if k in expected and expected[k].shape != v.shape]
    if wrong:
        raise CheckpointError(
            f"{file} does not fit the method that meta.json describes (shape_meta {meta['shape_meta']}): "
            f"{wrong[:3]}; {DAMAGED}"
        )
    missing, unexpected = method.load_state_dict(weights, strict=False)
    if missing or unexpected:
        raise CheckpointError(
            f"{path}/model.safetensors does not match method {meta['method']!r}: missing {missing[:5]}, "
            f"unexpected {unexpected[:5]}"
        )
    method.eval()
    return method, cfg, meta
