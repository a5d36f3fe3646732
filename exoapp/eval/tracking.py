"""The paper's trajectory-tracking experiment (Results, "Interaction Control", Figure 14).

Nobody in the robot; the impedance controller at the paper's gains (config defaults) follows a
predefined sinusoid on all five active joints (mode ``track``), once compensating friction with the
model ``exoapp calibrate friction`` fitted, eq. (39) in (45), and once without, same seed, same
sensor noise, same true friction. Each run is a real session, so its files can be inspected. The
figure of merit is the per-joint RMSE of q − q_d in degrees, leaving out the first second (the
start transient) and the closing safe stop (ticks with ``safety_state`` > 1, the rule
``summary.json``'s ``tracking_rmse_deg`` uses).

If no friction file is given the calibration is run first, with the same seed, into a temporary
folder: the compensation always comes from a calibration, never from the simulator's parameters.
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from exoapp.errors import ExoappError, SessionError

PAPER_RMSE_DEG = (0.613, 0.728, 0.997, 2.143, 0.948)  # Figure 14, joints 1-5
MODE_NAME = "track"
SCENARIO = "no-patient"
DEFAULT_EXCLUDE_S = 1.0
# The experiment's trajectory (docs/control.md): ±15° (elbow ±20°) about the mid-range start pose of
# the no-patient scenario, period 6 s: peak speeds of 16-21 deg/s, a brisk passive exercise.
DEFAULT_TRACK: dict[str, Any] = {
    "amplitude_deg": [15.0, 15.0, 15.0, 20.0, 15.0],
    "period_s": 6.0,
    "ramp_s": 1.0,
}
DEFAULT_DURATION_S = 26.5  # s: 1 s ramp, 4 periods of 6 s, and the closing safe stop


def tracking_rmse_deg(session_dir: Path, exclude_s: float = DEFAULT_EXCLUDE_S) -> list[float]:
    """Per-joint RMSE of q − q_d (deg) from ``signals.parquet``, from ``exclude_s`` on, while the
    mode is in control (``safety_state`` <= 1)."""
    from exoapp.sessions.readers import signals_numpy

    cols = ["t", "safety_state"] + [f"{g}_{i}" for i in range(1, 6) for g in ("q", "q_d")]
    sig = signals_numpy(session_dir, cols)
    keep = (sig["t"] >= exclude_s) & (sig["safety_state"] <= 1)
    if not np.any(keep):
        raise SessionError(
            f"{session_dir}: no ticks after {exclude_s} s with the mode in control",
            hint="the session was shorter than the excluded start, or stopped at once",
        )
    out = []
    for i in range(1, 6):
        e = sig[f"q_{i}"][keep] - sig[f"q_d_{i}"][keep]
        out.append(math.degrees(float(np.sqrt(np.mean(e * e)))))
    return out


@dataclass
class TrackingOptions:
    """``exoapp eval tracking``."""

    seed: int = 0
    friction: Path | None = None  # a calibration TOML; None: calibrate first (same seed)
    sessions_dir: Path = Path("sessions")
    duration_s: float = DEFAULT_DURATION_S
    exclude_s: float = DEFAULT_EXCLUDE_S
    track: dict[str, Any] = field(default_factory=lambda: dict(DEFAULT_TRACK))  # mode options
    backend: str = "sim"
    config: Path | None = None
    overrides: dict[str, Any] = field(default_factory=dict)  # config overrides for both runs
    calibration_segment_s: float | None = None  # per-speed time of the automatic calibration
    calibration_dir: Path | None = None  # where the automatic calibration goes (default: a new temp folder)


@dataclass
class TrackingResult:
    with_rmse_deg: list[float]
    without_rmse_deg: list[float]
    friction_file: str
    sessions: list[str]
    seed: int
    calibration_session: str = ""
    track: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (``exoapp eval tracking --json``)."""
        return {
            "with_compensation": {"rmse_deg": self.with_rmse_deg, "session": self.sessions[0]},
            "without_compensation": {"rmse_deg": self.without_rmse_deg, "session": self.sessions[1]},
            "paper_rmse_deg": list(PAPER_RMSE_DEG),
            "at_or_below_paper": [w <= p for w, p in zip(self.with_rmse_deg, PAPER_RMSE_DEG, strict=True)],
            "friction_file": self.friction_file,
            "calibration_session": self.calibration_session,
            "sessions": self.sessions,
            "seed": self.seed,
            "track": self.track,
        }

    def table(self) -> str:
        """The figures for people: RMSE per joint, both runs and the paper's."""
        head = f"{'RMSE (deg)':<26}" + "".join(f"{'joint ' + str(i):>9}" for i in range(1, 6))

        def row(name: str, xs: list[float] | tuple[float, ...]) -> str:
            return f"{name:<26}" + "".join(f"{x:>9.3f}" for x in xs)

        return "\n".join(
            [
                head,
                row("with compensation", self.with_rmse_deg),
                row("without compensation", self.without_rmse_deg),
                row("paper (Figure 14)", PAPER_RMSE_DEG),
                f"{'at or below the paper':<26}"
                + "".join(
                    f"{'yes' if w <= p else 'NO':>9}"
                    for w, p in zip(self.with_rmse_deg, PAPER_RMSE_DEG, strict=True)
                ),
            ]
        )


