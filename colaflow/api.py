"""Plain entry points for users: load a trained policy as an ordinary TorchRL policy."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from colaflow.device import OnDevice, resolve_device
from colaflow.env_transforms import env_transforms
from colaflow.io.checkpoint import CheckpointError, check_compatible, load_checkpoint, read_meta
from colaflow.io.recorded import executor_of
from colaflow.runtime.action_clip import ActionClip, with_action_clip
from colaflow.runtime.executor import chunk_executor
from colaflow.runtime.gripper_snap import gripper_snap
from colaflow.runtime.inference_config import check_inference, sampling_of, split_settings
from colaflow.task_spec import TaskSpec, recorded_task_spec


def load_policy(checkpoint_dir: str | Path, *, env=None, seed: int | None = None, device: str | None = None,
                task_spec: TaskSpec | None = None, **settings: Any):
    """A ``ChunkExecutor`` (TorchRL policy writing ``action``) from a checkpoint folder; with a temporal ensemble,
    a ``TemporalEnsembleExecutor``.

    ``device`` (``auto``/``cpu``/``cuda``, default CPU) is where the chunk policy computes; on CUDA
    it reads and writes CPU TensorDicts (``colaflow.device.OnDevice``), so the env stays as it is.

    With ``env`` the checkpoint's action size is checked against the env's action spec. The
    env must come from ``envs.make_env(task, n_obs_steps=...)`` with the checkpoint's
    ``env.n_obs_steps`` (``policy_env_kwargs`` returns them).

    The chunk policy's last stage is an ``ActionClip`` to the action box of ``env``'s spec, or,
    without ``env``, of the task spec recorded in the checkpoint's ``meta.json`` (``task_spec``; older
    checkpoints: ``action_spec``; older still: of ``task_spec``, which the caller fills, e.g. with
    ``envs.task_spec(task)``), so every action it returns is inside the spec and finite: a non-finite
    chunk becomes the hold chunk (``TaskSpec.delta_dims`` at 0, the rest at their last executed value;
    docs/reliability.md).

    ``settings`` replace the checkpoint's inference settings, by their names in the run config
    (``colaflow.runtime.inference_config``): the executor's ``replan_interval`` (actions of each chunk executed
    before the next is predicted, 1 to 16) and ``temporal_ensemble`` (ACT's weight coefficient, 0 the plain
    mean; ``None`` executes one chunk open loop, the paper's executor) and ``snap_gripper`` (each gripper
    dimension at the nearer of its two demonstrated levels, ``colaflow.runtime.gripper_snap``), and, for the latent-flow methods, the
    sampling options ``sample_steps``, ``sampler``, ``noise_scale``, ``candidates``, ``select`` and
    ``coherence_decay`` (docs/evaluation.md, "Commands"). A value out of range raises ``ValueError`` naming the
    range; keeping a candidate by ``coherence`` (or ``both``) needs one chunk open loop and is refused with
    the temporal ensemble.
    """
    executor_given, sampling_given = split_settings(settings)
    if env is not None:  # before any weight is read: a mismatch is named, not a torch size error
        check_compatible(read_meta(checkpoint_dir), action_dim=int(env.action_spec.shape[-1]))
    method, cfg, meta = load_checkpoint(checkpoint_dir)
    if env is not None:
        check_cloud_crop(checkpoint_dir, meta, method, env)
        check_cloud_focus(checkpoint_dir, meta, env)
    sm = method.shape_meta
    executor = dataclasses.replace(executor_of(meta), **executor_given)
    sampling = sampling_of(method.config)
    if sampling_given and sampling is None:
        raise ValueError(f"method {meta['method']!r} has no {'/'.join(sampling_given)} option (only the latent-flow "
                         "methods sample a flow); leave it unset")
    sampling = None if sampling is None else dataclasses.replace(sampling, **sampling_given)
    check_inference(executor, sampling, horizon=sm.horizon)
    for name, value in sampling_given.items():  # the chunk policy reads them when it is built, the flow its sampler
        setattr(method.config, name, int(value) if name in ("sample_steps", "candidates") else value)
    if "sampler" in sampling_given:
        method.flow.sampler = method.config.sampler
    chunk = method.chunk_policy(seed=seed)
    dev = resolve_device(device)
    if dev.type != "cpu":
        method.to(dev)
        chunk = OnDevice(chunk, dev)
    every = int(executor.replan_interval)
    zero = delta_action_dims(checkpoint_dir, meta, task_spec)
    if env is not None:
        clip = ActionClip.from_spec(env.action_spec, replan_interval=every, zero_dims=zero)
    else:
        clip = ActionClip.from_bounds(action_bounds(checkpoint_dir, meta, task_spec), replan_interval=every,
                                      zero_dims=zero)
    chunk = with_action_clip(chunk, clip)  # unbounded too: it still replaces a non-finite chunk by a hold
    return chunk_executor(chunk, sm.horizon, executor, zero_dims=zero,
                          snap=gripper_snap(method, executor.snap_gripper))


def delta_action_dims(checkpoint_dir: str | Path, meta: dict, task_spec: TaskSpec | None = None) -> tuple[int, ...]:
    """The action dims held at 0 after a non-finite prediction (``TaskSpec.delta_dims`` of the checkpoint's recorded
    spec, else of ``task_spec``; none without a spec: every dim holds its last value)."""
    spec = recorded_task_spec(meta, f"{checkpoint_dir}/meta.json") or task_spec
    return spec.delta_dims if spec is not None else ()


def check_cloud_focus(checkpoint_dir: str | Path, meta: dict, env) -> None:
    """Refuse an env whose clouds are sampled around the gripper otherwise than the checkpoint's training
    clouds (``meta["point_cloud_focus"]``; absent: plain FPS), since the policy would read clouds it never saw."""
    from colaflow.transforms.depth_to_pointcloud import DepthToPointCloud, focus_setting

    rec = meta.get("point_cloud_focus") or {}
    want = focus_setting(rec.get("points", 0), rec.get("radius", 0.0))
    for transforms in env_transforms(env):  # each distinct env of a SerialEnv/ParallelEnv
        clouds = [t for t in transforms if isinstance(t, DepthToPointCloud)]
        have = focus_setting(clouds[0].focus_points, clouds[0].focus_radius) if clouds else want
        if have == want:
            continue
        raise CheckpointError(f"{checkpoint_dir} was trained on clouds with focus (points, radius) {want}, but the env "
                              f"samples {have}; build the env with colaflow.policy_env_kwargs(checkpoint) "
                              "(env focus_points/focus_radius)")


def check_cloud_crop(checkpoint_dir: str | Path, meta: dict, method, env) -> None:
    """Refuse an env whose point cloud is cropped to another box than the checkpoint's training clouds
    (``meta["point_cloud_crop"]``; a checkpoint from before it was recorded: its cloud statistics must lie
    inside the env's box, to 1 cm), since the policy would read clouds it never saw."""
    from colaflow.transforms.depth_to_pointcloud import DepthToPointCloud

    for transforms in env_transforms(env):  # each distinct env of a SerialEnv/ParallelEnv
        crops = [(t.crop_min, t.crop_max) for t in transforms if isinstance(t, DepthToPointCloud)]
        if crops and crops[0][0] is not None:
            _check_crop(checkpoint_dir, meta, method, crops[0])


def _check_crop(checkpoint_dir: str | Path, meta: dict, method, crop) -> None:
    import torch

    from colaflow import keys
    from colaflow.transforms.depth_to_pointcloud import same_box

    fix = "evaluate it on an env with its training box (env crop_min/crop_max), or retrain on recollected data"
    recorded = meta.get("point_cloud_crop")
    if recorded is not None:
        if not same_box(recorded, crop):
            raise CheckpointError(f"{checkpoint_dir} was trained on clouds cropped to {recorded}, but the env crops "
                                  f"to {[list(b) for b in crop]}; {fix}")
        return
    lo, hi = (torch.tensor(b, dtype=torch.float32) for b in crop)
    if keys.POINT_CLOUD in method.normalizer.keys:
        seen_lo, seen_hi = (s.reshape(-1)[-3:].float() for s in method.normalizer.stats(keys.POINT_CLOUD))
        if (seen_lo < lo - 0.01).any() or (seen_hi > hi + 0.01).any():
            raise CheckpointError(f"{checkpoint_dir} was trained on clouds spanning {[seen_lo.tolist(), seen_hi.tolist()]}, "
                                  f"outside the env's crop box {[lo.tolist(), hi.tolist()]} (the box changed since, "
                                  f"e.g. a raised table is now cropped away); {fix}")


def action_bounds(checkpoint_dir: str | Path, meta: dict, task_spec: TaskSpec | None = None) -> dict[str, list[float]]:
    """The action box a checkpoint's policy is clipped to without an env: its recorded task spec's, else its
    recorded ``action_spec`` (older checkpoints), else ``task_spec``'s (the caller's, for the oldest)."""
    spec = recorded_task_spec(meta, f"{checkpoint_dir}/meta.json")
    if spec is not None:
        return spec.action_bounds
    if "action_spec" in meta:
        return meta["action_spec"]
    if task_spec is not None:
        return task_spec.action_bounds
    raise CheckpointError(f"{checkpoint_dir} records no action bounds (it predates them); pass env= (an env of its "
                          f"task {meta.get('task')!r}) or task_spec= (e.g. envs.task_spec(task)) so its actions are "
                          "clipped to the task's box")


def policy_env_kwargs(checkpoint_dir: str | Path) -> dict:
    """``envs.make_env`` keyword arguments that match a checkpoint (task, observation history, the
    modalities it reads, the number of points in its clouds and their focus around the gripper)."""
    meta = read_meta(checkpoint_dir)
    kwargs = {"task": meta["task"], "n_obs_steps": meta["shape_meta"]["n_obs_steps"]}
    if "modalities" in meta:
        kwargs["modalities"] = tuple(meta["modalities"])
    if "n_points" in meta["shape_meta"] and "point_cloud" in kwargs.get("modalities", ("point_cloud",)):
        kwargs["n_points"] = int(meta["shape_meta"]["n_points"])
    focus = meta.get("point_cloud_focus")
    if focus and "point_cloud" in kwargs.get("modalities", ("point_cloud",)):
        kwargs["focus_points"], kwargs["focus_radius"] = int(focus["points"]), float(focus["radius"])
    return kwargs
