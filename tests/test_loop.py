"""The control loop's timing logic, against a fake clock (no wall-clock noise)."""

from __future__ import annotations

import os
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from exoapp.backends.base import Command, Sensors
from exoapp.config import AppConfig
from exoapp.control.impedance import ImpedanceController
from exoapp.control.safety import Safety, SafetyLimits, State
from exoapp.modes.base import Mode, ModeContext, Reference, Worker
from exoapp.robot.dynamics import Dynamics
from exoapp.runtime.clock import SimClock
from exoapp.runtime.loop import ControlLoop, EventQueue
from exoapp.runtime.ring import RingBuffer
from exoapp.runtime.signals import COLUMNS, N_COLUMNS


class FakeBackend:
    """Holds still; ``slow`` maps tick index -> seconds the write pretends to take."""

    name = "fake"

    def __init__(self, clock: SimClock, dt: float, slow: dict[int, float]) -> None:
        self.clock, self.dt_s, self.slow = clock, dt, slow
        self.s = Sensors()
        self.s.q[:] = np.radians([-10, 20, 0, 30, 0])
        self.writes = 0
        self.enabled = True
        self.truth_ = {"label_anomaly": False}

    def read(self) -> Sensors:
        return self.s

    def write(self, cmd: Command) -> None:
        self.clock.advance(self.slow.get(self.writes, 0.0))
        self.writes += 1

    def truth(self) -> dict[str, bool]:
        return self.truth_

    def enable(self) -> None: ...
    def disable(self) -> None:
        self.enabled = False

    def estop(self) -> None: ...
    def close(self) -> None: ...


class Still(Mode):
    name = "still"

    def enter(self, ctx: ModeContext) -> None: ...

    def step(self, t: float, sensors: Sensors, ref: Reference) -> None:
        ref.q_d[:] = sensors.q


def _loop(slow: dict[int, float], *, duration: float = 2.0, mode: Mode | None = None):  # type: ignore[no-untyped-def]
    cfg = AppConfig()
    dt = 1e-3
    clock = SimClock()
    be = FakeBackend(clock, dt, slow)
    dyn = Dynamics.for_segments(0.3, 0.26)
    ring = RingBuffer(5000, N_COLUMNS)
    holder: dict[str, ControlLoop] = {}
    ev = EventQueue(lambda: holder["l"].t, lambda: holder["l"].tick)
    safety = Safety(SafetyLimits.from_config(cfg), dyn, dt, ev)
    loop = ControlLoop(
        backend=be,
        mode=mode or Still(),
        controller=ImpedanceController(cfg.controller, dyn, cfg.sea),
        safety=safety,
        clock=clock,
        dt_s=dt,
        ring=ring,
        events=ev,
        stop_time_s=0.5,
    )
    holder["l"] = loop
    return loop, be, ring, ev


def test_absolute_deadlines_and_overrun_count() -> None:
    # Tick 100 takes 3.4 periods: ticks 101..103 start late, then the schedule catches up
    # without shifting (no re-anchoring on "now").
    loop, _be, ring, _ = _loop({100: 3.4e-3})
    stats = loop.run(2.0)
    rows = ring.drain()
    late = rows[:, COLUMNS.index("late_s")]
    assert stats.ticks == 2000 == len(rows)
    np.testing.assert_allclose(late[101:104], [2.4e-3, 1.4e-3, 0.4e-3], atol=1e-9)
    assert np.all(late[104:] == 0) and np.all(late[:101] == 0)
    assert stats.missed == 2  # ticks late by more than half a period: 101 and 102
    assert rows[:, COLUMNS.index("overrun")].sum() == 2


def test_burst_of_overruns_keeps_every_tick() -> None:
    loop, _, ring, _ = _loop({k: 1.5e-3 for k in range(500, 520)})
    stats = loop.run(2.0)
    rows = ring.drain()
    assert len(rows) == 2000 and np.array_equal(rows[:, 1], np.arange(2000))
    assert stats.missed > 0
    # Time recorded is the schedule's, so the session stays exactly 2 s long.
    assert rows[-1, 0] == 1.999


