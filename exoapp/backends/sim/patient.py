"""The simulated patient: a human arm strapped to the robot, and the anomalous events it makes.

The arm moves with the robot (q, q̇ are the robot's), so the patient is a torque source. The true
interaction torque on the robot's joints is

    τ_e = K_h (q_int − q) + D_h (q̇_int − q̇) − (1 − α) g_h(q) + τ_spastic(q̇) + τ_events,

with q_int the person's intended motion (:mod:`exoapp.backends.sim.motion`), K_h and D_h their
drive strength per joint, α the fraction of their own arm's weight they carry, and g_h the arm's
gravity torque (the ``g`` of eq. (1) for a chain with the arm's masses: the torque that holds it, so
an uncarried arm loads the robot by −g_h). τ_e is the τ_e of eq. (1): positive pushes the joint
positive.

The arm's masses follow anthropometric tables: upper arm 2.8 %, forearm 1.6 %, hand 0.6 % of body
mass, segment centres of mass at 44 % of the segment length from the proximal joint, the hand's
``HAND_COM_M`` beyond the wrist; the chain is the robot's (``generate_urdf(..., links=...)``).

Spasticity (velocity-dependent resistance of a spastic muscle, on shoulder and elbow flexion):
τ_s,i = −tone · k_s,i · max(0, |q̇_i| − v_th) · sgn(q̇_i).

Events (each active on [start_s, end_s), on its listed joints; ramps lie inside the window, so an
event changes the torque only inside it):

- ``tremor``: adds w(t)·A·sin(2πf(t − start)) to the intention, driven with
  K_e = max(K_h, gain_Nm_rad) (so a patient without drive still trembles) and D_h.
- ``deviation``: adds w(t)·offset to the intention, driven with K_e = max(K_h, gain_Nm_rad).
- ``excessive``: the drive on the joint blends, with w(t), to a drive towards a target beyond the
  range (limit ± overshoot) with K_e = max(K_h, gain_Nm_rad):
  τ ← (1−w)·τ + w·(K_e(q_t − q) − D_h q̇).
- ``push``: a half-sine impulse torque_Nm·sin(π(t − start)/(end − start)) (no ramp: an impact).
- ``spasm``: an involuntary pull in the flexor-synergy direction (:data:`SYNERGY_SIGN`):
  torque_Nm · w(t) with a fast onset and a slower release.

w(t) is the quintic ramp (``smoothstep5``) in over ramp_s after start, out over ramp_s before end.
"""

# Unit suffixes (gain_Nm_rad, torque_Nm) follow STYLE.md, not PEP 8 case.

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from exoapp.config import TABLE3_Q_MAX_DEG, TABLE3_Q_MIN_DEG, param
from exoapp.config import to_dict as _cfg_to_dict
from exoapp.errors import ConfigError
from exoapp.jit import njit
from exoapp.robot.dynamics import Dynamics
from exoapp.robot.urdf import Body, generate_urdf

from .motion import Motion, smoothstep5

Vec = NDArray[np.float64]

N = 5
PATIENT_KINDS = ("healthy", "mild", "severe", "none")
UPPER_ARM_FRACTION = 0.028  # of body mass
FOREARM_FRACTION = 0.016
HAND_FRACTION = 0.006
COM_FRACTION = 0.44  # segment COM from the proximal joint, fraction of segment length
HAND_COM_M = 0.06  # hand COM beyond the wrist (m)
# Stability of explicit integration at 1 kHz on the small rotation inertias (joints 3 and 5): the
# person's damping plus the spastic slope may not exceed these (N·m·s/rad), joints 1-5.
D_CAP_NMS_RAD = (3.0, 3.0, 0.5, 3.0, 0.5)
K_CAP_NM_RAD = 200.0
# Flexor synergy of the hemiparetic arm: shoulder abduction (joint 1 negative), shoulder flexion,
# external rotation (joint 3 negative), elbow flexion, forearm supination (joint 5 negative).
SYNERGY_SIGN = (-1.0, 1.0, -1.0, 1.0, -1.0)
Q_MIN = np.radians(TABLE3_Q_MIN_DEG)
Q_MAX = np.radians(TABLE3_Q_MAX_DEG)

