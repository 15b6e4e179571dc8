"""Offline training of any ``PolicyMethod``, stage by stage, with EMA, checkpoints and exact resume.

Each stage trains ``method.stage_parameters(stage)`` with AdamW on batches drawn by a seeded
generator. Progress, optimizer, EMA, live weights and both RNG states are checkpointed, so a
run killed mid-way and resumed ends with the same weights as an uninterrupted run. At the end
of a stage the EMA weights replace the live ones (the next stage builds on them, e.g. CoLA-Flow
trains its flow on the frozen EMA VAE).
"""

from __future__ import annotations

import contextlib
import math
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from colaflow.data.windows import WindowIndex
from colaflow.io.checkpoint import save_checkpoint
from colaflow.policies.base import PolicyMethod
from colaflow.training.ema import ParamEMA
from colaflow.training.train_state import load_train_state, optimizer_from_safetensors, write_train_state


@dataclass
class TrainConfig:
    """Optimisation settings (paper: AdamW 1e-4, batch 96, 150 epochs per stage, EMA 0.95)."""

    lr: float = 1e-4
    weight_decay: float = 1e-6
    batch_size: int = 96
    ema_decay: float = 0.95
    epochs: Mapping[str, float] = field(default_factory=dict)  # per stage; used when steps is unset
    steps: Mapping[str, int] = field(default_factory=dict)  # per stage, overrides epochs
    default_epochs: float = 150.0
    grad_clip: float = 10.0
    checkpoint_every: int = 500
    log_every: int = 50
    amp: bool = False  # bf16 autocast of the forward and loss (CUDA, or a CPU with bf16 instructions)
    seed: int = 0
    ema_power: float | None = None  # None: constant ema_decay (paper); 0.75: warm-up EMA of the reference recipes
    ema_max: float = 0.9999
    lr_schedule: str = "constant"  # constant (paper) | cosine (with warm-up, the reference recipes)
    warmup_steps: int = 0
    budget_s: float | None = None  # wall-clock training budget over all stages (probes excluded)
    stage_lr: Mapping[str, float] = field(default_factory=dict)  # per-stage learning rate, overrides lr
    budget_clock: str = "wall"  # what train_s counts: wall (perf_counter) | cpu (this process's CPU time)

    def __post_init__(self) -> None:
        checks = {  # written so that NaN fails every comparison, and inf the upper bounds
            "lr": 0 < self.lr < math.inf,
            "weight_decay": 0 <= self.weight_decay < math.inf,
            "batch_size": self.batch_size >= 1,
            "ema_decay": 0.0 <= self.ema_decay < 1.0,
            "ema_power": self.ema_power is None or 0 < self.ema_power < math.inf,
            "ema_max": 0.0 <= self.ema_max < 1.0,
            "checkpoint_every": self.checkpoint_every >= 1,
            "grad_clip": 0 < self.grad_clip < math.inf,
            "lr_schedule": self.lr_schedule in ("constant", "cosine"),
            "warmup_steps": self.warmup_steps >= 0,
            "budget_s": self.budget_s is None or 0 < self.budget_s < math.inf,
            "budget_clock": self.budget_clock in ("wall", "cpu"),
            "stage_lr": all(v is None or 0 < v < math.inf for v in self.stage_lr.values()),
        }
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"train.{name}={getattr(self, name)!r} is out of range")
        for stage, n in {**self.epochs, **self.steps}.items():
            if n is not None and not 0 <= n < math.inf:
                raise ValueError(f"train budget for stage {stage!r} must be a finite number >= 0, got {n}")

    RECIPE_KEYS = ("resume", "curve", "augment")  # keys of the ``train:`` section that the recipe reads, not the trainer

    @classmethod
    def from_section(cls, train: Mapping[str, Any], seed: int = 0) -> TrainConfig:
        """The trainer's settings from the recipe's ``train:`` section (a plain dict)."""
        return cls(**{k: v for k, v in train.items() if k not in cls.RECIPE_KEYS}, seed=seed)

    def stage_steps(self, stage: str, n_windows: int) -> int:
        if self.steps.get(stage) is not None:
            return int(self.steps[stage])
        epochs = self.epochs.get(stage, self.default_epochs)
        return int(math.ceil(epochs * n_windows / self.batch_size))


def lr_scheduler(opt: torch.optim.Optimizer, cfg: TrainConfig, total: int, start: int):
    """diffusers' schedule for ``cfg.lr_schedule`` over ``total`` steps, advanced to step ``start`` (resume)."""
    from diffusers.optimization import get_scheduler

    sched = get_scheduler(cfg.lr_schedule if cfg.lr_schedule == "cosine" else "constant_with_warmup", opt,
                          num_warmup_steps=cfg.warmup_steps, num_training_steps=max(total, 1))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # stepping the schedule before the optimizer on resume
        for _ in range(start):
            sched.step()
    return sched


