"""The detector's input: sliding windows of L_s = 100 samples × N_c = 21 channels.

Channels, in this order (SI units, as recorded in signals.parquet)::

    q_1..q_5 (rad), qd_1..qd_5 (rad/s), theta_3..theta_5 (rad), thetad_3..thetad_5 (rad/s),
    tau_e_1..tau_e_5 (N·m)

**Sample rate.** The window is sampled at ``sample_rate_hz`` (default 200 Hz, the weights record
theirs): each sample is the mean of the ``ticks_per_sample = loop rate / sample rate`` control ticks
it covers (5 at 1 kHz). The block mean is the anti-alias filter (first null at 200 Hz, 0.15 % loss
at 6 Hz) and costs one add per channel per tick. 200 Hz puts a 4-8 Hz tremor at 25-50 samples per
period, far above Nyquist (16 Hz at 8 Hz), and the window spans 0.5 s: 2-4 tremor periods, and a
slow deviation shows in it as a sustained interaction torque (assisted modes) or its onset. The
span is kept under 1 s because a window's reconstruction error stays raised while any anomalous
sample is in it, and the score must be back to normal within 1 s of an event's end: at 100 Hz
(1 s) the diffusion detector needed close to the full second after the tremor (docs/detector.md).

**Normalisation.** x̃ = (x − μ) / σ per channel, with μ, σ over the training windows; both are
stored in the weights (tensors ``norm_mean`` and ``norm_std``) so a model can never be used with
another's statistics. σ is floored at ``STD_FLOOR`` of the channel's unit so a channel that never
moved in training (joint 3 on a planar task) does not turn sensor noise into huge values.

The same code builds windows offline (from signals.parquet, :func:`session_samples`) and live
(:class:`exoapp.detect.live.LiveDetector`), so a score computed from a recording equals the live one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

L_S = 100  # samples per window
N_C = 21  # channels
CHANNELS: tuple[str, ...] = (
    *(f"q_{i}" for i in range(1, 6)),
    *(f"qd_{i}" for i in range(1, 6)),
    *(f"theta_{i}" for i in range(3, 6)),
    *(f"thetad_{i}" for i in range(3, 6)),
    *(f"tau_e_{i}" for i in range(1, 6)),
)
TAU_E = slice(16, 21)  # the τ_e channels
STD_FLOOR = 1e-3  # rad, rad/s or N·m
DEFAULT_SAMPLE_RATE_HZ = 200.0

assert len(CHANNELS) == N_C


def ticks_per_sample(loop_rate_hz: float, sample_rate_hz: float) -> int:
    """Control ticks averaged into one window sample; the rates must divide exactly."""
    from exoapp.errors import ConfigError

    k = loop_rate_hz / sample_rate_hz
    n = round(k)
    if n < 1 or abs(k - n) > 1e-9:
        raise ConfigError(
            "detector.sample_rate_hz",
            f"{sample_rate_hz} Hz does not divide the loop rate {loop_rate_hz} Hz",
            hint="pick a divisor of the loop rate, e.g. 100 or 125 Hz at 1 kHz",
        )
    return n


def block_means(x: NDArray[np.float64], k: int) -> NDArray[np.float64]:
    """Means of consecutive blocks of ``k`` rows (a trailing partial block is dropped)."""
    n = (len(x) // k) * k
    return x[:n].reshape(-1, k, x.shape[1]).mean(axis=1)


def session_ticks(session: Path) -> dict[str, NDArray[np.float64]]:
    """The detector's 21 channels (N × 21, per tick), t, label_anomaly and tick of a session."""
    from exoapp.sessions.readers import signals_numpy

    d = signals_numpy(session, [*CHANNELS, "t", "tick", "label_anomaly", "safety_state"])
    x = np.stack([np.asarray(d[c], dtype=np.float64) for c in CHANNELS], axis=1)
    return {
        "x": x,
        "t": np.asarray(d["t"], dtype=np.float64),
        "tick": np.asarray(d["tick"], dtype=np.int64),
        "label": np.asarray(d["label_anomaly"], dtype=bool),
        "safety_state": np.asarray(d["safety_state"], dtype=np.int64),
    }


def session_samples(session: Path, k: int) -> NDArray[np.float64]:
    """A session's detector samples: block means of ``k`` ticks (M × 21), as LiveDetector.push makes."""
    return block_means(session_ticks(session)["x"], k)


def sliding(samples: NDArray[np.float64], stride: int = 1) -> NDArray[np.float64]:
    """All windows (W × L_S × N_C) of ``samples`` ending every ``stride`` samples (a view)."""
    if len(samples) < L_S:
        return np.empty((0, L_S, samples.shape[1]))
    v = np.lib.stride_tricks.sliding_window_view(samples, L_S, axis=0)  # (W, N_C, L_S)
    return v[::stride].transpose(0, 2, 1)


def fit_normalisation(windows: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-channel mean and std over every sample of ``windows`` (W × L × C); std floored."""
    flat = windows.reshape(-1, windows.shape[-1])
    mean = flat.mean(axis=0)
    std = np.maximum(flat.std(axis=0), STD_FLOOR)
    return mean, std
