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
from exoapp.backends.sim.sea import SeaBank
from exoapp.config import AppConfig
from exoapp.errors import BackendError
from exoapp.robot.urdf import ACTIVE_JOINTS, generate_urdf, validate_urdf

Vec = NDArray[np.float64]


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
        # a, b, −c, d of eq. (38) per SEA joint, as floats for _step
        self._fric_l = (
            [float(x) for x in f.a_Nm],
            [float(x) for x in f.b_Nm],
            [-float(x) for x in f.c_s_rad],
            [float(x) for x in f.d_Nms_rad],
        )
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
        self._fric = np.zeros(3)
        self._zero3 = [0.0, 0.0, 0.0]
        # Views and scratch for _step/_measure, made once: each slice or temporary costs ~0.2-1 µs
        # and the step runs `substeps` times a tick.
        self._h = self.dt_s / self.substeps
        self._tau_max2, self._neg_tau_max2 = self.tau_max[:2], -self.tau_max[:2]
        self._tau12, self._tau_sea = self._tau[:2], self._tau[2:]
        self._q_sea, self._qd_sea = self.q[2:], self.qd[2:]
        self._spring = np.zeros(3)
        # _step stores PyBullet's floats through memoryviews of the state arrays (an item store
        # costs a tenth of assigning a list to a slice); the arrays are never rebound.
        self._state_views = (memoryview(self.q), memoryview(self.qd), memoryview(self.tau_f_true))
        self._noise = np.zeros(27)
        nv = self._noise
        self._n_q, self._n_qd, self._n_theta, self._n_thetad = nv[0:5], nv[5:10], nv[10:13], nv[13:16]
        self._n_tau_s, self._n_tau_j, self._n_tau_e = nv[16:19], nv[19:22], nv[22:27]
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
        tau12 = self._tau12
        np.minimum(u5[:2], self._tau_max2, out=tau12)
        np.maximum(tau12, self._neg_tau_max2, out=tau12)
        self._tau_sea[:] = self.sea.step(u5[2:], self._q_sea)
        self.world.interaction_torque(self.t, q, qd, self.tau_e_true)
        tau += self.tau_e_true
        # friction_magnitude(qd[2:], a, b, c, d) = a + b·exp(−c|q̇|) + d|q̇|: the same operations
        # in the same order on three floats, which costs less than a numpy call per operation.
        fr = [
            a + math.exp(nc * av) * b + av * d
            for a, b, nc, d, av in zip(*self._fric_l, map(abs, self._qd_sea.tolist()), strict=True)
        ]
        p.setJointMotorControlArray(
            self.body,
            self.sea_idx,
            p.VELOCITY_CONTROL,
            targetVelocities=self._zero3,
            forces=fr,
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

        One normal draw of all 27 noise values per tick into a preallocated buffer, scaled by a
        preallocated sigma vector.
        """
        s = self.sensors
        noise = self.rng.standard_normal(out=self._noise)
        noise *= self._sigma
        s.t_s = self.t
        q = s.q
        np.add(self.q, self._n_q, out=q)
        if self._quant > 0:
            q /= self._quant
            q.round(out=q)  # what np.round calls, without its wrapper
            q *= self._quant
        np.add(self.qd, self._n_qd, out=s.qd)
        np.add(self.sea.theta, self._n_theta, out=s.theta)
        np.add(self.sea.thetad, self._n_thetad, out=s.thetad)
        spring = self.sea.spring_torque(self._q_sea, out=self._spring)
        np.add(spring, self._n_tau_s, out=s.tau_s)
        np.add(spring, self.tau_f_true, out=s.tau_j)
        s.tau_j += self._n_tau_j
        np.add(self.tau_e_true, self._tau_e_bias, out=s.tau_e)
        s.tau_e += self._n_tau_e
        s.age_q_h_s = self.world.healthy_side(self.t, s.q_h)
        self._truth["label_anomaly"] = self.world.label(self.t)
