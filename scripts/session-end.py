"""How each session ended: the stop, the compliant hold and the release that lowers the arm.

For each session folder given, one JSON line: when the stop began (safety state STOPPING) and
when the hold was reached (STOPPED), the session's last tick, each joint's angle (deg) when the hold
was reached and at the end, and its fastest |q̇| (rad/s) in the hold and its release; and the
``safety.released`` / ``safety.release_timeout`` events. docs/safety.md quotes it on the sessions
of ``exoapp eval tracking --sessions DIR``.

Usage: ``python scripts/session-end.py SESSION [SESSION ...]``
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from exoapp.control.safety import State
from exoapp.sessions.readers import read_events, signals_numpy


def end(session: Path) -> dict[str, object]:
    sig = signals_numpy(
        session, ["t", "safety_state"] + [f"{c}_{j}" for c in ("q", "qd") for j in range(1, 6)]
    )
    t, state = sig["t"], sig["safety_state"]
    line: dict[str, object] = {"session": session.name, "end_s": round(float(t[-1]), 3)}
    stopping, stopped = np.flatnonzero(state >= State.STOPPING), np.flatnonzero(state == State.STOPPED)
    if not len(stopped):
        return {**line, "hold": None}
    k0 = int(stopped[0])
    q = np.degrees(np.stack([sig[f"q_{j}"] for j in range(1, 6)], 1))
    qd = np.abs(np.stack([sig[f"qd_{j}"] for j in range(1, 6)], 1))[k0:]
    events = [e for e in read_events(session) if e["kind"] in ("safety.released", "safety.release_timeout")]
    return {
        **line,
        "stop_s": round(float(t[stopping[0]]), 3),
        "hold_s": round(float(t[k0]), 3),
        "q_hold_deg": [round(float(x), 1) for x in q[k0]],
        "q_end_deg": [round(float(x), 1) for x in q[-1]],
        "qd_max_in_hold_rad_s": [round(float(x), 2) for x in np.nanmax(qd, axis=0)],
        "events": [{"t": round(float(e["t"]), 3), "kind": e["kind"]} for e in events],
    }


def main() -> None:
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    for arg in sys.argv[1:]:
        print(json.dumps(end(Path(arg))), flush=True)


if __name__ == "__main__":
    main()
