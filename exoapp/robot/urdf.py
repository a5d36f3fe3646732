"""URDF generation from one template, for a patient's segment lengths.

Every link is a solid primitive (box or cylinder) of known mass, so its inertia is physically valid
by construction: PyBullet silently zeroes an inertia that violates the triangle inequality, and then
simulation and model disagree.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

from exoapp.config import TABLE2_TAU_MAX_NM, TABLE3_Q_MAX_DEG, TABLE3_Q_MIN_DEG
from exoapp.errors import RobotModelError

TEMPLATE = Path(__file__).resolve().parents[2] / "urdf" / "exoskeleton.urdf.in"
JOINT_NAMES = ("joint0", "joint1", "joint2", "joint3", "joint4", "joint5")
ACTIVE_JOINTS = JOINT_NAMES[1:]
LINK_NAMES = ("link0", "link1", "link2", "link3", "link4", "link5")
TOTAL_MASS_KG = 7.78  # Table 2, frame excluded
HARD_STOP_MARGIN_DEG = 10.0  # mechanical stops beyond Table 3's range


@dataclass(frozen=True)
class Body:
    name: str
    mass: float
    com: tuple[float, float, float]
    shape: str  # "box" (sx, sy, sz) or "cyl" (radius, length) along z
    size: tuple[float, ...]

    def inertia(self) -> tuple[float, float, float]:
        m = self.mass
        if self.shape == "box":
            sx, sy, sz = self.size
            return (m * (sy**2 + sz**2) / 12, m * (sx**2 + sz**2) / 12, m * (sx**2 + sy**2) / 12)
        r, length = self.size
        ixx = m * (3 * r**2 + length**2) / 12
        return (ixx, ixx, m * r**2 / 2)


def bodies(upper_arm_m: float, forearm_m: float) -> list[Body]:
    """The six moving links; masses add up to Table 2's 7.78 kg."""
    lu, lf = upper_arm_m, forearm_m
    return [
        Body("link0", 0.50, (0.0, 0.05, 0.0), "box", (0.06, 0.10, 0.06)),  # eccentric shoulder slider
        Body("link1", 1.60, (0.0, -0.03, 0.06), "box", (0.10, 0.08, 0.12)),  # joint-2 module
        Body("link2", 1.20, (0.0, -0.07, -0.05), "box", (0.08, 0.06, 0.12)),  # joint-3 SEA motor
        Body("link3", 2.00, (0.0, -0.06, -lu / 2), "cyl", (0.045, lu)),  # upper-arm shell, elbow motor
        Body("link4", 1.50, (0.0, -0.05, -0.06), "cyl", (0.05, 0.12)),  # elbow bracket, joint-5 motor
        Body("link5", 0.98, (0.0, 0.0, -lf / 2), "cyl", (0.07, lf)),  # forearm cuff ring and hand
    ]


def _joints(upper_arm_m: float) -> list[tuple[str, str, str, str, tuple[float, float, float]]]:
    """(name, parent, child, axis, origin) per joint."""
    return [
        ("joint0", "frame", "link0", "0 0 1", (0.0, 0.10, 0.0)),
        ("joint1", "link0", "link1", "1 0 0", (0.0, -0.10, 0.0)),
        ("joint2", "link1", "link2", "0 -1 0", (0.0, 0.0, 0.0)),
        ("joint3", "link2", "link3", "0 0 1", (0.0, 0.0, 0.0)),
        ("joint4", "link3", "link4", "0 -1 0", (0.0, 0.0, -upper_arm_m)),
        ("joint5", "link4", "link5", "0 0 1", (0.0, 0.0, 0.0)),
    ]


def _fmt(v: tuple[float, ...]) -> str:
    return " ".join(f"{x:.9g}" for x in v)


