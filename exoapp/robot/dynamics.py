"""Rigid-body dynamics M(q), C(q, q̇), g(q) of eq. (1) from pinocchio.

Joint 0 (the passive eccentric-shoulder joint) is part of the URDF, so that the viewer and the
simulator see the real kinematic chain, but the controller works on q ∈ R⁵: pinocchio's reduced
model locks joint 0 at its session setting (``RobotConfig.joint0_rad``). The simulator locks it at the
same angle, so both describe the same five-joint system.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from exoapp.errors import RobotModelError
from exoapp.robot.urdf import JOINT_NAMES, generate_urdf, validate_urdf

Vec = NDArray[np.float64]


def build_full_model(urdf_text: str) -> pin.Model:
    """The six-joint pinocchio model of a URDF string (fixed base at the frame)."""
    validate_urdf(urdf_text)
    try:
        return pin.buildModelFromXML(urdf_text)
    except (RuntimeError, ValueError) as e:  # pinocchio raises RuntimeError on bad URDF
        raise RobotModelError(f"pinocchio could not build the URDF: {e}") from None


class Dynamics:
    """M, C, g and inverse dynamics of the five active joints (joint 0 locked).

    All methods write into preallocated buffers and return views of them; copy a result if you
    need to keep it past the next call.
    """

    def __init__(self, urdf_text: str, joint0_rad: float = 0.0) -> None:
        self.urdf_text = urdf_text
        full = build_full_model(urdf_text)
        q_lock = pin.neutral(full)
        q_lock[full.getJointId("joint0") - 1] = joint0_rad
        self.model = pin.buildReducedModel(full, [full.getJointId("joint0")], q_lock)
        names = tuple(self.model.names[1:])
        if names != JOINT_NAMES[1:]:
            raise RobotModelError(f"reduced model has joints {names}, expected {JOINT_NAMES[1:]}")
        self.data = self.model.createData()
        self.nv = self.model.nv
        self._zero = np.zeros(self.nv)
        self._M = np.zeros((self.nv, self.nv))
        self._lower = np.tril_indices(self.nv, -1)
        # The C++ crba fills the upper triangle only; pinocchio's Python binding (3.x, 4.x) returns
        # the matrix symmetrized already. Ask once, on a pose with every coupling non-zero, and
        # skip the 3 µs of fancy indexing per tick where it does.
        q_probe = np.linspace(0.3, 1.1, self.nv)
        M_probe = pin.crba(self.model, self.data, q_probe)
        self._crba_full = bool(np.array_equal(M_probe, M_probe.T) and np.any(M_probe[self._lower]))

    @classmethod
    def for_segments(cls, upper_arm_m: float, forearm_m: float, joint0_rad: float = 0.0) -> Dynamics:
        return cls(generate_urdf(upper_arm_m, forearm_m), joint0_rad)

    def mass_matrix(self, q: Vec) -> Vec:
        """M(q), symmetric (filled from the upper triangle where crba leaves the lower one)."""
        M = pin.crba(self.model, self.data, q)
        if self._crba_full:
            return M  # the binding's own symmetrized copy: a new array, nothing to fill
        out = self._M
        out[:] = M
        out[self._lower] = M.T[self._lower]
        return out

    def coriolis_matrix(self, q: Vec, qd: Vec) -> Vec:
        """C(q, q̇) with Ṁ − 2C skew-symmetric (pinocchio's Christoffel form)."""
        return pin.computeCoriolisMatrix(self.model, self.data, q, qd)

    def gravity(self, q: Vec) -> Vec:
        """g(q)."""
        return pin.computeGeneralizedGravity(self.model, self.data, q)

    def rnea(self, q: Vec, qd: Vec, qdd: Vec) -> Vec:
        """Inverse dynamics M q̈ + C q̇ + g."""
        return pin.rnea(self.model, self.data, q, qd, qdd)

    def nle(self, q: Vec, qd: Vec) -> Vec:
        """C(q, q̇) q̇ + g(q)."""
        return pin.nonLinearEffects(self.model, self.data, q, qd)

    def forward_kinematics(self, q: Vec) -> list[pin.SE3]:
        """World placement of each joint frame (for the viewer)."""
        pin.forwardKinematics(self.model, self.data, q)
        return list(self.data.oMi[1:])
