"""Typed configs: the recipes' settings as Hydra structured configs (dataclasses in Hydra's ``ConfigStore``).

The run config of ``recipes/colaflow_offline.py`` (``RunConfig``), the evaluation config of
``recipes/evaluate.py`` (``EvaluateConfig``) and each method's options (its config dataclass, e.g.
``ColaFlowConfig``, plus ``id`` and ``variant_of``) are schemas: the yaml files hold the values and their
comments, the schemas the keys and types. So every method option is settable as ``method.x=`` (no ``+``),
``--cfg job`` shows every default, and a misspelt key or a wrong type fails at composition. ``check_command_line``
composes a recipe's command line once before Hydra does and turns a failure into one line with the valid keys;
``check_schema`` catches keys added with ``+``/``++`` (which Hydra lets through) before any data is loaded.

Importing this module registers the schemas (``register``): a method yaml names its schema in its defaults
list (``- /schema/method/colaflow@_here_``), the primary configs theirs (``- run_schema``).
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import itertools
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from colaflow.errors import ConfigError
from colaflow.io.recorded import RETIRED
from colaflow.policies.registry import METHODS, method_class, registry_id
from colaflow.runtime.inference_config import ExecutorConfig, SamplingConfig

CONFIGS = Path(__file__).resolve().parents[2] / "recipes" / "configs"
"""The recipes' config folder (``recipes/configs``)."""


@dataclass
class EnvSection:
    n_obs_steps: int = MISSING
    episode_len: int | None = MISSING
    n_points: int = MISSING
    focus_points: int = MISSING
    focus_radius: float = MISSING


@dataclass
class DataSection:
    dir: str = MISSING
    episodes: int = MISSING
    seed0: int = MISSING
    max_attempts: int | None = MISSING
    val_fraction: float = MISSING
    action_noise: float = MISSING
    noise_hold: int = MISSING
    overwrite: bool = MISSING


@dataclass
class CurveSection:
    episodes: int = MISSING
    every_steps: int = MISSING
    every_s: float = MISSING
    seed0: int = MISSING


@dataclass
class AugmentSection:
    scene_shift: float = MISSING


@dataclass
class TrainSection:
    lr: float = MISSING
    weight_decay: float = MISSING
    batch_size: int = MISSING
    ema_decay: float = MISSING
    default_epochs: float = MISSING
    epochs: dict[str, float | None] = MISSING
    steps: dict[str, int | None] = MISSING
    grad_clip: float = MISSING
    amp: bool = MISSING
    ema_power: float | None = MISSING
    ema_max: float = MISSING
    lr_schedule: str = MISSING
    warmup_steps: int = MISSING
    stage_lr: dict[str, float | None] = MISSING
    budget_s: float | None = MISSING
    budget_clock: str = MISSING
    curve: CurveSection = field(default_factory=CurveSection)
    augment: AugmentSection = field(default_factory=AugmentSection)
    checkpoint_every: int = MISSING
    log_every: int = MISSING
    resume: bool = MISSING


@dataclass
class EvalSection:
    episodes: int = MISSING
    seed0: int = MISSING
    num_envs: int = MISSING
    batch_episodes: int = MISSING
    video_episodes: int = MISSING
    latency_calls: int = MISSING
    progress: bool = MISSING


@dataclass
class SweepSection:
    dir: str = MISSING
    max_parallel: int | None = MISSING


@dataclass
class ResourcesSection:
    cpus: int = MISSING
    gpus: int = MISSING
    mem_gb: int = MISSING
    timeout_min: int = MISSING


