"""Typed configuration: dataclasses with the paper's defaults, loaded from TOML and validated.

Every field carries its unit and purpose in its metadata (``param(...)``). Loading rejects unknown
keys, wrong types and out-of-range values with a :class:`ConfigError` naming the dotted key, so a
typo in a clinic's config never silently falls back to a default.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import tomli_w

from exoapp.errors import ConfigError

T = TypeVar("T")

# Table 3: joint range of motion (deg), joints 1..5.
TABLE3_Q_MIN_DEG = (-90.0, -45.0, -30.0, -5.0, -30.0)
TABLE3_Q_MAX_DEG = (30.0, 115.0, 30.0, 120.0, 30.0)
# Table 2: continuous torque (N·m), joints 1..5.
TABLE2_TAU_MAX_NM = (49.0, 49.0, 48.0, 48.0, 48.0)


def param(
    default: Any,
    unit: str,
    doc: str,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
) -> Any:
    """A config field with its unit, purpose and allowed range (checked element-wise)."""
    meta = {"unit": unit, "doc": doc, "lo": lo, "hi": hi, "lo_open": lo_open}
    if isinstance(default, (list, tuple)):
        value = tuple(default)
        return field(default_factory=lambda: value, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class LoopConfig:
    rate_hz: float = param(1000.0, "Hz", "control-task rate (the paper runs at 1 kHz)", lo=50, hi=4000)
    spin_s: float = param(200e-6, "s", "sleep until this long before a deadline, then spin", lo=0, hi=2e-3)
    rt_priority: int = param(
        20,
        "-",
        "SCHED_FIFO priority of the control thread in --realtime (0: normal scheduling; "
        "refused without CAP_SYS_NICE, then logged)",
        lo=0,
        hi=98,
    )
    switch_interval_s: float = param(
        2e-4, "s", "sys.setswitchinterval while the control thread runs (bounds GIL waits)", lo=1e-5, hi=5e-3
    )
    cpu_latency_us: int = param(
        0,
        "us",
        "wake-up latency the CPUs are held to during --realtime (Linux /dev/cpu_dma_latency; 0: idle "
        "CPUs poll instead of halting; -1: make no request; refused without root, then logged)",
        lo=-1,
        hi=2_000_000_000,
    )
    trace_cpu_wait: bool = param(
        False,
        "-",
        "record, for each missed deadline of a --realtime run, how long the control thread waited "
        "for a CPU (summary.json miss_trace; costs a schedstat read per tick)",
    )
    overrun_burst: int = param(
        20, "-", "missed deadlines in a row (late by over half a period) that stop the robot", lo=2, hi=1000
    )


# Config overrides for runs that measure something other than the overrun stop (the bench's
# realtime session, the signal tests and fault cases): loop.overrun_burst at the largest value the
# config accepts, so that a stall of the host cannot stop the session safely before what is measured.
NO_OVERRUN_STOP: dict[str, dict[str, Any]] = {
    "loop": {
        "overrun_burst": int(
            next(f for f in dataclasses.fields(LoopConfig) if f.name == "overrun_burst").metadata["hi"]
        )
    }
}


@dataclass(frozen=True)
class RobotConfig:
    upper_arm_m: float = param(0.30, "m", "upper-arm segment length (shoulder to elbow)", lo=0.22, hi=0.42)
    forearm_m: float = param(0.26, "m", "forearm segment length (elbow to wrist)", lo=0.18, hi=0.58)
    joint0_rad: float = param(
        0.0, "rad", "setting of the passive joint 0 (locked in the model)", lo=-0.35, hi=0.35
    )
    q_min_deg: tuple[float, ...] = param(
        TABLE3_Q_MIN_DEG, "deg", "session lower range, joints 1-5 (may only tighten Table 3)"
    )
    q_max_deg: tuple[float, ...] = param(
        TABLE3_Q_MAX_DEG, "deg", "session upper range, joints 1-5 (may only tighten Table 3)"
    )
    tau_max_Nm: tuple[float, ...] = param(
        TABLE2_TAU_MAX_NM,
        "N·m",
        "torque saturation, joints 1-5 (may only tighten Table 2)",
        lo=0,
        lo_open=True,
    )
    qd_max_rad_s: tuple[float, ...] = param(
        (2.0, 2.0, 2.5, 2.5, 3.0), "rad/s", "joint velocity limit, joints 1-5", lo=0, lo_open=True
    )


@dataclass(frozen=True)
class SeaConfig:
    """Series elastic actuators of joints 3-5, eqs. (1)-(2)."""

    stiffness_Nm_rad: tuple[float, ...] = param(
        (300.0, 300.0, 150.0), "N·m/rad", "spring stiffness K", lo=1.0, hi=1e5
    )
    rotor_inertia_kgm2: tuple[float, ...] = param(
        (0.030, 0.030, 0.015), "kg·m²", "motor-side inertia B at the output", lo=0, lo_open=True
    )
    motor_tau_max_Nm: tuple[float, ...] = param(
        (48.0, 48.0, 48.0), "N·m", "AK80-64 output torque limit", lo=0, lo_open=True
    )
    motor_speed_max_rad_s: tuple[float, ...] = param(
        (8.0, 8.0, 8.0), "rad/s", "AK80-64 output speed limit (MIT-mode range)", lo=0, lo_open=True
    )


@dataclass(frozen=True)
class TrueFrictionConfig:
    """The simulator's true friction, eq. (38) first line, joints 3-5 (see docs/simulation.md).

    Joint 5 was retuned from (0.22, 0.72, 10.6, 0.155): that Stribeck drop is too sharp for the
    quadratic of eq. (38) (a 17 % best-fit error) and, with too little viscous damping, it lets the
    joint-5 SEA limit-cycle at the paper's K_v (docs/control.md, "The simulator's true friction").
    """

    a_Nm: tuple[float, ...] = param((0.10, 1.45, 0.15), "N·m", "Coulomb level a_f", lo=0)
    b_Nm: tuple[float, ...] = param((0.80, 0.30, 0.50), "N·m", "Stribeck excess b_f", lo=0)
    c_s_rad: tuple[float, ...] = param((3.0, 6.0, 2.0), "s/rad", "Stribeck decay c_f", lo=0)
    d_Nms_rad: tuple[float, ...] = param((0.05, 11.2, 0.60), "N·m·s/rad", "viscous d_f", lo=0)
    v_smooth_rad_s: float = param(0.01, "rad/s", "tanh width replacing sgn at rest", lo=1e-5, hi=0.2)


@dataclass(frozen=True)
class SensorConfig:
    """Noise, bias and quantization of the simulated sensors."""

    q_noise_rad: float = param(2e-4, "rad", "joint-encoder noise (1 sigma)", lo=0)
    q_quant_rad: float = param(2 * math.pi / 2**17, "rad", "joint-encoder resolution", lo=0)
    qd_noise_rad_s: float = param(5e-3, "rad/s", "joint-velocity estimate noise (1 sigma)", lo=0)
    theta_noise_rad: float = param(1e-4, "rad", "motor-encoder noise (1 sigma)", lo=0)
    thetad_noise_rad_s: float = param(5e-3, "rad/s", "motor-velocity noise (1 sigma)", lo=0)
    spring_noise_Nm: float = param(0.03, "N·m", "potentiometer spring-torque noise (1 sigma)", lo=0)
    tau_j_noise_Nm: float = param(0.03, "N·m", "joint torque-sensor noise (1 sigma)", lo=0)
    tau_e_noise_Nm: float = param(0.05, "N·m", "interaction-torque noise (1 sigma)", lo=0)
    tau_e_bias_Nm: tuple[float, ...] = param((0.0,) * 5, "N·m", "interaction-torque bias, joints 1-5")


@dataclass(frozen=True)
class SimConfig:
    substeps: int = param(1, "-", "physics steps per control tick", lo=1, hi=20)
    gui: bool = param(False, "-", "open the PyBullet GUI")
    friction: TrueFrictionConfig = field(default_factory=TrueFrictionConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)


@dataclass(frozen=True)
class ControllerConfig:
    """Variable-impedance controller, eqs. (3), (4), (40)-(45); defaults from the paper's Results."""

    C_d: tuple[float, ...] = param(
        (10.0,) * 5, "N·m·s/rad", "desired damping C_d (diagonal)", lo=0, lo_open=True
    )
    K_d: tuple[float, ...] = param((50.0,) * 5, "N·m/rad", "desired stiffness K_d (diagonal)", lo=0)
    K_v: tuple[float, ...] = param((1.1,) * 3, "N·m·s/rad", "fast-term gain K_v, eq. (4)", lo=0)
    K_z: tuple[float, ...] = param(
        (1.5, 0.6, 0.7, 4.0, 1.8), "N·m·s/rad", "slow-term gain K_z, eq. (45)", lo=0, lo_open=True
    )
    k_g: float = param(0.2, "N·m", "robust term k_g·sgn(z), eq. (45)", lo=0)
    z_boundary: float = param(0.02, "rad/s", "boundary layer replacing sgn(z) by tanh(z/φ)", lo=1e-6)
    lambda1: float = param(0.5, "-", "w(s) range λ1, eq. (40)", lo=0)
    chi1: float = param(0.04, "-", "w(s) score normalisation χ1, eq. (40)", lo=0, lo_open=True)
    chi2: float = param(8.75, "-", "w(s) offset χ2, eq. (40)")
    lambda2: float = param(1.5, "-", "w(s) median λ2, eq. (40)", lo=0, lo_open=True)
    friction_file: str = param("", "-", "TOML from `exoapp calibrate friction` (empty: no compensation)")
    friction_velocity: str = param(
        "desired",
        "-",
        "velocity driving the friction compensation Y(·)ζ̂: desired (q̇_d), reference (q̇_r) or "
        "measured (q̇); see docs/control.md",
    )
    tau_e_rate_cutoff_hz: float = param(
        10.0, "Hz", "low-pass cutoff of the τ̇_e estimate in q̈_r (0: leave the term out)", lo=0, hi=200
    )
    friction_v_eps_rad_s: float = param(
        0.02, "rad/s", "tanh width replacing sgn(·) in the friction compensation", lo=1e-4, hi=0.5
    )


