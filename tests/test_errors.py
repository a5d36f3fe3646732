"""exoapp.errors: every error survives pickling, so one raised in a child process reaches the
parent as itself (multiprocessing pools, spawned evaluation sessions)."""

from __future__ import annotations

import multiprocessing as mp
import pickle

import pytest

from exoapp.errors import ConfigError, ExoappError, SessionError


def _raise_config_error(_: int) -> None:
    raise ConfigError("refinement.s_weight", "-1.0: below 0", source="x.toml", hint="use >= 0")


@pytest.mark.parametrize(
    "err",
    [
        ExoappError("plain"),
        SessionError("folder damaged", hint="check it"),
        ConfigError("loop.rate_hz", "5: below 50", source="a.toml", hint="use 1000"),
    ],
)
def test_round_trip_keeps_the_class_message_and_hint(err: ExoappError) -> None:
    back = pickle.loads(pickle.dumps(err))
    assert type(back) is type(err) and str(back) == str(err)
    assert back.message == err.message and back.hint == err.hint and back.args == err.args
    if isinstance(err, ConfigError):
        assert (back.key, back.source) == (err.key, err.source)


def test_an_error_in_a_spawned_pool_worker_reaches_the_parent() -> None:
    with mp.get_context("spawn").Pool(1) as pool, pytest.raises(ConfigError) as info:
        pool.map(_raise_config_error, [0])
    assert info.value.key == "refinement.s_weight" and info.value.hint == "use >= 0"
    assert str(info.value) == "x.toml: refinement.s_weight: -1.0: below 0 (use >= 0)"
