"""``exoapp can load`` and ``exoapp can check`` against the emulator (CI)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from exoapp.cli import app

runner = CliRunner()


def test_can_load_shows_the_default_layout_and_refuses_one_bus(tmp_path: Path) -> None:
    r = runner.invoke(app, ["can", "load", "--json"])
    assert r.exit_code == 0, r.output
    rep = json.loads(r.output)
    assert rep["frame_bits_8_bytes"] == [111, 135]
    assert [round(100 * b["worst"], 1) for b in rep["buses"]] == [54.0, 54.0, 78.4]
    one = tmp_path / "one-bus.toml"
    one.write_text(
        "".join(f"[can.joint{i}]\nbus = 0\n" for i in range(1, 6)) + "[can.sensor_node]\nbus = 0\n",
        encoding="utf-8",
    )
    r = runner.invoke(app, ["can", "load", "--config", str(one)])
    assert r.exit_code == 2
    # 5 commands + 5 replies + 3 node frames at 1 kHz, 2 at 200 Hz (135 bits each), SYNC (55 bits)
    worst = (13 * 135 + 2 * 135 / 5 + 55) * 1000 / 1e6
    assert "REFUSED" in r.output and f"{100 * worst:.1f} % worst case" in r.output
    # The session refuses the same configuration at startup, with one line that says why.
    r = runner.invoke(
        app,
        [
            "run",
            "--backend",
            "can",
            "--emulate",
            "--yes",
            "--config",
            str(one),
            "--quiet",
            "--sessions",
            str(tmp_path / "s"),
        ],
    )
    assert r.exit_code == 2
    assert "worst-case load" in r.output and "limit 80 %" in r.output
    assert not (tmp_path / "s").exists() or not any((tmp_path / "s").iterdir())


def test_can_check_lists_devices_and_zeroes_them() -> None:
    r = runner.invoke(
        app, ["can", "check", "--interface", "virtual", "--emulate", "--zero", "--yes", "--json"]
    )
    assert r.exit_code == 0, r.output
    out = json.loads(r.output)
    names = [d["device"] for d in out["devices"]]
    assert len(names) == 6 and all(d["answered"] for d in out["devices"])
    assert all(d["temperature_C"] == 35 and d["error"] == "no error" for d in out["devices"] if "error" in d)
    # Every drive reads about zero after zeroing, wherever the start pose had it.
    assert len(out["zeroed"]) == 5
    assert all(abs(math.degrees(z["position_after_rad"])) < 0.1 for z in out["zeroed"])


@pytest.mark.hardware
def test_can_check_on_the_robot() -> None:
    """On the robot: EXOAPP_CAN_CONFIG names its config (interfaces, channels); every device answers."""
    cfg = os.environ.get("EXOAPP_CAN_CONFIG")
    if not cfg:
        pytest.skip("set EXOAPP_CAN_CONFIG to the robot's config TOML")
    r = runner.invoke(app, ["can", "check", "--config", cfg, "--json"])
    assert r.exit_code == 0, r.output
    assert all(d["answered"] for d in json.loads(r.output)["devices"])
