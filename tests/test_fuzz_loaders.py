"""Random bytes and random TOML fed to every loader: only the project's own clear errors come out."""

from __future__ import annotations

import contextlib
import tempfile
from pathlib import Path
from typing import Any

import tomli_w
from hypothesis import HealthCheck, given, settings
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
