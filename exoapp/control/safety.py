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
goes limp but weightless. At session end the release lowers the arm before the drives go off: the
hold's gravity compensation ramps down joint by joint (over ``release_s`` at the fastest) while the
damping stays, and rises again on a joint that sinks faster than ``release_speed_rad_s``, so the arm
sinks slowly to where gravity no longer pulls it; the drives go off when none is left and no joint has
sunk too fast for ``RELEASE_SETTLE_S`` (or after ``release_max_s`` and a last ramp with the damping on,
logged). Ramping the damping
down with the gravity compensation dropped the shoulder of an empty robot 75° at up to 2.3 rad/s.
Only an emergency stop cuts torque at once (the hardware button does the same by cutting power).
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
from exoapp.jit import njit, njit_helper
from exoapp.robot.dynamics import Dynamics
from exoapp.robot.limits import PAIR_LIMITS, PairLimit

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
    IMPLAUSIBLE = 4096  # a reading jumped further in one tick than the joint can move
    OVERRUN = 8192  # the control task missed its deadlines several ticks in a row


STOP_FLAGS = (
    Flag.ROM
    | Flag.VELOCITY
    | Flag.TAU_E
    | Flag.STALE
    | Flag.NONFINITE
    | Flag.STOP_REQUEST
    | Flag.COLLISION
    | Flag.IMPLAUSIBLE
    | Flag.MODE_FAULT
    | Flag.BACKEND_FAULT
    | Flag.OVERRUN
)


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
    jump: float = math.radians(3.0)  # rad in one tick: implausible
    frozen: float = math.radians(1.0)  # rad: position and integrated velocity apart over a window
    ramp_s: float = 0.25  # blend from the active command into the compliant hold
    hold_damping: float = 3.0  # N·m·s/rad, compliant hold
    release_s: float = 1.0  # the hold's gravity compensation ramps to zero over at least this at the end
    release_speed: float = 0.2  # rad/s: the release lowers the arm no faster than this
    release_max_s: float = 8.0  # a release not done by then ramps the rest out, damped (logged)
    pairs: tuple[PairLimit, ...] = PAIR_LIMITS

    @classmethod
    def from_config(cls, cfg: AppConfig) -> SafetyLimits:
        r, sc = cfg.robot, cfg.safety
        return cls(
            q_min=np.radians(r.q_min_deg),
            q_max=np.radians(r.q_max_deg),
            qd_max=np.asarray(r.qd_max_rad_s),
            tau_max=np.asarray(r.tau_max_Nm),
            tau_e_max=np.asarray(sc.tau_e_max_Nm),
            soft_margin=math.radians(sc.soft_margin_deg),
            wall_K=sc.wall_K_Nm_rad,
            wall_D=sc.wall_D_Nms_rad,
            rom_tolerance=math.radians(sc.rom_tolerance_deg),
            stale_s=sc.stale_s,
            jump=math.radians(sc.jump_deg),
            frozen=math.radians(sc.frozen_deg),
            ramp_s=sc.ramp_s,
            hold_damping=sc.hold_damping_Nms_rad,
            release_s=sc.release_s,
            release_speed=sc.release_speed_rad_s,
            release_max_s=sc.release_max_s,
        )


# What _screen found (its own bits, not Flag values).
_K_NONFINITE, _K_STALE, _K_JUMP, _K_VELOCITY, _K_TAU_E, _K_PAIR = 1, 2, 4, 8, 16, 32
_A = "f8[:]"  # the caller's vectors (any stride)
_V = "f8[::1]"  # the safety layer's own
RELEASE_SETTLE_S = 0.25  # s in which no joint sank too fast, before the drives go off at zero


@njit_helper
def _total(x):
    """Σx from the left, as the built-in sum() of a float list adds."""
    t = 0.0
    for v in x:
        t += v
    return t


@njit_helper
def _most_over(x, limit):
    """max(|x_i| − limit_i), with the built-in max()'s comparisons (the first value, then any
    greater one)."""
    over = abs(x[0]) - limit[0]
    for i in range(1, x.size):
        d = abs(x[i]) - limit[i]
        if d > over:  # noqa: PLR1730 (the comparison keeps Python's NaN rule)
            over = d
    return over


