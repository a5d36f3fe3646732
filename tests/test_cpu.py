"""Where a session's CPU goes (exoapp/runtime/cpu.py): thread names, snapshots, shares."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from exoapp.runtime.cpu import (
    OTHER,
    descendants,
    describe,
    name_this_thread,
    other_sessions,
    part_name,
    shares,
    snapshot,
)

linux = pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")


def test_shares_per_name_over_the_wall_time() -> None:
    before = {(1, 1): ("exo-control", 1.0), (1, 2): ("python", 0.5), (9, 9): ("exo-gone", 3.0)}
    after = {
        (1, 1): ("exo-control", 2.0),  # 1 s of CPU in 2 s
        (1, 2): ("python", 0.7),  # not ours: other
        (1, 3): ("pybullet", 0.1),  # started meanwhile, not ours: other, from zero
        (2, 4): ("exo-detector", 0.4),  # a process that started meanwhile: from zero
    }
    got = shares(before, after, 2.0, {"ended": 0.6})
    assert got == {"control": 0.5, "ended": 0.3, "detector": 0.2, OTHER: 0.15}
    assert list(got) == ["control", "ended", "detector", OTHER]  # largest first
    assert shares(before, after, 0.0) == {}
    line = "CPU (of one core): control 50 %, ended 30 %, detector 20 %, other 15 %; 115 % in all"
    assert describe(got) == line


@linux
def test_a_named_thread_and_a_child_process_show_with_their_cpu() -> None:
    done = threading.Event()
    spun: dict[str, float] = {}

    def spin() -> None:
        name_this_thread("exo-spinner-with-a-long-name")  # the OS keeps 15 characters
        t0 = time.thread_time()
        while time.thread_time() - t0 < 0.3:
            pass
        spun["cpu_s"] = time.thread_time() - t0
        done.wait(10)

    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(10)"])
    th = threading.Thread(target=spin)
    try:
        th.start()
        while "cpu_s" not in spun:
            time.sleep(0.01)
        snap = snapshot()
        mine = [cpu for (_, _), (comm, cpu) in snap.items() if comm == "exo-spinner-wit"]
        assert len(mine) == 1 and mine[0] >= 0.25, snap  # clock ticks of 10 ms
        # A thread that reports its own CPU time as it ends uses the name the shares give it.
        assert part_name("spinner-with-a-long-name") in shares({}, snap, 1.0)
        assert any(pid == child.pid for pid, _ in snap), "the child process is in the snapshot"
    finally:
        done.set()
        th.join()
        child.kill()
        child.wait()


# A process that is not ours (started by a child that exits at once, so it is no descendant of
# this one), naming its main thread; with "recorder", it starts a child named exo-recorder instead.
_ORPHAN = """
import subprocess, sys
code = '''
import subprocess, sys, time
def name(n):
    open("/proc/self/comm", "w").write(n)
if sys.argv[1] == "control":
    name("exo-control")
else:
    subprocess.Popen([sys.executable, "-c", "open('/proc/self/comm', 'w').write('exo-recorder'); "
                      "import time; time.sleep(20)"])
print("ready", flush=True)
time.sleep(20)
'''
p = subprocess.Popen([sys.executable, "-c", code, sys.argv[1]], stdout=sys.stdout)
print(p.pid, flush=True)
"""


@pytest.mark.skipif(not Path("/proc/self/comm").exists(), reason="needs /proc")
@pytest.mark.parametrize("part", ["control", "recorder"])
def test_other_sessions_on_the_machine_are_found_but_not_ours(part: str) -> None:
    before = set(other_sessions())  # the machine may run others: only the change is asserted
    child = subprocess.Popen([sys.executable, "-c", _ORPHAN, part], stdout=subprocess.PIPE, text=True)
    assert child.stdout is not None
    pid = int(child.stdout.readline())
    try:
        assert child.stdout.readline().strip() == "ready"
        child.wait(timeout=10)
        deadline = time.monotonic() + 10
        while pid not in other_sessions() and time.monotonic() < deadline:
            time.sleep(0.05)  # the recorder child names itself after it starts
        assert pid in set(other_sessions()) - before
    finally:
        for p in [*descendants(pid), pid]:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p, signal.SIGKILL)
    # A thread of this process named exo-control is this process's own session: not "other".
    done = threading.Event()

    def control() -> None:
        name_this_thread("exo-control")
        done.wait(10)

    th = threading.Thread(target=control)
    th.start()
    try:
        time.sleep(0.05)
        assert os.getpid() not in other_sessions()
    finally:
        done.set()
        th.join()
