"""Slow work in a child process, exchanged with the control task through shared memory.

Why a process: a planner or a model in a thread of the control process shares its GIL. The
mirroring planner (prediction, Algorithm 1, one piqp solve) as a thread measured lateness p99 of
0.58 ms and 852 missed deadlines in 20 s, against 29 µs and 35 for the hold mode on the same loaded
machine (docs/runtime.md); piqp holds the GIL through a solve, and no switch interval can
interrupt a C call. In a child process the work runs on the other core and the tick only copies
a few small arrays.

Protocol: two :class:`Mailbox` blocks of named float64 arrays in ``multiprocessing.shared_memory``:
the *inbox* (the tick writes, the worker reads) and the *outbox* (the worker writes, the tick reads),
each guarded by a sequence counter (a seqlock: odd while a write is in progress). A reader that
sees the counter change under it, or odd, drops that read and tries at its next turn, so neither
side ever waits for the other. The worker is started as ``python -m exoapp.runtime.worker_proc FD``
(like the recorder: no re-import of the caller's ``__main__``, no fork of the simulator), builds its
object from a ``"module:function"`` factory and a picklable config, and then every ``period_s``
reads the inbox, calls ``obj.step(inbox, outbox)`` and publishes the outbox. Events and errors go
back over a socket pair; a parent thread blocked on it forwards events to the session's event queue
(it holds the GIL only for the moment an event arrives). If the parent dies the worker exits.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory
from typing import Any

import numpy as np
from numpy.typing import NDArray

from exoapp.errors import ExoappError
from exoapp.runtime.cpu import name_this_thread

Spec = dict[str, tuple[int, ...]]


class Mailbox:
    """Named float64 arrays in one shared-memory block, one writer, one reader, with a seqlock."""

    def __init__(self, spec: Spec, name: str | None = None) -> None:
        self.spec = {k: tuple(int(d) for d in v) for k, v in spec.items()}
        sizes = {k: int(np.prod(v)) if v else 1 for k, v in self.spec.items()}
        total = 1 + sum(sizes.values())
        self.owner = name is None
        self.shm = SharedMemory(name=name, create=self.owner, size=8 * total)
        if not self.owner:
            from multiprocessing import resource_tracker

            resource_tracker.unregister(self.shm._name, "shared_memory")  # type: ignore[attr-defined]
        buf = self.shm.buf
        self._seq: NDArray[np.int64] = np.ndarray((1,), dtype=np.int64, buffer=buf)
        self.fields: dict[str, NDArray[np.float64]] = {}
        off = 8
        for k, shape in self.spec.items():
            self.fields[k] = np.ndarray(shape, dtype=np.float64, buffer=buf, offset=off)
            off += 8 * sizes[k]
        if self.owner:
            self._seq[0] = 0
            for a in self.fields.values():
                a[...] = 0.0

    @property
    def name(self) -> str:
        return self.shm.name

    @property
    def seq(self) -> int:
        return int(self._seq[0])

    def begin(self) -> dict[str, NDArray[np.float64]]:
        """Start a write: the fields may be written in place until :meth:`end`."""
        self._seq[0] += 1  # odd: a write is in progress
        return self.fields

    def end(self) -> None:
        self._seq[0] += 1

    def read_into(self, dest: dict[str, NDArray[np.float64]], last_seq: int = -1) -> int | None:
        """Copy every field into ``dest`` (same shapes); returns the sequence number read, or None
        if nothing new since ``last_seq`` or a write was in progress (try again later)."""
        s1 = int(self._seq[0])
        if s1 == last_seq or s1 & 1:
            return None
        for k, a in self.fields.items():
            dest[k][...] = a
        if int(self._seq[0]) != s1:
            return None  # torn: the writer came in between
        return s1

    def empty_like(self) -> dict[str, NDArray[np.float64]]:
        return {k: np.zeros(v) for k, v in self.spec.items()}

    def close(self) -> None:
        del self._seq
        self.fields.clear()
        self.shm.close()
        if self.owner:
            self.shm.unlink()


class ProcessWorker:
    """A worker object living in a child process, fed and read through two mailboxes."""

    def __init__(
        self,
        name: str,
        factory: str,
        config: dict[str, Any],
        inbox: Spec,
        outbox: Spec,
        period_s: float,
        log_event: Callable[..., None],
        *,
        start_timeout_s: float = 120.0,
    ) -> None:
        self.name = name
        self.inbox = Mailbox(inbox)
        self.outbox = Mailbox(outbox)
        self.log_event = log_event
        self.error: str | None = None
        self.final: dict[str, Any] | None = None
        mine, theirs = socket.socketpair()
        self._sock = mine
        self._conn = Connection(os.dup(mine.fileno()))
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "exoapp.runtime.worker_proc", str(theirs.fileno()), name],
            pass_fds=(theirs.fileno(),),
            stdin=subprocess.DEVNULL,
        )
        theirs.close()
        self._conn.send(
            (
                "start",
                (factory, config, self.inbox.name, inbox, self.outbox.name, outbox, period_s, os.getpid()),
            )
        )
        t0 = time.monotonic()
        while True:
            if self._conn.poll(0.1):
                kind, value = self._conn.recv()
                if kind == "ready":
                    break
                if kind == "error":
                    self.close()
                    raise ExoappError(f"worker {name} could not start: {value}")
                if kind == "event":
                    log_event(value[0], value[1], **value[2])
            elif self.proc.poll() is not None or time.monotonic() - t0 > start_timeout_s:
                self.close()
                raise ExoappError(f"worker {name} did not start", hint="see the terminal for its error")
        self._reader = threading.Thread(target=self._read_messages, name=f"exoapp-{name}-msgs", daemon=True)
        self._reader.start()

    def _read_messages(self) -> None:
        try:
            while True:
                kind, value = self._conn.recv()  # blocks without the GIL
                if kind == "event":
                    self.log_event(value[0], value[1], **value[2])
                elif kind == "error":
                    self.error = str(value)
                    self.log_event(f"{self.name}.failed", str(value))
                elif kind == "final":
                    self.final = value
                    return
        except (EOFError, OSError):
            if self.error is None and self.final is None:
                self.error = "the worker process exited"

    def alive(self) -> bool:
        return self.proc.poll() is None and self.error is None

    def close(self, timeout_s: float = 10.0) -> dict[str, Any] | None:
        """Stop the worker; returns what its object's ``final()`` reported, if anything."""
        try:
            if self.proc.poll() is None:
                self._conn.send(("stop", None))
        except OSError:
            pass
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        reader = getattr(self, "_reader", None)
        if reader is not None:
            reader.join(timeout=2.0)
        self._conn.close()
        self._sock.close()
        self.inbox.close()
        self.outbox.close()
        return self.final