@dataclass
class RunConfig:
    """The main job's settings (``recipes/configs/colaflow_offline.yaml`` holds the values and what each does)."""

    task: str = MISSING
    seed: int = MISSING
    threads: int = MISSING
    device: str = MISSING
    out: str = MISSING
    logger: str = MISSING
    method: Any = MISSING  # typed by the method yaml's schema (``schema/method/<registry id>``)
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)
    env: EnvSection = field(default_factory=EnvSection)
    data: DataSection = field(default_factory=DataSection)
    train: TrainSection = field(default_factory=TrainSection)
    eval: EvalSection = field(default_factory=EvalSection)
    skip_finished: bool = MISSING
    sweep: SweepSection = field(default_factory=SweepSection)
    resources: ResourcesSection = field(default_factory=ResourcesSection)
    suite: Any = None


def _overrides_of(settings: type, name: str, doc: str) -> type:
    """A structured config with the fields of ``settings`` (their types), each ``???`` (keep the checkpoint's), so
    the evaluate recipe's overrides cannot drift from the settings they replace."""
    hints = typing.get_type_hints(settings)
    return dataclasses.make_dataclass(name, [(f.name, hints[f.name], field(default=MISSING))
                                             for f in dataclasses.fields(settings)],
                                      namespace={"__doc__": doc, "__module__": __name__})


ExecutorOverrides = _overrides_of(
    ExecutorConfig, "ExecutorOverrides",
    "``recipes/evaluate.py``'s replacements of the checkpoint's ``ExecutorConfig`` (``???``: the checkpoint's).")
SamplingOverrides = _overrides_of(
    SamplingConfig, "SamplingOverrides",
    "``recipes/evaluate.py``'s replacements of a latent-flow checkpoint's ``SamplingConfig`` (``???``: its own).")


@dataclass
class EvaluateEnv:
    episode_len: int | None = MISSING
    modalities: list[str] | None = MISSING
    n_obs_steps: int | None = MISSING
    perturbation: Any | None = MISSING
    protective_stop: Any | None = MISSING


@dataclass
class EvaluateEval:
    num_envs: int = MISSING
    batch_episodes: int = MISSING
    success_mode: str | None = MISSING
    latency_calls: int = MISSING
    latency_warmup: int = MISSING
    pcd_steps: int = MISSING
    video_episodes: int = MISSING
    video_camera: str | None = MISSING
    video_size: list[int] = MISSING
    plots: bool = MISSING
    progress: bool = MISSING


@dataclass
class EvaluateConfig:
    """``recipes/evaluate.py``'s settings (``recipes/configs/evaluate.yaml`` holds the values)."""

    policy: str = MISSING
    checkpoint: str | None = MISSING
    task: str | None = MISSING
    allow_task_mismatch: bool = MISSING
    episodes: int = MISSING
    seed0: int = MISSING
    threads: int = MISSING
    logger: str = MISSING
    device: str = MISSING
    executor: ExecutorOverrides = field(default_factory=ExecutorOverrides)
    sampling: SamplingOverrides = field(default_factory=SamplingOverrides)
    out_dir: str | None = MISSING
    env: EvaluateEnv = field(default_factory=EvaluateEnv)
    eval: EvaluateEval = field(default_factory=EvaluateEval)



@functools.cache
def method_schema(method_id: str) -> type:
    """The schema of a method config: ``id``, ``variant_of`` and every field of the registry class's config
    dataclass, with its default (named like the dataclass, so an error names it)."""
    cls = method_class(method_id).config_class
    hints = typing.get_type_hints(cls)
    fields: list[tuple[str, Any, Any]] = [("id", str, field(default=MISSING)),
                                          ("variant_of", str | None, field(default=None))]
    for f in dataclasses.fields(cls):
        default = field(default=f.default) if f.default is not dataclasses.MISSING else \
            field(default_factory=f.default_factory)
        fields.append((f.name, hints[f.name], default))
    return dataclasses.make_dataclass(cls.__name__, fields)


def register() -> None:
    """Store the schemas in Hydra's ``ConfigStore`` (idempotent): ``run_schema``, ``evaluate_schema`` and
    ``schema/method/<registry id>`` for every method of ``colaflow.policies.registry.METHODS``."""
    cs = ConfigStore.instance()
    cs.store(name="run_schema", node=RunConfig)
    cs.store(name="evaluate_schema", node=EvaluateConfig)
    for method_id in METHODS:
        cs.store(group="schema/method", name=method_id, node=method_schema(method_id))


