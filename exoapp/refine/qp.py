"""The refinement QP of eq. (11), solved with piqp at every planning step.

Over a horizon of N_p planning steps of Δt (``refinement.period_s``)::

    min   Σᵢ ‖q_d⁽ⁱ⁾ − q_r⁽ⁱ⁾‖²_Q + ‖u_d⁽ⁱ⁾‖²_R + w_s (s⁽ⁱ⁾)²  + ρ₁·1ᵀσ + ρ₂‖σ‖²
    s.t.  q⁽ⁱ⁺¹⁾ = q⁽ⁱ⁾ + Δt v⁽ⁱ⁾ + ½Δt² u⁽ⁱ⁾,   v⁽ⁱ⁺¹⁾ = v⁽ⁱ⁾ + Δt u⁽ⁱ⁾          (x_d = [q_d, q̇_d])
          s⁽ⁱ⁺¹⁾ = s⁽ⁱ⁾ − Δt (∂f/∂τ_e)ᵀ K_a v⁽ⁱ⁾ − Δt (∂f/∂τ_e)ᵀ C_a u⁽ⁱ⁾              (the s-state)
          q_min − σ_lo ≤ q⁽ⁱ⁾,  q⁽ⁱ⁾ + c·v⁽ⁱ⁾ ≥ q_min − σ_lo  (and the same at q_max with σ_hi)
          |v⁽ⁱ⁾| ≤ v_max,  |u⁽ⁱ⁾| ≤ a_max,  σ ≥ 0

with K_a = w(s) K_d and C_a = w(s) C_d (eq. 42) and x⁽⁰⁾, s⁽⁰⁾ fixed to the current state.

Choices the paper leaves open (docs/refinement.md):

* **Exact discretization.** (11) writes the double integrator with forward Euler (B = [0; IΔt]);
  here B = [½Δt² I; Δt I], the exact zero-order hold, so the plan's knots are exactly the states the
  control task passes through when it interpolates with constant acceleration between them.
* **Braking constraint** q + c·v ≥ q_min with c = v_max / a_max (and its mirror at q_max). A 70 ms
  horizon is shorter than the time to stop from full speed, so position bounds alone can become
  infeasible one plan later. With this constraint, braking at a_max keeps it satisfied (its time
  derivative is v + c·a_max ≥ 0), so every plan leaves the next one feasible; near a bound it caps
  the approach speed at (q − q_min)/c, the "predetermined maximum speed" of the paper's mirroring
  experiment.
* **Soft bounds.** One slack per joint and side, with an exact (linear) penalty ρ₁ large enough that
  the bounds hold whenever they can, keeps the QP solvable when the start itself is outside the
  range (a session that starts outside a tightened range, a measured state after a push). The
  slack is reported with every plan.
* **w_s.** The paper weights s² by one; the score's scale is the detector's, so w_s is a config value.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import piqp
import scipy.sparse as sp
from numpy.typing import NDArray

from exoapp.config import RefinementConfig

Vec = NDArray[np.float64]
N = 5


@dataclass
class Plan:
    """A solved plan: knots i = 0..N_p at t0 + i·dt (q, v: (N_p+1, 5); u: (N_p, 5); s: (N_p+1,))."""

    t0: float
    dt: float
    q: Vec
    v: Vec
    u: Vec
    s: Vec
    a_max: Vec  # rad/s², the acceleration bound the plan was made under (used to brake past its end)
    status: str = "solved"
    slack_rad: float = 0.0  # largest bound violation the plan accepted (0 when the bounds hold)
    solve_s: float = 0.0

    @property
    def horizon(self) -> int:
        return int(self.u.shape[0])

    def sample(self, t: float, q_out: Vec, v_out: Vec, a_out: Vec) -> None:
        """The planned state at time t (written into the three 5-vectors): constant acceleration
        u⁽ⁱ⁾ between knots i and i+1. Past the last knot (the planner is late) the plan brakes to
        rest at a_max, so a stalled planner stops the arm instead of letting it coast."""
        tau = t - self.t0
        i = int(tau / self.dt) if tau > 0.0 else 0
        n = self.horizon
        if i < n:
            r = tau - i * self.dt if tau > 0.0 else 0.0
            u = self.u[i]
            np.multiply(u, 0.5 * r * r, out=q_out)
            q_out += self.q[i]
            np.multiply(self.v[i], r, out=a_out)  # a_out as scratch
            q_out += a_out
            np.multiply(u, r, out=v_out)
            v_out += self.v[i]
            a_out[:] = u
            return
        # Beyond the horizon (the planner is late): brake to rest from the last knot.
        brake_after_horizon(self.q[n], self.v[n], tau - n * self.dt, self.a_max, q_out, v_out, a_out)


def brake_after_horizon(q0: Vec, v0: Vec, r: float, a_max: Vec, q_out: Vec, v_out: Vec, a_out: Vec) -> None:
    """Constant deceleration a_max (per joint) from (q0, v0) for r seconds, then rest."""
    t_stop = np.abs(v0) / a_max
    rr = np.minimum(r, t_stop)
    sgn = np.sign(v0)
    np.multiply(-sgn, a_max, out=a_out)
    a_out[r >= t_stop] = 0.0
    q_out[:] = q0 + v0 * rr - 0.5 * sgn * a_max * rr * rr
    v_out[:] = v0 - sgn * a_max * rr


def hold_plan(t0: float, q: Vec, a_max: Vec, cfg: RefinementConfig) -> Plan:
    """A plan that stays at rest at q (the fallback before the first solve)."""
    n = cfg.horizon
    return Plan(
        t0,
        cfg.period_s,
        np.repeat(np.asarray(q, dtype=float)[None, :], n + 1, axis=0),
        np.zeros((n + 1, N)),
        np.zeros((n, N)),
        np.zeros(n + 1),
        np.asarray(a_max, dtype=float),
        status="hold",
    )


def brake_plan(t0: float, q0: Vec, v0: Vec, a_max: Vec, cfg: RefinementConfig, status: str) -> Plan:
    """The fallback when a solve fails: decelerate at a_max from (q0, v0) to rest, then hold."""
    n, dt = cfg.horizon, cfg.period_s
    q = np.zeros((n + 1, N))
    v = np.zeros((n + 1, N))
    u = np.zeros((n, N))
    a = np.zeros(N)
    for i in range(n + 1):
        brake_after_horizon(q0, v0, i * dt, a_max, q[i], v[i], a)
    for i in range(n):
        u[i] = (v[i + 1] - v[i]) / dt
    # Knot positions are re-derived from the exact ZOH so the plan is self-consistent.
    for i in range(n):
        q[i + 1] = q[i] + dt * v[i] + 0.5 * dt * dt * u[i]
    return Plan(t0, dt, q, v, u, np.zeros(n + 1), np.asarray(a_max, dtype=float), status=status)


class RefinementQP:
    """Eq. (11) for 5 joints over ``cfg.horizon`` steps, set up once and updated per plan.

    Variables, in order: u⁽⁰..ᴺ⁻¹⁾ (5 each), then for i = 1..N: q⁽ⁱ⁾, v⁽ⁱ⁾ (5 each), s⁽ⁱ⁾; then σ_lo,
    σ_hi (5 each). Only the cost's linear term (q_r), the equality right-hand side (x⁽⁰⁾, s⁽⁰⁾) and
    the s-row coefficients (∂f/∂τ_e, w) change between plans; the sparsity pattern never does.
    """

    def __init__(
        self,
        cfg: RefinementConfig,
        *,
        q_min: Vec,
        q_max: Vec,
        v_max: Vec,
        a_max: Vec,
        C_d: Vec,
        K_d: Vec,
    ) -> None:
        self.cfg = cfg
        self.n_p = n_p = cfg.horizon
        self.dt = cfg.period_s
        self.q_min = np.asarray(q_min, dtype=float)
        self.q_max = np.asarray(q_max, dtype=float)
        if np.any(self.q_min >= self.q_max):
            raise ValueError("refinement: every q_min must be below its q_max")
        self.v_max = np.asarray(v_max, dtype=float)
        self.a_max = np.asarray(a_max, dtype=float)
        self.C_d = np.asarray(C_d, dtype=float)
        self.K_d = np.asarray(K_d, dtype=float)
        self.c_brake = self.v_max / self.a_max
        self._base = 5 * n_p  # u⁽⁰..ᴺ⁻¹⁾ come first, then 11 variables per stage
        self.isl = self._base + 11 * n_p
        self.ish = self.isl + 5
        self.nz = self.ish + 5
        self._build()

    # ------------------------------------------------------------------ variable indices
    def iu(self, i: int) -> int:
        """First index of u⁽ⁱ⁾, i = 0..N-1."""
        return 5 * i

    def iq(self, i: int) -> int:
        """First index of q⁽ⁱ⁾, i = 1..N."""
        return self._base + 11 * (i - 1)

    def iv(self, i: int) -> int:
        return self._base + 11 * (i - 1) + 5

    def is_(self, i: int) -> int:
        return self._base + 11 * (i - 1) + 10

    # ------------------------------------------------------------------ set-up
    def _build(self) -> None:
        cfg, n_p, dt = self.cfg, self.n_p, self.dt
        nz = self.nz
        Q = np.asarray(cfg.q_weight, dtype=float)
        R = np.asarray(cfg.r_weight, dtype=float)
        pdiag = np.zeros(nz)
        for i in range(n_p):
            pdiag[self.iu(i) : self.iu(i) + 5] = 2.0 * R
        for i in range(1, n_p + 1):
            pdiag[self.iq(i) : self.iq(i) + 5] = 2.0 * Q
            pdiag[self.is_(i)] = 2.0 * cfg.s_weight
        pdiag[self.isl : self.nz] = 2.0 * cfg.slack_quadratic
        self.P = sp.diags(pdiag, format="csc")
        self.c = np.zeros(nz)
        self.c[self.isl : self.nz] = cfg.slack_linear
        self._Q2 = 2.0 * Q

        # Equalities: 11 rows per stage (q 5, v 5, s 1).
        rows, cols, vals = [], [], []
        self._s_entries: list[tuple[int, int, str, int]] = []  # (row, col, 'K'|'C', joint)

        def add(r: int, c_: int, v: float) -> None:
            rows.append(r)
            cols.append(c_)
            vals.append(v)

        for i in range(n_p):  # stage i -> i+1
            r0 = 11 * i
            for j in range(5):
                add(r0 + j, self.iq(i + 1) + j, 1.0)
                add(r0 + j, self.iu(i) + j, -0.5 * dt * dt)
                add(r0 + 5 + j, self.iv(i + 1) + j, 1.0)
                add(r0 + 5 + j, self.iu(i) + j, -dt)
                if i > 0:
                    add(r0 + j, self.iq(i) + j, -1.0)
                    add(r0 + j, self.iv(i) + j, -dt)
                    add(r0 + 5 + j, self.iv(i) + j, -1.0)
            rs = r0 + 10
            add(rs, self.is_(i + 1), 1.0)
            if i > 0:
                add(rs, self.is_(i), -1.0)
            for j in range(5):
                self._s_entries.append((rs, self.iu(i) + j, "C", j))
                add(rs, self.iu(i) + j, 1.0)  # placeholder, set per plan (kept explicit)
                if i > 0:
                    self._s_entries.append((rs, self.iv(i) + j, "K", j))
                    add(rs, self.iv(i) + j, 1.0)
        A = sp.csc_matrix((vals, (rows, cols)), shape=(11 * n_p, nz))
        A.sort_indices()
        self.A = A
        # Where each s-row coefficient lives in A.data (csc: column-major).
        self._s_pos = np.array([self._data_index(A, r, c_) for r, c_, _, _ in self._s_entries])
        self._s_kind_K = np.array([k == "K" for _, _, k, _ in self._s_entries])
        self._s_joint = np.array([j for _, _, _, j in self._s_entries])
        self.b = np.zeros(11 * n_p)

        # Inequalities: per stage, 4 rows per joint (position lo/hi, braking lo/hi).
        rows, cols, vals = [], [], []
        hl, hu = [], []
        r = 0
        for i in range(1, n_p + 1):
            for j in range(5):
                q, v = self.iq(i) + j, self.iv(i) + j
                for with_v in (False, True):
                    # lower: q (+ c v) + σ_lo ≥ q_min
                    add(r, q, 1.0)
                    if with_v:
                        add(r, v, self.c_brake[j])
                    add(r, self.isl + j, 1.0)
                    hl.append(self.q_min[j])
                    hu.append(math.inf)
                    r += 1
                    # upper: q (+ c v) − σ_hi ≤ q_max
                    add(r, q, 1.0)
                    if with_v:
                        add(r, v, self.c_brake[j])
                    add(r, self.ish + j, -1.0)
                    hl.append(-math.inf)
                    hu.append(self.q_max[j])
                    r += 1
        self.G = sp.csc_matrix((vals, (rows, cols)), shape=(r, nz))
        self.h_l = np.array(hl)
        self.h_u = np.array(hu)

        x_l = np.full(nz, -math.inf)
        x_u = np.full(nz, math.inf)
        for i in range(n_p):
            x_l[self.iu(i) : self.iu(i) + 5] = -self.a_max
            x_u[self.iu(i) : self.iu(i) + 5] = self.a_max
        for i in range(1, n_p + 1):
            x_l[self.iv(i) : self.iv(i) + 5] = -self.v_max
            x_u[self.iv(i) : self.iv(i) + 5] = self.v_max
        x_l[self.isl : self.nz] = 0.0
        self.x_l, self.x_u = x_l, x_u

        self.solver = piqp.SparseSolver()
        st = self.solver.settings
        st.verbose = False
        st.max_iter = cfg.max_iter
        st.eps_abs = cfg.eps_abs
        st.eps_rel = cfg.eps_rel
        self._set_s_coefficients(np.zeros(5), 1.0)
        self.solver.setup(self.P, self.c, self.A, self.b, self.G, self.h_l, self.h_u, self.x_l, self.x_u)
        self._g_last = np.zeros(5)
        self._w_last = 1.0

    @staticmethod
    def _data_index(A: sp.csc_matrix, r: int, c_: int) -> int:
        lo, hi = A.indptr[c_], A.indptr[c_ + 1]
        k = lo + int(np.searchsorted(A.indices[lo:hi], r))
        assert A.indices[k] == r
        return int(k)

    def _set_s_coefficients(self, g: Vec, w: float) -> None:
        """A's s-rows: +Δt gᵀK_a on v⁽ⁱ⁾ and +Δt gᵀC_a on u⁽ⁱ⁾ (moved to the left-hand side)."""
        gK = self.dt * g * (w * self.K_d)
        gC = self.dt * g * (w * self.C_d)
        coef = np.where(self._s_kind_K, gK[self._s_joint], gC[self._s_joint])
        self.A.data[self._s_pos] = coef
        self._gK = gK

    # ------------------------------------------------------------------ solve
    def solve(
        self,
        t0: float,
        q0: Vec,
        v0: Vec,
        q_r: Vec,
        *,
        s0: float = 0.0,
        grad_tau_e: Vec | None = None,
        w: float = 1.0,
    ) -> Plan | None:
        """Plan from x⁽⁰⁾ = (q0, v0), s⁽⁰⁾ = s0 toward q_r ((N_p, 5): the reference at knots 1..N_p).
        Returns None when piqp does not report a solution (the caller falls back and logs it)."""
        n_p, dt = self.n_p, self.dt
        g = np.zeros(5) if grad_tau_e is None else np.asarray(grad_tau_e, dtype=float)
        t_start = time.perf_counter()
        update_A = not (np.array_equal(g, self._g_last) and w == self._w_last)
        if update_A:
            self._set_s_coefficients(g, w)
            self._g_last, self._w_last = g.copy(), w
        for i in range(1, n_p + 1):
            k = self.iq(i)
            self.c[k : k + 5] = -self._Q2 * q_r[i - 1]
        b = self.b
        b[0:5] = q0 + dt * v0
        b[5:10] = v0
        b[10] = s0 - float(self._gK @ v0)
        if update_A:
            self.solver.update(c=self.c, A=self.A, b=b)
        else:
            self.solver.update(c=self.c, b=b)
        status = self.solver.solve()
        solve_s = time.perf_counter() - t_start
        if status != piqp.PIQP_SOLVED:
            self.last_status = status.name if hasattr(status, "name") else str(status)
            return None
        z = self.solver.result.x
        if not np.all(np.isfinite(z)):
            self.last_status = "non-finite solution"
            return None
        q = np.empty((n_p + 1, 5))
        v = np.empty((n_p + 1, 5))
        s = np.empty(n_p + 1)
        u = z[: 5 * n_p].reshape(n_p, 5).copy()
        q[0], v[0], s[0] = q0, v0, s0
        for i in range(1, n_p + 1):
            q[i] = z[self.iq(i) : self.iq(i) + 5]
            v[i] = z[self.iv(i) : self.iv(i) + 5]
            s[i] = z[self.is_(i)]
        slack = float(max(z[self.isl : self.nz].max(), 0.0))
        self.last_status = "solved"
        return Plan(t0, dt, q, v, u, s, self.a_max, status="solved", slack_rad=slack, solve_s=solve_s)
