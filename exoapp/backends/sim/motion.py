"""Intended motions of the simulated person, and the healthy arm's motion-capture stream.

A :class:`Motion` is the trajectory the person means to make with the affected (right) arm, in the
robot's joint convention (rad, joints 1-5). It is cheap per tick: ``at(t, q_out, qd_out)`` writes
into preallocated arrays. Periodic and recorded motions are compiled once into a piecewise-cubic
Hermite table on a uniform grid (two small dot products per call); the per-joint sinusoid is
evaluated in closed form. ``qd`` is always the exact time derivative of ``q``.

Every motion starts at its start pose and blends into the task with a quintic ramp (zero velocity
and acceleration at the start), and stays inside Table 3 less a margin: joints whose motion could
come closer than ``MARGIN_DEG + KNEE_DEG`` to a limit pass through a smooth saturation (identity
inside, a ``tanh`` knee of width ``KNEE_DEG``, asymptote ``MARGIN_DEG`` inside the limit), so the
clip keeps ``qd`` continuous.

:class:`MotionStream` is the unaffected (left) arm as a motion-capture system delivers it: the same
task motion mirrored into the left arm's own convention (:data:`MIRROR_SIGN`), sampled at
``rate_hz``, delayed by ``latency_s``, with Gaussian noise and dropouts; each reading carries its
age.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from exoapp.config import TABLE3_Q_MAX_DEG, TABLE3_Q_MIN_DEG, param
from exoapp.config import to_dict as _cfg_to_dict
from exoapp.errors import ConfigError

Vec = NDArray[np.float64]

N = 5
REST_POSE_DEG = (-10.0, 10.0, 0.0, 30.0, 0.0)  # arm by the side, elbow a little bent
MARGIN_DEG = 2.0  # motions stay this far inside Table 3
KNEE_DEG = 5.0  # width of the smooth saturation's knee
Q_MIN = np.radians(TABLE3_Q_MIN_DEG)
Q_MAX = np.radians(TABLE3_Q_MAX_DEG)
_LO = Q_MIN + math.radians(MARGIN_DEG)  # saturation asymptotes
_HI = Q_MAX - math.radians(MARGIN_DEG)
_K = math.radians(KNEE_DEG)

# The left arm's own convention: the same chain and axes as the right arm's (x forward, y left,
# z up; joint 1 about +x, 2 and 4 about -y, 3 and 5 about the segment axis), put on the left arm.
# A motion mirrored through the sagittal plane (y -> -y) keeps the angles about axes normal to that
# plane (joints 2 and 4: flexion reads the same on both arms) and flips the angles about axes lying
# in it (joint 1 about x, joints 3 and 5 about the segment axes): left abduction, internal rotation
# and pronation are positive where the right arm's are negative. The map is its own inverse.
MIRROR_SIGN = np.array([-1.0, 1.0, -1.0, 1.0, -1.0])


def mirror(q: ArrayLike, out: Vec | None = None) -> Vec:
    """Map joint angles (or velocities) between the right and the left arm's conventions."""
    return np.multiply(q, MIRROR_SIGN, out=out)


def smoothstep5(u: float) -> tuple[float, float]:
    """Quintic ramp s(u) = 10u³ - 15u⁴ + 6u⁵ on [0, 1] and ds/du (zero slope, curvature at ends)."""
    if u <= 0.0:
        return 0.0, 0.0
    if u >= 1.0:
        return 1.0, 0.0
    u2 = u * u
    return u2 * u * (10.0 - 15.0 * u + 6.0 * u2), 30.0 * u2 * (1.0 - 2.0 * u + u2)


def soft_clip(q: Vec, qd: Vec, lo: Vec = _LO, hi: Vec = _HI, knee: float = _K) -> tuple[Vec, Vec]:
    """Smooth saturation of q (and chain rule on qd) into (lo, hi): identity in
    [lo + knee, hi - knee], a tanh knee outside. Works element-wise on (..., 5) arrays."""
    q = np.asarray(q, dtype=np.float64)
    qd = np.asarray(qd, dtype=np.float64)
    up = hi - knee
    dn = lo + knee
    th_u = np.tanh(np.maximum(q - up, 0.0) / knee)
    th_d = np.tanh(np.minimum(q - dn, 0.0) / knee)
    q_out = np.where(q > up, up + knee * th_u, np.where(q < dn, dn + knee * th_d, q))
    gain = np.where(q > up, 1.0 - th_u**2, np.where(q < dn, 1.0 - th_d**2, 1.0))
    return q_out, qd * gain