@dataclass(frozen=True)
class SafetyConfig:
    """The safety layer (exoapp/control/safety.py, docs/safety.md)."""

    tau_e_max_Nm: tuple[float, ...] = param(
        (15.0, 15.0, 10.0, 12.0, 6.0),
        "N·m",
        "interaction torque that stops the robot, joints 1-5",
        lo=0,
        lo_open=True,
    )
    soft_margin_deg: float = param(
        5.0, "deg", "virtual wall starts this far inside a range limit", lo=0, hi=20
    )
    wall_K_Nm_rad: float = param(60.0, "N·m/rad", "virtual-wall stiffness", lo=0, hi=500)
    wall_D_Nms_rad: float = param(2.0, "N·m·s/rad", "virtual-wall damping (moving further in)", lo=0, hi=20)
    rom_tolerance_deg: float = param(3.0, "deg", "excursion beyond a limit that stops the robot", lo=0, hi=10)
    stale_s: float = param(0.01, "s", "a sensor older than this stops the robot", lo=0, lo_open=True, hi=1.0)
    jump_deg: float = param(
        3.0,
        "deg",
        "a joint reading that moves more than this in one tick is implausible and stops the robot",
        lo=0.1,
        hi=30,
    )
    frozen_deg: float = param(
        1.0,
        "deg",
        "position and integrated velocity this far apart over 50 ms stop the robot (frozen encoder)",
        lo=0.1,
        hi=10.0,
    )
    ramp_s: float = param(0.25, "s", "blend from the active command into the compliant hold", lo=0.01, hi=5)
    hold_damping_Nms_rad: float = param(3.0, "N·m·s/rad", "damping of the compliant hold", lo=0, hi=30)
    release_s: float = param(
        1.0,
        "s",
        "the hold's gravity compensation ramps to zero over at least this at the end",
        lo=0.01,
        hi=10,
    )
    release_speed_rad_s: float = param(
        0.2,
        "rad/s",
        "the release lowers the arm joint by joint; one that sinks faster gets its gravity compensation back",
        lo=0.01,
        hi=1.0,
    )
    release_max_s: float = param(
        8.0,
        "s",
        "a release not done by then ramps the rest out over release_s, damped (logged)",
        lo=1.0,
        hi=60,
    )


