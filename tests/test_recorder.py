"""Session recorder and readers: round trip, the .rrd's content, a SIGKILLed writer, damage."""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from rerun.chunk import RrdReader
from rerun.urdf import UrdfTree
from scipy.spatial.transform import Rotation

from exoapp.errors import SessionError
from exoapp.robot.urdf import ACTIVE_JOINTS, generate_urdf
from exoapp.runtime.signals import BOOL_COLUMNS, COLUMNS, INT_COLUMNS, N_COLUMNS, SLICES
from exoapp.sessions import readers
from exoapp.sessions.recorder import ENTITIES, SessionWriter, rpy_quat

URDF = generate_urdf(0.30, 0.25)
Q_MIN = np.radians([-30.0, -20.0, -40.0, 0.0, -45.0])
Q_MAX = np.radians([90.0, 80.0, 40.0, 120.0, 45.0])
NOW = dt.datetime(2026, 1, 2, 3, 4, 5)


def synthetic_rows(first_tick: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """Tick rows at 1 kHz with every column filled, some flags and some ROM excursions."""
    rows = np.zeros((n, N_COLUMNS))
    tick = np.arange(first_tick, first_tick + n)
    t = tick * 1e-3
    rows[:, SLICES["t"]] = t[:, None]
    rows[:, SLICES["tick"]] = tick[:, None]
    for name in ("q", "qd", "theta", "thetad", "tau_s", "tau_j", "tau_e", "q_r", "qd_d", "z", "u"):
        sl = SLICES[name]
        rows[:, sl] = rng.normal(size=(n, sl.stop - sl.start))
    rows[:, SLICES["q"]] = 0.8 * np.sin(t[:, None] * np.arange(1, 6)) + 0.3  # leaves the range
    rows[:, SLICES["q_d"]] = rows[:, SLICES["q"]] + 0.02 * rng.normal(size=(n, 5))
    rows[:, SLICES["q_h"]] = np.nan  # no healthy-side stream
    rows[:, SLICES["anomaly_score"]] = rng.random((n, 1))
    rows[:, SLICES["w"]] = rng.random((n, 1))
    rows[:, SLICES["late_s"]] = rng.lognormal(-11, 1, (n, 1))
    rows[:, SLICES["tick_s"]] = rng.lognormal(-9, 0.3, (n, 1))
    rows[:, SLICES["overrun"]] = rng.random((n, 1)) < 0.01
    rows[:, SLICES["safety_state"]] = rng.integers(0, 4, (n, 1))
    rows[:, SLICES["safety_flags"]] = rng.integers(0, 64, (n, 1))
    rows[:, SLICES["label_anomaly"]] = rng.random((n, 1)) < 0.2
    return rows


def new_session(root: Path, **kw: object) -> SessionWriter:
    args: dict = dict(
        urdf_text=URDF,
        config={"loop": {"rate_hz": 1000.0}},
        scenario={"events": [{"kind": "spasm", "t_s": 1.0}]},
        meta={"backend": "sim", "seed": 7},
        q_limits_rad=(Q_MIN, Q_MAX),
        now=NOW,
    )
    args.update(kw)
    return SessionWriter.create(root, "transparent", **args)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, np.ndarray, dict]:
    """One closed session of 4 batches (2.5 s), shared by the read-back tests."""
    rng = np.random.default_rng(1)
    root = tmp_path_factory.mktemp("sessions")
    batches = [synthetic_rows(k * 625, 625, rng) for k in range(4)]
    with new_session(root) as s:
        for k, b in enumerate(batches):
            s.write_batch(b)
            if k == 1:
                s.log_event(
                    1.0,
                    1000,
                    "safety.clamp",
                    "joint 3 torque clamped",
                    joint=3,
                    value=np.float64(12.5),
                )
                s.log_event(1.1, 1100, "planner.late", "plan 3 ms late")
        summary = s.close({"dropped": 0})
    return s.path, np.concatenate(batches), summary