_HEALTHY_K = (30.0, 30.0, 8.0, 25.0, 5.0)
KIND_DEFAULTS: dict[str, dict[str, Any]] = {
    "healthy": {
        "K_h_Nm_rad": _HEALTHY_K,
        "D_h_Nms_rad": (2.0, 2.0, 0.3, 1.5, 0.2),
        "alpha": 1.0,
        "spastic_k_Nms_rad": (0.0,) * 5,
        "tone": 0.0,
    },
    "mild": {
        "K_h_Nm_rad": tuple(round(0.3 * k, 6) for k in _HEALTHY_K),
        "D_h_Nms_rad": (1.0, 1.0, 0.15, 0.8, 0.1),
        "alpha": 0.5,
        "spastic_k_Nms_rad": (0.0,) * 5,
        "tone": 0.0,
    },
    "severe": {
        "K_h_Nm_rad": (0.0,) * 5,
        "D_h_Nms_rad": (0.3, 0.3, 0.05, 0.2, 0.05),
        "alpha": 0.0,
        "spastic_k_Nms_rad": (0.0, 2.0, 0.0, 2.0, 0.0),
        "tone": 1.0,
    },
    "none": {
        "K_h_Nm_rad": (0.0,) * 5,
        "D_h_Nms_rad": (0.0,) * 5,
        "alpha": 1.0,
        "spastic_k_Nms_rad": (0.0,) * 5,
        "tone": 0.0,
    },
}


@dataclass(frozen=True)
class PatientConfig:
    """The simulated patient; ``kind`` picks the defaults (KIND_DEFAULTS), a field overrides."""

    kind: str = param("healthy", "-", "healthy | mild | severe | none")
    body_mass_kg: float = param(70.0, "kg", "body mass (sets the arm's segment masses)", lo=30.0, hi=200.0)
    upper_arm_m: float = param(
        0.0,
        "m",
        "upper-arm length (0: the robot's setting); the robot is adjusted to it",
        lo=0.0,
        hi=0.42,
    )
    forearm_m: float = param(0.0, "m", "forearm length (0: the robot's setting)", lo=0.0, hi=0.58)
    K_h_Nm_rad: tuple[float, ...] = param(
        _HEALTHY_K,
        "N·m/rad",
        "drive stiffness towards the intention, joints 1-5",
        lo=0.0,
        hi=K_CAP_NM_RAD,
    )
    D_h_Nms_rad: tuple[float, ...] = param(
        (2.0, 2.0, 0.3, 1.5, 0.2),
        "N·m·s/rad",
        "drive damping, joints 1-5 (<= D_CAP_NMS_RAD)",
        lo=0.0,
    )
    alpha: float = param(1.0, "-", "fraction of their own arm's weight the person carries", lo=0.0, hi=1.0)
    spastic_k_Nms_rad: tuple[float, ...] = param(
        (0.0,) * 5, "N·m·s/rad", "spastic resistance slope above v_th, joints 1-5", lo=0.0
    )
    spastic_v_th_rad_s: float = param(
        0.35, "rad/s", "velocity threshold of the spastic resistance", lo=0.0, hi=5.0
    )
    tone: float = param(0.0, "-", "muscle tone: scales the spastic resistance (1: nominal)", lo=0.0, hi=2.0)

    def validate(self, prefix: str = "", source: str = "") -> None:
        if self.kind not in PATIENT_KINDS:
            raise ConfigError(
                prefix + "kind",
                f"unknown patient kind {self.kind!r}",
                source=source,
                hint=f"known: {', '.join(PATIENT_KINDS)}",
            )
        for name in ("K_h_Nm_rad", "D_h_Nms_rad", "spastic_k_Nms_rad"):
            v = getattr(self, name)
            if len(v) != N:
                raise ConfigError(prefix + name, f"expected 5 values, got {len(v)}", source=source)
        for name, lo, hi in (("upper_arm_m", 0.22, 0.42), ("forearm_m", 0.18, 0.58)):
            x = getattr(self, name)
            if x != 0.0 and not lo <= x <= hi:
                raise ConfigError(
                    prefix + name,
                    f"{x} m outside the robot's adjustment [{lo}, {hi}] m",
                    source=source,
                    hint="0 uses the robot's",
                )
        for i in range(N):
            d = self.D_h_Nms_rad[i] + self.tone * self.spastic_k_Nms_rad[i]
            if d > D_CAP_NMS_RAD[i] + 1e-12:
                key = "D_h_Nms_rad" if self.spastic_k_Nms_rad[i] == 0 else "spastic_k_Nms_rad"
                raise ConfigError(
                    prefix + key,
                    f"joint {i + 1}: damping {d:g} N·m·s/rad (D_h + tone·k_s) exceeds {D_CAP_NMS_RAD[i]}",
                    source=source,
                    hint="explicit integration at 1 kHz on the small link inertias needs it lower",
                )


