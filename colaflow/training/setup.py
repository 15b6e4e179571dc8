"""What a training run is built from: the method, its normaliser and the train/validation windows.

``build_run`` is the one place that turns a method config and a demonstration dataset into what
``fit`` trains; the main recipe (``recipes/colaflow_offline.py``) and the tests call it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tensordict import TensorDictBase

from colaflow import keys
from colaflow.data.dataset import DatasetError, DemoDataset, check_dataset_keys
from colaflow.data.windows import WindowIndex, apply_frame_transforms, minmax_stats, split_episodes
from colaflow.modules.normalizer import MinMaxNormalizer
from colaflow.policies.base import PolicyMethod, ShapeMeta
from colaflow.policies.registry import build_method
from colaflow.task_spec import META_KEY, TaskSpec, observed_task_spec, recorded_task_spec

RENDERED = (keys.POINT_CLOUD, keys.WRIST_IMAGE, keys.PIXELS)  # observation keys rendered by the env


@dataclass
class TrainingRun:
    """A method with its windows and the checkpoint metadata of its dataset (``fit``'s inputs)."""

    method: PolicyMethod
    train: WindowIndex
    val: WindowIndex | None
    meta: dict[str, Any]


def data_task_spec(meta: Mapping[str, Any], frames: Any) -> TaskSpec:
    """The spec of a dataset's task known from its data alone (no recorded spec, no simulated task): the recorded
    actions' range as the action box, the control rate and crop box its meta records, no hand xyz."""
    crop = meta.get("point_cloud_crop") or ((meta["crop_min"], meta["crop_max"]) if meta.get("crop_min") else None)
    return observed_task_spec(str(meta["task"]), frames.get(keys.ACTION), control_hz=meta.get("control_hz"),
                              episode_len=max(meta.get("episode_lengths") or [0]) or None, crop=crop)


def gripper_dims_of(meta: Mapping[str, Any], spec: TaskSpec | None = None) -> tuple[int, ...]:
    """The action dims that command a gripper, from a dataset's ``meta.json`` (``gripper_dims``, written by
    collection); a dataset collected before the entry existed takes its task spec's (``spec``, else the one
    ``meta`` records; none without either)."""
    if "gripper_dims" in meta:
        return tuple(int(d) for d in meta["gripper_dims"])
    spec = spec if spec is not None else recorded_task_spec(meta)
    return spec.gripper_dims if spec is not None else ()


def split_windows(method: PolicyMethod, frames: TensorDictBase, n_episodes: int, val_fraction: float,
                  seed: int) -> tuple[WindowIndex, WindowIndex | None]:
    """The train and validation windows of a run: episodes split by ``val_fraction`` with ``seed``, the method's
    ``frame_transforms`` run once over ``frames``, windows of its ``obs_keys`` (validation None when none is held
    out). Training and the held-out metrics of a finished run (``benchmarks/heldout_metrics.py``) both call it."""
    train_eps, val_eps = split_episodes(n_episodes, val_fraction, seed=seed)
    obs_keys = list(method.obs_keys)
    frames, extra = apply_frame_transforms(frames.select(*obs_keys, keys.ACTION, keys.EPISODE),
                                           method.frame_transforms())
    obs_keys += extra
    n_obs, horizon = method.shape_meta.n_obs_steps, method.shape_meta.horizon
    train = WindowIndex(frames, obs_keys, n_obs, horizon, episodes=train_eps)
    val = WindowIndex(frames, obs_keys, n_obs, horizon, episodes=val_eps) if val_eps else None
    return train, val


def build_run(method_cfg: Mapping[str, Any], root: str | Path, *, n_obs_steps: int, val_fraction: float = 0.0,
              seed: int = 0, task_spec: TaskSpec | None = None) -> TrainingRun:
    """The method of ``method_cfg`` and its train/validation windows on the dataset at ``root``.

    ``task_spec`` (default: the one the dataset records) gives the hand's place in ``agent_pos`` and goes into
    the checkpoint's meta with its action box (``load_policy`` clips to it). A dataset written before specs were
    recorded needs it passed: ``envs.fill_task_spec(meta)`` for a benchmark task, ``data_task_spec`` for any other.

    How the chunks are executed does not change training: the run config's ``executor`` section is recorded
    in the checkpoint (``save_checkpoint``), where ``colaflow.load_policy`` reads it.

    The normaliser holds min/max of ``agent_pos``, ``action`` and (when present) ``point_cloud``
    over all frames; the method's ``frame_transforms`` run once over the frames; episodes are
    split by ``val_fraction`` with ``seed``.
    """
    dataset = DemoDataset(root)
    frames = dataset.frames
    spec = task_spec if task_spec is not None else recorded_task_spec(dataset.meta, f"{root}/meta.json")
    if spec is None:
        raise DatasetError(f"data.dir={root} records no task spec (it predates them); pass task_spec= "
                           "(envs.fill_task_spec(meta) for a benchmark task, data_task_spec(meta, frames) otherwise), "
                           "or train it with recipes/colaflow_offline.py, which fills it")
    shape_meta = ShapeMeta(
        action_dim=frames.get(keys.ACTION).shape[-1],
        agent_pos_dim=frames.get(keys.AGENT_POS).shape[-1],
        n_points=frames.get(keys.POINT_CLOUD).shape[-2] if keys.POINT_CLOUD in frames.keys() else 512,
        n_obs_steps=n_obs_steps,
        hand_xyz=spec.hand_xyz,
        gripper_dims=gripper_dims_of(dataset.meta, spec),
    )
    if spec.action_dim != shape_meta.action_dim:
        raise DatasetError(f"data.dir={root} holds {shape_meta.action_dim}-dim actions, but the task spec of "
                           f"{spec.name!r} has a {spec.action_dim}-dim action box; point data.dir= at a dataset of "
                           "this task, or record the dataset again")
    if method_cfg.get("normalize_point_cloud") and keys.POINT_CLOUD not in frames.keys():
        check_dataset_keys(root, dataset.meta, [keys.POINT_CLOUD])  # the cloud's bounds come from the dataset
    stat_keys = [k for k in (keys.AGENT_POS, keys.ACTION, keys.POINT_CLOUD) if k in frames.keys()]
    method = build_method(method_cfg, shape_meta, MinMaxNormalizer(minmax_stats(frames, stat_keys)))
    check_dataset_keys(root, dataset.meta, list(method.obs_keys))
    train, val = split_windows(method, frames, dataset.meta["n_episodes"], val_fraction, seed)
    meta = {"dataset": str(root), "dataset_fingerprint": dataset.meta["fingerprint"],
            "dataset_fields_fingerprint": dataset.fields_fingerprint,
            "modalities": [k for k in method.obs_keys if k in RENDERED], "obs_keys": list(method.obs_keys),
            META_KEY: spec.to_dict(), "action_spec": spec.action_bounds}
    if "point_cloud_crop" in dataset.meta:  # the box the training clouds were cropped to (checked at load_policy)
        meta["point_cloud_crop"] = dataset.meta["point_cloud_crop"]
    env_meta = dataset.meta.get("env", {})
    if keys.POINT_CLOUD in frames.keys() and env_meta.get("focus_points"):  # how the clouds were sampled
        meta["point_cloud_focus"] = {"points": int(env_meta["focus_points"]), "radius": float(env_meta["focus_radius"])}
    return TrainingRun(method, train, val, meta)
