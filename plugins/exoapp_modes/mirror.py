"""``mirror``: active mirroring training (the paper's "Active Training Mode", Algorithm 1, eq. 11).

The chain, from the healthy (left) arm to the affected (right) arm the robot is worn on::

    motion capture q_h (left arm's convention, ~100 Hz, delayed)      Sensors.q_h, age_q_h_s
      -> mirror: q = S·q_h, S = diag(-1, +1, -1, +1, -1)             exoapp.backends.sim.motion.mirror
      -> history of N_o + 1 samples on the predictor's grid
      -> predictor: mean q̂_h and std σ̂ over N_p steps (eq. 19)     exoapp.predict
      -> preemptive tuning against the session range (Algorithm 1)  exoapp.refine.preemptive
      -> refinement QP (eq. 11), one plan per period                exoapp.refine.planner
      -> q_d, q̇_d, q̈_d interpolated every tick -> impedance controller (eqs. 43-45)

The mirror map (docs/mirroring.md): joints 2 and 4 (shoulder and elbow flexion) turn about axes
normal to the sagittal plane and read the same on both arms; joint 1 (ab/adduction) and joints 3
and 5 (rotations about the segment axes) turn about axes lying in that plane and change sign. No
offsets: both arms share the zero pose (arm down, elbow straight, palm in). A faster-than-allowed
movement of the healthy arm is limited, not followed: the plan's velocity and acceleration bounds
and its braking constraint cap what the robot does.

Faults (docs/mirroring.md): a stream older than ``stale_s`` holds the arm (the plan brakes to rest
at the current desired position) and logs ``mirror.stream_lost``; the first fresh sample resumes
(``mirror.stream_back``). A sample that jumps more than ``jump_deg`` from the last is rejected as a
capture glitch (``mirror.stream_jump``). A predictor that returns NaN or inf stops the session.

Options (``--option key=value``):

* ``predictor``: ``auto`` (default: the diffusion model if its weights load, else forward
  integration), ``forward``, ``diffusion``, ``cnn_lstm``, or a path to a weights file;
* ``q_min_deg``, ``q_max_deg``: the session's position constraints, 5 numbers each (``nan``: the
  default plan range), which may only tighten the robot's range, e.g. the paper's
  ``q_min_deg=[-40,-10,nan,0,nan]`` ``q_max_deg=[10,80,nan,60,nan]``;
* ``epsilon``: ε of Algorithm 1 (default ``refinement.epsilon``);
* ``stale_s`` (default 0.25 s), ``jump_deg`` (default 10°);
* ``inject``: ``KIND@SECONDS`` makes the planner fail from then on (``hang``, ``crash``, ``nan``
  predictions, ``qp_fail``): the reliability suite's faults (docs/reliability.md);
* ``planner``: ``auto`` (default: a worker process under ``--realtime``, inline under ``--fast``),
  ``process`` or ``thread`` (docs/runtime.md measures why a thread is not the default).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from exoapp.backends.base import Sensors
from exoapp.backends.sim.motion import MIRROR_SIGN
from exoapp.config import TABLE3_Q_MAX_DEG, TABLE3_Q_MIN_DEG, AppConfig
from exoapp.control.impedance import weighting
from exoapp.errors import ExoappError, ModeError
from exoapp.modes.base import Mode, ModeContext, Reference, Worker
from exoapp.predict.base import Predictor
from exoapp.predict.forward import ForwardIntegration
from exoapp.refine.planner import Refiner, check_range, plan_range
from exoapp.refine.preemptive import preemptive_tune
from exoapp.refine.process import PlanFeed, plan_outbox, process_lead_s, write_plan
from exoapp.refine.qp import Plan, hold_plan

OPTIONS = ("predictor", "q_min_deg", "q_max_deg", "epsilon", "stale_s", "jump_deg", "planner", "inject")
INJECT_KINDS = ("hang", "crash", "nan", "qp_fail")  # fault injection (reliability suite)
HISTORY = 64  # stream samples kept (0.64 s at 100 Hz)
ROBOT_HISTORY_S = 0.5  # robot positions kept to compare with the delayed stream
INSIDE_MARGIN_DEG = 1.0  # "inside the constraints" for the tracking figure: this far in


def load_predictor(choice: str, cfg: Any, log_event: Any) -> Predictor:
    """The predictor an option names (module docstring)."""
    pcfg = getattr(cfg, "predictor", None)
    if choice == "forward":
        return ForwardIntegration()
    weights = None
    if choice in ("auto", "diffusion"):
        weights = Path(getattr(pcfg, "weights", "weights/predictor.safetensors"))
    elif choice == "cnn_lstm":
        weights = Path(getattr(pcfg, "cnn_lstm_weights", "weights/cnn_lstm.safetensors"))
    else:
        weights = Path(choice)
    if choice == "auto" and not weights.is_file():
        log_event("mirror.predictor", f"no weights at {weights}: forward integration predicts")
        return ForwardIntegration()
    try:
        import torch

        torch.set_num_threads(int(getattr(pcfg, "threads", 1)))
        if choice == "cnn_lstm" or "cnn_lstm" in weights.name:
            from exoapp.predict.cnn_lstm import CnnLstmPredictor

            return CnnLstmPredictor.load(weights)
        from exoapp.predict.diffusion import IntentionPredictor

        kw: dict[str, Any] = {}
        if pcfg is not None:
            kw = {"samples": pcfg.samples, "ddim_steps": pcfg.ddim_steps, "seed": pcfg.seed}
        return IntentionPredictor.load(weights, **kw)
    except ImportError as e:
        raise ModeError(
            f"mirror: predictor {choice!r} is not available ({e})", hint="use predictor=forward"
        ) from None


def _vec5(name: str, v: Any) -> np.ndarray:
    vals = v if isinstance(v, (list, tuple)) else None
    if (
        vals is None
        or len(vals) != 5
        or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in vals)
    ):
        raise ModeError(f"mirror: option {name}: expected 5 numbers (nan: the default), got {v!r}")
    return np.radians(np.array(vals, dtype=float))


def _parse_inject(v: Any) -> tuple[str, float]:
    """``kind@time``: from ``time`` (s of control time) on, the planner fails as ``kind`` says."""
    try:
        kind, at = str(v).split("@")
        t = float(at)
    except ValueError:
        raise ModeError(f"mirror: option inject: expected KIND@SECONDS, got {v!r}") from None
    if kind not in INJECT_KINDS:
        raise ModeError(f"mirror: option inject: {kind!r} is not one of {', '.join(INJECT_KINDS)}")
    return kind, t


class MirrorPlanner:
    """Steps 3-6 of the chain: history -> prediction -> Algorithm 1 -> the QP. Runs inline (``--fast``,
    or a ``planner=thread`` option) or in a worker process (``--realtime``: ``worker_factory``).

    Each plan starts ``lead_s`` after the time it is asked for: 0 inline, where the tick takes it at
    once; ``refinement.process_lead_s`` in a worker process, whose plan reaches the tick later and
    waits in :class:`PlanFeed` for its start (exoapp.refine.process)."""

    def __init__(
        self,
        cfg: AppConfig,
        o: dict[str, Any],
        q0: np.ndarray,
        log_event: Any,
        predictor: Predictor | None = None,
        lead_s: float = 0.0,
    ) -> None:
        self.cfg = cfg
        self.lead_s = lead_s
        self.log_event = log_event
        self.q_min = np.asarray(o["q_min"], dtype=float)
        self.q_max = np.asarray(o["q_max"], dtype=float)
        self.eps = float(o["epsilon"])
        self.stale_s = float(o["stale_s"])
        self.predictor = predictor or load_predictor(str(o["predictor"]), cfg, log_event)
        self.rate = float(self.predictor.rate_hz)
        self.n_past = int(self.predictor.n_past)
        self.refiner = Refiner(cfg, q0, log_event=log_event, q_min=self.q_min, q_max=self.q_max)
        self.n_knots = cfg.refinement.horizon
        self.dt_plan = cfg.refinement.period_s
        self.held = np.zeros(5)
        self.n_tuned = 0
        self.lost_events = 0
        self.lost = True  # until the first sample
        self.started = False
        self.n_pred = 0
        self.q_r_now = np.asarray(q0, dtype=float).copy()
        self._knots = np.zeros((self.n_knots, 5))
        self._grid = (np.arange(self.n_past) - (self.n_past - 1)) / self.rate
        self._pred_t = np.arange(1, int(self.predictor.horizon) + 1) / self.rate
        self._plan_t = self.dt_plan * np.arange(1, self.n_knots + 1)
        # One prediction now: torch's first call allocates and picks kernels (tens of ms), which
        # must not land in the first planning period of the session.
        self.predictor.predict(np.repeat(np.asarray(q0, dtype=float)[None, :], self.n_past, axis=0))
        self.inject = _parse_inject(o["inject"]) if o.get("inject") else None

    def _injected(self, t: float, mean: np.ndarray) -> np.ndarray:
        """The reliability suite's faults, from their start time on (option ``inject``)."""
        if self.inject is None or t < self.inject[1]:
            return mean
        kind = self.inject[0]
        if kind == "hang":
            time.sleep(3600.0)
        if kind == "crash":
            raise RuntimeError("injected predictor crash")
        if kind == "nan":
            return np.full_like(mean, np.nan)
        self.refiner.qp.solver.settings.max_iter = 1  # qp_fail: every solve stops unsolved
        return mean

    def plan(
        self,
        t: float,
        h_t: np.ndarray,
        h_q: np.ndarray,
        n: int,
        last_tc: float,
        q_meas: np.ndarray,
        s0: float = 0.0,
        grad: np.ndarray | None = None,
    ) -> Plan:
        fresh = n >= self.n_past and (t - last_tc) <= self.stale_s
        t0 = t + self.lead_s  # the plan's start
        if not fresh:
            if not self.lost:
                self.lost = True
                self.lost_events += 1
                self.log_event(
                    "mirror.stream_lost",
                    f"healthy-arm stream older than {self.stale_s} s: holding the arm",
                    age_s=t - last_tc,
                )
            q_hold, v, a = np.empty(5), np.empty(5), np.empty(5)
            self.refiner.plan.sample(t0, q_hold, v, a)
            self._knots[:] = q_hold
            return self.refiner.replan(t0, self._knots)
        if self.lost:
            self.lost = False
            if self.started:
                self.log_event("mirror.stream_back", "healthy-arm stream fresh again: mirroring")
            else:
                self.started = True
                self.log_event("mirror.stream_started", "healthy-arm stream received: mirroring")
        idx = [(n - 1 - k) % HISTORY for k in range(min(n, HISTORY))][::-1]
        ht, hq = h_t[idx], h_q[idx]
        t_last = ht[-1]
        grid = t_last + self._grid
        past = np.empty((self.n_past, 5))
        for j in range(5):
            past[:, j] = np.interp(grid, ht, hq[:, j])
        mean, std = self.predictor.predict(past)
        mean = self._injected(t, mean)
        self.n_pred += 1
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std))):
            raise ExoappError(f"mirror: predictor {self.predictor.name} returned NaN or inf")
        q_r, held = preemptive_tune(mean, std, q_meas, self.q_min, self.q_max, self.eps)
        self.held += held.sum(axis=0)
        self.n_tuned += held.shape[0]
        # The tuned reference lives on the prediction's times t_last + k/rate; the plan's knots at
        # t0 + iΔt read it by linear interpolation (the last value past its end).
        tt = t_last + self._pred_t
        for j in range(5):
            self._knots[:, j] = np.interp(t0 + self._plan_t, tt, q_r[1:, j])
        self.q_r_now = self._knots[0].copy()
        w = 1.0
        if grad is not None:
            w = weighting(s0, self.cfg.controller)
        return self.refiner.replan(t0, self._knots, s0=s0, grad_tau_e=grad, w=w)

    def stats(self) -> dict[str, Any]:
        return {
            "predictor": self.predictor.name,
            "held_fraction": (self.held / max(self.n_tuned, 1)).round(4).tolist(),
            "predictions": self.n_pred,
            "lost_events": self.lost_events,
            "refinement": self.refiner.summary(),
        }

    # ---- the worker-process side (exoapp.runtime.worker_proc calls step() every period)
    def step(self, inbox: dict[str, np.ndarray], out: dict[str, np.ndarray]) -> None:
        grad = inbox["grad"] if inbox["has_score"][0] > 0 else None
        p = self.plan(
            float(inbox["t"][0]),
            inbox["h_t"],
            inbox["h_q"],
            int(inbox["h_n"][0]),
            float(inbox["last_tc"][0]),
            inbox["q_meas"],
            float(inbox["s0"][0]),
            grad,
        )
        write_plan(out, p)
        out["q_r_now"][...] = self.q_r_now

    def final(self) -> dict[str, Any]:
        return self.stats()


