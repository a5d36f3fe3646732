"""PyBullet simulation backend: rigid links at 1 kHz, SEAs on joints 3-5, friction, sensors, patient.

What is simulated, and how (details in docs/simulation.md):

* Links: PyBullet multibody from the generated URDF with joint 0 fixed at its setting,
  ``URDF_USE_INERTIA_FROM_FILE``, all damping zero, so that it matches pinocchio's reduced model.
* Joints 1-2: direct drive, u is the joint torque (saturated at Table 2).
* Joints 3-5: SEAs, eq. (2), integrated exactly per step (:mod:`.sea`); the link receives the mean
  spring torque. The drive saturates torque and motor speed like the AK80-64 firmware.
* True friction, eq. (38) first line, on joints 3-5: a PyBullet velocity motor with target 0 and a
  force limit equal to the friction magnitude at the current speed. That is an implicit
  (constraint) Coulomb/Stribeck/viscous friction, stable at rest where an explicit sgn() would chatter.
* The patient (the world) adds its interaction torque τ_e.
* Torques are re-sent every step: PyBullet's TORQUE_CONTROL forces last one step only.
"""

from __future__ import annotations

import contextlib
import math
import tempfile
from pathlib import Path
from types import TracebackType
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from exoapp.backends.base import Command, DriveMode, Sensors
from exoapp.backends.sim._pybullet import p
from exoapp.backends.sim.sea import SeaBank, _sea_step
from exoapp.config import AppConfig
from exoapp.errors import BackendError
from exoapp.jit import njit
from exoapp.robot.urdf import ACTIVE_JOINTS, generate_urdf, validate_urdf

Vec = NDArray[np.float64]
_NOISE_BLOCK = 128  # ticks of sensor noise drawn at once (SimBackend._measure)


@njit("void(f8[:], f8[::1], f8[:, ::1], f8[::1], f8[::1], f8[::1], f8[::1], f8[::1], f8[::1])")
def _drive(u, tau_max, sea_const, q_sea, sea_u, sea_tau, theta, thetad, tau):
    """The link torques before the patient's: joints 1-2 the command saturated at ±tau_max (a
    NaN stays NaN, as through np.minimum), joints 3-5 the SEAs' mean spring torque over the step."""
    for i in range(2):
        x = u[i]
        if x > tau_max[i]:
            x = tau_max[i]
        elif x < -tau_max[i]:
            x = -tau_max[i]
        tau[i] = x
    _sea_step(u[2:], q_sea, sea_const, sea_u, sea_tau, theta, thetad)
    for i in range(3):
        tau[2 + i] = sea_tau[i]


@njit("void(f8[::1], f8[::1], f8[::1], f8[:, ::1], f8[::1])")
def _joint_torque(tau, tau_e, qd_sea, fric, fr):
    """τ += τ_e, and the friction motors' force limit of joints 3-5, eq. (38) first line:
    |τ_f| = a + exp(−c|q̇|)·b + |q̇|·d (fric rows a, b, −c, d), in SimBackend._step's order."""
    for i in range(5):
        tau[i] += tau_e[i]
    for i in range(3):
        av = abs(qd_sea[i])
        fr[i] = fric[0, i] + math.exp(fric[2, i] * av) * fric[1, i] + av * fric[3, i]


