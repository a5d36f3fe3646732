"""Clocks for the control task: one injectable monotonic time source.

* :class:`WallClock` (``--realtime``): ``time.perf_counter`` (monotonic). ``sleep_until`` sleeps
  until ``spin_s`` before the deadline, then spins: ``time.sleep`` alone wakes up to a millisecond
  late on this kernel, asyncio timers round to 1 ms (docs/runtime.md has the measurements).
* :class:`SimClock` (``--fast``): simulated time that jumps to each deadline, so a run is as fast as
  the machine goes and deterministic for a seed. Lateness is zero by construction there.

Schedules are absolute (``deadline = t0 + k·dt``): a late tick never shifts the ones after it.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    realtime: bool

    def now(self) -> float:
        """Seconds on a monotonic scale."""

    def sleep_until(self, t: float) -> None:
        """Return at (or as soon as possible after) time t."""


class WallClock:
    realtime = True

    def __init__(self, spin_s: float = 200e-6) -> None:
        self.spin_s = spin_s

    def now(self) -> float:
        return time.perf_counter()

    def sleep_until(self, t: float) -> None:
        remaining = t - time.perf_counter() - self.spin_s
        if remaining > 0:
            time.sleep(remaining)
        while time.perf_counter() < t:
            pass


def thread_run_delay_s() -> float | None:
    """Time the calling thread has spent runnable but waiting for a CPU (Linux schedstat), or None.

    Read at the start and the end of a loop, the difference says how much of its lateness was the
    CPU being taken: what is left was the thread blocked (a timer or a lock), or the machine
    itself stalled, which the guest kernel cannot see (docs/runtime.md).
    """
    try:
        with open("/proc/thread-self/schedstat", encoding="ascii") as f:
            return int(f.read().split()[1]) * 1e-9
    except (OSError, ValueError, IndexError):
        return None


class SimClock:
    """Simulated time; also the fake clock of the timing tests (``advance`` injects delays)."""

    realtime = False

    def __init__(self, t0: float = 0.0) -> None:
        self.t = t0

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        self.t = max(self.t, t)

    def advance(self, dt: float) -> None:
        """Let time pass, as slow work inside a tick would."""
        self.t += dt
