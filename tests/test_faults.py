"""The fault-injection suite (exoapp/reliability.py, docs/faults.md): every listed fault on a real
session ends in a safe state within its stated time, no joint passes its range by more than the
safety tolerance, the files are complete, and the cause is logged as an event; in simulation and,
for every case that makes sense there, over emulated CAN (docs/can.md)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import pytest

from exoapp.data.ueadl import dataset_root
from exoapp.errors import DataError, ExoappError
from exoapp.reliability import (
    CASES,
    MAX_EXCURSION_DEG,
    ORPHANS_GONE_S,
    FaultCase,
    markdown,
    run_case,
    runs,
)

pytestmark = pytest.mark.fault


# The full-disk case runs in tests/test_reliability.py (the same fault, with its own checks of the
# one-line message and a bounded wait, docs/faults.md).
# Over CAN the tests run every CAN-only case and one case of each other kind (a sensor value, the
# cuff, the e-stop, the planner, the stream, a signal, SIGKILL); `exoapp faults --backend can`
# runs them all for docs/faults.md. All of them here would add about 60 s more to the suite.
CAN_SAMPLE = {"sensor NaN", "excessive interaction torque", "emergency stop", "planner crashes",
              "stream jump", "SIGTERM", "SIGKILL"}  # fmt: skip
SUITE = tuple(
    (c, b)
    for c, b in runs("all")
    if c.name != "full disk" and (b == "sim" or c.backends == ("can",) or c.name in CAN_SAMPLE)
)


# A realtime case on a stalling host (a clean-clone CI machine's steal) can be stopped by the overrun
# rule before its fault, or, for a handled fault, before its end: the session then stopped safely,
# as it should, but says nothing of the fault. Such a run is repeated, up to REALTIME_TRIES
# sessions; any other failure, or the same one every time, fails the test.
REALTIME_TRIES = 5  # three were not enough for the tick overrun on 2026-12-20's host


def run_case_on_this_host(case: FaultCase, root: Path, backend: str) -> dict[str, Any]:
    host: list[str] = []
    for i in range(REALTIME_TRIES if case.realtime else 1):
        r = run_case(case, root / f"try{i}", backend)
        stall = "deadlines in a row" in str(r.get("stopped_by")) and case.name != "overrun burst"
        if not (r.get("pre_empted") or (case.expect == "handled" and stall)):
            break
        host.append(str(r.get("pre_empted") or r.get("stopped_by")))
    r["host_timing_retries"] = host  # shown by a failing assert
    return r


@pytest.mark.parametrize(
    ("case", "backend"), SUITE, ids=[f"{b}-{c.name.replace(' ', '-')}" for c, b in SUITE]
)
def test_fault_ends_safely(case: FaultCase, backend: str, tmp_path: Path) -> None:
    if case.scenario == "mirror-ueadl":
        try:
            dataset_root()
        except DataError as e:
            pytest.skip(str(e))
    r = run_case_on_this_host(case, tmp_path, backend)
    if r.get("passed") is None:
        pytest.skip(r.get("note", "not runnable here"))
    assert r["backend"] == backend
    assert r["worst_excursion_deg"] <= MAX_EXCURSION_DEG, r
    assert not str(r["files"]).startswith("NO"), r
    if case.cause:
        assert r["cause_logged"], r
    if case.expect in ("stop", "estop", "handled"):
        assert math.isfinite(r["time_to_safe_s"]) and r["time_to_safe_s"] <= case.bound_s, r
    if case.expect == "handled":
        assert r["stopped_by"] == "end of session", r
    if case.process == "sigkill":
        # No process of the killed session survives it; the recorder closed the files itself.
        assert r["orphans"] == [] and r["children_gone_s"] <= ORPHANS_GONE_S, r
        assert r["stopped_by"] == "control process died", r
    assert r["passed"], r


def test_every_case_runs_somewhere_and_can_has_its_own_faults() -> None:
    pairs = runs("all")
    assert {c.name for c, _ in pairs} == {c.name for c in CASES}
    can_only = {c.name for c in CASES if c.backends == ("can",)}
    assert {"dropped replies", "drive error code", "bus-off", "stale sensor node"} <= can_only
    assert all(b == "can" for c, b in pairs if c.name in can_only)
    on_can = {c.name for c, b in pairs if b == "can"}
    assert on_can >= CAN_SAMPLE
    assert [c for c, _ in runs("sim")] == [c for c in CASES if "sim" in c.backends]
    with pytest.raises(ExoappError, match="not a backend"):
        runs("serial")


def test_a_case_not_meant_for_a_backend_is_not_run(tmp_path: Path) -> None:
    (overrun,) = [c for c in CASES if c.name == "tick overrun"]
    r = run_case(overrun, tmp_path, "can")
    assert r["passed"] is None and "does not run on can" in r["note"]
    assert not any(tmp_path.iterdir()), "nothing was started"


def test_a_stop_before_the_fault_is_not_counted_as_its_handling(tmp_path: Path) -> None:
    """A session that had stopped before its fault came (a host stall tripping the overrun rule,
    in a realtime case) says nothing of the fault: the case is not measured and does not pass.
    Here the NaN comes at 0.5 s while the case's fault is stated for 1.5 s."""
    (nan,) = [c for c in CASES if c.name == "sensor NaN"]
    early = dataclasses.replace(nan, faults=[dataclasses.replace(nan.faults[0], start_s=0.5)])
    r = run_case(early, tmp_path, "sim")
    assert r.get("pre_empted"), r
    assert r["passed"] is False, r
    assert "not measured: stopped before the fault" in markdown([r], "test")
    on_time = run_case(nan, tmp_path / "on-time", "sim")
    assert on_time["passed"] and "pre_empted" not in on_time, on_time
