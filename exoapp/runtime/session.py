"""Run one session: build everything from the config, tick, record, stop safely, summarise.

This is the library function behind ``exoapp run``; everything the CLI does can be done from here.
Thread layout (docs/runtime.md): the control task runs in a dedicated thread; the calling (main)
thread drains the ring buffer and events into the session files, drives the progress display and
handles Ctrl-C/SIGTERM. In ``--realtime`` each worker (planner, inference) is a thread of its own; in
``--fast`` workers run inline at their period in simulated time so a seed gives the same run.
"""

from __future__ import annotations

import contextlib
import gc
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from exoapp.backends.base import Backend
from exoapp.backends.faults import Fault, FaultyBackend
from exoapp.backends.sim.scenario import Scenario, default_scenario, load_scenario
from exoapp.config import AppConfig, load_config, to_dict
from exoapp.control.impedance import FrictionModel, ImpedanceController
from exoapp.control.safety import Flag, Safety, SafetyLimits, State
from exoapp.errors import ExoappError
from exoapp.modes.base import Mode, ModeContext
from exoapp.modes.registry import load_mode
from exoapp.robot.dynamics import Dynamics
from exoapp.robot.urdf import generate_urdf
from exoapp.runtime.clock import SimClock, WallClock
from exoapp.runtime.cpu import name_this_thread
from exoapp.runtime.cpu import shares as cpu_shares
from exoapp.runtime.cpu import snapshot as cpu_snapshot
from exoapp.runtime.loop import ControlLoop, EventQueue
from exoapp.runtime.recorder_proc import RecorderProcess
from exoapp.runtime.signals import N_COLUMNS
from exoapp.versions import package_versions


@dataclass
class RunOptions:
    mode: str | type[Mode] = "hold"  # a registered name, or a Mode subclass (Python API, tests)
    backend: str = "sim"
    duration_s: float | None = None  # s; None: the scenario's duration_s
    seed: int = 0
    scenario: Path | None = None
    realtime: bool = False
    sessions_dir: Path = Path("sessions")
    gui: bool = False
    config: Path | None = None
    mode_options: dict[str, Any] = field(default_factory=dict)
    overrides: dict[str, Any] = field(default_factory=dict)  # config overrides, nested dict
    faults: list[Fault] = field(default_factory=list)  # injected sensor faults (tests, reliability)
    # CAN backend (docs/can.md): override can.bus*.interface / channel, run the emulator, and
    # the operator's confirmation before the motors are enabled (--yes).
    can_interface: str | None = None
    can_channel: str | None = None
    emulate: bool = False
    confirm_enable: bool = False
    can_faults: list[Any] = field(default_factory=list)  # emulator frame faults (CanFault)


Progress = Callable[[float, float], None]  # (control time s, duration s)


