"""Does the hypervisor's reclaim of freed guest memory (virtio-balloon free page reporting) stall the loop?

    python scripts/page-reporting-vs-stalls.py 20            # as the machine is
    python scripts/page-reporting-vs-stalls.py 20 --order 11  # reporting off for the run (root)
    python scripts/page-reporting-vs-stalls.py 30 --sessions 3  # realtime sessions, as booted and off

A bare loop on the control thread's scheduler, priority and CPU wake-up latency request (no work)
runs for the given seconds while a child process allocates and frees 500 MB every 3 s, as a
session's processes do when they start and end. A sampler process notes each interrupt of the
balloon's reporting queue (``virtio*-reporting_vq`` in ``/proc/interrupts``): the host's answer
to one report of freed 2 MB blocks. The script prints the loop's stalls longer than 5 ms and the
reports, both in seconds from the loop's start, and the missed deadlines.

``--sessions R`` runs, instead, R reps of the bench's realtime session (active mirroring of a
UE-ADL trial with the predictor and the detector live; set ``EXOAPP_UEADL``; overrun stop off),
once with the order as booted and once at 11, one JSON line each: missed deadlines, the
hypervisor's steal and the reports during it (start and end included).

``--order N`` writes N to ``/sys/module/page_reporting/parameters/page_reporting_order`` for the
run and restores it after (blocks of order N and above are reported; 11 is above the largest, so
nothing is). docs/runtime.md, "Missed deadlines", has the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from exoapp.config import AppConfig
from exoapp.doctor import reporting_interrupts
from exoapp.runtime.clock import WallClock, hold_cpu_latency

ORDER = Path("/sys/module/page_reporting/parameters/page_reporting_order")

SAMPLER = r"""
import sys, time
from exoapp.doctor import reporting_interrupts
end = time.perf_counter() + float(sys.argv[1])
last = None
with open("/proc/interrupts") as f:
    while time.perf_counter() < end:
        f.seek(0)
        c = reporting_interrupts(f.read())
        if c != last:
            print(time.perf_counter(), c, flush=True)
            last = c
        time.sleep(0.001)
"""

CHURN = "import numpy as np; a = np.ones(500 * 131072); a.sum()"


def loop(duration_s: float, t0_out: list[float]) -> np.ndarray:
    lc = AppConfig().loop
    clock, dt = WallClock(lc.spin_s), 1.0 / lc.rate_hz
    late = np.zeros(round(duration_s * lc.rate_hz))

    def run() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(lc.rt_priority))
        except PermissionError:
            print("SCHED_FIFO refused: the loop runs at normal priority", file=sys.stderr)
        with hold_cpu_latency(lc.cpu_latency_us):
            t0_out.append(t0 := clock.now())
            for k in range(len(late)):
                clock.sleep_until(d := t0 + k * dt)
                late[k] = clock.now() - d

    sys.setswitchinterval(lc.switch_interval_s)
    th = threading.Thread(target=run, name="bare")
    th.start()
    for _ in range(int(duration_s // 3)):
        time.sleep(3.0)
        subprocess.run([sys.executable, "-c", CHURN], check=True)
    th.join()
    return late


def reports() -> int:
    """Reports the host has answered since boot (``exoapp doctor``'s count)."""
    return reporting_interrupts(Path("/proc/interrupts").read_text()) or 0


def sessions(duration_s: float, reps: int, booted: str) -> None:
    import tempfile

    from exoapp.bench import session_run, workload
    from exoapp.config import without_overrun_stop

    work = workload("mirror")
    work = {**work, "overrides": without_overrun_stop(work["overrides"])}
    with tempfile.TemporaryDirectory(prefix="exoapp-reporting-") as d:
        for rep in range(reps):
            for order in (booted, "11"):
                ORDER.write_text(order)
                try:
                    r0 = reports()
                    s, _ = session_run("mirror", duration_s, True, Path(d) / f"{rep}-{order}", work=work)
                    n = reports() - r0
                finally:
                    ORDER.write_text(booted)
                stolen = s.get("machine_steal_s")
                line = {"rep": rep, "page_reporting_order": order, "missed": s["loop"]["missed"]}
                line |= {"steal_s": None if stolen is None else round(stolen, 2), "reports": n}
                print(json.dumps(line), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("seconds", type=float)
    ap.add_argument("--order", type=int, help="page_reporting_order for the run (root)")
    ap.add_argument(
        "--sessions", type=int, metavar="R", help="R reps of realtime sessions, as booted and at 11"
    )
    a = ap.parse_args()
    if reporting_interrupts(Path("/proc/interrupts").read_text()) is None:  # None: no queue at all
        sys.exit("no free page reporting queue in /proc/interrupts: no host reclaims memory that way")
    old = ORDER.read_text().strip() if ORDER.exists() else None
    if a.sessions is not None:
        if old is None:
            sys.exit(f"{ORDER} is missing")
        sessions(a.seconds, a.sessions, old)
        return
    if a.order is not None:
        if old is None:
            sys.exit(f"{ORDER} is missing")
        ORDER.write_text(str(a.order))
    try:
        sampler = subprocess.Popen(
            [sys.executable, "-c", SAMPLER, str(a.seconds + 1)], stdout=subprocess.PIPE, text=True
        )
        t0: list[float] = []
        late = loop(a.seconds, t0)
        out, _ = sampler.communicate()
    finally:
        if a.order is not None and old is not None:
            ORDER.write_text(old)
    report_s = [round(float(t) - t0[0], 3) for t, _ in (ln.split() for ln in out.splitlines()[1:])]
    big = np.flatnonzero(late > 5e-3)
    starts = big[np.r_[True, np.diff(big) > 3]] if big.size else big
    stalls = [[round(s / 1000, 3), round(float(late[s : s + 50].max()) * 1e3, 1)] for s in starts]
    print(
        json.dumps(
            {
                "page_reporting_order": a.order if a.order is not None else old,
                "missed": int(np.sum(late > 5e-4)),
                "stalls_over_5ms_s_ms": stalls,
                "reports_s": report_s,
            }
        )
    )


if __name__ == "__main__":
    main()
