"""The passive following mode in simulation: the task, profiles resumed across sessions (docs/passive.md)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from exoapp.errors import DataError, ExoappError
from exoapp.promp.individualize import Individualizer
from exoapp.promp.profile import PatientProfile

LIFT_S = 0.75  # a short task so that a test session is a few seconds
CYCLE_S = 2 * LIFT_S
SHORT = {
    "lift_s": LIFT_S,
    "lower_s": LIFT_S,
    "n_explore": 3,
    "restarts": 1,
    "max_iterations": 6,
    "eval_repetitions": 1,
    "grid": 40,
    "tol_deg": 0.0,  # run each restart to max_iterations: the test knows where it stands
}


@pytest.fixture(scope="module", autouse=True)
def _needs_data() -> None:
    from exoapp.data.ueadl import dataset_root

    try:
        dataset_root()
    except DataError as e:
        pytest.skip(f"UE-ADL dataset absent: {e}")


def _session(tmp: Path, cycles: int, options: dict[str, Any], **passive: Any) -> dict[str, Any]:
    from exoapp.runtime.session import RunOptions, run_session

    p = run_session(
        RunOptions(
            mode="passive",
            scenario="severe-raise",  # type: ignore[arg-type]
            duration_s=(cycles + 2)
            * CYCLE_S,  # + the warm-up; the last cycle is cut by the end-of-session stop
            seed=0,
            sessions_dir=tmp / "sessions",
            mode_options=options,
            overrides={
                "passive": {**SHORT, **passive, "profiles_dir": str(tmp / "patients")},
                "recorder": {"rerun": False},
            },
        )
    )
    summ = json.loads((p / "summary.json").read_text())
    assert summ["stopped_by"] is None or "end of session" in str(summ["stopped_by"]), summ["stopped_by"]
    return summ["mode_summary"]["passive"]


def test_the_task_lifts_and_lowers_and_counts_only_whole_lifts(tmp_path: Path) -> None:
    s = _session(tmp_path, 3, {"score": "proxy", "refine": False})
    kinds = [c["kind"] for c in s["cycles"]]
    assert kinds == ["baseline", "learn", "learn"]  # the warm-up cycle is not measured
    assert [c.get("k") for c in s["cycles"][1:]] == [1, 2]
    assert s["score_scale"] is not None and s["score_scale"] > 0
    for c in s["cycles"]:
        assert c["rmse_deg"] > 0 and np.isfinite(c["cost"])
    assert s["refine"] is False and s["score_source"] == "proxy"


def test_a_resumed_profile_continues_from_the_saved_distribution(tmp_path: Path) -> None:
    opts = {"patient": "P001", "score": "proxy", "refine": True}
    s1 = _session(tmp_path, 5, opts)  # baseline + 3 exploration + 1 improvement
    assert s1["resumed_from"] is None
    prof = PatientProfile.load(tmp_path / "patients", "P001")
    assert prof.state is not None and len(prof.sessions) == 1
    saved = Individualizer.from_dict(prof.state)
    assert (saved.phase, saved.k) == ("improve", 4)
    assert saved.k == s1["individualization"]["k"]

    s2 = _session(tmp_path, 4, opts)
    # The second session starts from the saved distribution, at the saved iteration.
    assert s2["resumed_from"] == {"phase": "improve", "k": 4}
    assert s2["start_mu_norm"] == pytest.approx(float(np.linalg.norm(saved.current().mu)), rel=1e-12)
    learn = [c for c in s2["cycles"] if c["kind"] == "learn"]
    assert learn[0]["k"] == 5
    assert "baseline" not in [c["kind"] for c in s2["cycles"]]  # the original assistance ran once
    assert s2["score_scale"] == pytest.approx(s1["score_scale"])
    prof2 = PatientProfile.load(tmp_path / "patients", "P001")
    assert len(prof2.sessions) == 2
    after = Individualizer.from_dict(prof2.state or {})
    assert after.k >= 6 and after.phase == "done"  # max_iterations 6 reached in session 2
    assert s2["individualized"] is not None  # the individualized assistance was measured


def test_bad_options_fail_before_anything_is_written(tmp_path: Path) -> None:
    from exoapp.runtime.session import RunOptions, run_session

    for opts, msg in (
        ({"patient": "../x"}, "not valid"),
        ({"score": "magic"}, "score"),
        ({"refine": "yes"}, "refine"),
        ({"bogus": 1}, "unknown option"),
    ):
        with pytest.raises(ExoappError, match=msg):
            run_session(RunOptions(mode="passive", duration_s=1.0, sessions_dir=tmp_path, mode_options=opts))
    assert not any(tmp_path.iterdir())


def test_shortened_eval_refinement_individualizes_better(tmp_path: Path) -> None:
    """Figure 20's comparison on a shortened run (N_s = 8, one restart, a 1.5 s lift): the
    individualized assistance is below the original on all three metrics with refinement, and
    higher without it. The full run (docs/passive.md) is `exoapp eval passive --json`."""
    from exoapp.eval.passive import run

    r = run(
        seed=0, restarts=1, n_explore=8, max_iterations=16, lift_s=1.5, chunk_cycles=22, sessions_dir=tmp_path
    )
    w, wo = r["with_refinement"], r["without_refinement"]
    assert w["original"] == wo["original"]  # the same base in both arms (same seed, no refinement)
    for k in ("rmse_deg", "score", "cost"):
        assert w["normalized"][k] < 1.0, (k, w["normalized"])
        assert w["normalized"][k] < wo["normalized"][k], (k, w["normalized"], wo["normalized"])
    assert w["iterations"] is not None and wo["iterations"] is not None
