"""Evaluation: seeded rollouts, success, latency, smoothness, results files, plots and videos (docs/evaluation.md)."""

from colaflow.eval.config import EvalConfig
from colaflow.eval.latency import measure_env_transforms, measure_latency
from colaflow.eval.metrics import freq_score, jerk_score, normalize_actions, smoothness
from colaflow.eval.records import EpisodeRecord, EvalResult
from colaflow.eval.results import SCHEMA_VERSION, build_results, load_results, write_results
from colaflow.eval.runner import EpisodeRunner, evaluate
from colaflow.eval.tables import paper_table

__all__ = [
    "SCHEMA_VERSION",
    "EpisodeRecord",
    "EpisodeRunner",
    "EvalConfig",
    "EvalResult",
    "build_results",
    "evaluate",
    "freq_score",
    "jerk_score",
    "load_results",
    "measure_env_transforms",
    "measure_latency",
    "normalize_actions",
    "paper_table",
    "smoothness",
    "write_results",
]
