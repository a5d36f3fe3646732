"""TickRecord's copies into the row, compiled (exoapp.jit): one call for what took eight or five
slice assignments of about 0.4 µs each."""

from __future__ import annotations

from exoapp.jit import njit
from exoapp.runtime.signals import SLICES

_S = SLICES  # first columns of the groups the kernels below copy (compile-time constants)
_Q, _QD, _TH, _THD = _S["q"].start, _S["qd"].start, _S["theta"].start, _S["thetad"].start
_TS, _TJ, _TE, _QH = _S["tau_s"].start, _S["tau_j"].start, _S["tau_e"].start, _S["q_h"].start
_QR, _QDES, _QDD, _Z, _U = _S["q_r"].start, _S["q_d"].start, _S["qd_d"].start, _S["z"].start, _S["u"].start
_F = "f8[:]"


@njit(f"void(f8[::1], {_F}, {_F}, {_F}, {_F}, {_F}, {_F}, {_F}, {_F})")
def copy_sensors(row, q, qd, theta, thetad, tau_s, tau_j, tau_e, q_h):
    """record_sensors's eight copies in one call."""
    for i in range(5):
        row[_Q + i] = q[i]
        row[_QD + i] = qd[i]
        row[_TE + i] = tau_e[i]
        row[_QH + i] = q_h[i]
    for i in range(3):
        row[_TH + i] = theta[i]
        row[_THD + i] = thetad[i]
        row[_TS + i] = tau_s[i]
        row[_TJ + i] = tau_j[i]


@njit(f"void(f8[::1], {_F}, {_F}, {_F}, {_F}, {_F})")
def copy_command(row, q_r, q_d, qd_d, z, u):
    """record_command's five copies in one call."""
    for i in range(5):
        row[_QR + i] = q_r[i]
        row[_QDES + i] = q_d[i]
        row[_QDD + i] = qd_d[i]
        row[_Z + i] = z[i]
        row[_U + i] = u[i]
