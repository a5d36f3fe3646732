"""``exoapp calibrate friction``: identify the cable friction of joints 3-5 (eqs. 38-39)."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from exoapp.commands import fail, session_bars
from exoapp.errors import ExoappError

if TYPE_CHECKING:
    from exoapp.control.friction_calibration import FrictionFit

calibrate_app = typer.Typer(no_args_is_help=True, help="Calibrate the robot (friction of joints 3-5).")


def _speeds(text: str | None) -> tuple[float, ...] | None:
    if not text:
        return None
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError:
        raise ExoappError(
            f"--speeds {text!r}: expected comma-separated deg/s, e.g. 2,5,10,20,40,60"
        ) from None


@calibrate_app.command("friction")
def friction(
    out: Annotated[Path, typer.Option(help="friction TOML to write (atomically)")],
    backend: Annotated[str, typer.Option(help="sim (PyBullet) or can")] = "sim",
    seed: Annotated[int, typer.Option(help="random seed (sensor noise)")] = 0,
    duration_per_sweep: Annotated[float, typer.Option(help="seconds at each speed level")] = 8.0,
    speeds: Annotated[
        str | None, typer.Option(help="speed levels in deg/s, comma-separated (default 2 ... 60)")
    ] = None,
    stroke: Annotated[float, typer.Option(help="largest half-stroke about the start pose (deg)")] = 20.0,
    sessions: Annotated[Path, typer.Option(help="folder for the sweep's session recording")] = Path(
        "sessions"
    ),
    config: Annotated[Path | None, typer.Option(help="config TOML (docs/config.md)")] = None,
    scenario: Annotated[
        Path | None, typer.Option(help="scenario (sim; default: no-patient, nobody in the robot)")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print the result as JSON")] = False,
    quiet: Annotated[bool, typer.Option(help="no progress bar")] = False,
) -> None:
    """Sweep joints 3-5 at constant speeds with nobody in the robot, fit ā + b̄|q̇| + c̄q̇² to
    τ_j − τ_s per joint and write OUT for `exoapp run --friction OUT`."""
    from exoapp.control.friction_calibration import CalibrationOptions, SweepSettings, calibrate_friction

    try:
        sweep = SweepSettings(segment_s=duration_per_sweep, stroke_deg=stroke)
        sp = _speeds(speeds)
        if sp:
            sweep = dataclasses.replace(sweep, speeds_deg_s=sp)
        opts = CalibrationOptions(
            out=out,
            backend=backend,
            seed=seed,
            sessions_dir=sessions,
            sweep=sweep,
            config=config,
            scenario=scenario,
        )
        with session_bars(quiet or as_json) as bar:
            fit = calibrate_friction(opts, None if bar is None else lambda t, T: bar("friction sweep", t, T))
        check = sim_check(fit) if backend == "sim" else None
    except ExoappError as e:
        fail(e)
        return
    if as_json:
        d: dict[str, Any] = {"file": str(out), **fit.to_toml()}
        if check is not None:
            d["sim_check_relative_rms"] = check
        typer.echo(json.dumps(d, indent=2))
        return
    typer.echo(report(fit, check))
    typer.echo(f"wrote {out}; use it with `exoapp run --friction {out}`")


def sim_check(fit: FrictionFit) -> list[float] | None:
    """rms(fit − true)/rms(true) per joint over 0 < |q̇| ≤ 60 deg/s, the true friction read from the
    sweep session's own config.toml. A report for the simulator only: the fit never sees it."""
    from exoapp.control.friction_calibration import relative_rms_against
    from exoapp.sessions.readers import read_config

    try:
        fr = read_config(Path(fit.session))["sim"]["friction"]
        a, b, c, d = (fr[k] for k in ("a_Nm", "b_Nm", "c_s_rad", "d_Nms_rad"))
    except (KeyError, TypeError):
        return None
    return relative_rms_against(fit.joints, a, b, c, d)


def report(fit: FrictionFit, check: list[float] | None) -> str:
    """The fit for people: ζ̂ per joint next to Table 8, residual, samples, speed range, notes."""
    from exoapp.control.friction_calibration import TABLE8_ZETA

    head = (
        f"{'joint':<6}{'abar':>8}{'bbar':>9}{'cbar':>8}   {'Table 8':<24}{'resid N·m':>10}"
        f"{'samples':>9}  {'deg/s':<8}"
    )
    lines = [f"friction fit from {fit.session}", head + ("  fit vs sim truth" if check else "")]
    for k, j in enumerate(fit.joints):
        t8 = "(" + ", ".join(f"{x:.3f}" for x in TABLE8_ZETA[k]) + ")"
        speeds = f"{math.degrees(j.v_min_rad_s):.0f}-{math.degrees(j.v_max_rad_s):.0f}"
        row = (
            f"{j.joint:<6}{j.abar:>8.3f}{j.bbar:>9.3f}{j.cbar:>8.3f}   {t8:<24}"
            f"{j.residual_rms_Nm:>10.3f}{j.samples:>9d}  {speeds:<8}"
        )
        if check:
            row += f"  {100 * check[k]:.1f} % RMS"
        lines.append(row)
    if check:
        lines.append("(fit vs sim truth: rms(fit - true)/rms(true) over 0-60 deg/s; the fit never reads it)")
    lines += [f"note: {n}" for n in fit.notes]
    return "\n".join(lines)
