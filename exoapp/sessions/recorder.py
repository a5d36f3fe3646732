"""The session recorder: one folder per run, written so that a killed run keeps what it had flushed.

A session folder ``<root>/<YYYYmmdd-HHMMSS>-<mode>[-N]/`` holds (format: docs/sessions.md)::

    meta.json          who/what/when, written at create (lets a killed session still be listed)
    config.toml        the resolved config            scenario.toml   the scenario (may be empty)
    robot.urdf         the URDF the session ran with
    signals.parquet/   a Parquet *dataset directory*: part-000000.parquet, part-000001.parquet, ...
    recording.rrd      Rerun 0.41 recording (robot model, joint animation, every signal, events)
    events.jsonl       one JSON object per event, fsynced per event
    summary.json       written atomically at close; its absence marks a session still running
                       (meta.json's writer process runs) or one whose writer died: incomplete

API::

    with SessionWriter.create(root, "transparent", urdf_text=urdf, config=to_dict(cfg),
                              scenario=None,
                              meta={"backend": "sim", "seed": 7}, q_limits_rad=(q_min, q_max)) as s:
        s.write_batch(ring.drain())                      # recorder thread, every flush period
        s.log_event(t, tick, "safety.clamp", "joint 3 torque clamped", joint=3)
        summary = s.close({"dropped": ring.dropped})     # summary.json; __exit__ closes otherwise

Why it is built this way:

* A Parquet *file* has its footer only at close, so a SIGKILLed writer would leave nothing readable.
  Every ``write_batch`` therefore writes one small complete Parquet file (a "part"), atomically
  (temporary file in the same folder, fsync, ``os.replace``). A killed run loses at most the rows
  since the last ``write_batch`` (the runtime flushes every 0.5 s by default,
  ``recorder.flush_period_s``). ``pyarrow.parquet.read_table(".../signals.parquet")`` reads the
  folder (it skips the ``.part-*.tmp`` leftovers of a kill, as they start with a dot); use
  :func:`exoapp.sessions.readers.read_signals`, which also sorts by tick.
* Rerun gets every signal as columns with ``send_record_batch``, the multi-entity form of
  ``send_columns``: the same chunks (one per entity, component ``Scalars:scalars``, descriptors
  taken from ``rr.Scalars.columns``), but one call per signal group (14 calls) instead of one per
  entity (65). The cost is per entity, hardly per row: warm, ~2.5 ms instead of ~7.5 ms a batch,
  and each call holds the GIL (Rust converts the batch) for ~0.2 ms, not ~3 ms as one call for all
  65 would. Never ``rr.log`` per tick.
* The 3D animation is decimated to :data:`ANIMATION_RATE_HZ`; joint transforms are computed in
  numpy (``q_origin ⊗ axis-angle(q)``, as ``UrdfJoint.compute_transform`` does, but unclamped and
  vectorised) and sent the same way, one call per joint.
* The stream is flushed after every batch, so a killed run leaves a ``.rrd`` readable up to the
  last flush, without footer and possibly with a torn last message: :mod:`exoapp.sessions.readers`
  reads such a file up to its last complete message.
* The footer a clean close writes costs memory for the whole session: rerun keeps every chunk's
  metadata until then (:data:`RRD_WRITE_FOOTER`), so the recorder grows with the number of batches
  written. Everything else the writer keeps is bounded.
* The summary is accumulated batch by batch (:class:`~exoapp.sessions.summary.SummaryAccumulator`),
  never by re-reading the Parquet at close.

Threads: one thread drives the writer (the runtime's recorder thread); a lock makes ``log_event``
from another thread safe. Every call does file I/O (``log_event`` fsyncs), so none of them belongs
on the 1 kHz tick: queue events there and log them from the recorder thread.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import math
import os
import re
import threading
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import NDArray
from rerun.urdf import UrdfJoint, UrdfTree

from exoapp.config import dump_toml
from exoapp.errors import SessionError
from exoapp.robot.urdf import ACTIVE_JOINTS
from exoapp.runtime.signals import BOOL_COLUMNS, COLUMNS, GROUPS, INT_COLUMNS, N_COLUMNS, SLICES
from exoapp.sessions.atomic import atomic_write_bytes
from exoapp.sessions.summary import SummaryAccumulator
from exoapp.sessions.writer import identity as writer_identity

log = logging.getLogger(__name__)

F64 = NDArray[np.float64]

FORMAT_VERSION = 1
APP_ID = "exoapp"
META_FILE = "meta.json"
CONFIG_FILE = "config.toml"
SCENARIO_FILE = "scenario.toml"
URDF_FILE = "robot.urdf"
SIGNALS_DIR = "signals.parquet"
PART_PREFIX = "part-"
PART_SUFFIX = ".parquet"
RRD_FILE = "recording.rrd"
EVENTS_FILE = "events.jsonl"
SUMMARY_FILE = "summary.json"

ANIMATION_RATE_HZ = 40.0  # Hz, rate of the 3D joint animation in the .rrd (signals keep every tick)
RRD_FLUSH_TIMEOUT_S = 10.0  # s, longest wait for the .rrd to reach the disk before giving up
# The .rrd footer (chunk manifest) makes a closed file randomly accessible (RrdReader.store()), but
# to write it rerun's file sink keeps every chunk's metadata in memory until close: ~2 kB a chunk,
# ~70 chunks a batch (one per entity), measured +17 MB per wall-clock minute in the recorder at 2
# batches a second. False keeps the recorder flat (measured 0.03 MB/min); readers then scan the file
# (as for a killed session) and `rerun rrd optimize` can add the footer afterwards.
RRD_WRITE_FOOTER = False
PARQUET_COMPRESSION = "snappy"  # readable everywhere; ~1 ms a 500-row part (zstd: twice that)
ROBOT_ENTITY = "/robot"  # the URDF model, its static and animated joint transforms live below
EVENTS_ENTITY = "/events"

_MODE_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")

# Scalar columns that are not per joint: their entity paths in the .rrd.
_SCALAR_ENTITIES = {
    "anomaly_score": "/anomaly/score",
    "w": "/anomaly/w",
    "label_anomaly": "/anomaly/label",
    "late_s": "/loop/late_s",
    "tick_s": "/loop/tick_s",
    "ctrl_s": "/loop/ctrl_s",
    "overrun": "/loop/overrun",
    "safety_state": "/safety/state",
    "safety_flags": "/safety/flags",
}


def _entities() -> dict[str, str]:
    out: dict[str, str] = {}
    for group, width, first in GROUPS:
        if group in ("t", "tick"):
            continue  # they are the timelines "time" and "tick"
        if width == 1:
            out[group] = _SCALAR_ENTITIES.get(group, f"/signals/{group}")
        else:
            for i in range(width):
                out[f"{group}_{first + i}"] = f"/joints/j{first + i}/{group}"
    return out


ENTITIES: dict[str, str] = _entities()
"""Column of ``signals.parquet`` -> entity path of its scalar series in ``recording.rrd``."""


def _arrow_type(name: str) -> pa.DataType:
    if name in BOOL_COLUMNS:
        return pa.bool_()
    if name in INT_COLUMNS:
        return pa.int64()
    return pa.float64()


SIGNALS_SCHEMA = pa.schema([pa.field(c, _arrow_type(c), nullable=False) for c in COLUMNS])
"""The schema of every part of ``signals.parquet``: the columns of ``exoapp.runtime.signals``."""


def part_name(index: int) -> str:
    return f"{PART_PREFIX}{index:06d}{PART_SUFFIX}"


def _jsonable(x: Any) -> Any:  # noqa: PLR0911 (one return per JSON kind)
    """Plain JSON values: numpy scalars/arrays become numbers/lists, NaN and inf become null."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return _jsonable(x.item())
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, Path):
        return str(x)
    if x is None or isinstance(x, (bool, int, str)):
        return x
    return str(x)


