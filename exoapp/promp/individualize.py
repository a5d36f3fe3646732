"""Individualization of the assistance, Algorithm 3 (eqs. 33-37), with restarts.

One *iteration* is one repetition of the task with a reference sampled from the current
distribution (Algorithm 3, line 10), after which its cost and weights enter the model:

* **Exploration** (k ≤ N_s): the references are sampled from the demonstrations' distribution
  (line 2, "initialize with pre-collected data"), each conditioned on the patient's start pose.
* **Improvement** (k > N_s): after every repetition the cost S (eq. 33, measured by the mode) of
  every collected trajectory gives it the weight w_i ∝ exp(−(S_i − S_min)/λ_p) (eq. 34, computed
  stably), and the distribution becomes the weighted moments of all collected weight vectors
  (eqs. 36-37, plus ε²I so Σ stays positive definite). The next reference is sampled from it.
* **Convergence**: a restart stops when the mean trajectory of the distribution moves less than
  ``tol_deg`` (RMSE over the lift's samples and the task joints) between two iterations, or after
  ``max_iterations`` repetitions (exploration included, the paper's count: 55 and 67).
* **Restarts** (the paper runs five "to bypass local optima"): each restart repeats the improvement
  phase from the same exploration set with fresh samples; the restart whose final distribution has
  the lowest expected cost Σ w_i S_i is kept. Sharing the exploration is the choice that makes
  restarts affordable: N_s = 40 repetitions of a 7 s task are 4.7 minutes of a patient's time, and
  they are samples of the same demonstration distribution in every restart.

The weight vectors that enter (36)-(37) are fitted (eq. 35) to a trajectory the mode hands in:
by default the one the robot was asked to follow in that repetition (the refined plan q_d), so
that each cost rates the very trajectory it is attached to; the mode's ``fit=measured`` hands in
the patient's actual movement instead, the paper's wording (docs/passive.md, "Choices").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from exoapp.promp.model import ProMP, cost_weights, rmse_between, weighted_moments

Vec = NDArray[np.float64]
PHASES = ("explore", "improve", "done")


@dataclass
class RestartResult:
    iterations: int  # repetitions of this restart, exploration included
    converged: bool  # False: stopped at max_iterations
    mu: Vec
    cov: Vec
    expected_cost: float  # Σ w_i S_i under the final weights
    last_change_deg: float


@dataclass
class Settings:
    n_explore: int = 40
    temperature: float = 0.003
    restarts: int = 5
    max_iterations: int = 90
    tol_deg: float = 0.1
    cov_reg: float = 1e-8  # rad², added to Σ_ω's diagonal
    start_std: float = math.radians(0.2)  # rad

    @classmethod
    def from_config(cls, pc: Any) -> Settings:
        return cls(
            n_explore=pc.n_explore,
            temperature=pc.temperature,
            restarts=pc.restarts,
            max_iterations=max(pc.max_iterations, pc.n_explore + 1),
            tol_deg=pc.tol_deg,
            cov_reg=math.radians(pc.cov_reg_deg) ** 2,
            start_std=math.radians(pc.start_std_deg),
        )


@dataclass
class Individualizer:
    """Algorithm 3's state: what has been tried, what it cost, and the current distribution."""

    prior: ProMP  # the demonstrations' distribution (unconditioned)
    settings: Settings
    start: Vec  # the patient's start pose on the task joints (rad)
    phase: str = "explore"
    restart: int = 0
    k: int = 0  # repetitions in the current restart, exploration included
    explore_omegas: list[Vec] = field(default_factory=list)
    explore_costs: list[float] = field(default_factory=list)
    omegas: list[Vec] = field(default_factory=list)  # this restart's improvement trajectories
    costs: list[float] = field(default_factory=list)
    mu: Vec | None = None  # current distribution (None while exploring: the prior)
    cov: Vec | None = None
    last_mean: Vec | None = None  # mean trajectory of the previous distribution (rad)
    results: list[RestartResult] = field(default_factory=list)
    history: list[dict[str, Any]] = field(default_factory=list)  # one row per repetition
    best: int | None = None  # index into results once done
    grid: int = 100

    # ------------------------------------------------------------------ the distribution
    def current(self) -> ProMP:
        """The distribution the next reference is sampled from (unconditioned)."""
        if self.phase == "done":
            r = self.results[self.best or 0]
            return self._promp(r.mu, r.cov)
        if self.mu is None or self.cov is None:
            return self.prior
        return self._promp(self.mu, self.cov)

    def conditioned(self, dist: ProMP | None = None) -> ProMP:
        """A distribution conditioned on the start pose at phase 0."""
        return (dist or self.current()).condition(0.0, self.start, self.settings.start_std)

    def propose(self, rng: np.random.Generator) -> Vec:
        """The weights of the next repetition's reference (Algorithm 3, line 10); once done, the mean
        of the kept distribution (the individualized assistance)."""
        d = self.conditioned()
        if self.phase == "done":
            return d.mu.copy()
        return d.sample(rng)

    def original(self) -> Vec:
        """The original assistance: the demonstrations' mean, conditioned on the start pose."""
        return self.conditioned(self.prior).mu.copy()

    def _promp(self, mu: Vec, cov: Vec) -> ProMP:
        p = self.prior
        return ProMP(p.n_basis, p.n_joints, p.duration_s, mu, cov, p.width)

    def _moments(self) -> tuple[Vec, Vec, Vec, Vec]:
        om = np.array(self.explore_omegas + self.omegas)
        s = np.array(self.explore_costs + self.costs)
        w = cost_weights(s, self.settings.temperature)
        mu, cov = weighted_moments(om, w, self.settings.cov_reg)
        return mu, cov, w, s

    def _mean_traj(self, mu: Vec) -> Vec:
        return self._promp(mu, np.zeros((mu.size, mu.size))).trajectory(mu, self.grid)[0]

    # ------------------------------------------------------------------ one repetition
    def observe(self, omega: Vec, cost: float) -> dict[str, Any]:
        """Take in one repetition: the weights fitted to what the patient moved and its cost S.
        Returns the history row (phase, iteration, change of the mean trajectory)."""
        if not math.isfinite(cost):
            from exoapp.errors import ExoappError

            raise ExoappError(f"passive: the cost of repetition {self.k + 1} is {cost}")
        st = self.settings
        row: dict[str, Any] = {"restart": self.restart, "phase": self.phase, "cost": float(cost)}
        if self.phase == "done":
            self.history.append({**row, "k": self.k})
            return row
        self.k += 1
        row["k"] = self.k
        if self.phase == "explore":
            self.explore_omegas.append(np.asarray(omega, dtype=float).copy())
            self.explore_costs.append(float(cost))
            if len(self.explore_omegas) >= st.n_explore:
                self._start_improvement()
            self.history.append(row)
            return row
        self.omegas.append(np.asarray(omega, dtype=float).copy())
        self.costs.append(float(cost))
        mu, cov, w, s = self._moments()
        self.mu, self.cov = mu, cov
        mean = self._mean_traj(mu)
        change = math.degrees(rmse_between(mean, self.last_mean)) if self.last_mean is not None else math.inf
        self.last_mean = mean
        row["change_deg"] = change
        row["n_eff"] = float(1.0 / np.sum(w**2))
        converged = change < st.tol_deg
        if converged or self.k >= st.max_iterations:
            self.results.append(RestartResult(self.k, converged, mu, cov, float(w @ s), change))
            row["restart_done"] = True
            row["converged"] = converged
            self.restart += 1
            if self.restart >= st.restarts:
                self.phase = "done"
                self.best = int(np.argmin([r.expected_cost for r in self.results]))
            else:
                self._start_improvement()
        self.history.append(row)
        return row

    def _start_improvement(self) -> None:
        """Algorithm 3 at k = N_s: the weighted distribution of the exploration set."""
        self.phase = "improve"
        self.k = len(self.explore_omegas)
        self.omegas, self.costs = [], []
        mu, cov, _, _ = self._moments()
        self.mu, self.cov = mu, cov
        self.last_mean = self._mean_traj(mu)

    # ------------------------------------------------------------------ figures
    def spread_deg(self, dist: ProMP | None = None) -> float:
        """Mean std over the lift and the task joints of a distribution conditioned on the start
        (deg): the "width" of Figure 19."""
        _, std = self.conditioned(dist).mean_std(self.grid)
        return math.degrees(float(np.mean(std)))

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "phase": self.phase,
            "restart": self.restart,
            "k": self.k,
            "explored": len(self.explore_omegas),
            "restarts": [
                {
                    "iterations": r.iterations,
                    "converged": r.converged,
                    "expected_cost": r.expected_cost,
                    "spread_deg": self.spread_deg(self._promp(r.mu, r.cov)),
                }
                for r in self.results
            ],
        }
        if self.best is not None:
            out["best"] = self.best
            out["iterations"] = self.results[self.best].iterations
            out["spread_deg"] = self.spread_deg()
        return out

    # ------------------------------------------------------------------ persistence
    def to_dict(self) -> dict[str, Any]:
        def arr(a: Vec | None) -> Any:
            return None if a is None else np.asarray(a).tolist()

        p = self.prior
        return {
            "prior": {
                "n_basis": p.n_basis,
                "n_joints": p.n_joints,
                "duration_s": p.duration_s,
                "width": p.width,
                "mu": arr(p.mu),
                "cov": arr(p.cov),
            },
            "settings": self.settings.__dict__.copy(),
            "start": arr(self.start),
            "phase": self.phase,
            "restart": self.restart,
            "k": self.k,
            "explore_omegas": [arr(o) for o in self.explore_omegas],
            "explore_costs": list(self.explore_costs),
            "omegas": [arr(o) for o in self.omegas],
            "costs": list(self.costs),
            "mu": arr(self.mu),
            "cov": arr(self.cov),
            "last_mean": arr(self.last_mean),
            "results": [
                {
                    "iterations": r.iterations,
                    "converged": r.converged,
                    "mu": arr(r.mu),
                    "cov": arr(r.cov),
                    "expected_cost": r.expected_cost,
                    "last_change_deg": r.last_change_deg if math.isfinite(r.last_change_deg) else None,
                }
                for r in self.results
            ],
            "history": [
                {k: (v if not isinstance(v, float) or math.isfinite(v) else None) for k, v in h.items()}
                for h in self.history
            ],
            "best": self.best,
            "grid": self.grid,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Individualizer:
        def arr(a: Any) -> Vec | None:
            return None if a is None else np.asarray(a, dtype=float)

        p = d["prior"]
        prior = ProMP(
            int(p["n_basis"]),
            int(p["n_joints"]),
            float(p["duration_s"]),
            np.asarray(p["mu"], dtype=float),
            np.asarray(p["cov"], dtype=float),
            float(p["width"]),
        )
        if d["phase"] not in PHASES:
            raise ValueError(f"unknown phase {d['phase']!r}")
        return cls(
            prior=prior,
            settings=Settings(**d["settings"]),
            start=np.asarray(d["start"], dtype=float),
            phase=d["phase"],
            restart=int(d["restart"]),
            k=int(d["k"]),
            explore_omegas=[np.asarray(o, dtype=float) for o in d["explore_omegas"]],
            explore_costs=[float(c) for c in d["explore_costs"]],
            omegas=[np.asarray(o, dtype=float) for o in d["omegas"]],
            costs=[float(c) for c in d["costs"]],
            mu=arr(d["mu"]),
            cov=arr(d["cov"]),
            last_mean=arr(d["last_mean"]),
            results=[
                RestartResult(
                    int(r["iterations"]),
                    bool(r["converged"]),
                    np.asarray(r["mu"], dtype=float),
                    np.asarray(r["cov"], dtype=float),
                    float(r["expected_cost"]),
                    math.inf if r["last_change_deg"] is None else float(r["last_change_deg"]),
                )
                for r in d["results"]
            ],
            history=list(d["history"]),
            best=d["best"],
            grid=int(d["grid"]),
        )
