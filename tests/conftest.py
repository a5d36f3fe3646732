"""Fixtures shared by the test modules."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture
def ueadl() -> Path:
    """The UE-ADL dataset folder; skips the test where it is absent (a clone without ../shared)."""
    from exoapp.data.ueadl import dataset_root
    from exoapp.errors import DataError

    try:
        return dataset_root()
    except DataError as e:
        pytest.skip(f"UE-ADL dataset absent: {e}")