@dataclass(frozen=True)
class RefinementConfig:
    """The online trajectory refinement QP, eq. (11) (exoapp/refine/qp.py, docs/refinement.md)."""

    enabled: bool = param(True, "-", "refine references with the QP (off: the reference is the command)")
    period_s: float = param(0.01, "s", "planning period Δt (one QP per period)", lo=1e-3, hi=0.1)
    horizon: int = param(7, "-", "prediction horizon N_p in planning steps", lo=1, hi=50)
    process_lead_s: float = param(
        0.02,
        "s",
        "a planner in a worker process plans from this far ahead of the tick, and its plan is taken then",
        lo=0,
        hi=0.1,
    )
    q_weight: tuple[float, ...] = param((1e3,) * 5, "1/rad²", "Q: weight of ‖q_d - q_r‖², joints 1-5", lo=0)
    r_weight: tuple[float, ...] = param(
        (1e-3,) * 5, "s⁴/rad²", "R: weight of ‖u_d‖² (desired acceleration)", lo=0, lo_open=True
    )
    s_weight: float = param(1.0, "-", "w_s: weight of the anomaly state s² (the paper uses 1)", lo=0)
    epsilon: float = param(
        0.1,
        "-",
        "preemptive tuning ε: largest accepted P(q ∉ range) per step (Algorithm 1)",
        lo=0,
        hi=0.5,
        lo_open=True,
    )
    q_min_deg: tuple[float, ...] = param(
        (), "deg", "plan range, joints 1-5 (empty: the session range less the safety wall's margin)"
    )
    q_max_deg: tuple[float, ...] = param((), "deg", "plan range upper ends (empty: as q_min_deg)")
    qd_max_rad_s: tuple[float, ...] = param(
        (1.5,) * 5, "rad/s", "velocity bound of the plan, joints 1-5", lo=0, lo_open=True
    )
    qdd_max_rad_s2: tuple[float, ...] = param(
        (10.0,) * 5, "rad/s²", "acceleration bound of the plan, joints 1-5", lo=0, lo_open=True
    )
    slack_linear: float = param(1e4, "1/rad", "exact penalty on a bound violation (soft bounds)", lo=0)
    slack_quadratic: float = param(
        1e6, "1/rad²", "quadratic penalty on a bound violation", lo=0, lo_open=True
    )
    max_iter: int = param(50, "-", "piqp iteration limit per plan", lo=5, hi=1000)
    eps_abs: float = param(1e-6, "-", "piqp absolute tolerance", lo=1e-12, hi=1e-2)
    eps_rel: float = param(1e-6, "-", "piqp relative tolerance", lo=1e-12, hi=1e-2)
    max_failures: int = param(
        20, "-", "consecutive failed plans (braking fallback meanwhile) that stop the session", lo=1
    )


