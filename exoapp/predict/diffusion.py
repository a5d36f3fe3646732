"""The diffusion intention predictor of active mirroring: a conditional DDPM, eqs. (12)-(19).

Forward process (12) with T = 100 steps and Nichol & Dhariwal's cosine schedule
(ᾱ_t = cos²((t/T + s)/(1 + s) · π/2) / cos²(s/(1 + s) · π/2), s = 0.008; β_t = 1 - ᾱ_t/ᾱ_{t-1},
clipped to 0.999):

    p_t = √ᾱ_t · p_0 + √(1 - ᾱ_t) · ε,     ε ~ N(0, I)

where p_0 is the N_p x 5 future, taken as its normalised residual from constant velocity
(:mod:`exoapp.predict.features`). The network ε_ψ(p_t, t, c) is trained with the simplified loss
(18), ‖ε - ε_ψ‖², averaged over t ~ U{1..T}.

- **Context encoder** (Trajectron++ style history encoder): a GRU over the N_o = 5 past steps, each
  step the normalised velocity and offset from the newest sample (10 inputs); its last hidden state
  is the context c.
- **Denoiser**: a transformer encoder over the N_p = 7 future steps as tokens. Token j is
  ``W_in p_t[j] + e_pos[j] + MLP(sinusoid(t)) + W_c c``; ``n_layers`` pre-norm layers of width
  ``d_model`` (``n_heads`` heads, feed-forward ``ffn``) and a linear read-out give ε̂ per token.
- **Sampling**: DDIM (Song et al. 2020) with η = 0 on ``ddim_steps`` evenly spaced steps from
  ``ddim_start`` = 95 down to 1, x̂_0 clipped to ±``X0_CLIP`` normalised units. It does not start at
  t = T = 100: the cosine schedule's ᾱ_100 ≈ 2·10⁻⁷, and x̂_0 = (p_t - √(1-ᾱ_t)·ε̂)/√ᾱ_t multiplies
  the network's ε error by 2000 there (measured: 5 steps from t = 100 give a mean error 100 times
  that of 5 steps from t = 95; docs/predictor.md). The initial noise comes in antithetic pairs
  (z, -z), which cancels most of the Monte-Carlo error of the mean at no cost. The context is
  computed once and all ``samples`` trajectories run as one batch; (19) is their mean and
  per-joint standard deviation.
- **Calibration**: σ̂ is multiplied by a per-step-and-joint factor fitted on the *test*
  participants (never the validation ones) so that |error| ≤ 2σ̂ holds for 95 % of their windows
  (:func:`calibrate`), and floored at ``STD_FLOOR_RAD``. docs/predictor.md gives the coverage this
  yields on the validation participants.

:class:`IntentionPredictor` satisfies :class:`exoapp.predict.base.Predictor`. Its noise comes from a
torch.Generator seeded at load, so a sequence of predictions is reproducible.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional

from exoapp.errors import ExoappError
from exoapp.predict import kernels
from exoapp.predict.base import DEFAULT_HORIZON, DEFAULT_N_PAST, DEFAULT_RATE_HZ, N_JOINTS, Vec, check_past
from exoapp.predict.features import from_residual, past_features, residual_target

if TYPE_CHECKING:
    from exoapp.config import PredictorConfig

KIND = "predictor"
X0_CLIP = 12.0  # |x̂_0| bound during DDIM (normalised units; the training residuals stay within ±10)
STD_FLOOR_RAD = 1e-6  # smallest std returned (rad), so that std > 0 always holds
COVERAGE_TARGET = 0.95  # fraction inside ±2σ̂ the calibration aims at on the test participants


@dataclass(frozen=True)
class DiffusionArch:
    """The architecture, stored in the weights file's metadata."""

    kind: str = KIND
    n_past: int = DEFAULT_N_PAST  # N_o + 1 samples of history
    horizon: int = DEFAULT_HORIZON  # N_p future samples
    rate_hz: float = DEFAULT_RATE_HZ  # sample rate of history and prediction (Hz)
    T: int = 100  # diffusion steps (the paper's T)
    gru_hidden: int = 64  # width of the context encoder
    d_model: int = 64  # transformer width
    n_layers: int = 2  # transformer layers
    n_heads: int = 4  # attention heads
    ffn: int = 128  # feed-forward width
    window_scale: bool = False  # amplitude-equivariant normalisation (features.py); measured worse
    default_ddim_steps: int = 5  # DDIM steps used unless the caller asks otherwise
    ddim_start: int = 95  # first DDIM step (≤ T): ᾱ_T ≈ 2e-7 makes x̂_0 = (p_t - √(1-ᾱ)ε̂)/√ᾱ ill-posed at T

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DiffusionArch:
        known = {f for f in cls.__dataclass_fields__}
        return cls(**{k: v for k, v in d.items() if k in known})


