"""``exoapp eval passive`` (Figures 19-20) and ``exoapp patients`` (patient profiles, docs/passive.md)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from exoapp.commands import fail, session_bars
from exoapp.commands.evaluate import eval_app
from exoapp.errors import ExoappError


def _f(x: Any, spec: str = ".3f") -> str:
    return "n/a" if x is None else format(x, spec)


@eval_app.command("passive")
def passive_cmd(
    as_json: Annotated[bool, typer.Option("--json", help="print the result as JSON")] = False,
    seed: Annotated[int, typer.Option(help="random seed, the same for both sessions")] = 0,
    restarts: Annotated[int | None, typer.Option(help="restarts (default passive.restarts)")] = None,
    max_iterations: Annotated[
        int | None, typer.Option(help="largest iterations of a restart (default passive.max_iterations)")
    ] = None,
    n_explore: Annotated[int | None, typer.Option(help="N_s (default passive.n_explore)")] = None,
    score: Annotated[
        str, typer.Option(help="anomaly score: proxy (stand-in), auto (the live detector if enabled), none")
    ] = "proxy",
    config: Annotated[
        Path | None, typer.Option(help="config TOML for every session (docs/config.md), e.g. the detector's")
    ] = None,
    fit: Annotated[
        str,
        typer.Option(help="what each cost is attached to: desired (q_d), reference (q_r), measured (q)"),
    ] = "desired",
    sessions: Annotated[
        Path | None, typer.Option(help="keep the two sessions in this folder (default: a temporary one)")
    ] = None,
    quiet: Annotated[bool, typer.Option(help="no progress bar")] = False,
) -> None:
    """Individualize the raise-arm assistance for a simulated severely impaired patient with and
    without online refinement (same seed); print iterations, spread and Figure 20's metrics."""
    from exoapp.eval.passive import run

    if score not in ("proxy", "auto", "none"):
        fail(ExoappError(f"--score {score!r}: expected proxy, auto or none"))
    if fit not in ("desired", "reference", "measured"):
        fail(ExoappError(f"--fit {fit!r}: expected desired, reference or measured"))
    try:
        with session_bars(quiet or as_json) as bar:
            res = run(
                seed=seed,
                restarts=restarts,
                max_iterations=max_iterations,
                n_explore=n_explore,
                score=score,
                fit=fit,
                config=config,
                sessions_dir=sessions,
                progress=(lambda t, total: bar("passive (2 sessions)", t, total)) if bar else None,
            )
    except ExoappError as e:
        fail(e)
        return
    if as_json:
        typer.echo(json.dumps(res, indent=2))
        return
    w, wo = res["with_refinement"], res["without_refinement"]
    typer.echo(f"passive following, seed {seed}, score {score}, fit {fit}, scenario {res['scenario']}")
    typer.echo(f"{'':28}{'with refinement':>18}{'without':>12}{'paper (with/without)':>24}")
    it_w, it_wo = _f(w["iterations"], "d"), _f(wo["iterations"], "d")
    typer.echo(f"{'iterations (kept restart)':28}{it_w:>18}{it_wo:>12}{'55 / 67':>24}")
    tot_w, tot_wo = _f(w.get("total_iterations"), "d"), _f(wo.get("total_iterations"), "d")
    typer.echo(f"{'iterations (all restarts)':28}{tot_w:>18}{tot_wo:>12}{'':>24}")
    typer.echo(
        f"{'final spread (deg)':28}{_f(w['spread_deg']):>18}{_f(wo['spread_deg']):>12}{'narrower with':>24}"
    )
    for k, label in (
        ("rmse_deg", "normalized RMSE"),
        ("score", "normalized score"),
        ("cost", "normalized cost"),
    ):
        a = (w["normalized"] or {}).get(k)
        b = (wo["normalized"] or {}).get(k)
        typer.echo(f"{label:28}{_f(a):>18}{_f(b):>12}{'< 1, lowest with':>24}")
    for k, v in res["checks"].items():
        typer.echo(f"  {'ok  ' if v else 'FAIL'} {k}")


