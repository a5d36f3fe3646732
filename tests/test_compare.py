"""`exoapp compare`: two sessions' signals and events, column by column."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from exoapp.cli import app
from exoapp.runtime.session import RunOptions, run_session
from exoapp.sessions.compare import TIMING_COLUMNS, compare_sessions


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Four short --fast hold sessions: two alike, one with another seed, one longer."""
    root = tmp_path_factory.mktemp("compare")
    # 1.5 s: a session shorter than its closing stop (ramp and release, 1.3 s) runs on to finish it
    runs = {"a": (0, 1.5), "a_again": (0, 1.5), "seed1": (1, 1.5), "longer": (0, 2.0)}
    return {
        name: run_session(RunOptions(sessions_dir=root / name, duration_s=dur, seed=seed))
        for name, (seed, dur) in runs.items()
    }


def test_the_same_command_twice_records_identical_sessions(sessions: dict[str, Path]) -> None:
    c = compare_sessions(sessions["a"], sessions["a_again"])
    assert c.identical, c.lines()
    assert c.rows == (1500, 1500)
    assert "q_1" in c.compared and "u_5" in c.compared
    assert not set(TIMING_COLUMNS) & set(c.compared)
    res = CliRunner().invoke(app, ["compare", str(sessions["a"]), str(sessions["a_again"])])
    assert res.exit_code == 0, res.output
    assert "identical in all" in res.output


def test_another_seed_differs_in_the_sensed_columns(sessions: dict[str, Path]) -> None:
    c = compare_sessions(sessions["a"], sessions["seed1"])
    assert not c.identical
    names = {d.name for d in c.columns}
    assert {"q_1", "tau_e_1", "u_1"} <= names  # sensor noise, and the command that answers it
    assert "tick" not in names and "t" not in names  # the same schedule
    q1 = next(d for d in c.columns if d.name == "q_1")
    assert 0 <= q1.first_tick < 1000 and q1.differing_rows > 0 and 0.0 < q1.max_abs < 0.01
    res = CliRunner().invoke(app, ["compare", "--json", str(sessions["a"]), str(sessions["seed1"])])
    assert res.exit_code == 1
    out = json.loads(res.output)
    assert out["identical"] is False and {d["name"] for d in out["columns"]} == names


def test_timing_columns_are_compared_only_when_asked(sessions: dict[str, Path]) -> None:
    c = compare_sessions(sessions["a"], sessions["a_again"], timing=True)
    assert set(TIMING_COLUMNS) <= set(c.compared)
    assert "tick_s" in {d.name for d in c.columns}  # measured on the wall clock in every run
    assert not c.identical


def test_a_longer_session_is_not_identical(sessions: dict[str, Path]) -> None:
    c = compare_sessions(sessions["a"], sessions["longer"])
    assert c.rows == (1500, 2000)
    assert not c.identical
    assert any("rows differ" in line for line in c.lines())


def test_a_folder_that_is_no_session_is_an_error(sessions: dict[str, Path], tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["compare", str(sessions["a"]), str(tmp_path / "nothing")])
    assert res.exit_code == 2
    assert "error:" in res.output
