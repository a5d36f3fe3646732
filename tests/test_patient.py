"""The simulated patient: drive torque signs, the arm's gravity, spasticity and events."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from exoapp.backends.sim.motion import HoldMotion, SinusoidMotionConfig
from exoapp.backends.sim.patient import (
    COM_FRACTION,
    FOREARM_FRACTION,
    HAND_COM_M,
    HAND_FRACTION,
    SYNERGY_SIGN,
    UPPER_ARM_FRACTION,
    DeviationEvent,
    ExcessiveEvent,
    Patient,
    PatientConfig,
    PushEvent,
    SpasmEvent,
    TremorEvent,
    envelope,
    patient_config_from,
)
from exoapp.errors import ConfigError

Q0 = np.radians([-10.0, 20.0, 5.0, 40.0, 3.0])


def make(kind: str, events: tuple = (), motion=None, **over: object) -> Patient:
    cfg = patient_config_from({"kind": kind, **over})
    return Patient(cfg, motion or HoldMotion(Q0), events)


def test_drive_pulls_towards_intention() -> None:
    p = make("healthy")
    K = np.array(p.cfg.K_h_Nm_rad)
    D = np.array(p.cfg.D_h_Nms_rad)
    for j in range(5):
        for delta in (0.1, -0.05):
            q = Q0.copy()
            q[j] += delta
            tau = p.torque(1.0, q, np.zeros(5)).copy()
            assert np.sign(tau[j]) == -np.sign(delta)
            np.testing.assert_allclose(tau, -K * (q - Q0), atol=1e-12)
        qd = np.zeros(5)
        qd[j] = 0.4
        tau = p.torque(1.0, Q0, qd)
        assert tau[j] == pytest.approx(-D[j] * 0.4)


def test_none_patient_is_zero() -> None:
    p = make("none")
    out = np.full(5, 7.0)
    assert p.torque(0.3, Q0 + 0.2, np.ones(5), out) is out
    assert not out.any()


def _independent_gravity(q: np.ndarray, mass: float, lu: float, lf: float, j0: float = 0.0) -> np.ndarray:
    """∂V/∂q by central differences of the potential of the arm's two segments, from rotations
    written out here (not pinocchio's)."""

    def rx(a: float) -> np.ndarray:
        c, s = math.cos(a), math.sin(a)
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])

    def ry(a: float) -> np.ndarray:
        c, s = math.cos(a), math.sin(a)
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])

    def rz(a: float) -> np.ndarray:
        c, s = math.cos(a), math.sin(a)
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])

    m_u = UPPER_ARM_FRACTION * mass
    m_f, m_h = FOREARM_FRACTION * mass, HAND_FRACTION * mass
    z_fh = (m_f * COM_FRACTION * lf + m_h * (lf + HAND_COM_M)) / (m_f + m_h)

    def potential(x: np.ndarray) -> float:
        r0 = rz(j0)
        shoulder = np.array([0, 0.10, 0]) + r0 @ np.array([0, -0.10, 0])
        r3 = r0 @ rx(x[0]) @ ry(-x[1]) @ rz(x[2])
        upper_com = shoulder + r3 @ np.array([0, 0, -COM_FRACTION * lu])
        elbow = shoulder + r3 @ np.array([0, 0, -lu])
        r5 = r3 @ ry(-x[3]) @ rz(x[4])
        fore_com = elbow + r5 @ np.array([0, 0, -z_fh])
        return 9.81 * (m_u * upper_com[2] + (m_f + m_h) * fore_com[2])

    h = 1e-6
    g = np.zeros(5)
    for i in range(5):
        e = np.zeros(5)
        e[i] = h
        g[i] = (potential(q + e) - potential(q - e)) / (2 * h)
    return g


@pytest.mark.parametrize(("mass", "lu", "lf", "j0"), [(70.0, 0.30, 0.26, 0.0), (95.0, 0.36, 0.30, 0.2)])
def test_gravity_matches_potential_energy(mass: float, lu: float, lf: float, j0: float) -> None:
    cfg = patient_config_from({"kind": "mild", "body_mass_kg": mass, "upper_arm_m": lu, "forearm_m": lf})
    p = Patient(cfg, HoldMotion(Q0), joint0_rad=j0)
    rng = np.random.default_rng(7)
    lo = np.radians([-90, -45, -30, -5, -30])
    hi = np.radians([30, 115, 30, 120, 30])
    for _ in range(10):
        q = rng.uniform(lo, hi)
        np.testing.assert_allclose(p.gravity(q), _independent_gravity(q, mass, lu, lf, j0), atol=2e-4)
    # Arm horizontal forward (90 deg flexion, straight elbow): the shoulder holds m g x_com.
    q = np.radians([0, 90, 0, 0, 0])
    m_u, m_fh = UPPER_ARM_FRACTION * mass, (FOREARM_FRACTION + HAND_FRACTION) * mass
    z_fh = (FOREARM_FRACTION * COM_FRACTION * lf + HAND_FRACTION * (lf + HAND_COM_M)) / (
        FOREARM_FRACTION + HAND_FRACTION
    )
    if j0 == 0.0:
        assert p.gravity(q)[1] == pytest.approx(
            9.81 * (m_u * COM_FRACTION * lu + m_fh * (lu + z_fh)), rel=1e-5
        )


