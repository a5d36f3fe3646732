"""The worker process and its shared-memory mailboxes (exoapp/runtime/worker_proc.py), and the
mirroring planner running in one under --realtime."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from exoapp.config import without_overrun_stop
from exoapp.errors import ExoappError
from exoapp.runtime.session import RunOptions, run_session
from exoapp.runtime.worker_proc import Mailbox, ProcessWorker
from exoapp.sessions import readers

# The two safety rules a stalled host can trip in a realtime session that is otherwise right: the
# control thread late 20 ticks in a row (loop.overrun_burst), and a planner process that sent no
# plan for 0.25 s (PlanFeed). On this project's VMs a vCPU can stop for that long (a clean-clone
# run on a host a third as fast as usual tripped each once); the session then stops the robot
# safely, as it should. These tests are about the worker processes, so the overrun rule is set
# out of reach (config.NO_OVERRUN_STOP; a stalling host once tripped it in all three tries of
# two tests, and tests/test_faults.py covers it). A planner stop is rerun, up to REALTIME_TRIES
# sessions; any other stop, or the same stop every time, fails the test.
HOST_TIMING_STOPS = ("deadlines in a row", "no plan for")
REALTIME_TRIES = 3


def run_realtime(opts: RunOptions) -> tuple[Path, dict[str, Any]]:
    """Run a realtime session; rerun it while it stopped on a host-timing rule (above)."""
    why: list[str] = []
    opts = dataclasses.replace(opts, overrides=without_overrun_stop(opts.overrides))
    for i in range(REALTIME_TRIES):
        o = dataclasses.replace(opts, sessions_dir=Path(opts.sessions_dir) / f"try{i}")
        path = run_session(o)
        s = readers.read_summary(path)
        if not any(m in (s.get("stopped_by") or "") for m in HOST_TIMING_STOPS):
            break
        why.append(s["stopped_by"])
    s["host_timing_retries"] = why  # shown by a failing assert beside the safety events
    return path, s


def test_a_read_during_a_write_is_dropped_not_torn() -> None:
    box = Mailbox({"a": (3,), "b": (2, 2)})
    peer = Mailbox(box.spec, name=box.name)  # the other side, attached by name
    dest = peer.empty_like()
    f = box.begin()
    f["a"][:] = [1.0, 2.0, 3.0]
    assert peer.read_into(dest) is None  # a write is in progress
    f["b"][:] = 7.0
    box.end()
    seq = peer.read_into(dest)
    assert seq is not None
    np.testing.assert_array_equal(dest["a"], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(dest["b"], np.full((2, 2), 7.0))
    assert peer.read_into(dest, seq) is None  # nothing new
    peer.close()
    box.close()


def test_a_worker_process_answers_and_reports_its_errors() -> None:
    events: list[str] = []
    w = ProcessWorker(
        "echo",
        "exoapp.runtime.worker_proc:echo",
        {"fail_after": 40},
        {"x": (3,)},
        {"y": (3,), "n": (1,)},
        0.005,
        lambda kind, msg, **kw: events.append(kind),
    )
    try:
        f = w.inbox.begin()
        f["x"][:] = [1.0, -2.0, 0.5]
        w.inbox.end()
        out = w.outbox.empty_like()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 10.0:
            if w.outbox.read_into(out) is not None and out["n"][0] > 3:
                break
            time.sleep(0.01)
        np.testing.assert_array_equal(out["y"], [2.0, -4.0, 1.0])
        t0 = time.monotonic()
        while w.error is None and time.monotonic() - t0 < 10.0:
            time.sleep(0.02)
        assert w.error is not None and "asked to fail at step 40" in w.error
        assert not w.alive()
    finally:
        final = w.close()
    assert final == {"steps": 40}
    assert "echo.started" in events and "echo.failed" in events


def test_a_worker_that_cannot_start_says_why() -> None:
    with pytest.raises(ExoappError, match="could not start: ModuleNotFoundError"):
        ProcessWorker(
            "x", "exoapp.no_such_module:f", {}, {"x": (1,)}, {"y": (1,)}, 0.01, lambda *a, **k: None
        )


def test_realtime_mirroring_plans_in_a_worker_process(tmp_path: Path) -> None:
    sc = tmp_path / "s.toml"
    sc.write_text(
        'name = "rt-mirror"\n[patient]\nkind = "none"\n[motion]\nkind = "sinusoid"\n'
        "centre_deg = [-20.0, 40.0, 0.0, 50.0, 0.0]\namplitude_deg = [0.0, 15.0, 0.0, 15.0, 0.0]\n"
        "period_s = [8.0, 4.0, 8.0, 4.0, 8.0]\nramp_s = 0.5\n"
    )
    path, s = run_realtime(
        RunOptions(
            mode="mirror",
            scenario=sc,
            duration_s=4.0,
            realtime=True,
            sessions_dir=tmp_path / "s",
            mode_options={"predictor": "forward"},
        )
    )
    assert s["stopped_by"] == "end of session", (s.get("safety_events"), s["host_timing_retries"])
    m = s["mode_summary"]["mirror"]
    assert m["planner"] == "process"
    assert m["refinement"]["plans"] >= 200 and m["refinement"]["failed"] == 0  # ~100 plans a second
    # Joint 2 is a direct drive (no friction calibration needed here): it follows its intention.
    assert m["tracking_rmse_deg"][1] < 3.0
    sig = readers.signals_numpy(path, ["t", "qd_d_2"])
    assert np.abs(sig["qd_d_2"][(sig["t"] > 1.0) & (sig["t"] < 2.5)]).max() > 0.05  # it moved
    # The summary says where the CPU went, the planner process under its own name (a QP every
    # 10 ms is more than 1 % of a core); no part used more than a whole CPU.
    share = s["cpu_share"]
    assert {"control", "mirror-plan", "recorder"} <= set(share), share
    assert share["mirror-plan"] > 0.01 and share["control"] > 0.01, share
    assert all(0.0 <= v <= 1.05 for v in share.values()), share


@pytest.mark.usefixtures("ueadl")
def test_realtime_passive_following_plans_in_a_worker_process(tmp_path: Path) -> None:
    """Passive following under --realtime refines in a worker process (piqp holds the GIL through
    a solve), and the tick plays those plans in the refined cycles."""
    path, s = run_realtime(
        RunOptions(
            mode="passive",
            scenario="severe-raise",  # type: ignore[arg-type]
            duration_s=4.0,
            realtime=True,
            sessions_dir=tmp_path / "s",
            mode_options={"score": "proxy"},
            # 1 s cycles: the warm-up, one of the original assistance (not refined), then refined lifts
            overrides={"passive": {"lift_s": 0.5, "lower_s": 0.5, "eval_repetitions": 1}},
        )
    )
    assert s["stopped_by"] == "end of session", (s.get("safety_events"), s["host_timing_retries"])
    m = s["mode_summary"]["passive"]
    assert m["planner"] == "process"
    assert m["refinement"]["plans"] >= 200 and m["refinement"]["failed"] == 0  # ~100 plans a second
    sig = readers.signals_numpy(path, ["t", "q_r_2", "q_d_2"])
    t, dev = sig["t"], np.abs(sig["q_d_2"] - sig["q_r_2"])
    assert dev[(t > 0.1) & (t < 1.9)].max() == 0.0  # q_d = q_r while the cycles are not refined
    assert dev[(t > 2.1) & (t < 3.5)].max() > 1e-4  # then the process's plans drive q_d


def test_plan_feed_takes_each_new_plan_once_and_says_when_none_came() -> None:
    from exoapp.config import AppConfig
    from exoapp.refine.process import PlanFeed, plan_outbox, write_plan
    from exoapp.refine.qp import hold_plan

    rc = AppConfig().refinement
    a_max = np.ones(5)
    box = Mailbox(plan_outbox(rc.horizon))

    class Proc:  # what PlanFeed reads of a ProcessWorker
        outbox = box
        error: str | None = None

    try:
        feed = PlanFeed(Proc(), hold_plan(0.0, np.zeros(5), a_max, rc))  # type: ignore[arg-type]
        assert not feed.take(0.0)  # nothing written yet
        plan = hold_plan(0.05, np.full(5, 0.3), a_max, rc)
        out = box.begin()
        write_plan(out, plan)
        box.end()
        assert feed.take(0.06)
        assert feed.plan.t0 == 0.05 and np.array_equal(feed.plan.q, plan.q)
        assert not feed.take(0.07)  # the same plan is not taken twice
        feed.check(0.30, "test")  # 0.24 s since the last plan: fine
        with pytest.raises(ExoappError, match=r"test: the planner process stopped \(no plan for 0.25 s\)"):
            feed.check(0.32, "test")
        Proc.error = "RefinementError: QP failed"
        with pytest.raises(ExoappError, match="QP failed"):
            feed.check(0.32, "test")
    finally:
        box.close()


def test_realtime_detector_scores_in_a_worker_process(tmp_path: Path) -> None:
    weights = Path(__file__).resolve().parents[1] / "weights" / "detector.safetensors"
    if not weights.is_file():
        pytest.skip("no detector weights shipped")
    path, s = run_realtime(
        RunOptions(
            mode="hold",
            scenario="tremor",  # type: ignore[arg-type]
            duration_s=4.0,
            realtime=True,
            sessions_dir=tmp_path / "s",
            overrides={"detector": {"enabled": True, "weights": str(weights)}},
        )
    )
    assert s["stopped_by"] == "end of session", (s.get("safety_events"), s["host_timing_retries"])
    sig = readers.signals_numpy(path, ["t", "anomaly_score", "w"])
    late = sig["t"] > 1.0
    assert np.count_nonzero(np.diff(sig["anomaly_score"][late])) >= 20  # fresh scores keep arriving
    assert np.all(np.isfinite(sig["anomaly_score"])) and np.abs(sig["anomaly_score"][late]).max() > 0.0
    events = [e["kind"] for e in readers.read_events(path)]
    assert "detector-wd.failed" not in events and "detector.failed" not in events
    # 20 scores a second with their gradient: several % of a core, in the process named for it
    assert s["cpu_share"].get("detector", 0.0) > 0.03, s["cpu_share"]
    # Its watchdog, a thread the control thread started, is counted under its own name, not the
    # control thread's (Linux names a new thread after its creator).
    assert "detector-wd" in s["cpu_share"], s["cpu_share"]
