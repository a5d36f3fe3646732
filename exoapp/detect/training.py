"""Training both detectors on the same windows with the shared machinery (``exoapp.learn``).

``train_detector(kind, data_dir, out, ...)`` reads the sessions of a data folder
(:mod:`exoapp.detect.data`), turns each into window samples (200 Hz) and sliding windows (stride
``STRIDE_S`` = 50 ms), fits the normalisation on the training windows, trains with
:func:`exoapp.learn.trainer.fit` (torchrun-able: every rank sees its share, rank 0 writes), then
calibrates the score gain on the validation windows and writes the weights with their model card.

Samples from a session's closing safe stop (``safety_state`` ≥ 2: the arm is being lowered and the
drives released) are not normal interaction and are left out, as the evaluation leaves them out.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from exoapp.detect.windows import (
    CHANNELS,
    L_S,
    N_C,
    fit_normalisation,
    session_ticks,
    sliding,
    ticks_per_sample,
)

STRIDE_S = 0.05  # s between training windows (5 samples at 100 Hz, 10 at 200 Hz)
CALIB_MAX = 3000  # validation windows used for the gain
DEFAULTS: dict[str, dict[str, Any]] = {
    "diffusion": {
        "epochs": 20,
        "batch_size": 128,
        "lr": 2e-3,
        "width": 32,
        "schedule": "linear",
        "beta_end": 0.02,
        "n_noise": 4,
        "ddim_steps": 3,
    },
    "vae": {"epochs": 30, "batch_size": 128, "lr": 2e-3, "width": 32},
}


def usable_samples(session: Path, k: int) -> NDArray[np.float64]:
    """Block-mean samples of a session up to (not including) its closing safe stop."""
    d = session_ticks(session)
    stop = np.flatnonzero(d["safety_state"] >= 2)
    n = int(stop[0]) if len(stop) else len(d["x"])
    n = (n // k) * k
    return d["x"][:n].reshape(-1, k, N_C).mean(axis=1)


def load_windows(
    data_dir: Path, *, sample_rate_hz: float, loop_rate_hz: float = 1000.0, stride: int | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64], list[dict[str, Any]]]:
    """(train windows, validation windows, per-session info) of a data folder (W × L_s × N_c, SI)."""
    from exoapp.detect.data import read_manifest
    from exoapp.errors import DataError

    k = ticks_per_sample(loop_rate_hz, sample_rate_hz)
    stride = stride or max(1, round(STRIDE_S * sample_rate_hz))
    parts: dict[str, list[NDArray[np.float64]]] = {"train": [], "val": []}
    info = []
    for split, session in read_manifest(data_dir):
        w = sliding(usable_samples(session, k), stride)
        parts.setdefault(split, []).append(np.ascontiguousarray(w))
        info.append({"session": session.name, "split": split, "windows": len(w)})
    train = np.concatenate(parts["train"]) if parts["train"] else np.empty((0, L_S, N_C))
    val = np.concatenate(parts["val"]) if parts["val"] else np.empty((0, L_S, N_C))
    if len(train) == 0:
        raise DataError(
            f"{data_dir}: no training windows", hint="generate data with `exoapp train detector-data`"
        )
    if len(val) == 0:  # no validation sessions: hold out every tenth window (documented in the card)
        idx = np.arange(len(train))
        val, train = train[idx % 10 == 0], train[idx % 10 != 0]
    return train, val, info


def train_detector(
    kind: str,
    data_dir: Path,
    out: Path,
    *,
    seed: int = 0,
    epochs: int | None = None,
    batch_size: int | None = None,
    lr: float | None = None,
    width: int | None = None,
    sample_rate_hz: float = 200.0,
    max_windows: int | None = None,
    command: str = "",
    extra: dict[str, Any] | None = None,
) -> dict[str, Any] | None:
    """Train the ``kind`` ("diffusion" | "vae") detector; return its card on rank 0 (None elsewhere)."""
    import torch
    from torch.utils.data import TensorDataset

    from exoapp.learn.distributed import barrier, init_distributed, shutdown, unwrap_model
    from exoapp.learn.trainer import fit
    from exoapp.learn.weights import save_weights

    hp = dict(DEFAULTS[kind]) | (extra or {})
    for key, v in (("epochs", epochs), ("batch_size", batch_size), ("lr", lr), ("width", width)):
        if v is not None:
            hp[key] = v
    info = init_distributed()
    try:
        t0 = time.perf_counter()
        train_w, val_w, sessions = load_windows(Path(data_dir), sample_rate_hz=sample_rate_hz)
        if max_windows is not None and len(train_w) > max_windows:  # tests: a small subset
            pick = np.random.default_rng(seed).choice(len(train_w), max_windows, replace=False)
            train_w = train_w[np.sort(pick)]
        mean, std = fit_normalisation(train_w)
        norm = lambda w: torch.from_numpy(((w - mean) / std).astype(np.float32))  # noqa: E731
        torch.manual_seed(seed)
        if kind == "diffusion":
            from exoapp.detect.diffusion import KIND, NU, T_P
            from exoapp.detect.diffusion import build as build_diffusion

            arch = {
                "kind": KIND,
                "width": int(hp["width"]),
                "dilations": [1, 2, 4, 8],
                "T_p": T_P,
                "nu": NU,
                "schedule": hp.get("schedule", "cosine"),
                "beta_end": float(hp.get("beta_end", 0.02)),
                "n_noise": int(hp.get("n_noise", 1)),
                "ddim_steps": int(hp.get("ddim_steps", 10)),
            }
            model: Any = build_diffusion(arch)
        else:
            from exoapp.detect.vae import KIND, LATENT, VAEModel

            model = VAEModel(int(hp["width"]))
            arch = {"kind": KIND, "width": int(hp["width"]), "latent": LATENT, "beta": 1.0}
        arch |= {"L_s": L_S, "N_c": N_C, "channels": list(CHANNELS), "sample_rate_hz": sample_rate_hz}
        model.norm_mean.copy_(torch.from_numpy(mean).float())
        model.norm_std.copy_(torch.from_numpy(std).float())
        history = fit(
            model,
            lambda net, batch: net(batch[0]),
            TensorDataset(norm(train_w)),
            epochs=int(hp["epochs"]),
            batch_size=int(hp["batch_size"]),
            lr=float(hp["lr"]),
            seed=seed,
            info=info,
            val=TensorDataset(norm(val_w)),
            label=f"training the {kind} detector",
        )
        model = unwrap_model(model).cpu().eval()
        card: dict[str, Any] | None = None
        if info.is_main:
            scorer = _scorer(kind, model, arch)
            cal = calibrate(scorer, model, val_w, seed)
            p50, p99 = cal["raw_p50"], cal["raw_p99"]
            rng = np.random.default_rng(seed)
            calib = (
                val_w if len(val_w) <= CALIB_MAX else val_w[np.sort(rng.choice(len(val_w), CALIB_MAX, False))]
            )
            scorer = _scorer(kind, model, arch)
            s_val = scorer.score_windows(calib)
            card = {
                "command": command or " ".join(sys.argv),
                "seed": seed,
                "data": str(data_dir),
                "split": "by the manifest's split; UE-ADL by participant (split_participants 8:2:1, seed 0)",
                "sessions": sessions,
                "hyperparameters": {**hp, "stride_s": STRIDE_S, "world_size": info.world_size},
                "windows": {
                    "train": len(train_w),
                    "val": len(val_w),
                    "calibration": len(calib),
                },
                "history": history,
                "metrics": {
                    "val_loss": history[-1]["val_loss"],
                    "calibration": {
                        "raw_p50": p50,
                        "raw_p99": p99,
                        "offset": float(model.score_offset),
                        "gain": float(model.score_gain),
                        "score_p50": float(np.percentile(s_val, 50)),
                        "score_p99": float(np.percentile(s_val, 99)),
                        "ddim_steps": getattr(scorer, "ddim_steps", 0),
                    },
                },
                "train_s": time.perf_counter() - t0,
            }
            save_weights(out, model.state_dict(), arch=arch, card=card)
        barrier(info)
        return card
    finally:
        shutdown(info)


def _scorer(kind: str, model: Any, arch: dict[str, Any]) -> Any:
    if kind == "diffusion":
        from exoapp.detect.diffusion import AnomalyDetector

        return AnomalyDetector(model, arch, ddim_steps=int(arch.get("ddim_steps", 10)), fixed_noise=True)
    from exoapp.detect.vae import VaeDetector

    return VaeDetector(model, arch, None, None)


def calibrate(scorer: Any, model: Any, val_w: NDArray[np.float64], seed: int = 0) -> dict[str, Any]:
    """Set the model's score offset (healthy median) and gain (healthy p99 at CALIBRATED_P99)."""
    from exoapp.detect.diffusion import CALIBRATED_P99

    rng = np.random.default_rng(seed)
    calib = val_w if len(val_w) <= CALIB_MAX else val_w[np.sort(rng.choice(len(val_w), CALIB_MAX, False))]
    raw = scorer.score_windows(calib) / scorer.gain + scorer.offset
    p50, p99 = float(np.percentile(raw, 50)), float(np.percentile(raw, 99))
    model.score_offset.fill_(p50)
    model.score_gain.fill_(CALIBRATED_P99 / max(p99 - p50, 1e-12))
    return {"raw_p50": p50, "raw_p99": p99, "windows": len(calib)}


