"""Do the kernel's DAMON threads (kdamond) stall a 1 kHz loop on the CPU they run on?

    taskset -c 1 python -c "while True: pass" &     # the other CPU busy, as the models keep it
    python scripts/kdamond-vs-misses.py 30           # seconds; then kill the busy loop

A bare loop with the control thread's scheduler (``exoapp.runtime.clock.WallClock``, SCHED_FIFO at
``loop.rt_priority`` where allowed) runs on CPU 0 while a sampler process on CPU 1 reads each
kdamond's schedstat every 2 ms and notes when it ran and on which CPU. Printed: the loop's missed
deadlines, kdamond's runs on each CPU and how many of them had a missed deadline within 6 ms, and
the same for 200 random instants (the base rate). A kdamond that stalls the loop would put a miss
beside nearly every one of its runs on CPU 0 (docs/runtime.md, "Missed deadlines").
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import numpy as np

from exoapp.config import AppConfig
from exoapp.runtime.clock import WallClock


def kdamonds() -> list[int]:
    pids = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if (p / "comm").read_text().startswith("kdamond"):
                    pids.append(int(p.name))
            except OSError:
                pass
    return pids


def sample(pids: list[int], duration_s: float, out: mp.Queue) -> None:
    os.sched_setaffinity(0, {1})
    prev: dict[int, int] = {}
    runs: list[tuple[float, float, int]] = []  # (when seen, run time s, cpu)
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        for pid in pids:
            ran = int(Path(f"/proc/{pid}/schedstat").read_text().split()[0])
            cpu = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[36])
            if pid in prev and ran != prev[pid]:
                runs.append((time.monotonic(), (ran - prev[pid]) / 1e9, cpu))
            prev[pid] = ran
        time.sleep(0.002)
    out.put(runs)


def main(duration_s: float) -> dict[str, object]:
    pids = kdamonds()
    if not pids:
        raise SystemExit("no kdamond thread on this machine: DAMON is not running")
    loop = AppConfig().loop
    q: mp.Queue = mp.Queue()
    sampler = mp.Process(target=sample, args=(pids, duration_s + 1.0, q))
    sampler.start()
    time.sleep(0.5)
    os.sched_setaffinity(0, {0})
    with contextlib.suppress(OSError):  # without the privilege: normal priority, as a session
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(loop.rt_priority))
    clock = WallClock(loop.spin_s)
    dt = 1.0 / loop.rate_hz
    n = round(duration_s * loop.rate_hz)
    late, deadline = np.zeros(n), np.zeros(n)
    t0 = clock.now() + 0.01
    for k in range(n):
        deadline[k] = t0 + k * dt
        clock.sleep_until(deadline[k])
        late[k] = clock.now() - deadline[k]
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    runs = q.get()
    sampler.join()
    missed_at = deadline[late > 0.5 * dt]

    def with_a_miss(instants: list[float]) -> int:
        return sum(bool(np.any(np.abs(missed_at - s) < 0.006)) for s in instants)

    on = {c: [r[0] for r in runs if r[2] == c] for c in (0, 1)}
    rnd = list(np.random.default_rng(0).uniform(deadline[0], deadline[-1], 200))
    return {
        "seconds": duration_s,
        "missed": len(missed_at),
        "kdamond_runs_on_cpu0": len(on[0]),
        "of_them_with_a_miss": with_a_miss(on[0]),
        "kdamond_runs_on_cpu1": len(on[1]),
        "of_them_with_a_miss_cpu1": with_a_miss(on[1]),
        "random_instants_with_a_miss": f"{with_a_miss(rnd)} of 200",
        "kdamond_run_ms_median": round(1e3 * float(np.median([r[1] for r in runs])), 2) if runs else None,
    }


if __name__ == "__main__":
    print(json.dumps(main(float(sys.argv[1]) if len(sys.argv) > 1 else 30.0)))
