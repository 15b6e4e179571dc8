"""Inference latency as docs/evaluation.md defines it, and the point-cloud preprocessing time.

Latency = wall time (``time.perf_counter``) of one chunk-policy call, observation TensorDict in,
unnormalised ``action_chunk`` out, at batch 1, under ``torch.no_grad``, after warm-up calls that
are not counted, with a fixed torch thread count; reported as median and p95 in milliseconds.
It is measured in one process on observations recorded during a rollout, so parallel rollouts
never distort it, and env stepping and sensor rendering are excluded (paper §IV-B).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import Compose, EnvBase, TransformedEnv
from torchrl.envs.utils import step_mdp

DEFAULT_WARMUP = 10
PCD_TRANSFORMS: tuple[str, ...] = ("DepthToPointCloud", "FPSGroup")
"""Env transforms whose time is the point-cloud preprocessing figure (unprojection, crop, FPS, grouping)."""


def summarize_ms(times_ms: Sequence[float]) -> dict[str, float | int]:
    """Median, p95, mean and count of a list of times in milliseconds."""
    t = np.asarray(times_ms, dtype=np.float64)
    if t.size == 0:
        raise ValueError("no timed calls to summarise")
    return {
        "median_ms": float(np.median(t)),
        "p95_ms": float(np.percentile(t, 95)),
        "mean_ms": float(t.mean()),
        "n_calls": int(t.size),
    }


@contextlib.contextmanager
def fixed_threads(threads: int | None) -> Iterator[int]:
    """Run a block with ``torch.set_num_threads(threads)`` (None keeps the current count); yields the count."""
    before = torch.get_num_threads()
    if threads is not None:
        if threads < 1:
            raise ValueError(f"thread count must be >= 1, got {threads}")
        torch.set_num_threads(int(threads))
    try:
        yield torch.get_num_threads()
    finally:
        torch.set_num_threads(before)


def _sync(device: torch.device | None) -> None:
    if device is not None and device.type == "cuda":
        torch.cuda.synchronize(device)


def module_device(module: Any) -> torch.device | None:
    """Device of a module's first parameter or buffer (None for parameter-free callables)."""
    if isinstance(module, torch.nn.Module):
        for t in [*module.parameters(), *module.buffers()]:
            return t.device
    return None


def measure_latency(
    chunk_policy: Callable[[TensorDictBase], TensorDictBase],
    observations: TensorDictBase | Sequence[TensorDictBase],
    *,
    n: int = 50,
    warmup: int = DEFAULT_WARMUP,
    threads: int | None = None,
) -> dict[str, Any]:
    """Time ``n`` calls of ``chunk_policy`` on batch-1 observations after ``warmup`` untimed calls.

    ``observations`` (one TensorDict or a list, cycled) must have batch size ``[1]`` or ``[]``;
    each call gets a fresh clone, so a policy that writes into its input sees the same data.
    Returns ``median_ms``, ``p95_ms``, ``mean_ms``, ``n_calls``, ``warmup``, ``threads``,
    ``batch_size`` and ``device``.
    """
    obs_list = [observations] if isinstance(observations, TensorDictBase) else list(observations)
    if not obs_list:
        raise ValueError("measure_latency needs at least one recorded observation")
    if n < 1 or warmup < 0:
        raise ValueError(f"need n >= 1 timed calls and warmup >= 0, got n={n}, warmup={warmup}")
    for obs in obs_list:
        if obs.batch_size.numel() != 1:
            raise ValueError(
                f"latency is defined at batch 1; got an observation of batch size {tuple(obs.batch_size)}"
            )
    device = module_device(chunk_policy)
    if device is not None:
        obs_list = [obs.to(device) for obs in obs_list]
    timer = CallTimer(chunk_policy, device=device)
    with fixed_threads(threads) as n_threads, torch.no_grad():
        for i in range(warmup + n):
            timer.timed(chunk_policy, obs_list[i % len(obs_list)].clone())
    times = timer.times[warmup:]
    return {
        **summarize_ms(times),
        "warmup": warmup,
        "threads": n_threads,
        "batch_size": 1,
        "device": str(device or "cpu"),
    }


def env_transforms(env: EnvBase) -> list[Any]:
    """All transforms of a (possibly nested) TransformedEnv, outermost env last, Compose flattened."""
    found: list[Any] = []
    chain = []
    while isinstance(env, TransformedEnv):
        chain.append(env.transform)
        env = env.base_env
    stack = list(reversed(chain))
    while stack:
        t = stack.pop(0)
        if isinstance(t, Compose):
            stack = list(t.transforms) + stack
        else:
            found.append(t)
    return found


