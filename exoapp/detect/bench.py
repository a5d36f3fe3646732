"""Cost of the detector for ``exoapp bench``: one score on the shipped weights, one torch thread."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from exoapp.detect.live import DEFAULT_WEIGHTS


def score_cost(n: int = 300, path: Path | None = None, ddim_steps: int = 0) -> dict[str, Any]:
    """p50/p99 (µs) of ``AnomalyDetector.score`` and ``score_and_grad`` on realistic windows, and of
    ``LiveDetector.push`` (the per-tick part); a note instead when the weights are missing."""
    import torch

    from exoapp.backends.base import Sensors
    from exoapp.detect.diffusion import AnomalyDetector
    from exoapp.detect.live import LiveDetector
    from exoapp.detect.windows import L_S, N_C
    from exoapp.errors import ExoappError

    path = path or DEFAULT_WEIGHTS["diffusion"]
    old = torch.get_num_threads()
    try:
        det = AnomalyDetector.load(path, ddim_steps=ddim_steps, fixed_noise=True, threads=1)
    except ExoappError as e:
        return {"p50_us": None, "p99_us": None, "ddim_steps": ddim_steps, "threads": 1, "note": str(e)}
    try:
        rng = np.random.default_rng(0)
        mean, std = det._mean.numpy(), det._std.numpy()
        windows = mean + std * rng.normal(0.0, 1.0, (16, L_S, N_C))

        def pct(fn: Any, k: int) -> dict[str, float]:
            for i in range(10):
                fn(windows[i % 16])
            t = np.empty(k)
            for i in range(k):
                t0 = time.perf_counter()
                fn(windows[i % 16])
                t[i] = time.perf_counter() - t0
            return {"p50_us": float(np.percentile(t, 50) * 1e6), "p99_us": float(np.percentile(t, 99) * 1e6)}

        score = pct(det.score, n)
        grad = pct(det.score_and_grad, max(50, n // 3))
        live = LiveDetector(det, loop_rate_hz=1000.0, rate_hz=20.0)
        s = Sensors()
        t = np.empty(20000)
        for i in range(len(t)):
            t0 = time.perf_counter()
            live.push(s)
            t[i] = time.perf_counter() - t0
        return {
            **score,
            "ddim_steps": det.ddim_steps,
            "n_noise": det.model.n_noise,
            "threads": 1,
            "score_and_grad": grad,
            "push": {
                "p50_us": float(np.percentile(t, 50) * 1e6),
                "p99_us": float(np.percentile(t, 99) * 1e6),
            },
            "weights": str(path),
        }
    finally:
        torch.set_num_threads(old)