def generate_urdf(
    upper_arm_m: float,
    forearm_m: float,
    *,
    joint0_fixed_rad: float | None = None,
    links: list[Body] | None = None,
) -> str:
    """The URDF text for the given segment lengths (metres).

    ``joint0_fixed_rad`` turns the passive joint 0 into a fixed joint at that angle (the simulator
    locks it this way, exactly as the reduced pinocchio model does). ``links`` replaces the robot's
    bodies (the simulated patient's arm uses the same chain with anthropometric masses).
    """
    if not (0.22 <= upper_arm_m <= 0.42 and 0.18 <= forearm_m <= 0.58):
        raise RobotModelError(
            f"segment lengths {upper_arm_m} m / {forearm_m} m outside the robot's "
            "adjustment (upper arm 0.22-0.42 m, forearm 0.18-0.58 m)"
        )
    parts = []
    for b in links if links is not None else bodies(upper_arm_m, forearm_m):
        ixx, iyy, izz = b.inertia()
        if b.shape == "box":
            geom = f'<box size="{_fmt(b.size)}"/>'
        else:
            geom = f'<cylinder radius="{b.size[0]:.6g}" length="{b.size[1]:.6g}"/>'
        parts.append(
            f'  <link name="{b.name}">\n'
            f'    <inertial><origin xyz="{_fmt(b.com)}"/><mass value="{b.mass:.9g}"/>\n'
            f'      <inertia ixx="{ixx:.9g}" ixy="0" ixz="0" iyy="{iyy:.9g}" iyz="0" izz="{izz:.9g}"/>'
            f"</inertial>\n"
            f'    <visual><origin xyz="{_fmt(b.com)}"/><geometry>{geom}</geometry></visual>\n'
            f"  </link>"
        )
    # The URDF's limits are the mechanical hard stops, HARD_STOP_MARGIN_DEG beyond Table 3's motion
    # range: the software range (safety layer) acts first, the stops only if software fails.
    m = HARD_STOP_MARGIN_DEG
    lo = (-0.35, *(math.radians(x - m) for x in TABLE3_Q_MIN_DEG))
    hi = (0.35, *(math.radians(x + m) for x in TABLE3_Q_MAX_DEG))
    effort = (0.0, *TABLE2_TAU_MAX_NM)
    for i, (name, parent, child, axis, origin) in enumerate(_joints(upper_arm_m)):
        if i == 0 and joint0_fixed_rad is not None:
            parts.append(
                f'  <joint name="{name}" type="fixed">\n'
                f'    <parent link="{parent}"/><child link="{child}"/>\n'
                f'    <origin xyz="{_fmt(origin)}" rpy="0 0 {joint0_fixed_rad:.12g}"/>\n'
                f"  </joint>"
            )
            continue
        parts.append(
            f'  <joint name="{name}" type="revolute">\n'
            f'    <parent link="{parent}"/><child link="{child}"/>\n'
            f'    <origin xyz="{_fmt(origin)}" rpy="0 0 0"/><axis xyz="{axis}"/>\n'
            f'    <limit lower="{lo[i]:.9g}" upper="{hi[i]:.9g}" effort="{effort[i]:.9g}" velocity="8"/>\n'
            f'    <dynamics damping="0" friction="0"/>\n'
            f"  </joint>"
        )
    return TEMPLATE.read_text(encoding="utf-8").format(links="\n".join(parts))


def write_urdf(path: Path, upper_arm_m: float, forearm_m: float) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(generate_urdf(upper_arm_m, forearm_m), encoding="utf-8")
    return path


def validate_urdf(text: str, source: str = "URDF", expected: tuple[str, ...] = JOINT_NAMES) -> None:
    """Reject a URDF that is not XML or does not have this robot's six revolute joints."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise RobotModelError(
            f"{source}: malformed XML: {e}", hint="regenerate it with `exoapp robot urdf` or check the file"
        ) from None
    joints = [j for j in root.iter("joint") if j.get("type") != "fixed"]
    names = tuple(j.get("name") for j in joints)
    if names != expected:
        raise RobotModelError(
            f"{source}: expected the movable joints {', '.join(expected)}, found "
            f"{len(names)}: {', '.join(str(n) for n in names) or 'none'}",
            hint="this robot has passive joint 0 and active joints 1-5",
        )
