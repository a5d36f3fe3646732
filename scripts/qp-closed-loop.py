"""Save 400 closed-loop refinement plans, to compare what two installs (piqp releases, say) solve.

    python scripts/qp-closed-loop.py plans-a.npy          # under one install
    python scripts/qp-closed-loop.py plans-b.npy plans-a.npy   # under the other: compares

The QP is the one a mode's Refiner builds (the default config, tests/test_refine.py's joint
range); the reference moves sinusoidally and every third plan has a score gradient, so the
s-rows are updated too.
"""

from __future__ import annotations

import sys
from collections import Counter

import numpy as np
import piqp

from exoapp.config import AppConfig
from exoapp.refine.planner import Refiner

LO = np.radians([-40.0, 20.0, -25.0, 0.0, -25.0])
HI = np.radians([10.0, 80.0, 25.0, 60.0, 25.0])


def main(out: str, other: str | None) -> None:
    start = np.radians([-10.0, 40.0, 0.0, 30.0, 0.0])
    qp = Refiner(AppConfig(), start, log_event=lambda *a, **k: None, q_min=LO, q_max=HI).qp  # the mode's QP
    rng = np.random.default_rng(0)
    q, v = start.copy(), np.zeros(5)
    plans: list[np.ndarray] = []
    status: Counter[str] = Counter()
    for k in range(400):
        target = start + np.radians(20.0) * np.sin(0.01 * k + np.arange(5))
        g = rng.normal(0.0, 0.05, 5) if k % 3 == 0 else None
        p = qp.solve(k * qp.dt, q, v, np.repeat(target[None], qp.n_p, axis=0), s0=0.1, grad_tau_e=g)
        status[qp.last_status] += 1
        if p is None:
            plans.append(np.full(5, np.nan))
            continue
        plans.append(p.q[1])
        q, v = p.q[1].copy(), p.v[1].copy()
    a = np.array(plans)
    np.save(out, a)
    print(f"piqp {piqp.__version__}: {dict(status)}; saved {out}")
    if other:
        b = np.load(other)
        print(f"largest difference from {other}: {np.degrees(np.nanmax(np.abs(a - b))):.3g} deg")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2] if len(sys.argv) > 2 else None)
