"""The CAN backend: the robot's drives and sensor node behind the Backend interface (python-can).

The torque path is the paper's SEA (eqs. 1-4): the controller's output u is the same as in direct
simulation, joint torque for the joint modules of joints 1-2 and *motor* torque for the AK80-64s of
joints 3-5. Each becomes the MIT-mode torque feed-forward with Kp = Kd = 0 and p = v = 0, so the
drive applies τ = t_ff and nothing else: the impedance law and the SEA's fast term (eq. 4) stay in
the host, where they are identical on every backend, tested in simulation, and see the link-side
sensors that the drive does not have. While stopping (``DriveMode.DAMPING``) the drives get
Kd = ``can.damping_Nms_rad`` and t_ff = 0: their own velocity damping, which needs no host sensor.

One tick (:meth:`CanBackend.write`, then the next :meth:`CanBackend.read`)::

    write: one MIT command to every device due this tick (rate_hz may be lower than the loop's),
           then SYNC on the sensor node's bus; log every frame
    read:  take every frame that arrived; count a missed reply for each device whose reply is
           missing; decode (MIT replies by :mod:`.protocol`, node frames by cantools from the DBC);
           update the preallocated Sensors in place with each value's age

Faults (each a string in ``Sensors.faults``, latched; the safety layer stops safely on any):
``can.miss_limit`` consecutive missed replies of one device; a drive's error code; a temperature
above ``can.temp_max_C``; bus-off (an error frame of that class, or a send that fails); an
implausible value (a reply on its range's edge, a wrong id or length, a position that jumps more
than ``can.jump_rad`` in a tick, a node value at its DBC limit or a non-zero node status); a frozen
node (a repeated counter counts as a missed frame); the emulator's or the log writer's thread
failing. Ages: a value measured during the last period has age 0; each period without a fresh
value adds one period (one tick's resolution; nothing is held without its age growing).

Reading is by polling ``bus.recv(timeout=0)`` in the control thread, not a python-can Notifier:
in a Notifier an exception raised in a listener either ends the receive thread (kept in
``Notifier.exception``, nobody told) or, when the listener implements ``on_error``, is logged at
debug level and dropped (python-can issue #1912); the control task would then read silence.
Here a receive error raises in the tick and becomes a fault. The background threads (traffic log
writer, emulator) keep their exception and the next read() reports it as a fault.
"""

from __future__ import annotations

import collections
import contextlib
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import Any

import can
import numpy as np

from exoapp.backends.base import Command, DriveMode, Sensors
from exoapp.backends.can.emulator import CAN_ERR_BUSOFF, Emulator
from exoapp.backends.can.layout import SYNC_ID, BusSpec, Device, NodeFrame, bus_loads, resolve, sensor_node_db
from exoapp.backends.can.load import check_load
from exoapp.backends.can.protocol import (
    ENTER_MOTOR_MODE,
    ERROR_CODES,
    EXIT_MOTOR_MODE,
    SET_ZERO,
    Reply,
    pack_command,
    unpack_reply,
)
from exoapp.config import AppConfig
from exoapp.errors import BackendError


class TrafficLog:
    """Every frame, sent and received, into a python-can log file (.blf or .asc) by a writer
    thread: the tick only appends to a deque. Frames before :meth:`open` are kept and written
    first, so the session's log starts with the commissioning frames."""

    def __init__(self) -> None:
        self.q: collections.deque[can.Message] = collections.deque()
        self.path: Path | None = None
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames = 0

    def add(self, msg: can.Message) -> None:
        self.q.append(msg)

    def open(self, path: Path) -> None:
        self.path = Path(path)
        self._thread = threading.Thread(target=self._run, name="exoapp-can-log", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        assert self.path is not None
        try:
            writer = can.Logger(str(self.path))
            try:
                while True:
                    stopping = self._stop.is_set()
                    while self.q:
                        writer.on_message_received(self.q.popleft())
                        self.frames += 1
                    if stopping:
                        break
                    self._stop.wait(0.05)
            finally:
                writer.stop()
        except BaseException as e:  # reported as a backend fault by the next read()
            self.error = e

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30.0)
            self._thread = None


