"""Intention predictors: the healthy arm's next N_p samples as a mean and a per-joint std (eq. 19).

:class:`~exoapp.predict.base.Predictor` is the interface the mirroring mode consumes;
:class:`~exoapp.predict.forward.ForwardIntegration` is the baseline that needs no weights.
"""

from exoapp.predict.base import Predictor
from exoapp.predict.forward import ForwardIntegration

__all__ = ["ForwardIntegration", "Predictor"]