def _dump_json(obj: Any) -> bytes:
    return (json.dumps(_jsonable(obj), indent=2, allow_nan=False) + "\n").encode("utf-8")


# --- joint animation ---------------------------------------------------------------------------


def _quat_mul(a: F64, b: F64) -> F64:
    """Hamilton product of quaternions stored (x, y, z, w), broadcasting over leading axes."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        (
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ),
        axis=-1,
    )


def rpy_quat(rpy: tuple[float, float, float]) -> F64:
    """URDF ``rpy`` (fixed axes x, y, z: R = Rz(y) Ry(p) Rx(r)) as a quaternion (x, y, z, w)."""
    r, p, y = (0.5 * v for v in rpy)
    qx = np.array([math.sin(r), 0.0, 0.0, math.cos(r)])
    qy = np.array([0.0, math.sin(p), 0.0, math.cos(p)])
    qz = np.array([0.0, 0.0, math.sin(y), math.cos(y)])
    return _quat_mul(qz, _quat_mul(qy, qx))


class JointAnimation:
    """Per-row transform of one revolute URDF joint: child pose in the parent link's frame.

    URDF places the child at ``T_origin · Rot(axis, q)``, so the translation is the origin's and the
    rotation is ``q_origin ⊗ (axis·sin(q/2), cos(q/2))``: what ``UrdfJoint.compute_transform``
    gives, but for a whole column of q at once, and not clamped to the limits (a range-of-motion
    violation must be seen, not hidden).
    """

    def __init__(self, joint: UrdfJoint, column: str) -> None:
        if joint.joint_type not in ("revolute", "continuous"):
            raise SessionError(
                f"URDF joint {joint.name} is {joint.joint_type}, expected revolute",
                hint="joints 1-5 of this robot are revolute",
            )
        axis = np.asarray(joint.axis, dtype=np.float64)
        norm = float(np.linalg.norm(axis))
        if norm == 0.0:
            raise SessionError(f"URDF joint {joint.name} has a zero axis")
        self.name = joint.name
        self.column = column
        self.index = COLUMNS.index(column)  # row of the transposed batch
        self.entity = f"{ROBOT_ENTITY}/joint_transforms/{joint.name}"
        self.axis = axis / norm
        self.q_origin = rpy_quat(joint.origin_rpy)
        self.translation = np.asarray(joint.origin_xyz, dtype=np.float64)
        self.parent = joint.parent_link
        self.child = joint.child_link

    def quaternions(self, q: F64) -> F64:
        """(n, 4) quaternions (x, y, z, w) for joint angles ``q`` (n,) in rad."""
        half = 0.5 * np.asarray(q, dtype=np.float64)
        rot = np.empty((len(half), 4))
        rot[:, :3] = self.axis * np.sin(half)[:, None]
        rot[:, 3] = np.cos(half)
        return _quat_mul(self.q_origin, rot)


# --- the .rrd ----------------------------------------------------------------------------------


def _descriptors(columns: Any) -> dict[str, Any]:
    return {c.component_descriptor().component: c.component_descriptor() for c in columns}


# The component descriptors send_columns would attach, taken from rerun itself.
_SCALAR = _descriptors(rr.Scalars.columns(scalars=[0.0]))["Scalars:scalars"]
_TRANSFORM = _descriptors(
    rr.Transform3D.columns(
        translation=[[0.0, 0.0, 0.0]],
        quaternion=[[0.0, 0.0, 0.0, 1.0]],
        parent_frame=["a"],
        child_frame=["b"],
    )
)
_VEC3 = pa.list_(pa.field("item", pa.float32(), nullable=False), 3)
_QUAT = pa.list_(pa.field("item", pa.float32(), nullable=False), 4)
_INDEX_FIELDS = [pa.field("time", pa.duration("ns")), pa.field("tick", pa.int64())]


def _component_field(entity: str, descriptor: Any, type_: pa.DataType) -> pa.Field:
    """A record-batch column that ``send_record_batch`` turns into ``entity``'s component.

    The metadata is what ``send_columns`` attaches, so the chunks in the .rrd are the same; a plain
    (non-list) column holds one instance per row.
    """
    return pa.field(
        f"{entity}:{descriptor.component}",
        type_,
        metadata={
            "rerun:kind": "data",
            "rerun:entity_path": entity,
            "rerun:archetype": descriptor.archetype,
            "rerun:component": descriptor.component,
            "rerun:component_type": descriptor.component_type,
        },
    )


def _index_arrays(t: F64, tick: NDArray[np.int64]) -> list[pa.Array]:
    return [pa.array(np.round(t * 1e9).astype(np.int64), pa.duration("ns")), pa.array(tick)]


def default_blueprint(root_frame: str) -> rrb.Blueprint:
    """The robot in 3D, then per-joint time series, anomaly score and w, loop lateness, events."""

    def joint(i: int) -> rrb.Vertical:
        o = f"/joints/j{i}"
        return rrb.Vertical(
            rrb.TimeSeriesView(
                origin=o,
                name=f"j{i} position (rad)",
                contents=[f"{o}/q", f"{o}/q_d", f"{o}/q_r", f"{o}/q_h"],
            ),
            rrb.TimeSeriesView(
                origin=o,
                name=f"j{i} torque (N·m)",
                contents=[f"{o}/u", f"{o}/tau_e", f"{o}/tau_s", f"{o}/tau_j"],
            ),
            name=f"joint {i}",
        )

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(
                    origin=ROBOT_ENTITY,
                    name="robot",
                    spatial_information=rrb.SpatialInformation(
                        target_frame=root_frame, axes=rr.ViewCoordinates.RIGHT_HAND_Z_UP
                    ),
                ),
                rrb.TextLogView(origin=EVENTS_ENTITY, name="events"),
                row_shares=[3, 1],
            ),
            rrb.Vertical(
                rrb.Tabs(*(joint(i) for i in range(1, 6)), name="joints"),
                rrb.TimeSeriesView(
                    origin="/anomaly",
                    name="anomaly score s and w(s)",
                    contents=["/anomaly/score", "/anomaly/w", "/anomaly/label"],
                ),
                rrb.TimeSeriesView(
                    origin="/loop",
                    name="loop lateness (s)",
                    contents=["/loop/late_s", "/loop/tick_s", "/loop/ctrl_s"],
                ),
                row_shares=[3, 1, 1],
            ),
            column_shares=[2, 3],
        ),
        rrb.TimePanel(timeline="time"),
    )


class _Decimator:
    """Keeps the first row of every ``1/rate_hz`` bin of t, continuing across batches."""

    def __init__(self, rate_hz: float) -> None:
        self.rate_hz = rate_hz
        self._last: int | None = None

    def keep(self, t: F64) -> NDArray[np.bool_]:
        # +1e-6 bin: a tick exactly on the grid stays in its bin (0.29 s * 100 Hz = 28.999...).
        bins = np.floor(t * self.rate_hz + 1e-6).astype(np.int64)
        prev = np.empty_like(bins)
        prev[0] = bins[0] - 1 if self._last is None else self._last
        prev[1:] = bins[:-1]
        self._last = int(bins[-1])
        return bins != prev


class _RerunSink:
    """The session's own ``RecordingStream`` (never the global one), saved to ``recording.rrd``."""

    def __init__(
        self, path: Path, urdf_path: Path, recording_id: str, signal_rate_hz: float | None = None
    ) -> None:
        tree = UrdfTree.from_file_path(
            urdf_path,
            entity_path_prefix=ROBOT_ENTITY.lstrip("/"),  # a leading "/" gets escaped
            static_transform_entity_path=f"{ROBOT_ENTITY}/tf_static",
        )
        self.joints: list[JointAnimation] = []
        for i, name in enumerate(ACTIVE_JOINTS, start=1):
            joint = tree.get_joint_by_name(name)
            if joint is None:
                raise SessionError(f"{urdf_path}: no joint {name}", hint="use exoapp.robot.urdf")
            self.joints.append(JointAnimation(joint, f"q_{i}"))
        self._animation = _Decimator(ANIMATION_RATE_HZ)
        self._signals = _Decimator(signal_rate_hz) if signal_rate_hz else None
        # One send_record_batch per signal group (q_1..q_5, theta_3..theta_5, ...) and one for the
        # single scalars: a call holds the GIL for its whole length (~25 µs an entity), so 3 to 8
        # entities a call keeps every hold near 0.2 ms while costing little more than one call.
        groups: list[list[str]] = [[]]
        for group, width, _ in GROUPS:
            names = [c for c in COLUMNS[SLICES[group]] if c in ENTITIES]
            if width == 1:
                groups[0] += names
            elif names:
                groups.append(names)
        self._scalar_calls = [
            (
                [COLUMNS.index(c) for c in names],
                pa.schema(
                    [
                        *_INDEX_FIELDS,
                        *(_component_field(ENTITIES[c], _SCALAR, pa.float64()) for c in names),
                    ]
                ),
            )
            for names in groups
            if names
        ]
        # One call per joint, for the same reason.
        self._transforms = [
            pa.schema(
                [
                    *_INDEX_FIELDS,
                    *(
                        _component_field(j.entity, _TRANSFORM[f"Transform3D:{c}"], type_)
                        for c, type_ in (
                            ("translation", _VEC3),
                            ("quaternion", _QUAT),
                            ("parent_frame", pa.utf8()),
                            ("child_frame", pa.utf8()),
                        )
                    ),
                ]
            )
            for j in self.joints
        ]
        self.rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
        try:
            self.rec.save(
                path,
                default_blueprint=default_blueprint(tree.root_link().name),
                write_footer=RRD_WRITE_FOOTER,
            )
            self.rec.send_recording_name(recording_id)
            self.rec.log(ROBOT_ENTITY, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            tree.log_urdf_to_recording(self.rec)
            self.flush()
        except BaseException:
            self.rec.disconnect()
            raise

    def flush(self) -> None:
        self.rec.flush(timeout_sec=RRD_FLUSH_TIMEOUT_S)

    def write(self, cols: F64, t: F64, tick: NDArray[np.int64]) -> None:
        """Send one batch: ``cols`` is the batch transposed, (N_COLUMNS, n), contiguous."""
        # The animation bins come from all rows, before the optional signal decimation.
        animate = self._animation.keep(t)
        sig_t, sig_tick, sig_cols = t, tick, cols
        if self._signals is not None:
            keep = self._signals.keep(t)
            sig_t, sig_tick, sig_cols = t[keep], tick[keep], cols[:, keep]
        index = _index_arrays(sig_t, sig_tick)
        for cols_i, schema in self._scalar_calls:
            arrays = [*index, *(pa.array(sig_cols[i]) for i in cols_i)]
            self.rec.send_record_batch(
                pa.RecordBatch.from_arrays(arrays, schema=schema), index=["time", "tick"]
            )

        # 3D animation at ANIMATION_RATE_HZ, where all five joint angles are finite (a NaN
        # quaternion would blank the model).
        sel = animate & np.all(np.isfinite(cols[[j.index for j in self.joints]]), axis=0)
        m = int(np.count_nonzero(sel))
        if m:
            index = _index_arrays(t[sel], tick[sel])
            for j, schema in zip(self.joints, self._transforms, strict=True):
                quat = j.quaternions(cols[j.index][sel]).astype(np.float32)
                trans = np.broadcast_to(j.translation.astype(np.float32), (m, 3))
                arrays = [
                    *index,
                    pa.FixedSizeListArray.from_arrays(pa.array(trans.ravel()), type=_VEC3),
                    pa.FixedSizeListArray.from_arrays(pa.array(quat.ravel()), type=_QUAT),
                    pa.array([j.parent] * m, pa.utf8()),
                    pa.array([j.child] * m, pa.utf8()),
                ]
                self.rec.send_record_batch(
                    pa.RecordBatch.from_arrays(arrays, schema=schema), index=["time", "tick"]
                )
        self.flush()

    def event(self, t: float, tick: int, kind: str, message: str) -> None:
        level = "WARN" if kind.startswith("safety") else "ERROR" if "error" in kind else "INFO"
        self.rec.send_columns(
            EVENTS_ENTITY,
            indexes=[rr.TimeColumn("time", duration=[t]), rr.TimeColumn("tick", sequence=[tick])],
            columns=rr.TextLog.columns(text=[f"[{kind}] {message}"], level=[level]),
        )
        self.flush()

    def close(self) -> None:
        """Flush and disconnect; the file sink writes the .rrd footer (chunk manifest) now, if on."""
        try:
            self.flush()
        finally:
            self.rec.disconnect()


# --- the writer --------------------------------------------------------------------------------


def _now_iso() -> str:
    return _dt.datetime.now().astimezone().isoformat(timespec="seconds")


def _make_folder(root: Path, mode: str, now: _dt.datetime) -> Path:
    """``<root>/<YYYYmmdd-HHMMSS>-<mode>``, or ``-2``, ``-3``... if taken (mkdir is atomic)."""
    base = f"{now:%Y%m%d-%H%M%S}-{mode}"
    root.mkdir(parents=True, exist_ok=True)
    for k in range(1, 1000):
        path = root / (base if k == 1 else f"{base}-{k}")
        try:
            path.mkdir()
        except FileExistsError:
            continue
        return path
    raise SessionError(f"{root}: 999 sessions named {base}-* already exist", hint="clean up the root")


class SessionWriter:
    """One session folder being written; see the module docstring for the files and the API."""

    def __init__(
        self,
        *,
        path: Path,
        mode: str,
        meta: dict[str, Any],
        created: str,
        stats: SummaryAccumulator,
        sink: _RerunSink | None,
        events: IO[str],
    ) -> None:
        self.path = path
        self.mode = mode
        self.meta = meta
        self.created = created
        self._stats = stats
        self._sink = sink
        self._events = events
        self._signals = path / SIGNALS_DIR
        self._parts = 0
        self._lock = threading.Lock()
        self._summary: dict[str, Any] | None = None

    @classmethod
    def create(
        cls,
        root: Path,
        mode: str,
        *,
        urdf_text: str,
        config: dict[str, Any],
        scenario: dict[str, Any] | None,
        meta: dict[str, Any],
        rerun: bool = True,
        q_limits_rad: tuple[F64, F64] | None = None,
        rerun_signal_rate_hz: float | None = None,
        now: _dt.datetime | None = None,
    ) -> SessionWriter:
        """Create the session folder and write what is known before the first tick.

        ``config`` is the resolved config as a dict (``exoapp.config.to_dict``), ``meta`` goes into
        ``meta.json`` and ``summary.json`` (backend, seed, patient...). ``q_limits_rad`` =
        (q_min, q_max) of joints 1-5 for the range-of-motion figure.

        ``rerun_signal_rate_hz`` thins the scalar signals in the .rrd (not in Parquet) to the first
        tick of every 1/rate bin; ``None`` sends every tick. At 1 kHz the .rrd grows by ~90 MB a
        minute (65 series, each row carrying its own time, tick and row id), Parquet by ~13 MB.
        ``now`` names the folder (default: the local wall-clock time; a name, not a timestamp).
        """
        if rerun_signal_rate_hz is not None and not rerun_signal_rate_hz > 0:
            raise SessionError(f"rerun_signal_rate_hz must be > 0 Hz, got {rerun_signal_rate_hz}")
        if not _MODE_RE.match(mode):
            raise SessionError(
                f"mode name {mode!r} cannot name a session folder",
                hint="use letters, digits, '_', '-' or '.'",
            )
        try:
            stats = SummaryAccumulator(q_limits_rad)
        except ValueError as e:
            raise SessionError(str(e)) from None
        from exoapp.errors import RobotModelError
        from exoapp.robot.urdf import JOINT_NAMES, validate_urdf

        # Before the folder exists, so that a bad model leaves nothing half-made. A session's URDF
        # has joint 0 locked (fixed) at its setting, or all six joints movable.
        try:
            validate_urdf(urdf_text, "the session's URDF", JOINT_NAMES[1:])
        except RobotModelError:
            validate_urdf(urdf_text, "the session's URDF")
        root = Path(root)
        try:
            path = _make_folder(root, mode, now or _dt.datetime.now())
        except OSError as e:
            raise SessionError(
                f"cannot create a session folder in {root}: {e}",
                hint="check that the sessions root is writable",
            ) from None
        created = _now_iso()
        sink: _RerunSink | None = None
        events: IO[str] | None = None
        try:
            head = {
                "format": FORMAT_VERSION,
                "session": path.name,
                "mode": mode,
                "created": created,
                # Which process closes it: while that one runs, the folder is open, not left behind.
                "writer": writer_identity(),
            }
            atomic_write_bytes(
                path / META_FILE,
                _dump_json({**head, **{k: v for k, v in meta.items() if k not in head}}),
            )
            dump_toml(config, path / CONFIG_FILE)
            dump_toml(scenario or {}, path / SCENARIO_FILE)
            atomic_write_bytes(path / URDF_FILE, urdf_text.encode("utf-8"))
            (path / SIGNALS_DIR).mkdir()
            events = open(path / EVENTS_FILE, "a", encoding="utf-8")  # noqa: SIM115 (kept open)
            if rerun:
                sink = _RerunSink(path / RRD_FILE, path / URDF_FILE, path.name, rerun_signal_rate_hz)
        except SessionError:
            if events is not None:
                events.close()
            raise
        except (OSError, TypeError, ValueError, RuntimeError) as e:
            # TypeError/ValueError: a value TOML/JSON cannot hold; RuntimeError: rerun's I/O.
            if events is not None:
                events.close()
            raise SessionError(
                f"{path}: cannot start the session: {type(e).__name__}: {e}",
                hint="check disk space and that config/scenario hold plain values",
            ) from e
        log.info("session %s started", path)
        return cls(
            path=path,
            mode=mode,
            meta=dict(meta),
            created=created,
            stats=stats,
            sink=sink,
            events=events,
        )

    # -- writing -------------------------------------------------------------------------------

    def write_batch(self, rows: F64) -> None:
        """Append tick rows (n, N_COLUMNS) from ``RingBuffer.drain()``: one part, one .rrd flush."""
        rows = np.asarray(rows, dtype=np.float64)
        if rows.ndim != 2 or rows.shape[1] != N_COLUMNS:
            raise SessionError(f"write_batch expects rows of shape (n, {N_COLUMNS}), got {rows.shape}")
        if len(rows) == 0:
            return
        with self._lock:
            self._check_open()
            cols = np.ascontiguousarray(rows.T)  # one copy; every column below is then zero-copy
            tick = cols[SLICES["tick"].start].astype(np.int64)
            arrays: list[pa.Array] = []
            for i, name in enumerate(COLUMNS):
                if name in BOOL_COLUMNS:
                    arrays.append(pa.array(cols[i] != 0.0))
                elif name == "tick":
                    arrays.append(pa.array(tick))
                elif name in INT_COLUMNS:
                    arrays.append(pa.array(cols[i].astype(np.int64)))
                else:
                    arrays.append(pa.array(cols[i]))
            table = pa.Table.from_arrays(arrays, schema=SIGNALS_SCHEMA)
            buf = pa.BufferOutputStream()
            # No dictionaries (float signals rarely repeat) and min/max statistics only where a
            # reader uses them (t, tick: the listing of a killed session): half the encode time.
            pq.write_table(
                table,
                buf,
                compression=PARQUET_COMPRESSION,
                use_dictionary=False,
                write_statistics=["t", "tick"],
            )
            part = self._signals / part_name(self._parts)
            try:
                atomic_write_bytes(part, buf.getvalue().to_pybytes())
            except OSError as e:
                raise SessionError(f"{part}: cannot write signals: {e}", hint="check disk space") from e
            self._parts += 1
            self._stats.update(rows)
            if self._sink is not None:
                try:
                    self._sink.write(cols, cols[SLICES["t"].start], tick)
                except (RuntimeError, ValueError, OSError) as e:
                    raise SessionError(
                        f"{self.path / RRD_FILE}: cannot write: {e}",
                        hint="signals.parquet is intact up to this batch",
                    ) from e

    def log_event(self, t: float, tick: int, kind: str, message: str, **extra: Any) -> None:
        """Append an event to events.jsonl (flushed and fsynced now) and to the .rrd's text log.

        ``t`` (s) and ``tick`` are the tick's; ``kind`` is dotted (``safety.clamp``,
        ``planner.late``); events of kind ``safety.*`` are listed in summary.json.
        """
        event = {
            "t": float(t),
            "tick": int(tick),
            "kind": str(kind),
            "message": str(message),
            **extra,
        }
        line = json.dumps(_jsonable(event), allow_nan=False)
        with self._lock:
            self._check_open()
            try:
                self._events.write(line + "\n")
                self._events.flush()
                os.fsync(self._events.fileno())
            except OSError as e:
                raise SessionError(f"{self.path / EVENTS_FILE}: cannot write event: {e}") from e
            self._stats.add_event(json.loads(line))
            if self._sink is not None:
                try:
                    self._sink.event(float(t), int(tick), kind, message)
                except (RuntimeError, ValueError) as e:
                    raise SessionError(f"{self.path / RRD_FILE}: cannot write event: {e}") from e

    def _check_open(self) -> None:
        if self._summary is not None:
            raise SessionError(f"session {self.path.name} is closed", hint="create a new session")

    # -- closing -------------------------------------------------------------------------------

    def close(
        self, summary_extra: dict[str, Any] | None = None, *, status: str = "complete"
    ) -> dict[str, Any]:
        """Write summary.json (atomically), close the .rrd and events; returns the summary.

        Closing twice returns the first summary. Caller keys (``meta``, ``summary_extra``) are
        merged in, but never replace a computed figure.
        """
        with self._lock:
            if self._summary is not None:
                return self._summary
            head = {
                "format": FORMAT_VERSION,
                "session": self.path.name,
                "mode": self.mode,
                "status": status,
                "created": self.created,
                "closed": _now_iso(),
                "signals_parts": self._parts,
            }
            figures = self._stats.figures()
            caller = {**self.meta, **(summary_extra or {})}
            computed = {**head, **figures}
            clash = sorted(k for k in caller if k in computed and caller[k] != computed[k])
            if clash:
                log.warning(
                    "session %s: summary keys %s are computed; the caller's values are ignored",
                    self.path.name,
                    ", ".join(clash),
                )
            summary: dict[str, Any] = _jsonable(
                {**head, **{k: v for k, v in caller.items() if k not in computed}, **figures}
            )
            self._summary = summary
            try:
                atomic_write_bytes(self.path / SUMMARY_FILE, _dump_json(summary))
            except OSError as e:
                raise SessionError(f"{self.path / SUMMARY_FILE}: cannot write: {e}") from e
            finally:
                self._release()
        log.info("session %s closed (%s, %d ticks)", self.path, status, summary["ticks"])
        return summary

    def _release(self) -> None:
        """Close the .rrd and the events file; both are tried, the first error is raised."""
        sink, self._sink = self._sink, None
        try:
            if sink is not None:
                sink.close()
        except RuntimeError as e:
            raise SessionError(f"{self.path / RRD_FILE}: cannot finish: {e}") from e
        finally:
            self._events.close()

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc is None:
            self.close()
            return
        # Already failing: record why, close what can be closed, and let the first error propagate.
        try:
            if self._summary is None:
                self.log_event(
                    self._stats.t_last if self._stats.ticks else 0.0,
                    max(self._stats.tick_last, 0),
                    "session.aborted",
                    f"{type(exc).__name__}: {exc}",
                )
        except Exception:  # the first error matters more; this one is logged, not lost
            log.exception("session %s: could not record the abort", self.path)
        try:
            self.close({"error": f"{type(exc).__name__}: {exc}"}, status="aborted")
        except Exception:
            log.exception("session %s: could not close after %s", self.path, type(exc).__name__)