def _serve(conn: Connection, args: tuple[Any, ...]) -> None:
    factory, config, in_name, in_spec, out_name, out_spec, period_s, parent_pid = args
    inbox = Mailbox(in_spec, name=in_name)
    outbox = Mailbox(out_spec, name=out_name)

    def log(kind: str, message: str, **extra: Any) -> None:
        conn.send(("event", (kind, message, extra)))

    try:
        mod, fn = factory.split(":")
        obj = getattr(importlib.import_module(mod), fn)(config, log)
    except Exception as e:
        conn.send(("error", f"{type(e).__name__}: {e}"))
        return
    conn.send(("ready", None))
    local_in = inbox.empty_like()
    local_out = outbox.empty_like()
    seq = -1
    nxt = time.perf_counter()
    try:
        while True:
            if conn.poll(0):
                kind, _ = conn.recv()
                if kind == "stop":
                    break
            if os.getppid() != parent_pid:
                return
            got = inbox.read_into(local_in, seq)
            if got is not None:
                seq = got
            if seq >= 0:  # nothing to work on before the first tick wrote the inbox
                # Compute into a private copy, then publish in one short write: a write held open
                # for the whole step (milliseconds of torch) would leave the tick reading an odd
                # sequence number most of the time, and a slow step all of the time.
                obj.step(local_in, local_out)
                out = outbox.begin()
                for k, a in local_out.items():
                    out[k][...] = a
                outbox.end()
            nxt += period_s
            delay = nxt - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            else:
                nxt = time.perf_counter()
    except Exception as e:
        conn.send(("error", f"{type(e).__name__}: {e}"))
        return
    finally:
        final = getattr(obj, "final", None)
        with contextlib.suppress(Exception):  # the parent may be gone already
            conn.send(("final", final() if final is not None else None))
        inbox.close()
        outbox.close()


def main(fd: int, name: str = "worker") -> None:
    name_this_thread(f"exo-{name}")  # what ps, top and the session's CPU shares call it
    conn = Connection(fd)
    kind, args = conn.recv()
    if kind != "start":  # pragma: no cover
        raise SystemExit(f"worker: unexpected first message {kind!r}")
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover
        pass
    _serve(conn, args)


if __name__ == "__main__":
    main(int(sys.argv[1]), *sys.argv[2:3])


class Echo:
    """The self-test worker (tests, ``exoapp doctor``): outbox ``y`` = 2 × inbox ``x``, and ``n`` counts
    its steps; config ``{"fail_after": k}`` makes step k raise, to exercise the error path."""

    def __init__(self, config: dict[str, Any], log_event: Callable[..., None]) -> None:
        self.fail_after = int(config.get("fail_after", -1))
        self.steps = 0
        log_event("echo.started", "echo worker ready")

    def step(self, inbox: dict[str, NDArray[np.float64]], out: dict[str, NDArray[np.float64]]) -> None:
        self.steps += 1
        if self.steps == self.fail_after:
            raise RuntimeError(f"echo: asked to fail at step {self.steps}")
        out["y"][...] = 2.0 * inbox["x"]
        out["n"][0] = self.steps

    def final(self) -> dict[str, Any]:
        return {"steps": self.steps}


def echo(config: dict[str, Any], log_event: Callable[..., None]) -> Echo:
    return Echo(config, log_event)
