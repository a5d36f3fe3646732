"""ProMPs, the weighted update of Algorithm 3, and patient profiles (exoapp/promp, docs/passive.md)."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from exoapp.promp.individualize import Individualizer, Settings
from exoapp.promp.model import ProMP, basis, cost_weights, fit_weights, weighted_moments
from exoapp.promp.profile import PatientProfile, ProfileError, list_profiles


def _demos(rng: np.random.Generator, n: int = 60, grid: int = 80) -> list[np.ndarray]:
    """Smooth random lifts of 2 joints: a minimum-jerk rise with random amplitude, timing and bias."""
    z = np.linspace(0, 1, grid)
    out = []
    for _ in range(n):
        a = rng.normal([0.6, -0.8], [0.08, 0.1])
        b = rng.normal([0.0, 1.1], [0.03, 0.05])
        zz = np.clip(z * rng.uniform(0.9, 1.1), 0, 1)
        s = 10 * zz**3 - 15 * zz**4 + 6 * zz**5
        out.append(b + np.outer(s, a))
    return out


def test_basis_is_normalized_and_its_derivatives_match_finite_differences() -> None:
    z = np.linspace(0.0, 1.0, 401)
    phi, dphi, ddphi = basis(z, 8)
    np.testing.assert_allclose(phi.sum(axis=1), 1.0, atol=1e-12)
    h = z[1] - z[0]
    np.testing.assert_allclose(np.gradient(phi, h, axis=0)[2:-2], dphi[2:-2], atol=2e-3 * np.abs(dphi).max())
    np.testing.assert_allclose(
        np.gradient(dphi, h, axis=0)[2:-2], ddphi[2:-2], atol=5e-3 * np.abs(ddphi).max()
    )


def test_weighted_update_matches_the_closed_form() -> None:
    om = np.array([[1.0, 0.0], [0.0, 2.0], [3.0, 1.0]])
    costs = np.array([0.010, 0.013, 0.016])
    lam = 0.003
    w = np.exp(-costs / lam)
    w /= w.sum()  # eq. (34) written out
    mu_ref = (w[:, None] * om).sum(axis=0)
    cov_ref = sum(wi * np.outer(o - mu_ref, o - mu_ref) for wi, o in zip(w, om, strict=True))
    wts = cost_weights(costs, lam)
    np.testing.assert_allclose(wts, w, rtol=1e-12)
    mu, cov = weighted_moments(om, wts, cov_reg=0.0)
    np.testing.assert_allclose(mu, mu_ref, rtol=1e-12)
    np.testing.assert_allclose(cov, cov_ref, rtol=1e-12, atol=1e-15)
    # Regularization adds exactly ε²I; the result is positive definite even for one trajectory.
    _, cov1 = weighted_moments(om[:1], np.ones(1), cov_reg=1e-6)
    np.testing.assert_allclose(cov1, 1e-6 * np.eye(2))


def test_weights_are_stable_for_costs_far_above_the_temperature() -> None:
    # exp(-S/λ) underflows to 0 for every S here; subtracting the minimum keeps the best at weight 1.
    costs = np.array([40.0, 40.001, 45.0])
    w = cost_weights(costs, 0.003)
    assert np.all(np.isfinite(w)) and math.isclose(w.sum(), 1.0)
    assert w[0] > w[1] > w[2]
    np.testing.assert_allclose(w[1] / w[0], math.exp(-0.001 / 0.003), rtol=1e-9)


def test_fit_reproduces_the_demonstrations_mean_and_samples_their_spread() -> None:
    rng = np.random.default_rng(0)
    demos = _demos(rng)
    grid = demos[0].shape[0]
    p = ProMP.fit(demos, 3.5, 12, ridge=1e-8, cov_reg=1e-10)
    y = np.stack(demos)
    mean, std = p.mean_std(grid)
    np.testing.assert_allclose(mean, y.mean(axis=0), atol=2e-3)
    np.testing.assert_allclose(std, y.std(axis=0), atol=4e-3 + 0.05 * y.std(axis=0).max())
    samples = p.sample(np.random.default_rng(1), 3000)
    traj = np.stack([p.trajectory(w, grid)[0] for w in samples])
    np.testing.assert_allclose(traj.mean(axis=0), y.mean(axis=0), atol=6e-3)
    ratio = traj.std(axis=0)[5:-5] / y.std(axis=0)[5:-5]
    assert np.all((ratio > 0.85) & (ratio < 1.15)), ratio
    # The fit itself is the least-squares one: residual of one demonstration is small.
    w = fit_weights(demos[0], 12, ridge=1e-8)
    assert np.max(np.abs(p.trajectory(w, grid)[0] - demos[0])) < 0.01


def test_conditioning_hits_the_start_pose() -> None:
    rng = np.random.default_rng(2)
    p = ProMP.fit(_demos(rng), 3.5, 10, cov_reg=1e-8)
    start = np.array([0.05, 1.2])  # away from the demonstrations' mean start (0, 1.1)
    c = p.condition(0.0, start, std=1e-4)
    for w in c.sample(np.random.default_rng(3), 50):
        np.testing.assert_allclose(c.trajectory(w, 50)[0][0], start, atol=2e-3)
    np.testing.assert_allclose(c.trajectory(c.mu, 50)[0][0], start, atol=1e-3)
    # The unconditioned distribution does not: the test can fail.
    assert np.max(np.abs(p.trajectory(p.mu, 50)[0][0] - start)) > 0.05


def _toy(settings: Settings, rng: np.random.Generator) -> tuple[Individualizer, int]:
    """Algorithm 3 on a cost with a known optimum: S = ‖q(1) − target‖² of the lift's end."""
    demos = _demos(rng)
    prior = ProMP.fit(demos, 3.5, 8, cov_reg=settings.cov_reg)
    ind = Individualizer(prior=prior, settings=settings, start=np.array([0.0, 1.1]), grid=40)
    target = np.array([0.5, 0.35])
    n = 0
    while ind.phase != "done" and n < 500:
        w = ind.propose(rng)
        q = ind.prior.trajectory(w, 40)[0]
        ind.observe(w, float(np.sum((q[-1] - target) ** 2)))
        n += 1
    return ind, n


