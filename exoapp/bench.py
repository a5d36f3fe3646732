"""``exoapp bench``: measured real-time performance of every part, against the bare machine.

Everything is measured in one run on this machine, so that the figures compare with each other:

1. the control loop: a realtime session, and in the same run a *bare loop* with the same scheduler
   (the same WallClock, the same thread layout and switch interval, no work) for what the machine
   itself gives; exoapp's lateness p99 is reported against the bare loop's;
2. component costs (p50 and p99 in µs) of what runs inside the tick;
3. the real-time factor of ``--fast`` sessions;
4. memory: peak RSS over a long ``--fast`` session, sampled as it runs, and whether it grows;

and figures for parts that do not exist yet are reported as ``null`` with the reason, never
invented. Results go to stdout (a table, or JSON with ``--json``) and are appended to a history file
so a regression shows against the last run on the same machine.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import gc
import json
import os
import platform
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from exoapp.runtime.clock import (
    MissTrace,
    WallClock,
    hold_cpu_latency,
    machine_busy_s,
    machine_steal_s,
    steal_share,
    thread_run_delay_s,
)
from exoapp.runtime.cpu import other_sessions
from exoapp.versions import package_versions

NOT_YET = "not implemented yet (issue {n})"

_T = TypeVar("_T")


def _pct(x: np.ndarray, scale: float = 1.0) -> dict[str, float]:
    return {
        "p50": float(np.percentile(x, 50) * scale),
        "p99": float(np.percentile(x, 99) * scale),
        "p99_9": float(np.percentile(x, 99.9) * scale),
        "max": float(np.max(x) * scale),
    }


def _stall_groups(
    late_s: np.ndarray, dt_s: float, gap_ticks: int = 3
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The missed ticks (late by more than half a period), where each stall starts among them, and
    each stall's misses (all empty when nothing was missed)."""
    idx = np.flatnonzero(np.asarray(late_s) > 0.5 * dt_s)
    if idx.size == 0:
        return idx, idx, idx
    starts = np.concatenate(([0], np.flatnonzero(np.diff(idx) >= gap_ticks) + 1))
    return idx, starts, np.diff(np.concatenate((starts, [idx.size])))


