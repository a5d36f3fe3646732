"""Random bytes and random TOML fed to every loader: only the project's own clear errors come out."""

from __future__ import annotations

import contextlib
import json
import tempfile
from pathlib import Path
from typing import Any

import pytest
import tomli_w
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from exoapp.backends.sim.scenario import load_scenario
from exoapp.config import load_config
from exoapp.control.impedance import FrictionModel
from exoapp.data.ueadl import load_npz, load_trial
from exoapp.errors import ExoappError
from exoapp.robot.urdf import validate_urdf

FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])

scalars = st.one_of(
    st.integers(-(10**6), 10**6),
    st.floats(allow_nan=True, allow_infinity=True),
    st.booleans(),
    st.text(max_size=12),
)
values = st.recursive(
    scalars,
    lambda c: (
        st.lists(c, max_size=6)
        | st.dictionaries(
            st.sampled_from(
                [
                    "kind",
                    "start_s",
                    "end_s",
                    "joints",
                    "K_d",
                    "rate_hz",
                    "abar",
                    "file",
                    "body_mass_kg",
                    "amplitude_deg",
                    "x",
                ]
            ),
            c,
            max_size=5,
        )
    ),
    max_leaves=20,
)
KEYS = [
    "loop",
    "robot",
    "sea",
    "sim",
    "controller",
    "safety",
    "recorder",
    "patient",
    "motion",
    "stream",
    "events",
    "friction",
    "name",
    "duration_s",
    "rate_hz",
    "K_d",
    "bogus",
]
tables = st.dictionaries(st.sampled_from(KEYS), values, max_size=6)


def _loaders() -> list[tuple[str, Any]]:
    return [
        ("config.toml", load_config),
        ("scenario.toml", load_scenario),
        ("friction.toml", FrictionModel.load),
        ("trial.csv", load_trial),
        ("trial.npz", load_npz),
    ]


def _only_clear_errors(name: str, loader: Any, data: bytes) -> None:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / name
        p.write_bytes(data)
        try:
            loader(p)
        except ExoappError as e:
            assert str(e).strip(), "an error says what is wrong"


@FUZZ
@given(st.binary(max_size=400))
def test_random_bytes(data: bytes) -> None:
    for name, loader in _loaders():
        _only_clear_errors(name, loader, data)


def _toml(obj: dict[str, Any]) -> bytes | None:
    try:
        return tomli_w.dumps(obj).encode()
    except (TypeError, ValueError):  # NaN keys etc. that TOML cannot hold
        return None


@FUZZ
@given(tables)
def test_random_toml(obj: dict[str, Any]) -> None:
    data = _toml(obj)
    if data is None:
        return
    for name, loader in _loaders()[:3]:
        _only_clear_errors(name, loader, data)


@FUZZ
@given(st.text(max_size=300))
def test_random_urdf_text(text: str) -> None:
    with contextlib.suppress(ExoappError):
        validate_urdf(text)


# --------------------------------------------------------------------------- weights (safetensors)
def _weights_loaders() -> list[Any]:
    from exoapp.detect.diffusion import AnomalyDetector
    from exoapp.detect.vae import VaeDetector
    from exoapp.learn.weights import load_weights
    from exoapp.predict.cnn_lstm import CnnLstmPredictor
    from exoapp.predict.diffusion import IntentionPredictor

    return [
        lambda p: load_weights(p, kind="detector"),
        IntentionPredictor.load,
        AnomalyDetector.load,
        VaeDetector.load,
        CnnLstmPredictor.load,
    ]


@FUZZ
@given(st.binary(max_size=400))
def test_random_bytes_as_weights(data: bytes) -> None:
    for loader in _weights_loaders():
        _only_clear_errors("w.safetensors", loader, data)