class TrainingInterrupted(RuntimeError):
    """Raised by ``stop_after`` (tests and budgets) after a checkpoint was written."""


def _autocast(method: PolicyMethod, amp: bool) -> contextlib.AbstractContextManager:
    """bf16 autocast on the model's device when ``amp``, else nothing (the default, full precision)."""
    if not amp:
        return contextlib.nullcontext()
    device = next(method.parameters()).device
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16)


def _rng_state(gen: torch.Generator) -> dict[str, torch.Tensor]:
    return {"torch": torch.get_rng_state(), "sampler": gen.get_state()}


@dataclass
class _Progress:
    """What the run has done across stages; checkpointed as the train state's ``progress``."""

    stage_index: int = 0  # the stage the run starts (or resumes) in
    step: int = 0  # the step it resumes at inside that stage
    global_step: int = 0
    done_steps: dict[str, int] = field(default_factory=dict)
    train_s: float = 0.0  # optimisation time so far (the budget's clock)
    summary: dict[str, float] = field(default_factory=dict)

    def info(self, stages: tuple[str, ...], stage_index: int, step: int) -> dict[str, Any]:
        """The ``progress`` record of a checkpoint taken at ``step`` of stage ``stage_index``."""
        return {"stage_index": stage_index, "step": step, "done_steps": dict(self.done_steps),
                "summary": dict(self.summary), "stages": list(stages), "train_s": self.train_s}


@dataclass
class _Stage:
    """One stage being trained: its parameters, optimizer, EMA and schedule, and the step it is at."""

    index: int
    name: str
    total: int
    params: list[torch.nn.Parameter]
    opt: torch.optim.Optimizer
    ema: ParamEMA
    sched: Any
    step: int
    probing: bool  # the learning-curve probe runs in this stage (the last one)


def _resume(method: PolicyMethod, ckpt_dir: Path, gen: torch.Generator) -> tuple[_Progress, dict | None]:
    """The progress so far and the train state of ``ckpt_dir`` (live weights and RNG states restored), or a fresh
    start when it holds none (``load_train_state`` also finds the .old copy of an interrupted write)."""
    state = load_train_state(ckpt_dir)
    if state is None:
        return _Progress(), None
    method.load_state_dict(state["live"])
    torch.set_rng_state(state["rng"]["torch"])
    gen.set_state(state["rng"]["sampler"])
    saved = state["progress"]
    done = dict(saved.get("done_steps", {}))
    return _Progress(saved["stage_index"], saved["step"], sum(done.values()) + saved["step"], done,
                     float(saved.get("train_s", 0.0)), dict(saved.get("summary", {}))), state


def _begin_stage(method: PolicyMethod, train_windows: WindowIndex, cfg: TrainConfig, si: int,
                 resumed: dict | None, probe) -> _Stage:
    """Set up stage ``si``: ``begin_stage``, only its parameters trainable, a fresh AdamW and EMA (those of
    ``resumed``, the train state of a run stopped inside this stage), the lr schedule."""
    stage = method.stages[si]
    total = cfg.stage_steps(stage, len(train_windows))
    method.train()
    method.begin_stage(stage, train_windows.batches(256, torch.Generator().manual_seed(0), drop_last=False))
    trainable = {id(p) for p in method.stage_parameters(stage)}
    named = [(n, p) for n, p in method.named_parameters() if id(p) in trainable]
    for _, p in method.named_parameters():
        p.requires_grad_(id(p) in trainable)
    lr = cfg.stage_lr.get(stage) or cfg.lr
    opt = torch.optim.AdamW([p for _, p in named], lr=lr, weight_decay=cfg.weight_decay)
    ema = ParamEMA(named, cfg.ema_decay, cfg.ema_power, cfg.ema_max)
    step = 0
    if resumed is not None and resumed["progress"]["step"] > 0:
        optimizer_from_safetensors(opt, *resumed["optimizer"])
        ema.load_state_dict(resumed["ema"])
        step = resumed["progress"]["step"]
    sched = lr_scheduler(opt, cfg, total, step) if cfg.lr_schedule != "constant" or cfg.warmup_steps else None
    probing = probe is not None and probe.enabled and si == len(method.stages) - 1
    return _Stage(si, stage, total, [p for _, p in named], opt, ema, sched, step, probing)


def _draw_batch(train_windows: WindowIndex, batch_size: int, gen: torch.Generator, augment) -> TensorDictBase:
    """``batch_size`` windows drawn with replacement by the sampler's generator, augmented when asked."""
    idx = torch.randint(len(train_windows), (batch_size,), generator=gen)
    batch = train_windows.get(idx)
    return augment(batch, gen) if augment is not None else batch


