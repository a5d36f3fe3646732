"""``passive``: passive following training with ProMP references individualized per patient.

The paper's "Passive Training Mode" (Reference Generation, eqs. 28-37, Algorithm 3) on its task:
raise the arm to a fixed point with joints 1, 2 and 4, lifting for ``passive.lift_s`` (3.5 s),
then lowering back along the same path for ``passive.lower_s``, repeating. The other joints hold
the start pose. One cycle = one repetition = one iteration of Algorithm 3::

    ProMP of the healthy demonstrations (exoapp.promp.demos, model)  -- conditioned on the start pose
      -> sample ω, q_r(t) = Φ_t ω for the lift (line 10-11), the lift reversed for the lowering
      -> refinement QP (eq. 11) every refinement.period_s -> q_d, q̇_d, q̈_d  (or q_d = q_r: refine=false)
      -> impedance controller
      -> at the end of the lift: cost S (eq. 33) from q_d − q and the score, ω fitted to the lift's
         q_d (35, option fit), the distribution updated (34, 36, 37)   exoapp.promp.individualize

A session runs, in order: one warm-up cycle of the original assistance, not measured (the arm's
weight loads the robot when it is enabled: that transient is not the assistance's doing);
``passive.eval_repetitions`` cycles of the *original assistance* (the
demonstrations' mean, conditioned on the start pose, played without refinement: the normalization
base of Figure 20; they also fix the score scale of eq. 33 for this patient); the exploration and
improvement repetitions of Algorithm 3 with its restarts; ``eval_repetitions`` cycles of the
individualized assistance (the kept distribution's mean, with refinement if on); then that
assistance repeated until the session ends, or, with ``stop_when_done``, the session ends
(``ModeContext.request_stop``) at the end of the cycle in which the individualized assistance
has been measured, with the arm back at the start. A resumed patient profile skips what is done.

The anomaly score s: the live detector's (``ctx.detector.score`` and ``grad_tau_e``) when one runs;
else, with ``score=proxy``, a stand-in computed from the measured interaction torque on the task
joints, s = Σ_j ((τ_e,j − τ̄_e,j)/τ_ref)² with τ̄_e its moving average over 0.5 s and
∂s/∂τ_e = 2(τ_e − τ̄_e)/τ_ref²: how fast the torque the arm puts on the robot changes (the spastic
catch, resistance to quick movement), not its steady weight. docs/passive.md says what this does
and does not stand for. Else s = 0 (``score=auto`` without a detector, as the issue prescribes).
In the cost the score is scaled to the tracking error's magnitude: (c·s)² with
c² = mean‖e‖²_Q / mean s² over the original assistance's lifts, fixed in the profile from the
first session on.

Options (``--option key=value``): ``patient`` (profile id; ``exoapp run --patient ID``), ``refine``
(default ``refinement.enabled``), ``seed`` (sampling seed; default: the session's), ``score``
(``auto`` | ``proxy`` | ``none``), ``proxy_tau_Nm`` (τ_ref, default 1 N·m), ``fit`` (the trajectory
eq. 35 is fitted to, i.e. what the cost S is attached to in (36)-(37): ``desired`` (default), the
q_d the robot was asked to follow, i.e. the refined plan (= q_r without refinement), so the
distribution takes in what refinement made of each reference; ``reference``, the sampled q_r = Φω
itself, whose cost S(q_r) it is (eq. 34's q_r^(i), and the Appendix's eq. 58, the weighted
expectation of the sampled q_r); ``measured``, the patient's actual q; docs/passive.md,
"Choices"), ``stop_when_done`` (end the session once the individualized
assistance has been measured; default false: train on with it until the session's end),
``planner`` (where the refinement QP runs: ``auto``, the default, a worker process under
``--realtime`` and inline under ``--fast``; or ``process`` | ``thread``; exoapp.refine.process).
"""

from __future__ import annotations

import datetime as _dt
import math
from pathlib import Path
from typing import Any

import numpy as np