class CanBackend:
    """The exoskeleton on CAN buses (hardware, or the emulator on the virtual interface)."""

    name = "can"

    def __init__(
        self,
        cfg: AppConfig,
        *,
        emulator_factory: Callable[[list[BusSpec], list[Device], list[NodeFrame]], Emulator] | None = None,
        lockstep: bool = False,
        require_all: bool = True,
    ) -> None:
        self.cfg = cfg
        c = cfg.can
        self.dt_s = 1.0 / cfg.loop.rate_hz
        self.buses_spec, self.devices, self.node_frames = resolve(cfg)
        self.loads = bus_loads(cfg)
        check_load(self.loads, c.load_limit)
        self.lockstep = lockstep
        if lockstep and emulator_factory is None:
            raise BackendError(
                "--fast (lock-step) needs the emulator", hint="use --realtime on hardware, or add --emulate"
            )
        self.actuators = [d for d in self.devices if d.kind != "node"]
        self.node = next(d for d in self.devices if d.kind == "node")
        self.db = sensor_node_db()
        self.log = TrafficLog()
        self.sensors = Sensors()
        self.enabled = False
        self.estopped = False
        self.tick = 0
        self.faults: list[str] = []
        self._fault_set: set[str] = set()
        self.K = np.asarray(cfg.sea.stiffness_Nm_rad)
        self.misses = {d.key: 0 for d in self.devices}
        self.missed_total = {d.key: 0 for d in self.devices}
        self.rtt: dict[str, list[float]] = {d.key: [] for d in self.devices}  # wall s, command -> reply
        self.temps = {d.key: math.nan for d in self.actuators}
        self.errors = {d.key: 0 for d in self.actuators}
        self._sent_at: dict[str, float] = {}
        self._expect: dict[str, bool] = {d.key: False for d in self.devices}
        self._expect_node: set[int] = set()
        self._got: set[str] = set()
        self._got_node: set[int] = set()
        self._last_tick = {d.key: 0 for d in self.devices}  # tick of each device's latest value
        self._last_node = {f.frame_id: 0 for f in self.node_frames}
        self._counter = {f.frame_id: -1 for f in self.node_frames}
        self._prev_pos = {d.key: math.nan for d in self.actuators}
        self._reply = Reply()
        self._by_id = {(d.bus, d.can_id): d for d in self.actuators}
        self._node_ids = {f.frame_id: f for f in self.node_frames}
        self._t_write = 0.0
        self._emulator_lost = False
        self.emulator: Emulator | None = None
        self.bus: dict[int, can.BusABC] = {}
        try:
            for b in self.buses_spec:
                self.bus[b.index] = self._open_bus(b)
            if emulator_factory is not None:
                self.emulator = emulator_factory(self.buses_spec, self.devices, self.node_frames)
                self.emulator.start()
            self._prime(require_all)
        except BaseException:
            self._shutdown()
            raise

    # ------------------------------------------------------------------ setup
    @staticmethod
    def _open_bus(b: BusSpec) -> can.BusABC:
        kwargs: dict[str, Any] = {"interface": b.interface, "channel": b.channel}
        if b.interface != "virtual":
            kwargs["bitrate"] = b.bitrate
        try:
            return can.Bus(**kwargs)
        except (can.CanError, OSError, ValueError, ImportError, NotImplementedError) as e:
            raise BackendError(
                f"cannot open {b.label}: {e}",
                hint="check the adapter is plugged in and the interface is up (docs/can.md, Commissioning)",
            ) from None

    def _prime(self, require_all: bool) -> None:
        """One exchange with zero torque (drives not yet in motor mode), so the first read() has
        values; a device that does not answer is named now, before anything is enabled."""
        self._send_commands(None, all_devices=True)
        self._finish_tick()
        if not self.lockstep:
            time.sleep(max(d.deadline_s for d in self.devices) + 0.05)
        self.read()
        silent = [d.name for d in self.devices if self._last_tick[d.key] < self.tick]
        if silent and require_all:
            raise BackendError(
                f"no answer from {', '.join(silent)}",
                hint="check power (24 V), CAN wiring, termination and the device ids (exoapp can check)",
            )
        self.faults.clear()
        self._fault_set.clear()

    def attach_session(self, session_dir: Path) -> None:
        """Write the traffic log beside the session's recording (called once the folder exists)."""
        self.log.open(Path(session_dir) / f"can.{self.cfg.can.log_format}")

    def devices_report(self) -> list[dict[str, Any]]:
        """What each device last said (for ``exoapp can check``)."""
        out = []
        for d in self.devices:
            row: dict[str, Any] = {
                "device": d.name,
                "bus": d.bus,
                "id": d.can_id,
                "rate_hz": 1 / (d.every * self.dt_s),
            }
            if d.kind != "node":
                row |= {"temperature_C": self.temps[d.key], "error": ERROR_CODES.get(self.errors[d.key], "?")}
            row["answered"] = self._last_tick[d.key] == self.tick
            out.append(row)
        return out

    # ------------------------------------------------------------------ Backend
    def enable(self) -> None:
        if self.estopped:
            raise BackendError("emergency stop is latched", hint="reopen the backend to clear it")
        for d in self.actuators:
            self._send(d.bus, d.can_id, ENTER_MOTOR_MODE)
        self.enabled = True

    def disable(self) -> None:
        if not self.bus:
            return
        for d in self.actuators:
            self._send(d.bus, d.can_id, EXIT_MOTOR_MODE, quiet=True)
        self.enabled = False

    def estop(self) -> None:
        self.estopped = True
        self.disable()

    def zero(self, key: str) -> None:
        """Set the drive's current position as its zero (commissioning only, drives disabled)."""
        if self.enabled:
            raise BackendError("zeroing with the motors enabled", hint="disable the drives first")
        d = next(d for d in self.actuators if d.key == key)
        self._send(d.bus, d.can_id, SET_ZERO)
        self._prev_pos[d.key] = math.nan  # the next reply's position jumps to 0 by design

    def write(self, cmd: Command) -> None:
        self._send_commands(cmd)
        self._finish_tick()

    def _send_commands(self, cmd: Command | None, all_devices: bool = False) -> None:
        k = self.tick
        now = time.perf_counter()
        self._t_write = now
        active = cmd is not None and self.enabled and not self.estopped
        mode = cmd.mode if cmd is not None else DriveMode.OFF
        for d in self.actuators:
            if not (all_devices or d.due(k)):
                self._expect[d.key] = False
                continue
            r = d.ranges
            if active and mode == DriveMode.TORQUE:
                assert cmd is not None
                u = float(cmd.u[d.joint - 1])
                if not math.isfinite(u):
                    u, kd = 0.0, self.cfg.can.damping_Nms_rad
                else:
                    kd = 0.0
                data = pack_command(r, 0.0, 0.0, 0.0, kd, u, nearest=True)
            elif active and mode == DriveMode.DAMPING:
                data = pack_command(r, 0.0, 0.0, 0.0, self.cfg.can.damping_Nms_rad, 0.0, nearest=True)
            else:
                data = pack_command(r, 0.0, 0.0, 0.0, 0.0, 0.0, nearest=True)
            self._send(d.bus, d.can_id, data)
            self._expect[d.key] = True
            self._sent_at[d.key] = now
        self._expect[self.node.key] = False
        self._expect_node.clear()
        for f in self.node_frames:
            if all_devices or (k - self.node.phase) % f.every == 0:
                self._expect_node.add(f.frame_id)
                self._expect[self.node.key] = True
        self._sent_at[self.node.key] = now
        self._send(self.node.bus, SYNC_ID, b"")

    def _finish_tick(self) -> None:
        self.tick += 1
        em = self.emulator
        waiting = self.lockstep and em is not None and em.error is None and not self._emulator_lost
        if waiting and em is not None and not em.step_done.acquire(timeout=self.cfg.can.lockstep_timeout_s):
            self._emulator_lost = True  # no more waiting: every later reply counts as missed
            self._fault(f"the emulator did not answer within {self.cfg.can.lockstep_timeout_s:g} s")

    def _send(self, bus: int, arb: int, data: bytes, quiet: bool = False) -> None:
        msg = can.Message(arbitration_id=arb, data=data, is_extended_id=False, channel=bus, is_rx=False)
        msg.timestamp = time.time()
        try:
            self.bus[bus].send(msg)
        except (can.CanError, OSError) as e:
            if not quiet:
                self._fault(f"bus{bus}: send failed ({e}): bus-off or disconnected")
            return
        self.log.add(msg)

    def _fault(self, why: str) -> None:
        if why not in self._fault_set:
            self._fault_set.add(why)
            self.faults.append(why)
            self.sensors.faults = list(self.faults)

    def read(self) -> Sensors:
        """Take the frames of the last period, check them, and update the snapshot in place."""
        if not self.lockstep and any(self._expect.values()):
            self._wait_replies()
        self._got.clear()
        self._got_node.clear()
        for idx, b in self.bus.items():
            while True:
                try:
                    m = b.recv(timeout=0)
                except (can.CanError, OSError) as e:
                    self._fault(f"bus{idx}: receive failed ({e})")
                    break
                if m is None:
                    break
                m.channel = idx
                self.log.add(m)
                self._dispatch(idx, m)
        self._account()
        if self.emulator is not None and self.emulator.error is not None:
            err = self.emulator.error
            self._fault(f"the CAN emulator failed: {type(err).__name__}: {err}")
        if self.log.error is not None:
            self._fault(f"the CAN traffic log failed: {type(self.log.error).__name__}: {self.log.error}")
        s = self.sensors
        s.t_s = self.tick * self.dt_s
        dt, k = self.dt_s, self.tick
        lt = self._last_tick
        ln = self._last_node
        node_q = max(k - ln[0x110], k - ln[0x111], k - ln[0x113], k - ln[0x114]) * dt
        for j in range(5):
            key = f"joint{j + 1}"
            if j < 2:
                s.age_q_s[j] = (k - lt[key]) * dt
            else:
                s.age_q_s[j] = node_q
                s.age_theta_s[j - 2] = (k - lt[key]) * dt
        s.age_tau_e_s[:] = (k - ln[0x112]) * dt
        if self.emulator is not None:  # the healthy-side stream is not on CAN: the world's mocap
            es = self.emulator.sim.sensors
            s.q_h[:] = es.q_h
            s.age_q_h_s = es.age_q_h_s
        return s

    def _wait_replies(self) -> None:
        """Realtime: a reply is due ``reply_deadline_s`` after its command; wait at most that long."""
        remaining = self._t_write + max(d.deadline_s for d in self.devices) - time.perf_counter()
        if remaining > 0:  # normally already past: read() comes a period after write()
            time.sleep(remaining)

    def _dispatch(self, idx: int, m: can.Message) -> None:
        if m.is_error_frame:
            if m.arbitration_id & CAN_ERR_BUSOFF:
                self._fault(f"bus{idx}: bus-off (error frame); every device on it is lost")
            return
        arb = m.arbitration_id
        d = self._by_id.get((idx, arb))
        if d is not None:
            self._on_reply(d, bytes(m.data))
            return
        f = self._node_ids.get(arb)
        if f is not None and idx == self.node.bus:
            self._on_node(f, bytes(m.data))

    def _on_reply(self, d: Device, data: bytes) -> None:
        r = self._reply
        if len(data) != 8:
            self._fault(f"{d.name}: reply of {len(data)} bytes (implausible)")
            return
        unpack_reply(d.ranges, data, r)
        if r.motor_id != d.can_id:
            self._fault(f"{d.name}: reply names motor {r.motor_id} (implausible)")
            return
        if r.error:
            self._fault(f"{d.name}: drive error {r.error} ({ERROR_CODES.get(r.error, 'unknown code')})")
        self.errors[d.key] = r.error
        self.temps[d.key] = r.temp_C
        if r.temp_C > self.cfg.can.temp_max_C:
            self._fault(f"{d.name}: over the {self.cfg.can.temp_max_C:.0f} °C limit (can.temp_max_C)")
        if r.at_edge:
            self._fault(f"{d.name}: reply at its position or velocity range limit (implausible)")
            return
        prev = self._prev_pos[d.key]
        if not math.isnan(prev) and abs(r.p_rad - prev) > self.cfg.can.jump_rad * d.every:
            self._fault(f"{d.name}: position jumped more than can.jump_rad in one tick (implausible)")
            return
        self._prev_pos[d.key] = r.p_rad
        j = d.joint - 1
        s = self.sensors
        if d.kind == "module":
            s.q[j], s.qd[j] = r.p_rad, r.v_rad_s
        else:
            s.theta[j - 2], s.thetad[j - 2] = r.p_rad, r.v_rad_s
        self._last_tick[d.key] = self.tick
        self._got.add(d.key)
        if d.key in self._sent_at:
            self.rtt[d.key].append(time.perf_counter() - self._sent_at[d.key])

    def _on_node(self, f: NodeFrame, data: bytes) -> None:
        try:
            v = self.db.decode_message(f.frame_id, data, decode_choices=False)
        except Exception as e:  # cantools raises several types for a malformed frame
            self._fault(f"sensor node: {f.name} undecodable ({type(e).__name__}: {e})")
            return
        counter = int(v["counter"])
        if counter == self._counter[f.frame_id]:
            return  # a frozen node: not a fresh value (its age grows, and it counts as missed)
        self._counter[f.frame_id] = counter
        if int(v.get("status", 0)):
            self._fault(f"sensor node: {f.name} status {int(v['status'])}")
        msg = self.db.get_message_by_frame_id(f.frame_id)
        for sg in msg.signals:
            if sg.name in {"counter", "status"}:
                continue
            x = float(v[sg.name])
            if x <= sg.minimum or x >= sg.maximum:
                self._fault(f"sensor node: {sg.name} at its DBC range limit (implausible)")
                return
        s = self.sensors
        if f.name == "SN_LINK_Q":
            s.q[2], s.q[3], s.q[4] = v["q_3"], v["q_4"], v["q_5"]
        elif f.name == "SN_LINK_QD":
            s.qd[2], s.qd[3], s.qd[4] = v["qd_3"], v["qd_4"], v["qd_5"]
        elif f.name == "SN_TAU_E":
            for i in range(5):
                s.tau_e[i] = v[f"tau_e_{i + 1}"]
        elif f.name == "SN_SPRING":
            for i in range(3):
                s.tau_s[i] = self.K[i] * v[f"defl_{i + 3}"]
        elif f.name == "SN_TAU_J":
            for i in range(3):
                s.tau_j[i] = v[f"tau_j_{i + 3}"]
        self._last_node[f.frame_id] = self.tick
        self._got_node.add(f.frame_id)

    def _account(self) -> None:
        """Missed replies: counted per device; ``can.miss_limit`` in a row is a fault."""
        n = self.cfg.can.miss_limit
        for d in self.devices:
            if not self._expect[d.key]:
                continue
            ok = (d.key in self._got) if d.kind != "node" else self._expect_node <= self._got_node
            if ok:
                self.misses[d.key] = 0
                if d.kind == "node":
                    self._last_tick[d.key] = self.tick
                    if d.key in self._sent_at:
                        self.rtt[d.key].append(time.perf_counter() - self._sent_at[d.key])
                continue
            self.misses[d.key] += 1
            self.missed_total[d.key] += 1
            if self.misses[d.key] >= n:
                self._fault(f"{d.name}: {n} consecutive replies missed (can.miss_limit)")
        for k in self._expect:
            self._expect[k] = False

    def truth(self) -> dict[str, Any] | None:
        return self.emulator.sim.truth() if self.emulator is not None else None

    def stats(self) -> dict[str, Any]:
        """Missed replies per device and the round-trip time command -> reply (p50/p99, wall s)."""
        out: dict[str, Any] = {"missed": dict(self.missed_total), "round_trip_s": {}}
        for k, v in self.rtt.items():
            if v:
                a = np.asarray(v)
                out["round_trip_s"][k] = {
                    "p50": float(np.percentile(a, 50)),
                    "p99": float(np.percentile(a, 99)),
                }
        out["bus_load"] = [{"bus": b.bus, "nominal": b.nominal, "worst": b.worst} for b in self.loads]
        out["faults"] = list(self.faults)
        out["log_frames"] = self.log.frames
        return out

    def close(self) -> None:
        if not self.bus:
            return
        with contextlib.suppress(can.CanError, OSError):
            self.disable()
        path = self.log.path
        self._shutdown()
        if path is not None:  # beside the log: missed replies, round trips, bus load, faults
            import json

            from exoapp.sessions.atomic import atomic_write_bytes

            atomic_write_bytes(path.with_name("can.json"), json.dumps(self.stats(), indent=2).encode())

    def _shutdown(self) -> None:
        self.log.close()
        if self.emulator is not None:
            self.emulator.close()
            self.emulator = None
        for b in self.bus.values():
            b.shutdown()
        self.bus = {}

    def __enter__(self) -> CanBackend:
        return self

    def __exit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def open_can_backend(
    cfg: AppConfig,
    *,
    emulate: bool,
    lockstep: bool,
    world: Any = None,
    q0: Any = None,
    seed: int = 0,
    faults: list[Any] | None = None,
    require_all: bool = True,
) -> CanBackend:
    """The CAN backend, with the PyBullet-backed emulator on the virtual interface if ``emulate``."""
    factory = None
    if emulate:
        bad = [f"bus{i}" for i in range(3) if getattr(cfg.can, f"bus{i}").interface != "virtual"]
        used = {d.bus for d in resolve(cfg)[1]}
        if any(int(b[3:]) in used for b in bad):
            raise BackendError(
                "--emulate runs on the virtual interface only",
                hint="use --can-interface virtual with --emulate",
            )

        def factory(buses: list[BusSpec], devices: list[Device], frames: list[NodeFrame]) -> Emulator:
            from exoapp.backends.sim.backend import SimBackend

            sim = SimBackend(cfg, world=world, q0=q0, seed=seed)
            try:
                return Emulator(cfg, sim, buses, devices, frames, lockstep=lockstep, faults=faults)
            except BaseException:
                sim.close()
                raise

    return CanBackend(cfg, emulator_factory=factory, lockstep=lockstep, require_all=require_all)
