"""The transparent-mode control law, eqs. (47) and (48) (Zimmermann et al. 2020).

    u₀  = (M(q) + B̄) q̈₀ + C(q̇, q) q̇ + g(q) + S₂ᵀ Y(v_f) ζ̂ − τ_e + u_f        (47)
    q̈₀ = (1/γ₀) (M(q) + B̄)⁻¹ τ_e                                            (48)
    u_f = −S₂ᵀ K_v (θ̇ − S₂ q̇)                                                (4)

Substituting (48) into (47) the inertia cancels: (M + B̄) q̈₀ = τ_e / γ₀, so

    u₀ = C q̇ + g + (1/γ₀ − 1) τ_e + S₂ᵀ Y(v_f) ζ̂ + u_f,

one call of pinocchio's ``nonLinearEffects`` (C q̇ + g) and a few 5-vector operations per tick: no
mass matrix and no inverse. In the quasi-steady-state dynamics (9) the closed loop is
(M + B̄) q̈ = τ_e/γ₀ + S₂ᵀ(τ_f + Y ζ̂): the person feels the robot's inertia scaled by γ₀ (γ₀ = 1: the
plain inertia, gravity and friction removed; γ₀ < 1: a lighter arm, the robot amplifying the
person's torque by 1/γ₀ − 1), plus what the friction model misses.

Friction sign: as in :mod:`exoapp.control.impedance`, ζ̂ is kept in the paper's Table 8 sign (a torque
*along* the motion), so the compensation the paper writes −S₂ᵀτ̂_f adds +S₂ᵀY(v_f)ζ̂
(:meth:`FrictionModel.torque`).

Choices the paper leaves open (measured in docs/transparent.md):

* **γ₀**, one scalar for all joints. The gain (1/γ₀ − 1) multiplies the measured τ_e, sensor noise
  included, and closes a loop through the person's stiffness and the SEA springs, which bound how
  fast the motor side can follow. Accepted: [:data:`GAMMA0_MIN`, :data:`GAMMA0_MAX`] = [0.3, 1];
  default :data:`GAMMA0_DEFAULT` = 0.5. In simulation the first failures below the floor were: the
  stiffest arm the patient model allows goes unstable at 0.2 (joint 3 past its speed limit), an
  8 N·m push throws the elbow past its speed limit at 0.15, a three-times-stiffer arm goes
  unstable at 0.1, and the robot alone starts wandering on the amplified sensor noise at 0.1.
* **The friction velocity.** The magnitude ā + b̄|v| + c̄v² is taken at the measured speed,
  saturated at :data:`FRICTION_V_MAX_DEFAULT` (the quadratic of (38) is a low-speed fit and beyond
  its range can outgrow the true friction: an over-compensation pushes the arm away, and an
  unsaturated one ran joint 5 away at 3 rad/s). Its *direction*: ``"measured"`` takes sgn(q̇);
  ``"intent"`` (default) takes sgn(q̇ + k_τ τ_e) with k_τ,j = β v_ε / ā_j, so that at a reversal,
  where q̇ = 0, the compensation already points the way the person pushes, with slope β
  (:data:`INTENT_GAIN_DEFAULT` = 2) against τ_e. With ``"measured"`` the person has to break the
  full static friction loose at every reversal: 0.22, 0.22, 0.15 N·m RMS on joints 3-5 at 10 °/s
  against 0.12, 0.13, 0.08 with ``"intent"``. β is bounded (:data:`INTENT_GAIN_MAX`): near rest it
  acts like an extra (1/γ₀ − 1), and the stiffest arm oscillates against β = 5.
* **z** (recorded per tick as z_1..z_5, rad/s): there is no reference in this mode, so z is the
  *transparency error*: the measured q̇ minus the velocity v̂ that the ideal virtual-mass dynamics
  (48) predict, v̂̇ = q̈₀ + L (q̇ − v̂), z = q̇ − v̂. For slow changes z ≈ (q̈ − q̈₀)/L, the
  acceleration mismatch (what the friction model misses, the SEA lag) low-passed at L. q̈₀ itself is
  computed for z only, by ABA on a copy of the model with the rotor inertias as armature (O(n), no
  inverse); the command does not use it.
* **w** is 1 (no anomaly weighting in this mode).
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from exoapp.config import SeaConfig
from exoapp.control.impedance import FrictionModel
from exoapp.errors import ConfigError
from exoapp.robot.dynamics import Dynamics

Vec = NDArray[np.float64]

FrictionVelocity = Literal["measured", "intent"]
FRICTION_VELOCITIES: tuple[str, ...] = ("measured", "intent")

GAMMA0_DEFAULT = 0.5  # -, virtual-mass factor used when the mode is given none
GAMMA0_MIN = 0.3  # -, smallest γ₀ accepted (see docs/transparent.md for the stability sweep)
GAMMA0_MAX = 1.0  # -, γ₀ > 1 would make the robot heavier than it is and resist the person
INTENT_GAIN_DEFAULT = 2.0  # -, slope β of the Coulomb compensation against τ_e at rest ("intent")
ABAR_FLOOR_NM = 0.05  # N·m, least Coulomb level used to scale the intent term
INTENT_GAIN_MAX = 4.0  # -, largest β accepted (5 makes the stiffest simulated arm oscillate)
FRICTION_V_MAX_DEFAULT = 0.5  # rad/s, the friction velocity is saturated here (the calibrated range)
OBSERVER_L_DEFAULT = 20.0  # 1/s, bandwidth of the transparency-error observer (z)


def check_gamma0(gamma0: float, key: str = "gamma0") -> float:
    """γ₀ as a float, or ConfigError naming the safe range."""
    if isinstance(gamma0, bool) or not isinstance(gamma0, (int, float)):
        raise ConfigError(key, f"expected a number, got {gamma0!r}")
    g = float(gamma0)
    if not math.isfinite(g) or not GAMMA0_MIN <= g <= GAMMA0_MAX:
        raise ConfigError(
            key,
            f"{gamma0!r} is outside the safe range [{GAMMA0_MIN}, {GAMMA0_MAX}]",
            hint=(
                f"below {GAMMA0_MIN} the law amplifies the measured interaction torque (and its "
                "noise) so much that a stiff arm drives the SEA joints unstable and a push throws "
                "the elbow past its speed limit (simulation); above 1 the robot feels heavier than "
                "it is; see docs/transparent.md"
            ),
        )
    return g


class TransparentController:
    """u₀ of eqs. (47)-(48) for the five active joints; satisfies the loop's Controller protocol.

    ``step`` writes into preallocated buffers and returns the same array every tick.
    ``passive=True`` commands zero torque on every joint ("motors off": the drives carry no current;
    on the SEA joints the motor side is then dragged through the spring, so the person feels its
    rotor inertia as well as the cable friction, the links' inertia and the robot's weight).
    """

    def __init__(
        self,
        dyn: Dynamics,
        sea: SeaConfig,
        K_v: tuple[float, ...] | Vec,
        *,
        dt_s: float,
        gamma0: float = GAMMA0_DEFAULT,
        friction: FrictionModel | None = None,
        friction_velocity: FrictionVelocity = "intent",
        intent_gain: float = INTENT_GAIN_DEFAULT,
        passive: bool = False,
        friction_v_max: float = FRICTION_V_MAX_DEFAULT,
        observer_L: float = OBSERVER_L_DEFAULT,
    ) -> None:
        self.gamma0 = check_gamma0(gamma0)
        if friction_velocity not in FRICTION_VELOCITIES:
            raise ConfigError(
                "friction_velocity",
                f"{friction_velocity!r} is not one of {', '.join(FRICTION_VELOCITIES)}",
            )
        self.dyn = dyn
        self.friction = friction
        self.friction_velocity = friction_velocity
        self.intent_gain = float(intent_gain)
        # k_τ,j = β v_ε / ā_j: near rest the compensation is ā tanh(k_τ τ_e / v_ε) ≈ β τ_e, the same
        # slope on every joint whatever its Coulomb level (a fixed k_τ would give joint 4, with its
        # large ā, a loop gain ā k_τ / v_ε on τ_e, and a stiff arm oscillates against it). ā is
        # floored so that a calibration with ā ≈ 0 does not turn the direction into sgn(τ_e noise).
        self.k_tau = np.zeros(3)
        self._zeta = np.zeros((3, 3))
        self._inv_v_eps = 1.0
        if friction is not None:
            self._zeta[:] = (friction.abar, friction.bbar, friction.cbar)
            self._inv_v_eps = 1.0 / friction.v_eps
            abar = np.maximum(np.asarray(friction.abar, dtype=np.float64), ABAR_FLOOR_NM)
            self.k_tau[:] = self.intent_gain * friction.v_eps / abar
        self.v_max = float(friction_v_max)
        self.passive = bool(passive)
        self.dt = float(dt_s)
        self.L = float(observer_L)
        self._neg_K_v = -np.asarray(K_v, dtype=np.float64)
        self.k_e = 1.0 / self.gamma0 - 1.0  # net gain on τ_e: (1/γ₀) from (48), −1 from (47)
        # A copy of the model with B̄ as armature and no gravity: aba(q, 0, τ) = (M + B̄)⁻¹ τ.
        self._model0 = dyn.model.copy()
        arm = np.zeros(dyn.nv)
        arm[2:] = sea.rotor_inertia_kgm2
        self._model0.armature = arm
        self._model0.gravity.setZero()
        self._data0 = self._model0.createData()
        self._zero = np.zeros(dyn.nv)
        # Preallocated per-tick buffers.
        self.u = np.zeros(5)
        self.u_f = np.zeros(3)
        self.tau_f_hat = np.zeros(3)
        self.qdd0 = np.zeros(5)
        self.z = np.zeros(5)
        self.w = 1.0
        self._v_hat = np.zeros(5)
        self._v_mag = np.zeros(3)
        self._v_dir = np.zeros(3)
        self._tmp = np.zeros(5)
        self._started = False

    def reset(self) -> None:
        """Forget the observer state (the next step starts it at the measured q̇)."""
        self._started = False

    def step(
        self, q: Vec, qd: Vec, thetad: Vec, tau_e: Vec, q_d: Vec, qd_d: Vec, qdd_d: Vec, s: float = 0.0
    ) -> Vec:
        """One update of (47)-(48); q_d, q̇_d, q̈_d and s are ignored (no reference in this mode).

        Returns u (N·m): joint torque for joints 1-2, motor torque for SEA joints 3-5.
        """
        tmp = self._tmp
        # q̈₀ of (48), for the transparency error z only.
        np.multiply(tau_e, 1.0 / self.gamma0, out=tmp)
        self.qdd0[:] = pin.aba(self._model0, self._data0, q, self._zero, tmp)
        if not self._started:
            self._v_hat[:] = qd
            self._started = True
        np.subtract(qd, self._v_hat, out=self.z)
        np.multiply(self.z, self.L, out=tmp)
        tmp += self.qdd0
        tmp *= self.dt
        self._v_hat += tmp
        u = self.u
        if self.passive:
            u[:] = 0.0
            return u
        u[:] = self.dyn.nle(q, qd)  # C q̇ + g
        np.multiply(tau_e, self.k_e, out=tmp)
        u += tmp
        if self.friction is not None:
            # Magnitude at the measured speed, saturated: the quadratic of (38) is a low-speed model
            # and beyond the calibrated range it can outgrow the true friction, and an
            # over-compensation pushes the arm away (positive feedback on q̇).
            vm = self._v_mag
            np.minimum(qd[2:], self.v_max, out=vm)
            np.maximum(vm, -self.v_max, out=vm)
            if self.friction_velocity == "intent":
                # Y ζ̂ with its magnitude at the measured speed and its sign from the intent:
                # (ā + |v|(b̄ + c̄|v|))·tanh((q̇ + k_τ τ_e)/v_ε), FrictionModel.torque's formula
                # with the two velocities told apart.
                tf, vd, zeta = self.tau_f_hat, self._v_dir, self._zeta
                np.abs(vm, out=vm)
                np.multiply(zeta[2], vm, out=tf)
                tf += zeta[1]
                tf *= vm
                tf += zeta[0]
                np.multiply(tau_e[2:], self.k_tau, out=vd)
                vd += qd[2:]
                vd *= self._inv_v_eps
                np.tanh(vd, out=vd)
                tf *= vd
                u[2:] += tf
            else:
                u[2:] += self.friction.torque(vm, self.tau_f_hat)
        np.subtract(thetad, qd[2:], out=self.u_f)
        self.u_f *= self._neg_K_v  # (4)
        u[2:] += self.u_f
        return u
