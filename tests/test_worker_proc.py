"""The worker process and its shared-memory mailboxes (exoapp/runtime/worker_proc.py), and the
mirroring planner running in one under --realtime."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from exoapp.config import RefinementConfig as AppConfigRefinement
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
    # The process's plans reach the tick milliseconds late; each waits for its start, so q̇_d
    # moves at most a_max·dt a tick, but where a plan came after its start (PlanFeed).
    feed = m["plan_feed"]
    assert feed["taken"] >= 200 and feed["lead_ms"] == pytest.approx(20.0) and feed["delay_p50_ms"] > 0
    qd_d = readers.signals_numpy(path, [f"qd_d_{j}" for j in range(1, 6)])
    vd = np.stack([qd_d[f"qd_d_{j}"] for j in range(1, 6)], axis=1)[sig["t"] < 3.0]
    step = max(AppConfigRefinement().qdd_max_rad_s2) * 1e-3 + 1e-9
    assert np.sum(np.abs(np.diff(vd, axis=0)).max(axis=1) > step) <= feed["late"], feed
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
    # planned 20 ms ahead and taken at their starts: q̇_d jumps only where a plan came late
    feed = m["plan_feed"]
    assert feed["taken"] >= 100 and feed["lead_ms"] == pytest.approx(20.0), feed
    qd_d = readers.signals_numpy(path, [f"qd_d_{j}" for j in range(1, 6)])
    vd = np.stack([qd_d[f"qd_d_{j}"] for j in range(1, 6)], axis=1)[(t > 2.1) & (t < 3.5)]
    step = max(AppConfigRefinement().qdd_max_rad_s2) * 1e-3 + 1e-9
    assert np.sum(np.abs(np.diff(vd, axis=0)).max(axis=1) > step) <= feed["late"], feed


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


def _feed_the_tick(lead_s: float, delays_s: list[float], take_at_start: bool) -> tuple[np.ndarray, Any]:
    """A planner process asked every 10 ms for a plan toward a moving reference, each plan
    reaching the tick ``delays_s[k]`` after it was asked; the tick's q̇_d at each 1 ms tick, and
    the feed. ``take_at_start``: plans start ``lead_s`` ahead (as now); else from the tick that
    asked (as before 2026-12-22)."""
    from exoapp.config import AppConfig
    from exoapp.refine.planner import Refiner
    from exoapp.refine.process import PlanFeed, plan_outbox, write_plan

    cfg = AppConfig()
    rc = cfg.refinement
    q0 = np.array([-0.3, 0.6, 0.0, 0.9, 0.0])
    worker = Refiner(cfg, q0, log_event=lambda *a, **k: None)  # the planner process's own
    box = Mailbox(plan_outbox(rc.horizon))

    class Proc:  # what PlanFeed reads of a ProcessWorker
        outbox = box
        error: str | None = None

    dt, n_ticks = 1e-3, 400
    try:
        feed = PlanFeed(Proc(), worker.plan, tick_s=dt, lead_s=lead_s)  # type: ignore[arg-type]
        arrivals = []
        rng = np.random.default_rng(0)
        for k, delay in enumerate(delays_s):  # the worker's side, ahead of time
            t_asked = k * rc.period_s
            t0 = t_asked + (lead_s if take_at_start else 0.0)
            # a moving reference, seen each time with an error that changes sign, as a noisy
            # prediction's can
            knots = q0 + 0.1 * np.sin(np.pi * (t0 + rc.period_s * np.arange(1, rc.horizon + 1))[:, None])
            knots += (-1) ** k * 2e-3 + rng.normal(0.0, 5e-4, knots.shape)
            # one plan at a time: a late one delays the next
            arrival = max(t_asked + delay, arrivals[-1][0] + dt if arrivals else 0.0)
            arrivals.append((arrival, worker.replan(t0, knots)))
        q, v, a = np.zeros(5), np.zeros(5), np.zeros(5)
        vd = np.zeros((n_ticks, 5))
        for i in range(n_ticks):
            t = i * dt
            while arrivals and arrivals[0][0] <= t + 1e-9:
                out = box.begin()
                write_plan(out, arrivals.pop(0)[1])
                box.end()
            feed.take(t)
            feed.plan.sample(t, q, v, a)
            vd[i] = v
    finally:
        box.close()
    return vd, feed


def test_plan_feed_keeps_a_plan_until_its_start_so_the_reference_stays_continuous() -> None:
    # Each plan reaches the tick 7 ms after it was asked for, one 27 ms. Taken on arrival, from the
    # tick that asked, each switch jumps q̇_d by the two plans' accelerations times 7 ms: the
    # realtime mirroring sessions of 2026-12-22 jumped 0.1 rad/s a hundred times a second.
    a_max = np.asarray(AppConfigRefinement().qdd_max_rad_s2)
    delays = [7e-3] * 30
    delays[15] = 27e-3
    step = float(a_max.max()) * 1e-3 + 1e-9  # the most q̇_d moves in one tick inside a plan
    vd, _ = _feed_the_tick(0.0, delays, take_at_start=False)
    assert np.sum(np.abs(np.diff(vd, axis=0)).max(axis=1) > step) >= 20  # of 30 plans
    # Planned 20 ms ahead and kept until its start, every plan but the late one switches smoothly.
    vd, feed = _feed_the_tick(0.02, delays, take_at_start=True)
    jumps = np.abs(np.diff(vd, axis=0)).max(axis=1) > step
    st = feed.stats()
    assert st["taken"] == 30 and st["late"] == 1 and st["late_max_ms"] == pytest.approx(7.0)
    assert 0 < np.sum(jumps) <= st["late"]  # the one late plan, taken 7 ms after its start
    assert st["delay_p50_ms"] == pytest.approx(7.0) and st["delay_max_ms"] == pytest.approx(27.0)
    assert st["delay_p99_ms"] == pytest.approx(18.0)  # the plan after the late one waited for it
    assert st["lead_ms"] == pytest.approx(20.0) and st["lead_min_ms"] == pytest.approx(-7.0)
    # Plans 5 ms late on a lead of two planning periods: two wait at once, each taken at its start.
    vd, feed = _feed_the_tick(0.02, [5e-3] * 30, take_at_start=True)
    assert feed.stats()["late"] == 0 and np.abs(np.diff(vd, axis=0)).max() <= step
    assert np.abs(vd).max() > 0.3  # it moved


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
