"""exoapp eval score-lever (exoapp/eval/score_lever.py): the analysis on known inputs, and one short
run end to end."""

from __future__ import annotations

import numpy as np
import pytest

from exoapp.detect.diffusion import GRAD_SAMPLES
from exoapp.detect.windows import L_S, N_C, TAU_E
from exoapp.eval.score_lever import lever, response, run


class _Scorer:
    """s = a·(mean τ_e of the newest GRAD_SAMPLES samples) + c·‖that mean‖²: linear when c = 0."""

    def __init__(self, a: np.ndarray, c: float) -> None:
        self.a, self.c = a, c

    def _m(self, w: np.ndarray) -> np.ndarray:
        return w[L_S - GRAD_SAMPLES :, TAU_E].mean(axis=0)

    def score(self, w: np.ndarray) -> float:
        m = self._m(w)
        return float(self.a @ m + self.c * m @ m)

    def score_and_grad(self, w: np.ndarray) -> tuple[float, np.ndarray]:
        m = self._m(w)  # δ moves all GRAD_SAMPLES samples, so ∂s/∂δ = ∂s/∂m
        return self.score(w), self.a + 2.0 * self.c * m


def _samples(n: int = 3 * L_S) -> np.ndarray:
    return np.random.default_rng(0).normal(size=(n, N_C))


def test_lever_matches_a_linear_score_and_sees_a_curved_one_overshoot() -> None:
    a = np.array([0.3, -0.2, 0.0, 0.1, 0.05])
    lin = lever(_samples(), _Scorer(a, 0.0), every=50)
    rows = lin["windows"]
    assert len(rows) == 5 and all(r["grad_norm_per_Nm"] == pytest.approx(np.linalg.norm(a)) for r in rows)
    for r in rows:
        for st in r["steps"]:
            assert st["actual"] == pytest.approx(st["predicted"], abs=1e-12)
            assert st["actual"] < r["s"]
    # With curvature the same steps lower s less than the tangent promises, and the largest step
    # can raise it.
    cur = lever(_samples(), _Scorer(a, 2.0), every=50)
    for r in cur["windows"]:
        for st in r["steps"]:
            assert st["actual"] > st["predicted"]
    big = [r["steps"][-1] for r in cur["windows"]]
    assert any(st["actual"] > r["s"] for st, r in zip(big, cur["windows"], strict=True))
    summ = [v for v in (cur["normal"], cur["anomalous"]) if v is not None]
    assert sum(v["windows"] for v in summ) == 5


def test_response_tells_a_held_lever_from_a_passing_one() -> None:
    rate = 1000.0
    rng = np.random.default_rng(1)
    n = 20000
    dev = np.zeros((n, 5))
    # A random staircase of plan deviations (held 50-300 ms), on joints 2 and 4.
    k = 0
    while k < n:
        d = int(rng.integers(50, 300))
        dev[k : k + d, [1, 3]] = rng.normal(scale=0.01, size=2)
        k += d
    q_r = np.zeros((n, 5))
    q_d = q_r + dev
    K = 100.0
    held = -K * dev  # eq. (11)'s patient, held still: τ_e follows −K δq_d for as long as it lasts
    # A patient carried along: q follows q_d with a 10 ms lag, τ_e = K (q − q_d) dies away.
    q = np.zeros((n, 5))
    a = 1.0 / 10.0
    for i in range(1, n):
        q[i] = q[i - 1] + a * (q_d[i] - q[i - 1])
    passing = K * (q - q_d)
    r_held = response(q_d, q_r, held, q_d * 0.0, rate)
    r_pass = response(q_d, q_r, passing, q, rate)
    for j in ("joint_2", "joint_4"):
        assert r_held[j]["tau_e_held_Nm_per_rad"] == pytest.approx(-K, rel=0.02)
        assert r_held[j]["tau_e_r2"] > 0.99
        assert abs(r_pass[j]["tau_e_held_Nm_per_rad"]) < 0.05 * K
        assert r_pass[j]["tau_e_first_tap_Nm_per_rad"] < -0.5 * K  # the step is felt at first
        assert r_pass[j]["q_held_per_rad"] == pytest.approx(1.0, abs=0.05)


def test_a_short_run_end_to_end(tmp_path, ueadl) -> None:  # type: ignore[no-untyped-def]
    """The passive task's demonstrations are UE-ADL trials."""
    r = run(seed=0, n_lifts=1, s_weights=(1.0, 0.0), sessions_dir=tmp_path)
    a, b = r["sweep"]
    assert (a["s_weight"], b["s_weight"]) == (1.0, 0.0)
    # The original assistance is played without refinement: the same seed gives the same lifts.
    assert len(a["original_scores"]) == 2 and a["original_scores"] == b["original_scores"]
    assert len(a["lift_scores"]) == len(b["lift_scores"]) == 1
    assert r["lever_session"] == a["session"]
    lev = [v for v in (r["lever"]["normal"], r["lever"]["anomalous"]) if v is not None]
    assert sum(v["windows"] for v in lev) >= 20 and all(v["grad_norm_median"] > 0 for v in lev)
    for j in ("joint_2", "joint_4"):
        assert np.isfinite(r["response"][j]["tau_e_held_Nm_per_rad"])
        assert r["model_tau_e_per_rad"][j]["at_low_score"] == pytest.approx(-100.0, rel=1e-3)


def test_a_bad_s_weight_is_refused_before_any_session() -> None:
    from exoapp.errors import ExoappError

    with pytest.raises(ExoappError, match="s_weight must be >= 0"):
        run(s_weights=(-1.0, 1.0))
