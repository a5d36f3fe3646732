"""Patient profiles: what passive following has learned about one patient, resumed next session.

The paper's clinical trial trains each patient daily for 14 days; a profile carries one patient
from a session to the next. It lives at ``<passive.profiles_dir>/<ID>.json`` (default
``sessions/patients/``) and holds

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

    def to_json(self) -> bytes:
        d = {
            "version": VERSION,
            "patient_id": self.patient_id,
            "created": self.created,
            "updated": self.updated,
            "segments_m": self.segments_m,
            "score_scale": self.score_scale,
            "sessions": self.sessions,
            "state": self.state,
        }
        return json.dumps(d, indent=1, allow_nan=False).encode()

    def save(self, root: Path | str) -> Path:
        """Write atomically (module docstring) and return the path."""
        path = profile_path(root, self.patient_id)
        try:
            atomic_write_bytes(path, self.to_json())
        except OSError as e:
            raise ProfileError(
                f"could not save the profile of {self.patient_id} at {path}: {e.strerror or e}",
                hint="check the disk and the folder's permissions; the previous profile is intact",
            ) from None
        return path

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
        return cls(
            patient_id=patient_id,
            state=d.get("state"),
            score_scale=d.get("score_scale"),
            segments_m=dict(d.get("segments_m") or {}),
            sessions=list(d.get("sessions") or []),
            created=str(d.get("created", "")),
            updated=str(d.get("updated", "")),
        )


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
        res = st.get("results") or []
        best = st.get("best")
        rows.append(
            {
                "patient": pid,
                "sessions": len(prof.sessions),
                "repetitions": sum(int(s.get("repetitions", 0)) for s in prof.sessions),
                "phase": st.get("phase", "new"),
                "restart": st.get("restart", 0),
                "iterations": res[best]["iterations"] if best is not None and res else None,
                "updated": prof.updated,
                "path": str(p),
            }
        )
    return rows
