"""``exoapp report --patient ID``: a patient's progress over a course of training.

One row per session of the patient (passive following sessions whose summary names the patient),
in time order, each figure read from that session's ``summary.json``:

* cost: the mean cost S (eq. 33) of the session's costed repetitions;
* tracking RMSE: the mean over joints 1-5 of ``tracking_rmse_deg``;
* anomaly score: ``anomaly_score_mean``;
* range of motion: ``rom_reached_deg`` max − min per joint;
* assistance level: the mean over joints of ``tau_e_rms_Nm``, the RMS interaction torque, i.e. how
  hard the robot and the arm pushed on each other (falls as the patient takes over the motion).

The therapist's clinical scores (``exoapp patients score``: Fugl-Meyer upper-limb score and the
muscle-tone grade of the paper's Table 10) sit on the same time axis.
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from exoapp.errors import ExoappError, SessionError
from exoapp.promp.profile import PatientProfile, ProfileError, check_id
from exoapp.report import plots
from exoapp.report.html import Page, fmt
from exoapp.report.session import REPORT_FILE, Report, publish
from exoapp.sessions import readers

METRICS = ("cost", "tracking_rmse_deg", "anomaly_score", "assistance_Nm")


def _mean(xs: Any) -> float | None:
    v = [float(x) for x in xs or () if x is not None and math.isfinite(float(x))]
    return float(np.mean(v)) if v else None


def _unzip(pts: list[tuple[Any, Any]]) -> tuple[list[Any], list[Any]]:
    return [a for a, _ in pts], [b for _, b in pts]


def _when(s: str | None) -> datetime | None:
    """A session's start or an assessment's date on one time axis (a bare date is 00:00 UTC)."""
    try:
        d = datetime.fromisoformat(str(s)) if s else None
    except ValueError:
        return None
    return d.replace(tzinfo=UTC) if d is not None and d.tzinfo is None else d


def session_row(session: Path, summary: dict[str, Any]) -> dict[str, Any]:
    """The progress figures of one session, from its summary alone (module docstring)."""
    ps = (summary.get("mode_summary") or {}).get("passive") or {}
    costs = [c.get("cost") for c in ps.get("cycles") or [] if isinstance(c, dict)]
    rom = summary.get("rom_reached_deg") or {}
    lo, hi = rom.get("min") or [None] * 5, rom.get("max") or [None] * 5
    return {
        "session": session.name,
        "created": summary.get("created"),
        "duration_s": summary.get("duration_s"),
        "status": summary.get("status"),
        "repetitions": ps.get("repetitions"),
        "cost": _mean(costs),
        "tracking_rmse_deg": _mean(summary.get("tracking_rmse_deg")),
        "anomaly_score": summary.get("anomaly_score_mean"),
        "rom_deg": [
            None if a is None or b is None else float(b) - float(a) for a, b in zip(lo, hi, strict=False)
        ],
        "assistance_Nm": _mean(summary.get("tau_e_rms_Nm")),
    }


def patient_sessions(root: Path, patient: str) -> list[tuple[Path, dict[str, Any]]]:
    """The closed sessions under ``root`` whose passive summary names ``patient``, oldest first."""
    found = []
    for d in sorted(Path(root).iterdir()) if Path(root).is_dir() else []:
        if not (d / "summary.json").is_file():
            continue
        try:
            s = readers.read_summary(d)
        except SessionError:
            continue  # a damaged summary is `exoapp sessions`' to report, not a progress point
        ps = (s.get("mode_summary") or {}).get("passive") or {}
        if isinstance(ps, dict) and ps.get("patient") == patient:
            found.append((d, s))
    found.sort(key=lambda x: (str(x[1].get("created") or ""), x[0].name))
    return found


def _fig(rows: list[dict[str, Any]], clinical: list[dict[str, Any]], path: Path) -> Path:
    fig, axes = plots.figure(6, 1, height=1.6, width=10.0, bottom=1.0, right=0.8, sharex=True)
    x = [_when(r["created"]) for r in rows]
    labels = {
        "cost": "cost S",
        "tracking_rmse_deg": "RMSE (deg)",
        "anomaly_score": "anomaly score",
        "assistance_Nm": "assistance (N·m)",
    }
    for ax, key in zip((axes[0, 0], axes[1, 0], axes[2, 0], axes[4, 0]), METRICS, strict=False):
        pts = [(a, r[key]) for a, r in zip(x, rows, strict=False) if a is not None and r[key] is not None]
        if pts:
            ax.plot(*_unzip(pts), "o-", color=plots.MEASURED, ms=4)
        ax.set_ylabel(labels[key])
        ax.grid(alpha=0.3)
    ax = axes[3, 0]
    for j in range(5):
        pts = [
            (a, r["rom_deg"][j])
            for a, r in zip(x, rows, strict=True)
            if a is not None and r["rom_deg"][j] is not None
        ]
        if pts and max(p[1] for p in pts) > 1.0:  # joints the task does not move stay out
            ax.plot(*_unzip(pts), "o-", ms=3, label=f"joint {j + 1}")
    ax.set_ylabel("ROM (deg)")
    ax.grid(alpha=0.3)
    if ax.lines:
        ax.legend(fontsize=7, ncols=5, loc="best")
    ax = axes[5, 0]
    dated = [(_when(c["date"]), c) for c in clinical]
    pts = [(a, c) for a, c in dated if a is not None]
    fma = [(a, c["fma"]) for a, c in pts if c.get("fma") is not None]
    tone = [(a, c["tone"]) for a, c in pts if c.get("tone") is not None]
    if fma:
        ax.plot(*_unzip(fma), "s-", color="#009E73", label="Fugl-Meyer (0-66, higher is better)")
    ax.set_ylabel("FMA")
    ax2 = ax.twinx()
    if tone:
        ax2.plot(*_unzip(tone), "^--", color="#D55E00", label="muscle tone (0-4, lower is better)")
    ax2.set_ylabel("tone grade")
    if fma or tone:
        h1, l1 = ax.get_legend_handles_labels()
        h2, l2 = ax2.get_legend_handles_labels()
        ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="best")
    else:
        ax.text(
            0.5,
            0.5,
            "no clinical score entered (exoapp patients score ID --fma N --tone G)",
            ha="center",
            va="center",
            transform=ax.transAxes,
            color=plots.GREY,
            fontsize=8,
        )
    ax.grid(alpha=0.3)
    axes[0, 0].set_title("Progress over the course of training")
    fig.autofmt_xdate(bottom=1.0 / fig.get_figheight())
    return plots.save(fig, path)


def build_progress_report(
    patient: str,
    sessions_root: Path,
    profiles_dir: Path,
    out: Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> Report:
    """Write the progress report of ``patient`` to ``out`` (default ``SESSIONS/reports/ID``)."""
    t_start = time.perf_counter()
    check_id(patient)
    try:
        profile: PatientProfile | None = PatientProfile.load(profiles_dir, patient)
    except ProfileError as e:
        if "no profile" not in e.message:
            raise
        profile = None
    found = patient_sessions(sessions_root, patient)
    if not found and profile is None:
        raise ExoappError(
            f"no sessions and no profile for patient {patient} under {sessions_root}",
            hint="run one: exoapp run --mode passive --patient " + patient,
        )
    if progress:
        progress(f"{len(found)} sessions of {patient}")
    rows = [session_row(d, s) for d, s in found]
    clinical = list(profile.clinical) if profile is not None else []
    out = Path(out) if out is not None else Path(sessions_root) / "reports" / patient
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        _fig(rows, clinical, tmp / "progress.png")
        page = Page(
            f"Patient progress: {patient}", f"{len(rows)} sessions · {len(clinical)} clinical assessments"
        )
        page.heading("Key figures", "key")
        first, last = (rows[0], rows[-1]) if rows else ({}, {})
        key_rows = [("sessions", str(len(rows)))]
        for k, label in (
            ("cost", "mean cost S per repetition"),
            ("tracking_rmse_deg", "tracking RMSE, mean of joints (deg)"),
            ("anomaly_score", "mean anomaly score"),
            ("assistance_Nm", "assistance: RMS interaction torque, mean of joints (N·m)"),
        ):
            key_rows.append(
                (f"{label}: first → last session", f"{fmt(first.get(k), '.3g')} → {fmt(last.get(k), '.3g')}")
            )
        if clinical:
            c0, c1 = clinical[0], clinical[-1]
            key_rows.append(
                ("Fugl-Meyer: first → last", f"{fmt(c0.get('fma'), 'g')} → {fmt(c1.get('fma'), 'g')}")
            )
            key_rows.append(
                ("muscle tone: first → last", f"{fmt(c0.get('tone'), 'g')} → {fmt(c1.get('tone'), 'g')}")
            )
        page.table(["figure", "value"], key_rows, table_id="key-figures")
        page.heading("Over time", "timeline")
        page.figure(
            "progress.png",
            "Each point is one session (its summary.json); the bottom row holds the "
            "therapist's clinical scores on the same dates.",
            "progress over sessions",
        )
        page.heading("Sessions", "sessions")
        page.table(
            [
                "session",
                "date",
                "repetitions",
                "cost",
                "RMSE (deg)",
                "anomaly score",
                "assistance (N·m)",
                "ROM j1, j2, j4 (deg)",
            ],
            [
                (
                    r["session"],
                    str(r["created"] or "–"),
                    r["repetitions"] if r["repetitions"] is not None else "–",
                    fmt(r["cost"], ".4g"),
                    fmt(r["tracking_rmse_deg"], ".2f"),
                    fmt(r["anomaly_score"], ".3g"),
                    fmt(r["assistance_Nm"], ".2f"),
                    ", ".join(fmt(r["rom_deg"][j], ".0f") for j in (0, 1, 3)),
                )
                for r in rows
            ],
            table_id="sessions",
        )
        page.heading("Clinical scores", "clinical")
        if clinical:
            page.table(
                ["date", "Fugl-Meyer (upper limb)", "muscle tone", "note"],
                [
                    (c["date"], fmt(c.get("fma"), "g"), fmt(c.get("tone"), "g"), c.get("note") or "")
                    for c in clinical
                ],
                table_id="clinical",
            )
        else:
            page.para(f"None entered yet: exoapp patients score {patient} --fma 23 --tone 1.5", cls="note")
        (tmp / REPORT_FILE).write_text(page.render(), encoding="utf-8")
        (tmp / "progress.json").write_text(
            json.dumps({"patient": patient, "sessions": rows, "clinical": clinical}, indent=1)
        )
        publish(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return Report(
        out / REPORT_FILE,
        ["progress.png"],
        {"patient": patient, "sessions": len(rows)},
        build_s=time.perf_counter() - t_start,
    )
