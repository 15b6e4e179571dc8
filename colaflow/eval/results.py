"""``results.json`` (docs/evaluation.md schema plus ``schema_version`` and extra fields) and action arrays:
built, written, validated and loaded here; ``colaflow.eval.tables`` turns them into the printed tables.

Schema version 1::

    {schema_version, method, task, seed, checkpoint, n_episodes,
     aggregated: {pc_success, success_rate, latency_ms_median, latency_ms_p95, smoothness_mean,
                  smoothness_max, eval_s, ...extras},
     latency: {...}, pcd_latency: {...} | null, rollout_latency: {...} | null, settings: {...},
     per_episode: [{seed, success, steps, smoothness, s_jerk, s_freq, jerk_phys, success_steps,
                    objects_placed, protective_stop, perturbation, chunk_latency_ms}],
     config}

A run on a task without a simulator writes the same frame with ``evaluation: "heldout"`` and
``aggregated: {chunk_mse, chunk_mse_normalized, first_action_mse, n_windows, eval_s}``, ``heldout`` and
held-out ``per_episode`` entries (``colaflow.eval.heldout``).

Executed actions go beside it in ``actions.npz`` (one array per episode, key ``seed_<seed>``).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from colaflow.eval.records import EvalResult

SCHEMA_VERSION = 1
REQUIRED_KEYS = ("method", "task", "seed", "checkpoint", "n_episodes", "aggregated", "per_episode", "config")
REQUIRED_AGGREGATED = (
    "pc_success",
    "success_rate",
    "latency_ms_median",
    "latency_ms_p95",
    "smoothness_mean",
    "smoothness_max",
    "eval_s",
)
REQUIRED_HELDOUT = ("chunk_mse", "chunk_mse_normalized", "n_windows", "eval_s")


def _clean(x: Any) -> Any:
    """JSON-safe copy: numpy scalars/arrays to Python, NaN/inf to None, tuples to lists."""
    if isinstance(x, Mapping):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def build_results(
    result: EvalResult,
    *,
    method: str,
    task: str,
    seed: int | None,
    checkpoint: str | None,
    config: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The results document of one evaluation (``seed`` is the training seed of the checkpoint)."""
    per_episode = []
    for e in result.episodes:
        s = e.smoothness or {}
        per_episode.append(
            {
                "seed": e.seed,
                "success": e.success,
                "steps": e.steps,
                "smoothness": s.get("smoothness"),
                "s_jerk": s.get("s_jerk"),
                "s_freq": s.get("s_freq"),
                "jerk_phys": s.get("jerk_phys"),
                "success_steps": e.success_steps,
                "objects_placed": e.objects_placed,
                "protective_stop": e.info.get("protective_stop"),
                "perturbation": e.info.get("perturbation"),
                "chunk_latency_ms": [round(t, 4) for t in e.chunk_latency_ms],
                "clipped_actions": e.clipped_actions,
                "counted_actions": e.counted_actions,
                "held_chunks": e.held_chunks,
                "held_actions": e.held_actions,
            }
        )
    return _clean(
        {
            "schema_version": SCHEMA_VERSION,
            "method": method,
            "task": task,
            "seed": seed,
            "checkpoint": checkpoint,
            "n_episodes": len(result.episodes),
            "aggregated": result.aggregated(),
            "latency": result.latency,
            "pcd_latency": result.pcd_latency,
            "rollout_latency": result.rollout_latency,
            "settings": result.settings,
            "per_episode": per_episode,
            "config": dict(config or {}),
        }
    )


def write_results(
    out_dir: str | os.PathLike, doc: Mapping[str, Any], result: EvalResult | None = None
) -> Path:
    """Write ``results.json`` (and ``actions.npz`` when ``result`` is given) into ``out_dir``."""
    validate_results(doc, source="the document to write")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
    tmp.replace(path)
    if result is not None:
        np.savez_compressed(out / "actions.npz", **{f"seed_{e.seed}": e.actions for e in result.episodes})
    return path


def validate_results(doc: Any, source: str = "results") -> dict[str, Any]:
    """Check a results document's schema version and required keys; return it."""
    if not isinstance(doc, Mapping):
        raise ValueError(f"{source} is not a results document (a JSON object); got {type(doc).__name__}")
    version = doc.get("schema_version")
    if version != SCHEMA_VERSION:
        raise ValueError(
            f"{source} has schema_version {version!r}, this colaflow reads version {SCHEMA_VERSION}; "
            "re-run recipes/evaluate.py on the checkpoint to regenerate it"
        )
    missing = [k for k in REQUIRED_KEYS if k not in doc]
    required = REQUIRED_HELDOUT if doc.get("evaluation") == "heldout" else REQUIRED_AGGREGATED
    missing += [f"aggregated.{k}" for k in required if k not in doc.get("aggregated", {})]
    if missing:
        raise ValueError(f"{source} lacks required fields {missing}; it is not a complete results file")
    return dict(doc)


def load_results(path: str | os.PathLike) -> dict[str, Any]:
    """Read and validate a ``results.json`` (a folder holding one is accepted too)."""
    p = Path(path)
    if p.is_dir():
        p = p / "results.json"
    if not p.is_file():
        raise FileNotFoundError(
            f"no results file at {p}; pass results.json paths written by recipes/evaluate.py"
        )
    try:
        doc = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p} is not valid JSON ({exc}); is it a results.json?") from exc
    return validate_results(doc, source=str(p))


def load_actions(out_dir: str | os.PathLike) -> dict[int, np.ndarray]:
    """The executed actions per episode seed from ``actions.npz``."""
    with np.load(Path(out_dir) / "actions.npz") as z:
        return {int(k.removeprefix("seed_")): z[k] for k in z.files}
