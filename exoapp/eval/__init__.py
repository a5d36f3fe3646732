"""Evaluations that repeat the paper's experiments on any backend (``exoapp eval``)."""
