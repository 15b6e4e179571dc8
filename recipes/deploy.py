"""Run a trained policy on a robot at a fixed rate, recording every episode (docs/deployment.md).

    python recipes/deploy.py checkpoint=DIR robot=sim task=metaworld/door-open-v3 episodes=3
    python recipes/deploy.py checkpoint=DIR exported=DIR/../exported robot=sim      # the torch.export executor
    python recipes/deploy.py checkpoint=DIR robot=my_pkg.arm:MyArm crop_min=[x,y,z] crop_max=[x,y,z]

The policy (eager from the checkpoint, or the exported executor of ``executor.pt2``) runs its chunk executor
(16-step chunks, 8 executed) in ``colaflow.robot.control.run_episode``: per-step latency and
deadline misses are logged, stale or non-finite observations stop the episode, actions are
clipped into the configured box, and every episode goes into ``<out>/episodes``, a dataset
that ``recipes/colaflow_offline.py data.dir=<out>/episodes`` trains on. Writes ``<out>/deploy.json``.

A non-finite prediction ends its episode with a safety stop (``robot.stop()``) and the next
episode starts clean. When the robot raises (``reset``, ``observe``, ``act``), the policy fails or
Ctrl-C arrives, the loop calls ``robot.stop()``, the finished episodes are kept and the recording
is finalised with them, and ``deploy.json`` says how the run ended (``ended``); the robot's error is
one line (exit 2). Every setting, the checkpoint and the exported program are checked before
anything is written to ``out/`` (docs/reliability.md).
"""

from __future__ import annotations

import importlib
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import TensorDictModule

import colaflow
from colaflow import keys
from colaflow.api import action_bounds, delta_action_dims
from colaflow.data.dataset import DatasetExistsError, dataset_state
from colaflow.errors import ConfigError, report_user_errors
from colaflow.io.checkpoint import check_compatible, read_meta
from colaflow.loggers import close_logger, log_scalars, make_logger
from colaflow.resolvers import check_recipe_config
from colaflow.robot.control import EpisodeRecorder, LoopConfig, RobotError, run_episode
from colaflow.robot.observation import ObservationBuilder
from colaflow.runtime.action_clip import ActionClip, with_action_clip
from colaflow.runtime.executor import ChunkExecutor, chunk_executor
from colaflow.runtime.gripper_snap import GripperSnap
from colaflow.runtime.inference_config import ExecutorConfig
from colaflow.runtime.temporal_ensemble import TemporalEnsembleExecutor
from colaflow.task_spec import TaskSpec, recorded_task_spec
from colaflow.training.run_config import check_int, check_logger, check_number


class ExportedChunk(torch.nn.Module):
    """An exported program (``colaflow.deployable``) as a module of positional observation tensors."""

    def __init__(self, folder: str | Path):
        super().__init__()
        from colaflow.deployable import load_exported

        self.program = load_exported(folder)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.program(dict(zip(self.program.input_keys, inputs, strict=True)))


class ExportedStep:
    """The exported whole executor (``executor.pt2``) as the loop's policy: TensorDict of batch [] in, ``action`` out."""

    def __init__(self, folder: str | Path):
        from colaflow.deployable import load_executor

        self.executor = load_executor(folder)
        self.action_dim = self.executor.action_dim

    @property
    def held(self) -> int:
        """Chunks the program replaced by its hold chunk (``hold_counters`` reads it: the loop stops the episode)."""
        return self.executor.held

    def __call__(self, td):
        obs = {k: td.get(k).unsqueeze(0) for k in self.executor.input_keys}
        td.set(keys.ACTION, self.executor(obs, td.get(keys.IS_INIT).reshape(1)).squeeze(0))
        return td


def focus_kwargs(meta: dict) -> dict:
    """The cloud's focus around the gripper a checkpoint was trained with (``point_cloud_focus``; none: plain FPS)."""
    focus = meta.get("point_cloud_focus") or {}
    return {"focus_points": int(focus.get("points", 0)), "focus_radius": float(focus.get("radius", 0.1))}