DTYPES = ["F32", "F64", "F16", "BF16", "I64", "I32", "U8", "BOOL", "F8_E4M3", "X9", ""]
header_tensor = st.fixed_dictionaries(
    {
        "dtype": st.sampled_from(DTYPES),
        "shape": st.lists(st.integers(-2, 4), max_size=3),
        "data_offsets": st.lists(st.integers(-4, 80), min_size=0, max_size=3),
    }
)
arch_json = st.one_of(
    st.text(max_size=20),
    st.builds(
        lambda kind, extra: json.dumps({"kind": kind, **extra}),
        st.sampled_from(["toy", "detector", "predictor", None, 3]),
        st.dictionaries(st.text(max_size=5), scalars, max_size=3),
    ),
)
headers = st.fixed_dictionaries(
    {},
    optional={
        "__metadata__": st.one_of(
            st.dictionaries(st.sampled_from(["exoapp_arch", "x"]), arch_json, max_size=2),
            st.integers(),
            st.text(max_size=5),
        ),
        "w": header_tensor,
        "bias": header_tensor,
    },
)


@FUZZ
@given(headers, st.binary(max_size=80), st.integers(-2, 2))
def test_random_safetensors_headers(header: dict[str, Any], payload: bytes, skew: int) -> None:
    """A file with a safetensors layout (8-byte length, JSON header, data) and a random header:
    wrong dtypes, shapes, offsets past the data, metadata that is not ours or not JSON."""
    import struct

    import torch
    from torch import nn

    from exoapp.learn.weights import check_state, load_weights

    text = json.dumps(header).encode()
    data = struct.pack("<Q", max(0, len(text) + skew)) + text + payload
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "w.safetensors"
        p.write_bytes(data)
        try:
            tensors, _ = load_weights(p, kind="toy")
            check_state(nn.Linear(3, 2), tensors, p)
        except ExoappError as e:
            assert str(p) in str(e) and "\n" not in str(e)
        else:  # only a file that really holds a (2, 3) weight and a (2,) bias gets this far
            assert isinstance(tensors["weight"], torch.Tensor)


def _mutated_arch_file(src: Path, dst: Path, key: str, value: Any, drop: bool) -> None:
    from safetensors import safe_open
    from safetensors.torch import save_file

    with safe_open(str(src), framework="pt") as f:
        meta = dict(f.metadata())
        tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open is not iterable)
    arch = json.loads(meta["exoapp_arch"])
    keys = sorted(k for k in arch if k != "kind")
    k = keys[hash(key) % len(keys)]
    if drop:
        arch.pop(k)
    else:
        arch[k] = value
    meta["exoapp_arch"] = json.dumps(arch)
    save_file(tensors, str(dst), metadata=meta)


SHIPPED_WEIGHTS = Path(__file__).resolve().parents[1] / "weights"
small_values = st.one_of(
    st.none(), st.booleans(), st.integers(-3, 3), st.sampled_from([0.5, -1.0, float("nan")]),
    st.text(max_size=4), st.lists(st.integers(-2, 3), max_size=3), st.just({}),
)  # fmt: skip


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow],
          phases=[Phase.explicit, Phase.reuse, Phase.generate])  # fmt: skip
@given(st.sampled_from(["detector", "predictor", "vae", "cnn_lstm"]), st.text(max_size=4), small_values,
       st.booleans())  # fmt: skip
def test_shipped_weights_with_a_damaged_architecture(which: str, key: str, value: Any, drop: bool) -> None:
    """The shipped tensors with one architecture field dropped or replaced by a wrong value (small,
    so that a model that does build stays small): only a WeightsError, or a model that loads."""
    src = SHIPPED_WEIGHTS / f"{which}.safetensors"
    if not src.is_file():
        pytest.skip(f"{src} missing")
    loader = {"detector": _weights_loaders()[2], "predictor": _weights_loaders()[1],
              "vae": _weights_loaders()[3], "cnn_lstm": _weights_loaders()[4]}[which]  # fmt: skip
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"{which}.safetensors"
        _mutated_arch_file(src, p, key, value, drop)
        with contextlib.suppress(ExoappError):
            loader(p)


# --------------------------------------------------------------------------- patient profiles
profile_fields = st.fixed_dictionaries(
    {"version": st.sampled_from([1, 1, 1, 2, "1"]), "patient_id": st.sampled_from(["P1", "P1", "P2"])},
    optional={
        k: values
        for k in ("state", "score_scale", "segments_m", "sessions", "created", "updated", "clinical")
    },
)


