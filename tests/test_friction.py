"""Friction identification (eqs. 38-39): the fit, the sweep, the calibration on the simulator, the file."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from exoapp.backends.sim.sea import friction_magnitude, friction_polynomial
from exoapp.cli import app
from exoapp.config import ControllerConfig, SeaConfig, TrueFrictionConfig, dump_toml
from exoapp.control.friction_calibration import (
    TABLE8_ZETA,
    CalibrationError,
    CalibrationOptions,
    FitSettings,
    FrictionFit,
    JointFit,
    SweepSettings,
    calibrate_friction,
    fit_friction,
    fit_session,
    relative_rms_against,
    sweep_profile,
)
from exoapp.control.impedance import FrictionModel, ImpedanceController
from exoapp.errors import ConfigError, ExoappError
from exoapp.robot.dynamics import Dynamics
from exoapp.runtime.session import RunOptions, run_session

# A shortened sweep for the tests: six speed levels of 4 s (about 26 s of simulated time).
SHORT_SWEEP = SweepSettings(speeds_deg_s=(2.0, 5.0, 10.0, 20.0, 35.0, 60.0), segment_s=4.0)


# --------------------------------------------------------------------------- the least-squares fit


@pytest.mark.parametrize("seed", range(5))
def test_fit_recovers_known_coefficients_from_noisy_data(seed: int) -> None:
    rng = np.random.default_rng(seed)
    zeta = rng.uniform([0.2, -2.0, -1.0], [2.0, 10.0, 2.0])
    n = 4000
    v = rng.uniform(0.02, 1.05, n) * rng.choice([-1.0, 1.0], n)
    f = zeta[0] + zeta[1] * np.abs(v) + zeta[2] * v * v
    tau_f = -f * np.sign(v) + rng.normal(0.0, 0.04, n)  # τ_j − τ_s opposes the motion
    for bins in (0, 24):
        fit = fit_friction(v, tau_f, joint=3, bins=bins)
        assert fit.abar == pytest.approx(zeta[0], abs=0.01)
        assert fit.bbar == pytest.approx(zeta[1], abs=0.05)
        assert fit.cbar == pytest.approx(zeta[2], abs=0.05)
        assert fit.residual_rms_Nm == pytest.approx(0.04, rel=0.1)
        assert fit.samples == n


def test_fit_needs_enough_distinct_speeds() -> None:
    with pytest.raises(CalibrationError, match="joint 4: 2 samples"):
        fit_friction(np.array([0.1, 0.2]), np.array([-1.0, -1.0]), joint=4)
    v = np.full(100, 0.3)  # one speed only: ā, b̄, c̄ are not determined
    with pytest.raises(CalibrationError, match=r"joint 5: .*rank"):
        fit_friction(v, -np.ones(100), joint=5)


def test_best_quadratic_of_the_true_friction_is_within_10_percent() -> None:
    """The sim's true friction must be representable by eq. (38)'s quadratic at all, and its
    least-squares fit over 0-60 deg/s keeps Table 8's static level (ā)."""
    f = TrueFrictionConfig()
    v = np.linspace(1e-3, math.radians(60.0), 2000)
    a, b, c, d = (np.asarray(x) for x in (f.a_Nm, f.b_Nm, f.c_s_rad, f.d_Nms_rad))
    fits = [fit_friction(v, -friction_magnitude(v, a[k], b[k], c[k], d[k])) for k in range(3)]
    rel = relative_rms_against(fits, f.a_Nm, f.b_Nm, f.c_s_rad, f.d_Nms_rad)
    assert max(rel) < 0.06, rel
    for fit, table8 in zip(fits, TABLE8_ZETA, strict=True):
        assert fit.abar == pytest.approx(table8[0], rel=0.05)


# --------------------------------------------------------------------------- the sweep


