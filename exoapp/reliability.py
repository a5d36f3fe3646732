"""The fault-injection suite: every fault the issue lists, run on a real session, measured.

Each :class:`FaultCase` runs a real mode with one fault injected at a known time, in the simulation
and, where the case makes sense there, over emulated CAN (``--backend can --emulate``: the same
control task talking frames to the in-process device emulators, docs/can.md), and reads the
session's own files back: how long the robot took to reach a safe state (the
compliant hold, or torque off for an emergency stop), how far any joint went past its range, and
whether the files are complete (summary written, ticks contiguous, the recording readable, the
cause logged as an event). ``exoapp faults`` runs them all and writes the table of docs/faults.md;
``tests/test_faults.py`` runs the same cases (marker ``fault``) and asserts each stated bound.

The CAN-only cases are the frame-level faults of the emulator (a drive that stops replying, a drive
error code, bus-off, the sensor node's frames frozen: :mod:`exoapp.backends.can.fault_table`).
Cases that need ``--realtime`` (tick overruns, the hanging planner, the signals, which the sim runs
at wall-clock rate) do not run over the emulator at that rate: emulator and host share one
interpreter and cannot hold 1 kHz (docs/can.md, "Limits"); the signal cases run there in ``--fast``.

After a SIGKILL the suite also waits for every process the session had started (the recorder, its
resource tracker, workers) to exit: an orphan that outlives its control process is a fault too.

Faults that the program is meant to absorb rather than stop for (one late tick, a stream dropout, a
stream glitch, a plan range that excludes the start pose) are "handled": the figure is the time to
the event that records the handling, and the session must run to its planned end.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from exoapp.backends.base import Sensors
from exoapp.backends.faults import Fault
from exoapp.modes.base import Mode, ModeContext, Reference
from exoapp.runtime.cpu import descendants

STOPPING, STOPPED, ESTOPPED = 2, 3, 4
MAX_EXCURSION_DEG = 3.0  # no joint may pass its range by more than the safety tolerance
# After a SIGKILL of the control process every process it started must be gone within this time:
# the recorder's own orphan watchdog ends it 5 s after its parent is gone (recorder_proc.py).
ORPHANS_GONE_S = 10.0
BACKENDS = ("sim", "can")
CAN_FLAGS = ["--backend", "can", "--can-interface", "virtual", "--emulate", "--yes"]
# Over emulated CAN the host's startup exchange steps the simulation once before tick 0, so the
# backend's clock (which times sensor faults, frame faults and the world's stream) runs one tick
# ahead of the loop's: a fault at backend time 1.5 s happens at loop time 1.499 s.
CAN_LAG_S = 1e-3


class StallMode(Mode):
    """Holds the start pose; its step sleeps ``stall_ms`` once at ``at_s`` (a tick overrun)."""

    name: ClassVar[str] = "stall"
    summary: ClassVar[str] = "hold, with one stalled tick (fault injection)"

    @classmethod
    def check_options(cls, options: dict[str, Any]) -> None:
        pass

    def enter(self, ctx: ModeContext) -> None:
        self.q0 = ctx.sensors.q.copy()
        self.at = float(ctx.options.get("at_s", 1.0))
        self.stall = float(ctx.options.get("stall_ms", 3.0)) / 1e3
        self.done = False

    def step(self, t: float, sensors: Sensors, ref: Reference) -> None:
        ref.q_d[:] = self.q0
        ref.q_r[:] = self.q0
        if not self.done and t >= self.at:
            self.done = True
            time.sleep(self.stall)


@dataclass
class FaultCase:
    name: str
    fault: str  # what is injected, for people
    expect: str  # "stop" | "estop" | "handled"
    onset_s: float
    bound_s: float  # stated time from the fault to the safe state (or to the handling event)
    cause: str  # the event kind that records the cause
    mode: Any = "hold"
    scenario: str | None = "no-patient"
    duration_s: float = 3.0
    realtime: bool = False
    faults: list[Fault] = field(default_factory=list)
    mode_options: dict[str, Any] = field(default_factory=dict)
    overrides: dict[str, Any] = field(default_factory=dict)
    process: str = ""  # "sigint" | "sigterm" | "sigkill" | "full_disk": run as a child process
    # A per-tick flag column that records the handling, read instead of the cause's events where
    # those are capped: a session logs only its first 20 loop.overrun events, and a stalling host
    # can spend them all before the fault.
    cause_column: str = ""
    backends: tuple[str, ...] = BACKENDS  # where the case makes sense (module docstring)
    can_faults: list[Any] = field(default_factory=list)  # emulator frame faults (CanFault), CAN only

    @property
    def measures_overrun(self) -> bool:
        """Whether the case is about the overrun rule itself. Every other realtime case runs with
        :data:`exoapp.config.NO_OVERRUN_STOP`: a stall of the host would otherwise stop the session
        on that rule before (or instead of) what the case measures."""
        return self.cause in ("loop.overrun", "safety.overrun")

    @property
    def backend_timed(self) -> bool:
        """Whether the fault is timed by the backend's clock rather than the loop's (CAN_LAG_S)."""
        return bool(self.faults or self.can_faults) or self.name == "stream dropout"


MIRROR = {"predictor": "forward"}
TRACK = {"amplitude_deg": [10.0, 15.0, 10.0, 15.0, 10.0], "period_s": 3.0, "ramp_s": 0.5}

CASES: tuple[FaultCase, ...] = (
    FaultCase("tick overrun", "one tick stalls 3 ms", "handled", 1.0, 0.01, "loop.overrun",
              mode=StallMode, realtime=True, mode_options={"at_s": 1.0, "stall_ms": 3.0},
              backends=("sim",), cause_column="overrun"),
    FaultCase("overrun burst", "the tick stalls 40 ms", "stop", 1.0, 0.4, "safety.overrun",
              mode=StallMode, realtime=True, mode_options={"at_s": 1.0, "stall_ms": 40.0},
              backends=("sim",)),
    FaultCase("planner hangs", "the mirroring planner stops answering", "stop", 1.5, 0.8,
              "safety.mode_fault", mode="mirror", realtime=True, duration_s=4.0,
              mode_options={**MIRROR, "inject": "hang@1.5"}, backends=("sim",)),
    FaultCase("planner crashes", "the predictor raises", "stop", 1.5, 0.3, "safety.mode_fault",
              mode="mirror", mode_options={**MIRROR, "inject": "crash@1.5"}),
    FaultCase("planner NaN", "the predictor returns NaN", "stop", 1.5, 0.3, "safety.mode_fault",
              mode="mirror", mode_options={**MIRROR, "inject": "nan@1.5"}),
    FaultCase("QP fails", "every refinement solve stops unsolved", "stop", 1.5, 0.6, "refine.failed",
              mode="mirror", mode_options={**MIRROR, "inject": "qp_fail@1.5"}),
    FaultCase("QP start outside its range", "plan range excludes the start pose", "handled", 0.0,
              0.05, "refine.slack", mode="mirror",
              mode_options={**MIRROR, "q_min_deg": [-10.0, 35.0, -20.0, 0.0, -20.0]}),
    FaultCase("sensor stale", "joint 2 encoder stops answering", "stop", 1.5, 0.3, "safety.stale",
              mode="track", mode_options=TRACK, faults=[Fault("stale", 1.5, joint=2)]),
    FaultCase("sensor frozen", "joint 2 encoder value sticks (age fresh)", "stop", 1.5, 0.4,
              "safety.implausible", mode="track", mode_options=TRACK, faults=[Fault("frozen", 1.5, joint=2)]),
    FaultCase("sensor jump", "joint 4 reading jumps 10°", "stop", 1.5, 0.3, "safety.implausible",
              mode="track", mode_options=TRACK,
              faults=[Fault("jump", 1.5, joint=4, value=math.radians(10.0))]),
    FaultCase("sensor NaN", "joint 3 reads NaN", "stop", 1.5, 0.3, "safety.nonfinite",
              mode="track", mode_options=TRACK, faults=[Fault("nan", 1.5, joint=3)]),
    FaultCase("excessive interaction torque", "joint 2 cuff reads 40 N·m", "stop", 1.5, 0.3,
              "safety.tau_e", faults=[Fault("tau_e_offset", 1.5, joint=2, value=40.0)]),
    FaultCase("stream dropout", "healthy-arm capture lost for 1.5 s", "handled", 1.5, 0.3,
              "mirror.stream_lost", mode="mirror", mode_options=MIRROR, duration_s=4.5,
              scenario="mirror-ueadl"),
    FaultCase("stream jump", "healthy-arm joint 2 jumps 40° for 50 ms", "handled", 1.5, 0.05,
              "mirror.stream_jump", mode="mirror", mode_options=MIRROR,
              faults=[Fault("q_h_jump", 1.5, 1.55, joint=2, value=math.radians(40.0))]),
    FaultCase("emergency stop", "the e-stop input", "estop", 1.5, 0.002, "safety.estop",
              faults=[Fault("estop_input", 1.5)]),
    FaultCase("SIGINT", "Ctrl-C mid-session", "stop", 1.5, 0.4, "operator.stop", realtime=True,
              duration_s=20.0, process="sigint"),
    FaultCase("SIGTERM", "SIGTERM mid-session", "stop", 1.5, 0.4, "operator.stop", realtime=True,
              duration_s=20.0, process="sigterm"),
    FaultCase("SIGKILL", "the control process killed", "killed", 1.5, 0.0, "", realtime=True,
              duration_s=20.0, process="sigkill"),
    FaultCase("full disk", "the sessions folder fills up", "unrecorded stop", 0.0, 0.0, "",
              duration_s=120.0, process="full_disk", backends=("sim",)),
    # CAN only: frame-level faults of the emulated devices (exoapp/backends/can/fault_table.py).
    FaultCase("dropped replies", "joint 3 drive stops replying", "stop", 1.0, 0.3,
              "safety.backend_fault", mode="track", mode_options=TRACK, backends=("can",),
              can_faults=[("drop", 1.0, "joint3", None)]),
    FaultCase("drive error code", "joint 4 drive reports error 2 (over-current)", "stop", 1.0, 0.3,
              "safety.backend_fault", mode="track", mode_options=TRACK, backends=("can",),
              can_faults=[("error_code", 1.0, "joint4", 2)]),
    FaultCase("bus-off", "bus 0 (joints 1-2) goes bus-off", "stop", 1.0, 0.3,
              "safety.backend_fault", mode="track", mode_options=TRACK, backends=("can",),
              can_faults=[("bus_off", 1.0, "joint1", None)]),
    FaultCase("stale sensor node", "the sensor node repeats its frames", "stop", 1.0, 0.3,
              "safety.backend_fault", mode="track", mode_options=TRACK, backends=("can",),
              can_faults=[("freeze", 1.0, "sensor_node", None)]),
)  # fmt: skip


def runs(backend: str = "all") -> list[tuple[FaultCase, str]]:
    """Every (case, backend) pair to run for ``--backend sim|can|all``, in table order."""
    if backend not in ("all", *BACKENDS):
        from exoapp.errors import ExoappError

        raise ExoappError(
            f"--backend {backend!r}: not a backend of the fault suite", hint="use sim, can or all"
        )
    wanted = BACKENDS if backend == "all" else (backend,)
    return [(c, b) for b in wanted for c in CASES if b in c.backends]


def _can_faults(case: FaultCase) -> list[Any]:
    from exoapp.backends.can.emulator import CanFault

    return [CanFault(kind, start, device=dev, **({} if v is None else {"value": v}))
            for kind, start, dev, v in case.can_faults]  # fmt: skip


def _stream_dropout(case: FaultCase, root: Path) -> Path:
    """The scenario of ``stream dropout``: mirror-ueadl with a capture dropout window."""
    from exoapp.backends.sim.scenario import load_scenario

    sc = load_scenario("mirror-ueadl").to_dict()
    sc.setdefault("stream", {})["dropout_windows_s"] = [[case.onset_s, case.onset_s + 1.5]]
    import tomli_w

    p = root / "stream-dropout.toml"
    p.write_text(tomli_w.dumps(sc))
    return p


def _overrides(case: FaultCase, realtime: bool) -> dict[str, Any]:
    from exoapp.config import without_overrun_stop

    if not realtime or case.measures_overrun:
        return dict(case.overrides)
    return without_overrun_stop(case.overrides)


def _run_in_process(case: FaultCase, root: Path, backend: str = "sim") -> Path:
    from exoapp.runtime.session import RunOptions, run_session

    scenario: Any = case.scenario
    if case.name == "stream dropout":
        scenario = _stream_dropout(case, root)
    can = backend == "can"
    return run_session(
        RunOptions(
            mode=case.mode,
            backend=backend,
            scenario=scenario,
            duration_s=case.duration_s,
            seed=0,
            realtime=case.realtime and not can,
            sessions_dir=root / "s",
            mode_options=dict(case.mode_options),
            overrides=_overrides(case, realtime=case.realtime and not can),
            faults=list(case.faults),
            emulate=can,
            confirm_enable=can,  # the emulator has no patient (docs/can-emulated.toml)
            can_faults=_can_faults(case) if can else [],
        )
    )


def _wait_rows(root: Path, rows: int, timeout: float = 60.0) -> Path:
    from exoapp.sessions import readers

    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        dirs = [p for p in root.iterdir() if p.is_dir()] if root.exists() else []
        try:  # the folder appears before its files: keep polling until rows are there
            ready = bool(dirs) and len(readers.signal_parts(dirs[0])) >= 2
            if ready and readers.read_signals(dirs[0]).num_rows >= rows:
                return dirs[0]
        except Exception:
            pass
        time.sleep(0.1)
    raise RuntimeError("the session never got going")


def _alive(pid: int) -> bool:
    """Whether ``pid`` still runs (a zombie, exited but not yet reaped by init, does not)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return text.rsplit(")", 1)[1].split()[0] != "Z"