def _needs_clip(lo_box: Vec, hi_box: Vec) -> NDArray[np.bool_]:
    return (lo_box < _LO + _K - 1e-12) | (hi_box > _HI - _K + 1e-12)


class Motion(ABC):
    """An intended joint trajectory q(t), q̇(t) (rad, rad/s; joints 1-5, right-arm convention)."""

    kind: ClassVar[str] = ""

    def __init__(self, start: Vec) -> None:
        self.start = np.array(start, dtype=np.float64)  # pose at t = 0 (rad)

    @abstractmethod
    def at(self, t: float, q_out: Vec, qd_out: Vec) -> None:
        """Write q(t) and q̇(t) into the preallocated (5,) arrays. Cheap: called every tick."""

    def sample(self, t: ArrayLike) -> tuple[Vec, Vec]:
        """q and q̇ at each time of ``t`` (N) as (N, 5) arrays (for tests, plots and datasets)."""
        ts = np.atleast_1d(np.asarray(t, dtype=np.float64))
        q = np.empty((len(ts), N))
        qd = np.empty((len(ts), N))
        for k, tk in enumerate(ts):
            self.at(float(tk), q[k], qd[k])
        return q, qd


class HoldMotion(Motion):
    """Hold the start pose still."""

    kind = "hold"

    def __init__(self, start: Vec) -> None:
        q, _ = soft_clip(np.asarray(start, dtype=np.float64), np.zeros(N))
        super().__init__(q)

    def at(self, t: float, q_out: Vec, qd_out: Vec) -> None:
        q_out[:] = self.start
        qd_out[:] = 0.0


class SinusoidMotion(Motion):
    """Per joint q_i = c_i + A_i sin(2π t / T_i + φ_i), blended in from the start pose (ramp_s)."""

    kind = "sinusoid"

    def __init__(
        self, start: Vec, *, centre: Vec, amplitude: Vec, period_s: Vec, phase: Vec, ramp_s: float
    ) -> None:
        super().__init__(start)
        self._c = np.array(centre, dtype=np.float64)
        self._A = np.array(amplitude, dtype=np.float64)
        self._w = 2.0 * math.pi / np.asarray(period_s, dtype=np.float64)
        self._phi = np.array(phase, dtype=np.float64)
        self._Aw = self._A * self._w
        self.ramp_s = float(ramp_s)
        box_lo = np.minimum(self._c - np.abs(self._A), self.start)
        box_hi = np.maximum(self._c + np.abs(self._A), self.start)
        self._clip = [int(j) for j in np.flatnonzero(_needs_clip(box_lo, box_hi))]
        self._ph = np.empty(N)
        self._tmp = np.empty(N)
        self._tmp2 = np.empty(N)

    def at(self, t: float, q_out: Vec, qd_out: Vec) -> None:
        ph = self._ph
        np.multiply(self._w, t, out=ph)
        ph += self._phi
        np.sin(ph, out=self._tmp)
        np.multiply(self._A, self._tmp, out=q_out)
        q_out += self._c
        np.cos(ph, out=self._tmp)
        np.multiply(self._Aw, self._tmp, out=qd_out)
        if t < self.ramp_s:
            self._blend(t / self.ramp_s, q_out, qd_out)
        for j in self._clip:
            _soft_clip_joint(j, q_out, qd_out)

    def _blend(self, u: float, q_out: Vec, qd_out: Vec) -> None:
        """q <- q0 + w (q_m - q0), q̇ <- w q̇_m + ẇ (q_m - q0), w the quintic ramp of u."""
        w, dw = smoothstep5(u)
        tmp, tmp2 = self._tmp, self._tmp2
        np.subtract(q_out, self.start, out=tmp)
        qd_out *= w
        np.multiply(tmp, dw / self.ramp_s, out=tmp2)
        qd_out += tmp2
        tmp *= w
        np.add(self.start, tmp, out=q_out)


def _soft_clip_joint(j: int, q_out: Vec, qd_out: Vec) -> None:
    x = float(q_out[j])
    up = float(_HI[j]) - _K
    dn = float(_LO[j]) + _K
    if x > up:
        th = math.tanh((x - up) / _K)
        q_out[j] = up + _K * th
        qd_out[j] *= 1.0 - th * th
    elif x < dn:
        th = math.tanh((x - dn) / _K)
        q_out[j] = dn + _K * th
        qd_out[j] *= 1.0 - th * th