def _train_step(method: PolicyMethod, st: _Stage, batch: TensorDictBase, cfg: TrainConfig) -> dict[str, torch.Tensor]:
    """One optimisation step of stage ``st`` on ``batch``: loss, clipped gradient, AdamW, schedule, EMA."""
    with _autocast(method, cfg.amp):
        losses = method.compute_loss(st.name, batch)
    loss = sum(losses.values())
    if not torch.isfinite(loss):
        bad = {k: float(v) for k, v in losses.items()}
        raise FloatingPointError(f"non-finite loss at stage {st.name!r} step {st.step}: {bad}; lower train.lr")
    st.opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(st.params, cfg.grad_clip)
    st.opt.step()
    if st.sched is not None:
        st.sched.step()
    st.ema.update(st.step + 1)
    st.step += 1
    return losses


def _log_step(logger, bar, st: _Stage, cfg: TrainConfig, losses: dict[str, torch.Tensor], last: dict[str, float],
              global_step: int) -> None:
    """Every ``log_every`` steps and at the stage's last: the losses and lr to the logger, the loss to the bar."""
    if st.step % cfg.log_every == 0 or st.step == st.total:
        if logger is not None:
            for k, v in last.items():
                logger.log_scalar(f"{st.name}/{k}", v, step=global_step)
            logger.log_scalar(f"{st.name}/lr", float(st.opt.param_groups[0]["lr"]), step=global_step)
        bar.set_postfix(loss=f"{float(sum(losses.values()).detach()):.4g}")
    bar.update(1)


def _save(ckpt_dir: Path, method: PolicyMethod, run_cfg: dict[str, Any], meta: dict[str, Any], st: _Stage,
          gen: torch.Generator, progress_info: dict, ema_weights: bool) -> None:
    """Checkpoint: EMA weights (mid-stage) or live weights (stage end) plus the full train state."""
    ema, opt = st.ema, st.opt
    live = method.state_dict()
    weights = dict(live)
    if ema_weights:
        weights.update(ema.state_dict())
    train_state = {"live": live, "ema": ema.state_dict(), "optimizer": opt, "rng": _rng_state(gen),
                   "progress": progress_info}
    save_checkpoint(ckpt_dir, method, run_cfg, {**meta, "progress": progress_info}, weights=weights,
                    extra=lambda tmp: write_train_state(tmp / "train_state", train_state))


def _run_probe(probe, ema: ParamEMA, method: PolicyMethod, logger, stage: str, step: int, global_step: int,
               train_s: float) -> None:
    """One learning-curve point on the EMA weights (what a checkpoint of this moment would hold).

    The probe's episodes reseed torch, numpy and ``random``; their states are restored afterwards, so a
    run with a learning curve trains exactly as the same run without one."""
    import random

    import numpy as np

    rng = (torch.get_rng_state(), np.random.get_state(), random.getstate())
    ema.swap()
    try:
        point = probe(method, stage, step, global_step, train_s)
    finally:
        ema.swap()
        method.train()
        torch.set_rng_state(rng[0])
        np.random.set_state(rng[1])
        random.setstate(rng[2])
    if logger is not None:
        for k in ("success_rate", "val_chunk_mse"):
            if k in point:
                logger.log_scalar(f"curve/{k}", point[k], step=global_step)


def _between_steps(method: PolicyMethod, st: _Stage, run: _Progress, cfg: TrainConfig, logger, probe,
                   out_of_time: bool, save: Callable[[_Stage, int, int, bool], None], stop_after: int | None,
                   bar) -> None:
    """The hooks after a step inside a stage: a learning-curve point when due, a checkpoint every
    ``checkpoint_every`` steps, and ``stop_after``'s stop (a checkpoint, then ``TrainingInterrupted``)."""
    if st.probing and st.step < st.total and not out_of_time and probe.due(st.step, run.train_s):
        _run_probe(probe, st.ema, method, logger, st.name, st.step, run.global_step, run.train_s)
    if st.step % cfg.checkpoint_every == 0 and st.step < st.total:
        save(st, st.index, st.step, True)
    if stop_after is not None and run.global_step >= stop_after and st.step < st.total:
        save(st, st.index, st.step, True)
        bar.close()
        raise TrainingInterrupted(f"stopped after {run.global_step} steps (stop_after); resume to continue")


