"""Run configs and checkpoint metas as they are recorded: complete, in today's names.

A checkpoint records the method config it built (every option, ``complete_run_config``) and its executor
(``meta.json`` ``executor``, ``config.yaml`` ``executor:``). Records written by older versions are read here,
once (``upgrade_run_config``, ``executor_of``, ``shape_meta_of``): the executor settings sat in ``env`` and
``shape_meta`` as ``n_action_steps`` / ``temporal_ensemble`` (absent: 8 actions of one chunk, the paper's
executor), a method config held only the options its yaml set (the rest took the defaults of the day, which
for four latent-flow options were the paper's), and a retired switch at its default is dropped. Comparisons of
a record with a run (the resume check, a sweep's finished-run check) see both sides complete.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from colaflow.policies.base import ShapeMeta
from colaflow.policies.latent_flow import LatentFlowConfig
from colaflow.policies.registry import method_class, registry_id
from colaflow.runtime.inference_config import ExecutorConfig

LEGACY_EXECUTOR = ExecutorConfig(replan_interval=8, temporal_ensemble=None)
"""What a run executed before its executor was recorded: 8 actions of each chunk, one chunk open loop."""
LEGACY_ENV_KEYS = {"n_action_steps": "replan_interval", "temporal_ensemble": "temporal_ensemble"}
"""The executor settings' old places (``env.<key>`` in the run config, ``shape_meta.<key>`` in the meta)."""
LEGACY_FLOW_DEFAULTS = {"objective": "consistency", "normalize_point_cloud": False, "film_zero_init": True,
                        "cond_input": False}
"""Latent-flow options whose Python default was the paper's value when a record without them was written."""
LEGACY_LAYOUT_DEFAULTS = {"wrist_channels_last": False}
"""Latent-flow options whose default changed without changing the model (the same weights, float rounding); a
record with the wrist camera that lacks them keeps the value it was trained with."""
RETIRED: dict[str, Any] = {"local_center_aware": False, "hand_relative_centers": False, "local_frames": "all",
                           "tau_dist": "uniform", "noise_draws": 1, "velocity_net": "tokens", "vel_down_dims": [128, 256],
                           "vel_kernel": 3, "latent_scale": "per_dim"}
"""Latent-flow options retired since, switches that lost (docs/architecture.md, "Flow defaults"), with their
default then: a record holding the default drops them; any other value names a model this version cannot build."""


def plain(value: Any) -> Any:
    """Tuples as lists, recursively (what a YAML or JSON round trip gives back)."""
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, Mapping):
        return {k: plain(v) for k, v in value.items()}
    return value


def _defaults(cls: type) -> dict[str, Any]:
    out = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = f.default_factory()
    return out


def _config_class(method: Mapping[str, Any]) -> type | None:
    try:
        return method_class(str(registry_id(method))).config_class
    except (ValueError, KeyError, ImportError):
        return None  # not a method this version knows: left as it is (the build names the problem)


def method_config(method: Mapping[str, Any], *, legacy: bool = False) -> dict[str, Any]:
    """A method config with every option of its class (``id``, ``variant_of``, then the options): the missing
    ones take today's defaults, or with ``legacy`` the defaults of the version that wrote the record."""
    method = dict(method)
    if "name" in method:  # configs written before variant_of named the class ``name``
        name = method.pop("name")
        method.setdefault("id", name)
        if method["id"] != name:
            method.setdefault("variant_of", name)
    cls = _config_class(method)
    if cls is None:
        return method
    defaults = _defaults(cls)
    if legacy and issubclass(cls, LatentFlowConfig):
        defaults.update(LEGACY_FLOW_DEFAULTS)
        if method.get("wrist", defaults.get("wrist")):  # without the wrist camera the layout is unused
            defaults.update(LEGACY_LAYOUT_DEFAULTS)
        for key, old in RETIRED.items():
            if key in method and plain(method[key]) == old:
                del method[key]
    head = {"id": method.pop("id"), "variant_of": method.pop("variant_of", None)}
    return {**head, **plain({**defaults, **method})}


def built_method_config(cfg_method: Mapping[str, Any], config: Any) -> dict[str, Any]:
    """The method section a checkpoint records: the config's ``id``/``variant_of`` and every option ``config``
    (the built method's dataclass) holds."""
    return {"id": cfg_method["id"], "variant_of": cfg_method.get("variant_of"), **plain(dataclasses.asdict(config))}


def executor_of(meta: Mapping[str, Any]) -> ExecutorConfig:
    """The executor a checkpoint records (``meta.json`` ``executor``; older: ``shape_meta``, else the paper's)."""
    if "executor" in meta:
        return ExecutorConfig(**meta["executor"])
    sm = meta.get("shape_meta") or {}
    return ExecutorConfig(int(sm.get("n_action_steps", LEGACY_EXECUTOR.replan_interval)),
                          sm.get("temporal_ensemble", LEGACY_EXECUTOR.temporal_ensemble))


def shape_meta_of(meta: Mapping[str, Any]) -> ShapeMeta:
    """The checkpoint's ``ShapeMeta`` (an older meta's executor settings left out)."""
    return ShapeMeta(**{k: v for k, v in meta["shape_meta"].items() if k not in LEGACY_ENV_KEYS})


def _with_executor(cfg: dict[str, Any], executor: Mapping[str, Any]) -> dict[str, Any]:
    return {**cfg, "executor": {**dataclasses.asdict(ExecutorConfig()), **executor}}


def run_executor(cfg: Mapping[str, Any]) -> ExecutorConfig:
    """The executor a recorded run config ran: its ``executor`` section, else the old ``env`` keys, else the paper's."""
    if "executor" in cfg:
        return ExecutorConfig(**{**dataclasses.asdict(ExecutorConfig()), **(cfg["executor"] or {})})
    env, old = cfg.get("env") or {}, dataclasses.asdict(LEGACY_EXECUTOR)
    return ExecutorConfig(**{new: env.get(key, old[new]) for key, new in LEGACY_ENV_KEYS.items()})


def upgrade_run_config(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """A recorded run config (a checkpoint's ``config.yaml``, a results file's ``config``) of any version in
    today's names, every method option present (module docstring)."""
    cfg = dict(cfg)
    if "executor" not in cfg and "method" in cfg:
        executor = dataclasses.asdict(run_executor(cfg))
        if "env" in cfg:
            cfg["env"] = {k: v for k, v in cfg["env"].items() if k not in LEGACY_ENV_KEYS}
        cfg = _with_executor(cfg, executor)
    if isinstance(cfg.get("method"), Mapping):
        cfg["method"] = method_config(cfg["method"], legacy=True)
    return cfg


def complete_run_config(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """A run config of this version with today's defaults where it is silent (the method's options, the executor)."""
    cfg = dict(cfg)
    if "method" in cfg:
        cfg = _with_executor(cfg, cfg.get("executor") or {})
    if isinstance(cfg.get("method"), Mapping):
        cfg["method"] = method_config(cfg["method"])
    return cfg


def retired_settings(method: Mapping[str, Any]) -> dict[str, Any]:
    """The retired options ``method`` holds (at a value other than their old default)."""
    return {k: method[k] for k in RETIRED if k in method and plain(method[k]) != RETIRED[k]}