def stalls(late_s: np.ndarray, dt_s: float, gap_ticks: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """The missed deadlines (late by more than half a period) grouped into stalls: misses fewer
    than ``gap_ticks`` apart belong to one. Returns the index of each stall's first missed tick and
    the number of misses in it (both empty when nothing was missed)."""
    idx, starts, sizes = _stall_groups(late_s, dt_s, gap_ticks)
    return idx[starts], sizes


def held_deadlines(worst_s: np.ndarray, misses: np.ndarray, dt_s: float) -> int:
    """The deadlines that passed while a loop was held, summed over its stalls: in a stall whose
    worst tick woke ``w`` late, the ``ceil((w - dt/2) / dt)`` deadlines that any loop on the same
    schedule misses, doing work or none (at most the stall's misses, for a stall the loop's end cut
    short).

    Why: on an absolute schedule, a loop catches up after a hold by running its late ticks back to
    back. A loop with no work runs them at once, and misses exactly these; a loop whose ticks take
    time stays late for more of them (a tick of 0.25 ms pays back 0.75 ms a period), so the same
    hold of the host costs it more misses. The rest of a stall's misses are that catch-up, or a
    second hold inside the stall (docs/runtime.md, "Missed deadlines").
    """
    if worst_s.size == 0:
        return 0
    passed = np.ceil(np.round((np.asarray(worst_s) - 0.5 * dt_s) / dt_s, 9)).astype(int)
    return int(np.minimum(passed, misses).sum())


def miss_episodes(late_s: np.ndarray, dt_s: float, gap_ticks: int = 3) -> dict[str, Any]:
    """Group missed deadlines into episodes (:func:`stalls`). Returns the count, the ticks per
    episode and the median time between episode starts.

    Why: one stall of a millisecond or two makes the tick it hits and the next one or two late
    (the schedule is absolute), so the miss count alone does not say how often the loop stalled;
    set beside the bare loop's, the spacing shows whether exoapp's stalls have a rhythm of their
    own (docs/runtime.md, "Missed deadlines").
    """
    return _episodes(*stalls(late_s, dt_s, gap_ticks), dt_s)


def _episodes(first: np.ndarray, sizes: np.ndarray, dt_s: float) -> dict[str, Any]:
    """:func:`miss_episodes` from the stalls :func:`stalls` found."""
    if first.size == 0:
        return {"episodes": 0, "misses_per_episode_max": 0, "median_spacing_s": None}
    spacing = np.diff(first) * dt_s
    return {
        "episodes": int(first.size),
        "misses_per_episode_max": int(sizes.max()),
        "median_spacing_s": float(np.median(spacing)) if spacing.size else None,
    }


# The stalls a loop's JSON lists one by one (first tick, misses, worst lateness), enough for a rhythm in a
# minute of a noisy host and a few kB at most (scripts/stall-rhythm.py reads them back).
STALLS_KEPT = 2000


def _miss_figures(late_s: np.ndarray, dt_s: float) -> dict[str, Any]:
    """The stalls of :func:`miss_episodes`, the first :data:`STALLS_KEPT` of them one by one (first
    tick, misses, worst lateness), the lateness summed over the missed ticks, and the deadlines
    that passed while the loop was held (:func:`held_deadlines`)."""
    late_s = np.asarray(late_s)
    idx, starts, sizes = _stall_groups(late_s, dt_s)
    first = idx[starts]
    worst = np.maximum.reduceat(late_s[idx], starts) if idx.size else np.zeros(0)
    return {
        "miss_episodes": _episodes(first, sizes, dt_s),
        "stalls": {
            "first_tick": first[:STALLS_KEPT].tolist(),
            "misses": sizes[:STALLS_KEPT].tolist(),
            "worst_late_s": worst[:STALLS_KEPT].tolist(),
        },
        "missed_late_s": float(late_s[late_s > 0.5 * dt_s].sum()),
        "held": held_deadlines(worst, sizes, dt_s),
    }


def bare_loop(
    duration_s: float,
    rate_hz: float = 1000.0,
    spin_s: float = 200e-6,
    switch_interval_s: float = 2e-4,
    rt_priority: int = 0,
    trace_cpu_wait: bool = False,
    cpu_latency_us: int = -1,
    work_s: float = 0.0,
) -> dict[str, Any]:
    """The scheduler alone: a dedicated thread on absolute deadlines doing nothing else, at the
    same SCHED_FIFO priority as the control thread, holding the same CPU wake-up latency request
    (``cpu_latency_us``, -1 for none; with ``trace_cpu_wait``, the same per-miss trace as the
    control loop's ``loop.trace_cpu_wait``). With ``work_s``, each tick spins that long after it
    wakes: a loop that works but shares nothing (scripts/work-vs-misses.py); the bench's bare loops
    do no work."""
    clock = WallClock(spin_s)
    dt = 1.0 / rate_hz
    n = round(duration_s * rate_hz)
    late = np.zeros(n)
    # What the loop's thread found out, for the return value below.
    got: dict[str, Any] = {
        "priority": rt_priority == 0,
        "run_delay_s": None,
        "steal_s": None,
        "miss_trace": None,
        "cpu_latency": None,
        "t0_s": None,
    }
    half = 0.5 * dt

    def run() -> None:
        if rt_priority > 0:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
                got["priority"] = True
            except (PermissionError, OSError):
                pass
        trace = MissTrace() if trace_cpu_wait else None
        with hold_cpu_latency(cpu_latency_us) as hold:
            got["cpu_latency"] = hold
            rd0, steal0 = thread_run_delay_s(), machine_steal_s()
            got["t0_s"] = t0 = clock.now()
            for k in range(n):
                d = t0 + k * dt
                if trace is not None:
                    trace.mark(d - clock.now())
                clock.sleep_until(d)
                late[k] = lk = (now := clock.now()) - d
                if trace is not None and lk > half:
                    trace.miss(k, lk)
                while work_s and clock.now() < now + work_s:
                    pass
            rd1, steal1 = thread_run_delay_s(), machine_steal_s()
        got["steal_s"] = None if steal0 is None or steal1 is None else steal1 - steal0
        if trace is not None:
            got["miss_trace"] = trace.close()
        if rd0 is not None and rd1 is not None:
            got["run_delay_s"] = rd1 - rd0

    old = sys.getswitchinterval()
    sys.setswitchinterval(switch_interval_s)
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        th = threading.Thread(target=run, name="bench-bare")
        th.start()
        th.join()
    finally:
        gc.unfreeze()
        gc.enable()
        sys.setswitchinterval(old)
    return {
        "ticks": n,
        "late_s": _pct(late),
        "missed": int(np.sum(late > half)),
        **_miss_figures(late, dt),
        "run_delay_s": got["run_delay_s"],
        "steal_s": got["steal_s"],
        "steal_share": steal_share(got["steal_s"], n / rate_hz),
        "miss_trace": got["miss_trace"],
        "rt_priority": rt_priority if got["priority"] else 0,
        # the request in force during the loop (None: none asked, or refused: see the error)
        "cpu_latency_us": hold.max_us if (hold := got["cpu_latency"]) is not None and hold.held else None,
        "cpu_latency_error": hold.error if hold is not None else None,
        "work_s": work_s,
        "t0_s": got["t0_s"],  # tick 0's deadline on the monotonic clock (time.perf_counter)
    }


def control_bare_loop(
    duration_s: float,
    *,
    cpu_latency_us: int | None = None,
    spin_s: float | None = None,
    trace_cpu_wait: bool = False,
    work_s: float = 0.0,
) -> dict[str, Any]:
    """:func:`bare_loop` on the control thread's settings of the default config (``loop.*``: rate,
    spin, switch interval, SCHED_FIFO priority and wake-up latency request), as ``exoapp doctor``
    and the timing scripts run it; ``cpu_latency_us`` and ``spin_s`` replace the config's where
    given."""
    from exoapp.config import AppConfig

    lc = AppConfig().loop
    return bare_loop(
        duration_s,
        lc.rate_hz,
        lc.spin_s if spin_s is None else spin_s,
        lc.switch_interval_s,
        lc.rt_priority,
        trace_cpu_wait,
        lc.cpu_latency_us if cpu_latency_us is None else cpu_latency_us,
        work_s,
    )


# Above this share of the CPU time stolen during a loop (runtime.clock.steal_share), spread over the
# CPUs, more of its ticks can fall in a stolen moment than the 1 % its p99 figures rest on: those
# figures then measure the host, not the code (the table says so; docs/bench.md).
STEAL_SHARE_P99 = 0.01

# A host taking more than this share of the idle machine's CPU time in the seconds before the bench
# is busy enough to be in every loop's missed deadlines: runs AA-AC (docs/bench.md) lost 0.08-0.13 %
# during each loop and their idle bare loops missed 23-56 deadlines a minute; run AD's bare loop
# before exoapp's lost 0.63 % and missed 294, while the one after it lost 0.10 % and missed 25.
HOST_BUSY_SHARE = 0.0025


def host_now(seconds: float = 5.0) -> dict[str, float | None]:
    """The hypervisor's steal over ``seconds`` of an idle wait, and its share of the machine's CPU
    time (:func:`~exoapp.runtime.clock.steal_share`): how busy the host is right now."""
    s0 = machine_steal_s()
    time.sleep(seconds)
    s1 = machine_steal_s()
    steal = None if s0 is None or s1 is None else s1 - s0
    return {"seconds": seconds, "steal_s": steal, "steal_share": steal_share(steal, seconds)}


def host_busy_warning(host: dict[str, Any] | None) -> str | None:
    """The bench's warning when :func:`host_now` found the host busy before it began, else None."""
    if host is None or (share := host.get("steal_share")) is None or share <= HOST_BUSY_SHARE:
        return None
    return (
        f"warning: before the bench began, the hypervisor took {share:.2%} of this machine's CPU time "
        f"in {host['seconds']:.0f} s of waiting (a quiet host: under {HOST_BUSY_SHARE:.2%}); "
        "the loops' missed deadlines will measure the host: rerun when it is quiet"
    )


def bare_best(before: dict[str, Any], after: dict[str, Any]) -> dict[str, Any]:
    """What the machine gave an idle loop at best around exoapp's loop: the lower lateness p99 and
    the fewer missed deadlines of the bare loops run before and after it, each with the loop it
    came from. The targets compare exoapp's loop with these, so that a minute in which the host
    took the CPU away from one bare loop cannot meet them for exoapp (docs/bench.md)."""
    p99 = min((before, "before"), (after, "after"), key=lambda x: x[0]["late_s"]["p99"])
    missed = min((before, "before"), (after, "after"), key=lambda x: x[0]["missed"])
    return {
        "late_p99_s": p99[0]["late_s"]["p99"],
        "late_p99_from": p99[1],
        "missed": missed[0]["missed"],
        "missed_from": missed[1],
    }


@contextlib.contextmanager
def fast_load(root: Path, work: dict[str, Any], startup_s: float = 120.0) -> Iterator[dict[str, str | None]]:
    """A ``--fast`` session of ``work`` in another process while the block runs (its control
    thread, the predictor and the detector inline: about one core busy, plus its recorder). Yields,
    once that session's control loop runs (its first Parquet part), its ``command`` and ``failed``:
    None, or why it never started (the block runs all the same: skip it then). Stopped safely at
    the end; its files stay under ``root``."""
    import signal
    import subprocess

    root.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "exoapp.cli", "run", "--mode", work["mode"], "--fast", "--quiet"]
    cmd += ["--duration", "3600", "--sessions", str(root)]
    if work.get("scenario"):
        cmd += ["--scenario", str(work["scenario"])]
    for k, v in work.get("mode_options", {}).items():
        cmd += ["--option", f"{k}={v}"]
    if work.get("overrides"):
        import tomli_w

        cfg = root / "load.toml"
        cfg.write_text(tomli_w.dumps(work["overrides"]), encoding="utf-8")
        cmd += ["--config", str(cfg)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        t0 = time.monotonic()
        failed = None
        while not any(root.glob("*/signals.parquet/part-*.parquet")):
            if proc.poll() is not None or time.monotonic() - t0 > startup_s:
                err = proc.stderr.read().decode(errors="replace").strip() if proc.stderr else ""
                failed = f"the load session did not start: {err[-300:] or proc.returncode}"
                break
            time.sleep(0.2)
        yield {"command": " ".join(cmd[2:]), "failed": failed}
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)  # a safe stop
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def loop_brief(b: dict[str, Any]) -> dict[str, Any]:
    """A :func:`bare_loop` result in brief, as the diagnostic scripts print it a line per loop:
    missed deadlines, lateness p99 (µs, to 0.1) and max (µs), the hypervisor's steal meanwhile
    (s, to 0.01) and the CPU wake-up latency request in force."""
    ls, stolen = b["late_s"], b["steal_s"]
    return {
        "missed": b["missed"],
        "late_p99_us": round(ls["p99"] * 1e6, 1),
        "late_max_us": round(ls["max"] * 1e6),
        "steal_s": None if stolen is None else round(stolen, 2),
        "cpu_latency_us": b["cpu_latency_us"],
    }