@dataclass(frozen=True)
class RecorderConfig:
    flush_period_s: float = param(0.5, "s", "ring buffer -> Parquet/Rerun flush period", lo=0.02, hi=1.0)
    ring_s: float = param(8.0, "s", "ring-buffer capacity in seconds of ticks", lo=1.0, hi=120)
    rerun: bool = param(True, "-", "write recording.rrd")
    rerun_rate_hz: float = param(
        200.0,
        "Hz",
        "signal rate in recording.rrd (signals.parquet always has "
        "every tick); 1 kHz costs about 90 MB a minute",
        lo=1.0,
        hi=4000.0,
    )


@dataclass(frozen=True)
class PredictorConfig:
    """The intention predictor of active mirroring (issue 6, docs/predictor.md)."""

    weights: str = param("weights/predictor.safetensors", "-", "diffusion predictor weights (safetensors)")
    samples: int = param(32, "-", "diffusion samples per prediction (mean and std of eq. 19)", lo=32, hi=1024)
    ddim_steps: int = param(0, "-", "DDIM steps (0: the value stored with the weights)", lo=0, hi=100)
    rate_hz: float = param(
        100.0, "Hz", "history and prediction rate; must match the weights", lo=10.0, hi=1000.0
    )
    threads: int = param(1, "-", "torch CPU threads of the predictor", lo=1, hi=4)
    seed: int = param(0, "-", "seed of the diffusion noise (a fixed generator)", lo=0)
    fi_std0_deg: float = param(0.0, "deg", "forward integration: std offset sigma0", lo=0.0, hi=10.0)
    fi_std_step_deg: float = param(0.0165, "deg", "forward integration: std term sigma1 * k", lo=0.0, hi=10.0)
    fi_std_step2_deg: float = param(
        0.008, "deg", "forward integration: std term sigma2 * k^2", lo=0.0, hi=10.0
    )


