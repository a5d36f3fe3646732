"""``exoapp train predictor``, ``exoapp train cnn-lstm`` and ``exoapp eval predictor`` (issue 6).

Thin over :mod:`exoapp.predict.training` and :mod:`exoapp.eval.predictor`. Both training commands
also run under PyTorch's launcher, one process per CPU (gloo) or GPU (nccl):

    torchrun --nproc-per-node 2 --no-python exoapp train predictor --data PATH --out FILE
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from exoapp.commands import fail
from exoapp.commands.evaluate import eval_app
from exoapp.commands.train import train_app
from exoapp.errors import ExoappError

DataOpt = Annotated[
    Path | None,
    typer.Option(
        help="folder of UE-ADL-format CSVs (recursive), an .npz (t, q) or recorded session folder(s); "
        "default: the UE-ADL dataset"
    ),
]


def _train(which: str, data: Path | None, out: Path, seed: int, split_seed: int, epochs: int, batch_size: int,
           lr: float, rate_hz: float, threads: int, arch: dict[str, Any]) -> None:  # fmt: skip
    from exoapp.data.ueadl import dataset_root
    from exoapp.predict.training import TrainOptions, train_cnn_lstm, train_diffusion

    try:
        opts = TrainOptions(
            data=data if data is not None else dataset_root(),
            out=out,
            seed=seed,
            split_seed=split_seed,
            epochs=epochs,
            batch_size=batch_size,
            lr=lr,
            rate_hz=rate_hz,
            threads=threads,
            arch=arch,
        )
        card = (train_diffusion if which == "diffusion" else train_cnn_lstm)(opts)
    except ExoappError as e:
        fail(e)
        return
    if card is None:  # not rank 0
        return
    v = card["metrics"]["validation"]
    typer.echo(f"wrote {out} (+ model card {out.with_suffix('').name}.card.json/.md)")
    cover = " ".join(f"{100 * c:.0f}" for c in v["coverage_2sigma"])
    typer.echo(
        f"validation ({', '.join(card['split']['validation'])}, {v['n_windows']} windows): "
        f"FDE {v['fde_deg']:.4f}°  ADE {v['ade_deg']:.4f}°  MAE {v['mae_deg']:.4f}°  "
        f"RMSE {v['rmse_deg']:.4f}°  2-sigma coverage {cover} %"
    )


# The options both training commands share (the diffusion predictor and its CNN-LSTM baseline).
SplitSeedOpt = Annotated[int, typer.Option(help="seed of the 8:2:1 participant split")]
EpochsOpt = Annotated[int, typer.Option(min=1)]
BatchOpt = Annotated[int, typer.Option(min=1, help="windows per step and process")]
LrOpt = Annotated[float, typer.Option(min=0.0, help="AdamW learning rate (cosine decay)")]
RateOpt = Annotated[float, typer.Option(min=1.0, help="predictor rate (Hz); data is resampled")]
ThreadsOpt = Annotated[int, typer.Option(min=1, help="torch CPU threads per process")]


@train_app.command("predictor")
def train_predictor(
    data: DataOpt = None,
    out: Annotated[Path, typer.Option(help="weights file to write")] = Path("weights/predictor.safetensors"),
    seed: Annotated[int, typer.Option(help="seed of initialisation, shuffling and diffusion noise")] = 0,
    split_seed: SplitSeedOpt = 0,
    epochs: EpochsOpt = 40,
    batch_size: BatchOpt = 512,
    lr: LrOpt = 2e-3,
    rate_hz: RateOpt = 100.0,
    threads: ThreadsOpt = 1,
    d_model: Annotated[
        int, typer.Option(min=8, help="transformer width (32: the shipped network, docs/predictor.md)")
    ] = 32,
    layers: Annotated[int, typer.Option(min=1, help="transformer layers")] = 2,
    gru_hidden: Annotated[int, typer.Option(min=4, help="context encoder (GRU) width")] = 64,
    ddim_steps: Annotated[
        int, typer.Option(min=1, max=100, help="default DDIM steps stored with the model")
    ] = 5,
    window_scale: Annotated[
        bool, typer.Option(help="amplitude-equivariant normalisation per window (measured worse; off)")
    ] = False,
) -> None:
    """Train the diffusion intention predictor (T = 100, GRU context, transformer denoiser) and write
    safetensors weights with a model card beside them."""
    arch = {"d_model": d_model, "n_layers": layers, "gru_hidden": gru_hidden, "ffn": 2 * d_model,
            "default_ddim_steps": ddim_steps, "window_scale": window_scale}  # fmt: skip
    _train("diffusion", data, out, seed, split_seed, epochs, batch_size, lr, rate_hz, threads, arch)


@train_app.command("cnn-lstm")
def train_cnn_lstm_cmd(
    data: DataOpt = None,
    out: Annotated[Path, typer.Option(help="weights file to write")] = Path("weights/cnn_lstm.safetensors"),
    seed: Annotated[int, typer.Option(help="seed of initialisation and shuffling")] = 0,
    split_seed: SplitSeedOpt = 0,
    epochs: EpochsOpt = 40,
    batch_size: BatchOpt = 512,
    lr: LrOpt = 2e-3,
    rate_hz: RateOpt = 100.0,
    threads: ThreadsOpt = 1,
    channels: Annotated[int, typer.Option(min=1, help="Conv1d filters")] = 32,
    hidden: Annotated[int, typer.Option(min=1, help="LSTM units")] = 64,
    relative_input: Annotated[
        bool, typer.Option(help="history relative to its newest sample (--no-relative-input: raw angles)")
    ] = True,
) -> None:
    """Train the CNN-LSTM baseline (Kim and Cho 2019 style) on the same windows and split."""
    arch = {"channels": channels, "hidden": hidden, "relative_input": relative_input}
    _train("cnn_lstm", data, out, seed, split_seed, epochs, batch_size, lr, rate_hz, threads, arch)


@eval_app.command("predictor")
def eval_predictor(
    data: DataOpt = None,
    task: Annotated[
        str | None,
        typer.Option(help="a synthetic task not seen in training: free, sinusoidal, circular, lemniscate"),
    ] = None,
    split: Annotated[
        str,
        typer.Option(
            help="auto (validation participants when splittable, else all), validation, test, train, all"
        ),
    ] = "auto",
    as_json: Annotated[bool, typer.Option("--json", help="print JSON keyed by method")] = False,
    weights: Annotated[Path | None, typer.Option(help="diffusion weights")] = None,
    cnn_lstm: Annotated[Path | None, typer.Option(help="CNN-LSTM weights")] = None,
    samples: Annotated[int, typer.Option(min=2, help="diffusion samples per prediction")] = 32,
    ddim_steps: Annotated[
        int | None, typer.Option(min=1, max=100, help="DDIM steps (default: the model's)")
    ] = None,
    seed: Annotated[int, typer.Option(help="seed of the diffusion noise")] = 0,
    stride: Annotated[int, typer.Option(min=1, help="evaluate every stride-th window")] = 1,
    latency: Annotated[
        bool, typer.Option(help="also time one diffusion prediction on one thread (p50/p99, 1000 calls)")
    ] = False,
) -> None:
    """FDE/ADE (joints 2 and 4), MAE/RMSE (all joints) and ±2σ coverage of the diffusion predictor,
    forward integration and the CNN-LSTM on the same windows (Tables 5 and 6)."""
    from exoapp.eval.predictor import EvalOptions, evaluate, table

    try:
        result = evaluate(
            EvalOptions(data=data, task=task, split=split, weights=weights, cnn_lstm_weights=cnn_lstm,
                        samples=samples, ddim_steps=ddim_steps, seed=seed, stride=stride)
        )  # fmt: skip
        if latency:
            from exoapp.predict.diffusion import bench_predict

            result["diffusion"]["latency"] = bench_predict(1000, weights, samples, ddim_steps)
    except ExoappError as e:
        fail(e)
        return
    if as_json:
        typer.echo(json.dumps(result, indent=2))
        return
    typer.echo(table(result))
    if latency:
        lat = result["diffusion"]["latency"]
        typer.echo(
            f"diffusion latency, 1 thread, {lat['samples']} samples, {lat.get('ddim_steps')} DDIM steps: "
            f"p50 {lat['p50_us']} µs, p99 {lat['p99_us']} µs"
        )
