"""Transparent mode, eqs. (47)-(48): the law's algebra, its options, a session, and backdrivability
(Table 2: less than 0.7 N·m at 10 °/s) against motors off."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from exoapp_modes.transparent import TransparentOptions

import exoapp.control.transparent as tl
from exoapp.config import AppConfig
from exoapp.control.friction_calibration import SweepSettings
from exoapp.control.impedance import FrictionModel
from exoapp.control.transparent import (
    GAMMA0_DEFAULT,
    GAMMA0_MAX,
    GAMMA0_MIN,
    TransparentController,
    check_gamma0,
)
from exoapp.errors import ConfigError
from exoapp.eval.backdrivability import LIMIT_NM, backdrivability, calibrate
from exoapp.robot.dynamics import Dynamics
from exoapp.runtime.session import RunOptions, run_session
from exoapp.sessions import readers

SCENARIOS = Path(__file__).resolve().parents[1] / "exoapp" / "scenarios"
CFG = AppConfig()
# A calibrated-looking model (ζ̂ in the paper's sign), for the algebra only.
FRICTION = FrictionModel((0.8, 1.7, 0.6), (-1.5, 10.0, -1.0), (1.2, 1.5, 1.0))


@pytest.fixture(scope="module")
def dyn() -> Dynamics:
    r = CFG.robot
    return Dynamics.for_segments(r.upper_arm_m, r.forearm_m, r.joint0_rad)


@pytest.fixture(scope="module")
def friction_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short calibration (no-patient sweep, least squares): never the simulator's true friction."""
    sweep = SweepSettings(speeds_deg_s=(3.0, 6.0, 10.0, 16.0, 25.0, 40.0), segment_s=3.0)
    return calibrate(tmp_path_factory.mktemp("calibration"), seed=0, sweep=sweep)


def _law(dyn: Dynamics, **kw: object) -> TransparentController:
    return TransparentController(dyn, CFG.sea, CFG.controller.K_v, dt_s=1e-3, **kw)  # type: ignore[arg-type]


def _states(n: int = 20, seed: int = 0) -> list[tuple[np.ndarray, ...]]:
    rng = np.random.default_rng(seed)
    lo, hi = np.radians(CFG.robot.q_min_deg), np.radians(CFG.robot.q_max_deg)
    return [
        (rng.uniform(lo, hi), rng.normal(0, 0.5, 5), rng.normal(0, 0.5, 3), rng.normal(0, 2.0, 5))
        for _ in range(n)
    ]


# ----------------------------------------------------------------------------------------- the law


def test_without_interaction_the_law_is_gravity_coriolis_and_u_f(dyn: Dynamics) -> None:
    z5 = np.zeros(5)
    for gamma0 in (GAMMA0_MIN, GAMMA0_DEFAULT, GAMMA0_MAX):
        law = _law(dyn, gamma0=gamma0)
        for q, qd, thetad, _ in _states():
            u = law.step(q, qd, thetad, z5, z5, z5, z5).copy()
            expected = dyn.rnea(q, qd, z5).copy()  # C q̇ + g, independently of nle
            expected[2:] -= np.asarray(CFG.controller.K_v) * (thetad - qd[2:])  # u_f, eq. (4)
            np.testing.assert_allclose(u, expected, rtol=1e-12, atol=1e-12)


