"""The diffusion anomaly detector: a DDPM over sensor windows, scored as in Algorithm 2.

Forward process, eq. (24), T^p = 100 steps::

    q(x_t | x_{t−1}) = N(x_t; √(1 − β_t) x_{t−1}, β_t I),   ᾱ_t = Π_{i ≤ t} (1 − β_i)

with a linear schedule β_t from 10⁻⁴ to ``beta_end`` = 0.02 (the weights' ``arch`` names the
schedule; ``cosine``, Nichol & Dhariwal 2021, is the other choice). At ν = 60 this gives
√ᾱ_ν = 0.83 and √(1 − ᾱ_ν) = 0.55. The chain does not reach pure noise at T^p (ᾱ_T = 0.36): the
detector never samples from noise, it only denoises from ν down. The choice (docs/detector.md):
the cosine schedule (√(1 − ᾱ_60) = 0.81) washes out so much of a normal window
that its reconstruction error is nearly that of an anomalous one (the scores of healthy and tremor
windows differed by about 10 %), a gentler linear one (to 0.01, 0.41) keeps a sustained torque offset
(a deviation) through the denoising, so it is scored normal.

Training, eq. (26): L(Ψ) = E_{t, x0, ε} ‖ε − ε_Ψ(x_t, t)‖², t uniform in 1..T^p, on normalised
windows (``exoapp.detect.windows``).

Scoring, Algorithm 2 with a DDIM reverse process (Song et al. 2021, η = 0) instead of the ancestral
one (the issue asks for DDIM at inference, with a configurable number of steps)::

    x̂_ν  = √ᾱ_ν x0 + √(1 − ᾱ_ν) ε_p                                           (line 8)
    for t_k = ν > t_{k+1} > … > 0  (``ddim_steps`` evenly spaced steps):
        ε̂    = ε_Ψ(x̂_{t_k}, t_k)
        x̃0   = (x̂_{t_k} − √(1 − ᾱ_{t_k}) ε̂) / √ᾱ_{t_k}
        x̂_{t_{k+1}} = √ᾱ_{t_{k+1}} x̃0 + √(1 − ᾱ_{t_{k+1}}) ε̂                  (ᾱ_0 = 1)
    s = g · (‖x0 − x̂0‖² / (L_s N_c) − b)                                       (line 13)

The DDIM step is deterministic, so the only randomness is ε_p; with ``fixed_noise`` ε_p is one
tensor drawn once from a seeded generator (stored with the model), so a window always gets the same
score. s is the paper's squared norm per element of the window, calibrated by the offset b and the
gain g stored in the weights: b is the median of the held-out healthy windows' errors and g puts
their 99th percentile at ``CALIBRATED_P99`` = 0.25. So s ≈ 0 for a typical healthy window (s < 0:
more typical than the median), 0.25 at the healthy 99th percentile, where w(s) of eq. (40) with the
paper's λ, χ is still 1.99 (it falls to 1.5 at s = χ₁χ₂ = 0.35 and to 1.0 by s ≈ 0.45). Without the
calibration the scale of s would depend on the model, and the part of the error that every window
has (what the noise at ν destroys for good) would keep w(s) from moving.

∂s/∂τ_e (``score_and_grad``), the ∂f/∂τ_e of the refinement's s-state (eq. 11): the derivative of s
with respect to a common change δ (N·m, 5) of the τ_e channels over the newest ``GRAD_SAMPLES``
samples of the window (50 ms at 200 Hz), i.e. "how would the score move if the person pushed
δ more, now". Computed by autograd through the normalisation and the DDIM steps with ε_p fixed.
Units 1/(N·m).

The network ε_Ψ is a small 1-D convolutional net over time (channels as features): a stride-2 input
convolution (100 → 50 samples), residual blocks with dilations 1, 2, 4, 8 and the diffusion step
added as a learned embedding, a transposed convolution back to 100 samples. About 60 k parameters,
so that ``ddim_steps`` = 10 evaluations fit the 10 ms budget on one CPU thread.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from exoapp.detect.windows import L_S, N_C, TAU_E

T_P = 100  # diffusion steps T^p
NU = 60  # noising depth ν of Algorithm 2
CALIBRATED_P99 = 0.25  # s at the 99th percentile of held-out healthy windows
GRAD_SAMPLES = 10  # newest samples that δτ_e moves in score_and_grad
NOISE_SEED = 1234
KIND = "detector"


def linear_alpha_bar(T: int = T_P, beta_start: float = 1e-4, beta_end: float = 0.02) -> torch.Tensor:
    """ᾱ_0..ᾱ_T (ᾱ_0 = 1) of a linear β schedule (Ho et al. 2020)."""
    out = torch.ones(T + 1, dtype=torch.float64)
    out[1:] = torch.cumprod(1 - torch.linspace(beta_start, beta_end, T, dtype=torch.float64), 0)
    return out


def cosine_alpha_bar(T: int = T_P, s: float = 0.008) -> torch.Tensor:
    """ᾱ_0..ᾱ_T (ᾱ_0 = 1) of the cosine schedule, with β_t clipped at 0.999."""
    t = torch.arange(T + 1, dtype=torch.float64)
    f = torch.cos((t / T + s) / (1 + s) * math.pi / 2) ** 2
    ab = f / f[0]
    beta = (1 - ab[1:] / ab[:-1]).clamp(max=0.999)
    out = torch.ones(T + 1, dtype=torch.float64)
    out[1:] = torch.cumprod(1 - beta, 0)
    return out


def step_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of the diffusion step (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half, dtype=torch.float32) / half)
    a = t.float()[:, None] * freqs[None, :]
    return torch.cat([torch.sin(a), torch.cos(a)], dim=1)


class _Block(nn.Module):
    def __init__(self, width: int, dilation: int) -> None:
        super().__init__()
        self.n1 = nn.GroupNorm(8, width)
        self.c1 = nn.Conv1d(width, width, 3, padding=dilation, dilation=dilation)
        self.n2 = nn.GroupNorm(8, width)
        self.c2 = nn.Conv1d(width, width, 3, padding=1)
        self.emb = nn.Linear(width, width)
        self.act = nn.SiLU()

    def forward(self, x: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        h = self.c1(self.act(self.n1(x)))
        h = h + self.emb(e)[:, :, None]
        h = self.c2(self.act(self.n2(h)))
        return x + h


class EpsNet(nn.Module):
    """ε_Ψ(x_t, t): (B, L_s, N_c), (B,) -> (B, L_s, N_c)."""

    def __init__(
        self, channels: int = N_C, width: int = 32, dilations: tuple[int, ...] = (1, 2, 4, 8)
    ) -> None:
        super().__init__()
        self.width = width
        self.inp = nn.Conv1d(channels, width, 4, stride=2, padding=1)
        self.temb = nn.Sequential(nn.Linear(width, width), nn.SiLU(), nn.Linear(width, width))
        self.blocks = nn.ModuleList(_Block(width, d) for d in dilations)
        self.norm = nn.GroupNorm(8, width)
        self.out = nn.ConvTranspose1d(width, channels, 4, stride=2, padding=1)
        self.act = nn.SiLU()

    def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        e = self.temb(step_embedding(t, self.width))
        h = self.inp(x.transpose(1, 2))
        for b in self.blocks:
            h = b(h, e)
        return self.out(self.act(self.norm(h))).transpose(1, 2)


class DiffusionModel(nn.Module):
    """ε_Ψ with the schedule, the normalisation and the scoring constants as buffers."""

    alpha_bar: torch.Tensor
    norm_mean: torch.Tensor
    norm_std: torch.Tensor
    score_gain: torch.Tensor
    score_offset: torch.Tensor
    noise: torch.Tensor

    def __init__(
        self,
        width: int = 32,
        dilations: tuple[int, ...] = (1, 2, 4, 8),
        schedule: str = "cosine",
        beta_end: float = 0.02,
        n_noise: int = 1,
    ) -> None:
        super().__init__()
        self.eps = EpsNet(N_C, width, dilations)
        ab = cosine_alpha_bar() if schedule == "cosine" else linear_alpha_bar(beta_end=beta_end)
        self.register_buffer("alpha_bar", ab.float())
        self.register_buffer("norm_mean", torch.zeros(N_C))
        self.register_buffer("norm_std", torch.ones(N_C))
        self.register_buffer("score_gain", torch.ones(()))
        self.register_buffer("score_offset", torch.zeros(()))
        g = torch.Generator().manual_seed(NOISE_SEED)
        self.n_noise = n_noise
        self.register_buffer("noise", torch.randn(n_noise, L_S, N_C, generator=g))

    def forward(self, x0: torch.Tensor) -> torch.Tensor:
        """The training loss, eq. (26), on a batch of normalised windows (B, L_s, N_c) (``forward``
        so that DistributedDataParallel sees the call and synchronises the gradients)."""
        b = x0.shape[0]
        t = torch.randint(1, T_P + 1, (b,), device=x0.device)
        ab = self.alpha_bar[t][:, None, None]
        eps = torch.randn_like(x0)
        xt = ab.sqrt() * x0 + (1 - ab).sqrt() * eps
        return torch.mean((eps - self.eps(xt, t)) ** 2)

    def reconstruct(
        self, x0: torch.Tensor, steps: int, noise: torch.Tensor | None, eps_fn: Any = None
    ) -> torch.Tensor:
        """x̂0 of Algorithm 2 with DDIM: noise to ν, ``steps`` deterministic steps back to 0
        (``eps_fn``: a compiled ε_Ψ to use instead of ``self.eps``)."""
        b = x0.shape[0]
        eps_net = eps_fn or self.eps
        eps_p = self.noise[0].expand_as(x0) if noise is None else noise
        ab = self.alpha_bar
        x = ab[NU].sqrt() * x0 + (1 - ab[NU]).sqrt() * eps_p
        ts = np.linspace(NU, 0, steps + 1).round().astype(int)
        for k in range(steps):
            t, tn = int(ts[k]), int(ts[k + 1])
            e = eps_net(x, torch.full((b,), t, dtype=torch.long, device=x0.device))
            x0_hat = (x - (1 - ab[t]).sqrt() * e) / ab[t].sqrt()
            x = ab[tn].sqrt() * x0_hat + (1 - ab[tn]).sqrt() * e if tn > 0 else x0_hat
        return x

    def raw_scores(
        self, x0: torch.Tensor, steps: int, noise: torch.Tensor | None = None, eps_fn: Any = None
    ) -> torch.Tensor:
        """‖x0 − x̂0‖² / (L_s N_c) per window (B,), averaged over the K noise draws, before the
        calibration. Fixed noise: the K stored draws; else ``noise`` (K, L_s, N_c) fresh ones."""
        k = self.n_noise
        eps = self.noise if noise is None else noise
        xk = x0.repeat_interleave(k, dim=0)  # window i's draws at rows i·K .. i·K + K − 1
        ek = eps.repeat(x0.shape[0], 1, 1)
        err = torch.mean((xk - self.reconstruct(xk, steps, ek, eps_fn)) ** 2, dim=(1, 2))
        return err.view(x0.shape[0], k).mean(dim=1)


def build(arch: dict[str, Any]) -> DiffusionModel:
    return DiffusionModel(
        int(arch.get("width", 32)),
        tuple(arch.get("dilations", (1, 2, 4, 8))),
        str(arch.get("schedule", "cosine")),
        float(arch.get("beta_end", 0.02)),
        int(arch.get("n_noise", 1)),
    )


class _ScorerBase:
    """What both detectors share: raw window (L_s × N_c, SI) in, s out; batches for offline use."""

    model: Any
    kind: str = ""

    def __init__(self, model: Any, arch: dict[str, Any], path: Path | None, threads: int | None) -> None:
        self.model = model.eval()
        self.arch = arch
        self.path = path
        self.threads = threads
        if threads is not None:
            torch.set_num_threads(threads)
        self.sample_rate_hz = float(arch.get("sample_rate_hz", 100.0))
        self._mean = model.norm_mean.double()
        self._std = model.norm_std.double()
        self.gain = float(model.score_gain)
        self.offset = float(model.score_offset)

    def _norm(self, w: torch.Tensor) -> torch.Tensor:
        return ((w - self._mean) / self._std).float()

    def _raw(self, x: torch.Tensor) -> torch.Tensor:  # pragma: no cover - subclasses
        raise NotImplementedError

    def _check(self, window: NDArray[np.float64]) -> None:
        if window.shape != (L_S, N_C):
            raise ValueError(f"window of shape {window.shape}, expected ({L_S}, {N_C})")

    def score(self, window: NDArray[np.float64]) -> float:
        """s of one raw window (L_s × N_c, SI units)."""
        self._check(window)
        with torch.inference_mode():
            x = self._norm(torch.from_numpy(np.ascontiguousarray(window, dtype=np.float64)))[None]
            return (float(self._raw(x)[0]) - self.offset) * self.gain

    def score_windows(self, windows: NDArray[np.float64], batch: int = 256) -> NDArray[np.float64]:
        """s of many raw windows (W × L_s × N_c) at once (offline evaluation, calibration)."""
        out = np.empty(len(windows))
        with torch.inference_mode():
            for i in range(0, len(windows), batch):
                x = self._norm(
                    torch.from_numpy(np.ascontiguousarray(windows[i : i + batch], dtype=np.float64))
                )
                out[i : i + len(x)] = (self._raw(x).double().numpy() - self.offset) * self.gain
        return out

    def score_and_grad(self, window: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]]:
        """(s, ∂s/∂δτ_e): δ (N·m, 5) added to the τ_e channels of the newest GRAD_SAMPLES samples."""
        self._check(window)
        w = torch.from_numpy(np.ascontiguousarray(window, dtype=np.float64))
        delta = torch.zeros(5, dtype=torch.float64, requires_grad=True)
        mask = torch.zeros(L_S, N_C, dtype=torch.float64)
        mask[L_S - GRAD_SAMPLES :, TAU_E] = 1.0
        shifted = w + mask * torch.cat([torch.zeros(TAU_E.start, dtype=torch.float64), delta])[None, :]
        with torch.enable_grad():
            s = (self._raw(self._norm(shifted)[None])[0] - self.offset) * self.gain
            (g,) = torch.autograd.grad(s, delta)
        return float(s.detach()), g.numpy().astype(np.float64)


class AnomalyDetector(_ScorerBase):
    """The diffusion detector loaded from its weights; ``score``/``score_and_grad`` on raw windows."""

    kind = "diffusion"

    def __init__(
        self,
        model: DiffusionModel,
        arch: dict[str, Any],
        *,
        path: Path | None = None,
        ddim_steps: int = 10,
        fixed_noise: bool = True,
        threads: int | None = None,
        seed: int = 0,
    ) -> None:
        super().__init__(model, arch, path, threads)
        if not 1 <= ddim_steps <= NU:
            raise ValueError(f"ddim_steps {ddim_steps}: must be in 1..{NU}")
        self.ddim_steps = ddim_steps
        self.fixed_noise = fixed_noise
        self._gen = torch.Generator().manual_seed(seed)
        # A scorer's network is not trained further: its parameters stop requiring a gradient, so
        # that the gradient of score_and_grad is computed for the window alone (the backward pass
        # of every convolution skips its weights).
        model.requires_grad_(False)
        # One window at a time (the live path): ε_Ψ traced (and, without a gradient, frozen), which
        # cuts the per-call overhead of the small convolutions; batches use the eager module.
        # (GroupNorm's shape check is a constant for the fixed window shape the trace is made for.)
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            k = model.n_noise
            ex = (torch.zeros(k, L_S, N_C), torch.full((k,), NU, dtype=torch.long))
            self._eps1_grad = torch.jit.trace(model.eps.eval(), ex, check_trace=False)
            self._eps1 = torch.jit.freeze(torch.jit.trace(model.eps.eval(), ex, check_trace=False))

    @classmethod
    def load(
        cls,
        path: Path | str,
        *,
        ddim_steps: int = 0,
        fixed_noise: bool = True,
        threads: int | None = None,
        seed: int = 0,
    ) -> AnomalyDetector:
        """``ddim_steps`` 0: the number the weights were calibrated with (``arch["ddim_steps"]``)."""
        from exoapp.learn.weights import arch_errors, check_state, load_weights

        tensors, arch = load_weights(path, kind=KIND)
        with arch_errors(path):
            ddim_steps = ddim_steps or int(arch.get("ddim_steps", 10))
            model = build(arch)
            check_state(model, tensors, path)
            return cls(
                model,
                arch,
                path=Path(path),
                ddim_steps=ddim_steps,
                fixed_noise=fixed_noise,
                threads=threads,
                seed=seed,
            )

    def _raw(self, x: torch.Tensor) -> torch.Tensor:
        noise = None if self.fixed_noise else torch.randn(self.model.noise.shape, generator=self._gen)
        if x.shape[0] != 1:
            return self.model.raw_scores(x, self.ddim_steps, noise)
        fast = self._eps1_grad if torch.is_grad_enabled() else self._eps1  # one window: traced at B = K
        return self.model.raw_scores(x, self.ddim_steps, noise, fast)