def make_policy(cfg: DictConfig, meta: dict, low: np.ndarray | None = None,
                high: np.ndarray | None = None) -> ChunkExecutor | TemporalEnsembleExecutor | ExportedStep:
    """The chunk-executing policy: eager from the checkpoint, or the exported whole executor (an export written
    before it was: its chunk program under this project's executor, ending with an ``ActionClip`` to ``[low,
    high]``, default the checkpoint's box, so a non-finite chunk becomes the hold chunk and a safety stop). A
    missing, foreign or unsafe exported program is a ``ConfigError``."""
    if not cfg.exported:
        return colaflow.load_policy(cfg.checkpoint)
    try:
        if (Path(cfg.exported) / "executor.pt2").exists():
            step = ExportedStep(cfg.exported)
        else:
            step, chunk = None, ExportedChunk(cfg.exported)
    except (OSError, ValueError) as err:
        raise ConfigError(f"exported={cfg.exported}: {err}") from None
    if step is not None:
        if step.action_dim != meta["shape_meta"]["action_dim"]:
            raise ConfigError(f"exported={cfg.exported} predicts {step.action_dim}-dim actions, "
                              f"checkpoint {cfg.checkpoint} {meta['shape_meta']['action_dim']}; export this checkpoint")
        return step
    if chunk.program.action_dim != meta["shape_meta"]["action_dim"]:
        raise ConfigError(f"exported={cfg.exported} predicts {chunk.program.action_dim}-dim actions, "
                          f"checkpoint {cfg.checkpoint} {meta['shape_meta']['action_dim']}; export this checkpoint")
    module = TensorDictModule(chunk, in_keys=chunk.program.input_keys, out_keys=[keys.ACTION_CHUNK])
    if low is None:
        try:
            box = action_bounds(cfg.checkpoint, meta)
            low, high = np.asarray(box["low"], np.float32), np.asarray(box["high"], np.float32)
        except ValueError:  # a checkpoint that records no box: unbounded (the loop still clips to the robot's)
            low, high = np.full(chunk.program.action_dim, -np.inf), np.full(chunk.program.action_dim, np.inf)
    zero = delta_action_dims(cfg.checkpoint, meta)
    program = chunk.program
    clip = ActionClip(low, high, replan_interval=program.replan_interval, zero_dims=zero)
    levels = program.gripper_levels
    executor = ExecutorConfig(program.replan_interval, program.temporal_ensemble, snap_gripper=levels is not None)
    snap = None if levels is None else GripperSnap.from_spec(program.action_dim, levels)
    return chunk_executor(with_action_clip(module, clip), program.horizon, executor, zero_dims=zero, snap=snap)


def make_robot(cfg: DictConfig, task: str):
    """``robot=sim`` -> ``envs.sim_robot.SimRobot``; ``robot=module:Class`` -> your class(**robot_kwargs)."""
    if cfg.robot == "sim":
        from envs.sim_robot import SimRobot

        return SimRobot(task, episode_len=int(cfg.max_steps))
    if ":" not in str(cfg.robot):
        raise ConfigError(f"robot={cfg.robot!r}: use robot=sim or robot=module.path:ClassName (a colaflow.robot.Robot)")
    module, name = str(cfg.robot).split(":", 1)
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as err:
        raise ConfigError(f"robot={cfg.robot!r} cannot be imported ({err}); put its module on PYTHONPATH") from None
    return cls(**OmegaConf.to_container(cfg.robot_kwargs, resolve=True))


def recording_spec(cfg: DictConfig, robot, meta: dict, task: str, obs_keys, crop, hz: float) -> TaskSpec:
    """The task spec of the recorded episodes: the box, crop, rate and step limit this deployment ran with; the
    rest from the simulated task (``robot=sim``, so training on the recording evaluates closed loop) or from the
    checkpoint's spec (the hand's place in ``agent_pos``: the same robot)."""
    low = cfg.action_low if cfg.action_low is not None else robot.action_low
    high = cfg.action_high if cfg.action_high is not None else robot.action_high
    box = (tuple(crop[0]), tuple(crop[1])) if crop[0] is not None else None
    if cfg.robot == "sim":
        import envs

        base = envs.task_spec(task)
    else:
        trained = recorded_task_spec(meta, f"{cfg.checkpoint}/meta.json")
        cams = {keys.POINT_CLOUD: str(cfg.camera)} if keys.POINT_CLOUD in obs_keys else {}
        base = TaskSpec(name=task, action_low=tuple(low), action_high=tuple(high), cameras=cams,
                        agent_pos_xyz=trained.agent_pos_xyz if trained is not None else None)
    return base.replace(name=task, action_low=tuple(np.asarray(low).reshape(-1).tolist()),
                        action_high=tuple(np.asarray(high).reshape(-1).tolist()), control_hz=hz,
                        episode_len=int(cfg.max_steps), crop=box)


