"""Intention-prediction accuracy: Tables 5 and 6 of the paper, and the honesty of the std.

For windows with predicted means m (n, N_p, 5), stds σ and true futures q (rad):

- FDE: mean over windows of the Euclidean error at the last step N_p in the (joint 2, joint 4)
  plane, the paper's plane of largest motion; ADE: the same averaged over the N_p steps;
- MAE: mean |m - q| over windows, steps and all five joints;
- RMSE: per joint the root-mean-square error over windows and steps, averaged over the five joints;
- coverage: per horizon step, the fraction of (window, joint) values with |m - q| ≤ 2σ.

All in degrees. :func:`evaluate` runs the three methods on the same windows: the validation
participants of a UE-ADL-format folder (the split recorded in the diffusion weights' model card),
every window of a file that is not splittable, or a synthetic task (``task``, Table 6).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from exoapp.errors import ExoappError
from exoapp.predict.base import DEFAULT_RATE_HZ
from exoapp.predict.windows import TASKS, Windows, load_windows, split_of, split_windows, synthetic_windows

METHODS = ("diffusion", "forward_integration", "cnn_lstm")
PAPER_TABLE5 = {  # FDE, ADE, MAE, RMSE (deg), validation set
    "forward_integration": (0.171, 0.102, 0.055, 0.066),
    "cnn_lstm": (0.165, 0.099, 0.056, 0.067),
    "diffusion": (0.096, 0.061, 0.033, 0.040),
}
_FI, _CNN, _OURS = "forward_integration", "cnn_lstm", "diffusion"
PAPER_TABLE6 = {
    "free": {_FI: (0.209, 0.125, 0.076, 0.090), _CNN: (0.163, 0.098, 0.060, 0.073),
             _OURS: (0.111, 0.071, 0.042, 0.052)},
    "sinusoidal": {_FI: (0.731, 0.379, 0.243, 0.297), _CNN: (0.739, 0.387, 0.248, 0.302),
                   _OURS: (0.616, 0.331, 0.212, 0.258)},
    "circular": {_FI: (0.078, 0.037, 0.024, 0.029), _CNN: (0.101, 0.054, 0.031, 0.038),
                 _OURS: (0.066, 0.029, 0.018, 0.024)},
    "lemniscate": {_FI: (0.111, 0.049, 0.032, 0.041), _CNN: (0.095, 0.045, 0.028, 0.036),
                   _OURS: (0.086, 0.035, 0.022, 0.029)},
}  # fmt: skip
METRICS = ("fde_deg", "ade_deg", "mae_deg", "rmse_deg")


def metrics(mean: np.ndarray, std: np.ndarray, future: np.ndarray) -> dict[str, Any]:
    """FDE, ADE (joints 2 and 4), MAE, RMSE (all joints), deg, and the ±2σ coverage per step."""
    if len(future) == 0:
        raise ExoappError("no windows to evaluate", hint="the data is shorter than one window")
    e = np.degrees(mean - future)
    plane = np.hypot(e[..., 1], e[..., 3])  # (n, H)
    cover = np.abs(mean - future) <= 2.0 * std
    return {
        "fde_deg": float(plane[:, -1].mean()),
        "ade_deg": float(plane.mean()),
        "mae_deg": float(np.abs(e).mean()),
        "rmse_deg": float(np.sqrt((e**2).mean(axis=(0, 1))).mean()),
        "n_windows": len(future),
        "coverage_2sigma": [round(float(c), 4) for c in cover.mean(axis=(0, 2))],
    }


@dataclass(frozen=True)
class EvalOptions:
    data: Path | None = None  # folder of UE-ADL CSVs, .npz or session (default: the UE-ADL dataset)
    task: str | None = None  # a synthetic task instead of data
    split: str = "auto"  # auto | validation | test | train | all
    weights: Path | None = None  # diffusion weights (default: weights/predictor.safetensors)
    cnn_lstm_weights: Path | None = None  # default: weights/cnn_lstm.safetensors
    samples: int = 32
    ddim_steps: int | None = None
    seed: int = 0
    stride: int = 1  # every stride-th window (1: all)
    rate_hz: float | None = None  # default: the weights' rate


def select_windows(opts: EvalOptions, rate_hz: float, split_seed: int) -> tuple[Windows, dict[str, Any]]:
    """The windows to evaluate and a description of where they came from."""
    if opts.task is not None:
        if opts.task not in TASKS:
            raise ExoappError(f"--task {opts.task!r}: unknown", hint=f"one of: {', '.join(TASKS)}")
        w = synthetic_windows(opts.task, rate_hz=rate_hz)
        info: dict[str, Any] = {"data": f"synthetic:{opts.task}", "split": "all"}
    else:
        from exoapp.data.ueadl import dataset_root

        data = opts.data if opts.data is not None else dataset_root()
        all_w = load_windows(data, rate_hz=rate_hz)
        split_name = opts.split
        if split_name == "auto":
            split_name = "validation" if len(all_w.groups) >= 3 else "all"
        if split_name == "all":
            w, info = all_w, {"data": str(data), "split": "all", "groups": list(all_w.groups)}
        elif split_name in ("train", "test", "validation"):
            sp = split_of(all_w, seed=split_seed)
            w = split_windows(all_w, sp)[split_name]
            info = {"data": str(data), "split": split_name, "groups": list(getattr(sp, split_name))}
        else:
            raise ExoappError(f"--split {opts.split!r}: unknown", hint="auto, validation, test, train or all")
    if opts.stride > 1:
        w = w.subset(np.arange(0, len(w), opts.stride))
        info["stride"] = opts.stride
    return w, info


def evaluate(opts: EvalOptions) -> dict[str, Any]:
    """Metrics of the three predictors on the same windows, keyed by method (plus ``"windows"``)."""
    import torch

    from exoapp.predict.cnn_lstm import CnnLstmPredictor
    from exoapp.predict.cnn_lstm import default_weights_path as cnn_default
    from exoapp.predict.diffusion import IntentionPredictor
    from exoapp.predict.diffusion import default_weights_path as diff_default
    from exoapp.predict.forward import ForwardIntegration

    torch.set_num_threads(max(1, min(torch.get_num_threads(), 2)))
    diff = IntentionPredictor.load(
        opts.weights or diff_default(), samples=opts.samples, ddim_steps=opts.ddim_steps, seed=opts.seed
    )
    cnn = CnnLstmPredictor.load(opts.cnn_lstm_weights or cnn_default())
    rate = opts.rate_hz or diff.rate_hz
    if abs(rate - diff.rate_hz) > 1e-9 or abs(rate - cnn.rate_hz) > 1e-9:
        raise ExoappError(
            f"the weights are for {diff.rate_hz:g} Hz (diffusion) and {cnn.rate_hz:g} Hz (CNN-LSTM), "
            f"not {rate:g} Hz",
            hint="retrain with --rate-hz or evaluate at the weights' rate",
        )
    split_seed = int((diff.card or {}).get("split_seed", 0))
    w, info = select_windows(opts, rate, split_seed)
    fi = ForwardIntegration(rate_hz=rate, n_past=diff.n_past, horizon=diff.horizon)
    out: dict[str, Any] = {}
    m, s = diff.predict_many(w.past)
    out["diffusion"] = metrics(m, s, w.future)
    out["diffusion"].update(samples=diff.samples, ddim_steps=diff.ddim_steps, seed=opts.seed)
    m, s = fi.predict_many(w.past)
    out["forward_integration"] = metrics(m, s, w.future)
    m, s = cnn.predict_many(w.past)
    out["cnn_lstm"] = metrics(m, s, w.future)
    info["rate_hz"] = rate
    info["n_windows"] = len(w)
    out["windows"] = info
    return out


def table(result: dict[str, Any]) -> str:
    """The result as a table for people, with the paper's figures beside it where they exist."""
    info = result.get("windows", {})
    task = (
        str(info.get("data", "")).removeprefix("synthetic:")
        if str(info.get("data", "")).startswith("synthetic:")
        else None
    )
    paper = (
        PAPER_TABLE6.get(task, {}) if task else (PAPER_TABLE5 if info.get("split") == "validation" else {})
    )
    head = f"{'method':<21}{'FDE°':>8}{'ADE°':>8}{'MAE°':>8}{'RMSE°':>8}   2-sigma coverage, steps 1..N_p"
    lines = [
        f"{info.get('data')} ({info.get('split')}, {info.get('n_windows')} windows "
        f"at {info.get('rate_hz')} Hz)",
        head,
    ]
    for name in METHODS:
        r = result[name]
        cov = " ".join(f"{100 * c:3.0f}" for c in r["coverage_2sigma"])
        lines.append(f"{name:<21}" + "".join(f"{r[k]:8.4f}" for k in METRICS) + f"   {cov} %")
    base = result["forward_integration"]
    d = result["diffusion"]
    lines.append(
        "diffusion lower than forward integration by: "
        + ", ".join(f"{k[:-4].upper()} {100 * (1 - d[k] / base[k]):.1f} %" for k in METRICS)
    )
    if paper:
        lines.append("paper (Table 6)" if task else "paper (Table 5, validation)")
        for name in METHODS:
            lines.append(f"  {name:<19}" + "".join(f"{x:8.3f}" for x in paper[name]))
    return "\n".join(lines)


__all__ = ["DEFAULT_RATE_HZ", "EvalOptions", "evaluate", "metrics", "table"]