@FUZZ
@given(st.one_of(st.binary(max_size=300), profile_fields.map(lambda d: json.dumps(d).encode())))
def test_random_patient_profiles(data: bytes) -> None:
    from exoapp.promp.profile import PatientProfile, list_profiles

    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "P1.json").write_bytes(data)
        with contextlib.suppress(ExoappError):
            PatientProfile.load(d, "P1")
        rows = list_profiles(d)  # never raises: a damaged profile is a row with its error
        assert [r["patient"] for r in rows] == ["P1"]


# --------------------------------------------------------------------------- CAN: DBC and config
DBC = (Path(__file__).resolve().parents[1] / "exoapp/backends/can/sensor_node.dbc").read_bytes()


@FUZZ
@given(st.one_of(st.binary(max_size=300), st.lists(st.tuples(st.integers(0, len(DBC) - 1),
       st.integers(0, 255)), min_size=1, max_size=12)))  # fmt: skip
def test_random_and_damaged_dbc(change: bytes | list[tuple[int, int]]) -> None:
    from exoapp.backends.can.layout import load_dbc

    if isinstance(change, bytes):
        data = change
    else:
        b = bytearray(DBC)
        for i, v in change:
            b[i] = v
        data = bytes(b)
    _only_clear_errors("node.dbc", load_dbc, data)


CAN_KEYS = ["bus0", "bus1", "bus2", "joint1", "joint3", "joint5", "sensor_node", "ak80_64", "joint_module",
            "interface", "channel", "bitrate", "bus", "can_id", "rate_hz", "reply_deadline_s", "load_limit",
            "emulate", "miss_limit", "p_max", "kp_max"]  # fmt: skip
can_values = st.recursive(
    scalars, lambda c: st.lists(c, max_size=3) | st.dictionaries(st.sampled_from(CAN_KEYS), c, max_size=4),
    max_leaves=12,
)  # fmt: skip


@FUZZ
@given(st.dictionaries(st.sampled_from(CAN_KEYS), can_values, max_size=5))
def test_random_can_config(table: dict[str, Any]) -> None:
    from exoapp.backends.can.layout import bus_loads, resolve

    data = _toml({"can": table})
    if data is None:
        return
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "can.toml"
        p.write_bytes(data)
        try:
            cfg = load_config(p)
            resolve(cfg)
            bus_loads(cfg)
        except ExoappError as e:
            assert str(e).strip()


# --------------------------------------------------------------------------- session readers
SESSION_FILES = ["summary.json", "meta.json", "events.jsonl", "config.toml", "scenario.toml",
                 "signals.parquet/part-000000.parquet", "recording.rrd"]  # fmt: skip


@FUZZ
@given(st.dictionaries(st.sampled_from(SESSION_FILES), st.binary(max_size=300), min_size=1))
def test_random_session_files(files: dict[str, bytes]) -> None:
    from exoapp.sessions import readers

    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        s = root / "20261214-120000-hold"
        (s / "signals.parquet").mkdir(parents=True)
        for name, data in files.items():
            (s / name).write_bytes(data)
        for read in (
            readers.read_summary,
            readers.read_meta,
            readers.read_config,
            readers.read_scenario,
            readers.read_events,
            readers.read_signals,
            lambda x: readers.signals_numpy(x, ["tick", "q_1"]),
            readers.rrd_entity_paths,
            lambda x: readers.rrd_scalars(x, "/joints/j1/q"),
            lambda x: readers.rrd_series(x / "recording.rrd", "/joints/j1/q", "time"),
            lambda x: readers.rrd_complete_prefix(x / "recording.rrd"),
        ):
            with contextlib.suppress(ExoappError):
                read(s)
        # Never raises, whatever the files hold (a random summary.json may give any status).
        for check_parts in (True, False):
            assert readers.session_info(s, check_parts=check_parts).name == s.name
        assert [i.name for i in readers.list_sessions(root)] == [s.name]