@dataclass(frozen=True)
class DetectorConfig:
    """The live anomaly detector (issue 7, docs/detector.md): off unless asked for, so that a session
    never changes behaviour because a weights file happens to exist."""

    enabled: bool = param(False, "-", "score the interaction live and feed s to w(s), eq. (40)")
    model: str = param("diffusion", "-", "diffusion, or vae (the baseline)")
    weights: str = param(
        "", "-", "weights file (empty: weights/detector.safetensors, or weights/vae.safetensors for vae)"
    )
    rate_hz: float = param(20.0, "Hz", "how often the worker scores the latest window", lo=20.0, hi=200.0)
    sample_rate_hz: float = param(
        0.0,
        "Hz",
        "window sample rate (block means of the 1 kHz ticks); 0: the weights' own, else must match them",
        lo=0.0,
        hi=1000.0,
    )
    ddim_steps: int = param(
        0, "-", "DDIM steps from nu = 60 back to 0 (diffusion; 0: the weights' calibrated value)", lo=0, hi=60
    )
    fixed_noise: bool = param(True, "-", "the same noise every call, so a window always gets the same score")
    threads: int = param(1, "-", "torch threads of the scoring worker", lo=1, hi=4)


@dataclass(frozen=True)
class CanBusConfig:
    """One CAN bus: a python-can interface and channel (docs/can.md)."""

    interface: str = param("virtual", "-", "python-can interface: socketcan, pcan, kvaser, virtual, ...")
    channel: str = param(
        "", "-", "channel (empty: the interface's usual name for this bus: can0, PCAN_USBBUS1, 0, exo0 ...)"
    )
    bitrate: int = param(1_000_000, "bit/s", "bit rate", lo=10_000, hi=1_000_000)


@dataclass(frozen=True)
class CanDeviceConfig:
    """One device on a bus. -1 / 0 pick the default assignment of docs/can.md."""

    bus: int = param(
        -1, "-", "bus index 0-2 (-1: default: joints 1-2 bus 0, 3-4 bus 1, 5 and node bus 2)", lo=-1, hi=2
    )
    can_id: int = param(
        0,
        "-",
        "CAN id (0: default: the joint number; the node's frames are fixed by the DBC)",
        lo=0,
        hi=0x7FF,
    )
    rate_hz: float = param(
        0.0, "Hz", "command/reply rate (0: every control tick); must divide loop.rate_hz", lo=0, hi=4000
    )
    reply_deadline_s: float = param(
        9e-4, "s", "a reply is due this long after its command; later counts as missed", lo=1e-4, hi=0.1
    )


@dataclass(frozen=True)
class MitRangeConfig:
    """MIT-mode field ranges of the AK80-64 firmware (CubeMars manual's table; sources disagree)."""

    p_max_rad: float = param(12.5, "rad", "position range ±", lo=0, lo_open=True)
    v_max_rad_s: float = param(8.0, "rad/s", "velocity range ±", lo=0, lo_open=True)
    t_max_Nm: float = param(144.0, "N·m", "torque range ±", lo=0, lo_open=True)
    kp_max: float = param(500.0, "N·m/rad", "Kp range [0, kp_max]", lo=0, lo_open=True)
    kd_max: float = param(5.0, "N·m·s/rad", "Kd range [0, kd_max]", lo=0, lo_open=True)


@dataclass(frozen=True)
class JointModuleRangeConfig(MitRangeConfig):
    """MIT-style field ranges of the direct-drive joint modules of joints 1-2 (their firmware)."""

    p_max_rad: float = param(4.0, "rad", "position range ±", lo=0, lo_open=True)
    v_max_rad_s: float = param(10.0, "rad/s", "velocity range ±", lo=0, lo_open=True)
    t_max_Nm: float = param(60.0, "N·m", "torque range ±", lo=0, lo_open=True)


