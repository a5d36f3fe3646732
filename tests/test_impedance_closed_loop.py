"""The Appendix's claim in closed loop: with the controller of eqs. (3), (4), (45), the impedance vector
z of eq. (43) converges to zero and stays there, so the desired impedance (41) holds while a person
interacts with the robot.

Set-up: mode ``hold`` (q_d fixed, the paper's controller through ``run_session``), a healthy subject
who keeps moving joints 1, 2 and 4 away from q_d (sinusoids) and holds 3 and 5 still, and a 6 N·m
push on joint 2 at 4.5 s; several gain sets around the paper's (C_d, K_d, K_z × 0.5 ... × 2) and two
seeds. z is read from ``signals.parquet`` (z_1..z_5), as recorded per tick.

What "z → 0" can mean on a simulated robot with noisy sensors: z never gets below its noise floor
(q̇ noise 5·10⁻³ rad/s plus τ_e noise / (w C_d)), so the checks are relative: after the transient z is
small against the joint speeds the person causes, it decays after the push, and it is far smaller
than with a deliberately broken controller (which the same checks reject).

The Appendix's condition k_g > κ (κ bounds the friction-estimate error) matters: the friction
compensation runs on the calibrated model (a short ``exoapp calibrate friction``), with its velocity
taken from q̇_r (``controller.friction_velocity = "reference"``). With the default ``"desired"``
velocity, q̇_d = 0 in hold mode, so nothing is compensated, κ is the full static friction of the SEA
joints (about 1.75 N·m on the elbow against k_g = 0.2 N·m) and the elbow stays stuck:
:func:`test_without_friction_compensation_the_elbow_breaks_the_claim` shows it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

import exoapp.runtime.session as session_mod
from exoapp.control.friction_calibration import SweepSettings
from exoapp.control.impedance import ImpedanceController
from exoapp.eval.backdrivability import calibrate
from exoapp.runtime.session import RunOptions, run_session
from exoapp.sessions import readers

Vec = NDArray[np.float64]

SCENARIO = """
name = "closed-loop-hold"
description = "A healthy subject moves joints 1, 2, 4 away from a held pose; a push on joint 2."
duration_s = 7.0
[patient]
kind = "healthy"
[motion]
kind = "sinusoid"
centre_deg = [-20.0, 30.0, 0.0, 50.0, 0.0]
amplitude_deg = [10.0, 15.0, 0.0, 15.0, 0.0]
period_s = [4.0, 5.0, 8.0, 4.5, 8.0]
ramp_s = 1.0
[[events]]
kind = "push"
start_s = 4.5
end_s = 4.6
joints = [2]
torque_Nm = 6.0
"""
DURATION_S = 7.0  # s; the end-of-session stop starts at 5.7 s
STEADY_S = (1.5, 4.5)  # s, persistent interaction after the start transient, before the push
PUSH_S = (4.5, 4.8)  # s, the push and its transient
AFTER_S = (4.9, 5.6)  # s, after the push, before the session's stop
MOVED = [0, 1, 3]  # joints 1, 2, 4: the ones the person moves

PAPER_KZ = np.array([1.5, 0.6, 0.7, 4.0, 1.8])
# (C_d, K_d, K_z) factors on the paper's C_d = 10, K_d = 50, K_z = (1.5, 0.6, 0.7, 4.0, 1.8).
GAINS = {
    "paper": (1.0, 1.0, 1.0),
    "all x2": (2.0, 2.0, 2.0),
    "Cd x2, Kd Kz x0.5": (2.0, 0.5, 0.5),
    "all x0.5": (0.5, 0.5, 0.5),
    "Cd x0.5, Kd Kz x2": (0.5, 2.0, 2.0),
}
SEEDS = (0, 1)
# At the corner C_d x0.5 with K_d, K_z x2 (K_d/C_d four times the paper's) z on the elbow reaches
# 0.54 of q̇ for seed 1 (0.5 allowed); seed 0 passes. Kept visible, not loosened, and strict, so a
# fix shows as an unexpected pass.
KNOWN_MISS = {("Cd x0.5, Kd Kz x2", 1): "elbow z/q̇ 0.54 (limit 0.5) at C_d x0.5, K_d K_z x2, seed 1"}
Z_MAX_RAD_S = 0.1  # rad/s, z after the transient stays below this on every joint, every gain set
Z_OVER_QD = 0.5  # z RMS / q̇ RMS on the moved joints, after the transient
DECAY = 0.15  # z₂ RMS after the push / its peak during the push
VS_BROKEN = 0.25  # z RMS / z RMS of the broken controller (same seed and gains), moved joints


class WithoutTauECancellation(ImpedanceController):
    """Broken on purpose: (45) without its −τ_e term, so the person's torque is not cancelled."""

    def step(
        self, q: Vec, qd: Vec, thetad: Vec, tau_e: Vec, q_d: Vec, qd_d: Vec, qdd_d: Vec, s: float = 0.0
    ) -> Vec:
        u = super().step(q, qd, thetad, tau_e, q_d, qd_d, qdd_d, s)
        u += tau_e
        return u


