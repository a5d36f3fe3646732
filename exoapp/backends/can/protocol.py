"""The MIT-mode framing of the CubeMars AK80-64 (joints 3-5) and of the joint modules (joints 1-2).

Raw counts live only here; everything in and out is SI (rad, rad/s, N·m, °C).

Special frames (8 data bytes, sent to the motor's CAN id)::

    enter motor mode  FF FF FF FF FF FF FF FC
    exit motor mode   FF FF FF FF FF FF FF FD
    set zero          FF FF FF FF FF FF FF FE

Command, host -> motor (8 bytes, big-endian bit fields)::

    byte 0     1     2     3         4     5     6         7
         [ p 16 bits ] [ v 12 bits ][ kp 12 bits ][ kd 12 bits ][ t 12 bits ]
    p = position, v = velocity, kp/kd = gains, t = torque feed-forward

Reply, motor -> host (8 bytes)::

    byte 0   1     2     3     4         5      6        7
        [id] [ p 16 bits ] [ v 12 bits ][ t 12 bits ] [temp °C] [error code]

Each field is a float mapped linearly onto an unsigned integer over a range ``[lo, hi]``, as the
CubeMars manual's ``float_to_uint``/``uint_to_float`` do::

    n = int((x - lo) · (2^bits − 1) / (hi − lo))        x = n · (hi − lo) / (2^bits − 1) + lo

with x clipped to the range first (the integer conversion truncates, as the manual's C cast does).
The ranges are firmware settings, and public sources disagree, so they come from the config
(``can.ak80_64``, ``can.joint_module``); the defaults are the manual's table (±12.5 rad, ±8 rad/s,
±144 N·m, Kp 0-500, Kd 0-5). The motor's own law, which the emulator implements, is::

    τ = kp · (p_des − p) + kd · (v_des − v) + t_ff

The reply's torque field is the drive's torque estimate (from the q-axis current).

Error codes (CubeMars manual, MIT mode): 0 none, 1 over-temperature, 2 over-current,
3 over-voltage, 4 under-voltage, 5 encoder fault, 6 phase-current unbalance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

ENTER_MOTOR_MODE = bytes([0xFF] * 7 + [0xFC])
EXIT_MOTOR_MODE = bytes([0xFF] * 7 + [0xFD])
SET_ZERO = bytes([0xFF] * 7 + [0xFE])
SPECIAL = {ENTER_MOTOR_MODE: "enter", EXIT_MOTOR_MODE: "exit", SET_ZERO: "zero"}

ERROR_CODES = {
    0: "no error",
    1: "over-temperature",
    2: "over-current",
    3: "over-voltage",
    4: "under-voltage",
    5: "encoder fault",
    6: "phase-current unbalance (the hardware may be damaged)",
}


@dataclass(frozen=True)
class MitRanges:
    """The value ranges of one firmware's MIT-mode fields (SI units)."""

    p_max_rad: float = 12.5  # position ±
    v_max_rad_s: float = 8.0  # velocity ±
    t_max_Nm: float = 144.0  # torque ±
    kp_max: float = 500.0  # N·m/rad, Kp in [0, kp_max]
    kd_max: float = 5.0  # N·m·s/rad, Kd in [0, kd_max]

    def resolution(self) -> dict[str, float]:
        """One count of each field, in SI units."""
        return {
            "p_rad": 2 * self.p_max_rad / 65535,
            "v_rad_s": 2 * self.v_max_rad_s / 4095,
            "t_Nm": 2 * self.t_max_Nm / 4095,
            "kp": self.kp_max / 4095,
            "kd": self.kd_max / 4095,
        }


def float_to_uint(x: float, lo: float, hi: float, bits: int, nearest: bool = False) -> int:
    """The manual's float_to_uint: clip to [lo, hi], map linearly onto 0 .. 2^bits − 1, truncate
    (``nearest``: round to the nearest count instead, the host's choice: truncation biases every
    value by half a count, −0.035 N·m of torque on the AK80-64's range)."""
    if math.isnan(x):  # NaN never reaches a drive: callers check, this is the last line
        raise ValueError("NaN cannot be packed into a CAN frame")
    x = hi if x > hi else lo if x < lo else x
    top = (1 << bits) - 1
    n = int((x - lo) * top / (hi - lo) + (0.5 if nearest else 0.0))
    return top if n > top else n


