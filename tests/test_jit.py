"""exoapp/jit.py: numba's set-up for the tick's argument types is done at import, not in the
session's first tick (docs/runtime.md, "Starting")."""

from __future__ import annotations

import subprocess
import sys

# In a fresh interpreter: numba registers conversions once per process.
FIRST_CALL = """
import numba.core.dispatcher as d
import numpy as np
from exoapp.config import AppConfig
from exoapp.control.impedance import ImpedanceController
from exoapp.robot.dynamics import Dynamics

searched = []
search = d.Dispatcher._search_new_conversions
def spy(self, *args):
    searched.append(self.py_func.__name__)
    return search(self, *args)
d.Dispatcher._search_new_conversions = spy
c = AppConfig()
ctrl = ImpedanceController(c.controller, Dynamics.for_segments(0.3, 0.26), c.sea)
q, z = np.radians([-20.0, 40.0, 5.0, 60.0, 5.0]), np.zeros(5)
ctrl.step(q, z, z[2:], z, q + 0.01, z, z, 0.0)
print(searched)
"""


def test_the_controllers_first_call_finds_its_conversions_registered() -> None:
    out = subprocess.run([sys.executable, "-c", FIRST_CALL], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout
