"""Every safety event triggers, stops the robot safely and is recorded (events, flags, summary).

Each case runs a real session in the simulator (fast clock, the recorder process, the files), with
the fault made either physically (a patient's push), by a misbehaving mode, or by corrupting what
the sensors report (exoapp.backends.faults).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from exoapp.backends.base import Sensors
from exoapp.backends.faults import Fault
from exoapp.control.safety import Flag, State
from exoapp.modes.base import Mode, ModeContext, Reference
from exoapp.runtime.session import RunOptions, run_session
from exoapp.sessions import readers


class GoTo(Mode):
    """Moves q_d smoothly from the start pose to a target (deg) over 1 s: a mode gone wrong."""

    name = "goto"
    target_deg: tuple[float, ...] = (0.0,) * 5

    def enter(self, ctx: ModeContext) -> None:
        self.q0 = ctx.sensors.q.copy()
        self.q1 = np.radians(self.target_deg)

    def step(self, t: float, sensors: Sensors, ref: Reference) -> None:
        a = min(1.0, t)
        s = a * a * (3 - 2 * a)
        ref.q_d[:] = self.q0 + s * (self.q1 - self.q0)
        ref.q_r[:] = ref.q_d
        ref.qd_d[:] = 0.0


def _run(tmp_path: Path, **kw: Any) -> tuple[Path, dict[str, Any], dict[str, np.ndarray]]:
    if "scenario" not in kw:  # no patient: the robot alone, so only the fault under test acts
        kw["scenario"] = tmp_path / "no-patient.toml"
        kw["scenario"].write_text('name = "no-patient"\n[patient]\nkind = "none"\n')
    opts = RunOptions(sessions_dir=tmp_path / "s", duration_s=kw.pop("duration_s", 4.0), seed=1, **kw)
    path = run_session(opts)
    cols = (
        ["t", "safety_state", "safety_flags"]
        + [f"u_{i}" for i in range(1, 6)]
        + [f"q_{i}" for i in range(1, 6)]
        + [f"qd_{i}" for i in range(1, 6)]
    )
    return path, readers.read_summary(path), readers.signals_numpy(path, cols)


def _assert_stopped_safely(
    summary: dict[str, Any],
    sig: dict[str, np.ndarray],
    flag: Flag,
    kind: str,
    *,
    within_s: float,
    estop: bool = False,
) -> None:
    kinds = [e["kind"] for e in summary["safety_events"]]
    assert kind in kinds, kinds
    first = next(e for e in summary["safety_events"] if e["kind"] == kind)
    bits = sig["safety_flags"].astype(int)
    flagged = np.nonzero(bits & int(flag))[0]
    assert len(flagged) > 0, "the flag is recorded in signals.parquet"
    t = sig["t"]
    state = sig["safety_state"]
    if estop:  # torque off in the same tick, and the session ends there
        off = state == State.ESTOPPED
        assert off.any() and off[-1]
        assert t[np.argmax(off)] - first["t"] <= 0.002
        assert np.abs(np.stack([sig[f"u_{i}"] for i in range(1, 6)], 1)[off]).max() == 0.0
        return
    stopped = np.nonzero(state == State.STOPPED)[0]
    assert len(stopped) > 0, "reached the compliant hold"
    t_stop = t[stopped[0]]
    assert t_stop - first["t"] <= within_s, (t_stop, first["t"])
    u_end = np.array([sig[f"u_{i}"][-1] for i in range(1, 6)])
    assert np.abs(u_end).max() < 1e-9, "torque ramped down to zero"
    # The compliant hold keeps the arm from dropping: no joint moves fast during the stop.
    during = (t >= first["t"]) & (state >= State.STOPPING)
    qd = np.stack([sig[f"qd_{i}"] for i in range(1, 6)], 1)[during]
    assert np.abs(qd).max() < 3.0
    assert summary["status"] == "complete"


def test_range_of_motion_stop(tmp_path: Path) -> None:
    class PastTheLimit(GoTo):
        target_deg = (-10.0, 20.0, 0.0, 135.0, 0.0)  # joint 4 beyond Table 3's 120 deg

    _, s, sig = _run(tmp_path, mode=PastTheLimit, overrides={"safety": {"wall_K_Nm_rad": 0.0}})
    _assert_stopped_safely(s, sig, Flag.ROM, "safety.rom", within_s=0.3)
    assert 0 < s["rom_violation_max_deg"][3] < 10.0


def test_soft_wall_holds_a_mode_inside_the_range(tmp_path: Path) -> None:
    class PastTheLimit(GoTo):
        target_deg = (-10.0, 20.0, 0.0, 135.0, 0.0)

    _, s, sig = _run(tmp_path, mode=PastTheLimit)
    kinds = [e["kind"] for e in s["safety_events"]]
    assert "safety.rom_soft" in kinds and "safety.rom" not in kinds
    assert max(sig["q_4"]) < math.radians(120.0 + 3.0)


def test_self_collision_pair_limit(tmp_path: Path) -> None:
    class IntoTheFrame(GoTo):
        target_deg = (28.0, -28.0, 0.0, 30.0, 0.0)  # adducted and extended: upper arm into frame

    _, s, sig = _run(tmp_path, mode=IntoTheFrame, overrides={"safety": {"wall_K_Nm_rad": 0.0}})
    _assert_stopped_safely(s, sig, Flag.COLLISION, "safety.collision", within_s=0.3)


PUSH = """name = "push-at-1s"
[patient]
kind = "healthy"
[motion]
kind = "hold"
start_deg = [-10.0, 20.0, 0.0, 60.0, 0.0]
[[events]]
kind = "push"
start_s = 1.0
end_s = 1.1
joints = [4]
torque_Nm = 8.0
"""


def _push(tmp_path: Path) -> Path:
    p = tmp_path / "push.toml"
    p.write_text(PUSH)
    return p


def test_velocity_limit(tmp_path: Path) -> None:
    _, s, sig = _run(
        tmp_path,
        scenario=_push(tmp_path),
        overrides={"robot": {"qd_max_rad_s": [2.0, 2.0, 2.5, 0.08, 3.0]}},
        duration_s=3.0,
    )
    _assert_stopped_safely(s, sig, Flag.VELOCITY, "safety.velocity", within_s=0.3)


def test_excessive_interaction_torque_stops(tmp_path: Path) -> None:
    _, s, sig = _run(
        tmp_path, scenario=_push(tmp_path), overrides={"safety": {"tau_e_max_Nm": [3.0] * 5}}, duration_s=3.0
    )
    _assert_stopped_safely(s, sig, Flag.TAU_E, "safety.tau_e", within_s=0.3)


def test_torque_saturation_clamps_and_is_recorded(tmp_path: Path) -> None:
    _, s, sig = _run(tmp_path, overrides={"robot": {"tau_max_Nm": [1.0] * 5}}, duration_s=2.0)
    assert "safety.torque_sat" in [e["kind"] for e in s["safety_events"]]
    u = np.stack([sig[f"u_{i}"] for i in range(1, 6)], 1)
    assert np.abs(u).max() <= 1.0 + 1e-12
    assert np.any(sig["safety_state"] == State.CLAMPED)


@pytest.mark.parametrize(
    ("fault", "flag", "kind"),
    [
        (Fault("stale", 1.0, joint=3), Flag.STALE, "safety.stale"),
        (Fault("nan", 1.0, joint=2), Flag.NONFINITE, "safety.nonfinite"),
        (Fault("jump", 1.0, 1.001, joint=4, value=0.2), Flag.IMPLAUSIBLE, "safety.implausible"),
        (Fault("device_fault", 1.0, joint=5), Flag.BACKEND_FAULT, "safety.backend_fault"),
    ],
)
def test_sensor_faults_stop(tmp_path: Path, fault: Fault, flag: Flag, kind: str) -> None:
    _, s, sig = _run(tmp_path, faults=[fault], duration_s=3.0)
    # Stale: detected once the data is older than stale_s (10 ms).
    _assert_stopped_safely(s, sig, flag, kind, within_s=0.3)
    first = next(e for e in s["safety_events"] if e["kind"] == kind)
    assert 1.0 <= first["t"] <= 1.0 + 0.02


def test_emergency_stop_input_cuts_torque_at_once(tmp_path: Path) -> None:
    _, s, sig = _run(tmp_path, faults=[Fault("estop_input", 1.0)], duration_s=3.0)
    _assert_stopped_safely(s, sig, Flag.ESTOP, "safety.estop", within_s=0.0, estop=True)


class RaiseArm(GoTo):
    target_deg = (-20.0, 45.0, 15.0, 70.0, 15.0)  # the shoulder raised, the elbow bent


def test_the_end_lowers_the_arm_slowly_before_the_drives_go_off(tmp_path: Path) -> None:
    """An empty robot at the end of a session with the shoulder raised: the release lowers it, no
    joint faster than the release speed (and the few ticks its governor takes to react), and the
    session ticks on past its duration until the arm is down. Ramping the damping out with the
    gravity compensation, as before 2026-12-22, swung this shoulder down at 2.3 rad/s."""
    from exoapp.config import AppConfig

    v = AppConfig().safety.release_speed_rad_s
    path, s, sig = _run(tmp_path, mode=RaiseArm, duration_s=3.0)
    kinds = [e["kind"] for e in readers.read_events(path)]
    assert "safety.released" in kinds and "safety.release_timeout" not in kinds, kinds
    stopped = sig["safety_state"] == State.STOPPED
    qd = np.abs(np.stack([sig[f"qd_{i}"] for i in range(1, 6)], 1))
    assert qd[stopped].max() < 1.5 * v, qd[stopped].max(axis=0)
    q2 = np.degrees(sig["q_2"])
    assert q2[np.argmax(stopped)] > 35.0 and q2[-1] < 10.0  # the shoulder came down
    assert np.abs([sig[f"u_{i}"][-1] for i in range(1, 6)]).max() == 0.0  # then the drives went off
    assert sig["t"][-1] > 3.5 and s["status"] == "complete"
    # summary.json's hold: the same fastest speeds, from the hold's first tick to the end
    from exoapp.sessions.summary import STOPPED_STATE

    assert STOPPED_STATE == State.STOPPED
    np.testing.assert_allclose(s["hold"]["qd_max_rad_s"], qd[stopped].max(axis=0), rtol=1e-6)
    assert s["hold"]["duration_s"] == pytest.approx(sig["t"][-1] - sig["t"][np.argmax(stopped)] + 1e-3)


def test_a_release_that_takes_too_long_ramps_out_damped_and_says_so(tmp_path: Path) -> None:
    path, _, sig = _run(tmp_path, mode=RaiseArm, duration_s=3.0, overrides={"safety": {"release_max_s": 1.0}})
    events = readers.read_events(path)
    kinds = [e["kind"] for e in events]
    assert kinds.index("safety.release_timeout") < kinds.index("safety.released"), kinds
    timeout = next(e for e in events if e["kind"] == "safety.release_timeout")
    assert "ramping it out" in timeout["message"]
    assert np.abs([sig[f"u_{i}"][-1] for i in range(1, 6)]).max() == 0.0
    # release_max_s, then the last ramp (release_s) and the settling time: no longer
    assert sig["t"][-1] - timeout["t"] < 1.0 + 0.25 + 0.01


def test_hold_is_stable_on_the_seas(tmp_path: Path) -> None:
    """A stop while the SEA joints move fast ends in a calm hold: the hold damps each joint where its
    torque acts (motor velocity on joints 3-5). Damping the link velocity through the spring made
    the motor-spring mode oscillate with growing amplitude in the hold (found in a mirroring run)."""
    faults = [Fault("tau_e_offset", 1.6, 1.7, joint=1, value=50.0)]  # a stop at 1.6 s, mid-swing
    path, s, _ = _run(
        tmp_path,
        mode="track",
        mode_options={"amplitude_deg": [0.0, 0.0, 20.0, 25.0, 20.0], "period_s": 2.0, "ramp_s": 0.5},
        faults=faults,
        duration_s=4.0,
    )
    assert "safety.tau_e" in [e["kind"] for e in s["safety_events"]]
    sig = readers.signals_numpy(
        path, ["t", "safety_state", "qd_3", "qd_4", "qd_5", "tau_s_3", "tau_s_4", "tau_s_5"]
    )
    stopped = sig["safety_state"] == State.STOPPED
    t_hold = sig["t"][np.argmax(stopped)]
    # The hold while its torque ramps down (release_s = 1 s); after that the drives are off.
    hold = stopped & (sig["t"] < t_hold + 0.9)
    assert hold.sum() > 500
    qd = np.abs(np.stack([sig[f"qd_{i}"] for i in (3, 4, 5)], 1)[hold])
    tau_s = np.abs(np.stack([sig[f"tau_s_{i}"] for i in (3, 4, 5)], 1)[hold])
    assert qd.max() < 1.0, qd.max(axis=0)
    n = len(qd) // 4
    assert tau_s[-n:].max() <= tau_s[:n].max() + 0.5  # no growing oscillation


@pytest.mark.parametrize(("field", "index"), [("age_q_s", 0), ("age_theta_s", 1), ("age_tau_e_s", 4)])
def test_sensor_data_of_unknown_age_is_stale(field: str, index: int) -> None:
    """A NaN age stops like an old one, wherever it is: Python's max() passes over a NaN that is
    not first, so the check must not rest on the maximum alone."""
    from exoapp.config import AppConfig
    from exoapp.control.safety import Safety, SafetyLimits
    from exoapp.robot.dynamics import Dynamics

    events: list[tuple[str, str]] = []
    safety = Safety(
        SafetyLimits.from_config(AppConfig()),
        Dynamics.for_segments(0.3, 0.26),
        1e-3,
        lambda kind, message, **_: events.append((kind, message)),
    )
    s = Sensors()
    s.q[:] = np.radians([0.0, 10.0, 0.0, 30.0, 0.0])  # inside every range and pair limit
    u = np.zeros(5)
    safety.apply(0.0, s, u)
    assert safety.state == State.OK and not safety.flags & Flag.STALE
    getattr(s, field)[index] = math.nan
    safety.apply(1e-3, s, u)
    assert safety.flags & Flag.STALE
    assert safety.state == State.STOPPING
    assert ("safety.stale", "sensor data of unknown age (NaN)") in events


def test_compiled_checks_match_a_plain_numpy_reading_of_them() -> None:
    """_screen (the per-tick checks, compiled) against the checks written plainly in numpy, on
    random sensor values with NaN, inf, old and NaN ages, jumps and pairs near their limits."""
    from exoapp.config import AppConfig
    from exoapp.control import safety as sf

    cfg = AppConfig()
    lim = sf.SafetyLimits.from_config(cfg)
    pairs = [(p.i, p.j, p.a, p.b, math.radians(p.c_deg), math.hypot(p.a, p.b)) for p in lim.pairs]
    pair_ij = np.array([p[:2] for p in pairs], dtype=np.int64).reshape(-1, 2)
    pair_abcn = np.array([p[2:] for p in pairs], dtype=float).reshape(-1, 4)
    soft_lo = np.ascontiguousarray(lim.q_min + lim.soft_margin)
    soft_hi = np.ascontiguousarray(lim.q_max - lim.soft_margin)
    qd_max, tau_e_max = np.ascontiguousarray(lim.qd_max, float), np.ascontiguousarray(lim.tau_e_max, float)
    rng = np.random.default_rng(7)
    seen = 0
    for _ in range(4000):
        q = rng.uniform(lim.q_min - 0.1, lim.q_max + 0.1)
        qd, tau_e = rng.normal(0, 1.5, 5), rng.normal(0, 10, 5)
        thd, u = rng.normal(0, 1, 3), rng.normal(0, 20, 5)
        ages = [rng.exponential(0.004, n) for n in (5, 3, 5)]
        q_prev = q + rng.normal(0, 0.05, 5)
        for x in (q, qd, tau_e, thd, u, *ages):
            if rng.random() < 0.03:
                x[rng.integers(x.size)] = rng.choice([np.nan, np.inf, -np.inf])
        have_prev = bool(rng.random() < 0.9)
        acc = np.zeros(5)
        found, dmin = sf._screen(
            q, qd, tau_e, thd, u, *ages, q_prev, have_prev, lim.jump, qd_max, tau_e_max,
            soft_lo, soft_hi, lim.stale_s, acc, pair_ij, pair_abcn, lim.soft_margin,
        )  # fmt: skip
        finite = all(np.isfinite(x).all() for x in (q, qd, tau_e, thd, u))
        all_ages = np.concatenate(ages)
        stale = bool(np.isnan(all_ages).any() or np.nanmax(all_ages) > lim.stale_s)
        expect = (0 if finite else sf._K_NONFINITE) | (sf._K_STALE if stale else 0)
        if finite:
            if have_prev and np.abs(q - q_prev).max() > lim.jump:
                expect |= sf._K_JUMP
            if (np.abs(qd) - qd_max).max() > 0:
                expect |= sf._K_VELOCITY
            if (np.abs(tau_e) - tau_e_max).max() > 0:
                expect |= sf._K_TAU_E
            if any(-(a * q[i] + b * q[j] - c) / n < lim.soft_margin for i, j, a, b, c, n in pairs):
                expect |= sf._K_PAIR
            assert dmin == min((q - soft_lo).min(), (soft_hi - q).min())
            np.testing.assert_array_equal(acc, qd)
        else:
            np.testing.assert_array_equal(acc, 0.0)
        assert found == expect
        seen |= found
    assert seen == 63  # every check fired somewhere
