"""``exoapp bench``'s figure for the intention predictor: one prediction, 32 samples, one thread."""

from __future__ import annotations

from typing import Any

N_PREDICTIONS = 1000  # one prediction takes milliseconds: 1000 keep the bench short


def cost(n: int = N_PREDICTIONS) -> dict[str, Any]:
    """p50/p99 (µs) of :meth:`IntentionPredictor.predict` on the shipped weights (a note if absent)."""
    from exoapp.predict.diffusion import bench_predict

    return bench_predict(n=n)