def uint_to_float(n: int, lo: float, hi: float, bits: int) -> float:
    """The manual's uint_to_float."""
    return n * (hi - lo) / ((1 << bits) - 1) + lo


def pack_command(
    r: MitRanges, p: float, v: float, kp: float, kd: float, t: float, nearest: bool = False
) -> bytes:
    """An MIT-mode command frame's 8 data bytes."""
    pi = float_to_uint(p, -r.p_max_rad, r.p_max_rad, 16, nearest)
    vi = float_to_uint(v, -r.v_max_rad_s, r.v_max_rad_s, 12, nearest)
    kpi = float_to_uint(kp, 0.0, r.kp_max, 12, nearest)
    kdi = float_to_uint(kd, 0.0, r.kd_max, 12, nearest)
    ti = float_to_uint(t, -r.t_max_Nm, r.t_max_Nm, 12, nearest)
    return bytes(
        (
            pi >> 8,
            pi & 0xFF,
            vi >> 4,
            ((vi & 0xF) << 4) | (kpi >> 8),
            kpi & 0xFF,
            kdi >> 4,
            ((kdi & 0xF) << 4) | (ti >> 8),
            ti & 0xFF,
        )
    )


def unpack_command(r: MitRanges, d: bytes | bytearray) -> tuple[float, float, float, float, float]:
    """(p, v, kp, kd, t) from a command frame (the emulated drive's side)."""
    pi = (d[0] << 8) | d[1]
    vi = (d[2] << 4) | (d[3] >> 4)
    kpi = ((d[3] & 0xF) << 8) | d[4]
    kdi = (d[5] << 4) | (d[6] >> 4)
    ti = ((d[6] & 0xF) << 8) | d[7]
    return (
        uint_to_float(pi, -r.p_max_rad, r.p_max_rad, 16),
        uint_to_float(vi, -r.v_max_rad_s, r.v_max_rad_s, 12),
        uint_to_float(kpi, 0.0, r.kp_max, 12),
        uint_to_float(kdi, 0.0, r.kd_max, 12),
        uint_to_float(ti, -r.t_max_Nm, r.t_max_Nm, 12),
    )


def pack_reply(r: MitRanges, motor_id: int, p: float, v: float, t: float, temp_C: float, error: int) -> bytes:
    """A reply frame's 8 data bytes (the emulated drive's side)."""
    pi = float_to_uint(p, -r.p_max_rad, r.p_max_rad, 16)
    vi = float_to_uint(v, -r.v_max_rad_s, r.v_max_rad_s, 12)
    ti = float_to_uint(t, -r.t_max_Nm, r.t_max_Nm, 12)
    temp = max(0, min(255, round(temp_C)))
    return bytes(
        (
            motor_id & 0xFF,
            pi >> 8,
            pi & 0xFF,
            vi >> 4,
            ((vi & 0xF) << 4) | (ti >> 8),
            ti & 0xFF,
            temp,
            error & 0xFF,
        )
    )


@dataclass
class Reply:
    """A decoded reply; ``at_edge`` is True when a field sits on its range limit (saturated:
    the true value may lie beyond, so it is implausible as a measurement)."""

    motor_id: int = 0
    p_rad: float = 0.0
    v_rad_s: float = 0.0
    t_Nm: float = 0.0
    temp_C: float = 0.0
    error: int = 0
    at_edge: bool = False


def unpack_reply(r: MitRanges, d: bytes | bytearray, out: Reply) -> Reply:
    """Decode a reply frame into ``out`` (preallocated, updated in place)."""
    pi = (d[1] << 8) | d[2]
    vi = (d[3] << 4) | (d[4] >> 4)
    ti = ((d[4] & 0xF) << 8) | d[5]
    out.motor_id = d[0]
    out.p_rad = uint_to_float(pi, -r.p_max_rad, r.p_max_rad, 16)
    out.v_rad_s = uint_to_float(vi, -r.v_max_rad_s, r.v_max_rad_s, 12)
    out.t_Nm = uint_to_float(ti, -r.t_max_Nm, r.t_max_Nm, 12)
    out.temp_C = float(d[6])
    out.error = d[7]
    out.at_edge = pi in (0, 0xFFFF) or vi in (0, 0xFFF)
    return out
