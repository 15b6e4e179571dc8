"""Matplotlib (Agg) figures of an evaluation, saved as PNG.

- `plot_actions`: per-dimension action trajectories of an episode (one panel per dimension, in
  the normalised [-1, 1] space), optionally several runs overlaid, like the paper's long-horizon
  joint-trajectory figure.
- `plot_smoothness_hist`: per-episode smoothness scores.
- `plot_report`: grouped bars of success, latency and smoothness per task and method.
- `plot_group_bars`: one metric per suite group and method (the report's smoothness figure).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from colaflow.eval.metrics import normalize_actions  # noqa: E402


def _save(fig: plt.Figure, path: str | os.PathLike) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_actions(
    actions: np.ndarray | Mapping[str, np.ndarray],
    path: str | os.PathLike,
    *,
    low: Sequence[float] | np.ndarray,
    high: Sequence[float] | np.ndarray,
    dt: float,
    title: str = "",
    dim_names: Sequence[str] | None = None,
    max_cols: int = 4,
) -> Path:
    """Per-dimension trajectories ``[T, d]`` (env units, normalised with ``low``/``high`` for display).

    ``actions`` may map labels (e.g. method names) to trajectories, which are overlaid.
    """
    runs = {"": actions} if isinstance(actions, np.ndarray) else dict(actions)
    if not runs:
        raise ValueError("no action trajectories to plot")
    runs = {k: normalize_actions(v, low, high) for k, v in runs.items()}
    d = {v.shape[1] for v in runs.values()}
    if len(d) != 1:
        raise ValueError(f"trajectories to overlay differ in action dims: {sorted(d)}")
    (d,) = d
    cols = min(max_cols, d)
    rows = math.ceil(d / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 1.9 * rows + 0.6), sharex=True, squeeze=False)
    for i, ax in enumerate(axes.flat):
        if i >= d:
            ax.axis("off")
            continue
        for label, a in runs.items():
            ax.plot(np.arange(len(a)) * dt, a[:, i], lw=1.1, label=label or None)
        ax.set_ylim(-1.08, 1.08)
        ax.set_title(dim_names[i] if dim_names else f"action[{i}]", fontsize=9)
        ax.grid(alpha=0.3)
        if i % cols == 0:
            ax.set_ylabel("normalised")
        if i >= d - cols:
            ax.set_xlabel("time (s)")
    if any(runs):
        axes.flat[0].legend(fontsize=8, loc="best")
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return _save(fig, path)


def plot_smoothness_hist(
    values: Sequence[float], path: str | os.PathLike, *, title: str = "", bins: int = 20
) -> Path:
    """Histogram of per-episode smoothness scores (lower is smoother), with the mean marked."""
    v = np.asarray([x for x in values if x is not None], dtype=np.float64)
    if v.size == 0:
        raise ValueError("no smoothness scores to plot (every episode was shorter than 4 steps)")
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.hist(v, bins=bins, color="#4c72b0", edgecolor="white")
    ax.axvline(v.mean(), color="#c44e52", ls="--", lw=1.5, label=f"mean {v.mean():.4f}")
    ax.set_xlabel("smoothness score S (lower is smoother)")
    ax.set_ylabel("episodes")
    ax.legend(fontsize=8)
    ax.set_title(title or f"per-episode smoothness ({v.size} episodes)", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_report(
    stats: Mapping[tuple[str, str], Mapping[str, tuple[float | None, float | None]]],
    path: str | os.PathLike,
    *,
    metrics: Sequence[tuple[str, str]] = (
        ("pc_success", "success (%)"),
        ("latency_ms_median", "latency median (ms)"),
        ("smoothness_mean", "smoothness (lower is smoother)"),
    ),
) -> Path:
    """Grouped bars: one panel per metric, tasks on the x axis, one bar per method.

    ``stats[(method, task)][metric] = (mean, std)`` over training seeds (std may be None).
    """
    if not stats:
        raise ValueError("no results to plot")
    methods = sorted({m for m, _ in stats})
    tasks = sorted({t for _, t in stats})
    width = 0.8 / len(methods)
    x = np.arange(len(tasks))
    fig_w = max(6.0, 0.55 * len(tasks) * len(methods) + 3.0)
    fig, axes = plt.subplots(len(metrics), 1, figsize=(fig_w, 2.2 * len(metrics)), squeeze=False)
    for ax, (key, label) in zip(axes[:, 0], metrics, strict=True):
        for j, m in enumerate(methods):
            mean = [(stats.get((m, t), {}).get(key) or (None, None))[0] for t in tasks]
            std = [(stats.get((m, t), {}).get(key) or (None, None))[1] for t in tasks]
            ax.bar(
                x + (j - (len(methods) - 1) / 2) * width,
                [np.nan if v is None else v for v in mean],
                width,
                yerr=[0.0 if s is None else s for s in std],
                capsize=2,
                label=m,
            )
        ax.set_ylabel(label, fontsize=9)
        ax.set_xticks(x, [t.split("/", 1)[-1] for t in tasks], rotation=30, ha="right", fontsize=8)
        ax.grid(axis="y", alpha=0.3)
    axes[0, 0].legend(fontsize=8, ncol=min(4, len(methods)))
    fig.tight_layout()
    return _save(fig, path)


def plot_group_bars(
    stats: Mapping[str, Mapping[str, tuple[float | None, float | None, int]]],
    path: str | os.PathLike,
    *,
    ylabel: str,
    title: str = "",
    group_names: Mapping[str, str] | None = None,
) -> Path:
    """Grouped bars: suite groups on the x axis, one bar per method, error bars = std over seeds.

    ``stats[method][group] = (mean, std, n_seeds)`` (`colaflow.eval.tables.seed_group_stats`); the
    report draws the paper's smoothness figure with it (lower is smoother).
    """
    if not stats:
        raise ValueError("no results to plot")
    methods = list(stats)
    groups = list(next(iter(stats.values())))
    names = dict(group_names or {})
    width = 0.8 / len(methods)
    x = np.arange(len(groups))
    fig, ax = plt.subplots(figsize=(max(5.0, 0.5 * len(groups) * len(methods) + 2.5), 3.4))
    for j, m in enumerate(methods):
        means = [stats[m][g][0] for g in groups]
        stds = [stats[m][g][1] if stats[m][g][2] > 1 else None for g in groups]
        ax.bar(x + (j - (len(methods) - 1) / 2) * width, [np.nan if v is None else v for v in means], width,
               yerr=[0.0 if s is None else s for s in stds], capsize=2, label=m)
    ax.set_xticks(x, [names.get(g, g) for g in groups], rotation=20, ha="right", fontsize=8)
    ax.set_ylabel(ylabel, fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, ncol=min(4, len(methods)))
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)
