"""Checkpoint folders (DESIGN.md §8): safetensors weights, resolved config, metadata, train state.

::

    CKPT/config.yaml          resolved run config (task, method, env, data, train, seed)
    CKPT/model.safetensors    EMA weights of the whole method (normaliser and latent stats included)
    CKPT/stats.safetensors    normaliser and latent statistics alone, for inspection and reuse
    CKPT/meta.json            versions, method id, task, shape meta, dataset fingerprint, progress
    CKPT/train_state/         live weights, EMA, optimizer, RNG and step, for resuming

Nothing here is unpickled on load: tensors come from safetensors, the rest from JSON/YAML.
Reading never changes the folder (an interrupted write's ``.old`` copy is read in place; the
writer recovers it), and a damaged or mismatched file is a ``CheckpointError`` naming the file.
"""

from __future__ import annotations

import json
import platform
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
import yaml
from omegaconf import DictConfig, ListConfig, OmegaConf
from safetensors.torch import load_file, save_file

from colaflow.data.files import existing_dir, write_dir_atomic
from colaflow.errors import ColaflowError
from colaflow.modules.normalizer import MinMaxNormalizer
from colaflow.policies.base import PolicyMethod, ShapeMeta
from colaflow.policies.registry import build_method

CHECKPOINT_FORMAT = "colaflow-checkpoint"
CHECKPOINT_VERSION = 1


class CheckpointError(ColaflowError, ValueError):
    """A checkpoint that cannot be used as asked; the message says why."""


DAMAGED = "the checkpoint is damaged or was edited: train again, or copy the checkpoint folder again"


def _load_tensors(file: Path) -> dict[str, torch.Tensor]:
    """``load_file`` with a ``CheckpointError`` naming the file (missing, truncated, not safetensors)."""
    if not file.exists():
        raise CheckpointError(f"{file} is missing; {DAMAGED}")
    try:
        return load_file(str(file))
    except Exception as err:  # safetensors raises its own error type for a bad header or a short file
        raise CheckpointError(f"{file} is not a readable safetensors file ({err}); {DAMAGED}") from err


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


def read_config(path: str | Path) -> dict[str, Any]:
    """``config.yaml`` of a checkpoint as a plain dict with every interpolation resolved.

    A file edited by hand may hold ``${...}`` interpolations (``${oc.env:VAR}``); they are resolved
    here, once, so no caller sees or stores an unresolved value. An interpolation that cannot be
    resolved is a ``CheckpointError`` naming the file.
    """
    file = existing_dir(path) / "config.yaml"
    if not file.exists():
        raise CheckpointError(f"{file} is missing; {DAMAGED}")
    try:
        node = OmegaConf.load(file)
        resolved = OmegaConf.to_container(node, resolve=True, throw_on_missing=True)
    except Exception as err:  # YAML syntax, unknown resolver, unset environment variable, missing value
        raise CheckpointError(f"{file} cannot be read or resolved ({err}); fix the edited value or {DAMAGED}") from err
    if not isinstance(resolved, dict):
        raise CheckpointError(f"{file} does not hold a mapping; {DAMAGED}")
    return _decode_interpolated(node, resolved)


def _tensors(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().contiguous().clone() for k, v in sd.items()}


def versions() -> dict[str, str]:
    import mujoco
    import tensordict
    import torchrl

    import colaflow

    return {
        "colaflow": colaflow.__version__,
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "mujoco": mujoco.__version__,
        "python": platform.python_version(),
    }


