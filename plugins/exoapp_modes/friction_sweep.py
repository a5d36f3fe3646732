"""``friction-sweep``: move joints 3-5 through constant-velocity sweeps for friction identification.

The robot must be empty (τ_e = 0; the ``no-patient`` scenario in simulation). Joints 1-2 hold their
start pose; each swept joint follows a smoothed triangle wave about its start pose at a series of
speeds (:class:`~exoapp.control.friction_calibration.SweepSettings`), driven by the session's
impedance controller, eqs. (3), (4), (45). ``exoapp calibrate friction`` runs this mode and fits
eq. (38) to what it recorded; the mode itself only moves the robot, so it works on any backend.

Options (``--option key=value``): ``speeds_deg_s`` (list), ``segment_s``, ``stroke_deg``,
``smooth_s``, ``settle_s``, ``tail_s``, ``joints`` (subset of [3, 4, 5]).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from exoapp.backends.base import Sensors
from exoapp.control.friction_calibration import SweepSettings, sweep_profile
from exoapp.errors import ExoappError, ModeError
from exoapp.modes.base import Mode, ModeContext, Reference

# The safety layer's virtual wall starts this far inside the session range; the sweep stays out of it.
WALL_MARGIN_RAD = math.radians(5.0)


class FrictionSweepMode(Mode):
    name = "friction-sweep"
    summary = "constant-velocity sweeps of joints 3-5 with no patient (friction identification)"

    @classmethod
    def check_options(cls, options: dict[str, Any]) -> None:
        try:
            SweepSettings.from_options(options)
        except ExoappError as e:
            raise ModeError(e.message, hint=e.hint) from None

    def enter(self, ctx: ModeContext) -> None:
        try:
            self.settings = SweepSettings.from_options(ctx.options)
        except ExoappError as e:
            raise ModeError(e.message, hint=e.hint) from None
        s = self.settings
        self.q0 = np.array(ctx.sensors.q, dtype=float)
        self.pos, self.vel, self.acc = sweep_profile(s, ctx.dt_s)
        self.dt = ctx.dt_s
        self.n = len(self.pos)
        self.mask = np.zeros(5)
        for j in s.joints:
            self.mask[j - 1] = 1.0
        peak = float(np.max(np.abs(self.pos)))
        lo = np.radians(ctx.cfg.robot.q_min_deg) + WALL_MARGIN_RAD
        hi = np.radians(ctx.cfg.robot.q_max_deg) - WALL_MARGIN_RAD
        for j in s.joints:
            q = self.q0[j - 1]
            if q - peak < lo[j - 1] or q + peak > hi[j - 1]:
                raise ModeError(
                    f"friction-sweep: joint {j} at {math.degrees(q):.1f} deg ± {math.degrees(peak):.1f} deg "
                    f"leaves [{math.degrees(lo[j - 1]):.1f}, {math.degrees(hi[j - 1]):.1f}] deg",
                    hint="start nearer mid-range (scenario no-patient) or lower stroke_deg",
                )
        ctx.log_event(
            "mode.sweep",
            f"friction sweep of joints {list(s.joints)}: {len(s.speeds_deg_s)} speeds, {s.duration_s:.1f} s",
            speeds_deg_s=list(s.speeds_deg_s),
        )

    def step(self, t: float, sensors: Sensors, ref: Reference) -> None:
        k = min(max(round(t / self.dt), 0), self.n - 1)
        m = self.mask
        np.multiply(m, self.pos[k], out=ref.q_d)
        ref.q_d += self.q0
        np.multiply(m, self.vel[k], out=ref.qd_d)
        np.multiply(m, self.acc[k], out=ref.qdd_d)
        ref.q_r[:] = ref.q_d

    def exit(self) -> dict[str, Any]:
        s = self.settings
        return {"sweep_speeds_deg_s": list(s.speeds_deg_s), "sweep_duration_s": s.duration_s}
