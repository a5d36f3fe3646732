"""UE-ADL joint-angle trials, mapped onto the exoskeleton's joints 1-5 (docs/data.md).

The UE-ADL database (San Francisco State University, 2021) holds motion-capture joint angles of
healthy adults doing four daily tasks, one CSV per trial, 100 Hz, degrees, no time column. Its
angles follow the dataset's own ISB-like conventions, so every column is mapped onto an exoskeleton
joint with a documented sign and offset::

    q_i [deg] = sign_i * column_i + offset_i

chosen from the data (see docs/data.md for the ranges) so that the four tasks land inside Table 3.
The dataset's angles are anatomical (the same meaning on both sides: flexion, adduction, internal
rotation read the same on the left and the right arm), so a left-side trial maps onto the right arm,
the arm the robot is worn on, with the same table: mirroring a left trial to the right-arm
convention is the identity in anatomical angles.

Splits are by participant, never by window (:func:`split_participants`).
"""

from __future__ import annotations

import math
import os
import re
import zipfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from exoapp.config import TABLE3_Q_MAX_DEG, TABLE3_Q_MIN_DEG
from exoapp.errors import DataError

Vec = NDArray[np.float64]

RATE_HZ = 100.0  # the dataset's sample rate; row k is at k / 100 s
TASKS = {"F": "forward reach", "A": "reach across", "D": "drinking", "C": "combing hair"}
SIDES = ("L", "R")
ENV_ROOT = "EXOAPP_UEADL"  # environment variable naming the dataset folder
Q_MIN_RAD = np.radians(TABLE3_Q_MIN_DEG)
Q_MAX_RAD = np.radians(TABLE3_Q_MAX_DEG)

_NAME = re.compile(r"^(ADL\d{3})([FADC])([LR])(\d+)angles\.csv$")


@dataclass(frozen=True)
class JointMap:
    """One exoskeleton joint from one dataset column: ``q = sign * column + offset_deg``."""

    joint: int  # exoskeleton joint, 1-5
    column: str  # the dataset's column header
    sign: float  # +1 or -1
    offset_deg: float  # added after the sign, degrees
    why: str  # the reason for the sign and offset (docs/data.md)


JOINT_MAP: tuple[JointMap, ...] = (
    JointMap(
        1,
        "Shoulder horiz abd-adduction",
        +1.0,
        0.0,
        "adduction (reach across) reads positive, as the exo's adduction; the pooled range "
        "-45..19 deg already lies inside -90..30",
    ),
    JointMap(
        2,
        "Shoulder flexion-extension",
        +1.0,
        40.0,
        "flexion reads positive; the rest posture (hand on the table, upper arm near vertical) "
        "reads about -40 deg, so +40 puts it at 0 (arm hanging) and the tasks at -13..67 deg",
    ),
    JointMap(
        3,
        "Shoulder internal-external rotation",
        +1.0,
        0.0,
        "ISB: internal rotation positive, as the exo's rotation about +z of the right arm",
    ),
    JointMap(
        4,
        "elbow flexion-extension",
        +1.0,
        0.0,
        "0 = straight arm, flexion positive, as the exo; combing reaches 145 deg (> 120)",
    ),
    JointMap(
        5,
        "forearm pronation-supination",
        -1.0,
        -5.0,
        "drinking and combing (supinating tasks) raise the value, so the dataset's positive is "
        "supination; the exo's positive is pronation; -5 centres the pooled range in +-30",
    ),
)
COLUMNS = tuple(m.column for m in JOINT_MAP)

# Per-participant sign corrections applied to the raw columns before JOINT_MAP. ADL009's shoulder
# flexion and forearm rotation read with the opposite sign to the other eleven participants in every
# trial (rest posture +45 deg where all others read -20 to -54 deg; forward reach lowers it instead
# of raising it), an Euler-angle branch flip in the dataset's processing.
PARTICIPANT_SIGN_FIXES: dict[str, dict[str, float]] = {
    "ADL009": {"Shoulder flexion-extension": -1.0, "forearm pronation-supination": -1.0},
}


@dataclass(frozen=True)
class TrialInfo:
    """What a UE-ADL file name says: ``ADL<participant><task><side><trial>angles.csv``."""

    path: Path
    participant: str  # "ADL001"
    task: str  # F, A, D or C
    side: str  # L or R
    trial: int  # 1, 2, ... (the dataset has 1-5, and one 6)

    @property
    def task_name(self) -> str:
        return TASKS[self.task]