def optimizer_to_safetensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Split an optimizer state dict into tensors (safetensors) and JSON-able structure."""
    sd = opt.state_dict()
    tensors, layout = {}, {}
    for idx, st in sd["state"].items():
        layout[str(idx)] = {}
        for name, val in st.items():
            if torch.is_tensor(val):
                tensors[f"{idx}.{name}"] = val
                layout[str(idx)][name] = "tensor"
            else:
                layout[str(idx)][name] = val
    return _tensors(tensors), {"state": layout, "param_groups": sd["param_groups"]}


def optimizer_from_safetensors(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], info: dict) -> None:
    state = {}
    for idx, fields in info["state"].items():
        state[int(idx)] = {n: (tensors[f"{idx}.{n}"] if v == "tensor" else v) for n, v in fields.items()}
    groups = [{**g, "betas": tuple(g["betas"])} if "betas" in g else g for g in info["param_groups"]]
    opt.load_state_dict({"state": state, "param_groups": groups})


def save_checkpoint(
    path: str | Path,
    method: PolicyMethod,
    cfg: dict[str, Any],
    meta: dict[str, Any],
    weights: dict[str, torch.Tensor] | None = None,
    train_state: dict[str, Any] | None = None,
) -> Path:
    """Write a checkpoint folder atomically. ``weights`` defaults to ``method.state_dict()``.

    ``train_state`` may hold ``live`` and ``ema`` weight dicts, an ``optimizer``, ``rng`` tensors
    and a JSON-able ``progress`` dict.
    """
    weights = _tensors(weights if weights is not None else method.state_dict())
    stats = {k: v for k, v in weights.items() if k.startswith("normalizer.") or "latent_" in k}
    full_meta = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "method": cfg["method"].get("id", cfg["method"]["name"]),
        "method_name": cfg["method"]["name"],
        "task": cfg.get("task"),
        "shape_meta": asdict(method.shape_meta),
        "normalizer_keys": list(method.normalizer.keys),
        "versions": versions(),
        **meta,
    }

    def fill(tmp: Path) -> None:
        (tmp / "config.yaml").write_text(OmegaConf.to_yaml(OmegaConf.create(cfg)))
        save_file(weights, str(tmp / "model.safetensors"))
        save_file(stats or {"empty": torch.zeros(0)}, str(tmp / "stats.safetensors"))
        (tmp / "meta.json").write_text(json.dumps(full_meta, indent=2, sort_keys=True))
        if train_state is not None:
            ts = tmp / "train_state"
            ts.mkdir()
            save_file(_tensors(train_state["live"]), str(ts / "live.safetensors"))
            save_file(_tensors(train_state["ema"]) or {"empty": torch.zeros(0)}, str(ts / "ema.safetensors"))
            opt_t, opt_info = optimizer_to_safetensors(train_state["optimizer"])
            save_file(opt_t or {"empty": torch.zeros(0)}, str(ts / "optimizer.safetensors"))
            save_file(_tensors(train_state["rng"]), str(ts / "rng.safetensors"))
            (ts / "state.json").write_text(json.dumps({"optimizer": opt_info, **train_state["progress"]}, indent=2))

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


def build_from_checkpoint(path: str | Path) -> tuple[PolicyMethod, dict[str, Any], dict[str, Any]]:
    """Rebuild the method from ``config.yaml`` + ``meta.json`` and load ``model.safetensors``.

    The weights' shapes are compared with the method that ``meta.json`` describes before they are
    loaded, so an edited or mixed-up file is a ``CheckpointError`` naming it, not a torch error.
    """
    path = existing_dir(path)
    meta = read_meta(path)
    cfg = read_config(path)
    file = path / "model.safetensors"
    weights = _load_tensors(file)
    normalizer = MinMaxNormalizer()
    for key in meta["normalizer_keys"]:
        if f"normalizer.{key}__min" not in weights or f"normalizer.{key}__max" not in weights:
            raise CheckpointError(f"{file} lacks the normaliser statistics of {key!r} listed in meta.json; {DAMAGED}")
        normalizer.set_stats(key, weights[f"normalizer.{key}__min"], weights[f"normalizer.{key}__max"])
    try:
        method = build_method(cfg["method"], ShapeMeta(**meta["shape_meta"]), normalizer)
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(
            f"{path} describes a method that cannot be built ({err}); check meta.json and config.yaml, or {DAMAGED}"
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


def load_checkpoint(path: str | Path) -> tuple[PolicyMethod, dict[str, Any], dict[str, Any]]:
    """Public name: ``(method, cfg, meta)`` from a checkpoint folder."""
    return build_from_checkpoint(path)


def load_train_state(path: str | Path) -> dict[str, Any] | None:
    """The resumable train state of a checkpoint folder, None when it has none (reads only)."""
    path = existing_dir(path)
    ts = path / "train_state"
    if not (ts / "state.json").exists():
        return None
    try:
        state = json.loads((ts / "state.json").read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointError(f"{ts / 'state.json'} is not valid JSON ({err}); {DAMAGED}") from err
    return {
        "live": _load_tensors(ts / "live.safetensors"),
        "ema": {k: v for k, v in _load_tensors(ts / "ema.safetensors").items() if k != "empty"},
        "optimizer": ({k: v for k, v in _load_tensors(ts / "optimizer.safetensors").items() if k != "empty"},
                      state.pop("optimizer")),
        "rng": _load_tensors(ts / "rng.safetensors"),
        "progress": state,
    }