def patient_config_from(data: dict[str, Any], *, prefix: str = "patient.", source: str = "") -> PatientConfig:
    """A PatientConfig from a scenario's [patient] table: the kind's defaults, then its keys."""
    from exoapp.config import from_dict

    kind = data.get("kind", "healthy")
    if not isinstance(kind, str) or kind not in PATIENT_KINDS:
        raise ConfigError(
            prefix + "kind",
            f"unknown patient kind {kind!r}",
            source=source,
            hint=f"known: {', '.join(PATIENT_KINDS)}",
        )
    merged = {**KIND_DEFAULTS[kind], **data}
    cfg = from_dict(PatientConfig, merged, prefix=prefix, source=source)
    cfg.validate(prefix, source)
    return cfg


# --------------------------------------------------------------------------------------------
# Events


@dataclass(frozen=True)
class EventConfig:
    KIND: ClassVar[str] = ""
    start_s: float = param(0.0, "s", "event start", lo=0.0)
    end_s: float = param(1.0, "s", "event end (> start_s)", lo=0.0)
    joints: tuple[int, ...] = param((4,), "-", "affected joints, 1-based")

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.end_s

    def _check_per_joint(self, name: str, prefix: str, source: str) -> None:
        """A per-joint parameter holds one value (for all listed joints) or one per joint."""
        n = len(getattr(self, name))
        if n not in (1, len(self.joints)):
            raise ConfigError(
                prefix + name,
                f"{n} values for {len(self.joints)} joints",
                source=source,
                hint="give one value, or one per listed joint",
            )

    def validate(self, prefix: str = "", source: str = "") -> None:
        if self.end_s <= self.start_s:
            raise ConfigError(
                prefix + "end_s",
                f"{self.end_s} s <= start_s {self.start_s} s",
                source=source,
                hint="an event must end after it starts",
            )
        if not self.joints:
            raise ConfigError(prefix + "joints", "empty", source=source, hint="list joints 1-5")
        for j in self.joints:
            if isinstance(j, bool) or not isinstance(j, int) or not 1 <= j <= N:
                raise ConfigError(prefix + "joints", f"{j!r} is not a joint 1-5", source=source)
        if len(set(self.joints)) != len(self.joints):
            raise ConfigError(prefix + "joints", f"repeated joint in {list(self.joints)}", source=source)

    def to_dict(self) -> dict[str, Any]:
        d = _cfg_to_dict(self)
        d["joints"] = [int(j) for j in self.joints]
        return {"kind": self.KIND, **d}


@dataclass(frozen=True)
class TremorEvent(EventConfig):
    KIND: ClassVar[str] = "tremor"
    frequency_hz: float = param(6.0, "Hz", "tremor frequency (4-8 typical)", lo=0.5, hi=20.0)
    amplitude_deg: float = param(3.0, "deg", "tremor amplitude in the intention", lo=0.0, hi=20.0)
    gain_Nm_rad: float = param(
        10.0,
        "N·m/rad",
        "least drive gain of the tremor (so a patient without drive still trembles)",
        lo=0.0,
        hi=K_CAP_NM_RAD,
    )
    ramp_s: float = param(0.1, "s", "ramp in and out", lo=0.0, hi=10.0)