class CallTimer:
    """Wall time (``time.perf_counter``) of each call of some callables, in ms, appended to ``times``.

    The one timer of the evaluation: the latency loop (`measure_latency`), the rollouts' per-call
    times (``colaflow.eval.runner``) and the point-cloud preprocessing (`measure_env_transforms`).
    Inside ``with timer:`` every call of ``targets`` is timed where it happens: a method named
    ``method`` (e.g. a transform's ``_call``) is patched on each target instance, and without
    ``method`` a ``torch.nn.Module`` target is timed by forward pre/post hooks; `call` times the
    targets that nothing patches or hooks (a plain callable). With ``device`` on CUDA the clock waits
    for the device at both ends. ``on_call(args)`` sees each call's arguments just before its clock
    starts (the runner records the observations with it).
    """

    def __init__(
        self,
        targets: Any | Sequence[Any],
        *,
        method: str | None = None,
        device: torch.device | None = None,
        times: list[float] | None = None,
        on_call: Callable[[tuple], None] | None = None,
    ):
        self.targets = list(targets) if isinstance(targets, (list, tuple)) else [targets]
        self.method, self.device, self.on_call = method, device, on_call
        self.times: list[float] = [] if times is None else times
        self._hooks: list[Any] = []
        self._attached: list[Any] = []  # targets timed by a patch or hooks inside ``with``
        self._popped = 0
        self._t0 = 0.0

    def _begin(self, args: tuple) -> float:
        if self.on_call is not None:
            self.on_call(args)
        _sync(self.device)
        return time.perf_counter()

    def _end(self, t0: float) -> None:
        _sync(self.device)
        self.times.append((time.perf_counter() - t0) * 1e3)

    def _start(self, _module: Any, args: tuple) -> None:  # forward pre-hook
        self._t0 = self._begin(args)

    def _stop(self, *_: Any) -> None:  # forward hook
        self._end(self._t0)

    def timed(self, fn: Callable[..., Any], *args: Any) -> Any:
        """``fn(*args)``, timed."""
        t0 = self._begin(args)
        try:
            return fn(*args)
        finally:
            self._end(t0)

    def call(self, fn: Callable[..., Any], *args: Any) -> Any:
        """``fn(*args)``; timed here when ``fn`` is a target that no patch or hook times already."""
        if any(fn is t for t in self.targets) and not any(fn is t for t in self._attached):
            return self.timed(fn, *args)
        return fn(*args)

    def __enter__(self) -> CallTimer:
        for t in self.targets:
            if self.method is not None:
                orig = getattr(t, self.method)

                def timed(*args, _orig=orig):
                    return self.timed(_orig, *args)

                setattr(t, self.method, timed)
                self._attached.append(t)
            elif isinstance(t, torch.nn.Module):
                self._hooks += [t.register_forward_pre_hook(self._start), t.register_forward_hook(self._stop)]
                self._attached.append(t)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.method is not None:
            for t in self._attached:
                delattr(t, self.method)  # drop the instance attribute; the class method shows through again
        for h in self._hooks:
            h.remove()
        self._attached, self._hooks = [], []

    def pop_ms(self) -> float:
        """Time of the calls since the last ``pop_ms``, summed, in ms."""
        ms = sum(self.times[self._popped:])
        self._popped = len(self.times)
        return ms


def measure_env_transforms(
    env: EnvBase,
    actions: np.ndarray | torch.Tensor,
    *,
    seed: int,
    class_names: Sequence[str] = PCD_TRANSFORMS,
    n: int = 30,
    warmup: int = DEFAULT_WARMUP,
    threads: int | None = None,
) -> dict[str, Any] | None:
    """Per-step time of the env transforms named ``class_names`` (the point-cloud preprocessing).

    Resets ``env`` with ``seed`` and replays ``actions`` (e.g. an episode's executed actions,
    cycled) for ``warmup + n`` steps; a step's figure is the summed ``_call`` time of those
    transforms. Rendering the depth image is sensor acquisition and is not included. Returns None
    when the env has none of these transforms (a state-only env).
    """
    selected = [t for t in env_transforms(env) if type(t).__name__ in set(class_names)]
    if not selected:
        return None
    acts = torch.as_tensor(np.asarray(actions), dtype=env.action_spec.dtype).reshape(
        -1, *env.action_spec.shape
    )
    if acts.shape[0] == 0:
        raise ValueError("need at least one action to replay for the preprocessing timing")
    times: list[float] = []
    with fixed_threads(threads) as n_threads, torch.no_grad(), CallTimer(selected, method="_call") as timer:
        env.set_seed(seed)
        td = env.reset()
        timer.pop_ms()
        for i in range(warmup + n):
            td.set("action", acts[i % acts.shape[0]])
            td = env.step(td)
            ms = timer.pop_ms()
            if i >= warmup:
                times.append(ms)
            if bool(td.get(("next", "done")).any()):
                td = env.reset()
                timer.pop_ms()
            else:
                td = step_mdp(td)
    return {
        **summarize_ms(times),
        "warmup": warmup,
        "threads": n_threads,
        "transforms": sorted({type(t).__name__ for t in selected}),
    }
