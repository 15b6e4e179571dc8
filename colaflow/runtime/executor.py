"""Receding-horizon chunk execution (docs/architecture.md "Pipeline"; docs/architecture.md "Choices") on top of TorchRL's ``MultiStepActorWrapper``.

The chunk policy predicts ``action_chunk`` [.., 16, A]; the executor writes ``action`` one step at a
time, re-querying the policy every ``replan_interval`` steps (``ExecutorConfig``) and at every reset (the
``is_init`` flag written by ``InitTracker``). The chunk and a step counter are cached in the rollout
TensorDict by the wrapper.

``MultiStepActorWrapper`` needs a batch dim (on an unbatched env it reads the chunk's time dim at the
wrong position), so for a TensorDict of batch size ``[]`` the executor adds a batch dim of 1 around
the wrapper call and writes the results back without it. Batched envs (``SerialEnv``/``ParallelEnv``,
with partial resets) go straight through the wrapper. ``ParallelEnv`` does not carry non-spec keys
from one step to the next, so the executor also remembers the last cache and restores it when the
incoming TensorDict lacks it.
"""

from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.modules.tensordict_module.actors import MultiStepActorWrapper

from colaflow import keys
from colaflow.runtime.gripper_snap import GripperSnap, check_snap
from colaflow.runtime.inference_config import ExecutorConfig, check_inference
from colaflow.runtime.stepwise import step_batched
from colaflow.runtime.temporal_ensemble import TemporalEnsembleExecutor


class ChunkExecutor(TensorDictModuleBase):
    """A TorchRL policy that executes the first ``replan_interval`` actions of each predicted chunk.

    Args:
        chunk_policy: TensorDict module writing ``chunk_key`` [..., n_steps, A] (e.g. ``method.chunk_policy()``).
        n_steps: chunk length (16); replan_interval: actions executed before re-planning (8).
        action_key, chunk_key, init_key: the env's action key, the chunk key, InitTracker's key.
        snap: applied to each executed action (``GripperSnap``: the gripper at its demonstrated levels); None: none.
    """

    def __init__(self, chunk_policy: TensorDictModuleBase, n_steps: int = 16, replan_interval: int = 8, *,
                 action_key: str = keys.ACTION, chunk_key: str = keys.ACTION_CHUNK, init_key: str = keys.IS_INIT,
                 snap: GripperSnap | None = None):
        super().__init__()
        self.wrapper = MultiStepActorWrapper(
            chunk_policy, n_steps=n_steps, replan_interval=replan_interval,
            action_keys=[action_key], chunk_keys=[chunk_key], init_key=init_key,
        )
        self.init_key, self.chunk_key, self.action_key = init_key, chunk_key, action_key
        self.snap = snap
        self._cache: TensorDictBase | None = None
        self.in_keys = list(self.wrapper.in_keys)
        self.out_keys = list(self.wrapper.out_keys)

    @property
    def chunk_policy(self) -> TensorDictModuleBase:
        """The wrapped chunk policy (observations -> chunk); compile or benchmark this one."""
        return self.wrapper.actor

    @property
    def n_steps(self) -> int:
        return self.wrapper.n_steps

    @property
    def replan_interval(self) -> int:
        return self.wrapper.replan_interval

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return step_batched(tensordict, self._step, init_key=self.init_key, out_keys=self.out_keys,
                            who="ChunkExecutor")

    def _step(self, td: TensorDictBase) -> TensorDictBase:
        # ParallelEnv rebuilds each step's TensorDict from its spec keys, dropping the wrapper's cache
        # (chunk and counter): restore the cache of the previous call for the same batch. A stale cache
        # is harmless, since the envs flagged by is_init re-plan (all of them at a rollout's start).
        cache = self._cache
        if self.chunk_key not in td.keys() and cache is not None and cache.batch_size == td.batch_size:
            td.update(cache)
        out = self.wrapper(td)
        if self.snap is not None:
            out.set(self.action_key, self.snap(out.get(self.action_key)))
        self._cache = out.select(self.chunk_key, self.wrapper.counter_key).copy()
        return out


def chunk_executor(chunk_policy: TensorDictModuleBase, horizon: int, executor: ExecutorConfig,
                   zero_dims: tuple[int, ...] = (), snap: GripperSnap | None = None
                   ) -> ChunkExecutor | TemporalEnsembleExecutor:
    """The executor ``executor`` describes: ``ChunkExecutor`` (``replan_interval`` actions of each chunk open loop),
    or with ``temporal_ensemble`` (ACT's coefficient) ``TemporalEnsembleExecutor`` re-planning every
    ``replan_interval`` steps (its hold after a non-finite chunk keeps ``zero_dims`` at 0, ``hold_actions``).
    ``snap`` (``gripper_snap(method, executor.snap_gripper)``: its levels come from the trained method) maps each
    executed action; given with ``snap_gripper=false`` it is refused. Out-of-range settings raise ``ValueError``
    (``check_inference``)."""
    check_inference(executor, horizon=horizon)
    check_snap(snap, executor.snap_gripper)
    if executor.temporal_ensemble is None:
        return ChunkExecutor(chunk_policy, n_steps=horizon, replan_interval=int(executor.replan_interval), snap=snap)
    return TemporalEnsembleExecutor(chunk_policy, n_steps=horizon, replan_interval=int(executor.replan_interval),
                                    temporal_ensemble=float(executor.temporal_ensemble), zero_dims=zero_dims,
                                    snap=snap)
