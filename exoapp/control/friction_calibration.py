"""Friction identification of the cable-driven joints 3-5, as the paper did it (eqs. 38-39).

With nobody in the robot (τ_e = 0) the joints are moved through slow constant-velocity sweeps by the
impedance controller. The cable friction is then measured directly: the joint torque sensor reads the
torque the cable delivers to the link, the potentiometers read the spring torque the motor puts into
the cable, and with no patient their difference is the transmission's friction,

    τ_f = τ_j − τ_s                                     (the paper's "difference between the readings")

and the friction magnitude *along* the motion is f = −τ_f·sgn(q̇). The fit is the second line of
eq. (38), linear in ζ = (ā, b̄, c̄) for each joint,

    f(q̇) ≈ ā + b̄|q̇| + c̄ q̇²,     i.e.   Y(q̇) ζ,     ζ̂ by least squares         (38), (39)

This module holds the three parts, each usable alone:

* :class:`SweepSettings` and :func:`sweep_profile`: the velocity sweep the ``friction-sweep`` mode
  runs (a smoothed triangle wave per speed, so every speed is held constant in both directions);
* :func:`select_samples` and :func:`fit_friction`: sample selection (no reversal transients, no
  near-zero speeds) and the least-squares fit (``numpy.linalg.lstsq``);
* :func:`calibrate_friction`: the whole procedure as a normal session through
  :func:`~exoapp.runtime.session.run_session` (so it runs unchanged on any backend), then the fit
  and an atomic TOML file that :meth:`~exoapp.control.impedance.FrictionModel.load` reads.

The fit weights samples so that every speed band counts the same (see :func:`fit_friction`): the
sweep spends equal *time* at each speed, and the speeds are denser where the Stribeck curve bends,
so an unweighted fit would fit the slow end best and the fast end worst. Nothing here reads the
simulator's true friction; :func:`relative_rms_against` is the separate check the tests and the
documentation use on the simulator.
"""

from __future__ import annotations

import datetime as _dt
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from exoapp.errors import ExoappError

Vec = NDArray[np.float64]

SEA_JOINTS = (3, 4, 5)
# Constant-velocity levels (deg/s): from creeping to the top of the range the model must cover,
# denser at the slow end where the Stribeck curve bends.
DEFAULT_SPEEDS_DEG_S = (2.0, 3.0, 4.5, 6.0, 8.0, 10.0, 13.0, 17.0, 22.0, 28.0, 35.0, 43.0, 51.0, 60.0)
MODE_NAME = "friction-sweep"
SCENARIO = "no-patient"
# Table 8: the paper's fitted (ā, b̄, c̄) of joints 3, 4, 5 (N·m, N·m·s/rad, N·m·s²/rad²).
TABLE8_ZETA = ((0.822, -2.132, 0.557), (1.718, 11.441, -3.028), (0.636, -1.212, 1.005))
COVERAGE_WARN = 0.8  # a note when a joint's fastest steady speed is below this share of the sweep's


class CalibrationError(ExoappError):
    """The friction calibration could not produce a trustworthy fit."""


# --------------------------------------------------------------------------------------------
# The sweep


