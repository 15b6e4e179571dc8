"""The whole evaluation of a checkpoint (or an expert): rollouts, results.json, plots, videos, summary.

Used by ``recipes/evaluate.py`` and at the end of ``recipes/colaflow_offline.py``. Episode ``i``
plays seed ``seed0 + i``; the env is the one the checkpoint was trained for
(``colaflow.policy_env_kwargs``), made by the ``Simulator`` the caller passes (the recipes pass ``envs``;
the library never imports it). Each process loads the policy from the checkpoint itself.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

from colaflow import keys
from colaflow.eval.config import EvalConfig
from colaflow.eval.plots import plot_actions, plot_smoothness_hist
from colaflow.eval.results import build_results, write_results
from colaflow.eval.runner import EvalResult, evaluate
from colaflow.eval.tables import summary_line, summary_table
from colaflow.eval.video import write_video
from colaflow.runtime.inference_config import split_settings
from colaflow.task_spec import TaskSpec, TaskSpecError, recorded_task_spec


class Simulator(Protocol):
    """What a closed-loop evaluation needs of a benchmark package (the project's ``envs`` is one, passed as
    ``simulator=envs`` by the recipes): an env of a task, its expert, and its ``TaskSpec``."""

    def make_env(self, task: str, **kwargs: Any) -> Any: ...

    def make_expert(self, task: str, env: Any) -> Any: ...

    def task_spec(self, task: str) -> TaskSpec: ...


def _checkpoint_policy(checkpoint: str, env: Any, device: str | None = None,
                       settings: Mapping[str, Any] | None = None, task_spec: TaskSpec | None = None) -> Any:
    from colaflow.api import load_policy

    return load_policy(checkpoint, env=env, device=device, task_spec=task_spec, **dict(settings or {}))


def checkpoint_task_spec(meta: Mapping[str, Any], simulator: Simulator, task: str | None = None) -> TaskSpec:
    """The spec of the simulated task a checkpoint is evaluated on: ``task``'s (from ``simulator``), else the one
    its ``meta`` records, else (a checkpoint written before specs were recorded) its task's from ``simulator``."""
    ckpt_task = meta.get("task")
    spec = simulator.task_spec(task) if task and task != ckpt_task else recorded_task_spec(meta, "checkpoint meta.json")
    if spec is None:
        spec = simulator.task_spec(ckpt_task)
    if not spec.simulated:
        raise TaskSpecError(f"the checkpoint was trained on {spec.name!r}, which has no simulated task to evaluate it "
                            "in; pass task= a simulated task with the same observations and actions (with "
                            "allow_task_mismatch=true), or read the "
                            "held-out chunk error its training run wrote to results.json")
    return spec


def run_evaluation(
    *,
    task: str,
    spec: TaskSpec,
    make_env: Callable[..., Any],
    env_kwargs: Mapping[str, Any],
    policy_factory: Any,
    method: str,
    seed: int | None,
    checkpoint: str | None,
    out_dir: str | os.PathLike,
    eval_config: EvalConfig | None = None,
    config: Mapping[str, Any] | None = None,
    extra: Mapping[str, Any] | None = None,
    verbose: bool = True,
) -> dict[str, Any]:
    """Evaluate ``policy_factory(env)`` on ``make_env(task, **env_kwargs)`` with the settings ``eval_config``
    (`EvalConfig`; default ``EvalConfig()``), episodes judged by ``spec.success_mode``, and write ``out_dir/results.json``, ``actions.npz``, plots
    (``actions_seed<s>.png``, ``smoothness_hist.png``) and videos (``video_seed<s>.mp4``).

    Returns the results document: ``config`` (the run's config) is stored with the evaluation's
    settings as its ``eval`` entry, and ``extra`` entries are added at its top level.
    """
    cfg = eval_config if eval_config is not None else EvalConfig()
    env_fn = functools.partial(make_env, task, **dict(env_kwargs))
    video_camera = cfg.video_camera
    modalities = env_kwargs.get("modalities")  # None: the env's default, which renders the global view
    if cfg.video_episodes and video_camera is None and modalities is not None and keys.PIXELS not in modalities:
        video_camera = spec.cameras.get(keys.PIXELS)  # the global camera, rendered for the video alone
    cfg = cfg.replace(video_camera=video_camera, success_mode=cfg.success_mode or spec.success_mode)
    result = evaluate(env_fn, policy_factory=policy_factory, config=cfg, desc=f"{method} {task}")
    eval_opts = {
        "episodes": cfg.episodes,
        "seed0": cfg.seed0,
        "num_envs": cfg.num_envs,
        **({"batch_episodes": cfg.batch_episodes} if cfg.batch_episodes != 1 else {}),  # absent: 1
        "threads": result.settings["threads"],
        "latency_calls": cfg.latency_calls,
        "latency_warmup": cfg.latency_warmup,
        "pcd_steps": cfg.pcd_steps,
        "video_episodes": cfg.video_episodes,
        "video_camera": video_camera,
        "env_kwargs": dict(env_kwargs),
    }
    doc = build_results(
        result,
        method=method,
        task=task,
        seed=seed,
        checkpoint=checkpoint,
        config={**dict(config or {}), "eval": eval_opts},
    )
    for key, value in (extra or {}).items():
        if key in doc:
            raise ValueError(f"extra field {key!r} would overwrite a results field; rename it")
        doc[key] = value
    out = Path(out_dir)
    write_results(out, doc, result)
    files = write_artifacts(
        result,
        out,
        title=f"{method} on {task}",
        plots=cfg.plots,
        dim_names=spec.action_names,
    )
    if verbose:
        print(summary_line(doc))
        print(summary_table(doc))
        print(f"wrote {out / 'results.json'}" + "".join(f", {p.name}" for p in files))
    return doc