def test_session_ends_in_a_safe_stop_within_its_duration() -> None:
    loop, be, ring, ev = _loop({}, duration=2.0)
    loop.run(2.0)
    rows = ring.drain()
    state = rows[:, COLUMNS.index("safety_state")]
    assert state[0] == State.OK and state[-1] == State.STOPPED
    kinds = [e[2] for e in ev.drain()]
    assert kinds[:2] == ["safety.stop_request", "safety.stopped"]
    assert not be.enabled  # drives disabled at the end


def test_failing_mode_stops_the_robot_safely() -> None:
    class Broken(Still):
        def step(self, t: float, sensors: Sensors, ref: Reference) -> None:
            if t > 0.5:
                raise RuntimeError("boom")
            super().step(t, sensors, ref)

    loop, _, _, ev = _loop({}, mode=Broken())
    loop.run(5.0)
    events = ev.drain()
    assert events[0][2] == "safety.mode_fault" and "boom" in events[0][3]
    assert loop.safety.done and loop.stats.ticks < 5000  # ended early, arm lowered


def test_inline_worker_runs_at_its_period_in_fast_mode() -> None:
    calls: list[float] = []
    loop, _, _, _ = _loop({})
    loop.add_worker(Worker("probe", 0.1, calls.append))
    loop.run(1.0)
    np.testing.assert_allclose(calls, np.arange(10) * 0.1, atol=1e-9)


class _RealtimeSimClock(SimClock):
    realtime = True  # the loop's realtime paths (worker threads, the trace), on the fake clock


def test_realtime_first_tick_waits_for_the_worker_threads_first_calls() -> None:
    """A worker thread holds the GIL while it starts: the first tick starts after its first
    call, not under it. The fake clock ticks no real time, so without the wait the 50 ticks
    would be done before the worker's first call of 50 ms ends."""
    loop, be, _, _ = _loop({})
    loop.clock = be.clock = _RealtimeSimClock()
    writes_at_call: list[int] = []

    def probe(t: float) -> None:
        if not writes_at_call:
            time.sleep(0.05)
        writes_at_call.append(be.writes)

    loop.add_worker(Worker("probe", 0.01, probe))
    loop.run(0.05)
    assert writes_at_call and writes_at_call[0] == 0


def test_realtime_start_goes_on_without_a_worker_that_fails_or_hangs(monkeypatch: pytest.MonkeyPatch) -> None:
    import exoapp.runtime.loop as loop_mod

    monkeypatch.setattr(loop_mod, "WORKER_START_S", 0.05)
    loop, be, _, ev = _loop({})
    loop.clock = be.clock = _RealtimeSimClock()
    hold = threading.Event()

    def broken(t: float) -> None:
        raise RuntimeError("no model")

    loop.add_worker(Worker("broken", 0.01, broken))
    loop.add_worker(Worker("stuck", 0.01, lambda t: hold.wait(5.0)))
    t0 = time.monotonic()
    try:
        loop.run(1.0)
    finally:
        hold.set()
    assert time.monotonic() - t0 < 3.0  # neither held the start for long
    kinds = [e[2] for e in ev.drain()]
    assert "loop.worker_slow_start" in kinds
    assert "broken" in loop.stats.worker_errors  # the failure still stops the robot safely
    assert loop.stats.stopped_by == "worker broken failed: RuntimeError: no model"


def test_ring_buffer_wraps_and_counts_drops() -> None:
    r = RingBuffer(4, 2)
    for i in range(3):
        r.push(np.array([i, i]))
    assert r.drain()[:, 0].tolist() == [0, 1, 2]
    for i in range(3, 9):
        r.push(np.array([i, i]))
    assert r.dropped == 2
    assert r.drain()[:, 0].tolist() == [3, 4, 5, 6]


