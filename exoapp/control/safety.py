"""The safety layer: runs every tick, in every mode, on every backend, before any command leaves.

Checks (each a :class:`Flag`, recorded per tick in ``safety_flags`` and as an event on first raise):

* range of motion: a virtual wall (stiffness ``wall_K``) inside a soft margin of the session limits
  pushes back; beyond the limit plus ``rom_tolerance`` the robot stops;
* joint velocity above the limit: stop;
* torque saturation at Table 2 (or tighter): clamp, flagged;
* interaction torque above ``tau_e_max``: stop (the paper: "automatically cease operation in cases of
  excessive interaction force or torque");
* stale or non-finite sensors: stop;
* emergency stop (software command or backend hook): drives off at once, latched.

How a stop ends (docs/safety.md): the command blends over ``ramp_s`` into a *compliant hold*, gravity
compensation g(q) with joint damping and no stiffness. A stroke patient's arm strapped to a 7.8 kg
robot must not drop when the software stops, and a stiff hold would fight a spastic arm; so the robot
goes limp but weightless. At session end the hold's torque ramps to zero over ``release_s`` while the
damping lowers the arm slowly. Only an emergency stop cuts torque at once (the hardware button does
the same by cutting power).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from exoapp.backends.base import Command, DriveMode, Sensors
from exoapp.config import AppConfig
from exoapp.robot.dynamics import Dynamics

Vec = NDArray[np.float64]


class Flag(enum.IntFlag):
    ROM_SOFT = 1  # inside the soft margin: wall active
    ROM = 2  # beyond the limit + tolerance: stop
    VELOCITY = 4
    TORQUE_SAT = 8
    TAU_E = 16
    STALE = 32
    NONFINITE = 64
    ESTOP = 128
    STOP_REQUEST = 256  # operator stop, Ctrl-C, SIGTERM, end of session
    COLLISION = 512
    MODE_FAULT = 1024  # the mode or a worker failed
    BACKEND_FAULT = 2048


STOP_FLAGS = (Flag.ROM | Flag.VELOCITY | Flag.TAU_E | Flag.STALE | Flag.NONFINITE | Flag.STOP_REQUEST
              | Flag.COLLISION | Flag.MODE_FAULT | Flag.BACKEND_FAULT)


class State(enum.IntEnum):
    OK = 0
    CLAMPED = 1
    STOPPING = 2
    STOPPED = 3
    ESTOPPED = 4


@dataclass(frozen=True)
class SafetyLimits:
    q_min: Vec
    q_max: Vec
    qd_max: Vec
    tau_max: Vec
    tau_e_max: Vec  # N·m
    soft_margin: float = math.radians(5.0)  # rad, wall starts this far inside the limit
    wall_K: float = 60.0  # N·m/rad
    wall_D: float = 2.0  # N·m·s/rad, damping of the wall while inside it
    rom_tolerance: float = math.radians(3.0)  # rad beyond the limit before stopping
    stale_s: float = 0.01  # a sensor older than this stops the robot
    ramp_s: float = 0.25  # blend from the active command into the compliant hold
    hold_damping: float = 3.0  # N·m·s/rad, compliant hold
    release_s: float = 1.0  # hold torque ramps to zero over this at session end

    @classmethod
    def from_config(cls, cfg: AppConfig) -> SafetyLimits:
        r = cfg.robot
        return cls(q_min=np.radians(r.q_min_deg), q_max=np.radians(r.q_max_deg),
                   qd_max=np.asarray(r.qd_max_rad_s), tau_max=np.asarray(r.tau_max_Nm),
                   tau_e_max=np.array([15.0, 15.0, 10.0, 12.0, 6.0]))


class Safety:
    """Filters every command; call :meth:`apply` once per tick after the controller."""

    def __init__(self, limits: SafetyLimits, dyn: Dynamics, dt_s: float,
                 log_event: Callable[..., None]) -> None:
        self.lim = limits
        self.dyn = dyn
        self.dt = dt_s
        self.log_event = log_event
        self.state = State.OK
        self.flags = Flag(0)
        self.latched = Flag(0)  # flags raised since the start, for events
        self.stop_reason = ""
        self._alpha = 1.0  # weight of the active command while stopping
        self._release = 1.0
        self._releasing = False
        self._hold = np.zeros(5)
        self._wall = np.zeros(5)
        self.cmd = Command()

    # -------------------------------------------------------------- requests
    def request_stop(self, reason: str, flag: Flag = Flag.STOP_REQUEST) -> None:
        """Begin a safe stop (idempotent). Called from the tick or from another thread."""
        if self.state in (State.STOPPING, State.STOPPED, State.ESTOPPED):
            return
        self.flags |= flag
        self.stop_reason = reason
        self.state = State.STOPPING
        self._raise(flag, reason)

    def estop(self, reason: str = "emergency stop") -> None:
        if self.state == State.ESTOPPED:
            return
        self.state = State.ESTOPPED
        self.stop_reason = reason
        self._raise(Flag.ESTOP, reason)

    def release(self) -> None:
        """At session end: ramp the compliant hold's torque to zero."""
        self._releasing = True

    @property
    def done(self) -> bool:
        """Stopped and (if releasing) torque fully ramped down."""
        return self.state == State.ESTOPPED or (
            self.state == State.STOPPED and self._releasing and self._release <= 0.0)

    def _raise(self, flag: Flag, message: str, **extra: float) -> None:
        if not (self.latched & flag):
            self.latched |= flag
            self.log_event(f"safety.{flag.name.lower()}", message, **extra)

    # -------------------------------------------------------------- the tick
    def apply(self, t: float, s: Sensors, u: Vec) -> Command:
        """Check the sensors and the controller's u; return the command to send."""
        lim = self.lim
        cmd = self.cmd
        flags = Flag(0)
        if self.state == State.ESTOPPED:
            cmd.u[:] = 0.0
            cmd.mode = DriveMode.OFF
            self.flags = Flag.ESTOP
            return cmd
        q, qd = s.q, s.qd
        finite = bool(np.isfinite(q).all() and np.isfinite(qd).all() and np.isfinite(s.tau_e).all()
                      and np.isfinite(s.thetad).all() and np.isfinite(u).all())
        if not finite:
            flags |= Flag.NONFINITE
            self.request_stop("non-finite sensor value or command", Flag.NONFINITE)
        stale = max(float(s.age_q_s.max()), float(s.age_theta_s.max()), float(s.age_tau_e_s.max()))
        if stale > lim.stale_s:
            flags |= Flag.STALE
            self.request_stop(f"sensor data {stale * 1e3:.1f} ms old (limit {lim.stale_s * 1e3:.0f} ms)",
                              Flag.STALE)
        if s.faults:
            flags |= Flag.BACKEND_FAULT
            self.request_stop("backend fault: " + "; ".join(s.faults), Flag.BACKEND_FAULT)
        if finite:
            over = np.abs(qd) > lim.qd_max
            if over.any():
                j = int(np.argmax(over))
                flags |= Flag.VELOCITY
                self.request_stop(f"joint {j + 1} velocity {qd[j]:.2f} rad/s beyond "
                                  f"{lim.qd_max[j]:.2f}", Flag.VELOCITY)
            big = np.abs(s.tau_e) > lim.tau_e_max
            if big.any():
                j = int(np.argmax(big))
                flags |= Flag.TAU_E
                self.request_stop(f"interaction torque {s.tau_e[j]:.1f} N·m on joint {j + 1} beyond "
                                  f"{lim.tau_e_max[j]:.1f}", Flag.TAU_E)
            below = lim.q_min - q
            above = q - lim.q_max
            if (below > lim.rom_tolerance).any() or (above > lim.rom_tolerance).any():
                j = int(np.argmax(np.maximum(below, above)))
                flags |= Flag.ROM
                self.request_stop(f"joint {j + 1} at {math.degrees(q[j]):.1f} deg, beyond its range "
                                  f"[{math.degrees(lim.q_min[j]):.0f}, {math.degrees(lim.q_max[j]):.0f}]",
                                  Flag.ROM)
            # Virtual walls inside the soft margin.
            pen_lo = np.maximum(lim.q_min + lim.soft_margin - q, 0.0)
            pen_hi = np.maximum(q - (lim.q_max - lim.soft_margin), 0.0)
            wall = self._wall
            wall[:] = lim.wall_K * (pen_lo - pen_hi)
            inside = (pen_lo > 0) | (pen_hi > 0)
            wall -= np.where(inside & (np.sign(qd) == np.sign(pen_hi - pen_lo)), lim.wall_D * qd, 0.0)
            if inside.any():
                flags |= Flag.ROM_SOFT
        else:
            self._wall[:] = 0.0

        # Compliant hold: gravity compensation plus damping (joints 1-2 directly, SEA motors via θ̇).
        hold = self._hold
        if finite:
            hold[:] = self.dyn.gravity(q)
            hold[:2] -= lim.hold_damping * qd[:2]
            hold[2:] -= lim.hold_damping * qd[2:]
        else:
            hold[:] = 0.0

        if self.state in (State.OK, State.CLAMPED):
            out = u + self._wall
        elif self.state == State.STOPPING:
            self._alpha = max(0.0, self._alpha - self.dt / lim.ramp_s)
            out = self._alpha * (u + self._wall) + (1.0 - self._alpha) * hold
            if self._alpha <= 0.0:
                self.state = State.STOPPED
                self.log_event("safety.stopped", f"in compliant hold ({self.stop_reason})")
        else:
            if self._releasing:
                self._release = max(0.0, self._release - self.dt / lim.release_s)
            out = self._release * hold
        if not np.isfinite(out).all():
            out = np.zeros(5)
        sat = np.abs(out) > lim.tau_max
        if sat.any():
            flags |= Flag.TORQUE_SAT
            self._raise(Flag.TORQUE_SAT, "command saturated at the torque limit")
        np.clip(out, -lim.tau_max, lim.tau_max, out=cmd.u)
        if self.state == State.OK and flags & (Flag.TORQUE_SAT | Flag.ROM_SOFT):
            self.state = State.CLAMPED
        elif self.state == State.CLAMPED and not flags & (Flag.TORQUE_SAT | Flag.ROM_SOFT):
            self.state = State.OK
        if flags & Flag.ROM_SOFT:
            self._raise(Flag.ROM_SOFT, "range-of-motion soft margin reached")
        cmd.mode = DriveMode.TORQUE
        self.flags = flags | (self.flags & Flag.STOP_REQUEST)
        return cmd