from exoapp.backends.base import Sensors
from exoapp.config import AppConfig
from exoapp.control.impedance import weighting
from exoapp.errors import DataError, ExoappError, ModeError
from exoapp.modes.base import Mode, ModeContext, Reference, Worker
from exoapp.promp.individualize import Individualizer, Settings
from exoapp.promp.model import ProMP, basis, fit_weights
from exoapp.promp.profile import PatientProfile, ProfileError, check_id, profiles_root
from exoapp.refine.planner import Refiner
from exoapp.refine.process import PlanFeed, process_lead_s, refine_mailboxes
from exoapp.refine.qp import hold_plan
from exoapp.runtime.worker_proc import ProcessWorker

OPTIONS = ("patient", "refine", "seed", "score", "proxy_tau_Nm", "fit", "stop_when_done", "planner")
PLANNERS = ("auto", "process", "thread")
FITS = ("desired", "reference", "measured")
SCORES = ("auto", "proxy", "none")
PROXY_TC_S = 0.5  # s, time constant of the proxy score's moving average
MIN_IN_CONTROL = 0.99  # a lift counts only if the mode drove this fraction of its ticks


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


class _Cycle:
    """One repetition's reference, precomputed at tick resolution for the lift (immutable)."""

    def __init__(
        self, kind: str, omega: np.ndarray, refine: bool, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray
    ) -> None:
        self.kind = kind  # warmup | baseline | learn | final | train
        self.omega = omega
        self.refine = refine
        self.q, self.qd, self.qdd = q, qd, qdd  # (n_lift + 1, n_task) rad, rad/s, rad/s²


