"""Does holding the CPUs' wake-up latency at 0 (``loop.cpu_latency_us``) change the missed deadlines?

    python scripts/cpu-latency-vs-misses.py bare 20 4      # bare loops beside the bench's load
    python scripts/cpu-latency-vs-misses.py session 30 4   # realtime sessions of the bench's workload
    python scripts/cpu-latency-vs-misses.py session 30 3 haltpoll   # and a third setting, below

Each of the reps runs one loop without the request (``cpu_latency_us`` -1) and then one with it
(0), so that the host's noise, which changes from minute to minute on a virtual machine, falls on
both alike. ``bare``: ``exoapp bench``'s bare loop (the control thread's scheduler and priority,
no work) while a ``--fast`` session of the bench's workload loads the machine, as its "bare loop
beside the models" does. ``session``: the bench's realtime session itself (active mirroring of a
UE-ADL trial, the predictor and the detector live; set ``EXOAPP_UEADL``), overrun stop off, each
right after an idle bare loop of the same length with the same setting, as the bench compares them.

With ``haltpoll`` (root, on a guest whose idle driver is haltpoll), each rep runs a third setting
after the two: no request, while the guest's idle CPUs poll up to 1 ms before they halt
(``/sys/module/haltpoll/parameters/guest_halt_poll_ns``, put back as found; the first two
settings run with it at 0, as this project's VM boots; ``scripts/stall-phase.py`` found the idle
bare loop missing almost nothing that way).

One JSON line per loop: which loop, its missed deadlines, lateness p99 and max, and the CPU time
the hypervisor took from the machine meanwhile (docs/runtime.md, "CPU wake-up latency").
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path
from typing import Any

from exoapp.bench import control_bare_loop, fast_load, session_run, workload
from exoapp.config import without_overrun_stop
from exoapp.runtime.clock import guest_halt_poll

POLL_NS = 1_000_000  # the third setting's polling before halt


def line(
    loop: str,
    rep: int,
    us: int,
    poll_ns: int | None,
    missed: int,
    p99_s: float,
    max_s: float,
    steal_s: float | None,
) -> str:
    return json.dumps(
        {
            "loop": loop,
            "rep": rep,
            "cpu_latency_us": us,
            "halt_poll_ns": poll_ns,
            "missed": missed,
            "late_p99_us": round(p99_s * 1e6, 1),
            "late_max_us": round(max_s * 1e6),
            "steal_s": None if steal_s is None else round(steal_s, 2),
        }
    )


def one_bare(loop: str, rep: int, duration_s: float, us: int, poll_ns: int | None = None) -> None:
    b = control_bare_loop(duration_s, cpu_latency_us=us)
    if us >= 0 and b["cpu_latency_us"] is None:
        sys.exit(f"the request was refused: {b['cpu_latency_error']}")
    ls = b["late_s"]
    print(line(loop, rep, us, poll_ns, b["missed"], ls["p99"], ls["max"], b["steal_s"]), flush=True)


def bare(duration_s: float, reps: int, root: Path) -> None:
    with fast_load(root / "load", workload("mirror")) as load:
        if load["failed"]:
            sys.exit(load["failed"])
        for rep in range(reps):
            for us in (-1, 0):
                one_bare("bare beside the models", rep, duration_s, us)


def session(duration_s: float, reps: int, root: Path, haltpoll: bool = False) -> None:
    """Per rep, each setting (the request; the guest's halt polling, None: as the system has it):
    an idle bare loop, then the bench's realtime session, both under it."""
    work = workload("mirror")
    settings: list[tuple[int, int | None]] = (
        [(-1, 0), (0, 0), (-1, POLL_NS)] if haltpoll else [(-1, None), (0, None)]
    )
    for rep in range(reps):
        for us, poll_ns in settings:
            with guest_halt_poll(poll_ns):
                one_bare("bare, idle", rep, duration_s, us, poll_ns)
                over: dict[str, Any] = without_overrun_stop(work["overrides"])
                over = {**over, "loop": {**over.get("loop", {}), "cpu_latency_us": us}}
                s, _ = session_run(
                    "mirror",
                    duration_s,
                    True,
                    root / f"{rep}-{us}-{poll_ns}",
                    work={**work, "overrides": over},
                )
            if us >= 0 and s.get("cpu_latency_us") is None:
                sys.exit("the request was refused (see the session's loop.cpu_latency_unavailable event)")
            lp = s["loop"]
            stolen = s.get("machine_steal_s")
            print(
                line("session", rep, us, poll_ns, lp["missed"], lp["late_p99_s"], lp["late_max_s"], stolen),
                flush=True,
            )


if __name__ == "__main__":
    what, seconds, n = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
    with tempfile.TemporaryDirectory(prefix="exoapp-cpu-latency-") as d:
        if what == "session":
            session(seconds, n, Path(d), sys.argv[4:] == ["haltpoll"])
        else:
            bare(seconds, n, Path(d))
