"""``exoapp eval tracking``: the paper's trajectory-tracking experiment (Figure 14)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from exoapp.commands import fail, session_bars
from exoapp.errors import ExoappError

eval_app = typer.Typer(no_args_is_help=True, help="Evaluate the controller against the paper's results.")


@eval_app.command("tracking")
def tracking(
    as_json: Annotated[bool, typer.Option("--json", help="print the result as JSON")] = False,
    seed: Annotated[int, typer.Option(help="random seed (sensor noise), same for every run")] = 0,
    friction: Annotated[
        Path | None,
        typer.Option(help="friction TOML from `exoapp calibrate friction` (default: calibrate first)"),
    ] = None,
    sessions: Annotated[Path, typer.Option(help="folder for the two tracking sessions")] = Path("sessions"),
    duration: Annotated[float | None, typer.Option(help="seconds per run, safe stop included")] = None,
    amplitude: Annotated[
        str | None, typer.Option(help="amplitude in deg: one number or five, comma-separated")
    ] = None,
    period: Annotated[float | None, typer.Option(help="period of the sinusoid (s)")] = None,
    config: Annotated[Path | None, typer.Option(help="config TOML (docs/config.md)")] = None,
    quiet: Annotated[bool, typer.Option(help="no progress bars")] = False,
) -> None:
    """Track a sinusoid on all five joints with no patient, with and without the calibrated
    friction compensation (same seed); print the per-joint RMSE next to the paper's."""
    from exoapp.eval.tracking import DEFAULT_DURATION_S, DEFAULT_TRACK, TrackingOptions, run_tracking

    try:
        track: dict[str, Any] = dict(DEFAULT_TRACK)
        if amplitude:
            try:
                amps = [float(x) for x in amplitude.split(",")]
            except ValueError:
                raise ExoappError(f"--amplitude {amplitude!r}: expected deg, one number or five") from None
            track["amplitude_deg"] = amps[0] if len(amps) == 1 else amps
        if period is not None:
            track["period_s"] = period
        opts = TrackingOptions(
            seed=seed,
            friction=friction,
            sessions_dir=sessions,
            duration_s=DEFAULT_DURATION_S if duration is None else duration,
            track=track,
            config=config,
        )
        with session_bars(quiet or as_json) as bar:
            result = run_tracking(opts, progress=bar)
    except ExoappError as e:
        fail(e)
        return
    if as_json:
        typer.echo(json.dumps(result.as_dict(), indent=2))
        return
    typer.echo(result.table())
    typer.echo(f"friction: {result.friction_file}")
    for s in result.sessions:
        typer.echo(f"session: {s}")


@eval_app.command("backdrivability")
def backdrivability_cmd(
    as_json: Annotated[bool, typer.Option("--json", help="print the result as JSON")] = False,
    seed: Annotated[int, typer.Option(help="random seed, same for both runs")] = 0,
    duration: Annotated[float, typer.Option(help="seconds per run")] = 60.0,
    friction: Annotated[
        Path | None,
        typer.Option(help="friction TOML from `exoapp calibrate friction` (default: calibrate first)"),
    ] = None,
    sessions: Annotated[Path, typer.Option(help="folder for the sessions")] = Path("sessions"),
    gamma0: Annotated[float, typer.Option(help="virtual-mass factor gamma0 of eq. (48)")] = 0.5,
) -> None:
    """Table 2's backdrivability: a healthy subject moving at 10 °/s in transparent mode, against
    the same motion with the motors off; the interaction torque the person needs, RMS per joint."""
    from exoapp.eval.backdrivability import backdrivability

    try:
        r = backdrivability(seed, duration, friction, sessions, gamma0=gamma0)
    except ExoappError as e:
        fail(e)
        return
    if as_json:
        typer.echo(json.dumps(r, indent=2))
        return
    typer.echo(f"interaction torque RMS (N·m) at {r['speed_deg_s']} °/s, limit {r['limit_Nm']} (Table 2)")
    typer.echo("                 " + "".join(f"    j{i}" for i in range(1, 6)))
    for name in ("transparent", "motors_off"):
        typer.echo(f"  {name:<14}" + "".join(f"{x:6.3f}" for x in r[name]["tau_e_rms_Nm"]))
    typer.echo("  passes        " + "".join(f"{'yes' if p else 'NO':>6}" for p in r["passes"]))
    typer.echo(f"friction: {r['friction']['file']}")
