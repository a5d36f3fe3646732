"""The detector beside the control task: a cheap ``push`` in the tick, scoring in a worker.

**In the tick** (``push(sensors)``, every 1 kHz tick, after ``backend.read()``): the 21 channels are
added into a preallocated accumulator; every ``ticks_per_sample`` ticks (5 at 200 Hz) their mean
becomes the next window sample, written into a ring of 2·L_s rows twice (row h and row h + L_s), so
the newest L_s samples are always the contiguous slice ``ring[h : h + L_s]``. No allocation, no
torch, no lock: a handful of in-place numpy adds (measured by ``exoapp bench``).

**In the worker** (``fn(t)``, an :class:`exoapp.modes.base.Worker` at ``detector.rate_hz``, a thread
in ``--realtime``, inline at its period in ``--fast``): copy the newest window (a sequence counter
guards the copy: if a sample landed during it, copy again), score it with ∂s/∂τ_e, and publish
``score`` and ``grad_tau_e`` by swapping references. The control loop reads ``score`` into
``ref.anomaly_score`` after the mode's step, so w(s), eq. (40), follows it; a mode reads
``ctx.detector.grad_tau_e`` for the refinement's s-state (eq. 11). Until the first window is full
(L_s / sample rate: 0.5 s at 200 Hz) the score is 0 (Algorithm 2, line 5: no score before the
queue is full).

**Failures never pass silently.** A score or gradient that is NaN or infinite (a sensor fault that
put NaN into the window, a broken model) raises :class:`DetectorError` in the worker *before* it is
published, so w(s) keeps the last finite value and the loop's worker-failure path
(``ControlLoop._worker_failed``) makes a safe stop with the reason in summary.json; an exception
from the model takes the same path.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from exoapp.detect.windows import L_S, N_C, ticks_per_sample
from exoapp.errors import ExoappError
from exoapp.modes.base import Worker

DEFAULT_WEIGHTS = {"diffusion": Path("weights/detector.safetensors"), "vae": Path("weights/vae.safetensors")}
MODELS = tuple(DEFAULT_WEIGHTS)


class DetectorError(ExoappError):
    """The anomaly detector failed or produced a score that cannot be used."""


class SampleAverager:
    """The tick side of live scoring: sums this tick's 21 channels (q, q̇, θ, θ̇, τ_e) in place;
    every ``k`` ticks ``add`` returns True and ``sample`` holds their mean until the next ``add``."""

    def __init__(self, k: int) -> None:
        self.k = k
        self._inv_k = 1.0 / k
        self.sample = np.zeros(N_C)
        a = self.sample
        self._views = (a[0:5], a[5:10], a[10:13], a[13:16], a[16:21])
        self._n = 0

    def add(self, s: Any) -> bool:
        vq, vqd, vth, vthd, vte = self._views
        if self._n == 0:
            self.sample.fill(0.0)  # the previous mean has been used
        np.add(vq, s.q, out=vq)
        np.add(vqd, s.qd, out=vqd)
        np.add(vth, s.theta, out=vth)
        np.add(vthd, s.thetad, out=vthd)
        np.add(vte, s.tau_e, out=vte)
        self._n += 1
        if self._n < self.k:
            return False
        self.sample *= self._inv_k
        self._n = 0
        return True


class LiveDetector:
    """Ring of window samples filled by ``push``; ``fn`` scores and publishes ``score``/``grad_tau_e``."""

    def __init__(self, scorer: Any, *, loop_rate_hz: float, rate_hz: float, with_grad: bool = True) -> None:
        self.scorer = scorer
        self.k = ticks_per_sample(loop_rate_hz, scorer.sample_rate_hz)
        self.with_grad = with_grad
        self._avg = SampleAverager(self.k)
        self._ring = np.zeros((2 * L_S, N_C))
        self._count = 0  # samples written so far (the sequence counter)
        self._window = np.empty((L_S, N_C))  # the worker's copy
        self.score = 0.0  # latest s (published by reference swap)
        self.grad_tau_e: NDArray[np.float64] = np.zeros(5)  # latest ∂s/∂τ_e, 1/(N·m)
        self.scored = 0  # windows scored
        self.worker = Worker("detector", 1.0 / rate_hz, self.fn)

    # ---------------------------------------------------------------- tick side
    def push(self, s: Any) -> None:
        """Add this tick's sensors (q, q̇, θ, θ̇, τ_e) to the current sample; cheap, no allocation."""
        if self._avg.add(s):
            h = self._count % L_S
            self._ring[h] = self._avg.sample
            self._ring[h + L_S] = self._avg.sample
            self._count += 1  # last: the worker's copy checks it

    # ---------------------------------------------------------------- worker side
    @property
    def full(self) -> bool:
        return self._count >= L_S

    def window(self) -> NDArray[np.float64] | None:
        """A consistent copy of the newest L_s samples (oldest first), or None before the ring is full."""
        for _ in range(4):
            c = self._count
            if c < L_S:
                return None
            h = c % L_S
            np.copyto(self._window, self._ring[h : h + L_S])
            if self._count == c:
                return self._window
        raise DetectorError("could not copy a consistent window (the tick kept writing)")

    def fn(self, t: float) -> None:
        """Score the newest window and publish it (the worker's body)."""
        w = self.window()
        if w is None:
            return
        if self.with_grad:
            s, g = self.scorer.score_and_grad(w)
        else:
            s, g = self.scorer.score(w), self.grad_tau_e
        if not math.isfinite(s) or not np.all(np.isfinite(g)):
            bad = "non-finite sensor values in the window" if not np.all(np.isfinite(w)) else "the model"
            raise DetectorError(
                f"anomaly score {s} at t = {t:.3f} s (from {bad})",
                hint="w(s) kept its last finite value; check the sensors and the detector weights",
            )
        self.grad_tau_e = g  # reference swaps: the tick never sees half an update
        self.score = s
        self.scored += 1


