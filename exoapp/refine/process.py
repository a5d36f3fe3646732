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
from typing import Any

import numpy as np
from numpy.typing import NDArray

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
    """The tick's side of a planner process: the newest plan, taken from its outbox."""

    def __init__(self, proc: ProcessWorker, plan: Plan, *, stale_s: float = 0.25) -> None:
        self.proc = proc
        self.plan = plan  # the plan in force until the first one arrives (a hold)
        self.out = proc.outbox.empty_like()  # the last outbox read, extra fields included
        self.stale_s = stale_s
        self._seq = -1
        self._n = 0.0
        self._last_t = 0.0
        self._horizon = int(self.out["u"].shape[0])

    def take(self, t: float) -> bool:
        """Read the outbox (a few small copies); True when it held a new plan, now ``self.plan``."""
        got = self.proc.outbox.read_into(self.out, self._seq)
        if got is None:
            return False
        self._seq = got
        o = self.out
        if o["n"][0] == self._n:
            return False
        self._n = float(o["n"][0])
        self.plan = Plan(
            float(o["t0"][0]), self.plan.dt, o["q"].copy(), o["v"].copy(), o["u"].copy(),
            np.zeros(self._horizon + 1), self.plan.a_max,
        )  # fmt: skip
        self._last_t = t
        return True

    def check(self, t: float, who: str) -> None:
        """Raise when no plan came for ``stale_s``: the planner process is gone or stuck."""
        if t - self._last_t > self.stale_s:
            why = self.proc.error or f"no plan for {self.stale_s:g} s"
            raise ExoappError(f"{who}: the planner process stopped ({why})")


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
