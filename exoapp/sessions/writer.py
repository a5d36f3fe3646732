"""Which process writes a session, and whether it still runs.

A session folder without ``summary.json`` is either still open, its writer running (another
terminal's session, or a session of this one still in progress), or was left behind by a writer
that died (killed, a power cut). Only the first can still close. ``meta.json`` therefore names its
writer when the session is created: the process id, the process's start time in clock ticks since
boot (``/proc/PID/stat``, field 22) and the machine's boot id, so that a process id the kernel
handed to a new process after the writer died, or one from before a reboot, is not taken for it.

Where ``/proc`` is missing (not Linux) the start time and boot id are ``None`` and only the process
id is checked. A session written on another machine (a shared sessions folder) is never taken for
running: its writer cannot be checked from here.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path
from typing import Any

from exoapp.runtime.cpu import stat_fields


def _start_ticks(pid: int) -> int | None:
    try:
        return int(stat_fields(Path(f"/proc/{pid}/stat").read_text())[19])  # field 22: starttime
    except OSError:
        return None


def _boot_id() -> str | None:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return None


def identity() -> dict[str, Any]:
    """This process, as ``meta.json`` names a session's writer."""
    pid = os.getpid()
    return {"pid": pid, "started": _start_ticks(pid), "boot": _boot_id(), "host": socket.gethostname()}


def running(writer: Any) -> bool:
    """Whether the process that ``writer`` (an :func:`identity`) names still runs on this machine."""
    if not isinstance(writer, dict):
        return False
    pid = writer.get("pid")
    if not isinstance(pid, int) or isinstance(pid, bool) or pid <= 0:
        return False
    if writer.get("host") != socket.gethostname() or writer.get("boot") != _boot_id():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # it exists, under another user
    except OSError:
        return False
    return writer.get("started") == _start_ticks(pid)
