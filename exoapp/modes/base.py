"""The training-mode plugin interface.

A mode turns the latest sensors into this tick's reference. It is found through the ``exoapp.modes``
entry-point group, entered once, stepped every tick inside the 1 kHz task, and exited in ``finally``.
``step`` must be cheap and must not block: slow work (prediction, planning) belongs to workers that
the mode registers in ``enter`` and whose results it reads by reference swap.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Protocol

import numpy as np
from numpy.typing import NDArray

from exoapp.backends.base import Sensors
from exoapp.config import AppConfig
from exoapp.robot.dynamics import Dynamics

Vec = NDArray[np.float64]


@dataclass
class Reference:
    """What a mode hands the controller each tick (rad, rad/s, rad/s²; joints 1-5)."""

    q_r: Vec = field(default_factory=lambda: np.zeros(5))  # the mode's reference, before refinement
    q_d: Vec = field(default_factory=lambda: np.zeros(5))  # desired position for the controller
    qd_d: Vec = field(default_factory=lambda: np.zeros(5))
    qdd_d: Vec = field(default_factory=lambda: np.zeros(5))
    anomaly_score: float = 0.0  # latest s for w(s); 0 where no detector runs


@dataclass
class Worker:
    """Slow work beside the control task: ``fn`` runs every ``period_s`` (thread in real time,
    inline at its period in sim time under --fast, so that runs stay deterministic)."""

    name: str
    period_s: float
    fn: Callable[[float], None]  # called with the current control time


class Controller(Protocol):
    """A control law the loop calls every tick (the impedance controller, or a mode's own)."""

    z: Vec  # impedance vector (or the law's own tracking variable), recorded per tick
    w: float  # impedance weighting w(s), recorded per tick

    def step(
        self, q: Vec, qd: Vec, thetad: Vec, tau_e: Vec, q_d: Vec, qd_d: Vec, qdd_d: Vec, s: float = 0.0
    ) -> Vec:
        """Return u (N·m): joint torque for joints 1-2, motor torque for SEA joints 3-5."""
        ...


@dataclass
class ModeContext:
    cfg: AppConfig
    dynamics: Dynamics
    dt_s: float
    sensors: Sensors  # the first snapshot (q at enter)
    scenario: dict[str, Any]
    options: dict[str, Any]  # the mode's own validated options
    rng: np.random.Generator
    log_event: Callable[..., None]  # (kind, message, **extra)
    add_worker: Callable[[Worker], None]
    controller: Controller  # the session's impedance controller (eqs. 3, 4, 45)
    friction: Any  # the calibrated FrictionModel, or None
    set_controller: Callable[[Controller], None]  # a mode with its own law (transparent) sets it
    # The live anomaly detector (exoapp.detect.live.LiveDetector) when one runs, else None: its
    # ``score`` (s) and ``grad_tau_e`` (∂f/∂τ_e, 5,) feed the refinement QP's s-state (eq. 11).
    detector: Any = None
    # True while the mode's reference is what the robot follows (safety state OK or CLAMPED), False
    # once a stop has begun; figures a mode reports should count only the ticks it was in control.
    in_control: Callable[[], bool] = lambda: True
    # True under --realtime (wall clock, workers as threads); False under --fast (sim clock, workers
    # inline). A mode may move heavy work to a process only in realtime (docs/runtime.md).
    realtime: bool = False
    # The control loop's stop event (``ControlLoop.stop_event``, checked at the top of every tick),
    # which ``request_stop`` sets. None: the event of the loop whose ``add_worker`` this context
    # carries (run_session passes ``loop.add_worker``), else a private one (a context built by hand).
    stop_event: threading.Event | None = None
    _stop_lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False)
    _stop_reason: str | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.stop_event is None:
            loop = getattr(self.add_worker, "__self__", None)
            ev = getattr(loop, "stop_event", None)
            self.stop_event = ev if isinstance(ev, threading.Event) else threading.Event()

    def request_stop(self, why: str) -> None:
        """Ask for a normal end of the session, because the mode is done (not a fault: a fault
        raises in ``step`` or a worker). The loop begins its safe stop at the next tick boundary
        (the drives ramp down, the files are completed, status "complete", ``stopped_by`` "stop
        requested"), and a ``mode.stop_requested`` event records ``why``. Thread-safe and cheap (an
        uncontended lock and an event), so ``step`` and workers may call it; only the first call
        counts."""
        with self._stop_lock:
            if self._stop_reason is not None:
                return
            self._stop_reason = why
        self.log_event("mode.stop_requested", why)
        assert self.stop_event is not None  # set in __post_init__
        self.stop_event.set()

    @property
    def stop_requested(self) -> str | None:
        """The reason given to ``request_stop``, or None while nobody asked."""
        return self._stop_reason


class Mode(ABC):
    """Base class of training modes; subclasses set ``name`` and ``summary``."""

    name: ClassVar[str] = ""
    summary: ClassVar[str] = ""

    @classmethod
    def check_options(cls, options: dict[str, Any]) -> None:
        """Reject bad ``--option`` values before anything is written (raise a ConfigError naming
        the key). The default accepts none: a mode without options rejects any it is given."""
        if options:
            from exoapp.errors import ConfigError

            key = next(iter(options))
            raise ConfigError(f"option {key}", f"mode {cls.name!r} takes no options")

    def prepare(self, cfg: AppConfig, options: dict[str, Any], sessions_dir: Path | None = None) -> None:
        """Load what a bad input file can break (weights, a patient profile), before the session
        folder exists: a failure here (raise an ExoappError naming the file) leaves nothing
        written. Called once, after ``check_options`` and before ``enter``; ``sessions_dir`` is the
        sessions root the run records into. The default loads nothing."""
        return None

    @abstractmethod
    def enter(self, ctx: ModeContext) -> None:
        """Prepare; called once before the first tick, with the robot enabled and at rest."""

    @abstractmethod
    def step(self, t: float, sensors: Sensors, ref: Reference) -> None:
        """Fill ``ref`` for this tick (in place). Runs inside the 1 kHz task: no I/O, no blocking."""

    def exit(self) -> dict[str, Any]:
        """Clean up; return figures for summary.json (e.g. mode-specific tracking errors)."""
        return {}
