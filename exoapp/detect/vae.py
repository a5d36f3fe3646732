"""The baseline: a variational-autoencoder anomaly detector in the style of Zhang et al. (2023).

The paper compares its diffusion detector against the VAE detector of Zhang et al. (2023) (Table 7,
Figure 13). That detector encodes the sensor window into a low-dimensional Gaussian latent and
scores the reconstruction error of the decoded mean. Here, on exactly the same normalised windows
(``exoapp.detect.windows``) and data as the diffusion model:

    encoder: conv1d 21→32 (stride 2) → conv1d 32→32 (stride 2) → flatten → μ, log σ² ∈ R^16
    decoder: linear 16 → 32×25 → transposed conv 32→32 (×2) → transposed conv 32→21 (×2)
    loss:    ‖x − x̂‖² / (L_s N_c) + β KL(N(μ, σ²) ‖ N(0, I)) / (L_s N_c),  β = 1
    score:   s = g · ‖x − dec(μ(x))‖² / (L_s N_c)

with the same gain calibration as the diffusion detector (held-out healthy p99 at s = 0.25), so
w(s) treats both alike. Scoring is deterministic (the latent's mean), so ``fixed_noise`` has nothing
to fix; ∂s/∂τ_e is defined exactly as for the diffusion detector.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from exoapp.detect.diffusion import _ScorerBase
from exoapp.detect.windows import L_S, N_C

KIND = "vae"
LATENT = 16


class VAEModel(nn.Module):
    def __init__(self, width: int = 32, latent: int = LATENT, beta: float = 1.0) -> None:
        super().__init__()
        self.width, self.latent, self.beta = width, latent, beta
        self.enc = nn.Sequential(
            nn.Conv1d(N_C, width, 4, stride=2, padding=1),
            nn.SiLU(),
            nn.Conv1d(width, width, 4, stride=2, padding=1),
            nn.SiLU(),
            nn.Flatten(),
        )
        n = width * (L_S // 4)
        self.mu = nn.Linear(n, latent)
        self.logvar = nn.Linear(n, latent)
        self.dec_in = nn.Linear(latent, n)
        self.dec = nn.Sequential(
            nn.SiLU(),
            nn.ConvTranspose1d(width, width, 4, stride=2, padding=1),
            nn.SiLU(),
            nn.ConvTranspose1d(width, N_C, 4, stride=2, padding=1),
        )
        self.register_buffer("norm_mean", torch.zeros(N_C))
        self.register_buffer("norm_std", torch.ones(N_C))
        self.register_buffer("score_gain", torch.ones(()))
        self.register_buffer("score_offset", torch.zeros(()))

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.enc(x.transpose(1, 2))
        return self.mu(h), self.logvar(h).clamp(-10.0, 10.0)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        h = self.dec_in(z).view(-1, self.width, L_S // 4)
        return self.dec(h).transpose(1, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The training loss (reconstruction + β KL) of a batch of normalised windows."""
        mu, logvar = self.encode(x)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)
        rec = torch.mean((x - self.decode(z)) ** 2)
        kl = -0.5 * torch.sum(1 + logvar - mu**2 - logvar.exp(), dim=1).mean() / (L_S * N_C)
        return rec + self.beta * kl

    def raw_scores(self, x: torch.Tensor) -> torch.Tensor:
        mu, _ = self.encode(x)
        return torch.mean((x - self.decode(mu)) ** 2, dim=(1, 2))


def build(arch: dict[str, Any]) -> VAEModel:
    return VAEModel(int(arch.get("width", 32)), int(arch.get("latent", LATENT)), float(arch.get("beta", 1.0)))


class VaeDetector(_ScorerBase):
    """The VAE baseline with the diffusion detector's interface (``score``, ``score_and_grad``)."""

    kind = "vae"
    ddim_steps = 0
    fixed_noise = True

    @classmethod
    def load(cls, path: Path | str, *, threads: int | None = None, **_: Any) -> VaeDetector:
        from exoapp.learn.weights import arch_errors, check_state, load_weights

        tensors, arch = load_weights(path, kind=KIND)
        with arch_errors(path):
            model = build(arch)
            check_state(model, tensors, path)
            return cls(model, arch, Path(path), threads)

    def _raw(self, x: torch.Tensor) -> torch.Tensor:
        return self.model.raw_scores(x)