def wait_gone(pids: list[int], timeout_s: float) -> tuple[float, list[int]]:
    """Wait until every pid has exited; (seconds it took, those still alive at the timeout)."""
    t0 = time.monotonic()
    left = [p for p in pids if _alive(p)]
    while left and time.monotonic() - t0 < timeout_s:
        time.sleep(0.05)
        left = [p for p in left if _alive(p)]
    return time.monotonic() - t0, left


def no_overrun_stop_config(folder: Path) -> Path:
    """A config file of :data:`exoapp.config.NO_OVERRUN_STOP`, for an ``exoapp run`` child."""
    from exoapp.config import NO_OVERRUN_STOP, dump_toml

    folder.mkdir(parents=True, exist_ok=True)
    dump_toml(NO_OVERRUN_STOP, folder / "no-overrun-stop.toml")
    return folder / "no-overrun-stop.toml"


def _run_as_process(case: FaultCase, root: Path, backend: str = "sim") -> tuple[Path, str, dict[str, Any]]:
    """Run ``exoapp run`` as a child; deliver the signal (or fill the disk).

    Returns (session, stderr, extra); for SIGKILL ``extra`` says how long the killed process's
    children took to exit and which (if any) outlived :data:`ORPHANS_GONE_S`.
    """
    sessions = root / "s"
    # Over CAN the emulator cannot hold 1 kHz wall-clock: the signal cases run there in --fast,
    # long enough for the signal to arrive mid-session.
    can = backend == "can"
    realtime = case.realtime and not can
    duration = case.duration_s * (3 if can else 1)
    cmd = [sys.executable, "-m", "exoapp.cli", "run", "--mode", "hold", "--duration", str(duration),
           "--quiet", "--sessions", str(sessions), "--realtime" if realtime else "--fast",
           *(CAN_FLAGS if can else [])]  # fmt: skip
    if realtime and not case.measures_overrun:  # FaultCase.measures_overrun
        cmd += ["--config", str(no_overrun_stop_config(root))]
    if case.process == "full_disk":
        sessions.mkdir(parents=True)
        res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(sessions)],
                             capture_output=True, text=True, check=False)  # fmt: skip
        if res.returncode != 0:
            raise NotRunnableError(f"cannot mount a tmpfs here ({res.stderr.strip()})")
        try:
            out = _run_bounded(cmd, FULL_DISK_TIMEOUT_S)
            (session,) = [p for p in sessions.iterdir() if p.is_dir()]
            import shutil

            keep = root / "kept"
            shutil.copytree(session, keep)
            return keep, out.stderr, {}
        finally:
            subprocess.run(["umount", "-l", str(sessions)], capture_output=True, check=False, timeout=30)
    extra: dict[str, Any] = {}
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        session = _wait_rows(sessions, int(case.onset_s * 1000))
        sig = {"sigint": signal.SIGINT, "sigterm": signal.SIGTERM, "sigkill": signal.SIGKILL}[case.process]
        kids = descendants(proc.pid) if case.process == "sigkill" else []
        t_sig = time.monotonic()
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)  # until every holder of its stderr (children) closed it
        if case.process == "sigkill":
            _, left = wait_gone(kids, max(0.0, ORPHANS_GONE_S - (time.monotonic() - t_sig)))
            extra = {"children": len(kids), "children_gone_s": time.monotonic() - t_sig, "orphans": left}
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        for pid in extra.get("orphans", []):  # never leave one behind, whatever the verdict
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
    return session, err.decode(errors="replace"), extra