def check_settings(cfg: DictConfig) -> None:
    """Every setting of this recipe checked before the checkpoint is read or anything is written."""
    if not cfg.checkpoint:
        raise ConfigError("checkpoint=DIR is required (a folder written by training)")
    check_int(cfg.episodes, "episodes", 1, hint=": deploy at least one episode")
    check_int(cfg.max_steps, "max_steps", 1)
    check_int(cfg.seed0, "seed0", 0)
    check_int(cfg.threads, "threads", 1)
    check_logger(cfg.logger)
    check_number(cfg.control_hz, "control_hz", 0, low_open=True, optional=True, hint=" (default: the robot's)")
    check_number(cfg.stale_after_s, "stale_after_s", 0, low_open=True, optional=True,
                 hint=" (default: two control periods)")
    for name in ("action_low", "action_high", "crop_min", "crop_max"):
        for i, v in enumerate(cfg[name] or []):
            check_number(v, f"{name}[{i}]")


def action_box(cfg: DictConfig, robot) -> tuple[np.ndarray, np.ndarray]:
    """The action box the loop clips into (``action_low``/``action_high``, default the robot's), checked."""
    low = np.asarray(cfg.action_low if cfg.action_low is not None else robot.action_low, dtype=np.float32).reshape(-1)
    high = np.asarray(cfg.action_high if cfg.action_high is not None else robot.action_high, dtype=np.float32).reshape(-1)
    n = int(np.asarray(robot.action_low).size)
    if low.shape != high.shape or low.size != n or np.any(low > high):
        raise ConfigError(f"the action box needs low <= high of one size, got action_low={low.tolist()}, "
                          f"action_high={high.tolist()} for the robot's {n}-dim actions; fix action_low/action_high (default: the robot's box)")
    return low, high


def run(cfg: DictConfig) -> dict:
    check_recipe_config(cfg)  # before any value is read: ${oc.env:X} would copy the environment into deploy.json
    check_settings(cfg)
    torch.set_num_threads(int(cfg.threads))
    meta = read_meta(cfg.checkpoint)
    task = cfg.task or meta["task"]
    sm = meta["shape_meta"]
    out = Path(cfg.out) if cfg.out else Path(cfg.checkpoint).resolve().parent / "deploy"
    if cfg.record and dataset_state(out / "episodes") == "complete" and not cfg.overwrite:
        raise DatasetExistsError(f"{out / 'episodes'} already holds a deployment dataset; pass overwrite=true to "
                                 "replace it or choose another out=")
    robot = make_robot(cfg, task)
    try:
        check_compatible(meta, action_dim=int(np.asarray(robot.action_low).size))
        low, high = action_box(cfg, robot)
        policy = make_policy(cfg, meta, low, high)  # a damaged checkpoint fails here, before out/ exists
        crop = (cfg.crop_min, cfg.crop_max) if cfg.crop_min is not None else getattr(robot, "crop", (None, None))
        obs_keys = meta.get("obs_keys") or [keys.AGENT_POS, *meta.get("modalities", [])]
        try:
            builder = ObservationBuilder(obs_keys, sm["n_obs_steps"], crop_min=crop[0], crop_max=crop[1],
                                         n_points=sm["n_points"], image_size=sm["wrist_size"], camera=cfg.camera,
                                         **focus_kwargs(meta))
        except ValueError as err:
            raise ConfigError(f"{err}; set crop_min=[x,y,z] crop_max=[x,y,z] (metres, world frame)") from None
        loop = LoopConfig(control_hz=cfg.control_hz, max_steps=int(cfg.max_steps), realtime=bool(cfg.realtime),
                          stale_after_s=cfg.stale_after_s, action_low=low.tolist(), action_high=high.tolist())
        hz = float(cfg.control_hz or robot.control_hz)  # the loop's rate (LoopConfig), recorded with the episodes
        spec = recording_spec(cfg, robot, meta, task, obs_keys, crop, hz)
        out.mkdir(parents=True, exist_ok=True)
        recorder = EpisodeRecorder(out / "episodes", task=task, episodes=int(cfg.episodes), overwrite=bool(cfg.overwrite),
                                   info={"checkpoint": str(cfg.checkpoint), "robot": str(cfg.robot),
                                         "exported": cfg.exported, "control_hz": hz,
                                         "crop_min": list(crop[0] or []), "crop_max": list(crop[1] or []),
                                         "task_spec": spec.to_dict()}) \
            if cfg.record else None
        logger = make_logger(cfg.logger, out / "logs", "deploy", config=OmegaConf.to_container(cfg, resolve=True))
        reports, latencies, failure = run_episodes(cfg, robot, policy, builder, loop, recorder, logger)
        dataset = recorder.finalize() if recorder is not None else None  # the finished episodes, whatever happened
    finally:
        robot.close()
    doc = write_report(cfg, out, task, reports, latencies, dataset, failure, logger)
    if isinstance(failure, KeyboardInterrupt):
        raise failure
    if isinstance(failure, RobotError):
        where = "; ".join(getattr(failure, "__notes__", []))
        raise RobotError(f"{failure} ({where}); robot.stop() was called, {len(reports)} finished episode(s) kept"
                         f"{' in ' + str(dataset) if dataset else ''}; {out / 'deploy.json'} says how it ended: check "
                         "the robot and rerun", failure.where) from failure
    if failure is not None:
        raise failure
    return doc


