"""Learning-curve figures: closed-loop success (and held-out chunk MSE) against training time and steps.

Input: for each label (a method, or an ablation), the ``learning_curve`` lists of its runs (one per
training seed) as written to ``results.json`` by the main recipe (``colaflow.eval.curves``).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

PANELS = (("train_s", "success_rate", "training time (s)", "success"),
          ("step", "success_rate", "optimiser steps (last stage)", "success"),
          ("step", "val_chunk_mse", "optimiser steps (last stage)", "held-out chunk MSE"))


def plot_learning_curves(curves: Mapping[str, Sequence[Sequence[Mapping[str, Any]]]], path: str | os.PathLike,
                         *, title: str = "") -> Path:
    """One panel per entry of ``PANELS``, one colour per label, one line per run (training seed)."""
    if not any(runs for runs in curves.values()):
        raise ValueError("no learning-curve points to plot (train.curve.episodes and every_steps/every_s were off)")
    fig, axes = plt.subplots(1, len(PANELS), figsize=(4.2 * len(PANELS), 3.3), squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (label, runs) in enumerate(sorted(curves.items())):
        c = colours[i % len(colours)]
        for j, run in enumerate(runs):
            for ax, (xk, yk, _, _) in zip(axes[0], PANELS, strict=True):
                pts = [(p[xk], p[yk]) for p in run if xk in p and yk in p]
                if pts:
                    xs, ys = zip(*pts, strict=True)
                    ax.plot(xs, ys, "-o", ms=3, lw=1.3, color=c, alpha=0.85, label=label if j == 0 else None)
    for ax, (_, yk, xl, yl) in zip(axes[0], PANELS, strict=True):
        ax.set_xlabel(xl, fontsize=9)
        ax.set_ylabel(yl, fontsize=9)
        ax.grid(alpha=0.3)
        if yk == "success_rate":
            ax.set_ylim(-0.03, 1.03)
    axes[0, 0].legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
