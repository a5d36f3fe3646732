"""Read session folders: the one way tests, the CLI and reports read what the recorder wrote.

Every reader takes the session folder (``recording.rrd`` readers also take the file itself) and
raises :class:`~exoapp.errors.SessionError` with what is wrong and what is still readable, never a
bare ``KeyError``/``ArrowInvalid``. :func:`list_sessions` never raises for one damaged session: it
lists it as ``incomplete`` with what it found.

What a killed run (SIGKILL, power cut) leaves, and how it reads here:

* ``signals.parquet/``: every part is complete (written atomically), so :func:`read_signals` reads
  all rows up to the last flush; ``.part-*.tmp`` leftovers are ignored.
* ``events.jsonl``: a torn last line (killed mid-write) is skipped; a broken line elsewhere is an
  error.
* ``recording.rrd``: no footer, and possibly a torn last message. ``rerun.chunk.RrdReader`` rejects
  such a file outright (``Message payload ... exceeds file size``), so the readers here walk the RRD
  framing (a 12-byte file header, then messages of a 16-byte ``kind, length`` header and a payload),
  keep the longest prefix of whole messages and read that copy: everything up to the last complete
  message, i.e. the last flush.
* ``summary.json``: missing. :func:`read_summary` raises; :func:`list_sessions` says "incomplete"
  (or "running" while the writer that ``meta.json`` names still runs: a session in progress).
"""

from __future__ import annotations

import json
import re
import struct
import tempfile
import tomllib
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as pads
import pyarrow.parquet as pq
from numpy.typing import NDArray
from rerun.chunk import Chunk, RrdReader

from exoapp.errors import SessionError
from exoapp.sessions.recorder import (
    CONFIG_FILE,
    EVENTS_FILE,
    META_FILE,
    PART_PREFIX,
    PART_SUFFIX,
    RRD_FILE,
    SCENARIO_FILE,
    SIGNALS_DIR,
    SIGNALS_SCHEMA,
    SUMMARY_FILE,
)
from exoapp.sessions.writer import running as writer_running

_RRD_MAGIC = b"RRF2"
_RRD_FILE_HEADER = 12  # magic, version, options
_RRD_MSG_HEADER = struct.Struct("<QQ")  # kind, payload length
_RRD_MSG_END = 0  # the end-of-stream message; the footer (chunk manifest) follows it
_NAME_RE = re.compile(r"^\d{8}-\d{6}-(?P<mode>.+?)(?:-\d+)?$")


def _session_dir(session_dir: Path) -> Path:
    path = Path(session_dir)
    if not path.is_dir():
        raise SessionError(f"{path}: no such session folder", hint="see `exoapp sessions`")
    return path


# --- signals.parquet ---------------------------------------------------------------------------


def signal_parts(session_dir: Path) -> list[Path]:
    """The complete part files of ``signals.parquet``, oldest first (temporary files excluded)."""
    folder = _session_dir(session_dir) / SIGNALS_DIR
    if not folder.is_dir():
        raise SessionError(f"{folder}: missing", hint="the session was not created by the recorder")
    return sorted(folder.glob(f"{PART_PREFIX}*{PART_SUFFIX}"))


def read_signals(session_dir: Path, columns: list[str] | None = None) -> pa.Table:
    """Every recorded tick, columns of ``exoapp.runtime.signals``, sorted by tick.

    A session killed before its first flush has no parts: the table is empty, with the schema.
    """
    parts = signal_parts(session_dir)
    cols = list(columns) if columns is not None else None
    unknown = [c for c in cols or () if c not in SIGNALS_SCHEMA.names]
    if unknown:
        raise SessionError(f"unknown signal columns {unknown}", hint="see exoapp.runtime.signals")
    read_cols = cols if cols is None or "tick" in cols else [*cols, "tick"]
    if not parts:
        table = SIGNALS_SCHEMA.empty_table()
        return table.select(cols) if cols is not None else table
    try:
        dataset = pads.dataset([str(p) for p in parts], schema=SIGNALS_SCHEMA, format="parquet")
        table = dataset.to_table(columns=read_cols)
    except (pa.ArrowException, OSError) as e:
        raise SessionError(
            f"{_bad_part(parts) or parts[0].parent}: unreadable signals: {e}",
            hint="a part may have been damaged after it was written",
        ) from None
    tick = table["tick"].to_numpy()
    if len(tick) > 1 and np.any(np.diff(tick) < 0):
        table = table.sort_by("tick")
    return table.select(cols) if cols is not None else table


