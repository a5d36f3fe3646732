"""The session writer in a child process, fed through a shared-memory ring buffer.

Why a process: writing Parquet and Rerun from a thread of the control process held the GIL for
milliseconds per flush; a 60 s realtime session measured lateness p99 of 1.1 ms and 916 missed
deadlines that way, against 27 µs p99 without the Rerun writer (docs/runtime.md). In a child
process the writer runs on the other core and never touches the control process's GIL.

Protocol: the control thread pushes tick rows into :class:`SharedRing` (a numpy array on
``multiprocessing.shared_memory``, head and tail counters beside it); the parent's main thread
forwards events and the final ``close`` over a pipe. The child drains the ring every flush period.
If the parent dies (SIGKILL), the child notices its parent is gone, writes what the ring still holds
and leaves the session marked incomplete.

A dead parent shows up first as the end of the pipe (the kernel closes the parent's end), not as a
new parent id: ``poll`` then says there is something to read and ``recv`` raises ``EOFError``. That
end of the pipe is the orphan signal, handled like the parent id changing. A watchdog thread ends
the process (``os._exit``) :data:`ORPHAN_GRACE_S` after the parent is gone, whatever the main thread
is blocked in (a write, the Rerun stream's flush at interpreter exit), so that an orphaned recorder
never outlives its session by more than a few seconds.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from exoapp.errors import SessionError
from exoapp.runtime.cpu import name_this_thread

_HEADER = 2  # int64 slots before the rows: head (rows pushed), tail (rows drained)
# Seconds an orphaned recorder has to write what the ring holds and close the files before the
# watchdog ends it; the SIGKILL rows of docs/faults.md (`exoapp faults`) show how long it takes.
ORPHAN_GRACE_S = 5.0
# A full ring that the recorder has not drained for this long means it is stuck (it drains every
# flush period, 0.5 s by default): the session stops safely instead of waiting on it.
STALL_S = 15.0


class SharedRing:
    """Single-producer single-consumer ring of float64 rows in shared memory.

    Same contract as :class:`exoapp.runtime.ring.RingBuffer`: the producer writes the row, then
    advances ``head``; the consumer copies rows up to ``head``, then advances ``tail``. Each counter
    has one writer; x86 and ARM stores of aligned int64 are atomic and, with the row written first,
    a consumer never sees a half-written row (x86 keeps store order; see docs/runtime.md for ARM).
    """

    def __init__(self, capacity: int, width: int, name: str | None = None) -> None:
        self.capacity, self.width = int(capacity), int(width)
        size = 8 * (_HEADER + self.capacity * self.width)
        self.owner = name is None
        self.shm = SharedMemory(name=name, create=self.owner, size=size)
        if not self.owner:
            # Python < 3.13 registers an attached block with this process's resource tracker,
            # which would unlink it when the recorder exits; only the creator owns it.
            from multiprocessing import resource_tracker

            resource_tracker.unregister(self.shm._name, "shared_memory")  # type: ignore[attr-defined]
        buf = self.shm.buf
        self.ctr: NDArray[np.int64] = np.ndarray((_HEADER,), dtype=np.int64, buffer=buf)
        self.data: NDArray[np.float64] = np.ndarray(
            (self.capacity, self.width), dtype=np.float64, buffer=buf, offset=8 * _HEADER
        )
        if self.owner:
            self.ctr[:] = 0
        self.dropped = 0
        # The producer's side reads and stores the counters through a memoryview (a Python int
        # per access, a third of numpy's item access) and keeps its own head: it is its only writer.
        self._ctr_mv = memoryview(self.ctr)  # type: ignore[arg-type]  # (ndarray is a buffer; its stubs omit it)
        self._head = int(self.ctr[0])

    @property
    def name(self) -> str:
        return self.shm.name

    def free(self) -> int:
        """Rows the producer may push before the ring is full."""
        return self.capacity - (self._head - self._ctr_mv[1])

    def push(self, row: NDArray[np.float64]) -> bool:
        head = self._head
        if head - self._ctr_mv[1] >= self.capacity:
            self.dropped += 1
            return False
        self.data[head % self.capacity] = row
        self._ctr_mv[0] = self._head = head + 1  # the row is written before head moves past it
        return True

    def drain(self, max_rows: int | None = None) -> NDArray[np.float64]:
        head, tail = int(self.ctr[0]), int(self.ctr[1])
        n = head - tail if max_rows is None else min(head - tail, max_rows)
        if n <= 0:
            return np.empty((0, self.width))
        i0 = tail % self.capacity
        i1 = i0 + n
        if i1 <= self.capacity:
            out = self.data[i0:i1].copy()
        else:
            out = np.concatenate((self.data[i0:], self.data[: i1 - self.capacity]))
        self.ctr[1] = tail + n
        return out

    def close(self) -> None:
        # Views must go before the buffer can be released.
        self._ctr_mv.release()
        del self.ctr, self.data
        self.shm.close()
        if self.owner:
            self.shm.unlink()


def _child(
    ring_name: str,
    capacity: int,
    width: int,
    conn: Connection,
    parent_pid: int,
    flush_s: float,
    create_kwargs: dict[str, Any],
) -> None:
    from exoapp.sessions.recorder import SessionWriter

    ring = SharedRing(capacity, width, name=ring_name)
    try:
        try:
            writer = SessionWriter.create(**create_kwargs)
        except Exception as e:  # reported to the parent, which raises it as a SessionError
            conn.send(("error", f"{type(e).__name__}: {e}"))
            return
        try:
            conn.send(("path", str(writer.path)))
        except OSError:  # the parent died while the folder was made: keep it, marked incomplete
            _close_orphaned(writer, ring)
            return
        try:
            _serve(writer, ring, conn, parent_pid, flush_s)
        except (OSError, SessionError) as e:  # a full disk, a vanished folder: the parent stops safely
            full = getattr(e, "errno", None) == errno.ENOSPC or "No space left" in str(e)
            with contextlib.suppress(OSError):  # rerun's own error does not carry the errno
                full = full or shutil.disk_usage(writer.path).free < 4 * 2**20
            hint = " (the disk is full: free disk space)" if full else " (check the sessions folder)"
            with contextlib.suppress(OSError):
                conn.send(
                    (
                        "failed",
                        f"cannot write the session {writer.path}: {e}{hint}; "
                        "the files written so far are kept",
                    )
                )
            # Leave at once: the writer is half open and the interpreter's exit would flush the
            # Rerun stream onto the same full disk, where it can block; a recorder that hangs
            # there looks alive to the parent. What reached the disk is kept either way.
            os._exit(4)
    finally:
        ring.close()


def _parent_gone(parent_pid: int) -> bool:
    """Whether the control process died: its child is re-parented (to init or a subreaper)."""
    return os.getppid() != parent_pid


def _watch_parent(parent_pid: int, grace_s: float, poll_s: float = 0.2) -> threading.Thread:
    """Start a daemon thread that ends this process ``grace_s`` after the parent is gone.

    Why a thread and ``os._exit``: the main thread may be blocked where no check runs (a write to
    a slow disk, a flush inside the Rerun SDK during interpreter shutdown); an earlier session found
    recorders re-parented to init still alive 20 minutes after their parent was SIGKILLed.
    """

    def run() -> None:
        while not _parent_gone(parent_pid):
            time.sleep(poll_s)
        time.sleep(grace_s)  # the main thread's own orphan path closes the files meanwhile
        os._exit(3)

    th = threading.Thread(target=run, name="exoapp-recorder-orphan-watch", daemon=True)
    th.start()
    return th


def _close_orphaned(writer: Any, ring: SharedRing) -> None:
    """The parent is gone: write what the ring still holds and mark the session incomplete."""
    rows = ring.drain()
    if len(rows):
        writer.write_batch(rows)
    writer.close({"stopped_by": "control process died"}, status="incomplete")


def _serve(writer: Any, ring: SharedRing, conn: Connection, parent_pid: int, flush_s: float) -> None:
    """Drain the ring into the writer until the parent says close (or is gone)."""
    while True:
        try:
            msg = conn.recv() if conn.poll(flush_s) else None
        except (EOFError, ConnectionError):  # the parent's end closed: it died (SIGKILL)
            _close_orphaned(writer, ring)
            return
        if msg is not None:
            kind = msg[0]
            if kind == "events":
                for t, tick, ek, message, extra in msg[1]:
                    writer.log_event(t, tick, ek, message, **extra)
            elif kind == "close":
                rows = ring.drain()
                if len(rows):
                    writer.write_batch(rows)
                summary = writer.close(msg[1], status=msg[2])
                conn.send(("summary", summary))
                return
        rows = ring.drain()
        if len(rows):
            writer.write_batch(rows)
        if _parent_gone(parent_pid):  # the parent was killed but its end is still open somewhere
            _close_orphaned(writer, ring)
            return


class RecorderProcess:
    """Start with the SessionWriter.create arguments; push rows into ``ring``; ``close`` at the end."""

    def __init__(self, *, capacity: int, width: int, flush_s: float, create_kwargs: dict[str, Any]) -> None:
        self.ring = SharedRing(capacity, width)
        # A fresh interpreter started with `python -m`, not multiprocessing: spawn would re-import
        # the caller's __main__ (a script without a main guard would run twice), fork would copy
        # the simulator and any threads. The socket pair carries pickled messages both ways.
        mine, theirs = socket.socketpair()
        self._sock = mine
        self._conn = Connection(os.dup(mine.fileno()))
        args = (self.ring.name, capacity, width, os.getpid(), flush_s, create_kwargs)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "exoapp.runtime.recorder_proc", str(theirs.fileno())],
            pass_fds=(theirs.fileno(),),
            # Rerun's Rust log would print to the operator's terminal (a warning per session that
            # the .rrd has no footer, our choice: RRD_WRITE_FOOTER; errors that our own message
            # already reports in one line). Off unless the user sets RUST_LOG.
            env={**os.environ, "RUST_LOG": os.environ.get("RUST_LOG", "off")},
            stdin=subprocess.DEVNULL,
        )
        theirs.close()
        self._conn.send(("start", args))
        self.path = Path(self._expect("path", timeout=60.0))
        self._closed = False
        self._tail_seen = (0, time.monotonic())  # (ring tail, when it last moved or had room)

    def _expect(self, kind: str, timeout: float) -> Any:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if self._conn.poll(0.1):
                try:
                    got, value = self._conn.recv()
                except EOFError:
                    break
                if got == "error":
                    self._shutdown()
                    raise SessionError(f"session could not start: {value}")
                if got == "failed":  # a write failed (full disk) while we waited for an answer
                    self._failure = str(value)
                    self._shutdown()
                    raise SessionError(f"the session recorder stopped: {value}")
                if got == kind:
                    return value
            elif self.proc.poll() is not None:
                break
        self._shutdown()
        raise SessionError(
            f"the recorder process did not answer ({kind})", hint="check disk space and the sessions folder"
        )

    def alive(self) -> bool:
        """Whether the recorder still records: its process runs, it has not reported a write
        failure (a full disk), and it has not left a full ring undrained for :data:`STALL_S`.

        Why more than the process: a recorder blocked in a write (or on its way out after a
        failure) is a running process that records nothing. The control loop in ``--fast`` waits
        for ring space, so without this the whole session would wait on it for good.
        """
        if self.proc.poll() is not None or self.failure():
            return False
        tail, now = int(self.ring.ctr[1]), time.monotonic()
        if self.ring.free() > 0 or tail != self._tail_seen[0]:
            self._tail_seen = (tail, now)
        elif now - self._tail_seen[1] > STALL_S:
            self._failure = (
                f"the recorder drained nothing for {STALL_S:.0f} s with its ring full "
                "(a blocked write: check the disk and the sessions folder); the files written so far are kept"
            )
            return False
        return True

    def failure(self) -> str:
        """Why the recorder stopped, if it said (its last message), else an empty string."""
        try:
            while self._conn.poll(0):
                got, value = self._conn.recv()
                if got == "failed":
                    self._failure = str(value)
        except (EOFError, OSError):
            pass
        return getattr(self, "_failure", "")

    def send_events(self, events: list[tuple[float, int, str, str, dict[str, Any]]]) -> None:
        if events:
            self._conn.send(("events", events))

    def close(self, summary_extra: dict[str, Any], status: str = "complete") -> dict[str, Any]:
        """Write the remaining rows and the summary; returns summary.json's content."""
        if self._closed:
            raise SessionError("session already closed")
        self._closed = True
        if not self.alive():
            why = self.failure() or f"it exited with code {self.proc.returncode}"
            self._shutdown()
            raise SessionError(f"the session recorder stopped: {why}")
        self._conn.send(("close", summary_extra, status))
        try:
            summary: dict[str, Any] = self._expect("summary", timeout=120.0)
        finally:
            self._shutdown()
        return summary

    def _shutdown(self) -> None:
        try:
            self.proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._conn.close()
        self._sock.close()
        self.ring.close()


def main(fd: int) -> None:
    """Entry point of the recorder process (``python -m exoapp.runtime.recorder_proc FD``)."""
    name_this_thread("exo-recorder")  # what ps, top and the session's CPU shares call it
    conn = Connection(fd)
    try:
        kind, args = conn.recv()
    except EOFError:  # the parent died before it could say what to record: nothing to keep
        return
    if kind != "start":  # pragma: no cover
        raise SystemExit(f"recorder: unexpected first message {kind!r}")
    ring_name, capacity, width, parent_pid, flush_s, create_kwargs = args
    _watch_parent(parent_pid, ORPHAN_GRACE_S)
    _child(ring_name, capacity, width, conn, parent_pid, flush_s, create_kwargs)


if __name__ == "__main__":
    main(int(sys.argv[1]))
