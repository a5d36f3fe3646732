"""Intention predictors: the healthy arm's next N_p samples as a mean and a per-joint std (eq. 19).

:class:`~exoapp.predict.base.Predictor` is the interface the mirroring mode consumes;
:class:`~exoapp.predict.forward.ForwardIntegration` is the baseline that needs no weights;
:class:`~exoapp.predict.diffusion.IntentionPredictor` is the diffusion model (imported lazily, so
that importing this package does not import torch).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from exoapp.predict.base import Predictor
from exoapp.predict.forward import ForwardIntegration

if TYPE_CHECKING:
    from exoapp.predict.diffusion import IntentionPredictor

__all__ = ["ForwardIntegration", "IntentionPredictor", "Predictor"]


def __getattr__(name: str) -> Any:
    if name == "IntentionPredictor":
        from exoapp.predict.diffusion import IntentionPredictor

        return IntentionPredictor
    raise AttributeError(f"module 'exoapp.predict' has no attribute {name!r}")