# The full-disk case's child: it normally exits with its one line within seconds of the disk
# filling (7 s alone on the 2-core VM). The bound is for a child that blocks for good: it is then
# killed and the case reports "NO" instead of hanging the suite (it once stalled a loaded run).
FULL_DISK_TIMEOUT_S = 180.0


def _run_bounded(cmd: list[str], timeout_s: float) -> subprocess.CompletedProcess[str]:
    """Run ``cmd``; past ``timeout_s`` kill it and every process it started, and return what it said.

    ``subprocess.run(timeout=)`` kills only the child, then waits for its pipes to close; a
    grandchild that inherited them (none should, but that is what a hang looks like) would keep
    that wait open forever.
    """
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        for pid in [*descendants(proc.pid), proc.pid]:
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
        try:
            out, err = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            out, err = "", ""
        err = (err or "") + f"\n(killed after {timeout_s:.0f} s: the run did not end)"
    return subprocess.CompletedProcess(cmd, proc.returncode, out or "", err or "")


class NotRunnableError(Exception):
    """The case cannot run on this machine (e.g. no tmpfs for the full-disk case)."""


def _can_log_ok(session: Path) -> bool:
    """The CAN traffic log is there and reads back with python-can (a CAN session's own file)."""
    import can

    try:
        return (session / "can.json").is_file() and any(True for _ in can.BLFReader(str(session / "can.blf")))
    except Exception:  # any unreadable log is the answer "no", whatever raised
        return False


