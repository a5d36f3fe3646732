"""End-to-end sessions through the CLI: files, row counts, the recording, stops and kills."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from exoapp.cli import app, ending_note, summary_line, timing_note
from exoapp.config import AppConfig
from exoapp.reliability import no_overrun_stop_config
from exoapp.runtime.clock import MissTrace, machine_steal_s
from exoapp.sessions import readers

ROOT = Path(__file__).resolve().parents[1]
SESSION_FILES = (
    "recording.rrd",
    "signals.parquet",
    "summary.json",
    "config.toml",
    "scenario.toml",
    "events.jsonl",
    "robot.urdf",
)


def _only_session(root: Path) -> Path:
    found = [p for p in root.iterdir() if p.is_dir()]
    assert len(found) == 1, found
    return found[0]


@pytest.fixture(scope="module")
def hold_session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("sessions")
    res = CliRunner().invoke(
        app, ["run", "--mode", "hold", "--duration", "10", "--fast", "--sessions", str(root), "--quiet"]
    )
    assert res.exit_code == 0, res.output
    return _only_session(root)


def test_hold_10s_fast_writes_10000_rows_and_every_file(hold_session: Path) -> None:
    for name in SESSION_FILES:
        assert (hold_session / name).exists(), name
    table = readers.read_signals(hold_session)
    assert table.num_rows == 10_000
    cols = set(table.column_names)
    needed = {"t", "tick", "anomaly_score", "w", "late_s", "label_anomaly"}
    for g, idx in (
        ("q", range(1, 6)),
        ("qd", range(1, 6)),
        ("theta", range(3, 6)),
        ("tau_e", range(1, 6)),
        ("q_d", range(1, 6)),
        ("q_r", range(1, 6)),
        ("u", range(1, 6)),
    ):
        needed |= {f"{g}_{i}" for i in idx}
    assert needed <= cols
    assert np.array_equal(table["tick"].to_numpy(), np.arange(10_000))
    s = readers.read_summary(hold_session)
    assert s["ticks"] == 10_000 and s["duration_s"] == pytest.approx(10.0)
    assert s["mode"] == "hold" and s["backend"] == "sim" and s["seed"] == 0
    # The libraries whose arithmetic the figures depend on, as installed (exoapp/versions.py).
    from importlib.metadata import version

    assert s["versions"]["piqp"] == version("piqp") and s["versions"]["numpy"] == np.__version__
    assert set(s["loop"]) >= {"late_p50_s", "late_p99_s", "late_max_s", "missed", "ctrl_p99_s"}
    # The controller and safety time is measured inside each tick: positive, and part of tick_s.
    sig = readers.signals_numpy(hold_session, ["tick_s", "ctrl_s"])
    assert np.all(sig["ctrl_s"] > 0.0) and np.all(sig["ctrl_s"] < sig["tick_s"])
    assert 0.0 < s["loop"]["ctrl_p50_s"] <= s["loop"]["ctrl_p99_s"] <= s["loop"]["ctrl_max_s"]
    assert len(s["tracking_rmse_deg"]) == 5 and len(s["rom_violation_max_deg"]) == 5
    assert isinstance(s["safety_events"], list)
    # Holding still with no patient pushing: the pose is kept to a small fraction of a degree.
    assert max(s["tracking_rmse_deg"]) < 0.2


def test_recording_holds_robot_model_and_joint_signals(hold_session: Path) -> None:
    rrd = hold_session / "recording.rrd"
    paths = readers.rrd_entity_paths(rrd)
    assert any("link5" in p for p in paths), "the URDF's links are in the recording"
    for j in range(1, 6):
        assert f"/joints/j{j}/q" in paths
    q1 = readers.rrd_scalars(rrd, "/joints/j1/q")
    parquet_q1 = readers.signals_numpy(hold_session, ["q_1"])["q_1"]
    assert len(q1) > 100
    assert np.allclose(np.median(q1), np.median(parquet_q1), atol=1e-3)


def test_session_listing(hold_session: Path) -> None:
    res = CliRunner().invoke(app, ["sessions", str(hold_session.parent), "--json"])
    assert res.exit_code == 0, res.output
    items = json.loads(res.output)
    assert items[0]["mode"] == "hold"


def test_modes_lists_the_builtin_plugins() -> None:
    res = CliRunner().invoke(app, ["modes"])
    assert res.exit_code == 0 and "hold" in res.output


def test_unknown_mode_is_one_clear_line(tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["run", "--mode", "nosuch", "--sessions", str(tmp_path), "--quiet"])
    assert res.exit_code == 2
    assert "no mode named 'nosuch'" in res.output and "Traceback" not in res.output
    assert not any(tmp_path.iterdir()), "nothing written for a run that could not start"


def _start_run(root: Path, duration: float) -> subprocess.Popen[bytes]:
    """A realtime hold session that runs until the test signals it.

    A host stall of 20 ms (steal on a shared CI machine) trips the overrun rule
    (`loop.overrun_burst`), and the session stops safely on its own before the signal; a
    clean-clone CI run once failed that way. These tests are about the signal, so the burst is the
    config's largest (1 s); tests/test_faults.py covers the overrun stop itself.
    """
    cfg = no_overrun_stop_config(root)
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "exoapp.cli",
            "run",
            "--mode",
            "hold",
            "--duration",
            str(duration),
            "--realtime",
            "--config",
            str(cfg),
            "--sessions",
            str(root),
            "--quiet",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )


def _wait_for_rows(root: Path, rows: int, timeout: float = 60.0) -> Path:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        dirs = [p for p in root.iterdir() if p.is_dir()] if root.exists() else []
        if dirs:
            try:  # the folder appears before its signals.parquet/: either may not be there yet
                if len(readers.signal_parts(dirs[0])) >= 2 and readers.read_signals(dirs[0]).num_rows >= rows:
                    return dirs[0]
            except Exception:
                pass
        time.sleep(0.2)
    raise AssertionError("the run never got going")


def test_sigkill_partway_leaves_readable_files(tmp_path: Path) -> None:
    proc = _start_run(tmp_path, 30.0)
    try:
        session = _wait_for_rows(tmp_path, 3000)
        n_seen = readers.read_signals(session).num_rows
        t_seen = time.monotonic()
        time.sleep(1.5)
        os.kill(proc.pid, signal.SIGKILL)
        t_kill = time.monotonic()
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    time.sleep(2.0)  # the recorder process notices its parent is gone and writes what it holds
    # At the kill the 1 kHz task had run at least n_seen + 1000 * (t_kill - t_seen) ticks;
    # the files may miss at most the last second of them.
    ran_at_least = n_seen + int(1000 * (t_kill - t_seen))
    table = readers.read_signals(session)
    ticks = table["tick"].to_numpy()
    assert np.array_equal(ticks, np.arange(len(ticks))), "a contiguous prefix from tick 0"
    assert len(ticks) >= ran_at_least - 1000, (len(ticks), ran_at_least)
    rrd = session / "recording.rrd"
    q = readers.rrd_series(rrd, "/joints/j1/q", "time")
    assert len(q[0]) > 0
    # The recording is at most one flush behind the Parquet rows (both within the last second).
    assert q[0].max() >= table["t"].to_numpy().max() - 1.0
    # The session is listed as incomplete, not as a crash, and the next start says what it found.
    info = readers.session_info(session)
    assert info.status != "complete"
    nxt = subprocess.run(
        [
            sys.executable,
            "-m",
            "exoapp.cli",
            "run",
            "--duration",
            "0.5",
            "--fast",
            "--quiet",
            "--sessions",
            str(tmp_path),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert nxt.returncode == 0, nxt.stderr
    assert f"session {session.name} is {info.status}" in nxt.stderr and "kept" in nxt.stderr
    assert readers.read_signals(session).num_rows == len(ticks)  # untouched


def test_sigint_stops_safely_and_completes_files(tmp_path: Path) -> None:
    proc = _start_run(tmp_path, 30.0)
    try:
        session = _wait_for_rows(tmp_path, 2000)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err.decode()
    s = readers.read_summary(session)
    assert s["status"] == "complete"
    assert s["ticks"] < 30_000  # stopped early
    kinds = [e["kind"] for e in readers.read_events(session)]
    assert "operator.stop" in kinds and "safety.stop_request" in kinds and "safety.stopped" in kinds
    table = readers.read_signals(session)
    state = table["safety_state"].to_numpy()
    u = np.stack([table[f"u_{i}"].to_numpy() for i in range(1, 6)], 1)
    assert state[-1] == 3  # stopped
    assert np.abs(u[-1]).max() < 1e-9  # torque ramped down to zero
    assert len(table) == s["ticks"]


def test_second_ctrl_c_is_an_emergency_stop(tmp_path: Path) -> None:
    proc = _start_run(tmp_path, 30.0)
    try:
        session = _wait_for_rows(tmp_path, 2000)
        proc.send_signal(signal.SIGINT)
        time.sleep(0.05)  # inside the 0.25 s blend into the hold
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err.decode()
    kinds = [e["kind"] for e in readers.read_events(session)]
    assert "safety.estop" in kinds
    table = readers.read_signals(session)
    state = table["safety_state"].to_numpy()
    assert state[-1] == 4  # e-stopped
    u = np.stack([table[f"u_{i}"].to_numpy() for i in range(1, 6)], 1)
    assert np.abs(u[state == 4]).max() == 0.0
    assert readers.read_summary(session)["status"] == "complete"


# A mode whose exit() gets a Ctrl-C: the control task has ended and the files are being written,
# the window a clean-clone CI run hit (a safety stop, then the test's SIGINT). Run in its own
# interpreter: in pytest's, a regression would interrupt the whole test run.
_CTRL_C_AT_EXIT = """
import os, signal, sys, time
from pathlib import Path
from exoapp.runtime.session import RunOptions, run_session
from exoapp_modes.hold import HoldMode