@dataclass(frozen=True)
class ExcessiveEvent(EventConfig):
    KIND: ClassVar[str] = "excessive"
    direction: str = param("min", "-", "towards 'max' (+1) or 'min' (-1) of Table 3")
    overshoot_deg: float = param(10.0, "deg", "target beyond the limit", lo=0.0, hi=45.0)
    gain_Nm_rad: float = param(
        10.0, "N·m/rad", "least drive gain towards the target", lo=0.0, hi=K_CAP_NM_RAD
    )
    ramp_s: float = param(1.0, "s", "ramp in and out (a gradual excursion)", lo=0.0, hi=30.0)

    def validate(self, prefix: str = "", source: str = "") -> None:
        super().validate(prefix, source)
        if self.direction not in ("max", "min"):
            raise ConfigError(
                prefix + "direction",
                f"{self.direction!r}: expected 'max', 'min', +1 or -1",
                source=source,
            )


@dataclass(frozen=True)
class DeviationEvent(EventConfig):
    KIND: ClassVar[str] = "deviation"
    offset_deg: tuple[float, ...] = param(
        (10.0,), "deg", "signed offset per listed joint (one value applies to all)", lo=-60, hi=60
    )
    gain_Nm_rad: float = param(10.0, "N·m/rad", "least drive gain of the deviation", lo=0.0, hi=K_CAP_NM_RAD)
    ramp_s: float = param(0.3, "s", "smooth onset and release", lo=0.0, hi=30.0)

    def validate(self, prefix: str = "", source: str = "") -> None:
        super().validate(prefix, source)
        self._check_per_joint("offset_deg", prefix, source)


@dataclass(frozen=True)
class PushEvent(EventConfig):
    KIND: ClassVar[str] = "push"
    torque_Nm: tuple[float, ...] = param(
        (8.0,),
        "N·m",
        "signed peak torque per listed joint (one value applies to all)",
        lo=-60,
        hi=60,
    )

    def validate(self, prefix: str = "", source: str = "") -> None:
        super().validate(prefix, source)
        self._check_per_joint("torque_Nm", prefix, source)


@dataclass(frozen=True)
class SpasmEvent(EventConfig):
    KIND: ClassVar[str] = "spasm"
    torque_Nm: tuple[float, ...] = param(
        (6.0,),
        "N·m",
        "pull in the flexor-synergy direction per listed joint (magnitude)",
        lo=0,
        hi=60,
    )
    onset_s: float = param(0.05, "s", "fast onset ramp", lo=0.0, hi=2.0)
    release_s: float = param(0.3, "s", "release ramp before end_s", lo=0.0, hi=10.0)

    def validate(self, prefix: str = "", source: str = "") -> None:
        super().validate(prefix, source)
        self._check_per_joint("torque_Nm", prefix, source)


Event = TremorEvent | ExcessiveEvent | DeviationEvent | PushEvent | SpasmEvent
EVENT_KINDS: dict[str, type[Any]] = {
    c.KIND: c for c in (TremorEvent, ExcessiveEvent, DeviationEvent, PushEvent, SpasmEvent)
}


def any_active(events: Sequence[EventConfig], t: float) -> bool:
    """The anomaly label at time t: any event active."""
    return bool(events) and any(e.start_s <= t < e.end_s for e in events)


@njit("void(f8[::1], f8[::1], f8[::1], f8[:], f8[::1], f8[:], f8[:])")
def _follow_intention(K, D, q_int, q, qd_int, qd, tau):
    """τ = K(q_int − q) + (q̇_int − q̇)D: the arm's pull towards what the person intends."""
    for i in range(K.size):
        tau[i] = K[i] * (q_int[i] - q[i]) + (qd_int[i] - qd[i]) * D[i]


def envelope(t: float, start: float, end: float, ramp_in: float, ramp_out: float) -> tuple[float, float]:
    """w(t), ẇ(t): 0 outside [start, end), quintic ramps inside the window (clamped to its half)."""
    if t < start or t >= end:
        return 0.0, 0.0
    half = 0.5 * (end - start)
    r_in = min(ramp_in, half)
    r_out = min(ramp_out, half)
    if r_in > 0.0 and t - start < r_in:
        w, dw = smoothstep5((t - start) / r_in)
        return w, dw / r_in
    if r_out > 0.0 and end - t < r_out:
        w, dw = smoothstep5((end - t) / r_out)
        return w, -dw / r_out
    return 1.0, 0.0


