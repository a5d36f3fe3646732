"""How far ahead a planner process plans, against the jumps in the tick's q̇_d.

A planner in a worker process (``--realtime``) reaches the tick milliseconds after the tick it
was asked at. Its plan starts ``refinement.process_lead_s`` ahead of that tick and waits in
``PlanFeed`` for its start; a plan that arrives after its start is taken at once, and q̇_d jumps
there by the two plans' accelerations times how late it was. A lead of 0 is the layout before
2026-12-22: every plan started at the tick that asked for it and was taken on arrival.

This runs the bench's realtime workload (active mirroring of a UE-ADL trial, the predictor and the
detector live, ``exoapp bench``'s session) for each lead, the leads interleaved rep by rep, and
prints one JSON line a session:

* ``jumps``: ticks whose q̇_d moved more than a_max·dt on some joint (within a plan it moves at
  most that); ``jump_max``: the largest move, rad/s;
* ``qd_max``: each joint's largest measured speed, rad/s (the safety limit is
  ``safety.qd_max_rad_s``);
* ``feed``: the plan feed's counts (``plan_feed`` in summary.json): plans taken, taken late, the
  delay from the asking tick to the reading tick (p50, p99, max ms);
* ``rmse``: the mirroring's tracking RMSE per joint, degrees; ``stopped_by``.

Usage: ``EXOAPP_UEADL=... python scripts/plan-lead.py SECONDS REPS [LEAD_MS ...]`` (default
leads 0, 10 and 20 ms). No other CPU work should run meanwhile.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np


def jumps(session: Path, a_max: float, dt: float) -> tuple[int, float]:
    from exoapp.sessions.readers import signals_numpy

    cols = [f"qd_d_{j}" for j in range(1, 6)]
    sig = signals_numpy(session, cols)
    dv = np.abs(np.diff(np.stack([sig[c] for c in cols], axis=1), axis=0)).max(axis=1)
    return int(np.sum(dv > a_max * dt + 1e-9)), float(dv.max())


def qd_max(session: Path) -> list[float]:
    from exoapp.sessions.readers import signals_numpy

    cols = [f"qd_{j}" for j in range(1, 6)]
    sig = signals_numpy(session, cols)
    return [round(float(np.abs(sig[c]).max()), 3) for c in cols]


def main() -> None:
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    seconds, reps = float(sys.argv[1]), int(sys.argv[2])
    leads_ms = [float(x) for x in sys.argv[3:]] or [0.0, 10.0, 20.0]
    from exoapp.bench import session_run, workload
    from exoapp.config import AppConfig, without_overrun_stop

    cfg = AppConfig()
    a_max = max(cfg.refinement.qdd_max_rad_s2)
    dt = 1.0 / cfg.loop.rate_hz
    base = workload("mirror")
    with tempfile.TemporaryDirectory(prefix="exoapp-plan-lead-") as d:
        for rep in range(reps):
            for lead in leads_ms:
                over = {**base["overrides"], "refinement": {"process_lead_s": lead / 1e3}}
                work = {**base, "overrides": without_overrun_stop(over)}
                root = Path(d) / f"{rep}-{lead:g}"
                s, _ = session_run("mirror", seconds, True, root, work=work)
                (session,) = [p for p in root.iterdir() if p.is_dir()]
                m = s["mode_summary"]["mirror"]
                n, biggest = jumps(session, a_max, dt)
                feed = m["plan_feed"] or {}
                line = {
                    "rep": rep,
                    "lead_ms": lead,
                    "jumps": n,
                    "jump_max": round(biggest, 3),
                    "qd_max": qd_max(session),
                    "feed": {
                        k: feed.get(k)
                        for k in ("taken", "late", "delay_p50_ms", "delay_p99_ms", "delay_max_ms")
                    },
                    "rmse": [None if x is None else round(x, 2) for x in m["tracking_rmse_deg"]],
                    "stopped_by": s["stopped_by"],
                }
                print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main()
