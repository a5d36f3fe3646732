"""The one interface between the control task and a robot: simulation, CAN hardware or CAN emulator.

The control task receives a :class:`Backend` and never asks which one it has. ``read()`` returns the
same preallocated :class:`Sensors` each tick, updated in place; every value carries its age, so a dead
device shows as a growing age instead of a silently repeated value.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

Vec = NDArray[np.float64]


def _z(n: int) -> Vec:
    return np.zeros(n)


@dataclass
class Sensors:
    """One snapshot of everything the robot measures (SI units). Joint arrays are joints 1..5,
    motor arrays are the SEA joints 3..5."""

    t_s: float = 0.0  # backend clock at the snapshot
    q: Vec = field(default_factory=lambda: _z(5))  # rad, joint encoders
    qd: Vec = field(default_factory=lambda: _z(5))  # rad/s, joint velocity estimates
    theta: Vec = field(default_factory=lambda: _z(3))  # rad, motor encoders (output side)
    thetad: Vec = field(default_factory=lambda: _z(3))  # rad/s
    tau_s: Vec = field(default_factory=lambda: _z(3))  # N·m, spring torque from the potentiometers
    tau_j: Vec = field(default_factory=lambda: _z(3))  # N·m, joint torque sensors (cable -> link)
    tau_e: Vec = field(default_factory=lambda: _z(5))  # N·m, interaction torque (cuff sensors)
    q_h: Vec = field(default_factory=lambda: np.full(5, np.nan))  # rad, healthy-side stream
    # Ages (s) since each value was last measured: joint devices 1..5, motors 3..5, the stream.
    age_q_s: Vec = field(default_factory=lambda: _z(5))
    age_theta_s: Vec = field(default_factory=lambda: _z(3))
    age_tau_e_s: Vec = field(default_factory=lambda: _z(5))
    age_q_h_s: float = float("inf")
    faults: list[str] = field(default_factory=list)  # device faults reported by the backend
    estop: bool = False  # the hardware emergency-stop input (button, drive's own stop), latched


class DriveMode(enum.IntEnum):
    """What the drives do with a command."""

    TORQUE = 0  # apply u
    DAMPING = 1  # drives' own safe damping, u ignored (used while stopping)
    OFF = 2  # zero torque, drives disabled


@dataclass
class Command:
    """u ∈ R⁵: joint torque for the direct-drive joints 1-2, motor torque for SEA joints 3-5 (N·m)."""

    u: Vec = field(default_factory=lambda: _z(5))
    mode: DriveMode = DriveMode.TORQUE


@runtime_checkable
class Backend(Protocol):
    """A robot the control task can drive at a fixed rate."""

    name: str
    dt_s: float  # the control period this backend was opened for

    def enable(self) -> None:
        """Energise the drives (after the operator's confirmation on hardware)."""

    def disable(self) -> None:
        """Zero torque and de-energise the drives."""

    def estop(self) -> None:
        """Emergency stop: drives off at once, latched until the backend is reopened."""

    def read(self) -> Sensors:
        """The latest measurements; the same object every call, updated in place."""

    def write(self, cmd: Command) -> None:
        """Send this tick's command (for the simulation: apply it and advance one period)."""

    def truth(self) -> dict[str, Any] | None:
        """Simulation ground truth for recording (label_anomaly, true friction, ...), else None."""

    def close(self) -> None:
        """Release the robot: disable, then free resources. Safe to call twice."""

    def __enter__(self) -> Backend: ...

    def __exit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None: ...