# --------------------------------------------------------------------------------------------
# The arm and the patient


def human_arm_bodies(body_mass_kg: float, upper_arm_m: float, forearm_m: float) -> list[Body]:
    """The arm's links on the robot's chain (link0..link5): upper arm on link3, forearm and hand
    together on link5 (joint 5 turns them about their own axis); the rest carry a negligible
    mass."""
    tiny = 1e-6
    m_u = UPPER_ARM_FRACTION * body_mass_kg
    m_f = FOREARM_FRACTION * body_mass_kg
    m_h = HAND_FRACTION * body_mass_kg
    z_fh = (m_f * COM_FRACTION * forearm_m + m_h * (forearm_m + HAND_COM_M)) / (m_f + m_h)
    small = ("box", (0.01, 0.01, 0.01))
    return [
        Body("link0", tiny, (0.0, 0.0, 0.0), *small),
        Body("link1", tiny, (0.0, 0.0, 0.0), *small),
        Body("link2", tiny, (0.0, 0.0, 0.0), *small),
        Body("link3", m_u, (0.0, 0.0, -COM_FRACTION * upper_arm_m), "cyl", (0.045, upper_arm_m)),
        Body("link4", tiny, (0.0, 0.0, 0.0), *small),
        Body("link5", m_f + m_h, (0.0, 0.0, -z_fh), "cyl", (0.035, forearm_m + HAND_COM_M)),
    ]


class _Ev:
    """Runtime form of an event (0-based joints, radians, per-joint values expanded)."""

    def __init__(self, cfg: EventConfig) -> None:
        self.cfg = cfg
        self.kind = cfg.KIND
        self.start = cfg.start_s
        self.end = cfg.end_s
        self.joints = [j - 1 for j in cfg.joints]
        n = len(self.joints)

        def per_joint(v: tuple[float, ...]) -> list[float]:
            return list(v) * n if len(v) == 1 else list(v)

        if isinstance(cfg, TremorEvent):
            self.amp = math.radians(cfg.amplitude_deg)
            self.omega = 2.0 * math.pi * cfg.frequency_hz
            self.gain = cfg.gain_Nm_rad
            self.r_in = self.r_out = cfg.ramp_s
        elif isinstance(cfg, DeviationEvent):
            self.values = [math.radians(x) for x in per_joint(cfg.offset_deg)]
            self.gain = cfg.gain_Nm_rad
            self.r_in = self.r_out = cfg.ramp_s
        elif isinstance(cfg, ExcessiveEvent):
            over = math.radians(cfg.overshoot_deg)
            self.values = [
                float(Q_MAX[j]) + over if cfg.direction == "max" else float(Q_MIN[j]) - over
                for j in self.joints
            ]
            self.gain = cfg.gain_Nm_rad
            self.r_in = self.r_out = cfg.ramp_s
        elif isinstance(cfg, PushEvent):
            self.values = per_joint(cfg.torque_Nm)
        elif isinstance(cfg, SpasmEvent):
            self.values = [
                SYNERGY_SIGN[j] * x for j, x in zip(self.joints, per_joint(cfg.torque_Nm), strict=True)
            ]
            self.r_in, self.r_out = cfg.onset_s, cfg.release_s
        else:  # pragma: no cover
            raise TypeError(f"unknown event {cfg!r}")


