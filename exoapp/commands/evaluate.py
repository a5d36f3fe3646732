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
    backend: Annotated[
        str, typer.Option(help="sim (PyBullet) or can (its [can] table in --config, docs/can.md)")
    ] = "sim",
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
            backend=backend,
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


@eval_app.command("refinement")
def refinement_cmd(
    as_json: Annotated[bool, typer.Option("--json", help="print the result as JSON")] = False,
    seed: Annotated[int, typer.Option(help="random seed, same for every run")] = 0,
    sessions: Annotated[
        Path | None, typer.Option(help="keep the sessions in this folder (default: a temporary one)")
    ] = None,
) -> None:
    """Figures 16 and 17: joint 2 against a 20° bound under sudden changes, with and without the
    refinement QP; and a score field that pulls joint 1's plan out of an anomaly region."""
    from exoapp.eval.refinement import run

    try:
        r = run(seed=seed, sessions_dir=sessions, progress=None if as_json else typer.echo)
    except ExoappError as e:
        fail(e)
        return
    if as_json:
        typer.echo(json.dumps(r, indent=2))
        return
    f16 = r["figure16"]
    typer.echo(f"Figure 16: joint 2, lower bound {f16['bound_deg']} deg, sudden changes {f16['steps']}")
    typer.echo("  run          excursion below bound (deg)   command's (deg)   paper")
    paper = {
        "refined": f16["paper"]["refined_excursion_deg"],
        "unrefined": f16["paper"]["unrefined_excursion_deg"],
    }
    for k in ("refined", "unrefined", "saturated"):
        v = f16[k]
        p = paper.get(k)
        typer.echo(
            f"  {k:<11}  {v['excursion_deg']:27.3f}   {v['command_excursion_deg']:15.3f}   "
            f"{'' if p is None else f'~{p}'}"
        )
    f17 = r["figure17"]
    typer.echo(f"Figure 17: joint 1, score field {f17['field']}")
    typer.echo("  run            peak q1 (deg)  target peak  mean score  RMSE outside region (deg)")
    for k in ("with_score", "without_score"):
        v = f17[k]
        typer.echo(
            f"  {k:<13}  {v['peak_q1_deg']:13.2f}  {v['peak_target_deg']:11.2f}  {v['mean_score']:10.3f}"
            f"  {v['rmse_outside_region_deg']:25.3f}"
        )
    if sessions is not None:
        for d in (f16, f17):
            for v in d.values():
                if isinstance(v, dict) and "session" in v:
                    typer.echo(f"session: {v['session']}")


@eval_app.command("mirroring")
def mirroring_cmd(
    as_json: Annotated[bool, typer.Option("--json", help="print the result as JSON")] = False,
    seed: Annotated[int, typer.Option(help="random seed (calibration and session)")] = 0,
    duration: Annotated[float, typer.Option(help="session length, s")] = 60.0,
    predictor: Annotated[str, typer.Option(help="auto | forward | diffusion | cnn_lstm | PATH")] = "auto",
    friction: Annotated[
        Path | None, typer.Option(help="friction TOML (default: calibrate first, same seed)")
    ] = None,
    sessions: Annotated[Path, typer.Option(help="folder for the session")] = Path("sessions"),
    config: Annotated[
        Path | None, typer.Option(help="config TOML for the session (docs/config.md), e.g. the detector's")
    ] = None,
    quiet: Annotated[bool, typer.Option(help="no progress bar")] = False,
) -> None:
    """Figure 18: mirror a UE-ADL trial under the paper's constraints on joints 1, 2 and 4; the
    tracking of the mirrored intention inside them and the excursions beyond them."""
    from exoapp.eval.mirroring import run

    try:
        with session_bars(quiet or as_json) as bar:
            r = run(
                seed=seed,
                duration_s=duration,
                predictor=predictor,
                friction=friction,
                sessions_dir=sessions,
                config=config,
                progress=bar,
            )
    except ExoappError as e:
        fail(e)
        return
    if as_json:
        typer.echo(json.dumps(r, indent=2))
        return

    def row(name: str, xs: list[Any]) -> str:
        return f"  {name:<34}" + "".join("     n/a" if x is None else f"{x:8.3f}" for x in xs)

    typer.echo(f"mirroring {r['scenario']} with {r['predictor']}, {r['status']} ({r['stopped_by']})")
    typer.echo("  " + " " * 34 + "".join(f"      j{i}" for i in range(1, 6)))
    typer.echo(row("range low (deg)", r["range_deg"][0]))
    typer.echo(row("range high (deg)", r["range_deg"][1]))
    typer.echo(row("RMSE vs mirrored intention (deg)", r["tracking_rmse_deg"]))
    typer.echo(row("command beyond range, max (deg)", r["max_command_excursion_deg"]))
    typer.echo(row("arm beyond range, max (deg)", r["max_excursion_deg"]))
    typer.echo(row("reference held (fraction)", r["held_fraction"]))
    if r["config"]:
        sc, w = r["anomaly_score_mean"], r["w_mean"]
        typer.echo(
            f"  config {r['config']}: mean anomaly score {'n/a' if sc is None else f'{sc:.3f}'}, "
            f"mean w(s) {'n/a' if w is None else f'{w:.3f}'}"
        )
    typer.echo(f"session: {r['session']}")
