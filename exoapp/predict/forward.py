"""Forward integration: the constant-velocity baseline of the paper (Table 5), with a std.

The velocity is the mean slope of the last ``fit_samples`` samples (a least-squares line, which is
less noisy than a single difference), and the prediction continues it:

    q̂(t + k·Δt) = q(t) + k·Δt·v̂,     σ̂_k = σ₀ + σ₁·k + σ₂·k²      (k = 1..N_p)

σ grows with the step as the error of a constant-velocity guess does: linearly from the slope's lag
and noise, quadratically from the unmodelled acceleration (½·a·(kΔt)²). The defaults
(σ₀, σ₁, σ₂) = (0, 0.0165, 0.008)° are :func:`fit_std` on the UE-ADL train and test participants
(95 % of their errors inside ±2σ̂ at every step); on the validation participant the coverage is
91 % at every step (docs/predictor.md, ``exoapp eval predictor``). They are options, so a clinic can
refit them for a noisier capture system.
"""

from __future__ import annotations

import math

import numpy as np

from exoapp.predict.base import DEFAULT_HORIZON, DEFAULT_N_PAST, DEFAULT_RATE_HZ, Vec, check_past

# Fitted by fit_std on the UE-ADL train + test participants (95 % inside ±2σ), docs/predictor.md.
STD0_DEG = 0.0
STD_STEP_DEG = 0.0165
STD_STEP2_DEG = 0.008


class ForwardIntegration:
    name = "forward_integration"

    def __init__(
        self,
        *,
        rate_hz: float = DEFAULT_RATE_HZ,
        n_past: int = DEFAULT_N_PAST,
        horizon: int = DEFAULT_HORIZON,
        fit_samples: int = 3,
        std0_deg: float = STD0_DEG,
        std_step_deg: float = STD_STEP_DEG,
        std_step2_deg: float = STD_STEP2_DEG,
    ) -> None:
        if not 2 <= fit_samples <= n_past:
            raise ValueError(f"forward integration: fit_samples must be in [2, {n_past}], got {fit_samples}")
        if rate_hz <= 0 or horizon < 1:
            raise ValueError("forward integration: rate_hz must be positive and horizon at least 1")
        if min(std0_deg, std_step_deg, std_step2_deg) < 0 or std0_deg + std_step_deg + std_step2_deg <= 0:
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
        sigma_deg = std0_deg + std_step_deg * k + std_step2_deg * k**2
        self._std = np.repeat(np.radians(sigma_deg)[:, None], 5, axis=1)

    def velocity(self, past: Vec) -> Vec:
        """The least-squares slope (rad/s) of the last ``fit_samples`` samples, per joint."""
        return self._slope_w @ past[-self.fit_samples :]

    def predict(self, past: Vec) -> tuple[Vec, Vec]:
        a = check_past(past, self.n_past)
        mean = a[-1] + self._steps * self.velocity(a)
        return mean, self._std.copy()

    def predict_many(self, past: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`predict` for many histories (n, n_past, 5) at once (evaluation)."""
        a = np.asarray(past, dtype=np.float64)
        v = np.einsum("s,nsj->nj", self._slope_w, a[:, -self.fit_samples :])
        mean = a[:, -1:] + self._steps[None] * v[:, None]
        return mean, np.broadcast_to(self._std, mean.shape).copy()

    def __repr__(self) -> str:
        s0 = math.degrees(self._std[0, 0])
        return f"ForwardIntegration(rate_hz={self.rate_hz}, horizon={self.horizon}, std1={s0:.2f}deg)"


def fit_std(
    past: np.ndarray, future: np.ndarray, *, target: float = 0.95, **kwargs: float
) -> tuple[float, float, float]:
    """σ₀, σ₁, σ₂ (deg) of σ_k = σ₀ + σ₁·k + σ₂·k² through the per-step half-widths h_k that put
    ``target`` of the (window, joint) errors inside ±2σ_k on these windows: non-negative least
    squares on the relative misfit (σ_k - h_k) / h_k, k = 1..N_p.

    The defaults come from this fit on the UE-ADL train and test participants (docs/predictor.md).
    """
    from scipy.optimize import nnls

    fi = ForwardIntegration(**kwargs)  # type: ignore[arg-type]
    mean, _ = fi.predict_many(past)
    half = np.degrees(np.quantile(np.abs(future - mean), target, axis=(0, 2))) / 2.0
    k = np.arange(1, len(half) + 1, dtype=float)
    A = np.column_stack([np.ones_like(k), k, k**2]) / half[:, None]
    coef, _ = nnls(A, np.ones_like(k))
    return float(coef[0]), float(coef[1]), float(coef[2])