def run_episodes(cfg: DictConfig, robot, policy, builder, loop, recorder, logger):
    """The episodes, each recorded when it ends; ``(reports, latencies, failure)``: ``failure`` is what stopped
    the run early (the robot's ``RobotError``, a policy bug or Ctrl-C), None when every episode ran."""
    reports, latencies, step0 = [], [], 0
    for i in range(int(cfg.episodes)):
        frames: list = []

        def on_step(s: dict, base: int = step0) -> None:
            log_scalars(logger, {"latency_ms": s["latency_ms"], "deadline_miss": s["deadline_miss"]},
                        step=base + s["step"], prefix="step/")

        try:
            report = run_episode(robot, policy, builder, loop, seed=int(cfg.seed0) + i, on_step=on_step, frames=frames)
        except (Exception, KeyboardInterrupt) as err:  # run_episode called robot.stop(); keep what is finished
            err.add_note(f"in episode {i} (seed {int(cfg.seed0) + i})")
            return reports, latencies, err
        if recorder is not None:
            recorder.add(frames, attempt=i, seed=report.seed)
        summary = report.summary()
        latencies += report.latency_ms
        reports.append(summary)
        log_scalars(logger, {k: v for k, v in summary.items() if k not in ("seed", "stop_reason")}, step=i,
                    prefix="episode/")
        step0 += report.steps
        print(f"episode {i} (seed {report.seed}): {'success' if report.success else 'failure'} after "
              f"{report.steps} steps ({report.stop_reason}); latency median {summary['latency_ms_median']:.1f} ms "
              f"(p95 {summary['latency_ms_p95']:.1f}), {report.deadline_misses} deadline misses "
              f"at {1e3 / report.period_ms:.1f} Hz")
    return reports, latencies, None


def ended(failure: BaseException | None, n: int) -> str:
    """How the run ended, in words, for ``deploy.json``."""
    if failure is None:
        return "complete"
    where = "; ".join(getattr(failure, "__notes__", []))
    if isinstance(failure, KeyboardInterrupt):
        return f"interrupted (Ctrl-C) {where}; robot.stop() called; {n} finished episode(s) kept"
    return f"error {where}: {type(failure).__name__}: {failure}; robot.stop() called; {n} finished episode(s) kept"


def write_report(cfg: DictConfig, out: Path, task: str, reports: list, latencies: list, dataset, failure, logger) -> dict:
    """``out/deploy.json`` (atomically), the final log line and the summary print."""
    from colaflow.data.files import write_json_atomic

    lat = np.asarray(latencies or [0.0])
    doc = {"checkpoint": str(cfg.checkpoint), "exported": cfg.exported, "robot": str(cfg.robot), "task": task,
           "ended": ended(failure, len(reports)), "episodes_requested": int(cfg.episodes),
           "episodes": reports, "success_rate": float(np.mean([r["success"] for r in reports])) if reports else None,
           "deadline_misses": int(sum(r["deadline_misses"] for r in reports)),
           "steps": int(sum(r["steps"] for r in reports)), "latency_ms_median": float(np.median(lat)),
           "latency_ms_p95": float(np.percentile(lat, 95)), "dataset": str(dataset) if dataset else None,
           "config": OmegaConf.to_container(cfg, resolve=True)}
    if reports:
        log_scalars(logger, {"success_rate": doc["success_rate"], "deadline_misses": doc["deadline_misses"]},
                    prefix="deploy/")
    close_logger(logger)
    write_json_atomic(out / "deploy.json", doc)
    rate = "n/a" if doc["success_rate"] is None else f"{doc['success_rate']:.2f}"
    print(f"[deploy | {cfg.robot} | {task}] success {rate} ({len(reports)} episodes, {doc['ended']}), "
          f"step latency median {doc['latency_ms_median']:.1f} ms (p95 {doc['latency_ms_p95']:.1f}), "
          f"{doc['deadline_misses']} deadline misses "
          f"in {doc['steps']} steps; episodes -> {dataset}; {out / 'deploy.json'}")
    return doc


@hydra.main(version_base=None, config_path="configs", config_name="deploy")
@report_user_errors
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
