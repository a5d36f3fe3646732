"""The simulation backend's own bookkeeping (its physics is checked in test_dynamics.py)."""

from __future__ import annotations

import numpy as np

from exoapp.backends.base import Command
from exoapp.backends.sim.backend import _NOISE_BLOCK, SimBackend
from exoapp.config import AppConfig


def test_sensor_noise_drawn_in_blocks_is_the_per_tick_draw() -> None:
    """The noise rows drawn ahead are the values one draw a tick gives, across block refills."""
    seed = 3
    with SimBackend(AppConfig(), seed=seed) as sim:
        sim.enable()
        ref = np.random.default_rng(seed)
        # reset() measured once already: that tick's noise is the first draw.
        expected = [ref.standard_normal(27) * sim._sigma]
        got = [sim._noise_rows[sim._noise_next - 1].copy()]
        cmd = Command()
        for _ in range(2 * _NOISE_BLOCK + 5):
            sim.write(cmd)
            expected.append(ref.standard_normal(27) * sim._sigma)
            got.append(sim._noise_rows[sim._noise_next - 1].copy())
    assert np.array_equal(np.array(got), np.array(expected))
    assert np.unique(np.array(got)[:, 0]).size == len(got)  # every tick its own row
