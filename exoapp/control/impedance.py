"""The singular-perturbation variable-impedance controller, eqs. (3), (4) and (40)-(45).

    u   = u_f + u_s                                                          (3)
    u_f = −S₂ᵀ K_v (θ̇ − S₂ q̇)                                               (4)
    w(s) = λ₁ tanh(−s/χ₁ + χ₂) + λ₂                                          (40)
    q̇_r = q̇_d − C_d⁻¹K_d (q − q_d) + C_d⁻¹ τ_e / w(s)                       (44)
    z   = q̇ − q̇_r                                                            (43)
    u_s = −K_z z + S₂ᵀ Y(q̇_d)ζ̂ − τ_e − k_g sat(z/φ) + (M + B̄) q̈_r + C q̇_r + g  (45)

Sign of friction: the paper writes the disturbance as +S₂ᵀτ_f in (1) and compensates with −S₂ᵀτ̂_f;
its fitted ζ (Table 8) is a torque *along* the motion, i.e. τ_f = −Y(q̇)ζ. We keep ζ in the paper's
sign, so compensation adds +S₂ᵀY(q̇)ζ̂.

Choices the paper leaves open (docs/control.md):
* (45) reads (M + B̄)q̇_r; the Slotine-Li form it follows, and the closed loop of the Appendix,
  need q̈_r = q̈_d − C_d⁻¹K_d(q̇ − q̇_d) + C_d⁻¹τ̇_e/w(s). τ_e is measured and noisy, so τ̇_e is the
  derivative of τ_e low-passed at ``tau_e_rate_cutoff_hz`` (10 Hz): without the term z does not
  converge when the person pushes (tests/test_impedance_closed_loop.py, C_d × 0.5), and unfiltered it
  would inject the sensor noise at full gain. ẇ is neglected: w(s) changes at the detector's rate.
* sgn(z) is replaced by tanh(z/φ) (boundary layer φ = ``z_boundary``) to avoid chattering.
* Friction compensation (39) is evaluated at the *desired* velocity, Y(q̇_d)ζ̂, by default
  (``controller.friction_velocity``: ``desired`` | ``reference`` (q̇_r) | ``measured`` (q̇)). As a
  feedforward it is free of sensor noise, it turns over at a reversal when the reference does (so
  the drive helps the joint break away instead of waiting for it to move), and it leaves the
  physical friction in the loop as the damping the SEAs need at the paper's K_v; compensating with
  the measured q̇ cancels that damping. On the simulator (docs/control.md, "Which velocity drives
  the compensation") Y(q̇_d) gives the lowest tracking error on every joint.
* sgn(·) in Y is tanh(·/v_ε) with v_ε = ``friction_v_eps_rad_s`` (0.02 rad/s ≈ 1.1 deg/s, about
  the slowest speed the calibration fits) for the same reason as the boundary layer; 0.01 rad/s
  tracked no better, 0.05 rad/s tripled the elbow's error (docs/control.md).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from exoapp.config import ControllerConfig, SeaConfig
from exoapp.errors import ConfigError
from exoapp.jit import njit
from exoapp.robot.dynamics import Dynamics

Vec = NDArray[np.float64]
FRICTION_VELOCITIES = ("desired", "reference", "measured")  # ControllerConfig.friction_velocity


# step()'s arithmetic in three compiled kernels, the same operations in the same order as the
# numpy code they replaced. Between them stay numpy's calls that numba would compute differently
# (np.tanh, the BLAS products) and pinocchio's M, C, g (exoapp.jit).
_V = "f8[::1]"  # the controller's own buffers
_A = "f8[:]"  # the caller's vectors (any stride)


@njit(f"void({_A}, {_A}, {_A}, {_A}, {_A}, {_A}, f8, {_V}, {_V}, f8, f8, {_V}, {_V}, {_V}, {_V}, {_V})")
def _reference_velocity(
    q,
    qd,
    tau_e,
    q_d,
    qd_d,
    qdd_d,
    w,
    KdCd,
    C_d,
    rate_alpha,
    rate_scale,
    lp,
    qd_r,
    z,
    qdd_r,
    dtau,
):
    """q̇_r (44), z (43) and q̈_r with C_d⁻¹τ̇_e/w from the low-passed τ_e (if rate_alpha > 0)."""
    for i in range(5):
        v = qd_d[i] - KdCd[i] * (q[i] - q_d[i])
        v += tau_e[i] / (C_d[i] * w)
        qd_r[i] = v
        z[i] = qd[i] - v
        a = qdd_d[i] - KdCd[i] * (qd[i] - qd_d[i])
        if rate_alpha > 0.0:
            d = (tau_e[i] - lp[i]) * rate_alpha  # the low-pass step, Δτ_lp this tick
            lp[i] += d
            d = d * rate_scale / C_d[i]
            dtau[i] = d
            a += d
        qdd_r[i] = a


@njit(f"void({_V}, {_V}, {_A}, {_A}, {_V}, {_V}, f8, {_A}, f8, f8[:, ::1], {_V}, {_V}, b1)")
def _sliding_terms(
    u_s,
    Cqr,
    g,
    tau_e,
    K_z,
    z,
    z_boundary,
    v,
    v_eps,
    zeta,
    tau_f,
    v_arg,
    friction,
):
    """u_s = Mq̈_r (in) + Cq̇_r + g − τ_e − K_z z; Cqr becomes z/φ and v_arg v/v_ε for np.tanh,
    tau_f the magnitude ā + |v|(b̄ + c̄|v|) of Y(v)ζ̂ (joints 3-5 of v)."""
    for i in range(5):
        x = u_s[i] + Cqr[i]
        x += g[i]
        x -= tau_e[i]
        x -= K_z[i] * z[i]
        u_s[i] = x
        Cqr[i] = z[i] / z_boundary
    if friction:
        for i in range(3):
            vi = v[2 + i]
            av = abs(vi)
            tau_f[i] = (zeta[2, i] * av + zeta[1, i]) * av + zeta[0, i]
            v_arg[i] = vi / v_eps


@njit(f"void({_V}, {_V}, f8, {_V}, {_V}, b1, {_V}, {_A}, {_A}, {_V}, {_V})")
def _command(
    u_s,
    sat,
    k_g,
    tau_f,
    sgn,
    friction,
    neg_K_v,
    thetad,
    qd,
    u_f,
    u,
):
    """u_s −= k_g sat, + S₂ᵀY(v)ζ̂ (39) in (45); u_f (4); u = u_s + S₂ᵀu_f (3)."""
    for i in range(5):
        u_s[i] -= sat[i] * k_g
    if friction:
        for i in range(3):
            tau_f[i] *= sgn[i]
            u_s[2 + i] += tau_f[i]
    for i in range(5):
        u[i] = u_s[i]
    for i in range(3):
        f = neg_K_v[i] * (thetad[i] - qd[2 + i])
        u_f[i] = f
        u[2 + i] += f


def weighting(s: float, cfg: ControllerConfig) -> float:
    """w(s), eq. (40): 2.0 at s = 0 with the paper's values, falling to 1.0 for a large score."""
    return cfg.lambda1 * math.tanh(-s / cfg.chi1 + cfg.chi2) + cfg.lambda2