@dataclass(frozen=True)
class Trial:
    """A trial on the exoskeleton's joints: ``t`` (s, N), ``q`` (rad, N x 5).

    ``outside`` (N x 5, bool) flags samples whose mapped value lay outside Table 3 before any clip;
    ``clipped`` says whether ``q`` was clipped to Table 3.
    """

    t: Vec
    q: Vec
    outside: NDArray[np.bool_]
    info: TrialInfo | None = None
    clipped: bool = False

    @property
    def in_range(self) -> NDArray[np.bool_]:
        """Per sample: every joint inside Table 3 (before any clip)."""
        return np.logical_not(self.outside.any(axis=1))

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0]) if len(self.t) else 0.0


def parse_name(path: Path | str) -> TrialInfo:
    """The participant, task, side and trial of a UE-ADL file name; DataError if it is not one."""
    path = Path(path)
    m = _NAME.match(path.name)
    if not m:
        raise DataError(
            f"{path}: not a UE-ADL trial name",
            hint="expected ADL<3 digits><F|A|D|C><L|R><trial>angles.csv",
        )
    return TrialInfo(path, m.group(1), m.group(2), m.group(3), int(m.group(4)))


def dataset_root() -> Path:
    """The UE-ADL folder: ``$EXOAPP_UEADL``, else ``../shared/datasets/ue-adl`` beside the repo."""
    env = os.environ.get(ENV_ROOT)
    if env:
        root = Path(env).expanduser()
        if not root.is_dir():
            raise DataError(f"{ENV_ROOT}={env}: not a folder", hint="point it at the ue-adl folder")
        return root
    root = Path(__file__).resolve().parents[2].parent / "shared" / "datasets" / "ue-adl"
    if not root.is_dir():
        raise DataError(
            f"UE-ADL dataset not found at {root}",
            hint=f"set {ENV_ROOT} to the folder holding ADL001 ... ADL012",
        )
    return root


def _norm_participant(p: str | int) -> str:
    if isinstance(p, int):
        return f"ADL{p:03d}"
    p = p.upper()
    return p if p.startswith("ADL") else f"ADL{int(p):03d}"


def list_trials(
    root: Path | str | None = None,
    participants: Iterable[str | int] | None = None,
    tasks: Iterable[str] | None = None,
    sides: Iterable[str] | None = None,
) -> list[TrialInfo]:
    """The trials under ``root`` (default :func:`dataset_root`), optionally filtered.

    ``participants`` takes "ADL001", "001" or 1; ``tasks`` letters F/A/D/C; ``sides`` L/R. Files
    whose names are not UE-ADL trial names are ignored. Sorted by participant, task, side, trial.
    """
    root = Path(root) if root is not None else dataset_root()
    if not root.is_dir():
        raise DataError(f"{root}: not a folder", hint="point it at the ue-adl folder")
    want_p = {_norm_participant(p) for p in participants} if participants is not None else None
    want_t = {t.upper() for t in tasks} if tasks is not None else None
    want_s = {s.upper() for s in sides} if sides is not None else None
    for name, want, known in (("task", want_t, TASKS), ("side", want_s, SIDES)):
        if want is not None and not want <= set(known):
            raise DataError(f"unknown {name} {sorted(want - set(known))}", hint=f"known: {', '.join(known)}")
    out = []
    for path in root.glob("ADL*/*angles.csv"):
        try:
            info = parse_name(path)
        except DataError:
            continue
        if want_p is not None and info.participant not in want_p:
            continue
        if want_t is not None and info.task not in want_t:
            continue
        if want_s is not None and info.side not in want_s:
            continue
        out.append(info)
    out.sort(key=lambda i: (i.participant, "FADC".index(i.task), i.side, i.trial))
    return out


