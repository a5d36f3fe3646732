"""``exoapp report`` (session and progress reports, docs/reports.md) and ``exoapp patients``
(patient profiles and the therapist's clinical scores)."""

from __future__ import annotations

from datetime import UTC, datetime
from datetime import date as _date
from pathlib import Path
from typing import Annotated

import typer

from exoapp.commands import fail
from exoapp.errors import ExoappError

patients_app = typer.Typer(
    invoke_without_command=True,
    no_args_is_help=False,
    help="Patient profiles of passive following, and the therapist's clinical scores (docs/reports.md).",
)

ProfilesOpt = Annotated[
    Path | None, typer.Option(help="profiles folder (default: passive.profiles_dir, else SESSIONS/patients)")
]


SessionsOpt = Annotated[Path, typer.Option(help="sessions folder (its patients/ holds the profiles)")]


def _profiles(profiles: Path | None, sessions: Path) -> Path:
    from exoapp.config import AppConfig
    from exoapp.promp.profile import profiles_root

    return profiles or profiles_root(AppConfig().passive.profiles_dir, sessions)


def report_cmd(
    session: Annotated[Path | None, typer.Argument(help="a session folder")] = None,
    patient: Annotated[str | None, typer.Option(help="a patient's progress across sessions instead")] = None,
    out: Annotated[
        Path | None, typer.Option(help="output folder (default SESSION/report, or SESSIONS/reports/ID)")
    ] = None,
    sessions: Annotated[Path, typer.Option(help="sessions folder searched for --patient")] = Path("sessions"),
    profiles: ProfilesOpt = None,
    quiet: Annotated[bool, typer.Option(help="no progress lines")] = False,
) -> None:
    """Write an offline HTML report (PNG figures beside it): one session, or --patient ID's progress."""
    from exoapp.report.progress import build_progress_report
    from exoapp.report.session import build_session_report

    def say(msg: str) -> None:
        if not quiet:
            typer.echo(f"report: {msg}", err=True)

    if (session is None) == (patient is None):
        fail(ExoappError("give a session folder or --patient ID (not both)", hint="exoapp report --help"))
    try:
        if session is not None:
            rep = build_session_report(session, out, progress=say)
        else:
            assert patient is not None
            rep = build_progress_report(patient, sessions, _profiles(profiles, sessions), out, progress=say)
    except ExoappError as e:
        fail(e)
        return
    except OSError as e:
        fail(ExoappError(f"could not write the report: {e.strerror or e}", hint="check the disk and --out"))
        return
    typer.echo(f"report: {rep.path} ({len(rep.figures)} figures, built in {rep.build_s:.2f} s)")


@patients_app.callback()
def patients_main(
    ctx: typer.Context,
    profiles: ProfilesOpt = None,
    sessions: SessionsOpt = Path("sessions"),
    as_json: Annotated[bool, typer.Option("--json", help="print the list as JSON")] = False,
) -> None:
    """List the patient profiles (the default), or enter a clinical score (`patients score`)."""
    if ctx.invoked_subcommand is None:
        from exoapp.commands.passive import patients_cmd

        patients_cmd(profiles=_profiles(profiles, sessions), as_json=as_json)


def _tone(text: str | None) -> float | None:
    if text is None:
        return None
    t = text.strip()
    try:
        return 1.5 if t == "1+" else float(t)
    except ValueError:
        fail(ExoappError(f"--tone {text!r}: expected a grade 0, 1, 1+ (or 1.5), 2, 3 or 4"))
        return None


@patients_app.command("score")
def score_cmd(
    patient_id: Annotated[str, typer.Argument(help="patient ID (e.g. P007)")],
    fma: Annotated[float | None, typer.Option(help="Fugl-Meyer upper-limb score, 0-66")] = None,
    tone: Annotated[str | None, typer.Option(help="muscle-tone grade 0, 1, 1+ (=1.5), 2, 3 or 4")] = None,
    on: Annotated[
        str | None, typer.Option("--date", help="date of the assessment, YYYY-MM-DD (default today)")
    ] = None,
    note: Annotated[str, typer.Option(help="free text kept with the score")] = "",
    profiles: ProfilesOpt = None,
    sessions: SessionsOpt = Path("sessions"),
) -> None:
    """Enter a clinical assessment; it appears on `exoapp report --patient ID`'s timeline."""
    from exoapp.promp.profile import add_clinical_score

    g = _tone(tone)
    if on is None:
        day = datetime.now(UTC).date().isoformat()
    else:
        try:
            day = _date.fromisoformat(on).isoformat()
        except ValueError:
            fail(ExoappError(f"--date {on!r}: expected YYYY-MM-DD"))
            return
    root = _profiles(profiles, sessions)
    try:
        prof = add_clinical_score(root, patient_id, day, fma, g, note)
    except ExoappError as e:
        fail(e)
        return
    typer.echo(
        f"{patient_id}: {day} recorded (FMA {format(fma, 'g') if fma is not None else '-'}, tone "
        f"{g if g is not None else '-'}); {len(prof.clinical)} assessments in {root}"
    )
