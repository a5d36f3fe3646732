"""Training pipelines of the learned predictors (``exoapp train predictor`` / ``train cnn-lstm``).

Both do the same, so that the baselines see the same windows:

1. every window of the data (:func:`exoapp.predict.windows.load_windows`), split 8:2:1 by
   participant (never by window) with ``split_seed``;
2. normalisation statistics from the *train* participants only;
3. :func:`exoapp.learn.trainer.fit` on the train windows (one process or several under torchrun),
   the loss on the *test* participants reported per epoch;
4. the std calibration on the *test* participants (never validation);
5. on rank 0: the metrics on the *validation* participants (in full, and on every
   ``CARD_SUBSET_STRIDE``-th window, which the tests recompute), written with the weights and a
   model card holding the data, the split, the hyperparameters, the seed and the exact command.
"""

from __future__ import annotations

import platform
import shlex
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import TensorDataset

from exoapp.predict.windows import Windows, load_windows, split_of, split_windows

CARD_SUBSET_STRIDE = 25  # the card's subset metrics use every 25th validation window
CAL_STRIDE = 2  # the calibration uses every 2nd test window


@dataclass(frozen=True)
class TrainOptions:
    data: Path  # folder of UE-ADL CSVs (recursive), an .npz or session folder(s)
    out: Path  # weights file to write (.safetensors)
    seed: int = 0  # parameter initialisation, shuffling and diffusion noise
    split_seed: int = 0  # the participant split
    epochs: int = 40
    batch_size: int = 512
    lr: float = 2e-3
    weight_decay: float = 0.0
    rate_hz: float = 100.0
    threads: int = 1  # torch CPU threads per process
    arch: dict[str, Any] = field(default_factory=dict)  # architecture overrides


def _dataset(w: Windows) -> TensorDataset:
    return TensorDataset(
        torch.tensor(w.past, dtype=torch.float32), torch.tensor(w.future, dtype=torch.float32)
    )


def _command() -> str:
    return " ".join(shlex.quote(a) for a in [Path(sys.argv[0]).name, *sys.argv[1:]])


def _load_split(opts: TrainOptions) -> tuple[dict[str, Windows], dict[str, Any]]:
    w = load_windows(opts.data, rate_hz=opts.rate_hz)
    sp = split_of(w, seed=opts.split_seed)
    parts = split_windows(w, sp)
    for name, part in parts.items():
        if len(part) == 0:
            from exoapp.errors import DataError

            raise DataError(f"{opts.data}: the {name} split has no windows", hint="add more recordings")
    split = {
        "by": "participant (file group)",
        "ratios": "8:2:1 train:test:validation",
        "seed": opts.split_seed,
        "train": list(sp.train),
        "test": list(sp.test),
        "validation": list(sp.validation),
        "windows": {k: len(v) for k, v in parts.items()},
    }
    return parts, split


def _card(
    opts: TrainOptions, split: dict, history: list[dict], metrics: dict, extra: dict, wall_s: float
) -> dict:
    return {
        "command": _command(),
        "seed": opts.seed,
        "split_seed": opts.split_seed,
        "data": {
            "path": str(opts.data),
            "rate_hz": opts.rate_hz,
            "windows": "6 past + 7 future samples, stride 1",
        },
        "split": split,
        "hyperparameters": {
            "epochs": opts.epochs,
            "batch_size": opts.batch_size,
            "lr": opts.lr,
            "schedule": "cosine",
            "optimizer": "AdamW",
            "weight_decay": opts.weight_decay,
            "grad_clip": 1.0,
            "threads": opts.threads,
        },
        "history": [{k: (round(v, 6) if isinstance(v, float) else v) for k, v in h.items()} for h in history],
        "metrics": metrics,
        "training_wall_s": round(wall_s, 1),
        "torch": torch.__version__,
        "python": platform.python_version(),
        **extra,
    }


