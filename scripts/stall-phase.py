"""Where in each 100 ms of the monotonic clock do an idle loop's holds fall, with the CPU wake-up
latency request and without it, and without it while the guest polls before it halts?

    python scripts/stall-phase.py 20 3            # 20 s loops, 3 reps of: without the request, with it
    python scripts/stall-phase.py 20 3 haltpoll   # and a third loop: without it, idle CPUs polling 1 ms

``scripts/stall-rhythm.py`` found the bench's idle bare loops stalling at a period of 0.1 s. This
script runs the bench's bare loop (the control thread's scheduler, priority and switch interval)
without the CPU wake-up latency request (``cpu_latency_us`` -1) and with it (0, the default), in
turn, and places each hold (a stall of 3 misses or more: held 2.5 ms or longer) on the monotonic
clock (``time.perf_counter``, which the loop's deadlines are on) modulo 100 ms. A hold that comes
from the host's scheduling in fixed periods of 100 ms, such as a CPU quota refilled every period,
falls at the same phase in every loop; holds from anything else spread over the period.

With ``haltpoll`` (root, on a guest whose idle driver is haltpoll), each rep runs a third loop
without the request while ``/sys/module/haltpoll/parameters/guest_halt_poll_ns`` is 1 ms: an idle
CPU then polls up to 1 ms before it halts, so the loop's CPU, idle about 0.8 ms a period, need not
halt between ticks while an idle CPU beside it still does. The script puts the parameter back as
it found it.

One JSON line per loop: the setting, the request, its missed deadlines and stalls, its holds and each hold's
phase (ms into the 100 ms, of its first late deadline) and worst lateness (ms). The last line
gives per setting the misses, the holds, and how many of them began inside the 10 ms of the period
that holds the most (docs/runtime.md, "CPU wake-up latency").
"""

from __future__ import annotations

import json
import sys
from typing import Any

import numpy as np

from exoapp.bench import control_bare_loop
from exoapp.config import AppConfig
from exoapp.runtime.clock import guest_halt_poll

PERIOD_S = 0.1
HOLD_MISSES = 3
# Each setting: the wake-up latency request (-1: none) and the guest's halt polling (ns; 0 as booted).
SETTINGS = {"without": (-1, 0), "with": (0, 0), "haltpoll_1ms_without": (-1, 1_000_000)}


def one(rep: int, setting: str, duration_s: float, haltpoll: bool) -> dict[str, Any]:
    us, poll_ns = SETTINGS[setting]
    lc = AppConfig().loop
    with guest_halt_poll(poll_ns if haltpoll else None):
        b = control_bare_loop(duration_s, cpu_latency_us=us)
    st, dt = b["stalls"], 1.0 / lc.rate_hz
    first, misses = np.asarray(st["first_tick"]), np.asarray(st["misses"])
    hold = misses >= HOLD_MISSES
    phase = (b["t0_s"] + first[hold] * dt) % PERIOD_S
    row = {
        "rep": rep,
        "setting": setting,
        "cpu_latency_us": us,
        "held_request": b["cpu_latency_us"],
        "missed": b["missed"],
        "stalls": int(first.size),
        "holds": int(hold.sum()),
        "phase_ms": np.round(phase * 1e3, 1).tolist(),
        "worst_ms": np.round(np.asarray(st["worst_late_s"])[hold] * 1e3, 2).tolist(),
    }
    print(json.dumps(row), flush=True)
    return row


def densest(phases_ms: list[float], width_ms: float = 10.0) -> int:
    """The most phases inside one window of ``width_ms``, the window wrapping around the period."""
    p = np.sort(np.asarray(phases_ms))
    if p.size == 0:
        return 0
    q = np.concatenate((p, p + PERIOD_S * 1e3))
    return int(max(np.searchsorted(q, x + width_ms, side="right") - i for i, x in enumerate(p)))


def main(duration_s: float, reps: int, haltpoll: bool) -> None:
    settings = list(SETTINGS) if haltpoll else ["without", "with"]
    rows = [one(rep, setting, duration_s, haltpoll) for rep in range(reps) for setting in settings]
    total = {}
    for setting in settings:
        mine = [r for r in rows if r["setting"] == setting]
        phases = [x for r in mine for x in r["phase_ms"]]
        total[setting] = {
            "missed": sum(r["missed"] for r in mine),
            "holds": len(phases),
            "holds_in_densest_10ms": densest(phases),
        }
    print(json.dumps({"per_setting": total}))


if __name__ == "__main__":
    main(float(sys.argv[1]), int(sys.argv[2]), sys.argv[3:] == ["haltpoll"])