@dataclass(frozen=True)
class SweepSettings:
    """The velocity sweep of joints 3-5 (the ``friction-sweep`` mode's options; degrees at the edge).

    Each speed level is a triangle wave about the start pose at that speed (both directions), whose
    half-stroke is ``min(stroke_deg, v·segment_s/4)``: slow levels make one small cycle, fast ones
    several full strokes. Corners are rounded by a moving average of ``smooth_s`` applied twice, so
    the acceleration stays bounded (peak 2v/smooth_s) and the reversal transient is short.
    """

    speeds_deg_s: tuple[float, ...] = DEFAULT_SPEEDS_DEG_S  # deg/s, the constant-velocity levels
    segment_s: float = 8.0  # s, time spent at each speed level
    stroke_deg: float = 20.0  # deg, largest half-stroke about the start pose
    smooth_s: float = 0.1  # s, corner rounding (moving-average width, applied twice)
    settle_s: float = 1.0  # s, still at the start before the first level
    tail_s: float = 0.5  # s, still at the end before the session's safe stop
    joints: tuple[int, ...] = SEA_JOINTS  # the joints swept (the others hold their start pose)

    @classmethod
    def from_options(cls, options: Mapping[str, Any]) -> SweepSettings:
        """Settings from a mode's option dict (``--option key=value``); ExoappError if invalid."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ExoappError(
                f"friction-sweep: unknown option(s) {', '.join(unknown)}",
                hint=f"known options: {', '.join(sorted(known))}",
            )
        kw: dict[str, Any] = {}
        for k, v in options.items():
            if k in ("speeds_deg_s", "joints"):
                vals = [v] if isinstance(v, (int, float)) and not isinstance(v, bool) else v
                if not isinstance(vals, (list, tuple)) or not vals:
                    raise ExoappError(f"friction-sweep: option {k}: expected a list, got {v!r}")
                nums = tuple(_num(k, x) for x in vals)
                kw[k] = tuple(int(x) for x in nums) if k == "joints" else nums
            else:
                kw[k] = _num(k, v)
        s = cls(**kw)
        s.validate()
        return s

    def to_options(self) -> dict[str, Any]:
        """The mode-option dict that :meth:`from_options` reads back."""
        return {
            f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v) for f in fields(self)
        }

    def validate(self) -> None:
        """ExoappError naming the first bad setting."""
        if any(not (0.0 < v <= 120.0) for v in self.speeds_deg_s):
            raise ExoappError(f"friction-sweep: speeds_deg_s {self.speeds_deg_s}: each must be in (0, 120]")
        for name, lo, hi in (
            ("segment_s", 0.5, 600.0),
            ("stroke_deg", 0.5, 45.0),
            ("smooth_s", 0.005, 1.0),
            ("settle_s", 0.0, 60.0),
            ("tail_s", 0.0, 60.0),
        ):
            x = getattr(self, name)
            if not (lo <= x <= hi):
                raise ExoappError(f"friction-sweep: {name} = {x}: must be in [{lo}, {hi}]")
        if (
            not self.joints
            or any(j not in SEA_JOINTS or j != int(j) for j in self.joints)
            or len(set(self.joints)) != len(self.joints)
        ):
            raise ExoappError(f"friction-sweep: joints {self.joints}: distinct values among 3, 4, 5")

    def half_strokes_rad(self) -> Vec:
        """Half-stroke of each level (rad)."""
        v = np.radians(self.speeds_deg_s)
        return np.minimum(math.radians(self.stroke_deg), v * self.segment_s / 4.0)

    @property
    def duration_s(self) -> float:
        """Length of the whole sweep, settle and tail included (s)."""
        v = np.radians(self.speeds_deg_s)
        period = 4.0 * self.half_strokes_rad() / v
        cycles = np.maximum(1.0, np.round(self.segment_s / period))
        return float(self.settle_s + np.sum(cycles * period) + self.tail_s + 2.0 * self.smooth_s)


def _round(xs: Sequence[float], digits: int = 6) -> list[float]:
    return [round(float(x), digits) for x in xs]


def _num(key: str, x: Any) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        raise ExoappError(f"friction-sweep: option {key}: expected a number, got {x!r}")
    return float(x)


def sweep_profile(s: SweepSettings, dt_s: float) -> tuple[Vec, Vec, Vec]:
    """Displacement from the start pose, its velocity and acceleration on the tick grid (rad, rad/s,
    rad/s²), the same for every swept joint; zero before and after the sweep."""
    v_levels = np.radians(s.speeds_deg_s)
    strokes = s.half_strokes_rad()
    n_settle = round(s.settle_s / dt_s)
    pieces = [np.zeros(n_settle)]
    for v, a in zip(v_levels, strokes, strict=True):
        period = 4.0 * a / v
        cycles = max(1.0, round(s.segment_s / period))
        n = round(cycles * period / dt_s)
        tau = np.arange(n) * dt_s
        # Triangle wave from 0 upwards, slope ±v, amplitude a: ends back at 0.
        pieces.append(a * (2.0 / math.pi) * np.arcsin(np.sin(2.0 * math.pi * tau / period)))
    n_end = round((s.tail_s + 2.0 * s.smooth_s) / dt_s)
    pieces.append(np.zeros(n_end))
    raw = np.concatenate(pieces)
    w = max(1, round(s.smooth_s / dt_s))
    box = np.full(w, 1.0 / w)
    kernel = np.convolve(box, box)
    pos = np.convolve(raw, kernel, mode="same")
    vel = np.gradient(pos, dt_s)
    acc = np.gradient(vel, dt_s)
    return pos, vel, acc


# --------------------------------------------------------------------------------------------
# Sample selection and the fit


@dataclass(frozen=True)
class FitSettings:
    """What counts as a steady sample, and how the fit weighs them."""

    v_min_rad_s: float = math.radians(1.0)  # rad/s, slower samples are left out (sticking, sgn)
    v_max_rad_s: float = math.radians(65.0)  # rad/s, faster ones too (beyond the model's range)
    acc_max_rad_s2: float = 0.5  # rad/s², samples accelerating harder are transients
    smooth_s: float = 0.051  # s, Savitzky-Golay window for the velocity and acceleration
    bins: int = 24  # speed bands for equal weighting; 0: unweighted least squares
    min_samples: int = 200  # per joint
    min_span_rad_s: float = math.radians(20.0)  # rad/s, the speeds used must span at least this


@dataclass(frozen=True)
class JointFit:
    """ζ̂ of one joint and how good it is."""

    joint: int
    abar: float  # N·m
    bbar: float  # N·m·s/rad
    cbar: float  # N·m·s²/rad²
    residual_rms_Nm: float
    samples: int
    v_min_rad_s: float
    v_max_rad_s: float

    def magnitude(self, v: Vec) -> Vec:
        """ā + b̄|q̇| + c̄q̇² (N·m along the motion)."""
        av = np.abs(v)
        return self.abar + self.bbar * av + self.cbar * av * av


def steady_samples(qd: Vec, dt_s: float, fs: FitSettings) -> tuple[Vec, Vec]:
    """Smoothed velocity and acceleration of one joint's measured q̇ (rad/s, rad/s²).

    A centred Savitzky-Golay filter (quadratic, ``fs.smooth_s`` wide) differentiates without lag,
    which is fine offline; raw differences of a noisy 1 kHz velocity would read as acceleration.
    """
    from scipy.signal import savgol_filter

    win = max(5, round(fs.smooth_s / dt_s) | 1)
    if len(qd) < win:
        return qd.astype(float), np.zeros(len(qd))
    v = savgol_filter(qd, win, 2)
    a = savgol_filter(qd, win, 2, deriv=1, delta=dt_s)
    return v, a


def select_samples(v: Vec, acc: Vec, valid: NDArray[np.bool_], fs: FitSettings) -> NDArray[np.bool_]:
    """Steady samples: in the speed range, accelerating gently, and flagged ``valid``."""
    av = np.abs(v)
    return valid & (av >= fs.v_min_rad_s) & (av <= fs.v_max_rad_s) & (np.abs(acc) <= fs.acc_max_rad_s2)


def regressor(v: Vec) -> Vec:
    """Rows of Y for the magnitude along the motion: [1, |q̇|, q̇²] (eq. 38, second line)."""
    av = np.abs(v)
    return np.column_stack([np.ones_like(av), av, av * av])


def fit_friction(
    v: Vec, tau_f: Vec, *, joint: int = 0, bins: int = 0, v_range: tuple[float, float] | None = None
) -> JointFit:
    """Least-squares ζ̂ = (ā, b̄, c̄) of one joint from velocities ``v`` (rad/s) and the signed friction
    torque ``tau_f`` (N·m, opposing the motion, as τ_j − τ_s reads it), eqs. (38)-(39).

    ``bins > 0`` weights each sample by the inverse of how many samples share its speed band (``bins``
    equal bands over ``v_range``, default the samples' range): every band then counts the same, so the
    fit is a least-squares fit over the speed *range*, not over the time spent at each speed. The
    residual RMS is the unweighted one, in N·m.
    """
    v = np.asarray(v, dtype=float)
    tau_f = np.asarray(tau_f, dtype=float)
    if v.shape != tau_f.shape or v.ndim != 1:
        raise CalibrationError(f"joint {joint}: velocity and torque must be 1-D of one length")
    if len(v) < 3:
        raise CalibrationError(f"joint {joint}: {len(v)} samples, at least 3 are needed for 3 parameters")
    f = -tau_f * np.sign(v)  # magnitude along the motion
    Y = regressor(v)
    av = np.abs(v)
    if bins > 0:
        lo, hi = v_range if v_range is not None else (float(av.min()), float(av.max()))
        edges = np.linspace(lo, hi, bins + 1)
        idx = np.clip(np.searchsorted(edges, av, side="right") - 1, 0, bins - 1)
        counts = np.bincount(idx, minlength=bins)
        sw = 1.0 / np.sqrt(counts[idx])
    else:
        sw = np.ones_like(av)
    zeta, _, rank, _ = np.linalg.lstsq(Y * sw[:, None], f * sw, rcond=None)
    if rank < 3:
        raise CalibrationError(
            f"joint {joint}: the samples do not determine ā, b̄, c̄ (rank {rank} < 3)",
            hint="the sweep must cover several distinct speeds",
        )
    res = Y @ zeta - f
    return JointFit(
        joint=joint,
        abar=float(zeta[0]),
        bbar=float(zeta[1]),
        cbar=float(zeta[2]),
        residual_rms_Nm=float(np.sqrt(np.mean(res * res))),
        samples=len(v),
        v_min_rad_s=float(av.min()),
        v_max_rad_s=float(av.max()),
    )


@dataclass(frozen=True)
class FrictionFit:
    """ζ̂ of joints 3-5 with where it came from."""

    joints: tuple[JointFit, ...]
    session: str = ""
    seed: int | None = None
    backend: str = ""
    date: str = ""
    sweep: dict[str, Any] = field(default_factory=dict)
    notes: tuple[str, ...] = ()  # what the user should know (e.g. a joint that never got fast)

    def zeta(self) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        """(ā, b̄, c̄), three values each, joints 3-5."""
        return (
            tuple(j.abar for j in self.joints),
            tuple(j.bbar for j in self.joints),
            tuple(j.cbar for j in self.joints),
        )

    def to_toml(self) -> dict[str, Any]:
        """The file ``exoapp calibrate friction`` writes (``[friction]`` is what the controller reads)."""
        abar, bbar, cbar = (_round(x) for x in self.zeta())
        fit: dict[str, Any] = {
            "model": "f = abar + bbar*|qd| + cbar*qd^2 along the motion (eq. 38), N·m, rad/s",
            "joints": [j.joint for j in self.joints],
            "residual_rms_Nm": [round(j.residual_rms_Nm, 6) for j in self.joints],
            "samples": [j.samples for j in self.joints],
            "v_min_rad_s": [round(j.v_min_rad_s, 6) for j in self.joints],
            "v_max_rad_s": [round(j.v_max_rad_s, 6) for j in self.joints],
            "session": self.session,
            "backend": self.backend,
            "date": self.date,
        }
        if self.seed is not None:
            fit["seed"] = self.seed
        if self.notes:
            fit["notes"] = list(self.notes)
        if self.sweep:
            fit["sweep"] = self.sweep
        return {
            "friction": {"abar": abar, "bbar": bbar, "cbar": cbar},
            "fit": fit,
        }


def fit_session(session_dir: Path, fs: FitSettings | None = None) -> tuple[JointFit, ...]:
    """Fit joints 3-5 from a recorded session's ``signals.parquet`` (a no-patient sweep).

    Uses τ_j − τ_s against the measured q̇, only while the mode was in control (safety state OK or
    CLAMPED), only steady samples (:func:`select_samples`).
    """
    from exoapp.sessions.readers import signals_numpy

    fs = fs or FitSettings()
    cols = ["t", "safety_state"] + [f"{g}_{j}" for j in SEA_JOINTS for g in ("qd", "tau_j", "tau_s")]
    sig = signals_numpy(session_dir, cols)
    t = sig["t"]
    if len(t) < 2:
        raise CalibrationError(f"{session_dir}: the sweep recorded {len(t)} ticks", hint="did it run?")
    dt = float(np.median(np.diff(t)))
    active = sig["safety_state"] <= 1
    out = []
    for j in SEA_JOINTS:
        qd = sig[f"qd_{j}"].astype(float)
        tau_f = sig[f"tau_j_{j}"] - sig[f"tau_s_{j}"]
        finite = np.isfinite(qd) & np.isfinite(tau_f)
        v, acc = steady_samples(np.where(finite, qd, 0.0), dt, fs)
        keep = select_samples(v, acc, active & finite, fs)
        n = int(np.count_nonzero(keep))
        if n < fs.min_samples:
            raise CalibrationError(
                f"joint {j}: {n} steady samples (need {fs.min_samples}): the joint hardly moved at a "
                f"steady {math.degrees(fs.v_min_rad_s):.0f}-{math.degrees(fs.v_max_rad_s):.0f} deg/s",
                hint="check that the joint is free to move and the sweep ran to its end",
            )
        span = float(np.ptp(np.abs(v[keep])))
        if span < fs.min_span_rad_s:
            raise CalibrationError(
                f"joint {j}: steady speeds span only {math.degrees(span):.1f} deg/s "
                f"(need {math.degrees(fs.min_span_rad_s):.0f}) to fit 3 parameters",
                hint="use more and faster speed levels (--speeds)",
            )
        out.append(
            fit_friction(
                v[keep], tau_f[keep], joint=j, bins=fs.bins, v_range=(fs.v_min_rad_s, fs.v_max_rad_s)
            )
        )
    return tuple(out)


# --------------------------------------------------------------------------------------------
# The procedure


@dataclass
class CalibrationOptions:
    """``exoapp calibrate friction``: where, how long, and what to write."""

    out: Path
    backend: str = "sim"
    seed: int = 0
    sessions_dir: Path = Path("sessions")
    sweep: SweepSettings = field(default_factory=SweepSettings)
    fit: FitSettings = field(default_factory=FitSettings)
    config: Path | None = None
    scenario: Path | None = None  # default: the shipped no-patient scenario
    overrides: dict[str, Any] = field(default_factory=dict)  # config overrides (nested dict)
    realtime: bool = False


Progress = Callable[[float, float], None]


def stop_margin_s() -> float:
    """Time the session's closing safe stop takes (s), added after the sweep."""
    from exoapp.config import AppConfig
    from exoapp.control.safety import SafetyLimits

    lim = SafetyLimits.from_config(AppConfig())
    return lim.ramp_s + lim.release_s + 0.1


def with_friction_file(overrides: Mapping[str, Any], path: str) -> dict[str, Any]:
    """Config overrides with ``controller.friction_file`` set (empty: no compensation)."""
    controller = dict(overrides.get("controller", {}))
    controller["friction_file"] = path
    return {**overrides, "controller": controller}


def calibrate_friction(opts: CalibrationOptions, progress: Progress | None = None) -> FrictionFit:
    """Run the sweep as a session, fit ζ̂ per joint, write ``opts.out`` atomically; return the fit.

    The session runs the impedance controller at the paper's gains with nobody in the robot and no
    friction compensation (``controller.friction_file`` is cleared): compensating with an earlier
    model would not change what τ_j − τ_s measures, but on the simulator it makes the joint-3 SEA
    oscillate more and so blurs the measurement (docs/control.md).
    """
    from exoapp.backends.sim.scenario import load_scenario
    from exoapp.config import dump_toml
    from exoapp.runtime.session import RunOptions, run_session

    opts.sweep.validate()
    scenario = opts.scenario or Path(SCENARIO)
    load_scenario(scenario)  # a bad scenario fails here, before a session folder exists
    overrides = with_friction_file(opts.overrides, "")
    run = RunOptions(
        mode=MODE_NAME,
        backend=opts.backend,
        duration_s=opts.sweep.duration_s + stop_margin_s(),
        seed=opts.seed,
        scenario=scenario,
        realtime=opts.realtime,
        sessions_dir=opts.sessions_dir,
        config=opts.config,
        mode_options=opts.sweep.to_options(),
        overrides=overrides,
    )
    session = run_session(run, progress=progress)
    joints = fit_session(session, opts.fit)
    top = math.radians(max(opts.sweep.speeds_deg_s))
    notes = [
        f"joint {j.joint}: steady speeds reached {math.degrees(j.v_max_rad_s):.0f} of the "
        f"{math.degrees(top):.0f} deg/s commanded; above that the fit is extrapolated"
        for j in joints
        if j.v_max_rad_s < COVERAGE_WARN * top
    ]
    result = FrictionFit(
        notes=tuple(notes),
        joints=joints,
        session=str(Path(session).resolve()),
        seed=opts.seed,
        backend=opts.backend,
        date=_dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        sweep={
            "speeds_deg_s": list(opts.sweep.speeds_deg_s),
            "segment_s": opts.sweep.segment_s,
            "stroke_deg": opts.sweep.stroke_deg,
        },
    )
    dump_toml(result.to_toml(), Path(opts.out))
    return result


# --------------------------------------------------------------------------------------------
# Checking against a known friction (simulator only)


def relative_rms_against(
    fit: Sequence[JointFit],
    a: Sequence[float],
    b: Sequence[float],
    c: Sequence[float],
    d: Sequence[float],
    *,
    v_max_rad_s: float = math.radians(60.0),
    n: int = 600,
) -> list[float]:
    """rms(fit − true)/rms(true) per joint over 0 < |q̇| ≤ v_max, the true magnitude being
    a + b·exp(−c|q̇|) + d|q̇| (eq. 38, first line). For checking a calibration on the simulator,
    whose true friction is known; the calibration itself never sees (a, b, c, d)."""
    from exoapp.backends.sim.sea import friction_magnitude

    v = np.linspace(v_max_rad_s / n, v_max_rad_s, n)
    A, B, C, D = (np.asarray(x, dtype=np.float64) for x in (a, b, c, d))
    out = []
    for k, j in enumerate(fit):
        true = friction_magnitude(v, A[k], B[k], C[k], D[k])
        err = j.magnitude(v) - true
        out.append(float(np.sqrt(np.mean(err * err)) / np.sqrt(np.mean(true * true))))
    return out
