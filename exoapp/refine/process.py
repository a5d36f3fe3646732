"""The refinement QP in a worker process, and the tick's side of any planner that runs in one.

piqp holds the GIL through a solve (240-600 µs here), so a planner in a thread of the control
process delays the 1 kHz tick whenever the two meet: a 20 s realtime passive-following session
with the QP in a thread missed 401 deadlines where a hold session beside it missed 1
(docs/runtime.md). Under ``--realtime`` the modes that refine therefore plan in a worker process
(:class:`exoapp.runtime.worker_proc.ProcessWorker`), and the plan comes back through a seqlocked
mailbox:

* the outbox of every planner holds one :class:`~exoapp.refine.qp.Plan` (:func:`plan_outbox`,
  written by :func:`write_plan`), plus whatever fields the mode adds;
* :class:`PlanFeed` is the tick's reader: it takes a new plan when one is there, keeps the last one
  otherwise (past its last knot a plan brakes to rest), and raises when none came for
  ``stale_s``, which the loop turns into a safe stop.

:class:`RefineWorker` is the planner for a mode whose reference the control process computes
(passive following): its inbox carries the reference at the next N_p knots, the score and its
gradient, and w(s). Under ``--fast`` the same :class:`~exoapp.refine.planner.Refiner` runs inline,
so a seed still gives the same session bit for bit.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np
from numpy.typing import NDArray

from exoapp.config import AppConfig
from exoapp.errors import ExoappError
from exoapp.refine.planner import Refiner
from exoapp.refine.qp import Plan
from exoapp.runtime.worker_proc import ProcessWorker, Spec

Vec = NDArray[np.float64]


def plan_outbox(n_knots: int, **extra: tuple[int, ...]) -> Spec:
    """The outbox fields of one plan of ``n_knots`` knots, and ``extra`` fields beside it."""
    return {"t0": (1,), "q": (n_knots + 1, 5), "v": (n_knots + 1, 5), "u": (n_knots, 5), "n": (1,), **extra}


def write_plan(out: dict[str, Vec], plan: Plan) -> None:
    """The worker's side: put ``plan`` into the outbox fields and count it."""
    out["t0"][0] = plan.t0
    out["q"][...] = plan.q
    out["v"][...] = plan.v
    out["u"][...] = plan.u
    out["n"][0] += 1