class CtrlCAtExit(HoldMode):
    name = "ctrl-c-at-exit"
    def exit(self):
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.2)  # the handler runs in this (main) thread at the next bytecode
        return {"exited": True}

path = run_session(RunOptions(mode=CtrlCAtExit, duration_s=1.5, sessions_dir=Path(sys.argv[1])))
print(path)
"""


def test_ctrl_c_while_the_files_are_written_still_completes_them(tmp_path: Path) -> None:
    res = subprocess.run(
        [sys.executable, "-c", _CTRL_C_AT_EXIT, str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert res.returncode == 0, res.stderr  # KeyboardInterrupt would end it with a traceback
    assert "leaked shared_memory" not in res.stderr, res.stderr
    session = Path(res.stdout.strip().splitlines()[-1])
    s = readers.read_summary(session)
    assert s["status"] == "complete" and s["ticks"] == 1500
    assert s["mode_summary"] == {"exited": True}


@pytest.mark.parametrize("traced", [False, True])
def test_realtime_summary_says_how_long_the_control_thread_waited_for_a_cpu(
    tmp_path: Path, traced: bool
) -> None:
    """summary.json: control_run_delay_s in every realtime run; miss_trace with loop.trace_cpu_wait,
    counting every missed deadline the summary counts and listing the first MissTrace.KEEP."""
    args = ["run", "--mode", "hold", "--duration", "1.5", "--realtime", "--quiet"]
    args += ["--sessions", str(tmp_path)]
    if traced:
        cfg = tmp_path / "trace.toml"
        cfg.write_text("[loop]\ntrace_cpu_wait = true\n")
        args += ["--config", str(cfg)]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    (session,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    summary = json.loads((session / "summary.json").read_text())
    assert summary["control_run_delay_s"] is not None and 0.0 <= summary["control_run_delay_s"] < 1.5
    if machine_steal_s() is not None:  # the hypervisor's share over the run, all CPUs
        assert 0.0 <= summary["machine_steal_s"] <= 3.0 * (os.cpu_count() or 1)
    missed = summary["loop"]["missed"]
    assert (f"missed {missed} deadlines" in res.output) == (missed > 0), res.output
    if not traced:
        assert summary["miss_trace"] is None
        return
    tr = summary["miss_trace"]
    assert tr["misses"] == summary["loop"]["missed"]
    assert len(tr["first"]) == min(tr["misses"], MissTrace.KEEP)
    assert all(m["late_s"] > 0.5e-3 and m["cpu_wait_s"] >= 0.0 for m in tr["first"])


def test_a_realtime_session_that_missed_deadlines_says_what_the_machine_did() -> None:
    s = {
        "clock": "realtime",
        "loop": {"missed": 12},
        "machine_steal_s": 0.2,
        "wall_s": 10.0,
        "control_run_delay_s": 0.0031,
    }
    note = timing_note(s)
    assert note is not None and note.startswith("missed 12 deadlines")
    assert f"{0.2 / (10.0 * (os.cpu_count() or 1)):.2%} of this machine's CPU time" in note
    assert "waited 3.1 ms in all for a CPU" in note and "exoapp doctor" in note
    assert timing_note({**s, "loop": {"missed": 0}}) is None
    assert timing_note({**s, "clock": "fast"}) is None  # simulated time has no deadlines to miss
    bare = timing_note({"clock": "realtime", "loop": {"missed": 3}})  # an older summary: no figures
    assert bare is not None and "meanwhile" not in bare


def test_a_session_cut_short_says_why_it_ended() -> None:
    s = {
        "stopped_by": "control task missed 20 deadlines in a row",
        "duration_s": 1.25,
        "planned_duration_s": 5.0,
    }
    assert ending_note(s) == "ended early, after 1.25 s of 5.00 s: control task missed 20 deadlines in a row"
    assert ending_note({**s, "stopped_by": "end of session"}) is None  # it ran to its planned end
    assert ending_note({"duration_s": 1.0}) is None  # an older summary without the field


def test_a_realtime_session_without_real_time_priority_says_so(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def refused(*args: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refused)  # an unprivileged user's machine
    args = [
        "run",
        "--mode",
        "hold",
        "--duration",
        "0.3",
        "--realtime",
        "--quiet",
        "--sessions",
        str(tmp_path),
    ]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    (line,) = [x for x in res.output.splitlines() if "warning:" in x]
    prio = AppConfig().loop.rt_priority
    assert f"SCHED_FIFO {prio} refused" in line and "CAP_SYS_NICE" in line  # the message and its hint


def test_the_summary_line_gives_a_fast_session_its_speed_and_a_realtime_one_its_lateness() -> None:
    s = {
        "ticks": 1000,
        "duration_s": 1.0,
        "loop": {"late_p99_s": 2.5e-5, "missed": 3},
        "realtime_factor": 12.34,
    }
    fast = summary_line({**s, "clock": "fast"})
    assert "fast, 12.3x real time" in fast and "lateness" not in fast  # simulated time: no deadlines
    realtime = summary_line({**s, "clock": "realtime"})
    assert "lateness p99 25 us, missed 3" in realtime and "real time;" not in realtime
    assert "n/a" in summary_line({"clock": "fast"})  # figures missing from an older summary