class TableMotion(Motion):
    """A motion compiled into a cubic Hermite table on a uniform grid of step ``dt_s``.

    Nodes hold q and q̇; between nodes q is the cubic matching both, so q is C¹ and the reported q̇
    is its exact derivative. After the last node the table either loops back to ``loop_from_s``
    (node values there must equal the last node's) or holds the last node with q̇ = 0.
    """

    def __init__(
        self,
        dt_s: float,
        q_nodes: Vec,
        qd_nodes: Vec,
        *,
        loop_from_s: float | None,
        kind: str = "table",
        duration_s: float | None = None,
    ) -> None:
        q_nodes = np.asarray(q_nodes, dtype=np.float64)
        qd_nodes = np.asarray(qd_nodes, dtype=np.float64)
        if q_nodes.shape != qd_nodes.shape or q_nodes.ndim != 2 or q_nodes.shape[1] != N or len(q_nodes) < 2:
            raise ValueError(f"nodes must be (n >= 2, 5), got {q_nodes.shape}, {qd_nodes.shape}")
        super().__init__(q_nodes[0])
        self.kind = kind  # type: ignore[misc]
        self.duration_s = duration_s  # length of the recorded task, if any (s)
        h = float(dt_s)
        q0, q1 = q_nodes[:-1], q_nodes[1:]
        v0, v1 = qd_nodes[:-1] * h, qd_nodes[1:] * h
        a2 = 3.0 * (q1 - q0) - 2.0 * v0 - v1
        a3 = 2.0 * (q0 - q1) + v0 + v1
        self._Cq = np.ascontiguousarray(np.stack([q0, v0, a2, a3], axis=1))  # (n-1, 4, 5)
        self._Cv = np.ascontiguousarray(np.stack([v0, 2.0 * a2, 3.0 * a3], axis=1) / h)
        self._dt = h
        self._n_int = len(q_nodes) - 1
        self.t_end_s = self._n_int * h
        self._q_last = q_nodes[-1].copy()
        self._qd_last = qd_nodes[-1].copy() if loop_from_s is not None else np.zeros(N)
        if loop_from_s is not None:
            i0 = round(loop_from_s / h)
            if not 0 <= i0 < self._n_int:
                raise ValueError(f"loop_from_s {loop_from_s} outside the table")
            self._loop0 = i0 * h
            self._period = self.t_end_s - self._loop0
        else:
            self._loop0 = -1.0
            self._period = 0.0
        self._p4 = np.ones(4)
        self._p3 = np.ones(3)

    @property
    def loops(self) -> bool:
        return self._period > 0.0

    def at(self, t: float, q_out: Vec, qd_out: Vec) -> None:
        if t >= self.t_end_s:
            if self._period <= 0.0:
                q_out[:] = self._q_last
                qd_out[:] = self._qd_last
                return
            t = self._loop0 + math.fmod(t - self._loop0, self._period)
        elif t < 0.0:
            t = 0.0
        x = t / self._dt
        i = int(x)
        if i >= self._n_int:
            i = self._n_int - 1
        s = x - i
        p4 = self._p4
        p4[1] = s
        p4[2] = s * s
        p4[3] = s * s * s
        np.dot(p4, self._Cq[i], out=q_out)
        p3 = self._p3
        p3[1] = s
        p3[2] = s * s
        np.dot(p3, self._Cv[i], out=qd_out)


def _periodic_table(
    kind: str, f: Any, *, start: Vec | None, period_s: float, ramp_s: float, dt_max_s: float = 0.005
) -> TableMotion:
    """Table of a periodic analytic motion ``f(t) -> (q, qd)`` ((N, 5) each), blended in from
    ``start`` (default f(0)) over ramp_s, looping over one period after the ramp."""
    n_per = max(8, math.ceil(period_s / dt_max_s))
    dt = period_s / n_per
    n_ramp = round(ramp_s / dt)
    t = np.arange(n_ramp + n_per + 1) * dt
    q, qd = f(t)
    q0 = q[0] if start is None else np.asarray(start, dtype=np.float64)
    if n_ramp > 0:
        u = t[: n_ramp + 1] / (n_ramp * dt)
        ws = np.array([smoothstep5(x) for x in u])
        w, dw = ws[:, :1], ws[:, 1:] / (n_ramp * dt)
        diff = q[: n_ramp + 1] - q0
        qd[: n_ramp + 1] = w * qd[: n_ramp + 1] + dw * diff
        q[: n_ramp + 1] = q0 + w * diff
    q, qd = soft_clip(q, qd)
    return TableMotion(dt, q, qd, loop_from_s=n_ramp * dt, kind=kind)


