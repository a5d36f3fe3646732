"""Fault injection: a Backend wrapper that corrupts what the control task sees, on a schedule.

Used by the safety tests and the reliability suite (docs/reliability.md) on any backend. Each fault
is active from ``start_s`` to ``end_s`` of backend time and acts on the sensor snapshot only: the
world underneath goes on as it would, which is what a failing sensor looks like to the controller.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Literal

import numpy as np

from exoapp.backends.base import Backend, Command, Sensors

FaultKind = Literal[
    "stale",
    "frozen",
    "nan",
    "jump",
    "estop_input",
    "device_fault",
    "tau_e_offset",
    "q_offset",
    "q_h_jump",
    "q_h_nan",
]


@dataclass(frozen=True)
class Fault:
    kind: FaultKind
    start_s: float
    end_s: float = math.inf
    joint: int = 1  # 1..5 (stale: the device; jump/offsets: the joint)
    value: float = 0.0  # jump/q_offset: rad; tau_e_offset: N·m; device_fault: ignored

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.end_s


class FaultyBackend:
    """Wraps a backend; ``read`` returns a corrupted copy of its snapshot while a fault is active."""

    def __init__(self, inner: Backend, faults: list[Fault]) -> None:
        self.inner = inner
        self.faults = list(faults)
        self.name = f"{inner.name}+faults"
        self.dt_s = inner.dt_s
        self.out = copy.deepcopy(inner.read())
        self._frozen: dict[int, Sensors] = {}
        self.injected: list[tuple[float, str]] = []  # (t, kind) at each fault's first effect

    def read(self) -> Sensors:
        s = self.inner.read()
        o = self.out
        for name in (
            "q",
            "qd",
            "theta",
            "thetad",
            "tau_s",
            "tau_j",
            "tau_e",
            "q_h",
            "age_q_s",
            "age_theta_s",
            "age_tau_e_s",
        ):
            getattr(o, name)[:] = getattr(s, name)
        o.t_s, o.age_q_h_s, o.estop = s.t_s, s.age_q_h_s, s.estop
        o.faults = list(s.faults)
        t = s.t_s
        for k, f in enumerate(self.faults):
            if not f.active(t):
                self._frozen.pop(k, None)
                continue
            if k not in self._frozen:
                self._frozen[k] = copy.deepcopy(s)
                self.injected.append((t, f.kind))
            j = f.joint - 1
            if f.kind == "stale":  # the device stops answering: last value kept, age grows
                first = self._frozen[k]
                o.q[j], o.qd[j], o.tau_e[j] = first.q[j], first.qd[j], first.tau_e[j]
                o.age_q_s[j] = o.age_tau_e_s[j] = t - first.t_s
                if j >= 2:
                    o.theta[j - 2], o.thetad[j - 2] = first.theta[j - 2], first.thetad[j - 2]
                    o.age_theta_s[j - 2] = t - first.t_s
            elif f.kind == "frozen":  # the value sticks but keeps arriving: its age stays fresh
                o.q[j] = self._frozen[k].q[j]
            elif f.kind == "nan":
                o.q[j] = np.nan
            elif f.kind in {"jump", "q_offset"}:
                o.q[j] += f.value
            elif f.kind == "tau_e_offset":
                o.tau_e[j] += f.value
            elif f.kind == "q_h_jump":  # the healthy-side capture glitches (a marker swap)
                o.q_h[j] += f.value
            elif f.kind == "q_h_nan":
                o.q_h[j] = np.nan
            elif f.kind == "estop_input":
                o.estop = True
            elif f.kind == "device_fault":
                o.faults.append(f"joint {f.joint} drive reports an error")
        return o

    def write(self, cmd: Command) -> None:
        self.inner.write(cmd)

    def enable(self) -> None:
        self.inner.enable()

    def disable(self) -> None:
        self.inner.disable()

    def estop(self) -> None:
        self.inner.estop()

    def truth(self) -> dict[str, Any] | None:
        return self.inner.truth()

    def close(self) -> None:
        self.inner.close()

    def __enter__(self) -> FaultyBackend:
        return self

    def __exit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
