"""Do a bench run's stalls come at a rhythm, and at which period?

    python scripts/stall-rhythm.py [FILE] [--line N]

FILE is `exoapp bench --json`'s output or a history file (default
`sessions/bench-history.jsonl`, its last line; `--line N` picks line N, from 1). For each loop of
the run (exoapp's, the idle bare loops, the bare loop beside the models) it folds the stalls'
start times (`stalls.first_tick` in the JSON, since run AE) over every period from 0.05 to 3 s
and gives the longest period where they line up best (a rhythm lines up as well at its
period's halves and thirds), with the Rayleigh statistic Z = n R² (R: the
mean resultant length of the stalls' phases at that period) and the chance that a loop whose
stalls came at random would line up as well at some period of the scan. It also gives Z at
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


def rayleigh(t_s: np.ndarray, period_s: float | np.ndarray) -> np.ndarray:
    """Z = n R² of the phases of ``t_s`` at each period (about 1 for random times)."""
    ph = 2j * np.pi * np.asarray(t_s)[None, :] / np.atleast_1d(period_s)[:, None]
    return np.abs(np.exp(ph).sum(axis=1)) ** 2 / max(len(t_s), 1)


def fold(t_s: np.ndarray, span_s: float) -> dict[str, Any]:
    z = rayleigh(t_s, PERIODS_S)
    # Stalls at a period P line up as well at P/2, P/3 ... (and not at 2P): the longest period
    # within 10 % of the best Z is the rhythm's own.
    i = int(np.flatnonzero(z >= 0.9 * z.max())[-1])
    # independent periods in the scan: the phase of a stall at the end of the loop moves by a whole
    # turn between periods whose frequencies differ by 1 / span
    n_indep = max(1.0, span_s * (1.0 / PERIODS_S[0] - 1.0 / PERIODS_S[-1]))
    chance = 1.0 - (1.0 - np.exp(-z[i])) ** n_indep
    return {
        "stalls": len(t_s),
        "best_period_s": round(float(PERIODS_S[i]), 4),
        "z": round(float(z[i]), 1),
        "chance": float(f"{chance:.2g}"),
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