def _hermite_segment(q0: Vec, v0: Vec, q1: Vec, v1: Vec, *, duration: float, dt: float) -> tuple[Vec, Vec]:
    """Nodes (excluding the first, including the last) of the cubic from (q0, v0) to (q1, v1)."""
    n = max(1, round(duration / dt))
    T = n * dt
    s = (np.arange(1, n + 1) / n)[:, None]
    h00, h10, h01, h11 = (
        2 * s**3 - 3 * s**2 + 1,
        s**3 - 2 * s**2 + s,
        -2 * s**3 + 3 * s**2,
        s**3 - s**2,
    )
    d00, d10, d01, d11 = 6 * s**2 - 6 * s, 3 * s**2 - 4 * s + 1, -6 * s**2 + 6 * s, 3 * s**2 - 2 * s
    q = h00 * q0 + h10 * T * v0 + h01 * q1 + h11 * T * v1
    qd = (d00 * q0 + d01 * q1) / T + d10 * v0 + d11 * v1
    return q, qd


def recorded_motion(
    t_rec: Vec,
    q_rec: Vec,
    *,
    start: Vec | None,
    ramp_s: float,
    end: str,
    return_s: float,
    time_scale: float = 1.0,
    dt_s: float = 0.01,
    kind: str = "ueadl",
) -> TableMotion:
    """A recorded trajectory (t in s, q in rad N x 5) as a motion.

    From ``start`` (default: the first sample) a cubic ramp of ramp_s reaches the first sample with
    its velocity; the recording plays at ``time_scale`` (2 = twice as fast), resampled by a cubic
    spline onto a ``dt_s`` grid. At the end it either loops (``end = "loop"``: a cubic of return_s
    back to the first sample, then again) or holds (``"hold"``: a 0.5 s cubic brings the velocity to
    zero, then the pose is held).
    """
    from scipy.interpolate import CubicSpline

    t_rec = np.asarray(t_rec, dtype=np.float64) - float(t_rec[0])
    if end not in ("loop", "hold"):
        raise ValueError(f"end must be 'loop' or 'hold', got {end!r}")
    spline = CubicSpline(t_rec, q_rec, axis=0)
    dur = float(t_rec[-1]) / time_scale
    n = max(2, round(dur / dt_s) + 1)
    tau = np.linspace(0.0, float(t_rec[-1]), n)
    dt = dur / (n - 1)
    q_tr = spline(tau)
    qd_tr = spline(tau, 1) * time_scale
    q_first, v_first = q_tr[0], qd_tr[0]
    q_start = q_first if start is None else np.asarray(start, dtype=np.float64)
    parts_q: list[Vec] = []
    parts_v: list[Vec] = []
    if ramp_s > 0 or start is not None:
        rq, rv = _hermite_segment(q_start, np.zeros(N), q_first, v_first, duration=max(ramp_s, dt), dt=dt)
        parts_q += [q_start[None, :], rq[:-1]]
        parts_v += [np.zeros((1, N)), rv[:-1]]
    i_first = sum(len(p) for p in parts_q)
    parts_q.append(q_tr)
    parts_v.append(qd_tr)
    if end == "loop":
        bq, bv = _hermite_segment(q_tr[-1], qd_tr[-1], q_first, v_first, duration=return_s, dt=dt)
        parts_q.append(bq)
        parts_v.append(bv)
    else:
        stop = 0.5
        bq, bv = _hermite_segment(
            q_tr[-1],
            qd_tr[-1],
            q_tr[-1] + qd_tr[-1] * stop / 2,
            np.zeros(N),
            duration=stop,
            dt=dt,
        )
        parts_q.append(bq)
        parts_v.append(bv)
    q = np.concatenate(parts_q)
    qd = np.concatenate(parts_v)
    q, qd = soft_clip(q, qd)
    if end == "loop":  # exact wrap: the last node repeats the loop's first node
        q[-1], qd[-1] = q[i_first], qd[i_first]
    return TableMotion(
        dt, q, qd, loop_from_s=i_first * dt if end == "loop" else None, kind=kind, duration_s=dur
    )