def worker_factory(config: dict[str, Any], log_event: Any) -> MirrorPlanner:
    """Builds the planner in the worker process (exoapp.runtime.worker_proc)."""
    from exoapp.config import from_dict

    cfg = from_dict(AppConfig, config["cfg"])
    return MirrorPlanner(
        cfg, config["options"], np.asarray(config["q0"]), log_event, lead_s=process_lead_s(cfg)
    )


def _mailboxes(n_knots: int) -> tuple[dict[str, tuple[int, ...]], dict[str, tuple[int, ...]]]:
    inbox = {
        "t": (1,), "h_t": (HISTORY,), "h_q": (HISTORY, 5), "h_n": (1,), "last_tc": (1,),
        "q_meas": (5,), "s0": (1,), "grad": (5,), "has_score": (1,),
    }  # fmt: skip
    return inbox, plan_outbox(n_knots, q_r_now=(5,))


def _excursion(
    q: np.ndarray, lo: np.ndarray, hi: np.ndarray, a: np.ndarray, b: np.ndarray, worst: np.ndarray
) -> None:
    """worst = max(worst, q - hi, lo - q), element-wise, in place (a, b: scratch)."""
    np.subtract(q, hi, out=a)
    np.subtract(lo, q, out=b)
    np.maximum(a, b, out=a)
    np.maximum(worst, a, out=worst)


