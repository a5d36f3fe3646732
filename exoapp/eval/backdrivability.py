"""Backdrivability (Table 2: less than 0.7 N·m at 10 °/s) in simulation, transparent mode vs motors off.

The check the paper's Table 2 states: a healthy subject moves every joint at about 10 °/s; the
interaction torque the person needs for it is what the robot's resistance costs them. Two sessions
with the same seed, scenario and motion:

* **transparent**: mode ``transparent`` (eqs. 47-48) with friction compensation from a *calibrated*
  model (never the simulator's true parameters): the TOML given as ``friction_file`` (from
  ``exoapp calibrate friction``), or else a calibration run here first with
  :mod:`exoapp.control.friction_calibration` (:func:`calibrate`), as the paper calibrates: the robot
  alone sweeps joints 3-5, τ_f = τ_j − τ_s is measured by the joint torque sensors and the spring
  potentiometers, and eq. (38) is fitted by least squares.
* **motors off**: the same mode with ``passive = true``: zero torque on every joint. The person then
  carries the robot's links (weight and inertia); on the SEA joints 3-5 the motor side is dragged
  through the spring, so they feel the rotor inertia B as well as the cable friction.

"The interaction torque the person needs" is the τ_e the patient applies to the cuffs, read from
``signals.parquet`` as *measured* (``tau_e_1..5``: the cuff sensors, with their noise of about
0.05 N·m, 1 σ, which is the floor of every RMS figure here), as the robot would see it; not the
simulator's truth. The RMS is taken over the window after the motion's blend-in (``settle_s``)
and before the end-of-session stop (safety state OK or clamped). The speeds reached are reported
from the measured q̇ over the same window.

Library only: ``exoapp eval backdrivability`` is wired by the CLI.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from exoapp.control.impedance import FrictionModel
from exoapp.control.transparent import GAMMA0_DEFAULT, check_gamma0
from exoapp.errors import ExoappError
from exoapp.sessions import readers

if TYPE_CHECKING:
    from exoapp.control.friction_calibration import SweepSettings

Vec = NDArray[np.float64]

LIMIT_NM = 0.7  # N·m, Table 2's backdrivability
SPEED_DEG_S = 10.0  # °/s, Table 2's test speed
TAU_E_NOISE_NM = 0.05  # N·m, the cuff sensors' noise (SensorConfig.tau_e_noise_Nm), the RMS floor
SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "transparent-10dps.toml"
BAND_DEG_S = (8.0, 12.0)  # °/s, "at 10 °/s": the ticks a joint spends at this speed


# ---------------------------------------------------------------------------------------------
# The friction model the compensation uses


def calibrate(sessions_dir: Path, *, seed: int = 0, sweep: SweepSettings | None = None) -> Path:
    """Calibrate the friction as ``exoapp calibrate friction`` does (a no-patient sweep session and
    the least-squares fit of eq. 38, :mod:`exoapp.control.friction_calibration`); return the TOML.

    ``sweep``: a :class:`~exoapp.control.friction_calibration.SweepSettings` (default: the
    calibration's own); a shorter one makes a quicker, coarser calibration for tests.
    """
    from exoapp.control.friction_calibration import CalibrationOptions, SweepSettings, calibrate_friction

    sessions_dir = Path(sessions_dir)
    out = sessions_dir / f"friction-calibration-seed{seed}.toml"
    calibrate_friction(
        CalibrationOptions(
            out=out,
            seed=seed,
            sessions_dir=sessions_dir,
            sweep=sweep if sweep is not None else SweepSettings(),
            overrides={"recorder": {"rerun": False}},
        )
    )
    return out


# ---------------------------------------------------------------------------------------------
# The check


def window_stats(
    session_dir: Path, *, settle_s: float, band_deg_s: tuple[float, float] = BAND_DEG_S
) -> dict[str, Any]:
    """τ_e RMS (measured, N·m) and speeds reached (°/s) per joint over the analysis window."""
    cols = ["t", "safety_state"] + [f"tau_e_{i}" for i in range(1, 6)] + [f"qd_{i}" for i in range(1, 6)]
    sig = readers.signals_numpy(session_dir, cols)
    m = (sig["t"] >= settle_s) & (sig["safety_state"] <= 1)
    # Stop at the first tick of a stop: the compliant hold and release are not the motion.
    stop = np.flatnonzero(sig["safety_state"] >= 2)
    if len(stop):
        m &= sig["t"] < sig["t"][stop[0]]
    if int(m.sum()) < 1000:
        raise ExoappError(
            f"{session_dir}: only {int(m.sum())} ticks in the analysis window",
            hint="run longer than settle_s plus the stop time, and check events.jsonl for a safety stop",
        )
    tau = np.stack([sig[f"tau_e_{i}"][m] for i in range(1, 6)], axis=1)
    qd_deg = np.degrees(np.stack([sig[f"qd_{i}"][m] for i in range(1, 6)], axis=1))
    speed = np.abs(qd_deg)
    lo, hi = band_deg_s
    band = []
    for j in range(5):
        b = (speed[:, j] >= lo) & (speed[:, j] <= hi)
        band.append(float(np.sqrt(np.mean(tau[b, j] ** 2))) if b.sum() >= 100 else None)
    return {
        "window_s": [float(sig["t"][m][0]), float(sig["t"][m][-1])],
        "tau_e_rms_Nm": np.sqrt(np.mean(tau**2, axis=0)).tolist(),
        "tau_e_rms_in_band_Nm": band,
        "tau_e_p99_Nm": np.percentile(np.abs(tau), 99, axis=0).tolist(),
        "speed_rms_deg_s": np.sqrt(np.mean(qd_deg**2, axis=0)).tolist(),
        "speed_mean_abs_deg_s": np.mean(speed, axis=0).tolist(),
        "speed_p95_deg_s": np.percentile(speed, 95, axis=0).tolist(),
        "speed_band_deg_s": [lo, hi],
    }


def backdrivability(
    seed: int = 0,
    duration_s: float = 60.0,
    friction_file: Path | None = None,
    sessions_dir: Path = Path("sessions"),
    *,
    gamma0: float = GAMMA0_DEFAULT,
    scenario: Path = SCENARIO,
    settle_s: float = 4.0,
    friction_velocity: str = "intent",
) -> dict[str, Any]:
    """Run the 10 °/s check in transparent mode and with motors off (same seed); return the figures.

    Returns a dict: ``limit_Nm`` (0.7), ``noise_floor_Nm``, ``friction`` (where the compensation's
    model came from and its ζ̂), and for ``transparent`` and ``motors_off`` each: the session folder,
    ``tau_e_rms_Nm`` (5, the measured interaction torque RMS per joint), ``tau_e_rms_in_band_Nm``
    (the same over the ticks where the joint moved at 8-12 °/s; None if too few), speeds reached
    (``speed_rms_deg_s``, ``speed_mean_abs_deg_s``, ``speed_p95_deg_s``), and ``passes`` (5 bools:
    transparent RMS ≤ 0.7 N·m) and ``improvement`` (motors-off RMS / transparent RMS, per joint).
    Each case also carries ``stopped_by`` (``"end of session"`` unless a safety stop cut it short).

    ``duration_s`` covers both sessions; the sinusoids of ``transparent-10dps`` have periods of 9.4
    and 12.6 s, so 60 s (the default) averages over four to six of them. Without ``friction_file`` a
    full ``exoapp calibrate friction`` runs first (about 110 s of simulated time).
    """
    from exoapp.runtime.session import RunOptions, run_session

    check_gamma0(gamma0)  # before any session runs
    sessions_dir = Path(sessions_dir)
    if friction_file is None:
        friction_file = calibrate(sessions_dir, seed=seed)
        fr_source = "exoapp.control.friction_calibration (no-patient sweep, least squares), run here"
    else:
        fr_source = str(friction_file)
    model = FrictionModel.load(Path(friction_file))
    common: dict[str, Any] = dict(
        scenario=Path(scenario),
        duration_s=duration_s,
        seed=seed,
        realtime=False,
        sessions_dir=sessions_dir,
        overrides={"controller": {"friction_file": str(friction_file)}, "recorder": {"rerun": False}},
    )
    out: dict[str, Any] = {
        "limit_Nm": LIMIT_NM,
        "speed_deg_s": SPEED_DEG_S,
        "noise_floor_Nm": TAU_E_NOISE_NM,
        "seed": seed,
        "duration_s": duration_s,
        "scenario": str(scenario),
        "gamma0": gamma0,
        "friction": {
            "source": fr_source,
            "file": str(friction_file),
            "abar": list(model.abar),
            "bbar": list(model.bbar),
            "cbar": list(model.cbar),
        },
    }
    cases: dict[str, dict[str, Any]] = {
        "transparent": {"gamma0": gamma0, "friction_velocity": friction_velocity},
        "motors_off": {"passive": True},
    }
    for name, mode_options in cases.items():
        path = run_session(RunOptions(mode="transparent", mode_options=mode_options, **common))
        out[name] = {
            "session": str(path),
            "options": mode_options,
            "stopped_by": readers.read_summary(path).get("stopped_by", ""),
            **window_stats(path, settle_s=settle_s),
        }
    tr, off = out["transparent"]["tau_e_rms_Nm"], out["motors_off"]["tau_e_rms_Nm"]
    out["passes"] = [x <= LIMIT_NM for x in tr]
    out["improvement"] = [o / t if t > 0 else math.inf for o, t in zip(off, tr, strict=True)]
    return out