@njit(
    f"Tuple((i8, f8))({_A}, {_A}, {_A}, {_A}, {_A}, {_A}, {_A}, {_A}, {_V}, b1, f8, {_V}, {_V},"
    f" {_V}, {_V}, f8, {_V}, i8[:, ::1], f8[:, ::1], f8)"
)
def _screen(
    q,
    qd,
    tau_e,
    thetad,
    u,
    age_q,
    age_theta,
    age_tau_e,
    q_prev,
    have_prev,
    jump,
    qd_max,
    tau_e_max,
    soft_lo,
    soft_hi,
    stale_s,
    qd_int,
    pair_ij,
    pair_abcn,
    soft_margin,
):
    """Safety.apply's per-tick checks, compiled; returns the _K_ bits that fired and the least
    distance inside the soft range (0 if not finite). Each check is the built-in form it
    replaced, in its order: sums for finiteness (a NaN or inf anywhere makes one non-finite),
    ``max()``'s comparisons for the oldest age (it passes over a NaN that is not first, so the
    ages' sum catches one anywhere), and Σq̇ of the frozen-sensor window accumulates when finite.
    _K_PAIR: a joint pair's margin (pair_ij rows i, j; pair_abcn rows a, b, c (rad), √(a²+b²))
    is inside the soft margin, so Safety.apply's own loop builds that pair's wall.
    """
    bits = 0
    finite = math.isfinite(_total(q) + _total(qd) + _total(tau_e) + _total(thetad) + _total(u))
    if not finite:
        bits |= _K_NONFINITE
    oldest = age_q[0]
    total = 0.0
    for ages in (age_q, age_theta, age_tau_e):
        for x in ages:
            if x > oldest:  # noqa: PLR1730 (the comparison keeps Python's NaN rule)
                oldest = x
            total += x
    if oldest > stale_s or math.isnan(total):
        bits |= _K_STALE
    if not finite:
        return bits, 0.0
    if have_prev:
        d = 0.0
        for i in range(5):
            a = abs(q[i] - q_prev[i])
            if i == 0 or a > d:
                d = a
        if d > jump:
            bits |= _K_JUMP
    for i in range(5):
        qd_int[i] += qd[i]
    if _most_over(qd, qd_max) > 0.0:
        bits |= _K_VELOCITY
    if _most_over(tau_e, tau_e_max) > 0.0:
        bits |= _K_TAU_E
    dmin = q[0] - soft_lo[0]
    for i in range(1, 5):
        x = q[i] - soft_lo[i]
        if x < dmin:  # noqa: PLR1730 (the comparison keeps Python's NaN rule)
            dmin = x
    for i in range(5):
        x = soft_hi[i] - q[i]
        if x < dmin:  # noqa: PLR1730 (the comparison keeps Python's NaN rule)
            dmin = x
    for k in range(pair_ij.shape[0]):
        a, b, c, norm = pair_abcn[k, 0], pair_abcn[k, 1], pair_abcn[k, 2], pair_abcn[k, 3]
        if -(a * q[pair_ij[k, 0]] + b * q[pair_ij[k, 1]] - c) / norm < soft_margin:
            bits |= _K_PAIR
    return bits, dmin


@njit(f"b1({_A}, {_V}, b1, {_V}, {_V}, {_V})")
def _within_torque_limit(u, wall, add, out, tau_max, cmd_u):
    """With ``add``, out = u + wall first. Copy out to cmd_u and say True if no |out| is beyond
    tau_max; else leave cmd_u."""
    if add:
        for i in range(5):
            out[i] = u[i] + wall[i]
    if _most_over(out, tau_max) > 0.0:
        return False
    for i in range(5):
        cmd_u[i] = out[i]
    return True


