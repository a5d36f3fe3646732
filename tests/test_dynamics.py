"""pinocchio and PyBullet agree on the generated URDF; the SEA follows its linear model (6)."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pinocchio as pin
import pybullet as p
import pytest
from scipy import signal

from exoapp.backends.sim.sea import SeaBank
from exoapp.errors import RobotModelError
from exoapp.robot.dynamics import Dynamics, build_full_model
from exoapp.robot.urdf import JOINT_NAMES, bodies, generate_urdf, validate_urdf

PATIENTS = [(0.26, 0.22), (0.38, 0.31)]  # (upper arm, forearm) m of two patients


def _pybullet(text: str) -> tuple[int, int, list[int]]:
    cid = p.connect(p.DIRECT)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "exo.urdf"
        path.write_text(text)
        body = p.loadURDF(
            str(path), useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid
        )
    for j in range(-1, p.getNumJoints(body, physicsClientId=cid)):
        p.changeDynamics(body, j, linearDamping=0, angularDamping=0, jointDamping=0, physicsClientId=cid)
    p.setGravity(0, 0, -9.81, physicsClientId=cid)
    names = [
        p.getJointInfo(body, j, physicsClientId=cid)[1].decode()
        for j in range(p.getNumJoints(body, physicsClientId=cid))
    ]
    return cid, body, [names.index(n) for n in JOINT_NAMES]


@pytest.mark.parametrize(("upper", "forearm"), PATIENTS)
def test_pinocchio_matches_pybullet(upper: float, forearm: float) -> None:
    text = generate_urdf(upper, forearm)
    model = build_full_model(text)
    data = model.createData()
    cid, body, idx = _pybullet(text)
    assert idx == list(range(6)), "joint order must be the URDF order"
    rng = np.random.default_rng(7)
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    try:
        for _ in range(20):
            q = rng.uniform(lo, hi)
            qd = rng.normal(0, 1.0, 6)
            qdd = rng.normal(0, 3.0, 6)
            M_pin = pin.crba(model, data, q)
            M_pin = np.triu(M_pin) + np.triu(M_pin, 1).T
            M_pb = np.array(p.calculateMassMatrix(body, q.tolist(), physicsClientId=cid))
            np.testing.assert_allclose(M_pb, M_pin, atol=1e-8, rtol=0)
            tau_pin = pin.rnea(model, data, q, qd, qdd)
            tau_pb = np.array(
                p.calculateInverseDynamics(body, q.tolist(), qd.tolist(), qdd.tolist(), physicsClientId=cid)
            )
            np.testing.assert_allclose(tau_pb, tau_pin, atol=1e-8, rtol=0)
    finally:
        p.disconnect(cid)


def test_reduced_model_is_the_full_model_with_joint0_locked() -> None:
    upper, forearm, j0 = 0.32, 0.27, 0.2
    full = build_full_model(generate_urdf(upper, forearm))
    data = full.createData()
    dyn = Dynamics.for_segments(upper, forearm, joint0_rad=j0)
    rng = np.random.default_rng(3)
    for _ in range(10):
        q5 = rng.uniform(full.lowerPositionLimit[1:], full.upperPositionLimit[1:])
        qd5 = rng.normal(0, 1, 5)
        qdd5 = rng.normal(0, 1, 5)
        q = np.r_[j0, q5]
        qd, qdd = np.r_[0.0, qd5], np.r_[0.0, qdd5]
        M = pin.crba(full, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        np.testing.assert_allclose(dyn.mass_matrix(q5), M[1:, 1:], atol=1e-12)
        np.testing.assert_allclose(dyn.rnea(q5, qd5, qdd5), pin.rnea(full, data, q, qd, qdd)[1:], atol=1e-10)
        # C q̇ + g from the Coriolis matrix equals the nonlinear effects.
        np.testing.assert_allclose(
            dyn.coriolis_matrix(q5, qd5) @ qd5 + dyn.gravity(q5), dyn.nle(q5, qd5), atol=1e-10
        )


def test_mass_matrix_is_symmetric_whichever_triangle_crba_fills(monkeypatch: pytest.MonkeyPatch) -> None:
    """mass_matrix skips the symmetrization where pinocchio's crba returns the full matrix; a
    crba that fills the upper triangle only (the C++ function's contract) is detected at
    construction and gives the same M."""
    full_dyn = Dynamics.for_segments(0.30, 0.26)
    rng = np.random.default_rng(5)
    poses = rng.uniform(-1.0, 1.0, (10, 5))
    Ms = [full_dyn.mass_matrix(q).copy() for q in poses]
    for M in Ms:
        np.testing.assert_array_equal(M, M.T)
        assert np.all(np.linalg.eigvalsh(M) > 0)
    real_crba = pin.crba
    monkeypatch.setattr(pin, "crba", lambda model, data, q: np.triu(real_crba(model, data, q)))
    upper_dyn = Dynamics.for_segments(0.30, 0.26)
    assert upper_dyn._crba_full is False
    for q, M in zip(poses, Ms, strict=True):
        np.testing.assert_allclose(upper_dyn.mass_matrix(q), M, atol=1e-14)


def test_mass_and_inertias_are_physical() -> None:
    for upper, forearm in PATIENTS:
        bs = bodies(upper, forearm)
        assert sum(b.mass for b in bs) == pytest.approx(7.78)
        for b in bs:
            ixx, iyy, izz = b.inertia()
            assert ixx + iyy >= izz and iyy + izz >= ixx and ixx + izz >= iyy


def test_coriolis_skew_symmetry() -> None:
    """Ṁ − 2C is skew-symmetric (the property the Appendix's stability proof uses)."""
    dyn = Dynamics.for_segments(0.30, 0.26)
    rng = np.random.default_rng(11)
    h = 1e-6
    for _ in range(5):
        q = rng.uniform(-0.5, 0.5, 5)
        qd = rng.normal(0, 1, 5)
        Mdot = (dyn.mass_matrix(q + h * qd).copy() - dyn.mass_matrix(q - h * qd).copy()) / (2 * h)
        N = Mdot - 2 * dyn.coriolis_matrix(q, qd)
        np.testing.assert_allclose(N + N.T, 0, atol=1e-6)


def test_bad_urdf_is_rejected_clearly() -> None:
    with pytest.raises(RobotModelError, match="malformed XML"):
        validate_urdf("<robot><link")
    text = generate_urdf(0.3, 0.26).replace('name="joint5" type="revolute"', 'name="joint5" type="fixed"')
    with pytest.raises(RobotModelError, match="expected the movable joints"):
        build_full_model(text)
    with pytest.raises(RobotModelError, match="outside the robot's adjustment"):
        generate_urdf(0.9, 0.26)


def test_sea_step_response_matches_linear_model() -> None:
    """Locked joint (q = 0): with u = u_s + u_f, u_f = −K_v θ̇ (eq. 4), the spring torque τ_o obeys
    B τ̈_o + K_v τ̇_o + K τ_o = K u_s, the locked-joint form of eq. (6)."""
    K = np.array([300.0, 300.0, 150.0])
    B = np.array([0.03, 0.03, 0.015])
    Kv = np.array([1.1, 1.1, 1.1])
    dt = 1e-3
    sea = SeaBank(K, B, np.full(3, 100.0), np.full(3, 100.0), dt)
    sea.reset(np.zeros(3))
    u_s = np.array([2.0, -1.0, 0.5])
    n = 600
    tau = np.zeros((n, 3))
    q = np.zeros(3)
    for k in range(n):
        tau[k] = sea.spring_torque(q)
        sea.step(u_s - Kv * sea.thetad, q)
    t = np.arange(n) * dt
    for i in range(3):
        sys = signal.lti([K[i] * u_s[i]], [B[i], Kv[i], K[i]])
        _, y = signal.step(sys, T=t)
        # The fast term is sampled at 1 kHz (zero-order hold), the model is continuous.
        assert np.max(np.abs(tau[:, i] - y)) < 0.03 * abs(u_s[i])
        assert tau[-1, i] == pytest.approx(u_s[i], rel=0.02)  # quasi-steady state τ̄_o = u_s