class PlanFeed:
    """The tick's side of a planner process: the plan in force, taken from its outbox.

    A plan made in a worker process reaches the tick some milliseconds after the time it was
    planned from: the predictor's call, the solve and a wake-up later. Taking it on arrival would
    jump q̇_d by the difference of the two plans' accelerations times that delay (at 96 % of the
    switches in the bench's realtime mirroring session, by up to 0.61 rad/s; docs/refinement.md). So a
    planner in a process plans from a start time ahead of the tick (``refinement.process_lead_s``),
    from the plan in force's state then, and the feed keeps a plan that arrives before its start
    until the tick reaches it: the reference stays continuous. A plan that arrives after its start
    is taken at once and counted (``late``), with how late it was.
    """

    #: Delays counted one by one up to this many ticks beyond the lead; longer ones share the last
    #: count (the longest is kept exactly beside them).
    DELAY_TICKS = 100

    def __init__(
        self,
        proc: ProcessWorker,
        plan: Plan,
        *,
        stale_s: float = 0.25,
        tick_s: float = 1e-3,
        lead_s: float = 0.0,
    ) -> None:
        self.proc = proc
        self.plan = plan  # the plan in force (a hold until the first one arrives)
        self.pending: deque[Plan] = deque()  # arrived, each to be taken at its start time
        self.out = proc.outbox.empty_like()  # the last outbox read, extra fields included
        self.stale_s = stale_s
        self._half_tick = 0.5 * tick_s
        self._tick_s = tick_s
        self.lead_s = lead_s
        # How long each plan took from the tick it was asked at (its start less the lead) to the
        # tick that read it, in ticks: what the lead has to cover. A plan is late exactly when its
        # delay is longer than the lead (an earlier one waits and is taken at its start).
        self._lead_ticks = round(lead_s / tick_s)
        self.delay_counts = np.zeros(self._lead_ticks + self.DELAY_TICKS + 1, dtype=np.int64)
        self.delay_max_s = -math.inf
        self._seq = -1
        self._n = 0.0
        self._last_t = 0.0
        self._horizon = int(self.out["u"].shape[0])

    def take(self, t: float) -> bool:
        """Read the outbox (a few small copies) and take the plan due at t; True when the plan in
        force changed."""
        changed = False
        while self.pending and t >= self.pending[0].t0 - self._half_tick:
            self.plan = self.pending.popleft()
            changed = True
        got = self.proc.outbox.read_into(self.out, self._seq)
        if got is None:
            return changed
        self._seq = got
        o = self.out
        if o["n"][0] == self._n:
            return changed
        self._n = float(o["n"][0])
        plan = Plan(
            float(o["t0"][0]), self.plan.dt, o["q"].copy(), o["v"].copy(), o["u"].copy(),
            np.zeros(self._horizon + 1), self.plan.a_max,
        )  # fmt: skip
        self._last_t = t
        delay_s = t - (plan.t0 - self.lead_s)
        self.delay_max_s = max(self.delay_max_s, delay_s)
        self.delay_counts[min(max(round(delay_s / self._tick_s), 0), len(self.delay_counts) - 1)] += 1
        # Plans come in the order of their starts, each from the state of the one before: with a
        # lead longer than the planning period, several wait their turn.
        if plan.t0 > t + self._half_tick:
            self.pending.append(plan)
            return changed
        self.plan = plan
        return True

    def check(self, t: float, who: str) -> None:
        """Raise when no plan came for ``stale_s``: the planner process is gone or stuck."""
        if t - self._last_t > self.stale_s:
            why = self.proc.error or f"no plan for {self.stale_s:g} s"
            raise ExoappError(f"{who}: the planner process stopped ({why})")

    def stats(self) -> dict[str, Any]:
        """How the plans reached the tick: taken, taken after their start (and the worst by how
        much), the lead they were planned with, and their delay from the tick that asked for them
        to the tick that read them (p50, p99, max; the percentiles count a delay more than
        ``DELAY_TICKS`` ticks beyond the lead as that many, the max is exact)."""
        c = self.delay_counts
        n = int(c.sum())

        def rank(p: float) -> float | None:
            if n == 0:
                return None
            return (
                float(np.searchsorted(np.cumsum(c), math.floor((n - 1) * p / 100) + 1)) * self._tick_s * 1e3
            )

        worst = self.delay_max_s if n else None
        return {
            "taken": n - len(self.pending),
            "late": int(c[self._lead_ticks + 1 :].sum()),
            "late_max_ms": max(0.0, worst - self.lead_s) * 1e3 if worst is not None else 0.0,
            "lead_ms": self.lead_s * 1e3,
            "lead_min_ms": (self.lead_s - worst) * 1e3 if worst is not None else None,
            "delay_p50_ms": rank(50),
            "delay_p99_ms": rank(99),
            "delay_max_ms": worst * 1e3 if worst is not None else None,
        }


def process_lead_s(cfg: AppConfig) -> float:
    """``refinement.process_lead_s`` on the tick grid: a plan's start is a tick's time."""
    dt = 1.0 / cfg.loop.rate_hz
    return round(cfg.refinement.process_lead_s / dt) * dt


def refine_mailboxes(n_knots: int) -> tuple[Spec, Spec]:
    """:class:`RefineWorker`'s inbox (the reference at the next knots, from time ``t``) and outbox."""
    inbox = {"t": (1,), "knots": (n_knots, 5), "s0": (1,), "grad": (5,), "has_grad": (1,), "w": (1,)}
    return inbox, plan_outbox(n_knots)


class RefineWorker:
    """Eq. (11) in a worker process: one replan per new inbox (``Refiner.replan``)."""

    def __init__(self, refiner: Refiner) -> None:
        self.refiner = refiner
        self._t = -math.inf

    def step(self, inbox: dict[str, Vec], out: dict[str, Vec]) -> None:
        t = float(inbox["t"][0])
        if t == self._t:
            return  # no new reference since the last plan
        self._t = t
        grad = inbox["grad"] if inbox["has_grad"][0] > 0 else None
        plan = self.refiner.replan(
            t, inbox["knots"], s0=float(inbox["s0"][0]), grad_tau_e=grad, w=float(inbox["w"][0])
        )
        write_plan(out, plan)

    def final(self) -> dict[str, Any]:
        return self.refiner.summary()


def refine_worker_factory(config: dict[str, Any], log_event: Any) -> RefineWorker:
    """Builds the planner in the worker process (exoapp.runtime.worker_proc)."""
    from exoapp.config import AppConfig, from_dict

    cfg = from_dict(AppConfig, config["cfg"])
    return RefineWorker(Refiner(cfg, np.asarray(config["q0"], dtype=float), log_event=log_event))