def test_individualization_converges_toward_low_cost_and_narrows() -> None:
    st = Settings(n_explore=20, temperature=0.003, restarts=2, max_iterations=120, tol_deg=0.1, cov_reg=1e-8)
    rng = np.random.default_rng(4)
    ind, n = _toy(st, rng)
    assert ind.phase == "done" and len(ind.results) == 2
    its = [r.iterations for r in ind.results]
    assert all(st.n_explore < i <= st.max_iterations for i in its)
    assert n == st.n_explore + sum(i - st.n_explore for i in its)  # restarts share the exploration
    final = ind.current()
    assert ind.spread_deg(final) < ind.spread_deg(ind.prior)
    end = final.trajectory(final.mu, 40)[0][-1]
    end0 = ind.prior.trajectory(ind.prior.mu, 40)[0][-1]
    target = np.array([0.5, 0.35])
    assert np.linalg.norm(end - target) < np.linalg.norm(end0 - target)


def test_individualizer_round_trips_through_a_dict() -> None:
    st = Settings(n_explore=5, restarts=2, max_iterations=9)
    rng = np.random.default_rng(5)
    prior = ProMP.fit(_demos(rng), 3.5, 6)
    ind = Individualizer(prior=prior, settings=st, start=np.array([0.0, 1.1]), grid=30)
    for _ in range(7):
        w = ind.propose(rng)
        ind.observe(w, float(rng.uniform(0.01, 0.02)))
    import json

    back = Individualizer.from_dict(json.loads(json.dumps(ind.to_dict())))
    np.testing.assert_array_equal(back.current().mu, ind.current().mu)
    np.testing.assert_array_equal(back.current().cov, ind.current().cov)
    assert (back.phase, back.k, back.restart) == (ind.phase, ind.k, ind.restart)
    # Continuing both gives the same next step.
    r1, r2 = np.random.default_rng(9), np.random.default_rng(9)
    np.testing.assert_array_equal(back.propose(r1), ind.propose(r2))


