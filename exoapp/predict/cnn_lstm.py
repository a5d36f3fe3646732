"""The CNN-LSTM baseline of Table 5, in the style of Kim and Cho (2019).

Kim and Cho estimate a robot's joint behaviour from a window of raw sensor sequences with
1-D convolutions over time followed by an LSTM and a dense read-out. Here, as in their network,
the input is the raw history, the N_o + 1 = 6 past joint angles without hand-made velocity
features, re-referenced to the newest sample and standardised per joint (``relative_input``; with
absolute angles standardised by the training mean and std, the network fitted the training
participants' poses and generalised badly: validation ADE 2.08° against forward integration's
0.33°, docs/predictor.md). Two Conv1d layers
(kernel 3, ``channels`` filters, ReLU) feed an LSTM of ``hidden`` units whose last state a linear
layer maps to the N_p x 5 future *offsets from the newest sample*, standardised per step and joint;
the loss is their mean squared error. It is deterministic; its std (for the
:class:`~exoapp.predict.base.Predictor` interface) is per step and joint, ``std_k,j = q95(|e_k,j|)/2``
of its errors on the *test* participants, so that ±2σ covers 95 % of them there (validation
participants never enter).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from exoapp.predict.base import DEFAULT_HORIZON, DEFAULT_N_PAST, DEFAULT_RATE_HZ, N_JOINTS, Vec, check_past

KIND = "cnn_lstm"
STD_FLOOR_RAD = 1e-6


@dataclass(frozen=True)
class CnnLstmArch:
    kind: str = KIND
    n_past: int = DEFAULT_N_PAST  # samples of history
    horizon: int = DEFAULT_HORIZON  # N_p
    rate_hz: float = DEFAULT_RATE_HZ  # Hz
    channels: int = 32  # Conv1d filters
    hidden: int = 64  # LSTM units
    relative_input: bool = True  # history as offsets from its newest sample (False: absolute angles)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CnnLstmArch:
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})


class CnnLstmNet(nn.Module):
    q_mean: torch.Tensor  # (5,) rad
    q_std: torch.Tensor  # (5,) rad
    d_std: torch.Tensor  # (H, 5) rad: future offsets from the newest sample
    pred_std: torch.Tensor  # (H, 5) rad: the std it reports (calibrated on the test participants)

    def __init__(self, arch: CnnLstmArch) -> None:
        super().__init__()
        self.arch = arch
        c = arch.channels
        self.conv = nn.Sequential(
            nn.Conv1d(N_JOINTS, c, 3, padding=1), nn.ReLU(), nn.Conv1d(c, c, 3, padding=1), nn.ReLU()
        )
        self.lstm = nn.LSTM(c, arch.hidden, batch_first=True)
        self.out = nn.Linear(arch.hidden, arch.horizon * N_JOINTS)
        self.register_buffer("q_mean", torch.zeros(N_JOINTS))
        self.register_buffer("q_std", torch.ones(N_JOINTS))
        self.register_buffer("d_std", torch.ones(arch.horizon, N_JOINTS))
        self.register_buffer("pred_std", torch.ones(arch.horizon, N_JOINTS))

    def forward(self, past: torch.Tensor) -> torch.Tensor:
        """Standardised future offsets (B, H, 5) from raw histories (B, n_past, 5) rad."""
        ref = past[:, -1:] if self.arch.relative_input else self.q_mean
        x = ((past - ref) / self.q_std).transpose(1, 2)  # (B, 5, n_past)
        h = self.conv(x).transpose(1, 2)
        _, (hn, _) = self.lstm(h)
        return self.out(hn[-1]).view(-1, self.arch.horizon, N_JOINTS)

    def predict_mean(self, past: torch.Tensor) -> torch.Tensor:
        return past[:, -1:] + self(past) * self.d_std


def cnn_lstm_loss(net: nn.Module, batch: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    m = getattr(net, "module", net)
    assert isinstance(m, CnnLstmNet)
    past, future = batch
    target = (future - past[:, -1:]) / m.d_std
    return (net(past) - target).pow(2).mean()


def fit_normalisation(net: CnnLstmNet, past: np.ndarray, future: np.ndarray) -> None:
    q = torch.as_tensor(past.reshape(-1, N_JOINTS), dtype=torch.float64)
    net.q_mean.copy_(q.mean(0).float())
    if net.arch.relative_input:
        o = torch.as_tensor(past[:, :-1] - past[:, -1:], dtype=torch.float64).reshape(-1, N_JOINTS)
        net.q_std.copy_((o.pow(2).mean(0).sqrt() + 1e-9).float())
    else:
        net.q_std.copy_((q.std(0) + 1e-9).float())
    d = torch.as_tensor(future - past[:, -1:], dtype=torch.float64)
    net.d_std.copy_((d.pow(2).mean(0).sqrt() + 1e-9).float())


class CnnLstmPredictor:
    """The CNN-LSTM behind the Predictor interface (deterministic mean, per-step std)."""

    name = "cnn_lstm"

    def __init__(self, net: CnnLstmNet) -> None:
        self.net = net.eval()
        self.arch = net.arch
        self.rate_hz = float(net.arch.rate_hz)
        self.n_past = int(net.arch.n_past)
        self.horizon = int(net.arch.horizon)
        self.card: dict[str, Any] | None = None
        self.path: Path | None = None

    @classmethod
    def load(cls, path: Path | str) -> CnnLstmPredictor:
        from exoapp.learn.weights import arch_errors, check_state, load_card, load_weights

        tensors, arch_d = load_weights(path, kind=KIND)
        with arch_errors(path):
            net = CnnLstmNet(CnnLstmArch.from_dict(arch_d))
            check_state(net, tensors, path)
            self = cls(net)
        self.path = Path(path)
        self.card = load_card(path)
        return self

    def predict_many(self, past: np.ndarray, *, chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
        means = []
        with torch.inference_mode():
            for i in range(0, len(past), chunk):
                p = torch.as_tensor(past[i : i + chunk], dtype=torch.float32)
                means.append(self.net.predict_mean(p).double().numpy())
        mean = np.concatenate(means) if means else np.empty((0, self.horizon, N_JOINTS))
        std = np.broadcast_to(self.net.pred_std.double().clamp_min(STD_FLOOR_RAD).numpy(), mean.shape).copy()
        return mean, std

    def predict(self, past: Vec) -> tuple[Vec, Vec]:
        a = check_past(past, self.n_past)
        mean, std = self.predict_many(a[None])
        return mean[0], std[0]

    def calibrate(self, past: np.ndarray, future: np.ndarray, target: float = 0.95) -> np.ndarray:
        """Set the per-step std to q_target(|error|)/2 on these (test) windows; returns it (rad)."""
        mean, _ = self.predict_many(past)
        std = np.quantile(np.abs(future - mean), target, axis=0) / 2.0
        self.net.pred_std.copy_(torch.as_tensor(std, dtype=torch.float32))
        return std

    def __repr__(self) -> str:
        return f"CnnLstmPredictor({asdict(self.arch)})"


def default_weights_path() -> Path:
    return Path(__file__).resolve().parents[2] / "weights" / "cnn_lstm.safetensors"