# --------------------------------------------------------------------------------------------
# Configs: one dataclass per motion kind; the scenario's [motion] table picks one by ``kind``.


def _check_len(key: str, value: tuple[float, ...], allowed: tuple[int, ...], source: str) -> None:
    if len(value) not in allowed:
        want = " or ".join(str(n) for n in allowed)
        raise ConfigError(key, f"expected {want} values, got {len(value)}", source=source)


def _check_pose(key: str, value_deg: tuple[float, ...], source: str) -> None:
    for i, (x, lo, hi) in enumerate(zip(value_deg, TABLE3_Q_MIN_DEG, TABLE3_Q_MAX_DEG, strict=False)):
        if not lo <= x <= hi:
            raise ConfigError(
                key, f"joint {i + 1}: {x} deg outside Table 3's [{lo}, {hi}] deg", source=source
            )


@dataclass(frozen=True)
class HoldMotionConfig:
    KIND: ClassVar[str] = "hold"
    start_deg: tuple[float, ...] = param(REST_POSE_DEG, "deg", "the pose held, joints 1-5")

    def validate(self, prefix: str, source: str) -> None:
        _check_len(prefix + "start_deg", self.start_deg, (5,), source)
        _check_pose(prefix + "start_deg", self.start_deg, source)

    def build(self) -> Motion:
        return HoldMotion(np.radians(self.start_deg))


@dataclass(frozen=True)
class SinusoidMotionConfig:
    KIND: ClassVar[str] = "sinusoid"
    start_deg: tuple[float, ...] = param(
        (), "deg", "pose at t = 0, joints 1-5 (empty: the curve at t = 0, c + A sin(phase))"
    )
    centre_deg: tuple[float, ...] = param(
        (-10.0, 30.0, 0.0, 45.0, 0.0), "deg", "centre of each joint's swing, joints 1-5"
    )
    amplitude_deg: tuple[float, ...] = param(
        (0.0, 20.0, 0.0, 20.0, 0.0), "deg", "swing amplitude per joint (0: still)", lo=0, hi=90
    )
    period_s: tuple[float, ...] = param((8.0,) * 5, "s", "period per joint", lo=0.2, lo_open=False, hi=600)
    phase_deg: tuple[float, ...] = param((0.0,) * 5, "deg", "phase per joint", lo=-360, hi=360)
    ramp_s: float = param(2.0, "s", "blend-in from the start pose (quintic)", lo=0, hi=60)

    def validate(self, prefix: str, source: str) -> None:
        for name in ("centre_deg", "amplitude_deg", "period_s", "phase_deg"):
            _check_len(prefix + name, getattr(self, name), (5,), source)
        _check_len(prefix + "start_deg", self.start_deg, (0, 5), source)
        _check_pose(prefix + "start_deg", self.start_deg, source)
        _check_pose(prefix + "centre_deg", self.centre_deg, source)

    def build(self) -> Motion:
        start = self.start_deg or self.centre_deg
        c = np.radians(self.centre_deg)
        A = np.radians(self.amplitude_deg)
        phase = np.radians(self.phase_deg)
        # Without an explicit start, start on the curve: q(0) = c + A sin(phase).
        q0 = np.radians(start) if self.start_deg else c + A * np.sin(phase)
        return SinusoidMotion(
            q0,
            centre=c,
            amplitude=A,
            period_s=np.asarray(self.period_s),
            phase=phase,
            ramp_s=self.ramp_s,
        )