def test_miss_trace_records_each_missed_tick_and_its_cpu_wait() -> None:
    """loop.trace_cpu_wait: every miss is traced with the CPU wait of its sleep. The fake clock
    sleeps no real time, so the waits are near zero: none counts as CPU-bound."""

    class RealtimeSimClock(SimClock):
        realtime = True  # the trace, like the run-delay figure, is for realtime runs only

    loop, be, _ring, _ = _loop({100: 3.4e-3, 700: 1.7e-3})
    loop.clock = be.clock = RealtimeSimClock()
    loop.trace_cpu_wait = True
    stats = loop.run(2.0)
    tr = stats.miss_trace
    assert tr is not None and stats.run_delay_s is not None and stats.run_delay_s >= 0.0
    assert tr["misses"] == stats.missed == 3 and tr["cpu_bound"] == 0
    # The delays are injected into ticks 100 and 700: the misses after them had no time to sleep,
    # and are judged over the tick before (after_late, or blocked_again should the OS have
    # preempted this thread there).
    assert [m["slept"] for m in tr["first"]] == [False, False, False]
    assert tr["after_late"] + tr["blocked_again"] == 3
    assert [m["tick"] for m in tr["first"]] == [101, 102, 701]
    np.testing.assert_allclose([m["late_s"] for m in tr["first"]], [2.4e-3, 1.4e-3, 0.7e-3], atol=1e-9)
    assert all(0.0 <= m["cpu_wait_s"] < 1e-3 for m in tr["first"])


def _fds_to(path: Path) -> int:
    """How many of this process's open files are ``path``."""
    fds = Path("/proc/self/fd")
    return sum(1 for fd in fds.iterdir() if os.path.realpath(fd) == str(path.resolve()))


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs /proc (Linux)")
def test_the_cpu_latency_request_is_held_while_the_block_runs(tmp_path: Path) -> None:
    from exoapp.runtime.clock import hold_cpu_latency

    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    with hold_cpu_latency(7, dev) as hold:
        assert hold.held and hold.max_us == 7 and hold.error is None
        assert _fds_to(dev) == 1  # the request lasts while its file is open
        assert dev.read_bytes() == struct.pack("=i", 7)  # one native 32-bit integer, as the kernel reads
    assert _fds_to(dev) == 0  # withdrawn


_DEVICE = Path("/dev/cpu_dma_latency")


@pytest.mark.skipif(not os.access(_DEVICE, os.W_OK), reason="needs write access to /dev/cpu_dma_latency")
def test_the_kernel_takes_the_request_and_drops_it_with_the_file() -> None:
    """Read back, the device gives the aggregate of all requests in force: the one held here
    must show (unless another process holds a lower one), and go once the block ends."""
    from exoapp.runtime.clock import hold_cpu_latency

    def in_force() -> int:
        return int(struct.unpack("=i", _DEVICE.read_bytes()[:4])[0])

    before = in_force()
    with hold_cpu_latency(3) as hold:
        assert hold.held and in_force() == min(before, 3)
    assert in_force() == before


def test_guest_halt_poll_is_put_back_as_found_however_the_block_ends(tmp_path: Path) -> None:
    from exoapp.runtime.clock import guest_halt_poll

    param = tmp_path / "guest_halt_poll_ns"
    param.write_text("200000\n")
    with guest_halt_poll(1_000_000, param) as before:
        assert before == 200000 and param.read_text() == "1000000"
    assert param.read_text() == "200000"
    with pytest.raises(RuntimeError), guest_halt_poll(0, param):
        assert param.read_text() == "0"
        raise RuntimeError("a loop that failed")
    assert param.read_text() == "200000"
    with guest_halt_poll(None, param) as before:  # nothing asked: left alone
        assert before is None and param.read_text() == "200000"
    with guest_halt_poll(5, tmp_path / "no-haltpoll-driver") as before:
        assert before is None and not (tmp_path / "no-haltpoll-driver").exists()


def test_a_refused_cpu_latency_request_says_why_and_runs_the_block(tmp_path: Path) -> None:
    from exoapp.runtime.clock import hold_cpu_latency

    ran = []
    with hold_cpu_latency(0, tmp_path / "no" / "device") as hold:
        ran.append(hold)
    assert ran and not hold.held and hold.error is not None and "cannot open" in hold.error
    if Path("/dev/full").exists():  # opens, and refuses every write
        with hold_cpu_latency(0, Path("/dev/full")) as hold:
            assert not hold.held and hold.error is not None and "cannot write" in hold.error
    with hold_cpu_latency(None) as hold:
        assert not hold.held and hold.error is None  # nothing asked