class MirrorMode(Mode):
    name = "mirror"
    summary = "active mirroring: follow the healthy arm's predicted, tuned and refined intention"

    @classmethod
    def check_options(cls, options: dict[str, Any]) -> None:
        unknown = sorted(set(options) - set(OPTIONS))
        if unknown:
            raise ModeError(
                f"mirror: unknown option(s) {', '.join(unknown)}", hint=f"known: {', '.join(OPTIONS)}"
            )
        lo_t, hi_t = np.radians(TABLE3_Q_MIN_DEG), np.radians(TABLE3_Q_MAX_DEG)
        lo = _vec5("q_min_deg", options["q_min_deg"]) if "q_min_deg" in options else lo_t
        hi = _vec5("q_max_deg", options["q_max_deg"]) if "q_max_deg" in options else hi_t
        check_range(lo, hi, lo_t, hi_t, "mirror: q_min_deg/q_max_deg")  # Table 3, before any file
        for k, bottom, top in (("epsilon", 0.0, 0.5), ("stale_s", 0.0, 5.0), ("jump_deg", 0.0, 90.0)):
            if k in options:
                x = options[k]
                if isinstance(x, bool) or not isinstance(x, (int, float)) or not bottom < x <= top:
                    raise ModeError(f"mirror: option {k}: expected a number in ({bottom}, {top}], got {x!r}")
        if options.get("planner", "auto") not in ("auto", "process", "thread"):
            raise ModeError(f"mirror: option planner: auto, process or thread, got {options['planner']!r}")
        if "inject" in options:
            _parse_inject(options["inject"])
        p = options.get("predictor", "auto")
        if not isinstance(p, str) or not p:
            raise ModeError(f"mirror: option predictor: expected a name or a path, got {p!r}")

    def prepare(self, cfg: AppConfig, options: dict[str, Any], sessions_dir: Path | None = None) -> None:
        """Load the predictor before the session folder exists: bad weights stop the run with one
        line and leave nothing written. Its log lines wait for ``enter``'s event log."""
        self._prepared_log: list[tuple[str, str]] = []
        self._predictor: Predictor | None = load_predictor(
            str(options.get("predictor", "auto")),
            cfg,
            lambda kind, message, **_: self._prepared_log.append((kind, message)),
        )

    def _take_predictor(self) -> Predictor | None:
        """The predictor prepare() loaded (None if prepare() was not called), handed over once."""
        pred, self._predictor = getattr(self, "_predictor", None), None
        return pred

    def enter(self, ctx: ModeContext) -> None:
        o = ctx.options
        self.check_options(o)
        cfg = ctx.cfg
        self.cfg = cfg
        self.dt = ctx.dt_s
        self.log_event = ctx.log_event
        self.detector = ctx.detector
        self.in_control = ctx.in_control
        lo, hi = plan_range(cfg)
        lo_r, hi_r = np.radians(cfg.robot.q_min_deg), np.radians(cfg.robot.q_max_deg)
        if "q_min_deg" in o:
            v = _vec5("q_min_deg", o["q_min_deg"])
            lo = np.where(np.isnan(v), lo, v)
        if "q_max_deg" in o:
            v = _vec5("q_max_deg", o["q_max_deg"])
            hi = np.where(np.isnan(v), hi, v)
        self.q_min, self.q_max = check_range(lo, hi, lo_r, hi_r, "mirror: q_min_deg/q_max_deg")
        self.eps = float(o.get("epsilon", cfg.refinement.epsilon))
        self.stale_s = float(o.get("stale_s", 0.25))
        self.jump = math.radians(float(o.get("jump_deg", 10.0)))
        self.predictor_choice = str(o.get("predictor", "auto"))
        q0 = np.array(ctx.sensors.q, dtype=float)
        self.n_knots = cfg.refinement.horizon
        self.dt_plan = cfg.refinement.period_s
        self.r_len = max(2, round(ROBOT_HISTORY_S / self.dt))
        self.r_q = np.zeros((self.r_len, 5))
        self.r_k = 0
        self.q_meas = q0.copy()
        self.q_r_now = q0.copy()
        # Figures.
        self.sq_inside = np.zeros(5)
        self.n_inside = np.zeros(5)
        self.sq_all = np.zeros(5)
        self.n_all = 0
        self.exc_max = np.zeros(5)  # worst robot excursion beyond the session constraints (rad)
        self.exc_cmd_max = np.zeros(5)  # the same for the commanded q_d
        self._a5, self._b5 = np.zeros(5), np.zeros(5)  # scratch: the tick allocates nothing
        self.jumps = 0
        self._qh = np.zeros(5)
        how = str(o.get("planner", "auto"))
        self.in_process = how == "process" or (how == "auto" and ctx.realtime)
        popts = {
            "q_min": self.q_min.tolist(),
            "q_max": self.q_max.tolist(),
            "epsilon": self.eps,
            "stale_s": self.stale_s,
            "predictor": self.predictor_choice,
            "inject": o.get("inject"),
        }
        for kind, message in getattr(self, "_prepared_log", ()):
            ctx.log_event(kind, message)
        if self.in_process:
            from exoapp.config import to_dict
            from exoapp.runtime.worker_proc import ProcessWorker

            self._take_predictor()  # checked by prepare(); the worker process loads its own

            inbox, outbox = _mailboxes(self.n_knots)
            self.proc: ProcessWorker | None = ProcessWorker(
                "mirror-plan",
                "exoapp_modes.mirror:worker_factory",
                {"cfg": to_dict(cfg), "options": popts, "q0": q0.tolist()},
                inbox,
                outbox,
                self.dt_plan,
                ctx.log_event,
            )
            f = self.proc.inbox.fields
            self.h_t, self.h_q = f["h_t"], f["h_q"]  # the history lives in the inbox
            self._in = f
            self.a_max = np.asarray(cfg.refinement.qdd_max_rad_s2, dtype=float)
            self.feed: PlanFeed | None = PlanFeed(
                self.proc,
                hold_plan(0.0, q0, self.a_max, cfg.refinement),
                tick_s=self.dt,
                lead_s=process_lead_s(cfg),
            )
            self.planner: MirrorPlanner | None = None
            predictor_name = "in worker process"
        else:
            self.proc = None
            self.feed = None
            self.planner = MirrorPlanner(cfg, popts, q0, ctx.log_event, predictor=self._take_predictor())
            self.h_t = np.full(HISTORY, -math.inf)
            self.h_q = np.zeros((HISTORY, 5))
            ctx.add_worker(Worker("mirror-plan", self.dt_plan, self._plan_inline))
            predictor_name = self.planner.predictor.name
        self.h_t[:] = -math.inf
        self.h_n = 0  # samples ever pushed
        self.last_tc = -math.inf
        if ctx.friction is None:
            ctx.log_event(
                "mirror.no_friction",
                "no friction calibration: joints 3-5 will lag their plan",
                hint="run `exoapp calibrate friction --out F` and pass --friction F",
            )
        ctx.log_event(
            "mode.mirror",
            f"predictor {predictor_name}, range {np.degrees(self.q_min).round(1).tolist()} .. "
            f"{np.degrees(self.q_max).round(1).tolist()} deg, eps {self.eps}, "
            f"planner {'process' if self.in_process else 'inline/thread'}",
        )

    # ------------------------------------------------------------------ the inline worker
    def _plan_inline(self, t: float) -> None:
        assert self.planner is not None
        s0, grad = 0.0, None
        det = self.detector
        if det is not None:
            s0 = float(det.score)
            grad = np.asarray(det.grad_tau_e, dtype=float)
        self.planner.plan(t, self.h_t, self.h_q, self.h_n, self.last_tc, self.q_meas, s0, grad)
        self.q_r_now = self.planner.q_r_now

    # ------------------------------------------------------------------ the tick
    def step(self, t: float, sensors: Sensors, ref: Reference) -> None:
        k = self.r_k % self.r_len
        self.r_q[k] = sensors.q
        self.r_k += 1
        self.q_meas[:] = sensors.q
        if self.proc is not None:
            self.proc.inbox.begin()  # the worker process reads a consistent copy (seqlock)
        age = sensors.age_q_h_s
        if math.isfinite(age):
            t_c = t - age
            if t_c > self.last_tc + 1e-9 and np.all(np.isfinite(sensors.q_h)):
                self._on_sample(t, t_c, sensors.q_h)
        if self.proc is not None:
            self._exchange(t)
            assert self.feed is not None
            self.feed.plan.sample(t, ref.q_d, ref.qd_d, ref.qdd_d)
        else:
            assert self.planner is not None
            self.planner.refiner.sample(t, ref)
        ref.q_r[:] = self.q_r_now
        if self.in_control():
            _excursion(sensors.q, self.q_min, self.q_max, self._a5, self._b5, self.exc_max)
            _excursion(ref.q_d, self.q_min, self.q_max, self._a5, self._b5, self.exc_cmd_max)

    def _exchange(self, t: float) -> None:
        """Process planner: finish this tick's inbox write, take a new plan if there is one."""
        f = self._in
        f["t"][0] = t
        f["q_meas"][...] = self.q_meas
        f["h_n"][0] = self.h_n
        f["last_tc"][0] = self.last_tc
        det = self.detector
        if det is not None:
            f["s0"][0] = det.score
            f["grad"][...] = det.grad_tau_e
            f["has_score"][0] = 1.0
        self.proc.inbox.end()  # type: ignore[union-attr]
        feed = self.feed
        assert feed is not None
        if feed.take(t):
            self.q_r_now = feed.out["q_r_now"].copy()
        if self.r_k % 50 == 0:
            feed.check(t, "mirror")  # past its last knot the plan already brakes; this one is gone

    def _on_sample(self, t: float, t_c: float, q_h: np.ndarray) -> None:
        qh = self._qh
        np.multiply(q_h, MIRROR_SIGN, out=qh)  # into the right arm's convention
        restart = (t_c - self.last_tc) > self.stale_s
        if self.h_n and not restart:
            last = self.h_q[(self.h_n - 1) % HISTORY]
            if np.max(np.abs(qh - last)) > self.jump:
                self.jumps += 1
                if self.jumps <= 10 or self.jumps % 100 == 0:
                    jump = math.degrees(float(np.max(np.abs(qh - last))))
                    self.log_event("mirror.stream_jump", f"stream sample jumps {jump:.1f} deg: rejected")
                self.last_tc = t_c
                return
        if restart:
            self.h_n = 0  # a new start after a loss: old samples do not belong to this motion
        i = self.h_n % HISTORY
        self.h_t[i] = t_c
        self.h_q[i] = qh
        self.h_n += 1
        self.last_tc = t_c
        # Tracking of the mirrored intention: the robot at the capture time against the sample,
        # while the mode is in control (not during a safety or end-of-session stop).
        lag = round((t - t_c) / self.dt)
        if 0 <= lag < min(self.r_k, self.r_len) and self.in_control():
            q_rob = self.r_q[(self.r_k - 1 - lag) % self.r_len]
            e2 = (q_rob - qh) ** 2
            self.sq_all += e2
            self.n_all += 1
            m = math.radians(INSIDE_MARGIN_DEG)
            inside = (qh >= self.q_min + m) & (qh <= self.q_max - m)
            self.sq_inside += np.where(inside, e2, 0.0)
            self.n_inside += inside

    def exit(self) -> dict[str, Any]:
        def rmse(sq: np.ndarray, n: Any) -> list[float | None]:
            n = np.broadcast_to(np.asarray(n, dtype=float), (5,))
            return [math.degrees(math.sqrt(s / c)) if c > 0 else None for s, c in zip(sq, n, strict=True)]

        if self.proc is not None:
            stats = self.proc.close() or {}
        else:
            assert self.planner is not None
            stats = self.planner.stats()
        return {
            "mirror": {
                "predictor": stats.get("predictor"),
                "planner": "process" if self.in_process else "inline/thread",
                "epsilon": self.eps,
                "range_deg": [
                    np.degrees(self.q_min).round(3).tolist(),
                    np.degrees(self.q_max).round(3).tolist(),
                ],
                "tracking_rmse_deg": rmse(self.sq_inside, self.n_inside),
                "tracking_rmse_all_deg": rmse(self.sq_all, self.n_all),
                "samples_inside": self.n_inside.astype(int).tolist(),
                "samples": int(self.n_all),
                "max_excursion_deg": np.degrees(self.exc_max).round(4).tolist(),
                "max_command_excursion_deg": np.degrees(self.exc_cmd_max).round(4).tolist(),
                "held_fraction": stats.get("held_fraction"),
                "predictions": stats.get("predictions"),
                "stream": {"jumps_rejected": self.jumps, "lost_events": stats.get("lost_events")},
                "refinement": stats.get("refinement"),
                "plan_feed": self.feed.stats() if self.feed is not None else None,
            }
        }
