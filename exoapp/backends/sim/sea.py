"""Series elastic actuators of joints 3-5 (eq. 2) and the simulator's true friction (eq. 38).

The motor side ``B θ̈ + K(θ − q) = u`` is linear, so over one step with u and q held (zero-order hold)
it is integrated *exactly* in closed form: no stiffness-driven step-size limit, and the average spring
torque over the step is what the link receives, which keeps the coupling energy-consistent.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Vec = NDArray[np.float64]


class SeaBank:
    """Three SEAs stepped together. All arrays are joints 3..5."""

    def __init__(self, stiffness: Vec, inertia: Vec, tau_max: Vec, speed_max: Vec, dt_s: float) -> None:
        self.K = np.asarray(stiffness, dtype=float)
        self.B = np.asarray(inertia, dtype=float)
        self.tau_max = np.asarray(tau_max, dtype=float)
        self.speed_max = np.asarray(speed_max, dtype=float)
        self._neg_tau_max = -self.tau_max
        self._neg_speed_max = -self.speed_max
        self.theta = np.zeros(3)
        self.thetad = np.zeros(3)
        self.set_dt(dt_s)
        self._u = np.zeros(3)  # the saturated torque of the last step
        self.tau_avg = np.zeros(3)  # average spring torque over the last step (applied to the link)
        # step() writes each float through a memoryview of these arrays: an item store costs a
        # tenth of assigning a list to a slice. The arrays are never rebound, only written.
        self._views = (
            memoryview(self._u),
            memoryview(self.tau_avg),
            memoryview(self.theta),
            memoryview(self.thetad),
        )

    def set_dt(self, dt_s: float) -> None:
        self.dt = dt_s
        w = np.sqrt(self.K / self.B)
        self.w = w
        wt = w * dt_s
        self._c, self._s = np.cos(wt), np.sin(wt)
        self._mean_c = self._s / wt  # mean of cos(wt) over the step
        self._mean_s = (1.0 - self._c) / wt  # mean of sin(wt) over the step
        # Per-joint constants as Python floats for step(): three joints, so plain float arithmetic
        # (the same IEEE operations numpy does element-wise) beats a numpy call per operation.
        self._per_joint = list(
            zip(
                self.K.tolist(),
                w.tolist(),
                self._c.tolist(),
                self._s.tolist(),
                self._mean_c.tolist(),
                self._mean_s.tolist(),
                self.tau_max.tolist(),
                self._neg_tau_max.tolist(),
                self.speed_max.tolist(),
                self._neg_speed_max.tolist(),
                strict=True,
            )
        )

    def reset(self, q_sea: Vec) -> None:
        """Springs relaxed at the joints' positions, motors at rest."""
        self.theta[:] = q_sea
        self.thetad[:] = 0.0

    def step(self, u: Vec, q_sea: Vec) -> Vec:
        """Advance one step under motor torque u (saturated); returns the mean spring torque.

        With e = θ − θ_eq, θ_eq = q + u/K and ω = √(K/B), over the step h::

            e(h) = e₀ cos ωh + (θ̇₀/ω) sin ωh        θ̇(h) = −e₀ ω sin ωh + θ̇₀ cos ωh
            τ_avg = u + K (e₀ mean(cos) + (θ̇₀/ω) mean(sin))

        Computed per joint on floats (min/max keep NaN as np.minimum/np.maximum do).
        """
        uc, tau_avg, theta, thetad = self._views
        for i, ((K, w, c, s, mc, ms, tmax, ntmax, vmax, nvmax), u_in, qi, th, v0) in enumerate(
            zip(
                self._per_joint,
                u.tolist(),
                q_sea.tolist(),
                self.theta.tolist(),  # read whole before the loop writes the new state
                self.thetad.tolist(),
                strict=True,
            )
        ):
            ui = max(min(u_in, tmax), ntmax)  # NaN stays NaN (first argument)
            teq = qi + ui / K
            e0 = th - teq
            vw = v0 / w
            uc[i] = ui
            tau_avg[i] = ui + K * (e0 * mc + vw * ms)
            theta[i] = teq + (e0 * c + vw * s)
            thetad[i] = max(min(-e0 * w * s + v0 * c, vmax), nvmax)
        return self.tau_avg

    def spring_torque(self, q_sea: Vec, out: Vec | None = None) -> Vec:
        """τ_o = K(θ − q), what the potentiometers measure (into ``out`` if given)."""
        if out is None:
            return self.K * (self.theta - q_sea)
        np.subtract(self.theta, q_sea, out=out)
        out *= self.K
        return out


def friction_magnitude(v: Vec, a: Vec, b: Vec, c: Vec, d: Vec) -> Vec:
    """|τ_f| of eq. (38), first line: a + b·exp(−c|q̇|) + d|q̇| (Stribeck plus viscous)."""
    av = np.abs(v)
    return a + b * np.exp(-c * av) + d * av


def friction_polynomial(v: Vec, abar: Vec, bbar: Vec, cbar: Vec) -> Vec:
    """The low-speed model of eq. (38), second line, as a signed torque along q̇:
    (ā + b̄|q̇| + c̄ q̇²)·sgn(q̇) = Y(q̇) ζ."""
    av = np.abs(v)
    return (abar + bbar * av + cbar * av * av) * np.sign(v)