@njit(
    "void(f8[::1], f8[::1], f8[::1], f8[::1], f8[::1], f8[::1], f8[::1], f8[::1], f8[:, ::1], i8,"
    " f8[::1], f8, f8[::1], f8[::1], f8[::1], f8[::1], f8[::1], f8[::1], f8[::1], f8[::1])"
)
def _sense(
    q,
    qd,
    theta,
    thetad,
    q_sea,
    tau_f,
    tau_e,
    bias,
    noise_rows,
    row,
    K,
    quant,
    s_q,
    s_qd,
    s_theta,
    s_thetad,
    s_tau_s,
    s_tau_j,
    s_tau_e,
    spring,
):
    """The sensor snapshot from the true state, the noise of row ``row`` of _measure's block
    (columns q, q̇, θ, θ̇, τ_s, τ_j, τ_e) and quantization; the operations and order of the numpy
    code it replaced."""
    n = noise_rows[row]
    for i in range(5):
        x = q[i] + n[i]
        if quant > 0:
            x = np.rint(x / quant) * quant  # ndarray.round: half to even
        s_q[i] = x
        s_qd[i] = qd[i] + n[5 + i]
        s_tau_e[i] = (tau_e[i] + bias[i]) + n[22 + i]
    for i in range(3):
        s_theta[i] = theta[i] + n[10 + i]
        s_thetad[i] = thetad[i] + n[13 + i]
        sp = (theta[i] - q_sea[i]) * K[i]  # spring torque K(θ − q)
        spring[i] = sp
        s_tau_s[i] = sp + n[16 + i]
        s_tau_j[i] = (sp + tau_f[i]) + n[19 + i]


class World(Protocol):
    """What the simulated environment provides beside the robot: the patient and the mocap stream."""

    def interaction_torque(self, t: float, q: Vec, qd: Vec, out: Vec) -> None:
        """Write the true τ_e (N·m, joints 1-5) the patient applies at time t."""

    def healthy_side(self, t: float, out: Vec) -> float:
        """Write the healthy-side stream's latest sample (rad); return its age (s, inf if none)."""

    def label(self, t: float) -> bool:
        """True while a scenario event is active (anomaly ground truth)."""


class NoWorld:
    """No patient, no stream."""

    def interaction_torque(self, t: float, q: Vec, qd: Vec, out: Vec) -> None:
        out[:] = 0.0

    def healthy_side(self, t: float, out: Vec) -> float:
        out[:] = np.nan
        return math.inf

    def label(self, t: float) -> bool:
        return False


