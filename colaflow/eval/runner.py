"""Seeded evaluation rollouts of any TorchRL policy on any env of `envs/` (docs/evaluation.md).

One episode per seed: the env is seeded with ``env.set_seed(seed); env.reset()`` and torch, numpy
and ``random`` are seeded with the same number, so an episode (stochastic policies included) is a
function of its seed alone. That is what lets ``num_envs=K`` run episodes in K worker processes
and still give exactly the per-episode results of a serial run. Each worker owns one unbatched
env and one policy copy and plays whole episodes at batch 1; TorchRL's ParallelEnv would instead
batch the policy across envs, which mixes the random draws of different episodes and breaks the
per-seed reproducibility.

A chunk executor (``MultiStepActorWrapper``) needs a batch dim, so such a policy is called on
``td.unsqueeze(0)``; other policies see the env's unbatched TensorDict, as in ``env.rollout``.
Latency (`colaflow.eval.latency`) is measured afterwards in the calling process at batch 1 on the
chunk-policy inputs recorded in the first episode; the per-call times taken during rollouts are
kept per episode as raw data.
"""

from __future__ import annotations

import multiprocessing as mp
import random
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any, Literal

import cloudpickle
import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, StepCounter, TransformedEnv
from torchrl.envs.utils import step_mdp
from torchrl.modules.tensordict_module.actors import MultiStepActorWrapper
from tqdm.auto import tqdm

from colaflow import keys
from colaflow.data.collect import success_from_flags
from colaflow.eval.config import EvalConfig
from colaflow.eval.latency import (
    PCD_TRANSFORMS,
    CallTimer,
    env_transforms,
    fixed_threads,
    measure_env_transforms,
    measure_latency,
    module_device,
    summarize_ms,
)
from colaflow.eval.metrics import MIN_STEPS, smoothness
from colaflow.eval.records import EpisodeRecord, EvalResult
from colaflow.eval.video import FrameSource
from colaflow.policies.action_clip import clip_counts, reset_clip_counts

Policy = Callable[[TensorDictBase], TensorDictBase]
SuccessMode = Literal["any", "final"]
MAX_RECORDED_OBS = 32  # chunk-policy inputs kept from the first episode for the latency measurement


def env_control_dt(env: EnvBase) -> float:
    """Control timestep of a TorchRL env around a gymnasium MuJoCo env (``unwrapped.dt``)."""
    base = env
    while isinstance(base, TransformedEnv):
        base = base.base_env
    inner = getattr(getattr(base, "_env", None), "unwrapped", None)
    dt = getattr(inner, "dt", None)
    if not isinstance(dt, (int, float)) or dt <= 0:
        raise ValueError(
            f"cannot read the control timestep of {type(base).__name__}; pass control_dt= "
            "(MetaWorld 0.0125 s, Adroit 0.01 s)"
        )
    return float(dt)


def episode_info(env: EnvBase) -> dict[str, Any]:
    """What the env's transforms recorded about the episode just played (``episode_info()`` of each,
    e.g. ``perturbation`` and ``protective_stop`` from envs/perturbation.py, envs/protective_stop.py)."""
    info: dict[str, Any] = {}
    for t in env_transforms(env):
        report = getattr(t, "episode_info", None)
        if callable(report):
            info.update(report())
    return info


def step_limit(env: EnvBase) -> int | None:
    """``max_steps`` of the env's StepCounter (its episode length), None without one."""
    limits = [t.max_steps for t in env_transforms(env) if isinstance(t, StepCounter) and t.max_steps]
    return min(limits) if limits else None


def needs_batch_dim(policy: Any) -> bool:
    """True for policies built on ``MultiStepActorWrapper`` (it indexes the batch dim)."""
    if isinstance(policy, MultiStepActorWrapper):
        return True
    return isinstance(policy, torch.nn.Module) and any(
        isinstance(m, MultiStepActorWrapper) for m in policy.modules()
    )


def latency_target(policy: Any) -> Any:
    """The callable whose calls are the latency figure: ``policy.chunk_policy``, else the wrapped
    actor of a bare ``MultiStepActorWrapper``, else the policy itself."""
    inner = getattr(policy, "chunk_policy", None)
    if inner is not None:
        return inner
    if isinstance(policy, MultiStepActorWrapper):
        return policy.actor
    return policy