def _bad_part(parts: list[Path]) -> Path | None:
    """The first part pyarrow cannot read, to name it in the error."""
    for p in parts:
        try:
            pq.read_metadata(p)
        except (pa.ArrowException, OSError):
            return p
    return None


def signals_numpy(session_dir: Path, columns: list[str] | None = None) -> dict[str, NDArray[Any]]:
    """:func:`read_signals` as ``{column: array}`` (float64, bool for flags, int64 for counters)."""
    table = read_signals(session_dir, columns)
    return {name: table[name].to_numpy() for name in table.column_names}


# --- small files -------------------------------------------------------------------------------


def _read_json(path: Path, what: str, hint: str) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SessionError(f"{path}: missing ({what})", hint=hint) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SessionError(f"{path}: unreadable ({what}): {e}", hint=hint) from None
    if not isinstance(data, dict):
        raise SessionError(f"{path}: expected a JSON object, got {type(data).__name__}", hint=hint)
    return data


def read_summary(session_dir: Path) -> dict[str, Any]:
    """``summary.json``; raises for a session that did not close (killed or crashed) or has not
    closed yet (its writer still runs)."""
    path = _session_dir(session_dir)
    if not (path / SUMMARY_FILE).exists():
        writer = _writer(path)
        if writer_running(writer):
            raise SessionError(
                f"{path / SUMMARY_FILE}: not written yet (the session is running, process {writer['pid']})",
                hint="wait for it to end; signals.parquet, events.jsonl and recording.rrd are "
                "readable up to the last flush meanwhile",
            )
    return _read_json(
        path / SUMMARY_FILE,
        "the session did not close",
        hint="it was killed or crashed; signals.parquet, events.jsonl and "
        "recording.rrd are readable up to the last flush",
    )


def _writer(path: Path) -> Any:
    """``meta.json``'s writer (:mod:`exoapp.sessions.writer`), or None where it cannot be read."""
    try:
        return read_meta(path).get("writer")
    except SessionError:
        return None


def read_meta(session_dir: Path) -> dict[str, Any]:
    """``meta.json``: mode, backend, seed... as given when the session was created."""
    return _read_json(
        _session_dir(session_dir) / META_FILE,
        "written at session start",
        hint="the session folder is damaged",
    )


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SessionError(f"{path}: missing", hint="the session folder is damaged") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise SessionError(f"{path}: unreadable: {e}", hint="the session folder is damaged") from None


def read_config(session_dir: Path) -> dict[str, Any]:
    """The resolved config the session ran with (``config.toml``), as a dict."""
    return _read_toml(_session_dir(session_dir) / CONFIG_FILE)


def read_scenario(session_dir: Path) -> dict[str, Any]:
    """The scenario the session ran (``scenario.toml``); empty if it had none."""
    return _read_toml(_session_dir(session_dir) / SCENARIO_FILE)


def read_events(session_dir: Path) -> list[dict[str, Any]]:
    """The events in order of logging; a torn last line (killed mid-write) is left out."""
    path = _session_dir(session_dir) / EVENTS_FILE
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise SessionError(f"{path}: missing", hint="the session folder is damaged") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SessionError(f"{path}: unreadable: {e}") from None
    events = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            events.append(json.loads(line))
        except json.JSONDecodeError as e:
            if i == len(lines) - 1:
                break  # the writer was killed inside its last write
            raise SessionError(f"{path}:{i + 1}: broken event line: {e}") from None
    return events


# --- recording.rrd -----------------------------------------------------------------------------


