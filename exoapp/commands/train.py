"""``exoapp train ...``: the sub-app that the model commands register on (predictor, detector)."""

from __future__ import annotations

import typer

train_app = typer.Typer(no_args_is_help=True, help="Train the generative models and their baselines.")
