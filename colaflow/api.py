"""Plain entry points for users: load a trained policy as an ordinary TorchRL policy."""

from __future__ import annotations

from pathlib import Path

from colaflow.device import OnDevice, resolve_device
from colaflow.io.checkpoint import check_compatible, load_checkpoint, read_meta
from colaflow.policies.executor import ChunkExecutor


def load_policy(checkpoint_dir: str | Path, *, env=None, sample_steps: int | None = None, seed: int | None = None,
                device: str | None = None):
    """A ``ChunkExecutor`` (TorchRL policy writing ``action``) from a checkpoint folder.

    ``device`` (``auto``/``cpu``/``cuda``, default CPU) is where the chunk policy computes; on CUDA
    it reads and writes CPU TensorDicts (``colaflow.device.OnDevice``), so the env stays as it is.

    With ``env`` the checkpoint's action size is checked against the env's action spec. The
    env must come from ``envs.make_env(task, n_obs_steps=...)`` with the checkpoint's
    ``env.n_obs_steps`` (``policy_env_kwargs`` returns them).
    """
    method, cfg, meta = load_checkpoint(checkpoint_dir)
    if env is not None:
        check_compatible(meta, action_dim=int(env.action_spec.shape[-1]))
    chunk = method.chunk_policy(seed=seed, steps=sample_steps)
    dev = resolve_device(device)
    if dev.type != "cpu":
        method.to(dev)
        chunk = OnDevice(chunk, dev)
    sm = method.shape_meta
    return ChunkExecutor(chunk, n_steps=sm.horizon, replan_interval=sm.n_action_steps)


def policy_env_kwargs(checkpoint_dir: str | Path) -> dict:
    """``envs.make_env`` keyword arguments that match a checkpoint (task and observation history)."""
    meta = read_meta(checkpoint_dir)
    kwargs = {"task": meta["task"], "n_obs_steps": meta["shape_meta"]["n_obs_steps"]}
    if "modalities" in meta:
        kwargs["modalities"] = tuple(meta["modalities"])
    return kwargs
