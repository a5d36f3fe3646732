"""Bad input through the CLI: one clear line, a non-zero exit, no traceback, nothing written."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from exoapp.cli import app

BAD_CONFIGS = {
    "unknown key": ("[controller]\nK_q = 1\n", "controller.K_q: unknown key"),
    "wrong type": ("[controller]\nk_g = 'big'\n", "controller.k_g: expected a number"),
    "negative stiffness": ("[sea]\nstiffness_Nm_rad = [-300, 300, 150]\n", "sea.stiffness_Nm_rad"),
    "inverted limits": (
        "[robot]\nq_min_deg = [0, -45, -30, -5, -30]\nq_max_deg = [-10, 115, 30, 120, 30]\n",
        "inverted",
    ),
    "widened range": ("[robot]\nq_max_deg = [30, 130, 30, 120, 30]\n", "widens Table 3"),
    "not TOML": ("[controller\n", "invalid TOML"),
}

BAD_SCENARIOS = {
    "unknown patient kind": ("[patient]\nkind = 'zombie'\n", "patient.kind"),
    "event ends before it starts": (
        "[[events]]\nkind = 'tremor'\nstart_s = 5.0\nend_s = 2.0\njoints = [4]\n"
        "frequency_hz = 6.0\namplitude_deg = 2.0\n",
        "end_s",
    ),
    "joint out of range": (
        "[[events]]\nkind = 'push'\nstart_s = 1.0\nend_s = 1.1\njoints = [7]\ntorque_Nm = 3.0\n",
        "joints",
    ),
    "missing motion file": ("[motion]\nkind = 'ueadl'\nfile = 'missing.csv'\n", "file not found"),
}


def _run(tmp_path: Path, *args: str) -> tuple[int, str, Path]:
    sessions = tmp_path / "sessions"
    res = CliRunner().invoke(
        app, ["run", "--duration", "1", "--fast", "--quiet", "--sessions", str(sessions), *args]
    )
    return res.exit_code, res.output, sessions


def _assert_one_clear_line(code: int, out: str, expect: str, sessions: Path) -> None:
    assert code == 2, out
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), out
    assert expect in lines[0], out
    assert "Traceback" not in out
    assert not sessions.exists() or not any(sessions.iterdir()), "nothing written"


@pytest.mark.parametrize("case", sorted(BAD_CONFIGS))
def test_bad_config(tmp_path: Path, case: str) -> None:
    text, expect = BAD_CONFIGS[case]
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    code, out, sessions = _run(tmp_path, "--config", str(cfg))
    _assert_one_clear_line(code, out, expect, sessions)
    assert str(cfg) in out  # where


@pytest.mark.parametrize("case", sorted(BAD_SCENARIOS))
def test_bad_scenario(tmp_path: Path, case: str) -> None:
    text, expect = BAD_SCENARIOS[case]
    sc = tmp_path / "bad-scenario.toml"
    sc.write_text(text)
    code, out, sessions = _run(tmp_path, "--scenario", str(sc))
    _assert_one_clear_line(code, out, expect, sessions)
    assert str(sc) in out


def test_missing_scenario_file(tmp_path: Path) -> None:
    code, out, sessions = _run(tmp_path, "--scenario", str(tmp_path / "nope.toml"))
    _assert_one_clear_line(code, out, "not found", sessions)


def test_bad_friction_file(tmp_path: Path) -> None:
    fr = tmp_path / "friction.toml"
    fr.write_text("[friction]\nabar = [1, 2]\n")
    code, out, sessions = _run(tmp_path, "--friction", str(fr))
    _assert_one_clear_line(code, out, "friction", sessions)


@pytest.mark.parametrize(
    ("mode", "option", "expect"),
    [
        ("transparent", "gamma0=0.01", "gamma0"),
        ("track", "amplitud=3", "amplitud"),
        ("hold", "speed=2", "takes no options"),
    ],
)
def test_bad_mode_option(tmp_path: Path, mode: str, option: str, expect: str) -> None:
    code, out, sessions = _run(tmp_path, "--mode", mode, "--option", option)
    _assert_one_clear_line(code, out, expect, sessions)


def test_bad_duration(tmp_path: Path) -> None:
    code, out, sessions = _run(tmp_path, "--duration", "-3")
    _assert_one_clear_line(code, out, "duration", sessions)
