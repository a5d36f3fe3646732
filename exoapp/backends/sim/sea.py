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
        self._u = np.zeros(3)
        self.tau_avg = np.zeros(3)  # average spring torque over the last step (applied to the link)

    def set_dt(self, dt_s: float) -> None:
        self.dt = dt_s
        w = np.sqrt(self.K / self.B)
        self.w = w
        wt = w * dt_s
        self._c, self._s = np.cos(wt), np.sin(wt)
        self._mean_c = self._s / wt  # mean of cos(wt) over the step
        self._mean_s = (1.0 - self._c) / wt  # mean of sin(wt) over the step

    def reset(self, q_sea: Vec) -> None:
        """Springs relaxed at the joints' positions, motors at rest."""
        self.theta[:] = q_sea
        self.thetad[:] = 0.0

    def step(self, u: Vec, q_sea: Vec) -> Vec:
        """Advance one step under motor torque u (saturated); returns the mean spring torque."""
        np.minimum(u, self.tau_max, out=self._u)  # np.clip costs 3x as much on 3-vectors
        np.maximum(self._u, self._neg_tau_max, out=self._u)
        theta_eq = q_sea + self._u / self.K
        e0 = self.theta - theta_eq
        v0 = self.thetad
        w = self.w
        self.tau_avg[:] = self._u + self.K * (e0 * self._mean_c + v0 / w * self._mean_s)
        e1 = e0 * self._c + v0 / w * self._s
        v1 = -e0 * w * self._s + v0 * self._c
        self.theta[:] = theta_eq + e1
        np.minimum(v1, self.speed_max, out=self.thetad)
        np.maximum(self.thetad, self._neg_speed_max, out=self.thetad)
        return self.tau_avg

    def spring_torque(self, q_sea: Vec) -> Vec:
        """τ_o = K(θ − q), what the potentiometers measure."""
        return self.K * (self.theta - q_sea)


def friction_magnitude(v: Vec, a: Vec, b: Vec, c: Vec, d: Vec) -> Vec:
    """|τ_f| of eq. (38), first line: a + b·exp(−c|q̇|) + d|q̇| (Stribeck plus viscous)."""
    av = np.abs(v)
    return a + b * np.exp(-c * av) + d * av


def friction_polynomial(v: Vec, abar: Vec, bbar: Vec, cbar: Vec) -> Vec:
    """The low-speed model of eq. (38), second line, as a signed torque along q̇:
    (ā + b̄|q̇| + c̄ q̇²)·sgn(q̇) = Y(q̇) ζ."""
    av = np.abs(v)
    return (abar + bbar * av + cbar * av * av) * np.sign(v)
