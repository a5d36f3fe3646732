"""Where a session's CPU time goes: its threads and processes by name, from /proc (Linux).

A realtime session is several processes: the control process (its control thread, the main thread
that watches it, a thread per process worker's messages), one process per process worker (the
mirroring or passive planner, the live detector) and the recorder. Each part names itself, so
that ``top -H``, ``ps -L`` and this module tell them apart:

* the control thread ``exo-control`` (:func:`name_this_thread` at its start), and each worker
  thread it starts ``exo-<worker name>``, e.g. the detector's watchdog ``exo-detector-wd``
  (Linux would otherwise give it the control thread's name, and its CPU time with it);
* each process worker ``exo-<worker name>``, e.g. ``exo-mirror-plan``, ``exo-detector``;
* the recorder ``exo-recorder``.

:func:`snapshot` reads the CPU time (user + system) of every thread of a process and of all its
descendants; :func:`shares` turns two snapshots into the share of one CPU each name used between
them. The session takes one snapshot as the control thread starts and one as it ends, and writes
the shares to ``summary.json`` (``cpu_share``): on a 2-core machine, 2.0 in all is every cycle
the machine had. Where /proc is not there (another OS) the snapshot is empty and so are the shares.
"""

from __future__ import annotations

import contextlib
import os
import threading
from pathlib import Path

COMM_MAX = 15  # Linux keeps 15 characters of a thread's name
OTHER = "other"  # threads of a session's processes that carry no name of ours

# (pid, tid) -> (thread name, CPU seconds so far)
Snapshot = dict[tuple[int, int], tuple[str, float]]


def name_this_thread(name: str) -> None:
    """Give the calling thread ``name`` (the first 15 characters) as the OS shows it. The main
    thread's name is also the process's in ``ps`` and ``top``. No-op where /proc is not there."""
    with contextlib.suppress(OSError):
        Path(f"/proc/self/task/{threading.get_native_id()}/comm").write_text(name[:COMM_MAX])


def part_name(name: str) -> str:
    """How :func:`shares` names a part that called ``name_this_thread(f"exo-{name}")``."""
    return f"exo-{name}"[:COMM_MAX][4:]


def stat_fields(text: str) -> list[str]:
    """The fields of a ``/proc/PID/stat`` (or ``task/TID/stat``) line after the command name,
    which is in parentheses and may hold spaces or parentheses itself: [0] is field 3 (state),
    [1] the parent's id, [11] and [12] utime and stime, [19] the start time (clock ticks)."""
    return text[text.rindex(")") + 2 :].split()


def _parents() -> dict[int, int]:
    """Every live process's parent id, from /proc."""
    out: dict[int, int] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            out[int(stat.parent.name)] = int(stat_fields(stat.read_text())[1])
        except (OSError, ValueError, IndexError):  # it exited while we looked
            continue
    return out


def _below(pid: int, parents: dict[int, int]) -> list[int]:
    children: dict[int, list[int]] = {}
    for p, ppid in parents.items():
        children.setdefault(ppid, []).append(p)
    out, todo = [], [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def descendants(pid: int) -> list[int]:
    """Every live process below ``pid`` (children, their children ...), from /proc."""
    return _below(pid, _parents())


def other_sessions() -> list[int]:
    """The exoapp sessions running on this machine, by the id of their ``exoapp run`` process,
    other than this process's own (and those it started).

    A session is a process with an ``exo-control`` thread (its control task runs), or the parent
    of an ``exo-recorder`` process (the session is open: its models may still be loading, or its
    files being completed). Two sessions share the machine's CPUs, so every realtime figure
    measured beside another is partly that one's (``exoapp run``, ``exoapp doctor`` and
    ``exoapp bench`` say so). Empty where /proc is not there.
    """
    parents = _parents()
    mine = {os.getpid(), *_below(os.getpid(), parents)}
    found: set[int] = set()
    for pid, ppid in parents.items():
        if pid in mine:
            continue
        proc = Path(f"/proc/{pid}")
        try:
            if (proc / "comm").read_text().strip() == "exo-recorder":
                if ppid not in mine and ppid > 1:
                    found.add(ppid)
            elif any((t / "comm").read_text().strip() == "exo-control" for t in (proc / "task").iterdir()):
                found.add(pid)
        except OSError:  # it ended while we looked
            continue
    return sorted(found)


def snapshot(pid: int | None = None) -> Snapshot:
    """Name and CPU seconds of every thread of ``pid`` (default: this process) and its descendants."""
    root = os.getpid() if pid is None else pid
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    out: Snapshot = {}
    for p in [root, *descendants(root)]:
        for task in Path(f"/proc/{p}/task").glob("[0-9]*"):
            try:
                text = (task / "stat").read_text()
            except OSError:  # the thread ended while we looked
                continue
            comm = text[text.index("(") + 1 : text.rindex(")")]
            fields = stat_fields(text)
            out[(p, int(task.name))] = (comm, (int(fields[11]) + int(fields[12])) / tick)  # utime, stime
    return out


def shares(
    before: Snapshot, after: Snapshot, wall_s: float, ended: dict[str, float] | None = None
) -> dict[str, float]:
    """The share of one CPU each thread name used between two snapshots ``wall_s`` apart (names
    ``exo-`` less; threads not named by us summed as ``other``), largest first.

    A thread that started after the first snapshot counts from zero. One that ended before the
    second is not in it: such a thread reads its own CPU time (``time.thread_time()``) as it ends
    and comes in ``ended`` (name -> CPU seconds), as the session's control thread and its worker
    threads do."""
    if wall_s <= 0:
        return {}
    used: dict[str, float] = dict(ended or {})
    for key, (comm, cpu_s) in after.items():
        name = comm[4:] if comm.startswith("exo-") else OTHER
        used[name] = used.get(name, 0.0) + cpu_s - before.get(key, (comm, 0.0))[1]
    return {k: round(v / wall_s, 3) for k, v in sorted(used.items(), key=lambda kv: -kv[1])}


def describe(share: dict[str, float]) -> str:
    """One line for people: ``CPU (of one core): mirror-plan 59 %, control 38 %, ...; 125 % in all``."""
    parts = ", ".join(f"{name} {100 * v:.0f} %" for name, v in share.items())
    return f"CPU (of one core): {parts}; {100 * sum(share.values()):.0f} % in all"