class SimBackend:
    """The simulated exoskeleton behind the :class:`~exoapp.backends.base.Backend` interface."""

    name = "sim"

    def __init__(
        self,
        cfg: AppConfig,
        *,
        world: World | None = None,
        q0: Vec | None = None,
        seed: int = 0,
        dt_s: float | None = None,
    ) -> None:
        self.cfg = cfg
        self.dt_s = dt_s if dt_s is not None else 1.0 / cfg.loop.rate_hz
        self.world: World = world if world is not None else NoWorld()
        self.rng = np.random.default_rng(seed)
        self.sensors = Sensors()
        self.t = 0.0
        self.enabled = False
        self.estopped = False
        sc = cfg.sim
        self.substeps = sc.substeps
        h = self.dt_s / self.substeps
        r = cfg.robot
        self.tau_max = np.asarray(r.tau_max_Nm)
        s = cfg.sea
        self.sea = SeaBank(
            np.asarray(s.stiffness_Nm_rad),
            np.asarray(s.rotor_inertia_kgm2),
            np.minimum(s.motor_tau_max_Nm, self.tau_max[2:]),
            np.asarray(s.motor_speed_max_rad_s),
            h,
        )
        f = sc.friction
        # a, b, −c, d of eq. (38) per SEA joint, the rows _joint_torque reads
        self._fric = np.array([f.a_Nm, f.b_Nm, [-float(x) for x in f.c_s_rad], f.d_Nms_rad], dtype=float)
        sn = sc.sensors
        self._sigma = np.r_[
            [sn.q_noise_rad] * 5,
            [sn.qd_noise_rad_s] * 5,
            [sn.theta_noise_rad] * 3,
            [sn.thetad_noise_rad_s] * 3,
            [sn.spring_noise_Nm] * 3,
            [sn.tau_j_noise_Nm] * 3,
            [sn.tau_e_noise_Nm] * 5,
        ]
        self._quant = sn.q_quant_rad
        self._tau_e_bias = np.asarray(sn.tau_e_bias_Nm, dtype=float)

        self.client = p.connect(p.GUI if sc.gui else p.DIRECT)
        if self.client < 0:
            raise BackendError("PyBullet could not start", hint="with --gui, a display is needed")
        try:
            self._load(h, r.upper_arm_m, r.forearm_m, r.joint0_rad)
        except BaseException:
            p.disconnect(self.client)
            raise
        # Preallocated per-step buffers.
        self.q = np.zeros(5)
        self.qd = np.zeros(5)
        self.tau_e_true = np.zeros(5)
        self.tau_f_true = np.zeros(3)
        self._tau = np.zeros(5)
        self._fr = np.zeros(3)  # the friction motors' force limits this step
        self._zero3 = [0.0, 0.0, 0.0]
        # Views and scratch for _step/_measure, made once: each slice or temporary costs ~0.2-1 µs
        # and the step runs `substeps` times a tick.
        self._h = self.dt_s / self.substeps
        self._tau_max2 = np.ascontiguousarray(self.tau_max[:2], dtype=float)
        self._q_sea, self._qd_sea = self.q[2:], self.qd[2:]
        self._spring = np.zeros(3)
        # _step stores PyBullet's floats through memoryviews of the state arrays (an item store
        # costs a tenth of assigning a list to a slice); the arrays are never rebound.
        # (numpy's stubs do not declare the buffer protocol that ndarray implements)
        self._state_views = (memoryview(self.q), memoryview(self.qd), memoryview(self.tau_f_true))  # type: ignore[arg-type]
        # The noise is drawn _NOISE_BLOCK ticks at a time and scaled once: the generator fills an
        # array with the same values, in the same order, as one call a tick, but a call costs
        # 1.5 µs in isolation and 4-10 µs inside the session's tick (it releases the GIL and its
        # code is cold), against 13 ns a value. Refilling 128 ticks costs about 50 µs.
        self._noise_rows = np.zeros((_NOISE_BLOCK, 27))
        self._noise_next = _NOISE_BLOCK  # the next unused row; the first _measure fills the block
        self._truth: dict[str, Any] = {
            "label_anomaly": False,
            "tau_e": self.tau_e_true,
            "tau_f": self.tau_f_true,
            "q": self.q,
            "qd": self.qd,
        }
        self.reset(np.zeros(5) if q0 is None else np.asarray(q0, dtype=float))

    # ----------------------------------------------------------------- setup
    def _load(self, h: float, upper: float, forearm: float, joint0: float) -> None:
        c = self.client
        text = generate_urdf(upper, forearm, joint0_fixed_rad=joint0)
        validate_urdf(text, "sim URDF", expected=ACTIVE_JOINTS)
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "exo.urdf"
            path.write_text(text, encoding="utf-8")
            self.body = p.loadURDF(
                str(path), useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c
            )
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setTimeStep(h, physicsClientId=c)
        names = [
            p.getJointInfo(self.body, j, physicsClientId=c)[1].decode()
            for j in range(p.getNumJoints(self.body, physicsClientId=c))
        ]
        self.jidx = [names.index(n) for n in ACTIVE_JOINTS]
        self.sea_idx = self.jidx[2:]
        for j in range(-1, p.getNumJoints(self.body, physicsClientId=c)):
            p.changeDynamics(
                self.body, j, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0, physicsClientId=c
            )
        # Free the default velocity motors; friction motors are set every step.
        p.setJointMotorControlArray(
            self.body, self.jidx, p.VELOCITY_CONTROL, forces=[0.0] * 5, physicsClientId=c
        )

    def reset(self, q0: Vec) -> None:
        """Put the robot at rest at q0 (rad) with relaxed springs."""
        for k, j in enumerate(self.jidx):
            p.resetJointState(self.body, j, float(q0[k]), 0.0, physicsClientId=self.client)
        self.q[:] = q0
        self.qd[:] = 0.0
        self.sea.reset(self.q[2:])
        self.t = 0.0
        self._measure()

    # ----------------------------------------------------------------- Backend
    def enable(self) -> None:
        if self.estopped:
            raise BackendError("emergency stop is latched", hint="reopen the backend to clear it")
        self.enabled = True

    def disable(self) -> None:
        self.enabled = False

    def estop(self) -> None:
        self.estopped = True
        self.enabled = False

    def read(self) -> Sensors:
        return self.sensors

    def write(self, cmd: Command) -> None:
        """Apply the command and advance the simulation by one control period."""
        active = self.enabled and cmd.mode == DriveMode.TORQUE
        for _ in range(self.substeps):
            self._step(cmd.u if active else None, damping=self.enabled and cmd.mode == DriveMode.DAMPING)
        self._measure()

    def truth(self) -> dict[str, Any]:
        """Ground truth, one dict updated in place every step (keep the reference)."""
        return self._truth

    def close(self) -> None:
        self.enabled = False
        if self.client is not None and self.client >= 0:
            with contextlib.suppress(p.error):
                p.disconnect(self.client)
            self.client = -1

    def __enter__(self) -> SimBackend:
        return self

    def __exit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # ----------------------------------------------------------------- physics
    def _step(self, u: Vec | None, *, damping: bool) -> None:
        c, q, qd = self.client, self.q, self.qd
        tau = self._tau
        if u is None:
            u5 = np.zeros(5)
            if damping:  # the drives' own safe damping (used while stopping)
                u5[:2] = -2.0 * qd[:2]
                u5[2:] = -2.0 * self.sea.thetad
        else:
            u5 = u
        sea = self.sea
        _drive(u5, self._tau_max2, sea._const, self._q_sea, sea._u, sea.tau_avg, sea.theta, sea.thetad, tau)
        self.world.interaction_torque(self.t, q, qd, self.tau_e_true)
        # τ += τ_e; friction_magnitude(qd[2:], a, b, c, d) = a + b·exp(−c|q̇|) + d|q̇| with the
        # same operations in the same order (math.exp is libm's, as np.exp's result is here).
        _joint_torque(tau, self.tau_e_true, self._qd_sea, self._fric, self._fr)
        p.setJointMotorControlArray(
            self.body,
            self.sea_idx,
            p.VELOCITY_CONTROL,
            targetVelocities=self._zero3,
            forces=self._fr.tolist(),
            physicsClientId=c,
        )
        p.setJointMotorControlArray(
            self.body, self.jidx, p.TORQUE_CONTROL, forces=tau.tolist(), physicsClientId=c
        )
        p.stepSimulation(physicsClientId=c)
        self.t += self._h
        states = p.getJointStates(self.body, self.jidx, physicsClientId=c)
        mq, mqd, mtf = self._state_views
        for i, st in enumerate(states):
            mq[i] = st[0]
            mqd[i] = st[1]
            if i >= 2:
                mtf[i - 2] = st[3]  # the friction motor's applied torque

    def _measure(self) -> None:
        """Fill the sensor snapshot from the true state: noise, bias, quantization.

        All 27 noise values of a tick come from one row of a block drawn ahead and scaled by the
        sigma vector (the values the per-tick draw gave, bit for bit).
        """
        s = self.sensors
        i = self._noise_next
        rows = self._noise_rows
        if i == _NOISE_BLOCK:
            self.rng.standard_normal(out=rows)
            rows *= self._sigma
            i = 0
        self._noise_next = i + 1
        s.t_s = self.t
        sea = self.sea
        _sense(
            self.q, self.qd, sea.theta, sea.thetad, self._q_sea, self.tau_f_true, self.tau_e_true,
            self._tau_e_bias, rows, i, sea.K, self._quant,
            s.q, s.qd, s.theta, s.thetad, s.tau_s, s.tau_j, s.tau_e, self._spring,
        )  # fmt: skip
        s.age_q_h_s = self.world.healthy_side(self.t, s.q_h)
        self._truth["label_anomaly"] = self.world.label(self.t)
