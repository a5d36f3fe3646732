"""The paper's refinement experiments (Results, "Active Mirroring Training", Figures 16 and 17).

**Figure 16, constraint under sudden changes.** Nobody in the robot (the paper switched the
healthy-side feedback off and ran without a patient). Joint 2's desired position jumps between
values above and below a lower bound of 20° on the commanded position; the other joints hold the
start pose. Three runs, same seed:

* ``refined``: the jumps are the reference q_r of the QP (eq. 11) whose position range starts at
  20°; the controller follows the plan;
* ``unrefined``: the jumps go to the controller as they are (q_d = q_r, q̇_d = q̈_d = 0), the ablation
  of the paper's Figure 16(a);
* ``saturated``: the jumps clipped at 20° and sent as steps, for reference: a bound without a plan.

The figure of merit is the largest excursion of the measured joint 2 below 20° (deg, 0 if none)
while the mode is in control. The paper reports about 9° without refinement and 0.5° with it.

**Figure 17, a score field pulls the plan away.** Joint 1 follows a slow swing from the start pose
into adduction (q₁ > 0) and back. Before the detector exists the anomaly score is a synthetic field
of the measured position, s = s_max·σ((q₁ − q_thr)/w) (σ the logistic function), high in the
adduction region; its gradient enters the QP's s-state as ∂f/∂τ_e = −∇_q s / (w(s) K_d), the torque
that a displacement of q_d against the impedance would change (Δτ_e = −K_a Δq_d). Two runs: the
refinement with and without the s-term (w_s = 0). The figures are the peak q₁, the mean score, and
the tracking error outside the region, where the plan should again follow the target.
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from exoapp.backends.base import Sensors
from exoapp.control.impedance import weighting
from exoapp.errors import ModeError
from exoapp.modes.base import Mode, ModeContext, Reference, Worker
from exoapp.refine.planner import Refiner, plan_range

SCENARIO = "no-patient"
BOUND_DEG = 20.0  # Figure 16: lower bound on joint 2's commanded position
# (time s, joint-2 target deg): sudden changes from the 30° start, two of them 15° and 25° below.
STEPS: tuple[tuple[float, float], ...] = ((1.0, 45.0), (2.5, 5.0), (4.0, 40.0), (5.5, -5.0), (7.0, 30.0))
STEPS_DURATION_S = 9.0
# Figure 17: joint 1 swings from the start (-20°) up to +10° and back, period 8 s, twice.
SWING_AMPLITUDE_DEG = 30.0
SWING_PERIOD_S = 8.0
SWING_DURATION_S = 2 * SWING_PERIOD_S + 1.5
FIELD_THRESHOLD_DEG = 0.0  # the adduction region starts here
FIELD_WIDTH_DEG = 2.0
FIELD_S_MAX = 10.0
FIELD_S_WEIGHT = 1.0  # w_s for the field run: the paper's unit weight on s²
MODE_OPTIONS = ("experiment", "refine", "saturate", "s_term")


def field_score(q1: float) -> tuple[float, float]:
    """The synthetic score field of Figure 17 and its derivative ds/dq₁ (1/rad)."""
    x = (q1 - math.radians(FIELD_THRESHOLD_DEG)) / math.radians(FIELD_WIDTH_DEG)
    sig = 1.0 / (1.0 + math.exp(-x)) if x > -50 else 0.0
    return FIELD_S_MAX * sig, FIELD_S_MAX * sig * (1.0 - sig) / math.radians(FIELD_WIDTH_DEG)


class RefinementExperiment(Mode):
    """The two experiments as a mode: ``experiment`` = steps | field; ``refine``, ``saturate``,
    ``s_term`` choose the variant (module docstring)."""

    name: ClassVar[str] = "refinement-experiment"
    summary: ClassVar[str] = "Figures 16-17: sudden steps against a bound, or a score field on joint 1"

    @classmethod
    def check_options(cls, options: dict[str, Any]) -> None:
        unknown = sorted(set(options) - set(MODE_OPTIONS))
        if unknown:
            raise ModeError(f"refinement-experiment: unknown option(s) {', '.join(unknown)}")
        if options.get("experiment", "steps") not in ("steps", "field"):
            raise ModeError("refinement-experiment: experiment must be steps or field")

    def enter(self, ctx: ModeContext) -> None:
        o = ctx.options
        self.check_options(o)
        self.experiment = o.get("experiment", "steps")
        self.refine = bool(o.get("refine", True))
        self.saturate = bool(o.get("saturate", False))
        self.s_term = bool(o.get("s_term", True))
        self.cfg = ctx.cfg
        self.q0 = np.array(ctx.sensors.q, dtype=float)
        self.q_meas = self.q0.copy()
        lo, hi = plan_range(ctx.cfg)
        if self.experiment == "steps":
            lo[1] = math.radians(BOUND_DEG)
        self.lo, self.hi = lo, hi
        self.refiner = Refiner(ctx.cfg, self.q0, log_event=ctx.log_event, q_min=lo, q_max=hi)
        self.K_d = np.asarray(ctx.cfg.controller.K_d, dtype=float)
        self.n_p = ctx.cfg.refinement.horizon
        self.dt_plan = ctx.cfg.refinement.period_s
        self._knots = np.zeros((self.n_p, 5))
        self.score = 0.0
        if self.refine:
            ctx.add_worker(Worker("refine", self.dt_plan, self._plan))
        self.min_q2 = math.inf
        self.max_q1 = -math.inf

    def target(self, t: float, out: np.ndarray) -> np.ndarray:
        out[:] = self.q0
        if self.experiment == "steps":
            for t_k, deg in STEPS:
                if t >= t_k:
                    out[1] = math.radians(deg)
        else:
            ph = 2.0 * math.pi * t / SWING_PERIOD_S
            out[0] = self.q0[0] + math.radians(SWING_AMPLITUDE_DEG) * 0.5 * (1.0 - math.cos(ph))
        return out

    def _plan(self, t: float) -> None:
        for i in range(self.n_p):
            self.target(t + (i + 1) * self.dt_plan, self._knots[i])
        s0, grad = 0.0, None
        w = 1.0
        if self.experiment == "field":
            s0, ds_dq1 = field_score(float(self.q_meas[0]))
            self.score = s0
            w = weighting(s0, self.cfg.controller)
            if self.s_term:
                grad = np.zeros(5)
                grad[0] = -ds_dq1 / (w * self.K_d[0])
        self.refiner.replan(t, self._knots, s0=s0 if self.s_term else 0.0, grad_tau_e=grad, w=w)

    def step(self, t: float, sensors: Sensors, ref: Reference) -> None:
        self.q_meas[:] = sensors.q
        self.target(t, ref.q_r)
        if self.refine:
            self.refiner.sample(t, ref)
        else:
            ref.q_d[:] = ref.q_r
            if self.saturate:
                np.clip(ref.q_d, self.lo, self.hi, out=ref.q_d)
            ref.qd_d[:] = 0.0
            ref.qdd_d[:] = 0.0
        if self.experiment == "field":
            ref.anomaly_score = field_score(float(sensors.q[0]))[0]
        self.min_q2 = min(self.min_q2, float(sensors.q[1]))
        self.max_q1 = max(self.max_q1, float(sensors.q[0]))

    def exit(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "experiment": self.experiment,
            "refine": self.refine,
            "saturate": self.saturate,
            "s_term": self.s_term,
        }
        if self.refine:
            out["refinement"] = self.refiner.summary()
        return {"refinement_experiment": out}


def _run(
    options: dict[str, Any], duration_s: float, seed: int, root: Path, overrides: dict[str, Any]
) -> Path:
    from exoapp.runtime.session import RunOptions, run_session

    return run_session(
        RunOptions(
            mode=RefinementExperiment,
            scenario=SCENARIO,  # type: ignore[arg-type]
            duration_s=duration_s,
            seed=seed,
            realtime=False,
            sessions_dir=root,
            mode_options=options,
            overrides=overrides,
        )
    )


def _in_control(session: Path, cols: list[str]) -> dict[str, np.ndarray]:
    from exoapp.sessions.readers import signals_numpy

    sig = signals_numpy(session, ["t", "safety_state", *cols])
    keep = sig["safety_state"] <= 1
    return {k: v[keep] for k, v in sig.items()}


def steps_excursion_deg(session: Path) -> dict[str, float]:
    """Largest excursion of measured q₂ (and of q_d,2) below the bound, deg (0 if none)."""
    s = _in_control(session, ["q_2", "q_d_2"])
    b = math.radians(BOUND_DEG)
    return {
        "excursion_deg": max(0.0, math.degrees(b - float(s["q_2"].min()))),
        "command_excursion_deg": max(0.0, math.degrees(b - float(s["q_d_2"].min()))),
        "min_q2_deg": math.degrees(float(s["q_2"].min())),
    }


def field_figures(session: Path) -> dict[str, float]:
    s = _in_control(session, ["q_1", "q_r_1", "anomaly_score"])
    inside = s["q_r_1"] > math.radians(FIELD_THRESHOLD_DEG - 3 * FIELD_WIDTH_DEG)
    e = s["q_1"] - s["q_r_1"]
    out = ~inside & (s["t"] > 0.5)
    return {
        "peak_q1_deg": math.degrees(float(s["q_1"].max())),
        "peak_target_deg": math.degrees(float(s["q_r_1"].max())),
        "mean_score": float(np.mean(s["anomaly_score"])),
        "max_score": float(np.max(s["anomaly_score"])),
        "rmse_outside_region_deg": math.degrees(float(np.sqrt(np.mean(e[out] ** 2))))
        if out.any()
        else math.nan,
    }


def run(
    *, seed: int = 0, sessions_dir: Path | None = None, progress: Callable[[str], None] | None = None
) -> dict[str, Any]:
    """Both experiments; returns the figures of every run and the session folders."""
    say = progress or (lambda m: None)
    tmp = None
    if sessions_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="exoapp-eval-refinement-")
        sessions_dir = Path(tmp.name)
    try:
        fig16: dict[str, Any] = {}
        for label, opts in (
            ("refined", {"experiment": "steps", "refine": True}),
            ("unrefined", {"experiment": "steps", "refine": False}),
            ("saturated", {"experiment": "steps", "refine": False, "saturate": True}),
        ):
            say(f"figure 16: {label}")
            p = _run(opts, STEPS_DURATION_S, seed, sessions_dir, {})
            fig16[label] = {**steps_excursion_deg(p), "session": str(p)}
        fig17: dict[str, Any] = {}
        for label, s_term in (("with_score", True), ("without_score", False)):
            say(f"figure 17: {label}")
            p = _run(
                {"experiment": "field", "refine": True, "s_term": s_term},
                SWING_DURATION_S,
                seed,
                sessions_dir,
                {"refinement": {"s_weight": FIELD_S_WEIGHT}},
            )
            fig17[label] = {**field_figures(p), "session": str(p)}
        return {
            "seed": seed,
            "figure16": {
                "bound_deg": BOUND_DEG,
                "steps": [list(s) for s in STEPS],
                "paper": {"refined_excursion_deg": 0.5, "unrefined_excursion_deg": 9.0},
                **fig16,
            },
            "figure17": {
                "field": {
                    "threshold_deg": FIELD_THRESHOLD_DEG,
                    "width_deg": FIELD_WIDTH_DEG,
                    "s_max": FIELD_S_MAX,
                    "s_weight": FIELD_S_WEIGHT,
                },
                **fig17,
            },
            "kept_sessions": tmp is None,
        }
    finally:
        if tmp is not None:
            tmp.cleanup()