def test_interaction_term_and_virtual_mass(dyn: Dynamics) -> None:
    """u(τ_e) − u(0) = (M + B̄)q̈₀ − τ_e = (1/γ₀ − 1)τ_e, and (M + B̄)q̈₀ = τ_e/γ₀ (48)."""
    z5 = np.zeros(5)
    Bbar = np.zeros((5, 5))
    Bbar[2:, 2:] = np.diag(CFG.sea.rotor_inertia_kgm2)
    for gamma0 in (0.3, 0.5, 0.8, 1.0):
        law = _law(dyn, gamma0=gamma0)
        for q, qd, thetad, tau_e in _states(seed=1):
            u0 = law.step(q, qd, thetad, z5, z5, z5, z5).copy()
            u = law.step(q, qd, thetad, tau_e, z5, z5, z5).copy()
            np.testing.assert_allclose(u - u0, (1.0 / gamma0 - 1.0) * tau_e, rtol=1e-10, atol=1e-12)
            MB = dyn.mass_matrix(q) + Bbar
            np.testing.assert_allclose(MB @ law.qdd0, tau_e / gamma0, rtol=1e-9, atol=1e-10)


def test_friction_compensation_is_the_calibrated_model_along_the_motion(dyn: Dynamics) -> None:
    z5 = np.zeros(5)
    measured = _law(dyn, friction=FRICTION, friction_velocity="measured")
    intent = _law(dyn, friction=FRICTION, friction_velocity="intent")
    none = _law(dyn)
    out = np.zeros(3)
    for q, qd, thetad, _ in _states(seed=4):  # without a push both velocities are Y(q̇)ζ̂
        base = none.step(q, qd, thetad, z5, z5, z5, z5)[2:].copy()
        v = np.clip(qd[2:], -intent.v_max, intent.v_max)
        np.testing.assert_allclose(
            intent.step(q, qd, thetad, z5, z5, z5, z5)[2:] - base, FRICTION.torque(v, out)
        )
        np.testing.assert_allclose(measured.step(q, qd, thetad, z5, z5, z5, z5)[2:] - base, out)
    for q, qd, thetad, tau_e in _states(seed=2):
        comp = (
            measured.step(q, qd, thetad, tau_e, z5, z5, z5)[2:]
            - none.step(q, qd, thetad, tau_e, z5, z5, z5)[2:]
        )
        v = np.clip(qd[2:], -measured.v_max, measured.v_max)
        np.testing.assert_allclose(comp, FRICTION.torque(v, out), atol=1e-12)
    # Along the motion (the paper's Table 8 sign): +Y(q̇)ζ̂ helps the joint the way it moves.
    qd = np.array([0.0, 0.0, 0.2, -0.2, 0.2])
    q = np.radians([-20.0, 30.0, 0.0, 50.0, 0.0])
    comp = measured.step(q, qd, qd[2:], z5, z5, z5, z5)[2:] - none.step(q, qd, qd[2:], z5, z5, z5, z5)[2:]
    assert (np.sign(comp) == np.sign(qd[2:])).all()
    # Saturated beyond the calibrated range: no runaway from the quadratic's growth.
    fast = qd * 20.0
    c_fast = (
        measured.step(q, fast, fast[2:], z5, z5, z5, z5)[2:]
        - none.step(q, fast, fast[2:], z5, z5, z5, z5)[2:]
    )
    np.testing.assert_allclose(np.abs(c_fast), np.abs(FRICTION.torque(np.sign(fast[2:]) * 0.5, out)))


def test_intent_velocity_helps_a_push_from_rest_with_slope_beta(dyn: Dynamics) -> None:
    """At rest the measured q̇ gives no direction; the person's push does, with slope β on τ_e."""
    z5 = np.zeros(5)
    q = np.radians([-20.0, 30.0, 0.0, 50.0, 0.0])
    intent = _law(dyn, friction=FRICTION, friction_velocity="intent", intent_gain=2.0, gamma0=1.0)
    none = _law(dyn, gamma0=1.0)
    for sign in (1.0, -1.0):
        tau_e = np.zeros(5)
        tau_e[2:] = sign * 1e-3  # small push: the linear range of tanh
        comp = (
            intent.step(q, z5, np.zeros(3), tau_e, z5, z5, z5)[2:]
            - none.step(q, z5, np.zeros(3), tau_e, z5, z5, z5)[2:]
        )
        np.testing.assert_allclose(comp / tau_e[2:], 2.0, rtol=1e-3)
        tau_e[2:] = sign * 1.0  # a firm push: the full Coulomb level ā, in the push's direction
        comp = (
            intent.step(q, z5, np.zeros(3), tau_e, z5, z5, z5)[2:]
            - none.step(q, z5, np.zeros(3), tau_e, z5, z5, z5)[2:]
        )
        assert (np.sign(comp) == sign).all()
        assert (np.abs(comp) <= np.asarray(FRICTION.abar) + 1e-12).all()