class Safety:
    """Filters every command; call :meth:`apply` once per tick after the controller."""

    def __init__(
        self, limits: SafetyLimits, dyn: Dynamics, dt_s: float, log_event: Callable[..., None]
    ) -> None:
        self.lim = limits
        self.dyn = dyn
        self.dt = dt_s
        self.log_event = log_event
        self.state = State.OK
        self._flags = 0  # this tick's flags (int for speed; see ``flags``)
        self._stop_flags = 0  # the flag that started the stop, carried on every later tick
        self._latched = 0  # flags raised since the start: each is an event once
        self.stop_reason = ""
        self._alpha = 1.0  # weight of the active command while stopping
        self._qd_int = np.zeros(5)  # Σ q̇ over the frozen-sensor window
        self._frozen_ref = np.zeros(5)
        self._frozen_ref_ok = False
        self._frozen_k = 0
        self._release = np.ones(5)  # each joint's weight of the hold's gravity compensation
        self._releasing = False
        self._release_k = 0  # ticks since the release began
        self._calm_k = 0  # ticks in a row in which no joint sank faster than release_speed
        self._released = False  # the arm is down (or the release timed out): drives off
        self._forced = False  # release_max_s passed: the gravity compensation ramps out regardless
        self._g = np.zeros(5)
        self._hold = np.zeros(5)
        self._wall = np.zeros(5)
        self._wall_on = False
        self._out = np.zeros(5)
        self._dist = np.zeros(5)
        self._q_prev = np.zeros(5)
        self._have_prev = False
        self._soft_lo = limits.q_min + limits.soft_margin
        self._soft_hi = limits.q_max - limits.soft_margin
        # The per-joint limits as contiguous float arrays, for the compiled checks.
        self._qd_max = np.ascontiguousarray(limits.qd_max, dtype=float)
        self._tau_e_max = np.ascontiguousarray(limits.tau_e_max, dtype=float)
        self._tau_max = np.ascontiguousarray(limits.tau_max, dtype=float)
        self._soft_lo = np.ascontiguousarray(self._soft_lo, dtype=float)
        self._soft_hi = np.ascontiguousarray(self._soft_hi, dtype=float)
        self._tmp = np.zeros(5)  # scratch for the checks
        self._tmp2 = np.zeros(5)
        # margin_rad's constants per pair, so the tick computes it on plain floats (same operations)
        self._pairs = [
            (pl, pl.i, pl.j, pl.a, pl.b, math.radians(pl.c_deg), math.hypot(pl.a, pl.b))
            for pl in limits.pairs
        ]
        # ... and as arrays for _screen: rows (i, j) and (a, b, c, norm)
        self._pair_ij = np.array([p[1:3] for p in self._pairs], dtype=np.int64).reshape(-1, 2)
        self._pair_abcn = np.array([p[3:] for p in self._pairs], dtype=float).reshape(-1, 4)
        self.cmd = Command()

    # -------------------------------------------------------------- requests
    def request_stop(self, reason: str, flag: Flag = Flag.STOP_REQUEST) -> None:
        """Begin a safe stop (idempotent). Called from the tick or from another thread."""
        if self.state in (State.STOPPING, State.STOPPED, State.ESTOPPED):
            return
        self._stop_flags |= int(flag)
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
        """At session end: lower the arm in the compliant hold, then turn the drives off."""
        self._releasing = True

    @property
    def done(self) -> bool:
        """Stopped, the arm lowered and the drives off (or emergency-stopped)."""
        return self.state == State.ESTOPPED or (self.state == State.STOPPED and self._released)

    def _lower(self, qd: Vec, measured: bool) -> None:
        """One tick of the release. Each joint's weight r_i of the hold's gravity compensation
        falls at 1/release_s while that joint does not sink (move the way gravity pulls it)
        faster than release_speed against the hold's damping, and rises at that rate while it
        does; a joint held by its friction releases, a lifted one is not held up. The drives go
        off when every weight is zero and no joint has sunk too fast for RELEASE_SETTLE_S. After
        release_max_s (logged) the weights fall at 1/release_s regardless, the damping still on.
        Without a velocity to trust (stale or non-finite sensors, a device fault) they fall so from
        the start and the drives go off at zero, as before the release steered: nothing measured
        would show the arm sink."""
        lim = self.lim
        step = self.dt / lim.release_s
        self._release_k += 1
        if not self._forced and self._release_k * self.dt >= lim.release_max_s:
            self._forced = True
            self.log_event(
                "safety.release_timeout",
                f"the arm did not come down within {lim.release_max_s:g} s (gravity compensation "
                f"left on joints {', '.join(f'{x:.0%}' for x in self._release)}): ramping it out "
                f"over {lim.release_s:g} s",
            )
        r, g = self._release, self._g
        free = self._forced or not measured
        calm = True
        for i in range(5):
            sinking = 0.0 if free else (-qd[i] if g[i] > 0.0 else qd[i])
            if sinking > lim.release_speed:
                r[i] = min(1.0, r[i] + step)
                calm = False
            else:
                r[i] = max(0.0, r[i] - step)
        self._calm_k = self._calm_k + 1 if calm else 0
        if float(r.max()) <= 0.0 and (not measured or self._calm_k * self.dt >= RELEASE_SETTLE_S):
            self._released = True
            self.log_event("safety.released", "the arm is down: drives off")

    @property
    def flag_bits(self) -> int:
        """``flags`` as a plain int (for the per-tick record)."""
        return self._flags

    @property
    def flags(self) -> Flag:
        """The flags raised this tick (plus the stop request that started a stop)."""
        return Flag(self._flags)

    def _raise(self, flag: Flag, message: str, **extra: float) -> None:
        if not (self._latched & flag):
            self._latched |= int(flag)
            self.log_event(f"safety.{flag.name.lower() if flag.name else flag}", message, **extra)

    # -------------------------------------------------------------- the tick
    def apply(self, t: float, s: Sensors, u: Vec) -> Command:
        """Check the sensors and the controller's u; return the command to send.

        Written for the 1 kHz path: flags are plain ints, the checks are one compiled call
        (:func:`_screen`), and the detailed message is built only when a check fires.
        """
        lim = self.lim
        cmd = self.cmd
        state = self.state
        if state is _ESTOPPED:
            cmd.u[:] = 0.0
            cmd.mode = DriveMode.OFF
            self._flags = F_ESTOP
            return cmd
        flags = 0
        q, qd, tau_e = s.q, s.qd, s.tau_e
        tmp = self._tmp
        found, dmin = _screen(
            q, qd, tau_e, s.thetad, u, s.age_q_s, s.age_theta_s, s.age_tau_e_s, self._q_prev,
            self._have_prev, lim.jump, self._qd_max, self._tau_e_max, self._soft_lo, self._soft_hi,
            lim.stale_s, self._qd_int, self._pair_ij, self._pair_abcn, lim.soft_margin,
        )  # fmt: skip
        finite = not found & _K_NONFINITE
        # The release steers by the measured velocity only while the sensors are fresh and finite.
        measured = finite and not found & _K_STALE and not s.faults
        if not finite:
            flags |= F_NONFINITE
            self.request_stop("non-finite sensor value or command", Flag.NONFINITE)
        if found & _K_STALE:
            ages = s.age_q_s.tolist() + s.age_theta_s.tolist() + s.age_tau_e_s.tolist()
            unknown = math.isnan(sum(ages))
            flags |= F_STALE
            self.request_stop(
                "sensor data of unknown age (NaN)"
                if unknown
                else f"sensor data {max(ages) * 1e3:.1f} ms old (limit {lim.stale_s * 1e3:.0f} ms)",
                Flag.STALE,
            )
        if s.faults:
            flags |= F_BACKEND
            self.request_stop("backend fault: " + "; ".join(s.faults), Flag.BACKEND_FAULT)
        if s.estop:
            self.estop("hardware emergency stop input")
            return self.apply(t, s, u)
        wall = self._wall
        if finite:
            if found & _K_JUMP:  # max |q - q_prev| > jump
                j = int(np.argmax(np.abs(q - self._q_prev)))
                flags |= F_IMPLAUSIBLE
                self.request_stop(
                    f"joint {j + 1} reading jumped {math.degrees(q[j] - self._q_prev[j]):.1f} deg in one "
                    f"tick (limit {math.degrees(lim.jump):.1f})",
                    Flag.IMPLAUSIBLE,
                )
            self._q_prev[:] = q
            self._have_prev = True
            # A frozen reading (fresh age, value stuck) shows as a position that does not follow
            # the integrated velocity: compare both over a window of FROZEN_WINDOW ticks.
            acc = self._qd_int  # _screen added this tick's q̇
            self._frozen_k += 1
            if self._frozen_k >= FROZEN_WINDOW:
                if self._frozen_ref_ok:
                    np.multiply(acc, self.dt, out=acc)
                    np.subtract(q, self._frozen_ref, out=tmp)
                    tmp -= acc
                    np.abs(tmp, out=tmp)
                    if float(_max(tmp)) > lim.frozen:
                        j = int(np.argmax(tmp))
                        flags |= F_IMPLAUSIBLE
                        self.request_stop(
                            f"joint {j + 1} position does not follow its velocity: "
                            f"{math.degrees(tmp[j]):.1f} deg apart over {FROZEN_WINDOW} ticks "
                            "(a frozen or slipping encoder)",
                            Flag.IMPLAUSIBLE,
                        )
                self._frozen_ref[:] = q
                self._frozen_ref_ok = True
                acc[:] = 0.0
                self._frozen_k = 0
            # max(|q̇| - q̇_max) > 0, max(|τ_e| - τ_e_max) > 0
            if found & _K_VELOCITY:
                j = int(np.argmax(np.abs(qd) - lim.qd_max))
                flags |= F_VELOCITY
                self.request_stop(
                    f"joint {j + 1} velocity {qd[j]:.2f} rad/s beyond {lim.qd_max[j]:.2f}", Flag.VELOCITY
                )
            if found & _K_TAU_E:
                j = int(np.argmax(np.abs(tau_e) - lim.tau_e_max))
                flags |= F_TAU_E
                self.request_stop(
                    f"interaction torque {tau_e[j]:.1f} N·m on joint {j + 1} beyond {lim.tau_e_max[j]:.1f}",
                    Flag.TAU_E,
                )
            # dmin: the distance inside the soft range; negative means inside the margin (or beyond).
            if dmin < 0.0:
                np.minimum(
                    np.subtract(q, self._soft_lo, out=tmp),
                    np.subtract(self._soft_hi, q, out=self._tmp2),
                    out=self._dist,
                )
                if dmin < -(lim.soft_margin + lim.rom_tolerance):
                    j = int(np.argmin(self._dist))
                    flags |= F_ROM
                    self.request_stop(
                        f"joint {j + 1} at {math.degrees(q[j]):.1f} deg, beyond its range "
                        f"[{math.degrees(lim.q_min[j]):.0f}, {math.degrees(lim.q_max[j]):.0f}]",
                        Flag.ROM,
                    )
                # Virtual walls: a spring pushing back, damped while moving further in.
                pen_lo = np.maximum(self._soft_lo - q, 0.0)
                pen_hi = np.maximum(q - self._soft_hi, 0.0)
                wall[:] = lim.wall_K * (pen_lo - pen_hi)
                wall -= np.where(((pen_lo > 0) & (qd < 0)) | ((pen_hi > 0) & (qd > 0)), lim.wall_D * qd, 0.0)
                flags |= F_ROM_SOFT
            elif self._wall_on:
                wall[:] = 0.0
            self._wall_on = dmin < 0.0
            # Joint-pair (self-collision) limits: the same wall along the half-plane's normal.
            if found & _K_PAIR:  # _screen found a pair inside its margin
                q_i = q.tolist()
                for pl, i, j, a, b, c_rad, norm in self._pairs:
                    m = -(a * q_i[i] + b * q_i[j] - c_rad) / norm  # pl.margin_rad(q), on floats
                    if m < lim.soft_margin:
                        if m < -lim.rom_tolerance:
                            flags |= F_COLLISION
                            self.request_stop(
                                f"{pl.name}: joints {pl.i + 1} and {pl.j + 1} at "
                                f"{math.degrees(q[pl.i]):.1f}, {math.degrees(q[pl.j]):.1f} deg",
                                Flag.COLLISION,
                            )
                        n = pl.normal
                        vn = float(n @ qd)
                        push = lim.wall_K * (lim.soft_margin - m) + (lim.wall_D * vn if vn > 0 else 0.0)
                        wall -= push * n
                        self._wall_on = True
                        flags |= F_ROM_SOFT
        else:
            wall[:] = 0.0
        state = self.state  # a check above may have started a stop
        out = self._out
        active = state is _OK or state is _CLAMPED  # then finite: a non-finite value began a stop
        if not active:
            hold = self._hold  # compliant hold: gravity compensation plus damping
            # Damping acts on the velocity where the torque acts: joint velocity for the direct
            # drives 1-2, motor velocity θ̇ for the SEA joints 3-5. Damping the link velocity
            # through the spring (non-collocated) drove the motor-spring mode unstable in a hold
            # after a stop (tests/test_safety.py::test_hold_is_stable_on_the_seas).
            thd = s.thetad
            g = self._g
            if finite:
                g[:] = self.dyn.gravity(q)
                hold[:] = g
                hold[:2] -= lim.hold_damping * qd[:2]
                hold[2:] -= lim.hold_damping * thd
            else:  # hold the arm where it was last seen: a NaN must not drop it
                q_ok = np.where(np.isfinite(q), q, self._q_prev)
                g[:] = self.dyn.gravity(q_ok) if self._have_prev else 0.0
                hold[:] = g
                hold[:2] -= lim.hold_damping * np.where(np.isfinite(qd[:2]), qd[:2], 0.0)
                hold[2:] -= lim.hold_damping * np.where(np.isfinite(thd), thd, 0.0)
            if state is _STOPPING:
                self._alpha = max(0.0, self._alpha - self.dt / lim.ramp_s)
                if finite:
                    np.add(u, wall, out=out)
                    out *= self._alpha
                    out += (1.0 - self._alpha) * hold
                else:
                    np.multiply(hold, 1.0 - self._alpha, out=out)
                if self._alpha <= 0.0:
                    self.state = State.STOPPED
                    self.log_event("safety.stopped", f"in compliant hold ({self.stop_reason})")
            else:
                if self._releasing and not self._released:
                    self._lower(qd, measured)
                if self._released:
                    out[:] = 0.0
                else:  # the hold with its gravity compensation weighted by the release
                    np.subtract(self._release, 1.0, out=out)  # in place: no allocation per tick
                    out *= g
                    out += hold
        if not finite and not math.isfinite(float(_sum(out))):
            out[:] = 0.0
        # active: out = u + wall, in the kernel
        if not _within_torque_limit(u, wall, active, out, self._tau_max, cmd.u):
            flags |= F_TORQUE_SAT
            self._raise(Flag.TORQUE_SAT, "command saturated at the torque limit")
            np.clip(out, -lim.tau_max, lim.tau_max, out=cmd.u)
        if flags & F_ROM_SOFT:
            self._raise(Flag.ROM_SOFT, "range-of-motion soft margin reached")
        state = self.state
        if state is _OK and flags & F_CLAMPING:
            self.state = State.CLAMPED
        elif state is _CLAMPED and not flags & F_CLAMPING:
            self.state = State.OK
        cmd.mode = _TORQUE
        self._flags = flags | self._stop_flags
        return cmd


FROZEN_WINDOW = 50  # ticks (50 ms at 1 kHz) over which q must follow the integrated q̇


# Plain-int copies of the flags for the hot path (IntFlag arithmetic costs microseconds).
F_ROM_SOFT = int(Flag.ROM_SOFT)
F_ROM = int(Flag.ROM)
F_VELOCITY = int(Flag.VELOCITY)
F_TORQUE_SAT = int(Flag.TORQUE_SAT)
F_TAU_E = int(Flag.TAU_E)
F_STALE = int(Flag.STALE)
F_NONFINITE = int(Flag.NONFINITE)
F_BACKEND = int(Flag.BACKEND_FAULT)
F_COLLISION = int(Flag.COLLISION)
F_IMPLAUSIBLE = int(Flag.IMPLAUSIBLE)
F_ESTOP = int(Flag.ESTOP)
F_CLAMPING = F_TORQUE_SAT | F_ROM_SOFT
# Enum members as module constants (``is`` instead of an enum attribute lookup and __eq__).
_OK, _CLAMPED, _STOPPING, _ESTOPPED = State.OK, State.CLAMPED, State.STOPPING, State.ESTOPPED
_TORQUE = DriveMode.TORQUE
_sum, _max = np.add.reduce, np.maximum.reduce
