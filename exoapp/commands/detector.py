"""``exoapp train detector-data``, ``exoapp train detector``, ``exoapp train vae`` and
``exoapp eval detector`` (issue 7).

Thin over :mod:`exoapp.detect.data`, :mod:`exoapp.detect.training` and :mod:`exoapp.detect.evaluate`.
Both training commands also run under PyTorch's launcher (gloo on CPUs, nccl on GPUs):

    torchrun --nproc-per-node 2 --no-python exoapp train detector --data DIR --out FILE
"""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from exoapp.commands import fail
from exoapp.commands.evaluate import eval_app
from exoapp.commands.train import train_app
from exoapp.errors import ExoappError

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
DEFAULT_EVAL = [SCENARIOS / f"{n}.toml" for n in ("tremor", "excessive", "deviation")]


def _command_line() -> str:
    return "exoapp " + " ".join(shlex.quote(a) for a in sys.argv[1:])


@train_app.command("detector-data")
def detector_data(
    out: Annotated[Path, typer.Option(help="folder for the sessions, their scenarios and manifest.json")],
    seed: Annotated[int, typer.Option(help="seed of the plan (motions, body masses) and the sessions")] = 0,
    duration: Annotated[float, typer.Option(help="seconds per session")] = 40.0,
    ueadl: Annotated[int, typer.Option(help="UE-ADL training-participant sessions")] = 14,
    synthetic: Annotated[int, typer.Option(help="synthetic-task training sessions")] = 14,
    val: Annotated[int, typer.Option(help="validation sessions (half UE-ADL validation participant)")] = 4,
    track: Annotated[
        int, typer.Option(help="event-free guided sessions (track mode), healthy and mild; 1 in 6 validation")
    ] = 18,
) -> None:
    """Generate the detector's training data: healthy transparent-mode sessions in simulation."""
    from exoapp.detect.data import generate, plan_sessions

    try:
        n = len(
            plan_sessions(
                seed=seed, duration_s=duration, n_ueadl=ueadl, n_synthetic=synthetic, n_val=val, n_track=track
            )
        )
        with typer.progressbar(length=n, label="detector sessions", file=sys.stderr) as bar:
            done = [0]

            def progress(i: int, total: int, name: str) -> None:
                bar.update(i - done[0])
                done[0] = i

            manifest = generate(
                out,
                seed=seed,
                duration_s=duration,
                n_ueadl=ueadl,
                n_synthetic=synthetic,
                n_val=val,
                n_track=track,
                progress=progress,
            )
    except ExoappError as e:
        fail(e)
        return
    typer.echo(f"wrote {manifest}")


def _train(kind: str, data: Path, out: Path, seed: int, epochs: int | None, batch_size: int | None,
           lr: float | None, threads: int, sample_rate: float, extra: dict[str, Any]) -> None:  # fmt: skip
    import torch

    from exoapp.detect.training import train_detector

    torch.set_num_threads(threads)
    try:
        card = train_detector(
            kind,
            data,
            out,
            seed=seed,
            epochs=epochs,
            batch_size=batch_size,
            lr=lr,
            sample_rate_hz=sample_rate,
            extra=extra,
            command=_command_line(),
        )
    except ExoappError as e:
        fail(e)
        return
    if card is not None:
        c = card["metrics"]["calibration"]
        typer.echo(
            f"wrote {out} (val loss {card['metrics']['val_loss']:.4f}, gain {c['gain']:.3g}, "
            f"healthy p99 s = {c['score_p99']:.3f})"
        )


DataArg = Annotated[Path, typer.Option(help="data folder from `exoapp train detector-data` (or sessions)")]
SeedOpt = Annotated[int, typer.Option(help="training seed (recorded in the model card)")]
EpochsOpt = Annotated[int | None, typer.Option(help="epochs (default: 20 diffusion, 30 VAE)")]
BatchOpt = Annotated[int | None, typer.Option(help="batch size (default 128)")]
LrOpt = Annotated[float | None, typer.Option(help="learning rate (default 2e-3)")]
ThreadsOpt = Annotated[int, typer.Option(help="torch threads per process")]
RateOpt = Annotated[float, typer.Option(help="window sample rate (Hz); detector.sample_rate_hz must match")]


@train_app.command("detector")
def train_detector_cmd(
    data: DataArg,
    out: Annotated[Path, typer.Option(help="weights file")] = Path("weights/detector.safetensors"),
    seed: SeedOpt = 0,
    epochs: EpochsOpt = None,
    batch_size: BatchOpt = None,
    lr: LrOpt = None,
    threads: ThreadsOpt = 1,
    sample_rate: RateOpt = 200.0,
    beta_end: Annotated[float, typer.Option(help="last β of the linear schedule")] = 0.02,
    n_noise: Annotated[int, typer.Option(help="noise draws averaged per score")] = 4,
    ddim_steps: Annotated[int, typer.Option(help="DDIM steps the score is calibrated for")] = 3,
) -> None:
    """Train the diffusion anomaly detector (eqs. 24-26) on healthy sessions."""
    extra = {"schedule": "linear", "beta_end": beta_end, "n_noise": n_noise, "ddim_steps": ddim_steps}
    _train("diffusion", data, out, seed, epochs, batch_size, lr, threads, sample_rate, extra)


