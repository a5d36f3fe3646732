"""Preemptive tuning of the reference (Algorithm 1, eqs. 20-23).

Given the predicted intention q̂_h⁽ᵗ⁾ with per-joint std σ̂⁽ᵗ⁾ over the horizon, the current joint
position q (which stands for q̂_h⁽⁰⁾) and the permissible range [q_min, q_max], for every joint i::

    q_r⁽⁰⁾ = Saturate(q̂_h⁽⁰⁾, q_min, q_max)
    δ_i⁽ᵗ⁾ = min(|q̂_hi⁽ᵗ⁻¹⁾ − q_min,i|, |q_max,i − q̂_hi⁽ᵗ⁻¹⁾|)                       (22)
    q_ri⁽ᵗ⁾ = q̂_hi⁽ᵗ⁾     if  σ̂²/(σ̂² + δ²) ≤ ε      (Cantelli's bound (21) on P(q ∉ Q_i))
              q_ri⁽ᵗ⁻¹⁾   otherwise                                                     (23)

Two readings of the paper, stated (docs/refinement.md):

* **Variance.** (21) prints σ̂/(σ̂ + δ²); Cantelli's inequality is P(X − μ ≥ δ) ≤ σ²/(σ² + δ²),
  with the variance, and only that form is dimensionally sound (σ̂ and δ are both in rad), so the
  bound uses σ̂².
* **A previous mean outside the range holds.** (22) takes |·|, which reads a q̂_hi⁽ᵗ⁻¹⁾ beyond a
  bound as if it were inside; there δ is taken as 0 (bound 1 > ε), so the reference holds. An
  accepted q̂_hi⁽ᵗ⁾ may itself lie beyond the range: as in the paper, the QP's constraints then
  hold the plan at the bound, so the arm goes to the bound instead of stopping short of it.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Vec = NDArray[np.float64]


def cantelli_bound(std: Vec, delta: Vec) -> Vec:
    """σ²/(σ² + δ²): Cantelli's upper bound on P(X ≥ μ + δ) for δ > 0 (1 where σ = δ = 0)."""
    var = np.square(std)
    den = var + np.square(delta)
    return np.divide(var, den, out=np.ones_like(var), where=den > 0.0)


def preemptive_tune(
    mean: Vec, std: Vec, q: Vec, q_min: Vec, q_max: Vec, eps: float
) -> tuple[Vec, NDArray[np.bool_]]:
    """Algorithm 1. ``mean``, ``std``: (N_p, 5) rad; ``q``: (5,) the current joint position.

    Returns ``q_r`` (N_p + 1, 5), with q_r[0] the saturated current position and q_r[t] the
    reference for prediction step t, and ``held`` (N_p, 5): True where step t kept q_r[t - 1].
    """
    mean = np.asarray(mean, dtype=float)
    std = np.asarray(std, dtype=float)
    if mean.shape != std.shape or mean.ndim != 2 or mean.shape[1] != 5:
        raise ValueError(f"preemptive tuning: mean {mean.shape} and std {std.shape} must both be (N_p, 5)")
    if not 0.0 < eps < 1.0:
        raise ValueError(f"preemptive tuning: eps must be in (0, 1), got {eps}")
    n_p = mean.shape[0]
    q_r = np.empty((n_p + 1, 5))
    held = np.zeros((n_p, 5), dtype=bool)
    q_r[0] = np.clip(q, q_min, q_max)
    prev = np.asarray(q, dtype=float)  # q̂_h⁽⁰⁾ = q
    for t in range(1, n_p + 1):
        cur = mean[t - 1]
        inside_prev = (prev >= q_min) & (prev <= q_max)
        delta = np.where(inside_prev, np.minimum(np.abs(prev - q_min), np.abs(q_max - prev)), 0.0)
        ok = cantelli_bound(std[t - 1], delta) <= eps
        q_r[t] = np.where(ok, cur, q_r[t - 1])
        held[t - 1] = ~ok
        prev = cur
    return q_r, held
