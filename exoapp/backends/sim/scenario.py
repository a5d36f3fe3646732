"""Scenarios: who wears the robot, what they mean to do, what goes wrong when (docs/scenarios.md).

A scenario is a TOML file with a ``[patient]``, a ``[motion]``, a ``[stream]`` table and any number
of ``[[events]]``. Loading validates everything and names the dotted key and the file on any error
(unknown key, wrong type, out of range, an event ending before it starts, a joint outside 1-5, a
negative stiffness, a motion file that does not exist). ``Scenario.to_dict()`` is the resolved
scenario (every default filled in, file paths absolute) for the session folder; loading it again
gives the same scenario.

The anomaly label of a tick is ``Scenario.label(t)``: true while any event is active.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from exoapp.config import AppConfig, from_dict, read_toml
from exoapp.config import to_dict as _cfg_to_dict
from exoapp.errors import ConfigError, DataError

from .motion import (
    MOTION_KINDS,
    HoldMotionConfig,
    Motion,
    MotionConfig,
    MotionStream,
    StreamConfig,
    motion_to_dict,
)
from .patient import (
    EVENT_KINDS,
    Event,
    Patient,
    PatientConfig,
    any_active,
    patient_config_from,
)

Vec = NDArray[np.float64]
TOP_KEYS = ("name", "description", "duration_s", "patient", "motion", "stream", "events")
UEADL_PREFIX = "ueadl:"


@dataclass(frozen=True)
class SimWorld:
    """What the sim backend steps every tick: the intention, the patient and the healthy arm.

    It is the sim backend's ``World``: ``interaction_torque``, ``healthy_side`` and ``label`` are
    called once per tick and allocate nothing.
    """

    motion: Motion
    patient: Patient
    stream: MotionStream | None  # None: stream disabled

    def interaction_torque(self, t: float, q: Vec, qd: Vec, out: Vec) -> None:
        """Write the true τ_e (N·m, joints 1-5) the patient applies at time t (s)."""
        self.patient.torque(t, q, qd, out)

    def healthy_side(self, t: float, out: Vec) -> float:
        """Write the healthy arm's latest mocap sample (rad, the left arm's own convention: apply
        ``motion.mirror`` for the right arm) and return its age (s; inf if none yet)."""
        if self.stream is None:
            out[:] = np.nan
            return math.inf
        q_h, age = self.stream.read(t)
        out[:] = q_h
        return age

    def label(self, t: float) -> bool:
        """True while a scenario event is active (anomaly ground truth)."""
        return self.patient.label(t)


@dataclass(frozen=True)
class Scenario:
    name: str = "default"
    description: str = ""
    duration_s: float = 30.0  # s, default session length
    patient: PatientConfig = field(default_factory=PatientConfig)
    motion: MotionConfig = field(default_factory=HoldMotionConfig)
    stream: StreamConfig = field(default_factory=StreamConfig)
    events: tuple[Event, ...] = ()
    source: str = ""  # the file it was loaded from, if any

    def label(self, t: float) -> bool:
        """True while any event is active at t (s)."""
        return any_active(self.events, t)

    def labels(self, t: ArrayLike) -> NDArray[np.bool_]:
        """The label at each time of ``t`` (s)."""
        ts = np.asarray(t, dtype=np.float64)
        out = np.zeros(ts.shape, dtype=bool)
        for e in self.events:
            out |= (ts >= e.start_s) & (ts < e.end_s)
        return out

    def active_events(self, t: float) -> list[int]:
        """Indices (into ``events``) of the events active at t."""
        return [i for i, e in enumerate(self.events) if e.start_s <= t < e.end_s]

    def segment_lengths(self, upper_arm_m: float, forearm_m: float) -> tuple[float, float]:
        """The segment lengths to build the robot with: the patient's where the scenario gives
        them, else the robot config's."""
        return (self.patient.upper_arm_m or upper_arm_m, self.patient.forearm_m or forearm_m)

    def make_motion(self) -> Motion:
        """The intended motion (may read the motion file: raises DataError if it is malformed)."""
        return self.motion.build()

    def make_patient(
        self,
        motion: Motion | None = None,
        *,
        upper_arm_m: float = 0.30,
        forearm_m: float = 0.26,
        joint0_rad: float = 0.0,
    ) -> Patient:
        lu, lf = self.segment_lengths(upper_arm_m, forearm_m)
        return Patient(
            self.patient,
            motion if motion is not None else self.make_motion(),
            self.events,
            upper_arm_m=lu,
            forearm_m=lf,
            joint0_rad=joint0_rad,
        )

    def make_stream(self, motion: Motion, rng: np.random.Generator) -> MotionStream | None:
        """The healthy arm's stream (None when ``stream.enabled`` is false)."""
        return MotionStream(motion, self.stream, rng) if self.stream.enabled else None

    def start_pose(self) -> Vec:
        """Where the session starts (rad, joints 1-5): the intended motion's pose at t = 0."""
        return self.make_motion().start.copy()

    def apply_to(self, cfg: AppConfig) -> AppConfig:
        """The app config with the robot adjusted to the patient's segment lengths (if given)."""
        lu, lf = self.segment_lengths(cfg.robot.upper_arm_m, cfg.robot.forearm_m)
        if (lu, lf) == (cfg.robot.upper_arm_m, cfg.robot.forearm_m):
            return cfg
        robot = dataclasses.replace(cfg.robot, upper_arm_m=lu, forearm_m=lf)
        return dataclasses.replace(cfg, robot=robot)

    def make_world(self, cfg: AppConfig, rng: np.random.Generator) -> SimWorld:
        """The world for a sim session on ``cfg`` (after :meth:`apply_to`)."""
        r = cfg.robot
        return self.build(rng, upper_arm_m=r.upper_arm_m, forearm_m=r.forearm_m, joint0_rad=r.joint0_rad)

    def build(
        self,
        rng: np.random.Generator,
        *,
        upper_arm_m: float = 0.30,
        forearm_m: float = 0.26,
        joint0_rad: float = 0.0,
    ) -> SimWorld:
        """Motion, patient and stream sharing one motion (the robot's segment lengths are the
        fallback for the patient's)."""
        motion = self.make_motion()
        patient = self.make_patient(
            motion, upper_arm_m=upper_arm_m, forearm_m=forearm_m, joint0_rad=joint0_rad
        )
        return SimWorld(motion, patient, self.make_stream(motion, rng))

    def to_dict(self) -> dict[str, Any]:
        """The resolved scenario as plain TOML-ready data (reloads to an equal Scenario)."""
        stream = _cfg_to_dict(self.stream)
        stream["dropout_windows_s"] = [[a, b] for a, b in self.stream.dropout_windows_s]
        return {
            "name": self.name,
            "description": self.description,
            "duration_s": self.duration_s,
            "patient": _cfg_to_dict(self.patient),
            "motion": motion_to_dict(self.motion),
            "stream": stream,
            "events": [e.to_dict() for e in self.events],
        }


