"""The fixed-rate control task.

One tick (no file or network I/O, no logging; events go to a deque that the recorder drains)::

    wait for deadline k (absolute)  -> lateness
    sensors = backend.read()
    mode.step(...)                  -> reference q_r, q_d, q̇_d, q̈_d, s
    u = controller.step(...)        -> eqs. (3), (4), (45)
    cmd = safety.apply(...)         -> clamp / stop / hold
    backend.write(cmd)
    ring <- every signal of the tick

The loop ends with a safe stop: at the planned end (early enough that the stop fits inside the
session's duration), on a stop request (Ctrl-C, SIGTERM, operator), or on a safety stop; it then
keeps ticking until the safety layer reports done, and disables the drives.
"""

from __future__ import annotations

import collections
import contextlib
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from exoapp.backends.base import Backend, DriveMode
from exoapp.control.safety import Safety, State
from exoapp.modes.base import Controller, Mode, Reference, Worker
from exoapp.runtime.clock import Clock, MissTrace, hold_cpu_latency, machine_steal_s, thread_run_delay_s
from exoapp.runtime.cpu import name_this_thread, part_name
from exoapp.runtime.ring import Ring
from exoapp.runtime.signals import SLICES, TickRecord

# Row indices of the scalar columns, for the tick (``rec.set`` looks each name up).
_I_T, _I_TICK, _I_LABEL = SLICES["t"].start, SLICES["tick"].start, SLICES["label_anomaly"].start
_I_SCORE, _I_W, _I_LATE = SLICES["anomaly_score"].start, SLICES["w"].start, SLICES["late_s"].start
_I_OVERRUN, _I_STATE = SLICES["overrun"].start, SLICES["safety_state"].start
_I_FLAGS, _I_TICK_S = SLICES["safety_flags"].start, SLICES["tick_s"].start
_I_CTRL_S = SLICES["ctrl_s"].start
_TORQUE = DriveMode.TORQUE
_OFF = DriveMode.OFF
_ESTOPPED = State.ESTOPPED
WORKER_START_S = 2.0  # the longest the first tick waits for the worker threads' first calls


@dataclass
class LoopStats:
    ticks: int = 0
    missed: int = 0  # ticks late by more than half a period
    late_max_s: float = 0.0
    run_delay_s: float | None = None  # runnable but off-CPU over the run (realtime; Linux only)
    steal_s: float | None = None  # CPU time the hypervisor took from the machine over the run
    miss_trace: dict[str, Any] | None = None  # per-miss CPU waits (loop.trace_cpu_wait)
    cpu_latency_us: int | None = None  # the CPU wake-up latency request held (loop.cpu_latency_us)
    stopped_by: str = ""
    worker_errors: dict[str, str] = field(default_factory=dict)


class EventQueue:
    """Events raised inside the tick, drained by the recorder thread (deque ops are atomic)."""

    def __init__(self, clock_t: Callable[[], float], tick: Callable[[], int]) -> None:
        self.q: collections.deque[tuple[float, int, str, str, dict[str, Any]]] = collections.deque()
        self._t = clock_t
        self._tick = tick

    def __call__(self, kind: str, message: str, **extra: Any) -> None:
        self.q.append((self._t(), self._tick(), kind, message, extra))

    def drain(self) -> list[tuple[float, int, str, str, dict[str, Any]]]:
        out = []
        while self.q:
            out.append(self.q.popleft())
        return out


