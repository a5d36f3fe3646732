"""Forward integration: the constant-velocity baseline of the paper (Table 5), with a std.

The velocity is the mean slope of the last ``fit_samples`` samples (a least-squares line, which is
less noisy than a single difference), and the prediction continues it:

    q̂(t + k·Δt) = q(t) + k·Δt·v̂,     σ̂_k = σ₀ + σ₁·k      (k = 1..N_p)

σ grows linearly with the step: the error of a constant-velocity guess grows with the unmodelled
acceleration. σ₀ and σ₁ are options, so a clinic can widen them for a noisier capture system;
docs/predictor.md gives the coverage of the defaults on the UE-ADL validation participants.
"""

from __future__ import annotations

import math

import numpy as np

from exoapp.predict.base import DEFAULT_HORIZON, DEFAULT_N_PAST, DEFAULT_RATE_HZ, Vec, check_past


class ForwardIntegration:
    name = "forward_integration"

    def __init__(
        self,
        *,
        rate_hz: float = DEFAULT_RATE_HZ,
        n_past: int = DEFAULT_N_PAST,
        horizon: int = DEFAULT_HORIZON,
        fit_samples: int = 3,
        std0_deg: float = 0.1,
        std_step_deg: float = 0.6,
    ) -> None:
        if not 2 <= fit_samples <= n_past:
            raise ValueError(f"forward integration: fit_samples must be in [2, {n_past}], got {fit_samples}")
        if rate_hz <= 0 or horizon < 1:
            raise ValueError("forward integration: rate_hz must be positive and horizon at least 1")
        if std0_deg < 0 or std_step_deg < 0 or std0_deg + std_step_deg <= 0:
            raise ValueError("forward integration: the std must be positive")
        self.rate_hz = float(rate_hz)
        self.n_past = int(n_past)
        self.horizon = int(horizon)
        self.fit_samples = int(fit_samples)
        dt = 1.0 / self.rate_hz
        # Least-squares slope weights over the last fit_samples (times centred on their mean).
        tt = np.arange(self.fit_samples) * dt
        tt -= tt.mean()
        self._slope_w = tt / float(tt @ tt)
        self._steps = (np.arange(1, self.horizon + 1) * dt)[:, None]
        k = np.arange(1, self.horizon + 1, dtype=float)
        self._std = np.repeat(np.radians(std0_deg + std_step_deg * k)[:, None], 5, axis=1)

    def velocity(self, past: Vec) -> Vec:
        """The least-squares slope (rad/s) of the last ``fit_samples`` samples, per joint."""
        return self._slope_w @ past[-self.fit_samples :]

    def predict(self, past: Vec) -> tuple[Vec, Vec]:
        a = check_past(past, self.n_past)
        mean = a[-1] + self._steps * self.velocity(a)
        return mean, self._std.copy()

    def __repr__(self) -> str:
        s0 = math.degrees(self._std[0, 0])
        return f"ForwardIntegration(rate_hz={self.rate_hz}, horizon={self.horizon}, std1={s0:.2f}deg)"