def load_scorer(
    model: str,
    path: Path | str | None = None,
    *,
    ddim_steps: int = 0,
    fixed_noise: bool = True,
    threads: int | None = 1,
) -> Any:
    """The detector ``model`` ("diffusion" | "vae") from ``path`` (default: the shipped weights)."""
    from exoapp.errors import ConfigError

    if model not in MODELS:
        raise ConfigError(
            "detector.model", f"{model!r}: unknown detector", hint=f"known: {', '.join(MODELS)}"
        )
    p = Path(path) if path else DEFAULT_WEIGHTS[model]
    if model == "diffusion":
        from exoapp.detect.diffusion import AnomalyDetector

        return AnomalyDetector.load(p, ddim_steps=ddim_steps, fixed_noise=fixed_noise, threads=threads)
    from exoapp.detect.vae import VaeDetector

    return VaeDetector.load(p, threads=threads)


def trained_modes(weights: Path | str | None) -> frozenset[str] | None:
    """The modes of the sessions a detector was trained on, from the model card beside its
    weights (session folders are named ``<date>-<time>-<mode>``); None when there is no card or
    it lists no sessions. A score outside these modes is outside what the detector has seen: a
    normal active-mirroring session scores as anomalous throughout (docs/mirroring.md)."""
    import json

    from exoapp.learn.weights import card_paths

    if weights is None:
        return None
    try:
        card = json.loads(card_paths(weights)[0].read_text())
    except (OSError, ValueError):
        return None
    sessions = card.get("sessions") if isinstance(card, dict) else None
    names = [e.get("session", "") for e in sessions or [] if isinstance(e, dict)]
    modes = frozenset(parts[2] for n in names if len(parts := str(n).split("-", 2)) == 3)
    return modes or None


def from_config(cfg: Any) -> LiveDetector:
    """The LiveDetector of an AppConfig's ``detector`` section (raises before a session is written)."""
    d = cfg.detector
    scorer = load_scorer(
        d.model, d.weights or None, ddim_steps=d.ddim_steps, fixed_noise=d.fixed_noise, threads=d.threads
    )
    if d.sample_rate_hz > 0 and abs(scorer.sample_rate_hz - d.sample_rate_hz) > 1e-9:
        from exoapp.errors import ConfigError

        raise ConfigError(
            "detector.sample_rate_hz",
            f"{d.sample_rate_hz} Hz, but {scorer.path} was trained at {scorer.sample_rate_hz} Hz",
            hint="use the weights' sample rate or retrain",
        )
    return LiveDetector(scorer, loop_rate_hz=cfg.loop.rate_hz, rate_hz=d.rate_hz)