def test_uncarried_weight_loads_the_robot() -> None:
    mild = make("mild")  # alpha = 0.5, at its intention: only the weight term is left
    q = np.radians([-10.0, 60.0, 0.0, 60.0, 0.0])
    p = Patient(mild.cfg, HoldMotion(q))
    np.testing.assert_allclose(p.torque(0.0, q, np.zeros(5)), -0.5 * p.gravity(q), atol=1e-12)
    assert p.torque(0.0, q, np.zeros(5))[1] < 0  # the arm's weight pulls flexion down
    healthy = Patient(make("healthy").cfg, HoldMotion(q))
    np.testing.assert_allclose(healthy.torque(0.0, q, np.zeros(5)), 0.0, atol=1e-12)


def test_severe_spasticity() -> None:
    p = make("severe")
    assert p.cfg.K_h_Nm_rad == (0.0,) * 5 and p.cfg.alpha == 0.0
    q = np.radians([0.0, 0.0, 0.0, 0.0, 0.0])  # arm hanging: no gravity torque
    d = np.array(p.cfg.D_h_Nms_rad)
    for v in (1.0, -1.2):
        qd = np.array([0.0, 0.0, 0.0, v, 0.0])
        tau = p.torque(0.0, q, qd)
        spastic = -2.0 * (abs(v) - 0.35) * math.copysign(1, v)
        assert tau[3] == pytest.approx(-d[3] * v + spastic, abs=1e-6)
        assert np.sign(tau[3]) == -np.sign(v)  # resists the motion
    slow = p.torque(0.0, q, np.array([0.0, 0.2, 0.0, 0.2, 0.0]))
    np.testing.assert_allclose(slow[[1, 3]], -d[[1, 3]] * 0.2, atol=1e-6)  # below v_th
    zero_tone = make("severe", tone=0.0)
    tau = zero_tone.torque(0.0, q, np.array([0.0, 0.0, 0.0, 1.0, 0.0]))
    assert tau[3] == pytest.approx(-d[3])


EVENTS = [
    TremorEvent(start_s=2.0, end_s=4.0, joints=(2, 4), frequency_hz=6.0, amplitude_deg=3.0),
    DeviationEvent(start_s=2.0, end_s=4.0, joints=(2,), offset_deg=(10.0,)),
    ExcessiveEvent(start_s=2.0, end_s=4.0, joints=(2,), direction="min", ramp_s=0.5),
    PushEvent(start_s=2.0, end_s=2.1, joints=(4,), torque_Nm=(8.0,)),
    SpasmEvent(start_s=2.0, end_s=4.0, joints=(2, 4), torque_Nm=(4.0, 6.0)),
]


@pytest.mark.parametrize("kind", ["healthy", "mild", "severe"])
@pytest.mark.parametrize("event", EVENTS, ids=lambda e: e.KIND)
def test_event_changes_torque_only_in_its_window(kind: str, event) -> None:
    motion = SinusoidMotionConfig().build()
    base = make(kind, motion=motion)
    with_ev = make(kind, (event,), motion=motion)
    rng = np.random.default_rng(1)
    ts = np.arange(0.0, 5.0, 0.002)
    diff = np.zeros((len(ts), 5))
    for k, t in enumerate(ts):
        q = Q0 + 0.05 * rng.standard_normal(5)
        qd = 0.2 * rng.standard_normal(5)
        diff[k] = with_ev.torque(t, q, qd) - base.torque(t, q, qd)
        assert with_ev.label(t) == (event.start_s <= t < event.end_s)
    inside = (ts >= event.start_s) & (ts < event.end_s)
    assert not diff[~inside].any()
    others = [j for j in range(5) if j + 1 not in event.joints]
    assert not diff[:, others].any()
    peak = np.abs(diff[inside]).max()
    assert peak > 0.3  # N·m: the event does something, even for a patient without drive
    # Smooth onset: no step at the window's start (the push's half-sine starts at zero too).
    assert np.abs(diff[inside][0]).max() < 0.02 * peak


