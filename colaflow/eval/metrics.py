"""Trajectory smoothness of an executed episode (paper §IV-A, docs/evaluation.md).

Actions are first mapped to the task's normalised [-1, 1] space with the env's action bounds, so
scores are comparable across tasks and bounded:

- ``s_jerk = mean_t ||a_t - 3a_{t-1} + 3a_{t-2} - a_{t-3}||² / (64 d)``; a third difference of a
  signal in [-1, 1] is at most 8 per dimension, so ``s_jerk`` lies in [0, 1] (1 for a sequence
  alternating -1, +1).
- ``s_freq``: spectral energy above ``f_c = f_s / 10`` over all energy, of the mean-removed signal,
  summed over dimensions (the full two-sided DFT, ``|f| > f_c``); 0 for a constant signal.
- ``smoothness = 0.25 s_jerk + 0.75 s_freq`` (lower is smoother).

``jerk_phys`` is the paper's unnormalised mean squared jerk, ``mean_t ||Δ³a_t / Δt³||²``, in the
env's own action units per s³ (squared), reported beside the score.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

ALPHA_JERK = 0.25
BETA_FREQ = 0.75
CUTOFF_FRACTION = 0.1  # f_c = f_s / 10
MIN_STEPS = 4  # a third difference needs four actions


def normalize_actions(
    actions: np.ndarray, low: Sequence[float] | np.ndarray, high: Sequence[float] | np.ndarray
) -> np.ndarray:
    """Map actions ``[T, d]`` from the box ``[low, high]`` to [-1, 1] per dimension."""
    a = _as_actions(actions)
    lo = np.broadcast_to(np.asarray(low, dtype=np.float64), a.shape[-1:])
    hi = np.broadcast_to(np.asarray(high, dtype=np.float64), a.shape[-1:])
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        raise ValueError(
            "action bounds must be finite to normalise actions for the smoothness score; "
            f"got low={lo.tolist()}, high={hi.tolist()} (give the env a Bounded action spec)"
        )
    if (hi <= lo).any():
        raise ValueError(
            f"action bounds need high > low in every dimension; got low={lo.tolist()}, high={hi.tolist()}"
        )
    return 2.0 * (a - lo) / (hi - lo) - 1.0


def third_difference(actions: np.ndarray) -> np.ndarray:
    """``a_t - 3a_{t-1} + 3a_{t-2} - a_{t-3}`` for t = 3..T-1, shape ``[T-3, d]``."""
    return np.diff(_as_actions(actions), n=3, axis=0)


def jerk_score(normalized: np.ndarray) -> float:
    """``s_jerk`` of actions already in [-1, 1] (see module docstring)."""
    a = _as_actions(normalized)
    _check_length(a)
    j = third_difference(a)
    return float(np.mean(np.sum(j**2, axis=-1)) / (64.0 * a.shape[-1]))


def freq_score(normalized: np.ndarray, fs: float = 1.0) -> float:
    """``s_freq``: energy share above ``f_s / 10`` of the mean-removed signal (0 when constant).

    The cutoff is a fixed fraction of the sampling rate, so the value does not depend on ``fs``;
    ``fs`` only names the frequencies.
    """
    a = _as_actions(normalized)
    _check_length(a)
    x = a - a.mean(axis=0, keepdims=True)
    energy = np.abs(np.fft.fft(x, axis=0)) ** 2  # [T, d]
    freqs = np.abs(np.fft.fftfreq(a.shape[0], d=1.0 / fs))
    total = energy.sum()
    if total <= 1e-12 * a.shape[0] * a.shape[1]:
        return 0.0
    return float(energy[freqs > CUTOFF_FRACTION * fs].sum() / total)


def smoothness(
    actions: np.ndarray,
    low: Sequence[float] | np.ndarray,
    high: Sequence[float] | np.ndarray,
    fs: float,
) -> dict[str, float]:
    """Smoothness of one episode's executed actions ``[T, d]`` (env units) sampled at ``fs`` Hz.

    Returns ``smoothness``, ``s_jerk``, ``s_freq`` (normalised space) and ``jerk_phys`` (mean
    squared jerk in env units / s³, squared). Needs at least 4 actions.
    """
    if fs <= 0:
        raise ValueError(f"sampling rate fs must be positive (1 / control timestep), got {fs}")
    a = _as_actions(actions)
    _check_length(a)
    normalized = normalize_actions(a, low, high)
    s_jerk = jerk_score(normalized)
    s_freq = freq_score(normalized, fs)
    jerk_phys = float(np.mean(np.sum((third_difference(a) * fs**3) ** 2, axis=-1)))
    return {
        "smoothness": ALPHA_JERK * s_jerk + BETA_FREQ * s_freq,
        "s_jerk": s_jerk,
        "s_freq": s_freq,
        "jerk_phys": jerk_phys,
    }


def _as_actions(actions: np.ndarray) -> np.ndarray:
    a = np.asarray(actions, dtype=np.float64)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2:
        raise ValueError(f"actions must have shape [T, d] (time, action dims); got shape {tuple(a.shape)}")
    if not np.isfinite(a).all():
        raise ValueError("actions contain NaN or inf; the policy produced non-finite actions")
    return a


def _check_length(a: np.ndarray) -> None:
    if a.shape[0] < MIN_STEPS:
        raise ValueError(
            f"smoothness needs at least {MIN_STEPS} actions (a third difference); got {a.shape[0]}"
        )
