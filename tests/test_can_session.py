"""The whole CAN path over the emulator: sessions, the traffic log, sim-vs-CAN tracking, faults.

Every run here is a real session (``run_session``) with ``--backend can --emulate`` in lock-step
(``--fast``), so what the safety layer, the recorder and the log see is what a clinic's run would.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import can
import numpy as np
import pytest

from exoapp.backends.can.fault_table import CASES, run_case
from exoapp.runtime.session import RunOptions, run_session
from exoapp.sessions import readers

ROOT = Path(__file__).resolve().parents[1]
TRACK = {"amplitude_deg": [15.0, 15.0, 15.0, 20.0, 15.0], "period_s": 6.0, "ramp_s": 1.0}


def _run(tmp: Path, backend: str, *, seed: int = 0, duration: float = 5.0, **kw: object) -> Path:
    return run_session(
        RunOptions(
            mode="track",
            backend=backend,
            duration_s=duration,
            seed=seed,
            scenario=Path("no-patient"),
            sessions_dir=tmp,
            mode_options=dict(TRACK),
            emulate=backend == "can",
            confirm_enable=True,
            **kw,  # type: ignore[arg-type]
        )
    )


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("can")
    return {
        "can": _run(tmp / "can", "can"),
        "sim": _run(tmp / "sim", "sim"),
        "sim_seed1": _run(tmp / "sim1", "sim", seed=1),
    }


def test_same_tracking_over_can_as_in_simulation_within_noise(runs: dict[str, Path]) -> None:
    """Same mode and seed: per-joint tracking RMSE over emulated CAN equals direct simulation's
    within the seed-to-seed spread of the simulation itself (the noise), or 0.02 deg."""
    can_r = readers.read_summary(runs["can"])["tracking_rmse_deg"]
    sim_r = readers.read_summary(runs["sim"])["tracking_rmse_deg"]
    sim1_r = readers.read_summary(runs["sim_seed1"])["tracking_rmse_deg"]
    for j in range(5):
        noise = abs(sim_r[j] - sim1_r[j])
        assert abs(can_r[j] - sim_r[j]) <= max(2.0 * noise, 0.02 + 0.02 * sim_r[j]), (j, can_r, sim_r, sim1_r)
    assert readers.read_summary(runs["can"])["status"] == "complete"


def test_log_decoded_by_an_independent_ak_implementation(runs: dict[str, Path]) -> None:
    """can.blf read back with python-can; the AK80-64 command frames decoded with TMotorCANControl
    (PyPI, not this project's code) give the torques the controller commanded (signals.parquet u)."""
    tm = pytest.importorskip("TMotorCANControl.mit_can", reason="pip install TMotorCANControl (dev extra)")
    par = tm.MIT_Params["AK80-64"]
    frames = list(can.BLFReader(str(runs["can"] / "can.blf")))
    assert len(frames) > 10_000
    sig = readers.signals_numpy(runs["can"], ["tick", "safety_state", "u_3", "u_4", "u_5", "theta_3"])
    n = len(sig["tick"])
    captured: list[can.Message] = []
    manager = object.__new__(tm.CAN_Manager)  # its packer, without its bus setup (sudo ip link ...)
    manager.debug = False
    manager.bus = SimpleNamespace(send=captured.append, channel_info="capture")
    for motor in (3, 4, 5):
        cmds = [
            m
            for m in frames
            if not m.is_rx
            and m.arbitration_id == motor
            and len(m.data) == 8
            and bytes(m.data[:7]) != b"\xff" * 7
        ]
        cmds = cmds[1:]  # the first is the startup exchange, before tick 0
        assert len(cmds) >= n
        u = sig[f"u_{motor}"]
        torque = np.array(
            [
                tm.CAN_Manager.uint_to_float(
                    ((d.data[6] & 0xF) << 8) | d.data[7], par["T_min"], par["T_max"], 12
                )
                for d in cmds[:n]
            ]
        )
        kd = np.array([((d.data[5] << 4) | (d.data[6] >> 4)) for d in cmds[:n]])
        active = (kd == 0) & (sig["safety_state"] <= 1)
        assert active.sum() > 0.5 * np.sum(sig["safety_state"] <= 1)  # most ticks in control
        q = (par["T_max"] - par["T_min"]) / 4095
        err = torque[active] - u[active]
        assert np.max(np.abs(err)) <= q * 1.001, np.max(np.abs(err))  # one count: 0.07 N·m
        assert np.std(u[active]) > 0.1  # the torques vary: a constant would not prove much
        # The package's own packer on the commanded torque gives the same 12-bit field, ±1 count
        # (it scales by 2^12, the manual by 2^12 − 1).
        for k in np.flatnonzero(active)[::250]:
            tm.CAN_Manager.MIT_controller(manager, motor, "AK80-64", 0.0, 0.0, 0.0, 0.0, float(u[k]))
            theirs = captured.pop()
            t_theirs = ((theirs.data[6] & 0xF) << 8) | theirs.data[7]
            t_ours = ((cmds[k].data[6] & 0xF) << 8) | cmds[k].data[7]
            assert abs(t_theirs - t_ours) <= 1
    # Replies, through the package's reply parser: joint 3's position is what the tick recorded.
    replies = [m for m in frames if m.is_rx and m.arbitration_id == 3 and len(m.data) == 8]
    pos = np.array([tm.CAN_Manager.parse_MIT_message(manager, m.data, "AK80-64").position for m in replies])
    theta = sig["theta_3"]
    assert np.max(np.abs(pos[:n] - theta[:n])) < 1e-3


def test_session_files_and_can_stats(runs: dict[str, Path]) -> None:
    st = json.loads((runs["can"] / "can.json").read_text())
    assert st["faults"] == [] and all(v == 0 for v in st["missed"].values())
    assert {b["bus"].split(" ")[0] for b in st["bus_load"]} == {"bus0", "bus1", "bus2"}
    assert all(b["worst"] <= 0.8 for b in st["bus_load"])


STOP_REQUEST_S = 0.005  # injection -> stop request: N = 3 missed ticks + 1, or the same tick
HOLD_S = 0.3  # stop request -> compliant hold (ramp 0.25 s), as docs/safety.md states
DELAY_STOP_S = 0.01  # 5-tick delays: the replies arrive late, then 3 misses in a row


@pytest.mark.fault
@pytest.mark.parametrize("name", list(CASES))
def test_can_fault_stops_safely(name: str, tmp_path: Path) -> None:
    """Each CAN fault stops safely within the stated time; the session files stay complete."""
    r = run_case(name, CASES[name], tmp_path)
    assert 0 <= r.to_stop_request_s <= (DELAY_STOP_S if "delayed" in name else STOP_REQUEST_S), r
    assert r.to_hold_s - r.to_stop_request_s <= HOLD_S, r
    assert r.worst_excursion_deg <= 3.0, r  # docs/safety.md's rom tolerance
    assert r.files_complete, r
    summary = readers.read_summary(r.session)
    assert summary["ticks"] < 4000  # the session ended early, once the arm was down
    assert readers.signals_numpy(r.session, ["safety_state"])["safety_state"][-1] >= 3
    st = json.loads((r.session / "can.json").read_text())
    assert st["faults"] and st["faults"][0] == r.cause


def test_motors_not_enabled_without_confirmation(tmp_path: Path) -> None:
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "exoapp.cli",
            "run",
            "--backend",
            "can",
            "--can-interface",
            "virtual",
            "--emulate",
            "--duration",
            "1",
            "--fast",
            "--quiet",
            "--sessions",
            str(tmp_path),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        stdin=subprocess.DEVNULL,
        check=False,
    )
    assert res.returncode == 2 and "not enabled without the operator's confirmation" in res.stderr
    assert "Traceback" not in res.stderr
    assert not any(tmp_path.iterdir())  # refused before any session folder was written


