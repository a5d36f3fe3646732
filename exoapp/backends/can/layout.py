"""Which device is on which bus, at what rate: resolved from ``cfg.can`` once, before anything opens.

Default assignment (docs/can.md, "Buses"): joints 1-2 (joint modules) on bus 0, joints 3-4 (AK80-64)
on bus 1, joint 5 (AK80-64) and the sensor node on bus 2, everything at the control rate. That is
the smallest split that fits 1 kHz under the 80 % worst-case limit (the arithmetic is in
:mod:`.load`).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any, Literal

from exoapp.backends.can.load import BusLoad, Stream
from exoapp.backends.can.protocol import MitRanges
from exoapp.config import AppConfig, CanDeviceConfig
from exoapp.errors import BackendError, ConfigError

DBC_PATH = Path(__file__).with_name("sensor_node.dbc")
SYNC_ID = 0x080
DEFAULT_BUS = {"joint1": 0, "joint2": 0, "joint3": 1, "joint4": 1, "joint5": 2, "sensor_node": 2}
DEVICE_KEYS = ("joint1", "joint2", "joint3", "joint4", "joint5", "sensor_node")
N_BUSES = 3
_session_ids = itertools.count(1)


def load_dbc(path: Path | str) -> Any:
    """A sensor-node DBC file as a cantools database; BackendError naming the file otherwise.

    Why the checks: the layout schedules every frame but the SYNC by its cycle time, so a DBC that
    parses but has no such frame (or one without a cycle time) would fail later, in arithmetic on
    None, instead of saying which file is wrong.
    """
    import cantools

    p = Path(path)
    hint = "restore exoapp/backends/can/sensor_node.dbc (reinstall exoapp) or fix the file"
    try:
        db: Any = cantools.database.load_file(str(p), database_format="dbc")
    except FileNotFoundError:
        raise BackendError(f"{p}: DBC file not found", hint=hint) from None
    except (cantools.database.UnsupportedDatabaseFormatError, OSError, ValueError, UnicodeError) as e:
        first = (str(e).strip().splitlines() or ["no detail"])[0][:200]
        raise BackendError(f"{p}: not a readable DBC file ({type(e).__name__}: {first})", hint=hint) from None
    frames = [m for m in db.messages if m.frame_id != SYNC_ID]
    if not frames:
        raise BackendError(f"{p}: the DBC has no sensor-node frames", hint=hint)
    for m in frames:
        if not isinstance(m.cycle_time, (int, float)) or m.cycle_time <= 0:
            raise BackendError(f"{p}: frame {m.name} has no cycle time (GenMsgCycleTime)", hint=hint)
    return db


@cache
def sensor_node_db() -> Any:
    """The sensor node's frames, from its DBC file (cantools)."""
    return load_dbc(DBC_PATH)


@dataclass(frozen=True)
class BusSpec:
    index: int
    interface: str
    channel: str | int
    bitrate: int

    @property
    def label(self) -> str:
        return f"bus{self.index} ({self.interface} {self.channel})"


@dataclass(frozen=True)
class Device:
    key: str  # config key: joint1 .. joint5, sensor_node
    kind: Literal["module", "ak80", "node"]
    joint: int  # 1..5; 0 for the sensor node
    bus: int
    can_id: int
    every: int  # control ticks between commands (1: every tick)
    phase: int  # tick offset within ``every``, so slow devices spread over the ticks
    deadline_s: float
    ranges: MitRanges

    @property
    def name(self) -> str:
        if self.kind == "node":
            return "sensor node"
        return f"joint {self.joint} {'motor (AK80-64)' if self.kind == 'ak80' else 'joint module'}"

    def due(self, tick: int) -> bool:
        return tick % self.every == self.phase


@dataclass(frozen=True)
class NodeFrame:
    name: str
    frame_id: int
    every: int  # ticks between frames (the node's period times the DBC cycle-time ratio)