@train_app.command("vae")
def train_vae_cmd(
    data: DataArg,
    out: Annotated[Path, typer.Option(help="weights file")] = Path("weights/vae.safetensors"),
    seed: SeedOpt = 0,
    epochs: EpochsOpt = None,
    batch_size: BatchOpt = None,
    lr: LrOpt = None,
    threads: ThreadsOpt = 1,
    sample_rate: RateOpt = 200.0,
) -> None:
    """Train the VAE baseline (Zhang et al. 2023 style) on the same sessions."""
    _train("vae", data, out, seed, epochs, batch_size, lr, threads, sample_rate, {})


def _write_cards(result: dict[str, Any], weights: dict[str, Path | None]) -> None:
    """Put the eval's AUCs and recoveries into each model's card (the weights are rewritten as is)."""
    from exoapp.detect.live import DEFAULT_WEIGHTS
    from exoapp.learn.weights import load_card, load_weights, save_weights

    for model, kind in (("diffusion", "detector"), ("vae", "vae")):
        path = weights.get(model) or DEFAULT_WEIGHTS[model]
        tensors, arch = load_weights(path, kind=kind)
        card = load_card(path) or {}
        card.pop("weights", None)
        card.pop("arch", None)
        per = {
            name: {"auc": sc[model]["auc"], "recovery_max_s": sc[model]["recovery_max_s"]}
            for name, sc in result["scenarios"].items()
            if model in sc
        }
        card.setdefault("metrics", {})["eval"] = {
            "command": _command_line(),
            "seed": result["seed"],
            "mode": result["mode"],
            "ddim_steps": result["ddim_steps"],
            "scenarios": per,
        }
        if model == "diffusion" and "impedance" in result:
            imp = result["impedance"]
            card["metrics"]["eval"]["impedance"] = {
                k: imp[k] for k in ("w_drops", "tau_e_reduction", "lower_interaction_torque")
            }
        save_weights(path, tensors, arch=arch, card=card)


@eval_app.command("detector")
def eval_detector(
    scenario: Annotated[
        list[Path] | None,
        typer.Option(help="scenario TOML (repeatable; default: tremor, excessive, deviation)"),
    ] = None,
    seed: Annotated[int, typer.Option(help="random seed, same for every run")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="print the result as JSON")] = False,
    mode: Annotated[
        str,
        typer.Option(
            help="paper (each scenario as in the paper's experiment: excessive movement transparent, "
            "the others track), track (the robot guides) or transparent"
        ),
    ] = "paper",
    models: Annotated[str, typer.Option(help="comma-separated: diffusion,vae")] = "diffusion,vae",
    detector_weights: Annotated[Path | None, typer.Option(help="diffusion weights")] = None,
    vae_weights: Annotated[Path | None, typer.Option(help="VAE weights")] = None,
    ddim_steps: Annotated[
        int, typer.Option(help="DDIM steps of the diffusion detector (0: the weights')")
    ] = 0,
    sessions: Annotated[Path, typer.Option(help="folder for the sessions")] = Path("sessions/eval-detector"),
    impedance: Annotated[
        bool, typer.Option(help="also run the Figure 15 check (conflict.toml, track)")
    ] = True,
    write_card: Annotated[bool, typer.Option(help="record the AUCs in the models' cards")] = False,
) -> None:
    """ROC AUC of the live scores against label_anomaly per scenario for both detectors, the time
    back to the normal level after each event, and Figure 15 (w(s) against constant impedance)."""
    from exoapp.detect.evaluate import CONFLICT_SCENARIO, evaluate

    try:
        if mode not in ("paper", "track", "transparent"):
            raise ExoappError(f"--mode {mode!r}: expected paper, track or transparent")
        names = tuple(m.strip() for m in models.split(",") if m.strip())
        for m in names:
            if m not in ("diffusion", "vae"):
                raise ExoappError(f"--models: unknown model {m!r}", hint="diffusion, vae")
        weights = {"diffusion": detector_weights, "vae": vae_weights}
        result = evaluate(
            list(scenario) if scenario else DEFAULT_EVAL,
            seed=seed,
            models=names,
            weights=weights,
            mode=mode,
            ddim_steps=ddim_steps,
            sessions_dir=sessions,
            impedance=CONFLICT_SCENARIO if impedance else None,
            progress=None if as_json else (lambda msg: typer.echo(f"running {msg}", err=True)),
        )
        if write_card:
            _write_cards(result, weights)
    except ExoappError as e:
        fail(e)
        return
    if as_json:
        typer.echo(json.dumps(result, indent=2))
        return
    typer.echo("scenario      mode         model       AUC    recovery (s)   normal level   stopped by")
    for name, sc in result["scenarios"].items():
        for m in names:
            r = sc[m]
            typer.echo(
                f"{name:<13} {sc['mode']:<12} {m:<10} {r['auc']:6.3f}   {r['recovery_max_s']:8.2f}      "
                f"{r['normal_level']:8.3f}      {r['stopped_by']}"
            )
    if "impedance" in result:
        imp = result["impedance"]
        v, c = imp["variable"], imp["constant"]
        typer.echo(
            f"Figure 15 ({Path(imp['scenario']).name}, track): w during events mean {v['w_event_mean']:.2f} "
            f"min {v['w_event_min']:.2f} (normal {v['w_normal_mean']:.2f}); |tau_e| RMS during events "
            f"{v['tau_e_rms_event_Nm']:.2f} N·m with w(s), {c['tau_e_rms_event_Nm']:.2f} N·m constant "
            f"({100 * imp['tau_e_reduction']:.0f} % lower)"
        )