@dataclass(frozen=True)
class FrictionModel:
    """ζ̂ of eq. (39) for joints 3-5: ā (N·m), b̄ (N·m·s/rad), c̄ (N·m·s²/rad²), along the motion."""

    abar: tuple[float, float, float]
    bbar: tuple[float, float, float]
    cbar: tuple[float, float, float]
    v_eps: float = 0.02  # rad/s, width of the smooth sign
    _zeta: Vec = field(init=False, repr=False, compare=False)  # rows ā, b̄, c̄ as arrays
    _tmp: Vec = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_zeta", np.array([self.abar, self.bbar, self.cbar], dtype=float))
        object.__setattr__(self, "_tmp", np.zeros(3))

    def torque(self, v: Vec, out: Vec) -> Vec:
        """Y(v)ζ̂ = (ā + b̄|v| + c̄v²)·tanh(v/v_ε) (N·m along v), written into ``out``."""
        z, av = self._zeta, self._tmp
        np.abs(v, out=av)
        np.multiply(z[2], av, out=out)
        out += z[1]
        out *= av
        out += z[0]  # Horner: ā + |v|(b̄ + c̄|v|)
        np.divide(v, self.v_eps, out=av)
        np.tanh(av, out=av)
        out *= av
        return out

    @classmethod
    def load(cls, path: Path) -> FrictionModel:
        """Read the TOML written by ``exoapp calibrate friction``."""
        try:
            data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
            fr = data["friction"]
            vals = [tuple(float(x) for x in fr[k]) for k in ("abar", "bbar", "cbar")]
        except FileNotFoundError:
            raise ConfigError(
                "controller.friction_file",
                "not found",
                source=str(path),
                hint="run `exoapp calibrate friction --out FILE` first",
            ) from None
        except (OSError, tomllib.TOMLDecodeError, KeyError, TypeError, ValueError) as e:
            raise ConfigError(
                "controller.friction_file",
                f"not a friction calibration: {e}",
                source=str(path),
                hint="rerun `exoapp calibrate friction`",
            ) from None
        if any(len(v) != 3 or not all(math.isfinite(x) for x in v) for v in vals):
            raise ConfigError(
                "friction", "expected 3 finite values each for abar, bbar, cbar", source=str(path)
            )
        return cls(vals[0], vals[1], vals[2])  # type: ignore[arg-type]