Progress = Callable[[str, float, float], None]  # (what, control time s, duration s)


def run_tracking(opts: TrackingOptions, progress: Progress | None = None) -> TrackingResult:
    """Calibrate if needed, then run the trajectory with and without compensation; the RMSEs."""
    from exoapp.control.friction_calibration import (
        CalibrationOptions,
        SweepSettings,
        calibrate_friction,
        with_friction_file,
    )
    from exoapp.control.impedance import FrictionModel
    from exoapp.runtime.session import RunOptions, run_session

    if not (opts.duration_s > opts.exclude_s + 2.0):
        raise ExoappError(
            f"tracking: duration {opts.duration_s} s leaves nothing after the first {opts.exclude_s} s "
            "and the safe stop"
        )

    def bar(what: str) -> Callable[[float, float], None] | None:
        return None if progress is None else (lambda t, total: progress(what, t, total))

    calibration_session = ""
    if opts.friction is None:
        folder = opts.calibration_dir or Path(tempfile.mkdtemp(prefix="exoapp-calibration-"))
        folder.mkdir(parents=True, exist_ok=True)
        sweep = (
            SweepSettings()
            if opts.calibration_segment_s is None
            else SweepSettings(segment_s=opts.calibration_segment_s)
        )
        fit = calibrate_friction(
            CalibrationOptions(
                out=folder / "friction.toml",
                backend=opts.backend,
                seed=opts.seed,
                sessions_dir=folder / "sessions",
                sweep=sweep,
                config=opts.config,
                overrides=opts.overrides,
            ),
            progress=bar("calibrate friction"),
        )
        friction_file = folder / "friction.toml"
        calibration_session = fit.session
    else:
        friction_file = Path(opts.friction)
        FrictionModel.load(friction_file)  # a bad file fails here, before any session
    sessions: list[str] = []
    rmse: list[list[float]] = []
    for label, ff in (("with compensation", str(friction_file.resolve())), ("without compensation", "")):
        run = RunOptions(
            mode=MODE_NAME,
            backend=opts.backend,
            duration_s=opts.duration_s,
            seed=opts.seed,
            scenario=Path(SCENARIO),
            sessions_dir=opts.sessions_dir,
            config=opts.config,
            mode_options=dict(opts.track),
            overrides=with_friction_file(opts.overrides, ff),
        )
        path = run_session(run, progress=bar(label))
        sessions.append(str(path))
        rmse.append(tracking_rmse_deg(path, opts.exclude_s))
    return TrackingResult(
        with_rmse_deg=rmse[0],
        without_rmse_deg=rmse[1],
        friction_file=str(friction_file.resolve()),
        sessions=sessions,
        seed=opts.seed,
        calibration_session=calibration_session,
        track=dict(opts.track),
    )
