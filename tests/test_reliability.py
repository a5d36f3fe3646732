"""Faults of the whole program: a full disk while writing a session; a recorder that outlives its
control process or stops draining."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from exoapp.errors import SessionError
from exoapp.reliability import FULL_DISK_TIMEOUT_S, _run_bounded, descendants, wait_gone
from exoapp.robot.urdf import generate_urdf
from exoapp.runtime import recorder_proc
from exoapp.runtime.recorder_proc import ORPHAN_GRACE_S, RecorderProcess
from exoapp.runtime.signals import N_COLUMNS
from exoapp.sessions import readers

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def tiny_disk(tmp_path: Path) -> Iterator[Path]:
    """A 3 MB tmpfs: a session's Parquet and Rerun files fill it within seconds of fast sim."""
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    res = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mnt)],
        capture_output=True,
        text=True,
        check=False,
    )
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {res.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True, check=False)


def test_full_disk_stops_safely_with_one_clear_line(tiny_disk: Path) -> None:
    # Bounded (the child and everything it started are killed past the bound): this case once
    # hung a loaded suite run. The hang was a recorder still running after its write failed
    # (leaving the interpreter, it flushed Rerun onto the full disk) while the --fast control
    # loop waited for ring space; the recorder now exits at once and the parent stops on its
    # "failed" message, or on a ring left undrained (recorder_proc.STALL_S).
    cmd = [sys.executable, "-m", "exoapp.cli", "run", "--mode", "hold", "--duration", "120", "--fast",
           "--quiet", "--sessions", str(tiny_disk)]  # fmt: skip
    t0 = time.monotonic()
    res = _run_bounded(cmd, FULL_DISK_TIMEOUT_S)
    assert "the run did not end" not in res.stderr, f"hung for {time.monotonic() - t0:.0f} s"
    assert res.returncode == 2, (res.stdout, res.stderr)
    err = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("error: "), res.stderr
    assert "disk is full" in err[0] or "No space left" in err[0], err
    assert "Traceback" not in res.stderr
    # What was written before the disk filled stays readable: a contiguous prefix of ticks.
    (session,) = [p for p in tiny_disk.iterdir() if p.is_dir()]
    table = readers.read_signals(session)
    ticks = table["tick"].to_numpy()
    assert len(ticks) > 1000 and np.array_equal(ticks, np.arange(len(ticks)))


WATCHED = textwrap.dedent("""
    import os, subprocess, sys, time
    code = (
        "import sys, time\\n"
        "from exoapp.runtime.recorder_proc import _watch_parent\\n"
        "_watch_parent(int(sys.argv[1]), 0.5)\\n"
        "print('watching', flush=True)\\n"
        "time.sleep(600)\\n"  # a main thread blocked where no check runs
    )
    cmd = [sys.executable, "-c", code, str(os.getpid())]
    child = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    child.stdout.readline()
    print(child.pid, flush=True)
    time.sleep(600)
""")


def test_an_orphaned_recorder_ends_even_when_its_main_thread_is_blocked() -> None:
    """The watchdog of recorder_proc: the parent SIGKILLed, the child's main thread asleep for
    10 minutes (no orphan check can run there); the child is gone within a second or two."""
    parent = subprocess.Popen([sys.executable, "-c", WATCHED], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
        assert child in descendants(parent.pid)
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(timeout=10)
        took, left = wait_gone([child], 10.0)
    finally:
        if parent.poll() is None:
            parent.kill()
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, "the orphan is still running"
    assert took < 0.5 + 3.0, took


def test_sigkilled_fast_session_leaves_no_process_and_a_closed_session(tmp_path: Path) -> None:
    """`exoapp run --fast` SIGKILLed mid-session: the recorder writes what its ring holds, marks the
    session incomplete with the reason and exits (with its resource tracker) within a few seconds;
    the next start names the session and why."""
    sessions = tmp_path / "s"
    cmd = [sys.executable, "-m", "exoapp.cli", "run", "--mode", "hold", "--fast", "--duration", "60",
           "--quiet", "--sessions", str(sessions)]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60:  # until the first part file is there
            dirs = [p for p in sessions.iterdir() if p.is_dir()] if sessions.exists() else []
            if (
                dirs
                and (dirs[0] / "signals.parquet").is_dir()
                and any((dirs[0] / "signals.parquet").iterdir())
            ):
                break
            time.sleep(0.05)
        kids = descendants(proc.pid)
        assert kids, "the session started its recorder"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        _, left = wait_gone(kids, ORPHAN_GRACE_S + 5.0)
    finally:
        if proc.poll() is None:
            proc.kill()
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, f"{len(left)} process(es) of the killed session still run"
    (session,) = [p for p in sessions.iterdir() if p.is_dir()]
    s = readers.read_summary(session)
    assert s["status"] == "incomplete" and s["stopped_by"] == "control process died", s
    ticks = readers.signals_numpy(session, ["tick"])["tick"]
    assert len(ticks) > 0 and np.array_equal(ticks, np.arange(len(ticks)))
    assert s["ticks"] == len(ticks) and s["ticks"] < 60_000  # all it had, stopped early
    assert readers.rrd_scalars(session, "/joints/j1/q").size > 0
    nxt = subprocess.run([*cmd[:8], "0.2", *cmd[9:]], cwd=ROOT, capture_output=True, text=True,
                         timeout=120, check=False)  # fmt: skip
    assert nxt.returncode == 0, nxt.stderr
    assert f"session {session.name} is incomplete" in nxt.stderr and "control process died" in nxt.stderr


def test_a_recorder_that_stops_draining_is_not_alive(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A recorder that is running but records nothing (stopped here with SIGSTOP, as a write that
    blocks would) counts as gone once its full ring has not moved for STALL_S: the session then
    stops safely instead of the --fast loop waiting on ring space for good."""
    monkeypatch.setattr(recorder_proc, "STALL_S", 0.5)
    rec = RecorderProcess(
        capacity=100,
        width=N_COLUMNS,
        flush_s=0.05,
        create_kwargs=dict(
            root=tmp_path,
            mode="hold",
            urdf_text=generate_urdf(0.30, 0.25),
            config={},
            scenario={},
            meta={},
            rerun=False,
        ),
    )
    try:
        os.kill(rec.proc.pid, signal.SIGSTOP)
        row = np.zeros(N_COLUMNS)
        while rec.ring.push(row):
            pass
        assert rec.alive()  # full, but not yet for long
        t0 = time.monotonic()
        while rec.alive() and time.monotonic() - t0 < 5.0:
            time.sleep(0.05)
        assert not rec.alive() and "drained nothing" in rec.failure()
    finally:
        os.kill(rec.proc.pid, signal.SIGKILL)
    with pytest.raises(SessionError, match="drained nothing"):
        rec.close({})