def cosine_alpha_bar(T: int, s: float = 0.008) -> torch.Tensor:
    """ᾱ_1..ᾱ_T of the cosine schedule, β clipped to 0.999 (float64)."""
    t = torch.arange(T + 1, dtype=torch.float64) / T
    f = torch.cos((t + s) / (1 + s) * math.pi / 2) ** 2
    ab = f / f[0]
    beta = (1 - ab[1:] / ab[:-1]).clamp(max=0.999)
    return torch.cumprod(1 - beta, 0)


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of the (float) diffusion step, (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    a = t.float()[:, None] * freqs[None]
    return torch.cat([torch.sin(a), torch.cos(a)], dim=-1)


class DiffusionNet(nn.Module):
    """ε_ψ(p_t, t, c(o)): GRU context encoder and transformer denoiser, with the normalisation."""

    v_std: torch.Tensor  # (5,) rad per sample: past velocities
    o_std: torch.Tensor  # (5,) rad: past offsets from the newest sample
    r_std: torch.Tensor  # (H, 5) rad: future residuals from constant velocity
    std_cal: torch.Tensor  # (H, 5): calibration factor of the sample std
    alpha_bar: torch.Tensor  # (T,): ᾱ_1..ᾱ_T

    def __init__(self, arch: DiffusionArch) -> None:
        super().__init__()
        self.arch = arch
        d, H = arch.d_model, arch.horizon
        self.encoder = nn.GRU(2 * N_JOINTS, arch.gru_hidden, batch_first=True)
        self.ctx = nn.Linear(arch.gru_hidden, d)
        self.inp = nn.Linear(N_JOINTS, d)
        self.pos = nn.Parameter(torch.randn(H, d) * 0.02)
        self.temb = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        layer = nn.TransformerEncoderLayer(
            d, arch.n_heads, arch.ffn, dropout=0.0, activation="gelu", batch_first=True, norm_first=True
        )
        self.denoiser = nn.TransformerEncoder(layer, arch.n_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)
        self.out = nn.Linear(d, N_JOINTS)
        # Normalisation and calibration: buffers, so they travel in the weights file.
        self.register_buffer("v_std", torch.ones(N_JOINTS))
        self.register_buffer("o_std", torch.ones(N_JOINTS))
        self.register_buffer("r_std", torch.ones(H, N_JOINTS))
        self.register_buffer("std_cal", torch.ones(H, N_JOINTS))
        self.register_buffer("alpha_bar", cosine_alpha_bar(arch.T).float())

    def encode(self, feats: torch.Tensor) -> torch.Tensor:
        """Context c projected to the token width, (B, n_past - 1, 10) -> (B, d)."""
        _, h = self.encoder(feats)
        return self.ctx(h[-1])

    def denoise(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """ε̂ for noisy residuals ``x`` (B, H, 5) given ``cond`` (B, d) = W_c c + MLP(sinusoid(t))."""
        h = self.inp(x) + self.pos[None] + cond[:, None]
        return self.out(self.norm(self.denoiser(h)))

    def t_cond(self, t: torch.Tensor) -> torch.Tensor:
        return self.temb(timestep_embedding(t, self.arch.d_model))

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
        """Training path: ε̂(x_t, t, c) for a batch; ``t`` in 1..T."""
        return self.denoise(x_t, self.encode(feats) + self.t_cond(t.float()))

    def features(self, past: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return past_features(past, self.v_std, self.o_std, self.arch.window_scale)


def _unwrap(net: nn.Module) -> DiffusionNet:
    inner = getattr(net, "module", net)
    assert isinstance(inner, DiffusionNet)
    return inner


def diffusion_loss(net: nn.Module, batch: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """Loss (18): ‖ε - ε_ψ(√ᾱ_t p_0 + √(1-ᾱ_t) ε, t, c)‖² with t ~ U{1..T}."""
    m = _unwrap(net)
    past, future = batch
    feats, s = m.features(past)
    x0 = residual_target(past, future, m.r_std, s)
    t = torch.randint(1, m.arch.T + 1, (past.shape[0],), device=past.device)
    ab = m.alpha_bar[t - 1][:, None, None]
    eps = torch.randn_like(x0)
    x_t = ab.sqrt() * x0 + (1 - ab).sqrt() * eps
    return (net(x_t, t, feats) - eps).pow(2).mean()


def ddim_timesteps(start: int, steps: int) -> list[int]:
    """``steps`` evenly spaced diffusion steps from ``start`` down to 1."""
    if not 1 <= steps <= start:
        raise ExoappError(f"ddim_steps must be in [1, {start}], got {steps}")
    return sorted({round(x) for x in np.linspace(start, 1, steps)}, reverse=True)


def antithetic_noise(B: int, samples: int, H: int, gen: torch.Generator) -> torch.Tensor:
    """Initial noise (B, samples, H, 5) in antithetic pairs (z, -z): the sample mean of a map that is
    nearly linear in the noise then loses most of its Monte-Carlo error, at no extra cost."""
    half = samples // 2
    z = torch.randn((B, half, H, N_JOINTS), generator=gen)
    parts = [z, -z]
    if samples % 2:
        parts.append(torch.randn((B, 1, H, N_JOINTS), generator=gen))
    return torch.cat(parts, dim=1)


class InferenceDenoiser:
    """:meth:`DiffusionNet.denoise` for sampling, faster on one CPU thread.

    The same operations as the network's ``nn.TransformerEncoder`` (pre-norm, exact GELU, no
    dropout), on the same parameter tensors (references, so in-place updates are seen), with the
    tokens held as columns: the residual stream is (d_model, step, sample), so that every linear
    layer is one ``W @ h`` product and the attention between the 7 steps runs for all samples at
    once in :func:`exoapp.predict.kernels.attention`, the samples being the contiguous, vectorised
    axis. In inference ``nn.MultiheadAttention`` takes PyTorch's fused fast path instead, whose
    softmax over a last dimension of 7 is several times slower than over 8 on this CPU. Measured on
    whole predictions, module against this, with the largest difference of their outputs:
    ``python -c "from exoapp.predict.diffusion import compare_denoisers; compare_denoisers()"``.
    They agree to float32 rounding (tests/test_predictor.py); training keeps the module.
    """

    def __init__(self, net: DiffusionNet) -> None:
        self.net = net
        self.layers: list[tuple[Any, ...]] = []
        for layer in net.denoiser.layers:
            if not (layer.norm_first and layer.activation is functional.gelu and layer.self_attn.batch_first):
                raise ExoappError("InferenceDenoiser needs pre-norm, GELU, batch-first layers")
            a = layer.self_attn
            self.layers.append(
                (
                    (*_np32(layer.norm1.weight, layer.norm1.bias), layer.norm1.eps),
                    (a.in_proj_weight.detach(), a.in_proj_bias.detach()[:, None], a.num_heads),
                    (a.out_proj.weight.detach(), a.out_proj.bias.detach()[:, None]),
                    (*_np32(layer.norm2.weight, layer.norm2.bias), layer.norm2.eps),
                    (layer.linear1.weight.detach(), layer.linear1.bias.detach()[:, None]),
                    (layer.linear2.weight.detach(), layer.linear2.bias.detach()[:, None]),
                )
            )
        self.final_norm = (*_np32(net.norm.weight, net.norm.bias), net.norm.eps)

    def __call__(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        net = self.net
        B, L, J = x.shape
        D, N = net.arch.d_model, B * L
        # Token (step l, sample b) is column l * B + b: h = W_in x + e_pos[l] + cond[b].
        base = net.pos.detach().t()[:, :, None] + cond.t()[:, None, :]
        h = torch.addmm(base.view(D, N), net.inp.weight.detach(), x.permute(2, 1, 0).reshape(J, N))
        h.add_(net.inp.bias.detach()[:, None])
        y = torch.empty(D, N)
        o = torch.empty(D, L, B)
        y_np, o_np = y.numpy(), o.numpy()
        for norm1, (wi, bi, nh), (wo, bo), norm2, (w1, b1), (w2, b2) in self.layers:
            kernels.layer_norm(h.numpy(), *norm1, y_np)
            qkv = torch.addmm(bi, wi, y).view(3 * D, L, B)
            kernels.attention(qkv.numpy(), nh, o_np)
            h.addmm_(wo, o.view(D, N)).add_(bo)  # h is this call's own: the residual adds in place
            kernels.layer_norm(h.numpy(), *norm2, y_np)
            h.addmm_(w2, functional.gelu(torch.addmm(b1, w1, y))).add_(b2)
        kernels.layer_norm(h.numpy(), *self.final_norm, y_np)
        out = torch.addmm(net.out.bias.detach()[:, None], net.out.weight.detach(), y)  # (5, N)
        return out.view(J, L, B).permute(2, 1, 0)


def _np32(*params: torch.Tensor) -> tuple[np.ndarray, ...]:
    """float32 numpy views of parameters (their storage: in-place updates are seen)."""
    return tuple(p.detach().numpy() for p in params)


class InferenceEncoder:
    """:meth:`DiffusionNet.encode` for sampling: the GRU in :func:`exoapp.predict.kernels.gru_last`
    (``nn.GRU`` costs about 0.4 ms on one window), then the same projection. Same weights, read at
    each call; it agrees with the module to float32 rounding (tests/test_predictor.py)."""

    def __init__(self, net: DiffusionNet) -> None:
        gru = net.encoder
        if gru.num_layers != 1 or gru.bidirectional or not gru.batch_first or not gru.bias:
            raise ExoappError("InferenceEncoder needs a one-layer, one-way, batch-first GRU with biases")
        self.net = net

    def __call__(self, feats: torch.Tensor) -> torch.Tensor:
        gru = self.net.encoder
        w = dict(gru.named_parameters())  # weight_ih_l0, weight_hh_l0, bias_ih_l0, bias_hh_l0
        h = torch.empty(feats.shape[0], w["weight_hh_l0"].shape[1])
        kernels.gru_last(
            feats.float().contiguous().numpy(),
            w["weight_ih_l0"].detach().t().contiguous().numpy(),
            w["weight_hh_l0"].detach().t().contiguous().numpy(),
            w["bias_ih_l0"].detach().numpy(),
            w["bias_hh_l0"].detach().numpy(),
            h.numpy(),
        )
        return self.net.ctx(h)


class Sampler:
    """DDIM (η = 0) for one network and one step count, with the time conditioning precomputed."""

    def __init__(self, net: DiffusionNet, ddim_steps: int) -> None:
        self.net = net
        # ε̂(x, cond) and c(o); compare_denoisers() swaps in the module's own to measure the difference.
        self.denoise: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] = InferenceDenoiser(net)
        self.encode: Callable[[torch.Tensor], torch.Tensor] = InferenceEncoder(net)
        self.steps = ddim_timesteps(min(net.arch.ddim_start, net.arch.T), ddim_steps)
        ab = net.alpha_bar
        with torch.inference_mode():
            self.t_cond = [net.t_cond(torch.tensor([float(t)])) for t in self.steps]
        self.ab = [float(ab[t - 1]) for t in self.steps]
        self.ab_prev = [float(ab[t - 1]) for t in self.steps[1:]] + [1.0]

    @torch.inference_mode()
    def sample(self, feats: torch.Tensor, samples: int, gen: torch.Generator) -> torch.Tensor:
        """Normalised residual samples (B, samples, H, 5) for contexts ``feats`` (B, n_past-1, 10)."""
        B, H = feats.shape[0], self.net.arch.horizon
        c = self.encode(feats).repeat_interleave(samples, dim=0)  # (B*S, d)
        x = antithetic_noise(B, samples, H, gen).view(B * samples, H, N_JOINTS)
        x_flat = x.view(-1).numpy()
        for k, tc in enumerate(self.t_cond):
            eps = self.denoise(x, c + tc).contiguous()
            kernels.ddim_update(x_flat, eps.view(-1).numpy(), self.ab[k], self.ab_prev[k], X0_CLIP)
        return x.view(B, samples, H, N_JOINTS)


def predict_batch(
    net: DiffusionNet,
    sampler: Sampler,
    past: np.ndarray,
    samples: int,
    gen: torch.Generator,
    *,
    raw: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std (B, H, 5) rad for histories ``past`` (B, n_past, 5) rad (19). ``raw``: the
    samples' std before calibration."""
    p = torch.as_tensor(np.asarray(past), dtype=torch.float32)
    with torch.inference_mode():
        feats, s = net.features(p)
        x = sampler.sample(feats, samples, gen)
        fut = from_residual(p, x, net.r_std, s)  # (B, S, H, 5)
        mean = fut.mean(dim=1)
        std = fut.std(dim=1, correction=1) if samples > 1 else torch.zeros_like(mean)
        if not raw:
            std = (std * net.std_cal).clamp_min(STD_FLOOR_RAD)
    return mean.double().numpy(), std.double().numpy()


class IntentionPredictor:
    """The diffusion predictor behind the :class:`~exoapp.predict.base.Predictor` interface."""

    name = "diffusion"

    def __init__(
        self, net: DiffusionNet, *, samples: int = 32, ddim_steps: int | None = None, seed: int = 0
    ) -> None:
        if samples < 2:
            raise ExoappError(f"samples must be at least 2 (a std needs two), got {samples}")
        self.net = net.eval()
        self.arch = net.arch
        self.rate_hz = float(net.arch.rate_hz)
        self.n_past = int(net.arch.n_past)
        self.horizon = int(net.arch.horizon)
        self.samples = int(samples)
        self.ddim_steps = int(ddim_steps or net.arch.default_ddim_steps)
        self.sampler = Sampler(net, self.ddim_steps)
        self.seed = int(seed)
        self.gen = torch.Generator().manual_seed(self.seed)
        self.card: dict[str, Any] | None = None
        self.path: Path | None = None

    @classmethod
    def load(
        cls, path: Path | str, *, samples: int = 32, ddim_steps: int | None = None, seed: int = 0
    ) -> IntentionPredictor:
        """Weights from ``exoapp train predictor``; WeightsError when missing, damaged or not ours."""
        from exoapp.learn.weights import arch_errors, check_state, load_card, load_weights

        tensors, arch_d = load_weights(path, kind=KIND)
        with arch_errors(path):
            net = DiffusionNet(DiffusionArch.from_dict(arch_d))
            check_state(net, tensors, path)
            self = cls(net, samples=samples, ddim_steps=ddim_steps, seed=seed)
        self.path = Path(path)
        self.card = load_card(path)
        return self

    @classmethod
    def from_config(cls, cfg: PredictorConfig, root: Path | str | None = None) -> IntentionPredictor:
        """The predictor a ``[predictor]`` config section describes (a relative weights path is taken
        from ``root``, default the repository); sets torch's thread count to ``cfg.threads``."""
        path = Path(cfg.weights)
        if not path.is_absolute():
            path = Path(root if root is not None else Path(__file__).resolve().parents[2]) / path
        torch.set_num_threads(cfg.threads)
        self = cls.load(path, samples=cfg.samples, ddim_steps=cfg.ddim_steps or None, seed=cfg.seed)
        if abs(self.rate_hz - cfg.rate_hz) > 1e-9:
            raise ExoappError(
                f"{path}: the weights are for {self.rate_hz:g} Hz, predictor.rate_hz is {cfg.rate_hz:g}",
                hint="set predictor.rate_hz to the weights' rate or retrain with --rate-hz",
            )
        return self

    def reseed(self, seed: int | None = None) -> None:
        """Restart the noise sequence (at ``seed``, default the one given at load)."""
        self.gen.manual_seed(self.seed if seed is None else int(seed))

    def predict(self, past: Vec) -> tuple[Vec, Vec]:
        a = check_past(past, self.n_past)
        mean, std = predict_batch(self.net, self.sampler, a[None], self.samples, self.gen)
        return mean[0], std[0]

    def predict_many(
        self, past: np.ndarray, *, chunk: int = 256, raw: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`predict` for many histories (n, n_past, 5) at once, in chunks (evaluation)."""
        means, stds = [], []
        for i in range(0, len(past), chunk):
            m, s = predict_batch(self.net, self.sampler, past[i : i + chunk], self.samples, self.gen, raw=raw)
            means.append(m)
            stds.append(s)
        if not means:
            shape = (0, self.horizon, N_JOINTS)
            return np.empty(shape), np.empty(shape)
        return np.concatenate(means), np.concatenate(stds)

    def __repr__(self) -> str:
        arch = asdict(self.arch)
        return f"IntentionPredictor(samples={self.samples}, ddim_steps={self.ddim_steps}, arch={arch})"


# --- training ----------------------------------------------------------------------------------


def fit_normalisation(net: DiffusionNet, past: np.ndarray, future: np.ndarray) -> None:
    """Set the normalisation buffers from the training windows."""
    p = torch.as_tensor(past, dtype=torch.float64)
    f = torch.as_tensor(future, dtype=torch.float64)
    v = p[:, 1:] - p[:, :-1]
    o = p[:, 1:] - p[:, -1:]
    eps = 1e-9
    net.v_std.copy_((v.pow(2).mean(dim=(0, 1)).sqrt() + eps).float())
    net.o_std.copy_((o[:, :-1].pow(2).mean(dim=(0, 1)).sqrt() + eps).float())
    _, s = past_features(p, net.v_std.double(), net.o_std.double(), net.arch.window_scale)
    r = residual_target(p, f, torch.ones_like(net.r_std, dtype=torch.float64), s)
    net.r_std.copy_((r.pow(2).mean(dim=0).sqrt() + eps).float())


def calibrate(
    pred: IntentionPredictor, past: np.ndarray, future: np.ndarray, target: float = COVERAGE_TARGET
) -> np.ndarray:
    """Fit ``std_cal`` (H, 5) so that |error| ≤ 2σ̂ holds for ``target`` of these windows, per step
    and joint; returns it (and stores it in the network). Uses the raw sample std."""
    mean, std = pred.predict_many(past, raw=True)
    z = np.abs(future - mean) / np.maximum(std, STD_FLOOR_RAD)
    cal = np.quantile(z, target, axis=0) / 2.0
    pred.net.std_cal.copy_(torch.as_tensor(cal, dtype=torch.float32))
    return cal


def bench_predict(
    n: int = 300, path: Path | str | None = None, samples: int = 32, ddim_steps: int | None = None
) -> dict[str, Any]:
    """p50/p99 latency (µs) of one :meth:`IntentionPredictor.predict` on one CPU thread."""
    from exoapp.learn.weights import WeightsError

    path = Path(path) if path is not None else default_weights_path()
    try:
        pred = IntentionPredictor.load(path, samples=samples, ddim_steps=ddim_steps)
    except WeightsError as e:
        return {"p50_us": None, "p99_us": None, "samples": samples, "note": f"no predictor weights: {e}"}
    return {**latency(pred, n), "samples": pred.samples, "ddim_steps": pred.ddim_steps, "threads": 1}


@contextmanager
def one_thread() -> Iterator[None]:
    """torch on one CPU thread (how the predictor runs in a session), restored afterwards."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def bench_histories(n: int, n_past: int) -> np.ndarray:
    """``n`` reproducible random-walk histories (n, n_past, 5) rad around a mid-range pose."""
    rng = np.random.default_rng(0)
    base = np.radians([-10.0, 30.0, 0.0, 45.0, 0.0])
    return base + np.cumsum(rng.normal(0, 0.003, (n, n_past, N_JOINTS)), axis=1)


def latency(pred: IntentionPredictor, n: int) -> dict[str, float]:
    """p50/p99 (µs) of ``n`` single predictions on one torch thread (20 warm-up calls first)."""
    with one_thread():
        pasts = bench_histories(n + 20, pred.n_past)
        dt = np.empty(n)
        cpu = np.empty(n)
        for i in range(20):
            pred.predict(pasts[i])
        for i in range(n):
            t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
            pred.predict(pasts[20 + i])
            dt[i] = (time.perf_counter_ns() - t0) / 1e3
            cpu[i] = (time.thread_time_ns() - c0) / 1e3
    return {
        "p50_us": round(float(np.percentile(dt, 50)), 1),
        "p99_us": round(float(np.percentile(dt, 99)), 1),
        # The thread's own CPU time: where the wall-clock p99 is far above it, the tail was the
        # machine taking the CPU away (or stalling), not the model's arithmetic.
        "cpu_p99_us": round(float(np.percentile(cpu, 99)), 1),
    }


def latency_sweep(
    sizes: tuple[tuple[int, int], ...] = ((32, 1), (32, 2), (64, 1), (64, 2), (96, 2)),
    steps: tuple[int, ...] = (3, 5, 8),
    n: int = 300,
    samples: int = 32,
) -> list[dict[str, Any]]:
    """Latency of one prediction per (d_model, n_layers) and DDIM step count, on one thread, for
    the architecture alone (random weights: the cost does not depend on their values). Prints a
    table: ``python -c "from exoapp.predict.diffusion import latency_sweep; latency_sweep()"``."""
    rows = []
    for d, layers in sizes:
        torch.manual_seed(0)
        net = DiffusionNet(DiffusionArch(d_model=d, n_layers=layers, ffn=2 * d))
        for k in steps:
            r: dict[str, Any] = {"d_model": d, "n_layers": layers, "ddim_steps": k, "samples": samples}
            r.update(latency(IntentionPredictor(net, samples=samples, ddim_steps=k), n))
            rows.append(r)
            print(
                f"d_model {d:3d}  layers {layers}  ddim_steps {k:2d}  "
                f"p50 {r['p50_us']:8.1f} µs  p99 {r['p99_us']:8.1f} µs"
            )
    return rows


def compare_denoisers(path: Path | str | None = None, n: int = 40, rounds: int = 8) -> dict[str, Any]:
    """Latency of one prediction (shipped weights, 32 samples, one thread) with the module's
    denoiser and encoder against :class:`InferenceDenoiser` and :class:`InferenceEncoder`, in
    alternating rounds of ``n`` calls so that a drifting host weighs on both alike, and the largest
    difference of their means and stds (rad)."""
    pred = IntentionPredictor.load(path or default_weights_path())
    s = pred.sampler
    variants = {"module": (pred.net.denoise, pred.net.encode), "inference": (s.denoise, s.encode)}
    pasts = bench_histories(n, pred.n_past)
    times: dict[str, list[float]] = {name: [] for name in variants}
    out: dict[str, list[np.ndarray]] = {name: [] for name in variants}
    with one_thread():
        try:
            for r in range(rounds):
                for name, (denoise, encode) in variants.items():
                    s.denoise, s.encode = denoise, encode
                    pred.reseed()
                    for i in range(n):
                        t0 = time.perf_counter_ns()
                        m, sd = pred.predict(pasts[i])
                        times[name].append((time.perf_counter_ns() - t0) / 1e3)
                        if r == 0:
                            out[name].append(np.concatenate([m, sd]))
        finally:
            s.denoise, s.encode = variants["inference"]
    diff = max(float(np.abs(a - b).max()) for a, b in zip(out["module"], out["inference"], strict=True))
    res: dict[str, Any] = {"max_abs_diff_rad": diff}
    for name, v in times.items():
        p50, p99 = (round(float(np.percentile(v, k)), 1) for k in (50, 99))
        res[name] = {"p50_us": p50, "p99_us": p99}
        print(f"{name:9s}  p50 {res[name]['p50_us']:8.1f} µs  p99 {res[name]['p99_us']:8.1f} µs")
    print(f"largest difference of mean and std: {diff:.2e} rad")
    return res


def default_weights_path() -> Path:
    """``weights/predictor.safetensors`` of the repository (the shipped weights)."""
    return Path(__file__).resolve().parents[2] / "weights" / "predictor.safetensors"