class ControlLoop:
    def __init__(
        self,
        *,
        backend: Backend,
        mode: Mode,
        controller: Controller,
        safety: Safety,
        clock: Clock,
        dt_s: float,
        ring: Ring,
        events: EventQueue,
        stop_time_s: float,
    ) -> None:
        self.backend = backend
        self.mode = mode
        self.ctrl = controller
        self.safety = safety
        self.clock = clock
        self.dt = dt_s
        self.ring = ring
        self.events = events
        self.stop_time_s = stop_time_s  # how long a safe stop takes (ramp + release)
        # A planned end may tick on past the duration for this long while the release lowers the arm
        # (the safety layer turns the drives off by then: SafetyLimits.release_max_s).
        self.overtime_s = 0.0
        self.workers: list[Worker] = []
        self.stop_event = threading.Event()
        self.stats = LoopStats()
        self.rec = TickRecord()
        self.ref = Reference()
        self.tick = 0
        self.t = 0.0
        self._truth = backend.truth()
        self._estop_sent = False
        self.rt_priority = 0  # SCHED_FIFO priority of the control thread in realtime (0: normal)
        self.overrun_burst = 20  # missed deadlines in a row that stop the robot (loop.overrun_burst)
        self.trace_cpu_wait = False  # loop.trace_cpu_wait: a MissTrace in realtime runs
        self.cpu_latency_us = -1  # loop.cpu_latency_us, held in realtime runs (-1: no request)
        self._threads: list[threading.Thread] = []
        # CPU seconds of each of the loop's threads that has ended (its worker threads, and the
        # control thread as the session records it), by its name in the CPU shares
        self.thread_cpu_s: dict[str, float] = {}
        # The live anomaly detector (exoapp.detect.live.LiveDetector), set by run_session when
        # cfg.detector.enabled; its push() runs in the tick, its scoring in a worker (issue 7).
        self.detector: Any = None

    # ---------------------------------------------------------------- workers
    def add_worker(self, w: Worker) -> None:
        self.workers.append(w)

    def set_controller(self, ctrl: Controller) -> None:
        """Replace the control law (before the first tick; a mode's ``enter`` may call it)."""
        self.ctrl = ctrl

    def _start_worker_threads(self) -> None:
        """Start each worker's thread and wait until its first call is done (at most
        ``WORKER_START_S``), before the first tick.

        A new thread still holds the GIL for its start-up and first call. Were the first tick
        running then, it would wait for the GIL, and if the OS had put the new thread aside for
        another process, it would wait until the thread got a CPU again: the first tick of a
        realtime mirroring session waited 8.6 ms so, with 0.3 ms of its own CPU time
        (docs/runtime.md, "Starting")."""
        started = []
        for w in self.workers:
            first = threading.Event()
            th = threading.Thread(
                target=self._worker_thread, args=(w, first), name=f"exoapp-{w.name}", daemon=True
            )
            th.start()
            self._threads.append(th)
            started.append((w, first))
        t_end = time.monotonic() + WORKER_START_S
        for w, first in started:
            if not first.wait(max(0.0, t_end - time.monotonic())):
                self.events(
                    "loop.worker_slow_start",
                    f"worker {w.name}: its first call took over {WORKER_START_S:.0f} s; ticking without it",
                )

    def _worker_thread(self, w: Worker, first: threading.Event) -> None:
        # A Linux thread starts with its creator's name: without its own it would be counted in
        # the control thread's share of the CPU (summary.json's cpu_share). It ends before the
        # session reads the shares, so it reports its CPU time itself.
        name_this_thread(f"exo-{w.name}")
        try:
            self._worker_loop(w, first)
        finally:
            first.set()  # a worker that failed (or never ran) holds up nothing
            name = part_name(w.name)
            self.thread_cpu_s[name] = self.thread_cpu_s.get(name, 0.0) + time.thread_time()

    def _worker_loop(self, w: Worker, first: threading.Event) -> None:
        nxt = time.perf_counter()
        while not self.stop_event.is_set() and self.safety.state != State.ESTOPPED:
            try:
                w.fn(self.t)
            except Exception as e:  # a failed worker must stop the robot, not vanish
                self._worker_failed(w, e)
                return
            if not first.is_set():
                first.set()
            nxt += w.period_s
            delay = nxt - time.perf_counter()
            if delay > 0:
                self.stop_event.wait(delay)
            else:
                nxt = time.perf_counter()  # a worker may slip; the control task may not

    def _worker_failed(self, w: Worker, e: BaseException) -> None:
        msg = f"{type(e).__name__}: {e}"
        self.stats.worker_errors[w.name] = msg
        from exoapp.control.safety import Flag

        self.safety.request_stop(f"worker {w.name} failed: {msg}", Flag.MODE_FAULT)

    def _send_estop(self) -> None:
        """Drives off at the backend too, latched; once per session."""
        if not self._estop_sent:
            self.backend.estop()
            self._estop_sent = True

    def _set_priority(self, prio: int) -> None:
        """SCHED_FIFO for this thread only (Linux applies sched_setscheduler(0) to the caller)."""
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            self.events("loop.priority", f"control thread at SCHED_FIFO priority {prio}")
        except (PermissionError, OSError, AttributeError) as e:
            self.events(
                "loop.priority_unavailable",
                f"SCHED_FIFO {prio} refused ({e}); running at normal priority",
                hint="give the process CAP_SYS_NICE or an rtprio limit (docs/runtime.md)",
            )

    def _hold_cpu_latency(self, stack: contextlib.ExitStack) -> None:
        """The CPU wake-up latency request (``hold_cpu_latency``) for the rest of the run."""
        hold = stack.enter_context(hold_cpu_latency(self.cpu_latency_us))
        if hold.held:
            self.stats.cpu_latency_us = hold.max_us
            self.events("loop.cpu_latency", f"CPU wake-up latency held at {hold.max_us} us")
        elif hold.error is not None:
            self.events(
                "loop.cpu_latency_unavailable",
                f"CPU wake-up latency request refused ({hold.error}); idle CPUs may halt",
                hint="run as root or let the user write /dev/cpu_dma_latency (docs/runtime.md)",
            )

    # ---------------------------------------------------------------- the loop
    def run(self, duration_s: float, *, backpressure: bool = False) -> LoopStats:
        """Tick until the session's end (``duration_s`` ticks' worth) or a completed safe stop."""
        clock, dt, rec, ref = self.clock, self.dt, self.rec, self.ref
        if clock.realtime and self.rt_priority > 0:
            self._set_priority(self.rt_priority)
        n_total = round(duration_s / dt)
        run_delay0 = thread_run_delay_s() if clock.realtime else None
        steal0 = machine_steal_s()
        trace = MissTrace() if clock.realtime and self.trace_cpu_wait else None
        n_stop = max(0, n_total - round(self.stop_time_s / dt))
        n_cap = n_total + round(self.overtime_s / dt)
        realtime = clock.realtime
        if realtime:
            self._start_worker_threads()
        # Inline workers are scheduled in whole ticks, so float sums never drift a call.
        every = [max(1, round(w.period_s / dt)) for w in self.workers]
        next_due = [0] * len(self.workers)
        perf = time.perf_counter
        row = rec.row
        safety, stats, ring = self.safety, self.stats, self.ring
        detector = self.detector
        t0 = clock.now()
        k = 0
        half = 0.5 * dt
        burst = 0  # deadlines missed in a row
        latency = contextlib.ExitStack()
        if realtime:
            self._hold_cpu_latency(latency)
        try:
            while k < n_total or (k < n_cap and not safety.done):
                deadline = t0 + k * dt
                if trace is not None:
                    trace.mark(deadline - clock.now())
                clock.sleep_until(deadline)
                wake = clock.now()
                w0 = perf()
                late = wake - deadline
                self.tick = k
                self.t = t = k * dt
                if k >= n_stop or self.stop_event.is_set():
                    self.safety.request_stop("end of session" if k >= n_stop else "stop requested")
                if self.safety.state == State.STOPPED:
                    self.safety.release()  # any stop ends the session: lower the arm, then finish
                if not realtime:
                    for i, w in enumerate(self.workers):
                        if k >= next_due[i]:
                            next_due[i] = k + every[i]
                            try:
                                w.fn(t)
                            except Exception as e:
                                self._worker_failed(w, e)
                                next_due[i] = n_cap + 1
                s = self.backend.read()
                if detector is not None:
                    detector.push(s)  # detector: copy the 21 channels into its ring
                try:
                    self.mode.step(t, s, ref)
                except Exception as e:  # the mode is a plugin: its failure stops the robot safely
                    from exoapp.control.safety import Flag

                    self.safety.request_stop(f"mode step failed: {type(e).__name__}: {e}", Flag.MODE_FAULT)
                if detector is not None:
                    ref.anomaly_score = detector.score  # detector: s drives w(s), eq. (40)
                c0 = perf()
                u = self.ctrl.step(
                    s.q, s.qd, s.thetad, s.tau_e, ref.q_d, ref.qd_d, ref.qdd_d, ref.anomaly_score
                )
                cmd = self.safety.apply(t, s, u)
                row[_I_CTRL_S] = perf() - c0  # in place, inside the tick (exoapp bench reports it)
                # ---- record what this tick saw, before write() refreshes the sensors in place
                row[_I_T] = wake - t0 if realtime else t
                row[_I_TICK] = k
                rec.record_sensors(s)
                row[_I_LABEL] = 1.0 if self._truth and self._truth["label_anomaly"] else 0.0
                # The state the command goes out under. An e-stop latched by another thread since
                # apply() (the operator's second Ctrl-C) stops this tick's command too, rather
                # than the next tick's.
                state = safety.state
                if state is _ESTOPPED:
                    if cmd.mode is not _OFF:
                        cmd.u[:] = 0.0
                        cmd.mode = _OFF
                    self._send_estop()
                self.backend.write(cmd)
                rec.record_command(ref, self.ctrl.z, cmd.u if cmd.mode == _TORQUE else 0.0)
                row[_I_SCORE] = ref.anomaly_score
                row[_I_W] = self.ctrl.w
                row[_I_LATE] = late
                overrun = late > half
                row[_I_OVERRUN] = 1.0 if overrun else 0.0
                row[_I_STATE] = int(state)
                row[_I_FLAGS] = safety.flag_bits
                if overrun:
                    if trace is not None:
                        trace.miss(k, late)
                    stats.missed += 1
                    burst += 1
                    if burst == 1 and stats.missed <= 20:  # every miss counts; the first 20 are events
                        self.events("loop.overrun", f"tick {k} late by {late * 1e3:.2f} ms", late_s=late)
                    if burst == self.overrun_burst:
                        from exoapp.control.safety import Flag

                        self.safety.request_stop(
                            f"control task missed {burst} deadlines in a row", Flag.OVERRUN
                        )
                else:
                    burst = 0
                stats.late_max_s = max(stats.late_max_s, late)
                row[_I_TICK_S] = perf() - w0
                if backpressure:
                    while ring.free() == 0 and not self.stop_event.is_set():
                        time.sleep(0.001)
                ring.push(row)
                k += 1
                # A planned end ticks on (drives released) to the full duration; an early stop
                # (safety, Ctrl-C, SIGTERM) ends the session as soon as the arm is down. An
                # e-stop that another thread latched after this tick read the state gets one
                # more tick: it sends the e-stop to the backend and records the state.
                if k < n_stop and safety.done and (state is _ESTOPPED or safety.state is not _ESTOPPED):
                    break
        finally:
            self.stop_event.set()
            if run_delay0 is not None and (run_delay1 := thread_run_delay_s()) is not None:
                self.stats.run_delay_s = run_delay1 - run_delay0
            if steal0 is not None and (steal1 := machine_steal_s()) is not None:
                self.stats.steal_s = steal1 - steal0
            if trace is not None:
                self.stats.miss_trace = trace.close()
            self.stats.ticks = k
            self.stats.stopped_by = self.safety.stop_reason
            try:
                if self.safety.state is _ESTOPPED:
                    self._send_estop()  # latched after the last tick (or the loop failed)
            finally:
                try:
                    self.backend.disable()  # whatever estop() did
                finally:
                    for th in self._threads:
                        th.join(timeout=1.0)
                    latency.close()
        return self.stats