@contextlib.contextmanager
def _stop_on_signals(stop: Callable[[str], None], estop: Callable[[str], None]) -> Iterator[None]:
    """SIGTERM and the first SIGINT ask for a safe stop; a second SIGINT is an emergency stop."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    count = {"int": 0}

    def on_int(signum: int, frame: Any) -> None:
        count["int"] += 1
        if count["int"] == 1:
            stop("Ctrl-C")
        else:
            estop("second Ctrl-C")

    def on_term(signum: int, frame: Any) -> None:
        stop("SIGTERM")

    old_int = signal.signal(signal.SIGINT, on_int)
    old_term = signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)


@contextlib.contextmanager
def _realtime_interpreter(switch_interval_s: float, enabled: bool) -> Iterator[None]:
    """While a realtime session runs: a shorter GIL switch interval bounds how long another thread
    can hold the control task, and the cyclic garbage collector is off (a full collection pauses
    every thread for milliseconds; the tick allocates no reference cycles, so memory stays flat,
    which the bench's 10-minute memory check confirms)."""
    old = sys.getswitchinterval()
    gc_was_enabled = gc.isenabled()
    if enabled:
        sys.setswitchinterval(switch_interval_s)
        gc.collect()
        gc.freeze()
        gc.disable()
    try:
        yield
    finally:
        sys.setswitchinterval(old)
        if enabled:
            gc.unfreeze()
            if gc_was_enabled:
                gc.enable()


def open_backend(
    opts: RunOptions, cfg: AppConfig, scenario: Scenario, rng_seed: int, q0: np.ndarray
) -> Backend:
    if opts.backend == "sim":
        from exoapp.backends.sim.backend import SimBackend

        world = scenario.make_world(cfg, np.random.default_rng(rng_seed + 1))
        sim = SimBackend(cfg, world=world, q0=q0, seed=rng_seed)
        return FaultyBackend(sim, opts.faults) if opts.faults else sim
    if opts.backend == "can":
        from exoapp.backends.can.session import open_for_session

        return open_for_session(opts, cfg, scenario, rng_seed, q0)
    raise ExoappError(f"backend {opts.backend!r} is not available", hint="use --backend sim or can")


def load_friction(cfg: AppConfig) -> FrictionModel | None:
    """The calibrated friction model named by the config, or None (no compensation)."""
    return FrictionModel.load(Path(cfg.controller.friction_file)) if cfg.controller.friction_file else None


def run_session(opts: RunOptions, progress: Progress | None = None) -> Path:
    """Run a session and return its folder. Raises ExoappError for bad input, before writing."""
    cfg = load_config(opts.config, {**opts.overrides, **({"sim": {"gui": True}} if opts.gui else {})})
    scenario = load_scenario(opts.scenario) if opts.scenario else default_scenario()
    cfg = scenario.apply_to(cfg)
    mode_cls = load_mode(opts.mode) if isinstance(opts.mode, str) else opts.mode
    mode_name = opts.mode if isinstance(opts.mode, str) else (mode_cls.name or mode_cls.__name__.lower())
    mode_cls.check_options(opts.mode_options)  # before anything is written
    mode = mode_cls()
    duration_s = scenario.duration_s if opts.duration_s is None else opts.duration_s
    if not (duration_s > 0 and math.isfinite(duration_s)):
        raise ExoappError(f"--duration {duration_s}: must be a positive number of seconds")
    dt = 1.0 / cfg.loop.rate_hz
    dyn = Dynamics.for_segments(cfg.robot.upper_arm_m, cfg.robot.forearm_m, cfg.robot.joint0_rad)
    friction = load_friction(cfg)
    controller = ImpedanceController(cfg.controller, dyn, cfg.sea, friction, dt_s=dt)
    q0 = scenario.start_pose()
    limits = SafetyLimits.from_config(cfg)
    meta = {
        "mode": mode_name,
        "backend": opts.backend,
        "seed": opts.seed,
        "clock": "realtime" if opts.realtime else "fast",
        "rate_hz": cfg.loop.rate_hz,
        "planned_duration_s": duration_s,
        "scenario": scenario.name,
        "versions": package_versions(),  # a figure can move with a library's release (exoapp/versions.py)
    }
    create_kwargs = dict(
        root=Path(opts.sessions_dir),
        mode=mode_name,
        urdf_text=generate_urdf(
            cfg.robot.upper_arm_m, cfg.robot.forearm_m, joint0_fixed_rad=cfg.robot.joint0_rad
        ),
        config=to_dict(cfg),
        scenario=scenario.to_dict(),
        meta=meta,
        rerun=cfg.recorder.rerun,
        rerun_signal_rate_hz=cfg.recorder.rerun_rate_hz,
        q_limits_rad=(limits.q_min, limits.q_max),
    )
    live_detector: Any = None  # LiveDetector, or ProcessLiveDetector under --realtime
    proc_detector: Any = None
    if cfg.detector.enabled:  # detector (issue 7): load the weights before anything is written
        from exoapp.detect.live import from_config as _live_detector

        live_detector = _live_detector(cfg)
    mode.prepare(cfg, opts.mode_options, Path(opts.sessions_dir))  # weights, profiles: before writing
    with open_backend(opts, cfg, scenario, opts.seed, q0) as backend:
        recorder = RecorderProcess(
            capacity=int(cfg.recorder.ring_s * cfg.loop.rate_hz),
            width=N_COLUMNS,
            flush_s=cfg.recorder.flush_period_s,
            create_kwargs=create_kwargs,
        )
        attach = getattr(backend, "attach_session", None)
        if attach is not None:  # the CAN backend writes its traffic log beside the recording
            attach(recorder.path)
        status = "aborted"
        extra: dict[str, Any] = {}
        errors: list[BaseException] = []
        # The Ctrl-C/SIGTERM handlers, once installed, stay until the files are complete: a signal
        # that came after the control task ended (a safety stop, the planned end) would otherwise
        # raise KeyboardInterrupt in the middle of writing them (docs/runtime.md, "Stopping").
        signals = contextlib.ExitStack()
        try:
            ring = recorder.ring
            holder: dict[str, ControlLoop] = {}
            events = EventQueue(
                lambda: holder["loop"].t if "loop" in holder else 0.0,
                lambda: holder["loop"].tick if "loop" in holder else 0,
            )
            safety = Safety(limits, dyn, dt, events)
            loop = ControlLoop(
                backend=backend,
                mode=mode,
                controller=controller,
                safety=safety,
                clock=WallClock(cfg.loop.spin_s) if opts.realtime else SimClock(),
                dt_s=dt,
                ring=ring,
                events=events,
                stop_time_s=limits.ramp_s + limits.release_s + 0.05,
            )
            loop.overtime_s = limits.release_max_s + limits.release_s + 0.5
            holder["loop"] = loop
            loop.rt_priority = cfg.loop.rt_priority
            loop.overrun_burst = cfg.loop.overrun_burst
            loop.trace_cpu_wait = cfg.loop.trace_cpu_wait
            loop.cpu_latency_us = cfg.loop.cpu_latency_us
            if live_detector is not None:  # detector: push() in the tick, scoring as a worker
                from exoapp.detect.live import trained_modes

                trained = trained_modes(live_detector.scorer.path)  # from its model card
                if trained is not None and opts.mode not in trained:
                    events(
                        "detector.untrained_mode",
                        f"the detector was trained on {' and '.join(sorted(trained))} sessions, not "
                        f"on {opts.mode}: its score here is outside what it has seen (docs/detector.md)",
                        trained_modes=sorted(trained),
                    )
                if opts.realtime:  # score in a worker process: torch in a thread holds the GIL
                    from exoapp.detect.process import ProcessLiveDetector

                    live_detector = proc_detector = ProcessLiveDetector(cfg, events)
                loop.detector = live_detector
                loop.add_worker(live_detector.worker)
            backend.enable()
            ctx = ModeContext(
                cfg=cfg,
                dynamics=dyn,
                dt_s=dt,
                sensors=backend.read(),
                scenario=scenario.to_dict(),
                options=opts.mode_options,
                rng=np.random.default_rng(opts.seed + 2),
                log_event=events,
                add_worker=loop.add_worker,
                controller=controller,
                friction=friction,
                set_controller=loop.set_controller,
                in_control=lambda: safety.state <= State.CLAMPED,
                realtime=opts.realtime,
                detector=live_detector,
                stop_event=loop.stop_event,  # ModeContext.request_stop
            )
            mode.enter(ctx)

            def control() -> None:
                name_this_thread("exo-control")  # ps, top and the CPU shares below tell it apart
                try:
                    loop.run(duration_s, backpressure=not opts.realtime)
                except BaseException as e:  # surfaced in the main thread once the files are complete
                    errors.append(e)
                    safety.estop(f"control task crashed: {type(e).__name__}: {e}")
                    loop.stop_event.set()
                finally:
                    loop.thread_cpu_s["control"] = time.thread_time()  # this thread's, all of it

            def operator_stop(why: str) -> None:
                events("operator.stop", why)
                loop.stop_event.set()

            thread = threading.Thread(target=control, name="exo-control", daemon=True)
            signals.enter_context(_stop_on_signals(operator_stop, safety.estop))
            with _realtime_interpreter(cfg.loop.switch_interval_s, opts.realtime):
                cpu0 = cpu_snapshot()  # before the first tick: reading /proc holds the GIL
                wall0 = time.perf_counter()
                thread.start()
                recorder_lost = False
                while thread.is_alive():
                    thread.join(timeout=0.1)
                    if not recorder_lost and not recorder.alive():
                        # Nothing records any more (disk full, killed): stop the robot safely
                        # rather than run on unrecorded.
                        recorder_lost = True
                        events("session.recorder_died", recorder.failure() or "the recorder process exited")
                        safety.request_stop("the session recorder died", Flag.BACKEND_FAULT)
                        loop.stop_event.set()
                        continue
                    if not recorder_lost:
                        recorder.send_events(events.drain())
                    if progress is not None:
                        progress(loop.t, duration_s)
                wall_s = time.perf_counter() - wall0
                # the loop's threads have ended and said their CPU time; the processes run on
                cpu_share = cpu_shares(cpu0, cpu_snapshot(), wall_s, dict(loop.thread_cpu_s))
                if not recorder_lost:
                    recorder.send_events(events.drain())
            mode_summary: dict[str, Any] = {}
            try:
                mode_summary = mode.exit()
            except Exception as e:
                recorder.send_events(
                    [(loop.t, loop.tick, "mode.exit_failed", f"{type(e).__name__}: {e}", {})]
                )
            stats = loop.stats
            extra = {
                "stopped_by": stats.stopped_by,
                "dropped_rows": ring.dropped,
                "worker_errors": stats.worker_errors,
                "mode_summary": mode_summary,
                "wall_s": wall_s,
                "control_run_delay_s": stats.run_delay_s,
                "machine_steal_s": stats.steal_s,
                "miss_trace": stats.miss_trace,
                "cpu_latency_us": stats.cpu_latency_us,
                "realtime_factor": stats.ticks * dt / wall_s if wall_s > 0 else None,
                "cpu_share": cpu_share,  # of one CPU, per part, over the control task's run
            }
            status = "complete" if not errors else "aborted"
        except BaseException as e:
            extra = {"error": f"{type(e).__name__}: {e}"}
            raise
        finally:
            with signals:
                if proc_detector is not None:
                    proc_detector.close()
                recorder.close(extra, status=status)
        if errors:
            raise errors[0]
    return recorder.path