def test_passive_is_motors_off(dyn: Dynamics) -> None:
    law = _law(dyn, passive=True, friction=FRICTION)
    for q, qd, thetad, tau_e in _states(5, seed=3):
        assert not law.step(q, qd, thetad, tau_e, q, qd, qd).any()
        assert np.isfinite(law.z).all() and law.w == 1.0


def test_step_allocates_into_the_same_buffers(dyn: Dynamics) -> None:
    law = _law(dyn, friction=FRICTION)
    q, qd, thetad, tau_e = _states(1)[0]
    z5 = np.zeros(5)
    u1 = law.step(q, qd, thetad, tau_e, z5, z5, z5)
    u2 = law.step(q, qd, thetad, tau_e, z5, z5, z5)
    assert u1 is u2 and law.z is law.z


# ------------------------------------------------------------------------------------- options


@pytest.mark.parametrize("bad", [0.0, 0.1, GAMMA0_MIN - 0.01, 1.5, math.nan, math.inf, -0.5])
def test_unsafe_gamma0_is_rejected_with_the_safe_range(bad: float) -> None:
    with pytest.raises(ConfigError) as e:
        TransparentOptions.parse({"gamma0": bad})
    msg = str(e.value)
    assert "gamma0" in msg and f"[{GAMMA0_MIN}, {GAMMA0_MAX}]" in msg and "docs/transparent.md" in msg


@pytest.mark.parametrize(
    ("options", "key"),
    [
        ({"gamma0": "0.5"}, "gamma0"),
        ({"gamma0": True}, "gamma0"),
        ({"friction": "yes"}, "friction"),
        ({"passive": 1}, "passive"),
        ({"friction_velocity": "desired"}, "friction_velocity"),
        ({"intent_gain": 5.0}, "intent_gain"),
        ({"gama0": 0.5}, "gama0"),
    ],
)
def test_bad_options_name_the_key(options: dict[str, object], key: str) -> None:
    with pytest.raises(ConfigError, match=key):
        TransparentOptions.parse(options)


def test_defaults_and_bounds() -> None:
    o = TransparentOptions.parse({})
    assert (o.gamma0, o.friction, o.friction_velocity, o.passive) == (GAMMA0_DEFAULT, True, "intent", False)
    assert check_gamma0(GAMMA0_MIN) == GAMMA0_MIN and check_gamma0(1) == 1.0


def test_bad_gamma0_stops_the_session_before_the_first_tick(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="safe range"):
        run_session(
            RunOptions(
                mode="transparent",
                scenario=SCENARIOS / "hold.toml",
                duration_s=2.0,
                sessions_dir=tmp_path,
                mode_options={"gamma0": 0.1},
                overrides={"recorder": {"rerun": False}},
            )
        )


# ------------------------------------------------------------------------------------ sessions


