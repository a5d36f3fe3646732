"""The per-tick record: every signal of one control tick in one preallocated float64 vector.

The tick writes into named views of ``TickRecord.row`` (no allocation), then the whole row is copied
into the ring buffer in one assignment. The column names are those of ``signals.parquet``; all values
are SI (s, rad, rad/s, N·m). Booleans are stored as 0.0/1.0 and written to Parquet as bool.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from exoapp.backends.base import Sensors
    from exoapp.modes.base import Reference

# (group, width, first index): groups of width 5 are joints 1..5, width 3 are SEA joints 3..5.
GROUPS: tuple[tuple[str, int, int], ...] = (
    ("t", 1, 0),  # s, measured monotonic time of the tick (sim time in --fast)
    ("tick", 1, 0),  # index of the tick
    ("q", 5, 1),  # rad, joint positions (measured)
    ("qd", 5, 1),  # rad/s, joint velocities (measured)
    ("theta", 3, 3),  # rad, motor positions (measured)
    ("thetad", 3, 3),  # rad/s, motor velocities (measured)
    ("tau_s", 3, 3),  # N·m, spring torque from the potentiometers
    ("tau_j", 3, 3),  # N·m, joint torque sensors
    ("tau_e", 5, 1),  # N·m, interaction torque (measured)
    ("q_h", 5, 1),  # rad, healthy-side stream as received (left arm's own convention), NaN if none
    ("q_r", 5, 1),  # rad, reference from the mode (before refinement)
    ("q_d", 5, 1),  # rad, desired position (after refinement, interpolated)
    ("qd_d", 5, 1),  # rad/s, desired velocity
    ("z", 5, 1),  # rad/s, impedance vector, eq. (43)
    ("u", 5, 1),  # N·m, command leaving the controller (after safety)
    ("anomaly_score", 1, 0),  # -, latest anomaly score s
    ("w", 1, 0),  # -, impedance weighting w(s), eq. (40)
    ("late_s", 1, 0),  # s, wake-up lateness against the absolute deadline
    ("tick_s", 1, 0),  # s, time spent inside the tick (wall clock)
    ("ctrl_s", 1, 0),  # s, of which in the controller and the safety layer (dynamics included)
    ("overrun", 1, 0),  # bool, the tick was late by more than half a period
    ("safety_state", 1, 0),  # 0 ok, 1 clamped, 2 stopping, 3 stopped
    ("safety_flags", 1, 0),  # bitmask of exoapp.control.safety.Flag active this tick
    ("label_anomaly", 1, 0),  # bool, a scenario event is active (sim ground truth)
)

BOOL_COLUMNS = frozenset({"overrun", "label_anomaly"})
INT_COLUMNS = frozenset({"tick", "safety_state", "safety_flags"})


def _columns() -> tuple[tuple[str, ...], dict[str, slice]]:
    names: list[str] = []
    slices: dict[str, slice] = {}
    for group, width, first in GROUPS:
        start = len(names)
        names += [group] if width == 1 else [f"{group}_{first + i}" for i in range(width)]
        slices[group] = slice(start, len(names))
    return tuple(names), slices


COLUMNS, SLICES = _columns()
N_COLUMNS = len(COLUMNS)


class TickRecord:
    """Named views into one preallocated row; ``rec.q[:] = ...`` writes column q_1..q_5."""

    def __init__(self) -> None:
        self.row: NDArray[np.float64] = np.zeros(N_COLUMNS)
        v = {g: self.row[SLICES[g]] for g, _, _ in GROUPS}
        self.q, self.qd, self.theta, self.thetad = v["q"], v["qd"], v["theta"], v["thetad"]
        self.tau_s, self.tau_j, self.tau_e, self.q_h = v["tau_s"], v["tau_j"], v["tau_e"], v["q_h"]
        self.q_r, self.q_d, self.qd_d, self.z, self.u = v["q_r"], v["q_d"], v["qd_d"], v["z"], v["u"]
        self.q_h[:] = np.nan
        # The compiled copies (imported here: readers of the schema above need no compiler).
        from exoapp.runtime.record_kernels import copy_command, copy_sensors

        self._copy_sensors, self._copy_command = copy_sensors, copy_command

    def record_sensors(self, s: Sensors) -> None:
        """Copy what the tick saw (call before ``backend.write`` refreshes the sensors in place)."""
        self._copy_sensors(self.row, s.q, s.qd, s.theta, s.thetad, s.tau_s, s.tau_j, s.tau_e, s.q_h)

    def record_command(self, ref: Reference, z: NDArray[np.float64], u: NDArray[np.float64] | float) -> None:
        """Copy the reference, the impedance vector and the command that left (u: a 5-vector,
        or one value for all five)."""
        if isinstance(u, np.ndarray):
            self._copy_command(self.row, ref.q_r, ref.q_d, ref.qd_d, z, u)
        else:
            self.q_r[:] = ref.q_r
            self.q_d[:] = ref.q_d
            self.qd_d[:] = ref.qd_d
            self.z[:] = z
            self.u[:] = u

    def set(self, group: str, value: float) -> None:
        """Set a scalar column (t, tick, w, ...)."""
        self.row[SLICES[group].start] = value