def _end_stage(method: PolicyMethod, st: _Stage, run: _Progress, cfg: TrainConfig, n_windows: int,
               val_windows: WindowIndex | None, logger, probe, last: dict[str, float], s0: int, elapsed: float) -> None:
    """The stage's figures into the summary, the end probe, the EMA weights handed to the next stage, the
    validation metrics and the stage's log (its final losses were logged at its last step)."""
    stage, step = st.name, st.step
    if step > s0:
        run.summary[f"{stage}/samples_per_s"] = (step - s0) * cfg.batch_size / max(elapsed, 1e-9)
    run.summary.update({f"{stage}/{k}": v for k, v in last.items()})
    run.summary[f"{stage}/steps_run"] = step
    run.summary[f"{stage}/epochs_run"] = step * cfg.batch_size / n_windows  # equal-epoch comparisons
    if cfg.budget_s is not None:
        run.summary["train_s"] = run.train_s
    if st.probing and step > 0:  # the end point: the weights this stage hands over
        _run_probe(probe, st.ema, method, logger, stage, step, run.global_step, run.train_s)
    st.ema.copy_to_model()
    run.done_steps[stage] = step if cfg.budget_s is not None else st.total
    method.eval()
    if val_windows is not None and len(val_windows):
        with torch.no_grad():
            vals = [method.validation_metrics(stage, b)
                    for b in val_windows.batches(256, torch.Generator().manual_seed(0), drop_last=False)]
        for k in vals[0] if vals else []:
            run.summary[f"{stage}/val_{k}"] = float(sum(v[k] for v in vals) / len(vals))
    if logger is not None:
        for k, v in run.summary.items():
            if k.startswith(f"{stage}/") and k.removeprefix(f"{stage}/") not in last:
                logger.log_scalar(k, v, step=run.global_step)


def fit(
    method: PolicyMethod,
    train_windows: WindowIndex,
    cfg: TrainConfig,
    ckpt_dir: str | Path,
    run_cfg: dict[str, Any],
    meta: dict[str, Any],
    *,
    val_windows: WindowIndex | None = None,
    logger=None,
    progress: bool = True,
    stop_after: int | None = None,
    probe=None,
    augment: Callable[[TensorDictBase, torch.Generator], TensorDictBase] | None = None,
) -> dict[str, float]:
    """Train every stage of ``method``; resume from ``ckpt_dir`` if it holds a train state.

    ``probe`` (a ``colaflow.eval.curves.CurveProbe``) is called on the EMA weights during the last stage
    when it is due, and once at the end of it. ``augment`` (e.g. ``colaflow.data.augment.SceneShift``)
    transforms each training batch, drawing from the sampler's generator (so a resumed run draws the same
    offsets); validation and probes see the data as it is. ``cfg.budget_s`` ends training (any stage) once that many
    seconds of optimisation have been spent; the steps actually run (and the epochs
    they make of ``train_windows``) are recorded in the summary.
    Returns summary metrics (final losses, samples/s per stage, steps run, validation metrics).
    """
    if len(train_windows) == 0:
        raise ValueError("the training set is empty: collect demonstrations first")
    ckpt_dir = Path(ckpt_dir)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed + 1)
    run, resumed = _resume(method, ckpt_dir, gen)
    # cpu: this process's CPU seconds, which other jobs on a shared machine do not inflate (threads=1)
    clock = time.process_time if cfg.budget_clock == "cpu" else time.perf_counter

    def save(st: _Stage, stage_index: int, step: int, ema_weights: bool) -> None:  # a checkpoint at that point
        _save(ckpt_dir, method, run_cfg, meta, st, gen, run.info(method.stages, stage_index, step), ema_weights)

    for si in range(run.stage_index, len(method.stages)):
        st = _begin_stage(method, train_windows, cfg, si, resumed, probe)
        resumed = None
        bar = tqdm(total=st.total, initial=st.step, desc=f"train[{st.name}]", disable=not progress)
        t0, s0, last = time.perf_counter(), st.step, {}
        out_of_time = cfg.budget_s is not None and run.train_s >= cfg.budget_s
        while st.step < st.total and not out_of_time:
            t_step, c_step = clock(), time.process_time()
            losses = _train_step(method, st, _draw_batch(train_windows, cfg.batch_size, gen, augment), cfg)
            run.global_step += 1
            run.train_s += clock() - t_step
            run.summary["train_cpu_s"] = run.summary.get("train_cpu_s", 0.0) + time.process_time() - c_step
            out_of_time = cfg.budget_s is not None and run.train_s >= cfg.budget_s
            last = {k: float(v.detach()) for k, v in losses.items()}
            _log_step(logger, bar, st, cfg, losses, last, run.global_step)
            _between_steps(method, st, run, cfg, logger, probe, out_of_time, save, stop_after, bar)
        bar.close()
        _end_stage(method, st, run, cfg, len(train_windows), val_windows, logger, probe, last, s0,
                   time.perf_counter() - t0)
        save(st, si + 1, 0, False)
    return run.summary