class PassiveMode(Mode):
    name = "passive"
    summary = "passive following: a ProMP reference individualized per patient (Algorithm 3)"

    @classmethod
    def check_options(cls, options: dict[str, Any]) -> None:
        unknown = sorted(set(options) - set(OPTIONS))
        if unknown:
            raise ModeError(
                f"passive: unknown option(s) {', '.join(unknown)}", hint=f"known: {', '.join(OPTIONS)}"
            )
        if "patient" in options:
            try:
                check_id(str(options["patient"]))
            except ProfileError as e:
                raise ModeError(f"passive: option patient: {e.message}", hint=e.hint) from None
        if "refine" in options and not isinstance(options["refine"], bool):
            raise ModeError(f"passive: option refine: expected true or false, got {options['refine']!r}")
        if "seed" in options and (isinstance(options["seed"], bool) or not isinstance(options["seed"], int)):
            raise ModeError(f"passive: option seed: expected an integer, got {options['seed']!r}")
        if options.get("score", "auto") not in SCORES:
            raise ModeError(f"passive: option score: expected one of {', '.join(SCORES)}")
        if "proxy_tau_Nm" in options:
            x = options["proxy_tau_Nm"]
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not 0 < x <= 100:
                raise ModeError(f"passive: option proxy_tau_Nm: expected a number in (0, 100], got {x!r}")
        if options.get("planner", "auto") not in PLANNERS:
            raise ModeError(f"passive: option planner: expected one of {', '.join(PLANNERS)}")
        if options.get("fit", "desired") not in FITS:
            raise ModeError(f"passive: option fit: expected one of {', '.join(FITS)}")
        if "stop_when_done" in options and not isinstance(options["stop_when_done"], bool):
            raise ModeError(
                f"passive: option stop_when_done: expected true or false, got {options['stop_when_done']!r}"
            )

    # ------------------------------------------------------------------ setup
    def prepare(self, cfg: AppConfig, options: dict[str, Any], sessions_dir: Path | None = None) -> None:
        """Read the patient's profile before the session folder exists, so that a damaged one
        stops the run with one line and nothing written. The profiles live beside the sessions
        (``exoapp.promp.profile.profiles_root``), wherever ``--sessions`` puts them."""
        self.sessions_dir = sessions_dir
        self._read_profile(cfg, options)

    def _read_profile(self, cfg: AppConfig, o: dict[str, Any]) -> None:
        """The profile (``self.profile``) and, when it holds an individualization, that state
        checked against the config (``self._resumed``); a fresh profile for a new patient."""
        pc = cfg.passive
        self.patient = str(o["patient"]) if "patient" in o else None
        self.profiles_dir = profiles_root(pc.profiles_dir, getattr(self, "sessions_dir", None))
        self.profile: PatientProfile | None = None
        self._resumed: Individualizer | None = None
        self._profile_read = True
        if self.patient is None:
            return
        try:
            self.profile = PatientProfile.load(self.profiles_dir, self.patient)
        except ProfileError as e:
            if "no profile" not in e.message:
                raise ModeError(f"passive: {e.message}", hint=e.hint) from None
            self.profile = PatientProfile(self.patient, created=_now())
            return
        if self.profile.state is None:
            return
        try:
            ind = Individualizer.from_dict(self.profile.state)
        except (KeyError, TypeError, ValueError) as e:
            raise ModeError(f"passive: the profile of {self.patient} is damaged ({e})") from None
        if ind.prior.n_joints != len(pc.joints) or ind.prior.n_basis != pc.n_basis:
            raise ModeError(
                f"passive: the profile of {self.patient} has {ind.prior.n_joints} joints x "
                f"{ind.prior.n_basis} bases, the config {len(pc.joints)} x {pc.n_basis}",
                hint="use the config the profile was made with",
            )
        self._resumed = ind

    def enter(self, ctx: ModeContext) -> None:
        o = ctx.options
        self.check_options(o)
        cfg = ctx.cfg
        pc = cfg.passive
        self.cfg, self.pc = cfg, pc
        self.dt = ctx.dt_s
        self.log_event = ctx.log_event
        self.detector = ctx.detector
        self.in_control = ctx.in_control
        self.refine = bool(o.get("refine", cfg.refinement.enabled))
        self.score_src = str(o.get("score", "auto"))
        if self.detector is not None and self.score_src != "none":
            self.score_src = "detector"
        elif self.score_src == "auto":
            self.score_src = "none"
        self.tau_ref = float(o.get("proxy_tau_Nm", 1.0))
        self.fit_to = str(o.get("fit", "desired"))
        self.stop_when_done = bool(o.get("stop_when_done", False))
        self.request_stop = ctx.request_stop
        self.rng = np.random.default_rng(int(o["seed"])) if "seed" in o else ctx.rng
        if any(j not in (1, 2, 3, 4, 5) for j in pc.joints) or len(set(pc.joints)) != len(pc.joints):
            raise ModeError(f"passive: passive.joints {pc.joints}: expected distinct joints among 1-5")
        if len(pc.q_weight) != len(pc.joints):
            raise ModeError(f"passive: passive.q_weight needs {len(pc.joints)} values, one per task joint")
        self.J = np.array([j - 1 for j in pc.joints])
        self.Q = np.asarray(pc.q_weight, dtype=float)
        self.q0 = np.array(ctx.sensors.q, dtype=float)
        self.n_lift = round(pc.lift_s / self.dt)
        self.n_lower = round(pc.lower_s / self.dt)
        self.n_cycle = self.n_lift + self.n_lower
        self.T_cycle = self.n_cycle * self.dt
        self.scale = pc.lift_s / pc.lower_s  # the lowering's speed relative to the lift
        self.phi, self.dphi, self.ddphi = basis(
            np.linspace(0, 1, self.n_lift + 1), pc.n_basis, pc.basis_width
        )

        # The patient's profile (read by prepare(), before the session folder exists), or a fresh
        # start from the demonstrations.
        if not getattr(self, "_profile_read", False):  # enter() called without prepare()
            self._read_profile(cfg, o)
        resumed = self._resumed is not None
        start = self.q0[self.J]
        if resumed:
            assert self._resumed is not None
            self.ind = self._resumed
            moved = math.degrees(float(np.max(np.abs(self.ind.start - start))))
            if moved > 5.0:
                ctx.log_event("passive.start_moved", f"start pose {moved:.1f} deg from last session's")
            self.ind.start = start
            self._check_segments(ctx)
        else:
            try:
                from exoapp.promp.demos import raise_arm_demos

                demos = raise_arm_demos(pc.joints, pc.grid, pc.demo_task)
            except DataError as e:
                raise ModeError(
                    f"passive: no demonstrations ({e.message})",
                    hint="the UE-ADL dataset is needed (docs/data.md)",
                ) from None
            settings = Settings.from_config(pc)
            prior = ProMP.fit(
                demos, pc.lift_s, pc.n_basis, ridge=pc.ridge, cov_reg=settings.cov_reg, width=pc.basis_width
            )
            self.ind = Individualizer(prior=prior, settings=settings, start=start, grid=pc.grid)
        self.start_state = self.ind.to_dict() if resumed else None
        self.start_mu = self.ind.current().mu.copy()
        self.start_k = self.ind.k
        self.start_phase = self.ind.phase
        self.c_score = self.profile.score_scale if (self.profile is not None and resumed) else None
        # The cycle plan: the original assistance first in a fresh profile, then Algorithm 3.
        self.n_eval = pc.eval_repetitions
        self.warmup_left = 1  # the first repetition after enabling carries the start transient
        self.baseline_left = 0 if resumed else self.n_eval
        self.final_left = self.n_eval
        self.cycles: list[dict[str, Any]] = []
        self.repetitions = 0
        self._base_e2: list[float] = []  # mean ‖e‖²_Q and mean s² of each original-assistance lift
        self._base_s2: list[float] = []
        self.measured = False  # the individualized assistance's last lift has been measured
        self.stop_reason: str | None = None

        # Per-lift records (tick side writes, worker side reads after the lift).
        m = self.n_lift + 1
        self.r_q = np.zeros((m, len(self.J)))
        self.r_qd = np.zeros((m, len(self.J)))
        self.r_s = np.zeros(m)
        self.r_ok = np.zeros(m, dtype=bool)
        self.score = 0.0
        self.grad = np.zeros(5)
        self._tau = np.zeros(len(self.J))
        self._g = np.zeros(5)
        self._tau_bar = np.array(ctx.sensors.tau_e, dtype=float)[self.J]
        self.cycle_index = -1
        self.processed = True
        self.cur = self._next_cycle()
        self.pending: _Cycle | None = None

        # The refinement QP: inline under --fast (a seed gives the same session bit for bit), in a
        # worker process under --realtime, since piqp holds the GIL through a solve and a planner
        # thread delays the tick (exoapp.refine.process). The worker thread computes the
        # reference at the next knots either way.
        self.refiner: Refiner | None = None
        self.proc: ProcessWorker | None = None
        self.feed: PlanFeed | None = None
        self.lead_s = 0.0
        if self.refine:
            self.n_knots = cfg.refinement.horizon
            self.dt_plan = cfg.refinement.period_s
            self._knots = np.zeros((self.n_knots, 5))
            how = str(o.get("planner", "auto"))
            if how == "process" or (how == "auto" and ctx.realtime):
                from exoapp.config import to_dict

                inbox, outbox = refine_mailboxes(self.n_knots)
                self.proc = ProcessWorker(
                    "passive-plan",
                    "exoapp.refine.process:refine_worker_factory",
                    {"cfg": to_dict(cfg), "q0": self.q0.tolist()},
                    inbox,
                    outbox,
                    self.dt_plan,
                    ctx.log_event,
                )
                a_max = np.asarray(cfg.refinement.qdd_max_rad_s2, dtype=float)
                # The process's plan reaches the tick late: it is planned from this far ahead and
                # taken at its start (exoapp.refine.process.PlanFeed).
                self.lead_s = process_lead_s(cfg)
                self.feed = PlanFeed(
                    self.proc,
                    hold_plan(0.0, self.q0, a_max, cfg.refinement),
                    tick_s=self.dt,
                    lead_s=self.lead_s,
                )
            else:
                self.refiner = Refiner(cfg, self.q0, log_event=ctx.log_event)
        ctx.add_worker(Worker("passive-plan", cfg.refinement.period_s, self._work))
        how = f"resumed at {self.ind.phase} k={self.ind.k}" if resumed else "new"
        ctx.log_event(
            "mode.passive",
            f"patient {self.patient or '-'} ({how}), "
            f"refine {self.refine} ({self._planner_kind()}), score {self.score_src}, "
            f"cycle {self.T_cycle:.1f} s",
            patient=self.patient,
            resumed=resumed,
        )

    def _planner_kind(self) -> str:
        if self.proc is not None:
            return "process"
        return "inline/thread" if self.refiner is not None else "none"

    def _check_segments(self, ctx: ModeContext) -> None:
        seg = self.profile.segments_m if self.profile else {}
        r = self.cfg.robot
        for k, v in (("upper_arm_m", r.upper_arm_m), ("forearm_m", r.forearm_m)):
            if k in seg and abs(seg[k] - v) > 0.005:
                ctx.log_event(
                    "passive.segments_changed",
                    f"{k} is {v:.3f} m, the profile's {seg[k]:.3f} m: check the robot's adjustment",
                )

    # ------------------------------------------------------------------ references
    def _make_cycle(self, kind: str, omega: np.ndarray, refine: bool) -> _Cycle:
        w = omega.reshape(len(self.J), -1).T  # (D, n_task)
        T = self.pc.lift_s
        return _Cycle(kind, omega, refine, self.phi @ w, (self.dphi @ w) / T, (self.ddphi @ w) / T**2)

    def _next_cycle(self) -> _Cycle:
        if self.warmup_left > 0:
            self.warmup_left -= 1
            return self._make_cycle("warmup", self.ind.original(), False)
        if self.baseline_left > 0:
            self.baseline_left -= 1
            return self._make_cycle("baseline", self.ind.original(), False)
        if self.ind.phase != "done":
            return self._make_cycle("learn", self.ind.propose(self.rng), self.refine)
        if self.final_left > 0:
            self.final_left -= 1
            return self._make_cycle("final", self.ind.propose(self.rng), self.refine)
        return self._make_cycle("train", self.ind.propose(self.rng), self.refine)

    def _ref_at(
        self, cyc: _Cycle, i: int, q: np.ndarray, qd: np.ndarray | None, qdd: np.ndarray | None
    ) -> None:
        """The reference at tick i of a cycle, on the task joints (others: the start pose)."""
        J = self.J
        if i <= self.n_lift:
            q[J] = cyc.q[i]
            if qd is not None and qdd is not None:
                qd[J] = cyc.qd[i]
                qdd[J] = cyc.qdd[i]
        else:
            u = (i - self.n_lift) / self.n_lower  # 0 → 1 over the lowering
            j = min(self.n_lift, max(0, round(self.n_lift * (1.0 - u))))
            q[J] = cyc.q[j]
            if qd is not None and qdd is not None:
                qd[J] = -self.scale * cyc.qd[j]
                qdd[J] = self.scale**2 * cyc.qdd[j]

    # ------------------------------------------------------------------ the worker
    def _work(self, t: float) -> None:
        if not self.processed and self._tick_in_cycle(t) > self.n_lift:
            self._process_lift()
        if self.refine:
            t0 = t + self.lead_s  # the plan's start: now inline, ahead for a planner process
            k0 = round(t0 / self.dt)
            for i in range(self.n_knots):
                k = k0 + round((i + 1) * self.dt_plan / self.dt)
                c, idx = divmod(k, self.n_cycle)
                cyc = self.cur if c <= self.cycle_index or self.pending is None else self.pending
                self._knots[i] = self.q0
                self._ref_at(cyc, idx, self._knots[i], None, None)
            s0, grad = 0.0, None
            if self.score_src in ("detector", "proxy"):
                s0, grad = self.score, self.grad
            w = weighting(
                float(self.detector.score) if self.detector is not None else 0.0, self.cfg.controller
            )
            if self.proc is None:
                assert self.refiner is not None
                self.refiner.replan(t0, self._knots, s0=s0, grad_tau_e=grad, w=w)
                return
            f = self.proc.inbox.begin()  # the planner process reads a consistent copy (seqlock)
            f["t"][0] = t0
            f["knots"][...] = self._knots
            f["s0"][0] = s0
            f["has_grad"][0] = 0.0 if grad is None else 1.0
            if grad is not None:
                f["grad"][...] = grad
            f["w"][0] = w
            self.proc.inbox.end()

    def _tick_in_cycle(self, t: float) -> int:
        return round(t / self.dt) - max(self.cycle_index, 0) * self.n_cycle

    def _process_lift(self) -> None:
        """End of a lift: cost (33), fit (35), Algorithm 3's update, the next cycle's reference."""
        self.processed = True
        cyc = self.cur
        ok = self.r_ok
        if cyc.kind == "warmup":
            self.pending = self._next_cycle()
            return
        if ok.mean() < MIN_IN_CONTROL:
            self.log_event("passive.lift_skipped", f"cycle {self.cycle_index}: the mode was not in control")
            self.pending = (
                self._next_cycle()
                if cyc.kind != "learn"
                else self._make_cycle(cyc.kind, cyc.omega, cyc.refine)
            )
            return
        e = self.r_qd - self.r_q
        e2 = (e**2 * self.Q).sum(axis=1)
        s = self.r_s
        dt = self.dt
        rmse_deg = math.degrees(math.sqrt(float(np.mean(e**2))))
        row: dict[str, Any] = {
            "cycle": self.cycle_index,
            "kind": cyc.kind,
            "refine": cyc.refine,
            "rmse_deg": rmse_deg,
            "score": float(np.mean(s)),
        }
        if cyc.kind == "baseline" and self.c_score is None:
            # The score's scale (eq. 33): over the original assistance's lifts of a fresh profile,
            # (c·s)² has the tracking term's mean. Fixed once the last of them is measured.
            self._base_e2.append(float(np.mean(e2)))
            self._base_s2.append(float(np.mean(s**2)))
            if self.baseline_left == 0:
                ms2 = float(np.mean(self._base_s2))
                self.c_score = math.sqrt(float(np.mean(self._base_e2)) / ms2) if ms2 > 0 else 0.0
        c = self.c_score if self.c_score is not None else 0.0
        cost = float(np.sum(e2 + (c * s) ** 2) * dt)
        plan = self.r_qd - cyc.q  # how far the (refined) plan left the reference
        row["plan_rmse_deg"] = math.degrees(math.sqrt(float(np.mean(plan**2))))
        row["plan_max_deg"] = math.degrees(float(np.max(np.abs(plan))))
        row["cost"] = cost
        row["cost_tracking"] = float(np.sum(e2) * dt)
        row["score_sq_int"] = float(np.sum(s**2) * dt)
        if cyc.kind == "learn":
            if self.fit_to == "reference":
                omega = cyc.omega  # the sampled ω: q_r = Φω exactly, so (35) would return it
            else:
                y = self.r_q if self.fit_to == "measured" else self.r_qd
                idx = np.linspace(0, self.n_lift, self.pc.grid)
                yg = np.stack(
                    [np.interp(idx, np.arange(self.n_lift + 1), y[:, j]) for j in range(len(self.J))], 1
                )
                omega = fit_weights(yg, self.pc.n_basis, ridge=self.pc.ridge, width=self.pc.basis_width)
            h = self.ind.observe(omega, cost)
            row.update({k: h[k] for k in ("k", "phase", "restart", "change_deg", "converged") if k in h})
            if h.get("restart_done"):
                r = self.ind.results[-1]
                self.log_event(
                    "passive.restart_done",
                    f"restart {h['restart'] + 1}: {'converged' if r.converged else 'stopped'} after "
                    f"{r.iterations} iterations, expected cost {r.expected_cost:.4g}",
                    iterations=r.iterations,
                    converged=r.converged,
                )
                if self.ind.phase == "done":
                    self.log_event(
                        "passive.individualized",
                        f"kept restart {(self.ind.best or 0) + 1} of {len(self.ind.results)}",
                    )
        if cyc.kind == "final" and self.final_left == 0:
            self.measured = True  # step asks for the stop at the cycle's end (stop_when_done)
        self.cycles.append(row)
        self.repetitions += 1
        it = f" k={row['k']} ({row['phase']}, restart {row['restart'] + 1})" if "k" in row else ""
        self.log_event(
            "passive.repetition",
            f"{cyc.kind}{it}: cost {cost:.4g}, RMSE {rmse_deg:.2f} deg, score {row['score']:.3g}",
            **{
                ("cycle_kind" if k == "kind" else k): v
                for k, v in row.items()
                if isinstance(v, (int, str, bool)) or (isinstance(v, float) and math.isfinite(v))
            },
        )
        self.pending = self._next_cycle()

    # ------------------------------------------------------------------ the tick
    def step(self, t: float, sensors: Sensors, ref: Reference) -> None:
        k = round(t / self.dt)
        c, i = divmod(k, self.n_cycle)
        if c != self.cycle_index:
            # No pending reference (the worker fell behind): the last one repeats.
            if self.cycle_index >= 0 and self.pending is not None:
                self.cur = self.pending
                self.pending = None
            if self.measured and self.stop_when_done and self.stop_reason is None:
                # The arm is back at the start: a clean place to end the session.
                self.stop_reason = "passive: the individualized assistance has been measured"
                self.request_stop(self.stop_reason)
            self.cycle_index = c
            self.processed = False
            self.r_ok[:] = False
        cyc = self.cur
        J = self.J
        ref.q_r[:] = self.q0
        ref.qd_d[:] = 0.0
        ref.qdd_d[:] = 0.0
        self._ref_at(cyc, i, ref.q_r, ref.qd_d, ref.qdd_d)
        # The score of this tick.
        if self.score_src == "detector":
            self.score = float(self.detector.score)
            self.grad = self.detector.grad_tau_e
        elif self.score_src == "proxy":
            # The fast part of the interaction torque (module docstring): τ_e less its
            # exponential moving average over PROXY_TC_S, per task joint.
            tau, bar = self._tau, self._tau_bar
            np.take(sensors.tau_e, J, out=tau)
            bar += (self.dt / PROXY_TC_S) * (tau - bar)
            d = (tau - bar) / self.tau_ref
            self.score = float(d @ d)
            self._g[J] = 2.0 * d / self.tau_ref
            self.grad = self._g
        feed = self.feed
        if feed is not None:
            feed.take(t)
            if k % 50 == 0:
                feed.check(t, "passive")  # the loop stops the robot safely
        if cyc.refine and self.refiner is not None:
            self.refiner.sample(t, ref)
        elif cyc.refine and feed is not None:
            feed.plan.sample(t, ref.q_d, ref.qd_d, ref.qdd_d)
        else:
            ref.q_d[:] = ref.q_r
        if i <= self.n_lift:
            self.r_q[i] = sensors.q[J]
            self.r_qd[i] = ref.q_d[J]
            self.r_s[i] = self.score
            self.r_ok[i] = self.in_control()

    # ------------------------------------------------------------------ the end
    def _figures(self, kind: str) -> dict[str, float] | None:
        rows = [r for r in self.cycles if r["kind"] == kind]
        if not rows:
            return None
        out = {
            k: float(np.mean([r[k] for r in rows]))
            for k in ("rmse_deg", "score", "cost_tracking", "score_sq_int")
        }
        # The cost (33) with this patient's score scale (fixed after the first baseline lifts).
        c = self.c_score or 0.0
        out["cost"] = out["cost_tracking"] + c**2 * out["score_sq_int"]
        return out

    def exit(self) -> dict[str, Any]:
        refinement = self.proc.close() if self.proc is not None else None
        if self.refiner is not None:
            refinement = self.refiner.summary()
        base, final = self._figures("baseline"), self._figures("final")
        norm = None
        if base and final:
            norm = {k: (final[k] / base[k] if base[k] > 0 else None) for k in ("rmse_deg", "score", "cost")}
        out: dict[str, Any] = {
            "patient": self.patient,
            "refine": self.refine,
            "score_source": self.score_src,
            "score_scale": self.c_score,
            "fit": self.fit_to,
            "planner": self._planner_kind(),
            "refinement": refinement,
            "plan_feed": self.feed.stats() if self.feed is not None else None,
            "stop_requested": self.stop_reason,
            "cycle_s": self.T_cycle,
            "repetitions": self.repetitions,
            "resumed_from": {"phase": self.start_phase, "k": self.start_k} if self.start_state else None,
            "start_mu_norm": float(np.linalg.norm(self.start_mu)),
            "individualization": self.ind.summary(),
            "original": base,
            "individualized": final,
            "normalized": norm,
            "cycles": self.cycles,
        }
        if self.profile is not None:
            try:
                out["profile"] = str(self._save_profile(base, final))
            except ExoappError as e:
                self.log_event("passive.profile_failed", str(e))
                out["profile_error"] = str(e)
        return {"passive": out}

    def _save_profile(self, base: Any, final: Any) -> Path:
        prof = self.profile
        assert prof is not None
        prof.state = self.ind.to_dict()
        if prof.score_scale is None:
            prof.score_scale = self.c_score
        r = self.cfg.robot
        prof.segments_m = {"upper_arm_m": r.upper_arm_m, "forearm_m": r.forearm_m}
        prof.updated = _now()
        prof.sessions.append(
            {
                "ended": prof.updated,
                "repetitions": self.repetitions,
                "refine": self.refine,
                "score_source": self.score_src,
                "phase_start": self.start_phase,
                "phase_end": self.ind.phase,
                "k_end": self.ind.k,
                "original": base,
                "individualized": final,
            }
        )
        return prof.save(self.profiles_dir)
