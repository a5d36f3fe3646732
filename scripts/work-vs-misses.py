"""Does work inside the tick, sharing nothing, make a loop miss more deadlines than an idle one?

    python scripts/work-vs-misses.py 10 8            # 10 s per loop, 8 reps of 0, 150 and 300 us
    python scripts/work-vs-misses.py 10 8 0 250      # other amounts of work per tick (us)

The bench's missed-deadline target compares exoapp's loop with bare loops that do no work. This
script runs the bench's bare loop (the control thread's scheduler, priority, switch interval and
CPU wake-up latency request) with each amount of work per tick in turn: after each wake-up the
thread spins that long, as a tick's own work would take its CPU, and touches nothing else. The
order of the amounts rotates from rep to rep, so that the host's noise, which changes from
minute to minute on a virtual machine, falls on every amount alike.

One JSON line per loop: its missed deadlines, stalls, the deadlines that passed while it was held
(``held``: in each stall, those its worst tick had passed; a loop that does no work misses
exactly these, ``exoapp.bench.held_deadlines``), lateness p99 and max, and the CPU time the
hypervisor took from the machine meanwhile. The last line sums them per amount of work: misses
beyond ``held`` are ticks still late while the loop caught up on its work after a hold; more
``held`` deadlines means the host held the working loop more often or for longer
(docs/runtime.md, "Missed deadlines").
"""

from __future__ import annotations

import json
import sys
from typing import Any

from exoapp.bench import control_bare_loop, loop_brief


def one(rep: int, work_us: float, duration_s: float) -> dict[str, Any]:
    b = control_bare_loop(duration_s, work_s=work_us * 1e-6)
    row = {
        "rep": rep,
        "work_us": work_us,
        **loop_brief(b),
        "stalls": b["miss_episodes"]["episodes"],
        "held": b["held"],
    }
    print(json.dumps(row), flush=True)
    return row


def main(duration_s: float, reps: int, works_us: list[float]) -> None:
    rows = []
    for rep in range(reps):
        k = rep % len(works_us)
        for w in works_us[k:] + works_us[:k]:
            rows.append(one(rep, w, duration_s))
    total: dict[str, dict[str, float]] = {}
    for w in works_us:
        mine = [r for r in rows if r["work_us"] == w]
        total[f"{w:g}"] = {
            "missed": sum(r["missed"] for r in mine),
            "held": sum(r["held"] for r in mine),
            "stalls": sum(r["stalls"] for r in mine),
            "steal_s": round(sum(r["steal_s"] or 0.0 for r in mine), 2),
        }
    print(json.dumps({"per_work_us": total}))


if __name__ == "__main__":
    main(float(sys.argv[1]), int(sys.argv[2]), [float(a) for a in sys.argv[3:]] or [0.0, 150.0, 300.0])