register()


# --- checks -------------------------------------------------------------------------------------------
RENAMED_KEYS = {"env.n_action_steps": "executor.replan_interval", "env.temporal_ensemble": "executor.temporal_ensemble",
                "replan_every": "executor.replan_interval", "ensemble": "executor.temporal_ensemble",
                "sample_steps": "sampling.sample_steps", "noise_scale": "sampling.noise_scale",
                "sampler": "sampling.sampler", "candidates": "sampling.candidates", "select": "sampling.select"}
"""Keys that have a new name (the message says which)."""


def _valid_keys(node: Any) -> list[str]:
    if dataclasses.is_dataclass(node):
        return [f.name for f in dataclasses.fields(node)]
    return sorted(node) if isinstance(node, Mapping) else []


def _unknown(key: str, name: str, valid: Sequence[str], what: str) -> str:
    renamed = RENAMED_KEYS.get(key)
    if renamed:
        return f"{key} is now {renamed}"
    if key.startswith("method.") and name in RETIRED:
        return f"{key}: retired, a switch that lost (docs/architecture.md, \"Flow defaults\"); this version has no such option"
    close = difflib.get_close_matches(name, valid, n=1)
    hint = f" (did you mean {close[0]}?)" if close else ""
    return f"{key}: {what} has no key {name!r}{hint}; its keys: {', '.join(valid)}"


def _schema_at(schema: type, path: Sequence[str]) -> type | None:
    node: Any = schema
    for part in path:
        if not dataclasses.is_dataclass(node):
            return None
        hints = typing.get_type_hints(node)
        node = hints.get(part)
    return node if dataclasses.is_dataclass(node) else None


def _walk(values: Mapping[str, Any], schema: type, prefix: str, what: str) -> None:
    valid = _valid_keys(schema)
    hints = typing.get_type_hints(schema)
    for key, value in values.items():
        full = f"{prefix}{key}"
        if key not in valid:
            raise ConfigError(_unknown(full, str(key), valid, what))
        sub = hints[key]
        if dataclasses.is_dataclass(sub) and isinstance(value, Mapping):
            _walk(value, sub, f"{full}.", full)


def check_schema(cfg: Mapping[str, Any], schema: type = RunConfig) -> None:
    """Raise ``ConfigError`` (one line, the valid keys) for a key of ``cfg`` that ``schema`` (and, for the run
    config, the method's schema) does not have: Hydra lets ``+key=`` / ``++key=`` add any key."""
    cfg = OmegaConf.to_container(cfg, resolve=False) if isinstance(cfg, DictConfig) else dict(cfg)
    _walk({k: v for k, v in cfg.items() if k != "method"}, schema, "", "the config")
    method = cfg.get("method")
    if schema is RunConfig and isinstance(method, Mapping):
        try:
            method_id = str(registry_id(method))
            mschema = method_schema(method_id)
        except ValueError as err:
            raise ConfigError(f"method: {err}") from None
        _walk(method, mschema, "method.", f"method {method.get('id')!r} ({mschema.__name__})")