@dataclass(frozen=True)
class CircleMotionConfig:
    """An ellipse in the (joint 2, joint 4) plane (the paper's circular task, Table 6)."""

    KIND: ClassVar[str] = "circle"
    start_deg: tuple[float, ...] = param((), "deg", "pose at t = 0, joints 1-5 (empty: centre_deg)")
    centre_deg: tuple[float, ...] = param(
        (-10.0, 40.0, 0.0, 60.0, 0.0), "deg", "centre pose, joints 1-5 (joints 1, 3, 5 stay here)"
    )
    amplitude_deg: tuple[float, ...] = param(
        (20.0, 20.0), "deg", "semi-axes on joints 2 and 4 (equal: a circle)", lo=0, hi=80
    )
    period_s: float = param(10.0, "s", "time per revolution", lo=0.5, hi=600)
    reverse: bool = param(False, "-", "run the other way round")
    ramp_s: float = param(2.0, "s", "blend-in from the start pose (quintic)", lo=0, hi=60)

    def validate(self, prefix: str, source: str) -> None:
        _check_len(prefix + "centre_deg", self.centre_deg, (5,), source)
        _check_len(prefix + "start_deg", self.start_deg, (0, 5), source)
        _check_len(prefix + "amplitude_deg", self.amplitude_deg, (2,), source)
        _check_pose(prefix + "start_deg", self.start_deg, source)
        _check_pose(prefix + "centre_deg", self.centre_deg, source)

    def _curve(self, lemniscate: bool) -> Any:
        c = np.radians(self.centre_deg)
        a2, a4 = np.radians(self.amplitude_deg)
        w = (-1.0 if self.reverse else 1.0) * 2.0 * math.pi / self.period_s

        def f(t: Vec) -> tuple[Vec, Vec]:
            th = w * t
            q = np.tile(c, (len(t), 1))
            qd = np.zeros((len(t), N))
            if lemniscate:  # Gerono figure-eight: crossing at the centre
                q[:, 1] += a2 * np.sin(th)
                qd[:, 1] = a2 * w * np.cos(th)
                q[:, 3] += a4 * np.sin(2 * th)
                qd[:, 3] = 2 * a4 * w * np.cos(2 * th)
            else:
                q[:, 1] += a2 * np.cos(th)
                qd[:, 1] = -a2 * w * np.sin(th)
                q[:, 3] += a4 * np.sin(th)
                qd[:, 3] = a4 * w * np.cos(th)
            return q, qd

        return f

    def build(self) -> Motion:
        start = np.radians(self.start_deg or self.centre_deg)
        curve = self._curve(self.KIND == "lemniscate")
        return _periodic_table(self.KIND, curve, start=start, period_s=self.period_s, ramp_s=self.ramp_s)


@dataclass(frozen=True)
class LemniscateMotionConfig(CircleMotionConfig):
    """A figure-eight (Gerono lemniscate) in the (joint 2, joint 4) plane, Table 6's task:
    q2 = c2 + a2 sin θ, q4 = c4 + a4 sin 2θ."""

    KIND: ClassVar[str] = "lemniscate"


@dataclass(frozen=True)
class FreeMotionConfig:
    """Smooth band-limited random motion inside a box: per joint a sum of sines at random integer
    multiples of 1 / loop_s up to bandwidth_hz, amplitudes normalised to stay in the box. It repeats
    exactly every loop_s."""

    KIND: ClassVar[str] = "free"
    start_deg: tuple[float, ...] = param((), "deg", "pose at t = 0 (empty: the box centre)")
    range_min_deg: tuple[float, ...] = param(
        (-40.0, -10.0, -20.0, 10.0, -20.0), "deg", "box lower corner, joints 1-5"
    )
    range_max_deg: tuple[float, ...] = param(
        (0.0, 70.0, 20.0, 100.0, 20.0), "deg", "box upper corner, joints 1-5"
    )
    bandwidth_hz: float = param(0.3, "Hz", "highest frequency", lo=0.02, hi=3.0)
    n_components: int = param(6, "-", "sines per joint", lo=1, hi=32)
    loop_s: float = param(60.0, "s", "the motion repeats after this long", lo=5.0, hi=600.0)
    seed: int = param(0, "-", "random seed of the frequencies, amplitudes and phases", lo=0)
    ramp_s: float = param(2.0, "s", "blend-in from the start pose (quintic)", lo=0, hi=60)

    def validate(self, prefix: str, source: str) -> None:
        _check_len(prefix + "range_min_deg", self.range_min_deg, (5,), source)
        _check_len(prefix + "range_max_deg", self.range_max_deg, (5,), source)
        _check_len(prefix + "start_deg", self.start_deg, (0, 5), source)
        _check_pose(prefix + "range_min_deg", self.range_min_deg, source)
        _check_pose(prefix + "range_max_deg", self.range_max_deg, source)
        _check_pose(prefix + "start_deg", self.start_deg, source)
        for i, (lo, hi) in enumerate(zip(self.range_min_deg, self.range_max_deg, strict=True)):
            if lo > hi:
                raise ConfigError(prefix + "range_min_deg", f"joint {i + 1}: {lo} > max {hi}", source=source)
        if int(self.bandwidth_hz * self.loop_s) < self.n_components:
            raise ConfigError(
                prefix + "n_components",
                f"{self.n_components} sines do not fit below {self.bandwidth_hz} Hz "
                f"at a spacing of 1/loop_s = {1 / self.loop_s:.3g} Hz",
                source=source,
                hint="raise bandwidth_hz or loop_s",
            )

    def build(self) -> Motion:
        rng = np.random.default_rng(self.seed)
        lo, hi = np.radians(self.range_min_deg), np.radians(self.range_max_deg)
        c, hw = (lo + hi) / 2, (hi - lo) / 2
        k_max = int(self.bandwidth_hz * self.loop_s)
        K = self.n_components
        harm = np.stack([rng.choice(np.arange(1, k_max + 1), K, replace=False) for _ in range(N)], 1)
        amp = rng.uniform(0.5, 1.0, (K, N)) / np.sqrt(harm)
        amp *= hw / amp.sum(axis=0)
        phase = rng.uniform(0, 2 * math.pi, (K, N))
        w = 2 * math.pi * harm / self.loop_s

        def f(t: Vec) -> tuple[Vec, Vec]:
            ph = w[None] * t[:, None, None] + phase[None]
            return c + (amp * np.sin(ph)).sum(1), (amp * w * np.cos(ph)).sum(1)

        start = np.radians(self.start_deg) if self.start_deg else c
        return _periodic_table(
            self.KIND, f, start=start, period_s=self.loop_s, ramp_s=self.ramp_s, dt_max_s=0.01
        )


