"""Every setting of the main job checked before any work starts (no folder, no data, no training).

``validate_run_config`` takes the resolved config of ``recipes/colaflow_offline.py`` and raises a
``ConfigError`` naming the first bad setting, why it is bad and what to set instead. It runs
before the run folder is made, so a typo never leaves a folder behind, and a task name can never
be a path (``task=../../x``): it must be the task of the ``TaskSpec`` the recipe found for the run (a
simulated task's, or the one recorded in ``data.dir``'s dataset), and each of its ``/``-separated parts a
plain folder name (docs/reliability.md).
Every number is checked finite and in range (``check_number``, ``check_int``: NaN, inf and negative
values never reach training or the results), every method option against the method's config class
(``check_method_options``: a ``++method.`` typo is named), and the logger name (``check_logger``);
the evaluate and deploy recipes use the same checks.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from typing import Any

from colaflow.errors import ConfigError
from colaflow.task_spec import TaskSpec

SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def _get(cfg: Mapping[str, Any], dotted: str) -> Any:
    node: Any = cfg
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            raise ConfigError(f"setting {dotted} is missing from the config; restore it in recipes/configs/")
        node = node[part]
    return node


def _int(cfg: Mapping[str, Any], key: str, low: int, *, optional: bool = False, hint: str = "") -> int | None:
    return check_int(_get(cfg, key), key, low, optional=optional, hint=hint)


def check_number(value: Any, key: str, low: float | None = None, high: float | None = None, *, low_open: bool = False,
                 high_open: bool = False, optional: bool = False, hint: str = "") -> float | None:
    """``value`` as a finite real number in ``[low, high]`` (``low_open``/``high_open``: the bound itself is
    excluded), or None when ``optional``; else a ``ConfigError`` naming ``key`` and the range."""
    if value is None and optional:
        return None
    ok = not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value < high if high_open else value <= high
    if not ok:
        lo = "" if low is None else f"{'>' if low_open else '>='} {low:g}"
        hi = "" if high is None else f"{'<' if high_open else '<='} {high:g}"
        rng = " and ".join(r for r in (lo, hi) if r)
        raise ConfigError(f"{key}={value!r} must be a finite number{' ' + rng if rng else ''}"
                          f"{', or null' if optional else ''}{hint}")
    return value


def check_int(value: Any, key: str, low: int, *, optional: bool = False, hint: str = "") -> int | None:
    """``value`` as an integer >= ``low`` (or None when ``optional``); else a ``ConfigError`` naming ``key``."""
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ConfigError(f"{key}={value!r} must be an integer >= {low}{hint}")
    return value


def check_logger(name: Any, key: str = "logger") -> str:
    """A logger name of ``colaflow.loggers.LOGGERS`` (checked before anything is written)."""
    from colaflow.loggers import LOGGERS

    if not isinstance(name, str) or name.lower() not in LOGGERS:
        raise ConfigError(f"{key}={name!r} is not a logger; choose one of {', '.join(LOGGERS)}")
    return name


def check_method_options(method: Mapping[str, Any]) -> None:
    """Build the method's config class from ``method`` (no networks): an unknown option (a ``++method.``
    typo) or a value the config refuses is a ``ConfigError`` naming it, before any data is read."""
    from colaflow.policies.base import config_from_dict
    from colaflow.policies.registry import method_class, registry_id

    try:
        config_from_dict(method_class(str(registry_id(method))).config_class, method)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"method: {err}; fix the method option (method.<key>= sets one of the method's config "
                          "class; --cfg job shows them)") from None


def check_task(task: Any, spec: TaskSpec | None = None) -> str:
    """``task`` if it is the task ``spec`` describes (None: not compared) and a relative path of plain folder
    names (``metaworld/reach-v3``, ``pick the cube``); anything else, ``..`` included, is a ``ConfigError``."""
    parts = task.split("/") if isinstance(task, str) else [""]
    if any(p in ("", ".", "..") or p != p.strip() or not p.isprintable() or "\\" in p for p in parts):
        raise ConfigError(f"task={task!r} is not a task name: it names the run's folders, so each '/'-separated part "
                          "must be a plain folder name (no '..', no leading or trailing space)")
    if spec is not None and spec.name != task:
        raise ConfigError(f"task={task!r} is neither a simulated task nor the task of data.dir's dataset "
                          f"({spec.name!r}); set task={spec.name!r}, or leave task= out to train on the dataset's")
    return task


def validate_run_config(cfg: Mapping[str, Any], spec: TaskSpec | None = None) -> None:
    """Check the main job's settings (module docstring); the first bad one raises ``ConfigError``.

    ``spec`` is the run's task spec (the recipe's): without a simulated task (``spec.simulated`` false) the run is
    scored on held-out episodes: ``eval.episodes`` is not played (and may be 0), the learning curve's episodes must
    be 0 and ``data.val_fraction`` must hold out episodes. None: checked as for a simulated task.
    """
    from colaflow.policies.registry import method_class, registry_id
    from colaflow.training.config_schema import check_schema
    from colaflow.training.trainer import TrainConfig

    check_schema(cfg)  # a key added with + / ++ that no schema has
    check_task(_get(cfg, "task"), spec)
    simulated = spec is None or spec.simulated
    method_id = _get(cfg, "method.id")
    if not isinstance(method_id, str) or not SAFE_NAME.match(method_id):
        raise ConfigError(f"method.id={method_id!r} must be a plain name (letters, digits, _ . -); it names the run folder")
    try:
        method_class(str(registry_id(_get(cfg, "method"))))
    except ValueError as err:
        raise ConfigError(f"method: {err}") from None
    check_method_options(_get(cfg, "method"))
    check_logger(_get(cfg, "logger"))
    out = _get(cfg, "out")
    if not isinstance(out, str) or not out.strip():
        raise ConfigError(f"out={out!r} must name a folder")
    _int(cfg, "seed", 0)
    _int(cfg, "threads", 1)
    _int(cfg, "env.n_obs_steps", 1)
    _int(cfg, "env.episode_len", 1, optional=True, hint=", or null for the task's default")
    _int(cfg, "env.n_points", 1, optional=True, hint=" (points per cloud; 512 is the default)")
    focus = _int(cfg, "env.focus_points", 0, optional=True, hint=" (cloud points sampled around the gripper; 0: off)")
    n_points = _get(cfg, "env.n_points")
    if focus and isinstance(n_points, int) and focus > n_points:
        raise ConfigError(f"env.focus_points={focus} must be at most env.n_points={n_points}")
    radius = _get(cfg, "env.focus_radius")
    if radius is not None and (isinstance(radius, bool) or not isinstance(radius, (int, float)) or not radius > 0):
        raise ConfigError(f"env.focus_radius={radius!r} must be a positive number of metres (the ball around the "
                          "gripper that env.focus_points are sampled in)")
    from colaflow.io.recorded import method_config
    from colaflow.runtime.inference_config import ExecutorConfig, check_inference, sampling_of

    try:
        check_inference(ExecutorConfig(**_get(cfg, "executor")), sampling_of(method_config(_get(cfg, "method"))),
                        executor_prefix="executor.", sampling_prefix="method.")
    except (TypeError, ValueError) as err:
        raise ConfigError(str(err)) from None
    episodes = _int(cfg, "data.episodes", 1, hint=" (demonstrations to collect and train on)")
    _int(cfg, "data.seed0", 0)
    _int(cfg, "data.max_attempts", episodes, optional=True, hint=" (at least data.episodes), or null for the default")
    _int(cfg, "data.noise_hold", 1, hint=" (steps each action-noise draw is held)")
    check_number(_get(cfg, "data.action_noise"), "data.action_noise", 0,
                 hint=" (std of the disturbance in half-box units; 0 collects the expert's own actions)")
    val = _get(cfg, "data.val_fraction")
    if isinstance(val, bool) or not isinstance(val, (int, float)) or not 0 <= val < 1:
        raise ConfigError(f"data.val_fraction={val!r} must be a number in [0, 1) (the held-out share of episodes)")
    n_eval = _int(cfg, "eval.episodes", 1 if simulated else 0, hint=": an evaluation needs at least one episode"
                  if simulated else " (closed-loop episodes; this task has none, so 0)")
    if not simulated:
        check_offline(cfg, spec)
    _int(cfg, "eval.num_envs", 1)
    _int(cfg, "eval.batch_episodes", 1, hint=" (episodes stepped in lockstep per policy call; 1: one at a time)")
    _int(cfg, "eval.seed0", 0)
    _int(cfg, "eval.latency_calls", 1)
    video = _int(cfg, "eval.video_episodes", 0)
    if video > n_eval:
        raise ConfigError(f"eval.video_episodes={video} exceeds eval.episodes={n_eval}; record at most every episode")
    shift = (dict(_get(cfg, "train")).get("augment") or {}).get("scene_shift", 0.0)
    if isinstance(shift, bool) or not isinstance(shift, (int, float)) or not 0 <= shift < 0.5:
        raise ConfigError(f"train.augment.scene_shift={shift!r} must be a number of metres in [0, 0.5) "
                          "(0: off; the largest x/y shift of a training scene)")
    train = {k: v for k, v in dict(_get(cfg, "train")).items() if k not in TrainConfig.RECIPE_KEYS}
    check_train_numbers(train)
    check_curve(dict(_get(cfg, "train")).get("curve"))
    try:
        TrainConfig(**train, seed=_get(cfg, "seed"))
    except (TypeError, ValueError) as err:
        raise ConfigError(f"train: {err}; fix it in recipes/configs/colaflow_offline.yaml or on the command line") from None


def check_offline(cfg: Mapping[str, Any], spec: TaskSpec) -> None:
    """The settings of a run on a task with no simulator: no closed-loop probe, episodes held out."""
    why = f"task {spec.name!r} has no simulator"
    curve = (dict(_get(cfg, "train")).get("curve") or {}).get("episodes") or 0
    if curve:
        raise ConfigError(f"train.curve.episodes={curve}: {why} to probe closed loop; set train.curve.episodes=0")
    val = _get(cfg, "data.val_fraction")
    if not isinstance(val, bool) and isinstance(val, (int, float)) and val <= 0:
        raise ConfigError(f"data.val_fraction={val}: {why}, so the run is scored on held-out episodes; set "
                          "data.val_fraction > 0 (e.g. 0.1)")


def check_train_numbers(train: Mapping[str, Any]) -> None:
    """The trainer's numbers finite and in range (``TrainConfig`` checks names and choices): NaN or inf would
    train silently wrong (an EMA decay of NaN, an infinite learning rate) and be recorded as null."""
    for group in ("steps", "epochs"):
        for stage, n in (train.get(group) or {}).items():
            if group == "steps":
                check_int(n, f"train.steps.{stage}", 0, optional=True, hint=" (optimiser steps of the stage)")
            else:
                check_number(n, f"train.epochs.{stage}", 0, optional=True)
    ranges = {"lr": (0, None, True), "weight_decay": (0, None, False), "ema_decay": (0, 1, False),
              "ema_max": (0, 1, False), "grad_clip": (0, None, True), "default_epochs": (0, None, False)}
    for name, (low, high, low_open) in ranges.items():
        if name in train:
            check_number(train[name], f"train.{name}", low, high, low_open=low_open, high_open=high is not None)
    for name in ("ema_power", "budget_s"):
        if name in train:
            check_number(train[name], f"train.{name}", 0, low_open=True, optional=True,
                         hint=" (null: " + ("a constant ema_decay)" if name == "ema_power" else "no time budget)"))
    for name in ("batch_size", "checkpoint_every", "log_every"):
        if name in train:
            check_int(train[name], f"train.{name}", 1)
    if "warmup_steps" in train:
        check_int(train["warmup_steps"], "train.warmup_steps", 0)
    for stage, lr in (train.get("stage_lr") or {}).items():
        check_number(lr, f"train.stage_lr.{stage}", 0, low_open=True, optional=True)


def check_curve(curve: Mapping[str, Any] | None) -> None:
    """``train.curve``'s episode count, periods and seeds: integers >= 0 (``every_s`` a finite number)."""
    if not curve:
        return
    for name in ("episodes", "every_steps", "seed0"):
        if name in curve:
            check_int(curve[name], f"train.curve.{name}", 0, hint=" (0: off)" if name != "seed0" else "")
    if "every_s" in curve:
        check_number(curve["every_s"], "train.curve.every_s", 0, hint=" (0: off)")