def default_channel(interface: str, index: int, token: str) -> str | int:
    if interface == "socketcan":
        return f"can{index}"
    if interface == "pcan":
        return f"PCAN_USBBUS{index + 1}"
    if interface in {"kvaser", "ixxat", "vector", "neovi"}:
        return index
    if interface == "virtual":  # unique per session: two sessions in one process never cross-talk
        return f"exo{index}-{token}"
    return str(index)


def _every(key: str, d: CanDeviceConfig, rate_hz: float) -> int:
    if d.rate_hz == 0:
        return 1
    n = round(rate_hz / d.rate_hz)
    if n < 1 or abs(rate_hz / n - d.rate_hz) > 1e-6 * rate_hz:
        raise ConfigError(
            f"can.{key}.rate_hz",
            f"{d.rate_hz:g} Hz does not divide the control rate {rate_hz:g} Hz",
            hint=f"use {rate_hz:g}/n Hz, e.g. {rate_hz / 2:g} or {rate_hz / 4:g}",
        )
    return n


def resolve(cfg: AppConfig) -> tuple[list[BusSpec], list[Device], list[NodeFrame]]:
    """The buses in use, the devices and the sensor node's frames, from the config."""
    c = cfg.can
    rate = cfg.loop.rate_hz
    token = f"{next(_session_ids)}"
    ak = MitRanges(**vars(c.ak80_64))
    jm = MitRanges(**vars(c.joint_module))
    devices: list[Device] = []
    ids: dict[tuple[int, int], str] = {}
    for i, key in enumerate(DEVICE_KEYS):
        d: CanDeviceConfig = getattr(c, key)
        bus = DEFAULT_BUS[key] if d.bus < 0 else d.bus
        joint = i + 1 if key != "sensor_node" else 0
        kind: Literal["module", "ak80", "node"] = "node" if joint == 0 else "module" if joint <= 2 else "ak80"
        can_id = d.can_id or (joint if joint else 0x10)
        if kind != "node":
            if (bus, can_id) in ids:
                raise ConfigError(
                    f"can.{key}.can_id",
                    f"id {can_id} on bus {bus} is already {ids[(bus, can_id)]}",
                    hint="every device on a bus needs its own id",
                )
            ids[(bus, can_id)] = key
        every = _every(key, d, rate)
        devices.append(
            Device(
                key, kind, joint, bus, can_id, every, i % every, d.reply_deadline_s, jm if joint <= 2 else ak
            )
        )
    used = sorted({d.bus for d in devices})
    buses = []
    for b in used:
        bc = getattr(c, f"bus{b}")
        channel: str | int = bc.channel or default_channel(bc.interface, b, token)
        buses.append(BusSpec(b, bc.interface, channel, bc.bitrate))
    node = next(d for d in devices if d.kind == "node")
    db = sensor_node_db()
    frames = [m for m in db.messages if m.frame_id != SYNC_ID]
    base = min(m.cycle_time for m in frames)
    node_frames = [NodeFrame(m.name, m.frame_id, node.every * round(m.cycle_time / base)) for m in frames]
    return buses, devices, node_frames


def bus_loads(cfg: AppConfig) -> list[BusLoad]:
    """The computed load of every bus in use (see :mod:`.load`)."""
    buses, devices, node_frames = resolve(cfg)
    rate = cfg.loop.rate_hz
    out = []
    for b in buses:
        bl = BusLoad(b.label, b.bitrate)
        for d in devices:
            if d.bus != b.index:
                continue
            r = rate / d.every
            if d.kind == "node":
                bl.streams.append(Stream("SYNC", rate, 0))
                bl.streams += [Stream(f"node {f.name}", rate / f.every, 8) for f in node_frames]
            else:
                bl.streams.append(Stream(f"joint {d.joint} command", r, 8))
                bl.streams.append(Stream(f"joint {d.joint} reply", r, 8))
        out.append(bl)
    return out