@dataclass(frozen=True)
class PassiveConfig:
    """Passive following: ProMP references individualized per patient, Algorithm 3 (issue 8,
    docs/passive.md, exoapp/promp/)."""

    n_basis: int = param(10, "-", "D: normalized Gaussian basis functions per joint, eq. (28)", lo=3, hi=50)
    basis_width: float = param(1.0, "-", "basis width in units of the centre spacing", lo=0.2, hi=5.0)
    ridge: float = param(1e-6, "-", "ridge λ of the weight fit, eq. (35)", lo=0.0, hi=1.0)
    n_explore: int = param(40, "-", "N_s: exploration repetitions sampled from the demonstrations", lo=2)
    temperature: float = param(
        0.003, "rad²·s", "λ_p of the weights exp(-S/λ_p), eq. (34)", lo=0.0, lo_open=True
    )
    restarts: int = param(5, "-", "restarts of the improvement phase (the best one is kept)", lo=1, hi=20)
    max_iterations: int = param(
        90, "-", "largest number of repetitions of one restart, exploration included", lo=3
    )
    tol_deg: float = param(
        0.1, "deg", "stop when the mean trajectory moves less than this (RMSE) in one iteration", lo=0.0
    )
    cov_reg_deg: float = param(
        0.05, "deg", "added to the weights' std (Σ_ω + ε²I) so Σ_ω stays positive definite", lo=0.0
    )
    start_std_deg: float = param(
        0.2, "deg", "std of the start-pose observation the ProMP is conditioned on", lo=1e-3
    )
    lift_s: float = param(
        3.5, "s", "lifting phase of the raise-arm task (then lowering back)", lo=0.5, hi=20.0
    )
    lower_s: float = param(3.5, "s", "lowering phase (the lift played backwards)", lo=0.5, hi=20.0)
    joints: tuple[int, ...] = param((1, 2, 4), "-", "joints the task moves (1-5); the others hold the start")
    grid: int = param(100, "-", "samples of a lift the weights are fitted on", lo=10, hi=2000)
    q_weight: tuple[float, ...] = param(
        (0.1, 0.1, 0.1),
        "1/rad²",
        "Q of the cost (33), per task joint: sets the cost's scale against λ_p (docs/passive.md)",
        lo=0.0,
    )
    eval_repetitions: int = param(
        2, "-", "repetitions of the original and of the final assistance that measure Figure 20", lo=1
    )
    demo_task: str = param("F", "-", "UE-ADL task of the demonstrations (F: forward reach)")
    profiles_dir: str = param("sessions/patients", "-", "folder of patient profiles (<ID>.json)")


@dataclass(frozen=True)
class CanConfig:
    """The CAN backend (exoapp/backends/can, docs/can.md): buses, devices, ranges, fault limits."""

    bus0: CanBusConfig = field(default_factory=CanBusConfig)
    bus1: CanBusConfig = field(default_factory=CanBusConfig)
    bus2: CanBusConfig = field(default_factory=CanBusConfig)
    joint1: CanDeviceConfig = field(default_factory=CanDeviceConfig)
    joint2: CanDeviceConfig = field(default_factory=CanDeviceConfig)
    joint3: CanDeviceConfig = field(default_factory=CanDeviceConfig)
    joint4: CanDeviceConfig = field(default_factory=CanDeviceConfig)
    joint5: CanDeviceConfig = field(default_factory=CanDeviceConfig)
    sensor_node: CanDeviceConfig = field(default_factory=CanDeviceConfig)
    ak80_64: MitRangeConfig = field(default_factory=MitRangeConfig)
    joint_module: JointModuleRangeConfig = field(default_factory=JointModuleRangeConfig)
    miss_limit: int = param(
        3, "-", "consecutive missed replies of one device that are a fault (safe stop)", lo=1, hi=100
    )
    temp_max_C: float = param(80.0, "°C", "drive temperature that is a fault (safe stop)", lo=20, hi=120)
    jump_rad: float = param(
        0.05, "rad", "a motor position moving more than this in one tick is implausible", lo=1e-3, hi=1.0
    )
    load_limit: float = param(
        0.8, "-", "largest worst-case (stuffed) bus load accepted at startup", lo=0.1, hi=1.0
    )
    damping_Nms_rad: float = param(
        2.0, "N·m·s/rad", "drive damping Kd while stopping (DAMPING mode)", lo=0, hi=5
    )
    emulate: bool = param(False, "-", "run the device emulators (PyBullet) on the virtual interface")
    enable_without_prompt: bool = param(
        False, "-", "enable the motors without asking the operator (--yes; CI with --emulate)"
    )
    log_format: str = param("blf", "-", "traffic log beside the recording: blf or asc")
    lockstep_timeout_s: float = param(
        5.0, "s", "--fast with --emulate: wall time to wait for the emulator's tick", lo=0.1, hi=60
    )
    drive_timeout_s: float = param(
        0.05, "s", "emulated drives zero their torque after this long without a command", lo=1e-3, hi=1.0
    )