def test_sweep_holds_each_speed_in_both_directions_and_returns() -> None:
    s = SHORT_SWEEP
    dt = 1e-3
    pos, vel, acc = sweep_profile(s, dt)
    assert len(pos) == pytest.approx(s.duration_s / dt, abs=2)
    assert abs(pos[0]) < 1e-12 and abs(pos[-1]) < 1e-9 and abs(vel[-1]) < 1e-9
    assert np.max(np.abs(pos)) <= math.radians(s.stroke_deg) + 1e-9
    assert np.allclose(np.gradient(pos, dt), vel)
    speeds = np.degrees(np.abs(vel))
    for v in s.speeds_deg_s:
        at = np.isclose(speeds, v, rtol=1e-6)
        assert np.count_nonzero(at & (vel > 0)) > 100 and np.count_nonzero(at & (vel < 0)) > 100, v
    # Rounded corners: acceleration stays bounded by 2 v_max / smooth_s.
    assert np.max(np.abs(acc)) <= 2 * math.radians(60.0) / s.smooth_s * 1.05


def test_sweep_options_round_trip_and_reject_bad_values() -> None:
    s = SweepSettings(speeds_deg_s=(3.0, 30.0), segment_s=5.0, joints=(3, 5))
    assert SweepSettings.from_options(s.to_options()) == s
    with pytest.raises(ExoappError, match="unknown option"):
        SweepSettings.from_options({"speed": 3})
    with pytest.raises(ExoappError, match="speeds_deg_s"):
        SweepSettings.from_options({"speeds_deg_s": [0.0, 10.0]})
    with pytest.raises(ExoappError, match="joints"):
        SweepSettings.from_options({"joints": [2]})


# --------------------------------------------------------------------------- on the simulator


@pytest.fixture(scope="module")
def calibration(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, FrictionFit]:
    root = tmp_path_factory.mktemp("calib")
    out = root / "friction.toml"
    fit = calibrate_friction(CalibrationOptions(out=out, seed=3, sessions_dir=root, sweep=SHORT_SWEEP))
    return out, fit


def test_calibration_recovers_the_simulators_true_friction(calibration: tuple[Path, FrictionFit]) -> None:
    """The paper's procedure on the simulator: the fitted quadratic is within 10 % RMS of the
    simulator's true friction over 0 < |q̇| <= 60 deg/s, on every joint."""
    _, fit = calibration
    f = TrueFrictionConfig()  # the simulator's truth (the calibration never reads it)
    rel = relative_rms_against(fit.joints, f.a_Nm, f.b_Nm, f.c_s_rad, f.d_Nms_rad)
    assert all(r < 0.10 for r in rel), rel


def test_calibration_file_loads_and_records_its_origin(calibration: tuple[Path, FrictionFit]) -> None:
    out, fit = calibration
    model = FrictionModel.load(out)
    zeta = fit.zeta()
    for got, want in zip((model.abar, model.bbar, model.cbar), zeta, strict=True):
        assert got == pytest.approx(want, abs=1e-5)
    data = tomllib.loads(out.read_text(encoding="utf-8"))
    meta = data["fit"]
    assert meta["joints"] == [3, 4, 5] and meta["seed"] == 3
    assert len(meta["residual_rms_Nm"]) == 3 and all(0 < r < 0.2 for r in meta["residual_rms_Nm"])
    assert all(n > 1000 for n in meta["samples"])
    assert all(lo < hi for lo, hi in zip(meta["v_min_rad_s"], meta["v_max_rad_s"], strict=True))
    assert Path(meta["session"]).is_dir() and meta["date"]
    assert not list(out.parent.glob("*.tmp")), "written atomically"


def test_fit_names_the_joint_that_did_not_move(tmp_path: Path) -> None:
    held = run_session(
        RunOptions(mode="hold", duration_s=2.0, scenario=Path("no-patient"), sessions_dir=tmp_path)
    )
    with pytest.raises(CalibrationError, match=r"joint 3: 0 steady samples"):
        fit_session(held, FitSettings())


# --------------------------------------------------------------------------- the file


def test_friction_toml_round_trips(tmp_path: Path) -> None:
    joints = tuple(JointFit(j, 0.5 + j, -1.0 + j, 0.25 * j, 0.05, 1000, 0.02, 1.0) for j in (3, 4, 5))
    path = tmp_path / "f.toml"
    dump_toml(FrictionFit(joints, session="s", seed=1).to_toml(), path)
    m = FrictionModel.load(path)
    assert m.abar == (3.5, 4.5, 5.5) and m.bbar == (2.0, 3.0, 4.0) and m.cbar == (0.75, 1.0, 1.25)


