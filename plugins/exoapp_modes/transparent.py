"""``transparent``: the robot follows the person with as little resistance as it can, eqs. (47)-(48).

The mode replaces the session's impedance controller with :class:`TransparentController`: gravity,
Coriolis and (calibrated) cable friction compensated, the robot's inertia scaled by γ₀. Its sessions
are the healthy subjects' demonstrations that train the intention predictor and the anomaly detector
(the paper's "Experiments": data collected in transparent mode), so everything they need, τ_e, q, q̇,
θ, θ̇, is recorded by the runtime as in every mode.

There is no reference in this mode: q_r and q_d are recorded as the *measured* pose and q̇_d as the
measured velocity, so that the tracking error in summary.json reads zero rather than a fictitious
error, and a reader of ``q_d_*`` sees where the arm was. z is the transparency error (see
:mod:`exoapp.control.transparent`), w = 1.

Options (``--option key=value``), all checked in :meth:`TransparentOptions.parse` before the first tick:

* ``gamma0`` (float, default 0.5): virtual-mass factor γ₀ of (48), within
  [GAMMA0_MIN, GAMMA0_MAX] = [0.3, 1.0]; values outside are rejected with the reason
  (docs/transparent.md has the stability sweep that set the range).
* ``friction`` (bool, default true): compensate the cable friction with the calibrated model (the
  ``controller.friction_file`` / ``--friction`` TOML). Without a calibration file there is nothing to
  compensate with: the session runs without, and an event says so.
* ``friction_velocity`` ("intent" or "measured", default "intent"): where the compensation's
  direction comes from: sgn(q̇ + k_τ τ_e) or sgn(q̇) (its magnitude is always at the measured speed).
* ``intent_gain`` (float, default 2, within [0, 4]): β, the slope of the compensation against τ_e
  at rest with ``"intent"``.
* ``passive`` (bool, default false): motors off, u = 0 on every joint (the backdrivability baseline).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar

from exoapp.backends.base import Sensors
from exoapp.control.transparent import (
    FRICTION_VELOCITIES,
    GAMMA0_DEFAULT,
    INTENT_GAIN_DEFAULT,
    INTENT_GAIN_MAX,
    FrictionVelocity,
    TransparentController,
    check_gamma0,
)
from exoapp.errors import ConfigError
from exoapp.modes.base import Mode, ModeContext, Reference

_PREFIX = "transparent option "


@dataclass(frozen=True)
class TransparentOptions:
    """The transparent mode's options, validated."""

    KEYS: ClassVar[tuple[str, ...]] = ("gamma0", "friction", "friction_velocity", "intent_gain", "passive")
    gamma0: float = GAMMA0_DEFAULT  # -, virtual-mass factor γ₀, eq. (48)
    friction: bool = True  # -, compensate friction with the calibrated model (if there is one)
    friction_velocity: FrictionVelocity = "intent"  # -, velocity fed to Y(·)ζ̂
    intent_gain: float = INTENT_GAIN_DEFAULT  # -, slope β of the friction compensation on τ_e at rest
    passive: bool = False  # -, motors off: zero torque on every joint

    @classmethod
    def parse(cls, options: dict[str, Any]) -> TransparentOptions:
        """Validate ``ctx.options``: unknown keys, wrong types and unsafe γ₀ raise ConfigError."""
        for k in options:
            if k not in cls.KEYS:
                raise ConfigError(_PREFIX + k, "unknown option", hint=f"known options: {', '.join(cls.KEYS)}")
        gamma0 = check_gamma0(options.get("gamma0", GAMMA0_DEFAULT), key=_PREFIX + "gamma0")
        flags = {}
        for k, default in (("friction", True), ("passive", False)):
            v = options.get(k, default)
            if not isinstance(v, bool):
                raise ConfigError(_PREFIX + k, f"expected true or false, got {v!r}")
            flags[k] = v
        fv = options.get("friction_velocity", "intent")
        if fv not in FRICTION_VELOCITIES:
            raise ConfigError(
                _PREFIX + "friction_velocity",
                f"{fv!r} is not one of {', '.join(FRICTION_VELOCITIES)}",
            )
        beta = options.get("intent_gain", INTENT_GAIN_DEFAULT)
        if isinstance(beta, bool) or not isinstance(beta, (int, float)):
            raise ConfigError(_PREFIX + "intent_gain", f"expected a number, got {beta!r}")
        if not 0.0 <= beta <= INTENT_GAIN_MAX:
            raise ConfigError(
                _PREFIX + "intent_gain",
                f"{beta!r} is outside [0, {INTENT_GAIN_MAX}]",
                hint="a larger slope makes a stiff arm oscillate against the friction compensation",
            )
        return cls(gamma0, flags["friction"], fv, float(beta), flags["passive"])


class TransparentMode(Mode):
    name = "transparent"
    summary = "follow the person with minimal resistance (transparent law, eqs. 47-48)"

    @classmethod
    def check_options(cls, options: dict[str, Any]) -> None:
        TransparentOptions.parse(options)

    def enter(self, ctx: ModeContext) -> None:
        opts = TransparentOptions.parse(ctx.options)
        self.options = opts
        friction = ctx.friction if opts.friction else None
        if friction is not None:  # the same smooth-sign width as the impedance controller
            friction = dataclasses.replace(friction, v_eps=ctx.cfg.controller.friction_v_eps_rad_s)
        if opts.friction and ctx.friction is None and not opts.passive:
            ctx.log_event(
                "transparent.no_friction_model",
                "no friction calibration given: running without friction compensation",
            )
        self.controller = TransparentController(
            ctx.dynamics,
            ctx.cfg.sea,
            ctx.cfg.controller.K_v,
            dt_s=ctx.dt_s,
            gamma0=opts.gamma0,
            friction=friction,
            friction_velocity=opts.friction_velocity,
            intent_gain=opts.intent_gain,
            passive=opts.passive,
        )
        ctx.set_controller(self.controller)
        ctx.log_event(
            "transparent.enter",
            "motors off (passive)" if opts.passive else f"transparent law, gamma0 = {opts.gamma0:g}",
            gamma0=opts.gamma0,
            friction_compensation=friction is not None and not opts.passive,
            friction_velocity=opts.friction_velocity,
            intent_gain=opts.intent_gain,
            passive=opts.passive,
        )

    def step(self, t: float, sensors: Sensors, ref: Reference) -> None:
        # No reference: record the measured pose (see the module docstring).
        ref.q_r[:] = sensors.q
        ref.q_d[:] = sensors.q
        ref.qd_d[:] = sensors.qd
        ref.qdd_d[:] = 0.0
        ref.anomaly_score = 0.0

    def exit(self) -> dict[str, Any]:
        o = self.options
        return {
            "gamma0": o.gamma0,
            "friction_compensation": self.controller.friction is not None and not o.passive,
            "friction_velocity": o.friction_velocity,
            "passive": o.passive,
        }
