"""How the first ticks of a realtime session run: the cold start of the control loop.

    EXOAPP_UEADL=... python scripts/first-ticks.py 15          # 15 sessions of 2 s
    EXOAPP_UEADL=... python scripts/first-ticks.py 15 --duration 3

Each session is ``exoapp run`` of the bench's workload (active mirroring of a UE-ADL trial with
the predictor and, where its weights are there, the detector live) in a fresh process, as an
operator starts one. Per session, one JSON line from its ``signals.parquet`` and
``summary.json``:

* ``tick0_ms``: how long the first tick took (``tick_s`` of tick 0), and ``ctrl0_ms``, the
  controller and safety layer inside it (``ctrl_s``);
* ``missed_100``: the deadlines missed in the first 100 ticks, and ``late_max_100_ms``, the
  worst lateness there;
* ``stopped_by``: why the session ended ("end of session", or the overrun rule's "control task
  missed 20 deadlines in a row" when a cold start stopped it).

A last line gives the median and the largest first tick, and how many sessions missed a deadline
in their first 100 ticks (docs/runtime.md, "Starting"). To compare two commits, run it on each,
in turn, on the same host.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from exoapp.bench import workload
from exoapp.sessions.readers import read_summary, signals_numpy


def one(root: Path, duration_s: float, work: dict) -> dict:
    import tomli_w

    cfg = root / "work.toml"
    cfg.write_text(tomli_w.dumps(work["overrides"]), encoding="utf-8")
    before = set(root.glob("*-mirror"))
    cmd = [sys.executable, "-m", "exoapp.cli", "run", "--mode", "mirror", "--realtime", "--quiet"]
    cmd += ["--duration", str(duration_s), "--scenario", "mirror-ueadl", "--config", str(cfg)]
    cmd += ["--sessions", str(root)]
    for k, v in work["mode_options"].items():
        cmd += ["--option", f"{k}={v}"]
    done = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, check=False)
    made = set(root.glob("*-mirror")) - before
    if len(made) != 1:
        sys.exit(f"the session did not start (exit {done.returncode}): {done.stderr.strip()[-500:]}")
    (d,) = made
    sig = signals_numpy(d, ["tick_s", "late_s", "ctrl_s", "overrun"])
    first = sig["late_s"][:100]
    return {
        "session": d.name,
        "tick0_ms": round(float(sig["tick_s"][0]) * 1e3, 3),
        "ctrl0_ms": round(float(sig["ctrl_s"][0]) * 1e3, 3),
        "missed_100": int(np.sum(sig["overrun"][:100])),  # the loop's own count: late by over half a period
        "late_max_100_ms": round(float(first.max()) * 1e3, 3),
        "stopped_by": read_summary(d).get("stopped_by"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sessions", type=int)
    ap.add_argument("--duration", type=float, default=2.0)
    args = ap.parse_args()
    work = workload("mirror")
    rows = []
    with tempfile.TemporaryDirectory(prefix="exoapp-first-ticks-") as tmp:
        for _ in range(args.sessions):
            rows.append(one(Path(tmp), args.duration, work))
            print(json.dumps(rows[-1]), flush=True)
    t0 = np.array([r["tick0_ms"] for r in rows])
    print(
        json.dumps(
            {
                "sessions": len(rows),
                "tick0_ms_median": round(float(np.median(t0)), 3),
                "tick0_ms_max": round(float(t0.max()), 3),
                "sessions_missing_in_first_100": sum(r["missed_100"] > 0 for r in rows),
                "missed_in_first_100": sum(r["missed_100"] for r in rows),
                "stopped_early": sum(r["stopped_by"] != "end of session" for r in rows),
            }
        )
    )


if __name__ == "__main__":
    main()
