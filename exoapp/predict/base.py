"""The predictor interface that active mirroring consumes (eq. 19 of the paper).

    p̂₀, Σ̂_p = f_a(o)

``o`` is the healthy arm's recent history, ``p̂₀`` the predicted intention over the horizon and
``Σ̂_p = diag(σ̂)`` per step. Joints are independent (the paper's simplification), so a predictor
returns a (horizon, 5) mean and a (horizon, 5) standard deviation. Angles are in the robot's (right
arm's) convention, in rad: the mirroring mode maps the healthy arm's stream through the mirror
before it predicts, so a predictor never needs to know which arm it sees.

Any object with these attributes and this method (:class:`Predictor`) plugs into the mirroring
mode: forward integration, the diffusion model (exoapp.predict.diffusion) and the CNN-LSTM baseline.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

Vec = NDArray[np.float64]

N_JOINTS = 5
DEFAULT_RATE_HZ = 100.0  # the UE-ADL rate and the paper's prediction step
DEFAULT_N_PAST = 6  # N_o + 1 with N_o = 5
DEFAULT_HORIZON = 7  # N_p


@runtime_checkable
class Predictor(Protocol):
    """Predicts the next ``horizon`` samples from the last ``n_past`` ones."""

    name: str
    rate_hz: float  # sample rate of both the history and the prediction (Hz)
    n_past: int  # samples of history it needs, oldest first (N_o + 1)
    horizon: int  # N_p: prediction k is for t + k / rate_hz, k = 1..horizon

    def predict(self, past: Vec) -> tuple[Vec, Vec]:
        """``past``: (n_past, 5) rad, oldest first, the newest at time t. Returns (mean, std),
        each (horizon, 5) rad; std > 0. Must not keep references to ``past``."""
        ...


def check_past(past: Vec, n_past: int) -> Vec:
    """The history as a float64 (n_past, 5) array, or ValueError saying what is wrong with it."""
    a = np.asarray(past, dtype=np.float64)
    if a.shape != (n_past, N_JOINTS):
        raise ValueError(f"predictor history: expected shape ({n_past}, {N_JOINTS}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("predictor history holds NaN or inf")
    return a
