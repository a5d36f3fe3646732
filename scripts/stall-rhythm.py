"""Do a bench run's stalls come at a rhythm, and at which period?

    python scripts/stall-rhythm.py [FILE] [--line N]
    python scripts/stall-rhythm.py sessions/<name>

FILE is `exoapp bench --json`'s output or a history file (default
`sessions/bench-history.jsonl`, its last line; `--line N` picks line N, from 1), or a realtime
session's folder, whose stalls are read from `late_s` in its signals. For each loop of
the run (exoapp's, the idle bare loops, the bare loop beside the models) it folds the stalls'
start times (`stalls.first_tick` in the JSON, since run AE) over every period from 0.05 to 3 s
and gives the longest period where they line up best (a rhythm lines up as well at its
period's halves and thirds), with the Rayleigh statistic Z = n R² (R: the mean resultant length
of the stalls' phases at that period; about 1 for random times) and how many of 100 surrogate
loops, the same gaps between stalls shuffled, line up as well at some period of the scan. It also gives Z at
0.1, 0.5, 1.0 and 1.04 s: the detector's watchdog and the main thread wake every 0.1 s, the
recorder flushes every 0.5 s, and runs AC and E had their stalls a median 1.04-1.05 s apart
(docs/runtime.md, "Missed deadlines").
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

PERIODS_S = np.arange(0.05, 3.0, 0.0005)
NAMED_S = (0.1, 0.5, 1.0, 1.04)
SURROGATES = 100


def rayleigh(t_s: np.ndarray, period_s: float | np.ndarray) -> np.ndarray:
    """Z = n R² of the phases of ``t_s`` at each period (about 1 for random times)."""
    ph = 2j * np.pi * np.asarray(t_s)[None, :] / np.atleast_1d(period_s)[:, None]
    return np.abs(np.exp(ph).sum(axis=1)) ** 2 / max(len(t_s), 1)


def _best(t_s: np.ndarray, periods_s: np.ndarray) -> tuple[int, np.ndarray]:
    z = rayleigh(t_s, periods_s)
    # Stalls at a period P line up as well at P/2, P/3 ... (and not at 2P): the longest period
    # within 10 % of the best Z is the rhythm's own.
    return int(np.flatnonzero(z >= 0.9 * z.max())[-1]), z


def fold(t_s: np.ndarray, span_s: float, surrogates: int = SURROGATES, seed: int = 0) -> dict[str, Any]:
    """The longest period at which the stall starts ``t_s`` line up best, its Z, and the chance of
    lining up as well at some period of the scan by chance: the share of surrogate loops, the same
    gaps between stalls in a shuffled order, whose best Z is as high. Shuffling keeps what a noisy
    host does (stalls in bursts, which line up at any period much longer than a burst) and breaks
    any rhythm. Periods run up to a quarter of the loop, so that a rhythm repeats four times."""
    scan = PERIODS_S
    periods = scan[scan <= span_s / 4]
    i, z = _best(t_s, periods)
    gaps = np.diff(np.concatenate(([0.0], np.sort(t_s))))
    rng = np.random.default_rng(seed)
    as_high = sum(
        float(rayleigh(np.cumsum(rng.permutation(gaps)), periods).max()) >= z[i] for _ in range(surrogates)
    )
    return {
        "stalls": len(t_s),
        "best_period_s": round(float(periods[i]), 4),
        "z": round(float(z[i]), 1),
        "chance": f"{as_high} of {surrogates} shuffled",
        **{f"z_at_{p}s": round(float(rayleigh(t_s, p)[0]), 1) for p in NAMED_S},
    }


def load(path: Path, line: int | None) -> dict[str, Any]:
    text = path.read_text().strip()
    if path.suffix == ".jsonl":
        rows = text.splitlines()
        return dict(json.loads(rows[-1] if line is None else rows[line - 1]))
    return dict(json.loads(text))


def main(argv: list[str]) -> None:
    line = int(argv[argv.index("--line") + 1]) if "--line" in argv else None
    args = [a for i, a in enumerate(argv) if a != "--line" and (i == 0 or argv[i - 1] != "--line")]
    path = Path(args[0]) if args else Path("sessions/bench-history.jsonl")
    if path.is_dir():  # a session: its own ticks' lateness
        from exoapp.bench import stalls
        from exoapp.sessions.readers import read_summary, signals_numpy

        late = signals_numpy(path, ["late_s"])["late_s"]
        dt = float(read_summary(path)["period_s"])
        first = stalls(late, dt)[0] * dt
        print(f"session {path.name}: {json.dumps(fold(first, late.size * dt))}")
        return
    r = load(path, line)
    print(f"run of {r.get('date')}, commit {r.get('commit')}")
    for name in ("exoapp", "bare", "bare_after", "bare_under_load"):
        lo = r.get("loop", {}).get(name) or {}
        if "stalls" not in lo:
            print(f"{name}: no stalls listed (a run before the bench kept them)")
            continue
        first = np.asarray(lo["stalls"]["first_tick"], dtype=float) * 1e-3  # 1 kHz ticks
        if first.size < 5:
            print(f"{name}: {first.size} stalls, too few for a rhythm")
            continue
        print(f"{name}: {json.dumps(fold(first, lo['ticks'] * 1e-3))}")


if __name__ == "__main__":
    main(sys.argv[1:])