def test_a_realtime_run_holds_the_cpu_latency_and_logs_either_way(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import exoapp.runtime.clock as clock_mod

    class RealtimeSimClock(SimClock):
        realtime = True

    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    monkeypatch.setattr(clock_mod, "CPU_LATENCY_DEVICE", dev)
    kinds = []
    for device_there in (True, False):
        if not device_there:
            dev.unlink()
        loop, be, _ring, ev = _loop({})
        loop.clock = be.clock = RealtimeSimClock()
        loop.cpu_latency_us = 0
        stats = loop.run(0.6)
        assert stats.ticks == 600  # a refused request does not stop the session
        got = [e[2] for e in ev.drain() if e[2].startswith("loop.cpu_latency")]
        kinds.append(got)
        assert stats.cpu_latency_us == (0 if device_there else None)
    assert kinds == [["loop.cpu_latency"], ["loop.cpu_latency_unavailable"]]
    # A --fast run asks nothing (SimClock is not realtime), nor does a realtime run at -1.
    for realtime, us in ((False, 0), (True, -1)):
        loop, be, _ring, ev = _loop({})
        if realtime:
            loop.clock = be.clock = RealtimeSimClock()
        loop.cpu_latency_us = us
        assert loop.run(0.6).cpu_latency_us is None
        assert not [e for e in ev.drain() if e[2].startswith("loop.cpu_latency")]


def test_miss_trace_tells_a_cpu_wait_from_a_wake_that_blocked_again() -> None:
    from exoapp.runtime.clock import MissTrace

    tr = MissTrace(keep=5)
    assert tr.available  # Linux: /proc/thread-self/schedstat
    # (run delay ns, times put on a CPU), as the thread's counters run: at each mark, then after
    # each late wake-up
    reads = iter(
        [
            (0, 10),
            (900_000, 11),
            (900_000, 20),
            (1_000_000, 27),
            (1_000_000, 30),
            (1_100_000, 31),
            (1_100_000, 40),
            (1_100_000, 40),
            (1_100_000, 50),
            (1_100_000, 51),
            (1_100_000, 51),
        ]
    )
    tr._read = lambda: next(reads)  # type: ignore[method-assign]
    tr.mark(0.9e-3)
    tr.miss(5, 1.2e-3)  # waited 0.9 of 1.2 ms late: the CPU was taken
    tr.mark(0.9e-3)
    tr.miss(9, 1.2e-3)  # 0.1 ms wait, put on a CPU 7 times: woke and blocked again (a lock)
    tr.mark(0.9e-3)
    tr.miss(12, 1.2e-3)  # 0.1 ms wait, put on a CPU once: woken late, or a machine stall
    tr.mark(-0.3e-3)
    # Its deadline had passed before the sleep. Tick 12 missed too, so its work is counted from
    # its late wake-up: put on a CPU 40 - 31 = 9 times, it blocked.
    tr.miss(13, 0.6e-3)
    tr.mark(0.5e-3)  # tick 19, on time
    tr.mark(-0.2e-3)
    # Tick 19 did not miss: from its mark, less the wake from its sleep, 51 - 50 - 1 = 0. It never
    # left its CPU: it ran long.
    tr.miss(20, 0.6e-3)
    out = tr.close()
    assert out == {
        "misses": 5,
        "cpu_bound": 1,
        "blocked_again": 2,
        "after_late": 1,
        "first": [
            {"tick": 5, "late_s": 1.2e-3, "cpu_wait_s": pytest.approx(9e-4), "on_cpu": 1, "slept": True},
            {"tick": 9, "late_s": 1.2e-3, "cpu_wait_s": pytest.approx(1e-4), "on_cpu": 7, "slept": True},
            {"tick": 12, "late_s": 1.2e-3, "cpu_wait_s": pytest.approx(1e-4), "on_cpu": 1, "slept": True},
            {"tick": 13, "late_s": 0.6e-3, "cpu_wait_s": 0.0, "on_cpu": 9, "slept": False},
            {"tick": 20, "late_s": 0.6e-3, "cpu_wait_s": 0.0, "on_cpu": 0, "slept": False},
        ],
    }


def test_miss_trace_sees_a_thread_wait_for_the_gil() -> None:
    """The real schedstat: a thread whose sleep ends while another thread holds the GIL in one C
    call (no switch interval interrupts it) is put on a CPU again and again as it waits in slices
    of the switch interval, with little CPU wait; one that sleeps alone is put on a CPU once."""
    import re
    import sys
    import threading

    from exoapp.runtime.clock import MissTrace

    got: dict[str, tuple[int, int]] = {}
    started = threading.Event()

    def sleeper(name: str) -> None:
        tr = MissTrace()
        tr.mark(0.1)
        started.set()
        time.sleep(0.1)
        tr.miss(0, 1.0)
        got[name] = (tr.blocked_again, tr.first[0][3])
        tr.close()

    old = sys.getswitchinterval()
    sys.setswitchinterval(2e-4)
    try:
        alone = threading.Thread(target=sleeper, args=("alone",))
        alone.start()
        alone.join()
        started.clear()
        held = threading.Thread(target=sleeper, args=("held",))
        held.start()
        started.wait()
        # One C call that keeps the GIL for about 0.4 s past the sleep's end: a regex that
        # backtracks through every way of splitting 33 characters.
        re.match(r"(a|aa)*c", "a" * 33)
        held.join()
    finally:
        sys.setswitchinterval(old)
    assert got["alone"][1] <= 2
    assert got["held"][0] == 1 and got["held"][1] >= 10, got


def test_an_estop_latched_after_apply_stops_that_ticks_command() -> None:
    """Another thread (the operator's second Ctrl-C) may latch the e-stop between the safety
    layer's apply() and the write: that tick's command must not go out, and the row must say so."""
    loop, be, ring, _ = _loop({}, duration=1.0)
    sent: list[tuple[object, float]] = []
    be.write = lambda cmd: sent.append((cmd.mode, float(np.abs(cmd.u).max())))  # type: ignore[method-assign]
    estops: list[int] = []
    be.estop = lambda: estops.append(len(sent))  # type: ignore[method-assign]
    safety = loop.safety
    apply = safety.apply

    def apply_then_estop(t, s, u):  # type: ignore[no-untyped-def]
        cmd = apply(t, s, u)
        if len(sent) == 300:  # as if latched from another thread right after this apply()
            cmd.u[:] = 1.0  # a torque that would go out
            safety.estop("second Ctrl-C")
        return cmd

    safety.apply = apply_then_estop  # type: ignore[method-assign]
    loop.run(1.0)
    rows = ring.drain()
    from exoapp.backends.base import DriveMode

    assert sent[299][0] is DriveMode.TORQUE and sent[300] == (DriveMode.OFF, 0.0)
    assert estops == [300]  # the drives are told before that tick's write
    state = rows[:, COLUMNS.index("safety_state")]
    u = rows[:, [COLUMNS.index(f"u_{i}") for i in range(1, 6)]]
    assert state[300] == int(State.ESTOPPED) and np.all(state[:300] != int(State.ESTOPPED))
    assert np.abs(u[state == int(State.ESTOPPED)]).max() == 0.0


def test_an_estop_latched_after_the_tick_read_the_state_still_reaches_the_backend() -> None:
    """The operator's second Ctrl-C may latch the e-stop after a tick read the safety state (here:
    during its write). The loop must not end on that tick without telling the backend: one more
    tick sends the e-stop and records it (seen in a clean-clone run on a slow host, where the
    session ended with the state STOPPING and the backend's e-stop unsent)."""
    loop, be, ring, _ = _loop({}, duration=1.0)
    sent: list[tuple[object, float]] = []
    estops: list[int] = []
    be.estop = lambda: estops.append(len(sent))  # type: ignore[method-assign]
    safety = loop.safety

    def write_then_estop(cmd):  # type: ignore[no-untyped-def]
        sent.append((cmd.mode, float(np.abs(cmd.u).max())))
        if len(sent) == 301:  # as if latched from another thread while tick 300 writes
            safety.estop("second Ctrl-C")

    be.write = write_then_estop  # type: ignore[method-assign]
    loop.run(1.0)
    rows = ring.drain()
    from exoapp.backends.base import DriveMode

    assert len(sent) == 302 and sent[301] == (DriveMode.OFF, 0.0)  # one more tick, torque off
    assert estops == [301]  # the backend is told, before that tick's write
    state = rows[:, COLUMNS.index("safety_state")]
    assert len(rows) == 302 and state[-1] == int(State.ESTOPPED)
    assert np.all(state[:301] != int(State.ESTOPPED))