@pytest.mark.parametrize(
    "text",
    [
        "",  # no [friction]
        "[friction]\nabar = [1, 2]\nbbar = [1, 2, 3]\ncbar = [1, 2, 3]\n",  # two values
        "[friction]\nabar = 'x'\nbbar = [1, 2, 3]\ncbar = [1, 2, 3]\n",
        "[friction\nabar = [1, 2, 3]\n",  # not TOML
        "[friction]\nabar = [1, 2, nan]\nbbar = [1, 2, 3]\ncbar = [1, 2, 3]\n",
    ],
)
def test_corrupt_friction_file_is_a_config_error(tmp_path: Path, text: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError, match="friction"):
        FrictionModel.load(path)


def test_missing_friction_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        FrictionModel.load(tmp_path / "nope.toml")


def test_run_with_a_corrupt_friction_file_fails_in_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[friction]\nabar = [1]\n", encoding="utf-8")
    res = CliRunner().invoke(app, ["run", "--duration", "1", "--friction", str(bad), "--quiet"])
    assert res.exit_code == 2
    assert res.output.strip().count("\n") == 0 and "friction" in res.output


def test_calibrate_cli_rejects_bad_speeds_in_one_line(tmp_path: Path) -> None:
    res = CliRunner().invoke(
        app, ["calibrate", "friction", "--out", str(tmp_path / "f.toml"), "--speeds", "2,fast"]
    )
    assert res.exit_code == 2 and "--speeds" in res.output
    assert not (tmp_path / "f.toml").exists()


# --------------------------------------------------------------------------- the compensation


def test_compensation_is_the_polynomial_with_a_smooth_sign() -> None:
    m = FrictionModel((0.8, 1.7, 0.6), (-1.4, 9.9, -0.1), (0.76, 1.6, 0.34), v_eps=0.02)
    rng = np.random.default_rng(0)
    for _ in range(20):
        v = rng.uniform(-1.0, 1.0, 3)
        got = m.torque(v, np.zeros(3))
        want = friction_polynomial(v, np.array(m.abar), np.array(m.bbar), np.array(m.cbar))
        assert np.allclose(got, want * np.abs(np.tanh(v / 0.02)))


@pytest.mark.parametrize("velocity", ["desired", "reference", "measured"])
def test_controller_compensates_with_the_chosen_velocity(velocity: str) -> None:
    from dataclasses import replace

    dyn = Dynamics.for_segments(0.30, 0.26)
    m = FrictionModel((0.8, 1.7, 0.6), (-1.4, 9.9, -0.1), (0.76, 1.6, 0.34))
    cfg = replace(ControllerConfig(), friction_velocity=velocity)
    with_f = ImpedanceController(cfg, dyn, SeaConfig(), m)
    without = ImpedanceController(cfg, dyn, SeaConfig(), None)
    q = np.radians([-20.0, 30.0, 5.0, 50.0, -3.0])
    qd = np.array([0.0, 0.0, 0.3, -0.2, 0.1])
    q_d = q + 0.01
    qd_d = np.array([0.0, 0.0, -0.25, 0.4, 0.15])
    args = (q, qd, np.zeros(3), np.zeros(5), q_d, qd_d, np.zeros(5))
    du = with_f.step(*args).copy() - without.step(*args)
    v = {"desired": qd_d, "measured": qd, "reference": with_f.qd_r}[velocity][2:]
    assert np.allclose(du[:2], 0.0)
    assert np.allclose(du[2:], m.torque(v, np.zeros(3)))


def test_unknown_compensation_velocity_is_a_config_error() -> None:
    from dataclasses import replace

    cfg = replace(ControllerConfig(), friction_velocity="guess")
    with pytest.raises(ConfigError, match="friction_velocity"):
        ImpedanceController(cfg, Dynamics.for_segments(0.30, 0.26), SeaConfig(), None)
