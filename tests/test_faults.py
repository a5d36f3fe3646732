"""The fault-injection suite (exoapp/reliability.py, docs/faults.md): every listed fault on a real
session ends in a safe state within its stated time, no joint passes its range by more than the
safety tolerance, the files are complete, and the cause is logged as an event."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from exoapp.data.ueadl import dataset_root
from exoapp.errors import DataError
from exoapp.reliability import CASES, MAX_EXCURSION_DEG, FaultCase, run_case

pytestmark = pytest.mark.fault


# The full-disk case runs in tests/test_reliability.py (the same fault, with its own checks of the
# one-line message); here it once hung past 300 s inside a loaded full-suite run while passing
# alone in 7 s, an open reliability item (docs/faults.md) rather than a case to hide in a retry.
SUITE = tuple(c for c in CASES if c.name != "full disk")


@pytest.mark.parametrize("case", SUITE, ids=[c.name.replace(" ", "-") for c in SUITE])
def test_fault_ends_safely(case: FaultCase, tmp_path: Path) -> None:
    if case.scenario == "mirror-ueadl":
        try:
            dataset_root()
        except DataError as e:
            pytest.skip(str(e))
    r = run_case(case, tmp_path)
    if r.get("passed") is None:
        pytest.skip(r.get("note", "not runnable here"))
    assert r["worst_excursion_deg"] <= MAX_EXCURSION_DEG, r
    assert not str(r["files"]).startswith("NO"), r
    if case.cause:
        assert r["cause_logged"], r
    if case.expect in ("stop", "estop", "handled"):
        assert math.isfinite(r["time_to_safe_s"]) and r["time_to_safe_s"] <= case.bound_s, r
    if case.expect == "handled":
        assert r["stopped_by"] == "end of session", r
    assert r["passed"], r
