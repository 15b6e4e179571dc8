"""Resume only the same run: compare a checkpoint's config and dataset with the run about to start.

Training resumes from ``OUT/checkpoint`` when it exists. That is right only when the run is the
same one: the same settings (method, env, data split, optimisation, seed) and the same dataset
(its fingerprint). ``check_resume`` refuses anything else with the keys that differ and how to
start fresh. The step budget is the one thing that may change: a stage that has not finished
trains to the new budget (the result equals an uninterrupted run with that budget, since the
batches come from the same seeded streams); a finished stage cannot be extended or cut exactly
(its EMA weights replaced the live ones and later stages were trained on it), so that is refused
too. The torch thread count (``threads``) changes the floating-point order of reductions, so
training that is not finished resumes only with the thread count it was started with
(``check_threads``); a finished one is only evaluated, with any count (docs/reliability.md).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from colaflow.config_tree import flatten, under
from colaflow.errors import ColaflowError
from colaflow.io.checkpoint import read_config, read_meta
from colaflow.io.recorded import complete_run_config
from colaflow.training.run_folder import checkpoint_position

NOT_COMPARED = ("out", "threads", "eval", "hydra", "train.resume", "train.checkpoint_every", "train.log_every",
                "train.curve", "data.dir", "data.overwrite", "data.max_attempts", "data.seed0", "data.episodes",
                "data.action_noise", "data.noise_hold",
                "logger", "device", "suite", "sweep", "resources", "skip_finished")
"""Settings that do not change what training computes (the dataset itself is compared by fingerprint;
``train.curve`` only probes the EMA weights; logger, device and the sweep bookkeeping say where and how
a run is written or scheduled)."""
BUDGET = ("train.steps", "train.epochs", "train.default_epochs", "train.budget_s", "train.budget_clock")
"""Settings that set the budget of each stage; step budgets are compared as per-stage step counts, a
time budget (``budget_s``) may change freely (the run stops where the time runs out)."""


class ResumeError(ColaflowError):
    """The checkpoint in ``out=`` belongs to another run; the message names the differences."""



def _skipped(key: str) -> bool:
    return under(key, NOT_COMPARED + BUDGET)


def config_differences(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """``key: old -> new`` for every compared setting that differs."""
    a, b = flatten(old), flatten(new)
    return [f"{k}: {a.get(k, '<unset>')!r} -> {b.get(k, '<unset>')!r}"
            for k in sorted(set(a) | set(b)) if not _skipped(k) and a.get(k) != b.get(k)]


def check_threads(ckpt_dir: Path, old_cfg: Mapping[str, Any], run_cfg: Mapping[str, Any], *, finished: bool,
                  fresh: str) -> None:
    """Refuse to resume unfinished training with another ``threads=`` than it was started with: torch's
    reductions add in another order on another thread count, so the resumed weights would not equal an
    uninterrupted run's."""
    old, new = old_cfg.get("threads"), run_cfg.get("threads")
    if not finished and old is not None and new is not None and old != new:
        raise ResumeError(f"{ckpt_dir} was trained with threads={old}, the run asks for threads={new}; another thread "
                          f"count sums in another order, so the resumed run would not equal an uninterrupted one: set "
                          f"threads={old} to resume (it may change once training is complete), or {fresh}")


def check_resume(
    ckpt_dir: str | Path,
    run_cfg: Mapping[str, Any],
    dataset_fingerprint: str,
    stage_steps: Callable[[Mapping[str, Any]], Mapping[str, int]],
    dataset_fields_fingerprint: str | None = None,
) -> str | None:
    """Refuse to resume ``ckpt_dir`` for another run; say what happens when it may resume.

    Args:
        ckpt_dir: the run's checkpoint folder (absent: a fresh run, nothing to compare).
        run_cfg: the resolved config of the run about to start.
        dataset_fingerprint: the fingerprint of the dataset it trains on.
        stage_steps: ``train config -> {stage: steps}`` (the trainer's budget rule for this dataset).
        dataset_fields_fingerprint: the dataset's hash of every field (``DemoDataset.fields_fingerprint``), compared
            with the checkpoint's when it records one (checkpoints written before it: the three fields only).

    Returns a line for the log (resuming, and any budget change), or None for a fresh run.
    Raises ``ResumeError`` naming the differing settings and how to start fresh.
    """
    ckpt_dir = Path(ckpt_dir)
    if not (ckpt_dir / "meta.json").exists() and not (ckpt_dir.with_name(ckpt_dir.name + ".old") / "meta.json").exists():
        return None
    meta = read_meta(ckpt_dir)
    old_cfg = read_config(ckpt_dir)
    fresh = (f"start fresh with another out= folder, or delete {ckpt_dir} (its results go with it), "
             "or set the settings back to resume it")
    diffs = config_differences(old_cfg, complete_run_config(run_cfg))  # old_cfg: read_config upgraded it
    if meta.get("dataset_fingerprint") != dataset_fingerprint:
        diffs.append(f"dataset fingerprint: {meta.get('dataset_fingerprint')!r} -> {dataset_fingerprint!r}")
    recorded = meta.get("dataset_fields_fingerprint")
    if recorded is not None and dataset_fields_fingerprint is not None and recorded != dataset_fields_fingerprint:
        diffs.append(f"dataset fields fingerprint (point clouds, images, every field): {recorded!r} -> "
                     f"{dataset_fields_fingerprint!r}")
    if diffs:
        raise ResumeError(f"{ckpt_dir} was trained by another run ({'; '.join(diffs)}); resuming would mix the two: {fresh}")
    stages, at, step = checkpoint_position(meta)
    check_threads(ckpt_dir, old_cfg, run_cfg, finished=at >= len(stages), fresh=fresh)
    done = dict((meta.get("progress") or {}).get("done_steps", {}))
    old_steps, new_steps = stage_steps(old_cfg.get("train", {})), stage_steps(run_cfg.get("train", {}))
    notes = []
    for i, stage in enumerate(stages):
        new = int(new_steps[stage])
        if i < at and new != int(done.get(stage, new)):
            raise ResumeError(
                f"{ckpt_dir}: stage {stage!r} finished with {done[stage]} steps, the run asks for {new}; a finished "
                f"stage cannot be extended or cut exactly (its EMA weights replaced the live ones): {fresh}"
            )
        if i == at and step > 0 and new < step:
            raise ResumeError(
                f"{ckpt_dir}: stage {stage!r} has already trained {step} steps, more than the {new} the run asks for: {fresh}"
            )
        if i >= at and new != int(old_steps[stage]):
            notes.append(f"stage {stage!r} budget {old_steps[stage]} -> {new} steps")
    if at >= len(stages):
        return f"resuming {ckpt_dir}: training is complete, evaluating it"
    where = f"stage {stages[at]!r} step {step}"
    return f"resuming {ckpt_dir} at {where}" + (f"; training on with the new budget: {', '.join(notes)}" if notes else "")