def recalibrate(
    path: Path, data_dir: Path, out: Path, *, n_noise: int, ddim_steps: int = 10, seed: int = 0
) -> dict[str, Any]:
    """A diffusion weights file with ``n_noise`` stored noise draws, re-calibrated for ``ddim_steps``
    on the validation windows of ``data_dir`` (the network is unchanged)."""
    from exoapp.detect.diffusion import KIND, AnomalyDetector, build
    from exoapp.learn.weights import load_card, load_weights, save_weights

    tensors, arch = load_weights(path, kind=KIND)
    arch = {**arch, "n_noise": n_noise, "ddim_steps": ddim_steps}
    model = build(arch)
    tensors = {k: v for k, v in tensors.items() if k != "noise"}
    missing = model.load_state_dict(tensors, strict=False)
    assert set(missing.missing_keys) <= {"noise"}, missing
    _, val_w, _ = load_windows(data_dir, sample_rate_hz=float(arch["sample_rate_hz"]))
    info = calibrate(AnomalyDetector(model, arch, ddim_steps=ddim_steps), model, val_w, seed)
    card = load_card(path) or {}
    card.pop("weights", None)
    card.pop("arch", None)
    card.setdefault("metrics", {})["recalibration"] = {
        **info,
        "n_noise": n_noise,
        "ddim_steps": ddim_steps,
        "from": str(path),
        "command": f"recalibrate({path}, {data_dir}, {out}, n_noise={n_noise}, ddim_steps={ddim_steps})",
    }
    save_weights(out, {k: v for k, v in model.state_dict().items()}, arch=arch, card=card)
    return info
