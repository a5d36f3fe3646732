"""The refinement QP (eq. 11), preemptive tuning (Algorithm 1) and the refiner's fallbacks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from exoapp.config import AppConfig, RefinementConfig, from_dict
from exoapp.errors import ConfigError
from exoapp.refine.planner import RefinementError, Refiner, check_range, plan_range
from exoapp.refine.preemptive import cantelli_bound, preemptive_tune
from exoapp.refine.qp import RefinementQP

D = math.radians
LO = np.radians([-40.0, 20.0, -25.0, 0.0, -25.0])
HI = np.radians([10.0, 80.0, 25.0, 60.0, 25.0])


# ---------------------------------------------------------------- Algorithm 1
def test_cantelli_bound_is_an_upper_bound_of_a_gaussian_tail() -> None:
    rng = np.random.default_rng(0)
    for sigma, delta in ((0.01, 0.02), (0.05, 0.05), (0.02, 0.1)):
        x = rng.normal(0.0, sigma, 200_000)
        p = float(np.mean(x >= delta))
        b = float(cantelli_bound(np.array([sigma]), np.array([delta]))[0])
        assert b == pytest.approx(sigma**2 / (sigma**2 + delta**2))
        assert p <= b


def test_a_tight_distribution_is_followed() -> None:
    q = np.radians([-10.0, 40.0, 0.0, 30.0, 0.0])
    mean = q + np.outer(np.arange(1, 8), np.radians([0.5, 1.0, -0.5, 1.0, 0.2]))
    std = np.full((7, 5), D(0.2))
    q_r, held = preemptive_tune(mean, std, q, LO, HI, eps=0.1)
    assert not held.any()
    np.testing.assert_allclose(q_r[1:], mean)
    np.testing.assert_allclose(q_r[0], q)


def test_a_distribution_that_threatens_the_bound_holds_the_previous_reference() -> None:
    # Joint 2 heads for its 20 deg bound; its spread grows with the step. Joint 4 is far inside.
    q = np.radians([-10.0, 26.0, 0.0, 30.0, 0.0])
    mean = np.repeat(q[None], 7, axis=0)
    mean[:, 1] = np.radians(26.0 - 1.0 * np.arange(1, 8))  # 25, 24, ... 19 deg
    mean[:, 3] = np.radians(30.0 + np.arange(1, 8))
    std = np.repeat(np.radians(0.4 * np.arange(1, 8))[:, None], 5, axis=1)
    eps = 0.1
    q_r, held = preemptive_tune(mean, std, q, LO, HI, eps)
    # The bound test by hand, step by step, for joint 2.
    prev = q[1]
    first_hold = None
    for t in range(1, 8):
        delta = min(abs(prev - LO[1]), abs(HI[1] - prev))
        b = std[t - 1, 1] ** 2 / (std[t - 1, 1] ** 2 + delta**2)
        if b > eps and first_hold is None:
            first_hold = t
        prev = mean[t - 1, 1]
    assert first_hold is not None and first_hold < 7, "the case must reach the bound inside the horizon"
    assert not held[: first_hold - 1, 1].any()
    assert held[first_hold - 1, 1]
    assert q_r[first_hold, 1] == q_r[first_hold - 1, 1]  # the previous reference, held
    assert q_r[:, 1].min() >= LO[1]  # it never commands past the bound
    assert not held[:, 3].any()  # the joint far from its bounds follows its mean


def test_a_previous_mean_outside_the_range_holds() -> None:
    q = np.radians([-10.0, 21.0, 0.0, 30.0, 0.0])
    mean = np.repeat(q[None], 7, axis=0)
    mean[:, 1] = np.radians([19.0, 18.0, 17.0, 16.0, 15.0, 14.0, 13.0])  # crosses at step 1
    std = np.full((7, 5), D(0.05))
    q_r, held = preemptive_tune(mean, std, q, LO, HI, eps=0.1)
    assert not held[0, 1]  # step 1: q is inside and the spread is tiny: the mean is accepted ...
    assert held[1:, 1].all()  # ... then every step holds it; the QP's bound does the rest
    assert np.all(q_r[1:, 1] == mean[0, 1])


def test_preemptive_tuning_rejects_bad_shapes_and_eps() -> None:
    with pytest.raises(ValueError, match="must both be"):
        preemptive_tune(np.zeros((7, 5)), np.zeros((7, 4)), np.zeros(5), LO, HI, 0.1)
    with pytest.raises(ValueError, match="eps"):
        preemptive_tune(np.zeros((7, 5)), np.zeros((7, 5)), np.zeros(5), LO, HI, 1.5)


# ---------------------------------------------------------------- the QP
def _qp(cfg: RefinementConfig | None = None) -> RefinementQP:
    app = AppConfig()
    rc = cfg or app.refinement
    return RefinementQP(
        rc,
        q_min=LO,
        q_max=HI,
        v_max=np.array(rc.qd_max_rad_s),
        a_max=np.array(rc.qdd_max_rad_s2),
        C_d=np.array(app.controller.C_d),
        K_d=np.array(app.controller.K_d),
    )


def _closed_loop(qp: RefinementQP, target: np.ndarray, steps: int, **kw: object) -> tuple[np.ndarray, ...]:
    q = np.radians([-10.0, 40.0, 0.0, 30.0, 0.0])
    v = np.zeros(5)
    qs, vs, us = [], [], []
    for k in range(steps):
        p = qp.solve(k * qp.dt, q, v, np.repeat(target[None], qp.n_p, axis=0), **kw)  # type: ignore[arg-type]
        assert p is not None, qp.last_status
        qs.append(p.q)
        vs.append(p.v)
        us.append(p.u)
        q, v = p.q[1].copy(), p.v[1].copy()
    return np.array(qs), np.array(vs), np.array(us)


def test_plans_keep_the_bounds_and_limits_under_a_jump_below_the_bound() -> None:
    qp = _qp()
    target = np.radians([-10.0, 0.0, 0.0, 30.0, 0.0])  # joint 2: 20 deg below its bound
    qs, vs, us = _closed_loop(qp, target, 150)
    assert qs[:, :, 1].min() >= LO[1] - 1e-6
    assert np.abs(vs).max() <= qp.v_max.max() + 1e-6
    assert np.abs(us).max() <= qp.a_max.max() + 1e-6
    assert qs[-1, 0, 1] == pytest.approx(LO[1], abs=D(0.05))  # it settles at the bound
    # The knots obey the exact discretization: q' = q + dt v + dt^2/2 u.
    dt = qp.dt
    np.testing.assert_allclose(qs[:, 1:], qs[:, :-1] + dt * vs[:, :-1] + 0.5 * dt * dt * us, atol=1e-7)


def test_a_reachable_reference_is_tracked() -> None:
    qp = _qp()
    target = np.radians([-5.0, 45.0, 5.0, 40.0, -5.0])
    qs, _, _ = _closed_loop(qp, target, 200)
    np.testing.assert_allclose(qs[-1, 0], target, atol=D(0.01))


def test_the_s_state_pulls_the_plan_down_the_score_gradient() -> None:
    app = AppConfig()
    rc = from_dict(RefinementConfig, {"s_weight": 1.0})
    qp = _qp(rc)
    target = np.radians([-10.0, 40.0, 0.0, 30.0, 0.0])
    # A score rising with joint 1: ds/dq1 = 20 /rad, as a torque gradient g = -ds/dq / (w K_d).
    w = 1.5
    g = np.zeros(5)
    g[0] = -20.0 / (w * app.controller.K_d[0])
    with_s, _, _ = _closed_loop(qp, target, 100, s0=2.0, grad_tau_e=g, w=w)
    without, _, _ = _closed_loop(_qp(rc), target, 100, s0=2.0, grad_tau_e=np.zeros(5), w=w)
    assert with_s[-1, 0, 0] < target[0] - D(0.5)  # pulled toward lower score
    np.testing.assert_allclose(without[-1, 0], target, atol=D(0.01))  # no gradient: no pull
    np.testing.assert_allclose(with_s[-1, 0, 1:], target[1:], atol=D(0.01))  # only joint 1 moves


def test_plan_sampling_is_continuous_and_brakes_past_its_end() -> None:
    qp = _qp()
    q0 = np.radians([-10.0, 40.0, 0.0, 30.0, 0.0])
    p = qp.solve(0.0, q0, np.zeros(5), np.repeat(np.radians([-10.0, 60.0, 0.0, 30.0, 0.0])[None], 7, 0))
    assert p is not None
    q, v, a = np.zeros(5), np.zeros(5), np.zeros(5)
    for i in range(p.horizon):
        p.sample(i * p.dt, q, v, a)
        np.testing.assert_allclose(q, p.q[i], atol=1e-12)
        np.testing.assert_allclose(v, p.v[i], atol=1e-12)
        p.sample((i + 1) * p.dt - 1e-12, q, v, a)
        np.testing.assert_allclose(q, p.q[i + 1], atol=1e-9)
    # Past its end a plan decelerates at a_max and comes to rest.
    p.sample(p.horizon * p.dt + 2.0, q, v, a)
    assert np.abs(v).max() == 0.0 and np.abs(a).max() == 0.0


# ---------------------------------------------------------------- the refiner
def test_a_failed_solve_brakes_logs_and_too_many_stop() -> None:
    cfg = from_dict(AppConfig, {"refinement": {"max_failures": 3}})
    events: list[tuple[str, str]] = []
    q0 = np.radians([-10.0, 40.0, 0.0, 30.0, 0.0])
    r = Refiner(cfg, q0, log_event=lambda kind, msg, **kw: events.append((kind, msg)))
    knots = np.repeat(np.radians([-10.0, 60.0, 0.0, 30.0, 0.0])[None], 7, 0)
    for k in range(20):  # get moving
        r.replan(k * 0.01, knots)
    assert r.plan.status == "solved" and np.abs(r.plan.v[0]).max() > 0.1
    r.qp.solver.settings.max_iter = 1  # a real failure: piqp stops before it converges
    r.replan(0.2, knots)
    assert r.plan.status.startswith("braking")
    assert [k for k, _ in events] == ["refine.failed"]
    # The braking plan decelerates: speed falls step after step, and ends at rest.
    sp = np.abs(r.plan.v).max(axis=1)
    assert np.all(np.diff(sp) <= 1e-12) and sp[0] > sp[-1]
    r.replan(0.21, knots)
    with pytest.raises(RefinementError, match="3 times in a row"):
        r.replan(0.22, knots)


def test_a_nan_reference_is_refused() -> None:
    cfg = AppConfig()
    r = Refiner(cfg, np.zeros(5) + 0.1, log_event=lambda *a, **k: None)
    knots = np.full((7, 5), np.nan)
    with pytest.raises(RefinementError, match="NaN"):
        r.replan(0.0, knots)


def test_plan_ranges_may_only_tighten_the_robot_range() -> None:
    cfg = AppConfig()
    lo, hi = plan_range(cfg)
    m = D(cfg.safety.soft_margin_deg)
    np.testing.assert_allclose(lo, np.radians(cfg.robot.q_min_deg) + m)
    np.testing.assert_allclose(hi, np.radians(cfg.robot.q_max_deg) - m)
    wide = from_dict(AppConfig, {"refinement": {"q_min_deg": [-100, 0, 0, 0, 0], "q_max_deg": [10] * 5}})
    with pytest.raises(ConfigError, match="wider than the session range"):
        plan_range(wide)
    with pytest.raises(ConfigError, match="not below"):
        check_range(np.full(5, 0.2), np.full(5, 0.1), np.full(5, -1.0), np.full(5, 1.0), "k")