def bare_loop_under_load(
    duration_s: float, root: Path, work: dict[str, Any], loop_args: tuple[Any, ...], startup_s: float = 120.0
) -> dict[str, Any]:
    """The bare loop again, while a ``--fast`` session of the same workload runs in another process
    (:func:`fast_load`). Not a target: it shows what this machine gives its idle-spinning loop while
    the models load it, to set beside exoapp's own loop (docs/runtime.md, "Missed deadlines")."""
    with fast_load(root, work, startup_s) as load:
        if load["failed"] is not None:
            return {"note": load["failed"]}
        out = bare_loop(duration_s, *loop_args)
        out["load"] = load["command"]
        return out


def measured_alone(fn: Callable[[], _T]) -> tuple[_T, dict[str, float | None]]:
    """``fn()``'s figures, and what else ran on the machine while it measured. ``others_cpu_s`` is
    the machine's busy CPU time less this process's own (/proc/stat, 10 ms resolution): near zero
    when the figures had the machine to themselves, about the wall time when another process kept
    a core busy meanwhile (on two cores, this host then runs the same code slower). Child
    processes count as the rest of the machine: a session's recorder process does."""
    busy0, steal0, own0, wall0 = machine_busy_s(), machine_steal_s(), time.process_time(), time.monotonic()
    out = fn()
    busy1, steal1, own1, wall1 = machine_busy_s(), machine_steal_s(), time.process_time(), time.monotonic()
    m: dict[str, float | None] = {"wall_s": wall1 - wall0, "own_cpu_s": own1 - own0}
    m["others_cpu_s"] = (busy1 - busy0) - (own1 - own0) if busy0 is not None and busy1 is not None else None
    m["steal_s"] = steal1 - steal0 if steal0 is not None and steal1 is not None else None
    return out, m


def _timeit(fn: Callable[[], object], n: int) -> dict[str, float]:
    for _ in range(min(200, n)):
        fn()
    t = np.empty(n)
    pc = time.perf_counter
    for i in range(n):
        t0 = pc()
        fn()
        t[i] = pc() - t0
    return {"p50_us": float(np.percentile(t, 50) * 1e6), "p99_us": float(np.percentile(t, 99) * 1e6)}


