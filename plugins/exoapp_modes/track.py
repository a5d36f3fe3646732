"""``track``: follow a predefined trajectory with the impedance controller (the paper's Figure 14).

The default is the tracking experiment of docs/control.md: a sinusoid on all five active joints,

    q_d,i(t) = q0,i + σ(t)·(c_i + A_i sin(2π t / T_i + φ_i) − q0,i),

blended in from the start pose q0 by a quintic ramp σ over ``ramp_s`` (zero velocity and
acceleration at t = 0), with q̇_d and q̈_d its exact derivatives, fed to eqs. (43)-(45) with s = 0.

Options (``--option key=value``; a number applies to every joint, a list gives joints 1-5):

* ``amplitude_deg`` (default 15, 15, 15, 20, 15), ``period_s`` (default 6), ``phase_deg`` (0);
* ``centre_deg`` (alias ``centre``; default: the start pose);
* ``ramp_s`` (default 1).

The trajectory must stay clear of the safety layer's virtual wall (5° inside the session range).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from exoapp.backends.base import Sensors
from exoapp.errors import ModeError
from exoapp.modes.base import Mode, ModeContext, Reference

DEFAULT_AMPLITUDE_DEG = (15.0, 15.0, 15.0, 20.0, 15.0)
DEFAULT_PERIOD_S = 6.0
DEFAULT_RAMP_S = 1.0
WALL_MARGIN_RAD = math.radians(5.0)
OPTIONS = ("amplitude_deg", "period_s", "phase_deg", "centre_deg", "centre", "ramp_s")


def _vector(name: str, value: Any, default: Any) -> np.ndarray:
    """A 5-vector from a number or a list of five numbers; ModeError otherwise."""
    v = default if value is None else value
    vals = [v] * 5 if isinstance(v, (int, float)) and not isinstance(v, bool) else v
    if not isinstance(vals, (list, tuple)) or len(vals) != 5:
        raise ModeError(f"track: option {name}: expected a number or 5 numbers, got {value!r}")
    if any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) for x in vals):
        raise ModeError(f"track: option {name}: expected finite numbers, got {value!r}")
    return np.array(vals, dtype=float)


def _quintic(u: float) -> tuple[float, float, float]:
    """σ(u) = 10u³ − 15u⁴ + 6u⁵ on [0, 1] with its first and second derivatives."""
    if u >= 1.0:
        return 1.0, 0.0, 0.0
    if u <= 0.0:
        return 0.0, 0.0, 0.0
    u2 = u * u
    return (
        u2 * u * (10.0 - 15.0 * u + 6.0 * u2),
        30.0 * u2 * (1.0 - 2.0 * u + u2),
        60.0 * u * (1.0 - 3.0 * u + 2.0 * u2),
    )


class TrackMode(Mode):
    name = "track"
    summary = "follow a predefined sinusoid on all five joints (trajectory-tracking experiment)"

    @classmethod
    def check_options(cls, options: dict[str, Any]) -> None:
        """Unknown keys are rejected up front; values that depend on the start pose (the range a
        sinusoid would cover) are checked in ``enter``."""
        unknown = sorted(set(options) - set(OPTIONS))
        if unknown:
            raise ModeError(
                f"track: unknown option(s) {', '.join(unknown)}", hint=f"known: {', '.join(OPTIONS)}"
            )

    def enter(self, ctx: ModeContext) -> None:
        o = dict(ctx.options)
        self.check_options(o)
        if "centre" in o and "centre_deg" in o:
            raise ModeError("track: give centre_deg or centre, not both")
        self.q0 = np.array(ctx.sensors.q, dtype=float)
        centre = o.get("centre_deg", o.get("centre"))
        self.c = self.q0.copy() if centre is None else np.radians(_vector("centre_deg", centre, None))
        self.A = np.radians(_vector("amplitude_deg", o.get("amplitude_deg"), list(DEFAULT_AMPLITUDE_DEG)))
        period = _vector("period_s", o.get("period_s"), DEFAULT_PERIOD_S)
        if np.any(period <= 0.0):
            raise ModeError(f"track: option period_s: must be positive, got {period.tolist()}")
        self.period = period
        self.w = 2.0 * math.pi / period
        self.phi = np.radians(_vector("phase_deg", o.get("phase_deg"), 0.0))
        ramp = o.get("ramp_s", DEFAULT_RAMP_S)
        if isinstance(ramp, bool) or not isinstance(ramp, (int, float)) or not 0.0 < ramp <= 60.0:
            raise ModeError(f"track: option ramp_s: expected a number in (0, 60] s, got {ramp!r}")
        self.ramp_s = float(ramp)
        lo = np.radians(ctx.cfg.robot.q_min_deg) + WALL_MARGIN_RAD
        hi = np.radians(ctx.cfg.robot.q_max_deg) - WALL_MARGIN_RAD
        for i in range(5):
            a, b = self.c[i] - abs(self.A[i]), self.c[i] + abs(self.A[i])
            if a < lo[i] or b > hi[i]:
                raise ModeError(
                    f"track: joint {i + 1} would move over [{math.degrees(a):.1f}, "
                    f"{math.degrees(b):.1f}] deg, outside [{math.degrees(lo[i]):.1f}, "
                    f"{math.degrees(hi[i]):.1f}] deg",
                    hint="lower amplitude_deg or move centre_deg nearer mid-range",
                )
        self.Aw = self.A * self.w
        self.Aw2 = self.A * self.w * self.w
        self._ph = np.zeros(5)
        self._s = np.zeros(5)
        self._c = np.zeros(5)
        self._D = np.zeros(5)
        self._Dd = np.zeros(5)
        self._Ddd = np.zeros(5)
        ctx.log_event(
            "mode.track",
            "sinusoid on all joints",
            amplitude_deg=np.degrees(self.A).round(3).tolist(),
            period_s=self.period.tolist(),
            centre_deg=np.degrees(self.c).round(3).tolist(),
        )

    def step(self, t: float, sensors: Sensors, ref: Reference) -> None:
        ph, s, c = self._ph, self._s, self._c
        np.multiply(self.w, t, out=ph)
        ph += self.phi
        np.sin(ph, out=s)
        np.cos(ph, out=c)
        D, Dd, Ddd = self._D, self._Dd, self._Ddd
        np.multiply(self.A, s, out=D)  # trajectory − centre
        np.multiply(self.Aw, c, out=Dd)
        np.multiply(self.Aw2, s, out=Ddd)
        np.negative(Ddd, out=Ddd)
        if t >= self.ramp_s:
            np.add(self.c, D, out=ref.q_d)
            ref.qd_d[:] = Dd
            ref.qdd_d[:] = Ddd
        else:
            # q_d = q0 + σ·(traj − q0): σ'' D + 2σ' D' + σ D'' for the acceleration.
            sig, dsig, ddsig = _quintic(t / self.ramp_s)
            dsig /= self.ramp_s
            ddsig /= self.ramp_s * self.ramp_s
            D += self.c
            D -= self.q0
            tmp = self._s  # sin(ph) is no longer needed
            np.multiply(D, ddsig, out=ref.qdd_d)
            np.multiply(Dd, 2.0 * dsig, out=tmp)
            ref.qdd_d += tmp
            np.multiply(Ddd, sig, out=tmp)
            ref.qdd_d += tmp
            np.multiply(D, dsig, out=ref.qd_d)
            np.multiply(Dd, sig, out=tmp)
            ref.qd_d += tmp
            np.multiply(D, sig, out=ref.q_d)
            ref.q_d += self.q0
        ref.q_r[:] = ref.q_d

    def exit(self) -> dict[str, Any]:
        return {
            "track": {
                "amplitude_deg": np.degrees(self.A).round(6).tolist(),
                "period_s": self.period.tolist(),
                "phase_deg": np.degrees(self.phi).round(6).tolist(),
                "centre_deg": np.degrees(self.c).round(6).tolist(),
                "ramp_s": self.ramp_s,
            }
        }