def seed_everything(seed: int, policy: Any = None) -> None:
    """Seed the policy's randomness from an episode seed.

    Seeds torch, numpy and ``random``, and restarts the policy's own noise streams: every submodule
    with a ``manual_seed(seed)`` method (e.g. ``ConsistencyFlowSample``) and every ``torch.Generator``
    held as a module attribute. Without the latter, a generator seeded once would make an episode
    depend on the episodes played before it in the same process.
    """
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)
    if isinstance(policy, torch.nn.Module):
        for m in policy.modules():
            reseed = getattr(type(m), "manual_seed", None)
            if callable(reseed):
                m.manual_seed(seed)
            for value in vars(m).values():
                if isinstance(value, torch.Generator):
                    value.manual_seed(seed)


def _recorder(observations: list | None) -> Callable[[tuple], None] | None:
    """``on_call`` of the rollout's `CallTimer`: keeps a clone of each call's input TensorDict in
    ``observations``, at most ``MAX_RECORDED_OBS`` (None: record nothing)."""
    if observations is None:
        return None

    def record(args: tuple) -> None:
        if args and len(observations) < MAX_RECORDED_OBS and isinstance(args[0], TensorDictBase):
            observations.append(args[0].detach().clone())

    return record


class EpisodeRunner:
    """One env and one policy in one process; plays seeded episodes (used serially and by workers)."""

    def __init__(
        self,
        env_fn: Callable[[], EnvBase],
        policy: Policy | None = None,
        policy_factory: Callable[[EnvBase], Policy] | None = None,
        *,
        success_mode: SuccessMode = "any",
        max_steps: int | None = None,
        control_dt: float | None = None,
        batch_policy: bool | None = None,
        video_camera: str | None = None,
        video_size: tuple[int, int] = (256, 256),
    ) -> None:
        if (policy is None) == (policy_factory is None):
            raise ValueError("give exactly one of policy= or policy_factory=")
        if success_mode not in ("any", "final"):
            raise ValueError(f"success_mode must be 'any' or 'final', got {success_mode!r}")
        self.env = env_fn()
        if tuple(self.env.batch_size) != ():
            raise ValueError(
                f"env_fn must return an unbatched env (batch size []); got {tuple(self.env.batch_size)}. "
                "Return the single env; use num_envs=K for parallel episodes."
            )
        self.policy = policy if policy is not None else policy_factory(self.env)
        self.target = latency_target(self.policy)
        self.batched = needs_batch_dim(self.policy) if batch_policy is None else bool(batch_policy)
        self.success_mode = success_mode
        self.max_steps = max_steps if max_steps is not None else step_limit(self.env)
        if self.max_steps is None or self.max_steps < 1:
            raise ValueError("the env has no episode limit (no StepCounter); pass max_steps=")
        spec = self.env.action_spec
        self.action_shape = tuple(spec.shape)
        space = getattr(spec, "space", None)
        self.action_low = np.asarray(getattr(space, "low", -np.inf), dtype=np.float64).reshape(-1)
        self.action_high = np.asarray(getattr(space, "high", np.inf), dtype=np.float64).reshape(-1)
        self.control_dt = float(control_dt) if control_dt is not None else env_control_dt(self.env)
        self.frames = FrameSource(self.env, camera=video_camera, size=video_size)
        self._device = module_device(self.target)

    # --- one episode ------------------------------------------------------------------------
    def run(self, seed: int, *, record_frames: bool = False, record_obs: bool = False) -> EpisodeRecord:
        """Play the episode of ``seed`` to its end (done or ``max_steps``)."""
        seed = int(seed)
        seed_everything(seed, self.policy)
        reset_clip_counts(self.policy)
        self.env.set_seed(seed)
        times: list[float] = []
        observations: list[TensorDictBase] | None = [] if record_obs else None
        actions: list[np.ndarray] = []
        flags: list[bool] = []
        with torch.no_grad(), CallTimer(self.target, device=self._device, times=times,
                                        on_call=_recorder(observations)) as timer:
            td = self.env.reset()
            frames = [self.frames.frame(td)] if record_frames else None
            for _ in range(self.max_steps):
                td = self._act(td, timer)
                td = self.env.step(td)
                nxt = td.get("next")
                flags.append(self._success_flag(nxt))
                actions.append(td.get(keys.ACTION).detach().cpu().numpy().reshape(-1))
                if frames is not None:
                    frames.append(self.frames.frame(nxt))
                if bool(nxt.get(keys.DONE).any()):
                    break
                td = step_mdp(td, keep_other=True)
        acts = np.stack(actions).astype(np.float32)
        success = success_from_flags(flags, self.success_mode)
        clipped, counted = clip_counts(self.policy) or (None, None)
        placed = nxt.get(keys.OBJECTS_PLACED, None)
        score = None
        if len(acts) >= MIN_STEPS:
            score = smoothness(acts, self.action_low, self.action_high, fs=1.0 / self.control_dt)
        return EpisodeRecord(
            seed=seed,
            success=bool(success),
            steps=len(acts),
            actions=acts,
            chunk_latency_ms=times,
            smoothness=score,
            success_steps=[i + 1 for i, f in enumerate(flags) if f],
            objects_placed=None if placed is None else int(placed.reshape(-1)[0]),
            info=episode_info(self.env),
            frames=np.stack(frames) if frames is not None else None,
            observations=observations,
            clipped_actions=clipped,
            counted_actions=counted,
        )

    def _act(self, td: TensorDictBase, timer: CallTimer) -> TensorDictBase:
        inp = td.unsqueeze(0) if self.batched else td
        out = timer.call(self.policy, inp)
        if out is None:
            out = inp
        if self.batched:
            out = out.squeeze(0)
        action = out.get(keys.ACTION, None)
        if action is None:
            raise KeyError(
                f"the policy wrote no {keys.ACTION!r} entry; a TorchRL policy must write the env action "
                f"(keys it returned: {sorted(map(str, out.keys()))})"
            )
        if tuple(action.shape) != self.action_shape:
            got = (1, *action.shape) if self.batched else tuple(action.shape)
            want = (1, *self.action_shape) if self.batched else self.action_shape
            raise ValueError(
                f"the policy returned an action of shape {tuple(got)}, but the env expects {tuple(want)} "
                f"(action spec {self.action_shape}{', with a batch dim of 1' if self.batched else ''})"
            )
        return out

    def _success_flag(self, nxt: TensorDictBase) -> bool:
        flag = nxt.get(keys.SUCCESS, None)
        if flag is None:
            raise KeyError(
                f"the env never reports {keys.SUCCESS!r}: its step output has keys {sorted(map(str, nxt.keys()))}. "
                "Add a success reader (envs.make_env does this) so episodes can be scored."
            )
        return bool(flag.any())

    def close(self) -> None:
        self.frames.close()
        if not self.env.is_closed:
            self.env.close()


