"""The refinement as the control task sees it: a plan made beside the tick, sampled inside it.

A mode that refines its reference owns a :class:`Refiner`. Its worker (``exoapp.modes.base.Worker``
at ``refinement.period_s``) calls :meth:`Refiner.replan` with the reference at the next N_p knots;
the tick calls :meth:`Refiner.sample`, which interpolates q_d, q̇_d, q̈_d from the newest plan (constant
acceleration between knots: the exact discretization the QP plans with). Plans are immutable and
swapped by one attribute assignment, so the tick never waits for the planner and never sees half a
plan. Each plan starts from the previous plan's state at its start time, so q_d and q̇_d are
continuous across replans.

Failures: a solve that piqp does not report solved is replaced by a braking plan (decelerate at the
acceleration bound to rest, then hold) and logged as ``refine.failed`` with piqp's status; after
``refinement.max_failures`` failures in a row the worker raises :class:`RefinementError`, which the
loop turns into a safe stop. A planner that falls behind is covered by the plan itself: past its last
knot a plan brakes to rest.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from exoapp.config import AppConfig
from exoapp.errors import ConfigError, ExoappError
from exoapp.modes.base import Reference
from exoapp.refine.qp import Plan, RefinementQP, brake_plan, hold_plan
from exoapp.sessions.summary import LogHistogram

Vec = NDArray[np.float64]


class RefinementError(ExoappError):
    """The refinement QP failed too often in a row: the session stops safely."""


def plan_range(cfg: AppConfig) -> tuple[Vec, Vec]:
    """The plan's position range (rad): ``refinement.q_min_deg/q_max_deg`` if given, else the
    session range less the safety wall's margin, so plans never lean on the virtual wall. A given
    range may only tighten the session range."""
    rc = cfg.refinement
    lo_s = np.radians(cfg.robot.q_min_deg)
    hi_s = np.radians(cfg.robot.q_max_deg)
    margin = math.radians(cfg.safety.soft_margin_deg)
    lo = np.radians(rc.q_min_deg) if rc.q_min_deg else lo_s + margin
    hi = np.radians(rc.q_max_deg) if rc.q_max_deg else hi_s - margin
    return check_range(lo, hi, lo_s, hi_s, "refinement.q_min_deg/q_max_deg")


def check_range(lo: Vec, hi: Vec, lo_s: Vec, hi_s: Vec, key: str) -> tuple[Vec, Vec]:
    """(lo, hi) as 5-vectors inside [lo_s, hi_s] with lo < hi, or a ConfigError naming ``key``."""
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    if lo.shape != (5,) or hi.shape != (5,):
        raise ConfigError(key, f"expected 5 values each, got {lo.size} and {hi.size}")
    lo = np.where(np.isnan(lo), lo_s, lo)
    hi = np.where(np.isnan(hi), hi_s, hi)
    tol = 1e-9
    bad = np.flatnonzero((lo < lo_s - tol) | (hi > hi_s + tol))
    if bad.size:
        j = int(bad[0])
        raise ConfigError(
            key,
            f"joint {j + 1}: [{math.degrees(lo[j]):.1f}, {math.degrees(hi[j]):.1f}] deg is wider than the "
            f"session range [{math.degrees(lo_s[j]):.1f}, {math.degrees(hi_s[j]):.1f}] deg",
            hint="a plan range may only tighten the robot's range",
        )
    bad = np.flatnonzero(lo >= hi)
    if bad.size:
        j = int(bad[0])
        raise ConfigError(
            key, f"joint {j + 1}: lower end {math.degrees(lo[j]):.1f} deg is not below the upper"
        )
    return lo, hi


class Refiner:
    """Eq. (11) beside the control task; ``sample`` is the tick's side, ``replan`` the worker's."""

    def __init__(
        self,
        cfg: AppConfig,
        q0: Vec,
        *,
        log_event: Callable[..., None],
        q_min: Vec | None = None,
        q_max: Vec | None = None,
        enabled: bool | None = None,
    ) -> None:
        rc = cfg.refinement
        self.cfg = cfg
        self.enabled = rc.enabled if enabled is None else enabled
        lo, hi = plan_range(cfg)
        self.q_min = lo if q_min is None else np.asarray(q_min, dtype=float)
        self.q_max = hi if q_max is None else np.asarray(q_max, dtype=float)
        self.a_max = np.asarray(rc.qdd_max_rad_s2, dtype=float)
        self.v_max = np.asarray(rc.qd_max_rad_s, dtype=float)
        for name, v in (("qd_max_rad_s", self.v_max), ("qdd_max_rad_s2", self.a_max)):
            if v.shape != (5,):
                raise ConfigError(f"refinement.{name}", f"expected 5 values, got {v.size}")
        self.qp = RefinementQP(
            rc,
            q_min=self.q_min,
            q_max=self.q_max,
            v_max=self.v_max,
            a_max=self.a_max,
            C_d=np.asarray(cfg.controller.C_d),
            K_d=np.asarray(cfg.controller.K_d),
        )
        self.log_event = log_event
        self.plan: Plan = hold_plan(0.0, np.asarray(q0, dtype=float), self.a_max, rc)
        self.failures_in_row = 0
        self.n_plans = 0
        self.n_failed = 0
        self.slack_max_rad = 0.0
        self.solve_hist = LogHistogram()
        self._q0 = np.zeros(5)
        self._v0 = np.zeros(5)
        self._a0 = np.zeros(5)

    # ------------------------------------------------------------------ the worker's side
    def replan(
        self, t: float, q_r: Vec, *, s0: float = 0.0, grad_tau_e: Vec | None = None, w: float = 1.0
    ) -> Plan:
        """Plan from the current plan's state at t toward ``q_r`` ((N_p, 5) rad at t + iΔt)."""
        q0, v0, a0 = self._q0, self._v0, self._a0
        self.plan.sample(t, q0, v0, a0)
        if not np.all(np.isfinite(q_r)):
            raise RefinementError(
                "refinement: the reference holds NaN or inf", hint="check the mode's source"
            )
        plan = self.qp.solve(t, q0, v0, q_r, s0=s0, grad_tau_e=grad_tau_e, w=w)
        self.n_plans += 1
        if plan is None:
            self.n_failed += 1
            self.failures_in_row += 1
            status = self.qp.last_status
            plan = brake_plan(t, q0.copy(), v0.copy(), self.a_max, self.cfg.refinement, f"braking ({status})")
            if self.failures_in_row == 1:
                self.log_event("refine.failed", f"QP not solved ({status}); braking to rest", status=status)
            if self.failures_in_row >= self.cfg.refinement.max_failures:
                self.plan = plan
                raise RefinementError(
                    f"refinement QP failed {self.failures_in_row} times in a row (last: {status})",
                    hint="check the plan range and limits (docs/refinement.md)",
                )
        else:
            if self.failures_in_row:
                self.log_event("refine.recovered", f"QP solved again after {self.failures_in_row} failures")
            self.failures_in_row = 0
            self.solve_hist.add(plan.solve_s)
            if plan.slack_rad > 1e-4 and plan.slack_rad > 2.0 * self.slack_max_rad:
                self.log_event(
                    "refine.slack",
                    f"plan accepts {math.degrees(plan.slack_rad):.2f} deg beyond its range",
                    slack_deg=math.degrees(plan.slack_rad),
                )
            self.slack_max_rad = max(self.slack_max_rad, plan.slack_rad)
        self.plan = plan
        return plan

    # ------------------------------------------------------------------ the tick's side
    def sample(self, t: float, ref: Reference) -> None:
        """Write the newest plan's q_d, q̇_d, q̈_d at t into ``ref`` (no allocation)."""
        self.plan.sample(t, ref.q_d, ref.qd_d, ref.qdd_d)

    def summary(self) -> dict[str, Any]:
        h = self.solve_hist
        return {
            "enabled": self.enabled,
            "plans": self.n_plans,
            "failed": self.n_failed,
            "slack_max_deg": math.degrees(self.slack_max_rad),
            "solve_p50_us": h.percentile(50) * 1e6 if h.n else None,
            "solve_p99_us": h.percentile(99) * 1e6 if h.n else None,
            "solve_max_us": h.max * 1e6 if h.n else None,
            "range_deg": [np.degrees(self.q_min).round(3).tolist(), np.degrees(self.q_max).round(3).tolist()],
        }


