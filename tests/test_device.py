"""device=auto|cpu|cuda and mixed precision: the CPU path here; the GPU path where CUDA exists."""

from __future__ import annotations

import pytest
import torch
from conftest import TASK, TINY_COLAFLOW, train_tiny
from safetensors.torch import load_file

from colaflow import keys
from colaflow.device import OnDevice, place, resolve_device
from colaflow.training.setup import build_run
from colaflow.training.trainer import TrainConfig, fit

CUDA = torch.cuda.is_available()
needs_cuda = pytest.mark.skipif(not CUDA, reason="no CUDA GPU on this machine (torch.cuda.is_available() is False)")


def _method_and_windows(dataset):
    torch.manual_seed(0)
    run = build_run(TINY_COLAFLOW, dataset, n_obs_steps=2)
    return run.method, run.train


def _fit(dataset, ckpt, device="cpu", amp=False):
    method, windows = _method_and_windows(dataset)
    place(resolve_device(device), method, windows)
    cfg = TrainConfig(steps={s: 3 for s in method.stages}, batch_size=4, seed=0, amp=amp)
    run_cfg = {"task": TASK, "method": TINY_COLAFLOW, "seed": 0, "env": {"n_obs_steps": 2}}
    summary = fit(method, windows, cfg, ckpt, run_cfg, {}, progress=False)
    return method, windows, summary


def test_resolve_device():
    assert resolve_device("cpu") == torch.device("cpu") and resolve_device(None) == torch.device("cpu")
    assert resolve_device("auto") == torch.device("cuda" if CUDA else "cpu")
    with pytest.raises(ValueError, match="not one of auto, cpu, cuda"):
        resolve_device("gpu")
    if not CUDA:
        with pytest.raises(ValueError, match="torch sees no CUDA GPU here; use device=auto or device=cpu"):
            resolve_device("cuda")


def test_cpu_placement_moves_nothing(tiny_dataset):
    method, windows = _method_and_windows(tiny_dataset)
    before = (windows.frames, windows.obs_idx, next(method.parameters()))
    place(torch.device("cpu"), method, windows, None)
    assert windows.frames is before[0] and windows.obs_idx is before[1] and next(method.parameters()) is before[2]


def test_mixed_precision_changes_the_arithmetic_but_trains(tiny_dataset, tmp_path):
    _, _, full = _fit(tiny_dataset, tmp_path / "fp32")
    _, _, again = _fit(tiny_dataset, tmp_path / "fp32b")
    _, _, mixed = _fit(tiny_dataset, tmp_path / "bf16", amp=True)
    a, a2, b = (load_file(str(tmp_path / d / "model.safetensors")) for d in ("fp32", "fp32b", "bf16"))
    assert all(torch.equal(a[k], a2[k]) for k in a)  # the default path is deterministic ...
    assert any(not torch.equal(a[k], b[k]) for k in a)  # ... and bf16 autocast really ran
    losses = [k for k in full if not k.endswith("samples_per_s") and k not in ("train_cpu_s", "train_s")]  # timings vary
    assert losses and all(full[k] == again[k] for k in losses)
    assert all(torch.isfinite(v).all() for v in b.values())
    assert all(abs(mixed[k] - full[k]) < 0.5 * abs(full[k]) + 1e-3 for k in losses)  # close: bf16, not garbage


def test_on_device_writes_results_into_the_callers_tensordict():
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule

    inner = TensorDictModule(torch.nn.Linear(3, 2), in_keys=["x"], out_keys=["y"])
    td = TensorDict({"x": torch.ones(1, 3)}, batch_size=[1])
    out = OnDevice(inner, torch.device("cpu"))(td)
    assert out is td and torch.allclose(td["y"], inner.module(torch.ones(1, 3)))


@needs_cuda
def test_training_on_cuda_keeps_data_and_model_there(tiny_dataset, tmp_path):
    method, windows, summary = _fit(tiny_dataset, tmp_path / "cuda", device="cuda", amp=True)
    assert next(method.parameters()).is_cuda and windows.frames.get(keys.ACTION).is_cuda
    assert all(v == v for v in summary.values())  # no NaN
    w = load_file(str(tmp_path / "cuda" / "model.safetensors"))  # checkpoints hold CPU tensors
    assert all(t.device.type == "cpu" for t in w.values())


@needs_cuda
def test_cuda_policy_drives_a_cpu_env_and_latency_is_synchronised(tiny_dataset, tmp_path):
    import envs
    from colaflow.api import load_policy, policy_env_kwargs
    from colaflow.eval.latency import measure_latency

    ckpt = train_tiny(tiny_dataset, tmp_path / "ckpt")
    env = envs.make_env(**policy_env_kwargs(ckpt))
    policy = load_policy(ckpt, env=env, device="cuda")
    td = env.rollout(10, policy)
    assert td.get(keys.ACTION).device.type == "cpu" and td.get(keys.ACTION).shape == (10, 4)
    obs = env.reset()
    lat = measure_latency(policy.chunk_policy, obs.unsqueeze(0), n=5, warmup=2)
    assert lat["device"].startswith("cuda") and lat["median_ms"] > 0
    env.close()


def test_results_from_before_the_device_key_still_match_a_cpu_run():
    from colaflow.eval.sweep import config_differences

    old = {"seed": 0, "train": {"steps": {"flow": 2}}}
    new = {"seed": 0, "device": "auto", "train": {"steps": {"flow": 2}, "amp": False}}
    assert config_differences(old, new) == ([] if not CUDA else ["device: '<unset>' -> 'auto'"])
    assert config_differences(old, {**new, "device": "cpu"}) == []
    assert config_differences(old, {**new, "train": {"steps": {"flow": 2}, "amp": True}}) == \
        ["train.amp: '<unset>' -> True"]
