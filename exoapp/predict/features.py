"""The normalisation shared by the learned predictors: what the networks see and what they predict.

For a window with past samples q_{t-N_o} .. q_t (rad) the learned predictors work on

    v_k   = q_k - q_{k-1}                       past velocities (rad per sample), k = t-N_o+1 .. t
    o_k   = q_k - q_t                           past offsets from the newest sample
    r_j   = q_{t+j} - q_t - j·v_t               future residual from constant velocity, j = 1..N_p

so that a prediction is translation-invariant (the same motion at another pose gives the same
answer) and learns only what constant velocity misses. Each is divided by a global per-joint
(inputs) or per-step-and-joint (residual) standard deviation from the training windows and, with
``window_scale``, by the window's own amplitude

    s = max(RMS_k,j (v_kj / σ_v,j), s_min),

which makes the map amplitude-equivariant: a motion twice as large (same timing) gives a residual
twice as large. That is exact for any linear extrapolator and lets a model trained on brisk daily
reaches predict slow, smooth tasks (Table 6) with relative precision instead of absolute precision.
"""

from __future__ import annotations

import torch

S_MIN = 0.02  # floor of the window amplitude (in units of the training velocity std)


def past_features(
    past: torch.Tensor, v_std: torch.Tensor, o_std: torch.Tensor, window_scale: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, n_past, 5) rad -> GRU inputs (B, n_past - 1, 10) and the window scale s (B, 1, 1)."""
    v = (past[:, 1:] - past[:, :-1]) / v_std
    o = (past[:, 1:] - past[:, -1:]) / o_std
    if window_scale:
        s = v.pow(2).mean(dim=(1, 2), keepdim=True).sqrt().clamp_min(S_MIN)
    else:
        s = torch.ones(past.shape[0], 1, 1, dtype=past.dtype, device=past.device)
    return torch.cat([v / s, o / s], dim=-1), s


def base_prediction(past: torch.Tensor, horizon: int) -> torch.Tensor:
    """Constant velocity from the last difference: q_t + j·v_t, (B, horizon, 5)."""
    j = torch.arange(1, horizon + 1, dtype=past.dtype, device=past.device)[None, :, None]
    return past[:, -1:] + j * (past[:, -1:] - past[:, -2:-1])


def residual_target(
    past: torch.Tensor, future: torch.Tensor, r_std: torch.Tensor, s: torch.Tensor
) -> torch.Tensor:
    """Normalised residual of the future from constant velocity, (B, horizon, 5)."""
    return (future - base_prediction(past, future.shape[1])) / (r_std * s)


def from_residual(past: torch.Tensor, x: torch.Tensor, r_std: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`residual_target`: rad future from normalised residuals; ``x`` (B, S, H, 5)
    holds S samples per window (s is (B, 1, 1))."""
    base = base_prediction(past, x.shape[-2])[:, None]
    return base + x * (r_std * s[:, None])