def component_costs(n: int = 20000) -> dict[str, Any]:
    """Per-call costs of the tick's parts on realistic inputs (a recorded-like state)."""
    from exoapp.backends.base import Sensors
    from exoapp.config import AppConfig
    from exoapp.control.impedance import ImpedanceController
    from exoapp.control.safety import Safety, SafetyLimits
    from exoapp.modes.base import Reference
    from exoapp.refine.planner import bench_qp
    from exoapp.robot.dynamics import Dynamics
    from exoapp.runtime.ring import RingBuffer
    from exoapp.runtime.signals import N_COLUMNS, TickRecord

    cfg = AppConfig()
    dyn = Dynamics.for_segments(cfg.robot.upper_arm_m, cfg.robot.forearm_m)
    ctrl = ImpedanceController(cfg.controller, dyn, cfg.sea)
    safety = Safety(SafetyLimits.from_config(cfg), dyn, 1e-3, lambda *a, **k: None)
    rng = np.random.default_rng(0)
    s = Sensors()
    s.q[:] = np.radians([-20.0, 40.0, 5.0, 60.0, 5.0])
    s.qd[:] = rng.normal(0, 0.2, 5)
    s.thetad[:] = s.qd[2:]
    s.tau_e[:] = rng.normal(0, 0.5, 5)
    q_d, qd_d, qdd_d = s.q + 0.01, np.zeros(5), np.zeros(5)

    def dynamics() -> None:
        dyn.mass_matrix(s.q)
        dyn.coriolis_matrix(s.q, s.qd)
        dyn.gravity(s.q)

    def controller() -> None:
        ctrl.step(s.q, s.qd, s.thetad, s.tau_e, q_d, qd_d, qdd_d, 0.0)

    u = ctrl.step(s.q, s.qd, s.thetad, s.tau_e, q_d, qd_d, qdd_d, 0.0).copy()

    def safety_apply() -> None:
        safety.apply(0.0, s, u)

    def control_total() -> None:  # controller + safety (dynamics included in the controller)
        safety.apply(0.0, s, ctrl.step(s.q, s.qd, s.thetad, s.tau_e, q_d, qd_d, qdd_d, 0.0))

    rec = TickRecord()
    ring = RingBuffer(4096, N_COLUMNS)
    ref = Reference()
    ref.q_d[:] = q_d

    def logging() -> None:  # what the loop does per tick to record every signal (the same calls)
        rec.record_sensors(s)
        rec.record_command(ref, ctrl.z, u)
        for name in (
            "t",
            "tick",
            "anomaly_score",
            "w",
            "late_s",
            "overrun",
            "safety_state",
            "safety_flags",
            "label_anomaly",
            "tick_s",
            "ctrl_s",
        ):
            rec.set(name, 0.0)
        if ring.free() == 0:
            ring.drain()
        ring.push(rec.row)

    from exoapp.backends.base import Command, DriveMode
    from exoapp.backends.sim.backend import SimBackend

    sim = SimBackend(cfg, q0=s.q.copy(), seed=0)
    sim.enable()
    cmd = Command(u=dyn.gravity(s.q).copy(), mode=DriveMode.TORQUE)  # holds the arm near s.q

    def sim_step() -> None:  # one tick of the simulation, no patient: PyBullet, SEAs, friction, sensors
        sim.write(cmd)

    try:
        sim_cost = _timeit(sim_step, n)
    finally:
        sim.close()
    return {
        "simulation_step": sim_cost,
        "dynamics_M_C_g": _timeit(dynamics, n),
        "controller_tick": _timeit(controller, n),
        "safety_layer": _timeit(safety_apply, n),
        "controller_safety_dynamics": _timeit(control_total, n),
        "logging_per_tick": _timeit(logging, n),
        "refinement_qp": bench_qp(),
        "predictor_32_samples": __import__("exoapp.predict.bench", fromlist=["cost"]).cost(),
        "detector_score": __import__("exoapp.detect.bench", fromlist=["score_cost"]).score_cost(),
    }


#: The parts of a process's resident set in /proc/PID/status; VmRSS is their sum.
RSS_KINDS = {"RssAnon": "anon", "RssFile": "file", "RssShmem": "shmem"}


def _rss_status(pid: int) -> dict[str, int]:
    """VmRSS and its anonymous, file-backed and shared-memory parts, in bytes; {} once it has gone.

    Heap growth shows in the anonymous part. The file part moves as pages of mapped libraries and
    weights are touched or reclaimed, and the shared-memory part holds the ring, of a fixed size."""
    out: dict[str, int] = {}
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as f:
            for line in f:
                key = line.split(":", 1)[0]
                if key == "VmRSS" or key in RSS_KINDS:
                    out[key] = int(line.split()[1]) * 1024
    except OSError:
        return {}
    return out


