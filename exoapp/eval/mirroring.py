"""The paper's active-mirroring session (Results, "Active Mirroring Training", Figure 18).

A mildly impaired patient's healthy (left) arm repeats a UE-ADL forward-reach trial (scenario
``mirror-ueadl``: participant ADL001, half speed, motion capture at 100 Hz with 20 ms latency,
0.2° noise and dropouts); the robot on the right arm mirrors it through the predictor, preemptive
tuning and the refinement QP, under the paper's position constraints [-40°, 10°], [-10°, 80°] and
[0°, 60°] on joints 1, 2 and 4 (joints 3 and 5: the default plan range). The friction compensation
comes from a calibration run first with the same seed (as ``exoapp eval tracking`` does), unless a
file is given. The figures are the mode's own (summary.json, ``mode_summary.mirror``):

* ``tracking_rmse_deg``: the robot's joint angles against the mirrored intention at the capture
  time of each stream sample, over samples whose intention lies inside the constraints (1° in);
* ``max_command_excursion_deg`` / ``max_excursion_deg``: how far q_d and the measured q went
  beyond the constraints while the mode was in control.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

SCENARIO = "mirror-ueadl"
PAPER_RANGE_OPTIONS: dict[str, Any] = {
    "q_min_deg": [-40.0, -10.0, float("nan"), 0.0, float("nan")],
    "q_max_deg": [10.0, 80.0, float("nan"), 60.0, float("nan")],
}
Progress = Callable[[str, float, float], None]


def run(
    *,
    seed: int = 0,
    duration_s: float = 60.0,
    predictor: str = "auto",
    friction: Path | None = None,
    sessions_dir: Path = Path("sessions"),
    config: Path | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    from exoapp.control.friction_calibration import CalibrationOptions, calibrate_friction
    from exoapp.control.impedance import FrictionModel
    from exoapp.runtime.session import RunOptions, run_session
    from exoapp.sessions.readers import read_summary

    def bar(what: str) -> Callable[[float, float], None] | None:
        return None if progress is None else (lambda t, total: progress(what, t, total))

    if friction is None:
        folder = Path(tempfile.mkdtemp(prefix="exoapp-calibration-"))
        calibrate_friction(
            CalibrationOptions(out=folder / "friction.toml", seed=seed, sessions_dir=folder / "sessions"),
            progress=bar("calibrate friction"),
        )
        friction = folder / "friction.toml"
    else:
        FrictionModel.load(friction)  # a bad file fails here, before the session
    path = run_session(
        RunOptions(
            mode="mirror",
            scenario=SCENARIO,  # type: ignore[arg-type]
            duration_s=duration_s,
            seed=seed,
            sessions_dir=sessions_dir,
            mode_options={**PAPER_RANGE_OPTIONS, "predictor": predictor},
            overrides={"controller": {"friction_file": str(Path(friction).resolve())}},
            config=config,
        ),
        progress=bar("mirror"),
    )
    s = read_summary(path)
    m = s["mode_summary"]["mirror"]
    return {
        "seed": seed,
        "scenario": SCENARIO,
        "session": str(path),
        "status": s["status"],
        "stopped_by": s.get("stopped_by"),
        "friction": str(friction),
        "predictor": m["predictor"],
        "range_deg": m["range_deg"],
        "tracking_rmse_deg": m["tracking_rmse_deg"],
        "samples_inside": m["samples_inside"],
        "samples": m["samples"],
        "max_command_excursion_deg": m["max_command_excursion_deg"],
        "max_excursion_deg": m["max_excursion_deg"],
        "held_fraction": m["held_fraction"],
        "controller_rmse_deg": s.get("tracking_rmse_deg"),
        "refinement": m["refinement"],
        "config": str(config) if config else None,
        "anomaly_score_mean": s.get("anomaly_score_mean"),  # 0 unless the config enables a detector
        "w_mean": s.get("w_mean"),
    }