def test_transparent_session_records_the_training_signals(tmp_path: Path, friction_file: Path) -> None:
    path = run_session(
        RunOptions(
            mode="transparent",
            scenario=SCENARIOS / "transparent-10dps.toml",
            duration_s=4.0,
            sessions_dir=tmp_path,
            overrides={"controller": {"friction_file": str(friction_file)}, "recorder": {"rerun": False}},
        )
    )
    sig = readers.signals_numpy(path)
    assert len(sig["t"]) >= 4000  # 4 s, and the release that lowers the arm after them
    groups = {"q": range(1, 6), "qd": range(1, 6), "tau_e": range(1, 6), "theta": (3, 4, 5)}
    groups |= {"thetad": (3, 4, 5), "z": range(1, 6)}
    for g, idx in groups.items():
        for i in idx:
            assert np.isfinite(sig[f"{g}_{i}"]).all(), f"{g}_{i}"
    for i in range(1, 6):  # no reference: the measured pose is recorded as q_r and q_d
        # (the loop records the sensors after backend.write, the mode saw them before: one tick)
        np.testing.assert_allclose(sig[f"q_d_{i}"], sig[f"q_{i}"], atol=2e-3)
        np.testing.assert_array_equal(sig[f"q_r_{i}"], sig[f"q_d_{i}"])
    assert (sig["w"] == 1.0).all()
    s = readers.read_summary(path)
    assert s["stopped_by"] == "end of session"
    ms = s["mode_summary"]
    assert ms["gamma0"] == GAMMA0_DEFAULT and ms["friction_compensation"] is True
    kinds = [e["kind"] for e in readers.read_events(path)]
    assert "transparent.enter" in kinds and "transparent.no_friction_model" not in kinds


def test_without_a_calibration_it_runs_uncompensated_and_says_so(tmp_path: Path) -> None:
    path = run_session(
        RunOptions(
            mode="transparent",
            scenario=SCENARIOS / "hold.toml",
            duration_s=2.0,
            sessions_dir=tmp_path,
            overrides={"recorder": {"rerun": False}},
        )
    )
    assert readers.read_summary(path)["mode_summary"]["friction_compensation"] is False
    assert "transparent.no_friction_model" in [e["kind"] for e in readers.read_events(path)]


def test_backdrivability_beats_motors_off_and_meets_table_2(tmp_path: Path, friction_file: Path) -> None:
    r = backdrivability(seed=0, duration_s=14.0, friction_file=friction_file, sessions_dir=tmp_path)
    tr, off = np.array(r["transparent"]["tau_e_rms_Nm"]), np.array(r["motors_off"]["tau_e_rms_Nm"])
    assert (tr < off).all(), (tr, off)
    assert (tr <= LIMIT_NM).all() and all(r["passes"]), tr
    # Motors off, the person carries the robot: far above the limit on the shoulder and the elbow.
    assert (off[[0, 1, 3]] > 2 * LIMIT_NM).all(), off
    # The subject really moved every joint in both cases (the intended mean speed is 6.4 °/s; joint
    # 5 sticks and slips in the Stribeck friction, most of all with motors off).
    for case in ("transparent", "motors_off"):
        mean_speed = np.array(r[case]["speed_mean_abs_deg_s"])
        assert (mean_speed > 3.0).all(), (case, mean_speed)
    assert r["friction"]["file"] == str(friction_file)


def test_gamma0_floor_is_stable_with_a_stiff_arm_and_below_it_is_not(
    tmp_path: Path, friction_file: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """At the floor the three-times-stiffer arm moves without a safety stop; at γ₀ = 0.1 (allowed
    here only by lowering the floor) the same arm drives joint 3 past its velocity limit."""
    opts = dict(
        scenario=SCENARIOS / "transparent-stiff.toml",
        duration_s=6.0,
        sessions_dir=tmp_path,
        overrides={"controller": {"friction_file": str(friction_file)}, "recorder": {"rerun": False}},
    )
    ok = run_session(RunOptions(mode="transparent", mode_options={"gamma0": GAMMA0_MIN}, **opts))  # type: ignore[arg-type]
    assert readers.read_summary(ok)["stopped_by"] == "end of session"
    monkeypatch.setattr(tl, "GAMMA0_MIN", 0.01)
    bad = run_session(RunOptions(mode="transparent", mode_options={"gamma0": 0.1}, **opts))  # type: ignore[arg-type]
    assert "velocity" in readers.read_summary(bad)["stopped_by"]