# --- worker processes ----------------------------------------------------------------------------
_WORKER: dict[str, Any] = {}


def _init_worker(payload: bytes, threads: int) -> None:
    torch.set_num_threads(threads)
    try:
        _WORKER["runner"] = EpisodeRunner(**cloudpickle.loads(payload))
    except Exception as exc:  # noqa: BLE001 - re-raised by the first task, with its own message
        _WORKER["error"] = exc


def _run_in_worker(seed: int, record_frames: bool, record_obs: bool) -> EpisodeRecord:
    if "error" in _WORKER:
        raise _WORKER["error"]
    return _WORKER["runner"].run(seed, record_frames=record_frames, record_obs=record_obs)


# --- the evaluation ------------------------------------------------------------------------------
def _rollouts(
    spec: dict[str, Any], seeds: list[int], num_envs: int, record_video: int, progress: bool, desc: str
) -> tuple[list[EpisodeRecord], EpisodeRunner | None]:
    """All episodes in seed order, and the serial runner (still open) if there was one.

    A tqdm bar shows the running success rate.
    """
    runner = None
    records: list[EpisodeRecord | None] = [None] * len(seeds)
    n_success = n_done = 0
    with tqdm(total=len(seeds), desc=desc, disable=not progress, dynamic_ncols=True) as bar:

        def done(i: int, rec: EpisodeRecord) -> None:
            nonlocal n_success, n_done
            records[i] = rec
            n_success += rec.success
            n_done += 1
            bar.update(1)
            bar.set_postfix(success=f"{n_success}/{n_done} ({100.0 * n_success / n_done:.0f}%)")

        if num_envs == 1:
            runner = EpisodeRunner(**spec)
            try:
                for i, s in enumerate(seeds):
                    done(i, runner.run(s, record_frames=i < record_video, record_obs=i == 0))
            except BaseException:
                runner.close()
                raise
        else:
            payload = cloudpickle.dumps(spec)
            with ProcessPoolExecutor(
                max_workers=min(num_envs, len(seeds)),
                mp_context=mp.get_context("spawn"),
                initializer=_init_worker,
                initargs=(payload, 1),
            ) as pool:
                futures = {
                    pool.submit(_run_in_worker, s, i < record_video, i == 0): i for i, s in enumerate(seeds)
                }
                for fut in as_completed(futures):
                    done(futures[fut], fut.result())
    return [r for r in records if r is not None], runner