def bench_qp(n: int = 2000, seed: int = 0) -> dict[str, Any]:
    """Cost of one refinement update + solve (µs) on a realistic sequence: plans that follow a
    moving reference through the whole range, with jumps past the bounds that make constraints
    active, each plan starting from the previous plan's next knot (as the mirroring worker does)."""
    import time

    cfg = AppConfig()
    lo, hi = plan_range(cfg)
    r = Refiner(cfg, 0.5 * (lo + hi), log_event=lambda *a, **k: None)
    rng = np.random.default_rng(seed)
    dt = cfg.refinement.period_s
    n_p = cfg.refinement.horizon
    centre, span = 0.5 * (lo + hi), 0.5 * (hi - lo)
    phase = rng.uniform(0, 2 * math.pi, 5)
    knots = np.empty((n_p, 5))
    times = np.empty(n)
    for k in range(n):
        t = k * dt
        for i in range(n_p):
            knots[i] = centre + 1.1 * span * np.sin(2 * math.pi * (t + (i + 1) * dt) / 4.0 + phase)
        if k % 150 < 20:  # a sudden change past a bound every 1.5 s
            knots[:, 1] = lo[1] - 0.2
        t0 = time.perf_counter()
        r.replan(t, knots)
        times[k] = time.perf_counter() - t0
    return {
        "p50_us": float(np.percentile(times, 50) * 1e6),
        "p99_us": float(np.percentile(times, 99) * 1e6),
        "joints": 5,
        "horizon": n_p,
        "failed": r.n_failed,
    }
