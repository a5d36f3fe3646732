"""Active mirroring (plugins/exoapp_modes/mirror.py): a UE-ADL trial through the whole chain, the
session's constraints, speed limiting, and the stream's faults (dropout, jump, NaN)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from exoapp.backends.faults import Fault
from exoapp.control.friction_calibration import CalibrationOptions, SweepSettings, calibrate_friction
from exoapp.data.ueadl import dataset_root
from exoapp.errors import DataError, ModeError
from exoapp.runtime.session import RunOptions, run_session
from exoapp.sessions import readers

NAN = float("nan")
PAPER_RANGE = {"q_min_deg": [-40.0, -10.0, NAN, 0.0, NAN], "q_max_deg": [10.0, 80.0, NAN, 60.0, NAN]}


@pytest.fixture(scope="module")
def friction(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short friction calibration on the simulator (mirroring's SEA joints need compensation)."""
    root = tmp_path_factory.mktemp("mirror-calib")
    out = root / "friction.toml"
    sweep = SweepSettings(speeds_deg_s=(2.0, 5.0, 10.0, 20.0, 35.0, 60.0), segment_s=4.0)
    calibrate_friction(CalibrationOptions(out=out, seed=3, sessions_dir=root, sweep=sweep))
    return out


def _scenario(tmp_path: Path, motion: str, stream: str = "", patient: str = "none") -> Path:
    p = tmp_path / "scenario.toml"
    p.write_text(
        f'name = "mirror-test"\nduration_s = 8.0\n[patient]\nkind = "{patient}"\n[motion]\n{motion}\n'
        f"[stream]\nrate_hz = 100.0\nlatency_s = 0.02\nnoise_deg = 0.2\n{stream}\n"
    )
    return p


def _run(tmp_path: Path, scenario: Path | str, duration: float, **kw: Any) -> tuple[Path, dict[str, Any]]:
    opts = {"predictor": "forward", **kw.pop("mode_options", {})}
    path = run_session(
        RunOptions(
            mode="mirror",
            scenario=scenario,  # type: ignore[arg-type]
            duration_s=duration,
            seed=kw.pop("seed", 0),
            sessions_dir=tmp_path / "s",
            mode_options=opts,
            **kw,
        )
    )
    return path, readers.read_summary(path)


def test_mirroring_a_ueadl_trial_keeps_the_constraints_and_tracks_inside_them(
    tmp_path: Path, friction: Path
) -> None:
    try:
        dataset_root()
    except DataError as e:
        pytest.skip(str(e))
    path, s = _run(
        tmp_path,
        "mirror-ueadl",
        14.0,
        mode_options=PAPER_RANGE,
        overrides={"controller": {"friction_file": str(friction)}},
    )
    assert s["status"] == "complete" and s["stopped_by"] == "end of session"
    m = s["mode_summary"]["mirror"]
    # The trial leaves the range (the elbow reaches past 60 deg): the constraints matter here.
    assert min(m["samples_inside"]) < m["samples"]
    # The plan never commands past the constraints; the arm stays within the safety tolerance.
    assert max(m["max_command_excursion_deg"]) <= 0.05
    assert max(m["max_excursion_deg"]) <= 2.0
    rmse = m["tracking_rmse_deg"]
    assert all(x is not None and math.isfinite(x) for x in rmse)
    assert max(rmse) < 3.0, rmse  # the mirrored intention, inside the constraints
    assert m["refinement"]["failed"] == 0 and m["refinement"]["plans"] >= 1300
    # The figure is in summary.json as written on disk, and recomputable in spirit from the signals.
    on_disk = json.loads((path / "summary.json").read_text())
    assert on_disk["mode_summary"]["mirror"]["tracking_rmse_deg"] == rmse
    sig = readers.signals_numpy(path, ["t", "safety_state", "q_4", "q_d_4"])
    active = sig["safety_state"] <= 1
    assert math.degrees(sig["q_d_4"][active].max()) <= 60.05


