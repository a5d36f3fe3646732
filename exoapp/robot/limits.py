"""Joint-pair limits where this robot's links can meet (self-collision prevention).

Each limit is a half-plane in the space of two joints, ``a·q_i + b·q_j <= c`` (degrees), the
simplest shape that captures "this combination of joints brings two links together". The safety
layer treats it like a range limit: a virtual wall inside a soft margin, a stop beyond a tolerance.

The numbers are this model's geometry (urdf/exoskeleton.urdf.in), checked in the simulator; on the
real robot they must be measured at commissioning and entered as tighter values, never wider.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class PairLimit:
    name: str
    i: int  # joint index 0..4 (joint 1..5)
    j: int
    a: float
    b: float
    c_deg: float

    @property
    def normal(self) -> NDArray[np.float64]:
        """Unit normal of the half-plane in joint space (rad), pointing out of the allowed side."""
        n = np.zeros(5)
        n[self.i], n[self.j] = self.a, self.b
        return n / float(np.linalg.norm(n))

    def margin_rad(self, q: NDArray[np.float64]) -> float:
        """Distance inside the allowed half-plane (rad, negative beyond it)."""
        g = self.a * q[self.i] + self.b * q[self.j] - math.radians(self.c_deg)
        return -g / math.hypot(self.a, self.b)


PAIR_LIMITS: tuple[PairLimit, ...] = (
    # Adducted and extended together, the upper-arm shell swings into the back frame.
    PairLimit("upper arm into the frame", 0, 1, 1.0, -1.0, 45.0),
    # Full shoulder extension with a flexed elbow brings the forearm cuff into the frame's side.
    PairLimit("forearm into the frame", 1, 3, -1.0, 1.0, 130.0),
)