def read_columns(path: Path | str, columns: Sequence[str] = COLUMNS) -> dict[str, Vec]:
    """The named columns of a UE-ADL CSV as float arrays, strictly validated.

    Raises DataError naming the file, the line (1-based, the header is line 1) and the column for a
    missing column, a ragged row, a non-numeric or non-finite cell, or an empty file.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise DataError(f"{path}: not found", hint="check the path") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(f"{path}: cannot read: {e}") from None
    lines = text.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise DataError(f"{path}: empty file", hint="expected a header row and data rows")
    header = [h.strip() for h in lines[0].split(",")]
    missing = [c for c in columns if c not in header]
    if missing:
        raise DataError(
            f"{path}: line 1: missing column(s) {', '.join(repr(c) for c in missing)}",
            hint=f"found: {', '.join(header)}",
        )
    if len(lines) < 2:
        raise DataError(f"{path}: no data rows after the header")
    idx = [header.index(c) for c in columns]
    out = np.empty((len(lines) - 1, len(columns)))
    width = len(header)
    for r, line in enumerate(lines[1:]):
        cells = line.split(",")
        if len(cells) != width:
            raise DataError(f"{path}: line {r + 2}: {len(cells)} cells, header has {width}")
        for k, i in enumerate(idx):
            cell = cells[i].strip()
            try:
                x = float(cell)
            except ValueError:
                raise DataError(
                    f"{path}: line {r + 2}, column {columns[k]!r}: not a number: {cell!r}"
                ) from None
            if not math.isfinite(x):
                raise DataError(f"{path}: line {r + 2}, column {columns[k]!r}: {cell!r} is not finite")
            out[r, k] = x
    return {c: out[:, k].copy() for k, c in enumerate(columns)}


def map_to_exo_deg(cols: dict[str, Vec], participant: str | None = None) -> Vec:
    """Dataset columns (deg) to exoskeleton joints 1-5 (deg, N x 5) by JOINT_MAP."""
    fixes = PARTICIPANT_SIGN_FIXES.get(participant or "", {})
    n = len(cols[JOINT_MAP[0].column])
    q = np.empty((n, 5))
    for m in JOINT_MAP:
        q[:, m.joint - 1] = m.sign * fixes.get(m.column, 1.0) * cols[m.column] + m.offset_deg
    return q


def outside_table3(q: Vec) -> NDArray[np.bool_]:
    """Per sample and joint: outside Table 3 (q in rad, N x 5)."""
    return (q < Q_MIN_RAD) | (q > Q_MAX_RAD)


def load_trial(path: Path | str, *, clip: bool = False) -> Trial:
    """One UE-ADL CSV as a :class:`Trial` on joints 1-5 (rad), t = k / 100 s.

    The file name, when it is a UE-ADL name, gives the participant (for PARTICIPANT_SIGN_FIXES).
    ``clip`` clips q to Table 3; ``outside`` always flags the samples before the clip.
    """
    path = Path(path)
    try:
        info: TrialInfo | None = parse_name(path)
    except DataError:
        info = None
    cols = read_columns(path)
    q = np.radians(map_to_exo_deg(cols, info.participant if info else None))
    t = np.arange(len(q)) / RATE_HZ
    outside = outside_table3(q)
    if clip:
        np.clip(q, Q_MIN_RAD, Q_MAX_RAD, out=q)
    return Trial(t, q, outside, info, clip)


def load_npz(path: Path | str, *, clip: bool = False) -> Trial:
    """An ``.npz`` holding ``t`` (s, N, strictly increasing) and ``q`` (rad, N x 5), validated."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            magic = f.read(4)
    except FileNotFoundError:
        raise DataError(f"{path}: not found", hint="check the path") from None
    except OSError as e:
        raise DataError(f"{path}: cannot read: {e.strerror or e}") from None
    if magic != b"PK\x03\x04":
        # Anything else np.load would try as a pickle and answer "pickled (object) data ... pass
        # allow_pickle=True": misleading, and advice never to follow for a file one received.
        raise DataError(
            f"{path}: not an .npz file (it does not start as a zip archive)",
            hint="expected an .npz with arrays t (s, N) and q (rad, N x 5), written by numpy.savez",
        )
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in ("t", "q") if k not in z.files]
            if missing:
                raise DataError(
                    f"{path}: missing array(s) {', '.join(missing)}",
                    hint="expected t (s, N) and q (rad, N x 5)",
                )
            t = np.array(z["t"], dtype=np.float64)
            q = np.array(z["q"], dtype=np.float64)
    except FileNotFoundError:
        raise DataError(f"{path}: not found", hint="check the path") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, AttributeError, TypeError, KeyError) as e:
        # np.load raises all of these on damaged or foreign files (a bare .npy has no .files).
        raise DataError(
            f"{path}: cannot read as .npz: {type(e).__name__}: {e}",
            hint="expected an .npz with arrays t (s, N) and q (rad, N x 5)",
        ) from None
    _check_tq(t, q, str(path))
    outside = outside_table3(q)
    if clip:
        np.clip(q, Q_MIN_RAD, Q_MAX_RAD, out=q)
    return Trial(t, q, outside, None, clip)