@dataclass(frozen=True)
class UeadlMotionConfig:
    """A UE-ADL trial (CSV) or an .npz with t (s) and q (rad, N x 5), played on the right arm."""

    KIND: ClassVar[str] = "ueadl"
    file: str = param(
        "",
        "-",
        "trial file: a path relative to the scenario's folder, or "
        "'ueadl:ADL001/ADL001FR1angles.csv' in the UE-ADL dataset",
    )
    start_deg: tuple[float, ...] = param((), "deg", "pose at t = 0 (empty: the trial's first sample)")
    ramp_s: float = param(2.0, "s", "cubic from the start pose to the trial's first sample", lo=0, hi=60)
    end: str = param("loop", "-", "after the trial: 'loop' (return and repeat) or 'hold'")
    return_s: float = param(
        1.5, "s", "duration of the return to the first sample when looping", lo=0.1, hi=60
    )
    time_scale: float = param(1.0, "-", "playback speed (0.5: half speed)", lo=0.1, hi=4.0)

    def validate(self, prefix: str, source: str) -> None:
        if not self.file:
            raise ConfigError(prefix + "file", "required for kind = 'ueadl'", source=source)
        if self.end not in ("loop", "hold"):
            raise ConfigError(prefix + "end", f"{self.end!r}: expected 'loop' or 'hold'", source=source)
        _check_len(prefix + "start_deg", self.start_deg, (0, 5), source)
        _check_pose(prefix + "start_deg", self.start_deg, source)

    def build(self) -> Motion:
        from exoapp.data.ueadl import load_npz, load_trial

        path = Path(self.file)
        trial = load_npz(path) if path.suffix == ".npz" else load_trial(path)
        start = np.radians(self.start_deg) if self.start_deg else None
        return recorded_motion(
            trial.t,
            trial.q,
            start=start,
            ramp_s=self.ramp_s,
            end=self.end,
            return_s=self.return_s,
            time_scale=self.time_scale,
        )


MotionConfig = (
    HoldMotionConfig
    | SinusoidMotionConfig
    | CircleMotionConfig
    | LemniscateMotionConfig
    | FreeMotionConfig
    | UeadlMotionConfig
)
MOTION_KINDS: dict[str, type[Any]] = {
    c.KIND: c
    for c in (
        HoldMotionConfig,
        SinusoidMotionConfig,
        CircleMotionConfig,
        LemniscateMotionConfig,
        FreeMotionConfig,
        UeadlMotionConfig,
    )
}


def motion_to_dict(cfg: MotionConfig) -> dict[str, Any]:
    return {"kind": cfg.KIND, **_cfg_to_dict(cfg)}