def _message(err: Exception, override: str | None) -> str:
    """One line for a Hydra composition error (the OmegaConf cause says which key, of which schema)."""
    cause = err.__cause__
    key = getattr(cause, "full_key", None)
    if type(cause).__name__ in ("ConfigAttributeError", "ConfigKeyError") and key:
        obj = getattr(cause, "object_type", None)
        name = str(getattr(cause, "key", key.rsplit(".", 1)[-1]))
        what = key.rsplit(".", 1)[0] if "." in key else "the config"
        if obj is not None and dataclasses.is_dataclass(obj):
            what = f"{what} ({obj.__name__})" if "." in key else what
        return _unknown(key, name, _valid_keys(obj) if obj is not None else [], what)
    if cause is not None and key:
        first = str(cause).splitlines()[0]
        return f"{override or key}: {first}"
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    if lines and lines[0].startswith("In '") and "Could not find" in lines[0]:  # a group option that does not exist
        missing = lines[0].split("Could not find ", 1)[1].strip("'")
        group = missing.rsplit("/", 1)[0]
        head = next((i for i, line in enumerate(lines) if line.startswith("Available options")), None)
        options = [] if head is None else [o for o in itertools.takewhile(lambda x: not x.startswith("Config search"),
                                                                          lines[head + 1:])]
        return f"{missing.replace('/', '=', 1) if '/' in missing else missing}: no such config; {group} is one of " \
               f"{', '.join(o for o in options if not o.startswith('schema'))}"
    text = "; ".join(line for line in lines if "search path" not in line and not line.startswith("provider="))
    return f"{override + ': ' if override else ''}{text}"


def _group(key: str, config_dir: Path) -> bool:
    return "." not in key and (config_dir / key.lstrip("+~")).is_dir()


def _compose_jobs(overrides: Sequence[str], config_dir: Path) -> list[list[str]]:
    """The jobs to compose for a check: sweeps at their first value, except one job per combination of the
    swept config groups' values (``method=a,b``: a method's schema depends on it)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parsed = OverridesParser.create().parse_overrides(list(overrides))
    fixed: list[str] = []
    groups: list[list[str]] = []
    for o in parsed:
        if not o.is_sweep_override():
            fixed.append(o.input_line)
            continue
        values = [f"{o.get_key_element()}={v}" for v in o.sweep_string_iterator()]
        if _group(o.key_or_group, config_dir):
            groups.append(values)
        else:
            fixed.append(values[0])
    return [fixed + list(combo) for combo in itertools.product(*groups)] if groups else [fixed]


def compose(config_name: str, overrides: Sequence[str] = (), config_dir: str | Path = CONFIGS, **kwargs: Any):
    """A recipe's config composed by Hydra (the schemas registered), for scripts and tests."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    with initialize_config_dir(config_dir=str(Path(config_dir).resolve()), version_base=None):
        return hydra_compose(config_name, overrides=list(overrides), **kwargs)


def compose_method_config(method_id: str, config_dir: str | Path = CONFIGS, primary: str = "colaflow_offline") -> dict:
    """A method yaml (``<config_dir>/method/<method_id>.yaml``) as the recipes see it, every option present;
    for scripts and tests that build methods outside a recipe."""
    cfg = compose(primary, [f"method={method_id}"], config_dir)
    return OmegaConf.to_container(cfg.method, resolve=True)


def check_command_line(config_name: str, argv: Sequence[str], config_dir: str | Path = CONFIGS) -> None:
    """Compose ``config_name`` with the overrides of a recipe's command line ``argv`` (each swept config
    group's value once) and raise ``ConfigError``, one line with the valid keys, where Hydra would fail or a
    key is not in the schema (``check_schema``). Nothing is run or written."""
    from hydra._internal.utils import get_args_parser

    args, _ = get_args_parser().parse_known_args(list(argv))
    if args.help or args.hydra_help or args.info is not None or args.shell_completion:
        return
    config_dir = Path(args.config_dir or config_dir)
    name = args.config_name or config_name
    overrides = [o for o in args.overrides if not o.lstrip("+~").startswith("hydra")]
    schema = EvaluateConfig if name == "evaluate" else RunConfig
    try:
        jobs = _compose_jobs(overrides, config_dir) if args.multirun else [overrides]
    except Exception as err:  # an override Hydra cannot parse
        raise ConfigError(_message(err, None)) from None
    for job in jobs:
        try:
            cfg = compose(name, job, config_dir)
        except Exception as err:
            bad = next((o for o in reversed(job) if o.lstrip("+~").split("=", 1)[0] == str(getattr(err.__cause__, "full_key", ""))),
                       None)
            raise ConfigError(_message(err, bad)) from None
        check_schema(cfg, schema)
