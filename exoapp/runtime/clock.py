"""Clocks for the control task: one injectable monotonic time source.

* :class:`WallClock` (``--realtime``): ``time.perf_counter`` (monotonic). ``sleep_until`` sleeps
  until ``spin_s`` before the deadline, then spins: ``time.sleep`` alone wakes up to a millisecond
  late on this kernel, asyncio timers round to 1 ms (docs/runtime.md has the measurements).
* :class:`SimClock` (``--fast``): simulated time that jumps to each deadline, so a run is as fast as
  the machine goes and deterministic for a seed. Lateness is zero by construction there.

Schedules are absolute (``deadline = t0 + k·dt``): a late tick never shifts the ones after it.
"""

from __future__ import annotations

import contextlib
import os
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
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


_SCHEDSTAT = "/proc/thread-self/schedstat"  # "<on-CPU ns> <run-delay ns> <timeslices>"


def _delay_and_slices(schedstat: bytes) -> tuple[int, int]:
    """Run delay (ns) and times put on a CPU, from a schedstat line."""
    f = schedstat.split()
    return int(f[1]), int(f[2])


def thread_run_delay_s() -> float | None:
    """Time the calling thread has spent runnable but waiting for a CPU (Linux schedstat), or None.

    Read at the start and the end of a loop, the difference says how much of its lateness was the
    CPU being taken: what is left was the thread blocked (a timer or a lock), or the machine
    itself stalled, which the guest kernel cannot see (docs/runtime.md).
    """
    try:
        with open(_SCHEDSTAT, "rb") as f:
            return _delay_and_slices(f.read())[0] * 1e-9
    except (OSError, ValueError, IndexError):
        return None


def _steal_ticks(stat: bytes) -> int:
    # "cpu  user nice system idle iowait irq softirq steal ..." (all CPUs, in USER_HZ ticks)
    return int(stat.split(b"\n", 1)[0].split()[8])


def _busy_ticks(stat: bytes) -> int:
    # user + nice + system + irq + softirq of "cpu" (guest time is counted in user already)
    f = stat.split(b"\n", 1)[0].split()
    return int(f[1]) + int(f[2]) + int(f[3]) + int(f[6]) + int(f[7])


def machine_busy_s() -> float | None:
    """CPU time this machine's CPUs have spent running anything so far (user, nice, system, irq
    and softirq of /proc/stat's all-CPUs line; not idle, I/O wait or steal), or None where the
    kernel does not report it. 10 ms resolution (USER_HZ). Less this process's own CPU time over
    the same span, it is what the rest of the machine ran meanwhile."""
    try:
        with open("/proc/stat", "rb") as f:
            return _busy_ticks(f.read()) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def machine_steal_s() -> float | None:
    """CPU time the hypervisor has taken from this virtual machine so far, all CPUs together
    (the "steal" column of /proc/stat), or None where the kernel does not report it.

    Read at the start and the end of a loop, the difference is time the guest's CPUs were meant
    to run and did not. A busier guest can lose more, but no priority or affinity inside it wins
    the time back (docs/runtime.md). 10 ms resolution (USER_HZ).
    """
    try:
        with open("/proc/stat", "rb") as f:
            return _steal_ticks(f.read()) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def steal_share(steal_s: float | None, seconds: float, n_cpus: int | None = None) -> float | None:
    """The hypervisor's share (0..1) of this machine's CPU time over ``seconds``: ``steal_s`` (from
    :func:`machine_steal_s`, all CPUs together) over ``seconds`` times the CPUs (``n_cpus``, by
    default this machine's). None when the steal is unknown or the span or CPU count is not
    positive."""
    n = os.cpu_count() if n_cpus is None else n_cpus
    if steal_s is None or seconds <= 0 or not n or n <= 0:
        return None
    return steal_s / (seconds * n)


# Linux's PM QoS interface for the CPUs' wake-up latency: a request holds while its file stays open.
CPU_LATENCY_DEVICE = Path("/dev/cpu_dma_latency")


@dataclass(frozen=True)
class CpuLatencyHold:
    """What :func:`hold_cpu_latency` got: ``held`` with the request in force, else ``error``
    says why not (None for both when no request was asked for)."""

    max_us: int | None
    held: bool
    error: str | None = None


@contextlib.contextmanager
def hold_cpu_latency(max_us: int | None, device: Path | None = None) -> Iterator[CpuLatencyHold]:
    """While the block runs, ask the kernel to keep every CPU's wake-up latency under ``max_us``
    (Linux PM QoS, ``/dev/cpu_dma_latency``, the request that ``cyclictest`` makes too). At 0 an
    idle CPU polls instead of halting, so a timer wakes the control thread without a CPU having to
    leave a sleep state first; on a virtual machine, a halted virtual CPU goes back to the host and
    waits to be run again (docs/runtime.md, "CPU wake-up latency"). It costs power: idle CPUs
    stay busy until the block ends.

    ``max_us`` None or negative (``loop.cpu_latency_us = -1``) asks nothing. Where the device is
    missing or not writable (it needs root or a udev rule), the block runs without the request and
    the hold says why."""
    if max_us is None or max_us < 0:
        yield CpuLatencyHold(None, False)
        return
    path = CPU_LATENCY_DEVICE if device is None else device
    fd: int | None = None
    error = None
    try:
        fd = os.open(path, os.O_WRONLY)
        os.write(fd, struct.pack("=i", max_us))  # the kernel reads one native 32-bit integer
    except OSError as e:
        error = f"cannot {'open' if fd is None else 'write'} {path}: {e.strerror or e}"
    try:
        yield CpuLatencyHold(max_us, error is None, error)
    finally:
        if fd is not None:
            os.close(fd)  # closing the file withdraws the request