# --------------------------------------------------------------------------------------------
# The healthy (left) arm's motion-capture stream.


@dataclass(frozen=True)
class StreamConfig:
    """The unaffected arm's motion capture, as the active-mirroring mode receives it."""

    enabled: bool = param(True, "-", "deliver the healthy arm's stream at all")
    rate_hz: float = param(100.0, "Hz", "capture rate", lo=1.0, hi=1000.0)
    latency_s: float = param(0.02, "s", "capture-to-delivery delay", lo=0.0, hi=2.0)
    noise_deg: float = param(0.2, "deg", "Gaussian noise per joint (1 sigma)", lo=0.0, hi=20.0)
    dropout_prob: float = param(0.0, "-", "probability that a sample is lost", lo=0.0, hi=0.99)
    dropout_windows_s: tuple[tuple[float, float], ...] = param(
        (), "s", "[[start, end], ...]: samples captured in these windows are lost"
    )


class MotionStream:
    """The healthy arm's joint angles in the left arm's convention (:data:`MIRROR_SIGN`).

    Sample k is captured at t_k = k / rate_hz (the task motion at t_k, mirrored, plus noise) and
    delivered at t_k + latency_s, unless it drops out. ``read(t)`` returns the newest delivered
    sample and its age ``t - t_k`` (s); through a dropout the last value is kept and its age grows;
    before the first delivery the age is ``inf`` (and q_h the mirrored start pose). The noise and
    dropout draws belong to the sample index (drawn in blocks, in order), so the output for a given
    Generator does not depend on how often ``read`` is called. ``t`` must not decrease.
    """

    _BLOCK = 4096

    def __init__(self, motion: Motion, cfg: StreamConfig, rng: np.random.Generator) -> None:
        self.motion = motion
        self.cfg = cfg
        self._rng = rng
        self._period = 1.0 / cfg.rate_hz
        self._noise = math.radians(cfg.noise_deg)
        self._windows = tuple((float(a), float(b)) for a, b in cfg.dropout_windows_s)
        self._q = mirror(motion.start)
        self._qd = np.zeros(N)
        self._t_cap = -math.inf
        self._next_k = 0  # first sample not yet delivered
        self._last_t = -math.inf
        self._blocks: dict[int, tuple[Vec, NDArray[np.bool_]]] = {}
        self._n_blocks = 0  # blocks drawn so far (always in order)

    @property
    def rate_hz(self) -> float:
        return self.cfg.rate_hz

    def _block(self, k: int) -> tuple[Vec, NDArray[np.bool_]]:
        """The (noise, dropout) draws of the block holding sample k, drawing blocks in order."""
        b = k // self._BLOCK
        while self._n_blocks <= b:
            eps = self._rng.standard_normal((self._BLOCK, N))
            drop = self._rng.random(self._BLOCK) < self.cfg.dropout_prob
            self._blocks[self._n_blocks] = (eps, drop)
            self._n_blocks += 1
        return self._blocks[b]

    def dropped(self, k: int) -> bool:
        """Whether sample k is lost (in a dropout window, or by chance)."""
        t_k = k * self._period
        for a, b in self._windows:
            if a <= t_k < b:
                return True
        return bool(self._block(k)[1][k % self._BLOCK])

    def read(self, t: float) -> tuple[Vec, float]:
        """(q_h, age_s) at time t: q_h (5,) rad in the left arm's convention, a view of an internal
        buffer (copy it to keep it past the next call)."""
        if t < self._last_t:
            raise ValueError(f"MotionStream.read: time went back from {self._last_t} to {t}")
        self._last_t = t
        k_new = math.floor((t - self.cfg.latency_s) / self._period + 1e-9)
        if k_new >= self._next_k:
            # Newest sample delivered by t that did not drop out; older ones are superseded.
            k = k_new
            while k >= self._next_k and self.dropped(k):
                k -= 1
            if k >= self._next_k:
                t_k = k * self._period
                self.motion.at(t_k, self._q, self._qd)
                mirror(self._q, out=self._q)
                if self._noise > 0.0:
                    self._q += self._noise * self._block(k)[0][k % self._BLOCK]
                self._t_cap = t_k
            self._next_k = k_new + 1
            for b in [b for b in self._blocks if b < self._next_k // self._BLOCK]:
                del self._blocks[b]  # no later read can reach these samples
        return self._q, t - self._t_cap
