"""Patient profiles: what passive following has learned about one patient, resumed next session.

The paper's clinical trial trains each patient daily for 14 days; a profile carries one patient
from a session to the next. It lives at ``<passive.profiles_dir>/<ID>.json`` (default
``patients/`` in the run's sessions root, :func:`profiles_root`) and holds

* the individualization's full state (:class:`exoapp.promp.individualize.Individualizer`: the
  demonstrations' distribution, every collected weight vector and its cost, the current or learned
  distribution, the restarts' results), so a session continues exactly where the last one stopped;
* the cost's score scale, fixed at the first session (eq. 33: the score scaled to the tracking
  error's magnitude) so that costs stay comparable across sessions;
* the segment lengths the robot was set to (upper arm, forearm), checked at the next session;
* the session history: one row per session (its folder, repetitions, phase at the end, figures).

Writes are atomic (:func:`exoapp.sessions.atomic.atomic_write_bytes`: a temporary file in the same
folder, fsync, rename), so a crash or SIGKILL during a save leaves the previous profile intact.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from exoapp.errors import ExoappError
from exoapp.sessions.atomic import atomic_write_bytes

VERSION = 1
ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


class ProfileError(ExoappError):
    """A patient profile is missing, unreadable or does not fit this session."""


def check_id(patient_id: str) -> str:
    if not isinstance(patient_id, str) or not ID_RE.match(patient_id) or patient_id.endswith(".json"):
        raise ProfileError(
            f"patient id {patient_id!r} is not valid",
            hint="use letters, digits, '_', '-' or '.', up to 64 characters (e.g. P007)",
        )
    return patient_id


DEFAULT_DIR = "sessions/patients"  # passive.profiles_dir's default: "patients/ in the sessions root"


def profiles_root(profiles_dir: Path | str, sessions_dir: Path | str | None) -> Path:
    """The folder of the profiles: ``passive.profiles_dir`` when it names one (anything but its
    default or empty); else ``patients/`` inside the sessions root the run records into
    (``exoapp run --sessions DIR``, ``exoapp patients --sessions DIR``), so that a run and the
    listing agree wherever DIR is, and not on the working folder. Without a sessions root, the
    default sessions root ``sessions``."""
    if str(profiles_dir) not in ("", DEFAULT_DIR):
        return Path(profiles_dir)
    return Path("sessions" if sessions_dir is None else sessions_dir) / "patients"


def profile_path(root: Path | str, patient_id: str) -> Path:
    return Path(root) / f"{check_id(patient_id)}.json"


@dataclass
class PatientProfile:
    patient_id: str
    state: dict[str, Any] | None = None  # Individualizer.to_dict(), None before the first session
    score_scale: float | None = None  # c of eq. (33): s enters the cost as (c·s)²
    segments_m: dict[str, float] = field(default_factory=dict)  # upper_arm_m, forearm_m
    sessions: list[dict[str, Any]] = field(default_factory=list)
    created: str = ""
    updated: str = ""
    # The therapist's assessments (exoapp patients score): {"date", "fma", "tone", "note"}, by date.
    clinical: list[dict[str, Any]] = field(default_factory=list)

    def to_json(self) -> bytes:
        d = {
            "version": VERSION,
            "patient_id": self.patient_id,
            "created": self.created,
            "updated": self.updated,
            "segments_m": self.segments_m,
            "score_scale": self.score_scale,
            "sessions": self.sessions,
            "clinical": self.clinical,
            "state": self.state,
        }
        return json.dumps(d, indent=1, allow_nan=False).encode()

    def save(self, root: Path | str) -> Path:
        """Write atomically (module docstring) and return the path."""
        path = profile_path(root, self.patient_id)
        self._merge_clinical(root)
        try:
            atomic_write_bytes(path, self.to_json())
        except OSError as e:
            raise ProfileError(
                f"could not save the profile of {self.patient_id} at {path}: {e.strerror or e}",
                hint="check the disk and the folder's permissions; the previous profile is intact",
            ) from None
        return path

    def _merge_clinical(self, root: Path | str) -> None:
        """Keep scores entered on disk since this profile was loaded (a therapist may enter one
        while a session runs; the session's save at its end must not drop it)."""
        try:
            on_disk = PatientProfile.load(root, self.patient_id).clinical
        except ProfileError:
            return
        key = lambda r: json.dumps(r, sort_keys=True)  # noqa: E731
        have = {key(r) for r in self.clinical}
        extra = [r for r in on_disk if key(r) not in have]
        if extra:
            self.clinical = sorted([*self.clinical, *extra], key=lambda r: str(r.get("date")))

    @classmethod
    def load(cls, root: Path | str, patient_id: str) -> PatientProfile:
        path = profile_path(root, patient_id)
        try:
            d = json.loads(path.read_bytes())
        except FileNotFoundError:
            raise ProfileError(f"no profile for patient {patient_id} at {path}") from None
        except (OSError, ValueError) as e:
            raise ProfileError(
                f"the profile {path} cannot be read: {e}",
                hint="restore it from a backup, or move it away to start this patient afresh",
            ) from None
        if not isinstance(d, dict) or d.get("version") != VERSION or d.get("patient_id") != patient_id:
            raise ProfileError(
                f"the profile {path} is not a version-{VERSION} profile of {patient_id}",
                hint="move it away to start this patient afresh",
            )
        _check_fields(d, path)
        return cls(
            patient_id=patient_id,
            state=d.get("state"),
            score_scale=d.get("score_scale"),
            segments_m=dict(d.get("segments_m") or {}),
            sessions=list(d.get("sessions") or []),
            created=str(d.get("created", "")),
            updated=str(d.get("updated", "")),
            clinical=_clinical(d.get("clinical"), path),
        )


def _is_num(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


# What each top-level field must be, checked at load: a profile edited by hand or damaged on disk
# is refused with its field named, rather than failing later in a listing or mid-session.
_FIELDS: dict[str, tuple[str, Any]] = {
    "state": ("an object or null", lambda v: v is None or isinstance(v, dict)),
    "score_scale": ("a finite number or null", lambda v: v is None or _is_num(v)),
    "segments_m": (
        "an object of lengths in metres",
        lambda v: v is None or (isinstance(v, dict) and all(_is_num(x) and x > 0 for x in v.values())),
    ),
    "sessions": (
        "a list of objects",
        lambda v: v is None or (isinstance(v, list) and all(isinstance(r, dict) for r in v)),
    ),
    "created": ("a date string", lambda v: v is None or isinstance(v, str)),
    "updated": ("a date string", lambda v: v is None or isinstance(v, str)),
}


def _check_fields(d: dict[str, Any], path: Path) -> None:
    for key, (want, ok) in _FIELDS.items():
        if not ok(d.get(key)):
            raise ProfileError(
                f"the profile {path} is damaged: {key} is {json.dumps(d.get(key))[:40]}, expected {want}",
                hint="restore it from a backup, or move it away to start this patient afresh",
            )


FMA_MAX = 66  # the upper-limb part of the Fugl-Meyer assessment
TONE_GRADES = (0.0, 1.0, 1.5, 2.0, 3.0, 4.0)  # the paper's Table 10 scale; grade 1+ is 1.5


def check_score(fma: float | None, tone: float | None) -> None:
    if fma is None and tone is None:
        raise ProfileError("no score given", hint="give --fma, --tone or both")
    if fma is not None and not (0 <= fma <= FMA_MAX and float(fma).is_integer()):
        raise ProfileError(f"Fugl-Meyer score {fma}: expected a whole number of points from 0 to {FMA_MAX}")
    if tone is not None and tone not in TONE_GRADES:
        raise ProfileError(
            f"muscle-tone grade {tone}: expected one of 0, 1, 1.5, 2, 3, 4",
            hint="enter grade 1+ as 1.5 (the paper's Table 10)",
        )


def _clinical(rows: Any, path: Path) -> list[dict[str, Any]]:
    if rows is None:
        return []
    bad = ProfileError(f"the profile {path} has damaged clinical scores", hint="restore it from a backup")
    if not isinstance(rows, list):
        raise bad
    out = []
    for r in rows:
        if not isinstance(r, dict) or not isinstance(r.get("date"), str):
            raise bad
        try:
            check_score(r.get("fma"), r.get("tone"))
        except (ProfileError, TypeError):
            raise bad from None
        out.append(dict(r))
    return out


def add_clinical_score(
    root: Path | str, patient_id: str, date: str, fma: float | None, tone: float | None, note: str = ""
) -> PatientProfile:
    """Record one assessment in the patient's profile (created if new), written atomically."""
    check_score(fma, tone)
    try:
        prof = PatientProfile.load(root, patient_id)
    except ProfileError as e:
        if "no profile" not in e.message:
            raise
        prof = PatientProfile(patient_id, created=date)
    row: dict[str, Any] = {"date": date, "fma": None if fma is None else int(fma), "tone": tone}
    if note:
        row["note"] = note
    prof.clinical = sorted([*prof.clinical, row], key=lambda r: r["date"])
    prof.save(root)
    return prof


def list_profiles(root: Path | str) -> list[dict[str, Any]]:
    """One row per profile in ``root`` (sorted by id); unreadable ones are listed with their error."""
    rows: list[dict[str, Any]] = []
    root = Path(root)
    if not root.is_dir():
        return rows
    for p in sorted(root.glob("*.json")):
        pid = p.stem
        try:
            prof = PatientProfile.load(root, pid)
        except ExoappError as e:
            rows.append({"patient": pid, "error": str(e)})
            continue
        st = prof.state or {}
        try:  # the state's inside is the individualization's (checked when a session resumes it)
            res = st.get("results") or []
            best = st.get("best")
            row = {
                "patient": pid,
                "sessions": len(prof.sessions),
                "repetitions": sum(int(s.get("repetitions", 0)) for s in prof.sessions),
                "phase": str(st.get("phase", "new")),
                "restart": int(st.get("restart", 0)),
                "iterations": int(res[best]["iterations"]) if best is not None and res else None,
                "updated": prof.updated,
                "path": str(p),
            }
        except (KeyError, IndexError, TypeError, ValueError, AttributeError) as e:
            err = ProfileError(
                f"the profile {p} is damaged: its state does not read ({type(e).__name__}: {e})",
                hint="restore it from a backup, or move it away to start this patient afresh",
            )
            rows.append({"patient": pid, "error": str(err)})
            continue
        rows.append(row)
    return rows