# The haltpoll idle driver's polling before halt, on a KVM guest (0 as this project's VM boots).
GUEST_HALT_POLL = Path("/sys/module/haltpoll/parameters/guest_halt_poll_ns")


@contextlib.contextmanager
def guest_halt_poll(ns: int | None, param: Path = GUEST_HALT_POLL) -> Iterator[int | None]:
    """While the block runs, let an idle CPU of a guest whose idle driver is haltpoll poll up to
    ``ns`` before it halts, and put back the value found when the block ends, however it ends.
    Yields the value found (None, and nothing changed, where the guest has no such driver). Not
    used by sessions: a diagnostic of the scripts that compare it with the wake-up latency request
    (docs/runtime.md, "CPU wake-up latency"). Writing needs root (OSError otherwise)."""
    if ns is None or not param.exists():
        yield None
        return
    before = int(param.read_text().strip())
    param.write_text(str(ns))
    try:
        yield before
    finally:
        param.write_text(str(before))


class MissTrace:
    """For each missed deadline: how long the thread waited for a CPU, and how many times it was
    put on a CPU, while it waited for that deadline (schedstat, read before each sleep and again
    after a late wake-up).

    A thread that sleeps to its deadline and runs on is put on a CPU once. A miss with a CPU wait
    near its lateness was the CPU taken by another thread (``cpu_bound``). One put on a CPU more
    than once with little CPU wait woke and blocked again before it could run on: a lock, such as
    the GIL held by another thread of the process, which CPython waits for in slices of the switch
    interval (``blocked_again``). One with neither was woken late (its timer) or the whole machine
    stalled, which the guest kernel cannot see.

    A miss whose deadline had passed before it could sleep (``slept`` false) is judged over the
    tick before it instead: its CPU wait, and the times it was put on a CPU during its work (from
    its late wake-up when it missed too, else from its read before its sleep, the wake from that
    sleep not counted). Put on a CPU there, the tick before was preempted or blocked (a lock, the
    GIL); neither, it ran long on its CPU or carried an earlier tick's lateness (``after_late``).
    Opt-in (``loop.trace_cpu_wait``): the read before each sleep costs a microsecond or two a
    tick. Create and use it in the traced thread.
    """

    KEEP = 200  # misses listed one by one in the summary; the count covers them all

    def __init__(self, keep: int = KEEP) -> None:
        self.keep = keep
        self.misses = 0
        self.cpu_bound = 0  # CPU wait at least half the lateness
        self.blocked_again = 0  # put on a CPU again with little CPU wait: blocked (a lock)
        self.after_late = 0  # never slept, and the tick before neither waited nor blocked
        self.first: list[tuple[int, float, float, int, bool]] = []  # tick, late, wait, on CPU, slept
        self._fd = -1
        self._mark = (0, 0, 0.0)  # run delay ns, times put on a CPU, ahead s: at this tick's mark
        self._mark_before = (0, 0, 0.0)  # the same at the tick before's
        self._wake = (0, 0, -2)  # run delay ns, times put on a CPU, tick: at the last late wake-up
        with contextlib.suppress(OSError):
            self._fd = os.open(_SCHEDSTAT, os.O_RDONLY)

    @property
    def available(self) -> bool:
        return self._fd >= 0

    def _read(self) -> tuple[int, int]:
        return _delay_and_slices(os.pread(self._fd, 64, 0))

    def mark(self, ahead_s: float) -> None:
        """Call just before sleeping until the deadline, ``ahead_s`` before it (negative: passed)."""
        if self._fd >= 0:
            self._mark_before = self._mark
            self._mark = (*self._read(), ahead_s)

    def miss(self, tick: int, late_s: float) -> None:
        """Call after a wake-up late by more than half a period."""
        if self._fd < 0:
            return
        delay, slices = self._read()
        slept = self._mark[2] > 0.0
        if slept:  # the sleep toward this deadline
            wait_ns, on_cpu = delay - self._mark[0], slices - self._mark[1]
            blocked = on_cpu > 1
        else:  # the tick before's work: from its late wake-up, or from its mark less its wake
            if self._wake[2] == tick - 1:
                d0, n0, woke = self._wake[0], self._wake[1], 0
            else:
                d0, n0, ahead0 = self._mark_before
                woke = 1 if ahead0 > 0.0 else 0
            wait_ns, on_cpu = delay - d0, slices - n0 - woke
            blocked = on_cpu > 0
        self._wake = (delay, slices, tick)
        wait = wait_ns * 1e-9
        self.misses += 1
        if wait >= 0.5 * late_s:
            self.cpu_bound += 1
        elif blocked:
            self.blocked_again += 1
        elif not slept:
            self.after_late += 1
        if len(self.first) < self.keep:
            self.first.append((tick, late_s, wait, on_cpu, slept))

    def close(self) -> dict[str, object] | None:
        """The summary (None where schedstat is not available); closes the file."""
        if self._fd < 0:
            return None
        os.close(self._fd)
        self._fd = -1
        return {
            "misses": self.misses,
            "cpu_bound": self.cpu_bound,
            "blocked_again": self.blocked_again,
            "after_late": self.after_late,
            "first": [
                {"tick": k, "late_s": late, "cpu_wait_s": w, "on_cpu": n, "slept": sl}
                for k, late, w, n, sl in self.first
            ],
        }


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