def default_scenario() -> Scenario:
    """A healthy subject holding still: what the simulator runs without a scenario file."""
    return Scenario(name="default", description="healthy subject holding the rest pose")


# --------------------------------------------------------------------------------------------
# Loading


def load_scenario(path: Path | str) -> Scenario:
    """A scenario from a TOML file, or a shipped one by name (see :func:`builtin_scenarios`)."""
    p = Path(path)
    if not p.is_file() and p.suffix == "" and str(path) in builtin_scenarios():
        return load_builtin(str(path))
    data = read_toml(p)
    return scenario_from_dict(data, source=str(p), base_dir=p.parent, default_name=p.stem)


def builtin_scenarios() -> list[str]:
    """Names of the scenarios shipped in ``exoapp/scenarios`` (package data)."""
    root = importlib.resources.files("exoapp") / "scenarios"
    return sorted(f.name[:-5] for f in root.iterdir() if f.name.endswith(".toml"))


def load_builtin(name: str) -> Scenario:
    root = importlib.resources.files("exoapp") / "scenarios"
    res = root / f"{name}.toml"
    if not res.is_file():
        raise ConfigError(
            "scenario",
            f"no shipped scenario {name!r}",
            hint=f"shipped: {', '.join(builtin_scenarios())}",
        )
    with importlib.resources.as_file(res) as p:
        return load_scenario(p)


def resolve_file(value: str, *, base_dir: Path | None, key: str, source: str) -> str:
    """A motion file's absolute path: ``ueadl:<rel>`` inside the UE-ADL dataset, otherwise relative
    to the scenario's folder. ConfigError if it does not exist."""
    if value.startswith(UEADL_PREFIX):
        from exoapp.data.ueadl import dataset_root

        try:
            root = dataset_root()
        except DataError as e:
            raise ConfigError(key, f"{value!r}: {e.message}", source=source, hint=e.hint) from None
        p = root / value[len(UEADL_PREFIX) :]
    else:
        p = Path(value).expanduser()
        if not p.is_absolute():
            p = (base_dir or Path.cwd()) / p
    if not p.is_file():
        raise ConfigError(
            key,
            f"{value!r}: file not found ({p})",
            source=source,
            hint="paths are relative to the scenario's folder; 'ueadl:ADL001/...' reads the UE-ADL dataset",
        )
    return str(p.resolve())


def scenario_from_dict(
    data: dict[str, Any],
    *,
    source: str = "",
    base_dir: Path | None = None,
    default_name: str = "scenario",
) -> Scenario:
    """Validate a scenario's data (as read from TOML) into a :class:`Scenario`."""
    for k in data:
        if k not in TOP_KEYS:
            raise ConfigError(k, "unknown key", source=source, hint=f"known keys: {', '.join(TOP_KEYS)}")
    name = _get_str(data, "name", default_name, source)
    description = _get_str(data, "description", "", source)
    duration = data.get("duration_s", 30.0)
    if isinstance(duration, bool) or not isinstance(duration, (int, float)):
        raise ConfigError("duration_s", f"expected a number, got {duration!r}", source=source)
    if not 0.0 < float(duration) <= 86400.0:
        raise ConfigError("duration_s", f"{duration} out of range: must be in (0, 86400] s", source=source)
    patient = patient_config_from(_get_table(data, "patient", source), source=source)
    motion = _motion_from(_get_table(data, "motion", source), source, base_dir)
    stream = _stream_from(_get_table(data, "stream", source), source)
    raw_events = data.get("events", [])
    if not isinstance(raw_events, list):
        raise ConfigError("events", "expected an array of tables ([[events]])", source=source)
    events = tuple(_event_from(e, f"events[{i}].", source) for i, e in enumerate(raw_events))
    return Scenario(name, description, float(duration), patient, motion, stream, events, source)


