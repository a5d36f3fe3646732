"""Device emulators on python-can's ``virtual`` interface, backed by the PyBullet simulation.

The emulator is the robot's side of every bus: the two joint modules and the three AK80-64 drives
answer MIT-mode frames with the drive's own law (:mod:`.protocol`), and the sensor node answers the
host's SYNC with its DBC frames. Underneath, one :class:`~exoapp.backends.sim.backend.SimBackend`
integrates the physics, so a controller sees the same robot over CAN as in direct simulation.

Timing, one control period (both clocks)::

    host: commands (one per device due) on every bus, then SYNC on the sensor node's bus
    emulator thread: on SYNC, take every command queued on every bus, apply the MIT law
        τ = kp·(p_des − p) + kd·(v_des − v) + t_ff   per drive (p, v: the drive's own encoder),
        step the simulation one period, then send each commanded device's reply and the sensor
        node's frames with the state the period reached
    host: the next read() takes the replies

Lock-step (``--fast``): the host's write() waits, after its SYNC, until the emulator reports the
step done (a semaphore, at most ``can.lockstep_timeout_s`` of wall time), so the simulation advances
exactly once per tick whatever the scheduler does: a seed gives the same run every time, and the
same physics and noise draws as direct simulation. In ``--realtime`` the host does not wait: the
emulator has the rest of the period, and a late reply is a missed reply.

The emulated drives reply at the end of the period rather than within microseconds of the command
as real ones do; that keeps the replies' state the same one direct simulation would show. An
emulated drive zeroes its torque after ``can.drive_timeout_s`` without a command (configure the real
drives' CAN timeout to match).

Faults (:class:`CanFault`) act on frames, on a schedule in simulated time: dropped, delayed or
corrupted replies, an error code or a temperature in the reply, a bus that goes bus-off, a sensor
node whose frames freeze, and the emulator thread itself raising (the host must notice: an
exception in a background thread is never silently lost, see docs/can.md, python-can #1912).
"""

from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass
from typing import Any, Literal

import can
import numpy as np

from exoapp.backends.base import Command, DriveMode
from exoapp.backends.can.layout import SYNC_ID, BusSpec, Device, NodeFrame, sensor_node_db
from exoapp.backends.can.protocol import (
    ENTER_MOTOR_MODE,
    EXIT_MOTOR_MODE,
    SET_ZERO,
    pack_reply,
    unpack_command,
)
from exoapp.backends.sim.backend import SimBackend
from exoapp.config import AppConfig

CanFaultKind = Literal["drop", "delay", "corrupt", "error_code", "overtemp", "bus_off", "freeze", "crash"]
CAN_ERR_BUSOFF = 0x40  # SocketCAN error class: bus off (python-can error frames carry it in the id)


@dataclass(frozen=True)
class CanFault:
    """A frame-level fault, active from ``start_s`` to ``end_s`` of simulated time.

    device: a device key (joint1 .. joint5, sensor_node); bus_off takes the device's bus down.
    value: delay: ticks the replies are held; error_code: the code; overtemp: °C.
    """

    kind: CanFaultKind
    start_s: float
    device: str = "joint3"
    end_s: float = math.inf
    value: float = 0.0

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.end_s


@dataclass
class _Drive:
    dev: Device
    motor_mode: bool = False
    zero_rad: float = 0.0
    cmd: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    cmd_tick: int = -(10**9)
    commanded: bool = False  # a command arrived since the last step: a reply is due
    torque_Nm: float = 0.0