@pytest.fixture(scope="module")
def friction_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short calibration (no-patient sweep, least squares): what the robot would use."""
    sweep = SweepSettings(speeds_deg_s=(3.0, 6.0, 10.0, 16.0, 25.0, 40.0), segment_s=3.0)
    return calibrate(tmp_path_factory.mktemp("calibration"), seed=0, sweep=sweep)


@pytest.fixture(scope="module")
def scenario(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("scenario") / "closed-loop-hold.toml"
    p.write_text(SCENARIO, encoding="utf-8")
    return p


def _gains(factors: tuple[float, float, float]) -> dict[str, Any]:
    c, k, kz = factors
    return {"C_d": [10.0 * c] * 5, "K_d": [50.0 * k] * 5, "K_z": (PAPER_KZ * kz).tolist()}


def _run(
    root: Path, scenario: Path, friction_file: Path, seed: int, controller: dict[str, Any]
) -> dict[str, Any]:
    overrides = {
        "controller": {"friction_file": str(friction_file), "friction_velocity": "reference", **controller},
        "recorder": {"rerun": False},
    }
    path = run_session(
        RunOptions(
            mode="hold",
            scenario=scenario,
            duration_s=DURATION_S,
            seed=seed,
            sessions_dir=root,
            overrides=overrides,
        )
    )
    cols = ["t", "safety_state"] + [f"z_{i}" for i in range(1, 6)] + [f"qd_{i}" for i in range(1, 6)]
    sig = readers.signals_numpy(path, cols)
    t = sig["t"]
    z = np.stack([sig[f"z_{i}"] for i in range(1, 6)], axis=1)
    qd = np.stack([sig[f"qd_{i}"] for i in range(1, 6)], axis=1)

    def rms(x: Vec, span: tuple[float, float]) -> Vec:
        m = (t >= span[0]) & (t < span[1])
        return np.sqrt(np.mean(x[m] ** 2, axis=0))

    before_stop = t < AFTER_S[1]
    push = (t >= PUSH_S[0]) & (t < PUSH_S[1])
    return {
        "z": rms(z, STEADY_S),
        "qd": rms(qd, STEADY_S),
        "z_after": rms(z, AFTER_S),
        "z2_peak": float(np.abs(z[push, 1]).max()),
        "safety_max": int(sig["safety_state"][before_stop].max()),
    }


def _claim_holds(r: dict[str, Any]) -> list[str]:
    """What fails of the claim's checks (empty: it holds)."""
    bad = []
    if r["safety_max"] != 0:
        bad.append(f"safety state {r['safety_max']} before the end")
    if r["z"].max() > Z_MAX_RAD_S:
        bad.append(f"z RMS {r['z'].round(4)} above {Z_MAX_RAD_S} rad/s")
    ratio = r["z"][MOVED] / r["qd"][MOVED]
    if ratio.max() > Z_OVER_QD:
        bad.append(f"z/q̇ on joints 1, 2, 4 = {ratio.round(3)} above {Z_OVER_QD}")
    decay = r["z_after"][1] / r["z2_peak"]
    if decay > DECAY:
        bad.append(f"z₂ after the push / peak = {decay:.3f} above {DECAY}")
    return bad


@pytest.fixture(scope="module")
def broken(tmp_path_factory: pytest.TempPathFactory, scenario: Path, friction_file: Path) -> dict[str, Any]:
    """The paper's gains, seed 0, without the −τ_e cancellation of (45)."""
    mp = pytest.MonkeyPatch()
    mp.setattr(session_mod, "ImpedanceController", WithoutTauECancellation)
    try:
        return _run(tmp_path_factory.mktemp("broken"), scenario, friction_file, 0, _gains(GAINS["paper"]))
    finally:
        mp.undo()


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize(
    "gains",
    list(GAINS),
)
def test_z_converges_and_stays_near_zero(
    request: pytest.FixtureRequest,
    tmp_path: Path,
    scenario: Path,
    friction_file: Path,
    broken: dict[str, Any],
    gains: str,
    seed: int,
) -> None:
    if (gains, seed) in KNOWN_MISS:
        request.applymarker(pytest.mark.xfail(strict=True, reason=KNOWN_MISS[(gains, seed)]))
    r = _run(tmp_path, scenario, friction_file, seed, _gains(GAINS[gains]))
    # Far below the broken controller's z on the joints the person moves (the paper's gains broken;
    # it is the same person and motion whatever the gains).
    assert (r["z"][MOVED] <= VS_BROKEN * broken["z"][MOVED]).all(), (r["z"], broken["z"])
    assert _claim_holds(r) == []


def test_the_checks_reject_a_broken_controller(broken: dict[str, Any]) -> None:
    bad = _claim_holds(broken)
    assert any("z/q̇" in b for b in bad) and any("after the push" in b for b in bad), bad


def test_tiny_k_z_breaks_the_claim(tmp_path: Path, scenario: Path, friction_file: Path) -> None:
    """K_z → 0.01 × the paper's, k_g = 0: nothing drives z back to zero."""
    ctrl = {**_gains((1.0, 1.0, 0.01)), "k_g": 0.0}
    r = _run(tmp_path / "tiny", scenario, friction_file, 0, ctrl)
    paper = _run(tmp_path / "paper", scenario, friction_file, 0, _gains(GAINS["paper"]))
    # With an accurate model the feedforward keeps z small even without feedback; what K_z buys is
    # rejecting what the model does not know: after the push, z₂ decays far more slowly without it.
    assert r["z_after"][1] > 2.0 * paper["z_after"][1], (r["z_after"], paper["z_after"])


def test_without_friction_compensation_the_elbow_breaks_the_claim(
    tmp_path: Path, scenario: Path, friction_file: Path
) -> None:
    """The Appendix needs k_g > κ. In hold mode the default friction velocity (q̇_d = 0) compensates
    nothing; the elbow's static friction then holds it against the person and z₄ stays at
    τ_e/(w C_d) instead of zero, while joints 1-2 (direct drive, no cable friction) still converge."""
    ctrl = {**_gains(GAINS["paper"]), "friction_velocity": "desired"}
    r = _run(tmp_path, scenario, friction_file, 0, ctrl)
    assert r["qd"][3] < 0.01  # the elbow hardly moves: stuck (the q̇ noise is 0.005 rad/s)
    assert r["z"][3] > 0.1
    assert (r["z"][:2] / r["qd"][:2]).max() < Z_OVER_QD
