"""The inference settings: how a chunk policy samples (``SamplingConfig``) and how its chunks are executed
(``ExecutorConfig``), with one name per setting from the yaml to the stage that uses it and one range check.

``ExecutorConfig`` is the run config's ``executor:`` section, recorded in the checkpoint (``meta.json``
``executor``) and the export (``policy.json`` ``executor``); ``SamplingConfig`` holds the latent-flow
methods' sampling options, which are fields of their method config (``method.sample_steps=4``).
``colaflow.load_policy(ckpt, replan_interval=8, sample_steps=4)`` and ``recipes/evaluate.py
executor.replan_interval=8 sampling.sample_steps=4`` replace the checkpoint's values by the same names.
``check_settings`` holds every range (docs/evaluation.md, "Commands").
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

SAMPLERS = ("consistency", "euler")
"""How ``sample_steps > 1`` are taken: re-noise the predicted end point, or integrate the learned velocity."""
SELECTS = ("coherence", "mode", "both")
"""How ``ChunkSelect`` keeps one of ``candidates`` chunks (its weights per name: ``ChunkSelect.SELECTS``)."""


@dataclass
class ExecutorConfig:
    """How the predicted chunks become actions (docs/findings.md, "Temporal ensembling of the chunks").

    ``replan_interval``: actions executed before the next chunk is predicted, 1 to the chunk's horizon (16).
    ``temporal_ensemble``: ACT's weight coefficient: each step executes the mean of every chunk covering it, a
    prediction made ``a`` steps ago weighing ``exp(temporal_ensemble * a)`` (0: the plain mean); ``None``
    executes one chunk open loop (the paper's executor, with ``replan_interval=8``).
    ``snap_gripper``: each gripper action dimension (the dataset's ``gripper_dims``) executes the nearer of the two
    levels the demonstrations command (the dataset's min and max of that dimension), switching at their midpoint,
    instead of the predicted (and, under the ensemble, averaged) value (``colaflow.runtime.gripper_snap``).
    """

    replan_interval: int = 1
    temporal_ensemble: float | None = 0.0
    snap_gripper: bool = False


@dataclass
class SamplingConfig:
    """How a latent-flow chunk policy samples (fields of ``LatentFlowConfig``; docs/findings.md, "One flow step
    returns the conditional mean").

    ``sample_steps``: flow evaluations per chunk (>= 1); ``sampler``: how steps > 1 are taken (``SAMPLERS``);
    ``noise_scale``: the base noise is ``noise_scale * N(0, I)`` (>= 0; 0: the deterministic chunk of its mean);
    ``candidates``: chunks sampled per re-plan, one kept (>= 1); ``select``: which (``SELECTS``);
    ``coherence_decay``: coherence's weight ratio of consecutive overlapping steps, in (0, 1].
    """

    sample_steps: int = 1
    sampler: str = "consistency"
    noise_scale: float = 1.0
    candidates: int = 1
    select: str = "coherence"
    coherence_decay: float = 0.9


EXECUTOR_SETTINGS = tuple(f.name for f in dataclasses.fields(ExecutorConfig))
SAMPLING_SETTINGS = tuple(f.name for f in dataclasses.fields(SamplingConfig))
RENAMED = {"n_action_steps": "replan_interval", "replan_every": "replan_interval", "ensemble": "temporal_ensemble",
           "coeff": "temporal_ensemble", "count_steps": "replan_interval"}
"""Names the settings had before they had one name end to end."""


def _whole(v: Any, low: int, high: int | None = None) -> bool:
    ok = not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v) and int(v) == v and v >= low
    return ok and (high is None or v <= high)


def _number(v: Any) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)


def check_settings(values: Mapping[str, Any], *, horizon: int = 16, prefix: str = "") -> None:
    """Raise ``ValueError`` (one line, with the valid range) for the first inference setting of ``values`` out
    of range; ``prefix`` names where it was set (``executor.``). Settings absent from ``values`` are not checked."""
    rules = {
        "replan_interval": (lambda v: _whole(v, 1, horizon), f"an integer in [1, {horizon}] (actions of each "
                            "chunk executed before the next is predicted)"),
        "temporal_ensemble": (lambda v: v is None or _number(v), "a finite number (ACT's weight coefficient; 0: the "
                              "plain mean of the chunks covering each step) or null (one chunk open loop)"),
        "snap_gripper": (lambda v: isinstance(v, bool), "true or false (execute each gripper dimension at the nearer "
                         "of its two demonstrated levels)"),
        "sample_steps": (lambda v: _whole(v, 1), "an integer >= 1 (flow evaluations per chunk)"),
        "sampler": (lambda v: v in SAMPLERS, f"one of {', '.join(SAMPLERS)}"),
        "noise_scale": (lambda v: _number(v) and v >= 0, "a number >= 0 (it scales the base noise; 0: its mean)"),
        "candidates": (lambda v: _whole(v, 1), "an integer >= 1 (chunks sampled per re-plan)"),
        "select": (lambda v: v in SELECTS, f"one of {', '.join(SELECTS)}"),
        "coherence_decay": (lambda v: _number(v) and 0 < v <= 1, "a number in (0, 1]"),
    }
    for name, value in values.items():
        if name in rules and not rules[name][0](value):
            raise ValueError(f"{prefix}{name}={value!r} must be {rules[name][1]}")


def reads_executed_chunk(candidates: int | None, select: str | None) -> bool:
    """Whether keeping a candidate reads the chunk being executed (``coherence``/``both`` with ``candidates > 1``),
    which only an executor running one chunk open loop keeps."""
    return int(candidates or 1) > 1 and (select or "coherence") in ("coherence", "both")


def check_inference(executor: ExecutorConfig | None, sampling: SamplingConfig | None = None, *, horizon: int = 16,
                    executor_prefix: str = "", sampling_prefix: str = "") -> None:
    """Every range of ``check_settings``, and that a candidate kept by coherence has one chunk executed open loop."""
    if executor is not None:
        check_settings(dataclasses.asdict(executor), horizon=horizon, prefix=executor_prefix)
    if sampling is not None:
        check_settings(dataclasses.asdict(sampling), prefix=sampling_prefix)
    if executor is not None and sampling is not None and executor.temporal_ensemble is not None \
            and reads_executed_chunk(sampling.candidates, sampling.select):
        raise ValueError(f"{sampling_prefix}select={sampling.select!r} keeps the candidate continuing the chunk being "
                         f"executed, and the temporal ensemble executes none: set {sampling_prefix}select=mode, or "
                         f"{executor_prefix}temporal_ensemble=null (one chunk open loop)")


def sampling_of(config: Any) -> SamplingConfig | None:
    """The sampling settings of a method config (a ``SamplingConfig`` subclass or a mapping), None if it has none."""
    if isinstance(config, SamplingConfig):
        return SamplingConfig(**{k: getattr(config, k) for k in SAMPLING_SETTINGS})
    if isinstance(config, Mapping) and all(k in config for k in SAMPLING_SETTINGS):
        return SamplingConfig(**{k: config[k] for k in SAMPLING_SETTINGS})
    return None


def split_settings(settings: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(executor, sampling)`` settings of a flat mapping of overrides; an unknown name raises ``ValueError``."""
    unknown = sorted(set(settings) - set(EXECUTOR_SETTINGS) - set(SAMPLING_SETTINGS))
    if unknown:
        hints = [f"{k} is now {RENAMED[k]}" for k in unknown if k in RENAMED]
        raise ValueError(f"unknown inference setting(s) {unknown}{' (' + '; '.join(hints) + ')' if hints else ''}; "
                         f"valid: {', '.join(EXECUTOR_SETTINGS + SAMPLING_SETTINGS)}")
    return ({k: v for k, v in settings.items() if k in EXECUTOR_SETTINGS},
            {k: v for k, v in settings.items() if k in SAMPLING_SETTINGS})
