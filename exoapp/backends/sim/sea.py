"""Series elastic actuators of joints 3-5 (eq. 2) and the simulator's true friction (eq. 38).

The motor side ``B θ̈ + K(θ − q) = u`` is linear, so over one step with u and q held (zero-order hold)
it is integrated *exactly* in closed form: no stiffness-driven step-size limit, and the average spring
torque over the step is what the link receives, which keeps the coupling energy-consistent.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from exoapp.jit import njit

Vec = NDArray[np.float64]


@njit("void(f8[:], f8[:], f8[:, ::1], f8[::1], f8[::1], f8[::1], f8[::1])")
def _sea_step(u, q, const, uc, tau_avg, theta, thetad):
    """SeaBank.step's arithmetic per joint, in its order; const rows K, ω, cos ωh, sin ωh, mean
    cos, mean sin, torque limit, speed limit. The saturation compares rather than calls min/max,
    so a NaN passes through as it does through np.minimum."""
    for i in range(3):
        K, w, c, s = const[0, i], const[1, i], const[2, i], const[3, i]
        mc, ms, tmax, vmax = const[4, i], const[5, i], const[6, i], const[7, i]
        ui = u[i]
        if ui > tmax:
            ui = tmax
        elif ui < -tmax:
            ui = -tmax
        teq = q[i] + ui / K
        e0 = theta[i] - teq
        v0 = thetad[i]
        vw = v0 / w
        uc[i] = ui
        tau_avg[i] = ui + K * (e0 * mc + vw * ms)
        theta[i] = teq + (e0 * c + vw * s)
        v = -e0 * w * s + v0 * c
        if v > vmax:
            v = vmax
        elif v < -vmax:
            v = -vmax
        thetad[i] = v


class SeaBank:
    """Three SEAs stepped together. All arrays are joints 3..5."""

    def __init__(self, stiffness: Vec, inertia: Vec, tau_max: Vec, speed_max: Vec, dt_s: float) -> None:
        self.K = np.asarray(stiffness, dtype=float)
        self.B = np.asarray(inertia, dtype=float)
        self.tau_max = np.asarray(tau_max, dtype=float)
        self.speed_max = np.asarray(speed_max, dtype=float)
        self.theta = np.zeros(3)
        self.thetad = np.zeros(3)
        self.set_dt(dt_s)
        self._u = np.zeros(3)  # the saturated torque of the last step
        self.tau_avg = np.zeros(3)  # average spring torque over the last step (applied to the link)

    def set_dt(self, dt_s: float) -> None:
        self.dt = dt_s
        w = np.sqrt(self.K / self.B)
        self.w = w
        wt = w * dt_s
        self._c, self._s = np.cos(wt), np.sin(wt)
        self._mean_c = self._s / wt  # mean of cos(wt) over the step
        self._mean_s = (1.0 - self._c) / wt  # mean of sin(wt) over the step
        # The per-joint constants of step(), one row each, for the compiled kernel.
        self._const = np.ascontiguousarray(
            np.array([self.K, w, self._c, self._s, self._mean_c, self._mean_s, self.tau_max, self.speed_max])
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

        Compiled (:func:`_sea_step`); a NaN torque stays NaN through the saturation.
        """
        _sea_step(u, q_sea, self._const, self._u, self.tau_avg, self.theta, self.thetad)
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