def _rrd_file(path: Path) -> Path:
    path = Path(path)
    file = path / RRD_FILE if path.is_dir() else path
    if not file.is_file():
        raise SessionError(f"{file}: missing", hint="the session ran with recorder.rerun = false?")
    return file


def rrd_complete_prefix(path: Path) -> int:
    """Length in bytes of the longest prefix of ``path`` made of whole RRD messages.

    Equal to the file size for an intact file; shorter when a killed writer left a torn message.
    This follows Rerun 0.41's framing (checked against files it wrote), which RrdReader itself
    does not expose.
    """
    file = _rrd_file(path)
    size = file.stat().st_size
    with open(file, "rb") as f:
        if f.read(4) != _RRD_MAGIC:
            raise SessionError(f"{file}: not a Rerun 0.41 recording (no RRF2 header)")
        off = _RRD_FILE_HEADER
        while off + _RRD_MSG_HEADER.size <= size:
            f.seek(off)
            kind, length = _RRD_MSG_HEADER.unpack(f.read(_RRD_MSG_HEADER.size))
            if kind == _RRD_MSG_END:
                return size  # an end marker and footer: the writer closed the file
            if off + _RRD_MSG_HEADER.size + length > size:
                break
            off += _RRD_MSG_HEADER.size + length
        return min(off, size)


def _stream(file: Path, content: str | None) -> list[Chunk]:
    with warnings.catch_warnings():
        # A killed run's file has no footer; rerun warns and scans the whole file, which is fine.
        warnings.filterwarnings("ignore", message=".*no footer.*")
        stream = RrdReader(file).stream()
        if content is not None:
            stream = stream.filter(content=content)
        return stream.to_chunks()


def rrd_chunks(path: Path, content: str | None = None) -> list[Chunk]:
    """The recording's chunks (``content``: an entity path filter), tolerating a killed writer."""
    file = _rrd_file(path)
    try:
        return _stream(file, content)
    except (RuntimeError, ValueError) as first:
        keep = rrd_complete_prefix(file)
        if keep >= file.stat().st_size:
            raise SessionError(f"{file}: unreadable: {first}") from None
        with tempfile.TemporaryDirectory(prefix="exoapp-rrd-") as tmp:
            copy = Path(tmp) / file.name
            with open(file, "rb") as src, open(copy, "wb") as dst:
                _copy_bytes(src, dst, keep)
            try:
                return _stream(copy, content)
            except (RuntimeError, ValueError) as e:
                raise SessionError(
                    f"{file}: unreadable even up to its last whole message ({keep} bytes): {e}"
                ) from None


def _copy_bytes(src: Any, dst: Any, n: int) -> None:
    left = n
    while left > 0:
        block = src.read(min(left, 1 << 20))
        if not block:
            break
        dst.write(block)
        left -= len(block)


def rrd_entity_paths(path: Path) -> set[str]:
    """Every entity path in the recording (``/joints/j1/q``, ``/robot/...``, ``/events``...)."""
    return {c.entity_path for c in rrd_chunks(path)}


def rrd_series(path: Path, entity: str, timeline: str = "tick") -> tuple[NDArray[Any], NDArray[Any]]:
    """``(index, values)`` of a scalar entity, sorted by ``timeline`` (``tick``; ``time`` in s)."""
    idx: list[NDArray[Any]] = []
    val: list[NDArray[np.float64]] = []
    for chunk in rrd_chunks(path, content=entity):
        if chunk.entity_path != entity:
            continue
        batch = chunk.to_record_batch()
        if "Scalars:scalars" not in batch.schema.names or timeline not in batch.schema.names:
            continue
        values = pc.list_element(batch.column("Scalars:scalars"), 0)
        val.append(values.to_numpy(zero_copy_only=False).astype(np.float64))
        index = batch.column(timeline)
        if pa.types.is_duration(index.type):
            idx.append(index.cast(pa.int64()).to_numpy() * 1e-9)
        else:
            idx.append(index.to_numpy())
    if not val:
        raise SessionError(
            f"{_rrd_file(path)}: no scalar series {entity!r} on timeline {timeline!r}",
            hint="see rrd_entity_paths() for what the recording holds",
        )
    index_all = np.concatenate(idx)
    order = np.argsort(index_all, kind="stable")
    return index_all[order], np.concatenate(val)[order]