def test_folder_layout_and_name(recorded: tuple[Path, np.ndarray, dict], tmp_path: Path) -> None:
    path, _, _ = recorded
    assert path.name == "20260102-030405-transparent"
    assert {p.name for p in path.iterdir()} >= {
        "meta.json",
        "config.toml",
        "scenario.toml",
        "robot.urdf",
        "signals.parquet",
        "recording.rrd",
        "events.jsonl",
        "summary.json",
    }
    assert (path / "robot.urdf").read_text() == URDF
    assert readers.read_config(path) == {"loop": {"rate_hz": 1000.0}}
    assert readers.read_scenario(path)["events"][0]["kind"] == "spasm"
    assert readers.read_meta(path)["seed"] == 7
    # The same second and mode again: -2, -3.
    with new_session(tmp_path, rerun=False) as a, new_session(tmp_path, rerun=False) as b:
        pass
    with new_session(tmp_path, rerun=False) as c:
        pass
    assert [a.path.name, b.path.name, c.path.name] == [
        "20260102-030405-transparent",
        "20260102-030405-transparent-2",
        "20260102-030405-transparent-3",
    ]


def test_signals_round_trip(recorded: tuple[Path, np.ndarray, dict]) -> None:
    path, rows, _ = recorded
    table = readers.read_signals(path)
    assert table.column_names == list(COLUMNS)
    assert table.num_rows == len(rows)
    for i, name in enumerate(COLUMNS):
        want = pa.bool_() if name in BOOL_COLUMNS else pa.int64() if name in INT_COLUMNS else pa.float64()
        assert table.schema.field(name).type == want, name
        np.testing.assert_array_equal(table[name].to_numpy().astype(np.float64), rows[:, i], err_msg=name)
    # pyarrow reads the dataset folder directly too, and the numpy view matches.
    assert pq.read_table(path / "signals.parquet").num_rows == len(rows)
    arrays = readers.signals_numpy(path, ["tick", "q_3"])
    np.testing.assert_array_equal(arrays["q_3"], rows[:, SLICES["q"].start + 2])


def test_summary_matches_numpy(recorded: tuple[Path, np.ndarray, dict]) -> None:
    path, rows, closed = recorded
    s = readers.read_summary(path)
    assert s == json.loads(json.dumps(closed))
    assert (s["mode"], s["backend"], s["seed"], s["status"], s["dropped"]) == (
        "transparent",
        "sim",
        7,
        "complete",
        0,
    )
    n = len(rows)
    assert s["ticks"] == n and s["tick_gaps"] == 0
    assert s["duration_s"] == pytest.approx(n * 1e-3)
    q, q_d, tau = (rows[:, SLICES[g]] for g in ("q", "q_d", "tau_e"))
    active = rows[:, SLICES["safety_state"].start] <= 1  # tracking is judged while in control
    err = (q - q_d)[active]
    np.testing.assert_allclose(
        s["tracking_rmse_deg"], np.degrees(np.sqrt(np.mean(err**2, axis=0))), rtol=1e-9
    )
    np.testing.assert_allclose(s["tau_e_rms_Nm"], np.sqrt(np.mean(tau**2, axis=0)), rtol=1e-9)
    rom = np.degrees(np.maximum(0, np.maximum(q - Q_MAX, Q_MIN - q).max(axis=0)))
    assert rom[0] == 0 and rom[1:].min() > 0  # joint 1 stays inside its range, 2-5 leave it
    np.testing.assert_allclose(s["rom_violation_max_deg"], rom, rtol=1e-9)
    late = rows[:, SLICES["late_s"].start].astype(np.float32)
    loop = s["loop"]
    # Percentiles come from log-spaced histograms: within a bin's 0.6 % (1 % allowed for the rank
    # interpolation np.percentile does); the maximum is exact.
    assert loop["late_p50_s"] == pytest.approx(np.percentile(late, 50), rel=1e-2)
    assert loop["late_p99_s"] == pytest.approx(np.percentile(late, 99), rel=1e-2)
    assert loop["late_max_s"] == pytest.approx(late.max(), rel=1e-6)
    assert loop["tick_p99_s"] == pytest.approx(
        np.percentile(rows[:, SLICES["tick_s"].start].astype(np.float32), 99), rel=1e-2
    )
    assert loop["missed"] == int(rows[:, SLICES["overrun"].start].sum())
    assert s["anomaly_score_mean"] == pytest.approx(rows[:, SLICES["anomaly_score"].start].mean())
    assert s["label_anomaly_fraction"] == pytest.approx(rows[:, SLICES["label_anomaly"].start].mean())
    assert s["events"] == 2 and s["events_by_kind"] == {"planner.late": 1, "safety.clamp": 1}
    assert s["safety_events"] == [
        {
            "t": 1.0,
            "tick": 1000,
            "kind": "safety.clamp",
            "message": "joint 3 torque clamped",
            "joint": 3,
            "value": 12.5,
        }
    ]
    assert [e["kind"] for e in readers.read_events(path)] == ["safety.clamp", "planner.late"]


