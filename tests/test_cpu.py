"""Where a session's CPU goes (exoapp/runtime/cpu.py): thread names, snapshots, shares."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from exoapp.runtime.cpu import OTHER, describe, name_this_thread, part_name, shares, snapshot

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