def _get_str(data: dict[str, Any], key: str, default: str, source: str) -> str:
    v = data.get(key, default)
    if not isinstance(v, str):
        raise ConfigError(key, f"expected a string, got {v!r}", source=source)
    return v


def _get_table(data: dict[str, Any], key: str, source: str) -> dict[str, Any]:
    v = data.get(key, {})
    if not isinstance(v, dict):
        raise ConfigError(key, f"expected a table, got {type(v).__name__}", source=source)
    return dict(v)


def _motion_from(d: dict[str, Any], source: str, base_dir: Path | None) -> MotionConfig:
    kind = d.pop("kind", "hold")
    if not isinstance(kind, str) or kind not in MOTION_KINDS:
        raise ConfigError(
            "motion.kind",
            f"unknown motion kind {kind!r}",
            source=source,
            hint=f"known: {', '.join(MOTION_KINDS)}",
        )
    cfg = from_dict(MOTION_KINDS[kind], d, prefix="motion.", source=source)
    if kind == "ueadl" and cfg.file:
        cfg = dataclasses.replace(
            cfg, file=resolve_file(cfg.file, base_dir=base_dir, key="motion.file", source=source)
        )
    cfg.validate("motion.", source)
    return cfg


def _stream_from(d: dict[str, Any], source: str) -> StreamConfig:
    key = "stream.dropout_windows_s"
    raw = d.pop("dropout_windows_s", [])
    if not isinstance(raw, list):
        raise ConfigError(key, f"expected [[start, end], ...], got {raw!r}", source=source)
    windows = []
    for i, w in enumerate(raw):
        ok = (
            isinstance(w, list)
            and len(w) == 2
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in w)
        )
        if not ok:
            raise ConfigError(key, f"window {i}: expected [start, end] in s, got {w!r}", source=source)
        a, b = float(w[0]), float(w[1])
        if not 0.0 <= a < b:
            raise ConfigError(key, f"window {i}: [{a}, {b}] must have 0 <= start < end", source=source)
        windows.append((a, b))
    cfg = from_dict(StreamConfig, d, prefix="stream.", source=source)
    return dataclasses.replace(cfg, dropout_windows_s=tuple(windows))


def _event_from(d: Any, prefix: str, source: str) -> Event:
    if not isinstance(d, dict):
        raise ConfigError(prefix.rstrip("."), "expected a table", source=source)
    d = dict(d)
    kind = d.pop("kind", None)
    if not isinstance(kind, str) or kind not in EVENT_KINDS:
        raise ConfigError(
            prefix + "kind",
            f"unknown event kind {kind!r}",
            source=source,
            hint=f"known: {', '.join(EVENT_KINDS)}",
        )
    for k in ("start_s", "end_s"):
        if k not in d:
            raise ConfigError(prefix + k, "required", source=source)
    joints = d.pop("joints", [4])
    if isinstance(joints, int) and not isinstance(joints, bool):
        joints = [joints]
    if not isinstance(joints, list) or not joints:
        raise ConfigError(prefix + "joints", f"expected a list of joints 1-5, got {joints!r}", source=source)
    for j in joints:
        if isinstance(j, bool) or not isinstance(j, int) or not 1 <= j <= 5:
            raise ConfigError(prefix + "joints", f"{j!r} is not a joint 1-5", source=source)
    if kind == "excessive" and "direction" in d:
        v = d["direction"]
        if isinstance(v, int) and not isinstance(v, bool) and v in (1, -1):
            d["direction"] = "max" if v == 1 else "min"
    for k in ("offset_deg", "torque_Nm"):
        v = d.get(k)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            d[k] = [v]
    cfg = from_dict(EVENT_KINDS[kind], d, prefix=prefix, source=source)
    cfg = dataclasses.replace(cfg, joints=tuple(int(j) for j in joints))
    cfg.validate(prefix, source)
    return cfg


def check_events_fit(scenario: Scenario, duration_s: float | None = None) -> Sequence[str]:
    """Human-readable notes on events that start after the run ends (not an error: a session may
    run longer than the scenario's default)."""
    d = scenario.duration_s if duration_s is None else duration_s
    return [
        f"events[{i}] ({e.KIND}) starts at {e.start_s} s, after the run's {d} s"
        for i, e in enumerate(scenario.events)
        if e.start_s >= d
    ]
