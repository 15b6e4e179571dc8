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

``batch_episodes=K`` plays K seeded episodes in lockstep instead (`EpisodeRunner.run_batch`): K envs, each
seeded as in the serial path, and one policy call per step on the stacked batch. Each row's base noise comes
from streams seeded with its own episode's seed (`colaflow.runtime.row_noise`), the executors and the
``ActionClip`` stage keep their state and counts per row and reset a row at its episode start, and an
episode that ends early rides along (its last outputs fed back, never stepped) until the batch ends, so every
chunk call covers the whole batch and each episode matches its serial run up to the float rounding of batched
kernels. A policy that draws random numbers elsewhere (torch's global RNG, a generator it holds) is refused
at its first batched call, since its rows would share one stream.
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
from colaflow.runtime.action_clip import (
    clip_counts,
    clip_counts_per_row,
    held_actions,
    held_chunks,
    reset_clip_counts,
)
from colaflow.runtime.row_noise import row_noise
from colaflow.runtime.temporal_ensemble import TemporalEnsembleExecutor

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


def takes_batches(policy: Any) -> bool:
    """True for policies that play a batch of episodes at once: built on ``MultiStepActorWrapper`` or a
    ``TemporalEnsembleExecutor`` (each keeps its state per batch row)."""
    return needs_batch_dim(policy) or (
        isinstance(policy, torch.nn.Module) and any(isinstance(m, TemporalEnsembleExecutor) for m in policy.modules())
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


def _recorder(observations: list | None, live: list[bool] | None = None) -> Callable[[tuple], None] | None:
    """``on_call`` of the rollout's `CallTimer`: keeps a clone of each call's input TensorDict in
    ``observations``, at most ``MAX_RECORDED_OBS`` (None: record nothing). With ``live`` (a batch played in
    lockstep) it keeps row 0 alone, at batch 1, while ``live[0]`` (its episode has not ended)."""
    if observations is None:
        return None

    def record(args: tuple) -> None:
        if args and len(observations) < MAX_RECORDED_OBS and isinstance(args[0], TensorDictBase):
            if live is None:
                observations.append(args[0].detach().clone())
            elif live[0]:
                observations.append(args[0][:1].detach().clone())

    return record


def _rng_snapshot(policy: Any) -> list[tuple[torch.Generator, torch.Tensor]]:
    """Each of torch's global generators and of the generators ``policy``'s modules hold, with its state."""
    gens = [torch.default_generator]
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        gens += list(torch.cuda.default_generators)
    if isinstance(policy, torch.nn.Module):
        gens += [v for m in policy.modules() for v in vars(m).values() if isinstance(v, torch.Generator)]
    return [(g, g.get_state()) for g in gens]


def _rng_moved(snapshot: list[tuple[torch.Generator, torch.Tensor]]) -> bool:
    return any(not torch.equal(g.get_state(), state) for g, state in snapshot)


class EpisodeRunner:
    """One env and one policy in one process; plays seeded episodes (used serially and by workers).

    With ``batch_episodes=K`` it holds K envs and also plays up to K episodes in lockstep (`run_batch`).
    """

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
        batch_episodes: int = 1,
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
        if batch_episodes > 1 and not (takes_batches(self.policy) or batch_policy):
            raise ValueError(
                f"batch_episodes={batch_episodes} steps episodes in lockstep through one batched policy call, but "
                f"{type(self.policy).__name__} takes one unbatched episode (no chunk executor); use batch_episodes=1"
            )
        self.envs = [self.env] + [env_fn() for _ in range(batch_episodes - 1)]
        self.frame_sources = [self.frames] + [FrameSource(e, camera=video_camera, size=video_size)
                                              for e in self.envs[1:]]

    # --- one episode ------------------------------------------------------------------------
    def run(self, seed: int, *, record_frames: bool = False, record_obs: bool = False) -> EpisodeRecord:
        """Play the episode of ``seed`` to its end (done or ``max_steps``)."""
        seed = int(seed)
        seed_everything(seed, self.policy)
        reset_clip_counts(self.policy)
        held_before = held_chunks(self.policy)  # a temporal ensemble's count runs on over episodes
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
        held = held_chunks(self.policy)
        counts = (*(clip_counts(self.policy) or (None, None)), None if held is None else held - held_before,
                  held_actions(self.policy))
        return self._record(seed, actions, flags, nxt, times, counts, self.env, frames, observations)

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

    # --- K episodes in lockstep ---------------------------------------------------------------
    def run_batch(self, seeds: Sequence[int], *, record_frames: Sequence[bool] = (),
                  record_obs: bool = False) -> list[EpisodeRecord]:
        """Play the episodes of ``seeds`` (at most ``batch_episodes``) in lockstep, one policy call per step
        on the batch (module docstring); ``record_frames[i]`` keeps episode i's frames, ``record_obs`` the
        chunk-policy inputs of the first episode at batch 1. The records are those `run` gives per seed."""
        seeds = [int(s) for s in seeds]
        k = len(seeds)
        if not 1 <= k <= len(self.envs):
            raise ValueError(f"run_batch plays 1 to {len(self.envs)} episodes (batch_episodes), got {k}")
        envs, sources = self.envs[:k], self.frame_sources[:k]
        seed_everything(seeds[0], self.policy)  # a defined start; every row draws from its own streams below
        reset_clip_counts(self.policy)
        live = [True] * k
        call_times: list[float] = []
        times: list[list[float]] = [[] for _ in seeds]
        observations: list[TensorDictBase] | None = [] if record_obs else None
        actions: list[list[np.ndarray]] = [[] for _ in seeds]
        flags: list[list[bool]] = [[] for _ in seeds]
        last: list[Any] = [None] * k
        clips: list[tuple[int, ...] | None] = [None] * k
        for env, seed in zip(envs, seeds, strict=True):
            env.set_seed(seed)
        with torch.no_grad(), row_noise(seeds), CallTimer(self.target, device=self._device, times=call_times,
                                                          on_call=_recorder(observations, live)) as timer:
            tds = [env.reset() for env in envs]
            frames = [[src.frame(td)] if i < len(record_frames) and record_frames[i] else None
                      for i, (src, td) in enumerate(zip(sources, tds, strict=True))]
            for _ in range(self.max_steps):
                n_calls = len(call_times)
                out = self._act_batch(torch.stack(tds), timer)
                rows_clip = clip_counts_per_row(self.policy)
                for i in range(k):
                    if not live[i]:  # ended: ride along on its own outputs, never stepped
                        tds[i] = out[i].select(*tds[i].keys(include_nested=True, leaves_only=True))
                        tds[i].set(keys.IS_INIT, torch.zeros_like(tds[i].get(keys.IS_INIT)))
                        continue
                    times[i].extend(call_times[n_calls:])
                    td = envs[i].step(out[i])
                    nxt = td.get("next")
                    flags[i].append(self._success_flag(nxt))
                    actions[i].append(td.get(keys.ACTION).detach().cpu().numpy().reshape(-1))
                    if frames[i] is not None:
                        frames[i].append(sources[i].frame(nxt))
                    last[i] = nxt
                    tds[i] = step_mdp(td, keep_other=True)
                    if bool(nxt.get(keys.DONE).any()):
                        live[i] = False
                        if rows_clip is not None and len(rows_clip[0]) == k:
                            clips[i] = tuple(int(c[i]) for c in rows_clip)
                if not any(live):
                    break
            if rows_clip is not None and len(rows_clip[0]) == k:
                for i in range(k):
                    if live[i]:
                        clips[i] = tuple(int(c[i]) for c in rows_clip)
        return [
            self._record(seed, actions[i], flags[i], last[i], times[i], clips[i] or (None,) * 4, envs[i],
                         frames[i], observations if i == 0 else None)
            for i, seed in enumerate(seeds)
        ]

    def _act_batch(self, td: TensorDictBase, timer: CallTimer) -> TensorDictBase:
        """One policy call on the stacked batch; refuses a policy whose draws bypass the per-row streams."""
        before = _rng_snapshot(self.policy)
        out = timer.call(self.policy, td)
        if out is None:
            out = td
        if _rng_moved(before):
            raise RuntimeError(
                f"{type(self.policy).__name__} drew random numbers outside colaflow's base_noise (torch's global "
                "RNG or a generator it holds) in a batched call, so its episodes would not match their serial runs "
                "per seed; evaluate it with batch_episodes=1"
            )
        action = out.get(keys.ACTION, None)
        want = (td.batch_size[0], *self.action_shape)
        if action is None or tuple(action.shape) != want:
            got = None if action is None else tuple(action.shape)
            raise ValueError(f"the policy returned {keys.ACTION!r} of shape {got} for a batch of {want[0]} episodes; "
                             f"the env expects {want} (action spec {self.action_shape} per episode)")
        return out

    def _record(self, seed: int, actions: list[np.ndarray], flags: list[bool], nxt: TensorDictBase,
                times: list[float], counts: tuple[int | None, ...], env: EnvBase,
                frames: list[np.ndarray] | None, observations: list[TensorDictBase] | None) -> EpisodeRecord:
        """The record of one finished episode, as `run` writes it; ``counts``: the ActionClip's clipped and counted
        actions, held chunks and held actions of the episode (None: not counted)."""
        acts = np.stack(actions).astype(np.float32)
        placed = nxt.get(keys.OBJECTS_PLACED, None)
        score = None
        if len(acts) >= MIN_STEPS:
            score = smoothness(acts, self.action_low, self.action_high, fs=1.0 / self.control_dt)
        return EpisodeRecord(
            seed=seed,
            success=bool(success_from_flags(flags, self.success_mode)),
            steps=len(acts),
            actions=acts,
            chunk_latency_ms=times,
            smoothness=score,
            success_steps=[i + 1 for i, f in enumerate(flags) if f],
            objects_placed=None if placed is None else int(placed.reshape(-1)[0]),
            info=episode_info(env),
            frames=np.stack(frames) if frames is not None else None,
            observations=observations,
            clipped_actions=counts[0],
            counted_actions=counts[1],
            held_chunks=counts[2],
            held_actions=counts[3],
        )

    def _success_flag(self, nxt: TensorDictBase) -> bool:
        flag = nxt.get(keys.SUCCESS, None)
        if flag is None:
            raise KeyError(
                f"the env never reports {keys.SUCCESS!r}: its step output has keys {sorted(map(str, nxt.keys()))}. "
                "Add a success reader (envs.make_env does this) so episodes can be scored."
            )
        return bool(flag.any())

    def close(self) -> None:
        for frames, env in zip(self.frame_sources, self.envs, strict=True):
            frames.close()
            if not env.is_closed:
                env.close()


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


def _run_batch_in_worker(seeds: list[int], record_frames: list[bool], record_obs: bool) -> list[EpisodeRecord]:
    if "error" in _WORKER:
        raise _WORKER["error"]
    return _WORKER["runner"].run_batch(seeds, record_frames=record_frames, record_obs=record_obs)


# --- the evaluation ------------------------------------------------------------------------------
def _rollouts(
    spec: dict[str, Any], seeds: list[int], num_envs: int, record_video: int, progress: bool, desc: str,
    batch_episodes: int = 1,
) -> tuple[list[EpisodeRecord], EpisodeRunner | None]:
    """All episodes in seed order, and the serial runner (still open) if there was one.

    With ``batch_episodes=K > 1`` consecutive seeds are played K at a time in lockstep, serially or one
    batch per worker task. A tqdm bar shows the running success rate.
    """
    groups = [list(range(i, min(i + batch_episodes, len(seeds)))) for i in range(0, len(seeds), batch_episodes)]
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
                if batch_episodes == 1:
                    for i, s in enumerate(seeds):
                        done(i, runner.run(s, record_frames=i < record_video, record_obs=i == 0))
                else:
                    for group in groups:
                        recs = runner.run_batch([seeds[i] for i in group], record_frames=[i < record_video for i in group],
                                                record_obs=group[0] == 0)
                        for i, rec in zip(group, recs, strict=True):
                            done(i, rec)
            except BaseException:
                runner.close()
                raise
        elif batch_episodes > 1:
            with ProcessPoolExecutor(
                max_workers=min(num_envs, len(groups)),
                mp_context=mp.get_context("spawn"),
                initializer=_init_worker,
                initargs=(cloudpickle.dumps(spec), 1),
            ) as pool:
                futures = {
                    pool.submit(_run_batch_in_worker, [seeds[i] for i in g], [i < record_video for i in g], g[0] == 0): g
                    for g in groups
                }
                for fut in as_completed(futures):
                    for i, rec in zip(futures[fut], fut.result(), strict=True):
                        done(i, rec)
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
    and the policy sent there with cloudpickle; ``batch_episodes > 1`` plays that many consecutive seeds in
    lockstep through one batched policy call per step (module docstring), in each worker too; ``threads`` fixes torch's thread count for the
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
        "batch_episodes": cfg.batch_episodes,
    }
    with fixed_threads(cfg.threads) as n_threads:
        episodes, local = _rollouts(spec, seeds, cfg.num_envs, cfg.video_episodes, cfg.progress, desc,
                                    cfg.batch_episodes)
        if local is None:  # latency is measured here, in this process, at batch 1
            local = EpisodeRunner(**{**spec, "batch_episodes": 1})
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
    if cfg.num_envs == 1 and cfg.batch_episodes == 1:  # batched calls are not batch-1 times
        calls = [t for e in episodes for t in e.chunk_latency_ms][cfg.latency_warmup:]
        rollout = {**summarize_ms(calls), "warmup": cfg.latency_warmup} if calls else None
    for e in episodes:
        e.observations = None  # only needed for the latency measurement
    settings = {
        "num_envs": cfg.num_envs,
        "batch_episodes": cfg.batch_episodes,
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
