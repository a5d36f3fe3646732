"""Which kind of work beside an idle loop makes it miss deadlines: torch, fsynced writes, or none?

    python scripts/load-kinds-vs-misses.py 8 8       # 8 s per loop, 8 reps of every load kind

``scripts/load-vs-misses.py`` found that a ``--fast`` session of the bench's workload beside the
bench's bare loop made it miss two to three times as often. This script takes that workload
apart into synthetic loads, each in its own process, and runs the bench's bare loop (the control
thread's scheduler, priority, switch interval and CPU wake-up latency request; no work) beside
each in turn:

* ``none``: nothing beside the loop;
* ``torch_busy``: one torch thread multiplying 256 × 256 matrices without a pause;
* ``torch_duty``: the same for 3 ms of every 10 ms, sleeping between: the planner process's
  rhythm (a plan every 10 ms, ~3 ms of prediction);
* ``fsync``: a 250 kB file written, fsynced, renamed and its folder fsynced every 0.5 s: the
  recorder's Parquet parts (``recorder.flush_period_s``), under the sessions folder.

The order of the kinds rotates from rep to rep, and each load starts 1 s before its loop and is
killed 1 s before the next, so that the host's noise, which changes from minute to minute on a
virtual machine, falls on every kind alike. One JSON line per loop (rep, load, missed deadlines,
lateness p99 and max, the CPU time the hypervisor took from the machine meanwhile); the last line
sums the misses and the steal per kind and gives the rank correlation of misses with steal over
all loops (docs/runtime.md, "Missed deadlines").
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from scipy.stats import spearmanr

from exoapp.bench import control_bare_loop, loop_brief

TORCH = "import time, torch\ntorch.set_num_threads(1)\na, b = torch.randn(256, 256), torch.randn(256, 256)\n"
DUTY = """
nxt = time.perf_counter()
while True:
    end = time.perf_counter() + {busy}
    while time.perf_counter() < end:
        a @ b
    nxt += {period}
    time.sleep(max(0.0, nxt - time.perf_counter()))
"""
FSYNC = """
import os, time
folder, buf, i, nxt = {folder!r}, os.urandom(250_000), 0, time.monotonic()
while True:
    tmp = os.path.join(folder, f".part-{{i % 8}}.tmp")
    with open(tmp, "wb") as f:
        f.write(buf)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, os.path.join(folder, f"part-{{i % 8}}"))
    d = os.open(folder, os.O_RDONLY)
    os.fsync(d)
    os.close(d)
    i += 1
    nxt += 0.5
    time.sleep(max(0.0, nxt - time.monotonic()))
"""


def loads(folder: str) -> dict[str, str | None]:
    return {
        "none": None,
        "torch_busy": TORCH + "while True:\n    a @ b\n",
        "torch_duty": TORCH + DUTY.format(busy=0.003, period=0.010),
        "fsync": FSYNC.format(folder=folder),
    }


def one(rep: int, name: str, code: str | None, duration_s: float) -> dict[str, Any]:
    p = subprocess.Popen([sys.executable, "-c", code]) if code else None
    try:
        time.sleep(1.0)
        b = control_bare_loop(duration_s)
    finally:
        if p is not None:
            p.kill()
            p.wait()
    if p is not None and p.returncode not in (-9, None):
        sys.exit(f"the {name} load ended by itself (exit {p.returncode})")
    time.sleep(1.0)
    row = {"rep": rep, "load": name, **loop_brief(b)}
    print(json.dumps(row), flush=True)
    return row


def main(duration_s: float, reps: int) -> None:
    Path("sessions").mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="load-kinds-", dir="sessions") as folder:
        kinds = loads(folder)
        names = list(kinds)
        rows = []
        for rep in range(reps):
            k = rep % len(names)
            for name in names[k:] + names[:k]:
                rows.append(one(rep, name, kinds[name], duration_s))
    missed = {n: sum(r["missed"] for r in rows if r["load"] == n) for n in names}
    steal = {n: round(sum(r["steal_s"] or 0.0 for r in rows if r["load"] == n), 2) for n in names}
    rho = spearmanr([r["missed"] for r in rows], [r["steal_s"] or 0.0 for r in rows]).statistic
    print(json.dumps({"missed": missed, "steal_s": steal, "missed_vs_steal_spearman": round(float(rho), 2)}))


if __name__ == "__main__":
    main(float(sys.argv[1]), int(sys.argv[2]))
