"""``hold``: keep the robot at the pose it started in, with the impedance controller.

A thin use of the one controller: q_d is the start pose, q̇_d = q̈_d = 0, s = 0. The patient can push
the arm away compliantly (K_d, C_d) and it returns.
"""

from __future__ import annotations

import numpy as np

from exoapp.backends.base import Sensors
from exoapp.modes.base import Mode, ModeContext, Reference


class HoldMode(Mode):
    name = "hold"
    summary = "hold the start pose compliantly (impedance control to a fixed q_d)"

    def enter(self, ctx: ModeContext) -> None:
        self.q0 = np.array(ctx.sensors.q, dtype=float)

    def step(self, t: float, sensors: Sensors, ref: Reference) -> None:
        ref.q_r[:] = self.q0
        ref.q_d[:] = self.q0
        ref.qd_d[:] = 0.0
        ref.qdd_d[:] = 0.0