class ImpedanceController:
    """u = u_f + u_s for the five active joints. ``step`` writes into preallocated buffers."""

    def __init__(
        self,
        cfg: ControllerConfig,
        dyn: Dynamics,
        sea: SeaConfig,
        friction: FrictionModel | None = None,
        *,
        dt_s: float = 1e-3,
    ) -> None:
        self.cfg = cfg
        self.dyn = dyn
        if cfg.friction_velocity not in FRICTION_VELOCITIES:
            raise ConfigError(
                "controller.friction_velocity",
                f"{cfg.friction_velocity!r} is not one of {', '.join(FRICTION_VELOCITIES)}",
            )
        self._friction_v = FRICTION_VELOCITIES.index(cfg.friction_velocity)
        self.friction = (
            dataclasses.replace(friction, v_eps=cfg.friction_v_eps_rad_s) if friction is not None else None
        )
        self.C_d = np.asarray(cfg.C_d)
        self.K_d = np.asarray(cfg.K_d)
        self.K_v = np.asarray(cfg.K_v)
        self.K_z = np.asarray(cfg.K_z)
        self.Bbar = np.zeros((5, 5))
        self.Bbar[2:, 2:] = np.diag(sea.rotor_inertia_kgm2)  # B̄ = S₂ᵀ B S₂
        self.KdCd = self.K_d / self.C_d
        self.z = np.zeros(5)
        self.qd_r = np.zeros(5)
        self.qdd_r = np.zeros(5)
        self.u = np.zeros(5)
        self.u_s = np.zeros(5)
        self.u_f = np.zeros(3)
        self.tau_f_hat = np.zeros(3)
        self.w = weighting(0.0, cfg)
        self._w_s = 0.0  # the score self.w was computed for (the score changes at the detector's rate)
        self._dt = dt_s
        fc = cfg.tau_e_rate_cutoff_hz
        self._rate_alpha = 1.0 - math.exp(-2.0 * math.pi * fc * dt_s) if fc > 0 else 0.0
        self._tau_lp = np.zeros(5)
        self._dtau = np.zeros(5)
        self._lp_ready = False
        # Scratch for step(): every operation writes into these (an allocation per numpy call on
        # a 5-vector costs about as much as the arithmetic).
        self._t5 = np.zeros(5)
        self._MB = np.zeros((5, 5))
        self._t3 = np.zeros(3)
        self._neg_K_v = -self.K_v
        # ζ̂ rows ā, b̄, c̄ for the kernels (zeros without a friction model)
        fr = self.friction
        zeta = [fr.abar, fr.bbar, fr.cbar] if fr is not None else np.zeros((3, 3))
        self._zeta = np.array(zeta, dtype=float)

    def step(
        self, q: Vec, qd: Vec, thetad: Vec, tau_e: Vec, q_d: Vec, qd_d: Vec, qdd_d: Vec, s: float = 0.0
    ) -> Vec:
        """One control update; returns u (N·m), joint torque for 1-2 and motor torque for 3-5.

        The same arithmetic, in the same order, as the equations above: three compiled kernels
        around pinocchio's M, C, g, the BLAS products and np.tanh, all writing into preallocated
        buffers for the 1 kHz path.
        """
        cfg = self.cfg
        if s != self._w_s:  # a NaN score is never equal: recomputed (NaN) every tick
            self.w = weighting(s, cfg)
            self._w_s = s
        w = self.w
        t5, qd_r, qdd_r, z, u_s = self._t5, self.qd_r, self.qdd_r, self.z, self.u_s
        alpha = self._rate_alpha
        if alpha > 0.0 and not self._lp_ready:
            self._tau_lp[:] = tau_e
            self._lp_ready = True
        _reference_velocity(
            q, qd, tau_e, q_d, qd_d, qdd_d, w, self.KdCd, self.C_d, alpha,
            1.0 / (self._dt * w) if alpha > 0.0 else 0.0,
            self._tau_lp, qd_r, z, qdd_r, self._dtau,
        )  # fmt: skip
        dyn = self.dyn
        M = dyn.mass_matrix(q)
        C = dyn.coriolis_matrix(q, qd)
        g = dyn.gravity(q)
        MB = self._MB
        np.add(M, self.Bbar, out=MB)
        MB.dot(qdd_r, out=u_s)  # the BLAS gemv np.matmul calls, for 0.6 µs instead of 1.6
        C.dot(qd_r, out=t5)
        fr = self.friction
        v = (qd_d, qd_r, qd)[self._friction_v]  # ``controller.friction_velocity``
        sgn = self._t3
        _sliding_terms(
            u_s, t5, g, tau_e, self.K_z, z, cfg.z_boundary, v,
            fr.v_eps if fr is not None else 1.0, self._zeta, self.tau_f_hat, sgn, fr is not None,
        )  # fmt: skip
        np.tanh(t5, out=t5)  # sat(z/φ), boundary layer
        if fr is not None:
            np.tanh(sgn, out=sgn)  # the smooth sign of Y(v)
        _command(
            u_s, t5, cfg.k_g, self.tau_f_hat, sgn, fr is not None, self._neg_K_v, thetad, qd, self.u_f, self.u
        )
        return self.u