def test_a_too_fast_healthy_arm_is_limited_not_followed(tmp_path: Path) -> None:
    # Joint 2 of the healthy arm swings at 30 deg amplitude, period 1.5 s: 126 deg/s peak, while
    # the plan allows 1.5 rad/s (86 deg/s).
    motion = (
        'kind = "sinusoid"\ncentre_deg = [-20.0, 40.0, 0.0, 50.0, 0.0]\n'
        "amplitude_deg = [0.0, 30.0, 0.0, 0.0, 0.0]\nperiod_s = [8.0, 1.5, 8.0, 8.0, 8.0]\nramp_s = 0.5"
    )
    path, s = _run(tmp_path, _scenario(tmp_path, motion), 6.0)
    assert s["stopped_by"] == "end of session", s["safety_events"]
    sig = readers.signals_numpy(path, ["t", "safety_state", "qd_d_2", "qd_2", "q_h_2"])
    active = (sig["safety_state"] <= 1) & (sig["t"] > 1.0)
    v_h = np.abs(np.diff(sig["q_h_2"][::10]) / 0.01)
    assert np.percentile(v_h, 95) > 1.8  # the healthy arm really is faster than allowed
    assert np.abs(sig["qd_d_2"][active]).max() <= 1.5 + 1e-6  # the plan is capped
    assert np.abs(sig["qd_2"][active]).max() <= 1.5 * 1.25  # and the arm follows the cap


def test_stream_dropout_holds_and_resumes(tmp_path: Path) -> None:
    motion = (
        'kind = "sinusoid"\ncentre_deg = [-20.0, 40.0, 0.0, 50.0, 0.0]\n'
        "amplitude_deg = [0.0, 20.0, 0.0, 15.0, 0.0]\nperiod_s = [8.0, 4.0, 8.0, 4.0, 8.0]\nramp_s = 0.5"
    )
    sc = _scenario(tmp_path, motion, "dropout_windows_s = [[3.0, 4.5]]")
    path, s = _run(tmp_path, sc, 7.0)
    kinds = [e["kind"] for e in readers.read_events(path)]
    assert "mirror.stream_lost" in kinds and "mirror.stream_back" in kinds
    assert kinds.index("mirror.stream_lost") < kinds.index("mirror.stream_back")
    sig = readers.signals_numpy(path, ["t", "qd_d_2", "qd_d_4", "qd_2"])
    held = (sig["t"] > 3.0 + 0.25 + 0.3) & (sig["t"] < 4.5)  # stale, then braked to rest
    assert np.abs(sig["qd_d_2"][held]).max() < 1e-6 and np.abs(sig["qd_d_4"][held]).max() < 1e-6
    after = (sig["t"] > 5.0) & (sig["t"] < 6.0)
    assert np.abs(sig["qd_d_2"][after]).max() > 0.1  # mirroring again
    assert s["mode_summary"]["mirror"]["stream"]["lost_events"] == 1


def test_stream_jumps_are_rejected_and_nan_samples_ignored(tmp_path: Path) -> None:
    motion = 'kind = "hold"\nstart_deg = [-20.0, 40.0, 0.0, 50.0, 0.0]'
    faults = [
        Fault("q_h_jump", 2.0, 2.05, joint=2, value=math.radians(40.0)),
        Fault("q_h_nan", 3.0, 3.1, joint=4),
    ]
    path, s = _run(tmp_path, _scenario(tmp_path, motion), 5.0, faults=faults)
    assert s["stopped_by"] == "end of session"
    m = s["mode_summary"]["mirror"]
    assert m["stream"]["jumps_rejected"] >= 1
    assert "mirror.stream_jump" in [e["kind"] for e in readers.read_events(path)]
    sig = readers.signals_numpy(path, ["t", "q_d_2", "q_d_4"])
    q_d2 = np.degrees(sig["q_d_2"][sig["t"] > 1.0])
    assert np.abs(q_d2 - 40.0).max() < 3.0  # the 40 deg glitch never reached the arm (noise: ~1 deg)
    assert np.all(np.isfinite(sig["q_d_4"]))


def test_bad_options_are_refused_before_anything_is_written(tmp_path: Path) -> None:
    motion = 'kind = "hold"'
    for opts, match in (
        ({"q_min_deg": [1, 2, 3]}, "5 numbers"),
        ({"epsilon": 0.9}, "epsilon"),
        ({"speed": 1}, "unknown option"),
    ):
        with pytest.raises(ModeError, match=match):
            _run(tmp_path, _scenario(tmp_path, motion), 1.0, mode_options=opts)
    with pytest.raises(Exception, match="wider than the session range"):
        _run(tmp_path, _scenario(tmp_path, motion), 1.0, mode_options={"q_min_deg": [-120, 0, 0, 0, 0]})
    assert not (tmp_path / "s").exists() or not any((tmp_path / "s").iterdir())