class Emulator:
    """The robot's side of the buses; ``start()`` runs it in a thread, ``close()`` stops it."""

    def __init__(
        self,
        cfg: AppConfig,
        sim: SimBackend,
        buses: list[BusSpec],
        devices: list[Device],
        node_frames: list[NodeFrame],
        *,
        lockstep: bool,
        faults: list[CanFault] | None = None,
    ) -> None:
        self.cfg, self.sim = cfg, sim
        self.dt = sim.dt_s
        self.faults = list(faults or [])
        self.lockstep = lockstep
        self.bus: dict[int, can.BusABC] = {
            b.index: can.Bus(interface="virtual", channel=b.channel, receive_own_messages=False)
            for b in buses
        }
        self.devices = devices
        self.drives = {(d.bus, d.can_id): _Drive(d) for d in devices if d.kind != "node"}
        self.node = next(d for d in devices if d.kind == "node")
        self.node_frames = node_frames
        self.db = sensor_node_db()
        self._msg = {f.name: self.db.get_message_by_name(f.name) for f in node_frames}
        self.K = np.asarray(cfg.sea.stiffness_Nm_rad)
        self.tau_max = np.asarray(cfg.robot.tau_max_Nm)
        self.timeout_ticks = max(1, round(cfg.can.drive_timeout_s / self.dt))
        self.temp_C = 35.0
        self.tick = 0
        self.step_done = threading.Semaphore(0)
        self.error: BaseException | None = None
        self.injected: list[tuple[float, str, str]] = []  # (t, kind, device) at each fault's first effect
        self._seen: set[int] = set()
        self._held: deque[tuple[int, int, can.Message]] = deque()  # (send at tick, bus, msg)
        self._bus_off: set[int] = set()
        self._frozen: dict[str, bytes] = {}
        self._node_count = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._u = np.zeros(5)
        self._cmd = Command(self._u, DriveMode.TORQUE)
        sim.enable()  # the drives gate torque themselves (motor mode)

    # ------------------------------------------------------------------ thread
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="exoapp-can-emulator", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for b in self.bus.values():
            b.shutdown()
        self.sim.close()

    def _run(self) -> None:
        node_bus = self.bus[self.node.bus]
        try:
            while not self._stop.is_set():
                msg = node_bus.recv(timeout=0.05)
                if msg is None:
                    continue
                if msg.arbitration_id == SYNC_ID and not msg.is_error_frame:
                    for idx, b in self.bus.items():  # every command sent before this SYNC is queued
                        if idx == self.node.bus:
                            continue
                        while (m := b.recv(timeout=0)) is not None:
                            self._on_frame(idx, m)
                    self._period()
                    self.step_done.release()
                else:
                    self._on_frame(self.node.bus, msg)
        except BaseException as e:  # kept for the host, which turns it into a fault
            self.error = e
            self.step_done.release()  # a waiting lock-step host wakes up and sees the error

    # ------------------------------------------------------------------ frames
    def _on_frame(self, bus: int, m: can.Message) -> None:
        drv = self.drives.get((bus, m.arbitration_id))
        if drv is None or m.is_error_frame or len(m.data) != 8:
            return
        data = bytes(m.data)
        if data == ENTER_MOTOR_MODE:
            drv.motor_mode = True
        elif data == EXIT_MOTOR_MODE:
            drv.motor_mode = False
        elif data == SET_ZERO:
            drv.zero_rad = self._position(drv.dev)
        else:
            drv.cmd = unpack_command(drv.dev.ranges, data)
            drv.cmd_tick = self.tick
            drv.commanded = True

    def _position(self, d: Device) -> float:
        j = d.joint - 1
        return float(self.sim.q[j] if d.kind == "module" else self.sim.sea.theta[j - 2])

    def _velocity(self, d: Device) -> float:
        j = d.joint - 1
        return float(self.sim.qd[j] if d.kind == "module" else self.sim.sea.thetad[j - 2])

    def _fault(self, kind: str, device: str, t: float) -> CanFault | None:
        for k, f in enumerate(self.faults):
            if f.kind == kind and f.device == device and f.active(t):
                if k not in self._seen:
                    self._seen.add(k)
                    self.injected.append((t, kind, device))
                return f
        return None

    # ------------------------------------------------------------------ one period
    def _period(self) -> None:
        t = self.tick * self.dt
        if self._fault("crash", self.node.key, t) is not None:
            raise RuntimeError("injected emulator failure")
        u = self._u
        u[:] = 0.0
        for drv in self.drives.values():
            d = drv.dev
            fresh = self.tick - drv.cmd_tick <= self.timeout_ticks
            if not (drv.motor_mode and fresh):
                drv.torque_Nm = 0.0
                continue
            p_des, v_des, kp, kd, t_ff = drv.cmd
            p = self._position(d) - drv.zero_rad
            tau = kp * (p_des - p) + kd * (v_des - self._velocity(d)) + t_ff
            lim = min(d.ranges.t_max_Nm, float(self.tau_max[d.joint - 1]))
            drv.torque_Nm = max(-lim, min(lim, tau))
            u[d.joint - 1] = drv.torque_Nm
        self.sim.write(self._cmd)
        self.tick += 1
        s = self.sim.read()
        t = self.tick * self.dt  # the state the period reached
        out: list[tuple[int, can.Message]] = []
        for drv in self.drives.values():
            if not drv.commanded:
                continue
            drv.commanded = False
            d = drv.dev
            j = d.joint - 1
            p = (s.q[j] if d.kind == "module" else s.theta[j - 2]) - drv.zero_rad
            v = s.qd[j] if d.kind == "module" else s.thetad[j - 2]
            err = self._fault("error_code", d.key, t)
            hot = self._fault("overtemp", d.key, t)
            data = pack_reply(
                d.ranges,
                d.can_id,
                float(p),
                float(v),
                drv.torque_Nm,
                hot.value if hot else self.temp_C,
                int(err.value) if err else 0,
            )
            out.append((d.bus, can.Message(arbitration_id=d.can_id, data=data, is_extended_id=False)))
        out += self._node_frames(s, t)
        self._send_all(out, t)

    def _node_frames(self, s: Any, t: float) -> list[tuple[int, can.Message]]:
        node = self.node
        out = []
        values = {
            "SN_LINK_Q": {f"q_{i}": float(s.q[i - 1]) for i in (3, 4, 5)},
            "SN_LINK_QD": {f"qd_{i}": float(s.qd[i - 1]) for i in (3, 4, 5)},
            "SN_TAU_E": {f"tau_e_{i}": float(s.tau_e[i - 1]) for i in range(1, 6)},
            "SN_SPRING": {f"defl_{i}": float(s.tau_s[i - 3] / self.K[i - 3]) for i in (3, 4, 5)},
            "SN_TAU_J": {f"tau_j_{i}": float(s.tau_j[i - 3]) for i in (3, 4, 5)},
        }
        frozen = self._fault("freeze", node.key, t) is not None
        # The node samples on every SYNC it is due for; its counter counts its own samples.
        k = self.tick - 1
        counter = self._node_count
        self._node_count += 1
        for f in self.node_frames:
            if k > 0 and (k - node.phase) % f.every:  # tick 0: the host's first exchange, all frames
                continue
            m = self._msg[f.name]
            sig = values[f.name]
            full = {}
            for sg in m.signals:  # clip into the signal's range: the node saturates, it does not wrap
                if sg.name in sig:
                    full[sg.name] = min(max(sig[sg.name], sg.minimum), sg.maximum)
            full["counter"] = counter % (16 if f.name == "SN_TAU_E" else 256)
            if "status" in {sg.name for sg in m.signals}:
                full["status"] = 0
            data = m.encode(full)
            if frozen:  # a frozen node repeats its last frame, counter and all
                data = self._frozen.setdefault(f.name, data)
            else:
                self._frozen[f.name] = data
            out.append((node.bus, can.Message(arbitration_id=f.frame_id, data=data, is_extended_id=False)))
        return out

    def _send_all(self, out: list[tuple[int, can.Message]], t: float) -> None:
        for bus, msg in out:
            key = self._key_of(bus, msg.arbitration_id)
            if bus in self._bus_off:
                continue
            if self._fault("bus_off", key, t) is not None:
                self._bus_off.add(bus)
                err = can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8))
                self.bus[bus].send(err)
                continue
            if self._fault("drop", key, t) is not None:
                continue
            if (f := self._fault("delay", key, t)) is not None:
                self._held.append((self.tick + max(1, int(f.value)), bus, msg))
                continue
            if self._fault("corrupt", key, t) is not None:
                data = bytearray(msg.data)
                data[1] ^= 0x5A  # position high byte: a jump of tens of degrees
                data[2] ^= 0xA5
                msg.data = data
            self.bus[bus].send(msg)
        while self._held and self._held[0][0] <= self.tick:
            _, bus, msg = self._held.popleft()
            if bus not in self._bus_off:
                self.bus[bus].send(msg)

    def _key_of(self, bus: int, arb: int) -> str:
        drv = self.drives.get((bus, arb))
        return drv.dev.key if drv is not None else self.node.key