def _train(
    opts: TrainOptions,
    *,
    arch_cls: Callable[..., Any],
    net_cls: Callable[[Any], torch.nn.Module],
    loss: Callable[..., torch.Tensor],
    fit_norm: Callable[[Any, np.ndarray, np.ndarray], None],
    label: str,
    evaluate: Callable[[Any, Windows, Windows], tuple[dict[str, Any], str]],
) -> dict[str, Any] | None:
    """Steps 1-5 of the module's docstring, the same for both models. ``evaluate(net, test,
    validation)`` calibrates the trained net on the test windows and returns the card's metrics
    and the model's one-line description; it runs on rank 0 only."""
    from exoapp.learn.distributed import barrier, init_distributed, shutdown, unwrap_model
    from exoapp.learn.trainer import fit
    from exoapp.learn.weights import save_weights

    torch.set_num_threads(opts.threads)
    info = init_distributed()
    try:
        t0 = time.monotonic()
        parts, split = _load_split(opts)
        arch = arch_cls(rate_hz=opts.rate_hz, **opts.arch)
        torch.manual_seed(opts.seed)
        net = net_cls(arch)
        fit_norm(net, parts["train"].past, parts["train"].future)
        test = parts["test"]
        history = fit(
            net,
            loss,
            _dataset(parts["train"]),
            epochs=opts.epochs,
            batch_size=opts.batch_size,
            lr=opts.lr,
            seed=opts.seed,
            info=info,
            val=_dataset(test.subset(np.arange(0, len(test), 8))),
            label=label,
            weight_decay=opts.weight_decay,
            schedule="cosine",
        )
        card = None
        if info.is_main:
            net = unwrap_model(net).cpu().eval()
            metrics, model = evaluate(net, test, parts["validation"])
            extra = {"world_size": info.world_size, "model": model}
            card = _card(opts, split, history, metrics, extra, time.monotonic() - t0)
            save_weights(opts.out, net.state_dict(), arch=asdict(arch), card=card)
        barrier(info)
        return card
    finally:
        shutdown(info)


def train_diffusion(opts: TrainOptions) -> dict[str, Any] | None:
    """Train, calibrate and save the diffusion predictor; returns the card on rank 0, else None."""
    from exoapp.eval.predictor import metrics as eval_metrics
    from exoapp.predict.diffusion import (
        DiffusionArch,
        DiffusionNet,
        IntentionPredictor,
        calibrate,
        diffusion_loss,
        fit_normalisation,
    )

    def evaluate(net: DiffusionNet, test: Windows, val: Windows) -> tuple[dict[str, Any], str]:
        pred = IntentionPredictor(net, samples=32, seed=0)
        cal = test.subset(np.arange(0, len(test), CAL_STRIDE))
        calibrate(pred, cal.past, cal.future)
        pred.reseed()
        m, s = pred.predict_many(val.past)
        full = eval_metrics(m, s, val.future)
        pred.reseed()
        sub = val.subset(np.arange(0, len(val), CARD_SUBSET_STRIDE))
        m, s = pred.predict_many(sub.past)
        metrics = {
            "validation": full,
            f"validation_every_{CARD_SUBSET_STRIDE}th": eval_metrics(m, s, sub.future),
            "eval": {"samples": 32, "ddim_steps": pred.ddim_steps, "seed": 0},
            "calibration": f"std_cal fitted on every {CAL_STRIDE}nd test window for 95 % inside ±2 std",
        }
        return metrics, "conditional DDPM, GRU context + transformer denoiser"

    return _train(
        opts,
        arch_cls=DiffusionArch,
        net_cls=DiffusionNet,
        loss=diffusion_loss,
        fit_norm=fit_normalisation,
        label="training the diffusion predictor",
        evaluate=evaluate,
    )


def train_cnn_lstm(opts: TrainOptions) -> dict[str, Any] | None:
    """Train, calibrate and save the CNN-LSTM baseline; returns the card on rank 0, else None."""
    from exoapp.eval.predictor import metrics as eval_metrics
    from exoapp.predict.cnn_lstm import (
        CnnLstmArch,
        CnnLstmNet,
        CnnLstmPredictor,
        cnn_lstm_loss,
        fit_normalisation,
    )

    def evaluate(net: CnnLstmNet, test: Windows, val: Windows) -> tuple[dict[str, Any], str]:
        pred = CnnLstmPredictor(net)
        cal = test.subset(np.arange(0, len(test), CAL_STRIDE))
        pred.calibrate(cal.past, cal.future)
        m, s = pred.predict_many(val.past)
        full = eval_metrics(m, s, val.future)
        sub = val.subset(np.arange(0, len(val), CARD_SUBSET_STRIDE))
        m, s = pred.predict_many(sub.past)
        metrics = {
            "validation": full,
            f"validation_every_{CARD_SUBSET_STRIDE}th": eval_metrics(m, s, sub.future),
            "calibration": f"pred_std = q95(|error|)/2 on every {CAL_STRIDE}nd test window",
        }
        return metrics, "CNN-LSTM (Kim and Cho 2019 style)"

    return _train(
        opts,
        arch_cls=CnnLstmArch,
        net_cls=CnnLstmNet,
        loss=cnn_lstm_loss,
        fit_norm=fit_normalisation,
        label="training the CNN-LSTM",
        evaluate=evaluate,
    )