def rrd_scalars(path: Path, entity: str) -> NDArray[np.float64]:
    """The values of a scalar entity (``/joints/j1/q``...), in tick order."""
    return rrd_series(path, entity)[1]


# --- listing -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class SessionInfo:
    """Key figures of one session folder, for ``exoapp sessions``.

    ``status`` is the summary's (``complete``, ``aborted``, or ``incomplete`` when the recorder
    closed the session after its control process died), ``running`` when there is no summary yet
    and the process that writes the session still runs (``meta.json``'s writer,
    :mod:`exoapp.sessions.writer`), ``incomplete`` when there is no readable summary otherwise
    (then the figures are what could be found), or ``damaged`` when a part file was torn or
    removed after the session closed. ``problem`` says what is wrong.
    """

    name: str
    path: Path
    mode: str
    status: str
    duration_s: float | None = None
    ticks: int | None = None
    late_p99_s: float | None = None
    missed: int | None = None  # deadlines missed (realtime sessions; a --fast one has none to miss)
    clock: str = "?"  # "realtime" or "fast", as the summary says
    tracking_rmse_deg: tuple[float | None, ...] | None = None
    problem: str = ""
    found: tuple[str, ...] = field(default_factory=tuple)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (``exoapp sessions --json``)."""
        d = asdict(self)
        d["path"] = str(self.path)
        d["tracking_rmse_deg"] = list(self.tracking_rmse_deg or ()) or None
        d["found"] = list(self.found)
        return d

    def line(self) -> str:
        """One line for ``exoapp sessions``: name, status, mode, key figures (or the problem)."""

        def fmt(x: float | None, spec: str, scale: float = 1.0) -> str:
            return "?" if x is None else format(x * scale, spec)

        dur = fmt(self.duration_s, ".1f")
        ticks = "?" if self.ticks is None else str(self.ticks)
        text = f"{self.name:<40} {self.status:<10} {self.mode:<14} {dur:>8} s {ticks:>8} ticks"
        if self.status in ("incomplete", "damaged", "running"):
            return f"{text}  ({self.problem})"
        rmse = ", ".join(fmt(x, ".2f") for x in self.tracking_rmse_deg or ())
        late = f"late p99 {fmt(self.late_p99_s, '.0f', 1e6)} us"
        missed = "?" if self.missed is None else str(self.missed)
        timing = {"fast": "fast", "realtime": f"realtime, {late}, missed {missed}"}.get(self.clock, late)
        return f"{text}  {timing}  RMSE [{rmse}] deg"


def _looks_like_session(path: Path) -> bool:
    return path.is_dir() and any(
        (path / f).exists() for f in (META_FILE, SUMMARY_FILE, SIGNALS_DIR, RRD_FILE)
    )


def session_info(session_dir: Path, *, check_parts: bool = True) -> SessionInfo:
    """The :class:`SessionInfo` of one folder; never raises for a damaged session.

    ``check_parts``: whether a closed session's part files are checked for damage (each is
    opened: a few milliseconds a minute of recording). Without it a session whose summary is whole
    is taken at its summary's word, which is what a quick look for unclosed sessions needs.
    """
    path = Path(session_dir)
    found = tuple(sorted(p.name for p in path.iterdir())) if path.is_dir() else ()
    m = _NAME_RE.match(path.name)
    mode = m.group("mode") if m else "?"
    try:
        s = read_summary(path)
    except SessionError as e:
        problem = e.message
    else:
        loop = s["loop"] if isinstance(s.get("loop"), dict) else {}
        rmse = s.get("tracking_rmse_deg")
        status = str(s.get("status", "complete"))
        # A recorder whose control process died closes the session itself, marked incomplete
        # with the reason: the operator's note after a crash says it rather than "no summary".
        why = "" if status == "complete" else str(s.get("error") or s.get("stopped_by") or "")
        torn = _damaged_parts(path, s.get("signals_parts")) if check_parts else ""
        if torn:  # the summary is whole but a part was damaged after it was written
            status, why = "damaged", torn
        return SessionInfo(
            name=path.name,
            path=path,
            mode=str(s.get("mode", mode)),
            status=status,
            duration_s=_num(s.get("duration_s")),
            ticks=_int(s.get("ticks")),
            late_p99_s=_num(loop.get("late_p99_s")),
            missed=_int(loop.get("missed")),
            clock=str(s.get("clock", "?")),
            tracking_rmse_deg=tuple(_num(x) for x in rmse) if isinstance(rmse, list) else None,
            problem=why,
            found=found,
        )
    status = "incomplete"
    try:
        meta = read_meta(path)
    except SessionError as e:
        problem += f"; {e.message}"
    else:
        mode = str(meta.get("mode", mode))
        # Still open, its writer to close it (a summary that exists but cannot be read is not).
        if not (path / SUMMARY_FILE).exists() and writer_running(meta.get("writer")):
            status, problem = "running", f"recording, process {meta['writer']['pid']}"
    ticks, duration = _parts_extent(path)
    return SessionInfo(
        name=path.name,
        path=path,
        mode=mode,
        status=status,
        duration_s=duration,
        ticks=ticks,
        problem=problem,
        found=found,
    )


def _damaged_parts(path: Path, expected: Any) -> str:
    """What is wrong with the part files of a closed session, or "" (cheap: no footer is parsed).

    Each part is written whole and renamed into place, so a part without the Parquet magic at its
    end, or a count other than the summary's, was damaged (or removed) after the session closed.
    """
    try:
        parts = signal_parts(path)
    except SessionError as e:
        return e.message
    for p in parts:
        try:
            with open(p, "rb") as f:
                f.seek(0, 2)
                size = f.tell()
                f.seek(max(0, size - 4))
                tail = f.read(4)
        except OSError as e:
            return f"{p}: unreadable: {e.strerror or e}"
        if size < 12 or tail != b"PAR1":
            return f"{p}: torn (no Parquet footer)"
    if isinstance(expected, int) and not isinstance(expected, bool) and expected != len(parts):
        return f"{path / SIGNALS_DIR}: {len(parts)} part files, the summary lists {expected}"
    return ""


def _num(x: Any) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else None


def _int(x: Any) -> int | None:
    return int(x) if isinstance(x, int) and not isinstance(x, bool) else None


def _parts_extent(path: Path) -> tuple[int | None, float | None]:
    """Rows and time span of the parts, from their footers only (no data is read)."""
    try:
        parts = signal_parts(path)
    except SessionError:
        return None, None
    rows = 0
    t_lo, t_hi = np.inf, -np.inf
    t_col = SIGNALS_SCHEMA.get_field_index("t")
    for p in parts:
        try:
            md = pq.read_metadata(p)
        except (pa.ArrowException, OSError):
            continue
        rows += md.num_rows
        for g in range(md.num_row_groups):
            st = md.row_group(g).column(t_col).statistics
            if st is not None and st.has_min_max:
                t_lo, t_hi = min(t_lo, st.min), max(t_hi, st.max)
    return rows, (float(t_hi - t_lo) if t_hi >= t_lo else None)


def list_sessions(root: Path, *, check_parts: bool = True) -> list[SessionInfo]:
    """Every session folder under ``root``, oldest first; damaged ones are listed as incomplete."""
    root = Path(root)
    if not root.is_dir():
        return []
    return [
        session_info(p, check_parts=check_parts) for p in sorted(root.iterdir()) if _looks_like_session(p)
    ]


__all__ = [
    "SessionInfo",
    "list_sessions",
    "read_config",
    "read_events",
    "read_meta",
    "read_scenario",
    "read_signals",
    "read_summary",
    "rrd_chunks",
    "rrd_complete_prefix",
    "rrd_entity_paths",
    "rrd_scalars",
    "rrd_series",
    "session_info",
    "signal_parts",
    "signals_numpy",
]
