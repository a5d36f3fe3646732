"""Does the models' load make an idle loop miss deadlines, and does affinity or a longer spin win it back?

    python scripts/load-vs-misses.py 10 8          # conditions: stopped, running, pinned
    python scripts/load-vs-misses.py 10 8 spin     # conditions: spin 200 µs, spin 700 µs (load running)

One ``--fast`` session of the bench's workload (active mirroring of a UE-ADL trial, the predictor
and the detector inline: set ``EXOAPP_UEADL``) loads the machine for the whole run, as the bench's
"bare loop beside the models" does. Each rep runs ``exoapp bench``'s bare loop (the control
thread's scheduler, priority, switch interval and CPU wake-up latency request; no work) once per
condition, one after the other, so that the host's noise, which changes from minute to minute on a
virtual machine, falls on every condition alike:

* ``stopped``: the load's processes held with SIGSTOP (their memory stays), as an idle machine;
* ``running``: the load free to run on either CPU;
* ``pinned``: the load's threads on CPU 1, the loop's on CPU 0;
* ``spin200`` and ``spin700``: the load running; the loop sleeps until 200 µs (the default
  ``loop.spin_s``) or 700 µs before each deadline, then spins.

One JSON line per loop: rep, condition, missed deadlines, lateness p99 and max, and the CPU time
the hypervisor took from the machine meanwhile; a last line sums the misses per condition
(docs/runtime.md, "Missed deadlines").
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

from exoapp.bench import control_bare_loop, fast_load, loop_brief, workload
from exoapp.config import AppConfig
from exoapp.runtime.cpu import descendants


def pin(pids: list[int], cpus: set[int]) -> None:
    for p in pids:
        for t in Path(f"/proc/{p}/task").glob("*"):
            with contextlib.suppress(OSError):  # a thread that ended meanwhile
                os.sched_setaffinity(int(t.name), cpus)


def one(rep: int, cond: str, pids: list[int], every: set[int], duration_s: float) -> int:
    lc = AppConfig().loop
    spin = {"spin700": 700e-6}.get(cond, lc.spin_s)
    pin(pids, {1} if cond == "pinned" else every)
    os.sched_setaffinity(0, {0} if cond == "pinned" else every)  # the loop's thread inherits it
    if cond == "stopped":
        for p in pids:
            os.kill(p, signal.SIGSTOP)
    time.sleep(0.5)
    try:
        b = control_bare_loop(duration_s, spin_s=spin)
    finally:
        if cond == "stopped":
            for p in pids:
                os.kill(p, signal.SIGCONT)
        os.sched_setaffinity(0, every)
    print(json.dumps({"rep": rep, "condition": cond, **loop_brief(b)}), flush=True)
    return int(b["missed"])


def main(duration_s: float, reps: int, which: str) -> None:
    conds = ("spin200", "spin700") if which == "spin" else ("stopped", "running", "pinned")
    every = os.sched_getaffinity(0)
    if len(every) < 2 and "pinned" in conds:
        sys.exit("pinning needs two CPUs")
    total = dict.fromkeys(conds, 0)
    with (
        tempfile.TemporaryDirectory(prefix="exoapp-load-") as d,
        fast_load(Path(d), workload("mirror")) as load,
    ):
        if load["failed"]:
            sys.exit(load["failed"])
        pids = descendants(os.getpid())
        try:
            for rep in range(reps):
                for cond in conds:
                    total[cond] += one(rep, cond, pids, every, duration_s)
        finally:
            pin(pids, every)
    print(json.dumps({"missed": total}))


if __name__ == "__main__":
    main(float(sys.argv[1]), int(sys.argv[2]), sys.argv[3] if len(sys.argv) > 3 else "affinity")
