"""Compiled kernels for the 1 kHz tick.

The tick's arithmetic is on 3- and 5-vectors, where a numpy call costs about a microsecond
whatever it computes, and about twice that inside the session's tick, whose code is cold in the
caches each time. numba compiles the small loops to machine code: one call for what took ten
or twenty numpy calls.

Every kernel is compiled when its module is imported, from an explicit signature, and cached on
disk (``cache=True``: ``__pycache__`` beside the module, or numba's user cache where that is
read-only), so no tick ever waits for the compiler. The kernels keep numpy's semantics where it
matters for the recorded signals:

* ``error_model="numpy"``: a division by zero gives inf or NaN, as numpy's does, instead of
  raising.
* No ``fastmath``: every operation is the IEEE operation numpy does element-wise, in the order
  written, with no fused multiply-add. A kernel that replaces numpy code gives the same signals
  bit for bit; ``exoapp compare`` checks sessions before and after.
* The kernels leave out what numba would compute differently: ``np.tanh`` (numpy's own SIMD
  implementation differs from libm's in the last bit) and the BLAS matrix-vector products stay
  numpy calls.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numba
import numpy as np


def njit(signature: str) -> Callable[[Callable[..., Any]], Any]:
    """numba.njit, eager (compiled at import from ``signature``), cached, numpy's error model.

    Where numba finds no writable cache (a read-only install without a user cache folder) the
    kernel is compiled without one: a few seconds more at start-up, the same code.
    """

    def compile_(fn: Callable[..., Any]) -> Any:
        try:
            return numba.njit(signature, cache=True, error_model="numpy", fastmath=False)(fn)
        except RuntimeError as e:  # "cannot cache function ...: no locator available"
            if "cannot cache" not in str(e):
                raise
            return numba.njit(signature, cache=False, error_model="numpy", fastmath=False)(fn)

    return compile_


def njit_helper(fn: Callable[..., Any]) -> Any:
    """A function the kernels call (numba.njit without a signature: it is compiled with, and
    inlined into, the eager kernel that calls it, so it costs nothing at the call site)."""
    return numba.njit(cache=True, error_model="numpy", fastmath=False, inline="always")(fn)


@njit("void(f8[:])")
def _any_stride(a: np.ndarray) -> None:
    pass


# A kernel that takes ``f8[:]`` (any stride) and is handed a C-contiguous array needs numba to
# find and register that conversion the first time, in Python: half of the
# controller's first call, which fell in the session's first tick. numba registers a
# conversion once per process, for every kernel, so one call here at import does it.
_any_stride(np.zeros(1))