def test_rrd_holds_model_joints_and_values(recorded: tuple[Path, np.ndarray, dict]) -> None:
    path, rows, _ = recorded
    entities = readers.rrd_entity_paths(path)
    assert set(ENTITIES.values()) <= entities
    assert {
        "/joints/j1/q",
        "/joints/j1/q_d",
        "/joints/j1/q_r",
        "/joints/j1/u",
        "/joints/j1/tau_e",
        "/anomaly/score",
        "/anomaly/w",
        "/loop/late_s",
        "/loop/tick_s",
        "/safety/state",
        "/events",
    } <= entities
    # The robot model: one geometry per link, with its primitive, and the static joint transforms.
    geometry = {
        c.entity_path: c.to_record_batch().schema.names for c in readers.rrd_chunks(path, content="/robot/**")
    }
    for link in ("frame", "link0", "link1", "link2", "link3", "link4", "link5"):
        assert f"/robot/exoapp_exoskeleton/visual_geometries/{link}/visual_0" in entities
    assert any("Boxes3D:half_sizes" in names for names in geometry.values())
    assert any("Cylinders3D:radii" in names for names in geometry.values())
    assert "/robot/tf_static" in entities
    # Every scalar reads back equal to the Parquet column, in tick order.
    for column in ("q_1", "q_d_4", "u_5", "tau_e_2", "theta_3", "late_s", "overrun", "w"):
        values = readers.rrd_scalars(path, ENTITIES[column])
        np.testing.assert_array_equal(values, rows[:, COLUMNS.index(column)], err_msg=column)
    t, _ = readers.rrd_series(path, "/loop/late_s", timeline="time")
    np.testing.assert_allclose(t, rows[:, 0], atol=1e-9)
    # The scalar chunks are what send_columns(..., rr.Scalars.columns(...)) would give.
    chunk = readers.rrd_chunks(path, content="/joints/j1/q")[0]
    meta = chunk.to_record_batch().schema.field("Scalars:scalars").metadata
    assert meta[b"rerun:archetype"] == b"rerun.archetypes.Scalars"
    reader = RrdReader(path / "recording.rrd")
    assert reader.blueprints(), "default blueprint missing"
    # No footer (RRD_WRITE_FOOTER): the file streams whole; `rerun rrd optimize` can add one.
    assert len(reader.stream().collect()) > 0