def test_cli_run_over_emulated_can(tmp_path: Path) -> None:
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "exoapp.cli",
            "run",
            "--mode",
            "hold",
            "--backend",
            "can",
            "--can-interface",
            "virtual",
            "--emulate",
            "--yes",
            "--duration",
            "2",
            "--fast",
            "--quiet",
            "--sessions",
            str(tmp_path),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert res.returncode == 0, res.stderr
    (session,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    assert (session / "can.blf").stat().st_size > 0
    s = readers.read_summary(session)
    assert s["ticks"] >= 2000 and s["events_by_kind"].get("safety.released") == 1  # 2 s, then the release


def test_calibrate_friction_and_eval_tracking_unchanged_over_can(tmp_path: Path) -> None:
    cfg = tmp_path / "can.toml"
    cfg.write_text("[can]\nemulate = true\nenable_without_prompt = true\n", encoding="utf-8")
    ff = tmp_path / "friction.toml"
    base = [sys.executable, "-m", "exoapp.cli"]
    r1 = subprocess.run(
        [
            *base,
            "calibrate",
            "friction",
            "--backend",
            "can",
            "--config",
            str(cfg),
            "--out",
            str(ff),
            "--duration-per-sweep",
            "3",
            "--speeds",
            "10,30",
            "--sessions",
            str(tmp_path / "s"),
            "--json",
            "--quiet",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert r1.returncode == 0, r1.stderr
    fit = json.loads(r1.stdout)
    assert fit["fit"]["backend"] == "can" and ff.exists()
    assert (Path(fit["fit"]["session"]) / "can.blf").exists()  # the sweep really went over CAN
    r2 = subprocess.run(
        [
            *base,
            "eval",
            "tracking",
            "--backend",
            "can",
            "--config",
            str(cfg),
            "--friction",
            str(ff),
            "--duration",
            "4",
            "--sessions",
            str(tmp_path / "t"),
            "--json",
            "--quiet",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert r2.returncode == 0, r2.stderr
    res = json.loads(r2.stdout)
    sessions = [Path(s) for s in res["sessions"]]
    assert all((s / "can.blf").exists() for s in sessions)
    assert all(
        math.isfinite(x)
        for x in res["with_compensation"]["rmse_deg"] + res["without_compensation"]["rmse_deg"]
    )


def test_lockstep_gives_the_same_run_bit_for_bit(tmp_path: Path) -> None:
    """--fast over the emulator: the same seed gives identical signals (lock-step, docs/can.md)."""
    cols = ["q_1", "q_3", "q_5", "qd_4", "theta_3", "u_3", "u_5", "tau_e_2", "tau_s_4"]
    a, b = (readers.signals_numpy(_run(tmp_path / n, "can", duration=1.5), cols) for n in ("a", "b"))
    assert all(np.array_equal(a[k], b[k]) for k in cols)
    assert np.std(a["u_3"]) > 0  # a run that does something
