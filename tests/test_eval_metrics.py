"""Smoothness score (docs/evaluation.md) on signals with known answers; latency helpers."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from colaflow.eval.latency import measure_latency, summarize_ms
from colaflow.eval.metrics import freq_score, jerk_score, normalize_actions, smoothness

FS = 80.0  # MetaWorld control rate (dt = 0.0125 s)
UNIT = (-np.ones(2), np.ones(2))


def test_constant_linear_and_quadratic_have_no_jerk():
    t = np.arange(100, dtype=np.float64)[:, None]
    for a in (np.full((100, 3), 0.3), 0.01 * t - 0.5, 1e-4 * t**2 - 0.5):
        a = np.broadcast_to(a, (100, 3))
        assert jerk_score(a) == pytest.approx(0.0, abs=1e-12)
    assert freq_score(np.full((100, 3), 0.3)) == 0.0  # constant signal: no energy at all
    s = smoothness(np.full((50, 2), 0.7), *UNIT, fs=FS)
    assert s == {"smoothness": 0.0, "s_jerk": 0.0, "s_freq": 0.0, "jerk_phys": 0.0}


def test_alternating_sequence_has_unit_jerk_and_all_energy_at_nyquist():
    a = np.where(np.arange(64) % 2 == 0, -1.0, 1.0)[:, None].repeat(3, axis=1)
    assert jerk_score(a) == pytest.approx(1.0)
    assert freq_score(a) == pytest.approx(1.0)
    s = smoothness(a, -np.ones(3), np.ones(3), fs=FS)
    assert s["smoothness"] == pytest.approx(1.0)
    # physical jerk: |Δ³a| = 8 per dim, divided by dt³
    assert s["jerk_phys"] == pytest.approx(3 * (8 * FS**3) ** 2)


def test_jerk_of_a_single_spike_counts_only_its_windows():
    a = np.zeros((20, 1))
    a[10] = 1.0  # third differences touching t=10: coefficients 1, -3, 3, -1
    expected = (1 + 9 + 9 + 1) / 17 / 64
    assert jerk_score(a) == pytest.approx(expected)


def test_slow_sine_has_no_high_frequency_energy_fast_sine_has_all():
    t = np.arange(400) / FS
    slow = np.sin(2 * np.pi * 2.0 * t)[:, None]  # 2 Hz << f_c = 8 Hz
    fast = np.sin(2 * np.pi * 30.0 * t)[:, None]  # 30 Hz > 8 Hz
    assert freq_score(slow, FS) < 1e-6
    assert freq_score(fast, FS) > 0.999
    mix = np.concatenate([slow, fast], axis=1)  # summed over dims: half the energy is above f_c
    assert freq_score(mix, FS) == pytest.approx(0.5, abs=1e-6)
    # an offset does not count (mean removed)
    assert freq_score(slow + 0.5, FS) < 1e-6


def test_score_does_not_depend_on_episode_length_for_a_stationary_signal():
    def sig(n):
        t = np.arange(n) / FS
        return np.stack([0.6 * np.sin(2 * np.pi * 1.0 * t), 0.2 * np.sin(2 * np.pi * 20.0 * t + 0.3)], axis=1)

    short, long = smoothness(sig(160), *UNIT, fs=FS), smoothness(sig(640), *UNIT, fs=FS)
    for k in ("smoothness", "s_jerk", "s_freq"):
        assert short[k] == pytest.approx(long[k], rel=2e-2), k


def test_normalisation_uses_the_action_bounds():
    a = np.array([[0.0, 10.0], [5.0, 20.0], [10.0, 30.0]])
    n = normalize_actions(a, [0.0, 10.0], [10.0, 30.0])
    np.testing.assert_allclose(n, [[-1, -1], [0, 0], [1, 1]])
    # scaling a trajectory together with its bounds leaves the score unchanged
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, size=(50, 2))
    s1 = smoothness(x, *UNIT, fs=FS)
    s2 = smoothness(3 * x + 1, [-2, -2], [4, 4], fs=FS)
    assert s1["smoothness"] == pytest.approx(s2["smoothness"])
    assert s2["jerk_phys"] == pytest.approx(9 * s1["jerk_phys"])


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="at least 4 actions"):
        smoothness(np.zeros((3, 2)), *UNIT, fs=FS)
    with pytest.raises(ValueError, match="finite"):
        smoothness(np.zeros((10, 2)), [-np.inf, -1], [np.inf, 1], fs=FS)
    with pytest.raises(ValueError, match=r"shape \[T, d\]"):
        smoothness(np.zeros((10, 2, 2)), *UNIT, fs=FS)
    with pytest.raises(ValueError, match="non-finite"):
        smoothness(np.full((10, 2), np.nan), *UNIT, fs=FS)
    with pytest.raises(ValueError, match="positive"):
        smoothness(np.zeros((10, 2)), *UNIT, fs=0.0)


def test_measure_latency_counts_calls_after_warmup_at_batch_one():
    calls = []

    def f(x):
        calls.append(torch.is_grad_enabled())
        return x * 2

    mod = TensorDictModule(f, in_keys=["x"], out_keys=["y"])
    obs = TensorDict({"x": torch.ones(1, 3)}, [1])
    out = measure_latency(mod, [obs, obs], n=7, warmup=3, threads=1)
    assert len(calls) == 10 and not any(calls)  # warm-up included in the calls, all under no_grad
    assert out["n_calls"] == 7 and out["warmup"] == 3 and out["threads"] == 1 and out["batch_size"] == 1
    assert 0 < out["median_ms"] <= out["p95_ms"]
    assert "y" not in obs.keys()  # each call gets a clone
    with pytest.raises(ValueError, match="batch 1"):
        measure_latency(mod, TensorDict({"x": torch.ones(4, 3)}, [4]), n=1)
    with pytest.raises(ValueError, match="no timed calls"):
        summarize_ms([])
