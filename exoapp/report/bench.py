"""The report's cost: how long ``exoapp report`` takes on a long session.

``exoapp bench`` times the report of its 10-minute memory session. This module also runs on its
own, recording a session first: ``python -m exoapp.report.bench --duration 600`` (a --fast hold
session of that length, then the report, timed)."""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

from exoapp.report.session import build_session_report
from exoapp.sessions import readers


def time_report(session: Path, out: Path | None = None) -> dict[str, Any]:
    """Build the report of ``session`` (into a temporary folder unless ``out``) and time it."""
    s = readers.read_summary(session)
    with tempfile.TemporaryDirectory(prefix="exoapp-report-") as d:
        t0 = time.perf_counter()
        rep = build_session_report(session, out or Path(d) / "report")
        build_s = time.perf_counter() - t0
    return {
        "build_s": build_s,
        "session_s": s.get("duration_s"),
        "ticks": s.get("ticks"),
        "figures": len(rep.figures),
    }


def main() -> None:  # pragma: no cover - a measurement, run by hand
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=600.0, help="session length (s)")
    ap.add_argument("--mode", default="hold")
    ap.add_argument("--scenario", default="hold")
    args = ap.parse_args()
    from exoapp.runtime.session import RunOptions, run_session

    with tempfile.TemporaryDirectory(prefix="exoapp-report-bench-") as d:
        t0 = time.perf_counter()
        session = run_session(
            RunOptions(
                mode=args.mode, scenario=args.scenario, duration_s=args.duration, seed=0, sessions_dir=Path(d)
            )
        )
        rec_s = time.perf_counter() - t0
        r = time_report(session)
    print(json.dumps({"mode": args.mode, "record_wall_s": rec_s, **r}, indent=1))


if __name__ == "__main__":  # pragma: no cover
    main()