def evaluate(
    env_fn: Callable[[], EnvBase],
    policy: Policy | None = None,
    *,
    config: EvalConfig | None = None,
    seeds: Sequence[int] | None = None,
    policy_factory: Callable[[EnvBase], Policy] | None = None,
    max_steps: int | None = None,
    control_dt: float | None = None,
    batch_policy: bool | None = None,
    pcd_transforms: Sequence[str] = PCD_TRANSFORMS,
    desc: str = "eval",
) -> EvalResult:
    """Run one seeded episode per entry of ``seeds`` and measure latency (module docstring).

    ``env_fn`` builds one unbatched env (called once per process). Give the policy directly or as
    ``policy_factory(env)`` (e.g. an expert that reads its env's simulator). ``config`` holds the
    evaluation settings (`EvalConfig`; default ``EvalConfig()``): ``seeds`` defaults to its
    ``seeds``; ``success_mode`` None is ``"any"`` here (this runner knows no suite); ``num_envs > 1``
    plays episodes in that many spawned worker processes (one torch thread each), the env factory
    and the policy sent there with cloudpickle; ``threads`` fixes torch's thread count for the
    serial rollouts and the latency measurement (None keeps the current count; it is recorded);
    the first ``video_episodes`` episodes keep their frames, from ``pixels`` or a render of
    ``video_camera`` (``plots`` is the caller's: `colaflow.eval.recipe.write_artifacts`).
    """
    cfg = config if config is not None else EvalConfig()
    seeds = [int(s) for s in (cfg.seeds if seeds is None else seeds)]
    if not seeds:
        raise ValueError("no episodes to run: pass at least one seed (episodes=0 is not an evaluation)")
    success_mode = cfg.success_mode or "any"
    t_start = time.perf_counter()
    spec = {
        "env_fn": env_fn,
        "policy": policy,
        "policy_factory": policy_factory,
        "success_mode": success_mode,
        "max_steps": max_steps,
        "control_dt": control_dt,
        "batch_policy": batch_policy,
        "video_camera": cfg.video_camera,
        "video_size": cfg.video_size,
    }
    with fixed_threads(cfg.threads) as n_threads:
        episodes, local = _rollouts(spec, seeds, cfg.num_envs, cfg.video_episodes, cfg.progress, desc)
        if local is None:
            local = EpisodeRunner(**spec)  # latency is measured here, in this process, at batch 1
        try:
            first = episodes[0]
            latency = None
            if first.observations:
                latency = measure_latency(
                    local.target,
                    first.observations,
                    n=cfg.latency_calls,
                    warmup=cfg.latency_warmup,
                    threads=n_threads,
                )
            pcd = measure_env_transforms(
                local.env,
                first.actions,
                seed=first.seed,
                class_names=pcd_transforms,
                n=cfg.pcd_steps,
                warmup=cfg.latency_warmup,
                threads=n_threads,
            )
        finally:
            local.close()
    rollout = None
    if cfg.num_envs == 1:
        calls = [t for e in episodes for t in e.chunk_latency_ms][cfg.latency_warmup:]
        rollout = {**summarize_ms(calls), "warmup": cfg.latency_warmup} if calls else None
    for e in episodes:
        e.observations = None  # only needed for the latency measurement
    settings = {
        "num_envs": cfg.num_envs,
        "success_mode": success_mode,
        "control_dt": local.control_dt,
        "max_steps": local.max_steps,
        "threads": n_threads,
        "interop_threads": torch.get_num_interop_threads(),
        "latency_warmup": cfg.latency_warmup,
        "latency_calls": cfg.latency_calls,
        "latency_batch_size": 1,
        "policy_batched": local.batched,
        "latency_target": type(local.target).__name__,
        "action_low": local.action_low.tolist(),
        "action_high": local.action_high.tolist(),
        "seeds": seeds,
    }
    return EvalResult(
        episodes=episodes,
        latency=latency,
        pcd_latency=pcd,
        rollout_latency=rollout,
        eval_s=time.perf_counter() - t_start,
        settings=settings,
    )
