"""Two sessions side by side: did a change alter what the robot did? (``exoapp compare A B``)

A ``--fast`` session is a pure function of its code, config, scenario and seed, so the same
command at two commits records the same signals bit for bit unless the change reached the
control path. That is how a refactor of the controller, the safety layer, the simulator or a
training mode shows it computes what it did before: run the same ``--fast`` sessions before and
after, and compare. The wall-clock measurements (lateness, time inside the tick and inside the
controller, the overrun flag, and the ``loop.overrun`` events) differ from run to run and are left
out unless asked for; so is ``t`` of a ``--realtime`` session, which is wall time. Events are
compared by tick, kind and message.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from exoapp.sessions import readers

TIMING_COLUMNS = ("late_s", "tick_s", "ctrl_s", "overrun")  # measured on the wall clock


@dataclass(frozen=True)
class ColumnDiff:
    """One signal column that differs: where it first does, and by how much at most."""

    name: str
    first_tick: int  # the first row (tick) where the two differ
    differing_rows: int
    max_abs: float  # largest |a - b| over the rows where both are finite (nan if none)


@dataclass
class Comparison:
    a: str
    b: str
    rows: tuple[int, int]
    compared: list[str] = field(default_factory=list)  # the columns compared
    only_in: tuple[list[str], list[str]] = field(default_factory=lambda: ([], []))  # in one session only
    columns: list[ColumnDiff] = field(default_factory=list)
    events: tuple[int, int] = (0, 0)
    first_event_diff: int | None = None  # index of the first event that differs (tick, kind, message)

    @property
    def identical(self) -> bool:
        return (
            self.rows[0] == self.rows[1]
            and not self.columns
            and not any(self.only_in)
            and self.first_event_diff is None
        )

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["identical"] = self.identical
        return d

    def lines(self) -> list[str]:
        out = [f"A: {self.a} ({self.rows[0]} rows, {self.events[0]} events)"]
        out.append(f"B: {self.b} ({self.rows[1]} rows, {self.events[1]} events)")
        if self.rows[0] != self.rows[1]:
            out.append(
                f"rows differ: {self.rows[0]} against {self.rows[1]} (compared over the first "
                f"{min(self.rows)})"
            )
        for side, cols in zip("AB", self.only_in, strict=True):
            if cols:
                out.append(f"only in {side}: {', '.join(cols)}")
        n = len(self.compared)
        if not self.columns:
            out.append(f"signals: identical in all {n} columns compared")
        else:
            out.append(f"signals: {len(self.columns)} of {n} columns differ")
            for c in self.columns:
                size = "no finite pair" if math.isnan(c.max_abs) else f"max |A - B| {c.max_abs:.3g}"
                out.append(f"  {c.name:<14} from tick {c.first_tick}, {c.differing_rows} rows, {size}")
        if self.first_event_diff is None:
            out.append("events: identical")
        else:
            out.append(f"events: differ from event {self.first_event_diff + 1}")
        out.append("identical" if self.identical else "DIFFERENT")
        return out


def compare_sessions(a: Path, b: Path, *, timing: bool = False) -> Comparison:
    """Compare the recorded signals and events of two sessions, column by column.

    Values are compared exactly (NaN equals NaN); ``timing`` also compares the wall-clock columns.
    Raises :class:`~exoapp.errors.SessionError` for a folder that is not a readable session.
    """
    ta, tb = readers.read_signals(a), readers.read_signals(b)
    skip = set() if timing else set(TIMING_COLUMNS)
    if not timing:
        for path in (a, b):
            if readers.read_meta(path).get("clock") == "realtime":
                skip.add("t")
    names_a, names_b = ta.column_names, tb.column_names
    common = [c for c in names_a if c in names_b and c not in skip]
    only = ([c for c in names_a if c not in names_b], [c for c in names_b if c not in names_a])
    n = min(ta.num_rows, tb.num_rows)
    cmp = Comparison(str(a), str(b), (ta.num_rows, tb.num_rows), compared=common, only_in=only)
    tick = ta["tick"].to_numpy()[:n]
    for name in common:
        x = ta[name].to_numpy()[:n].astype(float)
        y = tb[name].to_numpy()[:n].astype(float)
        same = (x == y) | (np.isnan(x) & np.isnan(y))
        if same.all():
            continue
        bad = ~same
        both = bad & np.isfinite(x) & np.isfinite(y)
        cmp.columns.append(
            ColumnDiff(
                name=name,
                first_tick=int(tick[int(np.argmax(bad))]),
                differing_rows=int(bad.sum()),
                max_abs=float(np.max(np.abs(x[both] - y[both]))) if both.any() else math.nan,
            )
        )
    ea, eb = readers.read_events(a), readers.read_events(b)
    cmp.events = (len(ea), len(eb))
    key = [(e.get("tick"), e.get("kind"), e.get("message")) for e in ea]
    key_b = [(e.get("tick"), e.get("kind"), e.get("message")) for e in eb]
    if not timing:  # overrun events name wall-clock lateness
        key = [k for k in key if k[1] != "loop.overrun"]
        key_b = [k for k in key_b if k[1] != "loop.overrun"]
    first = next((i for i, (p, q) in enumerate(zip(key, key_b, strict=False)) if p != q), None)
    if first is None and len(key) != len(key_b):
        first = min(len(key), len(key_b))
    cmp.first_event_diff = first
    return cmp