def measure(
    case: FaultCase,
    session: Path,
    stderr: str = "",
    backend: str = "sim",
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    from exoapp.config import read_toml
    from exoapp.sessions import readers

    extra = extra or {}
    out: dict[str, Any] = {
        "case": case.name,
        "backend": backend,
        "fault": case.fault,
        "expect": case.expect,
        "bound_s": case.bound_s,
    }
    try:
        s = readers.read_summary(session)
    except Exception:
        if case.process not in ("sigkill", "full_disk"):
            raise
        s = {
            "status": "no summary (killed)" if case.process == "sigkill" else "no summary (disk full)"
        }  # the next `exoapp run` reports it and keeps the files
    events = readers.read_events(session)
    kinds = [e["kind"] for e in events]
    cols = ["t", "tick", "safety_state"] + [f"q_{i}" for i in range(1, 6)]
    cols += [case.cause_column] if case.cause_column else []
    sig = readers.signals_numpy(session, cols)
    cfg = read_toml(session / "config.toml")
    lo = np.radians(cfg["robot"]["q_min_deg"])
    hi = np.radians(cfg["robot"]["q_max_deg"])
    q = np.stack([sig[f"q_{i}"] for i in range(1, 6)], 1)
    exc = np.maximum(q - hi, lo - q).max(initial=0.0)
    out["worst_excursion_deg"] = max(0.0, math.degrees(float(exc)))
    ticks = sig["tick"]
    contiguous = bool(len(ticks)) and bool(np.array_equal(ticks, np.arange(len(ticks))))
    try:
        rrd_ok = len(readers.rrd_entity_paths(session)) > 0
    except Exception:
        rrd_ok = False
    onset = case.onset_s - (CAN_LAG_S if backend == "can" and case.backend_timed else 0.0)
    t, state = sig["t"], sig["safety_state"]
    signalled = case.process in ("sigint", "sigterm")
    # The cause as recorded at or after the fault; one before it (a stall of the host, say) is not
    # the fault's. A signal's onset is its arrival, as the session logged it.
    since = -math.inf if signalled else onset - 1e-9
    cause_t = next((e["t"] for e in events if e["kind"] == case.cause and e["t"] >= since), None)
    if case.cause_column:  # at the tick's deadline, as its event would say (t is when it ran)
        nominal = sig["tick"] / float(cfg["loop"]["rate_hz"])
        flagged = np.flatnonzero((sig[case.cause_column] > 0) & (nominal >= since))
        cause_t = float(nominal[flagged[0]]) if len(flagged) else None
    if signalled and cause_t is not None:
        onset = cause_t
    # A session that was already stopping before the fault measured nothing about the fault: on a
    # stalling host the overrun rule can stop a realtime session first.
    before = state[t < onset - 1e-9]
    if case.expect in ("stop", "estop", "handled") and len(before) and before.max() >= STOPPING:
        out["pre_empted"] = s.get("stopped_by") or "a stop before the fault"
    safe = (state >= (ESTOPPED if case.expect == "estop" else STOPPED)) & (t >= onset - 1e-9)
    if case.expect in ("stop", "estop"):
        t_safe = float(t[np.argmax(safe)]) - onset if safe.any() else math.inf
    elif case.expect == "handled":
        t_safe = (cause_t - onset) if cause_t is not None else math.inf
    else:
        t_safe = math.nan
    out["time_to_safe_s"] = t_safe
    out["cause_logged"] = case.cause in kinds if case.cause else None
    status = s.get("status")
    if case.process == "sigkill":
        # The recorder outlives its killed parent only to close the files: the summary says
        # "incomplete" with the reason, and no process of the session is left running.
        orphans = extra.get("orphans", [])
        out["children_gone_s"] = extra.get("children_gone_s")
        out["orphans"] = orphans
        closed = status == "incomplete" and s.get("stopped_by") == "control process died"
        files_ok = contiguous and rrd_ok and closed and len(ticks) >= int(case.onset_s * 1000) - 1000
        files_ok = files_ok and not orphans and extra.get("children", 0) > 0
        n_kids, took = extra.get("children", 0), extra.get("children_gone_s") or 0.0
        gone = f"; its {n_kids} child processes gone in {took:.1f} s"
        out["files"] = (
            f"readable prefix of {len(ticks)} ticks ({status}{gone})"
            if files_ok
            else f"NO ({status}; orphans left: {orphans})"
        )
    elif case.process == "full_disk":
        one_line = [ln for ln in stderr.splitlines() if ln.strip()]
        files_ok = contiguous and len(one_line) == 1 and "disk is full" in one_line[0]
        out["files"] = "written prefix readable, one clear line" if files_ok else "NO"
    else:
        files_ok = status == "complete" and contiguous and rrd_ok and len(ticks) == s.get("ticks")
        if backend == "can":
            files_ok = files_ok and _can_log_ok(session)
        out["files"] = "complete" if files_ok else f"NO ({status})"
    stopped_early = s.get("stopped_by") != "end of session"
    if case.expect == "handled":
        files_ok = files_ok and not stopped_early
    within = case.expect in ("killed", "unrecorded stop") or 0.0 <= t_safe <= case.bound_s + 1e-9
    out["passed"] = bool(
        files_ok and within and out["worst_excursion_deg"] <= MAX_EXCURSION_DEG
        and (out["cause_logged"] is not False) and not out.get("pre_empted")
    )  # fmt: skip
    out["stopped_by"] = s.get("stopped_by")
    out["session"] = str(session)
    return out


def run_case(case: FaultCase, root: Path, backend: str = "sim") -> dict[str, Any]:
    root.mkdir(parents=True, exist_ok=True)
    try:
        if backend not in case.backends:
            raise NotRunnableError(f"the case does not run on {backend}")
        if case.process:
            session, err, extra = _run_as_process(case, root, backend)
            return measure(case, session, err, backend, extra)
        return measure(case, _run_in_process(case, root, backend), backend=backend)
    except NotRunnableError as e:
        return {"case": case.name, "backend": backend, "fault": case.fault, "expect": case.expect,
                "passed": None, "note": str(e)}  # fmt: skip


def run_all(
    only: list[str] | None = None,
    root: Path | None = None,
    progress: Callable[[str], None] | None = None,
    backend: str = "all",
) -> list[dict[str, Any]]:
    say = progress or (lambda m: None)
    todo = [(c, b) for c, b in runs(backend) if not only or c.name in only]
    tmp = None if root is not None else tempfile.TemporaryDirectory(prefix="exoapp-faults-")
    base = root or Path(tmp.name)  # type: ignore[union-attr]
    try:
        out = []
        for i, (case, b) in enumerate(todo):
            say(f"[{i + 1}/{len(todo)}] {case.name} ({b})")
            out.append(run_case(case, base / f"{i:02d}-{b}", b))
        return out
    finally:
        if tmp is not None:
            tmp.cleanup()


def markdown(results: list[dict[str, Any]], command: str) -> str:
    sim_only = [c.name for c in CASES if c.backends == ("sim",)]
    lines = [
        "# Fault-injection suite",
        "",
        f"Generated by `{command}` ({time.strftime('%Y-%m-%d')}); each row is a real session with the",
        "fault injected (exoapp/reliability.py, docs/safety.md), on the simulation (`sim`) or over",
        "emulated CAN (`can`: `--backend can --emulate`, the device emulators of docs/can.md on",
        "python-can's `virtual` bus). *Time to safe state*: from the fault to the compliant hold",
        "(torque off for the emergency stop); for handled faults, to the event that records the",
        "handling, with the session running on to its end. *Worst excursion*: the furthest any joint",
        f"went past its range (limit {MAX_EXCURSION_DEG}°). *Files complete*: summary, contiguous ticks, the",
        "recording readable, and over CAN the traffic log read back with python-can; after a SIGKILL, a",
        "readable prefix, the summary written by the recorder as incomplete, and every child process",
        f"of the killed session gone (within {ORPHANS_GONE_S:.0f} s). A session that was already",
        "stopping when its fault came (a stalling host can trip the overrun rule first) measured",
        "nothing of the fault: its row says so and does not pass.",
        "",
        "| fault | backend | injected | expected | time to safe state | stated bound | worst excursion "
        "| files complete | passed |",
        "|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for r in results:
        b = r.get("backend", "sim")
        if r.get("passed") is None:
            note = r.get("note")
            lines.append(f"| {r['case']} | {b} | {r['fault']} | {r['expect']} | not run: {note} | | | | |")
            continue
        t = r["time_to_safe_s"]
        ts = "-" if math.isnan(t) else ("never" if math.isinf(t) else f"{t * 1e3:.0f} ms")
        if r.get("pre_empted"):
            ts = f"not measured: stopped before the fault ({r['pre_empted']})"
        bound = "-" if r["expect"] in ("killed", "unrecorded stop") else f"{r['bound_s'] * 1e3:.0f} ms"
        files = "yes" if not str(r["files"]).startswith("NO") else "no"
        files += "" if r["files"] == "complete" else f" ({r['files']})"
        lines.append(
            f"| {r['case']} | {b} | {r['fault']} | {r['expect']} | {ts} | {bound} | "
            f"{r['worst_excursion_deg']:.2f}° | {files} | {'yes' if r['passed'] else 'NO'} |"
        )
    lines += [
        "",
        f"Not run over CAN: {', '.join(sim_only)}. The overrun and hanging-planner cases need",
        '`--realtime`, which the in-process emulator cannot hold at 1 kHz (docs/can.md, "Limits"); the',
        "full disk is a property of the recorder, the same on every backend. Over CAN the SIGINT,",
        "SIGTERM and SIGKILL cases run in `--fast` (lock-step with the emulator). The `--realtime`",
        "cases other than the two overrun rows run with `loop.overrun_burst = 1000`, so that a stall of",
        "the host cannot stop the session on that rule before what the case measures.",
    ]
    return "\n".join(lines) + "\n"
