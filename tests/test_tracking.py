"""The tracking experiment (Figure 14): the ``track`` mode, the RMSE rule, ``exoapp eval tracking``."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from exoapp_modes.track import TrackMode
from typer.testing import CliRunner

from exoapp.backends.base import Sensors
from exoapp.cli import app
from exoapp.config import AppConfig
from exoapp.errors import ModeError
from exoapp.eval.tracking import (
    PAPER_RMSE_DEG,
    TrackingOptions,
    TrackingResult,
    run_tracking,
    tracking_rmse_deg,
)
from exoapp.modes.base import ModeContext, Reference
from exoapp.sessions.readers import read_summary, signals_numpy

START = np.radians([-20.0, 30.0, 0.0, 50.0, 0.0])


def _ctx(options: dict[str, Any]) -> ModeContext:
    sensors = Sensors()
    sensors.q[:] = START
    return ModeContext(
        cfg=AppConfig(),
        dynamics=None,  # type: ignore[arg-type]
        dt_s=1e-3,
        sensors=sensors,
        scenario={},
        options=options,
        rng=np.random.default_rng(0),
        log_event=lambda *a, **k: None,
        add_worker=lambda w: None,
        controller=None,  # type: ignore[arg-type]
        friction=None,
        set_controller=lambda c: None,
    )


def _trajectory(options: dict[str, Any], t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    mode = TrackMode()
    mode.enter(_ctx(options))
    ref = Reference()
    out = np.zeros((3, len(t), 5))
    for k, tk in enumerate(t):
        mode.step(float(tk), Sensors(), ref)
        out[0, k], out[1, k], out[2, k] = ref.q_d, ref.qd_d, ref.qdd_d
    return out[0], out[1], out[2]


@pytest.mark.parametrize(
    "options",
    [{}, {"amplitude_deg": [5.0, 10.0, 15.0, 20.0, 5.0], "period_s": 4.0, "phase_deg": 30.0, "ramp_s": 0.5}],
)
def test_track_reference_is_smooth_and_its_derivatives_are_exact(options: dict[str, Any]) -> None:
    dt = 1e-4
    t = np.arange(0.0, 3.0, dt)
    q, qd, qdd = _trajectory(options, t)
    assert np.allclose(q[0], START, atol=1e-12) and np.allclose(qd[0], 0.0) and np.allclose(qdd[0], 0.0)
    assert np.allclose(np.gradient(q, dt, axis=0)[1:-1], qd[1:-1], atol=1e-5)
    # The quintic ramp's jerk steps where it ends; a central difference straddling it is off by ~jerk·dt.
    assert np.allclose(np.gradient(qd, dt, axis=0)[1:-1], qdd[1:-1], atol=1e-2)
    assert np.max(np.abs(qdd)) > 0.1


def test_track_default_is_the_documented_sinusoid() -> None:
    t = np.arange(1.0, 7.0, 1e-3)  # one period after the ramp
    q, qd, _ = _trajectory({}, t)
    amp = np.degrees((q.max(axis=0) - q.min(axis=0)) / 2)
    assert np.allclose(amp, [15.0, 15.0, 15.0, 20.0, 15.0], atol=0.01)
    assert np.allclose(np.degrees(np.abs(qd).max(axis=0)), amp * 2 * math.pi / 6.0, rtol=1e-3)


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"amplitude_deg": 40.0}, "joint 3 would move"),
        ({"period_s": 0.0}, "period_s"),
        ({"amplitude_deg": [1.0, 2.0]}, "amplitude_deg"),
        ({"speed": 1.0}, "unknown option"),
        ({"centre": 0.0, "centre_deg": 0.0}, "not both"),
    ],
)
def test_track_rejects_bad_options(options: dict[str, Any], match: str) -> None:
    with pytest.raises(ModeError, match=match):
        TrackMode().enter(_ctx(options))


# --------------------------------------------------------------------------- the experiment


@pytest.fixture(scope="module")
def experiment(tmp_path_factory: pytest.TempPathFactory) -> TrackingResult:
    """A shortened experiment: a short calibration first (no friction file given), then 9 s runs."""
    root = tmp_path_factory.mktemp("tracking")
    return run_tracking(
        TrackingOptions(
            seed=1,
            sessions_dir=root / "sessions",
            duration_s=9.0,
            calibration_segment_s=2.5,
            calibration_dir=root / "calibration",
        )
    )


def test_eval_calibrates_first_and_compensation_beats_none(experiment: TrackingResult) -> None:
    r = experiment
    assert Path(r.friction_file).is_file() and Path(r.calibration_session).is_dir()
    assert len(r.sessions) == 2 and all(Path(s).is_dir() for s in r.sessions)
    for j in (2, 3, 4):  # joints 3-5, the cable-driven ones
        assert r.with_rmse_deg[j] < r.without_rmse_deg[j], (j + 1, r.with_rmse_deg, r.without_rmse_deg)
    assert all(w <= p for w, p in zip(r.with_rmse_deg, PAPER_RMSE_DEG, strict=True)), r.with_rmse_deg


def test_rmse_rule_leaves_out_the_start_and_the_safe_stop(experiment: TrackingResult) -> None:
    session = Path(experiment.sessions[0])
    sig = signals_numpy(session, ["t", "safety_state", "q_4", "q_d_4"])
    keep = (sig["t"] >= 1.0) & (sig["safety_state"] <= 1)
    assert np.any(sig["safety_state"] > 1), "the session ends with a safe stop"
    e = sig["q_4"][keep] - sig["q_d_4"][keep]
    assert tracking_rmse_deg(session)[3] == pytest.approx(math.degrees(np.sqrt(np.mean(e * e))))
    # summary.json keeps the start (and leaves out the stop the same way): never smaller.
    summary = read_summary(session)["tracking_rmse_deg"]
    assert summary[3] >= tracking_rmse_deg(session, exclude_s=0.0)[3] - 1e-9


def test_eval_tracking_json(experiment: TrackingResult, tmp_path: Path) -> None:
    res = CliRunner().invoke(
        app,
        [
            "eval", "tracking", "--json", "--seed", "1", "--duration", "8",
            "--friction", experiment.friction_file, "--sessions", str(tmp_path),
        ],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    d = json.loads(res.output)
    assert set(d) >= {
        "with_compensation",
        "without_compensation",
        "paper_rmse_deg",
        "friction_file",
        "sessions",
    }
    assert d["paper_rmse_deg"] == list(PAPER_RMSE_DEG)
    w, wo = d["with_compensation"]["rmse_deg"], d["without_compensation"]["rmse_deg"]
    assert len(w) == len(wo) == 5 and all(isinstance(x, float) for x in w + wo)
    assert all(w[j] < wo[j] for j in (2, 3, 4)), (w, wo)
    assert d["friction_file"] == str(Path(experiment.friction_file).resolve())
    assert len(d["sessions"]) == 2 and all(Path(s).parent == tmp_path for s in d["sessions"])


def test_eval_tracking_bad_friction_file_fails_before_any_session(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("not toml [", encoding="utf-8")
    res = CliRunner().invoke(
        app, ["eval", "tracking", "--friction", str(bad), "--sessions", str(tmp_path / "s"), "--quiet"]
    )
    assert res.exit_code == 2 and "friction" in res.output
    assert not (tmp_path / "s").exists()