def test_joint_animation_matches_rerun_urdf(recorded: tuple[Path, np.ndarray, dict]) -> None:
    path, rows, _ = recorded
    tree = UrdfTree.from_file_path(path / "robot.urdf")
    for i, name in enumerate(ACTIVE_JOINTS, start=1):
        chunks = readers.rrd_chunks(path, content=f"/robot/joint_transforms/{name}")
        batch = pa.Table.from_batches([c.to_record_batch() for c in chunks])
        ticks = batch["tick"].to_numpy()
        assert 90 <= len(ticks) <= 110  # 2.5 s decimated to 40 Hz
        quat = np.array([v[0] for v in batch["Transform3D:quaternion"].to_pylist()])
        joint = tree.get_joint_by_name(name)
        for k in (0, len(ticks) // 2, len(ticks) - 1):
            value = float(rows[ticks[k], COLUMNS.index(f"q_{i}")])
            ref = joint.compute_transform(value, clamp=False).quaternion.as_arrow_array()
            np.testing.assert_allclose(quat[k], ref.to_pylist()[0], atol=1e-6)
        assert batch["Transform3D:child_frame"].to_pylist()[0] == [joint.child_link]


def test_rpy_quat_is_urdf_convention() -> None:
    rng = np.random.default_rng(3)
    for rpy in rng.uniform(-math.pi, math.pi, (20, 3)):
        want = Rotation.from_euler("xyz", rpy).as_quat()  # extrinsic x, y, z = URDF rpy
        got = rpy_quat(tuple(rpy))
        assert min(np.abs(got - want).max(), np.abs(got + want).max()) < 1e-12


def test_rerun_signal_rate_thins_the_rrd_only(tmp_path: Path) -> None:
    rng = np.random.default_rng(8)
    rows = np.concatenate([synthetic_rows(k * 300, 300, rng) for k in range(3)])
    with new_session(tmp_path, rerun_signal_rate_hz=100.0) as s:
        for k in range(3):
            s.write_batch(rows[k * 300 : (k + 1) * 300])
    tick, w = readers.rrd_series(s.path, "/anomaly/w")
    np.testing.assert_array_equal(tick, np.arange(0, 900, 10))  # first tick of every 10 ms
    np.testing.assert_array_equal(w, rows[::10, COLUMNS.index("w")])
    assert readers.read_signals(s.path).num_rows == 900


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_truncated_rrd_reads_up_to_last_whole_message(
    recorded: tuple[Path, np.ndarray, dict], tmp_path: Path
) -> None:
    path, rows, _ = recorded
    data = (path / "recording.rrd").read_bytes()
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(data[: int(len(data) * 0.6)])  # inside a message, no footer
    with pytest.raises(RuntimeError):  # rerun alone rejects the file...
        RrdReader(cut).stream().to_chunks()
    assert readers.rrd_complete_prefix(cut) < cut.stat().st_size
    q = readers.rrd_scalars(cut, "/joints/j1/q")  # ...the readers read its whole messages
    assert 0 < len(q) < len(rows)
    np.testing.assert_array_equal(q, rows[: len(q), COLUMNS.index("q_1")])


def _dead_pid() -> int:
    """The id of a process that has just exited."""
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait(timeout=30)
    return child.pid


def _set_writer(session: Path, **changes: object) -> None:
    meta = json.loads((session / "meta.json").read_text())
    meta["writer"].update(changes)
    (session / "meta.json").write_text(json.dumps(meta))


def test_damaged_sessions_are_listed_incomplete(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    killed = new_session(tmp_path, now=NOW)
    killed.write_batch(synthetic_rows(0, 400, rng))
    killed.write_batch(synthetic_rows(400, 400, rng))
    _set_writer(killed.path, pid=_dead_pid())  # as if its writer had been killed
    (killed.path / "signals.parquet" / ".part-000002.parquet.x.tmp").write_bytes(b"torn")
    corrupt = new_session(tmp_path, rerun=False, now=NOW + dt.timedelta(seconds=1))
    corrupt.close()
    (corrupt.path / "summary.json").write_text('{"mode": "transp')
    (tmp_path / "not-a-session").mkdir()
    with new_session(tmp_path, rerun=False, now=NOW + dt.timedelta(seconds=2)) as good:
        good.write_batch(synthetic_rows(0, 100, rng))

    infos = readers.list_sessions(tmp_path)
    assert [i.name for i in infos] == [killed.path.name, corrupt.path.name, good.path.name]
    a, b, c = infos
    assert (a.status, a.mode, a.ticks) == ("incomplete", "transparent", 800)
    assert a.duration_s == pytest.approx(0.799)
    assert "did not close" in a.problem and "signals.parquet" in a.found
    assert b.status == "incomplete" and "unreadable" in b.problem
    assert (c.status, c.ticks) == ("complete", 100) and c.late_p99_s is not None
    assert c.tracking_rmse_deg is not None and len(c.tracking_rmse_deg) == 5
    assert "incomplete" in a.line() and "did not close" in a.line()
    assert "late p99" in c.line() and json.dumps([i.as_dict() for i in infos])
    rt = dataclasses.replace(c, clock="realtime", missed=7)  # a realtime session says its misses
    assert "realtime, late p99" in rt.line() and "missed 7" in rt.line()
    fast = dataclasses.replace(c, clock="fast", missed=0)  # simulated time: no lateness to show
    assert "  fast  RMSE" in fast.line() and "late p99" not in fast.line()
    for damaged in (killed.path, corrupt.path):
        with pytest.raises(SessionError, match=r"summary\.json"):
            readers.read_summary(damaged)
    assert readers.read_signals(killed.path).num_rows == 800  # the torn .tmp is ignored
    with pytest.raises(SessionError, match="no such session"):
        readers.read_signals(tmp_path / "missing")
    killed.close()


def test_an_open_session_is_running_until_its_writer_is_gone(tmp_path: Path) -> None:
    """Another terminal's session in progress is not a crashed one: the folder names its writer."""
    s = new_session(tmp_path)
    s.write_batch(synthetic_rows(0, 300, np.random.default_rng(3)))
    writer = readers.read_meta(s.path)["writer"]
    assert writer["pid"] == os.getpid()
    info = readers.session_info(s.path)
    assert (info.status, info.ticks) == ("running", 300)
    assert f"process {os.getpid()}" in info.line()
    with pytest.raises(SessionError, match="running") as e:
        readers.read_summary(s.path)
    assert "wait for it to end" in (e.value.hint or "")
    # Not running: the process is gone, its id went to a new process, or it is another machine's.
    for changes in ({"pid": _dead_pid()}, {"started": (writer["started"] or 0) + 1}, {"host": "elsewhere"}):
        _set_writer(s.path, **{**writer, **changes})
        info = readers.session_info(s.path)
        assert info.status == "incomplete" and "did not close" in info.problem, changes
        with pytest.raises(SessionError, match="did not close"):
            readers.read_summary(s.path)
    _set_writer(s.path, **writer)
    s.close()
    assert readers.session_info(s.path).status == "complete"


def test_exit_on_error_records_abort_and_keeps_first_error(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    with pytest.raises(ZeroDivisionError), new_session(tmp_path) as s:
        s.write_batch(synthetic_rows(0, 200, rng))
        _ = 1 / 0
    summary = readers.read_summary(s.path)
    assert summary["status"] == "aborted" and "ZeroDivisionError" in summary["error"]
    assert readers.read_events(s.path)[-1]["kind"] == "session.aborted"
    with pytest.raises(SessionError, match="closed"):
        s.write_batch(synthetic_rows(200, 10, rng))
    with pytest.raises(SessionError, match="shape"):
        new_session(tmp_path, rerun=False).write_batch(np.zeros((3, 4)))


KILL_CHILD = textwrap.dedent("""
    import sys, time
    import numpy as np
    sys.path.insert(0, {tests!r})
    from test_recorder import new_session, synthetic_rows
    from pathlib import Path
    rng = np.random.default_rng(5)
    s = new_session(Path({root!r}))
    start = time.monotonic()
    print(s.path, start, flush=True)
    k = 0
    while True:  # a batch of 0.5 s synthetic time is written once that time has passed
        time.sleep(max(0.0, start + 0.5 * (k + 1) - time.monotonic()))
        s.write_batch(synthetic_rows(1000 * k, 1000, rng))
        k += 1
""")


def test_sigkill_keeps_everything_up_to_the_last_flush(tmp_path: Path) -> None:
    code = KILL_CHILD.format(tests=str(Path(__file__).parent), root=str(tmp_path))
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None
        line = child.stdout.readline().split()
        assert line, "the writer process did not start"
        path, start = Path(line[0]), float(line[1])
        time.sleep(max(0.0, start + 3.0 - time.monotonic()))
        killed_at = time.monotonic()
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == -signal.SIGKILL

    ticks = readers.signals_numpy(path, ["tick"])["tick"]
    np.testing.assert_array_equal(ticks, np.arange(len(ticks)))  # a contiguous prefix from 0
    assert len(ticks) >= 1000 * (killed_at - start - 1.0)  # lost at most the last second
    assert not (path / "summary.json").exists()
    info = readers.session_info(path)
    assert (info.status, info.ticks) == ("incomplete", len(ticks))

    entities = readers.rrd_entity_paths(path)
    assert {"/joints/j1/q", "/joints/j5/tau_e", "/robot/tf_static"} <= entities
    q = readers.rrd_scalars(path, "/joints/j1/q")
    assert len(ticks) - 1000 <= len(q) <= len(ticks)  # the .rrd is flushed right after the part
    np.testing.assert_array_equal(q, readers.signals_numpy(path, ["q_1"])["q_1"][: len(q)])


if os.environ.get("EXOAPP_BENCH"):  # pragma: no cover - a measurement, not a test

    def test_bench_write_batch(tmp_path: Path) -> None:
        rng = np.random.default_rng(6)
        batches = [synthetic_rows(500 * k, 500, rng) for k in range(40)]
        for rerun in (False, True):
            with new_session(tmp_path, rerun=rerun) as s:
                times = []
                for b in batches:
                    t0 = time.perf_counter()
                    s.write_batch(b)
                    times.append(time.perf_counter() - t0)
            print(
                f"rerun={rerun}: write_batch(500 rows) median {1e3 * np.median(times[2:]):.2f} "
                f"ms, max {1e3 * np.max(times[2:]):.2f} ms"
            )


def test_shared_ring_keeps_order_across_wraparound_and_counts_drops() -> None:
    """The control process's ring into the recorder: rows come out in order across the wrap,
    a full ring refuses (and counts) a row instead of overwriting one not yet drained."""
    from multiprocessing import resource_tracker

    from exoapp.runtime.recorder_proc import SharedRing

    producer = SharedRing(4, 3)
    consumer = SharedRing(4, 3, name=producer.name)
    # The consumer unregisters the block from this process's resource tracker (in the recorder
    # it is another process's); here that is the owner's own registration, so restore it.
    resource_tracker.register(producer.shm._name, "shared_memory")
    try:
        out = []
        k = 0
        for burst in (3, 4, 2, 4):
            for _ in range(burst):
                assert producer.push(np.full(3, float(k)))
                k += 1
            assert producer.free() == 4 - burst
            out.append(consumer.drain())
            assert producer.free() == 4
        for _ in range(4):
            producer.push(np.full(3, float(k)))
            k += 1
        assert producer.free() == 0
        assert not producer.push(np.full(3, -1.0))
        assert producer.dropped == 1
        out.append(consumer.drain(max_rows=2))
        assert producer.free() == 2
        out.append(consumer.drain())
        rows = np.concatenate(out)
        np.testing.assert_array_equal(rows[:, 0], np.arange(k, dtype=float))
        np.testing.assert_array_equal(rows[:, 2], np.arange(k, dtype=float))
    finally:
        consumer.close()
        producer.close()
