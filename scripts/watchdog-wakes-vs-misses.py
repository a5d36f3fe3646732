"""Do the control loop's missed deadlines follow the live detector's watchdog waking up?

The watchdog is a thread of the control process (`ProcessLiveDetector.worker`, `exo-detector-wd`)
that the control thread starts before its first tick, so that it runs at the control thread's
SCHED_FIFO priority. It wakes every 0.1 s on an absolute schedule to check the detector process,
taking the GIL for a few microseconds of Python each time. This script runs N realtime sessions
of the bench's workload (`exoapp.bench.workload("mirror")`: active mirroring of a UE-ADL
trial, the diffusion predictor and the live detector) in this process. It wraps the watchdog's
check and the loop's worker start, so it knows when each wake-up came relative to the first
tick. For each session it counts the stalls (misses fewer than 3 ticks apart make one) that
began within 3 ms after a wake-up. By chance, 3 % of them would (3 ms in every 100 ms).

The wake-up times are kept in memory. With `file` as third argument, every other session also
appends each wake-up's time to a file, as a first, hand-made version of this measurement did (open,
write one line, close, in the watchdog thread), and the totals are given for each kind of session:
that measurement found most stalls right after the wake-ups, and this shows whether the file
write made them.

    EXOAPP_UEADL=... python scripts/watchdog-wakes-vs-misses.py N [SECONDS] [file]
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import exoapp.detect.process as dp
import exoapp.runtime.loop as lp
from exoapp.bench import stalls, workload
from exoapp.runtime.clock import machine_steal_s
from exoapp.runtime.session import RunOptions, run_session
from exoapp.sessions.readers import read_summary, signals_numpy


def main() -> None:
    n = int(sys.argv[1])
    seconds = float(sys.argv[2]) if len(sys.argv) > 2 else 30.0
    alternate = "file" in sys.argv[3:]
    log: list[Path | None] = [None]
    wakes: list[float] = []
    starts: list[float] = []
    watch, start = dp.ProcessLiveDetector._watch, lp.ControlLoop._start_worker_threads

    def timed_watch(self: dp.ProcessLiveDetector, t: float) -> None:
        wakes.append(now := time.perf_counter())
        if log[0] is not None:
            with open(log[0], "a") as f:
                f.write(f"{now:.6f}\n")
        watch(self, t)

    def timed_start(self: lp.ControlLoop) -> None:
        start(self)
        starts.append(time.perf_counter())  # the loop reads its t0 right after: within microseconds

    dp.ProcessLiveDetector._watch = timed_watch  # type: ignore[method-assign]
    lp.ControlLoop._start_worker_threads = timed_start  # type: ignore[method-assign]
    w = workload("mirror")
    totals = {False: [0, 0, 0], True: [0, 0, 0]}
    with tempfile.TemporaryDirectory() as root:
        for r in range(n):
            to_file = alternate and r % 2 == 1
            log[0] = Path(root) / f"wakes-{r}.txt" if to_file else None
            total = totals[to_file]
            wakes.clear()
            starts.clear()
            s0 = machine_steal_s()
            path = run_session(
                RunOptions(
                    mode="mirror",
                    duration_s=seconds,
                    realtime=True,
                    sessions_dir=Path(root),
                    scenario=w["scenario"],
                    overrides=w["overrides"],
                    mode_options=w["mode_options"],
                )
            )
            s1 = machine_steal_s()
            sig = signals_numpy(path, ["tick", "late_s"])
            tick, late = sig["tick"].astype(int), sig["late_s"]
            missed = int(np.sum(late > 5e-4))
            first = tick[stalls(late, 1e-3)[0]]
            wk = np.asarray(wakes) - starts[0]  # seconds after the first tick's deadline
            dl = first * 1e-3
            i = np.searchsorted(wk, dl) - 1
            since = np.where(i >= 0, dl - wk[np.clip(i, 0, None)], np.inf)
            near = int(np.sum(since < 3e-3))
            total[0] += missed
            total[1] += int(first.size)
            total[2] += near
            steal = f"{s1 - s0:.2f} s" if s0 is not None and s1 is not None else "unknown"
            print(
                f"session {r}: missed {missed}, stalls {first.size}, of them within 3 ms after a "
                f"watchdog wake-up {near} (chance {0.03 * first.size:.1f}); {len(wakes)} wake-ups; "
                f"steal {steal}{'; each wake-up written to a file' if to_file else ''}; "
                f"stopped by {read_summary(path).get('stopped_by')}",
                flush=True,
            )
    for to_file, (m, st, near) in totals.items():
        if st or not to_file:
            print(
                f"all{', writing each wake-up to a file' if to_file else ''}: missed {m}, stalls {st}, "
                f"within 3 ms after a wake-up {near} (chance {0.03 * st:.1f})"
            )


if __name__ == "__main__":
    main()