class Patient:
    """The arm strapped to the robot: ``torque(t, q, qd, out)`` gives the true τ_e (N·m, 5).

    Everything per call writes into preallocated buffers; ``q_int`` and ``qd_int`` hold the
    intention of the last call (without events).
    """

    def __init__(
        self,
        cfg: PatientConfig,
        motion: Motion,
        events: Sequence[EventConfig] = (),
        *,
        upper_arm_m: float = 0.30,
        forearm_m: float = 0.26,
        joint0_rad: float = 0.0,
    ) -> None:
        cfg.validate()
        for e in events:
            e.validate()
        self.cfg = cfg
        self.motion = motion
        self.events = tuple(events)
        self.upper_arm_m = cfg.upper_arm_m or upper_arm_m
        self.forearm_m = cfg.forearm_m or forearm_m
        self._none = cfg.kind == "none"
        self._K = np.array(cfg.K_h_Nm_rad, dtype=np.float64)
        self._D = np.array(cfg.D_h_Nms_rad, dtype=np.float64)
        self._g_scale = 1.0 - cfg.alpha
        bodies = human_arm_bodies(cfg.body_mass_kg, self.upper_arm_m, self.forearm_m)
        self.arm = Dynamics(generate_urdf(self.upper_arm_m, self.forearm_m, links=bodies), joint0_rad)
        ks = np.array(cfg.spastic_k_Nms_rad) * cfg.tone
        self._spastic = [(j, float(ks[j])) for j in range(N) if ks[j] > 0.0]
        self._v_th = cfg.spastic_v_th_rad_s
        runtime = [_Ev(e) for e in self.events]
        self._drive_events = [e for e in runtime if e.kind in ("tremor", "deviation", "excessive")]
        self._force_events = [e for e in runtime if e.kind in ("push", "spasm")]
        self.q_int = np.zeros(N)
        self.qd_int = np.zeros(N)
        self._e = np.empty(N)
        self._out = np.zeros(N)

    def gravity(self, q: Vec) -> Vec:
        """g_h(q): the torque that holds the whole arm against gravity (N·m)."""
        return self.arm.gravity(q)

    def label(self, t: float) -> bool:
        """True while any event is active (the anomaly label of this tick)."""
        return any_active(self.events, t)

    def torque(self, t: float, q: Vec, qd: Vec, out: Vec | None = None) -> Vec:
        """τ_e(t, q, q̇) into ``out`` (or an internal buffer), returned."""
        tau = self._out if out is None else out
        if self._none:
            tau[:] = 0.0
            return tau
        qi, qdi, e = self.q_int, self.qd_int, self._e
        self.motion.at(t, qi, qdi)
        _follow_intention(self._K, self._D, qi, q, qdi, qd, tau)
        for ev in self._drive_events:
            if ev.start <= t < ev.end:
                self._apply_drive(ev, t, q, qd, tau)
        for ev in self._force_events:
            if ev.start <= t < ev.end:
                self._apply_force(ev, t, tau)
        if self._g_scale > 0.0:
            np.multiply(self.arm.gravity(q), self._g_scale, out=e)
            tau -= e
        for j, k in self._spastic:
            v = float(qd[j])
            excess = abs(v) - self._v_th
            if excess > 0.0:
                tau[j] -= math.copysign(k * excess, v)
        return tau

    def _apply_drive(self, ev: _Ev, t: float, q: Vec, qd: Vec, tau: Vec) -> None:
        w, wd = envelope(t, ev.start, ev.end, ev.r_in, ev.r_out)
        if w == 0.0 and wd == 0.0:
            return
        K, D = self._K, self._D
        if ev.kind == "tremor":
            ph = ev.omega * (t - ev.start)
            x = ev.amp * math.sin(ph)
            xd = ev.amp * ev.omega * math.cos(ph)
            for j in ev.joints:
                ke = max(float(K[j]), ev.gain)
                tau[j] += ke * w * x + float(D[j]) * (wd * x + w * xd)
        elif ev.kind == "deviation":
            for j, off in zip(ev.joints, ev.values, strict=True):
                ke = max(float(K[j]), ev.gain)
                tau[j] += ke * w * off + float(D[j]) * wd * off
        else:  # excessive: blend the joint's drive into one towards the target
            for j, target in zip(ev.joints, ev.values, strict=True):
                ke = max(float(K[j]), ev.gain)
                goal = ke * (target - float(q[j])) - float(D[j]) * float(qd[j])
                tau[j] = (1.0 - w) * float(tau[j]) + w * goal

    @staticmethod
    def _apply_force(ev: _Ev, t: float, tau: Vec) -> None:
        if ev.kind == "push":
            p = math.sin(math.pi * (t - ev.start) / (ev.end - ev.start))
        else:
            p, _ = envelope(t, ev.start, ev.end, ev.r_in, ev.r_out)
        for j, x in zip(ev.joints, ev.values, strict=True):
            tau[j] += x * p