def _check_tq(t: Vec, q: Vec, where: str) -> None:
    if t.ndim != 1 or len(t) < 2:
        raise DataError(f"{where}: t must be 1-D with at least 2 samples, got shape {t.shape}")
    if q.ndim != 2 or q.shape != (len(t), 5):
        raise DataError(f"{where}: q must have shape ({len(t)}, 5), got {q.shape}")
    bad_t = np.flatnonzero(~np.isfinite(t))
    if len(bad_t):
        raise DataError(f"{where}: t[{bad_t[0]}] is not finite")
    bad_q = np.argwhere(~np.isfinite(q))
    if len(bad_q):
        r, c = bad_q[0]
        raise DataError(f"{where}: q[{r}, {c}] (joint {c + 1}) is not finite")
    steps = np.flatnonzero(np.diff(t) <= 0)
    if len(steps):
        raise DataError(f"{where}: t not strictly increasing at sample {steps[0] + 1}")


def resample(t: Vec, q: Vec, rate_hz: float) -> tuple[Vec, Vec]:
    """``q`` resampled on ``t[0] + k / rate_hz`` up to ``t[-1]`` (cubic spline; linear below 4
    samples). Upsampling is smooth; downsampling below twice the content's bandwidth aliases
    (UE-ADL is low-passed at 10 Hz, so keep rate_hz >= 20)."""
    from scipy.interpolate import CubicSpline

    t = np.asarray(t, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise DataError(f"resample: rate_hz must be a positive number, got {rate_hz}")
    _check_tq(t, q, "resample")
    n = math.floor((t[-1] - t[0]) * rate_hz + 1e-9) + 1
    t2 = t[0] + np.arange(n) / rate_hz
    if len(t) < 4:
        q2 = np.column_stack([np.interp(t2, t, q[:, j]) for j in range(q.shape[1])])
    else:
        q2 = CubicSpline(t, q, axis=0)(t2)
    return t2, q2


@dataclass(frozen=True)
class Split:
    """Participant ids per split (each sorted)."""

    train: tuple[str, ...]
    test: tuple[str, ...]
    validation: tuple[str, ...]


def split_counts(n: int, ratios: Sequence[float] = (8, 2, 1)) -> tuple[int, int, int]:
    """How many participants go to train, test and validation.

    Each split gets ``floor(n * r / sum(r))``; the participants left over go to the held-out splits
    (test, then validation) in order of the largest fractional remainder, never to train, so that
    rounding never moves a person from evaluation into training: 12 participants at 8:2:1 give
    8/3/1.
    Every split with a non-zero ratio gets at least one participant when n allows.
    """
    if len(ratios) != 3 or any(r < 0 for r in ratios) or sum(ratios) <= 0:
        raise DataError(f"split ratios must be three non-negative numbers, got {tuple(ratios)}")
    total = float(sum(ratios))
    exact = [n * r / total for r in ratios]
    counts = [math.floor(x) for x in exact]
    left = n - sum(counts)
    order = sorted((1, 2), key=lambda i: (-(exact[i] - counts[i]), i))
    while left > 0:
        for i in order:
            if left == 0:
                break
            if ratios[i] > 0:
                counts[i] += 1
                left -= 1
        if ratios[1] == 0 and ratios[2] == 0:
            counts[0] += left
            left = 0
    for i in (1, 2):  # a non-empty held-out split when the ratio asks for one
        if ratios[i] > 0 and counts[i] == 0 and counts[0] > 1:
            counts[0] -= 1
            counts[i] += 1
    return counts[0], counts[1], counts[2]


def split_participants(
    ids: Iterable[str | int], ratios: Sequence[float] = (8, 2, 1), *, seed: int = 0
) -> Split:
    """Split participants (not windows) into train/test/validation, deterministically.

    The ids are normalised ("ADL001"), de-duplicated and sorted, shuffled with
    ``numpy.random.default_rng(seed)``, and cut by :func:`split_counts`. The same ids and seed
    always give the same split, whatever order the ids come in.
    """
    uniq = sorted({_norm_participant(i) for i in ids})
    if not uniq:
        raise DataError("split_participants: no participant ids")
    n_train, n_test, _ = split_counts(len(uniq), ratios)
    perm = np.random.default_rng(seed).permutation(len(uniq))
    shuffled = [uniq[i] for i in perm]
    return Split(
        tuple(sorted(shuffled[:n_train])),
        tuple(sorted(shuffled[n_train : n_train + n_test])),
        tuple(sorted(shuffled[n_train + n_test :])),
    )