def _comm(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/comm", encoding="ascii", errors="replace") as f:
            return f.read().strip()
    except OSError:
        return "gone"


def memory_sample(pid: int) -> tuple[int, dict[str, int]]:
    """The RSS of a process and its children, and its parts by process and kind, in bytes.

    The process itself is ``control``; each child goes by its name (``exo-recorder``), so the
    parts say in which process, and in which kind of page, a session's memory grows."""
    total = 0
    parts: dict[str, int] = {}
    for p in (pid, *_children(pid)):
        st = _rss_status(p)
        total += st.get("VmRSS", 0)
        name = "control" if p == pid else _comm(p)
        for kind, short in RSS_KINDS.items():
            key = f"{name} {short}"
            parts[key] = parts.get(key, 0) + st.get(kind, 0)
    return total, parts


def _children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children", encoding="ascii") as f:
            return [int(x) for x in f.read().split()]
    except OSError:
        return []


def workload(mode: str) -> dict[str, Any]:
    """What the control-loop measurement runs. ``mirror`` (the default) is the issue's case: active
    mirroring of a UE-ADL trial with the predictor (the diffusion model when its weights are there)
    and the anomaly detector live (when its weights are there); any other mode runs alone."""
    if mode != "mirror":
        return {"mode": mode, "scenario": None, "overrides": {}, "mode_options": {}, "models": {}}
    from exoapp.config import AppConfig

    cfg = AppConfig()
    detector_weights = Path(cfg.detector.weights or "weights/detector.safetensors")
    predictor_weights = Path(cfg.predictor.weights)
    overrides: dict[str, Any] = {}
    if detector_weights.is_file():
        overrides["detector"] = {"enabled": True}
    return {
        "mode": "mirror",
        "scenario": "mirror-ueadl",
        "overrides": overrides,
        "mode_options": {"predictor": "auto"},
        "models": {
            "predictor": "diffusion" if predictor_weights.is_file() else "forward_integration (no weights)",
            "detector": "diffusion" if detector_weights.is_file() else "off (no weights)",
        },
    }


def session_run(
    mode: str,
    duration_s: float,
    realtime: bool,
    root: Path,
    sample_memory: bool = False,
    work: dict[str, Any] | None = None,
) -> tuple[dict[str, Any], list[tuple[float, int, dict[str, int]]]]:
    """Run a session; return its summary and its memory samples: (t, RSS of this process and its
    children, the parts of that RSS by process and kind; ``memory_sample``)."""
    from exoapp.runtime.session import RunOptions, run_session
    from exoapp.sessions.readers import read_summary

    samples: list[tuple[float, int, dict[str, int]]] = []
    done = threading.Event()
    # Every 0.5 s in the bench's 10-minute session; often enough that a short one (a --fast
    # session of a few seconds can end in one or two seconds of wall time) still gives a slope.
    every_s = min(0.5, max(0.02, duration_s / 100.0))

    def sampler() -> None:
        t0 = time.monotonic()
        me = os.getpid()
        while not done.wait(every_s):
            rss, parts = memory_sample(me)
            samples.append((time.monotonic() - t0, rss, parts))

    th = threading.Thread(target=sampler, daemon=True) if sample_memory else None
    if th:
        th.start()
    try:
        w = work or {}
        path = run_session(
            RunOptions(
                mode=mode,
                duration_s=duration_s,
                realtime=realtime,
                sessions_dir=root,
                seed=0,
                scenario=w.get("scenario"),
                overrides=w.get("overrides", {}),
                mode_options=w.get("mode_options", {}),
            )
        )
    finally:
        done.set()
        if th:
            th.join()
    return read_summary(path), samples


def tick_histogram(session_dir: Path) -> dict[str, Any]:
    from exoapp.sessions.readers import signals_numpy

    tick_s = signals_numpy(session_dir, ["tick_s"])["tick_s"]
    edges_us = [0, 50, 100, 150, 200, 300, 500, 1000, 2000, 5000, float("inf")]
    counts, _ = np.histogram(tick_s * 1e6, bins=edges_us)
    return {"edges_us": [*edges_us[:-1], "inf"], "counts": counts.tolist()}


def _parts_of(sample: tuple[Any, ...]) -> Mapping[str, int]:
    return sample[2] if len(sample) > 2 else {}


def _while_running(samples: Sequence[tuple[Any, ...]]) -> Sequence[tuple[Any, ...]]:
    """The samples less those at the end taken after a process of the session had exited.

    The recorder exits as the session ends, and the sampler may read once or twice more before it
    stops. A recorder of 130 MB gone from the last samples pulls the slope down, the more the
    shorter the session (the 1800 s session of 2026-12-22 lost it in its last). A process counts
    as there while it has anonymous pages; the processes there in the middle sample are the
    session's."""
    if not samples or not _parts_of(samples[0]):
        return samples

    def there(sample: tuple[Any, ...]) -> frozenset[str]:
        return frozenset(
            k.rsplit(" ", 1)[0] for k, v in _parts_of(sample).items() if k.endswith(" anon") and v > 0
        )

    session = there(samples[len(samples) // 2])
    end = len(samples)
    while end > len(samples) // 2 and not session <= there(samples[end - 1]):
        end -= 1
    return samples[:end]


def memory_figures(samples: Sequence[tuple[Any, ...]], session_s: float | None = None) -> dict[str, Any]:
    """Peak RSS and its growth over the second half of the samples (t wall s, RSS bytes[, parts]).

    Growth is a least-squares slope per wall-clock minute and, given the session's length
    ``session_s`` (control time), per session minute too: a ``--fast`` session runs several times
    faster than real time, so what grows per chunk written shows up per wall minute, what grows
    per tick per session minute. ``flat`` needs both below 1 MB/min. Samples that carry their
    parts (``memory_sample``) give each part's end and slope too (``parts``); the slope is linear
    in the samples, so the parts' slopes sum to the total's when the parts sum to the RSS.
    """
    if not samples:
        return {
            "peak_rss_MB": None,
            "growth_MB_per_min": None,
            "growth_MB_per_session_min": None,
            "flat": None,
        }
    n_all = len(samples)
    samples = _while_running(samples)
    t = np.array([s[0] for s in samples])
    rss = np.array([s[1] for s in samples]) / 2**20
    enough = len(samples) >= 4  # fewer: a session too short for a slope, the peak only
    half = t >= t[-1] / 2  # after warm-up: ring buffers full, caches filled
    fit = enough and half.sum() >= 3

    def slope_of(mb: np.ndarray) -> float:
        return float(np.polyfit(t[half], mb[half], 1)[0] * 60.0)

    slope = slope_of(rss) if fit else None
    # Control time runs session_s / wall_s times faster than the samples' clock.
    speed = session_s / float(t[-1]) if session_s and t[-1] > 0 else None
    per_session = slope / speed if slope is not None and speed else None
    parts: dict[str, dict[str, float | None]] = {}
    for name in sorted({k for s in samples for k in _parts_of(s)}):
        mb = np.array([_parts_of(s).get(name, 0) for s in samples]) / 2**20
        parts[name] = {"end_MB": float(mb[-1]), "growth_MB_per_min": slope_of(mb) if fit else None}
    return {
        "peak_rss_MB": float(rss.max()),
        "rss_start_MB": float(rss[0]),
        "rss_end_MB": float(rss[-1]),
        "growth_MB_per_min": slope,
        "growth_MB_per_session_min": per_session,
        **({"parts": parts} if parts else {}),
        "samples_after_exit": n_all - len(samples),
        "flat": (slope is not None and abs(slope) < 1.0 and (per_session is None or abs(per_session) < 1.0))
        if enough
        else None,
    }


def run_bench(
    duration_s: float = 60.0,
    memory_s: float = 600.0,
    mode: str = "mirror",
    progress: Callable[[str], None] | None = None,
    trace_cpu_wait: bool = False,
    fast_s: float = 20.0,
) -> dict[str, Any]:
    say = progress or (lambda msg: None)
    work = workload(mode)
    if trace_cpu_wait:  # both loops trace their misses (a schedstat read per tick in each)
        work["overrides"] = {**work["overrides"], "loop": {"trace_cpu_wait": True}}
    out: dict[str, Any] = {
        "machine": {
            "hostname": platform.node(),
            "cpu": _cpu_model(),
            "cores": os.cpu_count(),
            "python": platform.python_version(),
        },
        "versions": package_versions(),
        "date": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
        "commit": _commit(),
        "duration_s": duration_s,
        "mode": mode,
        "trace_cpu_wait": trace_cpu_wait,
    }
    # Another session's load would be in every figure: say so now, and in the results.
    others = set(other_sessions())
    if others:
        say(f"warning: another exoapp session is running (process {', '.join(map(str, sorted(others)))})")
    out["host_before"] = host_now()
    if busy := host_busy_warning(out["host_before"]):
        say(busy)
    with tempfile.TemporaryDirectory(prefix="exoapp-bench-") as d:
        root = Path(d)
        say(f"bare loop, {duration_s:.0f} s")
        from exoapp.config import AppConfig, without_overrun_stop

        lc = AppConfig().loop
        loop_args = (
            lc.rate_hz,
            lc.spin_s,
            lc.switch_interval_s,
            lc.rt_priority,
            trace_cpu_wait,
            lc.cpu_latency_us,
        )
        bare = bare_loop(duration_s, *loop_args)
        say(f"control loop ({mode}, realtime), {duration_s:.0f} s")
        # The whole duration is measured (config.NO_OVERRUN_STOP); its misses are counted all the same.
        rt_work = {**work, "overrides": without_overrun_stop(work["overrides"])}
        summary, _ = session_run(mode, duration_s, True, root / "rt", work=rt_work)
        session_dir = next((root / "rt").iterdir())
        loop = summary["loop"]
        late = {"p50": loop["late_p50_s"], "p99": loop["late_p99_s"], "max": loop["late_max_s"]}
        from exoapp.config import read_toml
        from exoapp.sessions.readers import signals_numpy

        got = signals_numpy(session_dir, ["late_s", "ctrl_s"])
        late_all = got["late_s"]
        late["p99_9"] = float(np.percentile(late_all, 99.9))
        others.update(other_sessions())
        say(f"bare loop again, {duration_s:.0f} s")
        bare_after = bare_loop(duration_s, *loop_args)
        best = bare_best(bare, bare_after)
        out["loop"] = {
            "exoapp": {
                "late_s": late,
                "missed": loop["missed"],
                **_miss_figures(late_all, 1.0 / lc.rate_hz),
                "run_delay_s": summary.get("control_run_delay_s"),
                "steal_s": summary.get("machine_steal_s"),
                "steal_share": steal_share(summary.get("machine_steal_s"), summary["ticks"] / lc.rate_hz),
                "miss_trace": summary.get("miss_trace"),
                "cpu_latency_us": summary.get("cpu_latency_us"),
                "ticks": summary["ticks"],
                "tick_s_histogram": tick_histogram(session_dir),
                # controller + safety + dynamics as the loop ran them, beside the models (the
                # components below time them alone, warm, in this process)
                "ctrl_us": _pct(got["ctrl_s"], 1e6),
                "mode": mode,
                "scenario": work["scenario"],
                "models": work["models"],
                "worker_errors": summary.get("worker_errors"),
                "stopped_by": summary.get("stopped_by"),
                "overrun_burst": read_toml(session_dir / "config.toml")["loop"]["overrun_burst"],
                "cpu_share": summary.get("cpu_share"),  # of one CPU per part of the session
            },
            "bare": bare,  # before exoapp's loop
            "bare_after": bare_after,
            "bare_best": best,  # the targets' reference
            "late_p99_ratio": (late["p99"] / best["late_p99_s"]) if best["late_p99_s"] > 0 else None,
            "missed_beyond_bare": loop["missed"] - best["missed"],
        }
        say(f"bare loop beside a --fast {mode} session (the same load), {duration_s:.0f} s")
        loaded = out["loop"]["bare_under_load"] = bare_loop_under_load(
            duration_s,
            root / "load",
            work,
            loop_args,
        )
        # Information beside the target (which stays against the idle bare loop above).
        out["loop"]["missed_beyond_bare_under_load"] = (
            loop["missed"] - loaded["missed"] if "missed" in loaded else None
        )
        say("component costs")
        out["components"], out["components_machine"] = measured_alone(component_costs)
        say("--fast real-time factor")
        (fast, _), fast_machine = measured_alone(lambda: session_run("hold", fast_s, False, root / "fast"))
        with_models = None
        if mode == "mirror":
            fast_m, _ = session_run(mode, fast_s, False, root / "fast-models", work=work)
            with_models = fast_m["realtime_factor"]
        out["fast"] = {
            "session_s": fast_s,  # simulated seconds of each --fast session
            "realtime_factor_without_models": fast["realtime_factor"],
            "without_models": "hold",
            "steal_s_without_models": fast.get("machine_steal_s"),  # over its wall time
            "machine_without_models": fast_machine,  # what else ran meanwhile (start-up included)
            "realtime_factor_with_models": with_models,
            "with_models": work["models"] if mode == "mirror" else None,
        }
        out["can"] = __import__("exoapp.backends.can.bench", fromlist=["can_bench"]).can_bench()
        say(f"memory over a {memory_s:.0f} s session (--fast)")
        _, samples = session_run(mode, memory_s, False, root / "mem", sample_memory=True, work=work)
        out["memory"] = {"session_s": memory_s, **memory_figures(samples, memory_s)}
        say(f"report of that {memory_s:.0f} s session")
        from exoapp.report.bench import time_report

        out["report"] = time_report(next((root / "mem").iterdir()))
    others.update(other_sessions())
    out["other_sessions"] = sorted(others)  # other exoapp sessions seen on this machine meanwhile
    out["targets"] = targets(out)
    return out


def _commit() -> str | None:
    """The checkout's commit (with ``+dirty`` for uncommitted changes), so that the history file
    says which code each run measured; None outside a git checkout."""
    import subprocess

    root = Path(__file__).resolve().parents[1]

    def git(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            ["git", "-C", str(root), *args], check=False, capture_output=True, text=True, timeout=10
        )

    try:
        head = git("rev-parse", "--short", "HEAD")
        if head.returncode != 0:
            return None
        dirty = git("status", "--porcelain", "--untracked-files=no").stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head.stdout.strip() + ("+dirty" if dirty else "")


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def targets(r: dict[str, Any]) -> dict[str, Any]:
    """The bench issue's targets, each with the measured figure and met/missed/not measured."""
    c = r["components"]

    def t(value: float | None, limit: float, less: bool = True) -> dict[str, Any]:
        if value is None:
            return {"value": None, "target": limit, "met": None}
        return {"value": value, "target": limit, "met": value <= limit if less else value >= limit}

    loop = r["loop"]
    ex = loop["exoapp"]
    # A realtime session that stopped on its own (a safety stop) did not run the loop's duration:
    # its figures cover the ticks before the stop, not the minute the targets are set for.
    cut = ex.get("stopped_by") not in (None, "end of session")

    def t_loop(value: float | None, limit: float) -> dict[str, Any]:
        if not cut:
            return t(value, limit)
        why = f"the realtime session stopped after {ex.get('ticks')} ticks ({ex['stopped_by']})"
        return {"value": value, "target": limit, "met": None, "why": why}

    return {
        "late_p99_ratio_max_2": t_loop(loop["late_p99_ratio"], 2.0),
        "missed_beyond_bare_0": t_loop(float(loop["missed_beyond_bare"]), 0.0),
        "controller_safety_dynamics_p99_us_max_150": t(c["controller_safety_dynamics"]["p99_us"], 150.0),
        "controller_safety_dynamics_in_loop_p99_us_max_150": t_loop(
            (ex.get("ctrl_us") or {}).get("p99"), 150.0
        ),
        "refinement_qp_p99_us_max_1000": t(c["refinement_qp"]["p99_us"], 1000.0),
        "predictor_p99_us_max_10000": t(c["predictor_32_samples"]["p99_us"], 10000.0),
        "detector_p99_us_max_10000": t(c["detector_score"]["p99_us"], 10000.0),
        "fast_rtf_without_models_min_10": t(r["fast"]["realtime_factor_without_models"], 10.0, less=False),
        "report_10min_build_s_max_10": t(
            (r.get("report") or {}).get("build_s")
            if (r.get("report") or {}).get("session_s", 0) >= 599
            else None,
            10.0,
        ),
        "memory_flat": {
            "value": r["memory"]["growth_MB_per_min"],
            "target": "flat (< 1 MB/min)",
            "met": r["memory"]["flat"],
        },
    }


def append_history(result: dict[str, Any], path: Path) -> dict[str, Any] | None:
    """Append to the history file; return the previous run on the same machine, if any."""
    prev = None
    if path.exists():
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if (
                rec.get("machine", {}).get("hostname") == result["machine"]["hostname"]
                and rec.get("machine", {}).get("cpu") == result["machine"]["cpu"]
            ):
                prev = rec
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(result) + "\n")
    return prev


def table(r: dict[str, Any], prev: dict[str, Any] | None) -> str:
    """A readable report; with a previous run on this machine, the change beside each target."""
    at = f"  commit {r['commit']}" if r.get("commit") else ""
    lines = [f"exoapp bench  {r['date']}{at}  {r['machine']['cpu']} ({r['machine']['cores']} cores)"]
    if r.get("other_sessions"):
        pids = ", ".join(map(str, r["other_sessions"]))
        lines.append(f"warning: other exoapp sessions ran on this machine meanwhile (process {pids}):")
        lines.append("  every figure below includes their load")
    if busy := host_busy_warning(r.get("host_before")):
        lines.append(busy)
    lines.append("")
    lo, bare = r["loop"]["exoapp"], r["loop"]["bare"]

    def us(x: float | None) -> str:
        return "n/a" if x is None else f"{x * 1e6:8.1f}"

    models = lo.get("models") or {}
    what = r["mode"] + (f": predictor {models['predictor']}, detector {models['detector']}" if models else "")
    lines.append(f"control loop, {r['duration_s']:.0f} s realtime ({what})")
    head = ""
    lines.append(f"{head:<40}    p50 us   p99 us  p99.9 us   max us  missed  stalls  apart s")
    loaded = r["loop"].get("bare_under_load") or {}
    rows = [("exoapp", lo), ("bare loop before it", bare)]
    if r["loop"].get("bare_after"):
        rows.append(("bare loop after it", r["loop"]["bare_after"]))
    if "late_s" in loaded:
        rows.append(("bare loop beside the models", loaded))
    for name, d in rows:
        ls, ep = d["late_s"], d.get("miss_episodes") or {}
        apart = ep.get("median_spacing_s")
        lines.append(
            f"  {name:<38}{us(ls['p50'])} {us(ls['p99'])} {us(ls['p99_9'])} {us(ls['max'])} {d['missed']:7d}"
            f" {ep.get('episodes', 0):7d} {'n/a' if apart is None else f'{apart:.2f}':>8}"
        )
    lines.append("  (stalls: misses grouped into episodes; apart: median time between their starts)")
    best = r["loop"].get("bare_best")
    if best:
        lines.append(
            f"  the targets compare exoapp with the bare loops' best: "
            f"p99 {us(best['late_p99_s']).strip()} us "
            f"({best['late_p99_from']}), {best['missed']} missed ({best['missed_from']})"
        )
    held = {name: d.get("cpu_latency_us") for name, d in rows}
    if len(set(held.values())) == 1:
        v = next(iter(held.values()))
        lines.append(
            "  every loop ran without a CPU wake-up latency request"
            if v is None
            else f"  every loop held the CPUs' wake-up latency at {v} us (loop.cpu_latency_us)"
        )
    else:
        lines.append(
            "  CPU wake-up latency held (us; none: no request in force): "
            + ", ".join(f"{name} {'none' if v is None else v}" for name, v in held.items())
        )
    if lo.get("stopped_by") not in (None, "end of session"):
        lines.append(
            f"  the realtime session stopped safely on its own ({lo['stopped_by']}) after "
            f"{lo['ticks']} ticks: the figures above cover those, and the last of them stopping"
        )
    if lo.get("cpu_share"):
        from exoapp.runtime.cpu import describe

        lines.append(f"  exoapp's session used {describe(lo['cpu_share'])}")
    if loaded.get("note"):
        lines.append(f"  bare loop beside the models: {loaded['note']}")
    beyond = r["loop"].get("missed_beyond_bare_under_load")
    if beyond is not None:
        lines.append(
            f"  missed beyond the idle bare loops' best: {r['loop']['missed_beyond_bare']} (the target); "
            f"beyond the bare loop's beside the models: {beyond}"
        )
    for name, d in rows:
        if d.get("steal_s") is not None:
            share = d.get("steal_share")
            pct = "" if share is None else f": {100 * share:.2f} % of the machine's CPU time over it"
            lines.append(
                f"  {name}: the hypervisor took {d['steal_s'] * 1e3:.0f} ms of CPU from this machine "
                f"during the loop (steal, all CPUs{pct})"
            )
        if d.get("run_delay_s") is not None:
            lines.append(
                f"  {name}: waited {d['run_delay_s'] * 1e3:.1f} ms in all for a CPU; its missed ticks were "
                f"{d.get('missed_late_s', 0.0) * 1e3:.1f} ms late in all"
            )
        if d.get("held") is not None and d["missed"]:
            lines.append(
                f"  {name}: {d['held']} of its {d['missed']} misses were deadlines that passed while it "
                f"was held (each stall's worst tick); {d['missed'] - d['held']} were ticks still late as it "
                "caught up on its work, or a second hold in the same stall"
            )
        tr = d.get("miss_trace")
        if tr:
            lines.append(
                f"  {name}: {tr['misses']} missed: {tr['cpu_bound']} waited at least half their lateness for "
                f"a CPU, {tr.get('blocked_again', 0)} were put on a CPU again with little wait (blocked: a "
                f"lock, such as the GIL), {tr.get('after_late', 0)} came after a tick that ran long or late "
                "on its CPU; the rest woke once, late (the timer, or the machine stalled)"
            )
    host_bound = [name for name, d in rows if (d.get("steal_share") or 0.0) > STEAL_SHARE_P99]
    if host_bound:
        lines.append(
            f"  the host took more than {100 * STEAL_SHARE_P99:.0f} % of the CPU time during: "
            f"{', '.join(host_bound)}; more of those ticks may fall in a stolen moment than the 1 % a p99 "
            "rests on, so their p99 figures measure the host, not the code"
        )
    cu = r["loop"]["exoapp"].get("ctrl_us")
    if cu:
        lines.append(
            f"  exoapp: controller + safety + dynamics inside its ticks: p50 {cu['p50']:.1f} us, "
            f"p99 {cu['p99']:.1f} us, p99.9 {cu['p99_9']:.1f} us, max {cu['max']:.1f} us"
        )
    lines.append("")
    lines.append("component                          p50 us   p99 us  (p99 of the thread's CPU time)")
    for k, v in r["components"].items():
        if v.get("p50_us") is None:
            lines.append(f"  {k:<32} {v.get('note', 'n/a')}")
        else:
            cpu = f"  ({v['cpu_p99_us']:.1f})" if v.get("cpu_p99_us") is not None else ""
            lines.append(f"  {k:<32}{v['p50_us']:8.1f} {v['p99_us']:8.1f}{cpu}")
            if (g := v.get("score_and_grad")) is not None:  # what the live detector computes
                lines.append(
                    f"    {'with its gradient (live)':<30}{g['p50_us']:8.1f} {g['p99_us']:8.1f}"
                    "  (each live score: 20 a second)"
                )
    cm = r.get("components_machine") or {}
    if cm.get("others_cpu_s") is not None:
        lines.append(
            f"  (meanwhile the rest of the machine ran {cm['others_cpu_s']:.2f} s of CPU in "
            f"{cm['wall_s']:.0f} s; the hypervisor took {(cm.get('steal_s') or 0.0) * 1e3:.0f} ms)"
        )
    lines.append("")
    f = r["fast"]
    st = f.get("steal_s_without_models")
    stolen = "" if st is None else f" (the hypervisor took {st * 1e3:.0f} ms of CPU meanwhile)"
    rtf = f["realtime_factor_without_models"]
    lines.append(f"--fast real-time factor (hold, no models, {f['session_s']:g} s): {rtf:.1f}x{stolen}")
    fm = f.get("machine_without_models") or {}
    if fm.get("others_cpu_s") is not None:
        others, wall = fm["others_cpu_s"], fm["wall_s"]
        lines.append(
            f"  (the rest of the machine, its recorder process included, ran {others:.2f} s of CPU "
            f"in {wall:.1f} s)"
        )
    if f.get("realtime_factor_with_models") is not None:
        lines.append(
            f"--fast real-time factor ({r['mode']}, with the models): {f['realtime_factor_with_models']:.1f}x"
        )
    m = r["memory"]
    growth = m.get("growth_MB_per_min")
    lines.append(
        f"memory over {m['session_s']:.0f} s: peak {m['peak_rss_MB']:.0f} MB, growth "
        + (f"{growth:.2f} MB/min" if growth is not None else "n/a (too short a session for a slope)")
        if m["peak_rss_MB"] is not None
        else "memory: n/a"
    )
    parts = m.get("parts") or {}
    grown = {k: v["growth_MB_per_min"] for k, v in parts.items() if v["growth_MB_per_min"] is not None}
    if grown:
        lines.append(
            "  by process and kind of page, MB/min (end MB): "
            + ", ".join(f"{k} {g:+.2f} ({parts[k]['end_MB']:.0f})" for k, g in grown.items())
        )
    rep = r.get("report")
    if rep:
        lines.append(
            f"report of that session: built in {rep['build_s']:.2f} s ({rep['ticks']} ticks, "
            f"{rep['figures']} figures)"
        )
    lines.append("")
    lines.append("targets")
    for k, v in r["targets"].items():
        met = {True: "met", False: "MISSED", None: "not measured"}[v["met"]]
        val = v["value"]
        was = ""
        if (
            prev is not None
            and prev.get("targets", {}).get(k, {}).get("value") is not None
            and val is not None
        ):
            was = f"   (last run {prev['targets'][k]['value']:.3g})"
        why = f" ({v['why']})" if v.get("why") else ""
        lines.append(f"  {k:<50} {('n/a' if val is None else f'{val:.3g}'):>8}  {met}{why}{was}")
    return "\n".join(lines) + "\n"