def test_event_directions() -> None:
    q, qd = Q0.copy(), np.zeros(5)
    for kind in ("healthy", "severe"):
        exc = make(kind, (ExcessiveEvent(start_s=0.0, end_s=10.0, joints=(2,), direction="min"),))
        assert exc.torque(5.0, q, qd)[1] < -5.0  # pushes flexion down, beyond -45 deg
        up = make(kind, (ExcessiveEvent(start_s=0.0, end_s=10.0, joints=(4,), direction="max"),))
        assert up.torque(5.0, q, qd)[3] > 5.0
        dev = make(
            kind,
            (DeviationEvent(start_s=0.0, end_s=10.0, joints=(2, 4), offset_deg=(10.0, -10.0)),),
        )
        tau = dev.torque(5.0, q, qd) - make(kind).torque(5.0, q, qd)
        assert tau[1] > 0 > tau[3]
        spasm = make(kind, (SpasmEvent(start_s=0.0, end_s=10.0, joints=(1, 4), torque_Nm=(5.0,)),))
        tau = spasm.torque(5.0, q, qd) - make(kind).torque(5.0, q, qd)
        assert tau[0] == pytest.approx(SYNERGY_SIGN[0] * 5.0)
        assert tau[3] == pytest.approx(5.0)
    push = make("healthy", (PushEvent(start_s=1.0, end_s=1.2, joints=(3,), torque_Nm=(-6.0,)),))
    tau = push.torque(1.1, q, qd) - make("healthy").torque(1.1, q, qd)
    assert tau[2] == pytest.approx(-6.0)  # the half-sine's peak, mid-window


def test_severe_tremor_uses_least_gain() -> None:
    ev = TremorEvent(
        start_s=0.0, end_s=10.0, joints=(4,), frequency_hz=5.0, amplitude_deg=4.0, gain_Nm_rad=12.0
    )
    p = make("severe", (ev,))
    ts = np.arange(1.0, 2.0, 0.001)
    tau = np.array([p.torque(t, Q0, np.zeros(5))[3] for t in ts])
    base = make("severe").torque(1.0, Q0, np.zeros(5))[3]
    amp = (tau - base).max()
    # K_e A sin + D_h A ω cos: the amplitude is A sqrt(K_e² + (D_h ω)²).
    d4 = p.cfg.D_h_Nms_rad[3]
    expect = math.radians(4.0) * math.hypot(12.0, d4 * 2 * math.pi * 5.0)
    assert amp == pytest.approx(expect, rel=0.02)


def test_envelope_ramps() -> None:
    assert envelope(0.99, 1.0, 2.0, 0.1, 0.1) == (0.0, 0.0)
    assert envelope(2.0, 1.0, 2.0, 0.1, 0.1) == (0.0, 0.0)
    assert envelope(1.5, 1.0, 2.0, 0.1, 0.1) == (1.0, 0.0)
    w, wd = envelope(1.05, 1.0, 2.0, 0.1, 0.1)
    assert w == pytest.approx(0.5) and wd > 0
    w, wd = envelope(1.95, 1.0, 2.0, 0.1, 0.1)
    assert w == pytest.approx(0.5) and wd < 0
    assert envelope(1.1, 1.0, 1.2, 1.0, 1.0)[0] == pytest.approx(1.0)  # ramps clamp to half


@pytest.mark.parametrize(
    ("over", "key"),
    [
        ({"D_h_Nms_rad": [2.0, 2.0, 0.8, 1.5, 0.2]}, "patient.D_h_Nms_rad"),
        ({"kind": "severe", "spastic_k_Nms_rad": [0, 4.0, 0, 0, 0]}, "patient.spastic_k_Nms_rad"),
        ({"K_h_Nm_rad": [30, -1, 8, 25, 5]}, "patient.K_h_Nm_rad"),
        ({"K_h_Nm_rad": [30, 30, 8]}, "patient.K_h_Nm_rad"),
        ({"upper_arm_m": 0.1}, "patient.upper_arm_m"),
        ({"alpha": 1.5}, "patient.alpha"),
        ({"kind": "athlete"}, "patient.kind"),
        ({"stiffness": 3.0}, "patient.stiffness"),
    ],
)
def test_patient_config_rejects(over: dict, key: str) -> None:
    with pytest.raises(ConfigError) as e:
        patient_config_from({"kind": "healthy", **over}, source="s.toml")
    assert e.value.key == key and "s.toml" in str(e.value)


def test_kind_defaults_and_overrides() -> None:
    mild = patient_config_from({"kind": "mild", "alpha": 0.7})
    healthy = PatientConfig()
    assert mild.alpha == 0.7
    np.testing.assert_allclose(mild.K_h_Nm_rad, 0.3 * np.array(healthy.K_h_Nm_rad))
    for kind in ("healthy", "mild", "severe"):
        cfg = patient_config_from({"kind": kind})
        assert max(cfg.D_h_Nms_rad[2], cfg.D_h_Nms_rad[4]) <= 0.5
        assert max(cfg.D_h_Nms_rad[i] for i in (0, 1, 3)) <= 3.0


def test_per_call_cost() -> None:
    events = (TremorEvent(start_s=0.0, end_s=100.0, joints=(2, 4)),)
    p = make("mild", events, motion=SinusoidMotionConfig().build())
    q, qd, out = Q0.copy(), np.full(5, 0.1), np.zeros(5)
    n = 5000
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        for k in range(n):
            p.torque(k * 1e-3, q, qd, out)
        best = min(best, (time.perf_counter() - t0) / n)
    assert best < 100e-6  # measured about 9 us on the dev machine; loose for slow CI