@eval_app.command("score-lever")
def score_lever_cmd(
    as_json: Annotated[bool, typer.Option("--json", help="print the result as JSON")] = False,
    seed: Annotated[int, typer.Option(help="random seed, the same for every session")] = 0,
    n_lifts: Annotated[int, typer.Option(help="refined exploration lifts per session")] = 14,
    s_weight: Annotated[
        list[float] | None,
        typer.Option(help="refinement.s_weight of one session (repeat; default 1, 0.1, 0.01, 0)"),
    ] = None,
    sessions: Annotated[
        Path | None, typer.Option(help="keep the sessions in this folder (default: a temporary one)")
    ] = None,
) -> None:
    """Can the refinement's s-term lower the diffusion detector's score in passive following?
    Sessions at several w_s, the score's gradient as a lever, the interaction torque's response to
    the plan (exoapp/eval/score_lever.py)."""
    from exoapp.eval.score_lever import S_WEIGHTS, run

    if n_lifts < 1:
        fail(ExoappError(f"--n-lifts {n_lifts}: at least 1"))
    try:
        res = run(
            seed=seed,
            n_lifts=n_lifts,
            s_weights=tuple(s_weight) if s_weight else S_WEIGHTS,
            sessions_dir=sessions,
            progress=None if as_json else typer.echo,
        )
    except ExoappError as e:
        fail(e)
        return
    if as_json:
        typer.echo(json.dumps(res, indent=2))
        return
    typer.echo(f"passive following, {res['scenario']}, seed {seed}, the diffusion detector's score")
    head = f"{'w_s':>6}  {'mean lift score':>15}  {'anomalous':>9}  {'largest plan - reference (deg)':>30}"
    typer.echo(head)
    for r in res["sweep"]:
        typer.echo(
            f"{r['s_weight']:6g}  {_f(r['mean_lift_score']):>15}  "
            f"{r['anomalous_lifts']:>4} of {len(r['lift_scores']):<2}"
            f"  {max(r['lift_plan_max_deg'], default=0.0):30.2f}"
        )
    for k in ("normal", "anomalous"):
        v = res["lever"][k]
        if v is None:
            continue
        typer.echo(
            f"lever, {v['windows']} {k} windows: median s {v['score_median']:.3f}, "
            f"|ds/dtau_e| median {v['grad_norm_median']:.3f} /N·m"
        )
        for step in (x for x in v if x.startswith("eps_")):
            c = v[step]
            typer.echo(
                f"  step {step[4:]} N·m along -grad: predicted {c['predicted_change_median']:+.3f}, "
                f"actual {c['actual_change_median']:+.3f} (lowered in {100 * c['lowered_fraction']:.0f} %)"
            )
    for j, v in res["response"].items():
        mdl = res["model_tau_e_per_rad"][j]
        typer.echo(
            f"{j}: tau_e per rad of q_d - q_r: first tap {v['tau_e_first_tap_Nm_per_rad']:.1f}, "
            f"held {v['tau_e_held_Nm_per_rad']:.1f} (eq. 11 holds {mdl['at_high_score']:.0f} to "
            f"{mdl['at_low_score']:.0f}); q follows at {v['q_held_per_rad']:.2f}"
        )


def patients_cmd(
    profiles: Annotated[
        Path | None, typer.Option(help="profiles folder (default passive.profiles_dir)")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print the list as JSON")] = False,
) -> None:
    """List the patient profiles of passive following (docs/passive.md)."""
    from exoapp.config import AppConfig
    from exoapp.promp.profile import list_profiles

    root = profiles or Path(AppConfig().passive.profiles_dir)
    rows = list_profiles(root)
    bad = [r["patient"] for r in rows if "error" in r]
    if as_json:
        typer.echo(json.dumps(rows, indent=2))
    elif not rows:
        typer.echo(f"no patient profiles in {root} (start one: exoapp run --mode passive --patient ID)")
    else:
        head = f"{'patient':16}{'sessions':>9}{'repetitions':>13}  {'phase':10}{'iterations':>11}  updated"
        typer.echo(head)
        for r in rows:
            if "error" in r:
                typer.echo(f"{r['patient']:16}  unreadable: {r['error']}")
                continue
            it = "-" if r["iterations"] is None else str(r["iterations"])
            counts = f"{r['sessions']:>9}{r['repetitions']:>13}"
            typer.echo(f"{r['patient']:16}{counts}  {r['phase']:10}{it:>11}  {r['updated']}")
    if bad:  # listed above (or in the JSON), each with its reason; the exit status tells a script
        msg = f"{len(bad)} of {len(rows)} profiles unreadable: {', '.join(bad)}"
        typer.secho(msg, fg=typer.colors.RED, err=True)
        raise typer.Exit(1)
