"""What both executors (``ChunkExecutor``, ``TemporalEnsembleExecutor``) do around a step: check that the
env marks episode starts, and run an unbatched TensorDict as a batch of one (their per-row state and
TorchRL's ``MultiStepActorWrapper`` need a batch dim)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

from tensordict import TensorDictBase


def step_batched(tensordict: TensorDictBase, step: Callable[[TensorDictBase], TensorDictBase], *,
                 init_key: str, out_keys: Sequence[str], who: str) -> TensorDictBase:
    """``step(tensordict)`` for a batched TensorDict; an unbatched one goes through as a batch of one and
    gets ``out_keys`` back without that dim. ``who`` names the executor in the missing-``init_key`` error."""
    if init_key not in tensordict.keys():
        raise KeyError(
            f"{who} needs {init_key!r} in the observation to know when an episode starts; "
            "add torchrl.envs.InitTracker() to the env's transforms (envs.make_env does)"
        )
    if tensordict.batch_dims > 0:
        return step(tensordict)
    batched = step(tensordict.unsqueeze(0))
    for key in out_keys:
        value = batched.get(key, None)
        if value is not None:
            tensordict.set(key, value.squeeze(0))
    return tensordict