@dataclass(frozen=True)
class AppConfig:
    loop: LoopConfig = field(default_factory=LoopConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    sea: SeaConfig = field(default_factory=SeaConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    recorder: RecorderConfig = field(default_factory=RecorderConfig)
    refinement: RefinementConfig = field(default_factory=RefinementConfig)
    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    passive: PassiveConfig = field(default_factory=PassiveConfig)
    can: CanConfig = field(default_factory=CanConfig)

    def check(self, source: str = "") -> None:
        """Cross-field checks: limits only tighten the robot's own (Tables 2 and 3)."""
        r = self.robot
        for i in range(5):
            lo, hi = r.q_min_deg[i], r.q_max_deg[i]
            if lo >= hi:
                raise ConfigError(
                    "robot.q_min_deg", f"joint {i + 1}: min {lo} >= max {hi} (inverted limits)", source=source
                )
            if lo < TABLE3_Q_MIN_DEG[i] or hi > TABLE3_Q_MAX_DEG[i]:
                raise ConfigError(
                    "robot.q_min_deg" if lo < TABLE3_Q_MIN_DEG[i] else "robot.q_max_deg",
                    f"joint {i + 1}: [{lo}, {hi}] deg widens Table 3's "
                    f"[{TABLE3_Q_MIN_DEG[i]}, {TABLE3_Q_MAX_DEG[i]}]",
                    source=source,
                    hint="session limits may only tighten the robot's range",
                )
            if r.tau_max_Nm[i] > TABLE2_TAU_MAX_NM[i]:
                raise ConfigError(
                    "robot.tau_max_Nm",
                    f"joint {i + 1}: {r.tau_max_Nm[i]} N·m exceeds Table 2's {TABLE2_TAU_MAX_NM[i]} N·m",
                    source=source,
                    hint="torque limits may only tighten the robot's own",
                )


_LENGTHS = {  # expected lengths of tuple fields, by field name
    "q_min_deg": 5,
    "q_max_deg": 5,
    "tau_max_Nm": 5,
    "qd_max_rad_s": 5,
    "tau_e_bias_Nm": 5,
    "C_d": 5,
    "K_d": 5,
    "K_z": 5,
    "K_v": 3,
    "stiffness_Nm_rad": 3,
    "rotor_inertia_kgm2": 3,
    "motor_tau_max_Nm": 3,
    "tau_e_max_Nm": 5,
    "motor_speed_max_rad_s": 3,
    "a_Nm": 3,
    "b_Nm": 3,
    "c_s_rad": 3,
    "d_Nms_rad": 3,
}


def _check_range(key: str, f: dataclasses.Field[Any], x: float, source: str) -> None:
    if not math.isfinite(x):
        raise ConfigError(key, f"{x} is not a finite number", source=source)
    lo, hi = f.metadata.get("lo"), f.metadata.get("hi")
    unit = f.metadata.get("unit", "")
    if lo is not None and (x <= lo if f.metadata.get("lo_open") else x < lo):
        rel = ">" if f.metadata.get("lo_open") else ">="
        raise ConfigError(key, f"{x} out of range: must be {rel} {lo} {unit}".rstrip(), source=source)
    if hi is not None and x > hi:
        raise ConfigError(key, f"{x} out of range: must be <= {hi} {unit}".rstrip(), source=source)


def _convert(key: str, f: dataclasses.Field[Any], tp: Any, value: Any, source: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(key, f"expected a table, got {type(value).__name__}", source=source)
        return from_dict(tp, value, prefix=key + ".", source=source)  # type: ignore[arg-type]
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, f"expected true/false, got {value!r}", source=source)
        return value
    if tp is float or tp is int:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(key, f"expected a number, got {value!r}", source=source)
        if tp is int and not isinstance(value, int):
            raise ConfigError(key, f"expected an integer, got {value!r}", source=source)
        _check_range(key, f, float(value), source)
        return tp(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"expected a string, got {value!r}", source=source)
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(key, f"expected a list of numbers, got {value!r}", source=source)
        n = _LENGTHS.get(key.rsplit(".", 1)[-1])
        # Fields whose default is empty ("empty: the default ...") accept an empty list.
        empty_default = (
            len(value) == 0 and f.default_factory is not dataclasses.MISSING and f.default_factory() == ()
        )
        if n is not None and len(value) != n and not empty_default:
            raise ConfigError(key, f"expected {n} values, got {len(value)}", source=source)
        out = []
        for x in value:
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                raise ConfigError(key, f"expected numbers, got {x!r}", source=source)
            _check_range(key, f, float(x), source)
            out.append(float(x))
        return tuple(out)
    if origin in (types.UnionType, typing.Union):
        return value
    raise ConfigError(key, f"unsupported config type {tp}", source=source)  # pragma: no cover


def from_dict(cls: type[T], data: dict[str, Any], *, prefix: str = "", source: str = "") -> T:
    """Build the dataclass ``cls`` from ``data``, rejecting unknown keys and bad values."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for k in data:
        if k not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(prefix + k, "unknown key", source=source, hint=f"known keys: {known}")
    kwargs = {k: _convert(prefix + k, fields[k], hints[k], v, source) for k, v in data.items()}
    return cls(**kwargs)


def to_dict(obj: Any) -> dict[str, Any]:
    """The dataclass as a plain dict, ready for TOML (tuples become lists)."""

    def conv(x: Any) -> Any:
        if dataclasses.is_dataclass(x):
            return {f.name: conv(getattr(x, f.name)) for f in dataclasses.fields(x)}
        if isinstance(x, tuple):
            return [conv(v) for v in x]
        return x

    return conv(obj)


def read_toml(path: Path) -> dict[str, Any]:
    """Read a TOML file, turning any parse or I/O failure into a one-line ConfigError."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError("file", "not found", source=str(path), hint="check the path") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError("file", f"cannot read: {e}", source=str(path)) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(
            "file", f"invalid TOML: {e}", source=str(path), hint="see docs/config.md for the format"
        ) from None


def load_config(path: Path | None = None, overrides: dict[str, Any] | None = None) -> AppConfig:
    """The app config: the paper's defaults, updated by a TOML file, then checked."""
    data: dict[str, Any] = read_toml(path) if path else {}
    if overrides:
        data = _merge(data, overrides)
    source = str(path) if path else ""
    cfg = from_dict(AppConfig, data, source=source)
    cfg.check(source)
    return cfg


def without_overrun_stop(overrides: dict[str, Any]) -> dict[str, Any]:
    """``overrides`` with :data:`NO_OVERRUN_STOP` merged in (its other loop settings kept)."""
    return _merge(overrides, NO_OVERRUN_STOP)


def _merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def dump_toml(data: dict[str, Any], path: Path) -> None:
    """Write ``data`` as TOML atomically (temporary file, then rename)."""
    from exoapp.sessions.atomic import atomic_write_bytes

    atomic_write_bytes(Path(path), tomli_w.dumps(data).encode("utf-8"))


def reference_markdown() -> str:
    """docs/config.md: every config field with its default, unit, range and purpose.

    Generated from the dataclasses so the reference cannot drift from the code (a test checks it).
    """

    def rows(cls: Any, prefix: str) -> list[str]:
        out: list[str] = []
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            key = prefix + f.name
            if dataclasses.is_dataclass(hints[f.name]):
                out += rows(hints[f.name], key + ".")
                continue
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[operator]
            shown = list(default) if isinstance(default, tuple) else default
            lo, hi = f.metadata.get("lo"), f.metadata.get("hi")
            rng = ""
            if lo is not None or hi is not None:
                left = "(" if f.metadata.get("lo_open") else "["
                rng = f"{left}{'' if lo is None else lo}, {'' if hi is None else hi}]"
            out.append(
                f"| `{key}` | `{shown!r}` | {f.metadata.get('unit', '')} | {rng} | "
                f"{f.metadata.get('doc', '')} |"
            )
        return out

    lines = [
        "# Configuration reference",
        "",
        "Generated by `exoapp config --reference` from `exoapp/config.py`; do not edit by hand.",
        "",
        "A config file is TOML with the tables below (`[loop]`, `[robot]`, ...); every key is optional",
        "and defaults to the paper's value. Unknown keys, wrong types and out-of-range values are",
        "rejected with the dotted key named. Range and torque limits may only tighten Tables 2 and 3.",
        "",
        "| key | default | unit | range | purpose |",
        "|---|---|---|---|---|",
        *rows(AppConfig, ""),
        "",
    ]
    return "\n".join(lines)
