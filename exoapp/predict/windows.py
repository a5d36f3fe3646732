"""Windows of N_o + 1 past and N_p future samples, the intention predictor's data (eq. 19).

A window cut at sample ``t`` of a trajectory sampled at the predictor rate is

    past   = q[t - N_o .. t]        (N_o + 1 = 6 samples, oldest first, the newest at t)
    future = q[t + 1 .. t + N_p]    (N_p = 7 samples)

with a stride of one sample. Windows never straddle two recordings, and every window carries the
*group* it came from (the UE-ADL participant, else the file), so that splits are made by
participant, never by window (:func:`split_windows`, which uses
:func:`exoapp.data.ueadl.split_participants`).

Sources:

- a folder of UE-ADL-format CSVs, searched recursively (``exoapp.data.ueadl.load_trial``, 100 Hz);
- an ``.npz`` with ``t`` (s, N) and ``q`` (rad, N x 5) at any rate;
- a recorded session folder (``signals.parquet``: columns ``t`` and ``q_1..q_5``), for example a
  transparent-mode session, so a clinic can retrain on its own recordings;
- the synthetic tasks of Table 6 (:func:`synthetic_windows`): the motion generators of
  ``exoapp.backends.sim.motion`` (free, sinusoidal, circular, lemniscate), never used in training.

Everything that is not already at ``rate_hz`` is resampled with ``exoapp.data.ueadl.resample``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from exoapp.data.ueadl import RATE_HZ, Split, load_npz, load_trial, parse_name, resample, split_participants
from exoapp.errors import DataError, ExoappError
from exoapp.predict.base import DEFAULT_HORIZON, DEFAULT_N_PAST, DEFAULT_RATE_HZ, N_JOINTS

Vec = NDArray[np.float64]
TASKS = ("free", "sinusoidal", "circular", "lemniscate")
SYNTHETIC_DURATION_S = 60.0  # seconds of each synthetic task evaluated (after its blend-in ramp)


@dataclass(frozen=True)
class Recording:
    """One continuous trajectory at the predictor rate: ``q`` (rad, N x 5) and its group."""

    q: Vec
    group: str  # participant id ("ADL001"), or the file / session it came from
    source: str  # the file or folder


@dataclass(frozen=True)
class Windows:
    """``past`` (n, n_past, 5) and ``future`` (n, horizon, 5), rad; ``group`` (n,) per window."""

    past: Vec
    future: Vec
    group: NDArray[np.str_]

    def __len__(self) -> int:
        return len(self.past)

    def subset(self, mask: NDArray[np.bool_] | NDArray[np.intp]) -> Windows:
        return Windows(self.past[mask], self.future[mask], self.group[mask])

    @property
    def groups(self) -> tuple[str, ...]:
        return tuple(sorted(set(self.group.tolist())))


def cut(q: Vec, n_past: int = DEFAULT_N_PAST, horizon: int = DEFAULT_HORIZON) -> tuple[Vec, Vec]:
    """Every window of one trajectory (stride 1), as (n, n_past, 5) and (n, horizon, 5) copies."""
    q = np.asarray(q, dtype=np.float64)
    n = len(q) - n_past - horizon + 1
    if n <= 0:
        return np.empty((0, n_past, N_JOINTS)), np.empty((0, horizon, N_JOINTS))
    idx = np.arange(n)[:, None]
    past = q[idx + np.arange(n_past)[None]]
    future = q[idx + n_past + np.arange(horizon)[None]]
    return past, future


def windows_of(
    recordings: list[Recording], n_past: int = DEFAULT_N_PAST, horizon: int = DEFAULT_HORIZON
) -> Windows:
    pasts, futures, groups = [], [], []
    for r in recordings:
        p, f = cut(r.q, n_past, horizon)
        pasts.append(p)
        futures.append(f)
        groups.append(np.full(len(p), r.group))
    if not pasts:
        return Windows(np.empty((0, n_past, N_JOINTS)), np.empty((0, horizon, N_JOINTS)), np.array([], str))
    return Windows(np.concatenate(pasts), np.concatenate(futures), np.concatenate(groups).astype(str))


def _at_rate(t: Vec, q: Vec, rate_hz: float, native_hz: float | None = None) -> Vec:
    if native_hz is not None and abs(native_hz - rate_hz) < 1e-9:
        return np.asarray(q, dtype=np.float64)
    return resample(t, q, rate_hz)[1]


def _session_recording(folder: Path, rate_hz: float) -> Recording:
    from exoapp.sessions.readers import signals_numpy

    cols = ["t", *(f"q_{i}" for i in range(1, N_JOINTS + 1))]
    sig = signals_numpy(folder, cols)
    t = np.asarray(sig["t"], dtype=np.float64)
    q = np.column_stack([sig[f"q_{i}"] for i in range(1, N_JOINTS + 1)]).astype(np.float64)
    ok = np.isfinite(t) & np.all(np.isfinite(q), axis=1)
    t, q = t[ok], q[ok]
    if len(t) < 2:
        raise DataError(
            f"{folder}: the session has fewer than 2 recorded ticks", hint="record a longer session"
        )
    keep = np.concatenate([[True], np.diff(t) > 0])  # repeated timestamps (a stalled clock) are dropped
    return Recording(_at_rate(t[keep], q[keep], rate_hz), folder.name, str(folder))


def _is_session(path: Path) -> bool:
    return path.is_dir() and (path / "signals.parquet").exists()


def load_recordings(path: Path | str, *, rate_hz: float = DEFAULT_RATE_HZ) -> list[Recording]:
    """Every recording under ``path``: a CSV folder (recursive), an ``.npz``, a CSV, or session folders.

    Groups: the UE-ADL participant when the file name is a UE-ADL name, else the file's stem (a
    session: its folder name). Raises DataError when nothing usable is found.
    """
    path = Path(path)
    if not path.exists():
        raise DataError(
            f"{path}: not found", hint="pass a folder of UE-ADL CSVs, an .npz or a session folder"
        )
    recs: list[Recording] = []
    if path.is_file():
        files = [path]
    elif _is_session(path):
        return [_session_recording(path, rate_hz)]
    else:
        files = sorted(path.rglob("*.csv")) + sorted(path.rglob("*.npz"))
        for s in sorted(p.parent for p in path.rglob("signals.parquet")):
            recs.append(_session_recording(s, rate_hz))
    for f in files:
        if f.suffix == ".npz":
            tr = load_npz(f)
            recs.append(Recording(_at_rate(tr.t, tr.q, rate_hz), f.stem, str(f)))
        elif f.suffix == ".csv":
            tr = load_trial(f)
            try:
                group = parse_name(f).participant
            except DataError:
                group = f.stem
            recs.append(Recording(_at_rate(tr.t, tr.q, rate_hz, RATE_HZ), group, str(f)))
        else:
            raise DataError(f"{f}: not a .csv or .npz", hint="pass UE-ADL CSVs, an .npz or a session folder")
    if not recs:
        raise DataError(f"{path}: no .csv, .npz or recorded session found", hint="check --data")
    return recs


def load_windows(
    path: Path | str,
    *,
    rate_hz: float = DEFAULT_RATE_HZ,
    n_past: int = DEFAULT_N_PAST,
    horizon: int = DEFAULT_HORIZON,
) -> Windows:
    """All windows of every recording under ``path`` (:func:`load_recordings`)."""
    w = windows_of(load_recordings(path, rate_hz=rate_hz), n_past, horizon)
    if len(w) == 0:
        raise DataError(
            f"{path}: no recording is long enough for one window of {n_past + horizon} samples",
            hint=f"each recording needs at least {(n_past + horizon) / rate_hz:.2f} s at {rate_hz:g} Hz",
        )
    return w


def split_of(windows: Windows, *, seed: int = 0, ratios: tuple[float, float, float] = (8, 2, 1)) -> Split:
    """The participant split (8:2:1 train:test:validation) of the groups in ``windows``.

    UE-ADL participant ids use :func:`split_participants` directly; other group names (files,
    sessions) are split the same way through their rank in sorted order.
    """
    groups = windows.groups
    if len(groups) < 3:
        raise DataError(
            f"{len(groups)} participant(s)/recording group(s) in the data; a train/test/validation "
            "split by participant needs at least 3",
            hint="add recordings of more people (or more files)",
        )
    if all(_is_participant(g) for g in groups):
        return split_participants(groups, ratios, seed=seed)
    ids = {i + 1: g for i, g in enumerate(groups)}
    s = split_participants(list(ids), ratios, seed=seed)

    def back(part: tuple[str, ...]) -> tuple[str, ...]:
        return tuple(sorted(ids[int(p[3:])] for p in part))

    return Split(back(s.train), back(s.test), back(s.validation))


def _is_participant(g: str) -> bool:
    return len(g) == 6 and g.startswith("ADL") and g[3:].isdigit()


def split_windows(windows: Windows, split: Split) -> dict[str, Windows]:
    """The windows of each split: ``{"train", "test", "validation"}``; no group is in two splits."""
    return {
        name: windows.subset(np.isin(windows.group, list(getattr(split, name))))
        for name in ("train", "test", "validation")
    }


def synthetic_motion(task: str, seed: int = 0) -> tuple[Any, Any]:
    """The config and Motion of one synthetic task, from the sim's motion generators (defaults)."""
    from exoapp.backends.sim import motion as m

    configs: dict[str, Any] = {
        "free": m.FreeMotionConfig(seed=seed),
        "sinusoidal": m.SinusoidMotionConfig(),
        "circular": m.CircleMotionConfig(),
        "lemniscate": m.LemniscateMotionConfig(),
    }
    if task not in configs:
        raise ExoappError(f"unknown task {task!r}", hint=f"one of: {', '.join(TASKS)}")
    cfg = configs[task]
    return cfg, cfg.build()


def synthetic_windows(
    task: str,
    *,
    rate_hz: float = DEFAULT_RATE_HZ,
    duration_s: float = SYNTHETIC_DURATION_S,
    seed: int = 0,
    n_past: int = DEFAULT_N_PAST,
    horizon: int = DEFAULT_HORIZON,
) -> Windows:
    """Windows of a synthetic task (Table 6), sampled at ``rate_hz`` after the blend-in ramp."""
    cfg, motion = synthetic_motion(task, seed)
    t0 = float(getattr(cfg, "ramp_s", 0.0))
    t = t0 + np.arange(round(duration_s * rate_hz)) / rate_hz
    q, _ = motion.sample(t)
    return windows_of([Recording(q, task, f"synthetic:{task}")], n_past, horizon)