def write_artifacts(
    result: EvalResult,
    out_dir: Path,
    *,
    title: str,
    plots: bool = True,
    dim_names: Sequence[str] | None = None,
) -> list[Path]:
    """Plots of the first episode and of all scores, and the recorded videos."""
    files: list[Path] = []
    s = result.settings
    if plots:
        first = result.episodes[0]
        files.append(
            plot_actions(
                first.actions,
                out_dir / f"actions_seed{first.seed}.png",
                low=s["action_low"],
                high=s["action_high"],
                dt=s["control_dt"],
                dim_names=dim_names,
                title=f"{title}: executed actions, seed {first.seed} "
                f"({'success' if first.success else 'failure'}, {first.steps} steps)",
            )
        )
        scores = [e.smoothness["smoothness"] for e in result.episodes if e.smoothness is not None]
        if scores:
            files.append(
                plot_smoothness_hist(scores, out_dir / "smoothness_hist.png", title=f"{title}: smoothness")
            )
    for e in result.episodes:
        if e.frames is not None:
            files.append(write_video(out_dir / f"video_seed{e.seed}", e.frames, fps=1.0 / s["control_dt"]))
    return files


def evaluate_checkpoint(
    checkpoint: str | os.PathLike,
    eval_config: EvalConfig | None = None,
    *,
    simulator: Simulator,
    out_dir: str | os.PathLike | None = None,
    task: str | None = None,
    env_overrides: Mapping[str, Any] | None = None,
    extra: Mapping[str, Any] | None = None,
    device: str | None = None,
    settings: Mapping[str, Any] | None = None,
    allow_task_mismatch: bool = False,
    verbose: bool = True,
) -> dict[str, Any]:
    """Evaluate a checkpoint folder on its own task with ``eval_config``, in ``simulator``'s envs
    (``checkpoint_task_spec``); results go to ``out_dir`` (default: ``eval/`` beside the checkpoint). The policy
    computes on ``device`` (auto, cpu, cuda; default CPU) in every worker.

    ``settings`` replace the checkpoint's inference settings (``load_policy``'s names: ``replan_interval``,
    ``temporal_ensemble``, ``sample_steps``, ...). Each is recorded in the results' config where the run config
    holds it (``executor.<name>``, ``method.<name>``) and named in the method's label, so a report keeps each
    variant apart from the checkpoint's own settings: ``replan_interval`` ``+replan<n>``; ``temporal_ensemble``
    ``+ens<coefficient>`` (``+noens`` for None, one chunk open loop); ``snap_gripper`` ``+snap`` (``+nosnap``);
    ``noise_scale`` ``+noise<scale>``;
    ``sample_steps`` / ``sampler`` ``+euler10`` (``+steps10`` without a sampler, ``+euler`` with the checkpoint's
    steps); ``candidates`` / ``select`` ``+select<n>`` for coherence, ``+select<n><select>`` otherwise. ``task``
    other than the checkpoint's is refused (``ConfigError`` naming both) unless ``allow_task_mismatch``, which
    records both tasks in the results (``task_mismatch``). A bad option is a ``ConfigError`` before anything is
    written."""
    from colaflow.api import policy_env_kwargs
    from colaflow.errors import ColaflowError, ConfigError
    from colaflow.io.checkpoint import read_config, read_meta

    ckpt = str(Path(checkpoint))
    meta = read_meta(ckpt)
    cfg = read_config(ckpt)  # interpolations resolved: results.json never holds a ``${...}``
    env_kwargs = policy_env_kwargs(ckpt)
    ckpt_task = env_kwargs.pop("task")
    extra = dict(extra or {})
    if task is not None and task != ckpt_task:
        if not allow_task_mismatch:
            raise ConfigError(f"task={task!r} is not the task {ckpt_task!r} that {ckpt} was trained on; leave task= unset "
                              "to evaluate it on its own task, or pass allow_task_mismatch=true to evaluate it on "
                              f"{task!r} (both tasks are recorded in results.json)")
        extra["task_mismatch"] = {"trained_on": ckpt_task, "evaluated_on": task}
    spec = checkpoint_task_spec(meta, simulator, task)
    train_env = cfg.get("env") or {}
    if train_env.get("episode_len") is not None:  # None: the task's default
        env_kwargs["episode_len"] = int(train_env["episode_len"])
    env_kwargs.update({k: v for k, v in (env_overrides or {}).items() if v is not None})
    settings = dict(settings or {})
    try:
        executor, sampling = split_settings(settings)
        if settings:  # a bad value fails here, once
            _checkpoint_policy(ckpt, None, settings=settings, task_spec=spec)
    except ValueError as err:
        if isinstance(err, ColaflowError):
            raise
        raise ConfigError(str(err)) from None
    casts = {"noise_scale": float, "sample_steps": int, "candidates": int, "coherence_decay": float}
    recorded = {k: casts.get(k, str)(v) for k, v in sampling.items()}
    if recorded:  # the sampling settings the evaluation replaced, as the method config it ran with
        cfg = {**cfg, "method": {**cfg.get("method", {}), **recorded}}
    label = str(meta["method"]) + ("+noise{:g}".format(recorded["noise_scale"]) if "noise_scale" in recorded else "")
    if "replan_interval" in executor:
        executor["replan_interval"] = int(executor["replan_interval"])
        label += f"+replan{executor['replan_interval']}"
    if "temporal_ensemble" in executor:
        ens = executor["temporal_ensemble"]
        executor["temporal_ensemble"] = None if ens is None else float(ens)
        label += "+noens" if ens is None else f"+ens{float(ens):g}"
    if "snap_gripper" in executor:
        executor["snap_gripper"] = bool(executor["snap_gripper"])
        label += "+snap" if executor["snap_gripper"] else "+nosnap"
    if executor:  # the executor settings the evaluation replaced, as the run config it ran with
        cfg = {**cfg, "executor": {**(cfg.get("executor") or {}), **executor}}
    steps, sampler = recorded.get("sample_steps", ""), recorded.get("sampler")
    if "sample_steps" in recorded or sampler is not None:
        label += f"+{sampler or 'steps'}{steps}"
    select = recorded.get("select")
    if "candidates" in recorded or select is not None:
        label += f"+select{recorded.get('candidates', '')}{'' if select in (None, 'coherence') else select}"
    if "coherence_decay" in recorded:
        label += "+decay{:g}".format(recorded["coherence_decay"])
    return run_evaluation(
        task=task or ckpt_task,
        spec=spec,
        make_env=simulator.make_env,
        env_kwargs=env_kwargs,
        policy_factory=functools.partial(_checkpoint_policy, ckpt, device=device, settings=settings),
        method=label,
        seed=cfg.get("seed"),
        checkpoint=ckpt,
        out_dir=out_dir if out_dir is not None else Path(ckpt).resolve().parent / "eval",
        eval_config=eval_config,
        config=cfg,
        extra=extra,
        verbose=verbose,
    )


def evaluate_expert(
    task: str,
    eval_config: EvalConfig | None = None,
    *,
    simulator: Simulator,
    out_dir: str | os.PathLike,
    env_overrides: Mapping[str, Any] | None = None,
    config: Mapping[str, Any] | None = None,
    verbose: bool = True,
) -> dict[str, Any]:
    """Evaluate the task's expert (``simulator.make_expert``) with ``eval_config``; the env is
    state-only unless ``env_overrides`` asks for modalities."""
    env_kwargs: dict[str, Any] = {"modalities": ()}
    env_kwargs.update({k: v for k, v in (env_overrides or {}).items() if v is not None})
    return run_evaluation(
        task=task,
        spec=simulator.task_spec(task),
        make_env=simulator.make_env,
        env_kwargs=env_kwargs,
        policy_factory=functools.partial(simulator.make_expert, task),
        method="expert",
        seed=None,
        checkpoint=None,
        out_dir=out_dir,
        eval_config=eval_config,
        config=config,
        verbose=verbose,
    )
