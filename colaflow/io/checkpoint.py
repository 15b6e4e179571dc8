"""Checkpoint folders: safetensors weights, resolved config and metadata (docs/architecture.md, "Checkpoints").

::

    CKPT/config.yaml          resolved run config (task, method, env, data, train, seed)
    CKPT/model.safetensors    EMA weights of the whole method (normaliser and latent stats included)
    CKPT/stats.safetensors    normaliser and latent statistics alone, for inspection and reuse
    CKPT/meta.json            versions, method id, task, shape meta, dataset fingerprint, progress
    CKPT/train_state/         written by colaflow.training.train_state, for resuming

Loading a policy needs only this module (no training code). Nothing is unpickled on load: tensors
come from safetensors, the rest from JSON/YAML.
"""

from __future__ import annotations

import json
import platform
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from omegaconf import OmegaConf
from safetensors.torch import load_file, save_file

from colaflow.data.files import resolve_dir, write_dir_atomic
from colaflow.modules.normalizer import MinMaxNormalizer
from colaflow.policies.base import PolicyMethod, ShapeMeta
from colaflow.policies.registry import build_method, registry_id
from colaflow.version import __version__

CHECKPOINT_FORMAT = "colaflow-checkpoint"
CHECKPOINT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be used as asked; the message says why."""


def tensors(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Detached, contiguous CPU copies (what safetensors stores)."""
    return {k: v.detach().cpu().contiguous().clone() for k, v in sd.items()}


def save_tensors(sd: dict[str, torch.Tensor], path: Path) -> None:
    """``save_file`` that also writes an empty dict (safetensors needs one entry: ``empty``)."""
    save_file(tensors(sd) or {"empty": torch.zeros(0)}, str(path))


def load_tensors(path: Path) -> dict[str, torch.Tensor]:
    """``load_file`` without the placeholder of an empty dict."""
    return {k: v for k, v in load_file(str(path)).items() if k != "empty"}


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


def _method_cfg(cfg: dict[str, Any]) -> dict[str, Any]:
    """The run config's method section; configs written before ``variant_of`` named the class ``name``."""
    method = dict(cfg["method"])
    if "name" in method:
        name = method.pop("name")
        method.setdefault("id", name)
        if method["id"] != name:
            method.setdefault("variant_of", name)
    return method


def save_checkpoint(
    path: str | Path,
    method: PolicyMethod,
    cfg: dict[str, Any],
    meta: dict[str, Any],
    weights: dict[str, torch.Tensor] | None = None,
    extra: Callable[[Path], None] | None = None,
) -> Path:
    """Write a checkpoint folder atomically. ``weights`` defaults to ``method.state_dict()``.

    ``extra(tmp)`` may write more files into the folder before it is swapped in (the trainer's
    resume state).
    """
    weights = tensors(weights if weights is not None else method.state_dict())
    names = method.statistics_names()
    stats = {k: v for k, v in weights.items() if k in names or k.startswith(tuple(f"{n}." for n in names))}
    method_cfg = _method_cfg(cfg)
    full_meta = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "method": method_cfg["id"],
        "method_name": registry_id(method_cfg),
        "task": cfg.get("task"),
        "shape_meta": asdict(method.shape_meta),
        "normalizer_keys": list(method.normalizer.keys),
        "versions": versions(),
        **meta,
    }

    def fill(tmp: Path) -> None:
        (tmp / "config.yaml").write_text(OmegaConf.to_yaml(OmegaConf.create(cfg)))
        save_file(weights, str(tmp / "model.safetensors"))
        save_tensors(stats, tmp / "stats.safetensors")
        (tmp / "meta.json").write_text(json.dumps(full_meta, indent=2, sort_keys=True))
        if extra is not None:
            extra(tmp)

    write_dir_atomic(path, fill)
    return Path(path)


def read_meta(path: str | Path) -> dict[str, Any]:
    path = resolve_dir(path)
    if not (path / "meta.json").exists():
        raise CheckpointError(
            f"{path} is not a colaflow checkpoint (no meta.json); point checkpoint= at a folder written by training"
        )
    meta = json.loads((path / "meta.json").read_text())
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} has format {meta.get('format')!r}, expected {CHECKPOINT_FORMAT!r}")
    if meta.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path} is checkpoint version {meta.get('version')}; this colaflow reads {CHECKPOINT_VERSION}")
    return meta


def read_config(path: str | Path) -> dict[str, Any]:
    """The resolved run config a checkpoint was trained with."""
    return OmegaConf.to_container(OmegaConf.load(resolve_dir(path) / "config.yaml"), resolve=True)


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
    ``model.safetensors`` loaded, in eval mode."""
    path = resolve_dir(path)
    meta = read_meta(path)
    cfg = read_config(path)
    weights = load_file(str(path / "model.safetensors"))
    normalizer = MinMaxNormalizer.from_state_dict(weights, meta["normalizer_keys"])
    method = build_method(_method_cfg(cfg), ShapeMeta(**meta["shape_meta"]), normalizer)
    missing, unexpected = method.load_state_dict(weights, strict=False)
    if missing or unexpected:
        raise CheckpointError(
            f"{path}/model.safetensors does not match method {meta['method']!r}: missing {missing[:5]}, "
            f"unexpected {unexpected[:5]}"
        )
    method.eval()
    return method, cfg, meta
