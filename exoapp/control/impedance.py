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
from exoapp.robot.dynamics import Dynamics

Vec = NDArray[np.float64]
FRICTION_VELOCITIES = ("desired", "reference", "measured")  # ControllerConfig.friction_velocity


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
        self._dt = dt_s
        fc = cfg.tau_e_rate_cutoff_hz
        self._rate_alpha = 1.0 - math.exp(-2.0 * math.pi * fc * dt_s) if fc > 0 else 0.0
        self._tau_lp = np.zeros(5)
        self._dtau = np.zeros(5)
        self._lp_ready = False
        # Scratch for step(): every operation writes into these (an allocation per numpy call on
        # a 5-vector costs about as much as the arithmetic).
        self._e = np.zeros(5)
        self._t5 = np.zeros(5)
        self._MB = np.zeros((5, 5))
        self._t3 = np.zeros(3)
        self._neg_K_v = -self.K_v
        self._u_s_sea = self.u_s[2:]  # views, made once
        self._u_sea = self.u[2:]

    def step(
        self, q: Vec, qd: Vec, thetad: Vec, tau_e: Vec, q_d: Vec, qd_d: Vec, qdd_d: Vec, s: float = 0.0
    ) -> Vec:
        """One control update; returns u (N·m), joint torque for 1-2 and motor torque for 3-5.

        The same arithmetic, in the same order, as the equations above, written into preallocated
        buffers (``out=``) for the 1 kHz path.
        """
        cfg = self.cfg
        w = self.w = weighting(s, cfg)
        e, t5 = self._e, self._t5
        qd_r, qdd_r, z, u_s = self.qd_r, self.qdd_r, self.z, self.u_s
        np.subtract(q, q_d, out=e)
        np.multiply(self.KdCd, e, out=t5)
        np.subtract(qd_d, t5, out=qd_r)
        np.multiply(self.C_d, w, out=t5)
        np.divide(tau_e, t5, out=t5)
        qd_r += t5  # (44)
        np.subtract(qd, qd_r, out=z)  # (43)
        np.subtract(qd, qd_d, out=e)  # ė
        np.multiply(self.KdCd, e, out=t5)
        np.subtract(qdd_d, t5, out=qdd_r)
        if self._rate_alpha > 0.0:  # + C_d⁻¹ τ̇_e / w, τ̇_e from the low-passed τ_e
            lp, dtau = self._tau_lp, self._dtau
            if not self._lp_ready:
                lp[:] = tau_e
                self._lp_ready = True
            np.subtract(tau_e, lp, out=dtau)
            dtau *= self._rate_alpha  # the low-pass step, i.e. Δτ_lp this tick
            lp += dtau
            dtau *= 1.0 / (self._dt * w)
            dtau /= self.C_d
            qdd_r += dtau
        dyn = self.dyn
        M = dyn.mass_matrix(q)
        C = dyn.coriolis_matrix(q, qd)
        g = dyn.gravity(q)
        MB = self._MB
        np.add(M, self.Bbar, out=MB)
        np.matmul(MB, qdd_r, out=u_s)
        np.matmul(C, qd_r, out=t5)
        u_s += t5
        u_s += g
        u_s -= tau_e
        np.multiply(self.K_z, z, out=t5)
        u_s -= t5
        np.divide(z, cfg.z_boundary, out=t5)
        np.tanh(t5, out=t5)
        t5 *= cfg.k_g
        u_s -= t5
        if self.friction is not None:
            v = (qd_d, qd_r, qd)[self._friction_v]  # ``controller.friction_velocity``
            self._u_s_sea += self.friction.torque(v[2:], self.tau_f_hat)  # (39) in (45)
        t3 = self._t3
        np.subtract(thetad, qd[2:], out=t3)
        np.multiply(self._neg_K_v, t3, out=self.u_f)  # (4)
        u = self.u
        u[:] = u_s
        self._u_sea += self.u_f
        return self.u