def test_profile_saves_atomically_and_lists(tmp_path: Path) -> None:
    prof = PatientProfile("P001", state={"phase": "explore", "restart": 0}, created="x", updated="y")
    prof.sessions.append({"repetitions": 3})
    prof.save(tmp_path)
    back = PatientProfile.load(tmp_path, "P001")
    assert back.state == prof.state and back.sessions == prof.sessions
    rows = list_profiles(tmp_path)
    assert rows[0]["patient"] == "P001" and rows[0]["repetitions"] == 3
    with pytest.raises(ProfileError, match="not valid"):
        PatientProfile.load(tmp_path, "../etc")
    with pytest.raises(ProfileError, match="no profile"):
        PatientProfile.load(tmp_path, "P002")
    (tmp_path / "P003.json").write_text("{ half a file")
    with pytest.raises(ProfileError, match="cannot be read"):
        PatientProfile.load(tmp_path, "P003")
    assert any("error" in r for r in list_profiles(tmp_path))


def test_a_crash_between_write_and_rename_leaves_the_old_profile(tmp_path: Path, monkeypatch) -> None:
    old = PatientProfile("P010", state={"v": 1})
    old.save(tmp_path)
    from exoapp.sessions import atomic

    def crash(src: str, dst: str) -> None:
        raise OSError(5, "simulated crash before the rename")

    monkeypatch.setattr(atomic.os, "replace", crash)
    with pytest.raises(ProfileError, match="previous profile is intact"):
        PatientProfile("P010", state={"v": 2}).save(tmp_path)
    monkeypatch.undo()
    assert PatientProfile.load(tmp_path, "P010").state == {"v": 1}


def test_a_profile_survives_sigkill_during_saves(tmp_path: Path) -> None:
    """A child saves large profiles in a loop; SIGKILL at a random moment; the file still loads."""
    PatientProfile("P020", state={"n": -1, "pad": []}).save(tmp_path)
    code = textwrap.dedent(
        f"""
        from exoapp.promp.profile import PatientProfile
        import sys
        pad = list(range(200000))
        n = 0
        while True:
            PatientProfile("P020", state={{"n": n, "pad": pad}}).save({str(tmp_path)!r})
            n += 1
            if n == 2:
                sys.stdout.write("saving\\n"); sys.stdout.flush()
        """
    )
    rng = np.random.default_rng(0)
    for _ in range(3):
        p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE)
        assert p.stdout is not None
        p.stdout.readline()  # it is saving
        time.sleep(float(rng.uniform(0.0, 0.3)))
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        st = PatientProfile.load(tmp_path, "P020").state
        assert st is not None and st["n"] >= -1
        # The profile on disk is one whole save, the last one that finished: never a mixture.
        assert st["pad"] == ([] if st["n"] == -1 else list(range(200000)))


def test_profiles_follow_the_sessions_root_unless_a_folder_is_configured(tmp_path: Path) -> None:
    from exoapp.config import AppConfig
    from exoapp.promp.profile import DEFAULT_DIR, profiles_root

    assert AppConfig().passive.profiles_dir == DEFAULT_DIR  # the default this function recognizes
    # The default: patients/ inside whatever sessions root the run records into.
    assert profiles_root(DEFAULT_DIR, tmp_path / "elsewhere") == tmp_path / "elsewhere" / "patients"
    assert profiles_root("", tmp_path) == tmp_path / "patients"
    assert profiles_root(DEFAULT_DIR, None) == Path("sessions") / "patients"
    # A folder named in the config wins over the sessions root.
    assert profiles_root(tmp_path / "clinic", tmp_path / "elsewhere") == tmp_path / "clinic"
